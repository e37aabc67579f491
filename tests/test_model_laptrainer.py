"""The laparoscopic trainer model (models/laptrainer/) and its loader (lapsim.sim.laptrainer).

Every check is against an answer the loader does not compute: names and numbers written in the brief and
README, the tool files read with a plain XML parser, geometric invariants of the remote centre of motion,
the step-response figures of a second-order loop, and a pinhole projection done here with numpy.
"""

from __future__ import annotations

import itertools
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest

from lapsim.errors import LapsimError
from lapsim.sim import laptrainer as lt

REPO = Path(__file__).resolve().parents[1]
MODEL_DIR = REPO / "models" / "laptrainer"
SCENE = MODEL_DIR / "scene.xml"

ARMS = ("left", "right")
JOINTS = ("pitch", "yaw", "insertion", "roll", "handle")
TOOLS = ("grasper", "scissors", "clip_applier")
NAMES = [f"{arm}/{joint}" for arm in ARMS for joint in JOINTS]
HINGE, SLIDE = mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(SCENE))


def _names(model: mujoco.MjModel, obj: mujoco.mjtObj, count: int) -> list[str]:
    return [mujoco.mj_id2name(model, obj, i) for i in range(count)]


def _random_qpos(model: mujoco.MjModel, rng: np.random.Generator) -> np.ndarray:
    lo, hi = model.jnt_range.T
    return rng.uniform(lo, hi)


# --------------------------------------------------------------------------------------------- structure

def test_constants_match_the_naming_contract():
    assert lt.ARMS == ARMS
    assert lt.JOINTS == JOINTS
    assert lt.TOOLS == TOOLS


def test_scene_from_file_has_the_ten_named_dofs(model):
    assert model.njnt == 10 and model.nu == 10 and model.nq == 10 and model.nv == 10
    assert _names(model, mujoco.mjtObj.mjOBJ_JOINT, model.njnt) == NAMES
    assert _names(model, mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu) == NAMES
    for i, name in enumerate(NAMES):
        expected = SLIDE if name.endswith("/insertion") else HINGE
        assert model.jnt_type[i] == expected, name
        # each actuator drives the joint of its own name, as a position servo over the whole joint range
        assert model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT
        assert model.actuator_trnid[i, 0] == i
        assert model.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_AFFINE
        assert model.actuator_gainprm[i, 0] == pytest.approx(-model.actuator_biasprm[i, 1])
        assert model.actuator_biasprm[i, 2] < 0, f"{name}: no velocity feedback"
        np.testing.assert_allclose(model.actuator_ctrlrange[i], model.jnt_range[i])
        assert model.actuator_ctrllimited[i] and model.actuator_forcelimited[i]
        assert model.jnt_limited[i]


def test_joint_ranges_are_the_documented_ones(model):
    expected = {"pitch": (-0.5, 0.5), "yaw": (-0.5, 0.5), "insertion": (-0.08, 0.08),
                "roll": (-3.14159, 3.14159), "handle": (0.0, 1.0)}
    for i, name in enumerate(NAMES):
        np.testing.assert_allclose(model.jnt_range[i], expected[name.split("/")[1]], atol=1e-9)


def test_sites_bodies_camera_and_options(model):
    sites = set(_names(model, mujoco.mjtObj.mjOBJ_SITE, model.nsite))
    bodies = _names(model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
    for arm in ARMS:
        assert {f"{arm}/rcm", f"{arm}/shaft", f"{arm}/tip", f"{arm}/grasp"} <= sites
        assert {f"{arm}/tool", f"{arm}/jaw", f"{arm}/shaft"} <= set(bodies)
        rcm = model.site(f"{arm}/rcm")
        assert model.body_weldid[rcm.bodyid[0]] == 0, "the rcm must be fixed in the world"
        assert bodies[model.site(f"{arm}/shaft").bodyid[0]] == f"{arm}/shaft"
        jaw = model.body(f"{arm}/jaw")
        assert bodies[jaw.parentid[0]] == f"{arm}/tool"
        assert model.joint(f"{arm}/handle").bodyid[0] == jaw.id
    assert "task" in sites
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "endoscope") >= 0
    assert model.opt.timestep <= 0.002
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert model.opt.gravity[2] < 0


def test_only_tool_tips_and_supports_collide(model):
    """Jaw geoms collide with the world; shafts, gimbals and the box shell are visual only."""
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    assert d.ncon == 0, "nothing touches at the neutral configuration"
    bodies = _names(model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
    for arm in ARMS:
        for part in ("tool", "jaw"):
            geoms = np.nonzero(model.geom_bodyid == model.body(f"{arm}/{part}").id)[0]
            assert any(model.geom_contype[g] & 1 and model.geom_conaffinity[g] & 1 for g in geoms)
        for part in ("shaft", "pitch_link", "yaw_link", "base"):
            geoms = np.nonzero(model.geom_bodyid == model.body(f"{arm}/{part}").id)[0]
            assert all(model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0 for g in geoms)
    for g in range(model.ngeom):
        if bodies[model.geom_bodyid[g]] == "trainer" and model.geom(g).name.startswith(("wall", "top")):
            assert model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0
    platform = model.geom("platform")
    assert platform.contype[0] & 1 and platform.conaffinity[0] & 1


# ------------------------------------------------------------------------------------------------- tools

def _tool_file_sizes(tool: str, body: str) -> list[tuple[float, ...]]:
    """The size attribute of every geom of ``body`` in the tool file, read with a plain XML parser."""
    root = ET.parse(MODEL_DIR / "tools" / f"{tool}.xml").getroot()
    node = next(b for b in root.iter("body") if b.get("name") == body)
    return sorted(tuple(float(v) for v in g.get("size").split()) for g in node.findall("geom"))


def _model_sizes(model: mujoco.MjModel, body: str) -> list[tuple[float, ...]]:
    geoms = np.nonzero(model.geom_bodyid == model.body(body).id)[0]
    return sorted(tuple(float(v) for v in model.geom_size[g]) for g in geoms)


@pytest.mark.parametrize("left_tool,right_tool", list(itertools.product(TOOLS, TOOLS)))
def test_every_tool_combination_compiles_with_its_jaws(left_tool, right_tool):
    m = lt.laptrainer_spec(left_tool=left_tool, right_tool=right_tool).compile()
    assert m.nu == 10 and _names(m, mujoco.mjtObj.mjOBJ_ACTUATOR, m.nu) == NAMES
    assert lt.installed_tools(m) == {"left": left_tool, "right": right_tool}
    for arm, tool in zip(ARMS, (left_tool, right_tool)):
        for part in ("tool", "jaw"):
            np.testing.assert_allclose(_model_sizes(m, f"{arm}/{part}"), _tool_file_sizes(tool, part))


def test_file_scene_and_default_spec_are_the_same_model(model):
    """laptrainer.xml's inline jaws are exact copies of tools/grasper.xml (left) and scissors.xml (right)."""
    m = lt.laptrainer_spec().compile()
    for field in ("geom_type", "geom_bodyid", "geom_size", "geom_pos", "geom_quat", "geom_rgba",
                  "geom_contype", "geom_conaffinity", "geom_friction", "body_mass", "jnt_range",
                  "actuator_gainprm", "actuator_biasprm"):
        np.testing.assert_allclose(getattr(m, field), getattr(model, field), err_msg=field, atol=1e-12)


def test_tools_have_different_jaws():
    shapes = {t: _model_sizes(lt.laptrainer_spec(t, t).compile(), "left/jaw") for t in TOOLS}
    assert shapes["grasper"] != shapes["scissors"] != shapes["clip_applier"] != shapes["grasper"]


def test_handle_opens_the_jaw_for_every_tool():
    """handle 0 = closed (moving jaw against the fixed one), positive = open: the gap at the tip widens."""
    for tool in TOOLS:
        m = lt.laptrainer_spec(tool, tool).compile()
        d = mujoco.MjData(m)
        for arm in ARMS:
            jaw = m.body(f"{arm}/jaw").id
            tip = m.site(f"{arm}/tip").id
            gaps = []
            for opening in (0.0, 0.5, 1.0):
                d.qpos[:] = 0
                d.qpos[m.joint(f"{arm}/handle").qposadr[0]] = opening
                mujoco.mj_forward(m, d)
                # distance from the tip site to the moving jaw's distal end (frame origin + 20 mm along z)
                distal = d.xpos[jaw] + d.xmat[jaw].reshape(3, 3) @ np.array([0, 0, 0.02])
                gaps.append(np.linalg.norm(distal - d.site_xpos[tip]))
            assert gaps[0] < 0.002, f"{tool}: the closed jaw is not at the tip"
            assert gaps[0] < gaps[1] < gaps[2], f"{tool}: positive handle does not open"
            assert gaps[2] == pytest.approx(2 * 0.02 * np.sin(0.5), rel=0.01)  # chord of 1 rad at 20 mm


def test_unknown_tool_names_the_valid_ones():
    for kwargs in ({"left_tool": "hook"}, {"right_tool": "Grasper"}, {"left_tool": ""}):
        with pytest.raises(LapsimError) as err:
            lt.laptrainer_spec(**kwargs)
        assert all(tool in str(err.value) for tool in TOOLS)


def test_models_folder_override(tmp_path, monkeypatch):
    copy = tmp_path / "models"
    shutil.copytree(MODEL_DIR, copy / "laptrainer")
    grasper = copy / "laptrainer" / "tools" / "grasper.xml"
    text = grasper.read_text()
    grasper.write_text(text.replace('size="0.0018 0.001 0.0095"', 'size="0.0017 0.001 0.0095"'))
    monkeypatch.setenv("LAPSIM_MODELS", str(copy))
    m = lt.laptrainer_spec("grasper", "grasper").compile()
    assert (0.0017, 0.001, 0.0095) in [tuple(np.round(s, 7)) for s in _model_sizes(m, "right/tool")]

    clip = copy / "laptrainer" / "tools" / "clip_applier.xml"
    clip.write_text(clip.read_text().replace('class="jaw_visual"', 'class="decoration"'))
    with pytest.raises(LapsimError, match="clip_applier.xml.*class 'decoration'"):
        lt.laptrainer_spec("clip_applier", "scissors")

    grasper.write_text("<mujoco><worldbody><body name='tool'>")  # truncated file
    with pytest.raises(LapsimError, match="grasper.xml"):
        lt.laptrainer_spec("grasper", "scissors")
    monkeypatch.setenv("LAPSIM_MODELS", str(tmp_path / "nowhere"))
    with pytest.raises(LapsimError, match="not found"):
        lt.laptrainer_spec()


# ------------------------------------------------------------------------------------------- simulation

# 1 s of random controls with zero warnings: every registered scene, tests/test_contract_scenes.py

def test_remote_centre_of_motion_holds(model):
    d = mujoco.MjData(model)
    rng = np.random.default_rng(7)
    for _ in range(200):
        d.qpos[:] = _random_qpos(model, rng)
        mujoco.mj_forward(model, d)
        for arm in ARMS:
            shaft = model.site(f"{arm}/shaft").id
            p = d.site_xpos[shaft]
            axis = d.site_xmat[shaft].reshape(3, 3)[:, 2]
            rcm = d.site_xpos[model.site(f"{arm}/rcm").id]
            tip_site = model.site(f"{arm}/tip").id
            tip = d.site_xpos[tip_site]

            def off_line(x):
                v = x - p
                return np.linalg.norm(v - (v @ axis) * axis)

            assert off_line(rcm) < 1e-4
            assert off_line(tip) < 1e-4
            assert (tip - rcm) @ axis > 0, "the shaft z axis must point from the fulcrum to the tip"
            assert d.site_xmat[tip_site].reshape(3, 3)[:, 2] @ axis == pytest.approx(1.0, abs=1e-9)
            # pitch and yaw axes pass through the fulcrum, insertion slides along the shaft
            for j in ("pitch", "yaw"):
                np.testing.assert_allclose(d.xanchor[model.joint(f"{arm}/{j}").id], rcm, atol=1e-9)
            assert d.xaxis[model.joint(f"{arm}/insertion").id] @ axis == pytest.approx(1.0, abs=1e-9)
            # insertion is the fulcrum-to-tip distance minus 0.14 m (README)
            q_ins = d.qpos[model.joint(f"{arm}/insertion").qposadr[0]]
            assert np.linalg.norm(tip - rcm) == pytest.approx(0.14 + q_ins, abs=1e-9)


def _box_interior(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    def face(name, axis, sign):
        g = model.geom(name)
        return g.pos[axis] - sign * g.size[axis]

    lo = np.array([face("wall_left", 0, -1), face("wall_front", 1, -1), 0.0])
    hi = np.array([face("wall_right", 0, 1), face("wall_back", 1, 1),
                   model.geom("top_plate").pos[2] - model.geom("top_plate").size[2]])
    return lo, hi


def test_instruments_stay_inside_the_box(model):
    """The part of each shaft inside the box (fulcrum to tip) never leaves the box, at all range corners."""
    lo, hi = _box_interior(model)
    d = mujoco.MjData(model)
    rng = np.random.default_rng(11)
    jr = model.jnt_range
    corners = [np.array(c) for c in itertools.product(*[jr[i] for i in range(3)])]
    for k in range(len(corners) + 100):
        q = _random_qpos(model, rng)
        if k < len(corners):
            q[0:3] = corners[k]
            q[5:8] = corners[k]
        d.qpos[:] = q
        mujoco.mj_forward(model, d)
        for arm in ARMS:
            tip = d.site_xpos[model.site(f"{arm}/tip").id]
            assert (tip > lo).all() and (tip < hi).all(), (arm, q, tip)


def test_ports_and_workspace_dimensions(model):
    """Ports about 0.1 m apart in the top plate; at mid insertion the tips are 0.10-0.15 m below them,
    near the workspace centre above the task platform."""
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    rcm = {a: d.site_xpos[model.site(f"{a}/rcm").id].copy() for a in ARMS}
    tip = {a: d.site_xpos[model.site(f"{a}/tip").id].copy() for a in ARMS}
    task = d.site_xpos[model.site("task").id]
    assert np.linalg.norm(rcm["left"] - rcm["right"]) == pytest.approx(0.10, abs=0.02)
    assert rcm["left"][2] == pytest.approx(model.geom("top_plate").pos[2], abs=1e-9)
    for a in ARMS:
        assert 0.10 <= rcm[a][2] - tip[a][2] <= 0.15
        assert np.linalg.norm((tip[a] - task)[:2]) < 0.03
        assert 0.0 < tip[a][2] - task[2] < 0.1
    assert np.linalg.norm(tip["left"] - tip["right"]) > 0.005, "the tips do not touch at neutral"
    platform = model.geom("platform")
    assert task[2] == pytest.approx(platform.pos[2] + platform.size[2])
    shaft = model.geom(np.nonzero(model.geom_bodyid == model.body("left/shaft").id)[0][0])
    assert shaft.size[0] == pytest.approx(0.0025)  # 5 mm shaft
    assert 2 * shaft.size[1] == pytest.approx(0.33)  # 330 mm working length


def _step_response(model: mujoco.MjModel, joint: int, q0: np.ndarray, fraction: float = 0.2):
    d = mujoco.MjData(model)
    d.qpos[:] = q0
    d.ctrl[:] = q0
    mujoco.mj_forward(model, d)
    lo, hi = model.jnt_range[joint]
    step = fraction * (hi - lo)
    d.ctrl[joint] = q0[joint] + step
    times, response = [], []
    while d.time < 0.4 - 1e-9:
        mujoco.mj_step(model, d)
        times.append(d.time)
        response.append((d.qpos[joint] - q0[joint]) / step)
    return np.array(times), np.array(response), d


def _settling_time(times, response, band):
    outside = np.nonzero(np.abs(response - 1.0) > band)[0]
    return times[outside[-1]] if len(outside) else 0.0


@pytest.mark.parametrize("name", NAMES)
def test_step_response_settles_in_about_a_tenth_of_a_second(model, name):
    j = NAMES.index(name)
    mid = model.jnt_range.mean(axis=1)
    times, response, d = _step_response(model, j, mid)
    overshoot = max(0.0, response.max() - 1.0)
    assert overshoot <= 0.05
    assert 0.05 <= _settling_time(times, response, 0.05) <= 0.15, "settles too slowly (or too fast)"
    assert _settling_time(times, response, 0.02) <= 0.15
    assert abs(response[-1] - 1.0) < 0.005, "steady-state error"
    others = np.delete(np.arange(model.njnt), j)
    assert np.abs(d.qpos[others] - mid[others]).max() < 1e-4, "a step on one joint disturbs the others"


@pytest.mark.parametrize("insertion", [-0.08, 0.04])
@pytest.mark.parametrize("joint", ["left/pitch", "right/yaw"])
def test_step_response_does_not_depend_on_insertion(model, joint, insertion):
    """Armature dominates the link inertia: shallow and deep, the loop settles the same way (deeper than
    +0.04 m the tips reach the platform, where contact, not the loop, decides)."""
    j = NAMES.index(joint)
    q0 = model.jnt_range.mean(axis=1)
    q0[NAMES.index(joint.split("/")[0] + "/insertion")] = insertion
    times, response, d = _step_response(model, j, q0)
    assert d.ncon == 0
    assert response.max() - 1.0 <= 0.05
    assert _settling_time(times, response, 0.05) <= 0.15


def test_position_loop_holds_against_gravity(model):
    d = mujoco.MjData(model)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = _random_qpos(model, rng)
        for arm in ARMS:  # shallow enough that the tips cannot touch the platform: the loop alone holds
            q[NAMES.index(f"{arm}/insertion")] = rng.uniform(-0.08, 0.0)
        d.qpos[:] = q
        d.qvel[:] = 0
        d.ctrl[:] = q
        for _ in range(250):
            mujoco.mj_step(model, d)
        assert d.ncon == 0
        assert np.abs(d.qpos - q).max() < 1e-4


# ----------------------------------------------------------------------------------------------- camera

def test_endoscope_sees_both_tips_and_the_task_frame(model):
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "endoscope")
    centre, rot = d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3)
    half_v = np.tan(np.radians(model.cam_fovy[cam]) / 2)
    aspect = model.vis.global_.offwidth / model.vis.global_.offheight
    half_h = half_v * aspect
    points = [d.site_xpos[model.site(f"{a}/tip").id] for a in ARMS] + [d.site_xpos[model.site("task").id]]
    for p in points:
        x, y, z = rot.T @ (p - centre)  # camera frame: x right, y up, looking along -z
        assert -z > 0.02, "in front of the lens"
        u, v = x / -z, y / -z
        assert abs(u) < 0.8 * half_h and abs(v) < 0.8 * half_v, (u, v)
    # and the image is upright: the world's z axis projects upward
    assert rot.T[1] @ np.array([0, 0, 1.0]) > 0
