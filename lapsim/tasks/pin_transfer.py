"""The pin task of the da Vinci paper (Padoy & Hager, Table I): one PSM moves three pins from the
East rack to North, West and South.

The tool is ``psm1``, the right tool (it sits on the right of the endoscope's view, and the paper's
Table III analyses the right master manipulator for this task); ``psm2`` stays at its ready pose.
Twelve subtasks, the automatable transport motions starred in the paper::

    1 Grab pin1 from East      2* Move pin1 to North      3 Pin pin1      4* Move tool back to East
    5 Grab pin2                6* Move pin2 to West       7 Pin pin2      8* Move tool back to East
    9 Grab pin3               10* Move pin3 to South     11 Pin pin3     12* Move tool back to East

Success (from the physics state): every pin stands upright on the pod's top face with its foot's
centre within ``place_radius`` (5 mm) of its Table I target.

The oracle is closed-loop. It reads where each pin actually is before reaching for it and approaches
along the jaws (the pin's shaft enters the open jaws from their tips, beside the fixed jaw); after
closing it asks the grasp proxy whether the pin is held, and reopens, backs off and tries again when
the operator missed (``Operator.misses_grasp``: the jaws close short of the pin). For the placement
it measures how the pin hangs in the jaws, turns the tool so that the pin stands upright over its
target, releases it a millimetre above the face and waits for the ``pin_placed`` event; a pin that
comes to rest off its target is grasped again and re-placed.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from lapsim import geometry
from lapsim.errors import LapsimError
from lapsim.operators.subjects import Operator
from lapsim.sim.proxies import GraspProxy
from lapsim.sim.scene import Scene
from lapsim.tasks.base import Command, Subtask, Task
from lapsim.tasks.motion import OracleFailure, Script

UP = np.array([0.0, 0.0, 1.0])


# ------------------------------------------------------------------------------------ frame helpers

def align(u, v) -> np.ndarray:
    """The smallest rotation taking unit vector ``u`` onto unit vector ``v``."""
    u = np.asarray(u, float) / np.linalg.norm(u)
    v = np.asarray(v, float) / np.linalg.norm(v)
    axis = np.cross(u, v)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3)
    return geometry.axis_angle_matrix(axis / s, float(np.arctan2(s, float(u @ v))))


def tip_frame(scene: Scene, arm: str) -> tuple[np.ndarray, np.ndarray]:
    """Actual tip position and rotation matrix (task frame)."""
    p, q = scene.tip_pose(arm)
    return p, geometry.mj_quat2mat(q)


def grasp_proxy(scene: Scene, arm: str) -> GraspProxy:
    for p in scene.proxies:
        if isinstance(p, GraspProxy) and p.arm == arm:
            return p
    raise LapsimError(f"scene {scene.name!r}: no grasp proxy for {arm!r}")


def rcm_position(scene: Scene, arm: str) -> np.ndarray:
    return scene.site_pose(f"{arm}/rcm")[0]


# ------------------------------------------------------------------------------------------ the task
ARM = "psm1"
PINS = ("pin1", "pin2", "pin3")

#: jaw openings (rad): open to take or leave a pin, closed on it (the proxy welds below 0.25)
JAW_OPEN, JAW_CLOSED = 0.6, 0.05
#: the jaws are pitched this far below the horizontal when they hold a pin (rad)
PITCH = np.deg2rad(35.0)
#: where the pin's axis lies in the tip frame when the jaws close: beside the fixed jaw (tip -y side,
#: inner face 0.2 mm from the tip site), clear of it by half a millimetre
PIN_Y_IN_TIP = 0.0017
APPROACH_BACK = 0.012  # the pre-grasp point lies this far back along the jaws ...
APPROACH_UP = 0.004  # ... and this much higher
LIFT = 0.018  # the pin's foot is lifted this high above the face before transport
HOVER = 0.012  # the transport ends with the pin's foot this high above its target
DROP = 0.001  # the pin is let go this high above the face
REST = 0.03  # the tool rests this high above the East target between pins
MAX_ATTEMPTS = 4

#: nominal durations (s) of the motions, before the operator's tempo and per-subtask factors
NOMINAL = {"reach": 1.8, "approach": 1.1, "jaw": 0.4, "lift": 1.0, "transport": 4.0, "descend": 1.3,
           "retreat": 1.0, "back": 3.6}


class PinTransfer(Task):
    name = "pin_transfer"
    scene_name = "davinci_pin_transfer"
    robot = "davinci"
    rate = 40.0
    control_rate = 100.0
    max_duration = 120.0
    arm = ARM
    subtasks = (
        Subtask("Grab pin1 from East"), Subtask("Move pin1 to North", True), Subtask("Pin pin1"),
        Subtask("Move tool back to East", True),
        Subtask("Grab pin2"), Subtask("Move pin2 to West", True), Subtask("Pin pin2"),
        Subtask("Move tool back to East", True),
        Subtask("Grab pin3"), Subtask("Move pin3 to South", True), Subtask("Pin pin3"),
        Subtask("Move tool back to East", True),
    )

    # ------------------------------------------------------------------ success
    def pin_errors(self, scene: Scene) -> dict[str, float]:
        """Horizontal distance (m) of each pin's foot centre from its Table I target (inf when the
        pin is held, tilted over 15 degrees, or not on the face)."""
        t = scene.spec.tissue
        out = {}
        held = {p.held for p in scene.proxies if isinstance(p, GraspProxy)}
        for pin in PINS:
            pos, R = scene.body_pose(t["pin_bodies"][pin], matrix=True)
            target = np.asarray(t["targets"][t["pin_goal"][pin]])
            upright = float(R[:, 2] @ UP) >= np.cos(np.deg2rad(15.0))
            on_face = abs(float(pos[2]) - t["surface_z"]) <= 0.002
            free = t["grip_bodies"][pin] not in held
            out[pin] = float(np.linalg.norm((pos - target)[:2])) if (upright and on_face and free) else np.inf
        return out

    def criteria(self, scene: Scene) -> dict[str, bool]:
        """Each pin upright in its goal target (within ``place_radius`` of it)."""
        radius = float(scene.spec.tissue.get("place_radius", 0.005))
        goals = scene.spec.tissue["pin_goal"]
        return {f"{pin} on {goals[pin]}": err <= radius for pin, err in self.pin_errors(scene).items()}

    # ------------------------------------------------------------------ geometry
    def grip_rotation(self, scene: Scene, point: np.ndarray, angles=None) -> np.ndarray:
        """Tip orientation (matrix) for holding a vertical pin at ``point``: the jaws point along the
        shaft's horizontal heading, pitched ``PITCH`` down, closing horizontally (so the vertical pin
        lies in the jaws' plane); ``angles`` (rad) perturb the pitch, the heading and the roll."""
        angles = np.zeros(3) if angles is None else np.asarray(angles, float)
        rcm = rcm_position(scene, self.arm)
        h = np.asarray(point, float) - rcm
        h[2] = 0.0
        h /= np.linalg.norm(h)
        h = geometry.axis_angle_matrix(UP, float(angles[1])) @ h
        pitch = PITCH + float(angles[0])
        z = np.cos(pitch) * h - np.sin(pitch) * UP
        y = np.cross(z, UP)  # horizontal, to the right of the heading: the fixed jaw on the left
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        R = np.stack([x, y, z], axis=1)
        return geometry.axis_angle_matrix(z, float(angles[2])) @ R

    # ------------------------------------------------------------------ oracle
    def oracle(self, scene: Scene, operator: Operator) -> Iterator[Command]:
        sc = Script(scene, operator, self.control_rate, arms=(self.arm,))
        t = scene.spec.tissue
        for k, pin in enumerate(PINS):
            base = 4 * k
            target = t["pin_goal"][pin]
            yield from self._grab(sc, scene, pin, base)
            yield from self._transport(sc, scene, pin, target, base + 1)
            yield from self._pin(sc, scene, pin, target, base + 2)
            yield from self._back_to_east(sc, scene, base + 3)

    def _n(self, key: str) -> float:
        return NOMINAL[key]

    def _grab(self, sc: Script, scene: Scene, pin: str, label: int) -> Iterator[Command]:
        t = scene.spec.tissue
        arm = self.arm
        op = sc.op
        grip_body = t["grip_bodies"][pin]
        proxy = grasp_proxy(scene, arm)
        yield from sc.hesitate(label)
        for attempt in range(MAX_ATTEMPTS):
            g, _ = scene.body_pose(grip_body, matrix=True)  # where the pin really is, now
            R = self.grip_rotation(scene, g, op.approach_angles() * 0.6)
            quat = geometry.mj_mat2quat(R)
            goal = g - R @ np.array([0.0, PIN_Y_IN_TIP, 0.0])
            pre = goal - APPROACH_BACK * R[:, 2] + APPROACH_UP * UP
            if scene.jaw(arm) < 0.8 * JAW_OPEN:
                yield from sc.jaw({arm: JAW_OPEN}, self._n("jaw"), label)
            yield from sc.move({arm: (pre, quat)}, self._n("reach") * (0.6 if attempt else 1.0), label,
                               detour={arm: 0.006 * UP})
            miss = attempt < MAX_ATTEMPTS - 1 and op.misses_grasp()
            if miss:  # the operator closes short of the pin: the jaws stay clear of it
                short = float(np.linalg.norm(op.miss_offset(proxy.spec.capture_radius)))
                end = goal - min(short, APPROACH_BACK - 0.001) * R[:, 2] + 0.001 * UP
            else:
                end = goal
            yield from sc.move({arm: (end, quat)}, self._n("approach"), label, deviation=0.15, n_via=1)
            yield from sc.hold(0.08, label)
            yield from sc.jaw({arm: JAW_CLOSED}, self._n("jaw"), label)
            yield from sc.hold(0.06, label)
            if proxy.held == grip_body:
                break
            # missed: open again and back off to try once more
            yield from sc.jaw({arm: JAW_OPEN}, self._n("jaw"), label)
            yield from sc.move({arm: (pre, quat)}, 0.6 * self._n("approach"), label, deviation=0.2, n_via=1)
        else:
            raise OracleFailure(f"{scene.name}: {arm} could not grasp {pin} in {MAX_ATTEMPTS} attempts")
        tip, _ = sc.commanded_pose(arm)
        yield from sc.move({arm: (tip + LIFT * UP, quat)}, self._n("lift"), label, deviation=0.3, n_via=1)

    def _hang(self, scene: Scene, pin: str) -> tuple[np.ndarray, np.ndarray]:
        """How the held pin hangs in the jaws: its foot centre and its axis in the tip frame."""
        p_tip, R_tip = tip_frame(scene, self.arm)
        p_pin, R_pin = scene.body_pose(scene.spec.tissue["pin_bodies"][pin], matrix=True)
        return R_tip.T @ (p_pin - p_tip), R_tip.T @ R_pin[:, 2]

    def _place_pose(self, scene: Scene, pin: str, target: str, height: float) -> tuple[np.ndarray, np.ndarray]:
        """Tip pose that puts the held pin's foot ``height`` above ``target``, the pin upright."""
        t = scene.spec.tissue
        foot, axis = self._hang(scene, pin)
        p_target = np.asarray(t["targets"][target], float)
        R = self.grip_rotation(scene, p_target)
        R = align(R @ axis, UP) @ R  # stand the pin upright, however it hangs
        pos = p_target + height * UP - R @ foot
        return pos, geometry.mj_mat2quat(R)

    def _transport(self, sc: Script, scene: Scene, pin: str, target: str, label: int) -> Iterator[Command]:
        sc.automatic = {self.arm: True}
        pos, quat = self._place_pose(scene, pin, target, HOVER)
        yield from sc.move({self.arm: (pos, quat)}, self._n("transport"), label, detour={self.arm: 0.02 * UP})
        sc.automatic = {}

    def _pin(self, sc: Script, scene: Scene, pin: str, target: str, label: int) -> Iterator[Command]:
        arm = self.arm
        t = scene.spec.tissue
        grip_body = t["grip_bodies"][pin]
        proxy = grasp_proxy(scene, arm)
        for attempt in range(2):
            yield from sc.hesitate(label)
            pos, quat = self._place_pose(scene, pin, target, DROP)
            yield from sc.move({arm: (pos, quat)}, self._n("descend"), label, deviation=0.3, n_via=1)
            yield from sc.hold(0.1, label)
            n_events = len(scene.events)
            yield from sc.jaw({arm: JAW_OPEN}, self._n("jaw"), label)
            placed = None
            for _ in range(int(round(1.0 / sc.dt))):  # wait (up to 1 s) for the pin to come to rest
                placed = next((e for e in scene.events[n_events:] if e.kind == "pin_placed"
                               and e.detail.startswith(pin + ":")), None)
                if placed is not None:
                    break
                yield from sc.hold(sc.dt, label)
            R = geometry.mj_quat2mat(quat)
            away = pos - APPROACH_BACK * R[:, 2] + 0.006 * UP - 0.0005 * R[:, 1]
            yield from sc.move({arm: (away, quat)}, self._n("retreat"), label, deviation=0.3, n_via=1)
            if placed is not None and placed.detail == f"{pin}:{target}":
                return
            if proxy.held == grip_body:
                raise OracleFailure(f"{scene.name}: {pin} did not leave the jaws")
            # it came to rest off its target: take it again and put it back
            yield from self._grab(sc, scene, pin, label)
        raise OracleFailure(f"{scene.name}: {pin} could not be placed on {target}")

    def _back_to_east(self, sc: Script, scene: Scene, label: int) -> Iterator[Command]:
        east = np.asarray(scene.spec.tissue["targets"]["E"], float)
        R = self.grip_rotation(scene, east)
        sc.automatic = {self.arm: True}
        yield from sc.move({self.arm: (east + REST * UP, geometry.mj_mat2quat(R))}, self._n("back"), label,
                           detour={self.arm: 0.012 * UP})
        sc.automatic = {}
