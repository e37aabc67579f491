"""A whole task in one model file: :class:`TaskModel`, the bundle of the part models that together cover
every arm (and, for averaged motions, every subtask) of a task.

``lapsim learn DEMOS --method {gmr,keypoints,average}`` writes one by default: one GMR per arm, one key-point
model per arm, or one curve average per subtask and arm. Each part is an ordinary estimator
(:class:`~lapsim.learn.gmr.GMRModel`, :class:`~lapsim.learn.keypoints.KeypointModel`,
:class:`~lapsim.learn.averaging.CurveAverager`) with the arm and subtask it covers, and optionally the jaw
profile (rad, one value per sample of the part's trajectory) that a replay drives with it, taken from the
demonstration set when the bundle was learned (an averaged motion or a tip-space key-point trajectory
carries no jaw of its own).

File format (one plain ``.npz``, written through :mod:`lapsim.learn._persist`, kind ``"task_model"``; nothing
pickled):

- part ``i``'s own arrays (exactly those its own ``save`` writes) under the names ``p{i}.{field}``, its jaw
  profile, when it has one, as ``jaw{i}``, and (TP-GMM parts, ``--method tpgmm``) its mean tip orientation
  seen from each of its frames as ``quat{i}`` (n, P, 4);
- the JSON header's meta: ``task``, ``robot``, ``rate``, ``method``, ``arms`` and ``subtasks`` (the set's
  names) the bundle was learned for, ``still_arms`` (arms that never move in the demonstrations, so have no
  GMR / key-point part: a replay holds them where they start), and ``parts``: one entry per part, ``{"arm", "subtask"
  (index or null: the whole demonstration), "kind" (the part's model kind), "jaw" (true/false), "meta" (the
  part's own header meta)}``; a TP-GMM part adds ``"quat": true`` and ``"info"``: ``frame`` (the object frame
  of the subtask, or null), ``duration_s`` (its mean duration), ``path_mm`` (the mean tip path), ``n_demos``
  and ``expects`` (the events -- grasp, cut, clip, pin_placed -- of this arm in this subtask in most
  demonstrations: what a closed-loop replay confirms).

Loading (:func:`lapsim.learn.load` or :meth:`TaskModel.load`) rebuilds every part through its class's own
reader, so each part's content goes through :func:`~lapsim.learn._persist.check_model_content` as a single
model file would; a part that cannot be read is refused naming the file and the part.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Sequence

import numpy as np

from lapsim.errors import LapsimError
from lapsim.io import json_ready
from lapsim.learn._persist import load_model, save_model

__all__ = ["TaskModel", "TaskPart", "PART_KINDS"]

#: the model kinds a bundle's parts may have
PART_KINDS = ("gmr", "keypoints", "curve_average", "tpgmm")
_MAX_PARTS = 512


@dataclass
class TaskPart:
    """One part of a :class:`TaskModel`: the fitted ``model``, the ``arm`` it drives, the ``subtask`` it covers
    (None: the whole demonstration) and the ``jaw`` profile (T,) rad a replay drives with it (or None)."""

    model: Any
    arm: str
    subtask: int | None = None
    jaw: np.ndarray | None = None
    #: a TP-GMM part: the mean tip orientation seen from each of its frames, (n, P, 4) wxyz on n phase samples
    quat: np.ndarray | None = None
    #: plain-JSON facts of the part a replay needs (a TP-GMM part: ``frame``, the object frame or None;
    #: ``duration_s``, the mean duration of the subtask; ``path_mm``, the mean tip path)
    info: dict | None = None

    @property
    def label(self) -> str:
        return f"arm {self.arm}" + ("" if self.subtask is None else f", subtask {self.subtask}")


class TaskModel:
    """The models of every arm (and subtask) of a task in one file (see the module docstring)."""

    model_kind: ClassVar[str] = "task_model"

    def __init__(self, parts: Sequence[TaskPart] = (), *, task: str | None = None, robot: str | None = None,
                 rate: float | None = None, method: str | None = None, arms: Sequence[str] = (),
                 subtasks: Sequence[str] = (), still_arms: Sequence[str] = (), anchors: dict | None = None):
        self.parts = list(parts)
        #: gmr / keypoints / average bundles learned on a set with object frames: where each subtask's object
        #: was in the demonstrations (``{"phases": [[u0, u1] per subtask], "parts": [{"arm", "subtask",
        #: "frame", "obj_pos", "obj_quat", "duration_s", "path_mm", "n_demos", "expects", "jaw" (the set's
        #: mean jaw over the subtask), ...}]}``), so that a
        #: replay re-anchors the learned paths on the objects where they are (closed loop); None: open loop
        self.anchors = anchors
        self.still_arms = list(still_arms)  # arms that never move in the demonstrations: no part, a replay holds them
        self.task, self.robot, self.rate, self.method = task, robot, rate, method
        self.arms, self.subtasks = list(arms), list(subtasks)
        self.meta_: dict = {}

    # -- what it covers
    @property
    def kinds(self) -> list[str]:
        return sorted({type(p.model).model_kind for p in self.parts})

    def covered(self) -> set[tuple[str, int | None]]:
        """(arm, subtask) pairs the parts cover (subtask None: the whole demonstration)."""
        return {(p.arm, p.subtask) for p in self.parts}

    def __sklearn_is_fitted__(self) -> bool:
        return bool(self.parts)

    def _check_fitted(self) -> None:
        if not self.parts:
            raise LapsimError("TaskModel holds no parts; learn it with lapsim learn (or add fitted parts)")
        seen = set()
        for i, p in enumerate(self.parts):
            kind = getattr(type(p.model), "model_kind", None)
            if kind not in PART_KINDS:
                raise LapsimError(f"TaskModel part {i}: a {type(p.model).__name__} cannot be a part (kinds: "
                                  f"{', '.join(PART_KINDS)})")
            p.model._check_fitted()
            if (p.arm, p.subtask) in seen:
                raise LapsimError(f"TaskModel part {i}: a second part for {p.label}")
            seen.add((p.arm, p.subtask))

    # -- persistence
    def save(self, path: str | Path) -> Path:
        """Write the bundle as one plain npz (each part's own arrays under ``p{i}.``, one JSON header)."""
        self._check_fitted()
        arrays: dict[str, np.ndarray] = {}
        entries = []
        with tempfile.TemporaryDirectory(prefix="lapsim_task_model_") as tmp:
            for i, part in enumerate(self.parts):
                part_file = part.model.save(Path(tmp) / f"part{i}.npz")
                part_arrays, part_meta, kind = load_model(part_file)
                for name, a in part_arrays.items():
                    arrays[f"p{i}.{name}"] = a
                if part.jaw is not None:
                    arrays[f"jaw{i}"] = np.asarray(part.jaw, dtype=np.float64).reshape(-1)
                if part.quat is not None:
                    arrays[f"quat{i}"] = np.asarray(part.quat, dtype=np.float64)
                entry = {"arm": str(part.arm), "subtask": None if part.subtask is None else int(part.subtask),
                         "kind": kind, "jaw": part.jaw is not None, "meta": part_meta}
                if part.quat is not None:
                    entry["quat"] = True
                if part.info is not None:
                    entry["info"] = dict(part.info)
                entries.append(entry)
        meta = {"task": self.task, "robot": self.robot, "rate": self.rate, "method": self.method,
                "arms": list(self.arms), "subtasks": list(self.subtasks), "still_arms": list(self.still_arms),
                "parts": entries}
        if self.anchors is not None:
            meta["anchors"] = self.anchors
        return save_model(path, self.model_kind, arrays, json_ready(meta, nonfinite="raise", where="TaskModel"))

    @classmethod
    def load(cls, path: str | Path) -> "TaskModel":
        arrays, meta, _ = load_model(path, cls.model_kind)
        return cls._from_saved(arrays, meta, path)

    @classmethod
    def _from_saved(cls, arrays: dict[str, np.ndarray], meta: dict[str, Any], path) -> "TaskModel":
        from lapsim.learn.base import _estimator_class

        what = f"{path}: task_model"
        entries = meta.get("parts")
        if not isinstance(entries, list) or not entries:
            raise LapsimError(f"{what}: field 'parts' must be a non-empty list")
        if len(entries) > _MAX_PARTS:
            raise LapsimError(f"{what}: field 'parts' lists {len(entries)} parts, over the {_MAX_PARTS} limit")
        for key, kinds in (("task", str), ("robot", str), ("method", str)):
            if meta.get(key) is not None and not isinstance(meta.get(key), kinds):
                raise LapsimError(f"{what}: field {key!r} must be a string, got {meta.get(key)!r}")
        rate = meta.get("rate")
        if rate is not None and (isinstance(rate, bool) or not isinstance(rate, (int, float)) or not rate > 0
                                 or not np.isfinite(rate)):
            raise LapsimError(f"{what}: field 'rate' must be a positive number or null, got {rate!r}")
        for key in ("arms", "subtasks", "still_arms"):
            v = meta.get(key, [])
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise LapsimError(f"{what}: field {key!r} must be a list of names")
        used = set()
        parts = []
        for i, e in enumerate(entries):
            where = f"{what}: field 'parts' entry {i}"
            if not isinstance(e, dict):
                raise LapsimError(f"{where} must be a mapping")
            arm, subtask, kind, part_meta = e.get("arm"), e.get("subtask"), e.get("kind"), e.get("meta")
            if not isinstance(arm, str) or not arm:
                raise LapsimError(f"{where}: 'arm' must be an arm name, got {arm!r}")
            if subtask is not None and (isinstance(subtask, bool) or not isinstance(subtask, int) or subtask < 0):
                raise LapsimError(f"{where}: 'subtask' must be a subtask index >= 0 or null, got {subtask!r}")
            if kind not in PART_KINDS:
                raise LapsimError(f"{where}: 'kind' is {kind!r}; a part is one of {', '.join(PART_KINDS)}")
            if not isinstance(part_meta, dict):
                raise LapsimError(f"{where}: 'meta' must be a mapping")
            if not isinstance(e.get("jaw", False), bool):
                raise LapsimError(f"{where}: 'jaw' must be true or false")
            prefix = f"p{i}."
            own = {k[len(prefix):]: a for k, a in arrays.items() if k.startswith(prefix)}
            used.update(prefix + k for k in own)
            label = f"{path}: part {i} (arm {arm}" + ("" if subtask is None else f", subtask {subtask}") + ")"
            model = _estimator_class(kind, path)._from_saved(own, part_meta, label)
            jaw = None
            if e.get("jaw"):
                jaw = arrays.get(f"jaw{i}")
                used.add(f"jaw{i}")
                if jaw is None:
                    raise LapsimError(f"{what}: field 'jaw{i}' is missing (part {i} says it has a jaw profile)")
                if jaw.ndim != 1 or jaw.size < 1 or jaw.dtype.kind not in "iuf" or not np.all(np.isfinite(jaw)):
                    raise LapsimError(f"{what}: field 'jaw{i}' must be a 1-D array of finite jaw angles")
                jaw = jaw.astype(np.float64)
            if any((p.arm, p.subtask) == (arm, subtask) for p in parts):
                raise LapsimError(f"{where}: a second part for arm {arm!r}, subtask {subtask!r}")
            quat, info = _part_extras(arrays, e, i, where, what, kind, model, used)
            parts.append(TaskPart(model=model, arm=arm, subtask=subtask, jaw=jaw, quat=quat, info=info))
        unused = sorted(set(arrays) - used)
        if unused:
            raise LapsimError(f"{what}: field {unused[0]!r} belongs to no part listed in field 'parts'")
        moving = sorted({p.arm for p in parts} & set(meta.get("still_arms", [])))
        if moving:
            raise LapsimError(f"{what}: field 'still_arms' names arm {moving[0]!r}, which has a part")
        anchors = _check_anchors(meta.get("anchors"), what, meta.get("subtasks", []))
        out = cls(parts, task=meta.get("task"), robot=meta.get("robot"), rate=rate, method=meta.get("method"),
                  arms=meta.get("arms", []), subtasks=meta.get("subtasks", []), still_arms=meta.get("still_arms", []),
                  anchors=anchors)
        out.meta_ = meta
        return out


def _part_extras(arrays, e: dict, i: int, where: str, what: str, kind: str, model, used: set):
    """A part's orientation profile ``quat{i}`` and its ``info``, checked (a TP-GMM part needs both)."""
    quat = None
    if not isinstance(e.get("quat", False), bool):
        raise LapsimError(f"{where}: 'quat' must be true or false")
    if e.get("quat"):
        quat = arrays.get(f"quat{i}")
        used.add(f"quat{i}")
        if quat is None:
            raise LapsimError(f"{what}: field 'quat{i}' is missing (part {i} says it has an orientation profile)")
        P = getattr(model, "n_frames_", None)
        if quat.ndim != 3 or quat.shape[0] < 2 or quat.shape[2] != 4 or (P is not None and quat.shape[1] != P) \
                or quat.dtype.kind != "f" or not np.all(np.isfinite(quat)) \
                or np.any(np.abs(np.linalg.norm(quat, axis=-1) - 1.0) > 1e-6):
            raise LapsimError(f"{what}: field 'quat{i}' must be (n, {P}, 4) finite unit quaternions")
        quat = quat.astype(np.float64)
    info = e.get("info")
    if info is not None and not isinstance(info, dict):
        raise LapsimError(f"{where}: 'info' must be a mapping")
    if kind == "tpgmm":
        if quat is None or info is None:
            raise LapsimError(f"{where}: a tpgmm part needs its orientation profile ('quat') and its 'info'")
        frame, dur = info.get("frame"), info.get("duration_s")
        if frame is not None and (not isinstance(frame, str) or not frame):
            raise LapsimError(f"{where}: 'info.frame' must be an object frame name or null, got {frame!r}")
        if isinstance(dur, bool) or not isinstance(dur, (int, float)) or not np.isfinite(dur) or dur <= 0:
            raise LapsimError(f"{where}: 'info.duration_s' must be a positive number of seconds, got {dur!r}")
        if model.n_frames_ != 1 + (frame is not None):
            raise LapsimError(f"{where}: the TP-GMM has {model.n_frames_} frames; a part with object frame "
                              f"{frame!r} has {1 + (frame is not None)} (the start frame and the object's)")
    return quat, info


def _finite(v, n: int | None = None) -> bool:
    if n is not None:
        return isinstance(v, list) and len(v) == n and all(_finite(x) for x in v)
    return not isinstance(v, bool) and isinstance(v, (int, float)) and bool(np.isfinite(v))


def _check_anchors(anchors, what: str, subtasks) -> dict | None:
    """The bundle's ``anchors`` field checked (see :attr:`TaskModel.anchors`), or None when absent."""
    if anchors is None:
        return None
    where = f"{what}: field 'anchors'"
    if not isinstance(anchors, dict) or not isinstance(anchors.get("phases"), list) \
            or not isinstance(anchors.get("parts"), list):
        raise LapsimError(f"{where} must be a mapping with lists 'phases' and 'parts'")
    phases = anchors["phases"]
    if len(phases) != len(subtasks) or not all(_finite(p, 2) and 0.0 <= p[0] <= p[1] <= 1.0 for p in phases):
        raise LapsimError(f"{where}: 'phases' must hold one [start, end] in [0, 1] per subtask ({len(subtasks)})")
    if len(anchors["parts"]) > _MAX_PARTS:
        raise LapsimError(f"{where}: 'parts' lists {len(anchors['parts'])} entries, over the {_MAX_PARTS} limit")
    seen = set()
    for i, e in enumerate(anchors["parts"]):
        at = f"{where} 'parts' entry {i}"
        if not isinstance(e, dict) or not isinstance(e.get("arm"), str) or isinstance(e.get("subtask"), bool) \
                or not isinstance(e.get("subtask"), int) or not 0 <= e["subtask"] < len(subtasks):
            raise LapsimError(f"{at}: needs an 'arm' name and a 'subtask' index below {len(subtasks)}")
        if (e["arm"], e["subtask"]) in seen:
            raise LapsimError(f"{at}: a second entry for arm {e['arm']!r}, subtask {e['subtask']}")
        seen.add((e["arm"], e["subtask"]))
        frame = e.get("frame")
        if frame is not None and (not isinstance(frame, str) or not frame):
            raise LapsimError(f"{at}: 'frame' must be an object frame name or null, got {frame!r}")
        if frame is not None and not (_finite(e.get("obj_pos"), 3) and _finite(e.get("obj_quat"), 4)
                                      and abs(float(np.linalg.norm(e["obj_quat"])) - 1.0) < 1e-6):
            raise LapsimError(f"{at}: 'obj_pos' must be 3 finite numbers and 'obj_quat' a unit quaternion")
        if not _finite(e.get("duration_s")) or e["duration_s"] < 0 or not _finite(e.get("path_mm")):
            raise LapsimError(f"{at}: 'duration_s' and 'path_mm' must be finite numbers >= 0")
        if not isinstance(e.get("expects", []), list) or not all(isinstance(x, str) for x in e.get("expects", [])):
            raise LapsimError(f"{at}: 'expects' must be a list of event kinds")
        if e.get("held_offset") is not None and not _finite(e.get("held_offset"), 3):
            raise LapsimError(f"{at}: 'held_offset' must be 3 finite numbers")
        jaw = e.get("jaw")
        if jaw is not None and not (isinstance(jaw, list) and 2 <= len(jaw) <= 100_000 and _finite(jaw, len(jaw))):
            raise LapsimError(f"{at}: 'jaw' must be a list of at least 2 finite jaw angles (rad)")
    return anchors
