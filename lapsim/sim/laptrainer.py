"""The 10-DOF robotic laparoscopic trainer (models/laptrainer/) as an MjSpec, with interchangeable tool tips.

The static model lives in ``models/laptrainer/scene.xml`` (which includes ``laptrainer.xml``); it opens in
MuJoCo's viewer on its own with a grasper on the left and scissors on the right. :func:`laptrainer_spec`
loads that scene as an :class:`mujoco.MjSpec` and installs the requested tool tip on each arm: it removes
the geoms of the bodies ``{arm}/tool`` (fixed jaw) and ``{arm}/jaw`` (moving jaw) and adds those of the
bodies ``tool`` and ``jaw`` of ``models/laptrainer/tools/{tool}.xml``. A tool file gives each geom's shape,
pose and colour; its contact properties come from the class of the same name in ``laptrainer.xml``
(``jaw``: collides with the world, props and tissue; ``jaw_visual``: looks only). Bodies, joints, sites and
actuators never change, so every tool has the same kinematics and names.

Naming (shared with the da Vinci model): joints and actuators ``{arm}/{joint}`` for ``arm`` in
:data:`ARMS` and ``joint`` in :data:`JOINTS`; sites ``{arm}/rcm`` (the trocar fulcrum, world-fixed),
``{arm}/shaft`` (on the shaft axis, z toward the tip), ``{arm}/tip`` and ``{arm}/grasp``; bodies
``{arm}/tool`` and ``{arm}/jaw``; cameras ``endoscope`` (the laparoscope, fovy 70 degrees, with the light
``endoscope_light`` on its lens) and ``overview``; task frame site ``task``. The installed tool of
each arm is recorded in the model text field ``{arm}/tool`` (see :func:`installed_tools`).

The models folder is ``<repository>/models``; the environment variable ``LAPSIM_MODELS`` overrides it.
"""

from __future__ import annotations

import os
from pathlib import Path

import mujoco

from lapsim.errors import LapsimError
from lapsim.sim.models import models_dir  # noqa: F401  (re-exported)
from lapsim.sim.robots import ROBOTS

TOOLS: tuple[str, ...] = ("grasper", "scissors", "clip_applier")
ARMS: tuple[str, ...] = ROBOTS["laptrainer"].arms  # the robot table, lapsim.sim.robots
JOINTS: tuple[str, ...] = ROBOTS["laptrainer"].joints

#: The classes a tool file's geoms may use; same names in laptrainer.xml carry the contact properties.
TOOL_GEOM_CLASSES: tuple[str, ...] = ("jaw", "jaw_visual")

# Geom fields a tool file decides (the rest comes from the class in laptrainer.xml).
_SHAPE_FIELDS = ("type", "size", "pos", "quat", "fromto", "rgba")
_ALT_FIELDS = ("euler", "axisangle", "xyaxes", "zaxis")


def scene_path() -> Path:
    """Path of ``laptrainer/scene.xml`` in :func:`models_dir`."""
    return models_dir() / "laptrainer" / "scene.xml"


def tool_path(tool: str) -> Path:
    """Path of the tool-tip file of ``tool`` (one of :data:`TOOLS`)."""
    _check_tool(tool, "tool")
    return models_dir() / "laptrainer" / "tools" / f"{tool}.xml"


def _check_tool(tool: object, what: str) -> None:
    if tool not in TOOLS:
        raise LapsimError(f"laptrainer: unknown {what} {tool!r}; valid tools: {', '.join(TOOLS)}")


def _load_spec(path: Path) -> mujoco.MjSpec:
    if not path.is_file():
        override = os.environ.get("LAPSIM_MODELS")
        hint = f" (LAPSIM_MODELS={override})" if override else \
            " (set LAPSIM_MODELS to the folder that holds laptrainer/)"
        raise LapsimError(f"{path}: model file not found{hint}")
    try:
        return mujoco.MjSpec.from_file(str(path))
    except Exception as err:  # MuJoCo reports XML errors as ValueError with the line number
        message = " ".join(str(err).split())
        raise LapsimError(f"{path}: cannot parse the MJCF model: {message}") from None


def _tool_body(tool_spec: mujoco.MjSpec, name: str, path: Path) -> mujoco.MjsBody:
    body = tool_spec.body(name)
    if body is None:
        raise LapsimError(f"{path}: a tool file needs a body named {name!r} (bodies 'tool' and 'jaw')")
    return body


def _copy_geoms(src_body: mujoco.MjsBody, dst_body: mujoco.MjsBody, spec: mujoco.MjSpec, path: Path) -> int:
    """Add to ``dst_body`` a copy of every geom of ``src_body``; return how many collide."""
    colliding = 0
    for index, src in enumerate(list(src_body.geoms)):
        cls = src.classname.name
        if cls not in TOOL_GEOM_CLASSES:
            label = repr(src.name) if src.name else f"number {index + 1}"
            raise LapsimError(
                f"{path}: geom {label} in body {src_body.name!r} has class {cls!r}; "
                f"tool geoms must use one of the classes {', '.join(TOOL_GEOM_CLASSES)}")
        default = spec.find_default(cls)
        if default is None:
            raise LapsimError(f"{scene_path()}: the robot has no default class {cls!r} for tool geoms")
        dst = dst_body.add_geom(default=default)
        for field in _SHAPE_FIELDS:
            setattr(dst, field, getattr(src, field))
        dst.alt.type = src.alt.type
        for field in _ALT_FIELDS:
            setattr(dst.alt, field, getattr(src.alt, field))
        if cls == "jaw":
            colliding += 1
    return colliding


def install_tool(spec: mujoco.MjSpec, arm: str, tool: str) -> None:
    """Replace the jaw geoms of ``arm`` in a laptrainer ``spec`` with those of ``tool`` (in place)."""
    if arm not in ARMS:
        raise LapsimError(f"laptrainer: unknown arm {arm!r}; valid arms: {', '.join(ARMS)}")
    _check_tool(tool, f"tool for the {arm} arm")
    path = tool_path(tool)
    tool_spec = _load_spec(path)
    if tool_spec.compiler.degree != spec.compiler.degree:
        raise LapsimError(f"{path}: a tool file must use <compiler angle=\"radian\"/> like laptrainer.xml")
    colliding = 0
    for part in ("tool", "jaw"):
        dst_body = spec.body(f"{arm}/{part}")
        if dst_body is None:
            raise LapsimError(f"{scene_path()}: the robot has no body {arm}/{part}")
        for geom in list(dst_body.geoms):
            spec.delete(geom)
        colliding += _copy_geoms(_tool_body(tool_spec, part, path), dst_body, spec, path)
    if colliding == 0:
        raise LapsimError(f"{path}: the tool has no geom of class 'jaw', so it could touch nothing")
    text = spec.text(f"{arm}/tool")
    if text is None:
        text = spec.add_text(name=f"{arm}/tool")
    text.data = tool


def laptrainer_spec(left_tool: str = "grasper", right_tool: str = "scissors") -> mujoco.MjSpec:
    """The trainer scene (models/laptrainer/scene.xml) as an MjSpec with the given tool tip on each arm.

    ``left_tool`` and ``right_tool`` are names from :data:`TOOLS`; anything else raises
    :class:`~lapsim.errors.LapsimError` listing the valid tools. The spec is not compiled: callers add
    props, tissue and equalities, then call ``spec.compile()``.
    """
    _check_tool(left_tool, "left_tool")
    _check_tool(right_tool, "right_tool")
    spec = _load_spec(scene_path())
    for arm, tool in zip(ARMS, (left_tool, right_tool)):
        install_tool(spec, arm, tool)
    return spec


def installed_tools(model: mujoco.MjModel) -> dict[str, str]:
    """Which tool each arm of a compiled laptrainer ``model`` carries, from its ``{arm}/tool`` text fields."""
    tools = {}
    for arm in ARMS:
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXT, f"{arm}/tool")
        if i < 0:
            raise LapsimError(f"laptrainer: the model has no text field {arm}/tool (not a laptrainer model?)")
        start, size = int(model.text_adr[i]), int(model.text_size[i])
        tools[arm] = bytes(model.text_data[start:start + size]).split(b"\0", 1)[0].decode()
    return tools
