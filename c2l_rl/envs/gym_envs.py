"""Gymnasium benchmark envs (LunarLander, PyBullet locomotion) with an exact, restorable ``sim_state``.

:class:`SimStateGymEnv` is a TorchRL :class:`~torchrl.envs.GymWrapper` around an
*unwrapped* gymnasium env (no ``TimeLimit``: :func:`c2l_rl.make_env` truncates with a
``StepCounter``). At reset and after every step it writes ``"sim_state"``: a flat
float64 vector holding the whole simulator state *before* the next action, i.e.
everything the next step depends on. ``env.reset(td, set_state=True)`` with a
``"sim_state"`` entry puts the simulator back into that state and returns the matching
observation (TorchRL's deterministic reset), so restoring a recorded state and stepping
with the recorded (executed) action reproduces the recorded next observation.

Layout of ``sim_state``: ``[backend fields..., episode_seed, step]``. Randomness inside
a step (LunarLander's engine dispersion) is drawn from a generator keyed by the last two
entries; overwrite them to draw fresh randomness from a restored state (resampling).
``env.sim_state_fields`` names every entry.

Backends (one per simulator) read and write the state of the unwrapped gym env:

* :class:`LunarLanderState` (Box2D): lander and both legs (pose, velocities), terrain
  (rebuilt from the episode's reset seed), leg-contact flags, ``game_over``,
  ``prev_shaping``, the solver's warm-start caches (contact impulses per manifold point
  and the leg joints' accumulated impulses), the sleep timers, and the contact list (pair,
  touching status, order). Box2D's warm starting decides the landing dynamics (with it
  switched off every heuristic landing crashes), so the caches are part of the state:
  contact impulses through pybox2d's manifold API, joint impulses and sleep timers (not
  exposed by pybox2d) at memory offsets that are located and verified once per process.
  The contact list lets a restore replay the Begin/EndContact events that set
  gymnasium's per-leg contact flags in the original world. Measured: restore + replay
  reproduces the next observation to <= 6e-7 over 5000 steps of noisy heuristic landings
  (leg contact, edge crossings and rest terminations included), states restored in random
  order. If the offsets cannot be verified, a warning says so and restores lose the joint
  caches (deviations up to ~0.25 in the angular velocity at touch-down).
* :class:`BulletState` (PyBullet ``WalkerBaseBulletEnv``: HalfCheetah, Ant, ...): base
  pose and velocity, every joint's position and velocity, and the Python-side caches the
  next step reads (``feet_contact``, ``initial_z``, ``potential``) plus the last
  observation. PyBullet's cached link poses lag the joint state by a sub-step, so the
  env's own observation cannot be recomputed from the joint state (``calc_state()``
  after a reset of the joints differs by up to ~2e-2 for HalfCheetah's torso); the
  recorded observation is therefore stored and returned on restore. PyBullet also keeps
  persistent contact manifolds (cached contact points with warm-start impulses) across
  resets of the joints, which made a restored step depend on whatever was simulated
  before (up to 3e-2 on HalfCheetah when restoring states in random order). A restore
  therefore empties them first, and with ``canonical_steps=True`` (default) every normal
  step does the same, so that a step is a pure function of ``sim_state`` and the action.
  This drops the accumulated contact points at env-step boundaries (the four physics
  sub-steps of a step keep theirs): measured against the stock env, about 1% of
  HalfCheetah steps change by up to ~6e-3 and 1 Ant step in 300 by ~3e-4. Self-collision
  manifolds are not emptied (none occurred in 5000 random-policy steps). Measured:
  restore + replay reproduces the next observation to <= 1e-17 in random restore order.
"""
from __future__ import annotations

import abc
import ctypes
import warnings
from functools import lru_cache

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import GymWrapper

__all__ = [
    "BulletState",
    "LunarLanderState",
    "SimStateBackend",
    "SimStateGymEnv",
    "make_bullet",
    "make_lunar_lander",
]

#: Extra entries at the end of every ``sim_state`` (episode seed, step index).
RNG_FIELDS = 2

#: Gym ids :func:`make_bullet` has been tested on (any ``WalkerBaseBulletEnv`` works).
BULLET_IDS = ("HalfCheetahBulletEnv-v0", "AntBulletEnv-v0")

_MAX_SEED = 2**31 - 1


class SimStateBackend(abc.ABC):
    """Reads and writes the complete state of one unwrapped gymnasium env.

    Subclasses define :attr:`fields` (names of the flat state vector) and implement
    :meth:`read`, :meth:`write` and optionally :meth:`before_step`.
    """

    def __init__(self, env):
        self.env = env
        self.fields: tuple[str, ...] = ()

    @property
    def dim(self) -> int:
        """Length of the backend's part of ``sim_state``."""
        return len(self.fields)

    def reset(self, seed: int) -> np.ndarray:
        """Starts a fresh episode from ``seed``; returns the first observation."""
        obs, _ = self.env.reset(seed=int(seed))
        return obs

    def before_step(self, episode_seed: int, step: int) -> None:
        """Called right before every ``env.step`` (re-keys in-step randomness, ...)."""

    @abc.abstractmethod
    def read(self, observation: np.ndarray) -> np.ndarray:
        """The current state as a float64 vector of length :attr:`dim`."""

    @abc.abstractmethod
    def write(self, state: np.ndarray) -> np.ndarray:
        """Puts the simulator into ``state``; returns the observation of that state."""


# --------------------------------------------------------------------------- Box2D
class _Box2DLayout:
    """Byte offsets of Box2D fields that pybox2d does not expose, located and verified at runtime.

    ``b2RevoluteJoint::m_impulse`` (3 floats) and ``m_motorImpulse`` follow the two local
    anchors; ``b2Body::m_sleepTime`` follows linear/angular damping and gravity scale.
    Both are found by searching a probe object for distinctive values, then verified:
    written joint impulses must read back through ``GetReactionForce/Torque`` and
    ``GetMotorTorque``, and a written sleep time must make a resting body fall asleep.
    """

    _JOINT_SCAN = 46  # floats; the anchors sit well inside sizeof(b2RevoluteJoint)
    _BODY_SCAN = 43

    def __init__(self, joint_offset: int, sleep_offset: int):
        self.joint_offset = joint_offset
        self.sleep_offset = sleep_offset

    @staticmethod
    def _floats(obj, count: int, offset: int = 0):
        return (ctypes.c_float * count).from_address(int(obj.this) + offset)

    @classmethod
    def _find(cls, obj, pattern, scan: int) -> int:
        raw = np.frombuffer(cls._floats(obj, scan), dtype=np.float32)
        pattern = np.asarray(pattern, dtype=np.float32)
        hits = [
            i for i in range(scan - len(pattern) + 1) if np.array_equal(raw[i : i + len(pattern)], pattern)
        ]
        if len(hits) != 1:
            raise RuntimeError(f"pattern found {len(hits)} times")
        return 4 * (hits[0] + len(pattern))

    @classmethod
    def locate(cls) -> _Box2DLayout:
        import Box2D

        world = Box2D.b2World(gravity=(0, 0))
        a = world.CreateDynamicBody(position=(0, 0))
        a.CreatePolygonFixture(box=(0.5, 0.5), density=1.0)
        b = world.CreateDynamicBody(position=(2, 0))
        b.CreatePolygonFixture(box=(0.5, 0.5), density=1.0)
        joint = world.CreateRevoluteJoint(
            bodyA=a, bodyB=b, localAnchorA=(0.25, 0.5), localAnchorB=(-0.75, 0.125),
            enableMotor=True, maxMotorTorque=3.5, motorSpeed=1.25,
        )
        joint_offset = cls._find(joint, [0.25, 0.5, -0.75, 0.125], cls._JOINT_SCAN)
        cls._floats(joint, 4, joint_offset)[:] = [1.5, -2.5, 3.25, -4.75]
        force, torque, motor = joint.GetReactionForce(1.0), joint.GetReactionTorque(1.0), joint.GetMotorTorque(1.0)
        if (force.x, force.y, torque, motor) != (1.5, -2.5, 3.25, -4.75):
            raise RuntimeError("joint impulses did not read back")
        cls._floats(joint, 4, joint_offset)[:] = [0.0, 0.0, 0.0, 0.0]

        sleepy = world.CreateDynamicBody(position=(10, 0), linearDamping=0.375, angularDamping=0.625)
        sleepy.CreatePolygonFixture(box=(0.5, 0.5), density=1.0)
        sleepy.gravityScale = 0.875
        control = world.CreateDynamicBody(position=(20, 0))
        control.CreatePolygonFixture(box=(0.5, 0.5), density=1.0)
        sleep_offset = cls._find(sleepy, [0.375, 0.625, 0.875], cls._BODY_SCAN)
        cls._floats(sleepy, 1, sleep_offset)[0] = 0.49
        world.Step(1.0 / 50.0, 8, 3)
        if sleepy.awake or not control.awake:
            raise RuntimeError("sleep time did not take effect")
        return cls(joint_offset, sleep_offset)

    def read_joint(self, joint) -> list[float]:
        return list(self._floats(joint, 4, self.joint_offset))

    def write_joint(self, joint, values) -> None:
        self._floats(joint, 4, self.joint_offset)[:] = [float(v) for v in values]

    def read_sleep(self, body) -> float:
        return float(self._floats(body, 1, self.sleep_offset)[0])

    def write_sleep(self, body, value: float) -> None:
        self._floats(body, 1, self.sleep_offset)[0] = float(value)


@lru_cache(maxsize=1)
def _box2d_layout() -> _Box2DLayout | None:
    try:
        return _Box2DLayout.locate()
    except Exception as err:  # a different Box2D build: fall back to approximate restores
        warnings.warn(
            f"Could not locate Box2D's joint impulses / sleep timers ({err}); LunarLander restores "
            "will not reproduce the solver's warm start exactly (deviations up to ~0.25 at touch-down).",
            RuntimeWarning,
            stacklevel=2,
        )
        return None


class LunarLanderState(SimStateBackend):
    """Exact state of gymnasium's ``LunarLander-v3`` (Box2D), see the module docstring.

    Args:
        env: the unwrapped ``LunarLander`` env (``continuous=True``, no wind).

    Examples:
        >>> import gymnasium as gym
        >>> backend = LunarLanderState(gym.make("LunarLander-v3", continuous=True).unwrapped)
        >>> obs = backend.reset(seed=3)
        >>> state = backend.read(obs)
        >>> bool((backend.write(state) == obs).all())
        True
    """

    #: Contacts recorded per state (lander and legs against the terrain edges near them).
    MAX_CONTACTS = 8
    _BODIES = ("lander", "leg0", "leg1")
    _CONTACT_FIELDS = ("body", "edge", "points", "key0", "normal0", "tangent0", "key1", "normal1", "tangent1")

    def __init__(self, env):
        super().__init__(env)
        if not getattr(env, "continuous", False):
            raise ValueError("LunarLanderState needs the continuous LunarLander (continuous=True).")
        if getattr(env, "enable_wind", False):
            raise ValueError(
                "LunarLanderState does not support enable_wind=True (the wind phase is not part of "
                "the recorded state); build the env with enable_wind=False."
            )
        from gymnasium.envs.box2d import lunar_lander as ll

        self._ll = ll
        self._layout = _box2d_layout()
        self._terrain_seed = 0
        self._warned_contacts = False
        self._maps_of = None
        fields = [f"{b}_{q}" for b in self._BODIES for q in ("x", "y", "angle", "vx", "vy", "omega")]
        fields += ["leg0_contact", "leg1_contact", "game_over", "prev_shaping", "awake"]
        fields += [f"leg{i}_joint_{q}" for i in range(2) for q in ("impulse_x", "impulse_y", "impulse_limit", "impulse_motor")]
        fields += [f"{b}_sleep_time" for b in self._BODIES]
        fields += [f"contact{k}_{q}" for k in range(self.MAX_CONTACTS) for q in self._CONTACT_FIELDS]
        fields += ["terrain_seed"]
        self.fields = tuple(fields)
        self._flags_at = fields.index("leg0_contact")  # leg0, leg1, game_over, prev_shaping, awake
        self._joint_at = fields.index("leg0_joint_impulse_x")
        self._sleep_at = fields.index("lander_sleep_time")
        self._contacts_at = fields.index("contact0_body")

    @property
    def exact(self) -> bool:
        """Whether restores include the solver caches pybox2d does not expose."""
        return self._layout is not None

    def reset(self, seed: int) -> np.ndarray:
        self._terrain_seed = int(seed)
        return super().reset(seed)

    def before_step(self, episode_seed: int, step: int) -> None:
        # gymnasium draws the engine dispersion from env.np_random at every step.
        self.env.np_random = np.random.default_rng([int(episode_seed), int(step)])

    def _bodies(self):
        return (self.env.lander, *self.env.legs)

    def _contacts(self):
        """``(contact, body index, terrain edge index)`` in the world's contact-list order.

        ``world.contacts`` is reversed by pybox2d; ``contacts_gen`` walks the list in the
        order Box2D's ``Collide()`` updates it, which is the order of the contact events.
        """
        moon = self.env.moon
        if self._maps_of is not moon:  # a new world (reset or restore): rebuild the pointer maps
            self._bodies_at = {int(b.this): i for i, b in enumerate(self._bodies())}
            self._edges_at = {int(f.this): i for i, f in enumerate(moon.fixtures)}
            self._maps_of = moon
        bodies, edges = self._bodies_at, self._edges_at
        for contact in self.env.world.contacts_gen:
            fa, fb = contact.fixtureA, contact.fixtureB
            if int(fa.this) in edges:
                yield contact, bodies[int(fb.body.this)], edges[int(fa.this)]
            else:
                yield contact, bodies[int(fa.body.this)], edges[int(fb.this)]

    def read(self, observation: np.ndarray) -> np.ndarray:
        env = self.env
        out = []
        for b in self._bodies():
            (x, y), (vx, vy) = b.position, b.linearVelocity
            out += [x, y, b.angle, vx, vy, b.angularVelocity]
        out += [float(env.legs[0].ground_contact), float(env.legs[1].ground_contact), float(env.game_over)]
        out += [float(env.prev_shaping), float(env.lander.awake)]
        if self._layout is not None:
            out += self._layout.read_joint(env.legs[0].joint) + self._layout.read_joint(env.legs[1].joint)
            out += [self._layout.read_sleep(b) for b in self._bodies()]
        else:
            out += [0.0] * 11
        slots = np.zeros((self.MAX_CONTACTS, len(self._CONTACT_FIELDS)))
        slots[:, 0] = -1.0
        for k, (contact, body, edge) in enumerate(self._contacts()):
            if k >= self.MAX_CONTACTS:
                if not self._warned_contacts:
                    warnings.warn(
                        f"More than {self.MAX_CONTACTS} Box2D contacts: the rest are not recorded and "
                        "restores from this state are approximate.",
                        RuntimeWarning,
                    )
                    self._warned_contacts = True
                break
            manifold = contact.manifold
            slots[k, :3] = body, edge, manifold.pointCount
            for j, point in enumerate(manifold.points[: manifold.pointCount]):
                slots[k, 3 + 3 * j : 6 + 3 * j] = point.id.key, point.normalImpulse, point.tangentImpulse
        out += slots.ravel().tolist()
        out.append(float(self._terrain_seed))
        return np.asarray(out, dtype=np.float64)

    def observation_of(self, state: np.ndarray) -> np.ndarray:
        """The observation of ``state``, with gymnasium's own formula (bit-identical)."""
        ll = self._ll
        x, y, angle, vx, vy, omega = (float(v) for v in state[:6])
        half_w, half_h = ll.VIEWPORT_W / ll.SCALE / 2, ll.VIEWPORT_H / ll.SCALE / 2
        return np.array(
            [
                (x - half_w) / half_w,
                (y - (self.env.helipad_y + ll.LEG_DOWN / ll.SCALE)) / half_h,
                vx * half_w / ll.FPS,
                vy * half_h / ll.FPS,
                angle,
                20.0 * omega / ll.FPS,
                1.0 if state[self._flags_at] else 0.0,
                1.0 if state[self._flags_at + 1] else 0.0,
            ],
            dtype=np.float32,
        )

    def write(self, state: np.ndarray) -> np.ndarray:
        env = self.env
        self._terrain_seed = int(state[-1])
        env.reset(seed=self._terrain_seed)  # fresh world with this episode's terrain and helipad
        bodies = self._bodies()
        for i, b in enumerate(bodies):
            x, y, angle, vx, vy, omega = (float(v) for v in state[6 * i : 6 * i + 6])
            b.transform = ((x, y), angle)
            b.linearVelocity = (vx, vy)
            b.angularVelocity = omega
        f = self._flags_at
        env.prev_shaping = float(state[f + 3])
        env.world.Step(0.0, 6 * 30, 2 * 30)  # creates the contacts of the restored pose; no time passes
        width = len(self._CONTACT_FIELDS)
        slots = state[self._contacts_at : self._contacts_at + width * self.MAX_CONTACTS].reshape(-1, width)
        recorded = [((int(s[0]), int(s[1])), s) for s in slots if s[0] >= 0]
        touching_now = set()
        stored = dict(recorded)
        for contact, body, edge in self._contacts():
            manifold = contact.manifold
            if manifold.pointCount == 0:
                continue
            touching_now.add((body, edge))
            slot = stored.get((body, edge))
            if slot is None:
                continue
            # Warm-start impulses carry over by contact-feature key, as in b2Contact::Update.
            for point in manifold.points[: manifold.pointCount]:
                for j in range(int(slot[2])):
                    if slot[3 + 3 * j] == point.id.key:
                        point.normalImpulse, point.tangentImpulse = float(slot[4 + 3 * j]), float(slot[5 + 3 * j])
        # gymnasium's contact listener keeps one flag per leg, set by Begin/EndContact
        # events (so a leg sliding from one terrain edge to the next can read "no contact").
        # The original world's next Collide() fires an event for every recorded contact whose
        # touching status changes at the restored pose, in contact-list order; the fresh
        # world's contacts are already up to date (its events fired in the zero step), so
        # replay those events on the recorded flags instead.
        flags = [bool(state[f]), bool(state[f + 1])]
        game_over = bool(state[f + 2])
        for (body, edge), slot in recorded:
            was, now = slot[2] > 0, (body, edge) in touching_now
            if was == now:
                continue
            if body == 0:
                game_over = game_over or now
            else:
                flags[body - 1] = now
        env.legs[0].ground_contact, env.legs[1].ground_contact = flags
        env.game_over = game_over
        if not state[f + 4]:
            for b in bodies:
                b.awake = False
        if self._layout is not None:
            j = self._joint_at
            self._layout.write_joint(env.legs[0].joint, state[j : j + 4])
            self._layout.write_joint(env.legs[1].joint, state[j + 4 : j + 8])
            for b, t in zip(bodies, state[self._sleep_at : self._sleep_at + 3]):
                self._layout.write_sleep(b, t)
        return self.observation_of(state)


# ------------------------------------------------------------------------ PyBullet
class BulletState(SimStateBackend):
    """Exact state of a PyBullet ``WalkerBaseBulletEnv`` (HalfCheetah, Ant, ...), see the module docstring.

    Args:
        env: the unwrapped PyBullet env, reset at least once.

    Keyword Args:
        canonical_steps: write the state back through the restore path before every step,
            so that a step depends on ``sim_state`` and the action only. Defaults to True.

    Examples:
        >>> import gymnasium as gym, pybullet_envs_gymnasium
        >>> env = gym.make("HalfCheetahBulletEnv-v0").unwrapped
        >>> _ = env.reset(seed=0)
        >>> backend = BulletState(env)
        >>> obs = backend.reset(seed=1)
        >>> bool((backend.write(backend.read(obs)) == obs).all())
        True
    """

    _AWAY = 1000.0  # metres the robot is moved up to drop its cached contacts

    def __init__(self, env, *, canonical_steps: bool = True):
        super().__init__(env)
        from pybullet_envs_gymnasium.gym_locomotion_envs import WalkerBaseBulletEnv

        if not isinstance(env, WalkerBaseBulletEnv):
            raise ValueError(f"BulletState supports PyBullet WalkerBaseBulletEnv envs, got {type(env).__name__}.")
        if getattr(env, "_p", None) is None:
            raise ValueError("Reset the PyBullet env once before building BulletState (the robot loads lazily).")
        if env.scene.multiplayer:
            raise ValueError("BulletState does not support multiplayer scenes.")
        import pybullet

        self.canonical_steps = bool(canonical_steps)
        p = env._p
        self._bodies = tuple(int(b) for b in env.robot.objects)
        self._joints = []
        fields = []
        for b in self._bodies:
            fields += [f"body{b}_{q}" for q in ("x", "y", "z", "qx", "qy", "qz", "qw", "vx", "vy", "vz", "wx", "wy", "wz")]
            joints = []
            for j in range(p.getNumJoints(b)):
                info = p.getJointInfo(b, j)
                if info[2] == pybullet.JOINT_FIXED:
                    continue
                if info[2] not in (pybullet.JOINT_REVOLUTE, pybullet.JOINT_PRISMATIC):
                    raise ValueError(f"Joint {info[1]!r} has type {info[2]}: only 1-dof joints are supported.")
                joints.append(j)
            self._joints.append(joints)
            names = [p.getJointInfo(b, j)[1].decode() for j in joints]
            fields += [f"{n}_pos" for n in names] + [f"{n}_vel" for n in names]
        fields += [f"feet_contact_{f}" for f in env.robot.foot_list]
        fields += ["initial_z", "potential"]
        obs_dim = int(np.prod(env.observation_space.shape))
        fields += [f"observation_{i}" for i in range(obs_dim)]
        self.fields = tuple(fields)
        self._obs_dim = obs_dim

    def _read_physics(self) -> list[float]:
        p = self.env._p
        out = []
        for b, joints in zip(self._bodies, self._joints):
            pos, orn = p.getBasePositionAndOrientation(b)
            lin, ang = p.getBaseVelocity(b)
            out += [*pos, *orn, *lin, *ang]
            states = p.getJointStates(b, joints) if joints else []
            out += [s[0] for s in states] + [s[1] for s in states]
        return out

    def _write_physics(self, state: np.ndarray) -> int:
        p = self.env._p
        i = 0
        for b, joints in zip(self._bodies, self._joints):
            p.resetBasePositionAndOrientation(b, state[i : i + 3].tolist(), state[i + 3 : i + 7].tolist())
            p.resetBaseVelocity(b, state[i + 7 : i + 10].tolist(), state[i + 10 : i + 13].tolist())
            i += 13
            n = len(joints)
            if n:
                p.resetJointStatesMultiDof(
                    b, joints,
                    targetValues=[[v] for v in state[i : i + n].tolist()],
                    targetVelocities=[[v] for v in state[i + n : i + 2 * n].tolist()],
                )
            i += 2 * n
        return i

    def _flush_contacts(self, state: np.ndarray) -> None:
        """Empties PyBullet's persistent contact manifolds of the robot against the ground.

        The manifolds keep contact points (and their warm-start impulses) across resets of
        the joints, so a restored step would depend on the state simulated before. Moving
        the robot far up and running collision detection drops every cached point beyond
        the contact-breaking distance; the caller then writes the wanted state.
        """
        p = self.env._p
        i = 0
        for b, joints in zip(self._bodies, self._joints):
            away = state[i : i + 3].tolist()
            away[2] += self._AWAY
            p.resetBasePositionAndOrientation(b, away, state[i + 3 : i + 7].tolist())
            i += 13 + 2 * len(joints)
        p.performCollisionDetection()

    def before_step(self, episode_seed: int, step: int) -> None:
        if self.canonical_steps:
            physics = np.asarray(self._read_physics())
            self._flush_contacts(physics)
            self._write_physics(physics)

    def read(self, observation: np.ndarray) -> np.ndarray:
        robot = self.env.robot
        out = self._read_physics()
        out += [float(v) for v in robot.feet_contact]
        out += [float(robot.initial_z), float(self.env.potential)]
        out += np.asarray(observation, dtype=np.float64).reshape(-1).tolist()
        return np.asarray(out, dtype=np.float64)

    def write(self, state: np.ndarray) -> np.ndarray:
        robot = self.env.robot
        self._flush_contacts(state)
        i = self._write_physics(state)
        n_feet = len(robot.foot_list)
        robot.feet_contact[:] = state[i : i + n_feet]
        robot.initial_z = float(state[i + n_feet])
        robot.calc_state()  # refreshes the robot's cached pose/speeds (body_xyz, joint_speeds, ...)
        self.env.potential = float(state[i + n_feet + 1])
        return state[i + n_feet + 2 : i + n_feet + 2 + self._obs_dim].astype(np.float32)


# ---------------------------------------------------------------------- TorchRL env
class SimStateGymEnv(GymWrapper):
    """TorchRL wrapper of an unwrapped gymnasium env that records and restores ``"sim_state"``.

    Args:
        env: an *unwrapped* gymnasium env (its ``TimeLimit`` would not be restored).
        backend: a :class:`SimStateBackend` built on ``env``.

    Keyword Args:
        seed: seed of the episode generator (reset seeds, hence terrain, initial pose and
            in-step randomness). Default: drawn from torch's global generator.
        **kwargs: passed to :class:`~torchrl.envs.GymWrapper` (``device``, ...).

    Examples:
        >>> env = make_lunar_lander(seed=0)
        >>> td = env.rollout(5)
        >>> td["observation"].dtype, td["sim_state"].dtype
        (torch.float32, torch.float64)
        >>> back = env.reset(td[2].select("sim_state"), set_state=True)
        >>> bool((back["observation"] == td[2]["observation"]).all())
        True
    """

    _supports_set_state = True

    def __init__(self, env, backend: SimStateBackend, *, seed: int | None = None, **kwargs):
        if kwargs.get("frame_skip", 1) != 1:
            raise ValueError("SimStateGymEnv records one state per simulator step: frame_skip must be 1.")
        self._backend = backend
        self._episode_seed = 0
        self._step_index = 0
        super().__init__(env=env, **kwargs)
        self._last_obs = None
        self._last_sim = None
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.set_seed(seed)

    # ------------------------------------------------------------------ specs
    @property
    def backend(self) -> SimStateBackend:
        """The simulator backend that reads and writes the state."""
        return self._backend

    @property
    def sim_state_fields(self) -> tuple[str, ...]:
        """Name of every entry of ``sim_state`` (the last two: episode seed and step)."""
        return (*self._backend.fields, "episode_seed", "step")

    def _make_specs(self, env, batch_size=None) -> None:
        super()._make_specs(env, batch_size=batch_size)
        dim = self._backend.dim + RNG_FIELDS
        sim = Unbounded(shape=(*self.batch_size, dim), dtype=torch.float64, device=self.device)
        self.observation_spec["sim_state"] = sim
        self.state_spec = Composite(sim_state=sim.clone(), shape=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self._seed_rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ state
    def _sim_state(self, observation: np.ndarray) -> torch.Tensor:
        state = self._backend.read(observation)
        rng_part = np.array([self._episode_seed, self._step_index], dtype=np.float64)
        return torch.as_tensor(np.concatenate([state, rng_part]), device=self.device)

    def _output(self, observation: np.ndarray, sim_state: torch.Tensor) -> TensorDict:
        out = TensorDict(self.read_obs(observation), batch_size=self.batch_size, device=self.device)
        out.set("sim_state", sim_state)
        self._last_obs, self._last_sim = out["observation"], sim_state
        return out

    def _validated_state(self, sim_state: torch.Tensor) -> np.ndarray:
        dim = self._backend.dim + RNG_FIELDS
        if not torch.is_floating_point(sim_state) or sim_state.shape != (dim,):
            raise ValueError(
                f"sim_state must be a float tensor of shape ({dim},) for this env, got "
                f"{tuple(sim_state.shape)} ({sim_state.dtype}); pass a state recorded by this env."
            )
        state = sim_state.detach().cpu().to(torch.float64).numpy()
        if not np.isfinite(state).all():
            raise ValueError("sim_state contains NaN or inf entries; pass a state recorded by this env.")
        seed, step = state[-2:]
        if seed != round(seed) or step != round(step) or seed < 0 or step < 0 or seed > 2**53:
            raise ValueError(
                f"The last two sim_state entries (episode seed, step) must be non-negative integers, "
                f"got {seed}, {step}."
            )
        return state

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        set_state = kwargs.pop("set_state", False)
        if tensordict is not None and "_reset" in tensordict.keys() and not tensordict["_reset"].any():
            if self._last_obs is not None:  # partial reset that skips this env: keep its state
                out = TensorDict(observation=self._last_obs, sim_state=self._last_sim, batch_size=self.batch_size)
                return out.to(self.device) if self.device is not None else out
        if set_state:
            if tensordict is None or "sim_state" not in tensordict.keys():
                raise ValueError(
                    "reset(..., set_state=True) needs a tensordict with a 'sim_state' entry "
                    "(see c2l_rl.restore_sim_state)."
                )
            state = self._validated_state(tensordict["sim_state"])
            self._episode_seed, self._step_index = int(state[-2]), int(state[-1])
            observation = self._backend.write(state[:-RNG_FIELDS])
            return self._output(observation, torch.as_tensor(state, device=self.device))
        self._episode_seed = int(self._seed_rng.integers(0, _MAX_SEED))
        self._step_index = 0
        observation = self._backend.reset(self._episode_seed)
        return self._output(observation, self._sim_state(observation))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._backend.before_step(self._episode_seed, self._step_index)
        out = super()._step(tensordict)
        self._step_index += 1
        observation = out["observation"]
        sim_state = self._sim_state(observation.cpu().numpy())
        out.set("sim_state", sim_state)
        self._last_obs, self._last_sim = observation, sim_state
        return out


# ----------------------------------------------------------------------- factories
def make_lunar_lander(*, seed: int | None = None, **gym_kwargs) -> SimStateGymEnv:
    """Gymnasium's ``LunarLander-v3`` with continuous actions, as a TorchRL env with ``sim_state``.

    Keyword Args:
        seed: seed of the episode generator.
        **gym_kwargs: passed to ``gymnasium.make`` (e.g. ``gravity``); ``continuous`` is
            always True and ``enable_wind`` is not supported.

    Examples:
        >>> env = make_lunar_lander(seed=0)
        >>> env.observation_spec["observation"].shape, env.action_spec.shape
        (torch.Size([8]), torch.Size([2]))
    """
    import gymnasium as gym

    if gym_kwargs.pop("continuous", True) is not True:
        raise ValueError("make_lunar_lander builds the continuous-action LunarLander; drop continuous=False.")
    env = gym.make("LunarLander-v3", continuous=True, **gym_kwargs).unwrapped
    return SimStateGymEnv(env, LunarLanderState(env), seed=seed)


def make_bullet(gym_id: str, *, seed: int | None = None, canonical_steps: bool = True, **gym_kwargs) -> SimStateGymEnv:
    """A PyBullet locomotion env (``HalfCheetahBulletEnv-v0``, ``AntBulletEnv-v0``) with ``sim_state``.

    Args:
        gym_id: a ``pybullet_envs_gymnasium`` locomotion id.

    Keyword Args:
        seed: seed of the episode generator.
        canonical_steps: see :class:`BulletState`. Defaults to True.
        **gym_kwargs: passed to ``gymnasium.make``.

    Examples:
        >>> env = make_bullet("HalfCheetahBulletEnv-v0", seed=0)
        >>> env.observation_spec["observation"].shape, env.sim_state_fields[-2:]
        (torch.Size([26]), ('episode_seed', 'step'))
    """
    import gymnasium as gym
    import pybullet_envs_gymnasium  # noqa: F401  (registers the *BulletEnv-v0 ids)

    if not isinstance(gym_id, str) or gym_id not in gym.registry:
        raise ValueError(f"Unknown PyBullet env id {gym_id!r}; tested ids are {', '.join(BULLET_IDS)}.")
    env = gym.make(gym_id, **gym_kwargs).unwrapped
    env.reset(seed=0)  # loads the robot, so that the backend can list its joints
    return SimStateGymEnv(env, BulletState(env, canonical_steps=canonical_steps), seed=seed)
