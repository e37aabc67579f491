"""Any method's learned tip path, per subtask and arm, in the frames of the subtask (the closed-loop replay of
``lapsim learn --method gmr|keypoints|average`` whole-task models).

A TP-GMM part (``--method tpgmm``) learns its path in two frames, the tip's pose when the subtask starts and
the pose of the object the subtask acts on. The other methods learn one path in the task frame: GMR and key
points over whole demonstrations (joint space: the tip path is the forward kinematics of the learned joints;
tip space: the learned poses), averaged motions per subtask. :func:`path_parts` re-anchors each of them: it
cuts the path into subtasks (GMR: the labels of its reference demonstration; key points: the subtasks' mean
phases in the demonstrations, :attr:`~lapsim.learn.task_model.TaskModel.anchors`; averages: one per subtask)
and expresses every subtask's piece in the same two frames: the start frame is the piece's own first pose,
the object frame is where the object was, on average, when the subtask started in the demonstrations (stored
in the model when it was learned). :class:`~lapsim.replay.closed_loop.ObjectController` then plays
:class:`PathPart` and TP-GMM parts alike: one controller for all methods.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lapsim.errors import LapsimError

__all__ = ["PathPart", "PathBundle", "path_parts", "has_anchors"]

_STILL_MM = 1.0  # a part whose mean tip path is shorter than this holds still: its start frame alone


@dataclass
class PathPart:
    """One arm over one subtask: ``local`` (n, P, 3) the learned tip positions seen from each frame (start,
    and the object's where ``info["frame"]`` is set), ``quat`` (n, P, 4) the orientations seen from them,
    ``jaw`` (n,) rad or None (the jaw holds), ``info`` as a TP-GMM part's (frame, duration_s, path_mm,
    expects, held_frame, held_offset)."""

    arm: str
    subtask: int
    local: np.ndarray
    quat: np.ndarray
    jaw: np.ndarray | None
    info: dict
    model: Any = None


@dataclass
class PathBundle:
    """What :class:`~lapsim.replay.closed_loop.ObjectController` plays: the parts, the robot, task, subtasks."""

    parts: list
    robot: str | None
    task: str | None
    subtasks: list
    method: str | None = None


def has_anchors(bundle) -> bool:
    """Whether a whole-task model can be re-anchored on its objects (learned on a set with object frames)."""
    return getattr(bundle, "anchors", None) is not None and getattr(bundle, "method", None) != "tpgmm"


def _tip_path_fk(scene, arm: str, names, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tip poses (task frame) of ``arm`` for joint rows ``q`` (T, len(names)); other joints as the scene has them."""
    import mujoco

    from lapsim.sim.kinematics import site_pose

    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = scene.data.qpos
    adr = []
    for j in names:
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{arm}/{j}")
        if jid < 0:
            raise LapsimError(f"replay: the scene {scene.name!r} has no joint {arm}/{j} that the model drives")
        adr.append(int(m.jnt_qposadr[jid]))
    frame = scene.spec.task_frame if scene.task_site is not None else None
    pos, quat = np.empty((q.shape[0], 3)), np.empty((q.shape[0], 4))
    for i in range(q.shape[0]):
        d.qpos[adr] = q[i]
        mujoco.mj_kinematics(m, d)
        pos[i], quat[i] = site_pose(m, d, f"{arm}/tip", frame_site=frame)
    return pos, quat


def _jaw_column(names) -> int | None:
    from lapsim.sim.robots import JAW_JOINTS

    return next((i for i, n in enumerate(names) if n in JAW_JOINTS), None)


def _whole_paths(bundle, scene) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]]:
    """Per arm of a GMR / key-point bundle: the learned tip path over whole demonstrations as (pos (T, 3),
    quat (T, 4), jaw (T,) or None, labels (T,) or None: the subtask of every sample where the model knows it)."""
    out = {}
    for part in bundle.parts:
        model, arm = part.model, part.arm
        kind = type(model).model_kind
        if kind == "gmr":
            names = [str(n) for n in model.dim_names_]
            if not all(n.split("/", 1)[0] == arm and "/tip_" not in n for n in names):
                raise LapsimError(f"replay: the GMR part of arm {arm!r} is not in that arm's joint space "
                                  f"(dimensions {', '.join(names)}); a closed-loop replay re-anchors joint-space GMR")
            joints = [n.split("/", 1)[1] for n in names]
            q, _ = model.predict(model.t_)
            ji = _jaw_column(joints)
            body = [i for i in range(len(joints)) if i != ji]
            pos, quat = _tip_path_fk(scene, arm, [joints[i] for i in body], q[:, body])
            jaw = q[:, ji] if ji is not None else None
            labels = getattr(model, "ref_labels_", None)
            labels = None if labels is None or len(labels) != len(model.t_) else np.asarray(labels, dtype=np.int64)
        elif kind == "keypoints":
            if model.space_ == "tip":
                pos, quat = model.generalized_pose()
                jaw = None if part.jaw is None else np.interp(np.linspace(0, 1, pos.shape[0]),
                                                              np.linspace(0, 1, part.jaw.size), part.jaw)
            else:
                names = [str(n).split("/", 1)[1] for n in (model.feature_names_ or [])]
                g = np.asarray(model.generalized_trajectory_, dtype=np.float64)
                ji = _jaw_column(names)
                body = [i for i in range(len(names)) if i != ji]
                pos, quat = _tip_path_fk(scene, arm, [names[i] for i in body], g[:, body])
                jaw = g[:, ji] if ji is not None else None
            labels = None
        else:
            raise LapsimError(f"replay: a {kind} part covers whole demonstrations; only gmr and keypoints do")
        out[arm] = (pos, quat, jaw, labels)
    return out


def _cut(n: int, k: int, labels, phases) -> slice:
    if labels is not None:
        idx = np.flatnonzero(labels == k)
        if idx.size >= 2:
            return slice(int(idx[0]), int(idx[-1]) + 1)
    u0, u1 = phases[k]
    a = int(round(u0 * (n - 1)))
    b = max(a + 2, int(round(u1 * (n - 1))) + 1)
    return slice(min(a, n - 2), min(b, n))


def _local(pos, quat, frames) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, P, 3) and orientations (n, P, 4) seen from each frame (pos, quat) of ``frames``."""
    from lapsim.geometry import inverse, make_continuous, multiply, to_matrix

    quat = make_continuous(quat)
    loc, qloc = [], []
    for fp, fq in frames:
        R = to_matrix(fq)
        loc.append((pos - fp) @ R)
        qloc.append(multiply(np.broadcast_to(inverse(fq), quat.shape), quat))
    return np.stack(loc, axis=1), np.stack(qloc, axis=1)


def path_parts(bundle, scene) -> PathBundle:
    """The closed-loop parts of a gmr / keypoints / average whole-task model with anchors (module docstring)."""
    anchors = bundle.anchors
    if anchors is None:
        raise LapsimError("replay: the whole-task model holds no object frames (learned on a schema 1 set); "
                          "re-learn it on a set with object frames for a closed-loop replay")
    phases = anchors["phases"]
    entries = {(e["arm"], int(e["subtask"])): e for e in anchors["parts"]}
    kinds = set(bundle.kinds)
    parts: list[PathPart] = []
    if kinds == {"curve_average"}:
        for p in bundle.parts:
            m = p.model
            curve = np.asarray(m.average_, dtype=np.float64)
            if curve.shape[1] != 7:
                raise LapsimError(f"replay: the averaged motion of {p.label} has no orientation (7 columns needed)")
            pieces = [(p.arm, int(p.subtask), curve[:, :3], curve[:, 3:7], p.jaw)]
            parts.extend(_make(pieces, entries))
    else:
        whole = _whole_paths(bundle, scene)
        tip_space = {p.arm: getattr(p.model, "space_", None) == "tip" for p in bundle.parts}
        for arm, (pos, quat, jaw, labels) in whole.items():
            pieces = []
            for k in range(len(phases)):
                sl = _cut(pos.shape[0], k, labels, phases)
                piece_jaw = None if jaw is None else jaw[sl]
                stored = entries.get((arm, k), {}).get("jaw")
                if kinds == {"keypoints"} and stored is not None and tip_space[arm]:
                    # a key-point path learns no jaw: the set's mean jaw over this subtask keeps time with the
                    # piece (the whole demonstration's mean, resampled, drifts from the key-point alignment)
                    piece_jaw = np.asarray(stored, dtype=np.float64)
                pieces.append((arm, k, pos[sl], quat[sl], piece_jaw))
            parts.extend(_make(pieces, entries))
    return PathBundle(parts=parts, robot=bundle.robot, task=bundle.task, subtasks=list(bundle.subtasks),
                      method=bundle.method)


def _make(pieces, entries) -> list[PathPart]:
    out = []
    for arm, k, pos, quat, jaw in pieces:
        e = entries.get((arm, k))
        if e is None:
            raise LapsimError(f"replay: the model's anchors have no entry for arm {arm!r}, subtask {k}")
        frames = [(pos[0], quat[0])]
        # an arm that (nearly) holds still over the subtask (the da Vinci pin transfer's idle PSM) stays where
        # it starts: anchored on the object it would follow the object about
        if e.get("frame") is not None and float(e.get("path_mm", 0.0)) >= _STILL_MM:
            frames.append((np.asarray(e["obj_pos"], dtype=np.float64), np.asarray(e["obj_quat"], dtype=np.float64)))
        local, qloc = _local(np.asarray(pos, dtype=np.float64), np.asarray(quat, dtype=np.float64), frames)
        info = {key: e[key] for key in ("frame", "path_mm", "expects", "held_frame", "held_offset") if key in e}
        if len(frames) == 1:
            info["frame"] = None
        info["duration_s"] = max(float(e["duration_s"]), 0.04)
        out.append(PathPart(arm=arm, subtask=k, local=local, quat=qloc,
                            jaw=None if jaw is None else np.asarray(jaw, dtype=np.float64), info=info))
    return out
