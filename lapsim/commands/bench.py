"""``lapsim bench [SUITE]``: speed measurements; prints a table and writes JSON (:mod:`lapsim.bench`)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("suite", nargs="?", choices=["sim", "record", "learn", "all"], default="all",
                        help="which benchmarks (default: %(default)s)")
    parser.add_argument("--out", default="bench-results.json", help="JSON file to write (default: %(default)s)")
    parser.add_argument("--quick", action="store_true", help="smaller sizes, for a fast look")
    parser.add_argument("--seconds", type=float, default=2.0,
                        help="simulated seconds per scene measurement (default: %(default)s)")


def run(args: argparse.Namespace) -> int:
    from lapsim.bench.runner import run_benchmarks

    return run_benchmarks(args.suite, out=args.out, quick=args.quick, seconds=args.seconds)
