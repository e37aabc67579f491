"""The whole-task form of ``lapsim learn`` (the default of ``--method gmr``, ``keypoints`` and ``average``
when neither ``--arm`` nor ``--subtask`` is given): every part of the task fitted with the per-arm /
per-subtask fit of :mod:`lapsim.commands.learn` and written as one
:class:`~lapsim.learn.task_model.TaskModel` file.

- ``gmr``: one GMR per arm over the whole demonstrations (what ``--arm A`` fits, for every arm);
- ``keypoints``: one key-point model per arm (``--arm A``, for every arm), with the set's mean jaw of that arm;
- for both, an arm that never moves in any demonstration (:func:`still_arms`: the da Vinci pin transfer's
  psm2) gets no part; the bundle lists it in ``still_arms`` and a replay holds it where it starts;
- ``tpgmm``: one task-parameterized GMM (:class:`~lapsim.learn.tpgmm.TPGMMModel`) of the tool-tip position per
  subtask and moving arm, in two frames: the tip's pose when the subtask starts and the pose of the object the
  subtask acts on (:func:`lapsim.tasks.frames.subtask_frames`; a subtask on no object: the start frame alone),
  both taken at the subtask's first sample of every demonstration; with it the mean orientation seen from each
  frame, the set's mean jaw and the subtask's mean duration. It needs a set with object frames (schema 2);
- ``average``: one curve average per subtask and arm (``--arm A --subtask K``, for every pair), each with the
  set's mean jaw of that arm over that subtask (the jaw :func:`lapsim.replay.builders.mean_jaw_profile`
  gives a replay with ``--demos``), so the file replays without the set.

The report holds the parts (arm, subtask and each part's own report). ``--trajectory-csv FILE.csv`` writes
one CSV per part beside FILE: ``FILE_{arm}.csv`` (gmr, keypoints) or ``FILE_{arm}_subtask{k}.csv`` (average),
each as the single model's CSV would be; the report's ``outputs.trajectory_csv`` lists them.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any, Callable


__all__ = ["TASK_METHODS", "fit_task_model", "task_summary_lines", "part_csv_paths", "still_arms", "task_anchors"]

_ANCHOR_JAW_SAMPLES = 50  # samples of each subtask's mean jaw in a bundle's anchors

#: the methods whose default output is a whole-task bundle
TASK_METHODS = ("gmr", "keypoints", "average", "tpgmm")


def _tag(arm: str, k: int | None) -> str:
    return arm if k is None else f"{arm}_subtask{k}"


def part_csv_paths(csv_path: Path, ds, method: str) -> list[Path]:
    """The per-part CSV files of ``--trajectory-csv csv_path`` for a bundle (in the order of the parts)."""
    suffix = csv_path.suffix or ".csv"
    stem = csv_path.name[: -len(csv_path.suffix)] if csv_path.suffix else csv_path.name
    return [csv_path.with_name(f"{stem}_{_tag(arm, k)}{suffix}") for arm, k in _parts(ds, method)]


def still_arms(ds) -> list[str]:
    """Arms whose joints (jaw included) hold the same values in every sample of every demonstration (the
    da Vinci pin transfer's psm2): a GMR or key-point part of such an arm has no motion to model, and a replay
    holds it where it starts. The test is GMR's own constant-dimension test on the arm's columns."""
    import numpy as np

    out = []
    for arm in ds.arms:
        cols = [i for i, n in enumerate(ds.joint_names) if str(n).split("/", 1)[0] == arm]
        x = np.concatenate([np.asarray(d.qpos, dtype=np.float64)[:, cols] for d in ds.demos], axis=0)
        jaw = np.concatenate([np.asarray(d.jaw, dtype=np.float64)[:, d.arm_index(arm)] for d in ds.demos])[:, None]
        x = np.concatenate([x, jaw], axis=1)
        span = np.abs(x).max(axis=0)
        if np.all(x.std(axis=0) <= 1e-12 * np.maximum(span, 1.0)):
            out.append(arm)
    return out


def _parts(ds, method: str) -> list[tuple[str, int | None]]:
    if method == "average":
        return [(arm, k) for k in range(len(ds.subtasks)) for arm in ds.arms]
    still = still_arms(ds)
    if method == "tpgmm":
        return [(arm, k) for k in range(len(ds.subtasks)) for arm in ds.arms if arm not in still]
    moving = [arm for arm in ds.arms if arm not in still]
    return [(arm, None) for arm in (moving or ds.arms)]  # every arm still: the fit says there is no motion


def fit_task_model(ds, method: str, fit: Callable, **kw) -> tuple[Any, dict, list, dict]:
    """Fit every part of the task with ``fit`` (the per-arm fit of ``lapsim learn``); returns (the
    :class:`~lapsim.learn.task_model.TaskModel`, the report's fields, each part's CSV data in the order of
    :func:`part_csv_paths`, the figures, named per part)."""
    from lapsim.learn.task_model import TaskModel, TaskPart
    from lapsim.replay.builders import mean_jaw_profile

    timings = kw.pop("timings")
    parts, reports, figs, csvs = [], [], {}, []
    total_fit = 0.0
    for arm, k in _parts(ds, method):
        sub_timings: dict[str, float] = {}
        model, extra, csv, part_figs = fit(ds, k, arm=arm, timings=sub_timings, **kw)
        csvs.append(csv)
        total_fit += sub_timings.get("fit", 0.0)
        jaw = None
        if method == "average":
            jaw = mean_jaw_profile(ds, arm, k, int(model.length_))
        elif method == "keypoints" and model.space_ == "tip":
            jaw = mean_jaw_profile(ds, arm, None, int(len(model.generalized_time_)))
        quat, info = extra.pop("_quat", None), extra.pop("_info", None)
        if method == "tpgmm":
            jaw = mean_jaw_profile(ds, arm, k, int(quat.shape[0]))
        parts.append(TaskPart(model=model, arm=arm, subtask=k, jaw=jaw, quat=quat, info=info))
        tag = _tag(arm, k)
        for name, payload in part_figs.items():
            stem, _, ext = name.rpartition(".")
            figs[f"{stem}_{tag}.{ext}" if method != "gmr" else name] = payload
        reports.append({"arm": arm, "subtask": None if k is None else {"index": k, "name": ds.subtasks[k]},
                        "kind": type(model).model_kind, "jaw": jaw is not None, "report": extra,
                        "timings_s": sub_timings})
    timings["fit"] = total_fit
    still = sorted(set(ds.arms) - {p.arm for p in parts})
    bundle = TaskModel(parts, task=ds.task, robot=ds.robot, rate=float(ds.rate), method=method, arms=list(ds.arms),
                       subtasks=list(ds.subtasks), still_arms=still, anchors=task_anchors(ds, parts, method))
    extra = {"form": "task_model", "model_kind": TaskModel.model_kind, "arms": list(ds.arms),
             "subtasks": list(ds.subtasks), "still_arms": still, "n_parts": len(parts), "parts": reports}
    return bundle, extra, csvs, figs


def task_anchors(ds, parts, method: str) -> dict | None:
    """The object frames a closed-loop replay re-anchors a gmr / keypoints / average bundle's paths on
    (:attr:`lapsim.learn.task_model.TaskModel.anchors`): per moving arm and subtask the object's mean pose at
    the subtask's start in the demonstrations (:func:`lapsim.learn.adapters.object_anchor`), and the subtasks'
    mean phases (:func:`~lapsim.learn.adapters.subtask_phases`). None for a set without object frames (a
    schema 1 set: the bundle replays open loop) and for tpgmm (its parts hold their frames)."""
    if method == "tpgmm" or not getattr(ds, "has_frames", False):
        return None
    from lapsim.learn.adapters import object_anchor, subtask_phases
    from lapsim.replay.builders import mean_jaw_profile
    frames = _subtask_frames(ds)
    arms = list(dict.fromkeys(p.arm for p in parts))
    entries = []
    for k in range(len(ds.subtasks)):
        frame = frames[k] if frames[k] in tuple(ds.frame_names) else None
        for arm in arms:
            entry = {"arm": arm, "subtask": k, **object_anchor(ds, k, arm, frame, grasp_frames=frames)}
            # the set's mean jaw over the subtask (time-normalised within it): a key-point path learns no jaw,
            # and the whole demonstration's mean jaw does not keep time with its key-point-aligned path
            entry["jaw"] = [float(v) for v in mean_jaw_profile(ds, arm, k, _ANCHOR_JAW_SAMPLES)]
            entries.append(entry)
    return {"phases": subtask_phases(ds), "parts": entries}


@functools.lru_cache(maxsize=8)
def _nominal_scene(task_name: str):
    """The nominal scene of a registered task (what the subtask-frame rules read: a pin's goal target), or None."""
    from lapsim.tasks import get_task, task_names

    return get_task(task_name).make_scene(None) if task_name in task_names() else None


def _subtask_frames(ds) -> list:
    """The object frame of each subtask of ``ds``, with the task's nominal scene: without it the rules cannot name
    the target a "Pin pinK" subtask acts on (its goal is in the scene's layout), and the placements were learned
    in the start frame alone, so a learned release landed where the transport happened to end."""
    from lapsim.tasks.frames import subtask_frames

    return subtask_frames(ds.task, ds.subtasks, scene=_nominal_scene(str(ds.task)))


def task_summary_lines(rep: dict) -> list[str]:
    """The printed lines of a bundle's report (after the first)."""
    out = [f"  whole-task model: {rep['n_parts']} parts ({rep['method']}) covering arms {', '.join(rep['arms'])}"
           + (f" and subtasks 0..{len(rep['subtasks']) - 1}" if rep["method"] == "average" else "")
           + (f"; arm(s) {', '.join(rep['still_arms'])} never move in the demonstrations and hold their pose"
              if rep.get("still_arms") else "")]
    for p in rep["parts"]:
        r = p["report"]
        where = p["arm"] + ("" if p["subtask"] is None else f", subtask {p['subtask']['index']} "
                                                              f"({p['subtask']['name']})")
        if rep["method"] == "gmr":
            rms = r["rms"]["per_instrument"][p["arm"]]
            rot = "-" if rms["rotational_deg"] is None else f"{rms['rotational_deg']:.3f} deg"
            lin = "-" if rms["translation_mm"] is None else f"{rms['translation_mm']:.3f} mm"
            out.append(f"  {where}: K = {r['K']}, RMS (Eq. 14) rotational {rot}, translation {lin}")
        elif rep["method"] == "tpgmm":
            out.append(f"  {where}: TP-GMM K = {r['K']} in frames {', '.join(r['frame_names'])}, "
                       f"{r['n_demos']} demonstrations, {r['duration_s']:.2f} s")
        elif rep["method"] == "keypoints":
            out.append(f"  {where}: {r['n_states']} HMM states, cumulative RMSE {r['cumulative_rmse']['generalized']:.4g}")
        else:
            out.append(f"  {where}: average of {r['n_curves']} curves, {r['length']} samples")
    return out


def learn_tpgmm(ds, k, *, arm, space, primitives, pca, seed, timings, want_figures, params):
    """One TP-GMM part (arm ``arm`` over subtask ``k``) of ``lapsim learn --method tpgmm``: the fit of
    :func:`fit_task_model`'s ``fit`` (the whole task only; ``--arm``/``--subtask`` are refused earlier)."""
    import time

    import numpy as np

    from lapsim.errors import LapsimError
    from lapsim.learn.adapters import object_part_data
    from lapsim.learn.tpgmm import TPGMMModel
    ds.require_frames("--method tpgmm (a model in the object frames)")
    frames = _subtask_frames(ds)
    frame = frames[k]
    if frame is not None and frame not in ds.frame_names:
        raise LapsimError(f"{ds.path}: subtask {k} ({ds.subtasks[k]}) acts on object frame {frame!r}, which the "
                          f"set does not hold (frames: {', '.join(ds.frame_names)}); re-record the set")
    data = object_part_data(ds, k, arm, frame, grasp_frames=frames)
    shortest = min(x.shape[0] for x in data.positions)
    opts = {"n_components": int(max(1, min(4, shortest // 3))), "reg_covar": 1e-8, "random_state": int(seed)}
    opts.update(params or {})
    t0 = time.perf_counter()
    try:
        model = TPGMMModel(**opts)
    except TypeError as exc:
        raise LapsimError(f"--param: {exc}") from None
    model.fit(data.positions, data.frames, frame_names=data.frame_names,
              names=[f"{arm}/tip_x", f"{arm}/tip_y", f"{arm}/tip_z"], units=["m", "m", "m"])
    timings["fit"] = time.perf_counter() - t0
    mean, _ = model.predict(data.frames[0])  # the reproduction for the first demonstration's frames
    info = {"frame": frame, "duration_s": float(np.mean(data.durations)), "path_mm": data.path_mm,
            "n_demos": len(data.positions), "expects": data.expects}
    if data.held_frame is not None:
        info.update(held_frame=data.held_frame, held_offset=data.held_offset)
    extra = {**model.report(), **info, "demo_names": data.demo_names, "_quat": data.quat_local, "_info": info}
    t = model.t_ * info["duration_s"]
    return model, extra, (t, mean, [f"{arm}/tip_x", f"{arm}/tip_y", f"{arm}/tip_z"]), {}
