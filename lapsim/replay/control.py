"""The control loop of one replay: a :class:`Controller` plays a plan's segments on a scene.

When a :class:`~lapsim.replay.plan.CartesianSegment` starts, every pose is solved by damped-least-squares IK
(:class:`lapsim.sim.kinematics.ArmIK`), each warm-started from the previous solution (the first from the arm's
actual joint positions), inside the joint limits; the joint solutions are then played like a joint segment. A
pose the IK cannot reach within ``ik_tol_pos`` / ``ik_tol_rot`` (after a second try with random restarts) is an
IK failure: recorded with its time and residual errors, and (``on_unreachable="error"``, the default) the
replay stops with a :class:`LapsimError` that names it.

Before each segment the commanded joints are checked against the scene's joint ranges: a target outside the
range by more than ``limit_tol`` (5 %) of the joint's span is a trajectory the scene cannot reach (a
LapsimError, or recorded under ``on_unreachable="report"`` and clipped); smaller excursions, and any jaw target
past the jaw's stops (a regression's mean of a closed jaw dips below 0), are clipped and counted. When a
segment's first target is away from where the arm is, a smooth transition (joint speed at most 1 rad/s or
0.05 m/s) is played first. After the last segment the targets hold for ``settle`` seconds. A simulation that
goes unstable (NaN, MuJoCo warning) ends the loop; the outcome says so (``unstable``, ``reason``).

Tracking error: at the end of every control period the commanded joint targets are compared with the actual
joint positions (hinges in degrees, slides in mm, the jaw separately) and the commanded tool tip with the
actual one (mm). The commanded tip is the Cartesian target for Cartesian segments and the forward kinematics
of the commanded joints for joint segments.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from lapsim.errors import LapsimError, SimulationUnstable
from lapsim.replay.plan import CONTROL_RATE, CartesianSegment, JointSegment, Plan

__all__ = ["Controller", "Tracker"]

_MAX_HINGE_SPEED = 1.0  # rad/s, transitions between segments
_MAX_SLIDE_SPEED = 0.05  # m/s
_MAX_LISTED = 20  # failures / violations listed in a result (all are counted)


class Tracker:
    """Sums of squares and maxima of the tracking errors, per arm and channel.

    :meth:`add` takes one channel's errors; :meth:`add_joints` an arm's whole joint-error vector per control
    step, kept per joint (three array operations a step) and summed into its channels (``joint``: hinges,
    ``slide``: slides, ``jaw``) by :meth:`report`, with the channels given by :meth:`set_joints`."""

    def __init__(self, arms):
        self.ss = {a: {} for a in arms}
        self.mx = {a: {} for a in arms}
        self.n = {a: {} for a in arms}
        self._channels: dict[str, dict[str, np.ndarray]] = {}
        self._jss: dict[str, np.ndarray] = {}
        self._jmx: dict[str, np.ndarray] = {}
        self._jn: dict[str, int] = {}

    def set_joints(self, arm: str, channels: Mapping[str, Sequence[int]]) -> None:
        """Which joint indices of the arm's error vector belong to which channel (``joint``/``slide``/``jaw``)."""
        self._channels[arm] = {ch: np.asarray(idx, dtype=int) for ch, idx in channels.items()}
        size = 1 + max((int(i.max()) for i in self._channels[arm].values() if i.size), default=-1)
        self._jss[arm], self._jmx[arm], self._jn[arm] = np.zeros(size), np.zeros(size), 0

    def add_joints(self, arm: str, err: np.ndarray) -> None:
        self._jss[arm] += err * err
        np.maximum(self._jmx[arm], np.abs(err), out=self._jmx[arm])
        self._jn[arm] += 1

    def add(self, arm: str, channel: str, err: np.ndarray | float) -> None:
        if isinstance(err, float):  # one value (the tip's distance): no array to build
            ss, mx, n = self.ss[arm], self.mx[arm], self.n[arm]
            ss[channel] = ss.get(channel, 0.0) + err * err
            mx[channel] = max(mx.get(channel, 0.0), abs(err))
            n[channel] = n.get(channel, 0) + 1
            return
        err = np.abs(np.asarray(err, dtype=np.float64).reshape(-1))
        if err.size == 0:
            return
        ss, mx, n = self.ss[arm], self.mx[arm], self.n[arm]
        ss[channel] = ss.get(channel, 0.0) + float(err @ err)
        mx[channel] = max(mx.get(channel, 0.0), float(err.max()))
        n[channel] = n.get(channel, 0) + err.size

    def _merged(self, arm: str) -> tuple[dict, dict, dict]:
        ss, mx, n = dict(self.ss[arm]), dict(self.mx[arm]), dict(self.n[arm])
        steps = self._jn.get(arm, 0)
        for ch, idx in self._channels.get(arm, {}).items():
            if steps and idx.size:
                ss[ch] = ss.get(ch, 0.0) + float(self._jss[arm][idx].sum())
                mx[ch] = max(mx.get(ch, 0.0), float(self._jmx[arm][idx].max()))
                n[ch] = n.get(ch, 0) + steps * int(idx.size)
        return ss, mx, n

    def report(self) -> dict[str, dict[str, float | None]]:
        out = {}
        for arm in self.ss:
            ss, mx, cnt = self._merged(arm)
            d = {}
            for ch, scale in (("joint", 180.0 / math.pi), ("slide", 1000.0), ("jaw", 180.0 / math.pi),
                              ("tip", 1000.0)):
                unit = "deg" if ch in ("joint", "jaw") else "mm"
                n = cnt.get(ch, 0)
                d[f"{ch}_rms_{unit}"] = math.sqrt(ss[ch] / n) * scale if n else None
                d[f"{ch}_max_{unit}"] = mx[ch] * scale if n else None
            out[arm] = d
        return out


class Controller:
    """Plays a plan's segments on a scene at the control rate, tracking, solving IK and checking ranges."""

    def __init__(self, task, plan: Plan, scene, *, settle: float, on_unreachable: str, limit_tol: float,
                 ik_tol_pos: float, ik_tol_rot: float, record: bool, record_every: int):
        import mujoco

        from lapsim.sim.robots import JAW_JOINTS

        self.mj = mujoco
        self.jaw_joints = JAW_JOINTS  # a jaw is an ordinary joint here, but clipped at its stops
        self.task, self.plan, self.scene = task, plan, scene
        self.settle = float(settle)
        self.on_unreachable = on_unreachable
        self.limit_tol = float(limit_tol)
        self.ik_tol_pos, self.ik_tol_rot = float(ik_tol_pos), float(ik_tol_rot)
        self.record, self.record_every = record, max(1, int(record_every))
        m = scene.model
        self.dt = scene.timestep
        self.n_ctrl = max(1, int(round(1.0 / (CONTROL_RATE * self.dt))))
        self.dt_ctrl = self.n_ctrl * self.dt
        self.frame = scene.spec.task_frame if scene.task_site is not None else None
        # per arm: qpos addresses, joint types, jaw index
        self.qadr, self.hinge, self.jaw_idx = {}, {}, {}
        for arm in scene.arms:
            adr, hinge = [], []
            for j in scene.joint_names[arm]:
                a = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{arm}/{j}")
                jid = int(m.actuator_trnid[a, 0])
                adr.append(int(m.jnt_qposadr[jid]))
                hinge.append(int(m.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_HINGE))
            self.qadr[arm] = np.array(adr)
            self.hinge[arm] = np.array(hinge)
            names = scene.joint_names[arm]
            self.jaw_idx[arm] = next((names.index(j) for j in self.jaw_joints if j in names), None)
        self.fk = mujoco.MjData(m)
        self._tip_sid = {arm: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{arm}/tip") for arm in scene.arms}
        self._frame_sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, self.frame) if self.frame else -1
        self.tracker = Tracker(scene.arms)
        # per arm, for the control step: the actuators' indices and command range (set_targets(clip=True) without
        # its per-call checks: a non-finite target still goes through it, for its message)
        self._act_idx, self._lo, self._hi = {}, {}, {}
        for arm in scene.arms:
            self._act_idx[arm] = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{arm}/{j}")
                                           for j in scene.joint_names[arm]], dtype=int)
            self._lo[arm], self._hi[arm] = scene.joint_range(arm).T.copy()
            ji = self.jaw_idx[arm]
            idx = np.arange(len(scene.joint_names[arm]))
            not_jaw = idx != (-1 if ji is None else ji)
            self.tracker.set_joints(arm, {"jaw": [] if ji is None else [ji], "joint": idx[not_jaw & self.hinge[arm]],
                                          "slide": idx[not_jaw & ~self.hinge[arm]]})
        self.ik_solves = 0
        self.ik_failures: list[dict] = []
        self.n_ik_failures = 0
        self.ik_max = [0.0, 0.0]
        self.n_clipped = 0
        self.violations: list[dict] = []
        self.n_violations = 0
        self.frames: list[dict] | None = [] if record else None
        self.steps = 0
        self.label = None
        self._events_seen = 0
        self._iks: dict = {}

    # -- helpers
    def _tip_pos(self, d, arm: str) -> np.ndarray:
        """The tool tip's position (task frame) in ``d`` (its kinematics up to date)."""
        x = d.site_xpos[self._tip_sid[arm]]
        if self._frame_sid < 0:
            return x.copy()
        return d.site_xmat[self._frame_sid].reshape(3, 3).T @ (x - d.site_xpos[self._frame_sid])

    def _tip_fk(self, q_cmd: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        if not q_cmd:
            return {}
        d = self.fk
        d.qpos[:] = self.scene.data.qpos
        for arm, q in q_cmd.items():
            d.qpos[self.qadr[arm]] = q
        self.mj.mj_kinematics(self.scene.model, d)
        return {arm: self._tip_pos(d, arm) for arm in q_cmd}

    def _ik(self, arm: str, restarts: int):
        from lapsim.sim.kinematics import ArmIK

        key = (arm, restarts)
        if key not in self._iks:
            self._iks[key] = ArmIK(self.scene.model, arm, self.frame, tol_pos=min(1e-4, self.ik_tol_pos),
                                   tol_rot=min(1e-3, self.ik_tol_rot), restarts=restarts, seed=0)
        return self._iks[key]

    def _unreachable(self, message: str) -> None:
        if self.on_unreachable == "error":
            raise LapsimError(message)

    # -- Cartesian -> joints
    def _solve_cartesian(self, seg: CartesianSegment) -> tuple[JointSegment, dict[str, np.ndarray]]:
        from lapsim.learn.averaging import execute_relative

        scene = self.scene
        q, joints, tips = {}, {}, {}
        for arm, pos in seg.pos.items():
            quat = seg.quat.get(arm)
            if seg.relative:
                p0, r0 = scene.tip_pose(arm)
                traj = np.concatenate([pos, quat], axis=1) if quat is not None else pos
                poses = execute_relative(traj, p0, r0 if quat is not None else None)
                pos, quat = poses[:, :3], (poses[:, 3:7] if quat is not None else None)
            ik = self._ik(arm, 0)
            ik_retry = self._ik(arm, 12)
            names = [n.split("/", 1)[1] for n in ik.joint_names]
            cols = [scene.joint_index(arm, n) for n in names]
            q_prev = scene.joint_positions(arm)[cols]
            sol = np.zeros((seg.t.size, len(cols)))
            for i in range(seg.t.size):
                qi = None if quat is None else quat[i]
                res = ik.solve(pos[i], qi, q0=q_prev, data=scene.data)
                self.ik_solves += 1
                if not (res.pos_err <= self.ik_tol_pos and res.rot_err <= self.ik_tol_rot):
                    res2 = ik_retry.solve(pos[i], qi, q0=q_prev, data=scene.data)
                    if res2.pos_err + 0.02 * res2.rot_err < res.pos_err + 0.02 * res.rot_err:
                        res = res2
                self.ik_max[0] = max(self.ik_max[0], res.pos_err)
                self.ik_max[1] = max(self.ik_max[1], res.rot_err)
                if not (res.pos_err <= self.ik_tol_pos and res.rot_err <= self.ik_tol_rot):
                    entry = {"time": scene.time + float(seg.t[i]), "segment": seg.name, "arm": arm,
                             "pos_err_mm": res.pos_err * 1000.0, "rot_err_deg": math.degrees(res.rot_err)}
                    if len(self.ik_failures) < _MAX_LISTED:
                        self.ik_failures.append(entry)
                    self.n_ik_failures += 1
                    self._unreachable(
                        f"{self.task.name}: the scene {scene.name!r} cannot reach the learned motion: IK of arm "
                        f"{arm!r} misses the pose at t = {entry['time']:.2f} s of segment {seg.name!r} by "
                        f"{entry['pos_err_mm']:.2f} mm / {entry['rot_err_deg']:.2f} deg (tolerance "
                        f"{self.ik_tol_pos * 1000:.2f} mm / {math.degrees(self.ik_tol_rot):.2f} deg)")
                sol[i] = res.q
                q_prev = res.q
            all_names = list(names)
            block = sol
            jaw = seg.jaw.get(arm)
            ji = self.jaw_idx[arm]
            if jaw is not None and ji is not None:
                all_names.append(scene.joint_names[arm][ji])
                block = np.concatenate([sol, jaw[:, None]], axis=1)
            q[arm], joints[arm] = block, tuple(all_names)
            tips[arm] = pos
        label = None if seg.label is None else np.full(seg.t.size, int(seg.label))
        return JointSegment(t=seg.t, q=q, joints=joints, label=label, name=seg.name), tips

    # -- limits
    def _check_limits(self, seg: JointSegment) -> JointSegment:
        scene = self.scene
        q_new = {}
        for arm, qa in seg.q.items():
            rng = scene.joint_range(arm)
            cols = [scene.joint_index(arm, j) for j in seg.joints[arm]]
            lo, hi = rng[cols, 0], rng[cols, 1]
            tol = self.limit_tol * (hi - lo)
            excess = np.maximum(lo - qa, qa - hi)
            bad = excess > tol
            jaw = [k for k, j in enumerate(seg.joints[arm]) if j in self.jaw_joints]
            bad[:, jaw] = False  # a jaw commanded past its stop (a GMR mean of a closed jaw dips below 0): clipped
            if bad.any():
                i, j = map(int, np.argwhere(bad)[0])
                self.n_violations += int(bad.sum())
                entry = {"time": scene.time + float(seg.t[i]), "segment": seg.name, "arm": arm,
                         "joint": seg.joints[arm][j], "value": float(qa[i, j]), "range": [float(lo[j]), float(hi[j])]}
                if len(self.violations) < _MAX_LISTED:
                    self.violations.append(entry)
                self._unreachable(
                    f"{self.task.name}: the scene {scene.name!r} cannot reach the learned trajectory: "
                    f"{arm}/{entry['joint']} = {entry['value']:.4g} at t = {entry['time']:.2f} s of {seg.name!r} "
                    f"is outside its range [{lo[j]:.4g}, {hi[j]:.4g}]")
            outside = (qa < lo) | (qa > hi)
            self.n_clipped += int(outside.sum())
            q_new[arm] = np.clip(qa, lo, hi)
        return JointSegment(t=seg.t, q=q_new, joints=seg.joints, label=seg.label, name=seg.name)

    # -- the control loop
    def _full_targets(self, seg: JointSegment, values: Mapping[str, np.ndarray], base: Mapping[str, np.ndarray]):
        out = {}
        for arm in self.scene.arms:
            full = base[arm].copy()
            if arm in values:
                cols = self._cols[arm]
                full[cols] = values[arm]
            out[arm] = full
        return out

    def _control_step(self, targets: Mapping[str, np.ndarray], tips_cmd: Mapping[str, np.ndarray] | None,
                      label) -> None:
        scene = self.scene
        d = scene.data
        for arm, q in targets.items():
            q = np.asarray(q, dtype=float)
            if q.shape != self._lo[arm].shape or not np.isfinite(q).all():
                scene.set_targets(arm, q, clip=True)  # refuses it, naming the joint
            d.ctrl[self._act_idx[arm]] = np.minimum(np.maximum(q, self._lo[arm]), self._hi[arm])
        scene.step(self.n_ctrl)
        self.steps += 1
        if tips_cmd is None:
            tips_cmd = self._tip_fk(targets)
        tracker = self.tracker
        for arm in scene.arms:
            tracker.add_joints(arm, d.qpos[self.qadr[arm]] - targets[arm])
            e = self._tip_pos(d, arm) - tips_cmd[arm]
            tracker.add(arm, "tip", math.sqrt(float(e @ e)))
        if label is not None:
            self.label = int(label)
        if self.frames is not None and (self.steps % self.record_every == 0):
            new = scene.events[self._events_seen:]
            self._events_seen = len(scene.events)
            self.frames.append({"time": scene.time, "step": self.steps, "qpos": scene.data.qpos.copy(),
                                "subtask": self._label_name(), "events": list(new)})

    def _label_name(self):
        if self.label is None:
            return None
        names = getattr(self.task, "subtask_names", ())
        return names[self.label] if 0 <= self.label < len(names) else self.label

    def _play(self, seg: JointSegment, tips: Mapping[str, np.ndarray] | None) -> None:
        scene = self.scene
        self._cols = {arm: [scene.joint_index(arm, j) for j in seg.joints[arm]] for arm in seg.q}
        base = {arm: scene.targets(arm) for arm in scene.arms}
        # transition from where the arms are to the segment's first target
        start = {arm: scene.joint_positions(arm)[self._cols[arm]] for arm in seg.q}
        first = {arm: seg.q[arm][0] for arm in seg.q}
        dur = 0.0
        for arm in seg.q:
            hinge = self.hinge[arm][self._cols[arm]]
            vmax = np.where(hinge, _MAX_HINGE_SPEED, _MAX_SLIDE_SPEED)
            dur = max(dur, float(np.max(np.abs(first[arm] - start[arm]) / vmax)))
        n_tr = int(math.ceil(dur / self.dt_ctrl - 1e-9)) if dur > self.dt_ctrl else 0
        for k in range(1, n_tr + 1):  # commanded tip during a transition: the FK of the commanded joints
            s = k / n_tr
            w = s * s * (3.0 - 2.0 * s)
            values = {arm: start[arm] + w * (first[arm] - start[arm]) for arm in seg.q}
            self._control_step(self._full_targets(seg, values, base), None,
                               None if seg.label is None else seg.label[0])
        # the segment itself
        n = int(math.ceil(seg.duration / self.dt_ctrl - 1e-9))
        for k in range(1, n + 1):
            s = min(k * self.dt_ctrl, seg.duration)
            values = {arm: np.array([np.interp(s, seg.t, qa[:, j]) for j in range(qa.shape[1])])
                      for arm, qa in seg.q.items()}
            targets = self._full_targets(seg, values, base)
            tip_cmd = None
            if tips is not None:
                others = {a: targets[a] for a in scene.arms if a not in tips}
                fk = self._tip_fk(others) if others else {}
                tip_cmd = {**fk, **{arm: np.array([np.interp(s, seg.t, p[:, c]) for c in range(3)])
                                    for arm, p in tips.items()}}
            label = None if seg.label is None else seg.label[min(int(np.searchsorted(seg.t, s, side="right")) - 1,
                                                                 seg.t.size - 1)]
            self._control_step(targets, tip_cmd, label)

    def run(self) -> dict[str, Any]:
        return self._run_guarded(self._play_segments)

    def _play_segments(self) -> None:
        for seg in self.plan.segments:
            tips = None
            if isinstance(seg, CartesianSegment):
                seg, tips = self._solve_cartesian(seg)
            seg = self._check_limits(seg)
            self._play(seg, tips)

    def _run_guarded(self, play: Callable[[], None]) -> dict[str, Any]:
        """``play()``, then ``settle`` s holding the last targets; an unstable simulation ends the run with its
        reason instead of raising."""
        scene = self.scene
        try:
            play()
            hold = {arm: scene.targets(arm) for arm in scene.arms}
            for _ in range(int(round(self.settle / self.dt_ctrl))):
                self._control_step(hold, None, None)
        except SimulationUnstable as exc:
            return {"completed": False, "unstable": True, "reason": str(exc)}
        return {"completed": True, "unstable": False, "reason": None}
