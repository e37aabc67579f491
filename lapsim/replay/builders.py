"""Plans (:mod:`lapsim.replay.plan`) from learned models, demonstrations and trajectory mappings.

:func:`plan_from_gmr` (GMR means, one model per instrument, both arms on a common 100 Hz time base; a model
shorter than the other holds its last mean: GMR is not extrapolated), :func:`plan_from_keypoints` (the
generalized trajectory in joint space, or in tip space through IK), :func:`plan_from_averages` (averaged
Cartesian motions, one :class:`~lapsim.learn.averaging.CurveAverager` per subtask and arm, chained in subtask
order; their jaw is the demonstration set's mean jaw over that subtask, each demonstration's jaw over the
subtask resampled to the average's length in normalised time and averaged sample by sample, since an averaged
motion carries no jaw), :func:`plan_from_demo` (a recorded demonstration's own joint trajectory) and
:func:`make_plan` (any of these, chosen by what it is given). The robot and task a model was learned for
(its file's header, the model, or the arms it names) go with the plan, so a replay on another scene is refused.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from lapsim.errors import LapsimError
from lapsim.replay.plan import CONTROL_RATE, CartesianSegment, JointSegment, Plan
from lapsim.replay.sources import unwrap

__all__ = ["make_plan", "plan_from_gmr", "plan_from_keypoints", "plan_from_averages", "plan_from_demo",
           "plan_from_task_model", "task_model_items", "mean_jaw_profile"]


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
    """The robot (:data:`lapsim.sim.robots.ROBOT_ARMS`) whose arms these are; None when none has them all."""
    from lapsim.sim.robots import ROBOT_ARMS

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
        raise LapsimError(f"{where}: its dimensions span arms {sorted(arms)}; replay plays one model per "
                          "instrument: learn one per arm (lapsim learn DEMOS --method M --arm A), or the whole-task "
                          "model that holds one per arm (lapsim learn DEMOS --method M, without --arm)")
    return arms.pop(), joints



def plan_from_gmr(models: Sequence[Any]) -> Plan:
    """One GMR model per instrument (joint space), both arms on a common 100 Hz time base."""
    from lapsim.learn.gmr import GMRModel

    items = [unwrap(m) for m in (models if isinstance(models, (list, tuple)) else [models])]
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
                       rate: float | None = None, jaws: Mapping | None = None) -> Plan:
    """Averaged Cartesian motions (CurveAverager, one per subtask and arm), chained in subtask order.

    ``relative=False`` plays each average where it was demonstrated (task frame); ``True`` plays its
    normalised motion from the tool-tip pose at the moment the subtask starts (Eq. 4). The jaw of every
    segment is the set's mean jaw over the subtask (:func:`mean_jaw_profile`); without ``demoset`` it is
    ``jaws[(arm, subtask)]`` where given (a whole-task model's stored profile, resampled), else it holds.
    """
    from lapsim.learn.averaging import CurveAverager

    items = [unwrap(m) for m in (models if isinstance(models, (list, tuple)) else [models])]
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
            stored = (jaws or {}).get((arm, k))
            if demoset is not None:
                jaw[arm] = mean_jaw_profile(demoset, arm, k, tau)
            elif stored is not None:
                jaw[arm] = _resample_rows(np.asarray(stored, dtype=np.float64).reshape(-1, 1), tau)[:, 0]
            else:
                jaw[arm] = None
        label_name = names[k] if k < len(names) else f"subtask {k}"
        source = f"mean jaw of the set over subtask {k} (time-normalised)" if demoset is not None else (
            "the model's stored mean jaw of the set" if any(j is not None for j in jaw.values()) else "held")
        segments.append(CartesianSegment(t=np.arange(tau) / r, pos=pos, quat=quat, jaw=jaw, relative=relative,
                                         label=k, name=f"{k}: {label_name}", jaw_source=source))
    robot = robot or _robot_of_arms(a for g in by_subtask.values() for a in g)
    return Plan(segments, robot=robot, task=task,
                description=f"averaged Cartesian motions ({'relative, Eq. 4' if relative else 'absolute'}), "
                            f"subtasks {sorted(by_subtask)}")


def plan_from_keypoints(model: Any, demoset=None, *, jaw: np.ndarray | None = None) -> Plan:
    """A key-point generalized trajectory: joint space as it is; tip space (position + orientation) via IK,
    with the set's mean jaw over the whole demonstration (held without ``demoset``)."""
    from lapsim.learn.keypoints import KeypointModel

    model, meta, where = unwrap(model)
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
        stored = jaw
        if demoset is not None:
            jaw, source = {arm: mean_jaw_profile(demoset, arm, None, t.size)}, "mean jaw of the set (time-normalised)"
        elif stored is not None:
            jaw = {arm: _resample_rows(np.asarray(stored, dtype=np.float64).reshape(-1, 1), t.size)[:, 0]}
            source = "the model's stored mean jaw of the set"
        else:
            jaw, source = {}, "held"
        seg = CartesianSegment(t=t, pos={arm: pos}, quat={arm: quat}, jaw=jaw, name=f"key points, tip space ({arm})",
                               jaw_source=source)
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


def make_plan(source: Any, *, demoset=None, relative: bool = False, closed_loop: bool = True) -> Plan:
    """A :class:`Plan` from a plan, a segment, a demonstration, one or several learned models (or
    :class:`LoadedModel` files; ``closed_loop=False``: a whole-task model as its method's open-loop plan), or a mapping ``{"t": (T,), "q": {arm: (T, n)}, "joints": {arm: names}}``."""
    from lapsim.demos import Demonstration

    from lapsim.replay.plan import ObjectPlan

    if isinstance(source, (Plan, ObjectPlan)):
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
    if any(type(unwrap(it)[0]).__name__ == "TaskModel" for it in items):
        if len(items) != 1:
            raise LapsimError("replay: a whole-task model (task_model) is played on its own; give it alone")
        return plan_from_task_model(items[0], demoset, relative=relative, closed_loop=closed_loop)
    kinds = set()
    for it in items:
        model = unwrap(it)[0]
        kinds.add(type(model).__name__)
    if kinds == {"GMRModel"}:
        return plan_from_gmr(items)
    if kinds == {"CurveAverager"}:
        return plan_from_averages(items, demoset, relative=relative)
    if kinds == {"KeypointModel"}:
        if len(items) == 1:
            return plan_from_keypoints(items[0], demoset)
        return _combine_keypoint_plans([plan_from_keypoints(it, demoset) for it in items])
    known = "GMRModel, CurveAverager, KeypointModel, TaskModel"
    raise LapsimError(f"replay: cannot combine models of kinds {sorted(kinds)}; give models of one kind ({known})")


def _on_time_base(t: np.ndarray, s_t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` (T, n) on ``s_t`` resampled onto ``t``, holding the last value past its end."""
    tq = np.clip(t, 0.0, float(s_t[-1]))
    return np.stack([np.interp(tq, s_t, values[:, j]) for j in range(values.shape[1])], axis=1)


def _combine_keypoint_plans(plans: Sequence[Plan]) -> Plan:
    """Key-point plans of different arms on one 100 Hz time base (a shorter one holds its last target)."""
    arms = [p.arms[0] for p in plans]
    if len(set(arms)) != len(arms):
        raise LapsimError(f"replay: several key-point models for the same arm ({arms})")
    kinds_seg = {type(p.segments[0]) for p in plans}
    if len(kinds_seg) != 1:
        raise LapsimError("replay: key-point models of joint space and of tip space: give models of one space")
    t_end = max(p.duration for p in plans)
    t = np.arange(int(math.floor(t_end * CONTROL_RATE + 1e-9)) + 1) / CONTROL_RATE
    robot = next((p.robot for p in plans if p.robot), None)
    task = next((p.task for p in plans if p.task), None)
    if kinds_seg == {CartesianSegment}:
        pos, quat, jaw, sources = {}, {}, {}, set()
        for p in plans:
            s, arm = p.segments[0], p.arms[0]
            pos[arm] = _on_time_base(t, s.t, s.pos[arm])
            if s.quat.get(arm) is not None:  # linear interpolation of unit quaternions, one hemisphere, renormalised
                q = np.array(s.quat[arm], dtype=np.float64)
                for r in range(1, q.shape[0]):
                    if np.dot(q[r], q[r - 1]) < 0:
                        q[r] = -q[r]
                quat[arm] = _on_time_base(t, s.t, q)
            jaw[arm] = None if s.jaw.get(arm) is None else _on_time_base(t, s.t, s.jaw[arm][:, None])[:, 0]
            sources.add(s.jaw_source)
        seg = CartesianSegment(t=t, pos=pos, quat=quat, jaw=jaw, name="key points, tip space (" + ", ".join(arms) + ")",
                               jaw_source="; ".join(sorted(sources)))
        return Plan([seg], robot=robot, task=task, description="key-point generalized trajectories, tip space")
    q, joints = {}, {}
    for p in plans:
        s, arm = p.segments[0], p.arms[0]
        q[arm] = _on_time_base(t, s.t, s.q[arm])
        joints[arm] = s.joints[arm]
    return Plan([JointSegment(t=t, q=q, joints=joints, name="key points, joint space")], robot=robot, task=task,
                description="key-point generalized trajectories, joint space")


def task_model_items(source: Any) -> list:
    """A whole-task model's parts as :class:`~lapsim.replay.sources.LoadedModel` items (each part's meta with
    the bundle's robot and task), and their stored jaw profiles keyed by (arm, subtask)."""
    from lapsim.replay.sources import LoadedModel

    bundle, meta, where = unwrap(source)
    bundle._check_fitted()
    items, jaws = [], {}
    for i, part in enumerate(bundle.parts):
        part_meta = dict(getattr(part.model, "meta_", None) or {})
        for key in ("robot", "task"):
            if getattr(bundle, key, None):
                part_meta[key] = getattr(bundle, key)
        label = f"{where}: part {i} ({part.label})"
        items.append(LoadedModel(label, type(part.model).model_kind, part.model, part_meta))
        jaws[(part.arm, part.subtask)] = part.jaw
    return items, jaws


def plan_from_task_model(source: Any, demoset=None, *, relative: bool = False, closed_loop: bool = True) -> Plan:
    """A whole-task model (:class:`~lapsim.learn.task_model.TaskModel`): its GMR parts on one time base
    (:func:`plan_from_gmr`), its key-point parts per arm on one time base, or its averages chained per
    subtask through IK (:func:`plan_from_averages`); the jaw of the Cartesian parts is the profile stored in
    the model (the set's mean jaw when it was learned), or ``demoset``'s when given.

    A TP-GMM model, and (``closed_loop``, the default) a model learned on a set with object frames, is an
    :class:`~lapsim.replay.plan.ObjectPlan`: played closed loop, its paths re-anchored on the objects where the
    scene has them (``closed_loop=False``: the method's own open-loop plan, the baseline)."""
    from lapsim.replay.paths import has_anchors

    items, jaws = task_model_items(source)
    kinds = {it.kind for it in items}
    where = unwrap(source)[2]
    if kinds == {"tpgmm"} or (closed_loop and has_anchors(unwrap(source)[0]) and not relative):
        from lapsim.replay.plan import ObjectPlan

        return ObjectPlan(unwrap(source)[0], where)
    if len(kinds) != 1:
        raise LapsimError(f"{where}: the whole-task model mixes part kinds {sorted(kinds)}")
    kind = kinds.pop()
    if kind == "gmr":
        plan = plan_from_gmr(items)
    elif kind == "curve_average":
        plan = plan_from_averages(items, demoset, relative=relative, jaws=jaws)
    else:
        parts = unwrap(source)[0].parts
        plans = [plan_from_keypoints(it, demoset, jaw=part.jaw) for it, part in zip(items, parts)]
        plan = plans[0] if len(plans) == 1 else _combine_keypoint_plans(plans)
    plan.description = f"whole-task model {where}: {plan.description}"
    return plan
