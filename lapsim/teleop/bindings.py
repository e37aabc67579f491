"""Keyboard bindings of ``lapsim teleop``: which key does what, and the bindings file (``--bindings FILE``).

The file is JSON::

    {
      "keys": {"move_right": ["D", "RIGHT"], "roll_left": ["Q"], "save": ["F12"]},
      "move_step_mm": 6,
      "turn_step_deg": 5,
      "jaw_step": 0.25
    }

- ``keys`` (optional): action -> list of key names. An action named there gets exactly those keys; the
  other actions keep their default keys, except a key the file gives to another action (it moves there).
  An empty list unbinds the action. Actions (the camera frame: x to the right of the image, y up, z out of
  the screen toward the viewer):

  - ``move_right``/``move_left``, ``move_up``/``move_down``, ``move_in``/``move_out``: the hand (and, scaled,
    the tool tip) by ``move_step_mm`` per press along x, y and into/out of the screen;
  - ``pitch_up``/``pitch_down`` (about x), ``yaw_left``/``yaw_right`` (about y), ``roll_left``/``roll_right``
    (about the view axis z; left is counter-clockwise as seen): the da Vinci's wrist, ``turn_step_deg`` per
    press (the trainer's 4-joint instruments have no wrist: their orientation follows the port);
  - ``jaw_open``/``jaw_close``: the jaw by ``jaw_step`` of its range; ``clutch``: toggles the clutch;
  - ``switch_arm``, ``scale_up``, ``scale_down``, ``start``, ``discard``, ``save``, ``quit``: the session's.

- Key names are GLFW's without ``GLFW_KEY_``: ``A``..``Z``, ``0``..``9``, ``F1``..``F25``, ``KP_0``..``KP_9``,
  ``KP_DECIMAL``, ``KP_DIVIDE``, ``KP_MULTIPLY``, ``KP_SUBTRACT``, ``KP_ADD``, ``KP_ENTER``, ``KP_EQUAL``,
  ``LEFT``, ``RIGHT``, ``UP``, ``DOWN``, ``PAGE_UP``, ``PAGE_DOWN``, ``HOME``, ``END``, ``INSERT``,
  ``DELETE``, ``SPACE``, ``MINUS``, ``EQUAL``, ``COMMA``, ``PERIOD``, ``SLASH``, ``SEMICOLON``,
  ``APOSTROPHE``, ``LEFT_BRACKET``, ``RIGHT_BRACKET``, ``BACKSLASH``, ``GRAVE_ACCENT``, ``TAB``,
  ``BACKSPACE``, ``ENTER``. The viewer reports presses only (no releases), so every binding acts per
  press. MuJoCo's viewer also reacts to most letters, ``[``/``]`` and the F1-F6 keys on its own picture
  (wireframe, camera cycling, help); the defaults avoid them (the session itself only reads what the
  bindings say).
- Unknown fields, actions or key names are refused with one message naming the file and the field.

The bindings a run was recorded with are stored in its input log, so ``--replay-input`` decodes the same
key codes the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lapsim.errors import LapsimError

__all__ = ["ACTIONS", "DEFAULT_KEYS", "KEY_CODES", "Bindings", "default_bindings", "load_bindings"]

_NAMED = {"SPACE": 32, "APOSTROPHE": 39, "COMMA": 44, "MINUS": 45, "PERIOD": 46, "SLASH": 47, "SEMICOLON": 59,
          "EQUAL": 61, "LEFT_BRACKET": 91, "BACKSLASH": 92, "RIGHT_BRACKET": 93, "GRAVE_ACCENT": 96,
          "ENTER": 257, "TAB": 258, "BACKSPACE": 259, "INSERT": 260, "DELETE": 261, "RIGHT": 262, "LEFT": 263,
          "DOWN": 264, "UP": 265, "PAGE_UP": 266, "PAGE_DOWN": 267, "HOME": 268, "END": 269,
          "KP_DECIMAL": 330, "KP_DIVIDE": 331, "KP_MULTIPLY": 332, "KP_SUBTRACT": 333, "KP_ADD": 334,
          "KP_ENTER": 335, "KP_EQUAL": 336}
#: GLFW key codes by name (what the viewer's key callback passes)
KEY_CODES: dict[str, int] = {**{chr(c): c for c in range(ord("A"), ord("Z") + 1)},
                             **{str(d): 48 + d for d in range(10)},
                             **{f"F{n}": 289 + n for n in range(1, 26)},
                             **{f"KP_{d}": 320 + d for d in range(10)}, **_NAMED}
KEY_NAMES = {v: k for k, v in KEY_CODES.items()}

#: motion actions: (translation direction, rotation axis) in the camera frame
MOTION = {"move_right": ((1, 0, 0), None), "move_left": ((-1, 0, 0), None), "move_up": ((0, 1, 0), None),
          "move_down": ((0, -1, 0), None), "move_in": ((0, 0, -1), None), "move_out": ((0, 0, 1), None),
          "pitch_up": (None, (1, 0, 0)), "pitch_down": (None, (-1, 0, 0)), "yaw_left": (None, (0, 1, 0)),
          "yaw_right": (None, (0, -1, 0)), "roll_left": (None, (0, 0, 1)), "roll_right": (None, (0, 0, -1))}
JAW = {"jaw_open": 1, "jaw_close": -1}
SESSION = ("start", "discard", "save", "switch_arm", "scale_up", "scale_down", "quit")
ACTIONS = (*MOTION, *JAW, "clutch", *SESSION)

DEFAULT_KEYS: dict[str, tuple[str, ...]] = {
    "move_right": ("KP_6", "RIGHT"), "move_left": ("KP_4", "LEFT"), "move_up": ("KP_8", "UP"),
    "move_down": ("KP_2", "DOWN"), "move_in": ("KP_9", "PAGE_UP"), "move_out": ("KP_3", "PAGE_DOWN"),
    "pitch_up": ("KP_ENTER",), "pitch_down": ("KP_DECIMAL",), "yaw_left": ("MINUS",), "yaw_right": ("EQUAL",),
    "roll_left": ("KP_DIVIDE",), "roll_right": ("KP_MULTIPLY",),
    "jaw_open": ("KP_7", "HOME"), "jaw_close": ("KP_1", "END"), "clutch": ("KP_5", "INSERT"),
    "switch_arm": ("KP_0",), "scale_up": ("KP_ADD",), "scale_down": ("KP_SUBTRACT",),
    "start": ("F9",), "discard": ("F10",), "save": ("F12",), "quit": ("F11",),
}
DEFAULT_STEPS = {"move_step_mm": 6.0, "turn_step_deg": 5.0, "jaw_step": 0.25}
_STEP_RANGE = {"move_step_mm": (0.1, 50.0), "turn_step_deg": (0.1, 45.0), "jaw_step": (0.01, 1.0)}
FIELDS = ("keys", *DEFAULT_STEPS)


@dataclass(frozen=True)
class Bindings:
    """Resolved bindings: ``keys`` action -> key names; the steps per press."""

    keys: dict
    move_step_mm: float = DEFAULT_STEPS["move_step_mm"]
    turn_step_deg: float = DEFAULT_STEPS["turn_step_deg"]
    jaw_step: float = DEFAULT_STEPS["jaw_step"]

    def action_of(self) -> dict[int, str]:
        """Key code -> action."""
        return {KEY_CODES[k]: a for a, names in self.keys.items() for k in names}

    def codes(self) -> frozenset:
        return frozenset(self.action_of())

    def twist_of(self, action: str) -> np.ndarray:
        """The hand's motion of one press of a motion action: (dx, dy, dz, rx, ry, rz), m and rad."""
        move, turn = MOTION[action]
        out = np.zeros(6)
        if move is not None:
            out[:3] = np.asarray(move, dtype=float) * self.move_step_mm * 1e-3
        else:
            out[3:] = np.asarray(turn, dtype=float) * math.radians(self.turn_step_deg)
        return out

    def to_json(self) -> dict:
        return {"keys": {a: list(self.keys[a]) for a in ACTIONS}, "move_step_mm": self.move_step_mm,
                "turn_step_deg": self.turn_step_deg, "jaw_step": self.jaw_step}

    def help_rows(self) -> tuple[tuple[str, str], ...]:
        """One line per group of actions, for the overlay and --help."""
        def k(a):
            return "/".join(self.keys[a]) or "-"

        return (("move", f"{k('move_left')} {k('move_right')}: x   {k('move_up')} {k('move_down')}: y   "
                         f"{k('move_in')} {k('move_out')}: in/out"),
                ("wrist", f"pitch {k('pitch_up')} {k('pitch_down')}   yaw {k('yaw_left')} {k('yaw_right')}   "
                          f"roll {k('roll_left')} {k('roll_right')}"),
                ("jaw", f"{k('jaw_open')} open   {k('jaw_close')} close"),
                ("clutch", f"{k('clutch')} toggles"),
                ("arm", f"{k('switch_arm')} switches the active arm"),
                ("scale", f"{k('scale_up')} / {k('scale_down')} (motion scaling)"),
                ("run", f"{k('start')} start   {k('discard')} discard   {k('save')} save   {k('quit')} quit"))


def default_bindings() -> Bindings:
    return Bindings(keys={a: tuple(v) for a, v in DEFAULT_KEYS.items()})


def bindings_from(obj, where: str) -> Bindings:
    """Bindings from a parsed file (or a stored input log's ``bindings``); ``where`` names it in errors."""
    if not isinstance(obj, dict):
        raise LapsimError(f"{where}: must be a JSON object with the fields {', '.join(FIELDS)}")
    unknown = sorted(set(obj) - set(FIELDS))
    if unknown:
        raise LapsimError(f"{where}: unknown field {unknown[0]!r} (fields: {', '.join(FIELDS)})")
    steps = dict(DEFAULT_STEPS)
    for name, (lo, hi) in _STEP_RANGE.items():
        if name in obj:
            v = obj[name]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
                raise LapsimError(f"{where}: field {name!r} must be a number in [{lo:g}, {hi:g}], got {v!r}")
            steps[name] = float(v)
    given = obj.get("keys", {})
    if not isinstance(given, dict):
        raise LapsimError(f"{where}: field 'keys' must be an object: action -> list of key names")
    keys = {a: list(v) for a, v in DEFAULT_KEYS.items()}
    taken: dict[str, str] = {}
    for action, names in given.items():
        field = f"keys.{action}"
        if action not in ACTIONS:
            raise LapsimError(f"{where}: field {field!r}: unknown action {action!r} (actions: {', '.join(ACTIONS)})")
        if not isinstance(names, list):
            raise LapsimError(f"{where}: field {field!r} must be a list of key names, got {names!r}")
        for i, name in enumerate(names):
            if not isinstance(name, str) or name.upper() not in KEY_CODES:
                raise LapsimError(f"{where}: field '{field}[{i}]': unknown key name {name!r} (GLFW's names: A..Z, "
                                  f"0..9, F1..F25, KP_0..KP_9, LEFT, PAGE_UP, ...; see lapsim.teleop.bindings)")
            name = name.upper()
            if name in taken and taken[name] != action:
                raise LapsimError(f"{where}: field '{field}[{i}]': key {name} is bound to {taken[name]!r} too")
            taken[name] = action
        keys[action] = [n.upper() for n in names]
    for action in keys:  # a key the file gives to another action leaves its default one
        if action not in given:
            keys[action] = [n for n in keys[action] if n not in taken]
    return Bindings(keys={a: tuple(dict.fromkeys(keys[a])) for a in ACTIONS}, **steps)


def load_bindings(path) -> Bindings:
    """Read and check a bindings file (JSON, see the module docstring)."""
    from lapsim.io import load_json

    p = Path(path)
    return bindings_from(load_json(p, expect=dict), str(p))
