"""Helpers shared by ``train_expert.py`` and ``evaluate_expert.py`` (not part of the package API)."""
from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from c2l_rl.experts import WEIGHTS_DIR

RECIPES_DIR = Path(__file__).resolve().parent
REPO_DIR = RECIPES_DIR.parent
CONFIG_DIR = RECIPES_DIR / "config" / "expert"

#: Gym id and gym kwargs of each gym benchmark (the same raw float32 observations as ``make_env``).
GYM_SPECS: dict[str, tuple[str, dict[str, Any]]] = {
    "LunarLanderContinuous": ("LunarLander-v3", {"continuous": True}),
    "HalfCheetahBullet": ("HalfCheetahBulletEnv-v0", {}),
    "AntBullet": ("AntBulletEnv-v0", {}),
}


def load_config(env_name: str, overrides: list[str] | None = None) -> DictConfig:
    """``recipes/config/expert/<env>.yaml`` with ``key=value`` dotlist overrides applied."""
    path = CONFIG_DIR / f"{env_name}.yaml"
    if not path.exists():
        valid = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
        raise ValueError(f"No expert config {path}; valid envs are {', '.join(valid)}.")
    cfg = OmegaConf.load(path)
    if overrides:
        bad = [o for o in overrides if "=" not in o]
        if bad:
            raise ValueError(f"Overrides must look like key=value, got {bad}.")
        cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(overrides))
    return cfg


def make_gym_env(env_name: str, *, seed: int, max_steps: int = 1000) -> TransformedEnv:
    """A plain TorchRL ``GymEnv`` of a benchmark (no ``sim_state``): the fast env to train on."""
    from torchrl.envs import GymEnv

    if env_name not in GYM_SPECS:
        raise ValueError(f"Unknown gym benchmark {env_name!r}; valid names are {', '.join(GYM_SPECS)}.")
    gym_id, kwargs = GYM_SPECS[env_name]
    if "Bullet" in gym_id:
        import pybullet_envs_gymnasium  # noqa: F401  (registers the Bullet ids)
    env = TransformedEnv(GymEnv(gym_id, **kwargs), Compose(StepCounter(max_steps), RewardSum()))
    env.set_seed(seed)
    return env


def make_eval_env(env_name: str, *, seed: int, backend: str = "make_env", max_steps: int = 1000) -> EnvBase:
    """The env experts are evaluated on: ``c2l_rl.make_env`` (default) or the plain gym env."""
    if backend == "gym":
        return make_gym_env(env_name, seed=seed, max_steps=max_steps)
    if backend != "make_env":
        raise ValueError(f"backend must be 'make_env' or 'gym', got {backend!r}.")
    from c2l_rl import make_env

    return make_env(env_name, seed=seed, max_steps=max_steps)


def run_episodes(
    env: EnvBase, policy: Callable | None, *, episodes: int, seed: int, max_steps: int = 1000
) -> list[float]:
    """Undiscounted returns of ``episodes`` episodes; episode ``i`` is seeded with ``seed + i``.

    ``policy=None`` acts uniformly at random within the action bounds (seeded by ``seed``).
    Policies run under ``ExplorationType.DETERMINISTIC`` and ``torch.no_grad``.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}.")
    returns = []
    generator_state = torch.random.get_rng_state()
    try:
        for i in range(episodes):
            env.set_seed(seed + i)
            torch.manual_seed(seed + i)  # the random policy draws from torch's global generator
            with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
                td = env.rollout(max_steps, policy, break_when_any_done=True, auto_cast_to_device=False)
            returns.append(float(td["next", "reward"].sum()))
    finally:
        torch.random.set_rng_state(generator_state)
    return returns


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and population standard deviation."""
    n = len(values)
    mean = sum(values) / n
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / n)


def atomic_torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` to a temp file in the same folder, then ``os.replace`` (no torn checkpoints)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; shipped files must be readable by everyone
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_json_save(obj: dict, path: Path) -> None:
    """Writes pretty JSON atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.write("\n")
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def export_expert(env_name: str, best: dict[str, Any], *, weights_dir: Path = WEIGHTS_DIR) -> Path:
    """Writes ``<EnvName>.pt`` (actor MLP ``state_dict``) and ``<EnvName>.json`` from a best-actor record.

    ``best`` holds ``actor_mlp`` (state dict), ``architecture``, ``training`` and ``training_eval``.
    An existing ``J_random`` is kept (it does not depend on the weights); an existing ``J_expert``
    is kept only if its ``weights_sha256`` matches the new weights, else it is dropped until
    ``evaluate_expert.py --write`` measures it again.
    """
    weights_dir = Path(weights_dir)
    weights_path, json_path = weights_dir / f"{env_name}.pt", weights_dir / f"{env_name}.json"
    old = json.loads(json_path.read_text()) if json_path.exists() else {}
    atomic_torch_save(best["actor_mlp"], weights_path)
    sha = hashlib.sha256(weights_path.read_bytes()).hexdigest()
    record = {
        "env_name": env_name,
        "algorithm": "SAC (torchrl.objectives.SACLoss)",
        "policy": "deterministic: tanh(loc) scaled to the action bounds",
        "architecture": best["architecture"],
        "training": best["training"],
        "training_eval": best["training_eval"],
        "weights_sha256": sha,
    }
    if "J_random" in old:
        record["J_random"] = old["J_random"]
    if old.get("J_expert", {}).get("weights_sha256") == sha:
        record["J_expert"] = old["J_expert"]
        if "readme_row" in old:
            record["readme_row"] = old["readme_row"]
    atomic_json_save(record, json_path)
    return weights_path


def command_line() -> str:
    """The command that started this process, relative to the repo (for records)."""
    args = [Path(sys.argv[0]).resolve().relative_to(REPO_DIR).as_posix() if sys.argv[0].endswith(".py") else sys.argv[0]]
    return "python " + " ".join(args + sys.argv[1:])


def td_return(td: TensorDictBase) -> float:
    """Sum of ``("next", "reward")`` of a rollout."""
    return float(td["next", "reward"].sum())
