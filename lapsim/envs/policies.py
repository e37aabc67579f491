"""Policies that play through a :class:`lapsim.envs.core.LapsimEnv`, and an episode runner.

- :class:`OraclePolicy`: the task's scripted closed-loop oracle, driven by a synthetic operator
  (:class:`lapsim.operators.subjects.Operator`), turned into the environment's actions: each control step
  the oracle's joint-target command becomes the action that moves the env's targets there
  (:meth:`LapsimEnv.action_for_targets`; the increment saturates at the action scale). The oracle
  reads the live scene, so it is (re)started automatically after every ``env.reset``. ``label``,
  ``automatic`` and ``finished`` tell what the oracle is doing (the subtask index of the last command,
  which arms move automatically, whether its script has ended); ``failure`` holds the message when it
  gave up (:class:`lapsim.tasks.motion.OracleFailure`), after which it holds still.
- :class:`ReplayPolicy`: plays a joint-target trajectory: any object (or mapping) with ``t`` (T,)
  seconds since the episode start, strictly increasing, and ``q`` either ``{arm: (T, n_arm_joints)}``
  or ``(T, n_actuated)`` in the env's ``joint_names`` order. The control step from simulated time ``s``
  to ``s + control_dt`` commands ``q(s + control_dt)`` (the pose to reach at the end of the step),
  linearly interpolated, ``q[0]`` before ``t[0]`` and ``q[-1]`` after ``t[-1]``; arms not in ``q``
  hold. The step saturates at the env's action scale.
- :func:`run_episode`: one episode of a policy, with its return, progress trace, events and wall time.

A policy is a callable ``policy(obs) -> action``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from lapsim.errors import LapsimError
from lapsim.operators.subjects import Operator, SubjectProfile, subject as _subject
from lapsim.tasks.motion import OracleFailure


def _unwrapped(env):
    base = getattr(env, "unwrapped", env)
    if not hasattr(base, "action_for_targets") or not hasattr(base, "scene"):
        raise LapsimError(f"{type(env).__name__} is not a lapsim environment (lapsim.envs.LapsimEnv)")
    return base


class OraclePolicy:
    """The task's scripted oracle as a policy of ``env``.

    Args:
        env: a lapsim environment (wrapped or not).
        subject: a shipped subject name (``S1``, ``S2``, ``S3``) or a :class:`SubjectProfile`.
        seed: the operator's seed (the same seed and scene give the same performance).
        variability: False plays the nominal, noise-free performance.
    """

    def __init__(self, env, subject: str | SubjectProfile = "S1", seed: int | None = 0, variability: bool = True):
        self.env = _unwrapped(env)
        self.profile = _subject(subject) if isinstance(subject, str) else subject
        if not isinstance(self.profile, SubjectProfile):
            raise LapsimError(f"OraclePolicy: subject must be a subject name or a SubjectProfile, got {subject!r}")
        self.seed = seed
        self.variability = bool(variability)
        self._episode = None
        self._start()

    def _start(self) -> None:
        env = self.env
        self.operator = Operator(self.profile, self.seed, variability=self.variability)
        self._oracle = env.task.oracle(env.scene, self.operator)
        self._episode = env.episode
        self.label = 0
        self.automatic: dict[str, bool] = {}
        self.finished = False
        self.failure: str | None = None

    def reset(self) -> None:
        """Start the oracle again on the env's current scene (done automatically after a reset)."""
        self._start()

    def __call__(self, obs=None) -> np.ndarray:
        env = self.env
        if env.episode != self._episode:
            self._start()
        if self.finished:
            return np.zeros(env.n_actuated, dtype=np.float32)
        try:
            cmd = next(self._oracle)
        except StopIteration:
            self.finished = True
            return np.zeros(env.n_actuated, dtype=np.float32)
        except OracleFailure as exc:
            self.finished = True
            self.failure = str(exc)
            return np.zeros(env.n_actuated, dtype=np.float32)
        self.label = int(cmd.label)
        self.automatic = dict(cmd.automatic)
        return env.action_for_targets(self.targets(cmd))

    def targets(self, cmd) -> dict:
        """The joint targets this policy sends for the oracle's command (subclasses perturb them)."""
        return {arm: np.asarray(q, dtype=np.float64) for arm, q in cmd.targets.items()}


def _field(obj, name: str):
    if isinstance(obj, Mapping):
        if name not in obj:
            raise LapsimError(f"ReplayPolicy: the trajectory has no {name!r}")
        return obj[name]
    if not hasattr(obj, name):
        raise LapsimError(f"ReplayPolicy: the trajectory ({type(obj).__name__}) has no attribute {name!r}")
    return getattr(obj, name)


class ReplayPolicy:
    """Plays a joint-target trajectory (``t``, ``q``) through ``env`` (see the module docstring)."""

    def __init__(self, env, trajectory: Any):
        self.env = _unwrapped(env)
        env = self.env
        t = np.asarray(_field(trajectory, "t"), dtype=np.float64)
        if t.ndim != 1 or t.size < 1:
            raise LapsimError(f"ReplayPolicy: t must be a non-empty 1-D array of times, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise LapsimError("ReplayPolicy: t contains NaN or infinity")
        if t.size > 1 and not np.all(np.diff(t) > 0):
            raise LapsimError("ReplayPolicy: t must be strictly increasing")
        q = _field(trajectory, "q")
        arms: dict[str, np.ndarray] = {}
        if isinstance(q, Mapping):
            for arm, qa in q.items():
                if arm not in env.arm_slices:
                    raise LapsimError(f"ReplayPolicy: unknown arm {arm!r}; the env's arms: {', '.join(env.arms)}")
                sl = env.arm_slices[arm]
                arms[arm] = self._check(np.asarray(qa, dtype=np.float64), t.size, sl.stop - sl.start, f"q[{arm!r}]")
        else:
            full = self._check(np.asarray(q, dtype=np.float64), t.size, env.n_actuated, "q")
            arms = {arm: full[:, sl] for arm, sl in env.arm_slices.items()}
        if not arms:
            raise LapsimError("ReplayPolicy: q names no arm")
        self.t = t
        self.q = arms
        self.duration = float(self.t[-1])

    @staticmethod
    def _check(q: np.ndarray, n_t: int, n_j: int, what: str) -> np.ndarray:
        if q.ndim == 1 and n_t == 1:
            q = q[None, :]
        if q.shape != (n_t, n_j):
            raise LapsimError(f"ReplayPolicy: {what} must have shape ({n_t}, {n_j}) (one row per time, one column per "
                              f"joint), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise LapsimError(f"ReplayPolicy: {what} contains NaN or infinity")
        return q

    def target_at(self, t: float) -> dict[str, np.ndarray]:
        """The trajectory's joint targets at trajectory time ``t`` (s), per arm."""
        if self.t.size == 1:
            return {arm: q[0].copy() for arm, q in self.q.items()}
        out = {}
        for arm, q in self.q.items():
            out[arm] = np.array([np.interp(t, self.t, q[:, j]) for j in range(q.shape[1])])
        return out

    @property
    def finished(self) -> bool:
        return self.env.scene.time >= self.duration

    def __call__(self, obs=None) -> np.ndarray:
        env = self.env
        return env.action_for_targets(self.target_at(env.scene.time + env.control_dt))


@dataclass
class EpisodeResult:
    """One episode: outcome, length, return, the progress after each step, the events, wall time."""

    success: bool
    terminated: bool
    truncated: bool
    unstable: bool
    steps: int
    sim_time: float
    total_reward: float
    progress: np.ndarray
    events: list = field(default_factory=list)
    wall_s: float = 0.0
    info: dict = field(default_factory=dict)


def run_episode(env, policy, *, seed: int | None = None, options: dict | None = None,
                max_steps: int | None = None, stop_when_finished: bool = True) -> EpisodeResult:
    """Reset ``env`` and step ``policy`` until the episode terminates or is truncated, ``max_steps`` is
    reached, or (``stop_when_finished``) the policy says it is ``finished`` and a second of simulated
    time has passed since without success."""
    t0 = time.perf_counter()
    obs, info = env.reset(seed=seed, options=options)
    base = _unwrapped(env)
    progress, events = [info["progress"]], []
    total, steps = 0.0, 0
    terminated = truncated = False
    grace = int(round(1.0 * base.control_rate))
    idle = 0
    while True:
        if max_steps is not None and steps >= max_steps:
            break
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        steps += 1
        total += float(reward)
        progress.append(info["progress"])
        events.extend(info["events"])
        if terminated or truncated:
            break
        if stop_when_finished and getattr(policy, "finished", False):
            idle += 1
            if idle > grace:
                break
    return EpisodeResult(success=bool(info.get("success", False)), terminated=bool(terminated),
                         truncated=bool(truncated), unstable=bool(info.get("unstable", False)), steps=steps,
                         sim_time=float(info["time"]), total_reward=total, progress=np.asarray(progress),
                         events=events, wall_s=time.perf_counter() - t0, info=info)
