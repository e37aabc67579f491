"""Whole tasks from one command (issue 12 part 4): ``lapsim learn DEMOS --method M`` writes one task-model
bundle (lapsim.learn.task_model) covering every arm (and, for averages, every subtask); it round-trips
through lapsim.learn.load into the very models the per-arm / per-subtask forms write; ``lapsim replay`` plays
it as it plays those models together; a model covering part of the task is refused naming what is missing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lapsim.cli import main
from lapsim.commands.learn import learn
from lapsim.errors import LapsimError
from lapsim.learn import load
from lapsim.learn._persist import load_model, save_model
from lapsim.learn.task_model import TaskModel
from lapsim.tasks import get_task

pytestmark = pytest.mark.xdist_group("recorded_set")  # one worker records the shared set (conftest.py)

TASK = "tissue_division"
SCENE = "laptrainer_tissue_division"


@pytest.fixture(scope="module")
def td_dir(recorded_set) -> Path:
    """The shared recorded tissue-division set (its folder, as `lapsim learn` reads it)."""
    return Path(recorded_set(TASK, 5).path)


@pytest.fixture(scope="module")
def learned(td_dir, tmp_path_factory):
    """method -> (bundle file, report, {(arm, subtask): the single model file of the per-arm/-subtask form})."""
    from lapsim.demos import load_set

    ds = load_set(td_dir)
    out = {}
    for method in ("gmr", "keypoints", "average"):
        d = tmp_path_factory.mktemp(f"task_{method}")
        rep = learn(td_dir, method, d / "bundle.npz", seed=4)
        singles = {}
        pairs = [(a, k) for k in range(len(ds.subtasks)) for a in ds.arms] if method == "average" else \
            [(a, None) for a in ds.arms]
        for arm, k in pairs:
            f = d / f"single_{arm}_{k}.npz"
            learn(td_dir, method, f, arm=arm, subtask=k, seed=4)
            singles[(arm, k)] = f
        out[method] = (d / "bundle.npz", rep, singles)
    return out


@pytest.mark.parametrize("method", ["gmr", "keypoints", "average"])
def test_bundle_round_trips_into_the_single_models(learned, method):
    path, rep, singles = learned[method]
    bundle = load(path)
    assert type(bundle) is TaskModel and bundle.model_kind == "task_model"
    assert bundle.task == TASK and bundle.robot == "laptrainer" and bundle.method == method
    assert rep["form"] == "task_model" and rep["n_parts"] == len(singles) == len(bundle.parts)
    assert bundle.covered() == set(singles)
    kind = {"gmr": "gmr", "keypoints": "keypoints", "average": "curve_average"}[method]
    assert bundle.kinds == [kind]
    for part in bundle.parts:
        # each part holds exactly the arrays and header the per-arm / per-subtask form writes
        want_arrays, want_meta, want_kind = load_model(singles[(part.arm, part.subtask)])
        tmp = path.with_name(f"back_{part.arm}_{part.subtask}.npz")
        part.model.save(tmp)
        got_arrays, got_meta, got_kind = load_model(tmp)
        assert got_kind == want_kind == kind and got_meta == want_meta
        assert set(got_arrays) == set(want_arrays)
        for name in want_arrays:
            np.testing.assert_array_equal(got_arrays[name], want_arrays[name], err_msg=name)
        assert (part.jaw is not None) == (method != "gmr")
    # saving the loaded bundle again gives the same bytes (nothing lost, nothing pickled)
    again = path.with_name("again.npz")
    bundle.save(again)
    assert again.read_bytes() == path.read_bytes()


def test_the_bundle_header_lists_each_part(learned):
    path, _, _ = learned["average"]
    arrays, meta, kind = load_model(path)
    n_sub = len(get_task(TASK).subtasks)  # one average per arm and subtask
    assert kind == "task_model" and len(meta["parts"]) == 2 * n_sub
    assert {(p["arm"], p["subtask"]) for p in meta["parts"]} == {(a, k) for a in ("left", "right") for k in range(n_sub)}
    assert all(p["kind"] == "curve_average" and p["jaw"] and p["meta"]["params"]["arm"] == p["arm"]
               for p in meta["parts"])
    assert all(name.startswith(("p", "jaw")) for name in arrays)


def _plans_equal(a, b):
    assert len(a.segments) == len(b.segments) and a.robot == b.robot
    assert a.task == TASK  # the bundle knows its task (a single GMR or average file need not)
    for sa, sb in zip(a.segments, b.segments):
        assert type(sa) is type(sb)
        np.testing.assert_array_equal(sa.t, sb.t)
        for field in ("q", "pos", "quat", "jaw"):
            da, db = getattr(sa, field, {}), getattr(sb, field, {})
            assert set(da) == set(db)
            for arm in da:
                if da[arm] is None or db[arm] is None:
                    assert da[arm] is None and db[arm] is None
                else:
                    np.testing.assert_allclose(da[arm], db[arm], rtol=0, atol=1e-12)


def _same_replay(r1, r2):
    assert r1.success == r2.success and r1.completed == r2.completed and r1.reason == r2.reason
    assert [e["kind"] if "kind" in e else e for e in r1.events] == [e["kind"] if "kind" in e else e for e in r2.events]
    assert r1.control_steps == r2.control_steps


def test_gmr_bundle_replays_as_the_per_arm_models(learned):
    from lapsim.replay import load_models, make_plan, replay

    path, _, singles = learned["gmr"]
    bundle_plan = make_plan(load_models([path]), closed_loop=False)  # its open-loop form (the baseline)
    arm_plan = make_plan(load_models([singles[(a, None)] for a in ("left", "right")]))
    _plans_equal(bundle_plan, arm_plan)
    r_bundle, r_arms = replay(bundle_plan, SCENE), replay(arm_plan, SCENE)
    assert r_bundle.completed and not r_bundle.unstable
    _same_replay(r_bundle, r_arms)


def test_average_bundle_through_the_cli_replays_as_the_per_subtask_models(learned, td_dir, tmp_path, capsys):
    """`lapsim learn SET --method average --out m.npz`, then `lapsim replay m.npz --scene S` (no --demos: the
    bundle carries the set's mean jaw): closed loop, re-anchored on the objects; its open-loop form (the
    baseline) replays as the per-subtask models (two arms x seven subtasks) replayed with the set."""
    from lapsim.demos import load_set
    from lapsim.replay import load_models, make_plan, replay

    model = tmp_path / "m.npz"
    assert main(["learn", str(td_dir), "--method", "average", "--out", str(model)]) == 0
    assert f"whole-task model: {2 * len(get_task(TASK).subtasks)} parts" in capsys.readouterr().out
    report = tmp_path / "r.json"
    assert main(["replay", str(model), "--scene", SCENE, "--n", "0", "--out", str(report), "--no-progress"]) == 0
    nominal = json.loads(report.read_text())["nominal"]
    assert nominal["completed"] and nominal["success"], nominal["reason"]
    assert "average paths re-anchored in the object frames, closed loop" in nominal["plan"]["description"]

    _, _, singles = learned["average"]
    ds = load_set(td_dir)
    bundle_plan = make_plan(load_models([model]), closed_loop=False)
    parts_plan = make_plan(load_models(list(singles.values())), demoset=ds)
    _plans_equal(bundle_plan, parts_plan)
    r_bundle, r_parts = replay(bundle_plan, SCENE), replay(parts_plan, SCENE, demoset=ds)
    assert r_bundle.success == r_parts.success and r_bundle.reason == r_parts.reason
    assert r_bundle.control_steps == r_parts.control_steps and r_bundle.ik["n_failures"] == 0


def test_keypoint_bundle_plays_both_arms_on_one_time_base(learned):
    from lapsim.replay import load_models, make_plan

    path, _, singles = learned["keypoints"]
    plan = make_plan(load_models([path]), closed_loop=False)
    (seg,) = plan.segments
    assert set(seg.pos) == {"left", "right"} and plan.task == TASK and plan.robot == "laptrainer"
    assert np.allclose(np.diff(seg.t), 0.01)
    for arm in ("left", "right"):
        one = make_plan(load_models([singles[(arm, None)]])).segments[0]
        n = int(round(one.duration * 100))
        on_grid = np.interp(np.arange(n) / 100.0, one.t, one.pos[arm][:, 0])
        np.testing.assert_allclose(seg.pos[arm][:n, 0], on_grid, atol=1e-12)
        if one.duration < plan.duration - 0.01:  # the shorter arm holds its last pose
            np.testing.assert_allclose(seg.pos[arm][-1], one.pos[arm][-1], atol=1e-12)
        assert np.allclose(np.linalg.norm(seg.quat[arm], axis=1), 1.0)
        assert seg.jaw[arm] is not None


# ------------------------------------------------------------------------------------------------ refusals

def _replay_error(model_paths, capsys) -> str:
    capsys.readouterr()
    rc = main(["replay", *map(str, model_paths), "--scene", SCENE, "--n", "0", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2, err
    return err


def test_a_partial_bundle_is_refused_naming_what_is_missing(learned, tmp_path, capsys):
    path, _, _ = learned["average"]
    bundle = load(path)
    bundle.parts = [p for p in bundle.parts if not (p.arm == "right" and p.subtask in (2, 4))]
    partial = tmp_path / "partial.npz"
    bundle.save(partial)
    err = _replay_error([partial], capsys)
    assert "covers only part of task 'tissue_division'" in err and str(partial) in err
    assert "missing subtask(s) 2 (" in err and ", 4 (" in err and "of arm right" in err
    assert "of arm left" not in err and "without --arm and --subtask" in err
    # one averaged subtask of one arm, as `lapsim learn --arm left --subtask 1` writes it
    _, _, singles = learned["average"]
    err = _replay_error([singles[("left", 1)]], capsys)
    assert "missing arm right" in err and "subtask(s) 0 (" in err and "of arm left" in err


def test_a_single_arm_model_is_refused_naming_the_missing_arm(learned, capsys):
    for method in ("gmr", "keypoints"):
        _, _, singles = learned[method]
        err = _replay_error([singles[("left", None)]], capsys)
        assert "missing arm right" in err and "subtask" not in err.split("missing", 1)[1].split(".")[0]


def test_both_arms_in_one_gmr_model_is_refused_pointing_to_arm_or_the_bundle(td_dir, tmp_path, capsys):
    model = tmp_path / "both.npz"
    learn(td_dir, "gmr", model, arm="all")
    assert type(load(model)).model_kind == "gmr"
    err = _replay_error([model], capsys)
    assert "spans arms left, right" in err and "--arm A" in err and "without --arm" in err


def test_a_damaged_part_is_refused_naming_the_file_and_part(learned, tmp_path):
    path, _, _ = learned["gmr"]
    arrays, meta, kind = load_model(path)
    bad = dict(arrays)
    bad["p1.covariances"] = np.full_like(arrays["p1.covariances"], np.nan)
    save_model(tmp_path / "nan.npz", kind, bad, meta)
    with pytest.raises(LapsimError, match=r"nan.npz: part 1 \(arm right\).*'covariances'"):
        load(tmp_path / "nan.npz")
    stray = dict(arrays, stray=np.zeros(2))
    save_model(tmp_path / "stray.npz", kind, stray, meta)
    with pytest.raises(LapsimError, match="stray.npz: task_model: field 'stray' belongs to no part"):
        load(tmp_path / "stray.npz")
    nested = json.loads(json.dumps(meta))
    nested["parts"][0]["kind"] = "task_model"
    save_model(tmp_path / "nested.npz", kind, arrays, nested)
    with pytest.raises(LapsimError, match="nested.npz: task_model: field 'parts' entry 0: 'kind' is 'task_model'"):
        load(tmp_path / "nested.npz")
    dup = json.loads(json.dumps(meta))
    dup["parts"][1]["arm"] = "left"
    save_model(tmp_path / "dup.npz", kind, arrays, dup)
    with pytest.raises(LapsimError, match="a second part for arm 'left'"):
        load(tmp_path / "dup.npz")


def test_bundle_csv_is_one_file_per_part(td_dir, tmp_path):
    rep = learn(td_dir, "keypoints", tmp_path / "kp.npz", trajectory_csv=tmp_path / "traj.csv")
    assert rep["outputs"]["trajectory_csv"] == [str(tmp_path / "traj_left.csv"), str(tmp_path / "traj_right.csv")]
    from lapsim.commands.learn import read_csv

    bundle = load(tmp_path / "kp.npz")
    for part in bundle.parts:
        header, values = read_csv(tmp_path / f"traj_{part.arm}.csv")
        assert header[1] == f"{part.arm}/tip_x"
        pos, quat = part.model.generalized_pose()
        np.testing.assert_array_equal(values[:, 1:4], pos)
    with pytest.raises(LapsimError, match="--arm all applies to --method gmr or recognizer"):
        learn(td_dir, "average", tmp_path / "x.npz", arm="all")
    assert not (tmp_path / "x.npz").exists()


def test_a_bundle_of_another_task_is_refused_naming_both(learned, capsys):
    path, _, _ = learned["gmr"]
    capsys.readouterr()
    assert main(["replay", str(path), "--scene", "laptrainer_clip_deployment", "--n", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "a whole-task model of task 'tissue_division'" in err and "task 'clip_deployment'" in err


def test_an_arm_that_never_moves_gets_no_part_and_counts_as_covered(recorded_set, learned, tmp_path):
    """As psm2 in the da Vinci pin transfer: a GMR of a still arm has no motion to model; the bundle lists the
    arm in still_arms, and a replay (which holds it) does not count it as missing."""
    import copy
    import dataclasses

    from lapsim.commands.learn import _learn_gmr
    from lapsim.commands.learn_task import fit_task_model, still_arms
    from lapsim.replay.sources import coverage_gaps, load_models
    from lapsim.tasks import get_task

    ds = copy.copy(recorded_set(TASK, 3))
    assert still_arms(ds) == []
    cols = [i for i, n in enumerate(ds.joint_names) if n.startswith("right/")]
    hold = np.asarray(ds.demos[0].qpos)[0, cols]
    demos = []
    for d in ds.demos:
        q, jaw = np.array(d.qpos), np.array(d.jaw)
        q[:, cols] = hold
        jaw[:, d.arm_index("right")] = 0.1
        demos.append(dataclasses.replace(d, qpos=q, jaw=jaw))
    ds.demos = demos
    assert still_arms(ds) == ["right"]
    bundle, extra, _, _ = fit_task_model(ds, "gmr", _learn_gmr, space=None, primitives=None, pca=True, seed=0,
                                         timings={}, want_figures=False, params={})
    assert [p.arm for p in bundle.parts] == ["left"] and extra["still_arms"] == ["right"]
    bundle.save(tmp_path / "b.npz")
    back = load(tmp_path / "b.npz")
    assert back.still_arms == ["right"] and back.covered() == {("left", None)}
    task = get_task(TASK)
    assert coverage_gaps(load_models([tmp_path / "b.npz"]), task) == []
    _, _, singles = learned["gmr"]
    assert coverage_gaps(load_models([singles[("left", None)]]), task) == ["arm right"]


@pytest.mark.parametrize("method", ["gmr", "keypoints", "average"])
def test_review_draws_every_part_of_a_bundle(learned, method, tmp_path):
    """`lapsim review BUNDLE`: one verified recording with each part's entities (averages per subtask)."""
    from lapsim.review import ReviewRecording, log_model, rrd_entities

    path, _, singles = learned[method]
    out = tmp_path / f"{method}.rrd"
    with ReviewRecording(out, verify=True) as r:
        layout = log_model(r.rec, path)
    ents = rrd_entities(out)
    assert "task model" in layout.title and sorted(layout.arms) == ["left", "right"]
    if method == "gmr":
        for arm in ("left", "right"):
            assert ents[f"/plots/joints/{arm}/gmr/mean"]["Scalars:scalars"] > 10
    elif method == "keypoints":
        for arm in ("left", "right"):
            assert any(e.startswith(f"/world/task/keypoints/{arm}") for e in ents)
    else:
        drawn = {(a, k) for (a, k) in singles if f"/world/task/average_subtask{k}/{a}" in ents}
        assert drawn == set(singles)
    static = [e for e in ents if e.startswith("/world/scene/")]
    replayed = [e for e in ents if e.startswith("/world/replay/")]
    if method == "gmr":  # both arms replay their learned joints; the rest of the scene is static
        assert static and all(any(f"{arm}\\/" in e for e in replayed) for arm in ("left", "right"))
    else:
        assert len(static) > 10 and not replayed
