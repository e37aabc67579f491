"""The one table of lapsim's robots: their arms, joints, jaw joints and the names of their sites and bodies.

Every robot follows the same naming contract (see :mod:`lapsim.sim.laptrainer` and :mod:`lapsim.sim.davinci`):
joints and actuators ``{arm}/{joint}``; sites ``{arm}/rcm`` (the trocar fulcrum), ``{arm}/shaft`` (on the
shaft axis, z toward the tip), ``{arm}/tip`` and ``{arm}/grasp`` (the jaw-gap centre); bodies ``{arm}/tool``
(fixed jaw / tool head) and ``{arm}/jaw`` (moving jaw); the task frame is the site ``task``.

>>> from lapsim.sim.robots import ROBOTS, JAW_JOINTS
>>> ROBOTS["davinci"].arms
('psm1', 'psm2')
>>> ROBOTS["laptrainer"].jaw_joint, JAW_JOINTS
('handle', ('handle', 'jaw'))
"""

from __future__ import annotations

from dataclasses import dataclass

from lapsim.errors import LapsimError

__all__ = ["Robot", "ROBOTS", "ROBOT_ARMS", "JAW_JOINTS", "TASK_SITE", "robot", "is_jaw_joint"]

#: the site that is the task coordinate frame in every scene
TASK_SITE = "task"


@dataclass(frozen=True)
class Robot:
    """Names of one robot model: ``joints`` (one arm's actuated joints, model order, the jaw last) are the
    same for every arm; the full names are ``{arm}/{joint}``."""

    name: str
    arms: tuple[str, ...]
    joints: tuple[str, ...]
    jaw_joint: str
    sites: tuple[str, ...] = ("rcm", "shaft", "tip", "grasp")
    bodies: tuple[str, ...] = ("tool", "jaw")

    def _arm(self, arm: str) -> str:
        if arm not in self.arms:
            raise LapsimError(f"unknown {self.name} arm {arm!r}; valid arms: {', '.join(self.arms)}")
        return arm

    def joint(self, arm: str, joint: str) -> str:
        """``{arm}/{joint}`` after checking both names."""
        if joint not in self.joints:
            raise LapsimError(f"unknown {self.name} joint {joint!r}; valid joints: {', '.join(self.joints)}")
        return f"{self._arm(arm)}/{joint}"

    def jaw(self, arm: str) -> str:
        """The full name of ``arm``'s jaw joint (``{arm}/handle`` or ``{arm}/jaw``)."""
        return f"{self._arm(arm)}/{self.jaw_joint}"

    def site(self, arm: str, site: str) -> str:
        if site not in self.sites:
            raise LapsimError(f"unknown {self.name} site {site!r}; valid sites: {', '.join(self.sites)}")
        return f"{self._arm(arm)}/{site}"

    def tip_site(self, arm: str) -> str:
        return self.site(arm, "tip")

    def grasp_site(self, arm: str) -> str:
        return self.site(arm, "grasp")

    def tool_body(self, arm: str) -> str:
        return f"{self._arm(arm)}/tool"

    def jaw_body(self, arm: str) -> str:
        return f"{self._arm(arm)}/jaw"


ROBOTS: dict[str, Robot] = {
    "laptrainer": Robot("laptrainer", arms=("left", "right"),
                        joints=("pitch", "yaw", "insertion", "roll", "handle"), jaw_joint="handle"),
    "davinci": Robot("davinci", arms=("psm1", "psm2"),
                     joints=("outer_yaw", "outer_pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw", "jaw"),
                     jaw_joint="jaw"),
}

#: arms of each robot
ROBOT_ARMS: dict[str, tuple[str, ...]] = {name: r.arms for name, r in ROBOTS.items()}

#: the jaw (gripper) joint names of all robots, without the arm prefix
JAW_JOINTS: tuple[str, ...] = tuple(dict.fromkeys(r.jaw_joint for r in ROBOTS.values()))


def robot(name: str) -> Robot:
    """The :class:`Robot` named ``name``; an unknown name gets a message listing the valid ones."""
    if name not in ROBOTS:
        raise LapsimError(f"unknown robot {name!r}; robots: {', '.join(ROBOTS)}")
    return ROBOTS[name]


def is_jaw_joint(name: str) -> bool:
    """Whether ``name`` (``joint`` or ``arm/joint``) is a jaw joint of some robot."""
    return name.rsplit("/", 1)[-1] in JAW_JOINTS
