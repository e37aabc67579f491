"""Rerun review: recordings pass `rerun rrd verify` and hold the expected entities and row counts."""

from __future__ import annotations

import argparse
import math
import re
import subprocess
from pathlib import Path

import mujoco
import numpy as np
import pytest

from lapsim.demos import Demonstration, Event, load_set, save_demo, write_manifest
from lapsim.errors import LapsimError
from lapsim.learn._persist import save_model
from lapsim.commands.review import add_review_arguments, run_review
from lapsim.review import (
    ReviewRecording,
    SceneLogger,
    find_rerun_cli,
    log_episode,
    review,
    rrd_entities,
    verify_rrd,
)
from lapsim.review.content import _ellipsoid
from lapsim.review.scene_log import _cylinder_mesh
from lapsim.sim import load_scene

SCENE = "laptrainer_tissue_division"
SUBTASKS = ("approach", "grasp", "cut")
# the trainer's moving links (models/laptrainer/README.md): base is fixed at the fulcrum, these five move
TRAINER_LINKS = ("pitch_link", "yaw_link", "shaft", "tool", "jaw")


def make_set(directory: Path, n: int = 3, T: int = 50, rate: float = 8.3, arm_names: tuple | None = None) -> Path:
    """A synthetic trainer set whose joint names are the scene's own (so that the kinematic replay runs);
    ``arm_names`` renames the arms (a set whose joints the scene does not have)."""
    sc = load_scene(SCENE)
    arms = sc.arms if arm_names is None else tuple(arm_names)
    names = [n if arm_names is None else f"{arms[sc.arms.index(n.split('/')[0])]}/{n.split('/')[1]}"
             for n in sc.actuated_joint_names]
    units = ["m" if n.endswith("/insertion") else "rad" for n in names]
    directory.mkdir(parents=True, exist_ok=True)
    files = []
    for i in range(n):
        rng = np.random.default_rng(i)
        t = np.arange(T) / rate
        q = 0.05 * np.sin(0.5 * t[:, None] + rng.uniform(0, 2 * np.pi, len(names)))
        jaw = 0.2 + 0.05 * np.sin(1.3 * t + i)[:, None] * np.array([1.0, -1.0])  # inside the 0..1 rad range
        q[:, [k for k, n in enumerate(names) if n.endswith("/handle")]] = jaw
        pos = np.stack([0.03 * np.sin(t), 0.03 * np.cos(t), 0.05 + 0.001 * t + 0.002 * i], -1)[:, None, :] + \
            np.array([[[-0.02, 0, 0], [0.02, 0, 0]]])
        quat = np.zeros((T, 2, 4))
        quat[..., 0] = 1.0
        d = Demonstration(
            t=t, qpos=q, qvel=np.gradient(q, t, axis=0), jaw=jaw, tip_pos=pos, tip_quat=quat,
            tip_linvel=np.gradient(pos, t, axis=0) + 0.01 * rng.standard_normal((T, 2, 3)),
            tip_angvel=0.01 * rng.standard_normal((T, 2, 3)), master_pos=pos, master_quat=quat,
            clutch=np.zeros((T, 2), bool), label=(np.arange(T) * 3) // T,
            events=[Event(1.0, "grasp", arms[0], "duct"), Event(4.0, "cut", arms[1], "")],
            meta={"task": "tissue_division", "scene": SCENE}, name=f"demo_{i}", joint_names=tuple(names), arms=arms)
        save_demo(directory / f"demo_{i}.npz", d)
        files.append({"name": f"demo_{i}.npz", "subject": 1, "seed": i, "success": True, "n_samples": T})
    write_manifest(directory, task="tissue_division", robot="laptrainer", rate=rate, arms=arms, joint_names=names,
                   joint_units=units, subtasks=list(SUBTASKS), automatable=[False, True, False], files=files)
    return directory


@pytest.fixture(scope="module")
def demo_set(tmp_path_factory) -> Path:
    return make_set(tmp_path_factory.mktemp("review") / "set")


def parts(entity: str) -> list[str]:
    """The parts of an entity path as `rerun rrd print` shows it ('\\/' inside a part is escaped)."""
    return re.split(r"(?<!\\)/", entity.lstrip("/"))


def scalar_rows(path: Path, entity: str) -> list[list[float]]:
    """The Scalars rows of one entity, read back from the file with `rerun rrd print -vvv` (time order)."""
    res = subprocess.run(find_rerun_cli() + ["rrd", "print", "-vvv", "--entity", entity, str(path)],
                         capture_output=True, text=True, check=True)
    rows = []
    for line in res.stdout.splitlines():
        if "row_" not in line:
            continue
        cell = line.split("\u2506")[-1].replace("\u2502", "").strip()
        if re.fullmatch(r"\[[-0-9.e, ]+\]", cell):
            rows.append([float(x) for x in cell[1:-1].split(",")])
    return rows


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


# ------------------------------------------------------------------------------------------------ known answers
def test_cylinder_mesh_is_a_closed_outward_prism():
    r, h, n = 0.01, 0.05, 16
    v, nrm, tri = _cylinder_mesh(r, h, n)
    assert tri.max() < len(v) and v.shape == nrm.shape
    np.testing.assert_allclose(np.abs(v[:, 2]), h)  # every vertex on one of the two caps' planes
    ring = np.hypot(v[:, 0], v[:, 1])
    assert np.all((np.abs(ring - r) < 1e-12) | (ring < 1e-12))
    # divergence theorem: the signed volume of an outward closed mesh is the prism's (n-gon area x height)
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    assert volume == pytest.approx(0.5 * n * math.sin(2 * math.pi / n) * r * r * 2 * h, rel=1e-12)


def test_ellipsoid_axes_reproduce_the_covariance():
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    sig = np.array([0.004, 0.01, 0.02])
    cov = Q @ np.diag(sig**2) @ Q.T
    half, q_xyzw = _ellipsoid(cov)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.array([q_xyzw[3], *q_xyzw[:3]]))
    R = R.reshape(3, 3)
    np.testing.assert_allclose(np.sort(half), 2 * sig, rtol=1e-9)  # 2-sigma half axes
    np.testing.assert_allclose(R @ np.diag((half / 2) ** 2) @ R.T, cov, atol=1e-12)


# ------------------------------------------------------------------------------------------------ recordings
def test_demo_set_recording(demo_set, tmp_path):
    out = tmp_path / "set.rrd"
    summary = review(demo_set, out, n_demos=None, verify=True)
    assert out.is_file() and summary["bytes"] == out.stat().st_size and summary["kind"] == "demos"
    verify_rrd(out)
    ents = rrd_entities(out)
    T, n = 50, 3
    for k in range(n):
        replay = {parts(e)[-1] for e in ents if e.startswith(f"/world/replay/demo_{k}/")}
        assert replay == {f"{arm}\\/{link}" for arm in ("left", "right") for link in TRAINER_LINKS}
        for link in TRAINER_LINKS:
            comps = ents[f"/world/replay/demo_{k}/left\\/{link}"]
            assert comps["Transform3D:translation"] == T and comps["Transform3D:quaternion"] == T
        assert ents[f"/world/replay/demo_{k}/left\\/shaft"]["Mesh3D:vertex_positions"] == 1  # static, once
        for arm, nj in (("left", 5), ("right", 5)):
            assert ents[f"/plots/joints/{arm}/demo_{k}"]["Scalars:scalars"] == T
            assert ents[f"/plots/joints/{arm}/demo_{k}"]["SeriesLines:names"] == 1
            assert ents[f"/plots/tip/{arm}/demo_{k}"]["Scalars:scalars"] == T
        assert ents[f"/plots/subtask/demo_{k}"]["Scalars:scalars"] == T
    assert ents["/log/events"]["TextLog:text"] == 2 * n  # two events per demonstration
    assert ents["/log/subtasks"]["TextLog:text"] == len(SUBTASKS) * n  # one entry per subtask start
    assert ents["/world/task/demos/left"]["LineStrips3D:strips"] == 1
    # the fixed parts stay in world/scene, once, and are not copied per demonstration
    assert ents["/world/scene/trainer"]["Transform3D:translation"] == 1
    assert "Boxes3D:half_sizes" in ents["/world/scene/trainer"]
    assert not any(e.startswith("/world/scene/left\\/shaft") for e in ents)
    assert "/viewport" in rrd_entities(out, store="Blueprint")
    assert "/camera/endoscope" not in ents  # images are off by default
    assert leftovers(tmp_path) == []


def test_demos_capped_and_high_rate_decimated(tmp_path):
    ds_dir = make_set(tmp_path / "fast", n=3, T=81, rate=80.0)  # 80 Hz -> every 3rd pose (<= 30 Hz) + the last
    out = tmp_path / "fast.rrd"
    review(ds_dir, out, n_demos=2)
    ents = rrd_entities(out)
    assert {parts(e)[2] for e in ents if e.startswith("/world/replay/")} == {"demo_0", "demo_1"}
    poses = len(range(0, 81, 3)) + 1  # 0, 3, ..., 78 and the last, 80
    assert ents["/world/replay/demo_0/right\\/jaw"]["Transform3D:translation"] == poses
    assert ents["/plots/joints/left/demo_1"]["Scalars:scalars"] == 81  # the plots keep every sample


def test_set_of_unknown_joints_is_drawn_without_replay(tmp_path):
    ds_dir = make_set(tmp_path / "other", n=2, T=20, arm_names=("A", "B"))
    out = tmp_path / "other.rrd"
    review(ds_dir, out, verify=True)  # the scene was inferred: no replay, a warning, everything else
    ents = rrd_entities(out)
    assert not any(e.startswith("/world/replay/") or e.startswith("/world/scene/") for e in ents)
    assert ents["/plots/joints/A/demo_1"]["Scalars:scalars"] == 20
    assert ents["/world/task/demos/B"]["LineStrips3D:strips"] == 1
    assert ents["/log/events"]["TextLog:text"] == 2 * 2 + 1  # the events and the warning
    with pytest.raises(LapsimError, match="not actuated joints of scene 'laptrainer'"):
        review(ds_dir, tmp_path / "asked.rrd", scene="laptrainer")  # asked for explicitly: an error


def test_camera_images_when_asked(demo_set, tmp_path):
    out = tmp_path / "cam.rrd"
    review(demo_set, out, n_demos=1, camera=True, camera_every=20, verify=True)
    ents = rrd_entities(out)
    assert ents["/camera/endoscope"]["EncodedImage:blob"] == len(range(0, 50, 20))  # poses 0, 20, 40


def _visible_bodies(m: mujoco.MjModel) -> set[str]:
    return {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g])).replace("/", "\\/")
            for g in range(m.ngeom) if m.geom_group[g] <= 2 and m.geom_rgba[g][3] > 0}


def test_scene_recordings_with_tissue(tmp_path):
    out = tmp_path / "suture.rrd"
    review("davinci_running_suture", out, verify=True)
    ents = rrd_entities(out)
    sc = load_scene("davinci_running_suture")
    bodies = {parts(e)[2] for e in ents if e.startswith("/world/scene/")}
    assert bodies == _visible_bodies(sc.model)
    assert ents["/world/tissue/thread"]["LineStrips3D:strips"] == 1  # the 1-D flex at step 0
    assert "Capsules3D:lengths" in ents["/world/scene/needle"]
    out2 = tmp_path / "clip.rrd"
    review("laptrainer_clip_deployment", out2, verify=True)
    ents = rrd_entities(out2)
    wall = ents["/world/tissue/gallbladder_wall"]
    assert wall["Mesh3D:triangle_indices"] == 1 and wall["Mesh3D:vertex_positions"] == 1


def test_episode_tip_values_match_the_model_readme(tmp_path):
    """models/laptrainer/README.md: at the neutral pose the left tip is at (-0.0063, 0.0524, 0.1177) m in the
    world, the task frame's origin at (0, 0.06, 0.06); insertion moves the tip along the shaft, from the
    fulcrum (-0.05, 0, 0.24) through the tip."""
    sc = load_scene("laptrainer")
    q = np.zeros(sc.n_actuated)
    q_in = q.copy()
    q_in[sc.actuated_joint_names.index("left/insertion")] = 0.01
    out = tmp_path / "tips.rrd"
    with ReviewRecording(out, verify=True) as r:
        log_episode(r.rec, sc, [{"qpos": q}, {"qpos": q_in}], name="ep")
    rows = np.array(scalar_rows(out, "/plots/tip/left/ep"))
    tip_world = np.array([-0.0063, 0.0524, 0.1177])
    np.testing.assert_allclose(rows[0], tip_world - [0.0, 0.06, 0.06], atol=2e-4)
    u = tip_world - np.array([-0.05, 0.0, 0.24])
    np.testing.assert_allclose(rows[1] - rows[0], 0.01 * u / np.linalg.norm(u), atol=2e-4)


def test_log_episode_and_stepping_loop(tmp_path):
    sc = load_scene("laptrainer_clip_deployment")
    frames = []
    for k in range(8):
        sc.set_targets("left", {"insertion": 0.004 * k})
        sc.step(5)
        frames.append({"time": sc.time, "qpos": sc.data.qpos.copy(), "theta": k / 8,
                       "mode": "manual" if k < 5 else "automatic",
                       "events": [Event(sc.time, "grasp", "left", "duct")] if k == 3 else []})
    out = tmp_path / "episode.rrd"
    with ReviewRecording(out, verify=True) as r:
        logger = log_episode(r.rec, sc, frames, name="ep")
    ents = rrd_entities(out)
    assert ents["/world/scene/left\\/shaft"]["Transform3D:translation"] == 8
    assert ents["/world/tissue/gallbladder_wall"]["Mesh3D:vertex_positions"] == 8
    assert ents["/plots/theta/ep"]["Scalars:scalars"] == 8 and ents["/plots/mode/ep"]["Scalars:scalars"] == 8
    assert ents["/plots/joints/left/ep"]["Scalars:scalars"] == 8
    assert ents["/log/events"]["TextLog:text"] == 3  # manual, automatic, the grasp
    assert ents["/world/task/tips/left/ep"]["LineStrips3D:strips"] == 1
    assert len(logger.moving_ids) > 0 and logger.n_states == 8
    # a stepping loop that logs as it goes
    out2 = tmp_path / "loop.rrd"
    with ReviewRecording(out2) as r:
        lg = SceneLogger(r.rec, sc)
        lg.log_static()
        for _ in range(4):
            sc.step(5)
            lg.log_state()
    verify_rrd(out2)
    assert rrd_entities(out2)["/world/scene/right\\/jaw"]["Transform3D:quaternion"] == 4
    with ReviewRecording(tmp_path / "bad.rrd") as r:
        with pytest.raises(LapsimError, match="frame 1: field 'qpos' has 3 values"):
            log_episode(r.rec, sc, [{"qpos": sc.data.qpos}, {"qpos": [0, 0, 0]}])
        with pytest.raises(LapsimError, match="frame 0: field 'mode'"):
            log_episode(r.rec, sc, [{"mode": "sleepy"}])


def test_model_recordings(demo_set, tmp_path):
    from lapsim.learn.averaging import CurveAverager
    from lapsim.learn.gmr import GMRModel
    from lapsim.learn.keypoints import KeypointModel
    from lapsim.learn.recognition import CompletionRecognizer

    ds = load_set(demo_set)
    gmr = GMRModel(primitives="kmeans", n_components=3).fit_demoset(ds, arm="right", space="tip")
    gmr.save(tmp_path / "gmr_tip.npz")
    out = tmp_path / "gmr_tip.rrd"
    review(tmp_path / "gmr_tip.npz", out, demoset=demo_set, verify=True)
    ents = rrd_entities(out)
    assert ents["/world/task/gmm/right"]["Ellipsoids3D:half_sizes"] == 1  # K ellipsoids in one static row
    n_t = len(gmr.t_)
    for band in ("mean", "upper", "lower"):
        assert ents[f"/plots/tip/right/gmr/{band}"]["Scalars:scalars"] == n_t
    assert ents["/plots/tip/right/demo_0"]["Scalars:scalars"] == 50  # the demonstrations overlaid

    joint = GMRModel(primitives="kmeans", n_components=3).fit_demoset(ds, arm="left", space="joint")
    joint.save(tmp_path / "gmr_joint.npz")
    out = tmp_path / "gmr_joint.rrd"
    review(tmp_path / "gmr_joint.npz", out, verify=True)
    ents = rrd_entities(out)
    assert ents["/plots/joints/left/gmr/mean"]["Scalars:scalars"] == len(joint.t_)
    assert ents["/world/replay/gmr/left\\/shaft"]["Transform3D:translation"] == len(joint.t_)
    assert ents["/plots/tip/left/gmr"]["Scalars:scalars"] == len(joint.t_)  # the mean's tool tip (kinematics)
    assert not any(e.startswith("/world/replay/gmr/right") for e in ents)  # only the model's arm moves

    avg = CurveAverager(subtask=1, arm="left").fit_demoset(ds)
    avg.save(tmp_path / "avg.npz")
    out = tmp_path / "avg.rrd"
    review(tmp_path / "avg.npz", out, verify=True)
    ents = rrd_entities(out)
    assert ents["/plots/tip/left/average"]["Scalars:scalars"] == avg.length_
    assert ents["/world/task/average/left"]["LineStrips3D:strips"] == 1

    kp = KeypointModel(n_keypoint_clusters=8, n_symbols=16, arm="right", space="joint").fit_demoset(ds)
    kp.save(tmp_path / "kp.npz")
    out = tmp_path / "kp.rrd"
    review(tmp_path / "kp.npz", out, verify=True)
    ents = rrd_entities(out)
    n_kp = len(kp.generalized_trajectory_)
    assert ents["/plots/joints/right/keypoints"]["Scalars:scalars"] == n_kp
    assert ents["/world/replay/keypoints/right\\/tool"]["Transform3D:translation"] == n_kp
    assert ents["/world/task/keypoints/right"]["LineStrips3D:strips"] == 1

    rec = CompletionRecognizer().fit_demoset(ds)
    rec.save(tmp_path / "rec.npz")
    out = tmp_path / "rec.rrd"
    review(tmp_path / "rec.npz", out, demoset=demo_set, verify=True)
    ents = rrd_entities(out)
    for k, d in enumerate(ds.demos):
        n_seg = int(np.sum((d.label == 0) | (d.label == 1)))  # the manual subtask and the automated one after it
        assert ents[f"/plots/theta/demo_{k}"]["Scalars:scalars"] == n_seg
    assert ents["/plots/theta/beta"]["Scalars:scalars"] == 2


# ------------------------------------------------------------------------------------------------ bad input
def test_bad_inputs_give_clean_errors_and_leave_nothing(demo_set, tmp_path):
    with pytest.raises(LapsimError, match="no such file or folder, and not a scene name"):
        review(tmp_path / "missing", tmp_path / "a.rrd")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(LapsimError, match="not a demonstration set folder, a model file"):
        review(tmp_path / "notes.txt", tmp_path / "a.rrd")
    np.savez(tmp_path / "plain.npz", x=np.zeros(3))
    with pytest.raises(LapsimError, match="not a lapsim model file"):
        review(tmp_path / "plain.npz", tmp_path / "a.rrd")
    save_model(tmp_path / "odd.npz", "mystery", {"x": np.zeros(2)}, {})
    with pytest.raises(LapsimError, match="field 'kind' is 'mystery'"):
        review(tmp_path / "odd.npz", tmp_path / "a.rrd")
    with pytest.raises(LapsimError, match="does not exist"):
        review("laptrainer", tmp_path / "nowhere" / "a.rrd")
    with pytest.raises(LapsimError, match="is not a folder"):
        review("laptrainer", tmp_path / "notes.txt" / "a.rrd")
    with pytest.raises(LapsimError, match="must end in .rrd"):
        review("laptrainer", tmp_path / "a.txt")
    with pytest.raises(LapsimError, match="unknown scene"):
        review(demo_set, tmp_path / "a.rrd", scene="no_such_scene")
    # a failure half-way (the set's joints are not the da Vinci's) keeps the user's file and leaves no temp file
    out = tmp_path / "keep.rrd"
    out.write_bytes(b"the user's own file")
    with pytest.raises(LapsimError, match="not actuated joints of scene 'davinci'"):
        review(demo_set, out, scene="davinci")
    assert out.read_bytes() == b"the user's own file"
    assert leftovers(tmp_path) == [] and not (tmp_path / "a.rrd").exists()
    with pytest.raises(LapsimError, match="no such recording"):
        verify_rrd(tmp_path / "absent.rrd")
    out.write_bytes(b"not a recording at all")
    with pytest.raises(LapsimError, match="rrd verify` failed"):
        verify_rrd(out)


def test_command_line(demo_set, tmp_path, capsys):
    parser = add_review_arguments(argparse.ArgumentParser(prog="lapsim review"))
    out = tmp_path / "cli.rrd"
    args = parser.parse_args([str(demo_set), "--out", str(out), "--demos", "1"])
    assert run_review(args) == 0
    text = capsys.readouterr().out
    assert str(out) in text and "verified" in text
    assert {parts(e)[2] for e in rrd_entities(out) if e.startswith("/world/replay/")} == {"demo_0"}


def test_an_episode_name_with_spaces_and_slashes_is_one_entity_part(tmp_path):
    sc = load_scene(SCENE)
    frames = [{"time": 0.01 * k, "qpos": sc.data.qpos.copy()} for k in range(2)]
    out = tmp_path / "named.rrd"
    with ReviewRecording(out, verify=True) as r:
        log_episode(r.rec, sc, frames, name="replay tissue/division")
    ents = rrd_entities(out)
    assert ents["/plots/joints/left/replay\\ tissue\\/division"]["Scalars:scalars"] == 2
    assert not any(e.startswith("/plots/joints/left/replay") and e.endswith("/division") and "\\/" not in e
                   for e in ents)


def test_episode_subtask_plot_holds_each_subtasks_index(tmp_path):
    """A frame's subtask (a name, or an index) is plotted as its index in the task's subtask names; a name that
    is not one of them comes after them, in order of first appearance."""
    sc = load_scene(SCENE)
    names = ["Approach", "Grasp", "Cut"]
    seq = ["Approach", "Approach", "Cut", "Grasp", 1, "off the list", "Cut"]
    frames = [{"time": 0.01 * k, "qpos": sc.data.qpos.copy(), "subtask": s} for k, s in enumerate(seq)]
    out = tmp_path / "subtasks.rrd"
    with ReviewRecording(out, verify=True) as r:
        log_episode(r.rec, sc, frames, name="ep", subtasks=names)
    assert [row[0] for row in scalar_rows(out, "/plots/subtask/ep")] == [0, 0, 2, 1, 1, 3, 2]
    ents = rrd_entities(out)
    assert ents["/log/subtasks"]["TextLog:text"] == 6  # one line per change
    # frames without a subtask: no subtask plot at all
    out2 = tmp_path / "none.rrd"
    with ReviewRecording(out2) as r:
        log_episode(r.rec, sc, [{"time": 0.0}, {"time": 0.01}], name="ep")
    assert not any(e.startswith("/plots/subtask") for e in rrd_entities(out2))
