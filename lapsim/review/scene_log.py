"""A MuJoCo scene as Rerun entities: static geometry once, then only body transforms and tissue per step.

Entity layout (``root`` defaults to ``world/scene``):

* ``{root}/{body}`` -- one entity per body that has visible geoms, with its pose as a ``Transform3D``
  (world frame; static for bodies welded to the world, temporal for moving ones). Body names such as
  ``left/shaft`` are one path part (the ``/`` is escaped), so every body sits directly under ``root``.
* on the same entity, the body's geoms in the body frame, logged once as static data: ``Capsules3D``,
  ``Boxes3D`` (MuJoCo planes as thin boxes), ``Ellipsoids3D`` (spheres and ellipsoids) and ``Mesh3D``
  (cylinders -- triangulated, exact, rather than capsules whose caps would overhang -- and mesh geoms).
* ``world/tissue/{flex}`` -- the flex tissue's vertices in the world frame: a ``Mesh3D`` for a 2-D flex
  (triangles static, vertex positions per step), ``LineStrips3D`` of the edges for a 1-D flex (a duct, a
  thread), ``Points3D`` for a 3-D flex.
* ``world/task`` -- the task frame (static ``Transform3D`` of the scene's ``task`` site) with small axes;
  task-frame data (tool-tip trajectories, GMM ellipsoids, averaged motions) is logged below it.
* ``camera/endoscope`` -- JPEG-compressed endoscope images, when asked for.

Visible geoms are those of MuJoCo's default visible groups 0, 1 and 2 with a non-zero alpha (the colour of a
geom's material when it has one and kept the default geom colour). A translucent geom (the trainer's front wall
and top plate) is drawn as a transparent fill with its wireframe.

:class:`SceneLogger` reads ``scene.data`` directly, so that a stepping loop logs with one call per step::

    logger = SceneLogger(rec, scene)
    logger.log_static()
    for k in range(n):
        scene.step(10)
        logger.log_state(step=k, time=scene.time)

:func:`log_episode` does the same for a list of per-step dicts (the replay and the environments).
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping, Sequence

import mujoco
import numpy as np

from lapsim import geometry
from lapsim.errors import LapsimError
from lapsim.review.recording import set_time, time_columns

__all__ = ["ARM_COLORS", "SceneLogger", "actuated_bodies", "actuated_qadr", "body_entity", "log_episode",
           "log_task_frame", "moving_bodies", "quat_xyzw"]

VISIBLE_GROUPS = (0, 1, 2)
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)
_CYL_SEGMENTS = 16
_PLANE_HALF_THICKNESS = 0.0005
_PLANE_DEFAULT_HALF = 0.5  # m, for an infinite MuJoCo plane (size 0)
# one colour per arm (the first two are the trainer's left/right and the da Vinci's psm1/psm2)
ARM_COLORS = ((230, 90, 40), (40, 140, 230), (60, 180, 75), (200, 60, 200))
MODE_VALUES = {"manual": 0.0, "automatic": 1.0, "auto": 1.0}


def _rr():
    import rerun as rr

    return rr


def _name(m, obj, i: int, fallback: str) -> str:
    return mujoco.mj_id2name(m, obj, int(i)) or fallback


def body_entity(root: str, body_name: str) -> str:
    """The entity path of a body: ``root`` and the body name as one escaped path part."""
    rr = _rr()
    return f"{root}/{rr.escape_entity_path_part(body_name)}"


#: (w, x, y, z) -> rerun's (x, y, z, w)
quat_xyzw = geometry.to_xyzw


def _rgba8(rgba: np.ndarray) -> np.ndarray:
    return np.clip(np.round(np.asarray(rgba, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)


def _geom_rgba(m: mujoco.MjModel, g: int) -> np.ndarray:
    rgba = np.array(m.geom_rgba[g], dtype=np.float32)
    mat = int(m.geom_matid[g])
    if mat >= 0 and np.allclose(rgba, _DEFAULT_RGBA):
        rgba = np.array(m.mat_rgba[mat], dtype=np.float32)
    return rgba


def _cylinder_mesh(radius: float, half: float, n: int = _CYL_SEGMENTS):
    """A closed cylinder along z, centred at 0: vertices, normals, triangles."""
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros(n)], axis=1)
    side_lo = ring * radius + [0, 0, -half]
    side_hi = ring * radius + [0, 0, half]
    verts = [side_lo, side_hi, np.array([[0, 0, -half]]), side_lo, np.array([[0, 0, half]]), side_hi]
    normals = [ring, ring, np.array([[0, 0, -1.0]]), np.tile([0, 0, -1.0], (n, 1)), np.array([[0, 0, 1.0]]),
               np.tile([0, 0, 1.0], (n, 1))]
    i = np.arange(n)
    j = (i + 1) % n
    tris = [np.stack([i, j, n + i], 1), np.stack([j, n + j, n + i], 1)]
    c_lo, r_lo = 2 * n, 2 * n + 1
    c_hi, r_hi = 3 * n + 1, 3 * n + 2
    tris.append(np.stack([np.full(n, c_lo), r_lo + j, r_lo + i], 1))
    tris.append(np.stack([np.full(n, c_hi), r_hi + i, r_hi + j], 1))
    return np.concatenate(verts), np.concatenate(normals), np.concatenate(tris).astype(np.uint32)


def actuated_bodies(m: mujoco.MjModel, joint_ids: Iterable[int]) -> set[int]:
    """Bodies moved by any of ``joint_ids`` (the body of the joint and every body below it)."""
    roots = {int(m.jnt_bodyid[j]) for j in joint_ids}
    out = set()
    for b in range(m.nbody):
        c = b
        while c > 0:
            if c in roots:
                out.add(b)
                break
            c = int(m.body_parentid[c])
    return out


def moving_bodies(m: mujoco.MjModel) -> set[int]:
    """Bodies not welded to the world (they have a joint on their chain) and mocap bodies."""
    return {b for b in range(1, m.nbody) if int(m.body_weldid[b]) != 0 or int(m.body_mocapid[b]) >= 0}


def actuated_qadr(scene, names: Sequence[str] | None = None) -> np.ndarray:
    """``qpos`` addresses of the joints driven by the actuators ``names`` ('{arm}/{joint}'; default
    ``scene.actuated_joint_names``). An unknown name raises a LapsimError naming it and the scene."""
    m = scene.model
    names = list(scene.actuated_joint_names if names is None else names)
    out = []
    for n in names:
        a = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
        if a < 0 or m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            raise LapsimError(f"scene {scene.name!r} has no actuated joint {n!r}; its joints: "
                              f"{', '.join(scene.actuated_joint_names)}")
        out.append(int(m.jnt_qposadr[int(m.actuator_trnid[a, 0])]))
    return np.array(out, dtype=np.int64)


class _BodyGeometry:
    """The visible geoms of one body, grouped by the Rerun archetype that draws them (body frame)."""

    def __init__(self):
        self.capsules: dict[str, list] = {k: [] for k in ("lengths", "radii", "translations", "quaternions", "colors")}
        self.boxes: dict[str, list] = {k: [] for k in ("half_sizes", "centers", "quaternions", "colors", "fill")}
        self.ellipsoids: dict[str, list] = {k: [] for k in ("half_sizes", "centers", "quaternions", "colors", "fill")}
        self.mesh_v: list[np.ndarray] = []
        self.mesh_n: list[np.ndarray | None] = []
        self.mesh_t: list[np.ndarray] = []
        self.mesh_c: list[np.ndarray] = []

    def empty(self) -> bool:
        return not (self.capsules["lengths"] or self.boxes["half_sizes"] or self.ellipsoids["half_sizes"]
                    or self.mesh_v)

    def add_mesh(self, v, n, t, color):
        offset = sum(len(x) for x in self.mesh_v)
        self.mesh_v.append(v)
        self.mesh_n.append(n)
        self.mesh_t.append(t + offset)
        self.mesh_c.append(np.tile(color, (len(v), 1)))


def _collect_geometry(m: mujoco.MjModel, groups: Sequence[int]) -> dict[int, _BodyGeometry]:
    out: dict[int, _BodyGeometry] = {}
    for g in range(m.ngeom):
        if int(m.geom_group[g]) not in groups:
            continue
        rgba = _geom_rgba(m, g)
        if rgba[3] <= 0.0:
            continue
        b = int(m.geom_bodyid[g])
        geo = out.setdefault(b, _BodyGeometry())
        typ = int(m.geom_type[g])
        size = np.array(m.geom_size[g], dtype=np.float64)
        pos = np.array(m.geom_pos[g], dtype=np.float64)
        quat = np.array(m.geom_quat[g], dtype=np.float64)
        R = geometry.mj_quat2mat(quat)
        col = _rgba8(rgba)
        translucent = rgba[3] < 0.999
        fill = "TransparentFillMajorWireframe" if translucent else "Solid"
        if typ == mujoco.mjtGeom.mjGEOM_CAPSULE:
            r, h = size[0], size[1]
            geo.capsules["lengths"].append(2.0 * h)
            geo.capsules["radii"].append(r)
            geo.capsules["translations"].append(pos - R[:, 2] * h)
            geo.capsules["quaternions"].append(quat_xyzw(quat))
            geo.capsules["colors"].append(col)
        elif typ in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_PLANE):
            if typ == mujoco.mjtGeom.mjGEOM_PLANE:
                hx = size[0] if size[0] > 0 else _PLANE_DEFAULT_HALF
                hy = size[1] if size[1] > 0 else _PLANE_DEFAULT_HALF
                half = np.array([hx, hy, _PLANE_HALF_THICKNESS])
                center = pos - R[:, 2] * _PLANE_HALF_THICKNESS
            else:
                half, center = size.copy(), pos
            geo.boxes["half_sizes"].append(half)
            geo.boxes["centers"].append(center)
            geo.boxes["quaternions"].append(quat_xyzw(quat))
            geo.boxes["colors"].append(col)
            geo.boxes["fill"].append(fill)
        elif typ in (mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_ELLIPSOID):
            half = np.full(3, size[0]) if typ == mujoco.mjtGeom.mjGEOM_SPHERE else size.copy()
            geo.ellipsoids["half_sizes"].append(half)
            geo.ellipsoids["centers"].append(pos)
            geo.ellipsoids["quaternions"].append(quat_xyzw(quat))
            geo.ellipsoids["colors"].append(col)
            geo.ellipsoids["fill"].append(fill)
        elif typ == mujoco.mjtGeom.mjGEOM_CYLINDER:
            v, n, t = _cylinder_mesh(size[0], size[1])
            geo.add_mesh(v @ R.T + pos, n @ R.T, t, col)
        elif typ == mujoco.mjtGeom.mjGEOM_MESH and int(m.geom_dataid[g]) >= 0:
            k = int(m.geom_dataid[g])
            va, vn = int(m.mesh_vertadr[k]), int(m.mesh_vertnum[k])
            fa, fn = int(m.mesh_faceadr[k]), int(m.mesh_facenum[k])
            v = np.array(m.mesh_vert[va:va + vn], dtype=np.float64)
            t = np.array(m.mesh_face[fa:fa + fn], dtype=np.uint32)
            geo.add_mesh(v @ R.T + pos, None, t, col)
        # heightfields and SDF geoms are not drawn
    return {b: geo for b, geo in out.items() if not geo.empty()}


class SceneLogger:
    """Logs a :class:`lapsim.sim.scene.Scene` (its ``model`` and ``data``) to a Rerun recording stream.

    ``bodies``: the body ids to draw (default: every body with visible geoms); ``root``: the entity under which
    the bodies go; ``tissue`` (``"dynamic"``: flex vertices logged by every :meth:`log_state`, ``"static"``:
    once by :meth:`log_static`, ``"off"``); ``camera``: a camera name to render every ``camera_every``
    :meth:`log_state` calls (rendering is slow: off by default); ``jpeg_quality`` of those images.
    """

    def __init__(self, rec, scene, *, root: str = "world/scene", bodies: Iterable[int] | None = None,
                 groups: Sequence[int] = VISIBLE_GROUPS, tissue: str = "dynamic", tissue_root: str = "world/tissue",
                 task_frame: bool = True, camera: str | None = None, camera_every: int = 10, jpeg_quality: int = 75,
                 camera_size: tuple[int, int] = (320, 240)):
        if tissue not in ("dynamic", "static", "off"):
            raise LapsimError(f"SceneLogger: tissue must be 'dynamic', 'static' or 'off', got {tissue!r}")
        if int(camera_every) < 1:
            raise LapsimError(f"SceneLogger: camera_every must be >= 1, got {camera_every!r}")
        self.rec = rec
        self.scene = scene
        self.model: mujoco.MjModel = scene.model
        self.data: mujoco.MjData = scene.data
        self.root = root.rstrip("/")
        m = self.model
        geometry = _collect_geometry(m, tuple(groups))
        keep = set(geometry) if bodies is None else {int(b) for b in bodies} & set(geometry)
        self.geometry = {b: geometry[b] for b in sorted(keep)}
        self.body_ids = np.array(sorted(keep), dtype=np.int64)
        self.entities = {b: body_entity(self.root, _name(m, mujoco.mjtObj.mjOBJ_BODY, b, f"body{b}"))
                         for b in self.body_ids.tolist()}
        moving = moving_bodies(m)
        self.moving_ids = np.array([b for b in self.body_ids.tolist() if b in moving], dtype=np.int64)
        self.static_ids = np.array([b for b in self.body_ids.tolist() if b not in moving], dtype=np.int64)
        self.tissue = tissue
        self.tissue_root = tissue_root.rstrip("/")
        self.flexes = self._flex_layout() if tissue != "off" else []
        self.task_frame = bool(task_frame)
        if camera is not None and mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            raise LapsimError(f"scene {scene.name!r}: no camera {camera!r}")
        self.camera = camera
        self.camera_every = int(camera_every)
        self.jpeg_quality = int(jpeg_quality)
        self.camera_size = (int(camera_size[0]), int(camera_size[1]))
        self.n_states = 0
        self.n_images = 0

    # ------------------------------------------------------------------------------------ layout
    @property
    def camera_entity(self) -> str | None:
        return None if self.camera is None else f"camera/{self.camera}"

    def _flex_layout(self) -> list[dict[str, Any]]:
        m = self.model
        out = []
        for f in range(m.nflex):
            if int(m.flex_group[f]) not in VISIBLE_GROUPS:
                continue
            dim = int(m.flex_dim[f])
            va, vn = int(m.flex_vertadr[f]), int(m.flex_vertnum[f])
            en = int(m.flex_elemnum[f])
            da = int(m.flex_elemdataadr[f])
            elems = np.array(m.flex_elem[da:da + en * (dim + 1)], dtype=np.int64).reshape(en, dim + 1) if en else \
                np.zeros((0, dim + 1), dtype=np.int64)
            ga, gn = int(m.flex_edgeadr[f]), int(m.flex_edgenum[f])
            edges = np.array(m.flex_edge[ga:ga + gn], dtype=np.int64)
            name = _name(m, mujoco.mjtObj.mjOBJ_FLEX, f, f"flex{f}")
            out.append({"id": f, "dim": dim, "verts": slice(va, va + vn), "elems": elems, "edges": edges,
                        "entity": f"{self.tissue_root}/{_rr().escape_entity_path_part(name)}",
                        "color": _rgba8(m.flex_rgba[f]), "radius": float(max(m.flex_radius[f], 5e-4))})
        return out

    # ------------------------------------------------------------------------------------ static
    def log_static(self) -> None:
        """The geometry of every body (static), the poses of bodies welded to the world (static), the task
        frame, and the tissue (static triangles; its vertices too with ``tissue="static"``)."""
        rr = _rr()
        rec = self.rec
        for b, geo in self.geometry.items():
            ent = self.entities[b]
            c = geo.capsules
            if c["lengths"]:
                rec.log(ent, rr.Capsules3D(
                    lengths=c["lengths"], radii=c["radii"], translations=np.array(c["translations"]),
                    quaternions=np.array(c["quaternions"]), colors=np.array(c["colors"]), fill_mode="Solid"),
                    static=True)
            for key, arch in (("boxes", rr.Boxes3D), ("ellipsoids", rr.Ellipsoids3D)):
                d = getattr(geo, key)
                if not d["half_sizes"]:
                    continue
                # one fill mode per entity: a body with any translucent geom draws them all see-through
                fill = "Solid" if all(f == "Solid" for f in d["fill"]) else "TransparentFillMajorWireframe"
                rec.log(ent, arch(half_sizes=np.array(d["half_sizes"]), centers=np.array(d["centers"]),
                                             quaternions=np.array(d["quaternions"]), colors=np.array(d["colors"]),
                                             fill_mode=fill), static=True)
            if geo.mesh_v:
                normals = None if any(n is None for n in geo.mesh_n) else np.concatenate(geo.mesh_n)
                rec.log(ent, rr.Mesh3D(vertex_positions=np.concatenate(geo.mesh_v),
                                                 triangle_indices=np.concatenate(geo.mesh_t),
                                                 vertex_normals=normals, vertex_colors=np.concatenate(geo.mesh_c)),
                        static=True)
        d = self.data
        for b in self.static_ids.tolist():
            rec.log(self.entities[b], rr.Transform3D(translation=d.xpos[b], quaternion=quat_xyzw(d.xquat[b])),
                    static=True)
        if self.task_frame:
            log_task_frame(rec, self.scene)
        for fx in self.flexes:
            if fx["dim"] == 2:
                rec.log(fx["entity"], rr.Mesh3D.from_fields(triangle_indices=fx["elems"].astype(np.uint32),
                                                            albedo_factor=fx["color"], face_rendering="DoubleSided"),
                        static=True)
            elif fx["dim"] == 1:
                rec.log(fx["entity"], rr.LineStrips3D.from_fields(radii=fx["radius"], colors=fx["color"]), static=True)
            else:
                rec.log(fx["entity"], rr.Points3D.from_fields(radii=fx["radius"], colors=fx["color"]), static=True)
            if self.tissue == "static":
                self._log_flex(fx, static=True)

    def _log_flex(self, fx: dict, static: bool = False) -> None:
        rr = _rr()
        v = np.array(self.data.flexvert_xpos[fx["verts"]], dtype=np.float32)
        if fx["dim"] == 2:
            self.rec.log(fx["entity"], rr.Mesh3D.from_fields(vertex_positions=v), static=static)
        elif fx["dim"] == 1:
            strips = v[fx["edges"]] if len(fx["edges"]) else v[None]
            self.rec.log(fx["entity"], rr.LineStrips3D.from_fields(strips=strips), static=static)
        else:
            self.rec.log(fx["entity"], rr.Points3D.from_fields(positions=v), static=static)

    # ------------------------------------------------------------------------------------ per step
    def log_state(self, step: int | None = None, time: float | None = None) -> None:
        """The current ``scene.data``: transforms of the moving bodies, the tissue (``tissue="dynamic"``) and,
        every ``camera_every`` calls, a camera image. ``step``/``time`` default to the call count and
        ``data.time``."""
        rr = _rr()
        step = self.n_states if step is None else int(step)
        time = float(self.data.time) if time is None else float(time)
        set_time(self.rec, step=step, time=time)
        d = self.data
        for b in self.moving_ids.tolist():
            self.rec.log(self.entities[b], rr.Transform3D(translation=d.xpos[b], quaternion=quat_xyzw(d.xquat[b])))
        self._log_tissue_and_camera()

    def _log_tissue_and_camera(self) -> None:
        """The flex tissue's shape (when dynamic) and, every ``camera_every`` states, the endoscope image
        of the state just set; counts the state."""
        if self.tissue == "dynamic":
            for fx in self.flexes:
                self._log_flex(fx)
        if self.camera is not None and self.n_states % self.camera_every == 0:
            self.log_camera()
        self.n_states += 1

    def log_camera(self) -> None:
        """Render the camera now and log it JPEG-compressed (time as set by the caller)."""
        rr = _rr()
        img = self.scene.render(self.camera, width=self.camera_size[0], height=self.camera_size[1])
        self.rec.log(self.camera_entity, rr.Image(img).compress(jpeg_quality=self.jpeg_quality))
        self.n_images += 1

    def log_poses(self, xpos: np.ndarray, xquat: np.ndarray, steps: np.ndarray, times: np.ndarray) -> None:
        """Transforms of the moving bodies for many steps at once (``send_columns``): ``xpos`` (N, nbody, 3),
        ``xquat`` (N, nbody, 4) wxyz, in the world frame."""
        rr = _rr()
        idx = time_columns(steps, times)
        for b in self.moving_ids.tolist():
            self.rec.send_columns(self.entities[b], indexes=idx,
                                  columns=rr.Transform3D.columns(translation=xpos[:, b],
                                                                 quaternion=quat_xyzw(xquat[:, b])))

    def kinematic_poses(self, qpos_rows: np.ndarray, qadr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body poses (N, nbody, 3) and (N, nbody, 4) from setting ``qpos[qadr]`` to each row and running the
        forward kinematics (no physics). The scene's state is restored afterwards."""
        m, d = self.model, self.data
        saved = d.qpos.copy()
        N = qpos_rows.shape[0]
        xpos = np.empty((N, m.nbody, 3))
        xquat = np.empty((N, m.nbody, 4))
        try:
            for i in range(N):
                d.qpos[qadr] = qpos_rows[i]
                mujoco.mj_kinematics(m, d)
                xpos[i] = d.xpos
                xquat[i] = d.xquat
        finally:
            d.qpos[:] = saved
            mujoco.mj_kinematics(m, d)
        return xpos, xquat


def log_task_frame(rec, scene, entity: str = "world/task", axis_length: float = 0.02) -> None:
    """The task frame's pose in the world (static) and its axes (x red, y green, z blue)."""
    rr = _rr()
    if getattr(scene, "task_site", None) is None:
        rec.log(entity, rr.Transform3D(translation=[0.0, 0.0, 0.0]), static=True)
    else:
        s = int(scene.task_site)
        q = geometry.mj_mat2quat(np.array(scene.data.site_xmat[s], dtype=np.float64))
        rec.log(entity, rr.Transform3D(translation=scene.data.site_xpos[s], quaternion=quat_xyzw(q)), static=True)
    rec.log(f"{entity}/axes", rr.Arrows3D(vectors=np.eye(3) * axis_length,
                                          colors=[(220, 40, 40), (40, 200, 40), (40, 80, 230)]), static=True)


# ------------------------------------------------------------------------------------------------ episodes
def _event_text(ev: Any) -> tuple[float | None, str]:
    if isinstance(ev, Mapping):
        t, kind, arm, detail = ev.get("time"), ev.get("kind", ""), ev.get("arm", ""), ev.get("detail", "")
    elif hasattr(ev, "kind"):
        t, kind, arm, detail = getattr(ev, "time", None), ev.kind, getattr(ev, "arm", ""), getattr(ev, "detail", "")
    elif isinstance(ev, str):
        t, kind, arm, detail = None, ev, "", ""
    else:
        parts = tuple(ev) + ("", "", "")
        t, kind, arm, detail = parts[0], parts[1], parts[2], parts[3]
    text = str(kind) + (f" [{arm}]" if arm else "") + (f": {detail}" if detail else "")
    return (None if t is None else float(t)), text


def _frame_array(frame: Mapping, key: str, shape: tuple, i: int) -> np.ndarray:
    try:
        a = np.asarray(frame[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise LapsimError(f"episode frame {i}: field {key!r} is not numeric") from None
    if a.shape != shape:
        raise LapsimError(f"episode frame {i}: field {key!r} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise LapsimError(f"episode frame {i}: field {key!r} holds NaN or infinite values")
    return a


def _subtask_index(value: Any, subtasks: Sequence[str], seen: dict) -> float:
    """The plotted index of a frame's ``subtask``: an integer as it is, a name its place in ``subtasks`` (or,
    a name not there, its order of first appearance after them)."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return float(value)
    key = str(value)
    if key in subtasks:
        return float(list(subtasks).index(key))
    return float(seen.setdefault(key, len(subtasks) + len(seen)))


def log_episode(rec, scene, frames: Sequence[Mapping[str, Any]], *, name: str = "episode", camera: bool = False,
                camera_every: int = 10, root: str = "world/scene", log_static: bool = True,
                subtasks: Sequence[str] = ()) -> SceneLogger:
    """Log an episode (a replay, an environment rollout) frame by frame; returns the :class:`SceneLogger`.

    Each frame is a dict; every key is optional:

    * ``time`` (s; default ``step * timestep``), ``step`` (int; default the frame index);
    * the state: ``qpos`` (the full ``model.nq`` vector, or the ``scene.n_actuated`` actuated joints in
      ``scene.actuated_joint_names`` order), or ``xpos`` (nbody, 3) and ``xquat`` (nbody, 4, wxyz) body poses,
      or ``flexvert_xpos``; without any, ``scene.data`` is logged as it is (a caller that steps the scene
      and logs as it goes);
    * ``theta`` (the completion recognizer's theta_t), ``mode`` ("manual"/"automatic", or a number),
      ``subtask`` (name or index), ``events`` (a list of ``Event``, dicts, tuples or strings), ``scalars``
      (a dict name -> number, plotted under ``plots/{name}``).

    Joint positions and tool tips (task frame) are plotted per arm under ``plots/joints/{arm}/{name}`` and
    ``plots/tip/{arm}/{name}``, theta under ``plots/theta/{name}``, the mode under ``plots/mode/{name}``, the
    subtask index under ``plots/subtask/{name}`` (a name is its index in ``subtasks``, the task's subtask names);
    subtasks, mode changes and events go to the text logs ``log/subtasks`` and ``log/events``. ``camera``: the
    ``endoscope`` camera's image every ``camera_every`` frames, under ``camera/endoscope``.
    """
    rr = _rr()
    if isinstance(frames, Mapping) or isinstance(frames, (str, bytes)):
        raise LapsimError("log_episode: frames must be a list of dicts, one per step")
    frames = list(frames)
    name = rr.escape_entity_path_part(str(name))  # one entity-path part, whatever the caller's name holds
    m, d = scene.model, scene.data
    logger = SceneLogger(rec, scene, root=root, camera="endoscope" if camera else None, camera_every=camera_every)
    subtasks = [str(x) for x in subtasks]
    has_subtask = any(fr.get("subtask") is not None for fr in frames if isinstance(fr, Mapping))
    if log_static:
        logger.log_static()
        for arm, joints in scene.joint_names.items():
            rec.log(f"plots/joints/{arm}/{name}", rr.SeriesLines(names=list(joints)), static=True)
            rec.log(f"plots/tip/{arm}/{name}", rr.SeriesLines(names=["x", "y", "z"]), static=True)
        if has_subtask:
            rec.log(f"plots/subtask/{name}", rr.SeriesLines(names=["subtask index"]), static=True)
    qadr = actuated_qadr(scene)  # actuated joints, in actuated_joint_names order
    last_mode = last_subtask = None
    seen_subtasks: dict[str, int] = {}
    # the per-step series (body poses, joints, tips, subtask index) go out as columns after the loop: one
    # call per entity instead of one per entity and step; the tissue, images and text go out as they come
    n = len(frames)
    steps, times = np.zeros(n, dtype=np.int64), np.zeros(n)
    moving = logger.moving_ids
    xpos, xquat = np.zeros((n, len(moving), 3)), np.zeros((n, len(moving), 4))
    joints = {arm: [] for arm in scene.arms}
    tips: dict[str, list] = {arm: [] for arm in scene.arms}
    sub_rows: list[int] = []
    sub_vals: list[float] = []
    for i, fr in enumerate(frames):
        if not isinstance(fr, Mapping):
            raise LapsimError(f"episode frame {i}: expected a dict, got {type(fr).__name__}")
        step = int(fr.get("step", i))
        t = fr.get("time")
        t = step * float(m.opt.timestep) if t is None else float(t)
        if not np.isfinite(t):
            raise LapsimError(f"episode frame {i}: field 'time' is not finite")
        if "qpos" in fr:
            q = np.asarray(fr["qpos"], dtype=np.float64).reshape(-1)
            if q.shape[0] == m.nq:
                d.qpos[:] = _frame_array(fr, "qpos", (m.nq,), i)
            elif q.shape[0] == len(qadr):
                d.qpos[qadr] = _frame_array(fr, "qpos", (len(qadr),), i)
            else:
                raise LapsimError(f"episode frame {i}: field 'qpos' has {q.shape[0]} values; expected {m.nq} "
                                  f"(model.nq) or {len(qadr)} (the actuated joints)")
            mujoco.mj_kinematics(m, d)
            mujoco.mj_flex(m, d)
        if "xpos" in fr or "xquat" in fr:
            d.xpos[:] = _frame_array(fr, "xpos", (m.nbody, 3), i)
            d.xquat[:] = _frame_array(fr, "xquat", (m.nbody, 4), i)
        if "flexvert_xpos" in fr:
            d.flexvert_xpos[:] = _frame_array(fr, "flexvert_xpos", (m.nflexvert, 3), i)
        steps[i], times[i] = step, t
        xpos[i], xquat[i] = d.xpos[moving], d.xquat[moving]
        set_time(rec, step=step, time=t)
        logger._log_tissue_and_camera()
        for arm in scene.arms:
            pos, _ = scene.tip_pose(arm)
            tips[arm].append(pos)
            joints[arm].append(scene.joint_positions(arm))
        if fr.get("theta") is not None:
            rec.log(f"plots/theta/{name}", rr.Scalars([float(fr["theta"])]))
        if fr.get("mode") is not None:
            mode = fr["mode"]
            value = MODE_VALUES.get(str(mode).lower()) if isinstance(mode, str) else float(mode)
            if value is None:
                raise LapsimError(f"episode frame {i}: field 'mode' is {mode!r}; use 'manual' or 'automatic'")
            rec.log(f"plots/mode/{name}", rr.Scalars([value]))
            if mode != last_mode:
                rec.log("log/events", rr.TextLog(f"{name}: mode {mode}", level="INFO"))
                last_mode = mode
        if fr.get("subtask") is not None:
            sub_rows.append(i)
            sub_vals.append(_subtask_index(fr["subtask"], subtasks, seen_subtasks))
        if fr.get("subtask") is not None and fr["subtask"] != last_subtask:
            rec.log("log/subtasks", rr.TextLog(f"{name}: subtask {fr['subtask']}", level="INFO"))
            last_subtask = fr["subtask"]
        for ev in fr.get("events") or ():
            ev_t, text = _event_text(ev)
            if ev_t is not None:
                set_time(rec, step=step, time=ev_t)
            rec.log("log/events", rr.TextLog(f"{name}: {text}", level="INFO"))
            if ev_t is not None:
                set_time(rec, step=step, time=t)
        for key, value in (fr.get("scalars") or {}).items():
            rec.log(f"plots/{key}", rr.Scalars([float(value)]))
    if n:
        idx = time_columns(steps, times)
        for j, b in enumerate(moving.tolist()):
            rec.send_columns(logger.entities[b], indexes=idx, columns=rr.Transform3D.columns(
                translation=xpos[:, j], quaternion=quat_xyzw(xquat[:, j])))
        for arm in scene.arms:
            rec.send_columns(f"plots/joints/{arm}/{name}", indexes=idx,
                             columns=rr.Scalars.columns(scalars=np.asarray(joints[arm], dtype=np.float64)))
            rec.send_columns(f"plots/tip/{arm}/{name}", indexes=idx,
                             columns=rr.Scalars.columns(scalars=np.asarray(tips[arm], dtype=np.float64)))
        if sub_rows:
            rec.send_columns(f"plots/subtask/{name}", indexes=time_columns(steps[sub_rows], times[sub_rows]),
                             columns=rr.Scalars.columns(scalars=np.asarray(sub_vals)))
    for a, arm in enumerate(scene.arms):
        if tips[arm]:
            rec.log(f"world/task/tips/{arm}/{name}", rr.LineStrips3D([np.array(tips[arm])], radii=0.0006,
                                                                      colors=ARM_COLORS[a % len(ARM_COLORS)]),
                    static=True)
    return logger
