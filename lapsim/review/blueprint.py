"""The default layout a review opens with: the 3-D scene, the camera, the plots and the text log.

::

    +---------------------------+-------------------+------------+
    | 3-D view (world)          | object-frame      | endoscope  |
    |                           | tip paths         |            |
    +--------------+------------+-------+-----------+------------+
    | joints {arm} | joints ... | theta / mode /    | text log   |
    | tip {arm}    | tip ...    | subtask           |            |
    +--------------+------------+-------------------+------------+

Views are only made for what the recording holds (``Layout`` says what that is).
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["Layout", "default_blueprint"]


@dataclass
class Layout:
    """What a recording holds, for :func:`default_blueprint`.

    ``arms``: arms with joint and tip plots; ``scene``: a 3-D view; ``camera``: the camera entity (or None);
    ``theta``/``mode``/``subtask``: those plots; ``object_paths``: a 3-D view of ``/objects`` (a closed-loop
    replay's planned and executed tip paths, each in the frame of its subtask's object); ``visible_replay``: the one ``world/replay/{name}`` robot shown
    by default (the others stay in the recording, hidden, one click away); ``extra_plots``: (origin, title)
    pairs of further time-series views.
    """

    arms: list[str] = field(default_factory=list)
    joints: bool = True
    tips: bool = True
    scene: bool = True
    camera: str | None = None
    theta: bool = False
    mode: bool = False
    subtask: bool = False
    visible_replay: str | None = None
    hidden: list[str] = field(default_factory=list)
    extra_plots: list[tuple[str, str]] = field(default_factory=list)
    title: str = "lapsim review"
    object_paths: bool = False  # a 3-D view of /objects: planned and executed tip paths in the object frames


def default_blueprint(layout: Layout):
    """A ``rerun.blueprint.Blueprint`` for ``layout``."""
    import rerun as rr
    import rerun.blueprint as rrb

    top = []
    if layout.scene:
        contents = ["+ /world/**"]
        if layout.visible_replay is not None:
            shown = rr.escape_entity_path_part(layout.visible_replay)
            contents += ["- /world/replay/**", f"+ /world/replay/{shown}/**"]
        contents += [f"- /{h.strip('/')}/**" for h in layout.hidden]
        top.append((rrb.Spatial3DView(origin="/world", contents=contents, name="scene (world frame, m)"), 3))
        if layout.object_paths:
            top.append((rrb.Spatial3DView(
                origin="/objects", name="tip paths in the object frames (m): planned thin, executed thick"), 2))
    if layout.camera is not None:
        top.append((rrb.Spatial2DView(origin=f"/{layout.camera.strip('/')}", name="endoscope"), 2))

    plots = []
    for arm in layout.arms:
        if layout.joints:
            plots.append(rrb.TimeSeriesView(origin=f"/plots/joints/{arm}", name=f"joints {arm} (rad, m)"))
    if layout.theta:
        plots.append(rrb.TimeSeriesView(origin="/plots/theta", name="completion theta_t"))
    if layout.mode:
        plots.append(rrb.TimeSeriesView(origin="/plots/mode", name="mode (0 manual, 1 automatic)"))
    if layout.subtask:
        plots.append(rrb.TimeSeriesView(origin="/plots/subtask", name="subtask index"))
    for arm in layout.arms:
        if layout.tips:
            plots.append(rrb.TimeSeriesView(origin=f"/plots/tip/{arm}", name=f"tool tip {arm} (task frame, m)"))
    for origin, title in layout.extra_plots:
        plots.append(rrb.TimeSeriesView(origin=f"/{origin.strip('/')}", name=title))
    log = rrb.TextLogView(origin="/log", name="subtasks and events")

    # the spatial views side by side on top (the scene widest), the plots below in at most two rows (wide and
    # short, as time series read best) with the event log at their right
    rows, shares = [], []
    if top:
        rows.append(top[0][0] if len(top) == 1 else
                    rrb.Horizontal(*[v for v, _ in top], column_shares=[w for _, w in top]))
        shares.append(3)
    if plots:
        columns = min(4, max(1, -(-len(plots) // 2)))
        rows.append(rrb.Horizontal(rrb.Grid(*plots, grid_columns=columns), log, column_shares=[5, 1]))
        shares.append(2)
    else:
        rows.append(log)
        shares.append(1)
    root = rrb.Vertical(*rows, row_shares=shares) if len(rows) > 1 else rows[0]
    # the reviewer's screen goes to the views: the blueprint tree and the selection panel start collapsed
    # (one click on their toggles opens them), the time panel open on the simulated time
    return rrb.Blueprint(root, rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="expanded", timeline="sim_time"))
