"""lapsim reproduce assess (issue 14 part 4): Spearman and AUC against brute force, the per-task figures on
sets of known order (subject S3 against an S2 reference, held-out S2 runs), bad arguments refused, and one
tiny end-to-end run that records its own trainees."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from lapsim.commands.reproduce.assess import assess_task, auc, level_figures, spearman
from lapsim.demos import shipped_sets_dir


def _ranks(v):
    """Average ranks (1-based) by brute force: each value's rank is 1 + the number below it + half the ties."""
    v = list(v)
    return [1 + sum(u < x for u in v) + 0.5 * (sum(u == x for u in v) - 1) for x in v]


def test_spearman_and_auc_by_brute_force():
    rng = np.random.default_rng(4)
    x = rng.integers(0, 6, 25).astype(float)  # ties
    y = 0.5 * x + rng.normal(0, 1, 25)
    rx, ry = np.array(_ranks(x)), np.array(_ranks(y))
    rho = np.sum((rx - rx.mean()) * (ry - ry.mean())) / math.sqrt(np.sum((rx - rx.mean()) ** 2) * np.sum((ry - ry.mean()) ** 2))
    assert spearman(x, y) == pytest.approx(rho, rel=1e-12)
    worse, better = [3.0, 4.0, 5.0], [1.0, 2.0, 3.0]
    pairs = list(itertools.product(worse, better))
    assert auc(worse, better) == pytest.approx(sum(1.0 if a > b else 0.5 if a == b else 0.0 for a, b in pairs) / 9)
    assert auc(worse, better) == pytest.approx(8.5 / 9)
    assert math.isnan(spearman([1, 1, 1], [1, 2, 3]))
    f = level_figures({"lo": [5.0, 6.0], "mid": [3.0, 4.0], "hi": [1.0, 2.0]}, ["lo", "mid", "hi"])
    # values 5 6 3 4 1 2 (ranks 5 6 3 4 1 2) against levels 0 0 1 1 2 2 (ranks 1.5 1.5 3.5 3.5 5.5 5.5):
    # centred 1.5 2.5 -0.5 0.5 -2.5 -1.5 and -2 -2 0 0 2 2; rho = -16 / sqrt(17.5 * 16)
    assert f["spearman"] == pytest.approx(-16 / math.sqrt(17.5 * 16)) and f["auc"] == 1.0
    assert f["per_level"]["lo"]["mean"] == 5.5 and f["per_level"]["lo"]["sd"] == pytest.approx(math.sqrt(0.5))


def _part(tmp_path, name, lo, hi, tag):
    src = shipped_sets_dir() / name
    dst = tmp_path / tag
    dst.mkdir()
    manifest = json.loads((src / "manifest.json").read_text())
    manifest["files"] = manifest["files"][lo:hi]
    (dst / "manifest.json").write_text(json.dumps(manifest))
    for f in manifest["files"]:
        (dst / f["name"]).write_bytes((src / f["name"]).read_bytes())
    return dst


def test_the_figures_on_sets_of_known_order(tmp_path):
    ref = _part(tmp_path, "clip_deployment_s2", 0, 12, "reference")
    sets = {"S3": _part(tmp_path, "clip_deployment_s3", 0, 8, "s3"),
            "S2": _part(tmp_path, "clip_deployment_s2", 14, 22, "s2")}
    res = assess_task("clip_deployment", sets, ref, ["S3", "S2"])
    assert len(res["scores"]["S3"]) == 8 and len(res["scores"]["S2"]) == 8
    # S3's wider swing is seen by the score, not by the completion time
    assert res["score"]["auc"] >= 0.9 and res["score"]["spearman"] <= -0.6, res["score"]
    assert res["time"]["auc"] < res["score"]["auc"]
    assert res["score"]["auc"] == pytest.approx(auc(res["scores"]["S3"], res["scores"]["S2"]))


def test_bad_arguments_are_one_message_and_write_nothing(tmp_path, capsys):
    from lapsim.cli import main
    out = tmp_path / "f.json"
    for argv, text in ((["--reference-n", "2"], "at least 3"), (["--tasks", "juggling"], "unknown task"),
                       (["--levels", "S1,nobody"], "unknown subject"), (["--levels", "S1"], "at least two")):
        assert main(["reproduce", "assess", *argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and text in err, err
    assert not out.exists()


def test_a_tiny_run_records_and_prints_the_figures(tmp_path, capsys):
    from lapsim.cli import main
    out = tmp_path / "f.json"
    rc = main(["reproduce", "assess", "--tasks", "tissue_division", "--n", "1", "--reference-n", "3", "--levels",
               "S3,S2", "--work", str(tmp_path / "work"), "--out", str(out), "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "tissue_division" in text and "Spearman" in text and "target met" in text
    fig = json.loads(out.read_text())
    t = fig["tasks"][0]
    assert fig["levels"] == ["S3", "S2"] and t["n_reference"] == 3
    # one successful run per level, and the failed runs met on the way (scored when they reached every subtask)
    for lv in ("S3", "S2"):
        f = t["failures"][lv]
        assert f["runs"] - f["failed"] == 1
        assert len(t["scores"][lv]) == len(t["times"][lv]) == f["runs"] - f["unscored"]
    assert sorted(p.name for p in (tmp_path / "work" / "tissue_division").iterdir()) == ["S2", "S3", "reference_S2"]
    # the same --work with another seed: its folders hold other recordings; one line naming --work, nothing changed
    before = out.read_bytes()
    rc = main(["reproduce", "assess", "--tasks", "tissue_division", "--n", "1", "--reference-n", "3", "--levels",
               "S3,S2", "--seed", "7", "--work", str(tmp_path / "work"), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and f"--work {tmp_path / 'work'}" in err[0] and "field 'recording.seed'" in err[0]
    assert "give a new --work folder" in err[0] and out.read_bytes() == before


def test_spearman_gain_bootstrap():
    """The score's advantage over time: none when the score is the time; clear when the score is the level
    itself and the time is unrelated noise; the same seed gives the same interval."""
    from lapsim.commands.reproduce.assess import spearman_gain
    rng = np.random.default_rng(3)
    levels = ["novice", "intermediate", "expert"]
    times = {lv: list(rng.normal(50, 10, 10)) for lv in levels}
    same = spearman_gain(times, times, levels, n_boot=200)
    assert same["diff"] == 0.0 and same["ci95"] == [0.0, 0.0] and same["p_not_better"] == 1.0
    scores = {lv: list(10.0 * (2 - k) + rng.normal(0, 1, 10)) for k, lv in enumerate(levels)}
    g = spearman_gain(scores, times, levels, n_boot=300)
    r = [k for k in range(3) for _ in range(10)]
    s = sum((scores[lv] for lv in levels), [])
    t = sum((times[lv] for lv in levels), [])
    assert g["diff"] == pytest.approx(spearman(s, r) - spearman(t, r))
    assert g["ci95"][1] < 0 and g["p_not_better"] == 0.0 and g["n_runs"] == 30
    assert spearman_gain(scores, times, levels, n_boot=300) == g


def test_the_verdict_when_both_separate_the_levels_fully():
    """Scores and times that each put every novice above every intermediate above every expert (the suture at
    n = 10): their Spearman correlations are equal in every resample, and the table says no difference can
    show, rather than that time ranks at least as well."""
    from lapsim.commands.reproduce.assess import format_results, level_figures, spearman_gain
    levels = ["novice", "intermediate", "expert"]
    scores = {lv: [30.0 - 10 * k + 0.1 * i for i in range(5)] for k, lv in enumerate(levels)}
    times = {lv: [130.0 - 25 * k - 0.3 * i for i in range(5)] for k, lv in enumerate(levels)}  # other order within
    g = spearman_gain(scores, times, levels, n_boot=200)
    assert g["diff"] == 0.0 and g["ci95"] == [0.0, 0.0]
    s, t = level_figures(scores, levels), level_figures(times, levels)
    res = {"task": "running_suture", "score": s, "time": t, "failures": {}, "gain": g, "meets_target": True,
           "time_meets_target": True}
    text = format_results([res], levels, "expert")
    assert "no difference can show" in text and "time alone ranks skill at least as well" not in text
