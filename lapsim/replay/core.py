"""Learned trajectories executed headless on a task's scene and judged by the physics.

A :class:`Plan` is a sequence of segments played one after the other:

* a :class:`JointSegment` holds joint targets ``q[arm]`` (T, n) of some joints of some arms on a time base
  ``t`` (s). The control loop runs at :data:`CONTROL_RATE` (100 Hz): the control period from simulated time
  ``s`` to ``s + 1/100`` commands ``q(s + 1/100)``, linearly interpolated in time (the value the actuators
  should hold at the end of the period). Joints a segment does not name hold their targets; the jaw (the
  trainer's ``handle``, the PSM's ``jaw``) is an ordinary joint here, so a GMR fitted on all five trainer
  joints carries its handle channel along;
* a :class:`CartesianSegment` holds tool-tip poses (task frame, position + wxyz quaternion) per arm, absolute
  or relative (``relative=True``: the displacement ``T_t - T_1`` and rotation change ``R_t R_1^-1`` of an
  averaged motion, executed from the tool-tip pose at the segment's start by Eq. 4 of paper 002,
  :func:`lapsim.learn.averaging.execute_relative`), and a jaw profile per arm (or None: the jaw holds). When
  the segment starts, every pose is solved by damped-least-squares IK (:class:`lapsim.sim.kinematics.ArmIK`),
  each warm-started from the previous solution (the first from the arm's actual joint positions), inside the
  joint limits; the joint solutions are then played like a joint segment. A pose the IK cannot reach within
  ``ik_tol_pos`` / ``ik_tol_rot`` (after a second try with random restarts) is an IK failure: recorded with its
  time and residual errors, and (``on_unreachable="error"``, the default) the replay stops with a
  :class:`LapsimError` that names it.

Before each segment the commanded joints are checked against the scene's joint ranges: a target outside the
range by more than ``limit_tol`` (5 %) of the joint's span is a trajectory the scene cannot reach (a
LapsimError, or recorded under ``on_unreachable="report"`` and clipped); smaller excursions, and any jaw target
past the jaw's stops (a regression's mean of a closed jaw dips below 0), are clipped and counted. When a
segment's first target is away from where the arm is, a smooth transition (joint speed at most 1 rad/s or
0.05 m/s) is played first. After the last segment the targets hold for ``settle`` seconds and the task's own
``success(scene)`` decides. A simulation that goes unstable (NaN, MuJoCo warning) ends the replay; the result
says so (``unstable``, ``reason``) and counts as a failure.

Tracking error: at the end of every control period the commanded joint targets are compared with the actual
joint positions (hinges in degrees, slides in mm, the jaw separately) and the commanded tool tip with the
actual one (mm). The commanded tip is the Cartesian target for Cartesian segments and the forward kinematics
of the commanded joints for joint segments.

Where plans come from: :func:`plan_from_gmr` (GMR means, one model per instrument, both arms on a common
100 Hz time base; a model shorter than the other holds its last mean: GMR is not extrapolated),
:func:`plan_from_keypoints` (the generalized trajectory in joint space, or in tip space through IK),
:func:`plan_from_averages` (averaged Cartesian motions, one :class:`~lapsim.learn.averaging.CurveAverager`
per subtask and arm, chained in subtask order; their jaw is the demonstration set's mean jaw over that
subtask, each demonstration's jaw over the subtask resampled to the average's length in normalised time and
averaged sample by sample, since an averaged motion carries no jaw), and :func:`plan_from_demo` (a recorded
demonstration's own joint trajectory).
"""

from __future__ import annotations

import hashlib
import math
import time as _time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from lapsim.errors import LapsimError, SimulationUnstable
from lapsim.io import json_ready

__all__ = [
    "CONTROL_RATE", "JointSegment", "CartesianSegment", "Plan", "LoadedModel", "ReplayResult", "ReplaySummary",
    "load_models", "make_plan", "plan_from_gmr", "plan_from_keypoints", "plan_from_averages", "plan_from_demo",
    "mean_jaw_profile", "replay", "replay_many", "jitter_seeds", "resolve_task",
]

CONTROL_RATE = 100.0  # Hz: joint targets are sent at this rate
JAW_JOINTS = ("handle", "jaw")
ROBOT_ARMS = {"laptrainer": ("left", "right"), "davinci": ("psm1", "psm2")}
_MAX_HINGE_SPEED = 1.0  # rad/s, transitions between segments
_MAX_SLIDE_SPEED = 0.05  # m/s
_MAX_LISTED = 20  # failures / violations listed in a result (all are counted)


# ============================================================================================ plans


def _check_time(t, where: str) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if t.size < 1:
        raise LapsimError(f"{where}: the time base t is empty")
    if not np.all(np.isfinite(t)):
        raise LapsimError(f"{where}: the time base t contains NaN or infinite values")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        raise LapsimError(f"{where}: the time base t must be strictly increasing")
    return t - t[0]


def _check_rows(a, n_t: int, width: int | None, where: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1 and width is None:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] != n_t or (width is not None and a.shape[1] != width):
        want = f"({n_t}, {width if width is not None else 'n'})"
        raise LapsimError(f"{where}: expected shape {want} (one row per time), got {a.shape}")
    if not np.all(np.isfinite(a)):
        row = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
        raise LapsimError(f"{where}: NaN or infinite value at sample {row}")
    return a


@dataclass
class JointSegment:
    """Joint targets: ``q[arm]`` (T, len(joints[arm])) on ``t`` (T,) s; ``label`` (T,) subtask or None."""

    t: np.ndarray
    q: dict
    joints: dict
    label: np.ndarray | None = None
    name: str = "joint trajectory"

    def __post_init__(self):
        where = f"joint segment {self.name!r}"
        self.t = _check_time(self.t, where)
        if not isinstance(self.q, Mapping) or not self.q:
            raise LapsimError(f"{where}: q must map arm names to (T, n) arrays")
        if set(self.q) != set(self.joints):
            raise LapsimError(f"{where}: q names arms {sorted(self.q)} but joints names {sorted(self.joints)}")
        q, joints = {}, {}
        for arm, qa in self.q.items():
            names = tuple(str(j) for j in self.joints[arm])
            if len(set(names)) != len(names) or not names:
                raise LapsimError(f"{where}: joints of arm {arm!r} must be distinct names, got {names}")
            q[str(arm)] = _check_rows(qa, self.t.size, len(names), f"{where}, q[{arm!r}]")
            joints[str(arm)] = names
        self.q, self.joints = q, joints
        if self.label is not None:
            self.label = np.asarray(self.label).reshape(-1).astype(np.int64)
            if self.label.size != self.t.size:
                raise LapsimError(f"{where}: label has {self.label.size} entries for {self.t.size} times")

    @property
    def duration(self) -> float:
        return float(self.t[-1])


@dataclass
class CartesianSegment:
    """Tool-tip poses per arm, task frame: ``pos[arm]`` (T, 3) m, ``quat[arm]`` (T, 4) wxyz or None (position
    only), ``jaw[arm]`` (T,) rad or None (the jaw holds); ``relative``: Eq. 4 from the pose at the start."""

    t: np.ndarray
    pos: dict
    quat: dict = field(default_factory=dict)
    jaw: dict = field(default_factory=dict)
    relative: bool = False
    label: int | None = None
    name: str = "Cartesian motion"
    jaw_source: str = "held"

    def __post_init__(self):
        where = f"Cartesian segment {self.name!r}"
        self.t = _check_time(self.t, where)
        if not isinstance(self.pos, Mapping) or not self.pos:
            raise LapsimError(f"{where}: pos must map arm names to (T, 3) arrays")
        pos, quat, jaw = {}, {}, {}
        for arm, p in self.pos.items():
            arm = str(arm)
            pos[arm] = _check_rows(p, self.t.size, 3, f"{where}, pos[{arm!r}]")
            qa = (self.quat or {}).get(arm)
            if qa is not None:
                qa = _check_rows(qa, self.t.size, 4, f"{where}, quat[{arm!r}]")
                norm = np.linalg.norm(qa, axis=1)
                if np.any(norm < 1e-9):
                    raise LapsimError(f"{where}: quat[{arm!r}] has a zero quaternion")
                qa = qa / norm[:, None]
            quat[arm] = qa
            ja = (self.jaw or {}).get(arm)
            jaw[arm] = None if ja is None else _check_rows(np.reshape(ja, (-1, 1)), self.t.size, 1,
                                                                    f"{where}, jaw[{arm!r}]")[:, 0]
        extra = set(self.quat or {}) | set(self.jaw or {})
        if extra - set(pos):
            raise LapsimError(f"{where}: quat/jaw name arms without positions: {sorted(extra - set(pos))}")
        self.pos, self.quat, self.jaw = pos, quat, jaw
        self.relative = bool(self.relative)

    @property
    def duration(self) -> float:
        return float(self.t[-1])


@dataclass
class Plan:
    """Segments played in order, with the robot and task they were learned for (None: unknown)."""

    segments: list
    robot: str | None = None
    task: str | None = None
    description: str = ""

    def __post_init__(self):
        self.segments = list(self.segments)
        if not self.segments:
            raise LapsimError("replay plan: it has no segment")
        for s in self.segments:
            if not isinstance(s, (JointSegment, CartesianSegment)):
                raise LapsimError(f"replay plan: a segment must be a JointSegment or CartesianSegment, got "
                                  f"{type(s).__name__}")

    @property
    def arms(self) -> tuple[str, ...]:
        out: list[str] = []
        for s in self.segments:
            for arm in (s.q if isinstance(s, JointSegment) else s.pos):
                if arm not in out:
                    out.append(arm)
        return tuple(out)

    @property
    def duration(self) -> float:
        return float(sum(s.duration for s in self.segments))

    def summary(self) -> dict[str, Any]:
        return {
            "description": self.description, "robot": self.robot, "task": self.task, "arms": list(self.arms),
            "duration_s": self.duration, "n_segments": len(self.segments),
            "segments": [{"name": s.name, "kind": "joint" if isinstance(s, JointSegment) else "cartesian",
                          "duration_s": s.duration, "samples": int(s.t.size),
                          **({} if isinstance(s, JointSegment) else
                             {"relative": s.relative, "jaw": s.jaw_source, "label": s.label})}
                         for s in self.segments],
        }


# ------------------------------------------------------------------------------------ model files


@dataclass
class LoadedModel:
    """A model file read by :func:`load_models`: its path, kind, the estimator and the header's meta."""

    path: str
    kind: str
    model: Any
    meta: dict


_TRAJECTORY_KINDS = ("gmr", "keypoints", "curve_average")


def load_models(paths: Iterable[str | Path]) -> list[LoadedModel]:
    """Read model files (GMR, key points, curve averages). Another schema version, another kind, a damaged
    file: a LapsimError naming the file and the field."""
    from lapsim.learn._persist import load_model

    out = []
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise LapsimError(f"{p}: no such model file")
        _, meta, kind = load_model(p)
        if kind == "gmr":
            from lapsim.learn.gmr import GMRModel as cls
        elif kind == "keypoints":
            from lapsim.learn.keypoints import KeypointModel as cls
        elif kind == "curve_average":
            from lapsim.learn.averaging import CurveAverager as cls
        else:
            raise LapsimError(f"{p}: field 'kind' is {kind!r}; replay plays trajectory models "
                              f"({', '.join(_TRAJECTORY_KINDS)})")
        out.append(LoadedModel(str(p), kind, cls.load(p), dict(meta)))
    if not out:
        raise LapsimError("replay: no model file given")
    return out


def _origin(obj: Any, meta: Mapping | None) -> dict[str, str | None]:
    """Robot and task a model was learned for, where the model or its file's header says it."""
    info: dict[str, str | None] = {"robot": None, "task": None}
    sources: list[Mapping] = []
    if meta:
        sources.append(meta)
        for key in ("source", "demoset", "origin"):
            if isinstance(meta.get(key), Mapping):
                sources.append(meta[key])
    for key in ("robot", "task"):
        for src in sources:
            if isinstance(src.get(key), str) and src.get(key):
                info[key] = src[key]
                break
        if info[key] is None:
            v = getattr(obj, key + "_", None)
            if isinstance(v, str) and v:
                info[key] = v
    return info


def _robot_of_arms(arms: Iterable[str]) -> str | None:
    arms = set(arms)
    for robot, names in ROBOT_ARMS.items():
        if arms and arms <= set(names):
            return robot
    return None


def _merge_origin(plan_robot, plan_task, info, where: str):
    robot, task = plan_robot, plan_task
    if info["robot"]:
        if robot and robot != info["robot"]:
            raise LapsimError(f"{where}: learned for robot {info['robot']!r}, the other models for {robot!r}")
        robot = info["robot"]
    if info["task"]:
        if task and task != info["task"]:
            raise LapsimError(f"{where}: learned for task {info['task']!r}, the other models for {task!r}")
        task = info["task"]
    return robot, task


def _split_names(names: Sequence[str], where: str) -> tuple[str, list[str]]:
    """'{arm}/{joint}' names of one arm -> (arm, [joint])."""
    arms, joints = set(), []
    for n in names:
        if "/" not in str(n):
            raise LapsimError(f"{where}: dimension {n!r} is not an '{{arm}}/{{joint}}' joint name; replay needs a "
                              "joint-space model fitted on a demonstration set")
        a, j = str(n).split("/", 1)
        arms.add(a)
        joints.append(j)
    if len(arms) != 1:
        raise LapsimError(f"{where}: its dimensions span arms {sorted(arms)}; fit one model per instrument")
    return arms.pop(), joints


def _unwrap(item) -> tuple[Any, dict | None, str]:
    if isinstance(item, LoadedModel):
        return item.model, item.meta, item.path
    return item, None, type(item).__name__


def plan_from_gmr(models: Sequence[Any]) -> Plan:
    """One GMR model per instrument (joint space), both arms on a common 100 Hz time base."""
    from lapsim.learn.gmr import GMRModel

    items = [_unwrap(m) for m in (models if isinstance(models, (list, tuple)) else [models])]
    if not items:
        raise LapsimError("replay: no GMR model given")
    robot = task = None
    arms: dict[str, tuple[Any, list[str], str]] = {}
    for model, meta, where in items:
        if not isinstance(model, GMRModel):
            raise LapsimError(f"{where}: expected a GMR model, got {type(model).__name__}")
        model._check_fitted()
        arm, joints = _split_names(model.dim_names_, where)
        if arm in arms:
            raise LapsimError(f"{where}: a second GMR model for arm {arm!r} ({arms[arm][2]} is the first)")
        info = _origin(model, meta)
        robot, task = _merge_origin(robot, task, info, where)
        arms[arm] = (model, joints, where)
    t_end = max(float(m.t_[-1]) for m, _, _ in arms.values())
    n = int(math.floor(t_end * CONTROL_RATE + 1e-9)) + 1
    t = np.arange(n) / CONTROL_RATE
    if t[-1] < t_end - 1e-12:
        t = np.append(t, t_end)
    q, joints = {}, {}
    label = None
    for arm, (model, names, where) in arms.items():
        tq = np.clip(t, float(model.t_[0]), float(model.t_[-1]))
        mean, _ = model.predict(tq)
        q[arm], joints[arm] = mean, tuple(names)
        if label is None and getattr(model, "ref_labels_", None) is not None and len(model.ref_labels_) == len(model.t_):
            idx = np.clip(np.searchsorted(model.t_, tq, side="right") - 1, 0, len(model.t_) - 1)
            label = np.asarray(model.ref_labels_)[idx]
    robot = robot or _robot_of_arms(arms)
    seg = JointSegment(t=t, q=q, joints=joints, label=label, name="GMR mean (" + ", ".join(arms) + ")")
    return Plan([seg], robot=robot, task=task, description="GMR mean, joint space: " + ", ".join(
        w for _, _, w in arms.values()))


def mean_jaw_profile(demoset, arm: str, subtask: int | None, n: int) -> np.ndarray:
    """The set's mean jaw (rad) of ``arm`` over ``subtask`` (None: the whole demonstration) on ``n`` samples:
    every demonstration's jaw over the subtask resampled to ``n`` points in normalised time, averaged."""
    demos = list(getattr(demoset, "demos", []))
    if not demos:
        raise LapsimError("demonstration set: no demonstrations to take the jaw from")
    if n < 1:
        raise LapsimError(f"mean jaw profile: n must be >= 1, got {n}")
    u = np.linspace(0.0, 1.0, int(n))
    rows = []
    for d in demos:
        a = d.arm_index(arm)
        sl = d.segment(int(subtask)) if subtask is not None else slice(None)
        jaw = np.asarray(d.jaw, dtype=np.float64)[sl, a]
        if jaw.size == 0:
            continue
        if jaw.size == 1:
            rows.append(np.full(u.size, jaw[0]))
        else:
            rows.append(np.interp(u, np.linspace(0.0, 1.0, jaw.size), jaw))
    if not rows:
        raise LapsimError(f"demonstration set: no demonstration has samples of subtask {subtask} to take the jaw of "
                          f"arm {arm!r} from")
    return np.mean(rows, axis=0)


def _resample_rows(a: np.ndarray, n: int) -> np.ndarray:
    if a.shape[0] == n:
        return a
    src = np.linspace(0.0, 1.0, a.shape[0])
    dst = np.linspace(0.0, 1.0, n)
    return np.stack([np.interp(dst, src, a[:, j]) for j in range(a.shape[1])], axis=1)


def plan_from_averages(models: Sequence[Any], demoset=None, *, relative: bool = False,
                       rate: float | None = None) -> Plan:
    """Averaged Cartesian motions (CurveAverager, one per subtask and arm), chained in subtask order.

    ``relative=False`` plays each average where it was demonstrated (task frame); ``True`` plays its
    normalised motion from the tool-tip pose at the moment the subtask starts (Eq. 4). The jaw of every
    segment is the set's mean jaw over the subtask (:func:`mean_jaw_profile`); without ``demoset`` it holds.
    """
    from lapsim.learn.averaging import CurveAverager

    items = [_unwrap(m) for m in (models if isinstance(models, (list, tuple)) else [models])]
    if not items:
        raise LapsimError("replay: no averaged motion given")
    robot = task = None
    if demoset is not None:
        robot, task = getattr(demoset, "robot", None), getattr(demoset, "task", None)
    by_subtask: dict[int, dict[str, tuple[Any, str]]] = {}
    for model, meta, where in items:
        if not isinstance(model, CurveAverager):
            raise LapsimError(f"{where}: expected an averaged motion (curve_average), got {type(model).__name__}")
        model._check_fitted()
        if model.subtask is None:
            raise LapsimError(f"{where}: field 'subtask' is missing: the average was not fitted on a subtask of a set")
        arm = model.arm
        if not isinstance(arm, str):
            arms = tuple(getattr(demoset, "arms", ())) if demoset is not None else ()
            if not arms or not 0 <= int(arm) < len(arms):
                raise LapsimError(f"{where}: field 'arm' is the index {arm!r}; give the demonstration set (--demos) "
                                  "to name it, or fit with arm=<name>")
            arm = arms[int(arm)]
        robot, task = _merge_origin(robot, task, _origin(model, meta), where)
        k = int(model.subtask)
        if arm in by_subtask.setdefault(k, {}):
            raise LapsimError(f"{where}: a second averaged motion for subtask {k}, arm {arm!r}")
        by_subtask[k][arm] = (model, where)
    segments = []
    names = tuple(getattr(demoset, "subtasks", ()) or ()) if demoset is not None else ()
    for k in sorted(by_subtask):
        group = by_subtask[k]
        rates = {float(m.rate_ if m.rate_ is not None else (rate or 0.0)) for m, _ in group.values()}
        if demoset is not None and 0.0 in rates:
            rates = {float(demoset.rate) if r == 0.0 else r for r in rates}
        if 0.0 in rates:
            raise LapsimError(f"{group[next(iter(group))][1]}: the average has no sampling rate; pass rate= or the set")
        if len(rates) != 1:
            raise LapsimError(f"subtask {k}: the averaged motions have different rates {sorted(rates)}")
        r = rates.pop()
        tau = max(int(m.length_) for m, _ in group.values())
        pos, quat, jaw = {}, {}, {}
        for arm, (m, where) in group.items():
            curve = _resample_rows(np.asarray(m.normalized_ if relative else m.average_, dtype=np.float64), tau)
            pos[arm] = curve[:, :3]
            quat[arm] = curve[:, 3:7] if curve.shape[1] == 7 else None
            jaw[arm] = mean_jaw_profile(demoset, arm, k, tau) if demoset is not None else None
        label_name = names[k] if k < len(names) else f"subtask {k}"
        source = f"mean jaw of the set over subtask {k} (time-normalised)" if demoset is not None else "held"
        segments.append(CartesianSegment(t=np.arange(tau) / r, pos=pos, quat=quat, jaw=jaw, relative=relative,
                                         label=k, name=f"{k}: {label_name}", jaw_source=source))
    robot = robot or _robot_of_arms(a for g in by_subtask.values() for a in g)
    return Plan(segments, robot=robot, task=task,
                description=f"averaged Cartesian motions ({'relative, Eq. 4' if relative else 'absolute'}), "
                            f"subtasks {sorted(by_subtask)}")


def plan_from_keypoints(model: Any, demoset=None) -> Plan:
    """A key-point generalized trajectory: joint space as it is; tip space (position + orientation) via IK,
    with the set's mean jaw over the whole demonstration (held without ``demoset``)."""
    from lapsim.learn.keypoints import KeypointModel

    model, meta, where = _unwrap(model)
    if not isinstance(model, KeypointModel):
        raise LapsimError(f"{where}: expected a key-point model, got {type(model).__name__}")
    model._check_fitted()
    if not model.rate_:
        raise LapsimError(f"{where}: the key-point model has no sampling rate (fitted on plain arrays); "
                          "replay needs one fitted on a demonstration set")
    robot, task = _merge_origin(None, None, _origin(model, meta), where)
    if demoset is not None:
        robot = robot or getattr(demoset, "robot", None)
        task = task or getattr(demoset, "task", None)
    t = np.asarray(model.generalized_time_, dtype=np.float64)
    g = np.asarray(model.generalized_trajectory_, dtype=np.float64)
    if model.space_ == "joint":
        arm, joints = _split_names(model.feature_names_ or [], where)
        seg = JointSegment(t=t, q={arm: g}, joints={arm: tuple(joints)}, name=f"key points, joint space ({arm})")
    elif model.space_ == "tip":
        arm = str(model.arm_)
        pos, quat = model.generalized_pose()
        jaw = {arm: mean_jaw_profile(demoset, arm, None, t.size)} if demoset is not None else {}
        seg = CartesianSegment(t=t, pos={arm: pos}, quat={arm: quat}, jaw=jaw, name=f"key points, tip space ({arm})",
                               jaw_source="mean jaw of the set (time-normalised)" if demoset is not None else "held")
    else:
        raise LapsimError(f"{where}: the key-point model was fitted on plain arrays (space {model.space_!r}); "
                          "replay needs one fitted on a demonstration set")
    robot = robot or _robot_of_arms([arm])
    return Plan([seg], robot=robot, task=task, description=f"key-point generalized trajectory: {where}")


def plan_from_demo(demo, arms: Sequence[str] | None = None) -> Plan:
    """A recorded demonstration's own joint trajectory (all joints of ``arms``, default all arms)."""
    names = tuple(getattr(demo, "joint_names", ()))
    demo_arms = tuple(getattr(demo, "arms", ()))
    if not names or not demo_arms:
        raise LapsimError(f"demonstration {getattr(demo, 'name', '')!r}: joint names or arms unknown")
    q, joints = {}, {}
    for arm in (arms or demo_arms):
        q[arm] = demo.joints(arm, names)
        joints[arm] = tuple(n.split("/", 1)[1] for n in names if n.split("/", 1)[0] == arm)
    meta = getattr(demo, "meta", {}) or {}
    seg = JointSegment(t=demo.t, q=q, joints=joints, label=demo.label, name=f"demonstration {demo.name!r}")
    return Plan([seg], robot=meta.get("robot") or _robot_of_arms(q), task=meta.get("task"),
                description=f"recorded joint trajectory of demonstration {demo.name!r}")


def make_plan(source: Any, *, demoset=None, relative: bool = False) -> Plan:
    """A :class:`Plan` from a plan, a segment, a demonstration, one or several learned models (or
    :class:`LoadedModel` files), or a mapping ``{"t": (T,), "q": {arm: (T, n)}, "joints": {arm: names}}``."""
    from lapsim.demos import Demonstration

    if isinstance(source, Plan):
        return source
    if isinstance(source, (JointSegment, CartesianSegment)):
        return Plan([source])
    if isinstance(source, Demonstration):
        return plan_from_demo(source)
    if isinstance(source, Mapping):
        if "t" not in source or "q" not in source or "joints" not in source:
            raise LapsimError("replay: a trajectory mapping needs 't', 'q' ({arm: (T, n)}) and 'joints' "
                              "({arm: joint names})")
        seg = JointSegment(t=source["t"], q=dict(source["q"]), joints=dict(source["joints"]),
                           label=source.get("label"))
        return Plan([seg], robot=source.get("robot"), task=source.get("task"), description="joint trajectory")
    items = list(source) if isinstance(source, (list, tuple)) else [source]
    if not items:
        raise LapsimError("replay: nothing to replay (no model given)")
    kinds = set()
    for it in items:
        model = _unwrap(it)[0]
        kinds.add(type(model).__name__)
    if kinds == {"GMRModel"}:
        return plan_from_gmr(items)
    if kinds == {"CurveAverager"}:
        return plan_from_averages(items, demoset, relative=relative)
    if kinds == {"KeypointModel"}:
        if len(items) == 1:
            return plan_from_keypoints(items[0], demoset)
        plans = [plan_from_keypoints(it, demoset) for it in items]
        arms = [p.arms[0] for p in plans]
        if len(set(arms)) != len(arms):
            raise LapsimError(f"replay: several key-point models for the same arm ({arms})")
        kinds_seg = {type(p.segments[0]) for p in plans}
        if kinds_seg == {JointSegment}:  # one per instrument: on a common time base
            t_end = max(p.duration for p in plans)
            t = np.arange(int(math.floor(t_end * CONTROL_RATE + 1e-9)) + 1) / CONTROL_RATE
            q, joints = {}, {}
            for p in plans:
                s = p.segments[0]
                arm = p.arms[0]
                tq = np.clip(t, 0.0, s.duration)
                q[arm] = np.stack([np.interp(tq, s.t, s.q[arm][:, j]) for j in range(s.q[arm].shape[1])], axis=1)
                joints[arm] = s.joints[arm]
            robot = next((p.robot for p in plans if p.robot), None)
            task = next((p.task for p in plans if p.task), None)
            return Plan([JointSegment(t=t, q=q, joints=joints, name="key points, joint space")], robot=robot,
                        task=task, description="key-point generalized trajectories, joint space")
        raise LapsimError("replay: several tip-space key-point models: replay them one at a time")
    known = "GMRModel, CurveAverager, KeypointModel"
    raise LapsimError(f"replay: cannot combine models of kinds {sorted(kinds)}; give models of one kind ({known})")


def resolve_task(name_or_task: Any):
    """A task from a task object, a task name (``tissue_division``) or a scene name
    (``laptrainer_tissue_division``)."""
    from lapsim.tasks import get_task, task_names

    if not isinstance(name_or_task, str):
        if hasattr(name_or_task, "success") and hasattr(name_or_task, "make_scene"):
            return name_or_task
        raise LapsimError(f"replay: expected a task or a task/scene name, got {type(name_or_task).__name__}")
    if name_or_task in task_names():
        return get_task(name_or_task)
    for n in task_names():
        t = get_task(n)
        if t.scene_name == name_or_task:
            return t
    scenes = [get_task(n).scene_name for n in task_names()]
    raise LapsimError(f"unknown scene {name_or_task!r} for replay; task scenes: {', '.join(scenes)} "
                      f"(or the task names {', '.join(task_names())})")


# ========================================================================================= results


def _num(x):
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None



@dataclass
class ReplayResult:
    """One replay judged by the physics. ``tracking[arm]``: RMS / max errors (hinge joints in deg, slide
    joints in mm, jaw in deg, tool tip in mm); ``ik``: solves, failures (the first ones listed with time and
    residual errors); ``limits``: clipped targets and joint-range violations; ``events``: the scene's events."""

    task: str
    scene: str
    robot: str
    jitter_seed: int | None
    scene_hash: str
    success: bool
    completed: bool
    unstable: bool
    reason: str | None
    sim_time: float
    wall_s: float
    control_steps: int
    events: list
    tracking: dict
    ik: dict
    limits: dict
    plan: dict
    initial_state: dict
    frames: list | None = field(default=None, repr=False)
    scene_obj: Any = field(default=None, repr=False)

    @property
    def tip_rms_mm(self) -> float:
        v = [a["tip_rms_mm"] for a in self.tracking.values() if a.get("tip_rms_mm") is not None]
        return max(v) if v else float("nan")

    @property
    def tip_max_mm(self) -> float:
        v = [a["tip_max_mm"] for a in self.tracking.values() if a.get("tip_max_mm") is not None]
        return max(v) if v else float("nan")

    def to_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("task", "scene", "robot", "jitter_seed", "scene_hash", "success",
                                           "completed", "unstable", "reason", "sim_time", "wall_s",
                                           "control_steps", "events", "tracking", "ik", "limits", "plan",
                                           "initial_state")}
        return json_ready(d)


@dataclass
class ReplaySummary:
    """:func:`replay_many`: every result and the success rate over the perturbed initial conditions."""

    task: str
    scene: str
    seed: int
    seeds: list
    results: list
    wall_s: float

    @property
    def n(self) -> int:
        return len(self.results)

    @property
    def successes(self) -> int:
        return int(sum(r.success for r in self.results))

    @property
    def success_rate(self) -> float:
        return self.successes / self.n if self.n else float("nan")

    def to_dict(self) -> dict[str, Any]:
        res = self.results
        tip_rms = [r.tip_rms_mm for r in res if math.isfinite(r.tip_rms_mm)]
        tip_max = [r.tip_max_mm for r in res if math.isfinite(r.tip_max_mm)]
        return json_ready({
            "task": self.task, "scene": self.scene, "seed": self.seed, "n": self.n, "successes": self.successes,
            "success_rate": self.success_rate, "n_unstable": sum(r.unstable for r in res),
            "n_incomplete": sum(not r.completed for r in res),
            "ik_failures": sum(int(r.ik["n_failures"]) for r in res),
            "tip_rms_mm_mean": float(np.mean(tip_rms)) if tip_rms else None,
            "tip_max_mm_max": float(np.max(tip_max)) if tip_max else None,
            "wall_s": self.wall_s, "seeds": list(self.seeds),
            "runs": [{"jitter_seed": r.jitter_seed, "success": r.success, "completed": r.completed,
                      "unstable": r.unstable, "reason": r.reason, "scene_hash": r.scene_hash,
                      "sim_time": r.sim_time, "tip_rms_mm": r.tip_rms_mm, "tip_max_mm": r.tip_max_mm,
                      "events": [f"{e['kind']}@{e['time']:.2f}" for e in r.events]} for r in res],
        })


# ======================================================================================= execution


class _Tracker:
    """Sums of squares and maxima of the tracking errors, per arm and channel."""

    def __init__(self, arms):
        self.ss = {a: {} for a in arms}
        self.mx = {a: {} for a in arms}
        self.n = {a: {} for a in arms}

    def add(self, arm: str, channel: str, err: np.ndarray) -> None:
        err = np.abs(np.asarray(err, dtype=np.float64).reshape(-1))
        if err.size == 0:
            return
        ss, mx, n = self.ss[arm], self.mx[arm], self.n[arm]
        ss[channel] = ss.get(channel, 0.0) + float(err @ err)
        mx[channel] = max(mx.get(channel, 0.0), float(err.max()))
        n[channel] = n.get(channel, 0) + err.size

    def report(self) -> dict[str, dict[str, float | None]]:
        out = {}
        for arm in self.ss:
            d = {}
            for ch, scale in (("joint", 180.0 / math.pi), ("slide", 1000.0), ("jaw", 180.0 / math.pi),
                              ("tip", 1000.0)):
                unit = "deg" if ch in ("joint", "jaw") else "mm"
                n = self.n[arm].get(ch, 0)
                d[f"{ch}_rms_{unit}"] = math.sqrt(self.ss[arm][ch] / n) * scale if n else None
                d[f"{ch}_max_{unit}"] = self.mx[arm][ch] * scale if n else None
            out[arm] = d
        return out


def _initial_state(scene, arms) -> dict[str, Any]:
    """Where the props are at the start: a digest of the positions of every body that is not part of a robot
    arm, and the bodies' count."""
    import mujoco

    m, d = scene.model, scene.data
    ids = []
    for b in range(1, m.nbody):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""
        if not any(name.startswith(a + "/") for a in arms):
            ids.append(b)
    xpos = np.round(d.xpos[ids], 6) if ids else np.zeros((0, 3))
    return {"n_prop_bodies": len(ids), "prop_digest": hashlib.sha256(xpos.tobytes()).hexdigest()[:16]}


class _Runner:
    def __init__(self, task, plan: Plan, scene, *, settle: float, on_unreachable: str, limit_tol: float,
                 ik_tol_pos: float, ik_tol_rot: float, record: bool, record_every: int):
        import mujoco

        self.mj = mujoco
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
            self.jaw_idx[arm] = next((names.index(j) for j in JAW_JOINTS if j in names), None)
        self.fk = mujoco.MjData(m)
        self.tracker = _Tracker(scene.arms)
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
    def _tip_fk(self, q_cmd: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        from lapsim.sim.kinematics import site_pose

        d = self.fk
        d.qpos[:] = self.scene.data.qpos
        for arm, q in q_cmd.items():
            d.qpos[self.qadr[arm]] = q
        self.mj.mj_kinematics(self.scene.model, d)
        return {arm: site_pose(self.scene.model, d, f"{arm}/tip", frame_site=self.frame)[0] for arm in q_cmd}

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
            jaw = [k for k, j in enumerate(seg.joints[arm]) if j in JAW_JOINTS]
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
        for arm, q in targets.items():
            scene.set_targets(arm, q, clip=True)
        scene.step(self.n_ctrl)
        self.steps += 1
        if tips_cmd is None:
            tips_cmd = self._tip_fk(targets)
        for arm in scene.arms:
            err = scene.joint_positions(arm) - targets[arm]
            hinge = self.hinge[arm].copy()
            ji = self.jaw_idx[arm]
            mask = np.ones(err.size, bool)
            if ji is not None:
                mask[ji] = False
                self.tracker.add(arm, "jaw", err[ji:ji + 1])
            self.tracker.add(arm, "joint", err[mask & hinge])
            self.tracker.add(arm, "slide", err[mask & ~hinge])
            self.tracker.add(arm, "tip", np.linalg.norm(scene.tip_pose(arm)[0] - tips_cmd[arm]))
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
        scene = self.scene
        completed = unstable = False
        reason = None
        try:
            for seg in self.plan.segments:
                tips = None
                if isinstance(seg, CartesianSegment):
                    seg, tips = self._solve_cartesian(seg)
                seg = self._check_limits(seg)
                self._play(seg, tips)
            hold = {arm: scene.targets(arm) for arm in scene.arms}
            for _ in range(int(round(self.settle / self.dt_ctrl))):
                self._control_step(hold, None, None)
            completed = True
        except SimulationUnstable as exc:
            unstable, reason = True, str(exc)
        return {"completed": completed, "unstable": unstable, "reason": reason}


def _event_dict(ev) -> dict[str, Any]:
    return {"time": float(getattr(ev, "time", float("nan"))), "kind": str(getattr(ev, "kind", ev)),
            "arm": str(getattr(ev, "arm", "")), "detail": str(getattr(ev, "detail", ""))}


def _check_compatible(plan: Plan, task, scene) -> None:
    where = plan.description or "the learned trajectory"
    if plan.robot is not None and plan.robot != task.robot:
        raise LapsimError(f"{where}: learned on the robot {plan.robot!r}, but the scene {scene.name!r} of task "
                          f"{task.name!r} has the robot {task.robot!r}")
    if plan.task is not None and plan.task != task.name:
        raise LapsimError(f"{where}: learned for the task {plan.task!r}, not {task.name!r}")
    missing = [a for a in plan.arms if a not in scene.arms]
    if missing:
        raise LapsimError(f"{where}: arm(s) {', '.join(missing)} not in the scene {scene.name!r} (robot "
                          f"{task.robot!r}, arms {', '.join(scene.arms)}): a model for another robot")
    for seg in plan.segments:
        if isinstance(seg, JointSegment):
            for arm, names in seg.joints.items():
                for j in names:
                    scene.joint_index(arm, j)


def replay(source: Any, task: Any, *, jitter_seed: int | None = None, demoset=None, relative: bool = False,
           settle: float = 1.0, on_unreachable: str = "error", limit_tol: float = 0.05, ik_tol_pos: float = 1e-3,
           ik_tol_rot: float = 0.05, record: bool = False, record_every: int = 4) -> ReplayResult:
    """Play ``source`` (a :class:`Plan`, learned models, a demonstration, a trajectory mapping; see
    :func:`make_plan`) on ``task``'s scene (``jitter_seed``: perturbed tissue and prop positions; None: the
    nominal scene) and judge it by the task's own success check. ``demoset``: where averaged motions and
    tip-space key points take their jaw from; ``relative``: averaged motions by Eq. 4. ``on_unreachable``:
    "error" (a LapsimError on an IK failure or a joint-range violation) or "report" (recorded, clipped,
    played on). ``record``: keep frames (full ``qpos`` every ``record_every`` control steps) for Rerun."""
    if on_unreachable not in ("error", "report"):
        raise LapsimError(f"replay: on_unreachable must be 'error' or 'report', got {on_unreachable!r}")
    for name, v in (("settle", settle), ("limit_tol", limit_tol), ("ik_tol_pos", ik_tol_pos),
                    ("ik_tol_rot", ik_tol_rot)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise LapsimError(f"replay: {name} must be a finite number >= 0, got {v!r}")
    t0 = _time.perf_counter()
    task = resolve_task(task)
    plan = make_plan(source, demoset=demoset, relative=relative)
    if jitter_seed is not None and (not isinstance(jitter_seed, (int, np.integer)) or jitter_seed < 0):
        raise LapsimError(f"replay: jitter_seed must be a non-negative integer or None, got {jitter_seed!r}")
    scene = task.make_scene(None if jitter_seed is None else int(jitter_seed))
    _check_compatible(plan, task, scene)
    initial = _initial_state(scene, scene.arms)
    runner = _Runner(task, plan, scene, settle=settle, on_unreachable=on_unreachable, limit_tol=limit_tol,
                     ik_tol_pos=ik_tol_pos, ik_tol_rot=ik_tol_rot, record=record, record_every=record_every)
    out = runner.run()
    success = False
    if not out["unstable"]:
        try:
            success = bool(task.success(scene))
        except SimulationUnstable as exc:
            out["unstable"], out["reason"] = True, str(exc)
    if not out["completed"] and out["reason"] is None:
        out["reason"] = "the replay did not complete"
    if out["completed"] and not success and out["reason"] is None:
        out["reason"] = "the task's success check failed"
    n_ik_fail = runner.n_ik_failures
    return ReplayResult(
        task=task.name, scene=scene.name, robot=task.robot,
        jitter_seed=None if jitter_seed is None else int(jitter_seed), scene_hash=scene.scene_hash,
        success=success and out["completed"] and not out["unstable"], completed=out["completed"],
        unstable=out["unstable"], reason=out["reason"], sim_time=scene.time, wall_s=_time.perf_counter() - t0,
        control_steps=runner.steps, events=[_event_dict(e) for e in scene.events],
        tracking=runner.tracker.report(),
        ik={"n_solves": runner.ik_solves, "n_failures": n_ik_fail, "failures": runner.ik_failures,
            "max_pos_err_mm": runner.ik_max[0] * 1000.0 if runner.ik_solves else None,
            "max_rot_err_deg": math.degrees(runner.ik_max[1]) if runner.ik_solves else None,
            "tol_pos_mm": ik_tol_pos * 1000.0, "tol_rot_deg": math.degrees(ik_tol_rot)},
        limits={"n_clipped": runner.n_clipped, "n_violations": runner.n_violations, "violations": runner.violations,
                "tolerance_of_span": limit_tol},
        plan=plan.summary(), initial_state=initial, frames=runner.frames, scene_obj=scene if record else None)


def jitter_seeds(seed: int, n: int) -> list[int]:
    """``n`` distinct scene jitter seeds drawn from ``seed`` (the same seed, the same list)."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise LapsimError(f"replay: seed must be a non-negative integer, got {seed!r}")
    if not isinstance(n, (int, np.integer)) or n < 0:
        raise LapsimError(f"replay: n must be a non-negative integer, got {n!r}")
    state = np.random.SeedSequence(int(seed)).generate_state(max(2 * int(n), 1), dtype=np.uint32)
    out: list[int] = []
    for v in state:
        v = int(v) % (2**31 - 1)
        if v not in out:
            out.append(v)
        if len(out) == n:
            break
    return out


def _replay_job(job):
    plan, task_name, seed, kwargs = job
    return replay(plan, task_name, jitter_seed=seed, **kwargs)


def replay_many(source: Any, task: Any, *, n: int = 20, seed: int = 0, progress: bool = False, workers: int = 1,
                **kwargs) -> ReplaySummary:
    """:func:`replay` over ``n`` perturbed initial conditions (jitter seeds from :func:`jitter_seeds`);
    the keyword arguments go to :func:`replay`. A failing or unstable run counts as a failure. ``workers`` > 1
    runs the replays in that many processes (registered tasks only); the results are the same and in the same
    order as with one."""
    t0 = _time.perf_counter()
    task = resolve_task(task)
    plan = make_plan(source, demoset=kwargs.pop("demoset", None), relative=kwargs.pop("relative", False))
    kwargs.pop("record", None)
    if not isinstance(workers, (int, np.integer)) or workers < 1:
        raise LapsimError(f"replay: workers must be an integer >= 1, got {workers!r}")
    seeds = jitter_seeds(seed, n)
    from lapsim.tasks import task_names

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(seeds), desc=f"replay {task.name}", unit="run")
    results: list[ReplayResult] = []
    if workers > 1 and len(seeds) > 1 and task.name in task_names() and type(task).__module__.startswith("lapsim."):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ProcessPoolExecutor(max_workers=min(int(workers), len(seeds)), mp_context=ctx) as pool:
            for r in pool.map(_replay_job, [(plan, task.name, s, kwargs) for s in seeds]):
                results.append(r)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(success=f"{sum(x.success for x in results)}/{len(results)}")
    else:
        for s in seeds:
            results.append(replay(plan, task, jitter_seed=s, **kwargs))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{sum(x.success for x in results)}/{len(results)}")
    if bar is not None:
        bar.close()
    return ReplaySummary(task=task.name, scene=task.scene_name, seed=int(seed), seeds=seeds, results=results,
                         wall_s=_time.perf_counter() - t0)
