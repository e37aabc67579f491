"""The physics-confirmed takeover of the running suture's automated subtask (lapsim.replay.suture).

The operator (the task's oracle, subject S1) sews stitch 1 up to the handover; the machine then takes the
needle's tail out, pulls the thread and brings the needle back, with the averaged motion learned from the
shipped set. Asked of the physics (the suture proxy's stitch states, the thread's gap and the needle's
pose), not of the takeover's own bookkeeping."""

import numpy as np
import pytest

from lapsim.demos import load_set, shipped_sets_dir
from lapsim.learn.adapters import curves_from_demos
from lapsim.learn.averaging import CurveAverager, execute_relative
from lapsim.operators.subjects import Operator, subject
from lapsim.replay.suture import SutureTakeover, reanchored_path
from lapsim.tasks import get_task
from lapsim.tasks.pin_transfer import grasp_proxy
from lapsim.tasks.running_suture import suture_proxy
from lapsim.tasks.suture_handling import HANDOVER_LIFT, PSI_HANDOVER, _Needle


def _step(scene, task, cmd, arms=None):
    n = max(1, int(round(1.0 / (task.control_rate * scene.timestep))))
    for arm, q in cmd.targets.items():
        if arms is None or arm in arms:
            scene.set_targets(arm, q, clip=True)
    scene.step(n)


@pytest.fixture(scope="module")
def learned_motion():
    ds = load_set(shipped_sets_dir() / "running_suture")
    lt = "psm2"
    curves = curves_from_demos(ds, 1, lt)
    avg = CurveAverager(rate=float(ds.rate)).fit(curves)
    return avg


def test_takeover_of_the_tail_out_leaves_stitch_1(learned_motion):
    task = get_task("running_suture")
    scene = task.make_scene(None)
    proxy = suture_proxy(scene)
    st = proxy.stitches[0]
    oracle = task.oracle(scene, Operator(subject("S1"), 5))
    machine = SutureTakeover(task.control_rate)
    states = []
    for cmd in oracle:  # the operator sews up to the start of the automated subtask
        if cmd.label >= 1:
            break
        _step(scene, task, cmd)
        if st.state == "inserted" and st.exit is not None:
            states.append(machine.ready(scene, 0))
    assert st.state == "inserted" and st.exit is not None
    # while the RT still held the needle after the exit, the takeover was put off; then it was allowed
    assert states[0] == "wait" and states[-1] == "now"
    assert grasp_proxy(scene, "psm2").held is not None and grasp_proxy(scene, "psm1").held is None
    T_in, R_in = scene.tip_pose("psm2")
    poses = execute_relative(learned_motion.normalized_, T_in, R_in)
    duration = (poses.shape[0] - 1) / learned_motion.rate_
    for cmd in machine.start(scene, 0, "psm2", poses, duration):
        _step(scene, task, cmd, arms=("psm2",))
        assert st.state != "torn", st.events
    assert machine.failures == []
    assert st.state == "done" and st.threaded
    assert not any(e.kind == "tear" for e in scene.events)
    # the pull drew the incision together at the stitch (the most the gap narrowed, of its 3 mm)
    assert st.peak_closure > 0.0025 and st.peak_tension > 0.5
    # the LT still holds the needle, presented at the second suture point (within 5 mm of the pose)
    assert grasp_proxy(scene, "psm2").held is not None
    needle = _Needle(scene)
    goal = needle.insertion_pose(1, PSI_HANDOVER, lift=HANDOVER_LIFT + 0.010)[0]
    assert float(np.linalg.norm(needle.pose()[0] - goal)) < 0.005
    assert machine.ready(scene, 0) == "now"  # done, the needle not taken back: the robot may still pull
    assert machine.ready(scene, 1) == "wait"


def test_reanchored_path_keeps_the_learned_detour():
    """The learned shape's deviation from its chord is kept; the ends are the given poses."""
    s = np.linspace(0.0, 1.0, 21)
    shape = np.stack([0.1 * s, np.zeros_like(s), 0.02 * np.sin(np.pi * s)], axis=1) + [1.0, 2.0, 3.0]
    q0, q1 = np.array([1.0, 0, 0, 0]), np.array([np.cos(0.3), 0, 0, np.sin(0.3)])
    path = reanchored_path(shape, (np.zeros(3), q0), (np.array([0.0, 0.05, 0.0]), q1))
    p, q = path(0.0)
    assert np.allclose(p, 0.0) and np.allclose(q, q0)
    p, q = path(1.0)
    assert np.allclose(p, [0.0, 0.05, 0.0]) and np.allclose(q, q1)
    p, _ = path(0.5)
    assert np.allclose(p, [0.0, 0.025, 0.02], atol=1e-9)  # the bump of 20 mm at the middle, on the new chord


def test_learned_average_sews_the_first_stitch_through_the_suture_loop(tmp_path):
    """A whole-task averaged model learned from the shipped set, replayed by the suture loop on a perturbed
    scene up to the end of subtask 1: stitch 1 is sewn (the proxy: done, threaded through both holes near
    their marks), nothing tore, and the transports followed the learned paths."""
    from lapsim.cli import main
    from lapsim.replay.builders import make_plan
    from lapsim.replay.perturb import perturbed_scene
    from lapsim.replay.runner import _perturbation
    from lapsim.replay.sources import load_models
    from lapsim.replay.suture import SutureController
    from lapsim.tasks.running_suture import HOLE_TOLERANCE

    out = tmp_path / "avg.npz"
    assert main(["learn", str(shipped_sets_dir() / "running_suture"), "--method", "average", "--out", str(out)]) == 0
    task = get_task("running_suture")
    plan = make_plan(load_models([out]))
    scene = perturbed_scene(task, 3, _perturbation("wide"))
    ctl = SutureController(task, plan.bundle, scene, stop_after=1)
    res = ctl.run()
    assert res["completed"] and not res["unstable"], res
    st = suture_proxy(scene).stitches[0]
    assert st.state == "done" and st.threaded
    assert max(st.entry_error, st.exit_error) <= HOLE_TOLERANCE
    assert not any(e.kind == "tear" for e in scene.events)
    assert task.criteria(scene)["stitch 1 threaded in order"]
    assert ctl.carries["learned"] >= 2
    assert suture_proxy(scene).stitches[1].state == "open"  # it stopped after the first stitch
