"""The trainer tasks' oracles can end as a real demonstration does (issue 10): the grasper lets go and
both instruments withdraw toward their trocars. The option is off in the recorded sets; here it is on,
and the end is read from the recorded tip positions and the grasp proxy's events."""

from __future__ import annotations

import numpy as np
import pytest

from lapsim.operators.subjects import Operator, subject
from lapsim.tasks import get_task
from lapsim.tasks.base import perform
from lapsim.tasks.tissue_division import WITHDRAW


@pytest.mark.parametrize("name", ["tissue_division", "clip_deployment"])
def test_with_end_release_the_task_ends_with_a_release_and_the_tips_withdrawn(name):
    task = type(get_task(name))()
    assert task.end_release is False  # the recorded sets' oracle
    task.end_release = True
    scene = task.make_scene(3)
    demo = perform(task, Operator(subject("S2"), 3), scene=scene)
    assert demo.success
    left = [e for e in demo.events if e.arm == "left" and e.kind in ("grasp", "release")]
    assert left[-1].kind == "release" and left[-2].kind == "grasp"  # what it held, it let go
    t_release = left[-1].time
    assert all(g.held is None for g in scene.proxies if hasattr(g, "held"))
    for i, arm in enumerate(scene.arms):
        rcm = scene.site_pose(f"{arm}/rcm")[0]
        dist = np.linalg.norm(demo.tip_pos[:, i] - rcm, axis=1)
        before = dist[np.searchsorted(demo.t, t_release)]
        # drawn back toward the trocar by the withdrawal (within 15 %), and it ends there
        assert before - dist[-1] == pytest.approx(WITHDRAW, rel=0.15), arm
    assert demo.jaw[-1, 0] < 0.1  # the grasper leaves with its jaws shut
    assert demo.label[-1] == len(task.subtasks) - 1
