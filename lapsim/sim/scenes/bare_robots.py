"""The two robots alone, each in its own scene.xml (no tissue, no props)."""

from __future__ import annotations

from lapsim.sim.scenespec import SceneSpec


def build_laptrainer(left_tool: str = "grasper", right_tool: str = "scissors") -> SceneSpec:
    from lapsim.sim.laptrainer import ARMS, laptrainer_spec

    spec = laptrainer_spec(left_tool=left_tool, right_tool=right_tool)
    return SceneSpec(name="laptrainer", robot="laptrainer", arms=tuple(ARMS), spec=spec,
                     description=f"robotic laparoscopic trainer ({left_tool} left, {right_tool} right)")


def build_davinci() -> SceneSpec:
    from lapsim.sim.davinci import ARMS, davinci_spec

    return SceneSpec(name="davinci", robot="davinci", arms=tuple(ARMS), spec=davinci_spec(),
                     description="two da Vinci-like patient-side manipulators")
