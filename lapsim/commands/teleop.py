"""``lapsim teleop TASK --out DIR``: record demonstrations by hand in MuJoCo's viewer (lapsim.teleop);
``lapsim teleop --replay-input RUN.json --out DIR`` re-drives a saved run headless, byte for byte."""

from __future__ import annotations

import argparse
from pathlib import Path

from lapsim.errors import LapsimError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from lapsim.teleop.devices import DEVICES, KEY_HELP

    parser.epilog = "keyboard: " + "; ".join(f"{k}: {v}" for k, v in KEY_HELP)
    from lapsim.tasks import task_names

    parser.add_argument("task", nargs="?", help=f"the task to perform: {', '.join(task_names())}")
    parser.add_argument("--out", help="the demonstration set to append the saved runs to (created if missing)")
    parser.add_argument("--subject", default="human", help="who performs (stored in every run; default: human)")
    parser.add_argument("--device", default="keyboard", choices=sorted(DEVICES),
                        help="the motion input (gamepad and spacemouse need lapsim[teleop]); default keyboard")
    parser.add_argument("--seed", type=int, default=None,
                        help="perturb the tissue and prop positions with this seed (default: the nominal scene)")
    parser.add_argument("--scale", type=float, default=3.0,
                        help="motion scaling, hand motion per tool motion (default 3, as on the da Vinci)")
    parser.add_argument("--replay-input", metavar="RUN.json",
                        help="re-drive a saved run from its input log, without a window, into --out (same bytes as the live run)")
    parser.add_argument("--plain-render", action="store_true",
                        help="draw without shadows, reflections or multisampling (fast on software OpenGL)")
    parser.add_argument("--max-runs", type=int, default=None, help="close the session after this many saved runs")
    parser.add_argument("--bindings", metavar="FILE.json", default=None,
                        help="keyboard bindings and step sizes (JSON: {\"keys\": {action: [key names]}, "
                             "\"move_step_mm\", \"turn_step_deg\", \"jaw_step\"}; see docs/teleop.md); "
                             "stored with each run for --replay-input")


def run(args: argparse.Namespace) -> int:
    if not args.out:
        raise LapsimError("--out DIR is required (the demonstration set the runs are written to)")
    if args.replay_input:
        from lapsim.teleop.session import replay_input

        if args.task:
            raise LapsimError("--replay-input takes the task from RUN.json: give no TASK")
        if args.bindings:
            raise LapsimError("--replay-input uses the bindings stored in RUN.json: give no --bindings")
        _, path = replay_input(Path(args.replay_input), Path(args.out))
        print(f"lapsim teleop: replayed {args.replay_input} into {path}")
        return 0
    if not args.task:
        raise LapsimError("give the TASK to perform (or --replay-input RUN.json)")
    if args.max_runs is not None and args.max_runs < 1:
        raise LapsimError(f"--max-runs {args.max_runs}: must be at least 1")
    bindings = None
    if args.bindings:
        from lapsim.teleop.bindings import load_bindings

        bindings = load_bindings(args.bindings)
    from lapsim.teleop.live import run_live

    saved = run_live(args.task, Path(args.out), subject=args.subject, device=args.device, seed=args.seed,
                     scale=args.scale, max_runs=args.max_runs, plain=args.plain_render, bindings=bindings)
    print(f"lapsim teleop: {len(saved)} run(s) saved into {args.out}")
    return 0
