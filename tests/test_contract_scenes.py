"""The contract every registered scene (``lapsim.sim.scene.scene_names()``) honours, whatever its robot:

- the naming contract: the robot's actuated joints ``<arm>/<joint>`` in order, one position servo per
  joint named after it, the ``rcm``/``shaft``/``tip``/``grasp`` sites and the ``tool``/``jaw`` bodies of
  every arm, the ``endoscope`` camera and the ``task`` site;
- a timestep of at most 2.5 ms (2 ms everywhere but the physical suture, which steps at 2.5 ms since 8b8c9e9;
  tests/test_suture_physics.py proves its puncture, tear, thread and random-command stability at that step);
- 1 s of seeded random position targets inside the joint ranges (a new target every 0.1 s) steps with
  zero MuJoCo warnings and no NaN (and, on the trainer, the joints stay inside their ranges).

A scene added to the registry is checked here without a line of test code; what is particular to one
robot (its kinematics, its tuning) stays in tests/test_model_<robot>.py.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from lapsim.sim import load_scene, scene_names

MAX_TIMESTEP = 0.0025
from lapsim.sim.scene import random_targets

#: the naming contract, written out from the robots' READMEs (models/*/README.md)
JOINTS = {"laptrainer": ("pitch", "yaw", "insertion", "roll", "handle"),
          "davinci": ("outer_yaw", "outer_pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw", "jaw")}
ARMS = {"laptrainer": ("left", "right"), "davinci": ("psm1", "psm2")}
SITES = ("rcm", "shaft", "tip", "grasp")
BODIES = ("tool", "jaw")


def _id(model, kind, name) -> int:
    return mujoco.mj_name2id(model, kind, name)


@pytest.fixture(scope="module", params=scene_names())
def scene(request):
    s = load_scene(request.param)
    yield s
    s.close()


def test_the_registry_lists_every_robot_and_task_scene():
    names = scene_names()
    assert len(names) == len(set(names)) and set(JOINTS) <= set(names)
    assert set(scene_names(task_scenes_only=True)) == set(names) - set(JOINTS)


def test_naming_contract(scene):
    m, robot = scene.model, scene.robot
    assert robot in JOINTS, f"scene {scene.name}: robot {robot!r} has no naming contract here"
    assert scene.arms == ARMS[robot]
    names = [f"{a}/{j}" for a in ARMS[robot] for j in JOINTS[robot]]
    assert scene.actuated_joint_names == names
    assert scene.n_actuated == len(names)
    for name in names:
        act, jnt = _id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name), _id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert act >= 0 and jnt >= 0, name
        # a position servo on the joint of the same name, over that joint's range
        assert m.actuator_trntype[act] == mujoco.mjtTrn.mjTRN_JOINT and m.actuator_trnid[act, 0] == jnt, name
        assert m.actuator_biastype[act] == mujoco.mjtBias.mjBIAS_AFFINE, name
        assert m.actuator_gainprm[act, 0] > 0 and m.actuator_biasprm[act, 1] == pytest.approx(-m.actuator_gainprm[act, 0])
        assert m.actuator_biasprm[act, 2] < 0, f"{name}: no velocity feedback"
        assert m.jnt_limited[jnt] and m.actuator_ctrllimited[act], name
        np.testing.assert_allclose(m.actuator_ctrlrange[act], m.jnt_range[jnt], err_msg=name)
        expect = mujoco.mjtJoint.mjJNT_SLIDE if name.endswith("/insertion") else mujoco.mjtJoint.mjJNT_HINGE
        assert m.jnt_type[jnt] == expect, name
    for a in ARMS[robot]:
        for site in SITES:
            assert _id(m, mujoco.mjtObj.mjOBJ_SITE, f"{a}/{site}") >= 0, f"{a}/{site}"
        for body in BODIES:
            assert _id(m, mujoco.mjtObj.mjOBJ_BODY, f"{a}/{body}") >= 0, f"{a}/{body}"
        # the fulcrum is fixed in the world; the jaw is the moving child of the tool
        assert m.body_weldid[m.site_bodyid[_id(m, mujoco.mjtObj.mjOBJ_SITE, f"{a}/rcm")]] == 0
        jaw = _id(m, mujoco.mjtObj.mjOBJ_BODY, f"{a}/jaw")
        assert m.body_parentid[jaw] == _id(m, mujoco.mjtObj.mjOBJ_BODY, f"{a}/tool")
    assert _id(m, mujoco.mjtObj.mjOBJ_CAMERA, "endoscope") >= 0
    assert _id(m, mujoco.mjtObj.mjOBJ_SITE, "task") >= 0
    assert scene.timestep <= MAX_TIMESTEP


def test_one_second_of_random_commands_is_clean(scene):
    """Scene.step raises on a MuJoCo warning or NaN; the warning counters are read here as well."""
    scene.reset()
    rng = np.random.default_rng(7)
    for _ in range(10):
        for arm, q in random_targets(scene, rng).items():
            scene.set_targets(arm, q)
        scene.step(int(round(0.1 / scene.timestep)))
    d, m = scene.data, scene.model
    assert scene.time == pytest.approx(1.0, abs=scene.timestep)
    assert [int(w.number) for w in d.warning] == [0] * len(d.warning)
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
    if scene.robot != "laptrainer":
        return
    # the trainer's joints stay inside their ranges (small limit penetration allowed). Not (yet) part of
    # the contract for the da Vinci: there random targets push the jaws and the insertion past their
    # limits (up to the jaw's whole range, 7 % of psm1's insertion range, measured at 1 ms steps)
    for name in scene.actuated_joint_names:
        j = _id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        q = d.qpos[m.jnt_qposadr[j]]
        assert m.jnt_range[j, 0] - 1e-3 <= q <= m.jnt_range[j, 1] + 1e-3, (name, q)
