"""The da Vinci MJCF model: names, stability, the remote centre, the published kinematics, tuning, camera.

The modified-DH forward kinematics below is written from the table in models/davinci/README.md (the
dVRK large-needle-driver kinematics) independently of the MJCF, and MuJoCo's tip must agree with it.
"""

from __future__ import annotations

import shutil

import mujoco
import numpy as np
import pytest

from lapsim.errors import LapsimError
from lapsim.sim import davinci
from lapsim.sim.davinci import ARMS, JOINTS, davinci_spec, scene_path

ROBOT_XML = scene_path().parent / "davinci.xml"


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(scene_path()))


def _q_random(model, arm, rng):
    """Random joint vector of one arm inside its limits (JOINTS order)."""
    out = []
    for j in JOINTS:
        lo, hi = model.joint(f"{arm}/{j}").range
        out.append(rng.uniform(lo, hi))
    return np.array(out)


def _set_arm(model, data, arm, q):
    for j, v in zip(JOINTS, q):
        data.qpos[model.joint(f"{arm}/{j}").qposadr[0]] = v


# ---- modified DH (Craig): T_{i-1,i} = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i) ----------------
L_RCC, L_TOOL, L_P2Y, L_Y2CP = 0.4318, 0.4162, 0.0091, 0.0102
# (alpha, a, theta offset, d offset, type) from the README table; q adds to theta (R) or d (P).
DH = [
    (np.pi / 2, 0.0, np.pi / 2, 0.0, "R"),
    (-np.pi / 2, 0.0, -np.pi / 2, 0.0, "R"),
    (np.pi / 2, 0.0, 0.0, -L_RCC, "P"),
    (0.0, 0.0, 0.0, L_TOOL, "R"),
    (-np.pi / 2, 0.0, -np.pi / 2, 0.0, "R"),
    (-np.pi / 2, L_P2Y, -np.pi / 2, 0.0, "R"),
]
# Control point: the dVRK tooltip offset (rotation) with l_Yaw2CtrlPnt along y of frame 6.
T_TIP = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, L_Y2CP], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _tr(x, y, z):
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def dh_tip(q6):
    """Tip pose (4x4) in the RCM (DH base) frame for the six arm joints."""
    t = np.eye(4)
    for (alpha, a, theta0, d0, kind), qi in zip(DH, q6):
        theta = theta0 + (qi if kind == "R" else 0.0)
        d = d0 + (qi if kind == "P" else 0.0)
        t = t @ _rx(alpha) @ _tr(a, 0, 0) @ _rz(theta) @ _tr(0, 0, d)
    return t @ T_TIP


# ---- tests ----------------------------------------------------------------------------------------------


def test_compiles_from_file_and_from_spec():
    m_file = mujoco.MjModel.from_xml_path(str(scene_path()))
    m_spec = davinci_spec().compile()
    m_robot = mujoco.MjModel.from_xml_path(str(ROBOT_XML))
    for m in (m_file, m_spec, m_robot):
        assert m.nu == 14 and m.njnt == 14 and m.nq == 14
    assert m_file.opt.timestep <= 0.002
    assert m_file.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def test_models_folder_override(tmp_path, monkeypatch):
    shutil.copytree(scene_path().parent, tmp_path / "davinci")
    monkeypatch.setenv("LAPSIM_MODELS", str(tmp_path))
    assert davinci.scene_path() == tmp_path / "davinci" / "scene.xml"
    assert davinci_spec().compile().nu == 14
    monkeypatch.setenv("LAPSIM_MODELS", str(tmp_path / "nowhere"))
    with pytest.raises(LapsimError, match="nowhere"):
        davinci_spec()


# the naming contract and 1 s of random controls with zero warnings: every registered scene,
# tests/test_contract_scenes.py


def test_remote_centre_holds(model):
    data = mujoco.MjData(model)
    rng = np.random.default_rng(11)
    for arm in ARMS:
        worst = 0.0
        rcm0 = None
        for _ in range(200):
            _set_arm(model, data, arm, _q_random(model, arm, rng))
            mujoco.mj_kinematics(model, data)
            rcm = data.site(f"{arm}/rcm").xpos.copy()
            p = data.site(f"{arm}/shaft").xpos
            z = data.site(f"{arm}/shaft").xmat.reshape(3, 3)[:, 2]
            v = rcm - p
            worst = max(worst, float(np.linalg.norm(v - np.dot(v, z) * z)))
            if rcm0 is None:
                rcm0 = rcm
            np.testing.assert_allclose(rcm, rcm0, atol=1e-12)  # the RCM does not move
        assert worst < 1e-4, f"{arm}: shaft axis misses the RCM by {worst * 1e3:.4f} mm"


def test_tip_matches_published_modified_dh(model):
    data = mujoco.MjData(model)
    rng = np.random.default_rng(3)
    for arm in ARMS:
        for _ in range(100):
            q = _q_random(model, arm, rng)
            _set_arm(model, data, arm, q)
            mujoco.mj_kinematics(model, data)
            r0 = data.site(f"{arm}/rcm").xmat.reshape(3, 3)
            p_tip = r0.T @ (data.site(f"{arm}/tip").xpos - data.site(f"{arm}/rcm").xpos)
            r_tip = r0.T @ data.site(f"{arm}/tip").xmat.reshape(3, 3)
            ref = dh_tip(q[:6])
            assert np.linalg.norm(p_tip - ref[:3, 3]) < 1e-4
            np.testing.assert_allclose(r_tip, ref[:3, :3], atol=1e-6)
    # a known value: straight wrist, insertion 0.1 m -> tip on the shaft axis, 0.1 - l_RCC + l_tool
    # + l_Pitch2Yaw + l_Yaw2CtrlPnt below the RCM along -z of the DH base frame
    np.testing.assert_allclose(dh_tip([0, 0, 0.1, 0, 0, 0])[:3, 3], [0, 0, -(0.1 - 0.4318 + 0.4162 + 0.0091 + 0.0102)], atol=1e-12)


@pytest.mark.parametrize("arm", ARMS)
def test_step_response_settles_without_overshoot(model, arm):
    data = mujoco.MjData(model)
    key = model.key("neutral").id
    dt = model.opt.timestep
    for j in JOINTS:
        mujoco.mj_resetDataKeyframe(model, data, key)
        name = f"{arm}/{j}"
        adr = model.joint(name).qposadr[0]
        lo, hi = model.joint(name).range
        q0 = data.qpos[adr]
        step = 0.1 * (hi - lo) * (1 if q0 + 0.1 * (hi - lo) <= hi else -1)
        data.ctrl[model.actuator(name).id] = q0 + step
        x = []
        for _ in range(int(round(0.3 / dt))):
            mujoco.mj_step(model, data)
            x.append((data.qpos[adr] - q0) / step)
        x = np.array(x)
        outside = np.flatnonzero(np.abs(x - 1.0) > 0.02)
        settle = (outside[-1] + 1) * dt if outside.size else 0.0
        assert settle <= 0.15, f"{name} settles in {settle:.3f} s"
        assert x.max() <= 1.05, f"{name} overshoots by {100 * (x.max() - 1):.1f} %"


def test_tips_inside_endoscope_image_at_neutral(model):
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("neutral").id)
    mujoco.mj_forward(model, data)  # camera poses come from mj_camlight
    cam = data.camera("endoscope")
    r = cam.xmat.reshape(3, 3)
    t = np.tan(np.deg2rad(model.camera("endoscope").fovy[0]) / 2)
    aspect = model.vis.global_.offwidth / model.vis.global_.offheight
    for arm in ARMS:
        pc = r.T @ (data.site(f"{arm}/tip").xpos - cam.xpos)
        depth = -pc[2]  # MuJoCo cameras look along their -z axis
        assert depth > 0.05
        u, v = pc[0] / (depth * t * aspect), pc[1] / (depth * t)  # normalised image coordinates in [-1, 1]
        assert abs(u) < 0.9 and abs(v) < 0.9, f"{arm} tip projects to ({u:.2f}, {v:.2f})"
    # the task origin (platform centre) is in view too
    pc = r.T @ (data.site("task").xpos - cam.xpos)
    assert -pc[2] > 0 and abs(pc[0] / (-pc[2] * t * aspect)) < 0.5 and abs(pc[1] / (-pc[2] * t)) < 0.5
