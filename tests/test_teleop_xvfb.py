"""lapsim teleop for real, in a window on a virtual X display (Xvfb), driven by key presses (xdotool).

The keys switch to the trainer's left grasper, open its jaws, move the hand with the clutch held (the
tool must stay), move the tip onto the duct's nearest grasp vertex (the presses computed here from
MuJoCo's camera frame), close the jaws (a grasp), and save; the test then loads the set, checks the
motion against the presses, the clutch, jaw, labels and events, and replays the run's input log
headless into the same bytes. Skipped when Xvfb or xdotool is missing, unless
``LAPSIM_REQUIRE_XVFB=1`` (as .ci/run sets it): then their absence fails.
"""

from __future__ import annotations

import contextlib
import os
import select
import shutil
import subprocess
import sys
import time

import mujoco
import numpy as np
import pytest

from lapsim.demos import load_set
from lapsim.sim.proxies import GraspProxy
from lapsim.tasks import get_task

STEP = 0.006
SCALE = 3.0
TASK = "tissue_division"


def _need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        if os.environ.get("LAPSIM_REQUIRE_XVFB") == "1":
            pytest.fail(f"{tool} is missing but LAPSIM_REQUIRE_XVFB=1 (.ci/run installs it: apt-get install xvfb xdotool)")
        pytest.skip(f"{tool} is not installed (apt-get install xvfb xdotool)")
    return path


@pytest.fixture(scope="module")
def display():
    xvfb, _ = _need("Xvfb"), _need("xdotool")
    proc = subprocess.Popen([xvfb, "-displayfd", "1", "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    ready, _, _ = select.select([proc.stdout], [], [], 30)
    if not ready:
        proc.kill()
        pytest.fail("Xvfb did not report its display within 30 s")
    number = proc.stdout.readline().decode().strip()
    yield f":{number}"
    proc.terminate()
    proc.wait(timeout=10)


def _plan() -> tuple[list[str], np.ndarray, np.ndarray]:
    """The key presses up to the grasp, the tool motion they ask for and the hand motion (both in the
    camera frame); the jaws are closed after them."""
    scene = get_task(TASK).make_scene()
    m, d = scene.model, scene.data
    proxy = next(p for p in scene.proxies if isinstance(p, GraspProxy) and p.arm == "left")
    k = int(np.argmin(((d.xpos[proxy.target_ids] - d.site_xpos[proxy.jaw.site]) ** 2).sum(axis=1)))
    cam = d.cam_xmat[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "endoscope")].reshape(3, 3)
    n = np.round(cam.T @ (d.xpos[proxy.target_ids[k]] - d.site_xpos[proxy.jaw.site]) / (STEP / SCALE)).astype(int)
    keys = ["KP_5"]  # the clutch off again after two clutched steps (sent before these)
    for axis, (plus, minus) in enumerate((("KP_6", "KP_4"), ("KP_8", "KP_2"), ("KP_3", "KP_9"))):
        keys += [plus if n[axis] > 0 else minus] * abs(int(n[axis]))
    tool = n * STEP / SCALE
    hand = n * STEP + np.array([0.0, 2 * STEP, 0.0])
    return keys, tool, hand


def _wait_for(proc, text: str, timeout: float, seen: list[str]) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        ready, _, _ = select.select([proc.stdout], [], [], 0.5)
        if ready:
            line = proc.stdout.readline()
            if line:
                seen.append(line)
                if text in line:
                    return
            elif proc.poll() is not None:
                break
    raise AssertionError(f"lapsim teleop never printed {text!r}; output: {''.join(seen)}; "
                         f"stderr: {proc.stderr.read() if proc.poll() is not None else '(running)'}")


def _press(env: dict, *names: str) -> None:
    subprocess.run(["xdotool", "key", "--delay", "60", *names], env=env, check=True, timeout=60)


@contextlib.contextmanager
def _teleop_window(display: str, out, *args: str):
    """``lapsim teleop TASK --out OUT --plain-render ARGS`` on the Xvfb display; yields (process, its env);
    the process is killed on the way out if it is still running."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "WAYLAND_DISPLAY")}
    env["DISPLAY"] = display
    proc = subprocess.Popen([sys.executable, "-m", "lapsim", "teleop", TASK, "--out", str(out), "--plain-render", *args],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield proc, env
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_keys_in_a_real_window_record_a_demonstration(display, tmp_path):
    keys, tool, hand = _plan()
    out = tmp_path / "human"
    seen: list[str] = []
    with _teleop_window(display, out, "--subject", "xdo", "--max-runs", "1") as (proc, env):
        def press(*names: str) -> None:
            _press(env, *names)

        _wait_for(proc, "window open", 90, seen)
        time.sleep(0.5)
        press("F9")
        _wait_for(proc, "run 1 started", 30, seen)
        press("KP_0", "KP_7", "KP_7", "KP_5", "KP_8", "KP_8")  # left arm, jaws open, clutch on, 2 steps up
        time.sleep(1.0)  # clutched long enough to be sampled
        press(*keys)
        time.sleep(1.5)  # the tip arrives (the jaws closing on the way would miss)
        press("KP_1", "KP_1")
        _wait_for(proc, "grasp left", 60, seen)  # printed as the proxy reports it
        time.sleep(1.5)  # a few samples more, whatever the machine's speed
        if os.environ.get("LAPSIM_TELEOP_SCREENSHOT") and shutil.which("import"):
            subprocess.run(["import", "-window", "root", os.environ["LAPSIM_TELEOP_SCREENSHOT"]], env=env, timeout=30)
        press("F12")
        _wait_for(proc, "saved", 60, seen)
        assert proc.wait(timeout=60) == 0, proc.stderr.read()

    demos = load_set(out)
    assert len(demos) == 1 and demos.subjects == ("xdo",)
    d = demos[0]
    a, b = d.arm_index("left"), d.arm_index("right")
    scene = get_task(TASK).make_scene()
    cam = scene.data.cam_xmat[mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_CAMERA, "endoscope")].reshape(3, 3)
    task = scene.data.site_xmat[mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_SITE, "task")].reshape(3, 3)
    R = task.T @ cam  # camera axes in the task frame
    moved = R.T @ (d.tip_pos[-1, a] - d.tip_pos[0, a])
    assert np.abs(moved - tool).max() < 1.5e-3, (moved, tool)  # the grasped duct pulls a little
    assert np.linalg.norm(d.tip_pos[-1, b] - d.tip_pos[0, b]) < 5e-4
    np.testing.assert_allclose(d.master_pos[-1, a], hand, atol=1e-9)  # the device's own pose, clutched steps too
    assert d.clutch[:, a].any() and not d.clutch[-1, a] and not d.clutch[:, b].any()
    lo, hi = scene.joint_range("left")[scene.joint_index("left", "handle")]
    assert d.jaw[:, a].max() > lo + 0.4 * (hi - lo) and d.jaw[-1, a] < lo + 0.2 * (hi - lo)
    assert d.label[0] == 0 and d.label[-1] == 1 and np.all(np.diff(d.label) >= 0)
    assert [(e.kind, e.arm) for e in d.events] == [("grasp", "left")]

    name = d.name
    again = tmp_path / "again"
    r = subprocess.run([sys.executable, "-m", "lapsim", "teleop", "--replay-input", str(out / f"{name}.input.json"),
                        "--out", str(again)], env={k: v for k, v in env.items() if k != "DISPLAY"},
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (again / f"{name}.npz").read_bytes() == (out / f"{name}.npz").read_bytes()


def test_headless_rendering_setting_is_refused_in_one_line(display, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "WAYLAND_DISPLAY"}
    env.update(DISPLAY=display, MUJOCO_GL="egl")
    r = subprocess.run([sys.executable, "-m", "lapsim", "teleop", TASK, "--out", str(tmp_path / "x")], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "MUJOCO_GL=egl" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def _close_window(display: str, window: int) -> None:
    """Ask the window to close as a window manager's close button does: a WM_DELETE_WINDOW client
    message (Xvfb runs no window manager, and this xdotool has no windowquit), sent through libX11."""
    import ctypes
    import ctypes.util

    x11 = ctypes.CDLL(ctypes.util.find_library("X11"))
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
    x11.XInternAtom.restype = ctypes.c_ulong
    x11.XInternAtom.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int]
    x11.XSendEvent.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_int, ctypes.c_long, ctypes.c_void_p]
    x11.XFlush.argtypes = [ctypes.c_void_p]
    x11.XCloseDisplay.argtypes = [ctypes.c_void_p]

    class ClientMessage(ctypes.Structure):  # XClientMessageEvent, padded to sizeof(XEvent)
        _fields_ = [("type", ctypes.c_int), ("serial", ctypes.c_ulong), ("send_event", ctypes.c_int),
                    ("display", ctypes.c_void_p), ("window", ctypes.c_ulong), ("message_type", ctypes.c_ulong),
                    ("format", ctypes.c_int), ("l", ctypes.c_long * 5), ("pad", ctypes.c_long * 12)]

    dpy = x11.XOpenDisplay(display.encode())
    assert dpy, f"cannot open {display}"
    try:
        ev = ClientMessage(type=33, send_event=1, display=dpy, window=window, format=32,  # 33: ClientMessage
                           message_type=x11.XInternAtom(dpy, b"WM_PROTOCOLS", 0))
        ev.l[0] = x11.XInternAtom(dpy, b"WM_DELETE_WINDOW", 0)
        assert x11.XSendEvent(dpy, window, 0, 0, ctypes.byref(ev))
        x11.XFlush(dpy)
    finally:
        x11.XCloseDisplay(dpy)


def test_closing_the_window_during_a_run_keeps_it_under_a_recovery_name(display, tmp_path):
    out = tmp_path / "human"
    seen: list[str] = []
    with _teleop_window(display, out) as (proc, env):
        _wait_for(proc, "window open", 90, seen)
        time.sleep(0.5)
        _press(env, "F9")
        _wait_for(proc, "run 1 started", 30, seen)
        _press(env, "KP_6", "KP_6", "KP_8")
        time.sleep(1.5)  # long enough for a few samples
        ids = subprocess.run(["xdotool", "search", "--name", "MuJoCo"], env=env, capture_output=True, text=True,
                             timeout=30).stdout.split()
        assert ids, "no MuJoCo window found"
        for w in ids:
            _close_window(display, int(w))
        _wait_for(proc, "kept it as", 60, seen)
        assert proc.wait(timeout=60) == 0, proc.stderr.read()
    demos = load_set(out)
    assert len(demos) == 1 and demos[0].name == f"{TASK}_teleop_0000_recovered"
    assert any("1 run(s) saved" in line for line in seen + [proc.stdout.read()])
