"""Task features and task progress, read from the physics state of a task scene.

Every task has a :class:`TaskProgress` bound to one compiled scene (``progress_for(task, scene)``;
bind again after the scene is rebuilt). :meth:`TaskProgress.evaluate` returns an :class:`Evaluation`:

- ``features``: a short vector of named task quantities (``feature_names``, SI units) with finite
  bounds (``feature_low``/``feature_high``; values are clipped into them);
- ``milestones``: how many of the task's ``n_milestones`` ordered milestones the physics state shows
  as reached;
- ``progress``: a potential in [0, 1], ``(level + shaping) / n_levels``, where ``level`` counts the
  stages reached (a state machine over the physics state, not over the past) and ``shaping`` in
  [0, 1) rewards getting closer to the next stage (``n_levels`` = ``n_milestones``); it is exactly 1
  when the task's own success check holds (that check runs only when a cheap necessary condition --
  a cut, an attached clip, every pin placed, every suture point passed -- holds), and below 1
  otherwise. The environments reward its change per step (:mod:`lapsim.envs.core`).

Distances are between MuJoCo sites and bodies (m); ``closeness(d, r) = max(0, 1 - d / r)``.

Per task (``n_levels`` stages; features in order):

**tissue_division** (4 stages: the left grasper holds the duct; the held duct is stretched, tension
>= ``STRETCH_TENSION``; the duct divided (a link equality off); success). Shaping: closeness of the left
jaw-gap centre to the hold vertex (``tissue["hold_body"]``), then tension / ``STRETCH_TENSION``, then
closeness of the scissors' blade centre to the duct's live point at arc ``task.cut_s``, then the
division gap / ``MIN_GAP``. Features: ``duct_tension`` (N), ``duct_stretch`` (largest link strain),
``duct_divided`` (0/1), ``division_gap`` (m: largest cut-link length beyond its rest length),
``left_holds_duct`` (0/1), ``left_to_hold`` (m), ``right_to_cut`` (m).

**clip_deployment** (3 stages: the left grasper holds the gallbladder wall; a clip attached to the duct;
success, i.e. attached inside the clip zone). Shaping: closeness of the left jaw gap to the wall's hold
vertex, then of the applier's jaw gap to the duct's live clip-zone centre, then
``1 - zone_offset / 0.5``. Features: ``duct_tension`` (N), ``left_holds_wall`` (0/1), ``left_to_hold``
(m), ``right_to_zone`` (m), ``clip_attached`` (0/1), ``clip_arc`` (normalised rest arc of the clip's
projection on the duct), ``clip_zone_offset`` (normalised arc distance of that point outside the zone,
0 inside).

**pin_transfer** (6 stages: per pin, in Table I order, grasped then placed). Shaping for the first pin
not yet placed: closeness of the tool's jaw gap to the pin's grip point (not held) or of the pin's foot
to its target, horizontally (held). Features per pin ``k``: ``pin{k}_to_target`` (m, 3-D distance of
the foot centre to its target), ``pin{k}_held`` (0/1), ``pin{k}_placed`` (0/1: upright, free, on the
face, within ``place_radius``, as the task's check); then ``tool_to_next_pin`` (m).

**running_suture** (3 stages: stitches 0, 1, 2 sewn in order on the physical pad: the needle out of the
stitch, event ``stitch_done``, and the thread through its holes; read from the suture proxy,
:mod:`lapsim.sim.puncture`). Impossible once a stitch tore. Shaping toward the next stitch ``c``: while
no tool holds the needle, 0.3 closeness of the nearer jaw gap to the needle's grip site (so that
reaching for the needle already pays); once a tool holds it, 0.3 + 0.3 closeness of the needle tip to
entry hole ``c`` (reach 0.1 m) + 0.39 while the needle is in stitch ``c``'s tissue. Features:
``tip_to_entry``, ``tip_to_exit`` (m, to the next stitch's hole sites, which sit on the marks until
the needle makes the holes; 0 when all are sewn), ``passes`` (count), ``right_holds_needle``,
``left_holds_needle``, ``tip_inside`` (0/1: the needle is in stitch ``c``), ``jaw_to_needle`` (m, the
nearer jaw gap to the needle's grip site).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import mujoco
import numpy as np

from lapsim.errors import LapsimError
from lapsim.sim.proxies import ClipProxy, GraspProxy
from lapsim.sim.puncture import SutureProxy
from lapsim.sim.scene import Scene

#: reference distance (m) of the approach shaping: no shaping reward farther away than this
REACH = 0.08
#: the duct counts as stretched at this tension (N); at rest it carries about 0.2 N, the scripted
#: operator stretches it to about 1.5 N
STRETCH_TENSION = 0.8
#: bound (m) of every distance feature
MAX_DISTANCE = 1.0


def closeness(d: float, reach: float = REACH) -> float:
    """``max(0, 1 - d / reach)``: 1 at the goal, 0 at ``reach`` or farther."""
    return float(max(0.0, 1.0 - float(d) / reach))


@dataclass(frozen=True)
class Evaluation:
    features: np.ndarray
    milestones: int
    progress: float


def _id(scene: Scene, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(scene.model, kind, name)
    if i < 0:
        raise LapsimError(f"scene {scene.name!r}: no {kind.name[6:].lower()} {name!r} (needed by the task features)")
    return int(i)


def _proxy(scene: Scene, kind: type, arm: str | None = None):
    for p in scene.proxies:
        if isinstance(p, kind) and (arm is None or getattr(p, "arm", None) == arm):
            return p
    raise LapsimError(f"scene {scene.name!r}: no {kind.__name__}" + (f" on arm {arm!r}" if arm else ""))


class _ArcPoint:
    """The point of a duct polyline at a fixed normalised rest arc length (the segment found once)."""

    def __init__(self, rest: np.ndarray, s: float):
        arc = np.concatenate([[0.0], np.cumsum(rest)])
        target = float(np.clip(s, 0.0, 1.0)) * arc[-1]
        self.k = int(np.clip(np.searchsorted(arc, target, side="right") - 1, 0, len(rest) - 1))
        self.u = float((target - arc[self.k]) / rest[self.k])

    def __call__(self, points: np.ndarray) -> np.ndarray:
        k, u = self.k, self.u
        return points[k] + u * (points[k + 1] - points[k])


class _DuctState:
    """Tension and strain of a bound duct, as :meth:`lapsim.sim.tissue.BoundDuct.tension` and
    ``stretch`` define them, with the equality ids looked up once."""

    def __init__(self, duct, model: mujoco.MjModel):
        self.duct = duct
        self.is_link = np.zeros(max(int(model.neq), 1), dtype=bool)
        self.is_link[duct.eq_ids] = True
        self.rest = np.asarray(duct.rest_lengths, dtype=float)

    def tension(self, data: mujoco.MjData) -> float:
        n = data.nefc
        if n == 0:
            return 0.0
        rows = np.flatnonzero(data.efc_type[:n] == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
        if rows.size == 0:
            return 0.0
        rows = rows[self.is_link[data.efc_id[rows]]]
        if rows.size == 0:
            return 0.0
        return float(max(0.0, -data.efc_force[rows].min()))

    @staticmethod
    def stretch(lengths: np.ndarray, rest: np.ndarray, intact: np.ndarray) -> float:
        if not intact.any():
            return 0.0
        return float((lengths[intact] / rest[intact] - 1.0).max())


def _arc_of_point(points: np.ndarray, rest: np.ndarray, p: np.ndarray) -> float:
    a, b = points[:-1], points[1:]
    ab = b - a
    u = np.clip(((p - a) * ab).sum(axis=1) / np.maximum((ab * ab).sum(axis=1), 1e-18), 0.0, 1.0)
    dist = np.linalg.norm(a + u[:, None] * ab - p, axis=1)
    k = int(np.argmin(dist))
    return float(rest[:k].sum() + u[k] * rest[k])


class TaskProgress(ABC):
    """Features and progress of one task on one bound scene."""

    feature_names: tuple[str, ...] = ()
    n_milestones: int = 1

    def __init__(self, task, scene: Scene):
        self.task = task
        self.scene = scene
        lo, hi = self.bounds()
        self.feature_low = np.asarray(lo, dtype=np.float64)
        self.feature_high = np.asarray(hi, dtype=np.float64)
        if self.feature_low.shape != (len(self.feature_names),) or self.feature_high.shape != self.feature_low.shape:
            raise LapsimError(f"task {task.name!r}: feature bounds do not match the {len(self.feature_names)} features")

    @abstractmethod
    def bounds(self) -> tuple[list[float], list[float]]:
        """Finite (low, high) per feature."""

    @abstractmethod
    def _evaluate(self) -> tuple[list[float], int, float]:
        """(features, milestones reached, level + shaping) from the physics state; also sets
        ``self.possible``: False only when the task's success check cannot hold (a necessary
        condition, checked cheaply, so that the task's own check need not run every step)."""

    possible: bool = True

    def success(self) -> bool:
        """The task's own success check, skipped when the last evaluation showed it cannot hold."""
        return bool(self.possible and self.task.success(self.scene))

    def evaluate(self, success: bool | None = None) -> Evaluation:
        """The features, milestones and progress now; ``success`` (the task's own check, computed by
        the caller when it has it) makes the progress exactly 1."""
        f, milestones, level = self._evaluate()
        if success is None:
            success = self.success()
        progress = 1.0 if success else float(np.clip(level / self.n_milestones, 0.0, 1.0 - 1e-9))
        if success:
            milestones = self.n_milestones
        feats = np.clip(np.asarray(f, dtype=np.float64), self.feature_low, self.feature_high)
        return Evaluation(feats, int(milestones), progress)


# ------------------------------------------------------------------------------------- trainer tasks
class _TrainerProgress(TaskProgress):
    """What both trainer tasks read: the duct, the left grasper's proxy, the hold body, both jaw gaps."""

    def __init__(self, task, scene: Scene):
        super().__init__(task, scene)
        t = scene.spec.tissue
        self.handles = t["duct"]
        self.duct = self.handles.bind(scene.model)
        self.grasp = _proxy(scene, GraspProxy, "left")
        self.hold = _id(scene, mujoco.mjtObj.mjOBJ_BODY, t["hold_body"])
        self.left_gap = _id(scene, mujoco.mjtObj.mjOBJ_SITE, "left/grasp")
        self.right_gap = _id(scene, mujoco.mjtObj.mjOBJ_SITE, "right/grasp")


class TissueDivisionProgress(_TrainerProgress):
    feature_names = ("duct_tension", "duct_stretch", "duct_divided", "division_gap", "left_holds_duct",
                     "left_to_hold", "right_to_cut")
    n_milestones = 4

    def __init__(self, task, scene: Scene):
        super().__init__(task, scene)
        self.vertices = set(self.handles.vertex_bodies)
        self.cut_point = _ArcPoint(self.duct.rest_lengths, float(getattr(task, "cut_s", 0.55)))
        self.state = _DuctState(self.duct, scene.model)
        from lapsim.tasks.tissue_division import MIN_GAP

        self.min_gap = float(MIN_GAP)

    def bounds(self):
        return ([0.0, -1.0, 0.0, -MAX_DISTANCE, 0.0, 0.0, 0.0], [100.0, 10.0, 1.0, MAX_DISTANCE, 1.0, MAX_DISTANCE,
                                                              MAX_DISTANCE])

    def _evaluate(self):
        d = self.scene.data
        duct = self.duct
        pts = duct.points(d)
        rest = duct.rest_lengths
        intact = duct.intact(d)
        cut = np.flatnonzero(~intact)
        lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        gap = float((lengths[cut] - rest[cut]).max()) if cut.size else 0.0
        tension = self.state.tension(d)
        held = self.grasp.held in self.vertices
        to_hold = float(np.linalg.norm(d.site_xpos[self.left_gap] - d.xpos[self.hold]))
        to_cut = float(np.linalg.norm(d.site_xpos[self.right_gap] - self.cut_point(pts)))
        self.possible = bool(cut.size)  # success needs a cut
        if cut.size:
            level, milestones = 3.0 + min(max(gap, 0.0) / self.min_gap, 0.99), 3
        elif held and tension >= STRETCH_TENSION:
            level, milestones = 2.0 + closeness(to_cut), 2
        elif held:
            level, milestones = 1.0 + min(tension / STRETCH_TENSION, 0.99), 1
        else:
            level, milestones = closeness(to_hold), 0
        feats = [tension, self.state.stretch(lengths, rest, intact), float(cut.size > 0), gap, float(held), to_hold,
                 to_cut]
        return feats, milestones, level


class ClipDeploymentProgress(_TrainerProgress):
    feature_names = ("duct_tension", "left_holds_wall", "left_to_hold", "right_to_zone", "clip_attached",
                     "clip_arc", "clip_zone_offset")
    n_milestones = 3

    def __init__(self, task, scene: Scene):
        super().__init__(task, scene)
        t = scene.spec.tissue
        _proxy(scene, ClipProxy, "right")
        self.wall = set(t["membrane"].free_vertex_bodies)
        self.zone = (float(t["clip_zone"][0]), float(t["clip_zone"][1]))
        self.zone_centre = _ArcPoint(self.duct.rest_lengths, 0.5 * (self.zone[0] + self.zone[1]))
        self.state = _DuctState(self.duct, scene.model)
        m = scene.model
        self.clips = []
        for clip in t["clips"]:
            body = _id(scene, mujoco.mjtObj.mjOBJ_BODY, clip)
            welds = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"{clip}/on:{v}")
                     for v in self.handles.vertex_bodies]
            self.clips.append((body, np.array([w for w in welds if w >= 0], dtype=int)))
        if not self.clips:
            raise LapsimError(f"scene {scene.name!r}: the clip applier has no clips")

    def bounds(self):
        return ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [100.0, 1.0, MAX_DISTANCE, MAX_DISTANCE, 1.0, 1.0, 1.0])

    def _evaluate(self):
        d = self.scene.data
        pts = self.duct.points(d)
        rest = self.duct.rest_lengths
        length = float(rest.sum())
        lo, hi = self.zone
        # the first attached clip, else the first clip (still in the applier)
        chosen, attached = self.clips[0][0], False
        for body, welds in self.clips:
            if welds.size and bool(np.any(d.eq_active[welds])):
                chosen, attached = body, True
                break
        s = _arc_of_point(pts, rest, d.xpos[chosen]) / length
        offset = max(lo - s, 0.0, s - hi)
        held = self.grasp.held in self.wall
        to_hold = float(np.linalg.norm(d.site_xpos[self.left_gap] - d.xpos[self.hold]))
        to_zone = float(np.linalg.norm(d.site_xpos[self.right_gap] - self.zone_centre(pts)))
        self.possible = attached  # success needs an attached clip
        if attached:
            level, milestones = 2.0 + min(closeness(offset, 0.5), 0.99), 2
        elif held:
            level, milestones = 1.0 + closeness(to_zone), 1
        else:
            level, milestones = closeness(to_hold), 0
        feats = [self.state.tension(d), float(held), to_hold, to_zone, float(attached), s, offset]
        return feats, milestones, level


# ------------------------------------------------------------------------------------- da Vinci tasks
class PinTransferProgress(TaskProgress):
    n_milestones = 6

    def __init__(self, task, scene: Scene):
        from lapsim.tasks.pin_transfer import PINS

        self.pins = tuple(PINS)
        self.feature_names = tuple(f"{p}_{q}" for p in self.pins for q in ("to_target", "held", "placed")) + (
            "tool_to_next_pin",)
        super().__init__(task, scene)
        t = scene.spec.tissue
        self.pin_body = [_id(scene, mujoco.mjtObj.mjOBJ_BODY, t["pin_bodies"][p]) for p in self.pins]
        self.grip_name = [t["grip_bodies"][p] for p in self.pins]
        self.grip_body = [_id(scene, mujoco.mjtObj.mjOBJ_BODY, g) for g in self.grip_name]
        self.targets = [np.asarray(t["targets"][t["pin_goal"][p]], dtype=float) for p in self.pins]
        self.radius = float(t.get("place_radius", 0.005))
        self.grasps = [p for p in scene.proxies if isinstance(p, GraspProxy)]
        self.tool_gap = _id(scene, mujoco.mjtObj.mjOBJ_SITE, f"{getattr(task, 'arm', scene.arms[0])}/grasp")
        self.task_site = scene.task_site

    def bounds(self):
        lo = [0.0, 0.0, 0.0] * len(self.pins) + [0.0]
        hi = [MAX_DISTANCE, 1.0, 1.0] * len(self.pins) + [MAX_DISTANCE]
        return lo, hi

    def _evaluate(self):
        d = self.scene.data
        errors = self.task.pin_errors(self.scene)
        held_names = {g.held for g in self.grasps}
        feats, placed, held = [], [], []
        foot = []
        for k, pin in enumerate(self.pins):
            p = self.scene.to_task(d.xpos[self.pin_body[k]])
            foot.append(p)
            is_held = self.grip_name[k] in held_names
            is_placed = errors[pin] <= self.radius
            feats += [float(np.linalg.norm(p - self.targets[k])), float(is_held), float(is_placed)]
            placed.append(is_placed)
            held.append(is_held)
        n_placed = int(sum(placed))
        self.possible = n_placed == len(self.pins)  # the same criterion as the task's check
        nxt = next((k for k in range(len(self.pins)) if not placed[k]), None)
        if nxt is None:
            feats.append(0.0)
            return feats, 2 * n_placed, 2.0 * n_placed
        to_pin = float(np.linalg.norm(d.site_xpos[self.tool_gap] - d.xpos[self.grip_body[nxt]]))
        feats.append(to_pin)
        if held[nxt]:
            horiz = float(np.linalg.norm((foot[nxt] - self.targets[nxt])[:2]))
            return feats, 2 * n_placed + 1, 2.0 * n_placed + 1.0 + min(closeness(horiz, 0.05), 0.99)
        return feats, 2 * n_placed, 2.0 * n_placed + min(closeness(to_pin), 0.99)


class RunningSutureProgress(TaskProgress):
    feature_names = ("tip_to_entry", "tip_to_exit", "passes", "right_holds_needle", "left_holds_needle", "tip_inside",
                     "jaw_to_needle")
    n_milestones = 3

    def __init__(self, task, scene: Scene):
        super().__init__(task, scene)
        t = scene.spec.tissue
        self.suture = _proxy(scene, SutureProxy)
        self.tip = self.suture.tip
        self.n_points = self.suture.n
        self.n_milestones = self.n_points
        self.entry = [_id(scene, mujoco.mjtObj.mjOBJ_SITE, n) for n in t["pad"]["entry_holes"]]
        self.exit = [_id(scene, mujoco.mjtObj.mjOBJ_SITE, n) for n in t["pad"]["exit_holes"]]
        self.right = _proxy(scene, GraspProxy, t.get("right_arm", scene.arms[0]))
        self.left = _proxy(scene, GraspProxy, t.get("left_arm", scene.arms[-1]))
        self.jaw_gaps = [_id(scene, mujoco.mjtObj.mjOBJ_SITE, f"{arm}/grasp") for arm in scene.arms]
        self.needle_grip = _id(scene, mujoco.mjtObj.mjOBJ_SITE, t["needle"]["grasp_site"])

    def bounds(self):
        return ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [MAX_DISTANCE, MAX_DISTANCE, 16.0, 1.0, 1.0, 1.0, MAX_DISTANCE])

    def _passes(self) -> int:
        """The stitches sewn in order from the first (the needle out of them and the thread through)."""
        c = 0
        for st in self.suture.stitches:
            if st.state != "done" or not st.threaded:
                break
            c += 1
        return c

    def _evaluate(self):
        d = self.scene.data
        c = self._passes()
        self.possible = not any(st.state == "torn" for st in self.suture.stitches)
        tip = d.site_xpos[self.tip]
        rh, lh = self.right.held is not None, self.left.held is not None
        grip = d.site_xpos[self.needle_grip]
        to_needle = min(float(np.linalg.norm(d.site_xpos[g] - grip)) for g in self.jaw_gaps)
        if c >= self.n_points:
            return [0.0, 0.0, float(c), float(rh), float(lh), 0.0, to_needle], c, float(c)
        to_entry = float(np.linalg.norm(tip - d.site_xpos[self.entry[c]]))
        to_exit = float(np.linalg.norm(tip - d.site_xpos[self.exit[c]]))
        inside = self.suture.current == c
        if rh or lh:
            partial = 0.3 + 0.3 * closeness(to_entry, 0.1) + 0.39 * float(inside)
        else:
            partial = 0.3 * closeness(to_needle)
        feats = [to_entry, to_exit, float(c), float(rh), float(lh), float(inside), to_needle]
        return feats, c, c + min(partial, 0.99)


_PROGRESS = {
    "tissue_division": TissueDivisionProgress,
    "clip_deployment": ClipDeploymentProgress,
    "pin_transfer": PinTransferProgress,
    "running_suture": RunningSutureProgress,
}


def progress_for(task, scene: Scene) -> TaskProgress:
    """The :class:`TaskProgress` of ``task`` bound to ``scene``."""
    try:
        cls = _PROGRESS[task.name]
    except KeyError:
        raise LapsimError(f"task {task.name!r} has no environment features; tasks: {', '.join(_PROGRESS)}") from None
    return cls(task, scene)
