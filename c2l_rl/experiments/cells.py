"""One cell of the T1 / T2 sweeps: what identifies its numbers, where its row is, and when it is finished.

Scheduling is Hydra multirun's job (``recipes/sweep_iv.py``, ``recipes/sweep_policy.py``): one cell is one
Hydra job, run locally by the joblib launcher and, unchanged, by the submitit (SLURM) or Ray launchers. A cell
is **resumable**: its result row is a JSON file at a path named after the cell, and a job whose row exists with
the same settings hash, computed from committed code, returns it without recomputing (:func:`run_cells`); a row
whose ``code`` ends in ``+dirty`` (computed from an uncommitted tree) is recomputed unless the sweep runs with
``allow_dirty=true``. Its cached inputs are :mod:`c2l_rl.experiments.datasets`.

Examples:
    >>> stable_hash({"b": 1, "a": [1, 2]}) == stable_hash({"a": [1, 2], "b": 1})
    True
    >>> is_dirty({"code": "c2l_rl 0.1.0 @ 1a2b3c4+dirty"}), is_dirty({"code": "c2l_rl 0.1.0 @ 1a2b3c4"})
    (True, False)
"""
from __future__ import annotations

import datetime
import hashlib
import json
import logging
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import torch

from c2l_rl._io import json_safe, write_json_atomic
from c2l_rl.experiments.config import to_dict
from c2l_rl.experiments.loggers import quiet_library_logs
from c2l_rl.experts import WEIGHTS_DIR
from c2l_rl.provenance import RECIPE_CODE
from c2l_rl.provenance import code_version as _code_version
from c2l_rl.training.config import Stage2Config

__all__ = ["EVAL_SEED_STRIDE", "EXECUTION_KEYS", "STAGE1_KEYS", "STAGE2_SECTIONS", "absolute", "code_version",
           "evaluation_seed", "expert_fingerprint", "finished_row", "is_dirty", "resolve_job_config", "results_dir",
           "run_cell", "run_cells", "settings_of", "stable_hash"]

log = logging.getLogger(__name__)

#: The Stage II config sections (c2l_rl.training.config.Stage2Config and the env groups' overrides).
STAGE2_SECTIONS = tuple(Stage2Config.sections())
#: Stage I's options (recipes/config/stage1.yaml).
STAGE1_KEYS = ("max_lag", "alpha", "instrument", "regression")
#: Config keys that only change how a sweep runs, never its numbers (excluded from settings hashes).
EXECUTION_KEYS = ("results_root", "data_root", "progress", "threads", "device", "compile", "eval_workers",
                  "profile_name", "tag", "allow_dirty", "seeds")


def resolve_job_config(cfg) -> dict:
    """The job's config as a plain dict, with the profile's episode cap ``max_steps_cap`` applied to ``max_steps``."""
    out = to_dict(cfg)
    cap = out.pop("max_steps_cap", None)
    if cap is not None:
        out["max_steps"] = min(int(out["max_steps"]), int(cap))
    return out


# ----------------------------------------------------------------------------- hashing, code version
def stable_hash(obj, length: int = 12) -> str:
    """A short SHA-256 of ``obj``'s canonical JSON (sorted keys): equal settings, equal hash."""
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:length]


#: Evaluation seeds of different cells start this far apart (no evaluation draws more episodes than this).
EVAL_SEED_STRIDE = 1000


def evaluation_seed(base: int, *coordinates) -> int:
    """The first evaluation-episode seed of one cell: ``base`` plus a stride-spaced offset drawn from the
    cell's ``coordinates`` (e.g. env, setting, N and seed, but not the method).

    Each (env, setting, N, seed) then evaluates on its own episodes, so the spread over seeds includes
    the evaluation's own noise, while all methods of one (N, seed) meet the same episodes, which is
    what makes their paired differences sharp. Offsets are below ``2**30``, far from the dataset seeds.

    Examples:
        >>> evaluation_seed(1000, "Linear", "confounded", 10, 0) == evaluation_seed(1000, "Linear", "confounded", 10, 0)
        True
        >>> evaluation_seed(1000, "Linear", "confounded", 10, 0) != evaluation_seed(1000, "Linear", "confounded", 10, 1)
        True
    """
    if int(base) < 0:
        raise ValueError(f"base must be a non-negative seed, got {base}.")
    slots = (2**30 - int(base)) // EVAL_SEED_STRIDE
    return int(base) + EVAL_SEED_STRIDE * (int(stable_hash(list(coordinates), 12), 16) % slots)


def settings_of(cfg: Mapping, cell_keys: tuple[str, ...]) -> dict:
    """The config entries that determine a cell's numbers apart from the cell's own coordinates."""
    return {k: v for k, v in cfg.items() if k not in cell_keys and k not in EXECUTION_KEYS}


def expert_fingerprint(env: str, env_kwargs: Mapping | None = None) -> str:
    """Identifies the expert behind a dataset: the shipped weights' SHA-256, or the Linear system.

    Retraining an expert changes the fingerprint, so cached datasets and results made with the old
    expert are not reused.
    """
    if env == "Linear":
        return "lqr-" + stable_hash(dict(env_kwargs or {}), 8)
    weights = WEIGHTS_DIR / f"{env}.pt"
    if not weights.exists():
        raise FileNotFoundError(f"No shipped expert weights for {env!r} at {weights}.")
    return "sha-" + hashlib.sha256(weights.read_bytes()).hexdigest()[:12]


def code_version() -> str:
    """``c2l_rl <version> @ <git describe>``, with ``+dirty`` when the package or the recipes hold uncommitted
    changes (:data:`c2l_rl.provenance.RECIPE_CODE`; the rows a sweep writes into the checkout are not code)."""
    return _code_version(RECIPE_CODE)


def is_dirty(row: Mapping) -> bool:
    """Whether a row was computed from uncommitted code (its ``code`` ends in ``+dirty``)."""
    return str(row.get("code", "")).endswith("+dirty")


# ----------------------------------------------------------------------------- result rows
def results_dir(cfg: Mapping, sweep: str) -> Path:
    """``<results_root>/<sweep>/<profile><tag>/<env>``, ``results_root`` relative to the launch directory."""
    return absolute(cfg["results_root"]) / sweep / f"{cfg['profile_name']}{cfg.get('tag') or ''}" / cfg["env"]


def absolute(path) -> Path:
    """``path`` made absolute against the directory the sweep was launched from (jobs never chdir)."""
    return Path(str(path)).absolute()


def finished_row(path: Path, settings_hash: str, *, allow_dirty: bool = False) -> dict | None:
    """The stored row of a finished cell with these settings, else ``None`` (missing, stale or dirty).

    A row counts as finished when it exists, parses, has ``settings_hash`` and was computed from committed
    code (its ``code`` does not end in ``+dirty``; ``allow_dirty`` lifts that rule).
    """
    path = Path(path)
    if not path.exists():
        return None
    try:
        row = json.loads(path.read_text())
    except json.JSONDecodeError:
        log.warning("unreadable result %s: recomputing", path)
        return None
    if row.get("settings_hash") != settings_hash:
        log.warning("stale result %s (settings changed, %s -> %s): recomputing",
                    path.name, row.get("settings_hash"), settings_hash)
        return None
    if is_dirty(row) and not allow_dirty:
        log.warning("result %s was computed from uncommitted code (%s): recomputing", path.name, row.get("code"))
        return None
    return row


def run_cell(cfg, *, sweep: str, cell_keys: tuple[str, ...], name: str,
             compute: Callable[[dict], dict], ignore_keys: tuple[str, ...] = ()) -> dict:
    """Runs one sweep cell: skip it if finished, else ``compute(resolved_cfg)`` and store the row.

    Args:
        cfg: the job's config (a plain mapping, or the Hydra job's ``DictConfig``).
        sweep: ``"iv"`` or ``"policy"`` (the results sub-folder).
        cell_keys: config keys that are the cell's coordinates (written into the row, excluded from the
            settings hash).
        name: the result file's stem.
        compute: returns the measured entries of the row.
        ignore_keys: config keys the sweep does not use (excluded from the settings hash).

    Returns:
        the row (stored, or freshly computed and written).
    """
    (row,) = run_cells([cfg], sweep=sweep, cell_keys=cell_keys, names=[name],
                       compute_many=lambda cfgs: [compute(c) for c in cfgs], ignore_keys=ignore_keys)
    return row


def run_cells(cfgs, *, sweep: str, cell_keys: tuple[str, ...], names: list[str],
              compute_many: Callable[[list[dict]], list[dict]], ignore_keys: tuple[str, ...] = ()) -> list[dict]:
    """Runs several cells in one job (e.g. every seed of a method, trained as one ensemble).

    Each cell is skipped if finished, as in :func:`run_cell`; ``compute_many`` gets the resolved configs of the
    unfinished ones and yields (or returns) their measured entries in the same order; each row is written as
    soon as its entries arrive. Each cell's row, settings hash and file are what :func:`run_cell` would write
    for it alone. An entry's own ``wall_s`` is kept; otherwise the job's time so far is shared by its rows.

    Returns:
        the rows, in the order of ``cfgs``.
    """
    if len(cfgs) != len(names) or not cfgs:
        raise ValueError(f"run_cells needs one name per config, got {len(cfgs)} configs and {len(names)} names.")
    resolved = [resolve_job_config(cfg) for cfg in cfgs]
    torch.set_num_threads(int(resolved[0].get("threads", 1)))
    quiet_library_logs()
    rows: list[dict | None] = []
    pending = []
    for i, (job, name) in enumerate(zip(resolved, names)):
        settings = settings_of(job, tuple(cell_keys) + tuple(ignore_keys))
        settings["expert"] = expert_fingerprint(job["env"], job.get("env_kwargs"))
        settings_hash = stable_hash(settings)
        path = results_dir(job, sweep) / f"{name}.json"
        row = finished_row(path, settings_hash, allow_dirty=bool(job.get("allow_dirty", False)))
        if row is not None:
            log.info("[skip] %s %s: finished (%s)", sweep, name, path)
        else:
            pending.append((i, settings, settings_hash, path))
        rows.append(row)
    if pending:
        start = time.perf_counter()
        count = 0
        for (i, settings, settings_hash, path), entries in zip(pending, compute_many([resolved[i] for i, *_ in pending])):
            count += 1
            job = resolved[i]
            entries = dict(entries)
            wall = entries.pop("wall_s", None)
            if wall is None:  # the job's time so far, shared by the rows written so far
                wall = (time.perf_counter() - start) / count
            row = json_safe({
                "sweep": sweep,
                "profile": job["profile_name"],
                **{k: job[k] for k in cell_keys},
                **entries,
                "wall_s": wall,
                "settings_hash": settings_hash,
                "settings": settings,
                "code": code_version(),
                "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            })
            write_json_atomic(path, row)  # each row as soon as it is measured: an interrupted job keeps it
            log.info("[done] %s %s in %.1f s -> %s", sweep, names[i], wall, path)
            rows[i] = row
        if count != len(pending):
            raise RuntimeError(f"compute_many gave {count} rows for {len(pending)} cells.")
    return rows
