"""What a replay plays: a :class:`Plan`, a sequence of segments played one after the other.

* a :class:`JointSegment` holds joint targets ``q[arm]`` (T, n) of some joints of some arms on a time base
  ``t`` (s). The control loop (:mod:`lapsim.replay.control`) runs at :data:`CONTROL_RATE` (100 Hz): the control
  period from simulated time ``s`` to ``s + 1/100`` commands ``q(s + 1/100)``, linearly interpolated in time
  (the value the actuators should hold at the end of the period). Joints a segment does not name hold their
  targets; the jaw (the trainer's ``handle``, the PSM's ``jaw``) is an ordinary joint here, so a GMR fitted on
  all five trainer joints carries its handle channel along;
* a :class:`CartesianSegment` holds tool-tip poses (task frame, position + wxyz quaternion) per arm, absolute
  or relative (``relative=True``: the displacement ``T_t - T_1`` and rotation change ``R_t R_1^-1`` of an
  averaged motion, executed from the tool-tip pose at the segment's start by Eq. 4 of paper 002,
  :func:`lapsim.learn.averaging.execute_relative`), and a jaw profile per arm (or None: the jaw holds). When
  the segment starts its poses are solved by IK into joint targets, then played like a joint segment.

Plans are built from learned models, demonstrations and trajectory mappings by :mod:`lapsim.replay.builders`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from lapsim.errors import LapsimError

__all__ = ["CONTROL_RATE", "JointSegment", "CartesianSegment", "Plan"]

CONTROL_RATE = 100.0  # Hz: joint targets are sent at this rate


def _check_time(t, where: str) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if t.size < 1:
        raise LapsimError(f"{where}: the time base t is empty")
    if not np.all(np.isfinite(t)):
        raise LapsimError(f"{where}: the time base t contains NaN or infinite values")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        raise LapsimError(f"{where}: the time base t must be strictly increasing")
    return t - t[0]


def _check_rows(a, n_t: int, width: int | None, where: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1 and width is None:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] != n_t or (width is not None and a.shape[1] != width):
        want = f"({n_t}, {width if width is not None else 'n'})"
        raise LapsimError(f"{where}: expected shape {want} (one row per time), got {a.shape}")
    if not np.all(np.isfinite(a)):
        row = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
        raise LapsimError(f"{where}: NaN or infinite value at sample {row}")
    return a


@dataclass
class JointSegment:
    """Joint targets: ``q[arm]`` (T, len(joints[arm])) on ``t`` (T,) s; ``label`` (T,) subtask or None."""

    t: np.ndarray
    q: dict
    joints: dict
    label: np.ndarray | None = None
    name: str = "joint trajectory"

    def __post_init__(self):
        where = f"joint segment {self.name!r}"
        self.t = _check_time(self.t, where)
        if not isinstance(self.q, Mapping) or not self.q:
            raise LapsimError(f"{where}: q must map arm names to (T, n) arrays")
        if set(self.q) != set(self.joints):
            raise LapsimError(f"{where}: q names arms {sorted(self.q)} but joints names {sorted(self.joints)}")
        q, joints = {}, {}
        for arm, qa in self.q.items():
            names = tuple(str(j) for j in self.joints[arm])
            if len(set(names)) != len(names) or not names:
                raise LapsimError(f"{where}: joints of arm {arm!r} must be distinct names, got {names}")
            q[str(arm)] = _check_rows(qa, self.t.size, len(names), f"{where}, q[{arm!r}]")
            joints[str(arm)] = names
        self.q, self.joints = q, joints
        if self.label is not None:
            self.label = np.asarray(self.label).reshape(-1).astype(np.int64)
            if self.label.size != self.t.size:
                raise LapsimError(f"{where}: label has {self.label.size} entries for {self.t.size} times")

    @property
    def duration(self) -> float:
        return float(self.t[-1])


@dataclass
class CartesianSegment:
    """Tool-tip poses per arm, task frame: ``pos[arm]`` (T, 3) m, ``quat[arm]`` (T, 4) wxyz or None (position
    only), ``jaw[arm]`` (T,) rad or None (the jaw holds); ``relative``: Eq. 4 from the pose at the start."""

    t: np.ndarray
    pos: dict
    quat: dict = field(default_factory=dict)
    jaw: dict = field(default_factory=dict)
    relative: bool = False
    label: int | None = None
    name: str = "Cartesian motion"
    jaw_source: str = "held"

    def __post_init__(self):
        where = f"Cartesian segment {self.name!r}"
        self.t = _check_time(self.t, where)
        if not isinstance(self.pos, Mapping) or not self.pos:
            raise LapsimError(f"{where}: pos must map arm names to (T, 3) arrays")
        pos, quat, jaw = {}, {}, {}
        for arm, p in self.pos.items():
            arm = str(arm)
            pos[arm] = _check_rows(p, self.t.size, 3, f"{where}, pos[{arm!r}]")
            qa = (self.quat or {}).get(arm)
            if qa is not None:
                qa = _check_rows(qa, self.t.size, 4, f"{where}, quat[{arm!r}]")
                norm = np.linalg.norm(qa, axis=1)
                if np.any(norm < 1e-9):
                    raise LapsimError(f"{where}: quat[{arm!r}] has a zero quaternion")
                qa = qa / norm[:, None]
            quat[arm] = qa
            ja = (self.jaw or {}).get(arm)
            jaw[arm] = None if ja is None else _check_rows(np.reshape(ja, (-1, 1)), self.t.size, 1,
                                                                    f"{where}, jaw[{arm!r}]")[:, 0]
        extra = set(self.quat or {}) | set(self.jaw or {})
        if extra - set(pos):
            raise LapsimError(f"{where}: quat/jaw name arms without positions: {sorted(extra - set(pos))}")
        self.pos, self.quat, self.jaw = pos, quat, jaw
        self.relative = bool(self.relative)

    @property
    def duration(self) -> float:
        return float(self.t[-1])


@dataclass
class Plan:
    """Segments played in order, with the robot and task they were learned for (None: unknown)."""

    segments: list
    robot: str | None = None
    task: str | None = None
    description: str = ""

    def __post_init__(self):
        self.segments = list(self.segments)
        if not self.segments:
            raise LapsimError("replay plan: it has no segment")
        for s in self.segments:
            if not isinstance(s, (JointSegment, CartesianSegment)):
                raise LapsimError(f"replay plan: a segment must be a JointSegment or CartesianSegment, got "
                                  f"{type(s).__name__}")

    @property
    def arms(self) -> tuple[str, ...]:
        out: list[str] = []
        for s in self.segments:
            for arm in (s.q if isinstance(s, JointSegment) else s.pos):
                if arm not in out:
                    out.append(arm)
        return tuple(out)

    @property
    def duration(self) -> float:
        return float(sum(s.duration for s in self.segments))

    def summary(self) -> dict[str, Any]:
        return {
            "description": self.description, "robot": self.robot, "task": self.task, "arms": list(self.arms),
            "duration_s": self.duration, "n_segments": len(self.segments),
            "segments": [{"name": s.name, "kind": "joint" if isinstance(s, JointSegment) else "cartesian",
                          "duration_s": s.duration, "samples": int(s.t.size),
                          **({} if isinstance(s, JointSegment) else
                             {"relative": s.relative, "jaw": s.jaw_source, "label": s.label})}
                         for s in self.segments],
        }


@dataclass
class ObjectPlan:
    """A whole-task model learned in the object frames (TP-GMM parts), or any method's whole-task model with
    the object frames of its demonstrations (re-anchored, :mod:`lapsim.replay.paths`), played closed loop: its
    paths are made on the scene when each subtask starts, from the poses of the objects then
    (:class:`lapsim.replay.closed_loop.ObjectController`)."""

    bundle: Any
    where: str = "TP-GMM model"
    segments: list = field(default_factory=list)  # none: nothing is planned before the scene exists

    @property
    def robot(self):
        return self.bundle.robot

    @property
    def task(self):
        return self.bundle.task

    @property
    def description(self) -> str:
        from lapsim.replay.closed_loop import describe

        return describe(self.bundle, self.where)

    @property
    def arms(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(p.arm for p in self.bundle.parts))

    @property
    def duration(self) -> float:
        return float(self.summary()["duration_s"])

    def summary(self) -> dict[str, Any]:
        from lapsim.replay.closed_loop import object_plan_summary

        return object_plan_summary(self.bundle, self.where)
