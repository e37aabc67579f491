"""``lapsim assess REFERENCE TRAINEE [--out REPORT.json] [--figures DIR] [--rrd FILE.rrd]``: score trainee runs
against a reference set of expert runs or a GMR model file beside them (``--reference-runs``) (:func:`lapsim.learn.assessment.assess`; definitions in docs/assessment.md).

Prints one row per trainee run (score, grade, z of the weighted metrics); ``--out`` writes the whole report
(per run, per subtask, per metric: value, reference mean and sd, z); ``--figures`` one PNG per run; ``--rrd`` a Rerun
recording (:mod:`lapsim.review.assessment`). Every output path is checked before any work, so bad input writes nothing (exit status 2).
"""

from __future__ import annotations

import argparse
import re
import shutil
from pathlib import Path

from lapsim.errors import LapsimError
from lapsim.io import atomic_write_bytes, atomic_write_json, check_output_path, json_ready

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("reference", help="demonstration set folder of expert runs (at least 3), or a GMR model file "
                   "(lapsim learn --method gmr) with --reference-runs")
    p.add_argument("trainee", help="demonstration set folder of the runs to assess (same task and robot)")
    p.add_argument("--out", metavar="REPORT.json", help="write the full report as JSON")
    p.add_argument("--figures", metavar="DIR", help="write one PNG per run into DIR (created if missing)")
    p.add_argument("--fast", action="store_true",
                   help="4 folds instead of leave-one-out for the reference's GMR values, K=6, 100 DTW samples")
    p.add_argument("--no-model", action="store_true", help="only the standard metrics (no DTW, no GMR)")
    p.add_argument("--components", type=int, default=10, metavar="K", help="GMR components (default 10)")
    p.add_argument("--reference-runs", metavar="SET", help="with a model file as REFERENCE: the expert runs beside "
                   "it (at least 3; the spread of every metric)")
    p.add_argument("--model-folds", type=int, default=4, metavar="N",
                   help="with a model file as REFERENCE: folds of its refits for the reference runs (default 4)")
    p.add_argument("--recognizer", action="append", default=[], metavar="MODEL",
                   help="a completion recognizer file (lapsim learn --method recognizer) for the per-subtask "
                   "likelihood; repeat for more subtasks (default: one fitted on the reference)")
    p.add_argument("--no-recognizer", action="store_true", help="leave out the recognizer's likelihood")
    p.add_argument("--rrd", metavar="FILE.rrd", help="write a Rerun recording: each run beside the expert model "
                   "and its deviation over time")
    p.add_argument("--centre", action="store_true", help="move every run (reference and trainee) so that its mean "
                   "tip position is at the origin before the model-based metrics: for logs of robots set up in "
                   "different places (real logs of several sessions); the standard metrics do not change")
    p.add_argument("--skill", metavar="FILE", help="known skill levels of the trainee runs (one a line: run name, "
                   "N/I/E, optional rating such as the GRS; a JIGSAWS meta_file as shipped): prints how the score and "
                   "the completion time alone rank them (Spearman, AUC)")


def _load(path: str, what: str):
    from lapsim.demos import MANIFEST_NAME, load_set
    folder = Path(path)
    if not (folder / MANIFEST_NAME).is_file():
        if folder.is_file():
            raise LapsimError(f"{folder}: the {what} must be a demonstration set folder")
        raise LapsimError(f"{folder}: no {MANIFEST_NAME}; the {what} must be a demonstration set folder")
    return load_set(folder)


def _reference(args):
    """(expert runs, model file or None) from REFERENCE and --reference-runs."""
    ref = Path(args.reference)
    if ref.is_file():
        if not args.reference_runs:
            raise LapsimError(f"{ref}: a model file as REFERENCE needs the expert runs beside it: --reference-runs "
                              "SET (the set it was learned from or other expert runs; they give the spread)")
        if args.no_model:
            raise LapsimError(f"{ref}: a model file as REFERENCE is a model-based assessment; drop --no-model")
        return _load(args.reference_runs, "reference runs (--reference-runs)"), str(ref)
    if args.reference_runs:
        raise LapsimError(f"--reference-runs {args.reference_runs}: only with a model file as REFERENCE "
                          f"({ref} is a set)")
    return _load(args.reference, "reference"), None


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
    if args.model_folds < 2:
        raise LapsimError(f"--model-folds {args.model_folds}: must be at least 2")
    if args.rrd:
        from lapsim.review.recording import check_output
        check_output(Path(args.rrd))
        if args.no_model:
            raise LapsimError(f"--rrd {args.rrd}: the recording shows the expert model; drop --no-model")
    labels = None
    if args.skill:
        from lapsim.learn.assessment_skill import read_skill_file
        labels = read_skill_file(args.skill)
    reference, model_file = _reference(args)
    if args.centre and model_file:
        raise LapsimError(f"--centre: a model file ({model_file}) was learned on the runs where they were; "
                          "use the expert runs themselves as REFERENCE")
    trainee = _load(args.trainee, "trainee")
    if args.centre:
        from lapsim.learn.assessment_skill import centre_runs
        reference, trainee = centre_runs(reference), centre_runs(trainee)
    if labels is not None:
        from lapsim.learn.assessment_skill import check_runs
        check_runs(labels, [d.name for d in trainee], args.skill)
    kw = dict(folds=4, n_components=6, dtw_samples=100) if args.fast else dict(n_components=args.components)
    report = assess(reference, trainee, model=not args.no_model, reference_model=model_file,
                    model_folds=args.model_folds, recognizer=False if args.no_recognizer else None,
                    recognizer_models=args.recognizer or None, **kw)
    print(format_table(report))
    if labels is not None:
        from lapsim.learn.assessment_skill import format_agreement, skill_agreement
        report["skill"] = skill_agreement(report, labels, args.skill)
        print(format_agreement(report["skill"]))
    if fig_dir is not None:
        from lapsim.learn.assessment_figures import run_figure
        signs = {k: s for k, (_, s, _) in RUN_METRICS.items()}
        pngs = {re.sub(r"[^A-Za-z0-9_.-]", "_", entry["name"] or "run") + ".png":
                run_figure(entry, demo, list(reference), signs) for entry, demo in zip(report["runs"], trainee)}
        _write_figures(fig_dir, pngs)
        print(f"figures: {fig_dir} ({len(report['runs'])} PNG)")
    if args.out:
        atomic_write_json(args.out, json_ready(report))
        print(f"report: {args.out}")
    if args.rrd:
        from lapsim.commands.assess_rrd import write_assessment_rrd
        write_assessment_rrd(args.rrd, report, reference, trainee, reference_model=model_file,
                             n_components=kw["n_components"])
        print(f"recording: {args.rrd}")
    return 0


def _write_figures(fig_dir: Path, pngs: dict[str, bytes]) -> None:
    """Write every PNG, or none: a failure (a full disk) removes the ones this call wrote and the folder if it
    made it. Files of the same names the user had are replaced only one by one, each atomically."""
    made = not fig_dir.exists()
    written = []
    try:
        fig_dir.mkdir(exist_ok=True)
        for name, payload in pngs.items():
            existed = (fig_dir / name).exists()
            atomic_write_bytes(fig_dir / name, payload)
            if not existed:
                written.append(fig_dir / name)
    except BaseException as exc:
        for path in written:
            path.unlink(missing_ok=True)
        if made:
            shutil.rmtree(fig_dir, ignore_errors=True)
        if isinstance(exc, OSError):
            raise LapsimError(f"{fig_dir}: cannot write the figures ({exc.strerror or exc}); nothing was written") \
                from None
        raise
