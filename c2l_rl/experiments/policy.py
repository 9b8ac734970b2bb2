"""A cell of T2, policy learning: ``(env, setting, method, N, seed)`` trained, evaluated and written as a row.

A cell reads the first ``N`` trajectories of the seed's cached dataset (:func:`cell_demonstrations`), runs Stage I
when the method needs the found lag (cached per dataset and ``N``; the oracle ``dml_il_true`` gets ``d - 1``),
trains the method (C2L and DoubIL reuse the cell's cached BC policy) and evaluates it against the clean expert on
the cell's own episodes (:func:`~c2l_rl.experiments.cells.evaluation_seed`, shared by the methods). With
``seeds`` one job trains the seeds of one (env, setting, method, N) as one seed ensemble
(:func:`~c2l_rl.training.ensemble.train_policies`) and writes each seed's own row. :func:`run` is one Hydra job
of ``recipes/sweep_policy.py``.

Examples:
    >>> cell_name({"setting": "confounded", "method": "c2l_star", "num_trajectories": 20, "seed": 1})
    'confounded_c2l_star_N20_seed1'
"""
from __future__ import annotations

import copy
import functools
import json
import logging
import math
import time
import warnings
from pathlib import Path

import torch

from c2l_rl._io import json_safe
from c2l_rl.evaluation import evaluate_policy, expert_reference
from c2l_rl.experiments import cells, datasets
from c2l_rl.experiments.config import to_dict
from c2l_rl.experiments.inputs import run_stage1, true_lag
from c2l_rl.experts import load_expert
from c2l_rl.training.ensemble import train_policies
from c2l_rl.training.methods import METHODS, lag_source, linear_gain_error, method_lag, train_policy
from c2l_rl.training.networks import make_actor

__all__ = ["CELL_KEYS", "EVAL_KEYS", "METHOD_SECTIONS", "RESAMPLING_METHODS", "bc_policy", "cell_dataset_spec",
           "cell_demonstrations", "cell_name", "ignored_keys", "learn_and_evaluate", "learn_and_evaluate_seeds",
           "run"]

log = logging.getLogger(__name__)

#: Config keys that are the cell's coordinates.
CELL_KEYS = ("env", "setting", "method", "num_trajectories", "seed")
#: Methods that roll the BC policy out of the simulator.
RESAMPLING_METHODS = ("c2l", "doubil")
#: Evaluation entries kept in the row (the rest of PolicyEvaluation is the cell's own setting).
EVAL_KEYS = ("mse_clean", "mse_confounded", "trajectory_error_clean", "trajectory_error_confounded",
             "J", "J_std", "J_expert", "J_random", "J_normalized", "reference")

#: The Stage II config sections that each method reads. The others stay out of its settings hash, so a
#: change of one method's options (say ``resampling``) makes only that method's rows stale.
METHOD_SECTIONS = {
    "bc": ("actor", "train"),
    "doubil": ("actor", "train", "resampling"),
    "c2l": ("actor", "train", "resampling"),
    "residuil": ("actor", "discriminator", "train", "minimax"),
    "c2l_star": ("actor", "discriminator", "train", "minimax"),
    "dml_il": ("actor", "train", "dml"),
    "dml_il_true": ("actor", "train", "dml"),
}


def ignored_keys(method: str) -> tuple[str, ...]:
    """The config entries that cannot change ``method``'s numbers (left out of its settings hash).

    Examples:
        >>> ignored_keys("bc")
        ('discriminator', 'minimax', 'resampling', 'dml', 'max_lag', 'alpha', 'instrument', 'regression')
        >>> ignored_keys("c2l")
        ('discriminator', 'minimax', 'dml')
    """
    if method not in METHOD_SECTIONS:
        raise ValueError(f"method must be one of {sorted(METHOD_SECTIONS)}, got {method!r}.")
    ignored = tuple(section for section in cells.STAGE2_SECTIONS if section not in METHOD_SECTIONS[method])
    # Stage I's options matter only to the methods that take Stage I's lag
    return ignored + (cells.STAGE1_KEYS if lag_source(method) != "stage1" else ())


def accelerator(cfg) -> dict:
    """The ``device`` / ``compile`` keyword arguments of the training calls from a cell's config (CPU, uncompiled
    when absent).

    Examples:
        >>> accelerator({}), accelerator({"device": "cuda", "compile": True})
        ({'device': None, 'compile': False}, {'device': 'cuda', 'compile': True})
    """
    return {"device": cfg.get("device"), "compile": bool(cfg.get("compile"))}


def oracle_lag(cfg) -> int:
    """The smallest valid instrument lag of a cell's confounding, the lag ``dml_il_true`` is given: ``d - 1`` (at
    least 1) when the confounder reaches the actions only, ``d`` when it reaches the recorded state too
    (``observation_scale > 0``, DML-IL's settings: ``s_t`` carries ``u_t`` itself).

    Examples:
        >>> oracle_lag({"duration": 3}), oracle_lag({"duration": 3, "observation_scale": 0.1})
        (2, 3)
    """
    if cfg.get("observation_scale"):
        return int(cfg["duration"])
    return true_lag(cfg["duration"])


def cell_name(cfg) -> str:
    """The result file's stem: ``confounded_c2l_star_N20_seed1``."""
    return f"{cfg['setting']}_{cfg['method']}_N{cfg['num_trajectories']}_seed{cfg['seed']}"


def stage1_lag(cfg: dict, data, dataset_path: Path, seed: int) -> dict:
    """Stage I on the cell's ``N`` trajectories, cached next to the dataset."""
    options = {k: cfg[k] for k in ("max_lag", "alpha", "regression", "instrument")}
    path = datasets.derived_path(dataset_path, f"stage1_N{data.shape[0]}.json", {**options, "seed": seed})

    def compute() -> dict:
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="find_valid_iv: ")  # recorded as lag=None
            result = run_stage1(data, cfg, seed=seed)
        return {"lag": result.lag, "p_values": result.p_values, "calibrated": result.calibrated,
                "placebo_p_value": result.placebo_p_value, "seconds": time.perf_counter() - start}

    return datasets.cached(path, compute, save=lambda v, p: p.write_text(json.dumps(json_safe(v))),
                           load=lambda p: json.loads(p.read_text()))


def bc_policy(cfg: dict, data, dataset_path: Path, seed: int):
    """The cell's BC policy (the resampling methods' ``pi_1``), cached next to the dataset.

    Training is seeded, so a cached and a freshly trained policy are identical; passing it
    explicitly to ``train_policy`` keeps the C2L / DoubIL numbers independent of the cache.
    """
    options = {k: cfg[k] for k in ("actor", "train")}
    path = datasets.derived_path(dataset_path, f"bc_N{data.shape[0]}_seed{seed}.pt", options)
    obs_dim, action_dim = data["observation"].shape[-1], data["action"].shape[-1]

    def compute():
        actor, _ = train_policy("bc", data, lag=None, env_name=cfg["env"], cfg=cfg, seed=seed,
                                env_kwargs=cfg["env_kwargs"], progress=False,
                                **accelerator(cfg))
        return actor

    def load(p):
        actor = make_actor(obs_dim, action_dim, cfg["actor"])
        actor.load_state_dict(torch.load(p, weights_only=True))
        return actor

    return datasets.cached(path, compute, save=lambda a, p: torch.save(a.state_dict(), p), load=load)


@functools.lru_cache(maxsize=32)
def shared_expert_reference(env: str, env_kwargs_json: str, episodes: int, seed: int, max_steps: int,
                            confounding_json: str, cache_path: str | None = None, workers: int = 1):
    """The expert's evaluation rollouts of a cell, made once for all the methods that share them.

    Every method of one (env, setting, N, seed) is evaluated on the same seeded episodes
    (:func:`~c2l_rl.experiments.cells.evaluation_seed`), and the expert's side of ``evaluate_policy`` does not depend on
    the policy, so it is rolled out once per process and, with ``cache_path``, saved there for the other
    methods' jobs (two of an evaluation's four rollouts). ``workers``: processes of its clean episodes.
    """
    env_kwargs, confounding = json.loads(env_kwargs_json), json.loads(confounding_json)

    def compute():
        return expert_reference(env, expert=load_expert(env, **env_kwargs), episodes=episodes, seed=seed,
                                confounding=confounding, env_kwargs=env_kwargs, max_steps=max_steps, workers=workers)

    if cache_path is None:
        return compute()
    return datasets.cached(Path(cache_path), compute, save=lambda ref, p: torch.save(ref, p),
                           load=lambda p: torch.load(p, weights_only=False))


def _finite_parameters(module: torch.nn.Module) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in module.parameters())


def cell_dataset_spec(cfg: dict) -> datasets.DatasetSpec:
    """The cached dataset a cell reads its first ``num_trajectories`` trajectories from."""
    scale = float(cfg["scale"])
    return datasets.dataset_spec(cfg, duration=int(cfg["duration"]), distribution=cfg["distribution"],
                                 scale=scale * float(cfg["confounder_factor"]), seed=int(cfg["seed"]),
                                 action_noise_scale=scale * float(cfg["action_noise_factor"]))


def cell_demonstrations(cfg: dict):
    """The demonstrations of a cell: ``(spec, data, path, collect_s)``.

    ``spec`` is the seed's cached dataset (:func:`cell_dataset_spec`, collected under ``data_root`` on first
    use), ``data`` its first ``num_trajectories`` trajectories in RAM, ``path`` the cache directory and
    ``collect_s`` the seconds spent collecting (0 from the cache).
    """
    spec = cell_dataset_spec(cfg)
    dataset, path, collect_s = datasets.get_demonstrations(spec, cells.absolute(cfg["data_root"]),
                                                           progress=cfg["progress"])
    return spec, datasets.first_trajectories(dataset, int(cfg["num_trajectories"])), path, collect_s


def prepare_cell(cfg: dict) -> tuple[dict, object, int | None, Path, int, bool]:
    """A cell's data and lag: ``(row, data, lag, dataset_path, seed, trainable)``.

    ``row`` holds the entries measured so far; ``trainable`` is False when Stage I rejected every lag (the
    row is then final, with ``status="no_instrument"``).
    """
    method = cfg["method"]
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}.")
    seed = int(cfg["seed"])
    spec, data, path, collect_s = cell_demonstrations(cfg)
    row = {"dataset": spec.key, "collect_s": collect_s, "confounding": spec.confounding,
           "num_steps": int(data.get(("collector", "mask")).sum())}
    lag = None
    if lag_source(method) == "true":
        lag = oracle_lag(cfg)
    elif lag_source(method) == "stage1":
        stage1 = stage1_lag(cfg, data, path, seed)
        lag = stage1["lag"]
        row.update(stage1_lag=lag, stage1_p_values=stage1["p_values"], stage1_calibrated=stage1["calibrated"],
                   stage1_s=stage1["seconds"])
        if lag is None:
            log.warning("%s: Stage I rejected every lag 1..%d; no instrument for %s", spec.key, cfg["max_lag"], method)
            return {**row, "status": "no_instrument", "lag": None}, data, None, path, seed, False
    row["lag"] = None if method == "bc" else method_lag(method, lag)
    return row, data, lag, path, seed, True


def evaluate_cell(cfg: dict, row: dict, actor, data, dataset_path: Path) -> dict:
    """The cell's row completed with the trained ``actor``'s evaluation (or its divergence)."""
    method, seed = cfg["method"], int(cfg["seed"])
    if not _finite_parameters(actor):
        log.warning("%s N=%d seed=%d: training diverged (non-finite parameters)", method, data.shape[0], seed)
        return {**row, "status": "diverged"}
    spec = cell_dataset_spec(cfg)
    expert = load_expert(cfg["env"], **cfg["env_kwargs"])
    if cfg["env"] == "Linear":
        row["gain_error"] = linear_gain_error(actor, expert.module.gain)
    eval_seed = cells.evaluation_seed(int(cfg["eval_seed"]), cfg["env"], cfg["setting"],
                                      int(cfg["num_trajectories"]), seed)
    row["eval_seed"] = eval_seed
    start = time.perf_counter()
    workers = int(cfg.get("eval_workers", 1))
    confounding_json = json.dumps(dict(spec.confounding) if spec.confounding else None, sort_keys=True)
    options = {"episodes": int(cfg["eval_episodes"]), "eval_seed": eval_seed, "max_steps": int(cfg["max_steps"]),
               "confounding": confounding_json, "expert": cells.expert_fingerprint(cfg["env"], cfg["env_kwargs"])}
    cache = datasets.derived_path(dataset_path, f"expert_reference_N{data.shape[0]}_seed{seed}.pt", options)
    reference = shared_expert_reference(cfg["env"], json.dumps(dict(cfg["env_kwargs"]), sort_keys=True),
                                        int(cfg["eval_episodes"]), eval_seed, int(cfg["max_steps"]),
                                        confounding_json, str(cache), workers)
    try:
        result = evaluate_policy(actor, cfg["env"], expert=expert, episodes=int(cfg["eval_episodes"]),
                                 seed=eval_seed, confounding=spec.confounding, env_kwargs=cfg["env_kwargs"],
                                 max_steps=int(cfg["max_steps"]), reference=reference, workers=workers)
    except ValueError as err:  # e.g. the Linear env refusing a non-finite action of a blown-up policy
        if "non-finite" not in str(err):
            raise
        log.warning("%s N=%d seed=%d: evaluation failed (%s)", method, data.shape[0], seed, err)
        return {**row, "status": "diverged"}
    row["eval_s"] = time.perf_counter() - start
    metrics = {k: v for k, v in result.as_dict().items() if k in EVAL_KEYS}
    status = "ok" if all(math.isfinite(v) for v in metrics.values() if isinstance(v, float)) else "diverged"
    log.info("%s %s N=%d seed=%d: MSE %.4g (confounded %s), J_norm %.3f [%s]", cfg["env"], method,
             data.shape[0], seed, metrics["mse_clean"], metrics["mse_confounded"], metrics["J_normalized"], status)
    return {**row, **metrics, "status": status}


def learn_and_evaluate(cfg: dict) -> dict:
    """Trains the cell's method and evaluates it; returns the measured entries of its row."""
    row, data, lag, path, seed, trainable = prepare_cell(cfg)
    if not trainable:
        return row
    method = cfg["method"]
    start = time.perf_counter()
    pi_1 = bc_policy(cfg, data, path, seed) if method in RESAMPLING_METHODS or method == "bc" else None
    if method == "bc":
        actor = pi_1
    else:
        actor, _ = train_policy(method, data, lag=lag, env_name=cfg["env"], cfg=cfg, seed=seed,
                                env_kwargs=cfg["env_kwargs"], bc_policy=pi_1, progress=False,
                                **accelerator(cfg))
    row["train_s"], row["device"] = time.perf_counter() - start, str(cfg.get("device") or "cpu")
    return evaluate_cell(cfg, row, actor, data, path)


def bc_policies(cfgs: list[dict], datas: list, paths: list[Path], seeds: list[int]) -> list:
    """The cells' BC policies (:func:`bc_policy`): the cached ones loaded, the missing ones trained as one
    seed ensemble (:func:`c2l_rl.training.ensemble.train_policies`) and cached."""
    cfg = cfgs[0]
    options = {k: cfg[k] for k in ("actor", "train")}
    cache = [datasets.derived_path(p, f"bc_N{d.shape[0]}_seed{s}.pt", options)
             for d, p, s in zip(datas, paths, seeds)]
    missing = [i for i, c in enumerate(cache) if not c.exists()]
    if missing:
        runs = train_policies("bc", [datas[i] for i in missing], seeds=[seeds[i] for i in missing], lag=None,
                              env_name=cfg["env"], cfg=cfg, env_kwargs=cfg["env_kwargs"], progress=False,
                              **accelerator(cfg))
        for i, (actor, _) in zip(missing, runs):
            datasets.cached(cache[i], lambda a=actor: a, save=lambda a, p: torch.save(a.state_dict(), p),
                            load=lambda p: None)
    return [bc_policy(c, d, p, s) for c, d, p, s in zip(cfgs, datas, paths, seeds)]


def learn_and_evaluate_seeds(cfgs: list[dict]):
    """The cells of one (env, setting, method, N) for several seeds: trained as one seed ensemble
    (:func:`c2l_rl.training.ensemble.train_policies`), then evaluated seed by seed. Yields each cell's row
    entries as soon as it is evaluated; a row's ``wall_s`` is its share of the preparation and training plus
    its own evaluation."""
    start = time.perf_counter()
    prepared = [prepare_cell(cfg) for cfg in cfgs]
    todo = [i for i, p in enumerate(prepared) if p[5]]
    if todo:
        cfg, method = cfgs[todo[0]], cfgs[todo[0]]["method"]
        datas, lags = [prepared[i][1] for i in todo], [prepared[i][2] for i in todo]
        paths, seeds = [prepared[i][3] for i in todo], [prepared[i][4] for i in todo]
        train_start = time.perf_counter()
        pis = (bc_policies([cfgs[i] for i in todo], datas, paths, seeds)
               if method in RESAMPLING_METHODS or method == "bc" else None)
        if method == "bc":
            actors = pis
        else:
            runs = train_policies(method, datas, seeds=seeds, lag=lags, env_name=cfg["env"], cfg=cfg,
                                  env_kwargs=cfg["env_kwargs"], bc_policies=pis, progress=False,
                                  **accelerator(cfg))
            actors = [actor for actor, _ in runs]
        train_s = (time.perf_counter() - train_start) / len(todo)
        trained = dict(zip(todo, actors))
    shared = (time.perf_counter() - start) / len(cfgs)
    for i, (row, data, *_rest) in enumerate(prepared):
        if i not in todo:
            yield {**row, "wall_s": shared}
            continue
        eval_start = time.perf_counter()
        row = {**row, "train_s": train_s, "device": str(cfg.get("device") or "cpu"),
               "trained_with_seeds": seeds}  # one ensemble; train_s its share
        row = evaluate_cell(cfgs[i], row, trained[i], data, prepared[i][3])
        yield {**row, "wall_s": shared + time.perf_counter() - eval_start}


def run(cfg) -> dict | list[dict]:
    """One T2 cell of a sweep config (``recipes/config/sweep_policy.yaml``), or with ``seeds=[...]`` one cell
    per seed trained as one seed ensemble (a list of rows); each its stored row or a fresh one."""
    cfg = to_dict(cfg)
    ignore = ignored_keys(str(cfg["method"]))
    if cfg.get("seeds") is None:
        return cells.run_cell(cfg, sweep="policy", cell_keys=CELL_KEYS, name=cell_name(cfg),
                              compute=learn_and_evaluate, ignore_keys=ignore)
    seeds = [int(s) for s in cfg["seeds"]]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct seeds, got {list(cfg['seeds'])}.")
    cfgs = []
    for seed in seeds:
        job = copy.deepcopy(cfg)
        job["seed"] = seed
        cfgs.append(job)
    return cells.run_cells(cfgs, sweep="policy", cell_keys=CELL_KEYS, names=[cell_name(c) for c in cfgs],
                           compute_many=learn_and_evaluate_seeds, ignore_keys=ignore)
