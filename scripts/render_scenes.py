"""Render endoscope frames of every task scene at the start, at mid-task and at the end (README pictures).

For every registered task (the two trainer scenes and the two da Vinci scenes) the task's scripted oracle
runs with subject S1, operator seed 0, on the nominal (unjittered) scene; the frame ``start`` is taken
before the first command, the frame ``mid`` at the first command of the middle subtask
(``len(subtasks) // 2``), the frame ``end`` after the last command (the trainer tasks: both instruments
withdrawn, the grasper open). PNGs go to ``--out`` (default docs/images/) as ``<task>_start.png``,
``<task>_mid.png`` and ``<task>_end.png``; ``--camera overview`` renders the trainer's overview camera
instead (the da Vinci scenes are rendered with their own ``endoscope`` camera only).

    MUJOCO_GL=egl .venv/bin/python scripts/render_scenes.py [--out DIR] [--width 480 --height 360]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def render_task(task_name: str, out: Path, width: int, height: int, camera: str) -> list[Path]:
    from PIL import Image

    from lapsim.operators.subjects import Operator, subject
    from lapsim.tasks import get_task
    from lapsim.tasks.base import perform

    task = get_task(task_name)
    scene = task.make_scene(None)
    cam = camera if task.robot == "laptrainer" else "endoscope"
    mid_label = len(task.subtasks) // 2
    written: list[Path] = []
    inner = task.oracle

    def save(tag: str) -> None:
        path = out / f"{task_name}_{tag}.png"
        tmp = path.with_name(f".{path.name}.tmp")
        Image.fromarray(scene.render(cam, width, height)).save(tmp, format="PNG", optimize=True)
        os.replace(tmp, path)  # a reader never sees half a picture
        written.append(path)

    def oracle(scene_, operator):
        taken = False
        for k, cmd in enumerate(inner(scene_, operator)):
            if k == 0:
                save("start")
            if not taken and cmd.label >= mid_label:
                save("mid")
                taken = True
            yield cmd
        save("end")

    task.oracle = oracle
    perform(task, Operator(subject("S1"), 0), scene=scene, jitter_seed=None)
    scene.close()
    return written


def main(argv: list[str] | None = None) -> int:
    from lapsim.tasks import task_names

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--height", type=int, default=360)
    parser.add_argument("--camera", default="endoscope", choices=("endoscope", "overview"))
    parser.add_argument("--task", action="append", help="only these tasks (default: all)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.task or task_names():
        for path in render_task(name, args.out, args.width, args.height, args.camera):
            print(f"{path} ({path.stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
