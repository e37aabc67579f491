"""Input devices of a teleoperation session: one small interface, three devices.

A :class:`Device` is read once per control tick: ``read(dt) -> DeviceState`` (``twist``, ``jaw``,
``clutch``, ``buttons``). It is split in two halves so that a run can be re-driven from its log:

- ``poll()`` takes the raw events the hardware produced since the last call (JSON-ready dicts, in
  order); it is the only part that touches the hardware and the only non-deterministic one;
- a *decoder* (:meth:`Device.decoder`) turns raw events into states: a pure state machine, fed the
  same events at the same ticks it gives the same states.

:class:`DeviceState` fields, all in the device's frame, which the session maps onto the endoscope
camera's (x to the right of the image, y up, z out of the screen toward the viewer):

- ``twist``: the hand's displacement during this tick, (dx, dy, dz, rx, ry, rz) in m and rad;
- ``jaw``: the commanded jaw opening as a fraction of its range, 0 closed .. 1 open;
- ``clutch``: the clutch is held (the tool ignores the hand's motion meanwhile);
- ``buttons``: the session actions asked for in this tick (``start``, ``discard``, ``save``,
  ``switch_arm``, ``scale_up``, ``scale_down``, ``quit``), in order.

Another device (a haptic arm, a master over a socket) is a subclass giving ``poll`` and a decoder.
The keyboard works everywhere (through the viewer's key callback); the gamepad (pygame) and the
3Dconnexion SpaceMouse (pyspacemouse, on hidapi) are the optional extras ``lapsim[teleop]``.
"""

from __future__ import annotations

import queue
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from lapsim.errors import LapsimError
from lapsim.teleop.bindings import JAW, KEY_CODES, MOTION, Bindings, default_bindings

ACTIONS = ("start", "discard", "save", "switch_arm", "scale_up", "scale_down", "quit")

#: GLFW key codes by name (the viewer's key callback passes these; presses and auto-repeats, no releases)
KEY = KEY_CODES
#: one line per default binding, for the overlay and --help (a bindings file gives its own)
KEY_HELP = default_bindings().help_rows()


@dataclass
class DeviceState:
    twist: np.ndarray = field(default_factory=lambda: np.zeros(6))
    jaw: float = 0.0
    clutch: bool = False
    buttons: tuple[str, ...] = ()


class Decoder(ABC):
    """Raw events -> :class:`DeviceState`; deterministic."""

    @abstractmethod
    def feed(self, events: list[dict], dt: float) -> DeviceState:
        """The state after this tick's raw ``events`` (``dt`` s long)."""


class Device(ABC):
    """A live input device: :meth:`poll` the hardware, :meth:`decoder` to interpret it."""

    name = ""

    def __init__(self):
        self._decoder = self.decoder()

    @abstractmethod
    def poll(self) -> list[dict]:
        """The raw events since the last call, JSON-ready, in order."""

    @classmethod
    @abstractmethod
    def decoder(cls) -> Decoder:
        """A fresh decoder of this device's raw events."""

    def read(self, dt: float) -> DeviceState:
        return self._decoder.feed(self.poll(), dt)

    def close(self) -> None:
        pass


# ------------------------------------------------------------------------------------------- keyboard
class KeyboardDecoder(Decoder):
    """Each key press acts once through the :class:`~lapsim.teleop.bindings.Bindings`: a motion press moves
    the hand one step (``move_step_mm``) or turns it one step (``turn_step_deg``); the jaw keys change the
    opening by ``jaw_step``; the clutch key toggles the clutch (the viewer reports presses only)."""

    def __init__(self, bindings: Bindings | None = None):
        self.bindings = bindings or default_bindings()
        self.action_of = self.bindings.action_of()
        self.jaw = 0.0
        self.clutch = False
        self.pending: list[dict] = []

    def feed(self, events: list[dict], dt: float) -> DeviceState:
        """Presses in order; a clutch toggle or an action after a motion press in the same tick waits for
        the next tick, so that every press acts under the clutch state and on the arm it was made with."""
        twist = np.zeros(6)
        buttons = []
        queue_ = self.pending + list(events)
        self.pending = []
        for i, ev in enumerate(queue_):
            act = self.action_of.get(ev.get("key"))
            if act is None:
                continue
            if (act == "clutch" or act in ACTIONS) and np.any(twist):
                self.pending = queue_[i:]
                break
            if act in MOTION:
                twist += self.bindings.twist_of(act)
            elif act in JAW:
                self.jaw = float(np.clip(self.jaw + self.bindings.jaw_step * JAW[act], 0.0, 1.0))
            elif act == "clutch":
                self.clutch = not self.clutch
            else:
                buttons.append(act)
        return DeviceState(twist, self.jaw, self.clutch, tuple(buttons))


class KeyboardDevice(Device):
    """The keyboard of the viewer window: pass :meth:`key_callback` to ``launch_passive``."""

    name = "keyboard"

    def __init__(self, bindings: Bindings | None = None):
        self.bindings = bindings or default_bindings()
        self._codes = self.bindings.codes()
        super().__init__()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()

    def key_callback(self, keycode: int) -> None:  # called on the viewer's thread
        self._queue.put(int(keycode))

    def poll(self) -> list[dict]:
        out = []
        while True:
            try:
                k = self._queue.get_nowait()
            except queue.Empty:
                return out
            if k in self._codes:
                out.append({"key": k})

    def decoder(self) -> Decoder:  # an instance's: its bindings
        return KeyboardDecoder(self.bindings)


# -------------------------------------------------------------------------------------------- gamepad
class AxesDecoder(Decoder):
    """Devices that report axis deflections in [-1, 1] and button levels: the latest snapshot holds until
    the next; the hand moves ``speed`` (m/s) and turns ``turn_rate`` (rad/s) at full deflection, nothing
    inside ``deadzone``. ``mapping(axes) -> 6 deflections`` in the camera frame; the jaw opens while
    ``open_button`` is held and closes while ``close_button`` is; the clutch is held with its button;
    action buttons fire on their press."""

    def __init__(self, mapping, *, clutch_button: int, open_button: int, close_button: int,
                 actions: dict[int, str], speed: float = 0.12, turn_rate: float = 1.5, deadzone: float = 0.1,
                 jaw_rate: float = 2.0):
        self.mapping = mapping
        self.clutch_button, self.open_button, self.close_button = clutch_button, open_button, close_button
        self.actions = dict(actions)
        self.speed, self.turn_rate, self.deadzone, self.jaw_rate = speed, turn_rate, deadzone, jaw_rate
        self.axes: list[float] = []
        self.buttons: list[int] = []
        self.jaw = 0.0

    def _button(self, i: int) -> bool:
        return i < len(self.buttons) and bool(self.buttons[i])

    def feed(self, events: list[dict], dt: float) -> DeviceState:
        pressed = []
        for ev in events:
            new = [int(b) for b in ev.get("buttons", self.buttons)]
            for i, name in self.actions.items():
                if i < len(new) and new[i] and not self._button(i):
                    pressed.append(name)
            self.buttons = new
            self.axes = [float(a) for a in ev.get("axes", self.axes)]
        d = np.asarray(self.mapping(self.axes + [0.0] * 8), dtype=float)
        d = np.where(np.abs(d) > self.deadzone, np.sign(d) * (np.abs(d) - self.deadzone) / (1 - self.deadzone), 0.0)
        twist = np.concatenate([d[:3] * self.speed * dt, d[3:] * self.turn_rate * dt])
        self.jaw = float(np.clip(self.jaw + self.jaw_rate * dt * (self._button(self.open_button)
                                                                  - self._button(self.close_button)), 0.0, 1.0))
        return DeviceState(twist, self.jaw, self._button(self.clutch_button), tuple(pressed))


def _gamepad_axes(a):
    # left stick: x right, y down (-> up is -y); right stick y: push away = into the scene; right stick x: roll
    return [a[0], -a[1], a[4] if len(a) > 4 else 0.0, 0.0, 0.0, -a[3]]


class GamepadDevice(Device):
    """A gamepad through pygame's joystick module (SDL's mapping of an Xbox-style pad): left stick moves
    in the image plane, the right stick's vertical axis in depth and its horizontal axis rolls; the left
    shoulder holds the clutch, B opens and A closes the jaw, Y switches the arm, Start saves and Back
    discards the run (the keyboard's F9 starts one)."""

    name = "gamepad"

    def __init__(self, index: int = 0):
        try:
            import pygame
        except ImportError:
            raise LapsimError("--device gamepad needs pygame (pip install 'lapsim[teleop]')") from None
        pygame.joystick.init()
        if pygame.joystick.get_count() <= index:
            raise LapsimError(f"--device gamepad: no gamepad found (pygame sees {pygame.joystick.get_count()})")
        self._pg = pygame
        self._pad = pygame.joystick.Joystick(index)
        self._pad.init()
        self._last = None
        super().__init__()

    def poll(self) -> list[dict]:
        self._pg.event.pump()
        snap = {"axes": [round(float(self._pad.get_axis(i)), 4) for i in range(self._pad.get_numaxes())],
                "buttons": [int(self._pad.get_button(i)) for i in range(self._pad.get_numbuttons())]}
        if snap == self._last:
            return []
        self._last = snap
        return [snap]

    @classmethod
    def decoder(cls) -> Decoder:
        return AxesDecoder(_gamepad_axes, clutch_button=4, open_button=1, close_button=0,
                           actions={3: "switch_arm", 6: "discard", 7: "save"})

    def close(self) -> None:
        self._pad.quit()


# ----------------------------------------------------------------------------------------- SpaceMouse
def _spacemouse_axes(a):
    # pyspacemouse's HID_Z_UP convention: x right, y forward (into the scene), z up; rotations about them
    return [a[0], a[2], -a[1], a[3], a[5], -a[4]]


class SpaceMouseDevice(Device):
    """A 3Dconnexion SpaceMouse through pyspacemouse (hidapi): the cap's translation moves the tip and
    its rotation turns it; the left button holds the clutch, the right button toggles the jaw."""

    name = "spacemouse"

    def __init__(self):
        try:
            import pyspacemouse
        except ImportError:
            raise LapsimError("--device spacemouse needs pyspacemouse and the hidapi library "
                              "(pip install 'lapsim[teleop]'; Debian: apt-get install libhidapi-dev)") from None
        try:
            self._dev = pyspacemouse.open(axis_convention=pyspacemouse.AxisConvention.HID_Z_UP)
        except Exception as exc:  # the HID layer raises its own kinds
            raise LapsimError(f"--device spacemouse: cannot open a SpaceMouse ({exc})") from None
        if not self._dev:
            raise LapsimError("--device spacemouse: no SpaceMouse found")
        self._last = None
        super().__init__()

    def poll(self) -> list[dict]:
        s = self._dev.read()
        snap = {"axes": [round(float(getattr(s, k)), 4) for k in ("x", "y", "z", "roll", "pitch", "yaw")],
                "buttons": [int(b) for b in s.buttons]}
        if snap == self._last:
            return []
        self._last = snap
        return [snap]

    @classmethod
    def decoder(cls) -> Decoder:
        return _ToggleJaw(AxesDecoder(_spacemouse_axes, clutch_button=0, open_button=-1, close_button=-1,
                                      actions={}), toggle_button=1)

    def close(self) -> None:
        self._dev.close()


class _ToggleJaw(Decoder):
    """A two-button device: one button toggles the jaw between closed and open."""

    def __init__(self, inner: AxesDecoder, toggle_button: int):
        self.inner, self.toggle, self.jaw, self._was = inner, toggle_button, 0.0, False

    def feed(self, events: list[dict], dt: float) -> DeviceState:
        st = self.inner.feed(events, dt)
        now = self.inner._button(self.toggle)
        if now and not self._was:
            self.jaw = 0.0 if self.jaw > 0.5 else 1.0
        self._was = now
        return DeviceState(st.twist, self.jaw, st.clutch, st.buttons)


DEVICES = {"keyboard": KeyboardDevice, "gamepad": GamepadDevice, "spacemouse": SpaceMouseDevice}

MAX_AXES = 32  # axis and button counts a stored snapshot may hold (SDL pads have at most a few dozen)
MAX_BUTTONS = 64


def check_event_data(source: str, data: dict, where: str, bindings: Bindings | None = None) -> None:
    """Refuse raw event data (from a stored input log) that the ``source`` device's ``poll`` never writes:
    keyboard ``{"key": a key code bound in bindings}``; gamepad and SpaceMouse ``{"axes": [...], "buttons": [...]}``
    with finite deflections in [-1, 1] and button levels 0 or 1."""
    if source == "keyboard":
        k = data.get("key")
        codes = (bindings or default_bindings()).codes()
        if set(data) != {"key"} or isinstance(k, bool) or not isinstance(k, int) or k not in codes:
            raise LapsimError(f"{where}.data must be {{\"key\": a bound key code}}, got {str(data)[:80]}")
        return
    if source not in DEVICES:
        raise LapsimError(f"{where}.source {source!r} is not a device ({', '.join(DEVICES)})")
    if not set(data) <= {"axes", "buttons"} or not data:
        raise LapsimError(f"{where}.data must hold 'axes' and/or 'buttons', got keys {sorted(data)[:5]}")
    axes, buttons = data.get("axes", []), data.get("buttons", [])
    if (not isinstance(axes, list) or len(axes) > MAX_AXES
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and -1.0 <= a <= 1.0 for a in axes)):
        raise LapsimError(f"{where}.data.axes must be at most {MAX_AXES} numbers in [-1, 1]")
    if (not isinstance(buttons, list) or len(buttons) > MAX_BUTTONS
            or not all(b in (0, 1) and not isinstance(b, float) for b in buttons)):
        raise LapsimError(f"{where}.data.buttons must be at most {MAX_BUTTONS} levels 0 or 1")


def device_class(name: str) -> type[Device]:
    if name not in DEVICES:
        raise LapsimError(f"--device {name!r}: use one of {', '.join(DEVICES)}")
    return DEVICES[name]

