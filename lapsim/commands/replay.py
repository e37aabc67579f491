"""``lapsim replay MODEL [MODEL ...] --scene S``: the learned trajectory on the nominal scene and on ``--n``
perturbed ones, a printed table and a JSON report (and, with ``--rrd``, a Rerun recording of the nominal
replay)."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Any

from lapsim.errors import LapsimError
from lapsim.replay.core import ReplayResult, ReplaySummary, load_models, make_plan, replay, replay_many, resolve_task


def _fmt(v, spec: str = ".2f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def format_table(nominal: ReplayResult | None, summary: ReplaySummary | None) -> str:
    """A plain-text table: the nominal replay's tracking per arm, then every perturbed run and the rate."""
    lines = []
    if nominal is not None:
        lines.append(f"replay of {nominal.plan.get('description', '')}")
        lines.append(f"task {nominal.task}, scene {nominal.scene} (robot {nominal.robot})")
        lines.append("")
        lines.append(f"nominal scene: {'SUCCESS' if nominal.success else 'FAILED'}"
                     f"{'' if nominal.success else ' (' + str(nominal.reason) + ')'}; {nominal.sim_time:.1f} s simulated"
                     f" in {nominal.wall_s:.1f} s; events: "
                     + (", ".join(f"{e['kind']}@{e['time']:.1f}s" for e in nominal.events) or "none"))
        head = f"{'arm':8s} {'joint RMS':>10s} {'joint max':>10s} {'slide RMS':>10s} {'slide max':>10s} " \
               f"{'tip RMS':>8s} {'tip max':>8s} {'jaw RMS':>8s}"
        lines.append(head)
        lines.append(f"{'':8s} {'(deg)':>10s} {'(deg)':>10s} {'(mm)':>10s} {'(mm)':>10s} {'(mm)':>8s} {'(mm)':>8s} "
                     f"{'(deg)':>8s}")
        for arm, t in nominal.tracking.items():
            lines.append(f"{arm:8s} {_fmt(t['joint_rms_deg']):>10s} {_fmt(t['joint_max_deg']):>10s} "
                         f"{_fmt(t['slide_rms_mm']):>10s} {_fmt(t['slide_max_mm']):>10s} {_fmt(t['tip_rms_mm']):>8s} "
                         f"{_fmt(t['tip_max_mm']):>8s} {_fmt(t['jaw_rms_deg']):>8s}")
        ik = nominal.ik
        if ik["n_solves"]:
            lines.append(f"IK: {ik['n_solves']} poses, {ik['n_failures']} beyond tolerance, largest residual "
                         f"{_fmt(ik['max_pos_err_mm'], '.3f')} mm / {_fmt(ik['max_rot_err_deg'], '.3f')} deg")
        if nominal.limits["n_clipped"] or nominal.limits["n_violations"]:
            lines.append(f"joint ranges: {nominal.limits['n_clipped']} targets clipped, "
                         f"{nominal.limits['n_violations']} beyond tolerance")
    if summary is not None and summary.n:
        lines.append("")
        lines.append(f"{summary.n} perturbed scenes (seed {summary.seed}):")
        lines.append(f"{'jitter seed':>12s} {'result':>8s} {'tip RMS mm':>11s} {'tip max mm':>11s}  events / reason")
        for r in summary.results:
            ev = ", ".join(f"{e['kind']}@{e['time']:.1f}" for e in r.events) or "no events"
            tail = ev if r.success else f"{ev}; {r.reason}"
            lines.append(f"{r.jitter_seed:>12d} {'ok' if r.success else 'FAILED':>8s} {_fmt(r.tip_rms_mm):>11s} "
                         f"{_fmt(r.tip_max_mm):>11s}  {tail}")
        lines.append(f"success rate: {summary.successes}/{summary.n} = {100.0 * summary.success_rate:.0f} % "
                     f"({summary.wall_s:.1f} s)")
    return "\n".join(lines)


def _check_json_output(path: Path) -> None:
    from lapsim.io import check_output_path

    check_output_path(path, "JSON report")


def write_report(path: str | os.PathLike, nominal: ReplayResult | None, summary: ReplaySummary | None,
                 extra: dict[str, Any] | None = None) -> Path:
    """The JSON report (atomically written): the nominal result and the perturbed runs' summary."""
    from lapsim.io import atomic_write_json

    path = Path(path)
    _check_json_output(path)
    report = {"schema": "lapsim.replay/1", **(extra or {}),
              "nominal": None if nominal is None else nominal.to_dict(),
              "perturbed": None if summary is None else summary.to_dict()}
    return atomic_write_json(path, report)


def write_rrd(path: str | os.PathLike, result: ReplayResult, name: str = "replay") -> Path:
    """A Rerun recording of a replay run with ``record=True`` (its frames, the scene, tips and events)."""
    from lapsim.review import Layout, ReviewRecording, default_blueprint, log_episode

    if result.frames is None or result.scene_obj is None:
        raise LapsimError("replay: the result holds no frames; replay with record=True to write a recording")
    with ReviewRecording(path, name=f"lapsim replay {result.task}") as rec:
        log_episode(rec.rec, result.scene_obj, result.frames, name=name)
        rec.blueprint = default_blueprint(Layout(arms=list(result.scene_obj.arms), subtask=True,
                                                 title=f"lapsim replay {result.task}"))
    return Path(path)


def add_replay_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments of ``lapsim replay`` (the lead adds the subparser; :func:`run_replay` handles it)."""
    parser.add_argument("models", nargs="+", metavar="MODEL",
                        help="model files (.npz): one GMR per instrument, key points, or one averaged motion per "
                             "subtask and arm")
    parser.add_argument("--scene", required=True, metavar="S",
                        help="the task's scene (e.g. laptrainer_tissue_division) or the task name")
    parser.add_argument("--n", type=int, default=20, metavar="N",
                        help="perturbed initial conditions (tissue and props jittered) to replay on (default 20)")
    parser.add_argument("--seed", type=int, default=0, metavar="K", help="seed of the jitter seeds (default 0)")
    parser.add_argument("--out", default=None, metavar="REPORT.json", help="write the JSON report there")
    parser.add_argument("--rrd", default=None, metavar="FILE.rrd",
                        help="write a Rerun recording of the nominal replay there")
    parser.add_argument("--demos", default=None, metavar="DIR",
                        help="a demonstration set: the jaw of averaged motions / tip-space key points is its mean "
                             "jaw per subtask (without it the jaw holds)")
    parser.add_argument("--relative", action="store_true",
                        help="averaged motions from the tool-tip pose at each subtask's start (Eq. 4) instead of "
                             "where they were demonstrated")
    parser.add_argument("--on-unreachable", choices=("error", "report"), default="error",
                        help="an IK failure or joint-range violation: stop with an error (default) or record it "
                             "and play on")
    parser.add_argument("--workers", type=int, default=1, metavar="W",
                        help="replay the perturbed scenes in W processes (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def run_replay(args: argparse.Namespace) -> int:
    """Handler of ``lapsim replay``: prints the table, writes the report; 0 when the replays ran (the report
    says whether they succeeded), LapsimError on bad input."""
    from lapsim.demos import load_set
    from lapsim.review.recording import check_output

    if args.n < 0:
        raise LapsimError(f"--n must be >= 0, got {args.n}")
    if args.workers < 1:
        raise LapsimError(f"--workers must be >= 1, got {args.workers}")
    if args.seed < 0:
        raise LapsimError(f"--seed must be >= 0, got {args.seed}")
    if args.out is not None:  # bad output paths fail before any work
        _check_json_output(Path(args.out))
    if args.rrd is not None:
        check_output(Path(args.rrd))
    task = resolve_task(args.scene)
    models = load_models(args.models)
    demoset = load_set(args.demos) if args.demos else None
    plan = make_plan(models, demoset=demoset, relative=args.relative)
    kw = {"demoset": demoset, "relative": args.relative, "on_unreachable": args.on_unreachable}
    nominal = replay(plan, task, record=args.rrd is not None, **kw)
    summary = replay_many(plan, task, n=args.n, seed=args.seed, progress=not args.no_progress,
                          workers=args.workers, **kw)
    print(format_table(nominal, summary))
    if args.out is not None:
        write_report(args.out, nominal, summary, extra={"models": [str(m) for m in args.models]})
        print(f"report: {args.out}")
    if args.rrd is not None:
        write_rrd(args.rrd, nominal)
        print(f"recording: {args.rrd}")
    return 0
