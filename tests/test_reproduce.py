"""`lapsim reproduce gmm-table` and `keypoints` on a small synthetic set: the table structure, the paper's own
figures beside ours, invariants of the comparison (same K for k-means, same h0 for fixed bandwidth, subsets
partitioning the set), and the cumulative RMSE of the demonstrations against a hand computation. Our numbers
are not asserted to equal the paper's."""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from lapsim.demos import Demonstration, load_set, save_demo, write_manifest
from lapsim.errors import LapsimError
from lapsim.commands.reproduce import learning as R

from conftest import synthetic_demo

ARMS = ("left", "right")
JOINTS = tuple(f"{a}/{j}" for a in ARMS for j in ("pitch", "yaw", "insertion", "roll", "handle"))
UNITS = tuple("m" if j.endswith("insertion") else "rad" for j in JOINTS)
RATE = 10.0
PNG = b"\x89PNG\r\n\x1a\n"


def make_demo(seed: int, T: int, constant: bool = False) -> Demonstration:
    """The shared synthetic trainer demonstration (tests/conftest.py): a known joint template under a random
    monotone time warp, plus noise; labels at 0.4 and 0.7 of the motion, roll about x, no arm offsets."""
    return synthetic_demo(seed, T, constant=constant, rate=RATE, labels=(0.4, 0.7), roll_axis="x", arm_offset=0.0,
                          tip_offset=0.0, name=f"d{seed}", meta={"task": "synthetic_task"})


def write_set(directory: Path, n: int, lengths=(55, 65), constant: bool = False) -> Path:
    directory.mkdir(parents=True)
    rng = np.random.default_rng(7)
    files = []
    for i in range(n):
        d = make_demo(i, int(rng.integers(lengths[0], lengths[1] + 1)), constant)
        save_demo(directory / f"d{i}.npz", d)
        files.append({"name": f"d{i}.npz", "subject": "S1", "seed": i, "success": True, "n_samples": len(d)})
    write_manifest(directory, task="synthetic_task", robot="laptrainer", rate=RATE, arms=ARMS, joint_names=JOINTS,
                   joint_units=UNITS, subtasks=("a", "b", "c"), automatable=[False, False, False], files=files)
    return directory


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("rep")
    return (write_set(root / "main", 6), write_set(root / "extra", 5),
            write_set(root / "long", 5, lengths=(85, 105)))  # the key-point pipeline needs >= 256 samples in all


@pytest.fixture(scope="module")
def gmm(sets, tmp_path_factory):
    figs = tmp_path_factory.mktemp("gmmfigs")
    res = R.gmm_table([("main", sets[0])], n_subsets=2, leave_out=2, seed=5, figures_dir=figs)
    extra = R.gmm_table([("extra", sets[1])], n_subsets=2, leave_out=3, seed=6)
    res["sets"] += extra["sets"]
    R._gmm_bars(res, figs)
    return res, figs


def test_gmm_table_structure(gmm):
    res, figs = gmm
    assert [s["label"] for s in res["sets"]] == ["main", "extra"]
    main = res["sets"][0]
    assert main["n_demos"] == 6 and main["subset_size"] == 4 and main["n_subsets"] == 2
    for m in R.GMM_METHODS:
        for arm in ARMS:
            row = main["summary"][m][arm]
            assert row["rotational_deg"]["n"] == 2 and row["rotational_deg"]["mean"] > 0
            assert row["rotational_deg"]["sd"] >= 0 and row["translation_mm"]["mean"] > 0
            assert row["held_out_rotational_deg"]["n"] == 2
    # the extra set (5 demonstrations, leave_out=3 below) is too small to leave 3 out and keep 3: one fit on all
    extra = res["sets"][1]
    assert extra["n_subsets"] == 1 and extra["subset_size"] == 5
    assert extra["summary"]["adaptive"]["left"]["held_out_rotational_deg"]["mean"] is None
    assert set(main["ordering"]) == {"adaptive < kmeans", "adaptive < fixed", "with PCA < without PCA"}
    for name in ("gmm_fig6_main_left.png", "gmm_fig6_main_right.png", "gmm_table_main.png", "gmm_table_extra.png"):
        assert (figs / name).read_bytes()[:8] == PNG


def test_gmm_table_invariants_and_subsets(gmm):
    res, _ = gmm
    main = res["sets"][0]
    for entry in main["per_subset"]:
        assert sorted(entry["train"] + entry["held_out"]) == list(range(6)) and len(entry["held_out"]) == 2
        for arm in ARMS:
            e = entry["arms"][arm]
            assert e["kmeans"]["K"] == e["adaptive"]["K"]  # k-means with the same K
            assert e["fixed"]["h0"] == e["adaptive"]["h0"]  # fixed bandwidth with the same h0
    assert main["per_subset"][0]["train"] != main["per_subset"][1]["train"]
    # the ordering flags agree with the numbers they summarise
    for name, (a, b) in {"adaptive < kmeans": ("adaptive", "kmeans"), "adaptive < fixed": ("adaptive", "fixed"),
                         "with PCA < without PCA": ("adaptive", "adaptive_no_pca")}.items():
        for arm in ARMS:
            ra = [e["arms"][arm][a]["rotational_deg"] for e in main["per_subset"]]
            rb = [e["arms"][arm][b]["rotational_deg"] for e in main["per_subset"]]
            o = main["ordering"][name][arm]
            assert o["holds_on_mean"] == (np.mean(ra) < np.mean(rb))
            assert o["subsets_where_it_holds"] == sum(x < y for x, y in zip(ra, rb))


def test_gmm_in_sample_rms_by_hand(sets):
    """One subset's adaptive figure against Eq. 14 written out on a fresh fit of the same demonstrations."""
    from lapsim.learn.adapters import demoset_arrays
    from lapsim.learn.gmr import GMRModel

    res = R.gmm_table([("main", sets[0])], n_subsets=1, leave_out=2, seed=11)
    entry = res["sets"][0]["per_subset"][0]
    ds = load_set(sets[0])
    d = demoset_arrays(ds, arm="right", space="joint")
    X, L, T, names, units = d.arrays, d.labels, d.times, d.names, d.units
    idx = entry["train"]
    model = GMRModel(random_state=11).fit([X[i] for i in idx], [L[i] for i in idx], times=[T[i] for i in idx],
                                          names=names, units=units)
    mean, _ = model.predict()
    rot = [0, 1, 3, 4]
    want = math.degrees(math.sqrt(np.mean((model.aligned_[:, :, rot] - mean[None, :, rot]) ** 2)))
    assert entry["arms"]["right"]["adaptive"]["rotational_deg"] == pytest.approx(want, rel=1e-9)


def test_gmm_text_has_paper_figures_beside(gmm):
    res, _ = gmm
    text = R.format_gmm_table(res)
    for v in ("3.05", "3.08", "3.66", "3.13", "3.19", "3.14", "3.77", "10.97", "9.95"):
        assert v in text
    assert "paper's ordering" in text and res["verdict"] in text
    assert res["paper"]["rms_rotational_deg"]["kmeans"] == (3.08, 3.66)


def test_gmm_table_cli_writes_json(sets, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="experiment")
    R.add_reproduce_arguments(sub)
    args = parser.parse_args(["gmm-table", "--demos", str(sets[1]), "--no-extra", "--quick", "--leave-out", "3",
                              "--out", str(tmp_path / "o"), "--quiet"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "Adaptive mean shift" in out and "paper" in out
    data = json.loads((tmp_path / "o" / "gmm_table.json").read_text())
    assert data["quick"] is True and data["sets"][0]["n_subsets"] == 1 and data["sets"][0]["n_demos"] == 5
    assert data["paper"]["h0"] == [10.97, 9.95]


def test_missing_set_is_a_clear_error(tmp_path):
    with pytest.raises(LapsimError, match="missing"):
        R.gmm_table([("tissue_division", tmp_path / "none")], n_subsets=1)
    with pytest.raises(LapsimError, match="missing"):
        R.keypoints_table([("pin_transfer", tmp_path / "none", None)], repeats=1)


def test_failing_fits_are_reported_not_hidden(tmp_path):
    """A set with no joint motion: every GMR fit fails; the table says so instead of crashing or inventing rows."""
    still = write_set(tmp_path / "still", 4, constant=True)
    res = R.gmm_table([("still", still)], n_subsets=1, leave_out=0)
    s = res["sets"][0]
    for arm in ARMS:
        assert "constant" in s["per_subset"][0]["arms"][arm]["adaptive"]["error"]
        assert s["summary"]["adaptive"][arm]["rotational_deg"] == {"mean": None, "sd": None, "n": 0}
        assert s["ordering"]["adaptive < kmeans"][arm]["n_subsets"] == 0
    assert "does not hold at all" in res["verdict"]
    assert re.search(r"Adaptive mean shift\s+-\s+-\s", R.format_gmm_table(res))  # no numbers where no fit


# ------------------------------------------------------------------------------------------------ keypoints

@pytest.fixture(scope="module")
def kp(sets, tmp_path_factory):
    figs = tmp_path_factory.mktemp("kpfigs")
    res = R.keypoints_table([("main", sets[2], 4)], repeats=2, seed=2, figures_dir=figs)
    return res, figs


def test_keypoints_table_structure(kp):
    res, figs = kp
    s = res["sets"][0]
    assert s["n_demos_used"] == 4 and s["arm"] == "left" and len(s["runs"]) == 2
    for key in ("gen1_pca", "gen2_no_pca"):
        stages = s["summary"][key]["stages_s"]
        assert set(stages) == set(R.KP_STAGES)
        assert all(v["mean"] >= 0 and v["n"] == 2 for v in stages.values())
        assert s["summary"][key]["cumulative_rmse"]["mean"] > 0
    for run in s["runs"]:
        assert len(run["demos"]) == 4 and len(run["cumulative_rmse"]["demos"]) == 4
        assert run["gen1_below_every_demo"] == (run["cumulative_rmse"]["gen1_pca"] < min(run["cumulative_rmse"]["demos"]))
    assert (figs / "keypoints_cumrmse_main.png").read_bytes()[:8] == PNG
    text = R.format_keypoints_table(res)
    # 4 demonstrations: beside the paper's experiment 2 (5 trajectories), its Table 1 column and total
    for v in ("52.597", "245.726", "21.167", "4.274"):
        assert v in text
    assert "experiment 2" in text
    assert res["verdict"] in text


def test_keypoints_demo_cumulative_rmse_by_hand(sets, kp):
    """Each demonstration against the others: positions in mm, rotation vectors in degrees, linear time scaling
    to the average length, RMSE = sqrt(mean_t ||a_t - b_t||^2) -- written out here with numpy and scipy."""
    from scipy.spatial.transform import Rotation

    res, _ = kp
    run = res["sets"][0]["runs"][0]
    ds = load_set(sets[2])
    ref = Rotation.from_quat(ds.demos[0].tip_quat[0, 0], scalar_first=True).inv()
    X = []
    for i in run["demos"]:
        d = ds.demos[i]
        rv = (ref * Rotation.from_quat(d.tip_quat[:, 0], scalar_first=True)).as_rotvec()
        X.append(np.concatenate([d.tip_pos[:, 0] * 1000.0, np.degrees(rv)], axis=1))
    n = int(round(np.mean([x.shape[0] for x in X])))
    Xr = [np.stack([np.interp(np.linspace(0, 1, n), np.linspace(0, 1, x.shape[0]), x[:, c]) for c in range(6)],
                   axis=1) for x in X]
    want = [sum(math.sqrt(np.mean(np.sum((Xr[i] - Xr[j]) ** 2, axis=1))) for j in range(len(X)) if j != i)
            for i in range(len(X))]
    assert run["cumulative_rmse"]["demos"] == pytest.approx(want, rel=1e-9)


def test_keypoints_cli(sets, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="experiment")
    R.add_reproduce_arguments(sub)
    args = parser.parse_args(["keypoints", "--demos", str(sets[2]), "--quick", "--out", str(tmp_path / "k"),
                              "--quiet"])
    assert args.func(args) == 0
    assert "total" in capsys.readouterr().out
    data = json.loads((tmp_path / "k" / "keypoints.json").read_text())
    assert data["repeats"] == 2 and data["sets"][0]["n_demos_used"] == 5
    assert data["paper"]["total_s"]["with_pca"] == [155.198, 52.597]
