"""Demonstration sets (:class:`lapsim.demos.DemoSet`) as the arrays the estimators fit.

The one adapter layer of :mod:`lapsim.learn`: the estimators' ``fit`` takes arrays, their ``fit_demoset``
comes through here. One naming of columns, the format's joint-name style ``<arm>/<name>``:

- joint space: the set's joint names (``left/pitch``, ``left/insertion``, ...) and joint units;
- tool-tip space: ``<arm>/tip_x``, ``<arm>/tip_y``, ``<arm>/tip_z`` (m, task frame) and, with
  ``orientation=True``, ``<arm>/tip_rx``, ``<arm>/tip_ry``, ``<arm>/tip_rz``: the rotation vector (rad) of
  ``R_ref^-1 R_t``, ``R_ref`` the first sample of the first demonstration (one common reference, so that the
  columns mean the same in every demonstration).

One default per argument: ``arm=None`` is the set's only arm (a set with several arms needs ``arm=``; an arm
is a name or an index), ``space="joint"``, ``orientation=False``; ``subtask=None`` in :func:`segment_pairs`
is the first manual subtask followed by an automatable one; ``arms=None`` there means every arm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from lapsim.errors import LapsimError

__all__ = ["DemoArrays", "demoset_arrays", "curves_from_demos", "observations_from_demo", "segment_pairs",
           "default_subtask", "arm_index", "ObjectPartData", "object_part_data", "START_FRAME",
           "object_anchor", "subtask_phases"]

SPACES = ("joint", "tip")


@dataclass
class DemoArrays:
    """One arm of a demonstration set as arrays, one entry per demonstration."""

    arrays: list[np.ndarray]  # (T_k, D) float64 (NaN kept)
    labels: list[np.ndarray]  # (T_k,) subtask indices
    times: list[np.ndarray]  # (T_k,) seconds
    names: list[str]  # D column names
    units: list[str]  # D units
    rate: float  # Hz
    arm: str
    space: str
    reference_quat: list[float] | None  # wxyz of R_ref (tip space with orientation), else None


def arm_index(arm: int | str | None, names: Sequence[str], n_arms: int, where: str = "demonstration set") -> int:
    """The index of ``arm`` (a name of ``names``, an index, or None: the only arm)."""
    names = tuple(names)
    if arm is None:
        if n_arms != 1:
            listed = ", ".join(map(str, names)) or f"{n_arms} unnamed"
            raise LapsimError(f"{where}: it has arms {listed}; pass arm= to choose one")
        return 0
    if isinstance(arm, str):
        if arm not in names:
            raise LapsimError(f"{where}: unknown arm {arm!r} (arms: {', '.join(map(str, names)) or 'unnamed'})")
        return names.index(arm)
    a = int(arm)
    if not 0 <= a < n_arms:
        raise LapsimError(f"{where}: arm {arm} does not exist (there are {n_arms} arms)")
    return a


def _demos(ds) -> list:
    demos = list(getattr(ds, "demos", []))
    if not demos:
        raise LapsimError("demonstration set: no demonstrations")
    return demos


def demoset_arrays(ds, arm: int | str | None = None, space: str = "joint", orientation: bool = False) -> DemoArrays:
    """The demonstrations of ``ds`` for one arm in joint or tool-tip space (module docstring for the names)."""
    if space not in SPACES:
        raise LapsimError(f"space must be one of {', '.join(map(repr, SPACES))}, got {space!r}")
    if orientation and space != "tip":
        raise LapsimError("orientation=True applies to space='tip' only")
    demos = _demos(ds)
    arms = tuple(getattr(ds, "arms", ()))
    a_idx = arm_index(arm, arms, len(arms) or np.asarray(demos[0].tip_pos).shape[1])
    arm_name = str(arms[a_idx]) if arms else str(a_idx)
    arrays: list[np.ndarray] = []
    reference = None
    if space == "joint":
        all_names = tuple(getattr(ds, "joint_names", ()))
        all_units = tuple(getattr(ds, "joint_units", ())) or ("",) * len(all_names)
        cols = [i for i, n in enumerate(all_names) if n.split("/", 1)[0] == arm_name]
        names = [all_names[i] for i in cols]
        units = [all_units[i] if i < len(all_units) else "" for i in cols]
        for d in demos:
            arrays.append(np.asarray(d.joints(arm_name, all_names or None), dtype=np.float64))
    else:
        names = [f"{arm_name}/tip_{c}" for c in "xyz"]
        units = ["m", "m", "m"]
        for d in demos:
            arrays.append(np.asarray(d.tip_pos, dtype=np.float64)[:, a_idx, :])
        if orientation:
            from scipy.spatial.transform import Rotation

            names += [f"{arm_name}/tip_r{c}" for c in "xyz"]
            units += ["rad", "rad", "rad"]
            for k, d in enumerate(demos):
                quat = np.asarray(d.tip_quat, dtype=np.float64)[:, a_idx, :]
                if not np.all(np.isfinite(quat)):
                    raise LapsimError(f"demonstration {k} ({getattr(d, 'name', '')}): field 'tip_quat' has NaN values")
                if reference is None:
                    reference = quat[0] / np.linalg.norm(quat[0])
                    r_ref_inv = Rotation.from_quat(reference, scalar_first=True).inv()
                rv = (r_ref_inv * Rotation.from_quat(quat, scalar_first=True)).as_rotvec()
                arrays[k] = np.concatenate([arrays[k], rv], axis=1)
    return DemoArrays(arrays=arrays, labels=[np.asarray(d.label) for d in demos],
                      times=[np.asarray(d.t, dtype=np.float64) for d in demos], names=names, units=units,
                      rate=float(ds.rate), arm=arm_name, space=space,
                      reference_quat=None if reference is None else [float(v) for v in reference])


# ----------------------------------------------------------------------------------- one subtask's curves
def _segment(label: np.ndarray, subtask: int, where: str) -> slice:
    idx = np.flatnonzero(np.asarray(label) == subtask)
    if idx.size == 0:
        raise LapsimError(f"{where}: subtask {subtask} is missing (no sample has label {subtask})")
    if idx[-1] - idx[0] + 1 != idx.size:
        raise LapsimError(f"{where}: subtask {subtask} is not one contiguous segment of labels")
    return slice(int(idx[0]), int(idx[-1]) + 1)


def curves_from_demos(ds, subtask: int, arm: int | str | None = None) -> list[np.ndarray]:
    """The (T_k, 7) position + quaternion curves (``<arm>/tip_x .. tip_z, tip_qw .. tip_qz``: m and wxyz,
    task frame, as the set stores them) of ``arm`` over ``subtask`` in every demonstration of ``ds``."""
    out = []
    for k, d in enumerate(_demos(ds)):
        pos = np.asarray(d.tip_pos)
        if pos.ndim != 3:
            raise LapsimError(f"demonstration {k}: field 'tip_pos' has shape {pos.shape}, expected (T, arms, 3)")
        names = tuple(getattr(ds, "arms", ()) or getattr(d, "arms", ()))
        a = arm_index(arm, names, pos.shape[1], f"demonstration {k}")
        sl = _segment(d.label, subtask, f"demonstration {k}")
        out.append(np.concatenate([pos[sl, a], np.asarray(d.tip_quat)[sl, a]], axis=1))
    return out


# ------------------------------------------------------------------------ one subtask in object frames
#: the name of the frame of the tool tip's pose when a subtask starts (Calinon's start frame)
START_FRAME = "start"


@dataclass
class ObjectPartData:
    """One arm over one subtask, every demonstration seen from the subtask's frames (what a TP-GMM part fits).

    ``positions``: per demonstration (T_m, 3) tip positions, task frame; ``frames``: per demonstration the
    (A, b) pair of the frames ``frame_names`` (the start frame: the tip pose at the subtask's first sample; the
    object frame: the object's pose at that sample), as :class:`~lapsim.learn.tpgmm.TPGMMModel` takes them;
    ``quat_local``: (n, P, 4) the mean tip orientation seen from each frame on ``n`` phase samples (wxyz);
    ``durations``: seconds of each demonstration's subtask; ``path_mm``: the mean tip path length."""

    positions: list
    frames: list
    frame_names: list
    quat_local: np.ndarray
    durations: list
    path_mm: float
    demo_names: list
    expects: list  # event kinds (grasp, cut, clip, pin_placed) of this arm in this subtask in most demonstrations
    held_frame: str | None = None  # the object this arm holds when the subtask starts (in most demonstrations)
    held_offset: list | None = None  # its mean position then, in the tip frame (m)


def _held_at(d, arm: str, t0: float, grasp_frames) -> str | None:
    """The object frame ``arm`` holds at time ``t0``: that of the subtask of its last grasp before ``t0``
    when no release came between (None: it holds nothing, or nothing with a frame)."""
    last = None
    for e in d.events:
        if e.arm != arm or e.time >= t0:
            continue
        if e.kind == "grasp":
            last = e.time
        elif e.kind == "release":
            last = None
    if last is None or grasp_frames is None:
        return None
    k = int(np.asarray(d.label)[min(int(np.searchsorted(d.t, last)), len(d) - 1)])
    return grasp_frames[k] if 0 <= k < len(grasp_frames) else None


def object_part_data(ds, subtask: int, arm: int | str, frame: str | None, n: int = 50,
                     grasp_frames=None) -> ObjectPartData:
    """The data of a TP-GMM part: ``arm`` over ``subtask`` seen from its start frame and (``frame`` not None)
    the object frame ``frame`` of the set (schema 2). Demonstrations without a sample of the subtask are left
    out; fewer than 2 left is an error naming the subtask. ``grasp_frames`` (one object frame or None per
    subtask) names what a grasp in each subtask takes: the object held when this subtask starts, and where
    it sits in the jaws then (``held_frame``, ``held_offset``), come from it."""
    from lapsim.geometry import multiply, inverse, make_continuous, quat_mean_batch, to_matrix

    demos = _demos(ds)
    if frame is not None:
        ds.require_frames("a model in object frames (--method tpgmm)")
    names = tuple(getattr(ds, "arms", ()) or getattr(demos[0], "arms", ()))
    pos_l, frames_l, quats, durs, paths, used = [], [], [], [], [], []
    seen: dict[str, int] = {}
    held: dict[str, list] = {}
    u = np.linspace(0.0, 1.0, int(n))
    for k, d in enumerate(demos):
        a = arm_index(arm, names, np.asarray(d.tip_pos).shape[1], f"demonstration {k}")
        sl = d.segment(int(subtask))
        if sl.stop - sl.start < 2:
            continue
        x = np.asarray(d.tip_pos, dtype=np.float64)[sl, a]
        q = make_continuous(np.asarray(d.tip_quat, dtype=np.float64)[sl, a])
        poses = [(q[0], x[0])]
        if frame is not None:
            fp, fq = d.frame(frame)
            poses.append((np.asarray(fq[sl.start], dtype=np.float64), np.asarray(fp[sl.start], dtype=np.float64)))
        A = [to_matrix(qf) for qf, _ in poses]
        b = [bf for _, bf in poses]
        local = np.stack([multiply(np.broadcast_to(inverse(qf), q.shape), q) for qf, _ in poses], axis=1)  # (T, P, 4)
        src = np.linspace(0.0, 1.0, x.shape[0])
        res = np.stack([[np.interp(u, src, local[:, p, c]) for c in range(4)] for p in range(len(poses))], axis=0)
        quats.append(np.transpose(res, (2, 0, 1)))  # (n, P, 4)
        pos_l.append(x)
        frames_l.append((A, b))
        t = np.asarray(d.t, dtype=np.float64)[sl]
        durs.append(float(t[-1] - t[0]))
        t_end = float(d.t[sl.stop]) if sl.stop < len(d) else float("inf")
        kinds = {e.kind for e in d.events if e.arm == names[a] and e.kind in ("grasp", "cut", "clip", "pin_placed")
                 and t[0] <= e.time < t_end}
        for kind in kinds:
            seen[kind] = seen.get(kind, 0) + 1
        hf = _held_at(d, names[a], float(t[0]), grasp_frames)
        if hf is not None and hf in tuple(d.frame_names):
            fp = np.asarray(d.frame(hf)[0], dtype=np.float64)[sl.start]
            held.setdefault(hf, []).append(to_matrix(q[0]).T @ (fp - x[0]))
        paths.append(float(np.linalg.norm(np.diff(x, axis=0), axis=1).sum()) * 1000.0)
        used.append(d.name)
    if len(pos_l) < 2:
        raise LapsimError(f"demonstration set: subtask {subtask} has samples in {len(pos_l)} demonstration(s) of "
                          f"arm {arm!r}; a model in object frames needs at least 2")
    Q = np.stack(quats, axis=0)  # (M, n, P, 4)
    mean = np.empty(Q.shape[1:])
    for p in range(Q.shape[2]):
        mean[:, p] = quat_mean_batch(Q[:, :, p])
    return ObjectPartData(positions=pos_l, frames=frames_l, frame_names=[START_FRAME] + ([frame] if frame else []),
                          quat_local=mean, durations=durs, path_mm=float(np.mean(paths)), demo_names=used,
                          expects=sorted(k for k, c in seen.items() if 2 * c > len(pos_l)),
                          **_held_summary(held, len(pos_l)))


def object_anchor(ds, subtask: int, arm: str, frame: str | None, grasp_frames=None) -> dict:
    """What a closed-loop replay of any method's learned path of ``arm`` over ``subtask`` needs to re-anchor it
    on the object (plain JSON): ``frame`` (the subtask's object frame or None), ``obj_pos`` / ``obj_quat`` (its
    mean pose, task frame, m and wxyz, at the subtask's first sample over the demonstrations; absent without a
    frame), ``duration_s``, ``path_mm``, ``n_demos``, ``expects`` and, where the arm holds an object when the
    subtask starts, ``held_frame`` and ``held_offset`` (as :func:`object_part_data` finds them)."""
    from lapsim.geometry import quat_mean

    data = object_part_data(ds, subtask, arm, frame, n=2, grasp_frames=grasp_frames)
    out = {"frame": frame, "duration_s": float(np.mean(data.durations)), "path_mm": data.path_mm,
           "n_demos": len(data.positions), "expects": list(data.expects)}
    if data.held_frame is not None:
        out.update(held_frame=data.held_frame, held_offset=list(data.held_offset))
    if frame is not None:
        used = set(data.demo_names)
        ps, qs = [], []
        for d in _demos(ds):
            if d.name not in used:
                continue
            fp, fq = d.frame(frame)
            i = d.segment(int(subtask)).start
            ps.append(np.asarray(fp[i], dtype=np.float64))
            qs.append(np.asarray(fq[i], dtype=np.float64))
        out["obj_pos"] = [float(v) for v in np.mean(ps, axis=0)]
        out["obj_quat"] = [float(v) for v in quat_mean(np.stack(qs))]
    return out


def subtask_phases(ds) -> list[list[float]]:
    """Per subtask, the mean [start, end] of its samples as fractions of the demonstration's duration (how a
    path learned over whole demonstrations on a mean time base is cut into subtasks)."""
    out = []
    for k in range(len(ds.subtasks)):
        rows = []
        for d in _demos(ds):
            n = len(d)
            idx = np.flatnonzero(np.asarray(d.label) == k)
            if idx.size and n > 1:
                rows.append([idx[0] / (n - 1), min(idx[-1] + 1, n - 1) / (n - 1)])
        if not rows:
            raise LapsimError(f"demonstration set: no demonstration has samples of subtask {k}")
        out.append([float(v) for v in np.mean(rows, axis=0)])
    return out


def _held_summary(held: dict, n: int) -> dict:
    if not held:
        return {}
    name, offs = max(held.items(), key=lambda kv: len(kv[1]))
    if 2 * len(offs) <= n:
        return {}
    return {"held_frame": name, "held_offset": [float(v) for v in np.mean(offs, axis=0)]}


# ------------------------------------------------------------------------ recognizer observation pairs
def observations_from_demo(demo, arms: Sequence[int | str] | None = None) -> np.ndarray:
    """(T, 7 A) observations of a demonstration: per arm ``[tip_linvel (3), tip_angvel (3), jaw (1)]``.

    ``arms``: indices or names of the arms to use, in that order (default: all, in the set's order)."""
    lin = np.asarray(demo.tip_linvel, dtype=np.float64)
    ang = np.asarray(demo.tip_angvel, dtype=np.float64)
    jaw = np.asarray(demo.jaw, dtype=np.float64)
    if lin.ndim != 3 or ang.shape != lin.shape or jaw.shape != lin.shape[:2]:
        raise LapsimError(
            f"demonstration: fields 'tip_linvel' {lin.shape}, 'tip_angvel' {ang.shape}, 'jaw' {jaw.shape} do not agree"
        )
    names = tuple(getattr(demo, "arms", ()))
    idx = list(range(lin.shape[1])) if arms is None else [arm_index(a, names, lin.shape[1], "demonstration")
                                                          for a in arms]
    cols = [np.concatenate([lin[:, a], ang[:, a], jaw[:, a, None]], axis=1) for a in idx]
    return np.concatenate(cols, axis=1)


def default_subtask(ds) -> int:
    """The first manual subtask followed by an automatable one (manifest field 'automatable')."""
    auto = list(ds.automatable)
    for s in range(len(auto) - 1):
        if not auto[s] and auto[s + 1]:
            return s
    raise LapsimError("demonstration set: no manual subtask is followed by an automatable one (field 'automatable')")


def segment_pairs(ds, subtask: int | None = None, arms: Sequence[int | str] | None = None):
    """Cut a demonstration set into (manual segment, following automated segment) observation pairs.

    ``subtask``: the manual subtask index (default: :func:`default_subtask`). In each demonstration the manual
    segment is the contiguous run of label ``subtask`` that ends where label ``subtask + 1`` first appears, the
    automated segment the contiguous run of ``subtask + 1`` that starts there. Returns
    ``(manual list, automated list, subtask)``.
    """
    s = default_subtask(ds) if subtask is None else int(subtask)
    auto = list(ds.automatable)
    if not 0 <= s < len(auto) - 1:
        raise LapsimError(f"demonstration set: subtask {s} has no following subtask (the set has {len(auto)})")
    if auto[s] or not auto[s + 1]:
        raise LapsimError(
            f"demonstration set: subtask {s} must be manual and subtask {s + 1} automatable (field 'automatable')"
        )
    manual, automated = [], []
    for k, d in enumerate(ds.demos):
        obs = observations_from_demo(d, arms)
        label = np.asarray(d.label)
        nxt = np.flatnonzero(label == s + 1)
        if nxt.size == 0:
            raise LapsimError(f"demonstration {k}: subtask {s + 1} is missing (field 'label')")
        b = int(nxt[0])
        if b == 0 or label[b - 1] != s:
            raise LapsimError(
                f"demonstration {k}: subtask {s + 1} does not directly follow subtask {s} (field 'label')"
            )
        a = b
        while a > 0 and label[a - 1] == s:
            a -= 1
        e = b
        while e < label.size and label[e] == s + 1:
            e += 1
        manual.append(obs[a:b])
        automated.append(obs[b:e])
    return manual, automated, s
