"""The lapsim tasks as dm_control environments (``dm_env`` interface).

>>> from lapsim.envs import dm_control as lapsim_dm
>>> env = lapsim_dm.load("pin_transfer", seed=0)
>>> timestep = env.reset()
>>> timestep = env.step(np.zeros(env.action_spec().shape, np.float32))

:func:`load` returns a :class:`dm_control.rl.control.Environment` for one of the four tasks
(``tissue_division``, ``clip_deployment``, ``pin_transfer``, ``running_suture``). It is the gymnasium
environment :class:`lapsim.envs.core.LapsimEnv` seen through dm_control's physics/task split, with the
same code for the actions, the observations, the reward and the end of an episode:

- ``physics`` (:class:`LapsimPhysics`) is a :class:`dm_control.mujoco.Physics` over the scene's own
  ``MjModel``/``MjData`` (no copy: ``physics.named.data.qpos[...]`` reads the simulation), whose
  ``step`` is the scene's (grasp, cut, clip and needle-pass proxies, the instability check);
- ``task`` (:class:`LapsimTask`) is a :class:`dm_control.rl.control.Task` that moves the joint targets by
  the action, and reads the observation and the reward from the environment.

**Specs.** ``action_spec()``: ``BoundedArray((n_actuated,), float32, -1, 1)``, the joints in the order
of ``LapsimEnv.joint_names`` (the spec's name lists them, tab-separated). ``observation_spec()``: an
ordered dict of ``BoundedArray(float64)``, one per part of ``LapsimEnv.obs_layout`` (``qpos``, ``qvel``,
``tip_pos/<arm>``, ``tip_quat/<arm>``, ``jaw``, ``features``, ``phase``) with the same bounds as the
gymnasium observation space; concatenated in order, an observation is the gymnasium one
(``flat_observation=True`` gives that vector under the key ``"observations"``, without bounds).

**Episodes.** The reward is gymnasium's (progress difference plus the success bonus). A success or
an unstable physics state ends the episode with discount 0; the time limit (default the task's
``max_duration``) ends it with discount 1. Each reset perturbs the tissue and props with a seed drawn
from the environment's generator (``jitter=True``, the scene and so the physics' model are rebuilt),
which ``seed`` starts: the same seed gives the same episodes.

Keyword arguments of :func:`load` other than ``seed``, ``time_limit`` and ``flat_observation`` go to
:class:`lapsim.envs.core.LapsimEnv` (``control_rate``, ``action_scale``, ``jitter``, ``success_bonus``,
``width``/``height``/``camera``). The gymnasium environment and the last step's ``info`` are
``env.task.env`` and ``env.task.info``.
"""

from __future__ import annotations

import collections

import numpy as np
from dm_control.mujoco import engine, wrapper
from dm_control.rl import control
from dm_env import specs

from lapsim.envs.core import LapsimEnv
from lapsim.errors import LapsimError, SimulationUnstable
from lapsim.tasks import task_names

__all__ = ["LapsimPhysics", "LapsimTask", "load", "TASKS"]

TASKS = tuple(task_names())


class LapsimPhysics(engine.Physics):
    """A dm_control physics over the live scene of a :class:`LapsimEnv`; stepping is the scene's.

    ``reset`` and ``after_reset`` leave the state alone: the task's ``initialize_episode`` resets the
    scene (keyframe, jitter), which already leaves the derived quantities computed.
    """

    @classmethod
    def for_env(cls, env: LapsimEnv) -> "LapsimPhysics":
        physics = cls(wrapper.MjData(env.scene.data))
        physics.attach(env)
        return physics

    def attach(self, env: LapsimEnv) -> None:
        """Follow ``env``'s scene (after a reset that rebuilt it, the new model and data)."""
        self._env = env
        if self.data.ptr is not env.scene.data:
            self._reload_from_data(wrapper.MjData(env.scene.data))
        self.events: list = []
        self.failure: SimulationUnstable | None = None

    def step(self, nstep: int = 1) -> None:
        """``nstep`` physics steps of the scene; an unstable state stops them and is kept in ``failure``."""
        if self.failure is not None:
            return
        try:
            self._env.advance(int(nstep), self.events)
        except SimulationUnstable as exc:
            self.failure = exc

    def reset(self, keyframe_id=None) -> None:
        """Nothing: the task resets the scene (see the class docstring)."""

    def after_reset(self) -> None:
        """Nothing: the scene's reset already ran the forward dynamics."""


class LapsimTask(control.Task):
    """The dm_control task of a :class:`LapsimEnv` (see the module docstring)."""

    def __init__(self, env: LapsimEnv, seed: int | None = None):
        self.env = env
        self._seed = seed
        self._first = True
        self._result: tuple[np.ndarray, float, bool] | None = None
        self.info: dict = {}
        layout = env.obs_layout
        low, high = env.observation_space.low, env.observation_space.high
        self._obs_spec = collections.OrderedDict(
            (part, specs.BoundedArray((sl.stop - sl.start,), np.float64, low[sl], high[sl], name=part))
            for part, sl in layout.items())
        self._action_spec = specs.BoundedArray((env.n_actuated,), np.float32, -1.0, 1.0,
                                               name="\t".join(env.joint_names))

    def initialize_episode(self, physics: LapsimPhysics) -> None:
        obs, info = self.env.reset(seed=self._seed if self._first else None)
        self._first = False
        physics.attach(self.env)
        self._result = (obs, 0.0, False)
        self.info = info

    def before_step(self, action, physics: LapsimPhysics) -> None:
        self.env.apply_action(action)
        physics.events, physics.failure = [], None

    def after_step(self, physics: LapsimPhysics) -> None:
        if physics.failure is not None:
            obs, self.info = self.env.unstable(physics.failure, physics.events)
            self._result = (obs, 0.0, True)
        else:
            obs, reward, terminated, self.info = self.env.conclude(physics.events)
            self._result = (obs, reward, terminated)

    def _split(self, flat: np.ndarray) -> collections.OrderedDict:
        return collections.OrderedDict((part, flat[sl].copy()) for part, sl in self.env.obs_layout.items())

    def get_observation(self, physics: LapsimPhysics) -> collections.OrderedDict:
        return self._split(self._result[0])

    def get_reward(self, physics: LapsimPhysics) -> float:
        return float(self._result[1])

    def get_termination(self, physics: LapsimPhysics) -> float | None:
        return 0.0 if self._result[2] else None

    def action_spec(self, physics: LapsimPhysics) -> specs.BoundedArray:
        return self._action_spec

    def observation_spec(self, physics: LapsimPhysics) -> collections.OrderedDict:
        return collections.OrderedDict(self._obs_spec)


def load(task: str, *, seed: int | None = None, time_limit: float | None = None, flat_observation: bool = False,
         **env_kwargs) -> control.Environment:
    """The dm_control environment of ``task`` (see the module docstring).

    Args:
        task: one of :data:`TASKS`.
        seed: seeds the first reset (and so every episode's jitter); None: fresh entropy.
        time_limit: simulated seconds per episode (default the task's ``max_duration``).
        flat_observation: one concatenated vector under ``"observations"`` instead of the parts.
        **env_kwargs: :class:`lapsim.envs.core.LapsimEnv`'s options.
    """
    if task not in TASKS:
        raise LapsimError(f"unknown task {task!r}; tasks: {', '.join(TASKS)}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise LapsimError(f"seed must be None or a non-negative integer, got {seed!r}")
    env = LapsimEnv(task, **env_kwargs)
    limit = float(env.task.max_duration if time_limit is None else time_limit)
    if not (np.isfinite(limit) and limit > 0):
        raise LapsimError(f"time_limit must be a positive number of seconds, got {time_limit!r}")
    physics = LapsimPhysics.for_env(env)
    return control.Environment(physics, LapsimTask(env, None if seed is None else int(seed)), time_limit=limit,
                               n_sub_steps=env.frame_skip, flat_observation=flat_observation)
