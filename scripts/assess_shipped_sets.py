"""The figures of docs/assessment.md, "On the shipped sets": lapsim assess (default settings: leave-one-out,
K = 10) on subsets of the shipped sets under demos/.

- tissue_division: reference runs 0-15, the held-out runs 16-21 assessed;
- clip_deployment: reference S2 runs 0-13, the held-out S2 runs 14-21 and every S3 run assessed, with the
  AUC of S3 against the held-out S2 runs for the score and for completion time alone.

Usage: .venv/bin/python scripts/assess_shipped_sets.py [--out FIGURES.json]
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lapsim.demos import load_set  # noqa: E402
from lapsim.io import atomic_write_json, json_ready  # noqa: E402
from lapsim.learn.assessment import assess  # noqa: E402
from lapsim.learn.assessment_skill import auc  # noqa: E402


def subset(ds, idx):
    s = copy.copy(ds)
    s.demos = [ds.demos[i] for i in idx]
    return s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", metavar="FILE.json", help="also write the figures as JSON")
    args = p.parse_args(argv)
    out = {}
    td = load_set(ROOT / "demos" / "tissue_division")
    t0 = time.perf_counter()
    r = assess(subset(td, range(16)), subset(td, range(16, len(td))))
    out["tissue_division"] = [(x["name"], x["score"], x["grade"]) for x in r["runs"]]
    print(f"tissue_division, reference runs 0-15 ({time.perf_counter() - t0:.0f} s): "
          + ", ".join(f"{n[-4:]} {s:.2f} {g}" for n, s, g in out["tissue_division"]))
    s2, s3 = (load_set(ROOT / "demos" / f"clip_deployment_{k}") for k in ("s2", "s3"))
    t0 = time.perf_counter()
    ref = subset(s2, range(14))
    held, other = assess(ref, subset(s2, range(14, len(s2)))), assess(ref, s3)

    def col(rep, key):
        return [x["score"] if key == "score" else x["metrics"]["completion_time"]["value"] for x in rep["runs"]]

    out["clip_deployment"] = {"s2_held_out": col(held, "score"), "s3": col(other, "score"),
                              "s2_time": col(held, "time"), "s3_time": col(other, "time"),
                              "s3_grades": [x["grade"] for x in other["runs"]],
                              "auc_score": auc(col(other, "score"), col(held, "score")),
                              "auc_time": auc(col(other, "time"), col(held, "time"))}
    c = out["clip_deployment"]
    print(f"clip_deployment, reference S2 runs 0-13 ({time.perf_counter() - t0:.0f} s): held-out S2 "
          f"{min(c['s2_held_out']):.2f} to {max(c['s2_held_out']):.2f} (median {np.median(c['s2_held_out']):.2f}); "
          f"S3 {min(c['s3']):.2f} to {max(c['s3']):.2f} (median {np.median(c['s3']):.2f}; grades "
          f"{ {g: c['s3_grades'].count(g) for g in sorted(set(c['s3_grades']))} }); AUC S3 worse than S2: "
          f"score {c['auc_score']:.2f}, completion time {c['auc_time']:.2f}")
    if args.out:
        atomic_write_json(args.out, json_ready(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
