"""The trainer tasks end as a real demonstration does (issue 10): in their last subtask, "Release and
withdraw", the grasper lets go and both instruments withdraw toward their trocars. The end is read from
the recorded tip positions, the grasp proxy's events and its weld state, on the quick performances."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from conftest import QUICK_SEEDS

from lapsim.tasks import get_task
from lapsim.tasks.tissue_division import WITHDRAW


@pytest.mark.parametrize("name", ["tissue_division", "clip_deployment"])
def test_the_task_ends_with_a_release_and_the_tips_withdrawn(name, oracle_run):
    task = get_task(name)
    last = len(task.subtasks) - 1
    assert task.subtask_names[last] == "Release and withdraw"
    for seed in QUICK_SEEDS[:2]:
        r = oracle_run(name, seed)
        demo, scene = r.demo, r.scene
        assert demo.success, seed
        left = [e for e in demo.events if e.arm == "left" and e.kind in ("grasp", "release")]
        assert left[-1].kind == "release" and left[-2].kind == "grasp", seed  # what it held, it let go
        t_release = left[-1].time
        # released inside the last subtask, which is the end of the recording
        assert demo.label[np.searchsorted(demo.t, t_release) - 1] == last, seed
        assert demo.label[-1] == last and np.all(np.diff(demo.label) >= 0), seed
        # no grasp weld of the grasper is on at the end (read from MuJoCo, not the proxy's bookkeeping)
        welds = [mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_EQUALITY, f"left/grasp:{v}")
                 for v in scene.spec.tissue["grasp_targets"]["left"]]
        assert min(welds) >= 0 and not scene.data.eq_active[welds].any(), seed
        start = np.flatnonzero(demo.label == last)[0]
        for i, arm in enumerate(scene.arms):
            rcm = scene.site_pose(f"{arm}/rcm")[0]
            dist = np.linalg.norm(demo.tip_pos[:, i] - rcm, axis=1)
            drawn = dist[start] - dist[-1]
            if arm == "left":
                # drawn back toward the trocar by the withdrawal, plus the tracking error the held tissue's
                # pull left before the release (the tip springs back to its command when it lets go)
                assert 0.85 * WITHDRAW <= drawn <= WITHDRAW + 0.015, (seed, arm, drawn)
            else:  # holding nothing: drawn back by the withdrawal, within 15 %
                assert drawn == pytest.approx(WITHDRAW, rel=0.15), (seed, arm)
            # and it ends there: back from the servo's overshoot past the goal (measured up to 1.1 mm)
            assert dist[-1] <= dist[start:].min() + 1.5e-3, (seed, arm)
        assert demo.jaw[-1, 0] < 0.1, seed  # the grasper leaves with its jaws shut
