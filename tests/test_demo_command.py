"""``lapsim demo``: a reduced run (one task, one method, one perturbed scene) checked against the public API
(the same model from ``lapsim learn``, the same scene replayed by ``lapsim.replay.replay``), its recording
read back, its figure, no Rerun warnings; and every bad argument refused before any work."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lapsim.demos import shipped_sets_dir

REPO = Path(__file__).resolve().parents[1]
TASK, METHOD = "tissue_division", "average"


def _demo(args, cwd):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "lapsim", "demo", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=1800)


@pytest.fixture(scope="module")
def reduced_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("demo")
    out = tmp / "out"
    res = _demo(["--out", str(out), "--tasks", TASK, "--methods", METHOD, "--n", "1", "--workers", "2",
                 "--seed", "3"], tmp)
    return res, out


def test_reduced_run_matches_the_public_api(reduced_run, tmp_path):
    from lapsim.commands.learn import learn
    from lapsim.replay import jitter_seeds, load_models, make_plan, replay

    res, out = reduced_run
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    seeds = jitter_seeds(3, 1)
    assert summary["jitter_seeds"] == seeds and summary["n"] == 1
    entry = summary["tasks"][TASK]["methods"][METHOD]
    closed, base = entry["closed_loop"]["runs"], entry["baseline"]["runs"]
    assert [r["jitter_seed"] for r in closed] == seeds == [r["jitter_seed"] for r in base]
    # the model is the one `lapsim learn` writes with the same seed, byte for byte
    model = out / "models" / f"{TASK}_{METHOD}.npz"
    again = tmp_path / "again.npz"
    learn(shipped_sets_dir() / TASK, METHOD, again, seed=3)
    assert model.read_bytes() == again.read_bytes()
    # the closed-loop row is what a replay of that model on that perturbed scene gives
    direct = replay(make_plan(load_models([str(model)])), TASK, jitter_seed=seeds[0], perturbation="wide")
    assert closed[0]["success"] == direct.success
    assert closed[0]["events"] == [f"{e['kind']}@{e['time']:.2f}" for e in direct.events]
    rate = f"{int(direct.success)}/1"
    assert entry["closed_loop"]["rate"] == rate
    row = [ln for ln in res.stdout.splitlines() if ln.startswith(TASK) and METHOD in ln]
    assert len(row) == 1 and row[0].split()[2] == rate, res.stdout


def test_reduced_run_recording_and_figure(reduced_run):
    from PIL import Image

    from lapsim.review import rrd_entities, verify_rrd

    res, out = reduced_run
    assert res.returncode == 0, res.stderr[-2000:]
    # Rerun's own warnings (an invalid entity path, a bad blueprint) go to stderr: none
    assert "warn" not in res.stderr.lower(), res.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    rrd = Path(summary["tasks"][TASK]["recording"])
    assert rrd == out / f"replay_{TASK}.rrd"
    verify_rrd(rrd)
    ents = rrd_entities(rrd)
    name = f"{METHOD}_closed_loop"
    sub = ents[f"/plots/subtask/{name}"]["Scalars:scalars"]
    assert sub == ents[f"/plots/joints/left/{name}"]["Scalars:scalars"] > 100  # one index per recorded frame
    assert 5 <= ents["/camera/endoscope"]["EncodedImage:blob"] <= 30
    assert any(e.startswith("/objects/") and "/executed/" in e for e in ents)
    assert any(e.startswith("/objects/") and "/planned/" in e for e in ents)
    views = rrd_entities(rrd, store="Blueprint")
    assert views, "no blueprint stored"
    fig = Path(summary["tasks"][TASK]["figure"])
    with Image.open(fig) as im:
        assert im.size[0] > 600 and im.size[1] > 250


@pytest.mark.parametrize("args, message", [
    (["--tasks", "tissue_division,knot_tying"], "--tasks: knot_tying not known"),
    (["--methods", "gmr,dmp"], "--methods: dmp not known"),
    (["--n", "-1"], "--n must be in"),
    (["--workers", "0"], "--workers must be in"),
    (["--seed", "-2"], "--seed must be in"),
    (["--demos", "no_such_folder"], "--demos no_such_folder: not a folder"),
])
def test_bad_arguments_are_refused_before_any_work(tmp_path, monkeypatch, capsys, args, message):
    from lapsim.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--out", str(tmp_path / "out"), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_an_output_that_is_a_file_is_refused(tmp_path, capsys):
    from lapsim.cli import main

    f = tmp_path / "taken"
    f.write_text("mine")
    assert main(["demo", "--out", str(f)]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert f.read_text() == "mine"
