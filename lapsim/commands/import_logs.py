"""``lapsim import FILE.csv --mapping MAP --out DIR``: external kinematic logs into a demonstration set
(:func:`lapsim.record.importer.import_csv`)."""

from __future__ import annotations

import argparse

from lapsim.record.importer import import_csv


def add_import_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``lapsim import``."""
    parser.add_argument("files", nargs="+", metavar="FILE.csv",
                        help="kinematic log(s), one demonstration each; repeat the argument or give a glob")
    parser.add_argument("--mapping", required=True, metavar="MAP",
                        help="JSON mapping of columns to fields (format: demos/README.md)")
    parser.add_argument("--out", required=True, metavar="DIR", help="new (or empty) folder for the set")
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help="sampling rate, overrides the mapping's (needed when the log has no time column)")
    parser.add_argument("--quiet", action="store_true", help="do not print the repair report")
    return parser


def run_import(args: argparse.Namespace) -> int:
    """Run ``lapsim import``; a LapsimError propagates for the command line to print."""
    say = (lambda _line: None) if args.quiet else print
    demo_set = import_csv(args.files, args.mapping, args.out, rate=args.rate, say=say)
    n_rep = sum(f.get("nan_repaired", 0) for f in demo_set.manifest["files"])
    print(f"imported {len(demo_set)} demonstration(s) of {demo_set.task} ({demo_set.robot}, {demo_set.rate:g} Hz, "
          f"arms {', '.join(demo_set.arms)}, {len(demo_set.joint_names)} joints) into {args.out}; "
          f"{n_rep} missing cell(s) interpolated")
    return 0
