"""``lapsim demo``: the main job, end to end on the shipped defaults.

1. loads the four tasks' shipped demonstration sets (recording any that are missing): tissue division,
   clip deployment (subject S2), pin transfer, running suture;
2. learns every method on every task, each a whole-task model as ``lapsim learn DEMOS --method M`` writes it
   (``gmr``, ``keypoints``, ``average``, ``tpgmm``), with its figures;
3. replays each model closed loop as ``lapsim replay MODEL --scene S`` does (paths re-planned on the objects
   where the perturbed scene has them, grasps confirmed and retried) on ``--n`` perturbed scenes (the ``wide``
   preset of :mod:`lapsim.replay.perturb`), and its open-loop baseline on the same scenes;
4. writes one figure per task (success rates of every method, closed loop beside the baseline, and the planned
   and executed tip paths of the recorded replay in the object frames) and one Rerun recording per task (that
   replay: endoscope view, 3-D scene with the paths, joint and subtask plots);
5. prints the table of success rates.

Learning and replays share one pool of ``--workers`` processes (default 2): a task's replays start as soon as
its model is learned. The default ``--n`` (:data:`DEFAULT_N`, one perturbed scene) is the smallest run that
shows every method closed loop beside its baseline; the full figure is ``lapsim replay MODEL --scene S --n 20``. ``--tasks`` and ``--methods``
narrow the run (a reduced run for CI). ``--papers`` adds the papers' tables (GMM/GMR Tables 1-2, key points,
the collaboration experiment's Table III), which ``lapsim reproduce ...`` also gives.

The models, the figures and ``summary.json`` are the same for the same ``--seed`` (the wall times are in
``timings.json`` and the models' reports; a ``.rrd`` holds its own recording id).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from lapsim.demos import shipped_sets_dir
from lapsim.errors import LapsimError
from lapsim.io import atomic_write_json, json_ready
from lapsim.report import format_table

#: the shipped sets: folder -> (task, subject, n, seed)
SHIPPED = {
    "tissue_division": ("tissue_division", "S1", 22, 1),
    "clip_deployment_s2": ("clip_deployment", "S2", 22, 2),
    "clip_deployment_s3": ("clip_deployment", "S3", 24, 3),
    "pin_transfer": ("pin_transfer", "S1", 5, 4),
    "running_suture": ("running_suture", "S1", 5, 5),
}
#: the demo's tasks and the set each learns from
TASK_SETS = {"tissue_division": "tissue_division", "clip_deployment": "clip_deployment_s2",
             "pin_transfer": "pin_transfer", "running_suture": "running_suture"}
METHODS = ("gmr", "keypoints", "average", "tpgmm")
#: perturbed scenes per task and method by default (closed loop and baseline each). One is all the budget
#: holds: the default run costs about 400 CPU-s (learning 95, replays 300: the physical running suture's
#: alone 160), about 200 s on two quiet cores; each further scene adds about 300 CPU-s
DEFAULT_N = 1
#: the method whose replay is recorded (when it is run), else the first one run
RECORDED_METHOD = "tpgmm"
#: control steps between two recorded frames of that replay (12.5 frames per simulated second)
RECORD_EVERY = 8
#: the methods whose learning figures are written (an averaged motion draws one figure per subtask and arm)
FIGURE_METHODS = ("gmr", "keypoints")


def _names(text: str, allowed, what: str) -> list[str]:
    names = [t.strip() for t in str(text).split(",") if t.strip()]
    bad = [t for t in names if t not in allowed]
    if bad or not names:
        raise LapsimError(f"--{what}: {', '.join(bad) or repr(text)} not known; choose from {', '.join(allowed)} "
                          "(comma-separated)")
    return list(dict.fromkeys(names))


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="lapsim-out", help="output folder (created; default: %(default)s)")
    p.add_argument("--demos", default=str(shipped_sets_dir()), help="folder of the demonstration sets "
                                                                "(default: the shipped ones)")
    p.add_argument("--tasks", default=",".join(TASK_SETS), metavar="T,T",
                   help="tasks to run, comma-separated (default: all four: %(default)s)")
    p.add_argument("--methods", default=",".join(METHODS), metavar="M,M",
                   help="methods to learn and replay, comma-separated (default: %(default)s)")
    p.add_argument("--n", "--replays", dest="n", type=int, default=DEFAULT_N, metavar="N",
                   help="perturbed scenes per task and method, each replayed closed loop and open loop (default: "
                        "%(default)s, the two-minute budget; `lapsim replay MODEL --scene S --n 20` for the full "
                        "figure)")
    p.add_argument("--workers", type=int, default=2, help="processes for learning and replays (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the models and the perturbed scenes "
                                                       "(default: %(default)s)")
    p.add_argument("--no-rrd", action="store_true", help="write no Rerun recordings")
    p.add_argument("--papers", action="store_true",
                   help="also the papers' tables: GMM/GMR (Tables 1-2), key points, and the collaboration "
                        "experiment (Table III) with --hmc-runs runs (as lapsim reproduce gives them)")
    p.add_argument("--hmc-runs", type=int, default=2,
                   help="with --papers: leave-one-out runs per task in the collaboration experiment "
                        "(default: %(default)s)")


def _ensure_sets(demos: Path, names) -> dict[str, Path]:
    from lapsim.demos import load_set
    from lapsim.record.produce import record_task

    paths = {}
    for name in names:
        task, subject, n, seed = SHIPPED[name]
        path = demos / name
        if not (path / "manifest.json").exists():
            print(f"recording the missing set {path} ({n} x {task}, {subject}) ...", flush=True)
            record_task(task, n, path, subject_name=subject, seed=seed, workers=2, progress=False)
        load_set(path)  # validates
        paths[name] = path
    return paths


# ------------------------------------------------------------------------------------------- jobs (one process)

def _cpu() -> float:
    return time.process_time()


def _learn_job(job: dict) -> dict:
    """Fit one whole-task model (``lapsim learn``) with its figures; returns what the summary needs."""
    from lapsim.commands.learn import learn

    t0, c0 = time.perf_counter(), _cpu()
    out = {"task": job["task"], "method": job["method"], "model": job["model"]}
    try:
        rep = learn(job["set"], job["method"], job["model"], report=job["report"], figures=job["figures"],
                    seed=job["seed"])
        out.update(n_parts=int(rep.get("n_parts", 1)), figures=list(rep["outputs"]["figures"]))
    except LapsimError as exc:
        out["error"] = str(exc)
    out.update(wall_s=time.perf_counter() - t0, cpu_s=_cpu() - c0)
    return out


def _plans(model_path: str):
    """The closed-loop plan of a whole-task model and its open-loop baseline, as ``lapsim replay`` plays them:
    (closed plan or None, closed keywords, baseline plan, baseline keywords). A model with no closed loop
    (learned on a set without object frames) plays open loop only."""
    from lapsim.commands.replay import _baseline
    from lapsim.replay import load_models, make_plan
    from lapsim.replay.plan import ObjectPlan

    models = load_models([model_path])
    plan = make_plan(models)
    if not isinstance(plan, ObjectPlan):
        return None, {}, plan, {"on_unreachable": "report"}
    _, base, kw = _baseline(plan, models, None, {})
    return plan, {}, base, kw


def _object_frame_paths(planned: dict) -> list[dict]:
    """The recorded replay's paths in the object frames (mm), for the task's figure: one entry per arm and
    subtask acted on an object: its frame, the first plan and the executed path."""
    import numpy as np

    from lapsim.geometry import to_matrix

    def local(pts, pose):
        b, q = pose
        return ((np.asarray(pts, float) - np.asarray(b, float)) @ to_matrix(np.asarray(q, float)) * 1000.0)

    out = []
    for arm, plans in planned["planned"].items():
        first: dict[int, tuple] = {}
        for (_, k, frame, pose, path) in plans:
            if frame is not None and pose is not None and k not in first:
                first[k] = (frame, pose, path)
        rows = planned["executed"].get(arm, [])
        for k, (frame, pose, path) in sorted(first.items()):
            pts = np.array([p for (_, kk, p) in rows if kk == k])
            out.append({"arm": arm, "subtask": int(k), "frame": str(frame),
                        "planned_mm": local(path, pose).tolist(),
                        "executed_mm": local(pts, pose).tolist() if len(pts) >= 2 else []})
    return out


def _replay_job(job: dict) -> dict:
    """One perturbed scene, closed loop or baseline (and, with ``rrd``, its recording)."""
    from lapsim.replay import replay

    t0, c0 = time.perf_counter(), _cpu()
    out = {k: job[k] for k in ("task", "method", "mode", "index", "jitter_seed")}
    try:
        closed, ckw, base, bkw = _plans(job["model"])
        plan, kw = (closed, ckw) if job["mode"] == "closed" else (base, bkw)
        if plan is None:
            out["skipped"] = "no closed loop for this model (its set has no object frames)"
            return out
        record = job.get("rrd") is not None
        res = replay(plan, job["task"], jitter_seed=job["jitter_seed"], perturbation="wide", record=record,
                     record_every=RECORD_EVERY, **kw)
        out.update(success=bool(res.success), reason=res.reason, sim_time=float(res.sim_time),
                   events=[f"{e['kind']}@{e['time']:.2f}" for e in res.events],
                   closed_loop=res.closed_loop)
        if record:
            from lapsim.review.replay_rrd import write_replay_rrd

            write_replay_rrd(job["rrd"], res, name=f"{job['method']}_{job['mode']}_loop")
            out["rrd"] = job["rrd"]
            out["paths"] = _object_frame_paths(res.planned) if res.planned is not None else []
    except LapsimError as exc:
        out.update(success=False, error=str(exc))
    except Exception as exc:  # a bug: reported in the table and the exit status, the other jobs go on
        out.update(success=False, error=f"{type(exc).__name__}: {exc}", bug=True)
    out.update(wall_s=time.perf_counter() - t0, cpu_s=_cpu() - c0)
    return out


class _Pool:
    """``workers`` processes (fork), or the calling process alone for ``workers`` = 1; same results."""

    def __init__(self, workers: int):
        self.workers = workers
        self.pool = None
        if workers > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
            self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)

    def submit(self, fn, job):
        if self.pool is not None:
            return self.pool.submit(fn, job)
        from concurrent.futures import Future

        f: Future = Future()
        f.set_result(fn(job))
        return f

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


# ------------------------------------------------------------------------------------------- figures and table

def _rate(runs: list[dict]) -> str:
    done = [r for r in runs if "skipped" not in r]
    if not done:
        return "-"
    return f"{sum(bool(r.get('success')) for r in done)}/{len(done)}"


def _task_figure(task: str, rows: list[dict], recorded: dict | None, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from lapsim.io import atomic_write_bytes

    paths = (recorded or {}).get("paths") or []
    frames = list(dict.fromkeys(p["frame"] for p in paths))[:4]
    fig, axes = plt.subplots(1, 1 + len(frames), figsize=(4.2 * (1 + len(frames)), 3.6), squeeze=False)
    ax = axes[0, 0]
    x = np.arange(len(rows))
    for off, key, colour, label in ((-0.2, "closed", "tab:blue", "closed loop"),
                                    (0.2, "baseline", "tab:orange", "open-loop baseline")):
        vals = []
        for r in rows:
            done = [q for q in r[key] if "skipped" not in q]
            vals.append(100.0 * sum(bool(q.get("success")) for q in done) / len(done) if done else np.nan)
            ax.annotate(_rate(r[key]), (len(vals) - 1 + off, (vals[-1] if np.isfinite(vals[-1]) else 0) + 1),
                        ha="center", fontsize=7)
        ax.bar(x + off, vals, width=0.4, color=colour, label=label)
    ax.set_xticks(x, [r["method"] for r in rows])
    ax.set_ylim(0, 132)  # the room above 100 % holds the rate labels and the legend, clear of every bar
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("success over perturbed scenes (%)")
    n = max((len(r["closed"]) for r in rows), default=0)
    ax.set_title(f"{task}: n = {n} scenes per bar", fontsize=9)
    ax.legend(fontsize=7, loc="upper center", ncol=2, frameon=False)
    for j, frame in enumerate(frames):
        ax = axes[0, 1 + j]
        for p in paths:
            if p["frame"] != frame:
                continue
            pl = np.asarray(p["planned_mm"])
            ax.plot(pl[:, 0], pl[:, 1], color="tab:blue", lw=0.9, zorder=3)
            if p["executed_mm"]:
                ex = np.asarray(p["executed_mm"])
                ax.plot(ex[:, 0], ex[:, 1], color="tab:orange", lw=2.2, alpha=0.7, zorder=2)
                ax.annotate(f"{p['arm']} s{p['subtask']}", ex[-1, :2], fontsize=6)
        ax.plot([0], [0], "k+", ms=10)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x in the object frame (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_title(f"{frame}: planned (thin), executed (thick)\n{recorded['method']} closed loop, scene "
                     f"{recorded['jitter_seed']}", fontsize=8)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, metadata={"Software": None})
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


# ------------------------------------------------------------------------------------------- the command

def _check(args) -> tuple[list[str], list[str]]:
    from lapsim.limits import MAX_WORKERS
    from lapsim.replay.runner import MAX_REPLAYS

    tasks = _names(args.tasks, list(TASK_SETS), "tasks")
    methods = _names(args.methods, list(METHODS), "methods")
    if not 0 <= args.n <= min(MAX_REPLAYS, 1000):
        raise LapsimError(f"--n must be in [0, 1000], got {args.n}")
    if not 0 <= args.hmc_runs <= 1000:
        raise LapsimError(f"--hmc-runs must be in [0, 1000], got {args.hmc_runs}")
    if not 1 <= args.workers <= MAX_WORKERS:
        raise LapsimError(f"--workers must be in [1, {MAX_WORKERS}], got {args.workers}")
    if not 0 <= args.seed < 2**32:
        raise LapsimError(f"--seed must be in [0, 2**32), got {args.seed}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise LapsimError(f"--out {out}: exists and is not a folder")
    demos = Path(args.demos)
    if not demos.is_dir():
        raise LapsimError(f"--demos {demos}: not a folder of demonstration sets")
    return tasks, methods


def _papers(paths: dict, args, out: Path, figures: Path) -> list[str]:
    from lapsim.commands.reproduce.hmc_table import format_hmc_table, hmc_table
    from lapsim.commands.reproduce.learning import format_gmm_table, format_keypoints_table, gmm_table, keypoints_table

    text = []
    td = paths.get("tissue_division")
    if td is not None:
        g = gmm_table([("tissue_division", td)], n_subsets=1, leave_out=0, figures_dir=figures)
        atomic_write_json(out / "gmm_table.json", json.loads(json.dumps(g, default=float)))
        text += ["== GMM/GMR (IRAS paper, Tables 1-2): RMS of the reconstructed trajectory, ours beside the paper's",
                 format_gmm_table(g), ""]
        k = keypoints_table([("tissue_division", td, 12)], repeats=1, figures_dir=figures)
        atomic_write_json(out / "keypoints.json", json.loads(json.dumps(k, default=float)))
        text += ["== Key points (PCA paper, Fig. 4/5 and Table 1)", format_keypoints_table(k), ""]
    hmc_sets = {t: str(paths[t]) for t in ("pin_transfer", "running_suture") if t in paths}
    if args.hmc_runs > 0 and hmc_sets:
        h = hmc_table(hmc_sets, max_runs=args.hmc_runs, workers=args.workers, progress=False,
                      recognizer_params={"max_states": 20})
        atomic_write_json(out / "hmc_table.json", json_ready(h))
        text += ["== Human-machine collaboration (HMC paper, Table III)", format_hmc_table(h), ""]
    return text


def run_demo(args: argparse.Namespace) -> int:
    t_start, c_start = time.perf_counter(), _cpu()
    tasks, methods = _check(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    figures, models = out / "figures", out / "models"
    figures.mkdir(exist_ok=True)
    models.mkdir(exist_ok=True)
    timings: dict[str, float] = {}

    paths = _ensure_sets(Path(args.demos), [TASK_SETS[t] for t in tasks])
    timings["sets_s"] = time.perf_counter() - t_start

    from lapsim.limits import bounded_workers
    from lapsim.replay import jitter_seeds

    seeds = jitter_seeds(args.seed, args.n)
    record = None if args.no_rrd or not seeds else (RECORDED_METHOD if RECORDED_METHOD in methods else methods[0])
    n_jobs = len(tasks) * len(methods) * max(1, 2 * len(seeds))
    workers = bounded_workers(args.workers, n_jobs, "demo")
    learned: dict[tuple, dict] = {}
    runs: dict[tuple, dict] = {}
    pool = _Pool(workers)
    t_pool = time.perf_counter()
    from tqdm import tqdm

    bar = tqdm(total=len(tasks) * len(methods) * (1 + 2 * len(seeds)), desc="lapsim demo: learning and replays",
               unit="job", disable=None)  # shown on a terminal only
    try:
        from concurrent.futures import FIRST_COMPLETED, wait

        pending = {}
        # the da Vinci tasks' replays are the longest: learned first, so that their replays start first
        order = sorted(tasks, key=lambda t: t not in ("pin_transfer", "running_suture"))
        for task in order:
            for method in methods:
                stem = f"{task}_{method}"
                job = {"task": task, "method": method, "set": str(paths[TASK_SETS[task]]), "seed": int(args.seed),
                       "model": str(models / f"{stem}.npz"), "report": str(models / f"{stem}.report.json"),
                       "figures": str(figures / task / method) if method in FIGURE_METHODS else None}
                (figures / task).mkdir(exist_ok=True)
                pending[pool.submit(_learn_job, job)] = ("learn", job)
        while pending:
            done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for fut in done:
                kind, job = pending.pop(fut)
                res = fut.result()
                bar.update(1)
                bar.set_postfix_str(f"{kind} {job['task']} {job['method']}" + (f" {job['mode']}" if kind ==
                                                                                "replay" else ""))
                if kind == "learn":
                    learned[(job["task"], job["method"])] = res
                    if "error" in res:
                        bar.write(f"lapsim demo: {job['task']} {job['method']}: learning failed: {res['error']}")
                        bar.update(2 * len(seeds))
                        continue
                    for i, s in enumerate(seeds):
                        for mode in ("closed", "baseline"):
                            rj = {"task": job["task"], "method": job["method"], "mode": mode, "index": i,
                                  "jitter_seed": int(s), "model": job["model"]}
                            if record == job["method"] and i == 0 and mode == "closed":
                                rj["rrd"] = str(out / f"replay_{job['task']}.rrd")
                            pending[pool.submit(_replay_job, rj)] = ("replay", rj)
                else:
                    runs[(job["task"], job["method"], job["mode"], job["index"])] = res
    finally:
        bar.close()
        pool.close()
    timings["learn_and_replay_s"] = time.perf_counter() - t_pool

    t0 = time.perf_counter()
    table, report = [], {"seed": int(args.seed), "n": len(seeds), "jitter_seeds": seeds, "perturbation": "wide",
                         "tasks": {}}
    bugs = []
    for task in tasks:
        rows, recorded = [], None
        for method in methods:
            lr = learned.get((task, method), {})
            closed = [runs[k] for k in sorted(k for k in runs if k[:3] == (task, method, "closed"))]
            base = [runs[k] for k in sorted(k for k in runs if k[:3] == (task, method, "baseline"))]
            for r in closed + base:
                if r.get("bug"):
                    bugs.append(f"{task} {method} {r['mode']} scene {r['jitter_seed']}: {r['error']}")
                if "rrd" in r:
                    recorded = r
            fails = sorted({str(r.get("error") or r.get("reason")) for r in closed if not r.get("success")
                            and "skipped" not in r})
            rows.append({"task": task, "method": method, "closed": closed, "baseline": base, "learn": lr})
            table.append({"task": task, "method": method,
                          "closed loop": "learn failed" if "error" in lr else _rate(closed),
                          "open-loop baseline": "-" if "error" in lr else _rate(base),
                          "closed-loop failures": "; ".join(fails)[:90] or ("-" if "error" not in lr
                                                                           else lr["error"][:90])})
        _task_figure(task, rows, recorded, figures / f"{task}_replays.png")
        report["tasks"][task] = {
            "set": str(paths[TASK_SETS[task]]),
            "methods": {r["method"]: {
                "model": r["learn"].get("model"), "learn_error": r["learn"].get("error"),
                "figures": r["learn"].get("figures", []),
                "closed_loop": {"rate": _rate(r["closed"]), "runs": [_strip(q) for q in r["closed"]]},
                "baseline": {"rate": _rate(r["baseline"]), "runs": [_strip(q) for q in r["baseline"]]}}
                for r in rows},
            "figure": str(figures / f"{task}_replays.png"),
            "recording": recorded.get("rrd") if recorded else None}
    timings["figures_s"] = time.perf_counter() - t0

    paper_text = []
    if args.papers:
        t0 = time.perf_counter()
        paper_text = _papers(paths, args, out, figures)
        timings["papers_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start
    timings["cpu_s_main"] = _cpu() - c_start
    timings["cpu_s_jobs"] = sum(v.get("cpu_s", 0.0) for v in list(learned.values()) + list(runs.values()))
    atomic_write_json(out / "summary.json", json_ready(report))
    atomic_write_json(out / "timings.json", json_ready(
        {"timings": timings, "workers": workers,
         "learn": {f"{t} {m}": {"wall_s": v["wall_s"], "cpu_s": v["cpu_s"]} for (t, m), v in learned.items()},
         "replays": {f"{k[0]} {k[1]} {k[2]} {k[3]}": {"wall_s": v.get("wall_s"), "cpu_s": v.get("cpu_s")}
                     for k, v in sorted(runs.items())}}))

    print()
    for line in paper_text:
        print(line)
    print(f"== Success over {len(seeds)} perturbed scenes per task and method ('wide': objects moved up to 10 mm, "
          "tissue stiffness +-30 %, instrument start poses varied; jitter seeds from --seed "
          f"{args.seed}); the open-loop baseline on the same scenes")
    print(format_table(table, ["task", "method", "closed loop", "open-loop baseline", "closed-loop failures"]))
    print(f"   the full figure: lapsim replay {models}/TASK_METHOD.npz --scene TASK --n 20")
    print()
    print(f"== Files in {out}/")
    print(f"   models:     {models} ({len(list(models.glob('*.npz')))} whole-task models, with their reports)")
    print(f"   figures:    {figures}/TASK_replays.png and {figures}/TASK/METHOD/ "
          f"({len(list(figures.rglob('*.png')))} PNG)")
    for task in tasks:
        rec = report["tasks"][task]["recording"]
        if rec:
            print(f"   recording:  {rec}   (open with: rerun {rec})")
    print(f"   reports:    {out / 'summary.json'}, {out / 'timings.json'}")
    cpu = timings["cpu_s_main"] + timings["cpu_s_jobs"]
    print(f"== done in {timings['total_s']:.1f} s with {workers} worker(s); CPU {cpu:.1f} s "
          f"(learning and replays {timings['learn_and_replay_s']:.1f} s, figures {timings['figures_s']:.1f} s"
          + (f", papers {timings['papers_s']:.1f} s" if "papers_s" in timings else "") + ")")
    if bugs:
        for b in bugs:
            print(f"error: {b}")
        return 1
    return 0


def _strip(run: dict) -> dict:
    """A run as summary.json keeps it: no timings (the file is the same for the same seed), no paths."""
    return {k: v for k, v in run.items() if k not in ("wall_s", "cpu_s", "paths")}
