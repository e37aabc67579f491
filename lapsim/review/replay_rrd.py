"""A replay as a reviewer opens it: one ``.rrd`` with the endoscope view, the 3-D scene, the planned and
executed tip paths in the object frames, the joint, tip and subtask-index plots and the event log.

:func:`write_replay_rrd` takes a :class:`~lapsim.replay.ReplayResult` played with ``record=True`` (its frames
and its scene). The entities are those of :func:`~lapsim.review.scene_log.log_episode` (``world/...``,
``plots/{joints,tip}/{arm}/{name}``, ``plots/subtask/{name}``, ``camera/endoscope``, ``log/...``) and, for a
closed-loop replay, :func:`~lapsim.review.object_paths.log_object_paths` (``objects/...``,
``world/task/planned/...``); the blueprint is :func:`~lapsim.review.blueprint.default_blueprint` with all of
them in view.
"""

from __future__ import annotations

import os
from pathlib import Path

from lapsim.errors import LapsimError

__all__ = ["write_replay_rrd", "ENDOSCOPE_EVERY_S", "MAX_ENDOSCOPE_IMAGES"]

#: seconds of simulated time between two endoscope images at the most (rendering on a CPU is the slow part of
#: a recording: about 0.2 s of CPU per 320 x 240 image with Mesa's llvmpipe), and the most images of one replay
ENDOSCOPE_EVERY_S = 0.5
MAX_ENDOSCOPE_IMAGES = 30


def write_replay_rrd(path: str | os.PathLike, result, *, name: str = "replay", camera: bool = True,
                     subtasks=None, verify: bool = False) -> Path:
    """Write the recording of ``result`` (a replay with ``record=True``) to ``path`` atomically.

    ``name``: the replay's entity-path part (escaped); ``camera``: the endoscope images, one every
    :data:`ENDOSCOPE_EVERY_S` of simulated time (at most :data:`MAX_ENDOSCOPE_IMAGES`); ``subtasks``: the task's subtask names (default: the task's
    own), so that the subtask plot shows each subtask's index; ``verify``: ``rerun rrd verify`` the file."""
    import numpy as np

    from lapsim.review.blueprint import Layout, default_blueprint
    from lapsim.review.object_paths import log_object_paths
    from lapsim.review.recording import ReviewRecording
    from lapsim.review.scene_log import log_episode

    if result.frames is None or result.scene_obj is None:
        raise LapsimError("replay: the result holds no frames; replay with record=True to write a recording")
    scene = result.scene_obj
    frames = result.frames
    if subtasks is None:
        from lapsim.tasks import get_task

        try:
            subtasks = list(getattr(get_task(result.task), "subtask_names", ()))
        except LapsimError:
            subtasks = []
    every = 10
    if len(frames) > 1:
        t = np.array([float(f.get("time", 0.0)) for f in frames])
        dt = float(np.median(np.diff(t)))
        if dt > 0:  # one image every ENDOSCOPE_EVERY_S, and at most MAX_ENDOSCOPE_IMAGES in all
            span = max(ENDOSCOPE_EVERY_S, (t[-1] - t[0]) / MAX_ENDOSCOPE_IMAGES)
            every = max(1, int(np.ceil(span / dt)))
    has_subtask = any(f.get("subtask") is not None for f in frames)
    with ReviewRecording(path, name=f"lapsim replay {result.task}", verify=verify) as rec:
        log_episode(rec.rec, scene, frames, name=name, camera=camera, camera_every=every, subtasks=subtasks)
        paths = result.planned is not None
        if paths:
            log_object_paths(rec.rec, result.planned["planned"], result.planned["executed"])
        rec.blueprint = default_blueprint(Layout(
            arms=list(scene.arms), subtask=has_subtask, object_paths=paths,
            camera="camera/endoscope" if camera else None, title=f"lapsim replay {result.task}"))
    return Path(path)
