"""The tasks' scripted oracles over many seeds: success rates, performance times, which success
criterion failed, and the statistical properties of the synthetic subjects (the checks that used to be
50-seed tests; the test suite keeps their quick forms on a few seeds).

Performance ``k`` of a task: subject ``S1``/``S2``/``S3`` in turn (``SUBJECTS[k % 3]``), the operator seeded
with ``k``, variability on, the scene's tissue and props jittered with seed ``k``, recorded at the task's
own rate. Each success criterion is read from the physics state at the end of the performance, beside
the task's own verdict (``Task.success``), so a failure names what went wrong.

Each task's row of checks (``CHECKS``) states a property over the whole run with its threshold; the
suite's exit status is 1 when one fails. The statistics of the subjects need at least
``MIN_SEEDS_FOR_STATISTICS`` seeds; on fewer they are reported, not judged.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from lapsim.tasks import get_task, task_names

SUBJECTS = ("S1", "S2", "S3")
#: mean performance time (s) the oracle should keep near: the papers' figures or the trainer's 25-40 s. The
#: running suture's is paper 002's (/work/shared/papers/002_*, section VI: "in average ... 64 seconds for the
#: suturing task", three stitches on a suturing pod, with and without HMC) +- 14 s, as the pin task's [35, 60] s holds its 48 s
MEAN_TIME = {"tissue_division": (20.0, 45.0), "clip_deployment": (20.0, 45.0), "pin_transfer": (35.0, 60.0),
             "running_suture": (50.0, 78.0)}
#: success rate the oracles promise over 50 seeds
MIN_SUCCESS_RATE = 0.95
#: performances with a missed grasp and a retry expected in 50 (the closing jaws counted on these arms)
MISSED_GRASPS = {"tissue_division": (1, ("left",)), "pin_transfer": (3, None), "running_suture": (3, None)}
#: each subtask's duration varies between performances by more than this (sd / mean)
SUBTASK_VARIATION = {"pin_transfer": 0.05, "running_suture": 0.03}


# ------------------------------------------------------------------------------------------ criteria
def criteria(task, scene) -> dict[str, bool]:
    """Each success criterion of ``task`` read from the scene's physics state (``Task.criteria``)."""
    return task.criteria(scene)


# ------------------------------------------------------------------------------------------ one run
def _closings(jaw: np.ndarray, open_at: float = 0.5, closed_at: float = 0.25) -> int:
    """How often a recorded jaw angle goes from above ``open_at`` to below ``closed_at`` rad."""
    n, armed = 0, bool(jaw[0] > open_at)
    for q in jaw:
        if q > open_at:
            armed = True
        elif armed and q < closed_at:
            n, armed = n + 1, False
    return n


def perform_seed(task_name: str, seed: int) -> dict:
    """Performance ``seed`` of the task (see the module docstring): outcome, criteria and statistics."""
    from lapsim.errors import LapsimError
    from lapsim.operators.subjects import Operator, subject
    from lapsim.tasks.base import perform

    task = get_task(task_name)
    name = SUBJECTS[seed % len(SUBJECTS)]
    scene = task.make_scene(seed)
    t0 = time.perf_counter()
    row = {"task": task_name, "seed": seed, "subject": name, "failure": ""}
    try:
        demo = perform(task, Operator(subject(name), seed), scene=scene, jitter_seed=seed)
    except LapsimError as exc:  # OracleFailure, SimulationUnstable: the performance could not go on
        demo = None
        row["failure"] = f"{type(exc).__name__}: {exc}"
    row["wall_s"] = time.perf_counter() - t0
    row["criteria"] = criteria(task, scene)
    row["sim_s"] = float(scene.time)
    if demo is None:
        row.update(success=False, finished=False, time_s=float(scene.time))
        return row
    row.update(success=bool(demo.success), finished=bool(demo.meta["finished"]), time_s=float(demo.t[-1]),
               variability=bool(demo.meta["variability"]))
    if not row["finished"] and not row["failure"]:
        row["failure"] = f"not finished within {task.max_duration:g} s"
    row["subtask_s"] = [float(np.sum(demo.label == k) / demo.meta["rate"]) for k in range(len(task.subtasks))]
    arms = (MISSED_GRASPS.get(task_name, (0, None))[1]) or demo.arms
    grasps = [e.time for e in demo.events if e.kind == "grasp" and e.arm in arms]
    # closings up to the last grasp (0.5 s after it, the jaw's recorded angle lags): a closing after it
    # grasps nothing by design (the trainer tasks' grasper lets go and shuts its jaws on the way out)
    upto = demo.t <= (max(grasps) + 0.5 if grasps else np.inf)
    row["closings"] = sum(_closings(demo.jaw[upto, demo.arms.index(a)]) for a in arms)
    row["grasps"] = len(grasps)
    # swing span: pitch and yaw range over the performance, per arm (the laparoscopic trainer papers)
    row["swing"] = [float(np.ptp(demo.joints(arm)[:, :2], axis=0).mean()) for arm in demo.arms]
    return row


# ------------------------------------------------------------------------------------------ the checks
#: the statistics of the subjects (missed grasps, spreads, swing) are judged from this many seeds on;
#: below, their values are reported with ``ok`` None
MIN_SEEDS_FOR_STATISTICS = 20


def _check(name: str, value: float, rule: str, ok: bool, applies: bool = True) -> dict:
    return {"check": name, "value": float(value), "rule": rule, "ok": bool(ok) if applies else None}


def checks(task_name: str, runs: list[dict]) -> list[dict]:
    """The task's statistical properties over ``runs`` (the former 50-seed tests), each with its rule."""
    n = len(runs)
    stats = n >= MIN_SEEDS_FOR_STATISTICS
    ok = [r for r in runs if r["success"]]
    out = [_check("success rate", len(ok) / max(n, 1), f">= {MIN_SUCCESS_RATE:.0%}",
                  len(ok) >= np.ceil(MIN_SUCCESS_RATE * n))]
    if ok:
        lo, hi = MEAN_TIME[task_name]
        mean = float(np.mean([r["time_s"] for r in ok]))
        out.append(_check("mean time of successes (s)", mean, f"in [{lo:g}, {hi:g}]", lo <= mean <= hi))
    done = [r for r in runs if "closings" in r]
    retried = [r for r in done if r["closings"] > r["grasps"]]
    if task_name in MISSED_GRASPS:  # missed grasps and retries happen; nearly all of those still succeed
        want = max(1, int(round(MISSED_GRASPS[task_name][0] * n / 50)))
        out.append(_check("performances with a missed grasp", len(retried), f">= {want}", len(retried) >= want, stats))
        if retried:
            good = sum(r["success"] for r in retried)
            out.append(_check("of those, succeeded", good, f">= {len(retried) - 1}", good >= len(retried) - 1, stats))
    if task_name in SUBTASK_VARIATION and len(done) >= 2:  # every subtask's duration varies
        durs = np.array([r["subtask_s"] for r in done])
        cv = float(np.min(durs.std(axis=0) / np.maximum(durs.mean(axis=0), 1e-9)))
        lim = SUBTASK_VARIATION[task_name]
        out.append(_check("least subtask-duration variation (sd/mean)", cv, f"> {lim:g}", cv > lim, stats))
    robot = get_task(task_name).robot
    by = {s: [r["swing"] for r in done if r["subject"] == s] for s in SUBJECTS}
    if robot == "laptrainer" and by["S2"] and by["S3"]:  # the papers: S2 controls the swing more closely
        ratio = float(np.max(np.mean(by["S2"], axis=0) / np.mean(by["S3"], axis=0)))
        out.append(_check("swing span S2/S3 (worse arm)", ratio, "< 0.9", ratio < 0.9, stats))
    return out


def summarise(task_name: str, runs: list[dict]) -> dict:
    """One table row: successes/N, time mean +- sd, wall time, per-criterion failures, failed checks."""
    n = len(runs)
    ok = [r for r in runs if r["success"]]
    times = np.array([r["time_s"] for r in ok]) if ok else np.zeros(0)
    names = list(runs[0]["criteria"]) if runs else []
    failed = {c: sum(1 for r in runs if not r["criteria"].get(c, False)) for c in names}
    unfinished = sum(1 for r in runs if not r.get("finished", False))
    result = checks(task_name, runs)
    return {"task": task_name, "n": n, "successes": len(ok), "success": f"{len(ok)}/{n}",
            "time_mean_s": float(times.mean()) if ok else None,
            "time_sd_s": float(times.std(ddof=1)) if len(ok) > 1 else None,
            "time": f"{times.mean():.1f} +- {times.std(ddof=1) if len(ok) > 1 else 0.0:.1f}" if ok else "-",
            "wall_s_per_run": float(np.mean([r["wall_s"] for r in runs])) if runs else None,
            "unfinished": unfinished,
            "criterion_failures": failed,
            "failures": ", ".join(f"{c}: {k}" for c, k in failed.items() if k) or "-",
            "failed_checks": ", ".join(c["check"] for c in result if c["ok"] is False) or "-",
            "checks": result,
            "runs": runs}


def _perform(args) -> dict:
    return perform_seed(*args)


def run(seeds: int = 50, tasks: list[str] | None = None, workers: int | None = None) -> list[dict]:
    """Performances ``0 .. seeds-1`` of each task (default: all), in ``workers`` processes (default: up
    to 2); one summary row per task."""
    tasks = list(tasks or task_names())
    jobs = [(t, k) for t in tasks for k in range(int(seeds))]
    workers = workers or max(1, min(2, os.cpu_count() or 1))
    if workers == 1:
        results = [_perform(j) for j in jobs]
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            results = list(pool.map(_perform, jobs))
    return [summarise(t, [r for r in results if r["task"] == t]) for t in tasks]


COLUMNS = ["task", "success", "time", "wall_s_per_run", "unfinished", "failures", "failed_checks"]
HEADERS = ["task", "successes/N", "time (s) mean +- sd", "wall s/run", "unfinished", "criterion failures",
           "failed checks"]
CHECK_COLUMNS = ["task", "check", "value", "rule", "ok"]
