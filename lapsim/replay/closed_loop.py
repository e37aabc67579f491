"""Closed-loop replay of a whole-task model learned in the object frames (``lapsim learn --method tpgmm``).

:class:`ObjectController` plays the subtasks in order. When a subtask starts it reads, from the scene's
physics, the pose of the object the subtask acts on (:func:`lapsim.tasks.frames.frame_reader`) and the pose
of each tool tip (the start frame), asks each arm's TP-GMM for the tip path in those frames (Calinon's product
of the per-frame Gaussians), and tracks it in Cartesian space through the IK
(:class:`lapsim.sim.kinematics.ArmIK`, warm-started from the last solution):

- an arm with a full wrist (6 joints besides the jaw: the da Vinci PSMs) follows position and orientation;
  an arm held by a trocar (the trainer's 4 joints: pitch, yaw, insertion, roll) follows the position and turns
  its roll to bring the jaws as near the learned orientation as the roll can;
- the orientation is the learned mean orientation seen from each frame, blended by how sure each frame is
  at that phase (the inverse of the trace of its GMR covariance);
- the first commanded pose is where the tip is: the difference to the model's first point fades out over the
  subtask (smoothstep), so the path ends where the model puts it in the object frame;
- **re-planning**: every ``replan_period`` s the object frame is read again; when it moved more than
  ``replan_mm`` (or ``replan_deg``) since the plan was made, and the arm holds nothing, the rest of the subtask
  is planned again from the object's current pose (from the commanded pose at that moment);
- **grasps, cuts, clips** are triggered by the learned jaw profile (it drives the jaw) and confirmed by the
  proxies: when the profile's jaw has closed and the demonstrations saw a ``grasp`` (``cut``, ``clip``) of this
  arm in this subtask, the grasp proxy must hold something (a cut / clip event must have come). A miss is
  retried as a human would: the jaw opens, the tip goes back to where the closing began (planned again from
  where the object is now) and the jaw closes again, at most ``max_retries`` times.
- **placements** (a part that expects ``pin_placed``): over the ``_PLACE_S`` before the learned jaw opens, and
  while it opens, the held pin is read from the physics and the rest of the plan turned about its foot toward
  upright and shifted toward ``_PLACE_DROP`` above the target (:meth:`ObjectController._place_correct`). The
  averaged first placement of the shipped set carries pin 1 about 19 deg tilted and 4.5 mm above the face: let
  go like that it rights itself as it lands and its foot slides 4-6 mm, off the 5 mm target. A placement whose
  ``pin_placed`` did not come is redone from the grasp before it.
- **near a pin** the path is the demonstrations' seen from the pin alone (:meth:`ObjectController._near_weight`):
  the start frame's share swept the jaws into a pin that stood elsewhere than in the demonstrations, and
  knocked it over.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lapsim.errors import LapsimError
from lapsim.replay.control import Controller

__all__ = ["ObjectController", "is_object_model", "object_plan_summary"]

_IK_RATE = 25.0  # Hz: Cartesian targets solved by the IK (joints interpolated between them at the control rate)
_MIN_STEPS = 2
_NEAR_IN, _NEAR_OUT = 0.015, 0.03  # m: near a pin the path is planned in the pin's frame alone (_near_weight)
_PLACE_S = 0.6  # s before the learned release over which the held pin's foot is brought over its target
_PLACE_GAIN = 0.25  # fraction of the measured foot error added to the plan per IK step
_PLACE_MAX = 0.03  # m: a foot farther than this from the target is not over it (nothing to correct)
_PLACE_DROP = 0.001  # m: the pin's foot is let go this high above the target (as the oracle does)


def is_object_model(source) -> bool:
    """Whether ``source`` (a TaskModel, a LoadedModel of one, or a one-item list) is a whole-task model that
    replays closed loop: a TP-GMM one, or a gmr / keypoints / average one learned on a set with object frames."""
    from lapsim.replay.paths import has_anchors
    from lapsim.replay.sources import unwrap

    if isinstance(source, (list, tuple)) and len(source) == 1:
        source = source[0]
    model = unwrap(source)[0]
    return type(model).__name__ == "TaskModel" and (getattr(model, "method", None) == "tpgmm" or has_anchors(model))


def object_infos(bundle) -> list[tuple[str, int, dict]]:
    """(arm, subtask, info) of every part a closed-loop replay plays: a TP-GMM bundle's parts, or the anchors
    of a re-anchored one."""
    if getattr(bundle, "method", None) == "tpgmm" or getattr(bundle, "anchors", None) is None:
        return [(p.arm, int(p.subtask), p.info) for p in bundle.parts]
    return [(e["arm"], int(e["subtask"]), e) for e in bundle.anchors["parts"]]


def describe(bundle, where: str) -> str:
    method = getattr(bundle, "method", None)
    if method == "tpgmm" or getattr(bundle, "anchors", None) is None:
        return f"whole-task model {where}: TP-GMM in the object frames, closed loop"
    return f"whole-task model {where}: {method} paths re-anchored in the object frames, closed loop"


def object_plan_summary(bundle, where: str) -> dict[str, Any]:
    infos = object_infos(bundle)
    subs = sorted({k for _, k, _ in infos})
    return {"description": describe(bundle, where),
            "robot": bundle.robot, "task": bundle.task, "arms": sorted({a for a, _, _ in infos}),
            "duration_s": float(sum(max(i["duration_s"] for _, s, i in infos if s == k) for k in subs)),
            "n_segments": len(subs),
            "segments": [{"name": f"{k}: {bundle.subtasks[k] if k < len(bundle.subtasks) else k}", "kind": "object",
                          "frame": next(i["frame"] for _, s, i in infos if s == k)} for k in subs]}


def _slerp_rows(q0, q1, w):
    """Row-wise SLERP of unit quaternions (n, 4) -> (n, 4) at fractions ``w`` (n,), the short way round."""
    q1 = np.where((np.sum(q0 * q1, axis=1) < 0.0)[:, None], -q1, q1)
    d = np.clip(np.sum(q0 * q1, axis=1), -1.0, 1.0)
    om = np.arccos(d)
    so = np.sin(om)
    small = so < 1e-9
    safe = np.where(small, 1.0, so)
    a = np.where(small, 1.0 - w, np.sin((1.0 - w) * om) / safe)
    b = np.where(small, w, np.sin(w * om) / safe)
    out = a[:, None] * q0 + b[:, None] * q1
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


class ObjectController(Controller):
    """Plays a TP-GMM whole-task model on a scene, closed loop (see the module docstring)."""

    def __init__(self, task, bundle, scene, *, settle: float = 1.0, record: bool = False, record_every: int = 4,
                 replan_mm: float = 1.0, replan_deg: float = 3.0, replan_period: float = 0.1, max_retries: int = 3,
                 ik_tol_pos: float = 1e-3, ik_tol_rot: float = 0.05, open_loop: bool = False):
        super().__init__(task, None, scene, settle=settle, on_unreachable="report", limit_tol=0.05,
                         ik_tol_pos=ik_tol_pos, ik_tol_rot=ik_tol_rot, record=record, record_every=record_every)
        from lapsim.sim.proxies import ClipProxy, CutProxy, GraspProxy
        from lapsim.tasks.frames import frame_reader

        if type(bundle).__name__ == "TaskModel" and bundle.method != "tpgmm":
            from lapsim.replay.paths import path_parts

            bundle = path_parts(bundle, scene)  # any method's learned paths, re-anchored in the object frames
        self.bundle = bundle
        self.open_loop = bool(open_loop)
        self.reader = frame_reader(task, scene)
        # the open-loop baseline: the objects where the nominal layout puts them, no re-planning, no retries
        self.nominal_reader = frame_reader(task, task.make_scene(None)) if self.open_loop else None
        missing = sorted({p.info["frame"] for p in bundle.parts if p.info["frame"] is not None} - set(self.reader.names))
        if missing:
            raise LapsimError(f"{task.name}: the model acts on object frame(s) {', '.join(missing)}, which the scene "
                              f"{scene.name!r} does not have (frames: {', '.join(self.reader.names) or 'none'})")
        self.replan_mm, self.replan_deg = float(replan_mm), float(replan_deg)
        self.replan_period, self.max_retries = float(replan_period), int(max_retries)
        self.grasp = {p.arm: p for p in scene.proxies if isinstance(p, GraspProxy)}
        self.kinds = {"cut": CutProxy, "clip": ClipProxy}
        self._roll_jid: dict = {}
        self._ik_roll: dict = {}  # arm -> the roll's index among its IK joints
        self.n_replans = 0
        self.retries: list[dict] = []
        self.misses: list[dict] = []
        self.placements: list[dict] = []  # per placement: the foot's distance from its target when the check began
        # per arm, every plan: (time, subtask, object frame name or None, its pose then or None, (n, 3) path)
        self.planned: dict[str, list] = {arm: [] for arm in scene.arms}
        # per arm: (time, subtask, tip position) at every IK step, what the tool did
        self.executed: dict[str, list] = {arm: [] for arm in scene.arms}
        self._cols_all = {arm: list(range(len(scene.joint_names[arm]))) for arm in scene.arms}
        names = {arm: scene.joint_names[arm] for arm in scene.arms}
        self.full_wrist = {arm: len([j for j in names[arm] if j not in self.jaw_joints]) >= 6 for arm in scene.arms}
        self.roll_idx = {arm: (names[arm].index("roll") if "roll" in names[arm] else None) for arm in scene.arms}

    # -- planning
    def _frames_now(self, arm, part, start):
        from lapsim.geometry import to_matrix

        A, b = [to_matrix(start[1])], [start[0]]
        frame = part.info["frame"]
        obj = None
        if frame is not None:
            obj = (self.nominal_reader or self.reader).pose(frame)
            A.append(to_matrix(obj[1]))
            b.append(obj[0])
        return (A, b), obj

    def _predict(self, arm, part, start, u, anchor=None):
        """Tip path (len(u), 3) and orientations (len(u), 4) of ``part`` for the frames read now; ``anchor``
        (u0, pos0, quat0): the commanded pose at phase u0, the difference fading out by the end.

        The fusion is Calinon's product of the per-frame GMR estimates, each mapped to the world, with a prior
        on the relevance of the frames: the start frame's covariance grows with the phase u and the object
        frame's with 1 - u, by ``(sigma u)^2`` and ``(sigma (1 - u))^2`` (sigma: the subtask's mean tip path).
        Demonstrations recorded on one layout (the objects where the nominal scene puts them, every tool
        starting alike) cannot tell the frames apart by their variances; the prior says what they cannot: a
        motion leaves where the tool was and arrives where the object is. With demonstrations of varied
        layouts the learned covariances weigh in as well."""
        from lapsim.geometry import multiply
        from lapsim.learn.tpgmm import gaussian_product, time_gmr

        model = part.model
        (A, b), obj = self._frames_now(arm, part, start)
        P = len(A)
        sigma = max(float(part.info.get("path_mm", 0.0)), 5.0) / 1000.0
        means, covs = np.empty((u.size, P, 3)), np.empty((u.size, P, 3, 3))
        local = getattr(part, "local", None)
        for p in range(P):
            if local is not None:  # a learned path seen from frame p: no spread of its own, the prior decides
                src = np.linspace(0.0, 1.0, local.shape[0])
                m_p = np.stack([np.interp(u, src, local[:, p, c]) for c in range(3)], axis=1)
                c_p = np.broadcast_to(1e-10 * np.eye(3), (u.size, 3, 3))
            else:
                m_p, c_p = time_gmr(model.priors_, model.means_[:, p], model.covariances_[:, p], u)
            means[:, p] = m_p @ A[p].T + b[p]
            if p == 1:
                local_obj = m_p
            covs[:, p] = np.einsum("ij,tjk,lk->til", A[p], c_p, A[p])
        if P == 2:
            covs[:, 0] += ((sigma * u) ** 2)[:, None, None] * np.eye(3)
            covs[:, 1] += ((sigma * (1.0 - u)) ** 2)[:, None, None] * np.eye(3)
        pos, _ = gaussian_product(means, covs)
        near = self._near_weight(part, local_obj) if P == 2 else None
        if near is not None:  # close to a pin the motion is the demonstrations' seen from the pin (module docstring)
            pos = (1.0 - near)[:, None] * pos + near[:, None] * means[:, 1]
        # orientation: the mean seen from each frame, weighted by each frame's certainty at that phase
        quat_src = part.quat
        src_u = np.linspace(0.0, 1.0, quat_src.shape[0])
        poses = [start] + ([obj] if obj is not None else [])
        q_world = []
        for p, (_, qf) in enumerate(poses):
            local = np.stack([np.interp(u, src_u, quat_src[:, p, c]) for c in range(4)], axis=1)
            local /= np.linalg.norm(local, axis=1, keepdims=True)
            q_world.append(multiply(np.broadcast_to(qf, local.shape), local))
        quat = q_world[0]
        if P == 2:
            w0 = 1.0 / np.trace(covs[:, 0], axis1=1, axis2=2)
            w1 = 1.0 / np.trace(covs[:, 1], axis1=1, axis2=2)
            w = w1 / (w0 + w1)
            if near is not None:
                w = np.maximum(w, near)
            quat = _slerp_rows(q_world[0], q_world[1], w)
        delta = getattr(self, "_held_delta", {}).get(arm)
        if delta is not None:  # the held object goes where the demonstrations took theirs, however it sits now
            from lapsim.geometry import to_matrix

            pos = pos + np.einsum("tij,j->ti", to_matrix(quat), delta)
        if anchor is not None:
            u0, p0, q0 = anchor
            fade = 1.0 - _smooth((u - u0) / max(1.0 - u0, 1e-9))
            pos = pos + fade[:, None] * (p0 - pos[0])[None, :]
            quat = _slerp_rows(quat, np.broadcast_to(np.asarray(q0, float), quat.shape), fade)
        return pos, quat, obj

    def _near_weight(self, part, local_obj):
        """(len(u),) weight of the object frame alone where the learned path, seen from the object, comes within
        ``_NEAR_OUT`` of it (full within ``_NEAR_IN``); None on scenes without pins. A pin stands free on the pod
        and falls when the jaws sweep into it: near it the tool must move as the demonstrations did relative to
        the pin (behind it along the jaws, then in), not as they did relative to where the tool started."""
        if "pin_bodies" not in self.scene.spec.tissue or part.info.get("frame") is None:
            return None
        d = np.linalg.norm(local_obj, axis=1)
        return _smooth((_NEAR_OUT - d) / (_NEAR_OUT - _NEAR_IN))

    def _held_correction(self, arm, part, start):
        """When the arm holds the object it held in the demonstrations at this subtask's start: the difference
        (tip frame, m) between where it sat in their jaws and where it sits now; else None."""
        from lapsim.geometry import to_matrix

        name, off = part.info.get("held_frame"), part.info.get("held_offset")
        if name is None or off is None or not self._held(arm) or name not in self.reader.names:
            return None
        p_obj = self.reader.pose(name)[0]
        now = to_matrix(start[1]).T @ (p_obj - start[0])
        delta = np.asarray(off, float) - now
        return None if np.linalg.norm(delta) > 0.02 else delta  # 2 cm: not the same hold, leave it

    def _ik_solve(self, arm, pos, quat, q_prev):
        """Joint positions (the IK's joints) for one tip pose; best effort (an IK miss is counted, not raised)."""
        from lapsim.geometry import mj_quat2mat

        ik = self._ik(arm, 0)
        full = self.full_wrist[arm]
        res = ik.solve(pos, quat if full else None, q0=q_prev, data=self.scene.data)
        q = np.array(res.q, dtype=float)
        self.ik_solves += 1
        if not full and self.roll_idx[arm] is not None:  # turn the roll toward the learned orientation
            r = self._ik_roll.get(arm)
            if r is None:
                r = self._ik_roll[arm] = [n.split("/", 1)[1] for n in ik.joint_names].index("roll")
            R_now = self._fk_rot(arm, ik, q)
            R_d = mj_quat2mat(quat)
            axis = self._roll_axis(arm, ik, q, r, R_now)
            E = R_now.T @ R_d  # rotation from now to desired, tip frame
            rv = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]]) * 0.5
            cos = 0.5 * (np.trace(E) - 1.0)
            ang = math.atan2(float(np.linalg.norm(rv)), float(np.clip(cos, -1.0, 1.0)))
            if np.linalg.norm(rv) > 1e-12:
                delta = float(ang * (rv / np.linalg.norm(rv)) @ axis)
                lo, hi = ik.lower[r], ik.upper[r]
                q[r] = float(np.clip(q[r] + delta, lo, hi))
        err = float(res.pos_err)
        self.ik_max[0] = max(self.ik_max[0], err)
        if err > self.ik_tol_pos:
            self.n_ik_failures += 1
            if len(self.ik_failures) < 20:
                self.ik_failures.append({"time": self.scene.time, "arm": arm, "pos_err_mm": err * 1000.0})
        return q

    def _fk_rot(self, arm, ik, q):
        from lapsim.sim.kinematics import site_pose
        from lapsim.geometry import mj_quat2mat

        d = self.fk
        d.qpos[:] = self.scene.data.qpos
        d.qpos[ik._qadr] = q
        self.mj.mj_kinematics(self.scene.model, d)
        return mj_quat2mat(site_pose(self.scene.model, d, f"{arm}/tip", frame_site=self.frame)[1])

    def _roll_axis(self, arm, ik, q, r, R_now):
        """The roll joint's axis in the tip frame, from the kinematics :meth:`_fk_rot` just computed (MuJoCo's
        joint axis in the world, seen from the task frame, then from the tip)."""
        jid = self._roll_jid.get(arm)
        if jid is None:
            jid = self._roll_jid[arm] = self.mj.mj_name2id(self.scene.model, self.mj.mjtObj.mjOBJ_JOINT, f"{arm}/roll")
        a = np.array(self.fk.xaxis[jid], dtype=float)
        if self._frame_sid >= 0:
            a = self.fk.site_xmat[self._frame_sid].reshape(3, 3).T @ a
        v = R_now.T @ a
        n = np.linalg.norm(v)
        return v / n if n > 0 else np.array([0.0, 0.0, 1.0])

    # -- the loop
    def _arm_joints(self, arm):
        ik = self._ik(arm, 0)
        names = [n.split("/", 1)[1] for n in ik.joint_names]
        return [self.scene.joint_index(arm, n) for n in names]

    def _held(self, arm) -> bool:
        g = self.grasp.get(arm)
        return g is not None and g.held is not None

    def _confirmed(self, arm, kind: str, since: float) -> bool:
        if kind == "grasp":
            return self._held(arm)
        return any(e.kind == kind and e.arm == arm and e.time >= since for e in self.scene.events)

    def _play_subtask(self, k: int, parts: dict) -> None:
        scene = self.scene
        dur = max(float(p.info["duration_s"]) for p in parts.values())
        n = max(_MIN_STEPS, int(math.ceil(dur * _IK_RATE)))
        u = np.linspace(0.0, 1.0, n + 1)
        starts = {arm: scene.tip_pose(arm) for arm in parts}
        cols = {arm: self._arm_joints(arm) for arm in parts}
        plans = {}
        self._held_delta = {arm: self._held_correction(arm, part, starts[arm]) for arm, part in parts.items()}
        for arm, part in parts.items():
            pos, quat, obj = self._predict(arm, part, starts[arm], u, anchor=(0.0,) + starts[arm])
            plans[arm] = [pos, quat, obj, 0]
            self.planned[arm].append((scene.time, k, part.info["frame"], obj, pos.copy()))
        jaw = {arm: np.interp(u, np.linspace(0, 1, p.jaw.size), p.jaw) if p.jaw is not None else None
               for arm, p in parts.items()}
        q_prev = {arm: scene.joint_positions(arm)[cols[arm]] for arm in parts}
        base = {arm: scene.targets(arm) for arm in scene.arms}
        per_ik = max(1, int(round(1.0 / (_IK_RATE * self.dt_ctrl))))
        replan_every = max(1, int(round(self.replan_period * _IK_RATE))) if not self.open_loop else n + 1
        # closings of the learned jaw: index where it ends (the profile's minimum after a fall) per arm
        closings = {arm: self._closings(jaw[arm]) for arm in parts}
        tries = {arm: 0 for arm in parts}
        # a placement (pin_placed expected): before the learned jaw opens, the held object's foot is brought over
        # the subtask's target as the physics has them (a human looks before letting go)
        places = {arm: self._place_window(arm, part, jaw[arm]) for arm, part in parts.items()}
        i = 0
        close_start_time = {arm: scene.time for arm in parts}
        while i < n:
            i += 1
            targets = {}
            for arm in scene.arms:
                targets[arm] = base[arm].copy()
            tip_cmd = {}
            for arm, part in parts.items():
                pos, quat = plans[arm][0], plans[arm][1]
                q_new = self._ik_solve(arm, pos[i], quat[i], q_prev[arm])
                targets[arm][cols[arm]] = q_new
                ji = self.jaw_idx[arm]
                if ji is not None and jaw[arm] is not None:
                    targets[arm][ji] = jaw[arm][i]
                tip_cmd[arm] = pos[i]
            # interpolate the joints from the last targets to these at the control rate
            prev = {arm: self.scene.targets(arm) for arm in scene.arms}
            for s in range(1, per_ik + 1):
                w = s / per_ik
                step = {arm: prev[arm] + w * (targets[arm] - prev[arm]) for arm in scene.arms}
                self._control_step(step, {**self._tip_fk({a: step[a] for a in scene.arms if a not in tip_cmd}),
                                          **tip_cmd}, k)
            for arm in parts:
                q_prev[arm] = targets[arm][cols[arm]]
                base[arm] = targets[arm]
                self.executed[arm].append((scene.time, k, scene.tip_pose(arm)[0]))
            for arm, part in parts.items():
                win = places[arm]
                if win is not None and win[0] <= i <= win[1]:
                    self._place_correct(arm, part, plans[arm], i, n)
                if jaw[arm] is not None and i in closings[arm]["start"]:
                    close_start_time[arm] = scene.time
                # confirm a closing the demonstrations confirmed; retry a miss
                if jaw[arm] is not None and i in closings[arm]["confirm"] and not self.open_loop:
                    for kind in [x for x in part.info.get("expects", []) if x in ("grasp", "cut", "clip")]:
                        if kind in ("cut", "clip") and not any(isinstance(p, self.kinds[kind]) and p.arm == arm
                                                               for p in scene.proxies):
                            continue
                        if not self._confirmed(arm, kind, close_start_time[arm] - 0.5):
                            self.misses.append({"time": scene.time, "arm": arm, "subtask": k, "kind": kind})
                            if tries[arm] < self.max_retries:
                                tries[arm] += 1
                                i0 = closings[arm]["start_of"][i]
                                self.retries.append({"time": scene.time, "arm": arm, "subtask": k, "kind": kind,
                                                     "attempt": tries[arm] + 1})
                                self._reopen(arm, jaw[arm], i0, targets, cols)
                                i = self._rewind(arm, part, plans, starts, u, i0, targets)
                                q_prev[arm] = scene.joint_positions(arm)[cols[arm]]
                                base[arm] = scene.targets(arm)
                            break
                # re-plan from where the object is now
                if (i % replan_every == 0 and part.info["frame"] is not None and plans[arm][2] is not None
                        and not self._held(arm) and i < n):
                    p_now, q_now = self.reader.pose(part.info["frame"])
                    p_old, q_old = plans[arm][2]
                    moved = np.linalg.norm(p_now - p_old) * 1000.0
                    turned = math.degrees(2.0 * math.acos(min(1.0, abs(float(np.dot(q_now, q_old))))))
                    if moved > self.replan_mm or turned > self.replan_deg:
                        anchor = (u[i], plans[arm][0][i], plans[arm][1][i])
                        pos, quat, obj = self._predict(arm, part, starts[arm], u[i:], anchor=anchor)
                        plans[arm][0] = np.concatenate([plans[arm][0][:i], pos])
                        plans[arm][1] = np.concatenate([plans[arm][1][:i], quat])
                        plans[arm][2] = obj
                        self.n_replans += 1
                        self.planned[arm].append((scene.time, k, part.info["frame"], obj, plans[arm][0].copy()))

    def _place_window(self, arm, part, jaw):
        """(first, last) IK step of the placement correction of ``part``: from ``_PLACE_S`` before its learned jaw
        first opens on the held object to the end of that opening; None where the part places nothing (or in the open-loop baseline)."""
        if self.open_loop or jaw is None or jaw.size < 3 or "pin_placed" not in part.info.get("expects", []):
            return None
        if part.info.get("frame") is None or "pin_bodies" not in self.scene.spec.tissue:
            return None
        rise = np.flatnonzero(np.diff(jaw) > 1e-4)
        for i0 in rise:
            i0 = int(i0)
            j = i0 + 1
            while j < jaw.size and jaw[j] >= jaw[i0] - 0.02 and jaw[j] - jaw[i0] <= 0.1:
                j += 1
            if j < jaw.size and jaw[j] - jaw[i0] > 0.1:  # the opening that lets go (not a wiggle of the average)
                while j + 1 < jaw.size and jaw[j + 1] > jaw[j] + 1e-6:
                    j += 1
                steps = int(round(_PLACE_S * _IK_RATE))
                return max(1, i0 - steps), j  # on while the jaw opens, until the grasp lets go
        return None

    def _held_foot(self, arm):
        """The foot (body origin) and axis (body z) of the pin held by ``arm``, task frame; None when it holds none."""
        g = self.grasp.get(arm)
        t = self.scene.spec.tissue
        if g is None or g.held is None:
            return None
        pin = next((k for k, v in t.get("grip_bodies", {}).items() if v == g.held), None)
        if pin is None or pin not in t.get("pin_bodies", {}):
            return None
        pos, R = self.scene.body_pose(t["pin_bodies"][pin], matrix=True)
        return np.asarray(pos, float), np.asarray(R[:, 2], float)

    def _place_correct(self, arm, part, plan, i, n):
        """Bring the held pin over its target as the physics has them now, as a human looks before letting go:
        turn the rest of the plan about the pin's foot by a fraction of the turn that stands the pin upright,
        and shift it by a fraction of the foot's offset from ``_PLACE_DROP`` above the target. The commands reach
        the tip within a few steps, so gains below one converge over the window without overshoot. (A pin
        released tilted in the jaws, or high above the face, rights itself as it lands and its foot slides off.)"""
        from lapsim.geometry import axis_angle_matrix, mj_mat2quat, multiply

        held = self._held_foot(arm)
        if held is None:
            return
        foot, axis = held
        target = np.asarray(self.reader.pose(part.info["frame"])[0], float)
        e = target + np.array([0.0, 0.0, _PLACE_DROP]) - foot
        dist = float(np.linalg.norm(e[:2]))
        tilt = float(np.degrees(np.arccos(np.clip(axis[2], -1.0, 1.0))))
        if not self.placements or self.placements[-1]["subtask"] != self.label or self.placements[-1]["arm"] != arm:
            self.placements.append({"time": self.scene.time, "arm": arm, "subtask": self.label,
                                    "frame": part.info["frame"], "error_mm": dist * 1000.0,
                                    "height_mm": float(foot[2] - target[2]) * 1000.0, "tilt_deg": tilt})
        last = self.placements[-1]
        last.update(final_error_mm=dist * 1000.0, final_height_mm=float(foot[2] - target[2]) * 1000.0,
                    final_tilt_deg=tilt)
        if float(np.linalg.norm(e)) > _PLACE_MAX:  # not over this target at all: leave the plan
            return
        up = np.array([0.0, 0.0, 1.0])
        c = np.cross(axis, up)
        s = float(np.linalg.norm(c))
        if s > 1e-6 and self.full_wrist[arm]:
            R = axis_angle_matrix(c / s, _PLACE_GAIN * math.atan2(s, float(axis @ up)))
            tip = plan[0][i]
            plan[0][i + 1:] = plan[0][i + 1:] + (np.eye(3) - R) @ (foot - tip)
            qc = mj_mat2quat(R)
            plan[1][i + 1:] = multiply(np.broadcast_to(qc, plan[1][i + 1:].shape), plan[1][i + 1:])
        if e[2] > 0.0:  # only down: a pin foot below the drop height is on its way to the face already
            e[2] = 0.0
        plan[0][i + 1:] = plan[0][i + 1:] + _PLACE_GAIN * e

    @staticmethod
    def _closings(jaw):
        """Indices where the learned jaw starts and ends a closing (a fall of more than 0.1 rad)."""
        out = {"start": set(), "end": set(), "start_of": {}, "confirm": set()}
        if jaw is None or jaw.size < 3:
            return out
        i, n = 0, jaw.size
        while i < n - 1:
            if jaw[i + 1] < jaw[i] - 1e-4:
                j = i
                while j < n - 1 and jaw[j + 1] <= jaw[j] + 1e-4:
                    j += 1
                if jaw[i] - jaw[j] > 0.1:
                    out["start"].add(i)
                    out["end"].add(j)
                    out["start_of"][j] = i
                i = j + 1
            else:
                i += 1
        # the closing that takes or cuts: the last one that closes (nearly) as far as the profile ever does
        deepest = float(jaw.min())
        ends = sorted(j for j in out["end"] if jaw[j] <= deepest + 0.1)
        out["confirm"] = {ends[-1]} if ends else set()
        return out

    def _reopen(self, arm, jaw, i0, targets, cols):
        """Open the jaw to where the closing began, holding the arm."""
        ji = self.jaw_idx[arm]
        if ji is None:
            return
        hold = {a: self.scene.targets(a) for a in self.scene.arms}
        q_open = hold[arm].copy()
        q_open[ji] = max(float(jaw[i0]), float(jaw.max()) * 0.8)
        for s in range(1, 31):
            w = s / 30
            step = dict(hold)
            step[arm] = hold[arm] + w * (q_open - hold[arm])
            self._control_step(step, None, self.label)

    def _rewind(self, arm, part, plans, starts, u, i0, targets) -> int:
        """Plan the motion again from phase ``u[i0]`` (where the closing began) for the object's pose now, from
        the tip's pose now; returns the index to go on from."""
        p_now, q_now = self.scene.tip_pose(arm)
        back = max(0, i0 - 2)
        pos, quat, obj = self._predict(arm, part, starts[arm], u[back:], anchor=(u[back], p_now, q_now))
        plans[arm][0] = np.concatenate([plans[arm][0][:back], pos])
        plans[arm][1] = np.concatenate([plans[arm][1][:back], quat])
        plans[arm][2] = obj
        self.planned[arm].append((self.scene.time, self.label, part.info["frame"], obj, plans[arm][0].copy()))
        return back

    def _placement_retry(self, order, idx, by_k, t_start, redone):
        """A placement the demonstrations confirmed (``pin_placed``) that did not come: the index of the
        subtask to go back to (the last one before that took the object, a ``grasp``), or None."""
        k = order[idx]
        if self.open_loop:
            return None
        for arm, part in by_k[k].items():
            if "pin_placed" not in part.info.get("expects", []):
                continue
            frame = part.info.get("frame") or ""
            goal = frame[len("target_"):] if frame.startswith("target_") else None  # placed on ITS target
            if any(e.kind == "pin_placed" and e.arm == arm and e.time >= t_start
                   and (goal is None or str(e.detail).endswith(":" + goal)) for e in self.scene.events):
                continue
            self.misses.append({"time": self.scene.time, "arm": arm, "subtask": k, "kind": "pin_placed"})
            if redone.get(k, 0) >= self.max_retries:
                continue
            for j in range(idx - 1, -1, -1):
                p = by_k[order[j]].get(arm)
                if p is not None and "grasp" in p.info.get("expects", []):
                    redone[k] = redone.get(k, 0) + 1
                    self.retries.append({"time": self.scene.time, "arm": arm, "subtask": k, "kind": "pin_placed",
                                         "attempt": redone[k] + 1, "from_subtask": order[j]})
                    return j
        return None

    def run(self) -> dict[str, Any]:
        scene = self.scene
        by_k: dict[int, dict] = {}
        for p in self.bundle.parts:
            by_k.setdefault(int(p.subtask), {})[p.arm] = p
        order = sorted(by_k)
        redone: dict[int, int] = {}

        def play() -> None:
            idx = 0
            while idx < len(order):
                k = order[idx]
                self.label = k
                t_start = scene.time
                self._play_subtask(k, by_k[k])
                back = self._placement_retry(order, idx, by_k, t_start, redone)
                idx = idx + 1 if back is None else back

        return self._run_guarded(play)
