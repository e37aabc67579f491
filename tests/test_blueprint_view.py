"""The recordings as a reviewer opens them: the blueprint's structure (always) and a screenshot of Rerun's web
viewer in headless Chromium (opt-in: LAPSIM_BLUEPRINT_SCREENSHOT=1, with Chromium installed; it takes 1-5 min).

The screenshot was unreliable while it was taken by ``chromium --screenshot --virtual-time-budget``: virtual
time runs ahead of the viewer's stream, so the page was shot at "Loading Application Bundle... 100%" or with
the endoscope pane's loading dots. It is now taken in real time over the DevTools protocol (a pipe, standard
library only), polled until the views are drawn."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest


def _views(node, out):
    """(kind, origin, name) of every view below a blueprint container, depth first."""
    kind = type(node).__name__
    if hasattr(node, "contents") and not hasattr(node, "origin"):  # a container
        for child in node.contents:
            _views(child, out)
    else:
        out.append((kind, str(getattr(node, "origin", "")), str(getattr(node, "name", ""))))
    return out


def test_blueprint_holds_the_views_a_reviewer_needs():
    from lapsim.review import Layout, default_blueprint

    bp = default_blueprint(Layout(arms=["left", "right"], camera="endoscope", theta=True, mode=True, subtask=True,
                                  object_paths=True))
    views = _views(bp.root_container, [])
    kinds = {(k, o) for k, o, _ in views}
    assert ("Spatial3DView", "/world") in kinds  # the 3-D scene with the planned and executed paths
    assert ("Spatial3DView", "/objects") in kinds  # the paths in the object frames
    assert ("Spatial2DView", "/endoscope") in kinds
    for origin in ("/plots/theta", "/plots/mode", "/plots/subtask", "/plots/joints/left", "/plots/joints/right",
                   "/plots/tip/left", "/plots/tip/right"):
        assert ("TimeSeriesView", origin) in kinds, origin
    names = [n for _, _, n in views]
    assert len(set(names)) == len(names)  # every view titled, none twice
    # without the optional parts, no empty views
    plain = _views(default_blueprint(Layout(arms=["psm1"])).root_container, [])
    assert {o for _, o, _ in plain} == {"/world", "/log", "/plots/joints/psm1", "/plots/tip/psm1"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _cdp_pipe(browser: str, profile: str):
    """Chromium headless driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: commands in
    on fd 3, answers out on fd 4, each JSON message ended by a NUL byte), standard library only; returns the
    process and ``call(method, session=None, **params) -> result``."""
    import json

    to_r, to_w = os.pipe()
    from_r, from_w = os.pipe()

    def child():  # copy the pipe ends to fds 3 and 4 (via fds above 4, so that dup2 always clears close-on-exec)
        a, b = os.dup(to_r), os.dup(from_w)
        os.dup2(a, 3)
        os.dup2(b, 4)

    proc = subprocess.Popen([browser, "--headless=new", "--no-sandbox", f"--user-data-dir={profile}",
                             "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                             "--remote-debugging-pipe", "--window-size=1600,1000", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=child, close_fds=False)
    os.close(to_r)
    os.close(from_w)
    state = {"id": 0, "buf": b""}

    def call(method, session=None, **params):
        state["id"] += 1
        msg = {"id": state["id"], "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        os.write(to_w, json.dumps(msg).encode() + b"\0")
        while True:
            while b"\0" not in state["buf"]:
                chunk = os.read(from_r, 1 << 20)
                if not chunk:
                    raise RuntimeError(f"chromium closed the DevTools pipe during {method}")
                state["buf"] += chunk
            raw, state["buf"] = state["buf"].split(b"\0", 1)
            m = json.loads(raw)
            if m.get("id") == state["id"]:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m["result"]

    return proc, call


def test_web_viewer_screenshot_shows_the_recording(tmp_path):
    """The viewer streams the recording and decodes its images in WebAssembly on a software rasterizer: on
    the loaded 2-core machine the endoscope pane shows the viewer's loading dots for 60-140 s of real time
    before the image. Chromium's ``--screenshot`` with ``--virtual-time-budget`` shot the page before that
    (virtual time runs ahead of the stream), hence the spinner of the earlier screenshots; this test polls
    real-time screenshots over the DevTools protocol until both the 3-D view and the endoscope image are
    drawn (or the deadline passes)."""
    import base64
    import io

    from PIL import Image

    from lapsim.review import ReviewRecording, default_blueprint, log_scene
    from lapsim.review.recording import find_rerun_cli
    from lapsim.tasks import get_task

    if os.environ.get("LAPSIM_BLUEPRINT_SCREENSHOT") != "1":
        pytest.skip("opt-in: LAPSIM_BLUEPRINT_SCREENSHOT=1 (see the module docstring)")
    browser = _chromium()
    if browser is None:
        pytest.fail("chromium is not installed: apt-get install -y chromium")
    rrd = tmp_path / "scene.rrd"
    scene = get_task("tissue_division").make_scene()
    with ReviewRecording(rrd, name="blueprint check") as rec:
        layout = log_scene(rec.rec, scene, camera=True)
        rec.blueprint = default_blueprint(layout)
    web, grpc = _free_port(), _free_port()
    server = subprocess.Popen([*find_rerun_cli(), "--serve-web", str(rrd), "--web-viewer-port", str(web),
                               "--port", str(grpc), "--renderer", "webgl"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    profile = tempfile.mkdtemp(prefix="lapsim-chromium-")
    shot = tmp_path / "shot.png"
    proc = None
    seen = []
    try:
        time.sleep(4.0)
        proc, call = _cdp_pipe(browser, profile)
        url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy&renderer=webgl"
        target = call("Target.createTarget", url=url)["targetId"]
        session = call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        t0 = time.monotonic()
        while time.monotonic() - t0 < 300.0:
            time.sleep(10.0)
            png = base64.b64decode(call("Page.captureScreenshot", session=session, format="png")["data"])
            shot.write_bytes(png)
            seen.append(_panes(np.asarray(Image.open(io.BytesIO(png)).convert("L")).astype(float)))
            if seen[-1][0] > 0.2 and seen[-1][1] > 20.0:
                break
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=10)
        server.terminate()
        server.wait(timeout=10)
        shutil.rmtree(profile, ignore_errors=True)
    assert shot.is_file(), "chromium wrote no screenshot"
    keep = os.environ.get("LAPSIM_SCREENSHOT_DIR")  # to look at it: the screenshot is copied there
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, Path(keep) / "blueprint_scene.png")
    bright, endo_std = seen[-1]
    assert bright > 0.2, f"the 3-D view is {bright:.0%} bright: nothing drawn (still loading, or no rendering)"
    assert endo_std > 20.0, (f"the endoscope pane is flat (std {endo_std:.1f} grey levels): the viewer's loading "
                             f"dots or nothing, after {len(seen)} screenshots")


def _panes(img):
    """(fraction of bright pixels in the 3-D view's corner, standard deviation of the endoscope pane's grey
    levels) of a screenshot: the 3-D view's background is light once it renders; the endoscope pane (right
    of it) is a flat light panel with three dots while its image loads, a picture of the trainer after."""
    h, w = img.shape
    return float(np.mean(img[60:h // 3, 10:w // 4] > 150)), float(img[90:h // 2, int(0.72 * w):w - 10].std())
