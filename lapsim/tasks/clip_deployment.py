"""Clip deployment on the robotic laparoscopic trainer (paper 000, "Experiment and analysis").

The left grasper grabs the gallbladder (the wall membrane) and holds it up, presenting the cystic
duct; the right clip applier approaches the duct, opens, closes on it inside the marked clip zone to
deploy a clip, and retracts; at the end the grasper lets go of the gallbladder and both instruments
draw back toward their trocars ("Release and withdraw", as a real demonstration ends). Success: a clip
attached to the duct inside the marked zone, judged from the physics state (the clip's weld to a duct
vertex is on, and the clip's position projected on the duct as it is now lies inside the zone's
arc-length interval), and no clip on the cystic artery or on nothing.

The oracle is closed loop, like :mod:`lapsim.tasks.tissue_division`'s: it reads where the membrane and
the duct are before each approach, checks the grasp and retries after a miss, checks that a clip went
on and closes again if none did. The subject's ``swing_scale`` scales the instruments' approach and
retraction swings (the paper's Subject 2 keeps them tighter than Subject 3).
"""

from __future__ import annotations

from typing import Iterator

import mujoco
import numpy as np

from lapsim.operators.subjects import Operator
from lapsim.sim.proxies import ClipProxy, GraspProxy
from lapsim.sim.scene import Scene
from lapsim.tasks.base import Command, Subtask, Task
from lapsim.tasks.motion import OracleFailure, Script
from lapsim.tasks.tissue_division import (Instrument, across, arc_of_point, close_in, duct_points, find_proxy, move,
                                          point_at_arc, release_and_withdraw, wrap_near)


def clip_positions(scene: Scene) -> list[tuple[str, float, float, bool]]:
    """(clip body, normalised rest arc position along the duct from the gallbladder end, distance (m)
    from the duct's axis, attached) of every clip of the applier, from the physics state: the clip
    body's position projected on the duct as it lies now; attached means that one of the clip's welds
    to a duct vertex is on."""
    m, d = scene.model, scene.data
    handles = scene.spec.tissue["duct"]
    duct = handles.bind(m)
    pts = duct_points(scene, duct)
    out = []
    for clip in scene.spec.tissue["clips"]:
        body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, clip)
        welds = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"{clip}/on:{v}") for v in handles.vertex_bodies]
        attached = any(w >= 0 and bool(d.eq_active[w]) for w in welds)
        arc, dist = arc_of_point(pts, handles.rest_lengths, scene.to_task(d.xpos[body]))
        out.append((clip, arc / handles.length, dist, attached))
    return out


#: how far beyond the duct's surface a clip may be and still count as on the duct (m)
ON_DUCT = 0.002
#: the oracle aims its clip inside the middle of the clip zone, this fraction of the zone's width in from
#: each end
AIM_MARGIN = 0.25
#: how near (m) the applier's jaw-gap centre must be to its aim point on the live duct before it closes:
#: a closure with the duct out of the clip's reach spends the clip off the duct (a task error)
AIM_WITHIN = 0.0012


def clip_aim(scene: Scene, gap_at=None, n: int = 13) -> float:
    """Where the oracle aims its clip (normalised rest arc length from the gallbladder end): of the duct
    vertices in the middle of the clip zone (:data:`AIM_MARGIN` in from each end; a squeezing clip goes
    onto the nearest vertex, so aiming at one keeps the clip where it was aimed), or of ``n`` points evenly
    there when no vertex is, the one where the applier's jaw-gap centre (``gap_at(s)``, task frame; default
    the duct's axis) is farthest from the cystic artery as the tissue lies now (the artery runs beside
    the duct and converges on it toward the gallbladder neck). The zone's centre (or the vertex nearest
    it) in a scene without a physical artery."""
    tissue = scene.spec.tissue
    lo, hi = tissue["clip_zone"]
    handles = tissue["duct"]
    m = AIM_MARGIN * (hi - lo)
    vertices = np.cumsum(handles.rest_lengths)[:-1] / handles.length
    grid = vertices[(vertices >= lo + m) & (vertices <= hi - m)]
    if grid.size == 0:
        grid = np.linspace(lo + m, hi - m, n)
    if "artery" not in tissue:
        return float(grid[int(np.argmin(np.abs(grid - 0.5 * (lo + hi))))])
    vessel = tissue["artery"]
    if gap_at is None:
        pts = duct_points(scene, handles.bind(scene.model))

        def gap_at(s):
            return point_at_arc(pts, handles.rest_lengths, s)[0]

    apts = scene.to_task(vessel.bind(scene.model).points(scene.data))
    clearance = [arc_of_point(apts, vessel.rest_lengths, gap_at(s))[1] for s in grid]
    return float(grid[int(np.argmax(clearance))])


#: the fraction of the clip's reach within which the oracle closes the applier (else it backs off and comes
#: again): S3 seeds 5 and 29 closed at 6.0-6.4 mm of a 6 mm reach and spent the clip off the duct
REACH_MARGIN = 0.75


def _beyond_reach(scene: Scene, clip: ClipProxy) -> bool:
    """The duct's axis is farther from the applier's jaw-gap centre than :data:`REACH_MARGIN` of the clip's
    reach (the clip proxy's ``radius``; aimed right, it is a duct radius off): the duct may slip out of
    reach while the jaws close, and a closure off it is a misplaced clip (read from the physics state)."""
    centre = scene.data.site_xpos[clip.jaw.site]
    return clip.duct.nearest_link(scene.data, centre, intact_only=False)[2] > REACH_MARGIN * clip.spec.radius


def clip_errors(scene: Scene) -> list[str]:
    """The task errors of the performance: one entry per ``clip_error`` event (a clip closed on the
    artery or on nothing; only scenes built with ``artery=True`` report them), its detail string."""
    return [e.detail for e in scene.events if e.kind == "clip_error"]


class ClipDeployment(Task):
    """The left grasper holds the gallbladder; the right clip applier clips the duct in the marked zone."""

    name = "clip_deployment"
    scene_name = "laptrainer_clip_deployment"
    robot = "laptrainer"
    rate = 8.3
    control_rate = 100.0
    subtasks = (
        Subtask("Approach gallbladder"),
        Subtask("Grasp and hold gallbladder"),
        Subtask("Approach duct with clip applier"),
        Subtask("Open clip applier"),
        Subtask("Deploy clip"),
        Subtask("Retract"),
        Subtask("Release and withdraw"),
    )
    max_duration = 120.0

    #: nominal durations (s) of the motions, before the operator's tempo and per-subtask factors
    nominal_s = {"approach": 4.6, "descend": 1.6, "close": 0.7, "reaim": 1.4, "lift": 2.4, "hold": 1.2,
                 "applier": 5.0, "open": 0.9, "advance": 1.8, "fire": 0.6, "refire": 1.0, "back": 1.0,
                 "retract": 3.2, "rest": 0.8}
    grasper_open = 0.8   # rad
    applier_open = 0.7   # rad
    lift = 0.008         # how far the grasper draws the gallbladder up and toward the operator (m)

    def criteria(self, scene: Scene) -> dict[str, bool]:
        """A clip attached to the duct (on its axis, within 2 mm of its surface) inside the marked
        clip zone, and no clip on the artery or off the duct (:func:`clip_errors`)."""
        lo, hi = scene.spec.tissue["clip_zone"]
        near = scene.spec.tissue["duct"].radius + ON_DUCT
        attached = [(s, dist) for _, s, dist, on in clip_positions(scene) if on]
        return {"clip attached": bool(attached), "clip on the duct": any(dist <= near for _, dist in attached),
                "clip in the zone": any(dist <= near and lo <= s <= hi for s, dist in attached),
                "no misplaced clip": not clip_errors(scene)}

    # ------------------------------------------------------------------------------------ oracle
    def oracle(self, scene: Scene, operator: Operator) -> Iterator[Command]:
        APPROACH, GRASP, APPLIER, OPEN, DEPLOY, RETRACT, RELEASE = range(7)
        T = self.nominal_s
        op = operator
        s = Script(scene, op, self.control_rate)
        left, right = Instrument(scene, s, "left"), Instrument(scene, s, "right")
        tissue = scene.spec.tissue
        handles = tissue["duct"]
        duct = handles.bind(scene.model)
        membrane = tissue["membrane"].bind(scene.model)
        nu, nv = tissue["membrane"].shape
        grasp = find_proxy(scene, GraspProxy, "left")
        clip = find_proxy(scene, ClipProxy, "right")
        swing = op.swing_scale
        r = handles.radius
        up = np.array([0.0, 0.0, 1.0])
        wall = set(tissue["membrane"].free_vertex_bodies)
        k_hold = tissue["membrane"].vertex_bodies.index(tissue["hold_body"])
        i0, j0 = k_hold % nu, k_hold // nu

        def wall_points() -> np.ndarray:
            P = membrane.vertex_positions(scene.data)
            return np.array([scene.to_task(p) for p in P.reshape(-1, 3)]).reshape(P.shape)

        def grasp_pose(offset=np.zeros(3)):
            P = wall_points()
            p_v = P[j0, i0]
            du = P[j0, min(i0 + 1, nu - 1)] - P[j0, max(i0 - 1, 0)]
            dv = P[min(j0 + 1, nv - 1), i0] - P[max(j0 - 1, 0), i0]
            n = np.cross(du, dv)
            n /= np.linalg.norm(n)
            if n @ (left.fulcrum - p_v) < 0:  # the face toward the instruments
                n = -n
            shaft = left.shaft(p_v)
            # the moving jaw opens toward the wall, the fixed jaw stays on the near side of it
            y = -(n - shaft * (n @ shaft))
            y /= np.linalg.norm(y)
            ang = op.approach_angles()
            gap = p_v + 0.002 * n + offset
            tip = left.tip_for_gap(gap)
            pre = left.tip_for_gap(gap, back=0.012) + 0.008 * n + 0.012 * np.array([ang[1], -ang[0], 0.0])
            q = s.solve("left", tip)
            roll = wrap_near(left.roll_for(q, y) + float(ang[2]), float(s.q["left"][left.roll_index]))
            return tip, pre, roll, n

        # ---------------------------------------------------------------- approach the gallbladder
        yield from s.hesitate(APPROACH)
        tip, pre, roll, n = grasp_pose()
        yield from move(s, {"left": (pre,)}, T["approach"], APPROACH,
                        detour={"left": np.array([-0.016, -0.010, 0.016])}, roll={"left": roll},
                        jaws={"left": (self.grasper_open, 0.45, 0.9)})

        # ---------------------------------------------------------------- grasp (retry on a miss), hold up
        label = APPROACH
        for attempt in range(4):
            miss = attempt < 3 and op.misses_grasp()
            offset = np.zeros(3)
            if miss:  # aim beside the wall: off along its face normal, out of the capture radius
                off = op.miss_offset(grasp.spec.capture_radius)
                offset = n * np.linalg.norm(off)
            tip, pre, roll, n = grasp_pose(offset)
            if attempt > 0:
                yield from move(s, {"left": (pre,)}, T["reaim"], label, roll={"left": roll},
                                jaws={"left": (self.grasper_open, 0.0, 0.5)})
            yield from move(s, {"left": (tip,)}, T["descend"], label, roll={"left": roll})
            if not miss:
                yield from close_in(s, left, lambda: wall_points()[j0, i0], label, 0.6 * grasp.spec.capture_radius)
            label = GRASP
            yield from s.jaw({"left": 0.0}, T["close"], label)
            yield from s.hold(0.25, label)
            if grasp.held in wall:
                break
            yield from s.jaw({"left": self.grasper_open}, T["close"], label)
            yield from s.hesitate(label)
        else:
            raise OracleFailure(f"{scene.name}: the grasper did not take the gallbladder after 4 attempts")
        p_lift = s.commanded_tip("left") + self.lift * (0.5 * n + up) / np.linalg.norm(0.5 * n + up)
        yield from move(s, {"left": (p_lift,)}, T["lift"], GRASP)
        yield from s.hold(op.duration(T["hold"]), GRASP)
        if grasp.held is None:
            raise OracleFailure(f"{scene.name}: the gallbladder slipped out of the grasper")

        # ---------------------------------------------------------------- the clip applier approaches the duct
        def gap_at(s_at: float) -> tuple[np.ndarray, np.ndarray]:
            """The jaw-gap centre that closes the applier across the duct at arc ``s_at``, and the
            jaw-opening direction there (the fixed jaw on the side toward the operator)."""
            pts = duct_points(scene, duct)
            p_c, tangent = point_at_arc(pts, handles.rest_lengths, s_at)
            y = across(tangent, right.shaft(p_c))
            if y @ np.array([0.0, -1.0, 0.0]) < 0:
                y = -y
            return p_c - (r + 0.0005) * y, y

        # chosen once, with the gallbladder held up: where the jaws stay clearest of the artery
        s_clip = clip_aim(scene, lambda s_at: gap_at(s_at)[0])

        def clip_pose(back: float):
            gap, y = gap_at(s_clip)
            ang = op.approach_angles()
            tip = right.tip_for_gap(gap, back=back)
            q = s.solve("right", right.tip_for_gap(gap))
            roll = wrap_near(right.roll_for(q, y) + float(ang[2]), float(s.q["right"][right.roll_index]))
            return tip, roll

        yield from s.hesitate(APPLIER)
        pre_c, roll_c = clip_pose(back=0.014)
        yield from move(s, {"right": (pre_c,)}, T["applier"], APPLIER,
                        detour={"right": np.array([0.016, -0.008, 0.018])}, roll={"right": roll_c})

        # ---------------------------------------------------------------- open the applier
        yield from s.jaw({"right": self.applier_open}, T["open"], OPEN)
        yield from s.hesitate(OPEN)

        # ---------------------------------------------------------------- deploy the clip (close again if none went on)
        n_before = len(clip.applied)
        tip_c, roll_c = clip_pose(back=0.0)
        yield from move(s, {"right": (tip_c,)}, T["advance"], DEPLOY, roll={"right": roll_c})
        for attempt in range(4):
            # the duct gives way under the fixed jaw: follow it until the jaws straddle the aim point
            yield from close_in(s, right, lambda: gap_at(s_clip)[0], DEPLOY, AIM_WITHIN, tries=3)
            if _beyond_reach(scene, clip):  # closing now would spend the clip off the duct: back off, come again
                pre_c, roll_c = clip_pose(back=0.014)
                yield from move(s, {"right": (pre_c,)}, T["refire"], DEPLOY, roll={"right": roll_c})
                tip_c, roll_c = clip_pose(back=0.0)
                yield from move(s, {"right": (tip_c,)}, T["advance"], DEPLOY, roll={"right": roll_c})
                continue
            yield from s.jaw({"right": 0.0}, T["fire"], DEPLOY)
            yield from s.hold(0.25, DEPLOY)
            if len(clip.applied) > n_before:
                break
            yield from s.jaw({"right": self.applier_open}, T["fire"], DEPLOY)
            tip_c, roll_c = clip_pose(back=0.0)
            yield from move(s, {"right": (tip_c,)}, T["refire"], DEPLOY, roll={"right": roll_c})
        else:
            raise OracleFailure(f"{scene.name}: the clip applier did not put a clip on the duct after 4 closures")

        # ---------------------------------------------------------------- retract: open off the clip, back out
        yield from s.hesitate(RETRACT)
        back = s.commanded_tip("right") - 0.008 * right.shaft(s.commanded_tip("right"))
        yield from move(s, {"right": (back,)}, T["back"], RETRACT, jaws={"right": (0.45, 0.0, 0.4)})
        p_r = s.commanded_tip("right") + swing * np.array([0.016, -0.012, 0.022])
        p_l = s.commanded_tip("left") + swing * np.array([-0.004, -0.006, 0.006])
        yield from move(s, {"right": (p_r,), "left": (p_l,)}, T["retract"], RETRACT,
                        detour={"right": np.array([0.008, 0.0, 0.008])}, jaws={"right": (0.0, 0.5, 1.0)})

        # ---------------------------------------------------------------- let go of the gallbladder, withdraw both
        yield from s.hesitate(RELEASE)
        yield from release_and_withdraw(s, (left, right), RELEASE, "left", self.grasper_open)
        yield from s.hold(op.duration(T["rest"]), RELEASE)
