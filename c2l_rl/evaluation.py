"""``evaluate_policy``: how close a learned policy is to the clean expert, and what it earns.

On seeded episodes, :func:`evaluate_policy` gives a :class:`PolicyEvaluation`: the **action error** against the
clean expert on the states of clean and of confounded expert rollouts (``mse`` per step, Swamy et al.'s
``trajectory_error``), and the **return** ``J`` on the clean env, raw and normalised ``(J - J_random) /
(J_expert - J_random)``. :func:`expert_reference` (an :class:`ExpertReference`) shares the expert's rollouts
between policies.

Design (the exact definitions, where ``J_expert`` and ``J_random`` come from): docs/design.md#evaluation.

Examples:
    >>> from c2l_rl import evaluate_policy, load_expert
    >>> expert = load_expert("Linear")
    >>> evaluate_policy(expert, "Linear", expert=expert, episodes=1, seed=0, max_steps=10).J_normalized
    1.0
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from functools import partial
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from c2l_rl.aggregate import mean_std
from c2l_rl.envs.registry import env_info
from c2l_rl.envs.seeded_episodes import play_episodes
from c2l_rl.experts import expert_record, load_expert
from c2l_rl.validation import check_int, check_seed

__all__ = ["ExpertReference", "PolicyEvaluation", "evaluate_policy", "expert_reference"]


@dataclass(frozen=True)
class PolicyEvaluation:
    """Result of :func:`evaluate_policy` (``as_dict()`` for logging, a readable ``repr``).

    Attributes:
        env_name, episodes, seed, max_steps: the evaluation setting.
        mse_clean: mean over steps of ``|pi(s) - pi_E(s)|^2`` on clean expert rollouts.
        mse_confounded: the same on confounded expert rollouts (``None`` without ``confounding``).
        trajectory_error_clean: mean over trajectories of ``|pi(S) - pi_E(S)|_F`` (clean rollouts).
        trajectory_error_confounded: the same on confounded rollouts (``None`` without ``confounding``).
        J: mean of the policy's undiscounted return over the episodes.
        J_std: population std (``ddof=0``, as in the expert records) of that return.
        J_expert, J_random: the normalisation references.
        J_normalized: ``(J - J_random) / (J_expert - J_random)``.
        reference: ``"expert record"`` or ``"measured"`` (where ``J_expert``/``J_random`` come from).
    """

    env_name: str
    episodes: int
    seed: int
    max_steps: int
    mse_clean: float
    mse_confounded: float | None
    trajectory_error_clean: float
    trajectory_error_confounded: float | None
    J: float
    J_std: float
    J_expert: float
    J_random: float
    J_normalized: float
    reference: str

    def as_dict(self) -> dict[str, Any]:
        """The fields as a plain dict."""
        return asdict(self)

    def __repr__(self) -> str:
        def fmt(x):
            return "n/a" if x is None else f"{x:.4g}"

        return (
            f"PolicyEvaluation({self.env_name}, {self.episodes} episodes from seed {self.seed}, "
            f"max {self.max_steps} steps)\n"
            f"  action MSE vs expert      clean {fmt(self.mse_clean)}   confounded {fmt(self.mse_confounded)}\n"
            f"  trajectory |pi - pi_E|_F  clean {fmt(self.trajectory_error_clean)}   "
            f"confounded {fmt(self.trajectory_error_confounded)}\n"
            f"  return J {self.J:.4g} ± {self.J_std:.3g}   normalised {self.J_normalized:.3f}   "
            f"(J_expert {self.J_expert:.4g}, J_random {self.J_random:.4g}; {self.reference})"
        )


@dataclass(frozen=True, eq=False)
class ExpertReference:
    """The expert's side of :func:`evaluate_policy`, made once by :func:`expert_reference`.

    Its rollouts do not depend on the policy under evaluation, so every policy evaluated on the same
    episodes can share them: a sweep that evaluates several methods on one cell rolls the expert out
    once instead of once per method (two of the three rollouts of an evaluation).

    Attributes:
        env_name, episodes, seed, max_steps, confounding, env_kwargs: the evaluation setting it is for.
        clean_runs, confounded_runs: the expert's seeded episodes (``confounded_runs`` is ``None``
            without ``confounding``).
        clean_targets, confounded_targets: the clean expert's actions on those runs' states.
        J_expert, J_random: the normalisation references; ``source``: where they come from
            (``PolicyEvaluation.reference``).
    """

    env_name: str
    episodes: int
    seed: int
    max_steps: int
    confounding: dict | None
    env_kwargs: dict
    clean_runs: tuple
    confounded_runs: tuple | None
    clean_targets: tuple
    confounded_targets: tuple | None
    J_expert: float
    J_random: float
    source: str

    def check_matches(self, env_name: str, episodes: int, seed: int, max_steps: int, confounding, env_kwargs) -> None:
        """Raises ``ValueError`` unless this reference was made for exactly this evaluation setting."""
        given = dict(env_name=env_name, episodes=episodes, seed=seed, max_steps=max_steps,
                     confounding=None if confounding is None else dict(confounding), env_kwargs=dict(env_kwargs))
        own = {key: getattr(self, key) for key in given}
        wrong = {key: (own[key], value) for key, value in given.items() if own[key] != value}
        if wrong:
            raise ValueError("The expert reference was made for another evaluation setting: "
                             + ", ".join(f"{k} is {a!r} there, {b!r} here" for k, (a, b) in wrong.items()) + ".")


def _check_setting(actor, role, env_name, episodes, seed, max_steps, env_kwargs):
    episodes = check_int("episodes", episodes, minimum=1)
    seed = check_seed(seed, allow_none=False)
    if max_steps is not None:
        max_steps = check_int("max_steps", max_steps, minimum=1)
    if not callable(actor):
        raise ValueError(f"{role} must be a TensorDict actor (callable), got {type(actor).__name__}.")
    info = env_info(env_name)
    return episodes, seed, max_steps or info.max_steps, dict(env_kwargs or {})


def expert_reference(
    env_name: str,
    *,
    expert: Callable[[TensorDictBase], TensorDictBase] | None,
    episodes: int,
    seed: int,
    confounding: Mapping[str, Any] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    max_steps: int | None = None,
    workers: int = 1,
) -> ExpertReference:
    """The expert's rollouts and return references of an evaluation, to share between policies.

    The arguments are those of :func:`evaluate_policy` (``workers`` plays the expert's episodes); pass the result
    as its ``reference=``.

    Examples:
        >>> from c2l_rl import evaluate_policy, expert_reference, load_expert
        >>> expert = load_expert("Linear")
        >>> ref = expert_reference("Linear", expert=expert, episodes=2, seed=0, max_steps=20)
        >>> evaluate_policy(expert, "Linear", expert=expert, episodes=2, seed=0, max_steps=20,
        ...                 reference=ref).J_normalized
        1.0
    """
    if expert is None:
        kwargs = dict(env_kwargs or {})
        expert = load_expert(env_name, **(kwargs if env_name == "Linear" else {}))
    episodes, seed, max_steps, env_kwargs = _check_setting(expert, "expert", env_name, episodes, seed, max_steps,
                                                           env_kwargs)
    play = partial(play_episodes, env_name, episodes=episodes, seed=seed, max_steps=max_steps, env_kwargs=env_kwargs,
                   workers=workers)
    clean_runs = play(expert)
    J_expert, J_random, source = _references(env_name, env_kwargs, max_steps, clean_runs, episodes, seed)
    confounded_runs = confounded_targets = None
    if confounding is not None:
        confounded_runs = play(expert, confounding=dict(confounding))
        confounded_targets = tuple(_act(expert, run) for run in confounded_runs)
    return ExpertReference(
        env_name=env_name, episodes=episodes, seed=seed, max_steps=max_steps,
        confounding=None if confounding is None else dict(confounding), env_kwargs=env_kwargs,
        clean_runs=_slim(clean_runs, expert),
        confounded_runs=None if confounded_runs is None else _slim(confounded_runs, expert),
        clean_targets=tuple(_act(expert, run) for run in clean_runs),
        confounded_targets=confounded_targets, J_expert=J_expert, J_random=J_random, source=source,
    )


def evaluate_policy(
    policy: Callable[[TensorDictBase], TensorDictBase],
    env_name: str,
    *,
    expert: Callable[[TensorDictBase], TensorDictBase] | None,
    episodes: int,
    seed: int,
    confounding: Mapping[str, Any] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    max_steps: int | None = None,
    reference: ExpertReference | None = None,
    progress: bool = False,
    workers: int = 1,
) -> PolicyEvaluation:
    """Action error against the clean expert and normalised return of a policy.

    Args:
        policy: TensorDict actor (``"observation"`` → ``"action"``); run deterministically.
        env_name: one of :data:`c2l_rl.ENV_NAMES`.

    Keyword Args:
        expert: the clean expert actor; ``None`` loads it (:func:`c2l_rl.load_expert`).
        episodes: number of seeded episodes ``>= 1`` (for each of the rollouts).
        seed: episode ``i`` is seeded with ``seed + i``.
        confounding: :class:`~c2l_rl.ConfoundingNoise` keyword arguments (``duration``,
            ``distribution``, ``scale``, ...) of the confounded expert rollouts; ``None`` skips them.
        env_kwargs: passed to :func:`c2l_rl.make_env` (e.g. ``state_dim`` for ``Linear``).
        max_steps: episode length limit (default: the env's own).
        reference: the expert's rollouts from :func:`expert_reference` with the same arguments,
            shared between policies (the numbers are the same as without it); ``None`` makes them.
        progress: show a tqdm bar of the policy's evaluation steps (the numbers do not change).
        workers: batches of episodes played at once, one process each
            (:func:`c2l_rl.envs.seeded_episodes.play_episodes`): the same episodes on more cores.

    Returns:
        a :class:`PolicyEvaluation`.

    Raises:
        ValueError: for ``episodes < 1``, a negative seed, an unknown env, a policy that does not
            write an action of the expert's shape, or a ``reference`` made for another setting.

    Examples:
        >>> from c2l_rl import evaluate_policy, load_expert
        >>> expert = load_expert("Linear")
        >>> result = evaluate_policy(expert, "Linear", expert=expert, episodes=2, seed=0, max_steps=20,
        ...                          confounding=dict(duration=3, scale=0.1))
        >>> result.mse_clean, result.mse_confounded, result.J_normalized
        (0.0, 0.0, 1.0)
    """
    episodes, seed, max_steps, env_kwargs = _check_setting(policy, "policy", env_name, episodes, seed, max_steps,
                                                           env_kwargs)
    if reference is None:
        reference = expert_reference(env_name, expert=expert, episodes=episodes, seed=seed, confounding=confounding,
                                     env_kwargs=env_kwargs, max_steps=max_steps, workers=workers)
    elif not isinstance(reference, ExpertReference):
        raise ValueError(f"reference must be an ExpertReference (c2l_rl.expert_reference), got "
                         f"{type(reference).__name__}.")
    else:
        reference.check_matches(env_name, episodes, seed, max_steps, confounding, env_kwargs)
    # also checks the policy's output
    mse_clean, traj_clean = _action_errors(policy, reference.clean_targets, reference.clean_runs)
    policy_runs = play_episodes(env_name, policy, episodes=episodes, seed=seed, max_steps=max_steps,
                                env_kwargs=env_kwargs, workers=workers, progress="evaluation" if progress else None)
    mse_conf = traj_conf = None
    if reference.confounded_runs is not None:
        mse_conf, traj_conf = _action_errors(policy, reference.confounded_targets, reference.confounded_runs)

    J, J_std = mean_std([float(run["next", "reward"].sum()) for run in policy_runs], ddof=0)
    J_expert, J_random = reference.J_expert, reference.J_random
    span = J_expert - J_random
    J_normalized = (J - J_random) / span if span != 0 else math.nan
    return PolicyEvaluation(
        env_name=env_name, episodes=episodes, seed=seed, max_steps=max_steps,
        mse_clean=mse_clean, mse_confounded=mse_conf,
        trajectory_error_clean=traj_clean, trajectory_error_confounded=traj_conf,
        J=J, J_std=J_std, J_expert=J_expert, J_random=J_random, J_normalized=J_normalized,
        reference=reference.source,
    )


#: The entries of a run that the action errors read (a history policy needs the episode structure).
_RUN_KEYS = ("observation", "step_count", ("next", "done"), ("next", "reward"))


def _extra_keys(actor, run: TensorDictBase) -> list:
    """Root entries of ``run`` that ``actor`` declares besides ``"observation"`` (DML-IL's expert also reads the
    ``"observed_confounder"`` its env hands out; the imitators never do)."""
    keys = [k for k in getattr(actor, "in_keys", []) if isinstance(k, str) and k != "observation"]
    return [k for k in keys if k in run.keys()]


def _slim(runs, actor=None) -> tuple:
    """The runs with only :data:`_RUN_KEYS` and what ``actor`` reads (simulator states and the rest dropped): a
    kept reference stays small."""
    return tuple(run.select(*_RUN_KEYS, *_extra_keys(actor, run), strict=False) for run in runs)


def _act(actor, run: TensorDictBase) -> torch.Tensor:
    """The expert's actions on a run's states (``"observation"`` and whatever else it reads)."""
    td = run.select("observation", *_extra_keys(actor, run)).clone(False)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        return actor(td).get("action")


def _act_on_run(actor, run: TensorDictBase) -> torch.Tensor:
    """The actor's actions along one recorded run, given the run's episode structure.

    A history policy (:class:`c2l_rl.HistoryPolicy`) reads ``step_count`` / ``("next", "done")``
    to cut its windows at episode starts; a plain actor reads only ``"observation"``.
    """
    td = run.select("observation", "step_count", ("next", "done"), *_extra_keys(actor, run), strict=False).clone(False)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        return actor(td).get("action")


def _action_errors(policy, targets, runs) -> tuple[float, float]:
    """Step-mean squared error and trajectory Frobenius error of ``policy`` against the expert's ``targets``."""
    sq_sum, steps, frobenius = 0.0, 0, []
    for run, target in zip(runs, targets):
        obs = run["observation"]
        pred = _act_on_run(policy, run)
        if pred is None or pred.shape != target.shape:
            raise ValueError(
                f"The policy must write an 'action' of shape {tuple(target.shape)} (the expert's) "
                f"for observations {tuple(obs.shape)}, got {None if pred is None else tuple(pred.shape)}."
            )
        sq = (pred.double() - target.double()).pow(2).sum()
        sq_sum += float(sq)
        steps += obs.shape[0]
        frobenius.append(math.sqrt(float(sq)))
    return sq_sum / steps, sum(frobenius) / len(frobenius)


def _references(env_name, env_kwargs, max_steps, expert_runs, episodes, seed) -> tuple[float, float, str]:
    """``J_expert``, ``J_random``: from the expert record when it applies, else measured."""
    if not env_kwargs:
        try:
            record = expert_record(env_name)
        except (ValueError, FileNotFoundError):
            record = None
        if record is not None and "J_expert" in record and "J_random" in record:
            rec_steps = record["J_expert"].get("max_steps")
            if rec_steps in (None, max_steps):
                return float(record["J_expert"]["mean"]), float(record["J_random"]["mean"]), "expert record"
    J_expert = sum(float(run["next", "reward"].sum()) for run in expert_runs) / len(expert_runs)
    random_runs = play_episodes(env_name, None, episodes=episodes, seed=seed, max_steps=max_steps,
                                env_kwargs=env_kwargs)
    J_random = sum(float(run["next", "reward"].sum()) for run in random_runs) / len(random_runs)
    return J_expert, J_random, "measured"
