"""``lapsim assess REFERENCE TRAINEE [--out REPORT.json] [--figures DIR]``: score trainee runs against a
reference set of expert runs (:func:`lapsim.learn.assessment.assess`; definitions in docs/assessment.md).

Prints one row per trainee run (score, grade, z of the weighted metrics); ``--out`` writes the whole report
(per run, per subtask, per metric: value, reference mean and sd, z); ``--figures`` one PNG per run. Every
output path is checked before any work, so bad input writes nothing (exit status 2).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from lapsim.errors import LapsimError
from lapsim.io import atomic_write_bytes, atomic_write_json, check_output_path, json_ready

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("reference", help="demonstration set folder of expert runs (at least 3)")
    p.add_argument("trainee", help="demonstration set folder of the runs to assess (same task and robot)")
    p.add_argument("--out", metavar="REPORT.json", help="write the full report as JSON")
    p.add_argument("--figures", metavar="DIR", help="write one PNG per run into DIR (created if missing)")
    p.add_argument("--fast", action="store_true",
                   help="4 folds instead of leave-one-out for the reference's GMR values, K=6, 100 DTW samples")
    p.add_argument("--no-model", action="store_true", help="only the standard metrics (no DTW, no GMR)")
    p.add_argument("--components", type=int, default=10, metavar="K", help="GMR components (default 10)")


def _load(path: str, what: str):
    from lapsim.demos import MANIFEST_NAME, load_set
    folder = Path(path)
    if not (folder / MANIFEST_NAME).is_file():
        if folder.is_file():
            raise LapsimError(f"{folder}: the {what} must be a demonstration set folder (a model file as "
                              "reference is not supported yet)")
        raise LapsimError(f"{folder}: no {MANIFEST_NAME}; the {what} must be a demonstration set folder")
    return load_set(folder)


def run(args: argparse.Namespace) -> int:
    from lapsim.learn.assessment import RUN_METRICS, assess, format_table
    if args.out:
        check_output_path(args.out, "report")
    fig_dir = Path(args.figures) if args.figures else None
    if fig_dir is not None:
        if fig_dir.exists() and not fig_dir.is_dir():
            raise LapsimError(f"{fig_dir}: exists and is not a folder (--figures)")
        # an existing folder must take files; a new one must be creatable in its parent
        check_output_path(fig_dir / "figure.png" if fig_dir.exists() else fig_dir, "figures")
    if args.components < 1:
        raise LapsimError(f"--components {args.components}: must be at least 1")
    reference = _load(args.reference, "reference")
    trainee = _load(args.trainee, "trainee")
    kw = dict(folds=4, n_components=6, dtw_samples=100) if args.fast else dict(n_components=args.components)
    report = assess(reference, trainee, model=not args.no_model, **kw)
    print(format_table(report))
    if args.out:
        atomic_write_json(args.out, json_ready(report))
        print(f"report: {args.out}")
    if fig_dir is not None:
        from lapsim.learn.assessment_figures import run_figure
        fig_dir.mkdir(exist_ok=True)
        signs = {k: s for k, (_, s, _) in RUN_METRICS.items()}
        for entry, demo in zip(report["runs"], trainee):
            name = re.sub(r"[^A-Za-z0-9_.-]", "_", entry["name"] or "run")
            atomic_write_bytes(fig_dir / f"{name}.png", run_figure(entry, demo, list(reference), signs))
        print(f"figures: {fig_dir} ({len(report['runs'])} PNG)")
    return 0
