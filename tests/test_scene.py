"""The Scene core: registry, named accessors, bad input, instability detection, rendering."""

import mujoco
import numpy as np
import pytest

from lapsim.errors import LapsimError, SimulationUnstable
from lapsim.sim import load_mjcf, load_scene, scene_names
from lapsim.sim.scene import Scene
from lapsim.sim.scenespec import SceneSpec

UNSTABLE_XML = """
<mujoco>
  <option timestep="0.01" integrator="Euler"/>
  <worldbody>
    <body name="a/link">
      <joint name="a/slide" type="slide" axis="1 0 0" range="-1 1"/>
      <geom type="sphere" size="0.01" mass="1e-6"/>
      <site name="a/tip"/>
    </body>
  </worldbody>
  <actuator><position name="a/slide" joint="a/slide" kp="1e9" ctrlrange="-1 1"/></actuator>
</mujoco>
"""


def test_scene_names_lists_the_seven_scenes():
    assert scene_names() == ["laptrainer", "davinci", "laptrainer_tissue_division", "laptrainer_clip_deployment",
                             "davinci_pin_transfer", "davinci_running_suture", "davinci_running_suture_tissue"]
    assert scene_names(task_scenes_only=True) == scene_names()[2:]


def test_unknown_scene_names_the_valid_ones():
    with pytest.raises(LapsimError) as err:
        load_scene("tissue_divison")
    msg = str(err.value)
    assert "tissue_divison" in msg and "laptrainer_tissue_division" in msg and "davinci_pin_transfer" in msg


def test_named_accessors_follow_the_model():
    scene = load_scene("davinci")
    assert scene.arms == ("psm1", "psm2")
    assert scene.n_actuated == 14
    q = scene.joint_positions("psm1")
    for k, joint in enumerate(scene.joint_names["psm1"]):
        jid = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_JOINT, f"psm1/{joint}")
        assert q[k] == scene.data.qpos[scene.model.jnt_qposadr[jid]]
    # the tip pose in the task frame is the world pose seen from the task site
    pos, quat = scene.tip_pose("psm1")
    sid = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_SITE, "psm1/tip")
    tid = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_SITE, "task")
    R = scene.data.site_xmat[tid].reshape(3, 3)
    np.testing.assert_allclose(R @ pos + scene.data.site_xpos[tid], scene.data.site_xpos[sid], atol=1e-12)
    assert abs(np.linalg.norm(quat) - 1) < 1e-12


def test_targets_are_checked_where_they_enter():
    scene = load_scene("davinci")
    lo, hi = scene.joint_range("psm2").T
    with pytest.raises(LapsimError, match=r"psm2/insertion.*outside its range"):
        scene.set_targets("psm2", {"insertion": hi[scene.joint_index("psm2", "insertion")] + 0.1})
    with pytest.raises(LapsimError, match="not a finite number"):
        scene.set_targets("psm2", {"roll": float("nan")})
    with pytest.raises(LapsimError, match="takes 7 targets"):
        scene.set_targets("psm2", np.zeros(3))
    with pytest.raises(LapsimError, match="unknown arm"):
        scene.set_targets("psm3", np.zeros(7))
    with pytest.raises(LapsimError, match="no joint 'elbow'"):
        scene.set_targets("psm1", {"elbow": 0.0})
    scene.set_targets("psm2", {"insertion": hi[2] + 1.0}, clip=True)
    assert scene.targets("psm2")[2] == pytest.approx(hi[2])


def test_position_targets_are_reached():
    scene = load_scene("davinci")
    lo, hi = scene.joint_range("psm1").T
    goal = lo + 0.6 * (hi - lo)
    scene.set_targets("psm1", goal)
    scene.step(int(0.5 / scene.timestep))
    np.testing.assert_allclose(scene.joint_positions("psm1"), goal, atol=2e-3)


def test_instability_raises_naming_scene_and_time():
    spec = mujoco.MjSpec.from_string(UNSTABLE_XML)
    scene = Scene(SceneSpec(name="stiff", robot="test", arms=("a",), spec=spec, task_frame="none"))
    scene.set_targets("a", [1.0])
    with pytest.raises(SimulationUnstable) as err:
        scene.step(200)
    assert "stiff" in str(err.value) and "t = " in str(err.value)
    assert err.value.reason.startswith("mjWARN") or err.value.reason == "nan"


def test_bad_mjcf_files_get_file_and_line(tmp_path):
    with pytest.raises(LapsimError, match="no such MJCF file"):
        load_mjcf(tmp_path / "missing.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco>\n  <worldbody>\n    <geom type='sphere' size='x'/>\n  </worldbody>\n</mujoco>\n")
    with pytest.raises(LapsimError) as err:
        load_mjcf(bad)
    assert str(bad) in str(err.value) and "line" in str(err.value).lower()
    broken = tmp_path / "broken.xml"
    broken.write_text("<mujoco><worldbody>")
    with pytest.raises(LapsimError, match="malformed MJCF"):
        load_mjcf(broken)


def test_endoscope_renders_a_non_blank_image():
    scene = load_scene("davinci")
    img = scene.render("endoscope", width=160, height=120)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    # not blank: many distinct colours and real contrast
    assert img.std() > 5.0
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    with pytest.raises(LapsimError, match="no camera"):
        scene.render("nope")
    scene.close()


# the naming contract and 1 s of random commands of every registered scene: tests/test_contract_scenes.py


def test_tissue_state_reads_the_physics_in_the_task_frame():
    scene = load_scene("davinci_pin_transfer")
    state = scene.tissue_state()
    for pin, start in scene.spec.tissue["pin_start"].items():
        np.testing.assert_allclose(state[pin]["position"], start, atol=1e-9)
        np.testing.assert_allclose(np.abs(state[pin]["quat"]), [1, 0, 0, 0], atol=1e-9)
    scene = load_scene("laptrainer_tissue_division")
    duct = scene.spec.tissue["duct"]
    state = scene.tissue_state()["duct"]
    assert state["points"].shape[1] == 3 and not state["divided"] and state["cut_links"] == []
    # the vertices, seen from the task site, are the world positions of the vertex bodies
    tid = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_SITE, "task")
    R, o = scene.data.site_xmat[tid].reshape(3, 3), scene.data.site_xpos[tid]
    world = [scene.data.xpos[mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, b)] for b in duct.vertex_bodies]
    inner = state["points"][[any(np.allclose(R @ p + o, w) for w in world) for p in state["points"]]]
    assert len(inner) == len(duct.vertex_bodies)
    # switching off one link's equality divides the duct
    eq = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_EQUALITY, duct.link_equalities[3])
    scene.data.eq_active[eq] = 0
    state = scene.tissue_state()["duct"]
    assert state["divided"] and state["cut_links"] == [3]


def _mj_pose_in_task(scene, pos, quat):
    """MuJoCo's own answer: neg(task pose) * (pos, quat)."""
    d, t = scene.data, scene.task_site
    qt = np.empty(4)
    mujoco.mju_mat2Quat(qt, d.site_xmat[t])
    npos, nquat = np.empty(3), np.empty(4)
    mujoco.mju_negPose(npos, nquat, d.site_xpos[t], qt)
    p, q = np.empty(3), np.empty(4)
    mujoco.mju_mulPose(p, q, npos, nquat, np.asarray(pos, float), np.asarray(quat, float))
    return p, q


def _same_rotation(q1, q2, tol=1e-9):
    return min(np.abs(q1 - q2).max(), np.abs(q1 + q2).max()) < tol


@pytest.mark.parametrize("name", ["laptrainer_tissue_division", "davinci_pin_transfer"])
def test_task_frame_methods_match_mujoco(name):
    scene = load_scene(name)
    # turn and move the task site so that the frame is not the world's
    t = scene.task_site
    scene.model.site_quat[t] = np.array([0.9, 0.2, -0.3, 0.25]) / np.linalg.norm([0.9, 0.2, -0.3, 0.25])
    scene.model.site_pos[t] += np.array([0.01, -0.02, 0.005])
    scene.model.site_sameframe[t] = 0  # else MuJoCo copies the body frame
    mujoco.mj_forward(scene.model, scene.data)
    d = scene.data
    origin, rot = scene.task_frame()
    assert np.allclose(rot, d.site_xmat[t].reshape(3, 3)) and not np.allclose(rot, np.eye(3), atol=0.1)
    bodies = [mujoco.mj_id2name(scene.model, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(1, scene.model.nbody)]
    for b, body in enumerate(bodies, start=1):
        ref_p, ref_q = _mj_pose_in_task(scene, d.xpos[b], d.xquat[b])
        p, q = scene.body_pose(body)
        assert np.allclose(p, ref_p, atol=1e-12) and _same_rotation(q, ref_q), body
        p2, q2 = scene.to_task(d.xpos[b], d.xquat[b])
        assert np.allclose(p2, p, atol=1e-12) and _same_rotation(q2, ref_q)
        pw, qw = scene.body_pose(body, frame="world")
        assert np.array_equal(pw, d.xpos[b]) and np.array_equal(qw, d.xquat[b])
        _, R = scene.body_pose(body, matrix=True)
        assert np.allclose(R, rot.T @ d.xmat[b].reshape(3, 3), atol=1e-12)
    # arrays of points and of quaternions, free vectors
    pts, pq = scene.to_task(d.xpos[1:], d.xquat[1:])
    for k in range(len(bodies)):
        ref_p, ref_q = _mj_pose_in_task(scene, d.xpos[k + 1], d.xquat[k + 1])
        assert np.allclose(pts[k], ref_p, atol=1e-12) and _same_rotation(pq[k], ref_q)
    v = np.array([0.3, -0.1, 0.7])
    assert np.allclose(scene.to_task_vec(v), scene.to_task(origin + v), atol=1e-12)
    assert np.allclose(scene.to_task_vec(np.stack([v, 2 * v])), [scene.to_task_vec(v), scene.to_task_vec(2 * v)])
    # a site fixed in the task frame reads its own local pose (the tip pose uses the same frame)
    tip, _ = scene.tip_pose(scene.arms[0])
    assert np.allclose(scene.to_task(d.site_xpos[mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_SITE,
                                                                   f"{scene.arms[0]}/tip")]), tip, atol=1e-12)
    with pytest.raises(LapsimError, match="no body"):
        scene.body_pose("no_such_body")
    with pytest.raises(LapsimError, match="frame"):
        scene.body_pose(bodies[0], frame="tip")


@pytest.mark.parametrize("name", ["laptrainer", "davinci"])
def test_robot_table_matches_the_models(name):
    from lapsim.sim.robots import JAW_JOINTS, ROBOT_ARMS, ROBOTS

    robot = ROBOTS[name]
    scene = load_scene(name)
    assert scene.arms == robot.arms == ROBOT_ARMS[name] and robot.jaw_joint in JAW_JOINTS
    for arm in robot.arms:
        assert scene.joint_names[arm] == robot.joints and robot.joints[-1] == robot.jaw_joint
        for site in robot.sites:
            assert mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_SITE, robot.site(arm, site)) >= 0
        for body in (robot.tool_body(arm), robot.jaw_body(arm)):
            assert mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, body) >= 0
        assert robot.jaw(arm) == f"{arm}/{robot.jaw_joint}"
    with pytest.raises(LapsimError, match="unknown"):
        robot.joint(robot.arms[0], "elbow")
