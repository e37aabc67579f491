"""The suturing task (Table II of the da Vinci paper): subtasks, the success check, the closed-loop
oracle with its handovers.

The oracle checks run on the quick performances of the task contract (tests/conftest.py
``QUICK_SEEDS``: subjects S1, S2, S3, S1 with their variability on, hesitations and missed grasps
followed by retries included), shared with tests/test_contract_tasks.py. The 50-seed statistics (success
rate, times, how often a grasp is missed and retried, the subtasks' spread) are ``lapsim bench tasks``.
"""

from __future__ import annotations

import hashlib
import math

import mujoco
import numpy as np
import pytest
from conftest import QUICK_SEEDS, SUBJECTS

from lapsim.operators.subjects import Operator, subject
from lapsim.sim.task_proxies import NeedlePassDetector
from lapsim.tasks.base import perform
from lapsim.tasks.running_suture import RunningSuture

pytestmark = pytest.mark.xdist_group("running_suture")  # one worker shares its performances (conftest.oracle_run)


#: Table II of Padoy & Hager, typed from the paper (the star marks the automated subtasks)
TABLE_II = [
    ("Grasp needle (RT) from pod, move to 1st suture point (RT), Insert needle (RT), grasp it (LT)", False),
    ("Pull thread out (LT), move back to 2nd suture point (LT)", True),
    ("Grasp needle (RT) from (LT), Insert needle (RT), grasp it (LT)", False),
    ("Pull thread out (LT), move back to 3rd suture point (LT)", True),
    ("Grasp needle (RT) from (LT) Insert needle (RT), grasp it (LT)", False),
    ("Pull thread out (LT), move back to pod end point (LT)", True),
]
RT, LT = "psm1", "psm2"  # psm1 sits on the right of the endoscope's view (models/davinci/README.md)


def _digest(demo) -> str:
    h = hashlib.sha256()
    for key in ("t", "qpos", "qvel", "jaw", "tip_pos", "tip_quat", "tip_linvel", "tip_angvel", "master_pos",
                "master_quat", "clutch", "label"):
        h.update(np.ascontiguousarray(getattr(demo, key)).tobytes())
    return h.hexdigest()


def _summary(task, demo, seed: int) -> dict:
    return {"seed": seed, "success": demo.success, "t": demo.t, "label": demo.label, "jaw": demo.jaw,
            "events": [(e.time, e.kind, e.arm, e.detail) for e in demo.events], "digest": _digest(demo),
            "variability": demo.meta["variability"], "rate": demo.meta["rate"], "arms": demo.arms, }


def _run(seed: int) -> dict:
    """Performance ``seed`` again, from scratch (as the contract's runs were made)."""
    task = RunningSuture()
    op = Operator(subject(SUBJECTS[seed % 3]), seed)
    return _summary(task, perform(task, op, jitter_seed=seed), seed)


@pytest.fixture(scope="module")
def runs(oracle_run):
    out = []
    for seed in QUICK_SEEDS:
        r = oracle_run("running_suture", seed)
        out.append(_summary(r.task, r.demo, seed))
    return out


def _windows(run) -> dict[int, tuple[float, float]]:
    t, lab = run["t"], run["label"]
    out = {}
    for k in np.unique(lab):
        first = t[np.flatnonzero(lab == k)[0]]
        later = np.flatnonzero(lab > k)
        out[int(k)] = (float(first), float(t[later[0]]) if later.size else float(t[-1]) + 1.0 / run["rate"])
    return out


# ------------------------------------------------------------------------------------- the subtasks
def test_subtasks_are_table_II():
    task = RunningSuture()
    assert [(s.name, s.automatable) for s in task.subtasks] == TABLE_II
    assert (task.name, task.scene_name, task.robot, task.rate) == ("running_suture", "davinci_running_suture",
                                                                   "davinci", 40.0)
    scene = task.make_scene()
    assert (scene.spec.tissue["right_arm"], scene.spec.tissue["left_arm"]) == (RT, LT)


# ------------------------------------------------------------------------------------- success check
def _sweep(scene, order):
    """Pose the needle kinematically along a circle through entry i and exit i for each i of ``order``
    (tip down near the entry, up near the exit) and feed the needle-pass detector."""
    m, d = scene.model, scene.data
    nd = scene.spec.tissue["needle"]
    r, arc = nd["radius"], nd["arc"]
    det = next(p for p in scene.proxies if isinstance(p, NeedlePassDetector))
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, nd["body"])
    a = m.jnt_qposadr[m.body_jntadr[b]]
    sid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)  # noqa: E731
    normal = d.site_xmat[sid("pad/entry0")].reshape(3, 3)[:, 2].copy()
    for i in order:
        e, x = d.site_xpos[sid(f"pad/entry{i}")].copy(), d.site_xpos[sid(f"pad/exit{i}")].copy()
        across = (x - e) / np.linalg.norm(x - e)
        axis = np.cross(across, normal)
        half = np.linalg.norm(x - e) / 2
        centre = (e + x) / 2 + normal * math.sqrt(r * r - half * half)
        for psi in np.linspace(math.radians(-165), math.radians(-15), 150):
            beta = psi - arc
            ex = math.cos(beta) * across + math.sin(beta) * normal
            ey = -math.sin(beta) * across + math.cos(beta) * normal
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, np.stack([ex, ey, axis], axis=1).reshape(-1))
            d.qpos[a:a + 3] = centre
            d.qpos[a + 3:a + 7] = q
            mujoco.mj_kinematics(m, d)
            det.update(m, d)


@pytest.mark.parametrize("order, expect", [((0, 1, 2), True), ((0, 2, 1), False), ((0, 1), False),
                                           ((1, 2), False), ((0, 0, 1, 2), True)])
def test_success_is_read_from_the_needle_passes(order, expect):
    task = RunningSuture()
    scene = task.make_scene()
    assert not task.success(scene)
    _sweep(scene, order)
    assert task.success(scene) is expect


# ------------------------------------------------------------------------------------- the oracle
def test_every_grasp_closes_the_jaws(runs):
    for r in runs:
        closures = 0
        for j in range(len(r["arms"])):
            jaw = r["jaw"][:, j]
            armed = jaw[0] > 0.5
            for q in jaw:
                if q > 0.5:
                    armed = True
                elif armed and q < 0.25:
                    closures += 1
                    armed = False
        grasps = sum(1 for e in r["events"] if e[1] == "grasp")
        assert closures >= grasps


def test_events_labels_and_handovers_agree_with_the_physics(runs):
    for r in runs:
        assert r["success"], r["seed"]
        dt = 1.0 / r["rate"]
        lab = r["label"]
        assert np.all(np.diff(lab) >= 0), f"seed {r['seed']}: labels go back"
        assert set(np.unique(lab)) == set(range(len(TABLE_II)))
        win = _windows(r)
        passed = [e for e in r["events"] if e[1] == "needle_passed"]
        assert [e[3] for e in passed] == ["0", "1", "2"], f"seed {r['seed']}: {passed}"
        for i, e in enumerate(passed):
            t0, t1 = win[2 * i]  # the insertions happen in the manual subtasks 1, 3, 5
            assert t0 - dt <= e[0] <= t1 + dt, f"seed {r['seed']}: pass {i} at {e[0]} outside [{t0}, {t1}]"
            assert e[2] == RT  # the right tool drives the needle
        # the needle is welded to one jaw, then the other: RT from the pod, LT after each insertion, RT
        # back from the LT before the next
        grasps = [e for e in r["events"] if e[1] == "grasp"]
        assert [e[2] for e in grasps] == [RT, LT] * 3
        releases = [e for e in r["events"] if e[1] == "release"]
        assert [e[2] for e in releases] == [RT, LT, RT, LT, RT]
        for g, rel in zip(grasps[1:], releases):  # the other tool holds it before one lets go
            assert g[0] < rel[0] and g[2] != rel[2]
        for k in range(3):  # the LT takes the tip after pass k, inside the same manual subtask
            t0, t1 = win[2 * k]
            assert passed[k][0] < grasps[2 * k + 1][0] <= t1 + dt


def test_same_seed_same_demonstration_other_seeds_differ(runs):
    again = _run(1)
    assert again["digest"] == runs[1]["digest"]
    assert len({r["digest"] for r in runs}) == len(QUICK_SEEDS)
