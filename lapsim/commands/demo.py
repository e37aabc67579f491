"""``lapsim demo``: the main job, end to end on the shipped defaults.

1. loads the shipped demonstration sets (recording any that are missing);
2. learns the models: GMM/GMR with adaptive mean shift and its baselines on the tissue-division set
   (the paper's Table 1 and 2 beside ours), GMR for the clip-deployment subjects, key points on the
   tissue-division tip poses, averaged motions for every task;
3. replays each task's learned motion headless, on the nominal scene and on perturbed ones, judged
   by the task's own physics check;
4. runs the human-machine collaboration experiment (Table III beside ours);
5. writes ``.rrd`` recordings, PNG figures and JSON reports into the output folder, and prints a summary.

``--quick`` is the fast tour (fewer perturbed replays and HMC runs); the full figures come from
``lapsim reproduce ...`` and ``lapsim replay ... --n 20``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from tqdm import tqdm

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
REPLAY_SETS = {"tissue_division": "tissue_division", "clip_deployment": "clip_deployment_s2",
               "pin_transfer": "pin_transfer", "running_suture": "running_suture"}


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="lapsim-out", help="output folder (created; default: %(default)s)")
    p.add_argument("--demos", default=str(shipped_sets_dir()), help="folder of the demonstration sets "
                                                                "(default: the shipped ones)")
    p.add_argument("--replays", type=int, default=3,
                   help="perturbed initial conditions per task replay (default: %(default)s; "
                        "`lapsim replay ... --n 20` for the full figure)")
    p.add_argument("--hmc-runs", type=int, default=2,
                   help="leave-one-out runs per task in the collaboration experiment (default: %(default)s)")
    p.add_argument("--workers", type=int, default=2, help="processes for replays and HMC (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbed replays (default: %(default)s)")
    p.add_argument("--no-rrd", action="store_true", help="write no Rerun recordings")


def _ensure_sets(demos: Path, progress) -> dict[str, Path]:
    from lapsim.demos import load_set
    from lapsim.record.produce import record_task

    paths = {}
    for name, (task, subject, n, seed) in SHIPPED.items():
        path = demos / name
        if not (path / "manifest.json").exists():
            progress.write(f"recording the missing set {path} ({n} x {task}, {subject}) ...")
            record_task(task, n, path, subject_name=subject, seed=seed, workers=2, progress=False)
        load_set(path)  # validates
        paths[name] = path
    return paths


def _learn(paths: dict[str, Path], out: Path, figures: Path) -> dict:
    from lapsim.learn.averaging import CurveAverager
    from lapsim.learn.gmr import GMRModel
    from lapsim.commands.reproduce.learning import format_gmm_table, format_keypoints_table, gmm_table, keypoints_table
    from lapsim.demos import load_set

    models = out / "models"
    models.mkdir(exist_ok=True)
    res: dict = {}
    t0 = time.perf_counter()
    res["gmm_table"] = gmm_table([("tissue_division", paths["tissue_division"])], n_subsets=1, leave_out=0,
                                 figures_dir=figures)
    res["gmm_table_text"] = format_gmm_table(res["gmm_table"])
    res["gmm_s"] = time.perf_counter() - t0
    gmr_models = {}
    for name in ("tissue_division", "clip_deployment_s2", "clip_deployment_s3"):
        ds = load_set(paths[name])
        gmr_models[name] = []
        for arm in ds.arms:
            m = GMRModel(random_state=0).fit_demoset(ds, arm=arm, space="joint")
            m.save(models / f"gmr_{name}_{arm}.npz")
            gmr_models[name].append(m)
    res["gmr_models"] = gmr_models
    t0 = time.perf_counter()
    res["keypoints"] = keypoints_table([("tissue_division", paths["tissue_division"], 12)], repeats=1,
                                       figures_dir=figures)
    res["keypoints_text"] = format_keypoints_table(res["keypoints"])
    res["keypoints_s"] = time.perf_counter() - t0
    averages = {}
    for task, set_name in REPLAY_SETS.items():
        ds = load_set(paths[set_name])
        averages[task] = (ds, [CurveAverager(subtask=k, arm=arm).fit_demoset(ds)
                               for k in range(len(ds.subtasks)) for arm in ds.arms])
    res["averages"] = averages
    return res


def _replays(learned: dict, n: int, seed: int, workers: int, out: Path, rrd: bool) -> list[dict]:
    from lapsim.commands.replay import write_rrd
    from lapsim.replay import plan_from_averages, plan_from_gmr, replay, replay_many

    rows = []
    plans = [(task, "averaged motions (IK)", plan_from_averages(models, ds), ds)
             for task, (ds, models) in learned["averages"].items()]
    plans.insert(1, ("tissue_division", "GMR mean (joint space)", plan_from_gmr(learned["gmr_models"]["tissue_division"]),
                     None))
    for task, what, plan, ds in plans:
        t0 = time.perf_counter()
        nominal = replay(plan, task, demoset=ds, on_unreachable="report", record=rrd and what.startswith("averaged"))
        summary = replay_many(plan, task, n=n, seed=seed, workers=workers, demoset=ds, on_unreachable="report") \
            if n > 0 else None
        row = {"task": task, "model": what, "nominal": "success" if nominal.success else "FAILED",
               "perturbed_success": (f"{summary.successes}/{summary.n}" if summary else "-"),
               "tip_rms_mm": nominal.tip_rms_mm, "wall_s": time.perf_counter() - t0}
        if rrd and nominal.frames is not None:
            path = out / f"replay_{task}.rrd"
            write_rrd(path, nominal, name=f"replay {task}")
            row["rrd"] = str(path)
        rows.append(row)
        atomic_write_json(out / f"replay_{task}_{'gmr' if 'GMR' in what else 'average'}.json",
                          {"nominal": nominal.to_dict(), "perturbed": summary.to_dict() if summary else None})
    return rows


def run_demo(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise LapsimError(f"--out {out}: exists and is not a folder")
    for name, v in (("--replays", args.replays), ("--hmc-runs", args.hmc_runs)):
        if v < 0:
            raise LapsimError(f"{name} must be >= 0, got {v}")
    if args.workers < 1:
        raise LapsimError(f"--workers must be >= 1, got {args.workers}")
    out.mkdir(parents=True, exist_ok=True)
    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    timings = {}
    stages = ["demonstration sets", "learning", "replays", "collaboration (HMC)", "recordings"]
    bar = tqdm(total=len(stages), desc="lapsim demo", unit="stage")

    def stage(name):
        bar.set_postfix_str(name)
        return time.perf_counter()

    t = stage(stages[0])
    paths = _ensure_sets(Path(args.demos), bar)
    timings["sets_s"] = time.perf_counter() - t
    bar.update()

    t = stage(stages[1])
    learned = _learn(paths, out, figures)
    timings["learn_s"] = time.perf_counter() - t
    bar.update()

    t = stage(stages[2])
    replay_rows = _replays(learned, args.replays, args.seed, args.workers, out, not args.no_rrd)
    timings["replay_s"] = time.perf_counter() - t
    bar.update()

    t = stage(stages[3])
    hmc_text = "(skipped: --hmc-runs 0)"
    hmc = None
    if args.hmc_runs > 0:
        from lapsim.commands.reproduce.hmc_table import format_hmc_table, hmc_table

        hmc = hmc_table({"pin_transfer": str(paths["pin_transfer"]), "running_suture": str(paths["running_suture"])},
                        max_runs=args.hmc_runs, workers=args.workers, progress=False,
                        recognizer_params={"max_states": 20})
        hmc_text = format_hmc_table(hmc)
        atomic_write_json(out / "hmc_table.json", json_ready(hmc))
    timings["hmc_s"] = time.perf_counter() - t
    bar.update()

    t = stage(stages[4])
    recordings = [r["rrd"] for r in replay_rows if "rrd" in r]
    if not args.no_rrd:
        from lapsim.review import review

        for name, model in (("tissue_division", out / "models" / "gmr_tissue_division_left.npz"),):
            path = out / f"demos_{name}.rrd"
            review(paths[name], path, n_demos=5)
            recordings.append(str(path))
            path = out / f"gmr_{name}_left.rrd"
            review(model, path, demoset=paths[name], n_demos=5)
            recordings.append(str(path))
    timings["rrd_s"] = time.perf_counter() - t
    bar.update()
    bar.close()
    timings["total_s"] = time.perf_counter() - t_start

    atomic_write_json(out / "gmm_table.json", json.loads(json.dumps(learned["gmm_table"], default=float)))
    atomic_write_json(out / "keypoints.json", json.loads(json.dumps(learned["keypoints"], default=float)))
    summary = {"timings": timings, "replays": replay_rows, "recordings": recordings,
               "figures": sorted(str(p) for p in figures.glob("*.png"))}
    atomic_write_json(out / "summary.json", summary)

    print()
    print("== GMM/GMR (IRAS paper, Tables 1-2): RMS of the reconstructed trajectory, ours beside the paper's")
    print(learned["gmm_table_text"])
    print()
    print("== Key points (PCA paper, Fig. 4/5 and Table 1)")
    print(learned["keypoints_text"])
    print()
    print(f"== Headless replays of the learned motions (nominal scene, then {args.replays} perturbed)")
    print(format_table(replay_rows, ["task", "model", "nominal", "perturbed_success", "tip_rms_mm", "wall_s"]))
    print()
    print("== Human-machine collaboration (HMC paper, Table III)")
    print(hmc_text)
    print()
    print(f"== Files in {out}/")
    print(f"   models:     {out / 'models'} ({len(list((out / 'models').glob('*.npz')))} files)")
    print(f"   figures:    {figures} ({len(summary['figures'])} PNG)")
    for r in recordings:
        print(f"   recording:  {r}   (open with: rerun {r})")
    print(f"   reports:    {out / 'summary.json'}, gmm_table.json, keypoints.json, hmc_table.json, replay_*.json")
    print(f"== done in {timings['total_s']:.1f} s (" + ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in timings.items()
                                                           if k != "total_s") + ")")
    return 0
