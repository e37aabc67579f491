"""The registry of scenes: name -> builder. Builders are imported only when their scene is loaded."""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Callable

from lapsim.errors import LapsimError
from lapsim.sim.scenespec import SceneSpec


@dataclass(frozen=True)
class SceneEntry:
    name: str
    robot: str
    module: str
    builder: str
    description: str
    task_scene: bool

    def load_builder(self) -> Callable[..., SceneSpec]:
        return getattr(importlib.import_module(self.module), self.builder)


_ENTRIES = [
    SceneEntry("laptrainer", "laptrainer", "lapsim.sim.scenes.bare_robots", "build_laptrainer",
               "the 10-DOF robotic laparoscopic trainer in its box trainer, no tissue", False),
    SceneEntry("davinci", "davinci", "lapsim.sim.scenes.bare_robots", "build_davinci",
               "the two-arm da Vinci-like robot (two PSMs) over its task platform, no props", False),
    SceneEntry("laptrainer_tissue_division", "laptrainer", "lapsim.sim.scenes.laptrainer_tasks",
               "build_tissue_division", "cystic duct between gallbladder and a fixed base; grasper + scissors", True),
    SceneEntry("laptrainer_clip_deployment", "laptrainer", "lapsim.sim.scenes.laptrainer_tasks",
               "build_clip_deployment", "gallbladder membrane and cystic duct; grasper + clip applier", True),
    SceneEntry("davinci_pin_transfer", "davinci", "lapsim.sim.scenes.davinci_tasks", "build_pin_transfer",
               "training pod with three pins and four cardinal targets N/E/S/W", True),
    SceneEntry("davinci_running_suture", "davinci", "lapsim.sim.scenes.davinci_tasks", "build_running_suture",
               "suture pad with three entry/exit pairs, a needle and a thread", True),
    SceneEntry("davinci_running_suture_tissue", "davinci", "lapsim.sim.scenes.davinci_tasks",
               "build_running_suture_tissue",
               "physical suture: foam pad with an incision, needle puncture, thread through the stitches", True),
]
REGISTRY: dict[str, SceneEntry] = {e.name: e for e in _ENTRIES}


def scene_names(task_scenes_only: bool = False) -> list[str]:
    """The names of every scene lapsim can load, in a stable order."""
    return [e.name for e in _ENTRIES if e.task_scene or not task_scenes_only]


def entry(name: str) -> SceneEntry:
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        raise LapsimError(f"unknown scene {name!r}; valid scenes: {', '.join(scene_names())}") from None


def build(name: str, **options) -> SceneSpec:
    """Compose the named scene's MjSpec (not compiled yet)."""
    e = entry(name)
    try:
        return e.load_builder()(**options)
    except TypeError as exc:
        if "unexpected keyword" in str(exc):
            raise LapsimError(f"scene {name!r}: {exc}") from None
        raise
