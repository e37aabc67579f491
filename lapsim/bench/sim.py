"""Simulation speed: steps per second on one core for every scene, idle and in contact, and the
real-time factor; beside the peer figure of what MuJoCo reaches on two bare 5-DOF instruments.

"In contact": every instrument's tip is driven (joint targets precomputed by IK) a few millimetres
into what it works on -- the duct and the gallbladder on the trainer, the pin pod or the suture pad
on the da Vinci, the platform for the bare robots -- and swept back and forth over it; the mean
number of contacts between an instrument and a movable object or the tissue is reported with each
figure, so that a run without contact shows as such.

"During the oracle run" (not with ``--quick``): every task's scripted oracle performs its task once (subject
S1, operator seed 0, the nominal scene), and the time inside the scene's steps is measured over the whole
performance, beside the real-time factor of the whole run (oracle, IK and recording included). The column
``cpu_real_time_factor`` gives the same physics figure from the CPU time of the stepping thread
(``time.thread_time``) instead of the wall clock, for the peer too: on a machine shared with other jobs the
wall-clock figures fall with the load, the CPU-time ones much less.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from lapsim.sim.scene import Scene, load_scene, scene_names

BARE_INSTRUMENTS_XML = """
<mujoco model="two bare 5-DOF instruments">
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <joint armature="0.05" damping="0.1"/>
    <geom type="capsule" size="0.0025" contype="0" conaffinity="0" density="2000"/>
    <position kp="20" dampratio="1"/>
  </default>
  <worldbody>
    <body name="L" pos="-0.05 0 0.2" euler="0 0.3 0">
      <joint name="L/pitch" axis="1 0 0" range="-1 1"/>
      <joint name="L/yaw" axis="0 1 0" range="-1 1"/>
      <geom type="sphere" size="0.004"/>
      <body name="L/shaft">
        <joint name="L/insertion" type="slide" axis="0 0 -1" range="0 0.2"/>
        <geom fromto="0 0 0.1 0 0 -0.2"/>
        <body name="L/tool" pos="0 0 -0.2">
          <joint name="L/roll" axis="0 0 1" range="-3 3"/>
          <geom type="box" size="0.002 0.002 0.008"/>
          <body name="L/jaw"><joint name="L/handle" axis="1 0 0" range="0 1"/><geom type="box" size="0.002 0.002 0.008"/></body>
        </body>
      </body>
    </body>
    <body name="R" pos="0.05 0 0.2" euler="0 -0.3 0">
      <joint name="R/pitch" axis="1 0 0" range="-1 1"/>
      <joint name="R/yaw" axis="0 1 0" range="-1 1"/>
      <geom type="sphere" size="0.004"/>
      <body name="R/shaft">
        <joint name="R/insertion" type="slide" axis="0 0 -1" range="0 0.2"/>
        <geom fromto="0 0 0.1 0 0 -0.2"/>
        <body name="R/tool" pos="0 0 -0.2">
          <joint name="R/roll" axis="0 0 1" range="-3 3"/>
          <geom type="box" size="0.002 0.002 0.008"/>
          <body name="R/jaw"><joint name="R/handle" axis="1 0 0" range="0 1"/><geom type="box" size="0.002 0.002 0.008"/></body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position joint="L/pitch" ctrlrange="-1 1"/><position joint="L/yaw" ctrlrange="-1 1"/>
    <position joint="L/insertion" ctrlrange="0 0.2" kp="200"/><position joint="L/roll" ctrlrange="-3 3"/>
    <position joint="L/handle" ctrlrange="0 1"/>
    <position joint="R/pitch" ctrlrange="-1 1"/><position joint="R/yaw" ctrlrange="-1 1"/>
    <position joint="R/insertion" ctrlrange="0 0.2" kp="200"/><position joint="R/roll" ctrlrange="-3 3"/>
    <position joint="R/handle" ctrlrange="0 1"/>
  </actuator>
</mujoco>
"""


def _timed(fn, n_steps: int) -> float:
    t0 = time.perf_counter()
    fn(n_steps)
    return time.perf_counter() - t0


def bare_instruments_steps_per_second(n_steps: int = 20000, cpu: bool = False) -> float:
    """Steps per second of the peer model under random targets: per wall-clock second, or with ``cpu``
    per CPU second of this thread."""
    clock = time.thread_time if cpu else time.perf_counter
    m = mujoco.MjModel.from_xml_string(BARE_INSTRUMENTS_XML)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    lo, hi = m.actuator_ctrlrange.T
    mujoco.mj_step(m, d, nstep=200)
    block = 50
    t0 = clock()
    for _ in range(n_steps // block):
        d.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(m, d, nstep=block)
    return (n_steps // block) * block / (clock() - t0)


def _contact_points(scene: Scene) -> dict[str, np.ndarray]:
    """Where each instrument presses (task frame): the tissue for the trainer scenes (the grasper on the
    duct's hold point, the scissors or clip applier on the duct), the pod or pad for the da Vinci; the
    platform under the neutral tips for the bare robots."""
    t = scene.spec.tissue
    arms = scene.arms
    pts: dict[str, np.ndarray] = {}
    if "hold_point" in t:
        pts[arms[0]] = np.asarray(t["hold_point"], dtype=float)
        pts[arms[1]] = np.asarray(t.get("cut_point", t.get("clip_point")), dtype=float)
    elif "pin_start" in t:
        pts[arms[0]] = np.asarray(t["pin_start"]["pin1"], dtype=float) + [0.0, 0.0, 0.004]
        pts[arms[1]] = np.asarray(t["targets"]["N"], dtype=float)
    elif "entry" in t:
        pts[arms[0]] = np.asarray(t["entry"][0], dtype=float)
        pts[arms[1]] = np.asarray(t["entry"][2], dtype=float)
    else:
        for arm in arms:
            pos, _ = scene.tip_pose(arm)
            pts[arm] = np.array([pos[0], pos[1], 0.0])
    return pts


def _contact_program(scene: Scene, n_knots: int = 40, depth: float = 0.004, sweep: float = 0.004):
    """Joint targets (precomputed by IK, so the timed loop is physics only) that drive every tip ``depth``
    into what it presses on and sweep it ``sweep`` back and forth at 0.5 Hz."""
    from lapsim.sim.kinematics import ArmIK

    points = _contact_points(scene)
    plans = {}
    for arm in scene.arms:
        ik = ArmIK(scene.model, arm, frame="task", restarts=2, tol_pos=5e-4)
        base = scene.targets(arm)
        names = scene.joint_names[arm]
        idx = [names.index(n.split("/", 1)[1]) for n in ik.joint_names]
        knots = []
        q0 = None
        for k in range(n_knots):
            phase = 2 * np.pi * k / n_knots
            p = points[arm] + np.array([sweep * np.sin(phase), 0.0, -depth])
            res = ik.solve(p, None, q0=q0, data=scene.data)
            q = base.copy()
            q[idx] = res.q
            knots.append(q)
            q0 = res.q
        plans[arm] = np.array(knots)

    def targets_at(t: float) -> dict[str, np.ndarray]:
        k = int((t * 0.5 % 1.0) * n_knots) % n_knots
        return {arm: plan[k] for arm, plan in plans.items()}

    return targets_at


def _robot_bodies(scene: Scene) -> np.ndarray:
    m = scene.model
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(m.nbody)]
    return np.array([any(n.startswith(a + "/") for a in scene.arms) for n in names])


def tool_contacts(scene: Scene, robot_body: np.ndarray) -> tuple[int, int]:
    """(instrument contacts, of which with movable tissue or props): contacts between an instrument and
    anything else, and those whose other side is a flex or a body not welded to the world."""
    m, d = scene.model, scene.data
    n_any = n_movable = 0
    for i in range(d.ncon):
        c = d.contact[i]
        sides = []
        for k in range(2):
            g = int(c.geom[k])
            if g >= 0:
                b = int(m.geom_bodyid[g])
                sides.append("robot" if robot_body[b] else ("fixed" if int(m.body_weldid[b]) == 0 else "movable"))
            else:
                sides.append("movable")  # a flex (tissue, thread)
        if "robot" in sides and sides != ["robot", "robot"]:
            n_any += 1
            n_movable += "movable" in sides
    return n_any, n_movable


PRESSING_ON = {"laptrainer": "platform", "davinci": "platform", "laptrainer_tissue_division": "duct",
               "laptrainer_clip_deployment": "gallbladder wall + duct", "davinci_pin_transfer": "pin pod",
               "davinci_running_suture": "suture pad"}


def measure_scene(name: str, seconds: float = 2.0, settle: float = 1.0) -> list[dict]:
    """Idle and in-contact steps/s for one scene."""
    rows = []
    scene = load_scene(name)
    dt = scene.timestep
    block = max(1, int(round(0.01 / dt)))  # new targets every 10 ms, as a controller would
    n_blocks = max(1, int(round(seconds / (block * dt))))

    robot_body = _robot_bodies(scene)

    def run(program=None):
        ncon = 0
        nobj = 0
        nmov = 0
        wall = 0.0
        for _ in range(n_blocks):
            t0 = time.perf_counter()
            if program is not None:
                for arm, q in program(scene.time).items():
                    scene.set_targets(arm, q, clip=True)
            scene.step(block)
            wall += time.perf_counter() - t0
            ncon += scene.data.ncon
            a, b = tool_contacts(scene, robot_body)  # outside the timed part
            nobj += a
            nmov += b
        return n_blocks * block / wall, ncon / n_blocks, nobj / n_blocks, nmov / n_blocks

    scene.reset()
    sps, ncon, nobj, nmov = run()
    rows.append({"scene": name, "condition": "idle", "steps_per_s": sps, "real_time_factor": sps * dt,
                 "mean_contacts": ncon, "instrument_contacts": nobj, "with_movable": nmov, "timestep_s": dt,
                 "nv": scene.model.nv})
    scene.reset()
    program = _contact_program(scene)
    for _ in range(int(settle / (block * dt))):  # reach the tissue first (not timed)
        for arm, q in program(scene.time).items():
            scene.set_targets(arm, q, clip=True)
        scene.step(block)
    sps, ncon, nobj, nmov = run(program)
    rows.append({"scene": name, "condition": f"pressing on {PRESSING_ON.get(name, 'props')}", "steps_per_s": sps,
                 "real_time_factor": sps * dt, "mean_contacts": ncon, "instrument_contacts": nobj,
                 "with_movable": nmov, "timestep_s": dt, "nv": scene.model.nv})
    scene.close()
    return rows


def measure_oracle_run(task_name: str) -> dict:
    """Steps/s of a task scene during its oracle's own run (subject S1, operator seed 0, the nominal
    scene): the wall time inside :meth:`Scene.step` (physics and proxies, one core) per step, over the
    whole performance with its grasps, cuts, clips and releases; ``whole_run_real_time_factor`` also
    counts the oracle, the IK and the recording."""
    from lapsim.operators.subjects import Operator, subject
    from lapsim.tasks import get_task
    from lapsim.tasks.base import perform

    task = get_task(task_name)
    scene = task.make_scene(None)
    inner = scene.step
    spent = {"wall": 0.0, "cpu": 0.0, "steps": 0}

    def timed_step(n: int = 1):
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            return inner(n)
        finally:
            spent["wall"] += time.perf_counter() - t0
            spent["cpu"] += time.thread_time() - c0
            spent["steps"] += int(n)

    scene.step = timed_step
    t0 = time.perf_counter()
    demo = perform(task, Operator(subject("S1"), 0), scene=scene)
    whole = time.perf_counter() - t0
    dt = scene.timestep
    sps = spent["steps"] / max(spent["wall"], 1e-12)
    row = {"scene": scene.name, "condition": f"oracle run ({task_name}, {demo.t[-1]:.0f} s, "
           f"{'success' if demo.success else 'FAILED'})", "steps_per_s": sps, "real_time_factor": sps * dt,
           "whole_run_real_time_factor": float(demo.t[-1]) / whole,
           "cpu_real_time_factor": spent["steps"] / max(spent["cpu"], 1e-12) * dt, "mean_contacts": float("nan"),
           "instrument_contacts": float("nan"), "with_movable": float("nan"), "timestep_s": dt, "nv": scene.model.nv}
    scene.close()
    return row


def run(quick: bool = False, seconds: float = 2.0, oracle: bool = True) -> list[dict]:
    seconds = min(seconds, 0.5) if quick else seconds
    rows = []
    peer = bare_instruments_steps_per_second(5000 if quick else 20000)
    peer_cpu = bare_instruments_steps_per_second(5000 if quick else 20000, cpu=True)
    rows.append({"scene": "peer: two bare 5-DOF instruments (plain MuJoCo)", "condition": "random targets",
                 "steps_per_s": peer, "real_time_factor": peer * 0.002, "cpu_real_time_factor": peer_cpu * 0.002,
                 "mean_contacts": 0.0,
                 "instrument_contacts": 0.0, "with_movable": 0.0,
                 "timestep_s": 0.002, "nv": 10})
    for name in scene_names():
        rows.extend(measure_scene(name, seconds=seconds))
    if oracle and not quick:
        from lapsim.tasks import task_names

        rows.extend(measure_oracle_run(t) for t in task_names())
    for r in rows:
        r["vs_bare_instruments"] = r["steps_per_s"] / peer
        r.setdefault("whole_run_real_time_factor", float("nan"))
        r.setdefault("cpu_real_time_factor", float("nan"))
    return rows


COLUMNS = ["scene", "condition", "steps_per_s", "real_time_factor", "cpu_real_time_factor", "whole_run_real_time_factor",
           "mean_contacts",
           "instrument_contacts", "with_movable", "nv", "vs_bare_instruments"]
