"""Shared machinery of the sweep recipes (``sweep_iv.py`` for T1, ``sweep_policy.py`` for T2).

Scheduling is Hydra multirun's job: one sweep cell is one Hydra job, run locally by the joblib
launcher and, unchanged, by the submitit (SLURM) or Ray launchers. This module only makes each job

* **resumable**: the job's result row is a JSON file at a path named after the cell; a job whose
  row exists with the same settings hash returns it without recomputing;
* **reproducible**: every random thing is seeded from the cell (dataset seed, training seed);
* **cheap to repeat**: demonstrations are collected once per (env, confounding, seed) at the
  sweep's largest ``N`` and cached on disk as memmap TensorDicts (``save_demonstrations``); a job
  needing ``N`` trajectories takes the first ``N``. Parallel jobs never clash: a file lock
  serialises the collection of one dataset and the directory is moved into place with an atomic
  rename, so a reader only ever sees complete datasets (the rename alone keeps this true on file
  systems where locks do not work, e.g. some NFS mounts);
* **quiet on CPU**: one torch thread per job.

Examples:
    >>> spec = DatasetSpec(env="Linear", duration=3, distribution="normal", scale=0.5,
    ...                    max_steps=200, num_trajectories=50, num_envs=50, seed=0)
    >>> spec.key.startswith("d3_normal_s0.5_T200_N50_seed0_")
    True
    >>> stable_hash({"b": 1, "a": [1, 2]}) == stable_hash({"a": [1, 2], "b": 1})
    True
"""
from __future__ import annotations

import contextlib
import copy
import datetime
import hashlib
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

log = logging.getLogger(__name__)

RECIPES_DIR = Path(__file__).resolve().parent
CONFIG_DIR = RECIPES_DIR / "config"
SWEEP_CONFIG_DIR = CONFIG_DIR / "sweep"

#: Parallel jobs of the local launcher (``hydra/launcher=joblib_local``); 2 cores are shared here.
LOCAL_JOBS = 2

#: Config keys that only change how a sweep runs, never its numbers (excluded from settings hashes).
EXECUTION_KEYS = ("results_root", "data_root", "progress", "threads", "profile_name", "tag")


# ----------------------------------------------------------------------------- Hydra config groups
def register_config_groups(sweep: str) -> list[str]:
    """Registers the sweep's Hydra config groups from ``recipes/config/sweep/``.

    ``sweep/env/<option>.yaml`` (shared by both sweeps) and ``sweep/<sweep>/<group>/<option>.yaml``
    become groups ``env`` and ``<group>``. The files live next to the other recipes' configs;
    storing them in Hydra's ConfigStore (package ``_global_``) lets the command line say
    ``profile=full env=LunarLanderContinuous`` instead of ``sweep/iv/profile@_global_=full``,
    wherever the script is started from. Also registers ``hydra/launcher=joblib_local``: the
    joblib launcher with ``n_jobs=2`` and joblib's progress lines (the sweeps' default launcher;
    ``hydra/launcher=submitit_slurm`` or ``ray`` replace it unchanged on clusters).

    Returns:
        the registered ``group/option`` names.
    """
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    root = SWEEP_CONFIG_DIR / sweep
    if not root.is_dir():
        raise ValueError(f"No sweep config folder {root}; expected one sub-folder per config group.")
    store = ConfigStore.instance()
    names = []
    group_dirs = [SWEEP_CONFIG_DIR / "env"] + sorted(p for p in root.iterdir() if p.is_dir())
    for group_dir in group_dirs:
        for option in sorted(group_dir.glob("*.yaml")):
            node = OmegaConf.load(option)
            store.store(group=group_dir.name, name=option.stem, node=node, package="_global_")
            names.append(f"{group_dir.name}/{option.stem}")
    try:  # the local launcher: joblib, two jobs at a time, progress lines
        from hydra_plugins.hydra_joblib_launcher.config import JobLibLauncherConf
    except ImportError:  # plugin missing: pass another hydra/launcher on the command line
        return names
    store.store(group="hydra/launcher", name="joblib_local", provider="c2l_rl",
                node=JobLibLauncherConf(n_jobs=LOCAL_JOBS, verbose=10))
    names.append("hydra/launcher/joblib_local")
    return names


def plain(cfg) -> dict:
    """A resolved plain-``dict`` copy of an OmegaConf node (or a copy of a dict)."""
    from omegaconf import DictConfig, OmegaConf

    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    return copy.deepcopy(dict(cfg))


def resolve_job_config(cfg) -> dict:
    """The job's config as a plain dict, with the profile's episode cap applied to ``max_steps``.

    ``max_steps_cap`` (set by the quick profiles) shortens every env's episodes to at most that
    many steps; ``null`` keeps the env's own length.
    """
    out = plain(cfg)
    cap = out.pop("max_steps_cap", None)
    if cap is not None:
        out["max_steps"] = min(int(out["max_steps"]), int(cap))
    return out


# ----------------------------------------------------------------------------- hashing
def stable_hash(obj, length: int = 12) -> str:
    """A short SHA-256 of ``obj``'s canonical JSON (sorted keys): equal settings, equal hash."""
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def settings_of(cfg: Mapping, cell_keys: tuple[str, ...]) -> dict:
    """The config entries that determine a cell's numbers apart from the cell's own coordinates."""
    return {k: v for k, v in cfg.items() if k not in cell_keys and k not in EXECUTION_KEYS}


def expert_fingerprint(env: str, env_kwargs: Mapping | None = None) -> str:
    """Identifies the expert behind a dataset: the shipped weights' SHA-256, or the Linear system.

    Retraining an expert changes the fingerprint, so cached datasets and results made with the
    old expert are not reused.
    """
    if env == "Linear":
        return "lqr-" + stable_hash(dict(env_kwargs or {}), 8)
    from c2l_rl.experts import WEIGHTS_DIR

    weights = WEIGHTS_DIR / f"{env}.pt"
    if not weights.exists():
        raise FileNotFoundError(f"No shipped expert weights for {env!r} at {weights}.")
    return "sha-" + hashlib.sha256(weights.read_bytes()).hexdigest()[:12]


# ----------------------------------------------------------------------------- files
def write_json_atomic(path: Path, obj) -> Path:
    """Writes JSON to ``path`` via a temporary file and ``os.replace`` (no half-written rows)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True, default=_json_default) + "\n")
    os.replace(tmp, path)
    return path


def _json_default(value):
    if isinstance(value, torch.Tensor):
        return value.tolist()
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def _finite_or_none(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


@contextlib.contextmanager
def file_lock(path: Path, *, timeout: float = 6 * 3600) -> Iterator[None]:
    """An inter-process lock on ``<path>.lock`` (``filelock``; a torch dependency, always installed)."""
    from filelock import FileLock

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(path) + ".lock", timeout=timeout):
        yield


# ----------------------------------------------------------------------------- datasets
@dataclass(frozen=True)
class DatasetSpec:
    """Everything that determines one cached demonstration dataset.

    ``num_trajectories`` is the sweep's largest ``N``; smaller cells use the first ``N``
    trajectories. ``num_envs`` batched envs collect it (a vectorised env for ``Linear``, a
    ``SerialEnv`` otherwise), which changes the data, so it is part of the key.
    """

    env: str
    duration: int
    distribution: str
    scale: float
    max_steps: int
    num_trajectories: int
    seed: int
    num_envs: int = 1
    action_noise_scale: float = 0.0
    env_kwargs: dict = field(default_factory=dict)
    expert: str = ""

    @property
    def confounding(self) -> dict:
        """The ``confounding=`` argument of :func:`c2l_rl.collect_demonstrations`."""
        out = {"duration": self.duration, "distribution": self.distribution, "scale": self.scale}
        if self.action_noise_scale:
            out["action_noise_scale"] = self.action_noise_scale
        return out

    @property
    def key(self) -> str:
        """A readable, unique directory name (the hash covers every field)."""
        noise = f"_e{self.action_noise_scale:g}" if self.action_noise_scale else ""
        return (f"d{self.duration}_{self.distribution}_s{self.scale:g}{noise}_T{self.max_steps}"
                f"_N{self.num_trajectories}_seed{self.seed}_{stable_hash(asdict(self), 8)}")


def dataset_spec(cfg: Mapping, *, duration: int, distribution: str, scale: float, seed: int,
                 action_noise_scale: float = 0.0) -> DatasetSpec:
    """The :class:`DatasetSpec` of a job from its env-resolved config."""
    env_kwargs = dict(cfg.get("env_kwargs") or {})
    return DatasetSpec(
        env=cfg["env"], duration=int(duration), distribution=str(distribution), scale=float(scale),
        max_steps=int(cfg["max_steps"]), num_trajectories=int(cfg["max_trajectories"]), seed=int(seed),
        num_envs=int(cfg.get("num_envs", 1)), action_noise_scale=float(action_noise_scale),
        env_kwargs=env_kwargs, expert=expert_fingerprint(cfg["env"], env_kwargs),
    )


def _collect(spec: DatasetSpec, *, progress: bool):
    from c2l_rl import collect_demonstrations, load_expert, make_env

    expert = load_expert(spec.env, **spec.env_kwargs)
    if spec.env == "Linear":
        # The Linear env is vectorised: one env with a batch of systems beats a SerialEnv.
        env = make_env("Linear", max_steps=spec.max_steps, batch_size=[spec.num_envs], seed=spec.seed,
                       **spec.env_kwargs)
        num_envs = 1
    else:
        env, num_envs = spec.env, spec.num_envs
    return collect_demonstrations(env, expert, spec.num_trajectories, max_steps=spec.max_steps, seed=spec.seed,
                                  num_envs=num_envs, confounding=spec.confounding, progress=progress)


def get_demonstrations(spec: DatasetSpec, data_root: Path, *, progress: bool = False):
    """The dataset of ``spec`` from the cache under ``data_root``, collecting it first if needed.

    Returns:
        ``(data, path, seconds)``: the memory-mapped ``[N, T]`` TensorDict, its directory, and the
        seconds spent collecting (0 when it came from the cache).
    """
    from c2l_rl import load_demonstrations, save_demonstrations

    path = Path(data_root) / spec.env / spec.key
    seconds = 0.0
    if not path.exists():
        with file_lock(path):
            if not path.exists():  # another job may have finished it while we waited
                start = time.perf_counter()
                log.info("collecting dataset %s/%s", spec.env, spec.key)
                data = _collect(spec, progress=progress)
                tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
                if tmp.exists():
                    shutil.rmtree(tmp)
                save_demonstrations(data, tmp, metadata={"dataset_spec": asdict(spec)})
                try:
                    os.rename(tmp, path)
                except OSError:  # a job without the lock got there first: keep its copy
                    shutil.rmtree(tmp, ignore_errors=True)
                seconds = time.perf_counter() - start
                log.info("dataset %s collected in %.1f s", spec.key, seconds)
    return load_demonstrations(path), path, seconds


def first_trajectories(data, num_trajectories: int):
    """The first ``N`` trajectories of a cached ``[N_max, T]`` dataset, copied to RAM and trimmed."""
    if num_trajectories > data.shape[0]:
        raise ValueError(
            f"The cell asks for N={num_trajectories} trajectories but the cached dataset holds {data.shape[0]}; "
            "raise max_trajectories to the sweep's largest N."
        )
    subset = data[:num_trajectories].clone()
    lengths = subset.get(("collector", "mask")).sum(1)
    return subset[:, : int(lengths.max())]


def derived_path(dataset_path: Path, name: str) -> Path:
    """Where results derived from one dataset are cached (Stage I lags, BC policies)."""
    return dataset_path.with_name(dataset_path.name + ".derived") / name


def cached(path: Path, compute: Callable[[], object], *, save: Callable[[object, Path], None],
           load: Callable[[Path], object]):
    """``load(path)`` if it exists, else ``compute()``, saved atomically under a lock."""
    path = Path(path)
    if not path.exists():
        with file_lock(path):
            if not path.exists():
                value = compute()
                tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
                save(value, tmp)
                os.replace(tmp, path)
                return value
    return load(path)


# ----------------------------------------------------------------------------- result rows
def results_dir(cfg: Mapping, sweep: str) -> Path:
    """``<results_root>/<sweep>/<profile><tag>/<env>``, ``results_root`` relative to the launch directory."""
    root = absolute(cfg["results_root"])
    return root / sweep / f"{cfg['profile_name']}{cfg.get('tag') or ''}" / cfg["env"]


def absolute(path) -> Path:
    """``path`` made absolute against the directory the sweep was launched from."""
    path = Path(str(path))
    if path.is_absolute():
        return path
    try:
        from hydra.utils import get_original_cwd

        base = Path(get_original_cwd())
    except (ImportError, ValueError):  # not inside a Hydra job
        base = Path.cwd()
    return base / path


def finished_row(path: Path, settings_hash: str) -> dict | None:
    """The stored row of a finished cell with these settings, else ``None`` (missing or stale)."""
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
    return row


def quiet_library_logs() -> None:
    """Keeps per-job logs readable: torchrl's storage INFO lines and BCLoss's annotation warning off."""
    import warnings

    logging.getLogger("torchrl").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message="The name target_actor_network_params")


def run_cell(cfg, *, sweep: str, cell: dict, cell_keys: tuple[str, ...], name: str,
             compute: Callable[[dict], dict], ignore_keys: tuple[str, ...] = ()) -> dict:
    """Runs one sweep cell: skip if finished, else ``compute(resolved_cfg)`` and store the row.

    Args:
        cfg: the Hydra job config.
        sweep: ``"iv"`` or ``"policy"`` (the results sub-folder).
        cell: the cell's coordinates (written into the row).
        cell_keys: config keys that are coordinates (excluded from the settings hash).
        ignore_keys: config keys the sweep does not use (excluded from the settings hash).
        name: the result file's stem.
        compute: returns the measured entries of the row.

    Returns:
        the row (stored, or freshly computed and written).
    """
    resolved = resolve_job_config(cfg)
    torch.set_num_threads(int(resolved.get("threads", 1)))
    quiet_library_logs()
    settings = settings_of(resolved, tuple(cell_keys) + tuple(ignore_keys))
    settings["expert"] = expert_fingerprint(resolved["env"], resolved.get("env_kwargs"))
    settings_hash = stable_hash(settings)
    path = results_dir(resolved, sweep) / f"{name}.json"
    row = finished_row(path, settings_hash)
    if row is not None:
        log.info("[skip] %s %s: finished (%s)", sweep, name, path)
        return row
    start = time.perf_counter()
    measured = compute(resolved)
    row = {
        "sweep": sweep,
        "profile": resolved["profile_name"],
        **cell,
        **{k: _finite_or_none(v) for k, v in measured.items()},
        "wall_s": time.perf_counter() - start,
        "settings_hash": settings_hash,
        "settings": settings,
        "code": code_version(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    write_json_atomic(path, row)
    log.info("[done] %s %s in %.1f s -> %s", sweep, name, row["wall_s"], path)
    return row


def code_version() -> str:
    """``c2l_rl`` version and git commit of the checkout (``+dirty`` with uncommitted changes).

    Recorded in every row for provenance, not hashed: a library change does not invalidate
    finished cells by itself; re-run into a new ``tag`` (or delete the results) after one.
    """
    import subprocess

    import c2l_rl

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=RECIPES_DIR, capture_output=True,
                                text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=RECIPES_DIR,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit, dirty = "", ""
    return f"c2l_rl {c2l_rl.__version__}" + (f" @ {commit}{'+dirty' if dirty else ''}" if commit else "")


def load_rows(root: Path) -> list[dict]:
    """Every result row (``*.json``) under ``root``, recursively."""
    rows = []
    for path in sorted(Path(root).rglob("*.json")):
        try:
            row = json.loads(path.read_text())
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and "sweep" in row and "settings_hash" in row:
            row["_path"] = str(path)
            rows.append(row)
    return rows
