"""The two-arm da Vinci-like robot: where its MJCF lives and the names it exposes.

``models/davinci/scene.xml`` includes ``models/davinci/davinci.xml`` (two patient-side manipulators
``psm1`` and ``psm2`` with dVRK kinematics, see ``models/davinci/README.md``) and adds the floor, the
task platform, lights, the ``endoscope`` camera and the ``task`` site.

Naming contract: joints and actuators are ``{arm}/{joint}`` for ``arm`` in :data:`ARMS` and ``joint`` in
:data:`JOINTS`; sites ``{arm}/rcm``, ``{arm}/shaft``, ``{arm}/tip``, ``{arm}/grasp``; bodies
``{arm}/tool`` (fixed jaw / tool head) and ``{arm}/jaw`` (moving jaw).
"""

from __future__ import annotations

from pathlib import Path

import mujoco

from lapsim.errors import LapsimError
from lapsim.sim.models import models_dir  # noqa: F401  (re-exported)
from lapsim.sim.robots import ROBOTS, TASK_SITE

ARMS: tuple[str, ...] = ROBOTS["davinci"].arms  # the robot table, lapsim.sim.robots
JOINTS: tuple[str, ...] = ROBOTS["davinci"].joints
SITES: tuple[str, ...] = ROBOTS["davinci"].sites
BODIES: tuple[str, ...] = ROBOTS["davinci"].bodies
CAMERA = "endoscope"
TASK_FRAME = TASK_SITE
NEUTRAL_KEY = "neutral"

#: Neutral joint vector of one arm, in :data:`JOINTS` order (outer joints centred, mid insertion,
#: wrist straight, jaw closed); the ``neutral`` keyframe of davinci.xml holds it for both arms.
NEUTRAL_Q: tuple[float, ...] = (0.0, 0.0, 0.12, 0.0, 0.0, 0.0, 0.0)


def scene_path() -> Path:
    """Path of the bare da Vinci scene (``davinci/scene.xml`` under :func:`models_dir`)."""
    return models_dir() / "davinci" / "scene.xml"


def davinci_spec() -> mujoco.MjSpec:
    """The bare da Vinci scene as an uncompiled :class:`mujoco.MjSpec` (task scenes add props to it)."""
    path = scene_path()
    if not path.is_file():
        raise LapsimError(
            f"da Vinci model not found: {path} (set LAPSIM_MODELS to the folder that holds davinci/scene.xml)"
        )
    try:
        return mujoco.MjSpec.from_file(str(path))
    except Exception as exc:  # MuJoCo raises ValueError with the file and line of the parse error
        raise LapsimError(f"cannot load the da Vinci model {path}: {exc}") from exc


def joint_name(arm: str, joint: str) -> str:
    """``{arm}/{joint}`` after checking both against :data:`ARMS` and :data:`JOINTS`."""
    if arm not in ARMS:
        raise LapsimError(f"unknown da Vinci arm {arm!r}; valid arms: {', '.join(ARMS)}")
    if joint not in JOINTS:
        raise LapsimError(f"unknown da Vinci joint {joint!r}; valid joints: {', '.join(JOINTS)}")
    return f"{arm}/{joint}"
