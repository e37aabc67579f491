"""The human-machine collaboration experiment of paper 002 (section VI, Table III): ``lapsim reproduce hmc-table``.

The pin task and the running suture, each performed by the synthetic operator (the task's scripted oracle
driven by an :class:`lapsim.operators.subjects.Operator` of the demonstration set's subject and seed):

- **manual**: the operator performs every subtask; the master manipulators follow every motion of the tools
  (3:1 scaling, clutching when the hand nears the edge of the master's workspace;
  :class:`lapsim.operators.master.MasterConsole`);
- **HMC**: the same operator with :class:`lapsim.envs.collaboration.CollaborationWrapper`: the operator performs
  the manual subtasks; when the recognizer finds a manual subtask complete, the learned averaged motion of the
  next subtask executes relative to the tool tip (Eq. 4) and the operator's hand stays still meanwhile; the
  operator's own script for that automated subtask is skipped (its remaining commands are dropped once the
  automation ends), and the operator goes on with the next manual subtask from where the tool is.

Both conditions run through the same loop (a :class:`lapsim.envs.core.LapsimEnv` at the task's control rate,
the master model updated after every control step and sampled at the set's rate, as
:func:`lapsim.tasks.base.perform` does); a performance ends when the operator's script has ended and the task's
own success check holds, or fails when the script ends (or gives up) without it, or at ``max_duration``.

Protocol ``"loo"`` (default): leave-one-out over the set: for each demonstration k the recognizers and motions
are fitted on the other demonstrations, and both conditions are performed with demonstration k's subject and
operator seed (so the manual run repeats demonstration k). Protocol ``"new"``: fit on every demonstration and
perform with ``n_new`` fresh seeds.

Reported per task, beside the paper: the standard deviation of the analysed master's positions per axis
(mm; pin task: the right master manipulator, suture: the left; averaged over the runs; Table III), the travelled
distance of that master (mm) and its reduction factor manual / HMC (the paper: 4 and 1.3), clutch events,
success, task time (the paper: 48 s and 64 s, similar in both conditions), and the recognition delay (trigger
time minus the instant the operator started the automatable subtask: mean and max over the correct triggers;
triggers before that instant are counted as early, subtasks without a trigger as missed).
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from lapsim.commands.reproduce._common import _fmt_paired
from lapsim.demos import shipped_sets_dir
from lapsim.errors import LapsimError
from lapsim.io import json_ready

#: paper 002, Table III (mm), section VI (travel reduction, times in s)
PAPER = {
    "pin_transfer": {"master": "right", "manual_sd": (55.4, 50.4, 22.1), "hmc_sd": (10.6, 19.9, 23.1),
                     "reduction": 4.0, "time": 48.0},
    "running_suture": {"master": "left", "manual_sd": (17.7, 21.4, 38.3), "hmc_sd": (12.1, 16.7, 23.2),
                       "reduction": 1.3, "time": 64.0},
}
TASKS = ("pin_transfer", "running_suture")
DEFAULT_SETS = ("pin_transfer", "running_suture")  # the shipped sets of these tasks (lapsim.demos.shipped_sets_dir)


class _DeferredEnd:
    """A task whose success check holds only once ``allow_end`` is set (the operator's script has ended), so
    that the environment does not terminate before the performance is over; everything else is the task's."""

    def __init__(self, task):
        self._task = task
        self.allow_end = False

    def success(self, scene) -> bool:
        return bool(self.allow_end and self._task.success(scene))

    def __getattr__(self, name):
        return getattr(self._task, name)


def _sync_script(oracle, env, arm: str) -> None:
    """Set the oracle's commanded joint state of ``arm`` to the tool's present targets (where the learned
    motion left it), so that the operator's next move starts there instead of where the dropped script would
    have put the tool."""
    sc = getattr(env.unwrapped.scene, "active_script", None)
    if sc is not None and arm in sc.q:
        sc.resync(arm, env.targets()[env.arm_slices[arm]])


def analysed_arm(task, scene) -> str:
    """The arm whose master Table III analyses: the right tool for the pin task (its only tool, ``task.arm``),
    the left tool for the suture (the scene's ``tissue["left_arm"]``)."""
    if task.name == "pin_transfer":
        return str(task.arm)
    return str(scene.spec.tissue["left_arm"])


def perform_condition(task_name: str, subject_name: str, seed: int, models=None, *, rate: float | None = None,
                      jitter_seed: int | None = None, delta: float = 1.0, beta: float = 0.9,
                      takeover: bool = True) -> dict[str, Any]:
    """One performance, manual (``models=None``) or with collaboration (``models``: a
    :class:`lapsim.envs.collaboration.CollaborationModels`). Returns the analysed master's positions (m), the
    outcome, the time, the clutch count and the recognition triggers with their delays. ``takeover``: on the
    running suture, the machine's takeover is confirmed and performed on the physics
    (:class:`lapsim.replay.suture.SutureTakeover`) instead of playing the learned motion as it is."""
    from lapsim.envs.core import LapsimEnv
    from lapsim.operators.subjects import Operator, subject
    from lapsim.tasks import get_task
    from lapsim.tasks.base import Sampler
    from lapsim.replay.suture import takeover_for
    from lapsim.tasks.motion import OracleFailure

    task = get_task(task_name)
    proxy = _DeferredEnd(task)
    env = LapsimEnv(proxy, jitter=False)
    executor = takeover_for(task_name, task.control_rate) if (models is not None and takeover) else None
    w = env if models is None else models.wrap(env, delta=delta, beta=beta, executor=executor)
    collab = models is not None
    try:
        w.reset(options={"jitter_seed": jitter_seed})
        scene = env.scene
        masters = {arm: task.master_model() for arm in scene.arms}
        sampler = Sampler(scene, masters)
        operator = Operator(subject(subject_name), seed)
        oracle = task.oracle(scene, operator)
        automatable = task.automatable
        rate = float(rate or task.rate)
        period = 1.0 / rate
        next_sample = 0.0
        zeros = np.zeros(env.n_actuated, dtype=np.float32)
        clutch = sampler.update_masters(0.0, {})
        label = 0
        boundaries: dict[int, float] = {}
        finished, failure, held = False, None, False
        info: dict = {}
        n_clutch = 0
        was_clutching = False
        while True:
            if scene.time + 1e-9 >= next_sample:
                sampler.sample(label)
                next_sample += period
            if scene.time > task.max_duration:
                failure = failure or f"stopped at the task's max_duration ({task.max_duration:g} s)"
                break
            auto_mode = collab and w.mode == "automatic"
            if auto_mode:
                action = zeros
            elif any(clutch.values()):
                action = zeros if held else env.action_for_targets({a: scene.joint_positions(a) for a in scene.arms})
                held = True
            else:
                held = False
                cmd = None
                while not finished:
                    try:
                        c = next(oracle)
                    except StopIteration:
                        finished = True
                        break
                    except OracleFailure as exc:
                        finished, failure = True, str(exc)
                        break
                    if collab and automatable[c.label] and c.label <= w.last_automated:
                        # the robot did this subtask: the operator's own script for it is dropped, and the
                        # operator goes on from where the robot left the tool
                        _sync_script(oracle, env, w.arm_map[w.last_automated // 2])
                        continue
                    cmd = c
                    break
                if cmd is not None:
                    label = max(label, int(cmd.label))
                    boundaries.setdefault(int(cmd.label), float(scene.time))
                    action = env.action_for_targets({a: np.asarray(q, dtype=float) for a, q in cmd.targets.items()})
                else:
                    action = zeros
            if finished and not auto_mode:
                proxy.allow_end = True
            obs, _, terminated, truncated, info = w.step(action)
            if collab:
                label = max(label, int(w.subtask) if w.mode == "automatic" else label)
            auto_now = {w.arm_map[w.pair]: True} if (collab and w.mode == "automatic") else {}
            clutch = sampler.update_masters(env.control_dt, auto_now)
            c_now = any(clutch.values())
            n_clutch += int(c_now and not was_clutching)
            was_clutching = c_now
            if terminated or truncated:
                break
            if finished and not (collab and w.mode == "automatic") and proxy.allow_end:
                # the script has ended; one more step has evaluated the success check without it holding
                failure = failure or "the operator's script ended without the task's success"
                break
        arrays = sampler.arrays()
        arm = analysed_arm(task, scene)
        a = list(scene.arms).index(arm)
        success = bool(info.get("success", False)) and failure is None
        triggers = list(getattr(w, "triggers", [])) if collab else []
        rows = []
        for t_trig, sub in triggers:
            b = boundaries.get(sub)
            rows.append({"subtask": int(sub), "time": float(t_trig), "boundary": b,
                         "delay": None if b is None else float(t_trig - b)})
        n_pairs = w.n_pairs if collab else 0
        return {"task": task_name, "subject": subject_name, "seed": int(seed), "hmc": collab, "success": success,
                "failure": failure, "time": float(scene.time), "arm": arm,
                "master_pos": arrays["master_pos"][:, a].copy(), "clutch_events": int(n_clutch),
                "triggers": rows, "n_pairs": int(n_pairs),
                "ik_failures": list(getattr(w, "ik_failures", [])) if collab else [],
                "takeover_failures": list(executor.failures) if executor is not None else [],
                "refused": int(getattr(w, "refused", 0)) if collab else 0,
                "skipped": list(getattr(w, "skipped", [])) if collab else []}
    finally:
        w.close()


def path_length(p: np.ndarray) -> float:
    p = np.asarray(p, dtype=float)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if p.shape[0] > 1 else 0.0


def _fold(job: dict) -> dict:
    """One leave-one-out fold (or one new seed): fit, then perform both conditions."""
    from lapsim.demos import load_set
    from lapsim.envs.collaboration import build_collaboration

    ds = load_set(job["set"])
    t0 = time.perf_counter()
    models = build_collaboration(ds, job["train"], recognizer_params=job.get("recognizer_params"))
    fit_s = time.perf_counter() - t0
    out = {"fit_s": fit_s, "held_out": job.get("held_out"), "recognizer_fallbacks": list(models.recognizer_fallbacks)}
    for cond, m in (("manual", None), ("hmc", models)):
        t1 = time.perf_counter()
        r = perform_condition(ds.task, job["subject"], job["seed"], m, rate=ds.rate,
                              delta=job["delta"], beta=job["beta"])
        r["wall_s"] = time.perf_counter() - t1
        out[cond] = r
    return out


def _summary(task: str, folds: list[dict]) -> dict[str, Any]:
    res: dict[str, Any] = {"task": task, "n_runs": len(folds), "paper": PAPER[task]}
    for cond in ("manual", "hmc"):
        runs = [f[cond] for f in folds]
        sd = np.array([np.std(r["master_pos"], axis=0) * 1e3 for r in runs])
        dist = np.array([path_length(r["master_pos"]) * 1e3 for r in runs])
        res[cond] = {"sd_mm": [float(v) for v in sd.mean(axis=0)], "distance_mm": float(dist.mean()),
                     "success": int(sum(r["success"] for r in runs)), "time_s": float(np.mean([r["time"] for r in runs])),
                     "clutch_events": float(np.mean([r["clutch_events"] for r in runs])),
                     "wall_s": float(np.mean([r["wall_s"] for r in runs])),
                     "failures": [r["failure"] for r in runs if r["failure"]]}
    res["reduction"] = res["manual"]["distance_mm"] / max(res["hmc"]["distance_mm"], 1e-12)
    res.update(_spreads_and_verdicts(folds))
    delays, early, missed = [], 0, 0
    for f in folds:
        r = f["hmc"]
        got = {t["subtask"] for t in r["triggers"]}
        missed += sum(1 for i in range(r["n_pairs"]) if (2 * i + 1) not in got)
        for t in r["triggers"]:
            if t["delay"] is None:
                early += 1
            else:
                delays.append(t["delay"])
    res["recognition"] = {"n_triggers": len(delays) + early, "early": early, "missed": missed,
                          "mean_delay_s": float(np.mean(delays)) if delays else float("nan"),
                          "max_delay_s": float(np.max(delays)) if delays else float("nan")}
    res["ik_failures"] = sum(len(f["hmc"]["ik_failures"]) for f in folds)
    res["takeover"] = {"failures": [x for f in folds for x in f["hmc"].get("takeover_failures", [])],
                       "refused": int(sum(f["hmc"].get("refused", 0) for f in folds)),
                       "skipped": int(sum(len(f["hmc"].get("skipped", [])) for f in folds))}
    res["fit_s"] = float(np.mean([f["fit_s"] for f in folds]))
    fb = [x for f in folds for x in f.get("recognizer_fallbacks", []) if x]
    res["recognizer_fallbacks"] = {"n": len(fb), "of": sum(len(f.get("recognizer_fallbacks", [])) for f in folds),
                                   "used": sorted({json.dumps(x, sort_keys=True) for x in fb})}
    return res


def _spreads_and_verdicts(folds: list[dict]) -> dict[str, Any]:
    """The spread over the runs (sample sd) of every per-run figure, and the paper's comparisons paired over the
    runs (``lapsim.learn.metrics.paired_comparison``, a = HMC, b = manual: the difference exceeds its spread when
    |mean d| > sd d). The paper's directions: HMC lower master SD per axis and a shorter master path; a similar
    task time."""
    from lapsim.learn.metrics import paired_comparison

    per = {}
    for cond in ("manual", "hmc"):
        runs = [f[cond] for f in folds]
        per[cond] = {"sd": np.array([np.std(r["master_pos"], axis=0) * 1e3 for r in runs]),
                     "dist": np.array([path_length(r["master_pos"]) * 1e3 for r in runs]),
                     "time": np.array([float(r["time"]) for r in runs])}
    n = len(folds)

    def sd(v):
        return float(np.std(v, ddof=1)) if n > 1 else None

    spread = {cond: {"sd_mm": [sd(per[cond]["sd"][:, i]) for i in range(per[cond]["sd"].shape[1])],
                     "distance_mm": sd(per[cond]["dist"]), "time_s": sd(per[cond]["time"])} for cond in per}
    comparisons = {f"HMC master SD {ax} < manual": paired_comparison(per["hmc"]["sd"][:, i], per["manual"]["sd"][:, i])
                   for i, ax in enumerate("xyz")}
    comparisons["HMC travelled distance < manual"] = paired_comparison(per["hmc"]["dist"], per["manual"]["dist"])
    comparisons["HMC task time vs manual (paper: similar)"] = paired_comparison(per["hmc"]["time"],
                                                                                per["manual"]["time"])
    return {"spread": spread, "comparisons": comparisons}


def hmc_table(sets: dict[str, str] | None = None, *, protocol: str = "loo", max_runs: int | None = None,
              n_new: int = 5, seed: int = 1000, workers: int = 1, delta: float = 1.0, beta: float = 0.9,
              tasks: Sequence[str] = TASKS, progress: bool = True,
              recognizer_params: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run the experiment (see the module docstring) and return ``{task: summary}`` plus ``"meta"``.

    ``sets``: ``{task: demonstration set directory}`` (default ``demos/pin_transfer``, ``demos/running_suture``);
    ``protocol``: ``"loo"`` or ``"new"``; ``max_runs``: at most this many folds / seeds per task;
    ``workers``: processes (each performance is single-threaded); ``recognizer_params``: keyword arguments of
    :class:`lapsim.learn.recognition.CompletionRecognizer` (e.g. ``{"max_states": 20}`` for faster fits; the
    rate is the set's)."""
    from lapsim.demos import load_set

    if protocol not in ("loo", "new"):
        raise LapsimError(f"hmc-table: protocol must be 'loo' or 'new', got {protocol!r}")
    sets = dict({t: shipped_sets_dir() / t for t in DEFAULT_SETS} if sets is None else sets)
    jobs: list[tuple[str, dict]] = []
    for task in tasks:
        if task not in PAPER:
            raise LapsimError(f"hmc-table: unknown task {task!r}; tasks: {', '.join(TASKS)}")
        if task not in sets:
            raise LapsimError(f"hmc-table: no demonstration set given for {task}")
        path = str(sets[task])
        ds = load_set(path)
        if ds.task != task:
            raise LapsimError(f"{path}: the set is of task {ds.task!r}, expected {task!r} (manifest field 'task')")
        ok = [k for k, d in enumerate(ds.demos) if d.success]
        if len(ok) < 3:
            raise LapsimError(f"{path}: the experiment needs at least 3 successful demonstrations, the set has {len(ok)}")
        if protocol == "loo":
            runs = ok if max_runs is None else ok[:max_runs]
            for k in runs:
                d = ds.demos[k]
                if "seed" not in d.meta:
                    raise LapsimError(f"{path}: demonstration {k} has no operator seed (field meta.seed); "
                                      f"use protocol 'new'")
                if d.meta.get("jitter_seed") is not None:
                    raise LapsimError(f"{path}: demonstration {k} was recorded on a perturbed scene; use protocol 'new'")
                jobs.append((task, {"set": path, "train": [i for i in ok if i != k], "held_out": k,
                                    "subject": str(d.meta.get("subject", ds.subjects[0] if ds.subjects else "S1")),
                                    "seed": int(d.meta["seed"]), "delta": delta, "beta": beta,
                                    "recognizer_params": recognizer_params}))
        else:
            n = n_new if max_runs is None else min(n_new, max_runs)
            subj = [str(ds.demos[k].meta.get("subject", "S1")) for k in ok]
            for j in range(n):
                jobs.append((task, {"set": path, "train": ok, "held_out": None, "subject": subj[j % len(subj)],
                                    "seed": int(seed + j), "delta": delta, "beta": beta,
                                    "recognizer_params": recognizer_params}))
    t0 = time.perf_counter()
    results: list[dict] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="hmc-table", unit="run")
    from lapsim.cluster import engine_in_use

    engine = engine_in_use()  # reproduce hmc-table --cluster: one Ray task per performance, results in job order
    if engine is not None:
        for r in engine.imap(_fold, [j for _, j in jobs]):
            results.append(r)
            if bar is not None:
                bar.update(1)
    elif workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=int(workers), mp_context=mp.get_context("spawn")) as ex:
            for r in ex.map(_fold, [j for _, j in jobs]):
                results.append(r)
                if bar is not None:
                    bar.update(1)
    else:
        for _, j in jobs:
            results.append(_fold(j))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    out: dict[str, Any] = {}
    for task in tasks:
        folds = [r for (t, _), r in zip(jobs, results) if t == task]
        out[task] = _summary(task, folds)
    out["meta"] = {"protocol": protocol, "sets": {t: sets[t] for t in tasks}, "delta": delta, "beta": beta,
                   "recognizer_params": dict(recognizer_params or {}),
                   "wall_s": time.perf_counter() - t0, "workers": int(workers)}
    return out


def format_hmc_table(result: dict[str, Any]) -> str:
    """The table beside the paper's figures (text)."""
    lines = []
    meta = result.get("meta", {})
    lines.append(f"HMC experiment (paper 002, Table III), protocol {meta.get('protocol', '?')}; "
                 f"delta = {meta.get('delta', 1.0):g} s, beta = {meta.get('beta', 0.9):g}")
    head = f"{'':26s}{'x':>8s}{'y':>8s}{'z':>8s}   {'paper x':>8s}{'y':>7s}{'z':>7s}"
    for task in TASKS:
        if task not in result:
            continue
        r = result[task]
        p = r["paper"]
        lines.append("")
        lines.append(f"{task}: master SD (mm), {p['master']} master manipulator, {r['n_runs']} runs")
        lines.append(head)
        for cond, key in (("manual", "manual_sd"), ("hmc", "hmc_sd")):
            sd = r[cond]["sd_mm"]
            ps = p[key]
            lines.append(f"  {cond.upper() if cond == 'hmc' else 'Manual':24s}{sd[0]:8.1f}{sd[1]:8.1f}{sd[2]:8.1f}   "
                         f"{ps[0]:8.1f}{ps[1]:7.1f}{ps[2]:7.1f}")
        m, h = r["manual"], r["hmc"]
        lines.append(f"  travelled distance (mm)   manual {m['distance_mm']:.0f}, HMC {h['distance_mm']:.0f}: "
                     f"reduced x{r['reduction']:.2f}   (paper: x{p['reduction']:g})")
        lines.append(f"  task time (s)             manual {m['time_s']:.1f}, HMC {h['time_s']:.1f}   "
                     f"(paper: about {p['time']:g} s, similar in both)")
        lines.append(f"  success                   manual {m['success']}/{r['n_runs']}, HMC {h['success']}/{r['n_runs']}")
        lines.append(f"  clutch events per run     manual {m['clutch_events']:.1f}, HMC {h['clutch_events']:.1f}")
        sp = r.get("spread")
        if sp:
            def _sd(v):
                return "-" if v is None else f"{v:.1f}"
            lines.append("  spread over runs (sd)    " + "; ".join(
                f"{c}: SD x/y/z {'/'.join(_sd(v) for v in sp[c]['sd_mm'])} mm, distance {_sd(sp[c]['distance_mm'])} "
                f"mm, time {_sd(sp[c]['time_s'])} s" for c in ("manual", "hmc")))
        for name, c in r.get("comparisons", {}).items():
            unit = "s" if "time" in name else "mm"
            lines.append(f"  {name}: " + _fmt_paired(c, unit, "HMC", "runs"))
        rec = r["recognition"]
        lines.append(f"  recognition delay (s)     mean {rec['mean_delay_s']:.2f}, max {rec['max_delay_s']:.2f} "
                     f"over {rec['n_triggers'] - rec['early']} triggers; early {rec['early']}, missed {rec['missed']}")
        fb = r.get("recognizer_fallbacks", {})
        if fb.get("n"):
            lines.append(f"  recognizers refitted after EM failed: {fb['n']} of {fb['of']} ({', '.join(fb['used'])})")
        if r["ik_failures"]:
            lines.append(f"  learned motions cut short by IK: {r['ik_failures']}")
        tk = r.get("takeover")
        if tk and (tk["refused"] or tk["skipped"] or tk["failures"]):
            lines.append(f"  takeovers confirmed on the physics: {tk['refused']} recognised completions put off "
                         f"(the needle not yet out or still held by the RT), {tk['skipped']} pairs found done")
            for f in tk["failures"]:
                lines.append(f"  takeover failure: {f}")
        for f in m["failures"] + h["failures"]:
            lines.append(f"  failure: {f}")
    lines.append("")
    lines.append("verdict rule: paired over runs, d = manual - HMC; the difference exceeds its spread when |mean d| > "
                 "sd d; sign test p beside. The paper: lower SD and a shorter path with HMC, a similar task time.")
    lines.append(f"wall time {meta.get('wall_s', float('nan')):.1f} s")
    return "\n".join(lines)


def print_hmc_table(result: dict[str, Any]) -> None:
    print(format_hmc_table(result))


# -------------------------------------------------------------------------------------------------- CLI
def add_hmc_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Options of ``lapsim reproduce hmc-table``."""
    parser.add_argument("--pin-set", default=str(shipped_sets_dir() / "pin_transfer"),
                        help="demonstration set of the pin task (default: %(default)s)")
    parser.add_argument("--suture-set", default=str(shipped_sets_dir() / "running_suture"),
                        help="demonstration set of the running suture (default: %(default)s)")
    parser.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS), help="tasks to run (default: both)")
    parser.add_argument("--protocol", choices=("loo", "new"), default="loo",
                        help="loo: fit on the other demonstrations, run each held-out demonstration's seed; "
                             "new: fit on all, run --n-new fresh seeds (default: %(default)s)")
    parser.add_argument("--max-runs", type=int, default=None, help="at most this many runs per task")
    parser.add_argument("--n-new", type=int, default=5, help="fresh seeds per task with --protocol new")
    parser.add_argument("--seed", type=int, default=1000, help="first fresh seed with --protocol new")
    parser.add_argument("--delta", type=float, default=1.0, help="averaging window of Eq. 3 (s)")
    parser.add_argument("--beta", type=float, default=0.9, help="decision threshold of Eq. 3")
    parser.add_argument("--max-states", type=int, default=None,
                        help="cap on the states of each recognizer HMM (default: the recognizer's own, 40); "
                             "fewer states fit faster")
    parser.add_argument("--workers", type=int, default=1, help="worker processes")
    parser.add_argument("--one", type=int, default=None, metavar="K",
                        help="development: fit on the other demonstrations of the first task's set and perform only "
                             "the HMC condition of demonstration K (its subject and seed); print its outcome, no "
                             "table (with --max-states 10 about 20 CPU-s on the running suture)")
    parser.add_argument("--json", default=None, help="also write the results (without traces) to this JSON file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser



def run_hmc(args: argparse.Namespace) -> int:
    """``lapsim reproduce hmc-table``: print the table; 0 on success."""
    from lapsim.io import atomic_write_json

    if args.max_runs is not None and args.max_runs < 1:
        raise LapsimError(f"--max-runs must be at least 1, got {args.max_runs}")
    if args.max_states is not None and args.max_states < 1:
        raise LapsimError(f"--max-states must be at least 1, got {args.max_states}")
    if args.workers < 1:
        raise LapsimError(f"--workers must be at least 1, got {args.workers}")
    for p in ([args.pin_set] if "pin_transfer" in args.tasks else []) + \
             ([args.suture_set] if "running_suture" in args.tasks else []):
        if not Path(p).is_dir():
            raise LapsimError(f"{p}: no demonstration set there (record one with `lapsim record`)")
    if args.one is not None:
        return _run_one(args)
    result = hmc_table({"pin_transfer": args.pin_set, "running_suture": args.suture_set}, protocol=args.protocol,
                       max_runs=args.max_runs, n_new=args.n_new, seed=args.seed, workers=args.workers,
                       delta=args.delta, beta=args.beta, tasks=args.tasks, progress=not args.no_progress,
                       recognizer_params=None if args.max_states is None else {"max_states": int(args.max_states)})
    print_hmc_table(result)
    if args.json:
        atomic_write_json(args.json, json_ready(result))
    return 0


def _run_one(args: argparse.Namespace) -> int:
    """``--one K``: one HMC performance of held-out demonstration K of the first task's set; 0 on its success."""
    from lapsim.demos import load_set
    from lapsim.envs.collaboration import build_collaboration

    task = args.tasks[0]
    path = args.pin_set if task == "pin_transfer" else args.suture_set
    ds = load_set(path)
    ok = [k for k, d in enumerate(ds.demos) if d.success]
    if args.one not in ok:
        raise LapsimError(f"--one {args.one}: {path} has no successful demonstration {args.one} (successful: "
                          f"{', '.join(map(str, ok))})")
    d = ds.demos[args.one]
    if "seed" not in d.meta:
        raise LapsimError(f"{path}: demonstration {args.one} has no operator seed (field meta.seed)")
    params = None if args.max_states is None else {"max_states": int(args.max_states)}
    t0 = time.process_time()
    models = build_collaboration(ds, [k for k in ok if k != args.one], recognizer_params=params)
    fit_cpu = time.process_time() - t0
    r = perform_condition(ds.task, str(d.meta.get("subject", "S1")), int(d.meta["seed"]), models, rate=ds.rate,
                          delta=args.delta, beta=args.beta)
    print(f"{task}, demonstration {args.one} held out (subject {r['subject']}, seed {r['seed']}), HMC: "
          f"{'success' if r['success'] else 'failure: ' + str(r['failure'])}; task time {r['time']:.1f} s; "
          f"fit {fit_cpu:.1f} CPU-s, total {time.process_time() - t0:.1f} CPU-s")
    for t in r["triggers"]:
        delay = "before the subtask began" if t["delay"] is None else f"delay {t['delay']:.2f} s"
        print(f"  trigger of subtask {t['subtask']} at {t['time']:.2f} s ({delay})")
    missed = [2 * i + 1 for i in range(r["n_pairs"]) if (2 * i + 1) not in {t["subtask"] for t in r["triggers"]}]
    if missed:
        print(f"  no trigger for subtask(s) {', '.join(map(str, missed))}")
    if r["refused"] or r["skipped"]:
        print(f"  completions put off by the physics: {r['refused']}; pairs found done: {r['skipped']}")
    for f in r["ik_failures"] + r["takeover_failures"]:
        print(f"  {f}")
    return 0 if r["success"] else 1


def main(argv: Sequence[str] | None = None) -> int:
    parser = add_hmc_arguments(argparse.ArgumentParser(prog="lapsim reproduce hmc-table",
                                                       description=__doc__.split("\n\n")[0]))
    return run_hmc(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
