"""Human-machine collaborative execution (paper 002, sections III-V): the robot recognises online that the
operator has completed a manual subtask and then executes the learned motion of the next (automatable)
subtask, relative to the tool tip, before handing control back.

:class:`CollaborationWrapper` wraps a lapsim environment (gymnasium wrapper; spaces unchanged). The task is
the paper's alternation: subtasks ``0, 2, 4, ...`` manual, ``1, 3, 5, ...`` automatable; pair ``i`` is the
manual subtask ``2 i`` and the automated subtask ``2 i + 1``.

- **Manual mode** (``info["mode"] == "manual"``): the agent's actions are applied unchanged. At the
  recognizer's sampling rate (its ``rate_``, the demonstrations' rate), the 14-D observation -- per arm the
  tool-tip linear and angular velocity in the task frame and the jaw opening, from the physics, as the recorder
  stores them -- goes into the online forward filter of pair ``i``'s recognizer; theta_t is Eq. 2. Completion
  (Eq. 3): the mean of theta over the last ``delta`` seconds exceeds ``beta``.
- **Automatic mode**: at the completion instant the tip pose ``[T_in, R_in]`` of the pair's arm is read and the
  learned normalised motion (``T_1 = 0, R_1 = Id``) is placed there (Eq. 4, :func:`execute_relative`; task
  frame) and solved for joint targets by inverse kinematics (:class:`lapsim.sim.kinematics.ArmIK`, warm-started
  sample to sample; the jaw is held). It is played at its own sampling rate, overriding the agent's actions for
  that arm (the other arms keep the agent's actions). ``settle`` seconds after its last sample control returns
  to the agent and the recognizer of the next pair starts on a fresh stream. A pose the IK cannot reach within
  ``ik_tolerance`` ends the motion there (``info["ik_failure"]`` says where).

``info`` gains ``mode``, ``theta`` (the last theta_t; it stays at its value of the trigger during the automatic
mode, and is None before a new pair's first sample and after the last pair),
``theta_mean`` (Eq. 3's average; None until ``delta`` seconds of samples are in), ``subtask`` (the subtask the wrapper believes runs: ``2 i`` or ``2 i + 1``),
``pair`` (``i``), ``automation_progress`` (0..1 in automatic mode) and ``triggers`` (a list of
``(time, subtask)`` completion instants so far).

:func:`build_collaboration` fits the recognizers (one per manual + automated pair) and the averaged motions (one
:class:`lapsim.learn.averaging.CurveAverager` per automated subtask) from a demonstration set.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import gymnasium
import numpy as np

from lapsim.envs.policies import _unwrapped
from lapsim.errors import LapsimError
from lapsim.learn.adapters import curves_from_demos, segment_pairs
from lapsim.learn.averaging import CurveAverager, execute_relative
from lapsim.learn.recognition import CompletionRecognizer
from lapsim.tasks.base import tip_velocity

MODES = ("manual", "automatic")


def physics_observation(scene, arms: Sequence[str]) -> np.ndarray:
    """The recognizer's observation now: per arm ``[tip linear velocity (3), angular velocity (3), jaw (1)]``,
    task frame, m/s, rad/s, rad (the recorded ``tip_linvel``, ``tip_angvel``, ``jaw``)."""
    parts = []
    for arm in arms:
        lin, ang = tip_velocity(scene, arm)
        parts += [lin, ang, [scene.jaw(arm)]]
    return np.concatenate(parts).astype(np.float64)


@dataclass
class _Motion:
    normalized: np.ndarray  # (tau, 7) or (tau, 3)
    rate: float

    @property
    def duration(self) -> float:
        return (self.normalized.shape[0] - 1) / self.rate


def _as_motion(m, rate: float | None, k: int) -> _Motion:
    if isinstance(m, CurveAverager):
        if not hasattr(m, "normalized_"):
            raise LapsimError(f"CollaborationWrapper: motion {k} is an unfitted CurveAverager")
        r = m.rate_ if getattr(m, "rate_", None) else rate
        arr = np.asarray(m.normalized_, dtype=np.float64)
    else:
        arr = np.asarray(m, dtype=np.float64)
        r = rate
    if arr.ndim != 2 or arr.shape[1] not in (3, 7) or arr.shape[0] < 2 or not np.all(np.isfinite(arr)):
        raise LapsimError(f"CollaborationWrapper: motion {k} must be a fitted CurveAverager or a finite (tau, 7) / "
                          f"(tau, 3) normalised trajectory, got shape {arr.shape}")
    if r is None or not (np.isfinite(r) and r > 0):
        raise LapsimError(f"CollaborationWrapper: motion {k} has no sampling rate; pass motion_rate= (Hz)")
    return _Motion(arr, float(r))


class CollaborationWrapper(gymnasium.Wrapper):
    """Recognise the completion of the manual subtasks online and execute the learned automated ones.

    Args:
        env: a lapsim environment (or a wrapper of one).
        recognizers: one fitted :class:`CompletionRecognizer` per pair (manual subtask ``2 i``, automated ``2 i + 1``).
        motions: one learned motion per pair: a fitted :class:`CurveAverager` or its ``normalized_`` array.
        arm_map: the arm that executes each motion: one arm name for all, a sequence (one per pair) or
            ``{pair: arm}``.
        delta: the averaging window of Eq. 3 (s); beta: its threshold, ``0 < beta < 1``.
        rate: the recognizer sampling rate (Hz; default each recognizer's ``rate_``).
        motion_rate: the sampling rate of motions given as arrays (Hz).
        obs_arms: the arms whose velocities and jaws form the observation, in order (default: the env's arms;
            each recognizer's ``arms`` when it was fitted with them).
        settle: seconds after the motion's last sample before control returns.
        ik_tolerance: the largest IK position error (m) accepted along the motion.
        executor: where the learned motion cannot be played as it is (the physical suture, whose needle in
            the tissue only turns about its own arc), an object that confirms each recognised completion
            from the physics, ``ready(scene, pair)`` -> ``"now"`` (take over), ``"wait"`` (not yet: the
            trigger is put off, counted in ``refused``) or ``"past"`` (the operator has done it: the pair is
            skipped, listed in ``skipped``), and performs the takeover, ``start(scene, pair, arm, poses,
            duration)`` -> an iterator of :class:`lapsim.tasks.base.Command` whose targets of ``arm`` are
            played one per control step (``poses``: the learned motion placed at the tip by Eq. 4).
            :class:`lapsim.replay.suture.SutureTakeover` is the suture's.
    """

    def __init__(self, env, recognizers: Sequence[CompletionRecognizer], motions: Sequence[Any], arm_map,
                 delta: float = 1.0, beta: float = 0.9, *, rate: float | None = None, motion_rate: float | None = None,
                 obs_arms: Sequence[str] | None = None, settle: float = 0.1, ik_tolerance: float = 2e-3,
                 executor: Any = None):
        super().__init__(env)
        base = _unwrapped(env)
        self.base = base
        recognizers = list(recognizers)
        motions = list(motions)
        n = len(recognizers)
        if n == 0 or len(motions) != n:
            raise LapsimError(f"CollaborationWrapper: give one recognizer and one motion per pair, got {n} recognizers "
                              f"and {len(motions)} motions")
        for k, r in enumerate(recognizers):
            if not hasattr(r, "transmat_"):
                raise LapsimError(f"CollaborationWrapper: recognizer {k} is not a fitted CompletionRecognizer")
        if not (isinstance(beta, (int, float)) and 0.0 < beta < 1.0):
            raise LapsimError(f"CollaborationWrapper: beta must be in (0, 1), got {beta!r}")
        if not (isinstance(delta, (int, float)) and np.isfinite(delta) and delta > 0):
            raise LapsimError(f"CollaborationWrapper: delta must be a positive number of seconds, got {delta!r}")
        self.recognizers = recognizers
        self.motions = [_as_motion(m, motion_rate, k) for k, m in enumerate(motions)]
        if isinstance(arm_map, str):
            arms = [arm_map] * n
        elif isinstance(arm_map, Mapping):
            missing = [k for k in range(n) if k not in arm_map]
            if missing:
                raise LapsimError(f"CollaborationWrapper: arm_map names no arm for pair(s) {missing}")
            arms = [arm_map[k] for k in range(n)]
        else:
            arms = list(arm_map)
            if len(arms) != n:
                raise LapsimError(f"CollaborationWrapper: arm_map has {len(arms)} arms for {n} pairs")
        for a in arms:
            if a not in base.arm_slices:
                raise LapsimError(f"CollaborationWrapper: unknown arm {a!r}; the env's arms: {', '.join(base.arms)}")
        self.arm_map = arms
        self.delta, self.beta = float(delta), float(beta)
        self.rates = []
        self.obs_arms = []
        for k, r in enumerate(recognizers):
            rr = float(rate if rate is not None else r.rate_)
            if not (np.isfinite(rr) and rr > 0):
                raise LapsimError(f"CollaborationWrapper: recognizer {k} has no sampling rate; pass rate=")
            self.rates.append(rr)
            oa = obs_arms if obs_arms is not None else (r.arms if getattr(r, "arms", None) else base.arms)
            oa = [base.arms[a] if isinstance(a, (int, np.integer)) else a for a in oa]
            if 7 * len(oa) != int(r.n_features_in_):
                raise LapsimError(f"CollaborationWrapper: recognizer {k} takes {r.n_features_in_}-D observations, the arms "
                                  f"{', '.join(oa)} give {7 * len(oa)}")
            self.obs_arms.append(tuple(oa))
        self.settle = float(settle)
        self.ik_tolerance = float(ik_tolerance)
        if executor is not None and not (callable(getattr(executor, "ready", None))
                                         and callable(getattr(executor, "start", None))):
            raise LapsimError("CollaborationWrapper: executor must have ready(scene, pair) and "
                              "start(scene, pair, arm, poses, duration) methods")
        self.executor = executor
        self._ik: dict[str, Any] = {}
        self._scene_id = None
        self._reset_state()

    # ------------------------------------------------------------------------------------------ state
    def _reset_state(self) -> None:
        self.mode = "manual"
        self.pair = 0
        self.triggers: list[tuple[float, int]] = []
        self.ik_failures: list[str] = []
        self.refused = 0  # recognised completions the executor's physics check put off ("wait")
        self.skipped: list[int] = []  # pairs the executor found already past (no takeover)
        self.last_automated = -1  # the last automated subtask executed (2 i + 1), -1 before any
        self._plan = None
        self._start_pair()

    def _start_pair(self) -> None:
        self.theta = float("nan")
        self.theta_mean = float("nan")
        if self.pair < len(self.recognizers):
            self._stream = self.recognizers[self.pair].stream()
            rate = self.rates[self.pair]
            self._n_delta = max(1, int(round(self.delta * rate)))
            self._buf: list[float] = []
            self._period = 1.0 / rate
            self._next_sample = self.base.scene.time
        else:
            self._stream = None

    @property
    def subtask(self) -> int:
        return 2 * self.pair + (1 if self.mode == "automatic" else 0)

    @property
    def n_pairs(self) -> int:
        return len(self.recognizers)

    def _iks(self, arm: str):
        from lapsim.sim.kinematics import ArmIK

        scene = self.base.scene
        if self._scene_id != id(scene):
            self._ik = {}
            self._scene_id = id(scene)
        if arm not in self._ik:
            ik = ArmIK(scene.model, arm, frame="task", restarts=2, max_iter=60, tol_pos=1e-4)
            names = list(self.base.joint_names[self.base.arm_slices[arm]])
            cols = np.array([names.index(n) for n in ik.joint_names])
            self._ik[arm] = (ik, cols)
        return self._ik[arm]

    # ------------------------------------------------------------------------------------ automation
    def _plan_motion(self) -> None:
        """Place the pair's motion at the tip (Eq. 4) and solve every sample for the arm's joint targets."""
        base = self.base
        scene = base.scene
        arm = self.arm_map[self.pair]
        motion = self.motions[self.pair]
        T_in, R_in = scene.tip_pose(arm)
        poses = execute_relative(motion.normalized, T_in, R_in)
        if self.executor is not None:
            commands = self.executor.start(scene, self.pair, arm, poses, motion.duration)
            self._plan = {"arm": arm, "t0": scene.time, "commands": commands, "done_at": None,
                          "rate": motion.rate, "duration": motion.duration, "poses": poses}
            return
        ik, cols = self._iks(arm)
        sl = base.arm_slices[arm]
        start = base.targets()[sl].copy()
        q_prev = scene.joint_positions(arm)[cols]
        rows = [start.copy()]
        failure = None
        for k in range(1, poses.shape[0]):
            quat = poses[k, 3:] if poses.shape[1] == 7 else None
            res = ik.solve(poses[k, :3], quat, q0=q_prev, data=scene.data)
            if res.pos_err > self.ik_tolerance:
                failure = (f"{scene.name}: {arm} cannot follow the learned motion of subtask {2 * self.pair + 1} at "
                           f"sample {k} of {poses.shape[0]} (IK error {res.pos_err * 1e3:.1f} mm); the motion stops there")
                break
            q = start.copy()
            q[cols] = res.q
            rows.append(q)
            q_prev = res.q
        if failure is not None:
            self.ik_failures.append(failure)
        q_plan = np.array(rows)
        self._plan = {"arm": arm, "t0": scene.time, "q": q_plan, "rate": motion.rate,
                      "duration": (q_plan.shape[0] - 1) / motion.rate, "poses": poses}

    def _automatic_action(self, action: np.ndarray) -> np.ndarray:
        base = self.base
        plan = self._plan
        if "commands" in plan:
            return self._executor_action(action)
        s = base.scene.time + base.control_dt - plan["t0"]
        u = float(np.clip(s * plan["rate"], 0.0, plan["q"].shape[0] - 1))
        i = min(int(np.floor(u)), plan["q"].shape[0] - 2) if plan["q"].shape[0] > 1 else 0
        if plan["q"].shape[0] > 1:
            f = u - i
            q = (1 - f) * plan["q"][i] + f * plan["q"][i + 1]
        else:
            q = plan["q"][0]
        auto = base.action_for_targets({plan["arm"]: q})
        out = np.asarray(action, dtype=np.float32).copy()
        sl = base.arm_slices[plan["arm"]]
        out[sl] = auto[sl]
        return out

    def _executor_action(self, action: np.ndarray) -> np.ndarray:
        """The executor's next command for the pair's arm (the arm holds once its commands are done)."""
        base, plan = self.base, self._plan
        out = np.asarray(action, dtype=np.float32).copy()
        sl = base.arm_slices[plan["arm"]]
        out[sl] = 0.0
        if plan["done_at"] is None:
            cmd = next(plan["commands"], None)
            if cmd is None:
                plan["done_at"] = base.scene.time
            else:
                out[sl] = base.action_for_targets({plan["arm"]: cmd.targets[plan["arm"]]})[sl]
        return out

    def _automation_over(self) -> bool:
        plan = self._plan
        t = self.base.scene.time
        if "commands" in plan:
            return plan["done_at"] is not None and t - plan["done_at"] >= self.settle - 1e-9
        return t - plan["t0"] >= plan["duration"] + self.settle - 1e-9

    def automation_progress(self) -> float:
        if self.mode != "automatic" or self._plan is None:
            return 0.0
        d = self._plan["duration"]
        s = self.base.scene.time - self._plan["t0"]
        return float(np.clip(s / d, 0.0, 1.0)) if d > 0 else 1.0

    # ------------------------------------------------------------------------------------ recognition
    def _observe(self) -> None:
        if self._stream is None or self.mode != "manual":
            return
        scene = self.base.scene
        if scene.time + 1e-9 < self._next_sample:
            return
        o = physics_observation(scene, self.obs_arms[self.pair])
        self.theta = float(self._stream.update(o))
        self._buf.append(self.theta)
        if len(self._buf) > self._n_delta:
            self._buf.pop(0)
        self.theta_mean = float(np.mean(self._buf)) if len(self._buf) == self._n_delta else float("nan")
        self._next_sample += self._period
        if self._next_sample < scene.time:  # fell behind (a long control step): sample from now on
            self._next_sample = scene.time + self._period
        if len(self._buf) == self._n_delta and self.theta_mean > self.beta:
            if self.executor is not None:
                state = self.executor.ready(scene, self.pair)
                if state == "wait":  # the physics says the manual subtask is not over yet
                    self.refused += 1
                    return
                if state == "past":  # the operator has done the automatable subtask already
                    self.skipped.append(self.pair)
                    self.pair += 1
                    self._start_pair()
                    return
            self.triggers.append((float(scene.time), 2 * self.pair + 1))
            self.mode = "automatic"
            self._plan_motion()

    def _info(self, info: Mapping) -> dict:
        out = dict(info)
        # None, not nan, where there is no value (gymnasium's determinism check compares infos with ==)
        th = None if not np.isfinite(self.theta) else float(self.theta)
        thm = None if not np.isfinite(self.theta_mean) else float(self.theta_mean)
        out.update(mode=self.mode, theta=th, theta_mean=thm, subtask=self.subtask,
                   pair=self.pair, automation_progress=self.automation_progress(), triggers=list(self.triggers))
        if self.ik_failures:
            out["ik_failure"] = self.ik_failures[-1]
        return out

    # -------------------------------------------------------------------------------------------- API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._reset_state()
        self._observe()
        return obs, self._info(info)

    def step(self, action):
        a = action
        if self.mode == "automatic":
            a = self._automatic_action(self.base._check_action(action))
        obs, reward, terminated, truncated, info = self.env.step(a)
        if self.mode == "automatic" and not (terminated or truncated):
            if self._automation_over():
                self.last_automated = 2 * self.pair + 1
                self.mode = "manual"
                self.pair += 1
                self._plan = None
                self._start_pair()
        if not (terminated or truncated):
            self._observe()
        return obs, reward, terminated, truncated, self._info(info)


# ---------------------------------------------------------------------------------------------- builder
@dataclass
class CollaborationModels:
    """What :func:`build_collaboration` learned: the arguments of :class:`CollaborationWrapper`."""

    recognizers: list
    motions: list
    arm_map: list
    pairs: list  # (manual subtask, automated subtask) per pair
    train_indices: list = field(default_factory=list)
    #: per pair, the recognizer parameter overrides its fit needed ({}: none; see RECOGNIZER_FALLBACKS)
    recognizer_fallbacks: list = field(default_factory=list)

    def wrap(self, env, **kwargs) -> CollaborationWrapper:
        return CollaborationWrapper(env, self.recognizers, self.motions, self.arm_map, **kwargs)


def _moving_arm(demoset, subtask: int, indices) -> str:
    """The arm whose tool tip travels farthest over ``subtask`` in the demonstrations."""
    totals = np.zeros(len(demoset.arms))
    for k in indices:
        d = demoset.demos[k]
        sel = np.asarray(d.label) == subtask
        p = np.asarray(d.tip_pos)[sel]
        if p.shape[0] > 1:
            totals += np.linalg.norm(np.diff(p, axis=0), axis=2).sum(axis=0)
    return demoset.arms[int(np.argmax(totals))]


def build_collaboration(demoset, indices: Sequence[int] | None = None, arm_map=None, *,
                        recognizer_params: Mapping[str, Any] | None = None,
                        averager_params: Mapping[str, Any] | None = None) -> CollaborationModels:
    """Fit one :class:`CompletionRecognizer` per (manual subtask 2 i, automated 2 i + 1) pair on the 14-D
    observations and one :class:`CurveAverager` per automated subtask on the executing arm's tip poses, from the
    demonstrations ``indices`` of ``demoset`` (default: all).

    ``arm_map``: the executing arm per pair (as for the wrapper); default, per automated subtask, the arm whose
    tip travels farthest over it in the demonstrations. The set's subtasks must alternate manual / automatable,
    starting with a manual one (the paper's task model)."""
    auto = list(demoset.automatable)
    if len(auto) < 2 or any(a != (i % 2 == 1) for i, a in enumerate(auto)):
        raise LapsimError(f"demonstration set {demoset.path}: the subtasks must alternate manual / automatable, starting "
                          f"with a manual one (field 'automatable' is {auto})")
    idx = list(range(len(demoset.demos))) if indices is None else [int(i) for i in indices]
    if len(idx) < 2 or any(not 0 <= i < len(demoset.demos) for i in idx):
        raise LapsimError(f"build_collaboration: needs at least 2 valid demonstration indices of the "
                          f"{len(demoset.demos)}, got {idx}")
    n_pairs = len(auto) // 2
    if isinstance(arm_map, str):
        arms = [arm_map] * n_pairs
    elif isinstance(arm_map, Mapping):
        arms = [arm_map[i] for i in range(n_pairs)]
    elif arm_map is None:
        arms = [_moving_arm(demoset, 2 * i + 1, idx) for i in range(n_pairs)]
    else:
        arms = list(arm_map)
    rp = dict(recognizer_params or {})
    rp.setdefault("rate", float(demoset.rate))
    ap = dict(averager_params or {})
    ap.setdefault("rate", float(demoset.rate))
    recognizers, motions, pairs, fallbacks = [], [], [], []
    for i in range(n_pairs):
        manual, automated, s = segment_pairs(demoset, 2 * i)
        rec, used = _fit_recognizer(rp, [manual[k] for k in idx], [automated[k] for k in idx], 2 * i)
        fallbacks.append(used)
        curves = curves_from_demos(demoset, 2 * i + 1, arms[i])
        avg = CurveAverager(**ap).fit([curves[k] for k in idx])
        recognizers.append(rec)
        motions.append(avg)
        pairs.append((2 * i, 2 * i + 1))
    return CollaborationModels(recognizers, motions, arms, pairs, idx, fallbacks)


#: what :func:`build_collaboration` tries, in turn, when EM on a recognizer fails (hmmlearn can end a
#: Gaussian-mixture EM with non-finite transitions on some data): one Gaussian per state, then no EM (the
#: parameters of the even split of the training sequences, which is the paper's initialisation)
RECOGNIZER_FALLBACKS: tuple[dict, ...] = ({"n_mix": 1}, {"n_mix": 1, "n_iter": 0})


def _fit_recognizer(params: Mapping[str, Any], manual, automated, subtask: int):
    """A fitted recognizer and the parameter overrides it needed ({} when the given parameters worked)."""
    errors = []
    for extra in ({},) + RECOGNIZER_FALLBACKS:
        p = dict(params)
        p.update(extra)
        try:
            return CompletionRecognizer(**p).fit(manual, automated), dict(extra)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError, LapsimError) as exc:
            errors.append(f"{extra or 'as given'}: {exc}")
    raise LapsimError(f"build_collaboration: the recognizer of subtask {subtask} could not be fitted ("
                      + "; ".join(e[:200] for e in errors) + ")")
