"""Headless replay (lapsim.replay): learned and recorded trajectories judged by the physics.

The answers the tests check come from outside the replay code: a recorded demonstration's own joint
trajectory (the oracle's performance, known to succeed), trajectories and Cartesian lines the tests build
themselves, final joint positions compared with the model's own prediction, and scenes built directly with
the scene builders' jitter seed.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import pytest

from lapsim.errors import LapsimError
from lapsim.learn.gmr import GMRModel
from lapsim.commands.replay import add_replay_arguments, run_replay
from lapsim.replay import (
    CartesianSegment, JointSegment, Plan, jitter_seeds, load_models, plan_from_demo,
    replay, replay_many, write_report,
)
from lapsim.tasks import get_task

pytestmark = pytest.mark.xdist_group("recorded_set")  # one worker records the shared set (conftest.py)


@pytest.fixture(scope="session")
def td_set(recorded_set):
    """Three recorded tissue-division demonstrations on the nominal scene (the shared set, conftest.py)."""
    return recorded_set("tissue_division", 3)


@pytest.fixture(scope="session")
def gmr_files(td_set, tmp_path_factory):
    d = tmp_path_factory.mktemp("replay_models")
    paths = []
    for arm in td_set.arms:
        paths.append(GMRModel().fit_demoset(td_set, arm=arm, space="joint").save(d / f"gmr_{arm}.npz"))
    return [str(p) for p in paths]


def _prop_positions(scene):
    """World positions of every body that is not part of an arm (tissue vertices, props)."""
    import mujoco

    m = scene.model
    ids = [b for b in range(1, m.nbody)
           if not any((mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith(a + "/")
                      for a in scene.arms)]
    return scene.data.xpos[ids].copy()


def _demo_mapping(demo, t_end=None):
    """The demonstration's recorded joint columns as a trajectory mapping, built here from the raw arrays."""
    keep = slice(None) if t_end is None else demo.t <= t_end
    q, joints = {}, {}
    for arm in demo.arms:
        cols = [i for i, n in enumerate(demo.joint_names) if n.startswith(arm + "/")]
        q[arm] = np.asarray(demo.qpos)[keep][:, cols]
        joints[arm] = [demo.joint_names[i].split("/", 1)[1] for i in cols]
    return {"t": np.asarray(demo.t)[keep], "q": q, "joints": joints, "robot": "laptrainer"}


def test_gmr_replays_on_the_trainer_with_a_full_report(gmr_files):
    models = load_models(gmr_files)
    res = replay(models, "laptrainer_tissue_division", record=True)
    plan = res.plan
    assert plan["n_segments"] == 1 and set(plan["arms"]) == {"left", "right"}
    d = res.to_dict()
    json.dumps(d, allow_nan=False)  # plain JSON
    for key in ("task", "scene", "robot", "jitter_seed", "success", "completed", "unstable", "reason", "sim_time",
                "events", "tracking", "ik", "limits", "plan", "initial_state", "control_steps"):
        assert key in d
    assert d["task"] == "tissue_division" and d["robot"] == "laptrainer" and d["jitter_seed"] is None
    assert d["completed"] and not d["unstable"]
    assert isinstance(d["success"], bool)
    for arm in ("left", "right"):
        t = d["tracking"][arm]
        for k in ("joint_rms_deg", "joint_max_deg", "slide_rms_mm", "slide_max_mm", "tip_rms_mm", "tip_max_mm",
                  "jaw_rms_deg"):
            assert t[k] is not None and t[k] >= 0
        # small tracking error on the nominal scene
        assert t["tip_rms_mm"] < 3.0 and t["joint_rms_deg"] < 2.0 and t["slide_rms_mm"] < 3.0
    # the model's horizon at 100 Hz plus the 1 s settle
    m = GMRModel.load(gmr_files[0])
    assert d["control_steps"] >= int(m.t_[-1] * 100) + 100
    # independent check: the final joints are the GMR mean at its last time, handle channel included
    scene = res.scene_obj
    for path in gmr_files:
        g = GMRModel.load(path)
        arm = g.dim_names_[0].split("/")[0]
        mu, _ = g.predict(np.array([g.t_[-1]]))
        lo, hi = scene.joint_range(arm).T
        target = np.clip(mu[0], lo, hi)
        assert [n.split("/")[1] for n in g.dim_names_][-1] == "handle"
        q = scene.joint_positions(arm)
        assert np.all(np.abs(q[[0, 1, 3]] - target[[0, 1, 3]]) < np.radians(1.0))
        assert abs(q[2] - target[2]) < 1e-3
    assert res.frames and all(f["qpos"].shape == (scene.model.nq,) for f in res.frames[:3])


def test_recorded_demonstration_replays_successfully(td_set):
    demo = td_set.demos[0]
    assert demo.meta.get("jitter_seed") is None  # recorded on the nominal scene
    res = replay(_demo_mapping(demo), "tissue_division")
    assert res.success, res.reason
    kinds = [e["kind"] for e in res.events]
    assert "grasp" in kinds and "cut" in kinds
    assert res.tip_rms_mm < 3.0
    # the same through plan_from_demo
    assert replay(plan_from_demo(demo), "tissue_division").success


def test_jittered_replays_use_different_scenes_and_reproduce(td_set):
    traj = _demo_mapping(td_set.demos[0], t_end=1.5)
    a = replay_many(traj, "tissue_division", n=3, seed=7, settle=0.2)
    b = replay_many(traj, "tissue_division", n=3, seed=7, settle=0.2)
    assert a.seeds == b.seeds == jitter_seeds(7, 3) and len(set(a.seeds)) == 3
    assert [r.to_dict()["tracking"] for r in a.results] == [r.to_dict()["tracking"] for r in b.results]
    assert [r.success for r in a.results] == [r.success for r in b.results]
    assert a.success_rate == b.success_rate and a.n == 3
    c = replay_many(traj, "tissue_division", n=3, seed=7, settle=0.2, workers=2)  # processes: the same answers
    assert [r.to_dict()["tracking"] for r in c.results] == [r.to_dict()["tracking"] for r in a.results]
    task = get_task("tissue_division")
    nominal = _prop_positions(task.make_scene(None))
    seen = []
    for r in a.results:
        scene = task.make_scene(r.jitter_seed)
        assert r.scene_hash == scene.scene_hash
        p = _prop_positions(scene)
        assert np.abs(p - nominal).max() > 1e-4
        assert all(np.abs(p - q).max() > 1e-4 for q in seen)
        seen.append(p)
    assert jitter_seeds(8, 3) != a.seeds
    s = a.to_dict()
    assert s["n"] == 3 and len(s["runs"]) == 3 and 0.0 <= s["success_rate"] <= 1.0


def test_model_for_another_robot_is_refused(gmr_files):
    models = load_models(gmr_files)
    with pytest.raises(LapsimError, match="robot|arm"):
        replay(models, "pin_transfer")
    with pytest.raises(LapsimError, match="robot"):
        replay({"t": [0.0, 1.0], "q": {"psm1": np.zeros((2, 1))}, "joints": {"psm1": ["jaw"]},
                "robot": "davinci"}, "tissue_division")


def test_model_of_another_schema_version_is_refused(gmr_files, tmp_path):
    from lapsim.io import atomic_save_npz, load_npz

    arrays = load_npz(gmr_files[0])
    header = json.loads(str(arrays["__header__"]))
    header["schema_version"] = 99
    arrays["__header__"] = np.array(json.dumps(header))
    bad = tmp_path / "old.npz"
    atomic_save_npz(bad, arrays)
    with pytest.raises(LapsimError, match="schema_version"):
        load_models([bad])
    with pytest.raises(LapsimError, match="no such model file"):
        load_models([tmp_path / "missing.npz"])


def test_unreachable_joint_targets(tmp_path):
    t = np.linspace(0.0, 0.5, 6)
    q = np.zeros((6, 1))
    q[3:, 0] = 0.2  # insertion range is [-0.08, 0.08] m
    traj = {"t": t, "q": {"left": q}, "joints": {"left": ["insertion"]}}
    with pytest.raises(LapsimError, match="cannot reach.*left/insertion"):
        replay(traj, "tissue_division")
    res = replay(traj, "tissue_division", on_unreachable="report", settle=0.1)
    assert res.completed and res.limits["n_violations"] == 3
    assert res.limits["violations"][0]["joint"] == "insertion"
    # a jaw commanded past its closed stop is clipped to it, not refused
    res = replay({"t": t, "q": {"left": np.full((6, 1), -0.2)}, "joints": {"left": ["handle"]}}, "tissue_division",
                 settle=0.1)
    assert res.completed and res.limits["n_violations"] == 0 and res.limits["n_clipped"] == 6


def test_cartesian_line_through_ik_and_ik_failures_reported():
    from lapsim.sim.scene import load_scene

    scene = load_scene("davinci_pin_transfer")
    p0, q0 = scene.tip_pose("psm1")
    n = 21
    s = np.linspace(0.0, 1.0, n)[:, None]
    line = p0 + s * np.array([0.01, 0.0, 0.0])  # 1 cm along x in 1 s, orientation kept
    seg = CartesianSegment(t=np.linspace(0, 1.0, n), pos={"psm1": line}, quat={"psm1": np.tile(q0, (n, 1))},
                           jaw={"psm1": np.full(n, 0.3)})
    res = replay(Plan([seg], robot="davinci"), "pin_transfer", settle=0.5, record=True)
    assert res.completed and res.ik["n_failures"] == 0 and res.ik["n_solves"] == n
    end = res.scene_obj.tip_pose("psm1")[0]
    assert np.linalg.norm(end - line[-1]) < 1e-3
    assert abs(res.scene_obj.jaw("psm1") - 0.3) < 0.02
    assert res.tracking["psm1"]["tip_rms_mm"] < 2.0
    # a pose 1 m away cannot be reached: an error naming it, or reported
    far = CartesianSegment(t=[0.0, 0.1], pos={"psm1": np.tile(p0 + [1.0, 0.0, 0.0], (2, 1))})
    with pytest.raises(LapsimError, match="cannot reach.*IK of arm 'psm1'"):
        replay(far, "pin_transfer")
    res = replay(far, "pin_transfer", on_unreachable="report", settle=0.1)
    assert res.ik["n_failures"] == 2 and res.ik["failures"][0]["pos_err_mm"] > 100


def test_instability_ends_the_replay_with_the_reason(td_set):
    base = get_task("tissue_division")

    class Exploding:
        name, robot, scene_name, subtask_names = base.name, base.robot, base.scene_name, base.subtask_names

        def make_scene(self, jitter_seed=None):
            scene = base.make_scene(jitter_seed)
            step = scene.step

            def bad_step(n=1):
                if scene.time > 0.3:
                    scene.data.qvel[0] = np.nan
                return step(n)

            scene.step = bad_step
            return scene

        def success(self, scene):
            return base.success(scene)

    res = replay(_demo_mapping(td_set.demos[0], t_end=1.0), Exploding())
    assert res.unstable and not res.success and not res.completed
    assert "went unstable" in res.reason and res.sim_time < 0.5


def test_unwritable_outputs_are_refused_before_work(gmr_files, tmp_path):
    with pytest.raises(LapsimError, match="does not exist"):
        write_report(tmp_path / "no" / "such" / "r.json", None, None)
    parser = add_replay_arguments(argparse.ArgumentParser())
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o555)
    try:
        if os.access(ro, os.W_OK):  # running as root: permissions do not bind; use a missing folder
            out = str(tmp_path / "missing" / "r.json")
        else:
            out = str(ro / "r.json")
        args = parser.parse_args([*gmr_files, "--scene", "tissue_division", "--out", out])
        with pytest.raises(LapsimError, match="not writable|does not exist"):
            run_replay(args)
    finally:
        os.chmod(ro, 0o755)
    args = parser.parse_args([*gmr_files, "--scene", "tissue_division", "--rrd", str(tmp_path / "x.txt")])
    with pytest.raises(LapsimError, match=r"\.rrd"):
        run_replay(args)
    args = parser.parse_args([*gmr_files, "--scene", "no_such_scene"])
    with pytest.raises(LapsimError, match="unknown scene"):
        run_replay(args)


def test_command_writes_the_report(gmr_files, tmp_path, capsys):
    parser = add_replay_arguments(argparse.ArgumentParser())
    out = tmp_path / "report.json"
    args = parser.parse_args([*gmr_files, "--scene", "laptrainer_tissue_division", "--n", "1", "--seed", "3",
                              "--out", str(out), "--no-progress"])
    assert run_replay(args) == 0
    report = json.loads(Path(out).read_text())
    assert report["nominal"]["task"] == "tissue_division"
    assert report["perturbed"]["n"] == 1 and report["perturbed"]["seeds"] == jitter_seeds(3, 1)
    printed = capsys.readouterr().out
    assert "success rate: " in printed and "nominal scene:" in printed


def test_segments_validate_their_input():
    with pytest.raises(LapsimError, match="strictly increasing"):
        JointSegment(t=[0.0, 0.0], q={"left": np.zeros((2, 1))}, joints={"left": ["pitch"]})
    with pytest.raises(LapsimError, match="NaN"):
        JointSegment(t=[0.0, 1.0], q={"left": np.array([[0.0], [np.nan]])}, joints={"left": ["pitch"]})
    with pytest.raises(LapsimError, match="shape"):
        CartesianSegment(t=[0.0, 1.0], pos={"psm1": np.zeros((2, 2))})
    with pytest.raises(LapsimError, match="no joint"):
        replay({"t": [0.0, 1.0], "q": {"left": np.zeros((2, 1))}, "joints": {"left": ["elbow"]}}, "tissue_division")


def test_mean_jaw_profile_known_answer():
    from lapsim.replay import mean_jaw_profile

    class FakeDemo:
        def __init__(self, jaw, label):
            self.jaw, self.label, self.arms = np.asarray(jaw)[:, None], np.asarray(label), ("psm1",)

        def arm_index(self, arm):
            return self.arms.index(arm)

        def segment(self, k):
            idx = np.flatnonzero(self.label == k)
            return slice(int(idx[0]), int(idx[-1]) + 1)

    class FakeSet:
        demos = [FakeDemo([9.0, 0.0, 0.5, 1.0, 9.0], [0, 1, 1, 1, 2]),  # a ramp 0 -> 1 over subtask 1
                 FakeDemo([9.0, 9.0, 1.0, 1.0, 9.0], [0, 0, 1, 1, 2])]  # constant 1 over subtask 1

    prof = mean_jaw_profile(FakeSet(), "psm1", 1, 5)
    np.testing.assert_allclose(prof, 0.5 * (np.linspace(0, 1, 5) + 1.0))
    np.testing.assert_allclose(mean_jaw_profile(FakeSet(), "psm1", None, 2), [9.0, 9.0])


def test_averaged_motions_chain_through_ik_on_the_trainer(td_set):
    from lapsim.learn.averaging import CurveAverager
    from lapsim.replay import plan_from_averages

    models = [CurveAverager(subtask=k, arm=arm).fit_demoset(td_set) for k in range(len(td_set.subtasks)) for arm in td_set.arms]
    plan = plan_from_averages(models, td_set)
    assert [s.label for s in plan.segments] == list(range(len(td_set.subtasks)))
    assert plan.robot == "laptrainer" and plan.task == "tissue_division"
    # the commanded path starts where the demonstrations' tips start
    p0 = np.mean([d.tip_pos[0, 0] for d in td_set.demos], axis=0)
    assert np.linalg.norm(plan.segments[0].pos["left"][0] - p0) < 2e-3
    res = replay(plan, "tissue_division")
    assert res.completed and res.ik["n_failures"] == 0 and res.ik["n_solves"] > 0
    assert all(s["jaw"].startswith("mean jaw of the set") for s in res.plan["segments"])
    assert res.tracking["left"]["tip_rms_mm"] < 3.0 and res.tracking["right"]["tip_rms_mm"] < 3.0


def test_a_failed_replay_names_each_criterion_that_failed(td_set):
    """The first second of a tissue division: it completes, divides nothing, and the report says so."""
    res = replay(_demo_mapping(td_set.demos[0], t_end=1.0), "tissue_division", settle=0.2)
    assert res.completed and not res.success
    assert res.reason == ("the task's success check failed: not duct divided; not held while cut; "
                          "not cut ends apart")
    task = get_task("tissue_division")
    assert task.failed_criteria(task.make_scene()) == ["duct divided", "held while cut", "cut ends apart"]
