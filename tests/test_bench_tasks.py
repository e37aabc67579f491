"""``lapsim bench tasks``: the many-seed statistics of the task oracles judged by their rules, and the
command end to end on one performance."""

from __future__ import annotations

import json

import pytest

from lapsim.bench import tasks as bench
from lapsim.cli import main


def _runs(n: int, *, fail: int = 0, time_s: float = 30.0, retried: int = 3, s2: float = 0.1, s3: float = 0.2):
    rows = []
    for k in range(n):
        ok = k >= fail
        rows.append({"task": "tissue_division", "seed": k, "subject": bench.SUBJECTS[k % 3], "success": ok,
                     "finished": True, "time_s": time_s + (k % 5), "wall_s": 1.0, "failure": "",
                     "criteria": {"duct divided": True, "held while cut": ok, "cut ends apart": ok},
                     "closings": 2 if k >= n - retried else 1, "grasps": 1, "subtask_s": [5.0 + k % 3, 4.0, 3.0],
                     "swing": [s2, s2] if k % 3 == 1 else [s3, s3]})
    return rows


def _by_name(checks):
    return {c["check"]: c for c in checks}


def test_healthy_runs_pass_every_check():
    row = bench.summarise("tissue_division", _runs(50, fail=2))
    assert row["success"] == "48/50" and row["criterion_failures"] == {"duct divided": 0, "held while cut": 2,
                                                                      "cut ends apart": 2}
    assert row["failures"] == "held while cut: 2, cut ends apart: 2" and row["failed_checks"] == "-"
    checks = _by_name(row["checks"])
    assert checks["success rate"]["value"] == pytest.approx(0.96) and checks["success rate"]["ok"]
    assert checks["swing span S2/S3 (worse arm)"]["value"] == pytest.approx(0.5)
    assert row["time_mean_s"] == pytest.approx(32.0, abs=0.2) and row["time_sd_s"] > 0


@pytest.mark.parametrize("change, failed", [
    ({"fail": 3}, "success rate"),  # 47/50 < 95 %
    ({"time_s": 50.0}, "mean time of successes (s)"),
    ({"retried": 0}, "performances with a missed grasp"),
    ({"s2": 0.19}, "swing span S2/S3 (worse arm)"),
])
def test_each_rule_can_fail(change, failed):
    row = bench.summarise("tissue_division", _runs(50, **change))
    assert row["failed_checks"] == failed


def test_few_seeds_report_the_statistics_without_judging_them():
    checks = _by_name(bench.checks("tissue_division", _runs(4, retried=0, s2=0.3)))
    assert checks["success rate"]["ok"] is True
    assert checks["performances with a missed grasp"]["ok"] is None
    assert checks["swing span S2/S3 (worse arm)"]["ok"] is None
    assert checks["swing span S2/S3 (worse arm)"]["value"] == pytest.approx(1.5)


def test_command_on_one_performance(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "tasks", "--seeds", "1", "--task", "tissue_division", "--workers", "1",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "tissue_division" in text and "1/1" in text and "successes/N" in text
    result = json.loads(out.read_text())["tasks"]
    assert result["seeds"] == 1 and [r["task"] for r in result["rows"]] == ["tissue_division"]
    (run,) = result["rows"][0]["runs"]
    assert run["success"] and all(run["criteria"].values()) and run["subject"] == "S1"
    with pytest.raises(SystemExit):
        main(["bench", "tasks", "--seeds", "0"])


def test_sim_rows_with_undefined_figures_are_written_as_null(tmp_path, monkeypatch, capsys):
    # The oracle-run rows of bench sim have no contact counts (NaN in the table): the JSON must still be
    # written, with null there, instead of a traceback from the strict JSON writer.
    from lapsim.bench import sim

    row = {"scene": "s", "condition": "c", "steps_per_s": 10.0, "real_time_factor": 0.02,
           "cpu_real_time_factor": float("nan"), "whole_run_real_time_factor": float("nan"),
           "mean_contacts": float("nan"), "instrument_contacts": float("nan"), "with_movable": float("nan"),
           "nv": 3, "vs_bare_instruments": 0.5}
    monkeypatch.setattr(sim, "run", lambda quick=False, seconds=2.0: [row])
    out = tmp_path / "sim.json"
    assert main(["bench", "sim", "--out", str(out)]) == 0
    (written,) = json.loads(out.read_text())["sim"]
    assert written["mean_contacts"] is None and written["steps_per_s"] == 10.0
    assert "wrote" in capsys.readouterr().out
