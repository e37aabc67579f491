"""The tissue-division task: its oracle succeeds, and what it records agrees with the physics.

The 50 performances (subjects S1/S2/S3 in turn, variability on, tissue positions jittered by the seed)
are run once for the module by a probe that reads the physics state at every control period straight
from MuJoCo (link equalities, grasp welds, constraint forces): the checks compare the recorded events
and labels with that state, not with anything the oracle computes.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from lapsim.operators.subjects import Operator, subject
from lapsim.tasks import get_task
from lapsim.tasks.base import perform
from lapsim.tasks.motion import OracleFailure
from lapsim.tasks.tissue_division import TissueDivision

N_SEEDS = 50
SUBJECTS = ("S1", "S2", "S3")
DIVIDE = 4


def equality_ids(model, names):
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, n) for n in names]
    assert min(ids) >= 0
    return np.array(ids)


class Probe(TissueDivision):
    """The task with a log of the physics state taken before every oracle command."""

    def oracle(self, scene, operator):
        m, d = scene.model, scene.data
        duct = scene.spec.tissue["duct"]
        links = equality_ids(m, duct.link_equalities)
        welds = equality_ids(m, [f"left/grasp:{v}" for v in duct.vertex_bodies])
        self.log = []
        for cmd in super().oracle(scene, operator):
            n = d.nefc
            rows = (d.efc_type[:n] == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & np.isin(d.efc_id[:n], links)
            pull = float(max(0.0, -d.efc_force[:n][rows].min())) if rows.any() else 0.0
            self.log.append((scene.time, cmd.label, int(d.eq_active[links].sum()), pull,
                             bool(d.eq_active[welds].any())))
            yield cmd


def run(seed: int, name: str, task=None, jitter=True, rate=None):
    task = task or Probe()
    scene = task.make_scene(seed if jitter else None)
    demo = perform(task, Operator(subject(name), seed), scene=scene, rate=rate)
    return task, scene, demo


@pytest.fixture(scope="module")
def runs():
    out = {}
    for seed in range(N_SEEDS):
        try:
            task, scene, demo = run(seed, SUBJECTS[seed % 3])
        except OracleFailure:
            out[seed] = None
            continue
        out[seed] = (np.array(task.log), scene, demo)
    return out


def test_task_definition():
    task = get_task("tissue_division")
    assert isinstance(task, TissueDivision)
    assert (task.name, task.scene_name, task.robot, task.rate) == (
        "tissue_division", "laptrainer_tissue_division", "laptrainer", 8.3)
    assert task.subtask_names == ("Approach duct", "Grasp and stretch duct", "Approach with scissors",
                                  "Open scissors", "Divide duct", "Retract")
    assert not any(task.automatable)


def test_oracle_succeeds_in_95_percent_of_50_seeds(runs):
    ok = [s for s, r in runs.items() if r is not None and r[2].success]
    assert len(ok) >= 0.95 * N_SEEDS, f"succeeded {len(ok)}/{N_SEEDS}"
    # performances of 25-40 s simulated on average, none past the task's limit
    durations = [runs[s][2].t[-1] for s in ok]
    assert 20.0 <= np.mean(durations) <= 45.0
    assert max(durations) < TissueDivision.max_duration


def test_variability_includes_missed_grasps(runs):
    """Some performances close the grasper more than once (a miss, then a retry): counted on the
    recorded left jaw angle, closings from above 0.5 rad to below 0.25 rad before the grasp."""
    retries = 0
    for r in runs.values():
        if r is None:
            continue
        demo = r[2]
        t_grasp = next(e.time for e in demo.events if e.kind == "grasp" and e.arm == "left")
        jaw = demo.jaw[demo.t <= t_grasp + 0.5, 0]
        closings, opened = 0, False
        for a in jaw:
            if a > 0.5:
                opened = True
            elif opened and a < 0.25:
                closings, opened = closings + 1, False
        assert closings >= 1
        retries += closings > 1
    assert retries >= 1


def test_labels_cover_all_subtasks_in_order(runs):
    n_sub = len(TissueDivision.subtasks)
    for r in runs.values():
        if r is None:
            continue
        demo = r[2]
        assert np.all(np.diff(demo.label) >= 0)
        assert demo.label[0] == 0 and demo.label[-1] == n_sub - 1
        assert set(np.unique(demo.label)) == set(range(n_sub))
        assert np.allclose(np.diff(demo.t), 1 / 8.3, atol=0.003)


def test_scissors_open_and_close_more_than_once(runs):
    """Fig. 4 of the paper: the handle shows several open and close actions. On the recorded right
    jaw angle: at least two openings past 0.5 rad, each followed by a closing below 0.4 rad."""
    for r in runs.values():
        if r is None:
            continue
        jaw = r[2].jaw[:, 1]
        cycles, opened = 0, False
        for a in jaw:
            if a > 0.5:
                opened = True
            elif opened and a < 0.4:
                cycles, opened = cycles + 1, False
        assert cycles >= 2


def test_cut_event_agrees_with_the_physics(runs):
    for seed, r in runs.items():
        if r is None or not r[2].success:
            continue
        log, scene, demo = r
        t, label, intact, pull, held = log.T
        n_links = scene.spec.tissue["duct"].n_links
        cuts = [e for e in demo.events if e.kind == "cut"]
        assert cuts, seed
        t_cut = cuts[0].time
        before, after = t < t_cut - 1e-6, t > t_cut + 0.011
        # every link intact before the cut event, one divided after it
        assert np.all(intact[before] == n_links) and np.all(intact[after] < n_links), seed
        # the duct was stretched while held, and the tension was gone once it was divided
        taut = before & (t > t_cut - 1.0)
        assert np.all(held[taut] == 1), seed
        assert pull[taut].mean() > 0.5, (seed, pull[taut].mean())
        slack = after & (t < t_cut + 1.0)
        assert pull[slack].mean() < 0.25 * pull[taut].mean(), seed
        # the cut happened during the "Divide duct" subtask, by the oracle's labels and the recorded ones
        assert label[np.flatnonzero(t <= t_cut)[-1]] == DIVIDE
        k = np.searchsorted(demo.t, t_cut)
        assert demo.label[k - 1] == DIVIDE and demo.label[min(k, len(demo) - 1)] == DIVIDE
        # a grasp of a duct vertex before it
        grasps = [e for e in demo.events if e.kind == "grasp" and e.arm == "left"]
        assert grasps and grasps[0].time < t_cut and grasps[0].detail.startswith("target=duct/v")
        # at the end the two cut ends are apart: the cut link is much longer than at rest
        link = int(cuts[0].detail.split("link=")[1].split()[0])
        duct = scene.spec.tissue["duct"].bind(scene.model)
        pts = duct.points(scene.data)
        gap = np.linalg.norm(pts[link + 1] - pts[link])
        assert gap > duct.rest_lengths[link] + 0.002, seed


def test_success_check_known_answers(runs):
    task = TissueDivision()
    assert not task.success(task.make_scene())  # nothing done
    seed, (log, scene, demo) = next((s, r) for s, r in runs.items() if r is not None and r[2].success)
    assert task.success(scene)
    events = list(scene.events)
    try:  # the same physics but no grasp before the cut: not divided "while held"
        scene.events[:] = [e for e in events if e.kind not in ("grasp", "release")]
        assert not task.success(scene)
        scene.events[:] = [e for e in events if e.kind != "cut"]
        assert not task.success(scene)
    finally:
        scene.events[:] = events


def test_same_seed_same_arrays_different_seeds_differ(runs):
    seed = 3
    _, _, again = run(seed, SUBJECTS[seed % 3], task=TissueDivision())  # without the probe
    first = runs[seed][2]
    for field in ("t", "qpos", "qvel", "jaw", "tip_pos", "tip_quat", "tip_linvel", "tip_angvel", "master_pos",
                  "master_quat", "clutch", "label"):
        assert np.array_equal(getattr(first, field), getattr(again, field)), field
    assert [(e.time, e.kind, e.detail) for e in first.events] == [(e.time, e.kind, e.detail) for e in again.events]
    other = runs[seed + 3][2]  # same subject, another seed
    n = min(len(first), len(other))
    assert len(first) != len(other) or not np.allclose(first.qpos[:n], other.qpos[:n])
    assert np.abs(first.qpos[:n] - other.qpos[:n]).max() > 1e-3


def test_subject_2_swings_tighter_than_subject_3(runs):
    """The span of instrument swing (pitch and yaw range over a performance, averaged over the
    subject's performances among the 50): Subject 2 keeps it tighter than Subject 3, both instruments."""
    span = {}
    for k, name in ((1, "S2"), (2, "S3")):
        rows = [[np.ptp(r[2].joints(arm)[:, :2], axis=0).mean() for arm in ("left", "right")]
                for seed, r in runs.items() if seed % 3 == k and r is not None]
        assert len(rows) >= 10
        span[name] = np.mean(rows, axis=0)
    assert np.all(span["S2"] < 0.9 * span["S3"]), span
