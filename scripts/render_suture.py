"""Render endoscope frames of the physical running suture (scene ``davinci_running_suture_tissue``, issue 9)
at each phase of one stitch, and time the physics while it sews.

No oracle performs this scene yet, so the stitch is driven through the needle's park weld (the weld that
holds the needle to the pad until a grasp takes it): its relative pose is moved like a mocap target.
The needle is lowered 10 mm to its approach pose, turned about its circle axis at 1.5 rad/s (it presses
on the entry tile, punctures it at 0.7 N, runs under the incision and comes out of the exit tile; its
tail leaves the exit: the stitch is done and the thread runs through both holes), then lifted and drawn
away so that the thread tightens the stitch. Everything that happens is the scene's own physics and
suture proxy; the script only moves the weld and reads the events.

Frames (``--out``, default docs/images/): ``suture_tissue_<phase>.png`` for the phases ``approach``,
``puncture``, ``exit``, ``done`` and ``pulled``. The per-stitch report and the real-time factor of the
stepping (rendering excluded) are printed.

    MUJOCO_GL=egl .venv/bin/python scripts/render_suture.py [--out DIR] [--width 640 --height 480]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SCENE = "davinci_running_suture_tissue"
TURN_RATE = 1.5  # rad/s about the needle's circle axis
TURN = 4.0  # rad: tip to the entry (0.035), entry to exit (1.38), and the whole arc (2.36) past the exit
PULL = (0.0, 0.05, 0.015)  # m (task frame) the needle moves after the stitch, drawing the thread
THREAD_LENGTH = 0.08  # m: short, so that the pull stays in the frame
BLOCK = 5  # steps between two moves of the weld's target (10 ms)
RETRACT = 0.03  # m the tools are drawn back along their shafts before the stitch


def sew(scene, on_phase) -> dict:
    """Drive one stitch as described in the module docstring; ``on_phase(name)`` is called at each phase.
    Returns the stepping time, the simulated time and the events."""
    import mujoco
    import numpy as np

    from lapsim import geometry

    m, d = scene.model, scene.data
    park = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, "needle/park")
    proxy = next(p for p in scene.proxies if type(p).__name__ == "SutureProxy")
    rel_pos, rel_quat = m.eq_data[park, 3:6].copy(), m.eq_data[park, 6:10].copy()
    wall, events, seen = 0.0, [], set()

    def step(n=1):
        nonlocal wall
        t0 = time.perf_counter()
        ev = scene.step(n)
        wall += time.perf_counter() - t0
        for e in ev:
            events.append({"t": round(float(e.time), 4), "kind": e.kind, "detail": e.detail})
            phase = {"puncture": "puncture", "needle_exit": "exit", "stitch_done": "done"}.get(e.kind)
            if phase and phase not in seen:
                seen.add(phase)
                on_phase(phase)

    for arm in scene.arms:  # the tools back off along their shafts, clear of the stitch
        q = scene.targets(arm)
        q[list(scene.joint_names[arm]).index("insertion")] -= RETRACT
        scene.set_targets(arm, q, clip=True)
    step(250)
    on_phase("approach")
    from lapsim.sim.scenes.davinci_tasks import TISSUE_PARK_LIFT

    m.eq_data[park, 5] = rel_pos[2] - TISSUE_PARK_LIFT  # down to the approach pose
    step(200)
    dt = m.opt.timestep
    # the weld's target moves every BLOCK steps (10 ms), as a controller's would
    for k in range(0, int(TURN / (TURN_RATE * dt)) + BLOCK, BLOCK):
        m.eq_data[park, 6:10] = geometry.mj_mulquat(rel_quat, geometry.z_rotation_quat(min(TURN, TURN_RATE * dt * k)))
        step(BLOCK)
    start = m.eq_data[park, 3:6].copy()
    # the park weld's body1 is the pad's base: its frame is the task frame turned by the pad's yaw (0 here)
    n_pull = 1000
    for k in range(0, n_pull + 250, BLOCK):
        m.eq_data[park, 3:6] = start + min(1.0, k / n_pull) * np.asarray(PULL)
        step(BLOCK)
    on_phase("pulled")
    return {"wall_s": wall, "sim_s": float(d.time), "events": events, "report": proxy.report(d),
            "warnings": [int(w.number) for w in d.warning]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "images")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args(argv)

    from PIL import Image

    from lapsim.sim import scenes
    from lapsim.sim.scene import Scene

    args.out.mkdir(parents=True, exist_ok=True)
    scene = Scene(scenes.build(SCENE, thread_length=THREAD_LENGTH))
    written = []

    def save(phase: str) -> None:
        path = args.out / f"suture_tissue_{phase}.png"
        Image.fromarray(scene.render("endoscope", args.width, args.height)).save(path, optimize=True)
        written.append(str(path))

    try:
        result = sew(scene, save)
    finally:
        scene.close()
    result["real_time_factor"] = result["sim_s"] / result["wall_s"]
    result["frames"] = written
    print(json.dumps(result, indent=1, default=float))
    return 0 if not any(result["warnings"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
