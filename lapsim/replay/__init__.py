"""Headless replay of learned trajectories, judged by the physics (``lapsim replay MODEL --scene S``).

* :func:`replay` plays a :class:`Plan` (or learned models, or a joint trajectory) once on a task's scene and
  returns a :class:`ReplayResult`: the task's own success check, the events, the tracking error (commanded
  against actual joint and tip positions), the IK failures, instability;
* :func:`replay_many` does it over perturbed initial conditions (the scene builders' jitter seed) and reports
  the success rate (:class:`ReplaySummary`);
* plans: :func:`plan_from_gmr` (one GMR per instrument, joint space, both arms on one time base),
  :func:`plan_from_keypoints` (joint or tip space), :func:`plan_from_averages` (averaged Cartesian motions
  per subtask, chained, through IK), :func:`plan_from_demo` (a recorded joint trajectory), :func:`make_plan`
  (any of these), :func:`load_models` (model files);
* :func:`format_table` and :func:`write_report`: a result as a plain-text table and as the JSON report;
* the ``lapsim replay`` command is :mod:`lapsim.commands.replay`.

Modules: :mod:`~lapsim.replay.plan` (what is played: segments and plans), :mod:`~lapsim.replay.builders`
(plans from models, demonstrations, trajectories), :mod:`~lapsim.replay.sources` (model files, tasks),
:mod:`~lapsim.replay.control` (the control loop on a scene), :mod:`~lapsim.replay.runner` (replays judged by
the task), :mod:`~lapsim.replay.results` (results, their JSON and table).
"""

from lapsim.replay.builders import (
    make_plan,
    mean_jaw_profile,
    plan_from_averages,
    plan_from_demo,
    plan_from_gmr,
    plan_from_keypoints,
)
from lapsim.replay.plan import CartesianSegment, JointSegment, Plan
from lapsim.replay.results import ReplayResult, ReplaySummary, format_table, write_report
from lapsim.replay.runner import jitter_seeds, replay, replay_many
from lapsim.replay.sources import LoadedModel, load_models, resolve_task

__all__ = [
    "CartesianSegment", "JointSegment", "LoadedModel", "Plan", "ReplayResult", "ReplaySummary", "jitter_seeds",
    "load_models", "make_plan", "mean_jaw_profile", "plan_from_averages", "plan_from_demo", "plan_from_gmr",
    "plan_from_keypoints", "replay", "replay_many", "resolve_task", "format_table", "write_report",
]
