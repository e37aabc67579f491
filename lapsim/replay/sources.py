"""Where a plan's models come from: model files read into estimators (:func:`load_models`), and the task a
replay runs on (:func:`resolve_task`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from lapsim.errors import LapsimError

__all__ = ["LoadedModel", "load_models", "resolve_task", "unwrap"]


@dataclass
class LoadedModel:
    """A model file read by :func:`load_models`: its path, kind, the estimator and the header's meta."""

    path: str
    kind: str
    model: Any
    meta: dict


_TRAJECTORY_KINDS = ("gmr", "keypoints", "curve_average")


def load_models(paths: Iterable[str | Path]) -> list[LoadedModel]:
    """Read model files (GMR, key points, curve averages) with :func:`lapsim.learn.load`. Another schema
    version, another kind, a damaged file: a LapsimError naming the file and the field."""
    from lapsim.learn import load
    from lapsim.learn._persist import check_model_robot

    out = []
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise LapsimError(f"{p}: no such model file")
        model = load(p)
        check_model_robot(model, p, known_robots())
        kind = type(model).model_kind
        if kind not in _TRAJECTORY_KINDS:
            raise LapsimError(f"{p}: field 'kind' is {kind!r}; replay plays trajectory models "
                              f"({', '.join(_TRAJECTORY_KINDS)})")
        out.append(LoadedModel(str(p), kind, model, dict(model.meta_)))
    if not out:
        raise LapsimError("replay: no model file given")
    return out


def known_robots() -> dict:
    """name -> (arms, joints) of every robot lapsim simulates (what a model's joint names must name)."""
    from lapsim.sim.robots import ROBOTS

    return {name: (r.arms, r.joints) for name, r in ROBOTS.items()}


def unwrap(item) -> tuple[Any, dict | None, str]:
    """A model, a :class:`LoadedModel`'s too: (the estimator, its file's meta or None, where it came from)."""
    if isinstance(item, LoadedModel):
        return item.model, item.meta, item.path
    return item, None, type(item).__name__


def resolve_task(name_or_task: Any):
    """A task from a task object, a task name (``tissue_division``) or a scene name
    (``laptrainer_tissue_division``)."""
    from lapsim.tasks import get_task, task_names

    if not isinstance(name_or_task, str):
        if hasattr(name_or_task, "success") and hasattr(name_or_task, "make_scene"):
            return name_or_task
        raise LapsimError(f"replay: expected a task or a task/scene name, got {type(name_or_task).__name__}")
    if name_or_task in task_names():
        return get_task(name_or_task)
    for n in task_names():
        t = get_task(n)
        if t.scene_name == name_or_task:
            return t
    scenes = [get_task(n).scene_name for n in task_names()]
    raise LapsimError(f"unknown scene {name_or_task!r} for replay; task scenes: {', '.join(scenes)} "
                      f"(or the task names {', '.join(task_names())})")
