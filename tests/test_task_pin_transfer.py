"""The pin task (Table I of the da Vinci paper): subtasks, the success check, the closed-loop oracle.

The oracle checks run on the quick performances of the task contract (tests/conftest.py
``QUICK_SEEDS``: subjects S1, S2, S3, S1 with their variability on, hesitations and missed grasps
followed by retries included), shared with tests/test_contract_tasks.py. The 50-seed statistics (success
rate, times, how often a grasp is missed and retried, the subtasks' spread) are ``lapsim bench tasks``.
"""

from __future__ import annotations

import hashlib

import mujoco
import numpy as np
import pytest
from conftest import QUICK_SEEDS, SUBJECTS

from lapsim.operators.subjects import Operator, subject
from lapsim.tasks.base import perform
from lapsim.tasks.pin_transfer import PinTransfer

pytestmark = pytest.mark.xdist_group("pin_transfer")  # one worker shares its performances (conftest.oracle_run)


#: Table I of Padoy & Hager, typed from the paper (the star marks the automated subtasks)
TABLE_I = [("Grab pin1 from East", False), ("Move pin1 to North", True), ("Pin pin1", False),
           ("Move tool back to East", True), ("Grab pin2", False), ("Move pin2 to West", True),
           ("Pin pin2", False), ("Move tool back to East", True), ("Grab pin3", False),
           ("Move pin3 to South", True), ("Pin pin3", False), ("Move tool back to East", True)]
GOALS = {"pin1": "N", "pin2": "W", "pin3": "S"}


def _digest(demo) -> str:
    h = hashlib.sha256()
    for key in ("t", "qpos", "qvel", "jaw", "tip_pos", "tip_quat", "tip_linvel", "tip_angvel", "master_pos",
                "master_quat", "clutch", "label"):
        h.update(np.ascontiguousarray(getattr(demo, key)).tobytes())
    return h.hexdigest()


def _summary(task, demo, seed: int) -> dict:
    return {"seed": seed, "success": demo.success, "t": demo.t, "label": demo.label, "jaw": demo.jaw,
            "events": [(e.time, e.kind, e.arm, e.detail) for e in demo.events], "digest": _digest(demo),
            "variability": demo.meta["variability"], "rate": demo.meta["rate"], "arm_index": demo.arms.index(task.arm), }


def _run(seed: int) -> dict:
    """Performance ``seed`` again, from scratch (as the contract's runs were made)."""
    task = PinTransfer()
    op = Operator(subject(SUBJECTS[seed % 3]), seed)
    return _summary(task, perform(task, op, jitter_seed=seed), seed)


@pytest.fixture(scope="module")
def runs(oracle_run):
    out = []
    for seed in QUICK_SEEDS:
        r = oracle_run("pin_transfer", seed)
        out.append(_summary(r.task, r.demo, seed))
    return out


def _windows(run) -> dict[int, tuple[float, float]]:
    """Per label: (time of its first sample, time of the first sample of a later label)."""
    t, lab = run["t"], run["label"]
    out = {}
    for k in np.unique(lab):
        first = t[np.flatnonzero(lab == k)[0]]
        later = np.flatnonzero(lab > k)
        out[int(k)] = (float(first), float(t[later[0]]) if later.size else float(t[-1]) + 1.0 / run["rate"])
    return out


# ------------------------------------------------------------------------------------- the subtasks
def test_subtasks_are_table_I():
    task = PinTransfer()
    assert [(s.name, s.automatable) for s in task.subtasks] == TABLE_I
    assert task.automatable == tuple(a for _, a in TABLE_I)
    assert (task.name, task.scene_name, task.robot, task.rate) == ("pin_transfer", "davinci_pin_transfer",
                                                                   "davinci", 40.0)


# ------------------------------------------------------------------------------------- success check
def _put_pin(scene, body: str, xy, tilt: float = 0.0):
    """Stand a pin at task-frame (x, y) on the pod's face, tilted ``tilt`` rad about the task x axis."""
    m, d = scene.model, scene.data
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    a = m.jnt_qposadr[m.body_jntadr[b]]
    Rt = d.site_xmat[scene.task_site].reshape(3, 3)
    p = np.array([xy[0], xy[1], scene.spec.tissue["surface_z"] + 0.0002])
    d.qpos[a:a + 3] = d.site_xpos[scene.task_site] + Rt @ p
    q_task = np.zeros(4)
    mujoco.mju_mat2Quat(q_task, Rt.reshape(-1))
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, q_task, np.array([np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0]))
    d.qpos[a + 3:a + 7] = q
    d.qvel[m.jnt_dofadr[m.body_jntadr[b]]:][:6] = 0.0


@pytest.mark.parametrize("case, expect", [("all_on_target", True), ("one_6mm_off", False), ("one_3mm_off", True),
                                          ("one_tilted_40deg", False), ("one_left_in_rack", False)])
def test_success_is_read_from_the_pins(case, expect):
    task = PinTransfer()
    scene = task.make_scene()
    t = scene.spec.tissue
    for pin, goal in GOALS.items():
        xy = np.asarray(t["targets"][goal])[:2].copy()
        tilt = 0.0
        if pin == "pin2":
            if case == "one_6mm_off":
                xy += [0.006, 0.0]
            elif case == "one_3mm_off":
                xy += [0.0, -0.003]
            elif case == "one_tilted_40deg":
                tilt = np.deg2rad(40.0)
            elif case == "one_left_in_rack":
                xy = np.asarray(t["pin_start"][pin])[:2]
        _put_pin(scene, t["pin_bodies"][pin], xy, tilt)
    mujoco.mj_forward(scene.model, scene.data)
    assert task.success(scene) is expect


# ------------------------------------------------------------------------------------- the oracle
def test_every_grasp_closes_the_jaws(runs):
    """Every grasp event comes from a closing of the jaws (more closings than grasps is a miss and a retry:
    how often over 50 seeds, and whether those still succeed, is the bench's)."""
    for r in runs:
        jaw = r["jaw"][:, r["arm_index"]]
        closures, armed = 0, jaw[0] > 0.5
        for q in jaw:
            if q > 0.5:
                armed = True
            elif armed and q < 0.25:
                closures += 1
                armed = False
        grasps = sum(1 for e in r["events"] if e[1] == "grasp")
        assert closures >= grasps


def test_events_and_labels_agree_with_the_physics(runs):
    n_sub = len(TABLE_I)
    for r in runs:
        assert r["success"], r["seed"]
        lab = r["label"]
        assert np.all(np.diff(lab) >= 0), f"seed {r['seed']}: labels go back"
        assert set(np.unique(lab)) == set(range(n_sub)), f"seed {r['seed']}: not every subtask is labelled"
        win = _windows(r)
        dt = 1.0 / r["rate"]
        for k, (pin, goal) in enumerate(GOALS.items()):
            placed = [e for e in r["events"] if e[1] == "pin_placed" and e[3].startswith(pin + ":")]
            assert placed and placed[-1][3] == f"{pin}:{goal}", f"seed {r['seed']}: {pin} placed {placed}"
            t0, t1 = win[4 * k + 2]  # "Pin pinK"
            assert t0 - dt <= placed[0][0] <= t1 + dt, f"seed {r['seed']}: {pin} placed at {placed[0][0]} " \
                                                       f"outside 'Pin {pin}' [{t0}, {t1}]"
            grasped = [e for e in r["events"] if e[1] == "grasp" and e[3] == f"target=pod/{pin}/grip"]
            assert grasped and grasped[0][2] == "psm1"
            g0, g1 = win[4 * k]  # "Grab pinK"
            assert g0 - dt <= grasped[0][0] <= g1 + dt


def test_same_seed_same_demonstration_other_seeds_differ(runs):
    again = _run(0)
    assert again["digest"] == runs[0]["digest"]
    assert np.array_equal(again["label"], runs[0]["label"])
    assert len({r["digest"] for r in runs}) == len(QUICK_SEEDS)
