"""`lapsim learn`: model, report, CSV and figures written; round trips; bad input rejected with nothing of the
user's overwritten. Synthetic sets are built here with lapsim.demos.save_demo / write_manifest."""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from lapsim.demos import Demonstration, save_demo, write_manifest
from lapsim.errors import LapsimError
from lapsim.commands.learn import add_learn_arguments, learn, read_csv, run_learn

from conftest import synthetic_demo

ARMS = ("left", "right")
JOINTS = tuple(f"{a}/{j}" for a in ARMS for j in ("pitch", "yaw", "insertion", "roll", "handle"))
UNITS = tuple("m" if j.endswith("insertion") else "rad" for j in JOINTS)
SUBTASKS = ("reach", "act", "retract")
RATE = 10.0
PNG = b"\x89PNG\r\n\x1a\n"


def make_demo(seed: int, T: int, constant: bool = False) -> Demonstration:
    """The shared synthetic trainer demonstration (tests/conftest.py), labels at 1/3 and 2/3 of the motion."""
    return synthetic_demo(seed, T, constant=constant, rate=RATE)


def write_synthetic_set(directory: Path, n: int = 6, lengths=(90, 110), automatable=(False, True, False),
                        constant: bool = False, seed: int = 0) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1000 + seed)
    files = []
    for i in range(n):
        d = make_demo(seed * 100 + i, int(rng.integers(lengths[0], lengths[1] + 1)), constant=constant)
        save_demo(directory / f"demo_{i}.npz", d)
        files.append({"name": f"demo_{i}.npz", "subject": "S1", "seed": i, "success": True, "n_samples": len(d)})
    write_manifest(directory, task="synthetic_task", robot="laptrainer", rate=RATE, arms=ARMS, joint_names=JOINTS,
                   joint_units=UNITS, subtasks=SUBTASKS, automatable=list(automatable), files=files)
    return directory


@pytest.fixture(scope="module")
def demoset(tmp_path_factory) -> Path:
    return write_synthetic_set(tmp_path_factory.mktemp("sets") / "synthetic")


def csv_with_stdlib(path: Path):
    """Read a CSV with Python's csv module (a parser independent of lapsim's)."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array([[float(c) for c in r] for r in rows[1:]])


# ------------------------------------------------------------------------------------------------ gmr

@pytest.fixture(scope="module")
def gmr_run(demoset, tmp_path_factory):
    out = tmp_path_factory.mktemp("gmr")
    rep = learn(demoset, "gmr", out / "model.npz", arm="all", figures=out / "figs", trajectory_csv=out / "traj.csv",
                seed=3)  # every arm in one model (without --arm: the whole-task model, tests/test_task_models.py)
    return out, rep


def test_gmr_writes_model_report_csv_figures(gmr_run):
    out, rep = gmr_run
    assert (out / "model.npz").is_file()
    on_disk = json.loads((out / "model.report.json").read_text())
    assert on_disk["method"] == "gmr" and on_disk["inputs"]["n_demos"] == 6
    assert on_disk["K"] == rep["K"] >= 1 and on_disk["h0"] > 0
    assert set(on_disk["rms"]["per_instrument"]) == set(ARMS)
    for arm in ARMS:
        r = on_disk["rms"]["per_instrument"][arm]
        assert r["rotational_deg"] > 0 and r["translation_mm"] > 0
    assert {"dtw", "pca", "bandwidth", "primitives", "gmm"} <= set(on_disk["stage_timings_s"])
    assert {"load", "fit", "write", "total"} <= set(on_disk["timings_s"])
    for arm in ARMS:
        png = out / "figs" / f"gmr_{arm}.png"
        assert png.read_bytes()[:8] == PNG
    # nothing but the outputs is left in the folder (no staged temporaries)
    assert sorted(p.name for p in out.iterdir()) == ["figs", "model.npz", "model.report.json", "traj.csv"]


def test_gmr_csv_round_trip_and_model_predicts_it(gmr_run):
    from lapsim.learn.gmr import GMRModel

    out, _ = gmr_run
    header, values = csv_with_stdlib(out / "traj.csv")
    assert header == ["t", *JOINTS]
    header2, values2 = read_csv(out / "traj.csv")
    assert header2 == header and np.array_equal(values, values2)
    model = GMRModel.load(out / "model.npz")
    mean, _ = model.predict()
    assert np.array_equal(values[:, 0], model.t_)
    assert np.array_equal(values[:, 1:], mean)  # repr() floats round-trip exactly
    # the time column is the reference demonstration's own time base (seconds from its first sample)
    assert values[0, 0] == 0.0 and np.allclose(np.diff(values[:, 0]), 1.0 / RATE)


def test_gmr_rms_matches_brute_force(demoset, gmr_run):
    """The report's per-instrument figures against Eq. 14 written out by hand on the same fit."""
    from lapsim.demos import load_set
    from lapsim.learn.gmr import USER_DEFAULTS, GMRModel

    _, rep = gmr_run
    ds = load_set(demoset)
    X = [d.qpos for d in ds.demos]
    assert rep["projection"] == "moments" and rep["select_k"] == "dtw"  # lapsim learn's defaults on a user's set
    model = GMRModel(random_state=3, **USER_DEFAULTS).fit(X, [d.label for d in ds.demos], times=[d.t for d in ds.demos],
                                         names=JOINTS, units=UNITS)
    mean, _ = model.predict()
    err = model.aligned_ - mean[None]
    for k, arm in enumerate(ARMS):
        rot = [5 * k + j for j in (0, 1, 3, 4)]
        lin = [5 * k + 2]
        want_rot = math.degrees(math.sqrt(np.mean(err[:, :, rot] ** 2)))
        want_lin = 1000.0 * math.sqrt(np.mean(err[:, :, lin] ** 2))
        got = rep["rms"]["per_instrument"][arm]
        assert got["rotational_deg"] == pytest.approx(want_rot, rel=1e-9)
        assert got["translation_mm"] == pytest.approx(want_lin, rel=1e-9)
    # and the fit recovers the known template: the error is a few times the noise, not the motion's size
    assert rep["rms"]["per_instrument"]["left"]["rotational_deg"] < 3.0


def test_gmr_one_arm_tip_space_and_subtask(demoset, tmp_path):
    rep = learn(demoset, "gmr", tmp_path / "m.npz", arm="right", space="tip", subtask="act",
                trajectory_csv=tmp_path / "t.csv", primitives="kmeans", pca=False)
    header, values = csv_with_stdlib(tmp_path / "t.csv")
    assert header == ["t", "right/tip_x", "right/tip_y", "right/tip_z"]
    assert list(rep["rms"]["per_instrument"]) == ["right"]
    assert rep["inputs"]["subtask"] == {"index": 1, "name": "act"}
    assert rep["primitives"] == "kmeans" and rep["pca"] is False
    # only the 'act' samples: the reference demonstration's subtask-1 span
    from lapsim.demos import load_set

    ds = load_set(demoset)
    ref = ds.demos[rep["reference_index"]]
    assert values.shape[0] == int(np.sum(ref.label == 1))


def test_param_sets_declared_estimator_parameters(demoset, tmp_path, capsys):
    from lapsim.learn import load

    parser = argparse.ArgumentParser()
    add_learn_arguments(parser)
    args = parser.parse_args([str(demoset), "--method", "gmr", "--arm", "left", "--out", str(tmp_path / "m.npz"),
                              "--param", "projection=moments", "--param", "n_components=3",
                              "--param", "primitives=kmeans"])
    assert run_learn(args) == 0
    model = load(tmp_path / "m.npz")
    assert model.projection == "moments" and model.n_components == 3 and model.K_ == 3
    for bad, match in ((["--param", "nope=1"], "unknown parameter 'nope'"),
                       (["--param", "projection=xyz"], "parameter projection must be one of"),
                       (["--param", "projection"], "expected NAME=VALUE"),
                       (["--param", "tol=[1]"], "VALUE must be a number"),
                       (["--param", "tol=1", "--param", "tol=2"], "given twice")):
        out = tmp_path / "never.npz"
        a = parser.parse_args([str(demoset), "--method", "gmr", "--out", str(out), *bad])
        with pytest.raises(LapsimError, match=match):
            run_learn(a)
        assert not out.exists()


# ------------------------------------------------------------------------------------------------ others

def test_keypoints_csv_is_pose_and_matches_model(demoset, tmp_path):
    from lapsim.learn.keypoints import KeypointModel

    rep = learn(demoset, "keypoints", tmp_path / "kp.npz", trajectory_csv=tmp_path / "kp.csv",
                figures=tmp_path / "f", arm="left")
    header, values = csv_with_stdlib(tmp_path / "kp.csv")
    assert header == ["t"] + [f"left/tip_{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    assert np.allclose(np.linalg.norm(values[:, 4:8], axis=1), 1.0)
    model = KeypointModel.load(tmp_path / "kp.npz")
    pos, quat = model.generalized_pose()
    assert np.array_equal(values[:, 1:4], pos) and np.array_equal(values[:, 4:8], quat)
    assert np.allclose(values[:, 0], np.arange(values.shape[0]) / RATE)
    c = rep["cumulative_rmse"]
    assert len(c["demos"]) == 6 and c["generalized"] > 0
    assert set(rep["stage_timings_s"]) >= {"preprocessing", "initial_keypoints", "hmm_discretization",
                                           "hmm_training_inference", "dtw_alignment", "weighting_interpolation"}
    for name in ("keypoints_cumulative_rmse.png", "keypoints_trajectory.png"):
        assert (tmp_path / "f" / name).read_bytes()[:8] == PNG


def test_average_csv_and_model(demoset, tmp_path):
    from lapsim.learn.averaging import CurveAverager

    rep = learn(demoset, "average", tmp_path / "avg.npz", trajectory_csv=tmp_path / "avg.csv", arm="right")
    assert rep["subtask_averaged"] == {"index": 1, "name": "act"}  # the first automatable subtask
    header, values = csv_with_stdlib(tmp_path / "avg.csv")
    assert header == ["t"] + [f"right/tip_{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    model = CurveAverager.load(tmp_path / "avg.npz")
    assert np.array_equal(values[:, 1:], model.average_)
    assert np.allclose(values[:, 0], np.arange(model.length_) / RATE)


def test_recognizer_report_and_cli(demoset, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_learn_arguments(parser)
    args = parser.parse_args([str(demoset), "--method", "recognizer", "--out", str(tmp_path / "rec.npz"),
                              "--figures", str(tmp_path / "figs"), "--seed", "1"])
    assert run_learn(args) == 0
    printed = capsys.readouterr().out
    assert "recognizer model of 6 demonstrations" in printed
    rep = json.loads((tmp_path / "rec.report.json").read_text())
    r = rep["recognition_in_sample"]
    assert r["n"] == 6 and r["n_ok"] + r["n_false"] + r["n_missed"] == 6
    assert rep["subtask_manual"]["index"] == 0 and rep["subtask_auto"]["index"] == 1
    assert (tmp_path / "figs" / "recognizer_theta.png").read_bytes()[:8] == PNG
    from lapsim.learn.recognition import CompletionRecognizer

    assert CompletionRecognizer.load(tmp_path / "rec.npz").n_states_ == rep["n_states_manual"] + rep["n_states_auto"]


# ------------------------------------------------------------------------------------------------ bad input

@pytest.fixture
def sentinel(tmp_path) -> Path:
    p = tmp_path / "existing.npz"
    p.write_bytes(b"the user's own file")
    return p


def _unchanged(p: Path) -> bool:
    return p.read_bytes() == b"the user's own file" and not [q for q in p.parent.iterdir() if q.name.startswith(".")]


@pytest.mark.parametrize("kwargs, match", [
    (dict(method="gmr", arm="middle"), "unknown arm 'middle'"),
    (dict(method="gmr", subtask=7), "subtask 7 is out of range"),
    (dict(method="gmr", subtask="cut"), "unknown subtask 'cut'"),
    (dict(method="keypoints", primitives="fixed"), "--primitives applies to --method gmr only"),
    (dict(method="recognizer", trajectory_csv="x.csv"), "no generalized trajectory"),
    (dict(method="average", space="joint"), "--space applies"),
    (dict(method="recognizer", subtask=1), "must be a manual subtask followed by an automatable one"),
    (dict(method="fit-everything"), "unknown method"),
])
def test_bad_options_rejected_before_anything_is_written(demoset, sentinel, kwargs, match):
    method = kwargs.pop("method")
    with pytest.raises(LapsimError, match=match):
        learn(demoset, method, sentinel, **kwargs)
    assert _unchanged(sentinel)


def test_missing_set_and_unwritable_outputs(demoset, sentinel, tmp_path):
    with pytest.raises(LapsimError, match="no such demonstration set"):
        learn(tmp_path / "nowhere", "gmr", sentinel)
    with pytest.raises(LapsimError, match="not a folder|no such file"):
        learn(sentinel, "gmr", tmp_path / "m.npz")
    with pytest.raises(LapsimError, match="does not exist"):
        learn(demoset, "gmr", tmp_path / "no_folder" / "m.npz")
    with pytest.raises(LapsimError, match="is a folder"):
        learn(demoset, "gmr", tmp_path)
    with pytest.raises(LapsimError, match="both the model and the report"):
        learn(demoset, "gmr", sentinel, report=sentinel)
    with pytest.raises(LapsimError, match="does not exist"):
        learn(demoset, "gmr", sentinel, trajectory_csv=tmp_path / "no_folder" / "t.csv")
    with pytest.raises(LapsimError, match="not a folder"):
        learn(demoset, "gmr", sentinel, figures=sentinel)
    assert _unchanged(sentinel)
    assert not (tmp_path / "m.npz").exists()


def test_refuses_to_overwrite_the_sets_own_files(demoset):
    before = (demoset / "demo_0.npz").read_bytes()
    with pytest.raises(LapsimError, match="file of the demonstration set"):
        learn(demoset, "gmr", demoset / "demo_0.npz")
    with pytest.raises(LapsimError, match="file of the demonstration set"):
        learn(demoset, "gmr", demoset.parent / "m.npz", report=demoset / "manifest.json")
    assert (demoset / "demo_0.npz").read_bytes() == before


def test_wrong_robot_set_for_recognizer(tmp_path, sentinel):
    ds = write_synthetic_set(tmp_path / "no_auto", n=3, automatable=(False, False, False))
    with pytest.raises(LapsimError, match="robot 'laptrainer'.*needs a manual subtask followed by an automatable"):
        learn(ds, "recognizer", sentinel)
    with pytest.raises(LapsimError, match="needs an automatable subtask"):  # the one-arm form's default subtask
        learn(ds, "average", sentinel, arm="left")
    assert _unchanged(sentinel)


def test_failing_fit_leaves_existing_outputs(tmp_path, sentinel):
    ds = write_synthetic_set(tmp_path / "still", n=3, constant=True)
    report = tmp_path / "r.json"
    report.write_text("{}")
    with pytest.raises(LapsimError, match="constant"):
        learn(ds, "gmr", sentinel, report=report, trajectory_csv=tmp_path / "t.csv")
    assert _unchanged(sentinel) and report.read_text() == "{}" and not (tmp_path / "t.csv").exists()


def test_single_demonstration_set_rejected(tmp_path, sentinel):
    ds = write_synthetic_set(tmp_path / "one", n=1)
    with pytest.raises(LapsimError, match="at least 2"):
        learn(ds, "gmr", sentinel)
    assert _unchanged(sentinel)
