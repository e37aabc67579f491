"""What the endoscope of the physical running suture shows (issue 9 part 6), asked of the rendering: the
needle's wire projected through the camera (a pinhole with MuJoCo's fovy, checked against the renderer's
own segmentation image) spans at least 40 px of a 640 x 480 frame, and at the moments a stitch is made
(the tip going into the entry mark, the tip coming up through the exit mark) the segmentation at the
stitch's marks shows the pad, its marks, the needle or the thread, not a tool. At the end of the task the
thread is seen along its whole run through the three stitches and no arm fills the top of the frame.
One oracle run (subject S1, operator seed 0, nominal scene), frames rendered at the phases.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from lapsim.sim import load_scene  # noqa: E402

SCENE = "davinci_running_suture_tissue"
W, H = 640, 480
GEOM, TENDON = int(mujoco.mjtObj.mjOBJ_GEOM), int(mujoco.mjtObj.mjOBJ_TENDON)


def _project(model, data, points) -> np.ndarray:
    """Pixel (column, row) of world points through the endoscope: MuJoCo's camera looks along its -z with
    y up, its vertical field of view is fovy, pixels are square."""
    cam = model.camera("endoscope").id
    f = (H / 2) / np.tan(np.radians(model.cam_fovy[cam]) / 2)
    R = data.cam_xmat[cam].reshape(3, 3)
    c = (np.atleast_2d(points) - data.cam_xpos[cam]) @ R  # camera coordinates
    assert (c[:, 2] < 0).all(), "a point behind the camera"
    return np.stack([W / 2 + f * c[:, 0] / -c[:, 2], H / 2 - f * c[:, 1] / -c[:, 2]], axis=1)


def _wire(model, data) -> np.ndarray:
    """The ends of the needle's capsule segments (world), read from the compiled geoms."""
    pts = []
    for k in range(6):
        g = model.geom(f"needle/seg{k}").id
        axis = data.geom_xmat[g].reshape(3, 3)[:, 2] * model.geom_size[g, 1]
        pts += [data.geom_xpos[g] - axis, data.geom_xpos[g] + axis]
    return np.array(pts)


def _span(px: np.ndarray) -> float:
    return float(max(np.linalg.norm(a - b) for a in px for b in px))


def _marks(model, tissue) -> dict[str, list[int]]:
    """The drawn mark discs (visual cylinders) on each stitch's entry and exit tiles."""
    out = {}
    for kind in ("entry", "exit"):
        out[kind] = []
        for tile in tissue["pad"][f"{kind}_tiles"]:
            b = model.body(tile).id
            discs = [g for g in range(model.ngeom) if model.geom_bodyid[g] == b
                     and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER]
            assert len(discs) == 1, tile
            out[kind].append(discs[0])
    return out


def _tool_mask(model, seg, arms) -> np.ndarray:
    tool = np.array([model.body(model.geom_bodyid[g]).name.split("/")[0] in arms for g in range(model.ngeom)])
    return (seg[..., 1] == GEOM) & tool[np.clip(seg[..., 0], 0, model.ngeom - 1)]


def _disc(cx, cy, r) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


def _frame(scene, renderer) -> dict:
    m, d = scene.model, scene.data
    renderer.update_scene(d, camera="endoscope")
    return {"seg": renderer.render().copy(), "wire": _project(m, d, _wire(m, d)),
            "geom_xpos": d.geom_xpos.copy(), "site_xpos": d.site_xpos.copy(),
            "tendon_group": m.tendon_group.copy(), "tendon_rgba": m.tendon_rgba.copy()}


@pytest.fixture(scope="module")
def run():
    """The oracle's run with a segmentation frame at the first moment of each stitch's puncture and exit
    and at the end."""
    from lapsim.operators.subjects import Operator, subject
    from lapsim.tasks.base import perform
    from lapsim.tasks.running_suture import RunningSuture

    task = RunningSuture()
    scene = task.make_scene(None)
    renderer = mujoco.Renderer(scene.model, H, W)
    renderer.enable_segmentation_rendering()
    frames, inner = {}, scene.step

    def step(n=1):
        ev = inner(n)
        for e in ev:
            key = (e.kind, str(e.detail))
            if e.kind in ("puncture", "needle_exit") and e.detail is not None and key not in frames:
                frames[key] = _frame(scene, renderer)  # the first moment of each
        return ev

    scene.step = step
    demo = perform(task, Operator(subject("S1"), 0), scene=scene)
    frames["end"] = _frame(scene, renderer)
    out = {"success": demo.success, "frames": frames, "scene": scene, "marks": _marks(scene.model, scene.spec.tissue)}
    yield out
    renderer.close()
    scene.close()


def test_the_projection_is_the_renderers():
    """The pinhole model used below lands each stitch mark's centre on that mark in MuJoCo's own
    segmentation image (where no tool is over it), and the parked needle spans at least 40 px."""
    scene = load_scene(SCENE)
    try:
        m, d = scene.model, scene.data
        mujoco.mj_forward(m, d)
        with mujoco.Renderer(m, H, W) as r:
            r.enable_segmentation_rendering()
            r.update_scene(d, camera="endoscope")
            seg = r.render()
        marks = _marks(m, scene.spec.tissue)
        tools, hit = _tool_mask(m, seg, scene.arms), 0
        needle = {m.geom(f"needle/seg{j}").id for j in range(6)}
        for g in marks["entry"] + marks["exit"]:
            (cx, cy), = _project(m, d, d.geom_xpos[g])
            assert 0 <= cx < W and 0 <= cy < H
            over = tools[int(cy), int(cx)] or (seg[int(cy), int(cx), 1] == GEOM and seg[int(cy), int(cx), 0] in needle)
            if not over:  # at rest the left tool's wrist and the parked needle are over stitch 0
                assert tuple(seg[int(cy), int(cx)]) == (g, GEOM), (g, cx, cy, seg[int(cy), int(cx)])
                hit += 1
        assert hit >= 4, hit
        for name in ("foam/start", "foam/end"):  # the thread's anchor and the end point in the frame
            (cx, cy), = _project(m, d, d.site_xpos[m.site(name).id])
            assert 20 <= cx < W - 20 and 20 <= cy < H - 20, (name, cx, cy)
        assert _span(_project(m, d, _wire(m, d))) >= 40.0
    finally:
        scene.close()


def test_the_oracle_sews_and_the_needle_spans_40_px(run):
    assert run["success"]
    phases = [k for k in run["frames"] if k != "end"]
    assert len(phases) == 6, phases  # a puncture and an exit per stitch
    needle = {run["scene"].model.geom(f"needle/seg{j}").id for j in range(6)}
    for k in phases:  # (at the end the left tool holds the needle up, out of the frame)
        f = run["frames"][k]
        assert _span(f["wire"]) >= 40.0, (k, _span(f["wire"]))
        px = f["wire"]
        assert ((px >= 0) & (px < [W, H])).all(), (k, px)
        seen = (f["seg"][..., 1] == GEOM) & np.isin(f["seg"][..., 0], list(needle))
        # the wire is drawn, not hidden under a tool: at a puncture most of it is above the pad; at an
        # exit most of it is in the pad and the right tool's jaws hold its tail end
        least = {"puncture": 150, "needle_exit": 15}[k[0]]
        assert seen.sum() >= least, (k, int(seen.sum()))


def _hidden(run, frame, geom) -> float:
    """The fraction of a mark disc's pixels that show a tool."""
    m = run["scene"].model
    (cx, cy), = _project(m, run["scene"].data, frame["geom_xpos"][geom])
    r = 0.8 * m.geom_size[geom, 0] * _pixels_per_metre(m, run["scene"].data, frame["geom_xpos"][geom])
    disc = _disc(cx, cy, max(r, 1.5))
    return float(_tool_mask(m, frame["seg"], run["scene"].arms)[disc].mean())


def _pixels_per_metre(m, d, p) -> float:
    cam = m.camera("endoscope").id
    depth = float(np.linalg.norm(np.asarray(p) - d.cam_xpos[cam]))
    return (H / 2) / np.tan(np.radians(m.cam_fovy[cam]) / 2) / depth


def test_the_tools_do_not_hide_the_stitch_being_made(run):
    """At the puncture at least half of each of the stitch's two marks is seen (the right tool's jaws
    hold the needle's top, above the exit side); at the exit the mark the tip comes up through is seen,
    and so is the tip (the entry is then under the right tool's jaws, which hold the needle a few
    millimetres above it, as a needle driver does). At 10 cm and 65 deg the right shaft hid the whole
    exit mark at the first two punctures."""
    marks = run["marks"]
    m = run["scene"].model
    tip = m.site("needle/tip").id
    for i in range(3):
        f = run["frames"][("puncture", str(i))]
        for kind in ("entry", "exit"):
            assert _hidden(run, f, marks[kind][i]) <= 0.5, ("puncture", i, kind, _hidden(run, f, marks[kind][i]))
        f = run["frames"][("needle_exit", str(i))]
        assert _hidden(run, f, marks["exit"][i]) <= 0.25, ("exit", i, _hidden(run, f, marks["exit"][i]))
        (cx, cy), = _project(m, run["scene"].data, f["site_xpos"][tip])
        assert not _tool_mask(m, f["seg"], run["scene"].arms)[_disc(cx, cy, 2.0)].any(), ("tip", i)


def test_the_end_frame_shows_the_thread_through_the_stitches_and_no_arm_over_it(run):
    f, m = run["frames"]["end"], run["scene"].model
    seg = f["seg"]
    tools = _tool_mask(m, seg, run["scene"].arms)
    assert tools[: H // 4].mean() <= 0.05, tools[: H // 4].mean()  # the top quarter is not an arm
    assert tools.mean() <= 0.15, tools.mean()
    marks = run["marks"]
    for kind in ("entry", "exit"):
        for g in marks[kind]:
            assert _hidden(run, f, g) <= 0.25, (kind, g)
    # the drawn thread (the one visible stage tendon) along its run: start, entry0, exit0, ... exit2
    shown = [t for t in range(m.ntendon) if f["tendon_rgba"][t, 3] > 0 and f["tendon_group"][t] < 3]
    assert len(shown) == 1, shown
    thread = (seg[..., 1] == TENDON) & (seg[..., 0] == shown[0])
    sites = ["suture/start", *run["scene"].spec.tissue["thread"]["holes"]]
    pts = np.array([f["site_xpos"][m.site(s).id] for s in sites])
    px = _project(m, run["scene"].data, pts)
    width = 2 * run["scene"].spec.tissue["thread"]["radius"] * _pixels_per_metre(m, run["scene"].data, pts.mean(axis=0))
    assert width >= 2.5, width  # the thread is drawn at least 2.5 px wide
    for a, b in zip(px[:-1], px[1:]):
        for u in (0.3, 0.5, 0.7):  # along each leg between two holes
            cx, cy = a + u * (b - a)
            assert thread[_disc(cx, cy, 3.0)].any(), (a, b, u)
