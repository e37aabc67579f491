"""The live session: MuJoCo's passive viewer on the task scene, paced to the wall clock.

The physics never runs on the viewer's side. The viewer shows a copy of the model and data (refreshed
at about ``FPS`` frames per second), so neither its mouse perturbations nor its keyboard shortcuts can
reach the simulation; the only input is what the devices report, handed to :class:`TeleopRun` tick
by tick. The loop sleeps to keep simulated time on the wall clock; when the machine is slower the
simulation slows down instead of skipping ticks, so the run stays the same function of its events.
"""

from __future__ import annotations

import copy
import os
import sys
import threading
import time
from pathlib import Path

import mujoco

from lapsim.errors import LapsimError
from lapsim.teleop.bindings import Bindings
from lapsim.teleop.devices import KeyboardDevice, device_class
from lapsim.teleop.session import TeleopRun, save_run

FPS = 30.0


def check_display() -> None:
    """Raise one LapsimError (no GLFW call) when there is no display to open a window on."""
    hint = "; use --replay-input RUN.json to re-drive a saved run without one"
    if sys.platform.startswith("linux") or "bsd" in sys.platform:
        display = os.environ.get("DISPLAY")
        if not display and not os.environ.get("WAYLAND_DISPLAY"):
            raise LapsimError("lapsim teleop needs a display ($DISPLAY and $WAYLAND_DISPLAY are unset)" + hint)
        if display and not os.environ.get("WAYLAND_DISPLAY"):
            import ctypes
            import ctypes.util

            lib = ctypes.util.find_library("X11")
            if lib is None:
                raise LapsimError(f"lapsim teleop needs a display: libX11 is missing, cannot open {display}" + hint)
            x11 = ctypes.CDLL(lib)
            x11.XOpenDisplay.restype = ctypes.c_void_p
            x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
            x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
            handle = x11.XOpenDisplay(display.encode())
            if not handle:
                raise LapsimError(f"lapsim teleop needs a display: cannot open the X display {display!r}" + hint)
            x11.XCloseDisplay(handle)
    elif sys.platform == "darwin" and "mjpython" not in Path(sys.executable).name:
        raise LapsimError("lapsim teleop on macOS runs under mjpython (MuJoCo's viewer needs the main thread): "
                          "mjpython -m lapsim teleop ..." + hint)
    gl = os.environ.get("MUJOCO_GL", "")
    if gl and gl.lower() != "glfw":
        raise LapsimError(f"lapsim teleop opens a window through GLFW, but MUJOCO_GL={gl} selects headless "
                          "rendering: unset MUJOCO_GL (or set it to glfw)" + hint)


def overlay(run: TeleopRun, recording: bool, runs_saved: int, message: str, criteria: dict[str, bool]) -> list:
    """The viewer's text overlay: state (top left), success criteria (bottom left), keys (bottom right)."""
    font = mujoco.mjtFontScale.mjFONTSCALE_150
    grid = mujoco.mjtGridPos
    sub = run.task.subtask_names[run.label] if recording else "-"
    help_rows = run.bindings.help_rows()
    keys = run.bindings.keys
    start, switch = "/".join(keys["start"]) or "-", "/".join(keys["switch_arm"]) or "-"
    rows = [("Task", run.task.name), ("Run", (f"recording #{runs_saved + 1}" if recording
                                             else f"idle ({runs_saved} saved): {start} starts")),
            ("Arm", f"{run.active} ({switch} switches)"), ("Clutch", "HELD: tool ignores the hand" if run.clutch else "off"),
            ("Scale", f"{run.scale:g}:1"), ("Jaw", f"{run.jaw[run.active]:.2f}"),
            ("Subtask", f"{run.label + 1}/{len(run.task.subtasks)} {sub}" if recording else "-"),
            ("Time", f"{run.time:6.1f} s")]
    if message:
        rows.append(("", message))
    crit = [("Success criteria", "")] + [(name, "MET" if ok else "not yet") for name, ok in criteria.items()]
    return [(font, grid.mjGRID_TOPLEFT, "\n".join(r[0] for r in rows), "\n".join(r[1] for r in rows)),
            (font, grid.mjGRID_BOTTOMLEFT, "\n".join(c[0] for c in crit), "\n".join(c[1] for c in crit)),
            (mujoco.mjtFontScale.mjFONTSCALE_100, grid.mjGRID_BOTTOMRIGHT, "\n".join(h[0] for h in help_rows),
             "\n".join(h[1] for h in help_rows))]


def say(text: str) -> None:
    print(f"lapsim teleop: {text}", flush=True)


class _Overlay(threading.Thread):
    """Hands the newest overlay to the viewer on its own thread: ``set_texts`` waits for the viewer's next
    frame, which the 100 Hz control loop must not."""

    def __init__(self, viewer):
        super().__init__(daemon=True, name="lapsim-teleop-overlay")
        self.viewer = viewer
        self.texts = None
        self.cond = threading.Condition()
        self.stopped = False

    def show(self, texts) -> None:
        with self.cond:
            self.texts = texts
            self.cond.notify()

    def run(self) -> None:
        while True:
            with self.cond:
                while self.texts is None and not self.stopped:
                    self.cond.wait()
                if self.stopped:
                    return
                texts, self.texts = self.texts, None
            self.viewer.set_texts(texts)

    def stop(self) -> None:
        with self.cond:
            self.stopped = True
            self.cond.notify()
        self.join(timeout=5)


def plain_model(model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``model`` that software OpenGL draws several times faster: no shadows, reflections or
    multisampling (only the picture changes; the simulation keeps its own model)."""
    m = copy.deepcopy(model)
    m.vis.quality.offsamples = 0
    m.light_castshadow[:] = 0
    m.mat_reflectance[:] = 0
    return m


def run_live(task_name: str, out_dir, *, subject: str = "human", device: str = "keyboard", seed: int | None = None,
             scale: float = 3.0, max_runs: int | None = None, plain: bool = False,
             bindings: Bindings | None = None) -> list[Path]:
    """Open the viewer and record runs into ``out_dir`` until the window closes (or the quit key); returns
    the saved demonstrations' paths. A run in progress when the window closes is saved under a recovery
    name (``NAME_recovered``), marked ``recovered`` in the manifest, and said so on stdout."""
    run = TeleopRun(task_name, seed=seed, subject=subject, device=device, scale=scale, bindings=bindings)
    from lapsim.teleop.session import _existing, _set_fields

    _existing(Path(out_dir), _set_fields(run))  # refuse a wrong folder before the window opens
    keyboard = KeyboardDevice(run.bindings)
    action_of = run.bindings.action_of()
    motion = keyboard if device == "keyboard" else device_class(device)()  # a missing library: one line
    try:
        check_display()
    except LapsimError:
        if motion is not keyboard:
            motion.close()
        raise
    import mujoco.viewer

    s = run.scene
    view_model = plain_model(s.model) if plain else copy.deepcopy(s.model)
    view_data = mujoco.MjData(view_model)
    before = set(threading.enumerate())
    try:
        viewer = mujoco.viewer.launch_passive(view_model, view_data, key_callback=keyboard.key_callback,
                                              show_left_ui=False, show_right_ui=False)
    except Exception as exc:  # GLFW or the platform refused
        raise LapsimError(f"lapsim teleop cannot open the viewer window ({exc}); "
                          "use --replay-input RUN.json to re-drive a saved run headless") from None
    viewer_threads = set(threading.enumerate()) - before
    texts = _Overlay(viewer)
    texts.start()
    viewer.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
    viewer.cam.fixedcamid = run.camera
    saved: list[Path] = []
    recording, message = False, ""
    wall0 = time.perf_counter()
    frame_every = max(1, int(round(1.0 / (FPS * run.dt_ctrl))))
    criteria = run.criteria()
    k = {a: "/".join(run.bindings.keys[a]) or "(unbound)" for a in ("start", "discard", "save", "quit")}
    say(f"window open on {task_name}; keys: {k['start']} start, {k['discard']} discard, {k['save']} save, "
        f"{k['quit']} quit")
    try:
        while viewer.is_running():
            now = time.perf_counter()
            raw = [{"source": "keyboard", "data": d} for d in keyboard.poll()]
            if motion is not keyboard:
                raw += [{"source": device, "data": d} for d in motion.poll()]
            if not recording:
                keys = [action_of.get(e["data"].get("key")) for e in raw if e["source"] == "keyboard"]
                if "quit" in keys:
                    break
                if "start" in keys:
                    run.reset()
                    recording, message, wall0 = True, "", time.perf_counter()
                    say(f"run {len(saved) + 1} started")
                else:
                    time.sleep(1.0 / FPS)
                    _show(viewer, texts, run, recording, len(saved), message, criteria)
                    continue
                raw = []
            for e in raw:
                e["wall"] = now - wall0
            n_events = len(run.scene.events)
            actions = run.tick(raw)
            for ev in run.scene.events[n_events:]:
                say(f"{ev.time:7.2f} s  {ev.kind} {ev.arm} {ev.detail}".rstrip())
            if "quit" in actions and run.finished is None:
                say("quit: the current run is discarded")
                break
            if run.finished == "save":
                try:
                    path = save_run(run, out_dir)
                except LapsimError as exc:
                    message = f"not saved: {exc}"
                    say(message)
                    run.finished = None  # go on with the same run
                    continue
                saved.append(path)
                message = f"saved {path.name}"
                say(f"saved {path} ({len(run.sampler.rows['t'])} samples, subtask {run.label + 1}, "
                    f"{len(run.scene.events)} events, success {run.task.success(run.scene)})")
                recording = False
                run.reset()
                if max_runs is not None and len(saved) >= max_runs:
                    break
            elif run.finished == "discard":
                message = "run discarded"
                say(message)
                recording = False
                run.reset()
            if run.tick_index % frame_every == 0 or not recording:
                criteria = run.criteria()
                _show(viewer, texts, run, recording, len(saved), message, criteria)
            lag = wall0 + run.time - time.perf_counter()
            if recording and lag > 0:
                time.sleep(lag)
        else:  # the window was closed
            if recording and run.finished is None:
                path = _recover(run, out_dir)
                if path is not None:
                    saved.append(path)
    finally:
        texts.stop()
        viewer.close()
        for t in viewer_threads:  # the viewer's thread tears GLFW down; exiting before it ends crashes
            t.join(timeout=10)
        if motion is not keyboard:
            motion.close()
    return saved


def _recover(run: TeleopRun, out_dir) -> Path | None:
    """The run in progress when the window closed, saved as ``NAME_recovered`` (said on stdout)."""
    from lapsim.teleop.session import _existing, _set_fields

    if run.tick_index == 0:
        say("the window closed before the run's first step: nothing to keep")
        return None
    run.finished = "closed"
    try:
        files = _existing(Path(out_dir), _set_fields(run))
        index = 1 + max([int(f.get("index", -1)) for f in files], default=-1)
        path = save_run(run, out_dir, name=f"{run.task.name}_teleop_{index:04d}_recovered", index=index)
    except LapsimError as exc:
        say(f"the window closed during a run ({run.time:.1f} s), which could not be kept: {exc}")
        return None
    say(f"the window closed during a run: kept it as {path} ({run.time:.1f} s; marked 'recovered' in the "
        f"set's manifest)")
    return path


def _show(viewer, texts: _Overlay, run: TeleopRun, recording: bool, runs_saved: int, message: str,
          criteria: dict) -> None:
    with viewer.lock():
        mujoco.mj_copyData(viewer.d, viewer.m, run.scene.data)
    viewer.sync()
    texts.show(overlay(run, recording, runs_saved, message, criteria))
