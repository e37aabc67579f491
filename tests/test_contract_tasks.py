"""The contract every registered task (``lapsim.tasks.task_names()``) honours:

- its definition: a registered scene of its robot, ordered subtasks, a recording rate, a time limit;
- the quick form of the oracle check: on the seeds ``QUICK_SEEDS`` (subjects S1, S2, S3, S1 in turn,
  variability on, jittered scenes) the scripted oracle finishes within the task's time limit and
  succeeds; every success criterion, read from the physics at the end (``lapsim.bench.tasks.criteria``),
  holds, and the task's own verdict agrees with them; the labels run through every subtask in order;
- on the untouched scene nothing is accomplished yet.

The success rates over 50 seeds, the performance times and the subjects' statistics are
``lapsim bench tasks`` (lapsim/bench/tasks.py); what is particular to one task (its physics events, its
known answers) stays in tests/test_task_<name>.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import QUICK_SEEDS, SUBJECTS

from lapsim.bench.tasks import criteria
from lapsim.errors import LapsimError
from lapsim.sim import scene_names
from lapsim.tasks import get_task, task_names

TASKS = task_names()
#: one worker per task: the tests of a task share its performances with tests/test_task_<name>.py
BY_TASK = [pytest.param(name, marks=pytest.mark.xdist_group(name)) for name in TASKS]
ROBOTS = {"laptrainer", "davinci"}


def test_the_registry_has_the_four_tasks_and_rejects_others():
    assert set(TASKS) == {"tissue_division", "clip_deployment", "pin_transfer", "running_suture"}
    with pytest.raises(LapsimError) as err:
        get_task("tissue_divison")
    assert all(name in str(err.value) for name in TASKS)


@pytest.mark.parametrize("name", TASKS)
def test_task_definition(name):
    task = get_task(name)
    assert task.name == name and get_task(name) is not task  # a fresh instance each time
    assert task.robot in ROBOTS and task.scene_name in scene_names(task_scenes_only=True)
    assert task.scene_name.startswith(task.robot + "_")
    assert len(task.subtasks) >= 2 and all(task.subtask_names)
    assert len(task.automatable) == len(task.subtasks)
    assert 0 < task.rate <= 500 and task.control_rate > 0 and task.max_duration > 0
    scene = task.make_scene()
    assert scene.robot == task.robot and scene.name == task.scene_name
    assert not task.success(scene), "accomplished before anything was done"
    assert not all(criteria(task, scene).values())


@pytest.mark.parametrize("seed", QUICK_SEEDS)
@pytest.mark.parametrize("name", BY_TASK)
def test_oracle_succeeds_with_every_criterion_met(name, seed, oracle_run):
    run = oracle_run(name, seed)
    task, scene, demo = run.task, run.scene, run.demo
    assert demo.meta["subject"] == SUBJECTS[seed % 3] and demo.meta["variability"]
    assert demo.meta["jitter_seed"] == seed
    assert demo.meta["finished"], f"{name} seed {seed}: the oracle did not finish within {task.max_duration} s"
    assert demo.t[-1] < task.max_duration
    met = criteria(task, scene)
    assert met and all(met.values()), f"{name} seed {seed}: failed {[c for c, ok in met.items() if not ok]}"
    assert task.success(scene) and demo.success
    # the labels run through every subtask, in order, at the task's recording rate
    n_sub = len(task.subtasks)
    assert np.all(np.diff(demo.label) >= 0)
    assert demo.label[0] == 0 and demo.label[-1] == n_sub - 1
    assert set(np.unique(demo.label)) == set(range(n_sub))
    assert np.allclose(np.diff(demo.t), 1.0 / task.rate, atol=scene.timestep + 1e-9)
    # the oracle's own labels, read before each command, agree with the recorded ones
    assert np.all(np.diff(run.label) >= 0) and run.label[-1] == n_sub - 1
