"""What a review recording holds: a demonstration set, a learned model or a scene (``lapsim review``).

PATH is one of

* a demonstration set folder (``manifest.json`` + ``.npz`` files): each demonstration's joint trajectory
  replayed kinematically on the set's scene, the tool-tip trajectories, joint/tip/subtask time series, the
  subtask changes and events as text;
* a model file (``.npz`` with a lapsim model header): GMR (mean and mean +- 2 sigma bands; for a tool-tip
  model the GMM components as ellipsoids and the mean path), an averaged motion (path and time series), a
  key-point generalized trajectory, or a completion recognizer (theta_t over the sequences of ``--set``);
  with ``--set DIR`` the demonstrations are drawn too, overlaid;
* a scene name (``lapsim scenes``): the scene at its initial state.

Entities (see :mod:`lapsim.review.scene_log` for the scene itself):

==============================  ===================================================================
``world/scene/{body}``          static geometry and poses of everything the replay does not move
``world/replay/{demo}/{body}``  the robot bodies of one demonstration (or of a joint-space model: ``gmr``,
                                ``keypoints``) over time; one is shown, the others are hidden in the
                                default blueprint
``world/task/demos/{arm}``      tool-tip trajectories, one strip per demonstration (task frame)
``world/task/gmm/{arm}``        GMM components (2 sigma ellipsoids) of a tool-tip GMR model
``world/task/gmr/{arm}``        GMR mean path; ``world/task/average/{arm}``: averaged motion (+ tool axes);
                                ``world/task/keypoints/{arm}``: key-point generalized trajectory
``plots/joints/{arm}/{src}``    joint positions (series named after the joints), ``src`` a demo or ``gmr/*``
``plots/tip/{arm}/{src}``       tool-tip x, y, z in the task frame
``plots/subtask/{demo}``        subtask index; ``plots/theta/{demo}``: theta_t, ``plots/theta/beta``
``log/subtasks``, ``log/events`` text entries at their times
``camera/endoscope``            JPEG endoscope images (``--camera``)
==============================  ===================================================================

Timelines: ``sim_time`` (the demonstration's or model's time, s) and ``step`` (sample index).
"""

from __future__ import annotations

import math
import time as _time
from pathlib import Path
from typing import Any, Sequence

import mujoco
import numpy as np

from lapsim.errors import LapsimError
from lapsim.review.blueprint import Layout, default_blueprint
from lapsim.review.recording import ReviewRecording, check_output, set_time, time_columns
from lapsim.review.scene_log import (
    ARM_COLORS,
    SceneLogger,
    actuated_bodies,
    actuated_qadr,
    quat_xyzw,
)

__all__ = [
    "MAX_POSE_RATE", "log_demoset", "log_model", "log_scene", "review",
]

MAX_POSE_RATE = 30.0  # Hz of sim time: body transforms are logged at most this often
JOINT_COLORS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
                (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
XYZ_COLORS = ((220, 50, 50), (40, 170, 40), (50, 90, 230))
BASE_SCENES = ("laptrainer", "davinci")


def _rr():
    import rerun as rr

    return rr


def _part(name: str) -> str:
    return _rr().escape_entity_path_part(str(name))


def _series(rec, entity: str, values: np.ndarray, steps: np.ndarray, times: np.ndarray, names: Sequence[str],
            colors: Sequence[Sequence[int]], width: float = 1.5) -> None:
    """One multi-series entity: static names/colours, then every sample at once (send_columns)."""
    rr = _rr()
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]
    n = values.shape[1]
    cols = [tuple(colors[i % len(colors)]) for i in range(n)]
    rec.log(entity, rr.SeriesLines(names=list(names), colors=cols, widths=[width] * n), static=True)
    rec.send_columns(entity, indexes=time_columns(steps, times), columns=rr.Scalars.columns(scalars=values))


def _stride(rate: float) -> int:
    return max(1, int(math.ceil(float(rate) / MAX_POSE_RATE))) if rate > 0 else 1


# ------------------------------------------------------------------------------------------------ scenes
def resolve_scene(name: str | None = None, demoset=None, arms: Sequence[str] | None = None):
    """The scene to draw: ``name``; else the scene recorded in the set's first demonstration (``meta.scene``);
    else the base scene of the set's robot; else the base scene whose arms include ``arms``; else None."""
    from lapsim.sim import load_scene
    from lapsim.sim.scene import scene_names

    if name is not None:
        return load_scene(name)
    if demoset is not None:
        for d in demoset.demos[:1]:
            s = d.meta.get("scene")
            if isinstance(s, str) and s in scene_names():
                return load_scene(s)
        if demoset.robot in scene_names():
            return load_scene(demoset.robot)
        arms = list(demoset.arms)
    if arms:
        for base in BASE_SCENES:
            sc = load_scene(base)
            if set(arms) <= set(sc.arms):
                return sc
    return None


def _split_bodies(scene, joint_names: Sequence[str]) -> tuple[np.ndarray, set[int]]:
    """qpos addresses of ``joint_names`` and the bodies those joints move."""
    qadr = actuated_qadr(scene, joint_names)
    m = scene.model
    jids = []
    for n in joint_names:
        a = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
        jids.append(int(m.actuator_trnid[a, 0]))
    return qadr, actuated_bodies(m, jids)


def _static_scene(rec, scene, moved: set[int]) -> SceneLogger:
    keep = [b for b in range(scene.model.nbody) if b not in moved]
    logger = SceneLogger(rec, scene, root="world/scene", bodies=keep, tissue="static")
    logger.log_static()
    # bodies that would move under physics (props, free bodies) still need one pose: their initial one
    set_time(rec, step=0, time=0.0)
    d = scene.data
    rr = _rr()
    for b in logger.moving_ids.tolist():
        rec.log(logger.entities[b], rr.Transform3D(translation=d.xpos[b], quaternion=quat_xyzw(d.xquat[b])))
    return logger


def _replay(rec, scene, name: str, qpos_rows: np.ndarray, qadr: np.ndarray, moved: set[int], times: np.ndarray,
            rate: float, camera: bool = False, camera_every: int = 5) -> tuple[int, int]:
    """Kinematic replay of joint rows on the robot copy ``world/replay/{name}``; returns (poses, images)."""
    logger = SceneLogger(rec, scene, root=f"world/replay/{_part(name)}", bodies=sorted(moved), tissue="off",
                         task_frame=False)
    logger.log_static()
    idx = np.arange(0, qpos_rows.shape[0], _stride(rate))
    if idx[-1] != qpos_rows.shape[0] - 1:
        idx = np.append(idx, qpos_rows.shape[0] - 1)
    xpos, xquat = logger.kinematic_poses(qpos_rows[idx], qadr)
    logger.log_poses(xpos, xquat, idx, times[idx])
    n_img = 0
    if camera:
        rr = _rr()
        m, d = scene.model, scene.data
        saved = d.qpos.copy()
        try:
            for k in idx[::max(1, int(camera_every))]:
                d.qpos[qadr] = qpos_rows[k]
                mujoco.mj_kinematics(m, d)
                set_time(rec, step=int(k), time=float(times[k]))
                img = scene.render("endoscope")
                rec.log("camera/endoscope", rr.Image(img).compress(jpeg_quality=75))
                n_img += 1
        finally:
            d.qpos[:] = saved
            mujoco.mj_kinematics(m, d)
    return len(idx), n_img


def log_scene(rec, scene, camera: bool = False) -> Layout:
    """A scene at its initial state (step 0): static geometry, body poses, tissue, task frame, camera."""
    logger = SceneLogger(rec, scene, camera="endoscope" if camera else None, camera_every=1)
    logger.log_static()
    logger.log_state(step=0, time=0.0)
    return Layout(arms=[], joints=False, tips=False, camera=logger.camera_entity, title=f"scene {scene.name}")


# ------------------------------------------------------------------------------------------------ demos
def log_demoset(rec, ds, scene=None, n_demos: int | None = 5, camera: bool = False, camera_every: int = 5,
                replay: bool = True) -> Layout:
    """A demonstration set (see the module docstring). ``n_demos``: the first N demonstrations (None: all);
    ``scene``: a loaded Scene (default: :func:`resolve_scene`); ``replay=False`` skips the 3-D robot replay."""
    rr = _rr()
    demos = list(ds.demos) if n_demos is None else list(ds.demos)[: int(n_demos)]
    if not demos:
        raise LapsimError(f"{ds.path}: the demonstration set holds no demonstrations to review")
    given = scene is not None
    if scene is None:
        scene = resolve_scene(None, ds)
    names = _unique_names(demos)
    layout = Layout(arms=list(ds.arms), subtask=True, title=f"{ds.task} demonstrations")
    if scene is not None:
        missing = [n for n in ds.joint_names if n not in scene.actuated_joint_names]
        if missing and given:
            raise LapsimError(f"{ds.path}: the set's joints {missing} are not actuated joints of scene "
                              f"{scene.name!r} ({', '.join(scene.actuated_joint_names)}); pass --scene")
        if missing:  # an imported set of another robot: no kinematic replay, the rest still shows
            rec.log("log/events", rr.TextLog(f"no 3-D replay: the set's joints {missing} are not joints of scene "
                                             f"{scene.name!r}; pass --scene", level="WARN"), static=True)
            scene = None
    if scene is not None:
        qadr, moved = _split_bodies(scene, ds.joint_names)
        _static_scene(rec, scene, moved if replay else set())
        if replay:
            for k, (demo, name) in enumerate(zip(demos, names)):
                _replay(rec, scene, name, np.asarray(demo.qpos), qadr, moved, np.asarray(demo.t), ds.rate,
                        camera=camera and k == 0, camera_every=camera_every)
            layout.visible_replay = names[0]
        layout.camera = "camera/endoscope" if camera else None
    else:
        rec.log("world/task", rr.Transform3D(translation=[0.0, 0.0, 0.0]), static=True)
        layout.scene = True
    # tool-tip trajectories (task frame), one colour per arm
    for a, arm in enumerate(ds.arms):
        strips = [np.asarray(d.tip_pos)[:, a] for d in demos]
        rec.log(f"world/task/demos/{_part(arm)}", rr.LineStrips3D(strips, radii=0.0005, labels=names,
                                                                  colors=ARM_COLORS[a % len(ARM_COLORS)]),
                static=True)
    for demo, name in zip(demos, names):
        t = np.asarray(demo.t, dtype=np.float64)
        steps = np.arange(len(t))
        for a, arm in enumerate(ds.arms):
            cols = [i for i, n in enumerate(ds.joint_names) if n.split("/", 1)[0] == arm]
            jn = [ds.joint_names[i].split("/", 1)[1] for i in cols]
            _series(rec, f"plots/joints/{_part(arm)}/{_part(name)}", np.asarray(demo.qpos)[:, cols], steps, t, jn,
                    JOINT_COLORS)
            _series(rec, f"plots/tip/{_part(arm)}/{_part(name)}", np.asarray(demo.tip_pos)[:, a], steps, t,
                    ["x", "y", "z"], XYZ_COLORS)
        _series(rec, f"plots/subtask/{_part(name)}", np.asarray(demo.label, dtype=np.float64), steps, t,
                ["subtask"], [ARM_COLORS[0]])
        _log_labels(rec, name, demo, ds.subtasks, ds.automatable)
    return layout


def _unique_names(demos) -> list[str]:
    out, seen = [], set()
    for k, d in enumerate(demos):
        base = str(d.name) or f"demo_{k}"
        name = base
        i = 1
        while name in seen:
            name = f"{base}_{i}"
            i += 1
        seen.add(name)
        out.append(name)
    return out


def _log_labels(rec, name: str, demo, subtasks: Sequence[str], automatable: Sequence[bool]) -> None:
    rr = _rr()
    t = np.asarray(demo.t, dtype=np.float64)
    label = np.asarray(demo.label)
    starts = np.concatenate([[0], np.flatnonzero(np.diff(label) != 0) + 1]) if len(label) else np.zeros(0, int)
    for i in starts.tolist():
        k = int(label[i])
        what = subtasks[k] if 0 <= k < len(subtasks) else str(k)
        auto = " (automatable)" if 0 <= k < len(automatable) and automatable[k] else ""
        set_time(rec, step=i, time=float(t[i]))
        rec.log("log/subtasks", rr.TextLog(f"{name}: subtask {k} {what!r}{auto}", level="INFO"))
    for ev in demo.events:
        i = int(min(max(np.searchsorted(t, ev.time), 0), len(t) - 1))
        set_time(rec, step=i, time=float(ev.time))
        text = ev.kind + (f" [{ev.arm}]" if ev.arm else "") + (f": {ev.detail}" if ev.detail else "")
        rec.log("log/events", rr.TextLog(f"{name}: {text}", level="INFO"))


# ------------------------------------------------------------------------------------------------ models
def _arm_of(dim_names: Sequence[str], where: str) -> str:
    arms = {str(n).split("/", 1)[0] for n in dim_names if "/" in str(n)}
    if len(arms) != 1:
        raise LapsimError(f"{where}: field 'dim_names' {list(dim_names)} does not name one arm ('{{arm}}/...')")
    return arms.pop()


def _ellipsoid(cov: np.ndarray, k_sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes (k sigma along the principal axes) and the xyzw quaternion of the axes."""
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(V, dtype=np.float64).reshape(-1))
    return k_sigma * np.sqrt(np.maximum(w, 0.0)), np.array([q[1], q[2], q[3], q[0]])


def _replay_joint_model(rec, scene, path: Path, name: str, dims: Sequence[str], traj: np.ndarray, t: np.ndarray,
                        arm: str, layout: Layout) -> None:
    """A learned joint trajectory on the robot (``world/replay/{name}``, shown by default), its tool-tip path
    by forward kinematics (``world/task/{name}/{arm}``, task frame) and that path's x, y, z series."""
    rr = _rr()
    missing = [n for n in dims if n not in scene.actuated_joint_names]
    if missing:
        raise LapsimError(f"{path}: the model's joints {missing} are not actuated joints of scene "
                          f"{scene.name!r}; pass --scene")
    qadr, moved = _split_bodies(scene, dims)
    rate = 1.0 / max(float(np.median(np.diff(t))), 1e-9) if len(t) > 1 else MAX_POSE_RATE
    _replay(rec, scene, name, traj, qadr, moved, t, rate)
    layout.visible_replay = name
    m, d = scene.model, scene.data
    saved = d.qpos.copy()
    tips = np.empty((len(t), 3))
    try:
        for i in range(len(t)):
            d.qpos[qadr] = traj[i]
            mujoco.mj_kinematics(m, d)
            tips[i] = scene.tip_pose(arm)[0]
    finally:
        d.qpos[:] = saved
        mujoco.mj_kinematics(m, d)
    color = ARM_COLORS[layout.arms.index(arm) % len(ARM_COLORS)] if arm in layout.arms else ARM_COLORS[0]
    rec.log(f"world/task/{name}/{_part(arm)}", rr.LineStrips3D([tips], radii=0.001, colors=color,
                                                              labels=[f"{name} tool tip"]), static=True)
    _series(rec, f"plots/tip/{_part(arm)}/{name}", tips, np.arange(len(t)), t,
            [f"x {name}", f"y {name}", f"z {name}"], XYZ_COLORS, width=3.0)


def _log_gmr(rec, model, path: Path, scene, layout: Layout) -> None:
    rr = _rr()
    dims = list(model.dim_names_)
    arm = _arm_of(dims, str(path))
    t, mean, cov = model.trajectory()
    sd = np.sqrt(np.maximum(np.einsum("tii->ti", cov), 0.0))
    steps = np.arange(len(t))
    short = [d.split("/", 1)[1] for d in dims]
    tip_space = all(s in ("tip_x", "tip_y", "tip_z") for s in short) and len(short) == 3
    group = "tip" if tip_space else "joints"
    base = f"plots/{group}/{_part(arm)}/gmr"
    _series(rec, f"{base}/mean", mean, steps, t, [f"{s} GMR mean" for s in short], JOINT_COLORS if not tip_space
            else XYZ_COLORS, width=3.0)
    _series(rec, f"{base}/upper", mean + 2 * sd, steps, t, [f"{s} +2 sigma" for s in short],
            JOINT_COLORS if not tip_space else XYZ_COLORS, width=0.8)
    _series(rec, f"{base}/lower", mean - 2 * sd, steps, t, [f"{s} -2 sigma" for s in short],
            JOINT_COLORS if not tip_space else XYZ_COLORS, width=0.8)
    if arm not in layout.arms:
        layout.arms.append(arm)
    a = layout.arms.index(arm)
    color = ARM_COLORS[a % len(ARM_COLORS)]
    pri = np.asarray(model.priors_)
    if tip_space:
        halves, quats = zip(*[_ellipsoid(np.asarray(model.covariances_)[k, 1:, 1:]) for k in range(len(pri))])
        labels = [f"k={k} t={model.means_[k, 0]:.2f}s prior={pri[k]:.2f}" for k in range(len(pri))]
        rec.log(f"world/task/gmm/{_part(arm)}", rr.Ellipsoids3D(
            half_sizes=np.array(halves), centers=np.asarray(model.means_)[:, 1:], quaternions=np.array(quats),
            colors=color, labels=labels, fill_mode="MajorWireframe"), static=True)
        rec.log(f"world/task/gmr/{_part(arm)}", rr.LineStrips3D([mean], radii=0.001, colors=color,
                                                                labels=["GMR mean"]), static=True)
        layout.joints = False
    elif scene is not None:
        _replay_joint_model(rec, scene, path, "gmr", dims, mean, t, arm, layout)
    rec.log("log/events", rr.TextLog(f"GMR model {path.name}: K={len(pri)} components, {len(dims)} dimensions "
                                     f"({', '.join(dims)}), {len(t)} samples over {t[-1]:.2f} s", level="INFO"),
            static=True)


def _arm_name(arm, ds, scene) -> str:
    if isinstance(arm, str):
        return arm
    for src in (ds, scene):
        arms = tuple(getattr(src, "arms", ()) or ())
        if arms and 0 <= int(arm) < len(arms):
            return str(arms[int(arm)])
    return f"arm{int(arm)}"


def _log_path(rec, arm: str, layout: Layout, what: str, pos: np.ndarray, quat: np.ndarray | None, t: np.ndarray,
              label: str) -> None:
    rr = _rr()
    if arm not in layout.arms:
        layout.arms.append(arm)
    color = ARM_COLORS[layout.arms.index(arm) % len(ARM_COLORS)]
    rec.log(f"world/task/{what}/{_part(arm)}", rr.LineStrips3D([pos], radii=0.001, colors=color, labels=[label]),
            static=True)
    if quat is not None and len(pos) > 1:
        idx = np.unique(np.linspace(0, len(pos) - 1, 12).round().astype(int))
        vec = []
        for i in idx:
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, np.asarray(quat[i], dtype=np.float64) / np.linalg.norm(quat[i]))
            vec.append(R.reshape(3, 3)[:, 2] * 0.01)
        rec.log(f"world/task/{what}/{_part(arm)}/tool_axis", rr.Arrows3D(origins=pos[idx], vectors=np.array(vec),
                                                                          colors=color), static=True)
    _series(rec, f"plots/tip/{_part(arm)}/{what}", pos, np.arange(len(pos)), t,
            [f"x {label}", f"y {label}", f"z {label}"], XYZ_COLORS, width=3.0)


def _log_recognizer(rec, model, path: Path, ds, layout: Layout) -> None:
    rr = _rr()
    from lapsim.learn.adapters import segment_pairs

    rec.log("log/events", rr.TextLog(
        f"completion recognizer {path.name}: {model.n_states_manual_} manual + {model.n_states_auto_} automatic "
        f"states, beta={model.beta}, subtask {model.subtask_}", level="INFO"), static=True)
    if ds is None:
        return
    manual, automated, s = segment_pairs(ds, subtask=model.subtask_, arms=model.arms)
    layout.theta = True
    names = _unique_names(ds.demos)
    t_all = []
    for demo, name, man, aut in zip(ds.demos, names, manual, automated):
        label = np.asarray(demo.label)
        b = int(np.flatnonzero(label == s + 1)[0])
        a0, e = b - len(man), b + len(aut)
        t = np.asarray(demo.t, dtype=np.float64)[a0:e]
        theta = model.theta(np.concatenate([man, aut]))
        _series(rec, f"plots/theta/{_part(name)}", theta, np.arange(a0, e), t, [f"theta {name}"], [ARM_COLORS[1]])
        hit = model.detect(np.concatenate([man, aut]))
        truth = float(demo.t[b])
        set_time(rec, step=b, time=truth)
        if hit is None:
            msg = f"{name}: completion of subtask {s} not recognised (true end {truth:.2f} s)"
        else:
            msg = (f"{name}: completion of subtask {s} recognised at {t[hit]:.2f} s (true end {truth:.2f} s, "
                   f"delay {t[hit] - truth:+.2f} s)")
        rec.log("log/events", rr.TextLog(msg, level="INFO"))
        t_all += [t[0], t[-1]]
    if t_all:
        tt = np.array([min(t_all), max(t_all)])
        _series(rec, "plots/theta/beta", np.full(2, float(model.beta)), np.array([0, 1]), tt, ["beta (threshold)"],
                [(120, 120, 120)])


def log_model(rec, path: str | Path, ds=None, scene=None, n_demos: int | None = 5) -> Layout:
    """A learned model file (see the module docstring); ``ds``: a demonstration set to overlay (its first
    ``n_demos``) and to run a recognizer on (all of it); ``scene``: a loaded Scene (default: inferred). A
    whole-task model (``task_model``) draws every part: the scene and the set once, then each part's model."""
    from lapsim.learn import load

    from lapsim.learn._persist import check_model_robot
    from lapsim.sim.robots import ROBOTS

    path = Path(path)
    model = load(path)
    check_model_robot(model, path, {name: (r.arms, r.joints) for name, r in ROBOTS.items()})
    if model.model_kind == "task_model":
        return _log_task_model(rec, model, path, ds, scene, n_demos)
    layout = Layout(arms=list(ds.arms) if ds is not None else [], title=f"{model.model_kind} model {path.name}")
    return _log_part(rec, model, path, ds, scene, n_demos, layout)


def _log_task_model(rec, model, path: Path, ds, scene, n_demos: int | None) -> Layout:
    layout = Layout(arms=list(ds.arms) if ds is not None else list(model.arms),
                    title=f"task model {path.name} ({model.method}, {len(model.parts)} parts)")
    if scene is None:
        scene = resolve_scene(None, ds, list(model.arms))
    if ds is not None:
        layout = _merge(log_demoset(rec, ds, scene=scene, n_demos=n_demos), layout)
    elif scene is not None:  # the arms a joint-space part replays move; the rest is static
        joints = [n for part in model.parts for n in (getattr(part.model, "dim_names_", None) or
                                                       getattr(part.model, "feature_names_", None) or [])
                  if n in scene.actuated_joint_names]
        _static_scene(rec, scene, _split_bodies(scene, joints)[1] if joints else set())
    for part in model.parts:
        tag = "" if part.subtask is None else f"subtask{int(part.subtask)}"
        _log_part(rec, part.model, path, None, scene, n_demos, layout, tag=tag, scene_done=True)
    rec.log("log/events", _rr().TextLog(
        f"task model {path.name}: {model.method} of task {model.task}, parts "
        + ", ".join(p.arm + ("" if p.subtask is None else f"/subtask {p.subtask}") for p in model.parts)
        + (f"; still arms {', '.join(model.still_arms)}" if model.still_arms else ""), level="INFO"), static=True)
    return layout


def _log_part(rec, model, path: Path, ds, scene, n_demos: int | None, layout: Layout, *, tag: str = "",
              scene_done: bool = False) -> Layout:
    """One estimator's drawing; ``tag`` names a part's entities (a subtask), ``scene_done``: the scene and the
    set are drawn already (a part of a task model)."""
    kind = model.model_kind
    suffix = f"_{tag}" if tag else ""
    if kind == "gmr":
        arm = _arm_of(model.dim_names_, str(path))
        if scene is None:
            scene = resolve_scene(None, ds, [arm])
        if scene_done:
            pass
        elif ds is not None:
            layout = _merge(log_demoset(rec, ds, scene=scene, n_demos=n_demos), layout)
        elif scene is not None:
            qadr_names = [n for n in model.dim_names_ if n in scene.actuated_joint_names]
            moved = _split_bodies(scene, qadr_names)[1] if qadr_names else set()
            _static_scene(rec, scene, moved)
        _log_gmr(rec, model, path, scene, layout)
    elif kind == "curve_average":
        arm = _arm_name(model.arm, ds, scene)
        if scene is None:
            scene = resolve_scene(None, ds, [arm])
        if not scene_done:
            layout = _prefix_set(rec, ds, scene, layout, n_demos)
        avg = model.average_
        rate = model.rate_ or 1.0
        _log_path(rec, arm, layout, "average" + suffix, avg[:, :3], avg[:, 3:7] if avg.shape[1] == 7 else None,
                  np.arange(len(avg)) / float(rate), "average" + (f" {tag}" if tag else ""))
        rec.log("log/events", _rr().TextLog(f"averaged motion {path.name}: {model.n_curves_} curves, "
                                            f"{len(avg)} samples, subtask {model.subtask}", level="INFO"), static=True)
    elif kind == "keypoints":
        arm = str(model.arm_) if model.arm_ is not None else "arm0"
        if scene is None:
            scene = resolve_scene(None, ds, [arm])
        if not scene_done:
            layout = _prefix_set(rec, ds, scene, layout, n_demos)
        traj = np.asarray(model.generalized_trajectory_, dtype=np.float64)
        t = np.asarray(model.generalized_time_, dtype=np.float64)
        names = list(model.feature_names_ or [f"x{i}" for i in range(traj.shape[1])])
        if model.space_ == "tip":
            _log_path(rec, arm, layout, "keypoints" + suffix, traj[:, :3], None, t, "key-point trajectory")
        else:
            if arm not in layout.arms:
                layout.arms.append(arm)
            _series(rec, f"plots/joints/{_part(arm)}/keypoints{suffix}", traj, np.arange(len(t)), t,
                    [f"{n.split('/', 1)[-1]} key points" for n in names], JOINT_COLORS, width=3.0)
            if scene is not None and all(n in scene.actuated_joint_names for n in names):
                _replay_joint_model(rec, scene, path, "keypoints" + suffix, names, traj, t, arm, layout)
    elif kind == "completion_recognizer" and not scene_done:
        layout = _prefix_set(rec, ds, scene, layout, n_demos)
        _log_recognizer(rec, model, path, ds, layout)
        if ds is None:
            layout.scene = False
    else:
        raise LapsimError(f"{path}: field 'kind' is {kind!r}; lapsim review reads gmr, curve_average, keypoints, "
                          "completion_recognizer and task_model models")
    return layout


def _merge(base: Layout, extra: Layout) -> Layout:
    base.title = extra.title
    for a in extra.arms:
        if a not in base.arms:
            base.arms.append(a)
    return base


def _prefix_set(rec, ds, scene, layout: Layout, n_demos: int | None) -> Layout:
    if ds is not None:
        return _merge(log_demoset(rec, ds, scene=scene, n_demos=n_demos), layout)
    if scene is not None:
        _static_scene(rec, scene, set())
    else:
        rec.log("world/task", _rr().Transform3D(translation=[0.0, 0.0, 0.0]), static=True)
    return layout


# ------------------------------------------------------------------------------------------------ entry
def _kind_of(path: str) -> str:
    from lapsim.sim.scene import scene_names

    p = Path(path)
    if p.is_dir():
        return "demos"
    if p.is_file():
        if p.suffix.lower() == ".npz":
            return "model"
        raise LapsimError(f"{path}: not a demonstration set folder, a model file (.npz) or a scene name")
    if path in scene_names():
        return "scene"
    raise LapsimError(f"{path}: no such file or folder, and not a scene name (scenes: {', '.join(scene_names())})")


def review(path: str | Path, out: str | Path, *, camera: bool = False, camera_every: int = 5,
           n_demos: int | None = 5, scene: str | None = None, demoset: str | Path | None = None,
           verify: bool = False) -> dict[str, Any]:
    """Write the recording of ``path`` (a set folder, a model file or a scene name) to ``out`` (.rrd).

    Returns a summary dict: ``out``, ``kind``, ``bytes``, ``seconds``. ``verify``: check the file with
    ``rerun rrd verify`` before it replaces ``out``."""
    from lapsim.demos import load_set
    from lapsim.sim import load_scene

    t0 = _time.perf_counter()
    path = str(path)
    kind = _kind_of(path)
    check_output(Path(out))  # a bad output path fails before any work
    if n_demos is not None and int(n_demos) < 1:
        raise LapsimError(f"--demos must be >= 1 (or 0 for all), got {n_demos}")
    if int(camera_every) < 1:
        raise LapsimError(f"--camera-every must be >= 1, got {camera_every}")
    ds = load_set(path) if kind == "demos" else (load_set(demoset) if demoset is not None else None)
    sc = load_scene(scene) if scene is not None else None
    with ReviewRecording(out, name=f"lapsim review {Path(path).name}", verify=verify) as rr_file:
        rec = rr_file.rec
        if kind == "scene":
            layout = log_scene(rec, load_scene(path) if sc is None else sc, camera=camera)
        elif kind == "demos":
            layout = log_demoset(rec, ds, scene=sc, n_demos=n_demos, camera=camera, camera_every=camera_every)
        else:
            layout = log_model(rec, path, ds=ds, scene=sc, n_demos=n_demos)
        rr_file.blueprint = default_blueprint(layout)
    size = Path(out).stat().st_size
    return {"out": str(out), "kind": kind, "bytes": int(size), "seconds": _time.perf_counter() - t0}
