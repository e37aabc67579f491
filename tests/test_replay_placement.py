"""The closed loop's placement of a pin (issue 12): the "Pin pinK" subtasks are learned in their target's frame,
and before the learned jaw lets go the held pin is stood upright over the target as the physics has it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

DEMOS = Path(__file__).resolve().parents[1] / "demos" / "pin_transfer"


def test_pin_subtasks_are_learned_in_their_goal_targets_frame():
    """Without the scene the frame rules could not name a "Pin pinK" subtask's target (its goal is in the
    layout): the placement was learned in the start frame alone. The goals are the task's (pin1 to N ...)."""
    from lapsim.commands.learn_task import _subtask_frames
    from lapsim.tasks import get_task

    task = get_task("pin_transfer")
    goals = task.make_scene(None).spec.tissue["pin_goal"]

    class DS:
        pass
    ds = DS()
    ds.task, ds.subtasks = "pin_transfer", [s.name for s in task.subtasks]
    frames = _subtask_frames(ds)
    for k, pin in ((2, "pin1"), (6, "pin2"), (10, "pin3")):
        assert ds.subtasks[k] == f"Pin {pin}"
        assert frames[k] == f"target_{goals[pin]}"
        assert frames[k - 1] == frames[k]  # the transport before it goes to the same target


def test_place_window_ends_with_the_learned_opening():
    from lapsim.replay.closed_loop import _IK_RATE, _PLACE_S, ObjectController

    jaw = np.concatenate([np.full(60, 0.05), np.linspace(0.05, 0.6, 11), np.full(20, 0.6)])

    class Fake:
        open_loop = False

        class scene:
            class spec:
                tissue = {"pin_bodies": {"pin1": "pod/pin1"}}
    part = type("P", (), {"info": {"expects": ["pin_placed"], "frame": "target_N"}})()
    first, last = ObjectController._place_window(Fake(), "psm1", part, jaw)
    assert last == 70  # the opening's last sample
    assert first == 60 - int(round(_PLACE_S * _IK_RATE))  # the opening rises from sample 60
    part.info["expects"] = ["grasp"]
    assert ObjectController._place_window(Fake(), "psm1", part, jaw) is None


@pytest.mark.skipif(not DEMOS.is_dir(), reason="the shipped pin-transfer set is not there")
def test_first_pin_lands_upright_on_its_target(tmp_path):
    """The averaged first placement, as learned, carries pin 1 tilted about 19 deg in the jaws, and a pin let go
    like that rights itself as it lands and slides about 4 mm: measured from the physics, it now ends within
    1 mm of target N and upright."""
    from lapsim.commands.learn import learn
    from lapsim.learn import load
    from lapsim.replay.closed_loop import ObjectController
    from lapsim.replay.paths import PathBundle, path_parts
    from lapsim.tasks import get_task

    task = get_task("pin_transfer")
    out = tmp_path / "avg.npz"
    learn(str(DEMOS), "average", out)
    model = load(out)
    scene = task.make_scene(None)
    full = path_parts(model, scene)
    first = PathBundle(parts=[p for p in full.parts if p.subtask <= 2], robot=full.robot, task=full.task,
                       subtasks=full.subtasks, method=full.method)
    ctl = ObjectController(task, first, scene)
    res = ctl.run()
    assert res["completed"], res
    t = scene.spec.tissue
    pos, R = scene.body_pose(t["pin_bodies"]["pin1"], matrix=True)
    target = np.asarray(t["targets"][t["pin_goal"]["pin1"]], float)
    assert np.linalg.norm((pos - target)[:2]) < 0.001
    assert R[2, 2] > np.cos(np.deg2rad(3.0))
    assert any(e.kind == "pin_placed" and e.detail == "pin1:N" for e in scene.events)
    (pl,) = ctl.placements
    assert pl["final_tilt_deg"] < 2.0 and pl["final_error_mm"] < 0.5
