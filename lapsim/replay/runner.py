"""Replays judged by the physics: :func:`replay` plays a plan once on a task's scene (nominal or jittered)
and the task's own ``success(scene)`` decides; :func:`replay_many` does it over perturbed initial conditions
(:func:`jitter_seeds`), in one process or several. The control loop itself is :mod:`lapsim.replay.control`.
"""

from __future__ import annotations

import hashlib
import math
import time as _time
from typing import Any

import numpy as np

from lapsim.errors import LapsimError, SimulationUnstable
from lapsim.replay.builders import make_plan
from lapsim.replay.control import Controller
from lapsim.replay.closed_loop import ObjectController
from lapsim.replay.perturb import PRESETS, Perturbation, perturbed_scene
from lapsim.replay.plan import JointSegment, ObjectPlan, Plan
from lapsim.replay.results import ReplayResult, ReplaySummary
from lapsim.replay.sources import resolve_task

__all__ = ["replay", "replay_many", "jitter_seeds", "MAX_REPLAYS"]

MAX_REPLAYS = 100_000  # perturbed scenes of one replay_many (each takes seconds of simulation)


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


_NOMINAL_FRAMES: dict[str, dict] = {}  # task name -> {frame: (pos, quat)} of its nominal scene (one per process)


def _object_offsets(task, scene) -> dict[str, dict[str, float]]:
    """How far each object frame of the task sits from where the nominal scene has it at the start, read from
    the physics: ``{frame: {"shift_mm", "turn_deg"}}`` (empty for a task without object frames)."""
    from lapsim.tasks.frames import frame_reader

    try:
        now = frame_reader(task, scene)
        if task.name not in _NOMINAL_FRAMES:
            nom = frame_reader(task, task.make_scene(None))
            _NOMINAL_FRAMES[task.name] = {n: nom.pose(n) for n in nom.names}
        ref = _NOMINAL_FRAMES[task.name]
        out = {}
        for name in now.names:
            if name not in ref:
                continue
            p, q = now.pose(name)
            dot = min(1.0, abs(float(np.dot(q, ref[name][1]))))
            out[name] = {"shift_mm": float(np.linalg.norm(p - ref[name][0]) * 1000.0),
                         "turn_deg": float(np.degrees(2.0 * math.acos(dot)))}
        return out
    except LapsimError:  # a task that defines no object frames
        return {}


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
           ik_tol_rot: float = 0.05, record: bool = False, record_every: int = 4,
           closed_loop: dict | None = None, perturbation=None) -> ReplayResult:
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
    pert = _perturbation(perturbation)
    if pert is None:
        scene = task.make_scene(None if jitter_seed is None else int(jitter_seed))
    else:
        scene = perturbed_scene(task, None if jitter_seed is None else int(jitter_seed), pert)
    _check_compatible(plan, task, scene)
    initial = _initial_state(scene, scene.arms)
    if pert is not None:
        initial["perturbation"] = pert.to_dict() if jitter_seed is not None else None
    if jitter_seed is not None:
        initial["objects"] = _object_offsets(task, scene)
    if isinstance(plan, ObjectPlan):  # learned in the object frames: planned on this scene, closed loop
        cls = ObjectController
        if task.name == "running_suture" and not (closed_loop or {}).get("open_loop"):
            from lapsim.replay.suture import SutureController as cls  # the needle's arc as confirmed actions
        runner = cls(task, plan.bundle, scene, settle=settle, record=record, record_every=record_every,
                                  ik_tol_pos=ik_tol_pos, ik_tol_rot=ik_tol_rot, **(closed_loop or {}))
    else:
        runner = Controller(task, plan, scene, settle=settle, on_unreachable=on_unreachable, limit_tol=limit_tol,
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
        failed = task.failed_criteria(scene)
        out["reason"] = ("the task's success check failed: " + "; ".join(f"not {c}" for c in failed)) if failed \
            else "the task's success check failed"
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
        plan=plan.summary(), initial_state=initial, frames=runner.frames, scene_obj=scene if record else None,
        closed_loop=({"n_replans": runner.n_replans, "misses": runner.misses, "retries": runner.retries,
                      **({"carries": runner.carries} if hasattr(runner, "carries") else {}),
                      **({"placements": runner.placements} if getattr(runner, "placements", None) else {})}
                     if isinstance(runner, ObjectController) else None),
        planned=({"planned": runner.planned, "executed": runner.executed}
                 if isinstance(runner, ObjectController) and record else None))


def _perturbation(p):
    """None (the builders' jitter alone), a :class:`Perturbation`, a preset name or a dict of its fields."""
    if p is None or isinstance(p, Perturbation):
        return p
    if isinstance(p, str):
        if p not in PRESETS:
            raise LapsimError(f"replay: unknown perturbation {p!r}; choose {', '.join(PRESETS)}")
        return PRESETS[p]
    if isinstance(p, dict):
        try:
            return Perturbation(**p).check()
        except TypeError as exc:
            raise LapsimError(f"replay: perturbation: {exc}") from None
    raise LapsimError(f"replay: perturbation must be a Perturbation, a preset name or a dict, got {type(p).__name__}")


def jitter_seeds(seed: int, n: int) -> list[int]:
    """``n`` distinct scene jitter seeds drawn from ``seed`` (the same seed, the same list)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise LapsimError(f"replay: seed must be a non-negative integer below 2**63, got {seed!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= MAX_REPLAYS:
        raise LapsimError(f"replay: n must be an integer in [0, {MAX_REPLAYS}], got {n!r}")
    if n == 0:
        return []
    state = np.random.SeedSequence(int(seed)).generate_state(2 * int(n), dtype=np.uint32)
    out: list[int] = []
    seen: set[int] = set()
    for v in state:
        v = int(v) % (2**31 - 1)
        if v not in seen:
            seen.add(v)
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
    from lapsim.cluster import engine_in_use

    engine = engine_in_use()  # --cluster: one Ray task per perturbed scene, results in seed order
    if engine is not None and seeds and task.name in task_names() and type(task).__module__.startswith("lapsim."):
        for r in engine.imap(_replay_job, [(plan, task.name, s, kwargs) for s in seeds]):
            results.append(r)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{sum(x.success for x in results)}/{len(results)}")
    elif workers > 1 and len(seeds) > 1 and task.name in task_names() and type(task).__module__.startswith("lapsim."):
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
