"""``lapsim bench``: runs the benchmark suites, prints their tables and writes one JSON file."""

from __future__ import annotations

import importlib
import os
import platform
import time

from lapsim import __version__
from lapsim.io import atomic_write_json, json_ready
from lapsim.report import print_table

LEARN_MODULES = ["lapsim.bench.learn_gmr", "lapsim.bench.learn_keypoints", "lapsim.bench.learn_hmc"]
LEARN_COLUMNS = ["name", "n", "seconds", "peer", "peer_seconds", "notes"]


def _machine() -> dict:
    import mujoco
    import numpy

    return {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "mujoco": mujoco.__version__, "numpy": numpy.__version__, "lapsim": __version__}


def run_benchmarks(suite: str = "all", out: str = "bench-results.json", quick: bool = False,
                   seconds: float = 2.0, seeds: int | None = None, tasks: list[str] | None = None,
                   workers: int | None = None, cluster: str | None = None) -> int:
    """Run ``suite`` (sim, record, learn, tasks or all), print the tables, write ``out``. Exit status 1
    when a task check fails (suite ``tasks``), else 0."""
    result: dict = {"machine": _machine(), "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "quick": quick}
    status = 0
    if suite in ("sim", "all"):
        from lapsim.bench import sim

        rows = sim.run(quick=quick, seconds=seconds)
        print("Simulation speed (one core; steps/s, real-time factor = steps/s x timestep)")
        print_table(rows, sim.COLUMNS)
        print()
        result["sim"] = rows
    if suite in ("record", "all"):
        from lapsim.bench import record

        rows = record.run(quick=quick, cluster=cluster)
        print("Recording throughput (synthetic subject S1)" + (f", local processes beside Ray ({cluster})"
                                                               if cluster else ""))
        print_table(rows, record.CLUSTER_COLUMNS if cluster else record.COLUMNS)
        print()
        result["record"] = rows
    if suite in ("learn", "all"):
        rows = []
        for name in LEARN_MODULES:
            rows.extend(importlib.import_module(name).run(quick=quick))
        print("Learning pipelines (seconds; peers in the same run)")
        print_table(rows, LEARN_COLUMNS)
        print()
        result["learn"] = rows
    if suite in ("tasks", "all"):
        from lapsim.bench import tasks as task_bench

        n = seeds if seeds is not None else (6 if quick else 50)
        rows = task_bench.run(seeds=n, tasks=tasks, workers=workers)
        print(f"Task oracles over {n} seeds (subjects S1/S2/S3 in turn, variability on, jittered scenes)")
        print_table(rows, task_bench.COLUMNS, task_bench.HEADERS)
        checks = [dict(c, task=r["task"], ok="n/a" if c["ok"] is None else c["ok"]) for r in rows for c in r["checks"]]
        print_table(checks, task_bench.CHECK_COLUMNS)
        print()
        result["tasks"] = {"seeds": n, "rows": rows}
        if any(c["ok"] is False for c in checks):
            status = 1
    atomic_write_json(out, json_ready(result))
    print(f"wrote {out}")
    return status


def run_learn_real(data, out: str, fetch: bool = False, shapes=None, jigsaws: bool = False) -> int:
    """``lapsim bench learn-real`` (:mod:`lapsim.bench.learn_real`): rows as they come, a summary, ``out``.
    Exit status 1 when a row misses the issue's bar (<= 0.95 and below the best single demonstration)."""
    from lapsim.bench import learn_real

    result: dict = {"machine": _machine(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    rows = learn_real.run_real(data, fetch=fetch, shapes=shapes, jigsaws=jigsaws)
    print()
    print("Relative score (mean DTW-RMSE / the linear-time mean's) per set and method")
    summ = learn_real.summary(rows)
    print_table(summ, ["set", "method", "shapes", "min", "median", "max", "ok", "beats_best"])
    result["learn_real"] = {"rows": rows, "summary": summ}
    atomic_write_json(out, json_ready(result))
    print(f"wrote {out}")
    return 0 if all(r["ok"] for r in rows) else 1
