"""The long form of the fuzz suite (issue 13): every fixed hostile case of tests/fuzzlib.py plus N seeded random
damages to manifests, model headers and mappings, each run in-process through ``lapsim.cli.main`` on every
command that reads it. Prints the counts: refused cleanly (exit 2, one error line, nothing changed), accepted
(a random damage that left a valid input: exit 0, no traceback), and failures by kind.

    .venv/bin/python scripts/fuzz.py [--random N] [--seed K] [--only SUBSTRING]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

import fuzzlib  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--random", type=int, default=300, help="random damages (default 300)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default=None, help="run only the cases whose name holds this")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args()

    out_buf, err_buf = io.StringIO(), io.StringIO()

    def capture():
        o, e = out_buf.getvalue(), err_buf.getvalue()
        out_buf.seek(0), out_buf.truncate(), err_buf.seek(0), err_buf.truncate()
        return o, e

    t0 = time.perf_counter()
    counts: Counter = Counter()
    failures: list[str] = []
    accepted: list[str] = []
    with tempfile.TemporaryDirectory(prefix="lapsim-fuzz-") as tmp:
        tmp = Path(tmp)
        with contextlib.redirect_stdout(out_buf), contextlib.redirect_stderr(err_buf):
            base = fuzzlib.make_base(tmp / "base")
        capture()
        cases = {**fuzzlib.all_cases(), **fuzzlib.random_cases(args.seed, args.random)}
        if args.only:
            cases = {k: v for k, v in cases.items() if args.only in k}
        base_before = fuzzlib.snapshot(base["root"])
        for k, (name, build) in enumerate(sorted(cases.items())):
            case_dir = tmp / f"case{k}"
            case_dir.mkdir()
            with contextlib.redirect_stdout(out_buf), contextlib.redirect_stderr(err_buf):
                runs = build(base, case_dir)
                for argv in runs:
                    problems = fuzzlib.run_case(case_dir, argv, capture)
                    random_case = name.startswith("random")
                    if random_case and problems and all(p.startswith(("exit status 0", "expected one error line",
                                                                      "files changed or added")) for p in problems):
                        counts["accepted (valid after the damage)"] += 1
                        accepted.append(f"{name}: lapsim {argv[0]}")
                    elif problems:
                        kind = ("traceback" if any(p.startswith(("raised", "traceback")) for p in problems) else
                                "wrong exit status" if any(p.startswith("exit status") for p in problems) else
                                "files changed" if any(p.startswith("files") for p in problems) else "message")
                        counts[f"FAILED: {kind}"] += 1
                        failures.append(f"{name}: lapsim {' '.join(argv)[:150]}: {'; '.join(problems)[:300]}")
                    else:
                        counts["refused cleanly"] += 1
                    counts["runs"] += 1
            counts["cases"] += 1
        if fuzzlib.snapshot(base["root"]) != base_before:
            counts["FAILED: the valid inputs changed"] += 1
    print(f"lapsim fuzz: {counts['cases']} cases ({len(fuzzlib.all_cases())} fixed, {args.random} random, seed "
          f"{args.seed}), {counts['runs']} command runs in {time.perf_counter() - t0:.0f} s")
    for key in sorted(k for k in counts if k not in ("cases", "runs")):
        print(f"  {key}: {counts[key]}")
    for f in failures[: 50 if args.verbose else 10]:
        print("  " + f)
    if args.verbose:
        for a in accepted:
            print("  accepted: " + a)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
