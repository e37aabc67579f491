"""Task props for the da Vinci scenes, added to an :class:`mujoco.MjSpec` at a given task frame.

Every builder takes the world pose of the task frame (:class:`TaskFrame`: platform centre, z up) and
positions expressed in that frame (metres), adds static and free bodies to ``spec.worldbody``, and
returns a small layout object whose positions are in the task frame as well (the frame the
demonstrations are recorded in).

Props
-----
- :func:`add_pin_pod`: the pin-transfer training pod (Table I of the da Vinci paper): a base block
  with four cardinal targets N/E/S/W drawn as holes, East holding a rack of three holes, and three
  free pins standing in the East rack. A pin is a square foot, a thin cylindrical shaft (2 mm, what
  the jaws close on) and a small knob. Its body frame sits at the
  centre of the foot's bottom face, z along the pin; a joint-less child body ``.../grip`` marks the
  grasp point (the grasp proxy captures target body origins near the jaws).
- :func:`add_suture_pad`: a foam-coloured pad (a rigid box) on a tray, an incision line along the
  pad's x axis, three entry/exit point pairs (sites on the pad's top face, entry on the -y side),
  the thread's start anchor at the pad's -x end, the "pod end point" at its +x end, and the park
  point where the needle is stuck in the pad at the start (held there by a park weld, see
  :mod:`lapsim.sim.task_proxies`, until a tool grasps it).
- :func:`add_needle`: a curved suture needle, a free body made of capsules along an arc of a circle
  (3/8 circle of radius 11 mm: about 26 mm of wire). Its body frame is at the circle's centre, the
  arc lies in the body's x-y plane from the tail (angle 0, on +x) to the tip (angle ``arc``,
  counter-clockwise about +z).
- :func:`add_thread`: a 1-D flex cable (``<= 12`` segments) from a fixed anchor to a vertex body
  rigidly fixed at the needle's tail (so the thread's end is exactly at the tail), held at its
  length by the flex edge equality (stiff: time constant 2 dt).

Collision filtering (``contype``/``conaffinity`` bits): bit 1 is the default of the robot's jaws, the
pins and the pod; the needle uses bit 2 and the thread bit 3. The tray under the pad accepts all three;
the pad accepts the robot and the thread, not the needle, so the needle passes through the pad
geometrically (it is moved only by the welds; dropped, it falls through the pad onto the tray) and the
thread lies on the pad and the tray (frictionless one-row contacts, to keep them cheap). The needle
touches nothing but the tray. Masses are chosen for a well-conditioned simulation (pins about 0.3 g,
needle 1 g, thread 1.2 g).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import mujoco
import numpy as np

from lapsim import geometry
from lapsim.errors import LapsimError

PIN_NAMES = ("pin1", "pin2", "pin3")
TARGET_NAMES = ("N", "E", "S", "W")
# Compass directions in the task frame: x points East, y points North.
_COMPASS = {"N": (0.0, 1.0), "E": (1.0, 0.0), "S": (0.0, -1.0), "W": (-1.0, 0.0)}
_TARGET_RGBA = {"N": (0.85, 0.15, 0.15, 1), "E": (0.95, 0.8, 0.1, 1), "S": (0.15, 0.35, 0.9, 1),
                "W": (0.15, 0.7, 0.25, 1)}
_PIN_RGBA = ((0.9, 0.35, 0.1, 1), (0.6, 0.2, 0.8, 1), (0.1, 0.7, 0.75, 1))

BIT_DEFAULT = 1
BIT_NEEDLE = 2
BIT_THREAD = 4

_BOX = mujoco.mjtGeom.mjGEOM_BOX
_CYL = mujoco.mjtGeom.mjGEOM_CYLINDER
_CAP = mujoco.mjtGeom.mjGEOM_CAPSULE
_SPH = mujoco.mjtGeom.mjGEOM_SPHERE


# --------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class TaskFrame:
    """World pose of the task frame: position (m) and unit quaternion (w, x, y, z)."""

    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    def point(self, p: Sequence[float]) -> np.ndarray:
        """A task-frame point in world coordinates."""
        return np.asarray(self.pos, float) + geometry.mj_rotvecquat(self.quat, p)

    def orientation(self, q: Sequence[float]) -> np.ndarray:
        """A task-frame orientation (quaternion) in world coordinates."""
        return geometry.mj_mulquat(self.quat, q)

    @classmethod
    def from_site(cls, spec: mujoco.MjSpec, site: str = "task") -> "TaskFrame":
        """The world pose of a named site of ``spec`` (compiles a copy of the spec at qpos0)."""
        if spec.site(site) is None:
            raise LapsimError(f"robot spec: no site {site!r} to place the task props at")
        model = spec.copy().compile()
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
        q = geometry.mj_mat2quat(data.site_xmat[sid])
        return cls(tuple(float(x) for x in data.site_xpos[sid]), tuple(float(x) for x in q))


def _static_body(spec: mujoco.MjSpec, name: str, frame: TaskFrame, pos: Sequence[float], yaw: float):
    return spec.worldbody.add_body(name=name, pos=frame.point(pos), quat=frame.orientation(geometry.z_rotation_quat(yaw)))


def _visual(body, **kw):
    """A geom that is only drawn: no collision, no mass."""
    return body.add_geom(contype=0, conaffinity=0, density=0, group=1, **kw)


def _as_list(x) -> list[float]:
    return [float(v) for v in np.asarray(x, float).reshape(-1)]


# --------------------------------------------------------------------------- pin pod
@dataclass(frozen=True)
class PinPodLayout:
    """Where the pin pod's parts are; positions in the task frame (m)."""

    base_body: str
    pins: tuple[str, ...]  # free body names, PIN_NAMES order
    pin_grasp_sites: tuple[str, ...]  # site at each pin's grasp point (on the shaft, below the knob)
    grip_bodies: tuple[str, ...]  # joint-less child body at each grasp point: the grasp proxy's target
    targets: dict[str, np.ndarray]  # N/E/S/W: centre of the target hole on the top face
    target_sites: dict[str, str]
    pin_start: dict[str, np.ndarray]  # pin name -> bottom centre of the pin at the start
    pin_goal: dict[str, str]  # pin name -> cardinal target of Table I
    surface_z: float  # height of the pod's top face
    pin_height: float
    grip_height: float  # height of the grasp point above the pin's bottom
    pin_radius: float  # radius of the shaft (what the jaws close on)
    target_radius: float  # radius of a target hole (drawn)

    def as_dict(self) -> dict:
        """Plain data (lists, floats, strings) for :attr:`SceneSpec.tissue`."""
        return {
            "base_body": self.base_body,
            "pins": list(self.pins),
            "pin_grasp_sites": list(self.pin_grasp_sites),
            "grip_bodies": list(self.grip_bodies),
            "targets": {k: _as_list(v) for k, v in self.targets.items()},
            "target_sites": dict(self.target_sites),
            "pin_start": {k: _as_list(v) for k, v in self.pin_start.items()},
            "pin_goal": dict(self.pin_goal),
            "surface_z": self.surface_z,
            "pin_height": self.pin_height,
            "grip_height": self.grip_height,
            "pin_radius": self.pin_radius,
            "target_radius": self.target_radius,
        }


def add_pin_pod(spec: mujoco.MjSpec, frame: TaskFrame = TaskFrame(), *, prefix: str = "pod",
                center: Sequence[float] = (0.0, 0.0), yaw: float = 0.0, target_distance: float = 0.045,
                rack_spacing: float = 0.012, half_size: float = 0.065, thickness: float = 0.01,
                pin_radius: float = 0.001, pin_offsets: Sequence[Sequence[float]] | None = None) -> PinPodLayout:
    """Add the pin-transfer pod to ``spec``.

    The pod is a square block (``half_size`` half-width, ``thickness`` high, its bottom on the task
    frame's z = 0) centred at ``center`` (task-frame x, y) and turned by ``yaw`` about z. The targets
    lie ``target_distance`` from the centre towards N (+y), E (+x), S (-y), W (-x) of the pod. The
    three pins stand in the East rack, ``rack_spacing`` apart along the north-south line: pin1 on the
    north side, pin2 on the East target itself, pin3 on the south side. ``pin_offsets`` (3 x 2, m)
    shifts each pin's start in the pod's plane. Table I's goals: pin1 -> N, pin2 -> W, pin3 -> S.
    """
    if not 0 < target_distance < half_size - 0.01:
        raise LapsimError(f"pin pod: target_distance {target_distance} must lie inside the pod (half size {half_size})")
    cx, cy = float(center[0]), float(center[1])
    c, s = math.cos(yaw), math.sin(yaw)

    def pod_xy(u: float, v: float) -> tuple[float, float]:
        return cx + c * u - s * v, cy + s * u + c * v

    top = float(thickness)
    base = _static_body(spec, f"{prefix}/base", frame, (cx, cy, 0.0), yaw)
    base.add_geom(name=f"{prefix}/block", type=_BOX, size=[half_size, half_size, thickness / 2],
                  pos=[0, 0, thickness / 2], rgba=[0.82, 0.8, 0.76, 1], contype=BIT_DEFAULT,
                  conaffinity=BIT_DEFAULT, friction=[0.8, 0.01, 0.001])
    hole_r = 0.005
    targets, target_sites = {}, {}
    for t in TARGET_NAMES:
        du, dv = _COMPASS[t]
        u, v = du * target_distance, dv * target_distance
        targets[t] = np.array([*pod_xy(u, v), top])
        target_sites[t] = f"{prefix}/target_{t}"
        base.add_site(name=target_sites[t], pos=[u, v, top], size=[hole_r, 0, 0], rgba=[0, 0, 0, 0])
        slots = [(u, v + k * rack_spacing) for k in (1, 0, -1)] if t == "E" else [(u, v)]
        for su, sv in slots:
            _visual(base, type=_CYL, size=[hole_r + 0.0015, 0.0002, 0], pos=[su, sv, top + 0.0001],
                    rgba=_TARGET_RGBA[t])
            _visual(base, type=_CYL, size=[hole_r, 0.0003, 0], pos=[su, sv, top + 0.0002],
                    rgba=[0.08, 0.08, 0.08, 1])
    # an arrow-like marker pointing North, so the pod's orientation reads on camera
    _visual(base, type=_BOX, size=[0.002, 0.006, 0.0002], pos=[0, target_distance + 0.012, top + 0.0002],
            rgba=_TARGET_RGBA["N"])

    offsets = np.zeros((3, 2)) if pin_offsets is None else np.asarray(pin_offsets, float).reshape(3, 2)
    foot_h, foot_w = 0.003, 0.0045
    shaft_half = 0.009
    knob_r = 0.002
    shaft_top = foot_h + 2 * shaft_half
    grip_z = foot_h + 1.5 * shaft_half  # the grasp point, on the shaft's upper half below the knob
    pins, sites, grips, start = [], [], [], {}
    e_u, e_v = target_distance, 0.0
    for k, name in enumerate(PIN_NAMES):
        u = e_u + offsets[k, 0]
        v = e_v + (1 - k) * rack_spacing + offsets[k, 1]
        xy = pod_xy(u, v)
        p = np.array([xy[0], xy[1], top])
        body = spec.worldbody.add_body(name=f"{prefix}/{name}", pos=frame.point(p),
                                       quat=frame.orientation(geometry.z_rotation_quat(yaw)))
        body.add_freejoint(name=f"{prefix}/{name}")
        rgba = list(_PIN_RGBA[k])
        common = dict(contype=BIT_DEFAULT, conaffinity=BIT_DEFAULT, density=1000.0, friction=[0.8, 0.01, 0.001],
                      rgba=rgba)
        body.add_geom(name=f"{prefix}/{name}/foot", type=_BOX, size=[foot_w, foot_w, foot_h / 2],
                      pos=[0, 0, foot_h / 2], **common)
        body.add_geom(name=f"{prefix}/{name}/shaft", type=_CYL, size=[pin_radius, shaft_half, 0],
                      pos=[0, 0, foot_h + shaft_half], **common)
        body.add_geom(name=f"{prefix}/{name}/knob", type=_SPH, size=[knob_r, 0, 0], pos=[0, 0, shaft_top], **common)
        site = f"{prefix}/{name}/grasp"
        body.add_site(name=site, pos=[0, 0, grip_z], size=[0.0008, 0, 0], rgba=[0, 0, 0, 0])
        grip = body.add_body(name=f"{prefix}/{name}/grip", pos=[0, 0, grip_z])
        pins.append(body.name)
        sites.append(site)
        grips.append(grip.name)
        start[name] = p
    return PinPodLayout(
        base_body=base.name, pins=tuple(pins), pin_grasp_sites=tuple(sites), targets=targets,
        target_sites=target_sites, pin_start=start, pin_goal={"pin1": "N", "pin2": "W", "pin3": "S"},
        grip_bodies=tuple(grips), surface_z=top, pin_height=shaft_top + knob_r, grip_height=grip_z,
        pin_radius=float(pin_radius), target_radius=hole_r)


# --------------------------------------------------------------------------- suture pad
@dataclass(frozen=True)
class SuturePadLayout:
    """Where the suture pad's parts are; positions in the task frame (m)."""

    pad_body: str
    entry: tuple[np.ndarray, ...]  # entry point of each suture point, on the pad's top face
    exit: tuple[np.ndarray, ...]
    entry_sites: tuple[str, ...]
    exit_sites: tuple[str, ...]
    start: np.ndarray  # thread anchor at the start end of the incision (on the top face)
    end: np.ndarray  # the "pod end point" at the other end of the incision
    start_site: str
    end_site: str
    surface_z: float  # height of the pad's top face
    tray_z: float  # height of the tray's top face
    park: np.ndarray  # where the needle's tip is stuck in the pad at the start (on the top face)
    incision_dir: np.ndarray  # unit vector along the incision (start -> end)
    across_dir: np.ndarray  # unit vector from an entry to its exit

    def as_dict(self) -> dict:
        return {
            "pad_body": self.pad_body,
            "entry": [_as_list(p) for p in self.entry],
            "exit": [_as_list(p) for p in self.exit],
            "entry_sites": list(self.entry_sites),
            "exit_sites": list(self.exit_sites),
            "start": _as_list(self.start),
            "end": _as_list(self.end),
            "start_site": self.start_site,
            "end_site": self.end_site,
            "surface_z": self.surface_z,
            "tray_z": self.tray_z,
            "park": _as_list(self.park),
            "incision_dir": _as_list(self.incision_dir),
            "across_dir": _as_list(self.across_dir),
        }


def add_suture_pad(spec: mujoco.MjSpec, frame: TaskFrame = TaskFrame(), *, prefix: str = "pad",
                   center: Sequence[float] = (0.0, 0.0), yaw: float = 0.0,
                   half_size: Sequence[float] = (0.045, 0.025, 0.006), n_points: int = 3,
                   point_spacing: float = 0.02, bite: float = 0.014, tray_half: Sequence[float] = (0.08, 0.07),
                   tray_thickness: float = 0.003, park: Sequence[float] = (0.03, -0.016)) -> SuturePadLayout:
    """Add the suture pad and its tray to ``spec``.

    The tray (``tray_half`` half extents, ``tray_thickness`` thick, bottom on z = 0) is centred at
    ``center``; the pad (``half_size`` half extents) sits on it, turned by ``yaw``. The incision runs
    along the pad's x axis; the ``n_points`` suture points are ``point_spacing`` apart and centred on
    the pad, each with an entry ``bite / 2`` on the -y side and an exit ``bite / 2`` on the +y side.
    ``park`` (pad coordinates, x, y) is where the needle is stuck in the pad at the start.
    """
    hx, hy, hz = (float(v) for v in half_size)
    if n_points < 1 or (n_points - 1) * point_spacing / 2 > hx - 0.012:
        raise LapsimError(f"suture pad: {n_points} points {point_spacing} m apart do not fit a pad {2 * hx} m long")
    if bite / 2 > hy - 0.004:
        raise LapsimError(f"suture pad: bite {bite} m does not fit a pad {2 * hy} m wide")
    cx, cy = float(center[0]), float(center[1])
    c, s = math.cos(yaw), math.sin(yaw)

    def to_task(u: float, v: float, z: float) -> np.ndarray:
        return np.array([cx + c * u - s * v, cy + s * u + c * v, z])

    tray_top = float(tray_thickness)
    top = tray_top + 2 * hz
    body = _static_body(spec, f"{prefix}/base", frame, (cx, cy, 0.0), yaw)
    body.add_geom(name=f"{prefix}/tray", type=_BOX, size=[tray_half[0], tray_half[1], tray_thickness / 2],
                  pos=[0, 0, tray_thickness / 2], rgba=[0.55, 0.57, 0.6, 1], contype=BIT_DEFAULT,
                  conaffinity=BIT_DEFAULT | BIT_NEEDLE | BIT_THREAD, friction=[0.9, 0.01, 0.001])
    body.add_geom(name=f"{prefix}/foam", type=_BOX, size=[hx, hy, hz], pos=[0, 0, tray_top + hz],
                  rgba=[0.93, 0.72, 0.62, 1], contype=BIT_DEFAULT, conaffinity=BIT_DEFAULT | BIT_THREAD,
                  friction=[1.0, 0.01, 0.001])
    pu, pv = float(park[0]), float(park[1])
    if abs(pu) > hx - 0.003 or abs(pv) > hy - 0.003:
        raise LapsimError(f"suture pad: needle park point {tuple(park)} lies off the pad")
    body.add_site(name=f"{prefix}/park", pos=[pu, pv, top], size=[0.001, 0, 0], rgba=[0, 0, 0, 0])
    # the incision, drawn as a thin dark line along the pad
    x_end = hx - 0.006
    _visual(body, type=_BOX, size=[x_end, 0.0004, 0.0002], pos=[0, 0, top + 0.0001], rgba=[0.55, 0.12, 0.12, 1])
    xs = (np.arange(n_points) - (n_points - 1) / 2) * point_spacing
    entry, exit_, es, xs_ = [], [], [], []
    for i, x in enumerate(xs):
        for kind, v, rgba, out, names in (("entry", -bite / 2, (0.1, 0.3, 0.9, 1), entry, es),
                                          ("exit", bite / 2, (0.1, 0.65, 0.2, 1), exit_, xs_)):
            name = f"{prefix}/{kind}{i}"
            body.add_site(name=name, pos=[x, v, top], size=[0.0012, 0, 0], rgba=[0, 0, 0, 0])
            _visual(body, type=_CYL, size=[0.0012, 0.0002, 0], pos=[x, v, top + 0.0002], rgba=rgba)
            out.append(to_task(x, v, top))
            names.append(name)
    start_site, end_site = f"{prefix}/start", f"{prefix}/end"
    body.add_site(name=start_site, pos=[-x_end, 0, top], size=[0.0015, 0, 0], rgba=[0, 0, 0, 0])
    body.add_site(name=end_site, pos=[x_end, 0, top], size=[0.0015, 0, 0], rgba=[0, 0, 0, 0])
    _visual(body, type=_CYL, size=[0.002, 0.0003, 0], pos=[-x_end, 0, top + 0.0002], rgba=[0.1, 0.1, 0.1, 1])
    _visual(body, type=_CYL, size=[0.002, 0.0003, 0], pos=[x_end, 0, top + 0.0002], rgba=[0.9, 0.85, 0.2, 1])
    return SuturePadLayout(
        pad_body=body.name, entry=tuple(entry), exit=tuple(exit_), entry_sites=tuple(es), exit_sites=tuple(xs_),
        start=to_task(-x_end, 0, top), end=to_task(x_end, 0, top), start_site=start_site, end_site=end_site,
        surface_z=top, tray_z=tray_top, park=to_task(pu, pv, top),
        incision_dir=np.array([c, s, 0.0]), across_dir=np.array([-s, c, 0.0]))


# --------------------------------------------------------------------------- needle
@dataclass(frozen=True)
class NeedleLayout:
    body: str
    tip_site: str  # the sharp end
    tail_site: str  # where the thread is swaged on
    tail_body: str  # a joint-less child body at the tail (the thread's last vertex)
    grasp_site: str  # a point on the arc a third of the way from the tail, where a driver usually holds it
    grip_bodies: tuple[str, ...]  # joint-less child bodies along the arc: the grasp proxy's targets
    radius: float  # radius of the needle's circle (m)
    arc: float  # the arc's angle (rad)
    wire_radius: float
    pos: np.ndarray  # initial position of the circle's centre (task frame)
    quat: np.ndarray  # initial orientation (task frame)

    def local_point(self, phi: float) -> np.ndarray:
        """The point of the needle's arc at angle ``phi`` (0 = tail, ``arc`` = tip), in the body frame."""
        return np.array([self.radius * math.cos(phi), self.radius * math.sin(phi), 0.0])

    def initial_point(self, phi: float) -> np.ndarray:
        """The point at angle ``phi`` of the arc in the task frame, the needle at its initial pose."""
        return self.pos + geometry.mj_rotvecquat(self.quat, self.local_point(phi))

    def as_dict(self) -> dict:
        return {"body": self.body, "tip_site": self.tip_site, "tail_site": self.tail_site,
                "tail_body": self.tail_body, "grasp_site": self.grasp_site, "grip_bodies": list(self.grip_bodies),
                "radius": self.radius,
                "arc": self.arc, "wire_radius": self.wire_radius, "pos": _as_list(self.pos),
                "quat": _as_list(self.quat)}


def needle_park_pose(layout: "SuturePadLayout", radius: float = 0.011, arc: float = 0.75 * math.pi,
                     tip_angle: float = math.radians(-100.0), depth: float = 0.0015) -> tuple[np.ndarray, np.ndarray]:
    """Task-frame pose (circle centre, quaternion) of a needle stuck in the pad at its park point.

    The needle stands in the vertical plane across the incision through the park point, the plane a
    stitch is made in. Angles are measured in that plane from the entry->exit direction (``across``)
    toward the pad's normal; the tip is at ``tip_angle`` (default -100 deg: pointing down), ``depth``
    under the top face at the park point, and the arc runs from the tail at ``tip_angle - arc`` up over
    the entry side to the tip. Turning the needle about the incision direction (increasing angle)
    drives it tip first from an entry to its exit.
    """
    park = np.asarray(layout.park, float)
    across = np.asarray(layout.across_dir, float)
    normal = np.array([0.0, 0.0, 1.0])
    beta = tip_angle - arc  # where the body's angle 0 (the tail) lands
    ex = math.cos(beta) * across + math.sin(beta) * normal
    ey = -math.sin(beta) * across + math.cos(beta) * normal
    ez = np.cross(ex, ey)
    q = geometry.mj_mat2quat(np.stack([ex, ey, ez], axis=1))
    tip_offset = radius * (math.cos(tip_angle) * across + math.sin(tip_angle) * normal)
    centre = np.array([park[0], park[1], layout.surface_z - depth]) - tip_offset
    return centre, q


def add_needle(spec: mujoco.MjSpec, frame: TaskFrame = TaskFrame(), *, prefix: str = "needle",
               pos: Sequence[float] = (0.0, 0.0, 0.05), quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
               radius: float = 0.011, arc: float = 0.75 * math.pi, n_segments: int = 6,
               wire_radius: float = 0.0004, mass: float = 0.001, n_grips: int = 6) -> NeedleLayout:
    """Add a free curved needle whose circle's centre is at ``pos`` with orientation ``quat`` (task frame)."""
    if not (0 < arc < 2 * math.pi and 2 <= n_segments <= 16 and radius > 4 * wire_radius):
        raise LapsimError(f"needle: arc {arc} rad, {n_segments} segments, radius {radius} m are not a needle")
    body = spec.worldbody.add_body(name=prefix, pos=frame.point(pos), quat=frame.orientation(quat))
    body.add_freejoint(name=prefix)
    phis = np.linspace(0.0, arc, n_segments + 1)
    pts = [(radius * math.cos(p), radius * math.sin(p), 0.0) for p in phis]
    # capsule volumes (cylinder of the chord + the two caps), so that the needle weighs `mass`
    chord = 2 * radius * math.sin(arc / n_segments / 2)
    volume = n_segments * (math.pi * wire_radius ** 2 * chord + 4 / 3 * math.pi * wire_radius ** 3)
    density = mass / volume
    for k in range(n_segments):
        body.add_geom(name=f"{prefix}/seg{k}", type=_CAP, fromto=[*pts[k], *pts[k + 1]], size=[wire_radius, 0, 0],
                      rgba=[0.78, 0.8, 0.84, 1], contype=BIT_NEEDLE, conaffinity=0, density=density,
                      friction=[0.6, 0.01, 0.001], condim=3)
    tip, tail, grasp = f"{prefix}/tip", f"{prefix}/tail", f"{prefix}/grasp"
    body.add_site(name=tip, pos=list(pts[-1]), size=[0.0006, 0, 0], rgba=[0.9, 0.1, 0.1, 1])
    body.add_site(name=tail, pos=list(pts[0]), size=[0.0006, 0, 0], rgba=[0.1, 0.1, 0.1, 1])
    g = arc / 3
    body.add_site(name=grasp, pos=[radius * math.cos(g), radius * math.sin(g), 0], size=[0.0006, 0, 0],
                  rgba=[0, 0, 0, 0])
    tail_body = body.add_body(name=f"{prefix}/tail_vertex", pos=list(pts[0]))
    # grasp points: joint-less child bodies spread along the arc (the tip's last sixth excluded), so that
    # some target origin lies within a few millimetres of any place the jaws close on the wire
    grips = []
    for k in range(n_grips):
        phi = arc * (0.05 + 0.8 * k / max(n_grips - 1, 1))
        gb = body.add_body(name=f"{prefix}/grip{k}", pos=[radius * math.cos(phi), radius * math.sin(phi), 0.0])
        grips.append(gb.name)
    return NeedleLayout(body=prefix, tip_site=tip, tail_site=tail, tail_body=tail_body.name, grasp_site=grasp,
                        grip_bodies=tuple(grips),
                        radius=radius, arc=arc, wire_radius=wire_radius, pos=np.asarray(pos, float),
                        quat=np.asarray(quat, float))


# --------------------------------------------------------------------------- thread
@dataclass(frozen=True)
class ThreadLayout:
    flex: str
    anchor_body: str
    vertex_bodies: tuple[str, ...]  # every flex vertex, anchor first, the needle's tail vertex last
    length: float
    n_segments: int

    def as_dict(self) -> dict:
        return {"flex": self.flex, "anchor_body": self.anchor_body, "vertex_bodies": list(self.vertex_bodies),
                "length": self.length, "n_segments": self.n_segments}


def _resample(poly: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], n + 1)
    return np.stack([np.interp(s, cum, poly[:, k]) for k in range(3)], axis=1)


def add_thread(spec: mujoco.MjSpec, frame: TaskFrame, *, path: Sequence[Sequence[float]], tail_body: str,
               n_segments: int = 12, radius: float = 0.0005, mass: float = 0.0012, damping: float = 2e-4,
               prefix: str = "thread") -> ThreadLayout:
    """A 1-D flex thread laid along the polyline ``path`` (task frame): its first point is the fixed
    anchor, its last point the initial position of the joint-less body ``tail_body`` (the needle's
    tail vertex). The polyline is resampled into ``n_segments`` equal segments; the thread's length
    is the polyline's. Free vertices are bodies with three slide joints; the flex edge equality keeps
    every segment at its rest length. The thread collides with what accepts bit 3 (the pad, the tray).
    """
    if not 2 <= n_segments <= 12:
        raise LapsimError(f"thread: n_segments must be in 2..12 (it is {n_segments})")
    poly = np.asarray(path, float)
    if poly.ndim != 2 or poly.shape[1] != 3 or poly.shape[0] < 2:
        raise LapsimError(f"thread: path must be a list of at least two 3-D points, got shape {poly.shape}")
    pts = _resample(poly, n_segments)
    a = pts[0]
    anchor_body = spec.worldbody.add_body(name=f"{prefix}/anchor", pos=frame.point(a), quat=frame.quat)
    _visual(anchor_body, type=_SPH, size=[radius * 2.5, 0, 0], rgba=[0.1, 0.1, 0.1, 1])
    names = [anchor_body.name]
    m_v = mass / (n_segments - 1)
    axes = [geometry.mj_rotvecquat(frame.quat, e) for e in np.eye(3)]
    for k in range(1, n_segments):
        b = spec.worldbody.add_body(name=f"{prefix}/v{k}", pos=frame.point(pts[k]))
        for j, ax in enumerate(axes):
            b.add_joint(name=f"{prefix}/v{k}/{'xyz'[j]}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=ax)
        # the vertex's mass, on a geom that neither collides nor shows (the flex draws the thread);
        # unlike an explicit <inertial>, it survives MjSpec.to_xml
        b.add_geom(type=_SPH, size=[radius, 0, 0], contype=0, conaffinity=0, group=4, mass=m_v,
                   rgba=[0, 0, 0, 0])
        names.append(b.name)
    names.append(tail_body)
    flex = spec.add_flex(name=prefix)
    flex.dim = 1
    flex.vertbody = names
    flex.vert = [0.0] * (3 * len(names))
    flex.elem = [i for k in range(n_segments) for i in (k, k + 1)]
    flex.radius = radius
    flex.rgba = [0.2, 0.25, 0.75, 1]
    flex.contype = BIT_THREAD
    flex.conaffinity = 0
    # frictionless, one-row contacts (the flex's priority makes its condim win): the thread only has to
    # lie on the pad, and this keeps its contacts cheap
    flex.condim = 1
    flex.priority = 1
    flex.selfcollide = mujoco.mjtFlexSelf.mjFLEXSELF_NONE
    flex.edgedamping = damping
    # stiff (time constant 2 dt): a soft default (20 ms) lets a dragged thread lag and stretch by
    # speed x time constant
    spec.add_equality(type=mujoco.mjtEq.mjEQ_FLEX, name=f"{prefix}/length", name1=prefix,
                      solref=[0.004, 1.0], solimp=[0.95, 0.99, 0.001, 0.5, 2.0])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    return ThreadLayout(flex=prefix, anchor_body=anchor_body.name, vertex_bodies=tuple(names),
                        length=float(seg.sum()), n_segments=n_segments)
