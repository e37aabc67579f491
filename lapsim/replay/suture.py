"""Learned motions on the physical running suture (issue 9's HMC half, issue 12's suture rows).

On the foam pad (:mod:`lapsim.sim.puncture`) a needle that is in the tissue may only turn about its own
axis, through the hinge the tissue holds it by: a learned tip path replayed as it was recorded (or placed
at the tool tip, Eq. 4 of paper 002) moves the needle a few millimetres off its arc and tears the stitch
(3 N, 0.01 N m). So the needle's arc phases are not played from the learned path; they are confirmed
actions, read from the physics, as grasps and cuts are elsewhere in the closed loop:

- **tail out**: the tool that holds the needle's tip turns it about its own centre, where the needle
  really is (the needle's body pose), until the suture proxy says the stitch is done (the tail has left
  the exit hole); it is turned on a little at a time until then;
- **pull**: the thread is drawn until the stitch's gap has closed or the thread's tension is reached
  (the proxy's gap and tension, every control period);
- **transport**: the move back to the next suture point follows the learned path's shape (the matching
  part of the learned motion, its ends re-anchored: it starts where the tool is and ends where the
  needle must be presented, computed from the needle's real pose and the real grip).

While the needle is in the tissue the machine's hand gives way to the tissue's load as the task's own
oracle does (:class:`lapsim.tasks.running_suture.GivingWay`). The pieces (the turn, the tail out, the
pull, the carry and the grip bookkeeping) are the task's own (:mod:`lapsim.tasks.running_suture`,
:mod:`lapsim.tasks.suture_handling`), driven by a machine operator: no tremor, no drift, no hesitation,
no missed grasp, and the learned motion's duration as its tempo.

:class:`SutureTakeover` is the collaboration wrapper's executor
(:class:`lapsim.envs.collaboration.CollaborationWrapper`, ``executor=``): the robot's takeover of the
automatable subtasks "Pull thread out (LT), move back to the next suture point (LT)".

:class:`SutureController` replays a whole-task model (``lapsim learn --method gmr|keypoints|average``) on the
pad, closed loop (``lapsim replay`` picks it for the running suture): the grasps with their retries, the
insertion along the arc (driven to the puncture, then about the needle's own centre until the exit, backed
out and redone when it did not come out), the handovers, tail-outs and pulls are the task's own confirmed
actions; each transport of a tool between them follows that tool's learned path for the subtask, placed in
the object frames read from the scene, between the learned samples nearest where the tool is and where the
needle must go, in the learned time between them (kept within 0.5-2x the task's own duration).
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from lapsim import geometry
from lapsim.errors import LapsimError
from lapsim.operators.subjects import Operator, subject
from lapsim.replay.closed_loop import ObjectController
from lapsim.sim.scene import Scene
from lapsim.tasks.base import Command
from lapsim.tasks.motion import OracleFailure
from lapsim.tasks.pin_transfer import grasp_proxy
from lapsim.tasks.running_suture import GivingWay, PadPerformance, suture_proxy
from lapsim.tasks.suture_handling import HANDOVER_LIFT, NOMINAL, PSI_HANDOVER, TAIL_CLEAR, UP

#: the phases of the automated subtask (nominal durations, s, of the task's own script) in the order the
#: machine performs them; the learned motion's duration scales them all (its tempo), and the transport
#: follows the part of the learned path that falls in its share of the time
PHASES_MIDDLE = (("tail_out", NOMINAL["pull"]), ("thread", NOMINAL["thread"]), ("pull", 2.5),
                 ("transport", NOMINAL["back"]))
PHASES_LAST = (("tail_out", NOMINAL["pull"]), ("thread", NOMINAL["thread"]), ("transport", NOMINAL["back"]),
               ("pull", 2.5))
TEMPO_RANGE = (0.7, 1.6)  # the machine's tempo (learned duration / nominal) is kept in this range
RT_CLEARANCE = 0.006  # m: the RT's tip this far from the needle before the machine turns it (it has drawn back)
MACHINE_SEED = 0  # the machine operator has no variability; its generator is seeded all the same


def machine_operator(tempo: float = 1.0) -> Operator:
    """The robot as an operator: no tremor, no drift, no hesitation, no missed grasps, ``tempo`` on every
    duration."""
    op = Operator(subject("S1"), MACHINE_SEED, variability=False)
    op.tempo = float(tempo)
    return op


def machine_performance(scene: Scene, control_rate: float, tempo: float = 1.0) -> PadPerformance:
    """The task's performance pieces driven by :func:`machine_operator`; the scene's active script (the
    human operator's, which a collaboration loop hands tools back to) is left as it was."""
    before = getattr(scene, "active_script", None)
    perf = PadPerformance(scene, machine_operator(tempo), control_rate)
    scene.active_script = before
    return perf


def _holds(scene: Scene, arm: str) -> bool:
    return grasp_proxy(scene, arm).held is not None


def _learned_segment(poses: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The learned tip positions (task frame) between the fractions s0 and s1 of the motion."""
    n = poses.shape[0]
    a = int(np.floor(s0 * (n - 1)))
    b = max(a + 1, int(np.ceil(s1 * (n - 1))))
    return np.asarray(poses[a:b + 1, :3], dtype=float)


def reanchored_path(shape: np.ndarray, start, goal):
    """A path function s -> (pos, quat) with the learned ``shape``'s deviation from its own chord, laid
    between ``start`` and ``goal`` (each ``(pos, quat)``): the ends are where the tool is and where it must
    be, the detour in between is the learned one; the orientation is the slerp of the two."""
    shape = np.asarray(shape, dtype=float)
    u = np.linspace(0.0, 1.0, shape.shape[0])
    chord = shape[0] + u[:, None] * (shape[-1] - shape[0])
    dev = shape - chord
    p0, q0 = np.asarray(start[0], float), np.asarray(start[1], float)
    p1, q1 = np.asarray(goal[0], float), np.asarray(goal[1], float)

    def path(s: float):
        d = np.array([np.interp(s, u, dev[:, k]) for k in range(3)])
        return p0 + s * (p1 - p0) + d, geometry.slerp_nlerp(q0, q1, float(s))
    return path


class SutureTakeover:
    """The robot's takeover of the running suture's automatable subtasks (pair i: stitch i's "Pull thread out
    (LT), move back to the next point (LT)"), for :class:`lapsim.envs.collaboration.CollaborationWrapper`.

    :meth:`ready` confirms a recognised completion from the physics; :meth:`start` returns the machine's
    commands (see the module docstring). ``failures`` collects why a takeover stopped short."""

    def __init__(self, control_rate: float = 100.0):
        self.control_rate = float(control_rate)
        self.failures: list[str] = []

    def ready(self, scene: Scene, pair: int) -> str:
        """``"now"`` when stitch ``pair``'s needle has come out of the exit (or the stitch is done and the
        needle not yet taken back) with the LT holding it alone; ``"wait"`` before that (the RT still holds
        it, or the tip is not out yet); ``"past"`` when the subtask is over (the RT has the needle again, the
        next stitch has begun, or the stitch tore)."""
        proxy = suture_proxy(scene)
        t = scene.spec.tissue
        if pair >= len(proxy.stitches):
            return "past"
        st = proxy.stitches[pair]
        lt, rt = _holds(scene, t["left_arm"]), _holds(scene, t["right_arm"])
        if st.state == "torn":
            return "past"
        if st.state == "open":
            return "wait"
        if st.state == "inserted":
            return "now" if (st.exit is not None and lt and not rt and self._clear(scene)) else "wait"
        nxt = proxy.stitches[pair + 1] if pair + 1 < len(proxy.stitches) else None
        if rt or not lt or (nxt is not None and nxt.state != "open"):
            return "past"
        return "now"

    def _clear(self, scene: Scene) -> bool:
        """Whether the RT's tip is ``RT_CLEARANCE`` or more from every point of the needle's wire (it has
        let go and drawn back, so the needle's turn does not knock it)."""
        rt = scene.spec.tissue["right_arm"]
        nd = scene.spec.tissue["needle"]
        c, R = scene.body_pose(nd["body"], matrix=True)
        phi = np.linspace(0.0, float(nd["arc"]), 25)
        r = float(nd["radius"])
        wire = c + (R @ np.stack([r * np.cos(phi), r * np.sin(phi), np.zeros_like(phi)])).T
        tip = scene.tip_pose(rt)[0]
        return float(np.min(np.linalg.norm(wire - tip, axis=1))) >= RT_CLEARANCE

    def start(self, scene: Scene, pair: int, arm: str, poses: np.ndarray, duration: float) -> Iterator[Command]:
        """The machine's commands for stitch ``pair``, ``arm`` the LT; ``poses`` the learned motion placed at
        the tip (task frame, (tau, 7) or (tau, 3)), ``duration`` its length (s)."""
        lt = scene.spec.tissue["left_arm"]
        if arm != lt:
            raise LapsimError(f"{scene.name}: the suture's automated subtasks are the left tool's ({lt}), not {arm}'s")
        last = pair + 1 >= len(suture_proxy(scene).stitches)
        phases = PHASES_LAST if last else PHASES_MIDDLE
        nominal = sum(d for _, d in phases)
        tempo = float(np.clip(duration / nominal, *TEMPO_RANGE))
        perf = machine_performance(scene, self.control_rate, tempo)
        way = GivingWay(perf)
        perf.pad_push = way.pad_push
        return self._guarded(way.run(self._script(perf, pair, phases, np.asarray(poses, float), last)), scene, pair)

    def _guarded(self, commands: Iterator[Command], scene: Scene, pair: int) -> Iterator[Command]:
        try:
            yield from commands
        except OracleFailure as exc:
            self.failures.append(f"takeover of stitch {pair + 1}: {exc}")

    def _script(self, perf: PadPerformance, i: int, phases, poses: np.ndarray, last: bool) -> Iterator[Command]:
        scene, sc, needle, lt = perf.scene, perf.sc, perf.needle, perf.lt
        proxy = suture_proxy(scene)
        label = 2 * i + 1
        sc.automatic = {lt: True}
        perf._measure_grip(scene, needle, lt)
        total = sum(d for _, d in phases)
        bounds = np.cumsum([0.0] + [d for _, d in phases]) / total
        share = {name: (float(bounds[k]), float(bounds[k + 1])) for k, (name, _) in enumerate(phases)}
        along = np.asarray(scene.spec.tissue["pad"]["incision_dir"], float)
        if proxy.stitches[i].state == "inserted":
            psi_out = needle.tail_exit_psi() + TAIL_CLEAR
            yield from perf._spin(sc, needle, lt, perf._to_psi(needle, i, psi_out), NOMINAL["pull"], label)
            yield from perf._tail_out(sc, needle, i, label)
        c, R = needle.pose()
        a, _, _ = needle.axes(i)
        yield from perf._carry(sc, lt, (c + 0.022 * UP + 0.008 * a, R), NOMINAL["thread"], label, deviation=0.5)
        if not last:
            yield from perf._pull(sc, scene, i, UP + 0.5 * along, label)
            goal_needle = needle.insertion_pose(i + 1, PSI_HANDOVER, lift=HANDOVER_LIFT + 0.010)
        else:
            end = np.asarray(scene.spec.tissue["end"], float)
            goal_needle = (end + 0.03 * UP, needle.pose()[1])
        p_goal, R_goal = perf._tool_for(lt, goal_needle)
        start = sc.commanded_pose(lt)
        s0, s1 = share["transport"]
        shape = _learned_segment(poses, s0, s1)
        path = reanchored_path(shape, start, (p_goal, geometry.mj_mat2quat(R_goal)))
        yield from sc.follow({lt: path}, sc.op.duration(NOMINAL["back"]), label)
        if last:
            yield from perf._pull(sc, scene, i, UP + 0.5 * along, label)
        else:
            yield from sc.hold(0.1, label)


def takeover_for(task_name: str, control_rate: float = 100.0) -> SutureTakeover | None:
    """The physics-confirmed takeover of ``task_name``'s automated subtasks (the running suture's), or None
    where the learned motion is played as it is (Eq. 4)."""
    return SutureTakeover(control_rate) if task_name == "running_suture" else None


# ---------------------------------------------------------------------------------------- whole-task replay
def _nearest(path: np.ndarray, p: np.ndarray, lo: int = 0) -> int:
    return lo + int(np.argmin(np.linalg.norm(path[lo:] - p, axis=1)))


class _LearnedPerformance(PadPerformance):
    """The task's performance pieces with the tools' transports taken from the learned paths: each carry of a
    tool follows the part of that tool's learned path (for this subtask, placed in the scene's object frames
    by the closed loop) between the samples nearest where the tool is and where it must go, re-anchored at
    both ends, in the learned time between those samples. A carry for which the learned path has no such
    part (under ``MIN_SAMPLES`` samples between them, or ends in the wrong order) is the task's own move."""

    MIN_SAMPLES = 3
    TIME_RANGE = (0.5, 2.0)  # the learned time of a carry is kept within these factors of the task's own

    def __init__(self, controller: "SutureController", scene: Scene, control_rate: float):
        super().__init__(scene, machine_operator(), control_rate)
        self.controller = controller
        self.learned: dict[tuple[int, str], tuple[np.ndarray, float]] = {}
        self.n_learned = 0
        self.n_own = 0

    def _learned_path(self, label: int, arm: str):
        key = (label, arm)
        if key not in self.learned:
            part = self.controller.parts.get(label, {}).get(arm)
            if part is None:
                self.learned[key] = None
            else:
                u = np.linspace(0.0, 1.0, 101)
                pos, _, _ = self.controller._predict(arm, part, self.scene.tip_pose(arm), u)
                self.learned[key] = (pos, float(part.info["duration_s"]))
                self.controller.planned[arm].append((self.scene.time, label, part.info["frame"], None, pos.copy()))
        return self.learned[key]

    def _carry(self, sc, arm, needle_pose, nominal, label, others=None, detour=None, **kw):
        learned = None if others else self._learned_path(label, arm)
        if learned is not None:
            pos, duration = learned
            p_goal, R_goal = self._tool_for(arm, needle_pose)
            start = sc.commanded_pose(arm)
            i0 = _nearest(pos, start[0])
            i1 = _nearest(pos, p_goal, i0)
            if i1 - i0 + 1 >= self.MIN_SAMPLES:
                own = sc.op.duration(nominal)
                t = float(np.clip((i1 - i0) / (pos.shape[0] - 1) * duration, *(f * own for f in self.TIME_RANGE)))
                path = reanchored_path(pos[i0:i1 + 1], start, (p_goal, geometry.mj_mat2quat(R_goal)))
                try:
                    commands = list(sc.follow({arm: path}, t, label))
                except OracleFailure:  # the learned detour leaves the reach (no target was sent): the task's own move
                    commands = None
                if commands is not None:
                    self.n_learned += 1
                    yield from commands
                    return
        self.n_own += 1
        yield from super()._carry(sc, arm, needle_pose, nominal, label, others=others, detour=detour, **kw)


class SutureController(ObjectController):
    """The closed-loop replay of a whole-task model on the physical running suture (``lapsim replay``; see the
    module docstring): the needle's grasps, insertions (puncture, the drive along the arc, the exit), handovers,
    tail-outs and pulls are the task's confirmed actions, read from the physics; the transports between them
    follow the learned paths, placed in the object frames read from the scene (the closed loop's
    :meth:`lapsim.replay.closed_loop.ObjectController._predict`), with the learned timing. ``carries`` counts
    the transports that followed a learned path and those that fell back to the task's own move.
    ``stop_after``: end the replay after this subtask (a short run, e.g. the first stitch: subtask 1)."""

    def __init__(self, task, bundle, scene, *, stop_after: int | None = None, **kw):
        super().__init__(task, bundle, scene, **kw)
        if stop_after is not None and (not isinstance(stop_after, (int, np.integer)) or stop_after < 0):
            raise LapsimError(f"SutureController: stop_after must be a subtask index >= 0, got {stop_after!r}")
        self.stop_after = stop_after
        self.carries = {"learned": 0, "own": 0}

    def run(self) -> dict:
        scene = self.scene
        self.parts: dict[int, dict] = {}
        for p in self.bundle.parts:
            self.parts.setdefault(int(p.subtask), {})[p.arm] = p
        failure: list[str] = []
        perf = _LearnedPerformance(self, scene, self.task.control_rate)
        way = GivingWay(perf)
        perf.pad_push = way.pad_push

        def play() -> None:
            try:
                for cmd in way.run(perf.run()):
                    if self.stop_after is not None and cmd.label > self.stop_after:
                        break
                    self._control_step({arm: np.asarray(q, float) for arm, q in cmd.targets.items()}, None,
                                       int(cmd.label))
            except OracleFailure as exc:
                failure.append(str(exc))

        out = self._run_guarded(play)
        self.carries = {"learned": perf.n_learned, "own": perf.n_own}
        if failure and out["reason"] is None:
            out["completed"], out["reason"] = False, failure[0]
        return out
