"""The running suture on the physical pad (issue 9, task ``running_suture``): subtasks,
the success check read from the suture physics, the closed-loop oracle with its handovers and pulls.

The oracle checks run on two performances (seeds 0 and 1: subjects S1 and S2 with their variability
on, the scene jittered with the seed); the 50-seed success rate is ``lapsim bench tasks`` on the task.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from conftest import SUBJECTS

from lapsim.operators.subjects import Operator, subject
from lapsim.tasks.base import perform
from lapsim.sim.puncture import TEAR_FORCE
from lapsim.tasks.running_suture import HOLE_TOLERANCE, RunningSuture, suture_proxy, thread_path

pytestmark = pytest.mark.xdist_group("running_suture")  # one worker shares its performances

SEEDS = (0, 1)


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
            "variability": demo.meta["variability"], "rate": demo.meta["rate"], "arms": demo.arms, "meta": demo.meta}


def _run(seed: int) -> dict:
    """Performance ``seed`` again, from scratch (as the contract's runs were made)."""
    task = RunningSuture()
    op = Operator(subject(SUBJECTS[seed % 3]), seed)
    return _summary(task, perform(task, op, jitter_seed=seed), seed)


@pytest.fixture(scope="module")
def runs(oracle_run):
    """Seeds 0 and 1, the task contract's own performances (shared through ``oracle_run``)."""
    out = []
    for seed in SEEDS:
        run = oracle_run("running_suture", seed)
        out.append(_summary(run.task, run.demo, seed))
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
    assert (task.name, task.scene_name, task.robot, task.rate) == ("running_suture",
                                                                   "davinci_running_suture_tissue", "davinci", 40.0)
    scene = task.make_scene()
    assert (scene.spec.tissue["right_arm"], scene.spec.tissue["left_arm"]) == (RT, LT)


# ------------------------------------------------------------------------------------- success check
def _sewn(stitches: int, settle: int = 20):
    """A fresh scene with the thread put through the first ``stitches`` stitches at their marks."""
    task = RunningSuture()
    scene = task.make_scene()
    proxy = suture_proxy(scene)
    proxy.thread_through(scene.model, scene.data, stitches)
    scene.step(settle)
    return task, scene, proxy


def test_nothing_sewn_fails_every_stitch():
    task = RunningSuture()
    scene = task.make_scene()
    checks = task.criteria(scene)
    assert not task.success(scene)
    assert [k for k, v in checks.items() if not v] == [k for k in checks if k != "no tear"]


@pytest.mark.parametrize("stitches", [0, 1, 2, 3])
def test_success_needs_all_three_stitches_threaded(stitches):
    task, scene, _ = _sewn(stitches)
    checks = task.criteria(scene)
    for i in range(3):
        assert checks[f"stitch {i + 1} threaded in order"] is (i < stitches)
    assert task.success(scene) is (stitches == 3)


def test_threaded_is_read_from_the_thread_geometry():
    """A hole site moved off the point the stitch recorded (the thread then runs elsewhere) fails that
    stitch, though the proxy still calls it threaded; the thread's own path (MuJoCo's wrap points) says so."""
    task, scene, proxy = _sewn(3)
    assert task.success(scene)
    path = thread_path(scene)
    assert len(path) == 8  # anchor, six holes, swage
    scene.model.site_pos[proxy.holes[3]] += np.array([0.0, 0.0015, 0.0])  # stitch 2's exit hole, 1.5 mm
    scene.step(2)
    checks = task.criteria(scene)
    assert all(st.threaded for st in proxy.stitches)
    assert not checks["stitch 2 threaded in order"]
    assert checks["stitch 1 threaded in order"] and checks["stitch 3 threaded in order"]


def test_a_stitch_off_its_mark_or_a_tear_fails():
    task, scene, proxy = _sewn(3)
    key = f"stitch 3 entry and exit within {1000 * HOLE_TOLERANCE:g} mm of the marks"
    proxy.stitches[2].exit_error = HOLE_TOLERANCE * 1.05
    assert not task.criteria(scene)[key] and not task.success(scene)
    proxy.stitches[2].exit_error = HOLE_TOLERANCE * 0.95
    assert task.success(scene)
    proxy.stitches[1].state = "torn"
    assert not task.criteria(scene)["no tear"]


def test_report_gives_errors_tension_and_gap_per_stitch():
    task, scene, proxy = _sewn(3)
    rep = task.report(scene)["suture"]
    assert [r["stitch"] for r in rep["stitches"]] == [0, 1, 2]
    gap0 = scene.spec.tissue["pad"]["gap"]
    for i, r in enumerate(rep["stitches"]):
        qa, qb = proxy.gap_qadr[i]  # the edge tiles' own joints
        assert r["gap_mm"] == pytest.approx(1000 * (gap0 - scene.data.qpos[qa] + scene.data.qpos[qb]), abs=1e-3)
        assert r["entry_error_mm"] == 0.0 and r["exit_error_mm"] == 0.0
    path = thread_path(scene)
    assert rep["thread_path_m"] == pytest.approx(sum(np.linalg.norm(b - a) for a, b in zip(path, path[1:])), abs=1e-5)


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
        assert not [e for e in r["events"] if e[1] == "tear"], r["seed"]
        kinds = [(e[1], e[3]) for e in r["events"] if e[1] in ("puncture", "needle_exit", "stitch_done")]
        # each stitch in turn: punctured, out through its exit, done (a redone insertion withdraws first)
        done = [e for e in r["events"] if e[1] == "stitch_done"]
        assert [e[3] for e in done] == ["0", "1", "2"], f"seed {r['seed']}: {kinds}"
        for i in range(3):
            mine = [k for k, d in kinds if d == str(i)]
            assert mine[-3:] == ["puncture", "needle_exit", "stitch_done"], (r["seed"], i, mine)
            exits = [e for e in r["events"] if e[1] == "needle_exit" and e[3] == str(i)]
            t0, t1 = win[2 * i]  # the RT drives the needle out in the manual subtasks 1, 3, 5
            assert t0 - dt <= exits[-1][0] <= t1 + dt, (r["seed"], i, exits[-1][0], (t0, t1))
            t0, t1 = win[2 * i + 1]  # the LT turns its tail out in the automatable subtasks 2, 4, 6
            assert t0 - dt <= done[i][0] <= t1 + dt, (r["seed"], i, done[i][0], (t0, t1))
        # the needle is welded to one jaw, then the other: RT from the pod, LT after each insertion, RT
        # back from the LT before the next
        grasps = [e for e in r["events"] if e[1] == "grasp"]
        assert [e[2] for e in grasps] == [RT, LT] * 3
        releases = [e for e in r["events"] if e[1] == "release"]
        assert [e[2] for e in releases] == [RT, LT, RT, LT, RT]
        for g, rel in zip(grasps[1:], releases):  # the other tool holds it before one lets go
            assert g[0] < rel[0] and g[2] != rel[2]


def test_pulls_close_every_stitch_and_the_thread_holds_its_length(runs):
    """The recording's suture report (meta): the stitches near their marks, the tissue loaded well below
    its tear force, each stitch's gap closed by the pulls (3 mm wide at rest) and the thread stretched by
    a few per cent at most."""
    for r in runs:
        rep = r["meta"]["suture"]
        for st in rep["stitches"]:
            assert st["state"] == "done" and st["threaded"], (r["seed"], st)
            assert max(st["entry_error_mm"], st["exit_error_mm"]) <= 1000 * HOLE_TOLERANCE, (r["seed"], st)
            assert st["peak_force_N"] < TEAR_FORCE, (r["seed"], st)
            assert st["peak_tension_N"] > 0.5, (r["seed"], st)
            assert st["peak_closure_mm"] > 2.5, (r["seed"], st)
        assert rep["thread_path_m"] < 1.04 * rep["thread_length_m"], r["seed"]


def test_same_seed_same_demonstration_other_seeds_differ(runs):
    again = _run(1)
    assert again["digest"] == runs[1]["digest"]
    assert len({r["digest"] for r in runs}) == len(SEEDS)

