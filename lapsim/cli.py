"""The ``lapsim`` command. Each subcommand has ``--help``; user errors print one line and exit 2."""

from __future__ import annotations

import argparse
import sys
from typing import Callable

from lapsim import __version__
from lapsim.errors import LapsimError

Handler = Callable[[argparse.Namespace], int]


def _cmd_scenes(args: argparse.Namespace) -> int:
    from lapsim.sim.report import scene_table

    rows = scene_table(args.names or None)
    from lapsim.report import print_table

    print_table(rows, ["scene", "robot", "actuated_dof", "actuators", "bodies", "timestep_s", "description"])
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from lapsim.bench.runner import run_benchmarks

    return run_benchmarks(args.suite, out=args.out, quick=args.quick, seconds=args.seconds)


def _cmd_record(args: argparse.Namespace) -> int:
    from lapsim.record.produce import record_task

    summary = record_task(args.task, args.n, args.out, subject_name=args.subject, seed=args.seed, rate=args.rate,
                          workers=args.workers, variability=not args.no_variability, keep_failed=args.keep_failed,
                          progress=not args.quiet)
    print(f"{summary.out_dir}: {summary.n_recorded} demonstrations of {summary.task} "
          f"({summary.n_reused} kept from an earlier run, {summary.n_failed} failed and left out) "
          f"in {summary.wall_s:.1f} s")
    return 0 if summary.complete else 1


def _cmd_import(args: argparse.Namespace) -> int:
    from lapsim.record.importer import run_import

    return run_import(args)


def _cmd_review(args: argparse.Namespace) -> int:
    from lapsim.review import run_review

    return run_review(args)


def _cmd_replay(args: argparse.Namespace) -> int:
    from lapsim.replay import run_replay

    return run_replay(args)


def _cmd_demo(args: argparse.Namespace) -> int:
    from lapsim.demo import run_demo

    return run_demo(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lapsim",
        description="lapsim: a MuJoCo simulator of robotic laparoscopic training and a learning-from-demonstration "
                    "toolkit.")
    parser.add_argument("--version", action="version", version=f"lapsim {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("scenes", help="list the scenes with robot, DOF, actuators, bodies and timestep",
                       description="Build every scene headless and print its robot, actuated DOF, actuators, "
                                   "bodies and physics timestep.")
    p.add_argument("names", nargs="*", help="only these scenes (default: all)")
    p.set_defaults(func=_cmd_scenes)

    from lapsim.tasks import task_names

    p = sub.add_parser("record", help="record a demonstration set headless",
                       description="Perform a task with a scripted, human-like synthetic subject and record the "
                                   "demonstrations into a set (one .npz per demonstration and a manifest.json). "
                                   "A set interrupted (Ctrl-C, a kill) keeps every finished demonstration; "
                                   "rerunning the same command resumes it.")
    p.add_argument("task", choices=task_names(), help="the task")
    p.add_argument("--n", type=int, required=True, help="number of successful demonstrations")
    from lapsim.operators.subjects import SUBJECTS

    p.add_argument("--subject", default="S1", choices=list(SUBJECTS),
                   help="synthetic subject profile (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the set (default: %(default)s)")
    p.add_argument("--out", required=True, help="output folder (created; must be new, empty, or this same set)")
    p.add_argument("--rate", type=float, default=None,
                   help="sampling rate in Hz (default: the task's: 8.3 for the trainer, 40 for the da Vinci)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes; same bytes as serial (default: 1)")
    p.add_argument("--no-variability", action="store_true", help="perform the nominal script, no human variability")
    p.add_argument("--keep-failed", action="store_true", help="keep failed demonstrations in the set")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_record)

    from lapsim.record.importer import add_import_arguments

    p = sub.add_parser("import", help="turn an external kinematic log (CSV) into a demonstration set",
                       description="Import CSV kinematic logs (one file per demonstration) into a demonstration "
                                   "set, as a mapping file (JSON, see demos/README.md) says which columns are the "
                                   "joints, tip positions, orientations and grippers of which arm. NaN gaps are "
                                   "interpolated and reported.")
    add_import_arguments(p)
    p.set_defaults(func=_cmd_import)

    from lapsim.learn.command import add_learn_arguments, run_learn

    p = sub.add_parser("learn", help="fit a model (gmr, keypoints, average, recognizer) and write a report",
                       description="Fit a model on a demonstration set; write the model (plain npz), a JSON report, "
                                   "PNG figures (--figures) and the generalized trajectory as CSV "
                                   "(--trajectory-csv).")
    add_learn_arguments(p)
    p.set_defaults(func=run_learn)

    from lapsim.envs.hmc import add_hmc_arguments, run_hmc
    from lapsim.learn.reproduce import add_reproduce_arguments

    p = sub.add_parser("reproduce", help="regenerate a paper's table beside the paper's own numbers",
                       description="Rebuild a paper's experiment on the shipped demonstration sets and print our "
                                   "figures beside the paper's: gmm-table (GMM/GMR paper, Tables 1-2), keypoints "
                                   "(key-point paper, Fig. 4/5 and Table 1), hmc-table (HMC paper, Table III).")
    experiments = p.add_subparsers(dest="experiment", metavar="EXPERIMENT")
    experiments.required = True
    add_reproduce_arguments(experiments)
    e = experiments.add_parser("hmc-table", help="the HMC paper's Table III: master workspace, manual vs collaborative",
                               description="The pin and suture tasks performed by the synthetic operator manually "
                                           "and with the collaboration wrapper: master position standard deviations "
                                           "per axis (Table III), travelled-distance reduction, success, time and "
                                           "recognition delay, beside the paper's figures.")
    add_hmc_arguments(e)
    e.set_defaults(func=run_hmc)

    from lapsim.replay import add_replay_arguments

    p = sub.add_parser("replay", help="replay a learned trajectory headless and report task success",
                       description="Replay learned models (GMR joint trajectories, averaged Cartesian motions "
                                   "through IK, key-point trajectories) headless in a task scene; the task's own "
                                   "physics check judges success, over perturbed initial conditions.")
    add_replay_arguments(p)
    p.set_defaults(func=_cmd_replay)

    from lapsim.review.command import add_review_arguments

    p = sub.add_parser("review", help="write a Rerun recording (.rrd) of a demonstration set, a model or a scene",
                       description="Write a Rerun recording for review in the Rerun viewer: the 3-D scene over time, "
                                   "tool-tip paths, joint and tip time series, subtasks and events; learned models "
                                   "(GMM components, GMR mean and band, averaged motions, recognizer theta). PATH is "
                                   "a demonstration set folder, a model file or a scene name. The file is checked "
                                   "with 'rerun rrd verify'.")
    add_review_arguments(p)
    p.set_defaults(func=_cmd_review)

    p = sub.add_parser("bench", help="measure speed; prints a table and writes JSON",
                       description="Benchmarks. 'sim': steps/s and real-time factor of every scene, idle and with "
                                   "the instruments in contact with tissue or props, beside bare MuJoCo instruments. "
                                   "'record': recording throughput per task. 'learn': time per stage of the learning pipelines beside "
                                   "peer libraries.")
    p.add_argument("suite", nargs="?", choices=["sim", "record", "learn", "all"], default="all",
                   help="which benchmarks (default: %(default)s)")
    p.add_argument("--out", default="bench-results.json", help="JSON file to write (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="smaller sizes, for a fast look")
    p.add_argument("--seconds", type=float, default=2.0,
                   help="simulated seconds per scene measurement (default: %(default)s)")
    p.set_defaults(func=_cmd_bench)

    from lapsim.demo import add_demo_arguments

    p = sub.add_parser("demo", help="the main job, end to end on the shipped defaults",
                       description="The main job: loads the shipped demonstration sets (recording any that are "
                                   "missing), learns every model, replays each headless with its task check, runs "
                                   "the collaboration experiment, writes .rrd recordings, PNG figures and JSON "
                                   "reports into the output folder, and prints the summary beside the papers' "
                                   "figures.")
    add_demo_arguments(p)
    p.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except LapsimError as exc:
        print(f"lapsim {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"lapsim {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
