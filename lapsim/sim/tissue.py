"""Deformable-proxy tissue built into an :class:`mujoco.MjSpec`: a cuttable 1-D duct and a 2-D membrane.

Both proxies are made of *vertex bodies*: point masses that are children of the world body, each with
three world-aligned slide joints (3 dofs; the duct's joints are damped, which ``implicitfast``
integrates implicitly; MuJoCo forbids joint damping on flex vertices, so the membrane uses flex edge
damping). Each slide joint carries an armature of a few vertex masses: MuJoCo's soft constraints are
stiff in proportion to the mass they act on, so this stiffens the tissue without making it heavier.
What holds the vertices together differs:

- **Duct** (:func:`add_duct`, e.g. the cystic duct): a chain ``anchor_a - v_0 - ... - v_{n-1} - anchor_b``.
  Every link is a two-point spatial tendon whose length is held at its rest length by its own
  ``mjEQ_TENDON`` equality. One equality per link is what makes the duct cuttable anywhere: dividing
  it means switching off the equality of the link between the scissor blades (``data.eq_active``).
  A flex's edge equality would be one constraint for the whole flex and could not be cut. The chain
  is laid out with a small slack, sagging along gravity, so that it is at rest when the scene starts.
  Collision: one sphere of the duct radius per vertex; the tendons render the duct as a tube.
  Measured on the laptrainer (one core, 2 ms, instrument pressing): as fast as a 1-D flex with edge
  equality of the same vertices (about 31 000 vs 29 000 steps/s in one run), and it can be cut.
  *Bending* (off by default, ``add_duct(..., bending=EI)``): the vertices move on world-aligned slides,
  so the joint positions ``q`` are the vertices' displacements from the rest layout, and the discrete
  curvature vector at point ``j``, ``c_j = p_{j-1} - 2 p_j + p_{j+1}``, minus its rest value, is exactly
  a *fixed tendon* ``q_{j-1} - 2 q_j + q_{j+1}`` (one per axis). A tendon spring of stiffness
  ``EI / l^3`` (``l`` the mean rest length of the two links at ``j``) on each is the discrete elastic
  rod's bending energy ``EI |c_j - c_j^0|^2 / (2 l^3)`` about the rest shape: linear, passive (no
  constraint rows), with the rest curvature fixed in the world frame (a small-rotation model, which the
  attached anatomy, moving a few millimetres, keeps valid). Cutting a link removes the two bending
  springs that span it (:meth:`BoundDuct.cut_bending`).
- **Membrane** (:func:`add_membrane`, e.g. the gallbladder wall): a coarse 2-D flex (e.g. 5x5) whose
  edges keep their rest length through the flex edge equality (one ``mjEQ_FLEX`` constraint, the cheap
  reduced model measured in design.md section 3). Vertices on the pinned edges are static bodies fixed
  to an anatomy body.

Tissue geoms and flexes use ``contype=2, conaffinity=1``: they collide with the instruments and the
platform (MuJoCo's default bits 1/1) but never with each other, so adjacent vertices, the duct and the
membrane, and the anatomy they hang from create no contacts.

The builders return small frozen dataclasses of names (:class:`DuctHandles`, :class:`MembraneHandles`);
``handles.bind(model)`` resolves them to ids and gives the accessors that read tissue state from
``(model, data)``: vertex positions, link lengths, stretch, tension and whether the duct is divided.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from lapsim import geometry
from lapsim.errors import LapsimError

TISSUE_CONTYPE = 2
TISSUE_CONAFFINITY = 1

#: Flexural rigidity EI of the cystic duct for ``add_duct(..., bending=DUCT_BENDING)``, N m^2.
#: Estimate: a tube of outer radius 2.5 mm and wall 0.5 mm (cystic duct 1-5 mm across, Gray's Anatomy)
#: has I = pi/4 (r_o^4 - r_i^4) = 1.8e-11 m^4; with a wall modulus E of about 1 MPa (soft biliary and
#: vascular wall at low strain, 0.5-3 MPa) EI = 1.8e-5 N m^2. The value used is 1.0e-5 N m^2, a
#: little below, because the springs are explicit: with 4 mm links and vertex inertia 5.7 g per slide
#: (mass + armature) the stiffest curvature mode (16 EI / l^3) stays below the 2 ms step's stability
#: limit (omega dt < 2) at EI < 2.3e-5 N m^2 (measured: 2.7e-5 diverges); shorter links get more
#: armature (:func:`bending_armature`). tests/test_duct_physics.py measures the recovery.
DUCT_BENDING = 1.0e-5
#: Damping of each curvature spring, N s/m: it removes the ring of the bent duct's recoil within a
#: few tenths of a second (measured in tests/test_duct_physics.py); integrated implicitly.
BEND_DAMPING = 0.05

_DUCT_RGBA = (0.93, 0.82, 0.55, 1.0)
_MEMBRANE_RGBA = (0.45, 0.62, 0.32, 1.0)


# --------------------------------------------------------------------------------------------- helpers
def body_world_pose(spec: mujoco.MjSpec, body_name: str) -> tuple[np.ndarray, np.ndarray]:
    """World position and rotation matrix of a spec body at its reference pose (walks the parents).

    The bodies along the chain must use ``pos``/``quat`` (the MjSpec default), not an alternative
    orientation, which holds for every body lapsim's builders create.
    """
    body = spec.body(body_name) if body_name != "world" else spec.worldbody
    if body is None:
        raise LapsimError(f"tissue: no body named {body_name!r} in the scene spec")
    pos, rot = np.zeros(3), np.eye(3)
    chain = []
    while body is not None and body.name != "world":
        chain.append(body)
        body = body.parent
    for b in reversed(chain):
        pos = pos + rot @ np.asarray(b.pos, dtype=float)
        q = np.asarray(b.quat, dtype=float)
        rot = rot @ geometry.mj_quat2mat(q / np.linalg.norm(q))
    return pos, rot


def _add_vertex_body(spec: mujoco.MjSpec, name: str, pos, mass: float, damping: float, armature: float,
                     radius: float, rgba, collide: bool) -> mujoco.MjsBody:
    body = spec.worldbody.add_body(name=name, pos=list(map(float, pos)))
    body.explicitinertial = True
    body.mass = float(mass)
    inertia = 0.4 * mass * radius * radius
    body.inertia = [inertia, inertia, inertia]
    for axis, tag in (((1, 0, 0), "x"), ((0, 1, 0), "y"), ((0, 0, 1), "z")):
        body.add_joint(name=f"{name}_{tag}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=list(axis),
                       damping=float(damping), armature=float(armature))
    if collide:
        body.add_geom(name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0, 0],
                      rgba=list(rgba), contype=TISSUE_CONTYPE, conaffinity=TISSUE_CONAFFINITY,
                      condim=3, friction=[1.0, 0.005, 0.0001], solref=[0.01, 1.0],
                      solimp=[0.9, 0.95, 0.001, 0.5, 2.0], group=1)
    body.add_site(name=f"{name}_site", pos=[0, 0, 0], size=[radius * 0.5, 0, 0], group=5)
    return body


def _sag_curve(start: np.ndarray, end: np.ndarray, n_points: int, slack: float) -> np.ndarray:
    """``n_points`` points from start to end on a parabola sagging along gravity, whose arc length is
    ``(1 + slack)`` times the chord; equally spaced in arc length."""
    chord = end - start
    length = float(np.linalg.norm(chord))
    if length <= 0:
        raise LapsimError("tissue: a duct's two ends must be distinct points")
    axis = chord / length
    down = np.array([0.0, 0.0, -1.0]) - axis * (-axis[2])
    if np.linalg.norm(down) < 1e-6:  # a vertical duct sags sideways
        down = np.array([1.0, 0.0, 0.0]) - axis * axis[0]
    down /= np.linalg.norm(down)
    u = np.linspace(0.0, 1.0, 2001)

    def arc(h: float) -> np.ndarray:
        pts = start + np.outer(u, chord) + np.outer(4 * h * u * (1 - u), down)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(seg)])

    lo, hi = 0.0, length
    target = (1.0 + slack) * length
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if arc(mid)[-1] < target:
            lo = mid
        else:
            hi = mid
    h = 0.5 * (lo + hi)
    s = arc(h)
    ui = np.interp(np.linspace(0.0, s[-1], n_points), s, u)
    return start + np.outer(ui, chord) + np.outer(4 * h * ui * (1 - ui), down)


# ------------------------------------------------------------------------------------------------ duct
@dataclass(frozen=True)
class DuctHandles:
    """Names of everything :func:`add_duct` put in the spec, in order from end ``a`` to end ``b``.

    ``vertex_bodies[k]`` is the k-th free vertex; link ``k`` joins point ``k`` and point ``k+1`` of the
    point list ``[anchor_a, v_0, ..., v_{n-1}, anchor_b]`` and has tendon ``link_tendons[k]``, equality
    ``link_equalities[k]`` and rest length ``rest_lengths[k]``.
    """

    name: str
    vertex_bodies: tuple[str, ...]
    anchor_sites: tuple[str, str]
    anchor_bodies: tuple[str, str]
    link_tendons: tuple[str, ...]
    link_equalities: tuple[str, ...]
    rest_lengths: tuple[float, ...]
    radius: float
    #: bending springs (empty without ``bending``): ``bend_points[i]`` is the point index ``j`` (in the
    #: point list) of the curvature tendons ``bend_tendons[i] = (x, y, z)``; ``bending`` is EI (N m^2)
    bend_points: tuple[int, ...] = ()
    bend_tendons: tuple[tuple[str, str, str], ...] = ()
    bending: float = 0.0

    @property
    def n_links(self) -> int:
        return len(self.link_tendons)

    @property
    def length(self) -> float:
        """Rest arc length from anchor a to anchor b, metres."""
        return float(sum(self.rest_lengths))

    def arc_position(self, link: int, t: float) -> float:
        """Rest arc length (m) from end ``a`` of the point at fraction ``t`` along link ``link``."""
        rest = np.asarray(self.rest_lengths)
        return float(rest[:link].sum() + np.clip(t, 0.0, 1.0) * rest[link])

    def bind(self, model: mujoco.MjModel) -> "BoundDuct":
        return BoundDuct(self, model)


class BoundDuct:
    """A duct resolved against a compiled model: ids, and accessors that read its state from data."""

    def __init__(self, handles: DuctHandles, model: mujoco.MjModel):
        self.handles = handles

        def ident(kind, name):
            i = mujoco.mj_name2id(model, kind, name)
            if i < 0:
                raise LapsimError(f"duct {handles.name!r}: the model has no {kind.name[6:].lower()} {name!r}")
            return i

        self.vertex_ids = np.array([ident(mujoco.mjtObj.mjOBJ_BODY, b) for b in handles.vertex_bodies])
        self.anchor_site_ids = np.array([ident(mujoco.mjtObj.mjOBJ_SITE, s) for s in handles.anchor_sites])
        self.tendon_ids = np.array([ident(mujoco.mjtObj.mjOBJ_TENDON, t) for t in handles.link_tendons])
        self.eq_ids = np.array([ident(mujoco.mjtObj.mjOBJ_EQUALITY, e) for e in handles.link_equalities])
        self.rest_lengths = np.asarray(handles.rest_lengths, dtype=float)
        self.tendon_rgba0 = np.array(model.tendon_rgba[self.tendon_ids])
        self.bend_points = np.asarray(handles.bend_points, dtype=int)
        self.bend_ids = np.array([[ident(mujoco.mjtObj.mjOBJ_TENDON, t) for t in row] for row in handles.bend_tendons],
                                 dtype=int).reshape(-1, 3)
        self.bend_stiffness0 = np.array(model.tendon_stiffness[self.bend_ids])
        self.bend_damping0 = np.array(model.tendon_damping[self.bend_ids])

    def cut_bending(self, model: mujoco.MjModel, link: int) -> None:
        """Remove the bending springs that span ``link`` (centred on its two end points): the two
        stumps bend independently once it is cut."""
        rows = np.flatnonzero((self.bend_points == link) | (self.bend_points == link + 1))
        if rows.size:
            model.tendon_stiffness[self.bend_ids[rows]] = 0.0
            model.tendon_damping[self.bend_ids[rows]] = 0.0

    def restore_bending(self, model: mujoco.MjModel) -> None:
        if self.bend_ids.size:
            model.tendon_stiffness[self.bend_ids] = self.bend_stiffness0
            model.tendon_damping[self.bend_ids] = self.bend_damping0

    def curvature(self, data: mujoco.MjData) -> np.ndarray:
        """Discrete curvature (1/m) at the interior points ``1..n`` of the point list: the turning
        angle between the two links at the point divided by their mean length."""
        p = self.points(data)
        a, b = p[1:-1] - p[:-2], p[2:] - p[1:-1]
        la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        cos = np.clip((a * b).sum(axis=1) / np.maximum(la * lb, 1e-18), -1.0, 1.0)
        return np.arccos(cos) / np.maximum(0.5 * (la + lb), 1e-12)

    def points(self, data: mujoco.MjData) -> np.ndarray:
        """World positions (n+2, 3) of ``[anchor_a, v_0, ..., v_{n-1}, anchor_b]``."""
        return np.vstack([data.site_xpos[self.anchor_site_ids[0]], data.xpos[self.vertex_ids],
                          data.site_xpos[self.anchor_site_ids[1]]])

    def vertex_positions(self, data: mujoco.MjData) -> np.ndarray:
        return np.array(data.xpos[self.vertex_ids])

    def link_midpoints(self, data: mujoco.MjData) -> np.ndarray:
        p = self.points(data)
        return 0.5 * (p[:-1] + p[1:])

    def link_lengths(self, data: mujoco.MjData) -> np.ndarray:
        p = self.points(data)
        return np.linalg.norm(np.diff(p, axis=0), axis=1)

    def intact(self, data: mujoco.MjData) -> np.ndarray:
        """Boolean per link: its equality is still active (not cut)."""
        return np.asarray(data.eq_active[self.eq_ids], dtype=bool)

    def divided(self, data: mujoco.MjData) -> bool:
        return not bool(self.intact(data).all())

    def cut_links(self, data: mujoco.MjData) -> list[int]:
        return [int(k) for k in np.flatnonzero(~self.intact(data))]

    def stretch(self, data: mujoco.MjData) -> float:
        """Largest link strain (length / rest length - 1) over the intact links; 0 if none is intact."""
        ok = self.intact(data)
        if not ok.any():
            return 0.0
        strain = self.link_lengths(data)[ok] / self.rest_lengths[ok] - 1.0
        return float(strain.max())

    def tension(self, data: mujoco.MjData) -> float:
        """Largest constraint force (N) of the intact links' length equalities in the last step;
        positive when the duct is pulled (0 when slack)."""
        n = data.nefc
        if n == 0:
            return 0.0
        kind = data.efc_type[:n]
        ids = data.efc_id[:n]
        rows = (kind == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & np.isin(ids, self.eq_ids)
        if not rows.any():
            return 0.0
        # a tendon-length equality pulls when its force is negative (it shortens the tendon)
        return float(max(0.0, -data.efc_force[:n][rows].min()))

    def nearest_link(self, data: mujoco.MjData, point, intact_only: bool = True) -> tuple[int, float, float]:
        """(link, t, distance): the link whose segment passes nearest ``point``, the fraction ``t``
        along it of the nearest point, and the distance (m). Links already cut are skipped if asked."""
        p = self.points(data)
        a, b = p[:-1], p[1:]
        ab = b - a
        denom = np.maximum((ab * ab).sum(axis=1), 1e-18)
        t = np.clip(((np.asarray(point) - a) * ab).sum(axis=1) / denom, 0.0, 1.0)
        dist = np.linalg.norm(a + t[:, None] * ab - point, axis=1)
        if intact_only:
            dist = np.where(self.intact(data), dist, np.inf)
        k = int(np.argmin(dist))
        return k, float(t[k]), float(dist[k])


def add_duct(spec: mujoco.MjSpec, name: str, start, end, *, anchor_a: str = "world", anchor_b: str = "world",
             n_vertices: int = 14, radius: float = 0.0025, mass: float = 0.02, slack: float = 0.04,
             damping: float = 0.05, armature_ratio: float = 3.0, solref=(0.01, 1.0),
             solimp=(0.995, 0.998, 0.001, 0.5, 2.0),
             rgba=_DUCT_RGBA, collide: bool = True, bending: float | None = None,
             bending_damping: float = BEND_DAMPING) -> DuctHandles:
    """Add a cuttable duct of ``n_vertices`` free vertices from ``start`` to ``end`` (world coordinates).

    ``anchor_a``/``anchor_b``: bodies the ends are attached to (a site is added on each at the end
    point; the end links are tendons from those sites to the first/last vertex). ``mass`` is the duct's
    total mass (kg), shared by the vertices; ``slack`` is the extra rest length over the straight
    distance (the duct sags that much under gravity); ``damping`` is each vertex slide joint's damping
    (N s/m); ``armature_ratio`` gives each slide joint an armature of that many times the vertex mass
    (inertia without weight: it makes the mass-scaled soft constraints stiffer without more sag);
    ``solref``/``solimp`` are those of every link's length equality. The defaults give a duct of about
    500 N/m end to end (6 cm long), without chatter at 2 ms.

    ``bending``: the duct's flexural rigidity EI (N m^2), or None (default) for a chain that bends
    freely. Each interior point gets three fixed-tendon springs (module docstring) of stiffness
    ``EI / l^3`` and damping ``bending_damping`` (N s/m, integrated implicitly by ``implicitfast``); a
    point next to an anchor is included when the anchor body is static or moves on three world-aligned
    slides (the gallbladder, a membrane vertex), otherwise skipped. :data:`DUCT_BENDING` is the
    documented value to use.
    """
    if n_vertices < 2:
        raise LapsimError(f"duct {name!r}: n_vertices must be >= 2, got {n_vertices}")
    start = np.asarray(start, dtype=float)
    end = np.asarray(end, dtype=float)
    pts = _sag_curve(start, end, n_vertices + 2, slack)
    anchor_sites = []
    for which, body_name, p in (("a", anchor_a, pts[0]), ("b", anchor_b, pts[-1])):
        bpos, brot = body_world_pose(spec, body_name)
        body = spec.worldbody if body_name == "world" else spec.body(body_name)
        site_name = f"{name}/anchor_{which}"
        body.add_site(name=site_name, pos=list(geometry.frame_points(bpos, brot, p)), size=[radius * 0.5, 0, 0], group=5)
        anchor_sites.append(site_name)
    vmass = mass / n_vertices
    armature = armature_ratio * vmass
    if bending is not None:
        armature = max(armature, bending_armature(spec, pts, float(bending)) - vmass)
    vertex_names = []
    for k in range(n_vertices):
        vname = f"{name}/v{k}"
        _add_vertex_body(spec, vname, pts[k + 1], vmass, damping, armature, radius, rgba, collide)
        vertex_names.append(vname)
    site_names = [anchor_sites[0]] + [f"{v}_site" for v in vertex_names] + [anchor_sites[1]]
    tendons, equalities, rest = [], [], []
    for k in range(n_vertices + 1):
        tname, ename = f"{name}/link{k}", f"{name}/link{k}_eq"
        ten = spec.add_tendon(name=tname, width=radius, rgba=list(rgba))
        ten.wrap_site(site_names[k])
        ten.wrap_site(site_names[k + 1])
        # one tendon: its length is held at the reference (qpos0) length, which is the rest length
        spec.add_equality(name=ename, type=mujoco.mjtEq.mjEQ_TENDON, name1=tname,
                          objtype=mujoco.mjtObj.mjOBJ_TENDON, data=[0.0, 1.0] + [0.0] * 10,
                          solref=list(solref), solimp=list(solimp))
        tendons.append(tname)
        equalities.append(ename)
        rest.append(float(np.linalg.norm(pts[k + 1] - pts[k])))
    bend_points, bend_tendons = [], []
    if bending is not None:
        bending = float(bending)
        if not np.isfinite(bending) or bending <= 0:
            raise LapsimError(f"duct {name!r}: bending (EI, N m^2) must be a positive number, got {bending}")
        # the translation joints (x, y, z) of every point of the list: None for a static anchor
        point_joints = [_translation_joints(spec, anchor_a)]
        point_joints += [tuple(f"{v}_{tag}" for tag in "xyz") for v in vertex_names]
        point_joints.append(_translation_joints(spec, anchor_b))
        for j in range(1, n_vertices + 1):
            triple = point_joints[j - 1:j + 2]
            if any(pj is False for pj in triple):
                continue  # an anchor on a body that turns: no linear curvature spring there
            l_mean = 0.5 * (rest[j - 1] + rest[j])
            names3 = []
            for axis, tag in enumerate("xyz"):
                tname = f"{name}/bend{j}_{tag}"
                ten = spec.add_tendon(name=tname, stiffness=bending / l_mean ** 3, damping=float(bending_damping),
                                      springlength=[0.0, 0.0])
                for pj, coef in zip(triple, (1.0, -2.0, 1.0)):
                    if pj is not None:
                        ten.wrap_joint(pj[axis], coef)
                names3.append(tname)
            bend_points.append(j)
            bend_tendons.append(tuple(names3))
    return DuctHandles(name=name, vertex_bodies=tuple(vertex_names), anchor_sites=tuple(anchor_sites),
                       anchor_bodies=(anchor_a, anchor_b), link_tendons=tuple(tendons),
                       link_equalities=tuple(equalities), rest_lengths=tuple(rest), radius=float(radius),
                       bend_points=tuple(bend_points), bend_tendons=tuple(bend_tendons),
                       bending=0.0 if bending is None else bending)


#: The stiffest curvature mode of a chain whose springs are explicit is kept at omega * dt <= this.
BEND_OMEGA_DT = 1.5


def bending_armature(spec: mujoco.MjSpec, points: np.ndarray, bending: float) -> float:
    """The inertia per vertex slide (kg, mass plus armature) that keeps the curvature springs of a duct
    through ``points`` stable under the spec's time step: the stiffest mode of the (1, -2, 1) springs
    has stiffness 16 EI / l^3 (l the shortest link), so omega dt <= BEND_OMEGA_DT needs
    m >= 16 EI dt^2 / (l^3 BEND_OMEGA_DT^2). Armature is inertia without weight: the static bending
    stiffness and the sag stay as documented, only the duct's fastest wobble is slowed. For the 4 mm
    links of the tissue-division duct this is below its own 5.7 g; the clip scene's shorter duct
    (2.6-3.2 mm links) needs up to 17 g."""
    l_min = float(np.linalg.norm(np.diff(np.asarray(points), axis=0), axis=1).min())
    dt = float(spec.option.timestep)
    return 16.0 * bending * dt * dt / (l_min ** 3 * BEND_OMEGA_DT ** 2)


def _translation_joints(spec: mujoco.MjSpec, body_name: str):
    """The (x, y, z) slide joint names of a body that moves by world-aligned translation only (three
    slides along x, y, z, parent the world); None for a static body (no joint up to the world); False
    otherwise (a body that may turn: a curvature spring through it would not be linear)."""
    if body_name == "world":
        return None
    body = spec.body(body_name)
    chain, b = [], body
    while b is not None and b.name != "world":
        chain.append(b)
        b = b.parent
    if not any(len(c.joints) for c in chain):
        return None
    if len(chain) != 1 or len(body.joints) != 3:
        return False
    q = np.asarray(body.quat, dtype=float)
    if not np.allclose(q / np.linalg.norm(q), [1, 0, 0, 0]):
        return False
    found = {}
    for joint in body.joints:
        if joint.type != mujoco.mjtJoint.mjJNT_SLIDE:
            return False
        axis = np.asarray(joint.axis, dtype=float)
        axis = axis / np.linalg.norm(axis)
        for k, tag in enumerate("xyz"):
            if np.allclose(axis, np.eye(3)[k]):
                found[tag] = joint.name
    return tuple(found[t] for t in "xyz") if len(found) == 3 else False


# -------------------------------------------------------------------------------------------- membrane
_EDGES = ("u0", "u1", "v0", "v1")


@dataclass(frozen=True)
class MembraneHandles:
    """Names of a membrane's parts. ``vertex_bodies`` is the grid in row-major order ``[j * nu + i]``
    (i along ``u``, j along ``v``); ``free_vertex_bodies`` are those that move (graspable)."""

    name: str
    flex: str
    equality: str
    shape: tuple[int, int]
    vertex_bodies: tuple[str, ...]
    free_vertex_bodies: tuple[str, ...]
    pinned_vertex_bodies: tuple[str, ...]
    anchor_body: str

    def bind(self, model: mujoco.MjModel) -> "BoundMembrane":
        return BoundMembrane(self, model)


class BoundMembrane:
    def __init__(self, handles: MembraneHandles, model: mujoco.MjModel):
        self.handles = handles
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in handles.vertex_bodies]
        if min(ids) < 0:
            raise LapsimError(f"membrane {handles.name!r}: the model lacks some of its vertex bodies")
        self.vertex_ids = np.array(ids)
        self.flex_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, handles.flex)
        self.eq_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, handles.equality)

    def vertex_positions(self, data: mujoco.MjData) -> np.ndarray:
        """World positions, shape (nv, nu, 3) (row j along v, column i along u)."""
        nu, nv = self.handles.shape
        return np.array(data.xpos[self.vertex_ids]).reshape(nv, nu, 3)


def add_membrane(spec: mujoco.MjSpec, name: str, origin, u_axis, v_axis, size=(0.05, 0.04), *,
                 shape=(6, 6), pinned=("v1",), anchor_body: str = "world", mass: float = 0.03,
                 thickness: float = 0.003, damping: float = 0.01, armature_ratio: float = 3.0, solref=(0.01, 1.0),
                 solimp=(0.95, 0.99, 0.001, 0.5, 2.0), rgba=_MEMBRANE_RGBA, bulge: float = 0.0,
                 outline: str = "rectangle", foundation: float = 0.0) -> MembraneHandles:
    """Add a rectangular membrane: a ``shape = (nu, nv)`` grid spanning ``size = (width, height)`` from
    ``origin`` along the unit directions ``u_axis`` and ``v_axis`` (world coordinates).

    ``pinned``: the edges fixed to ``anchor_body``, any of ``"u0"``, ``"u1"`` (the first/last column,
    i = 0 / nu-1) and ``"v0"``, ``"v1"`` (the first/last row). ``mass`` is the total mass of the free
    vertices; ``thickness`` is the flex collision diameter; ``damping`` is the flex edge damping (flex
    vertex joints may not have joint damping); ``armature_ratio`` as in :func:`add_duct`;
    ``solref``/``solimp`` are the edge equality's. ``bulge`` (m, default 0: flat) gives the membrane a
    rounded rest shape, a dome like the face of an organ: each vertex is moved along ``u x v`` by
    ``bulge sin(pi i / (nu - 1)) sin(pi j / (nv - 1))``, so the border stays in the plane and the middle
    stands out by ``bulge`` (the flex takes its rest lengths from these positions).

    ``outline``: ``"rectangle"`` (default) or ``"ellipse"``: the grid is mapped onto the ellipse inscribed
    in the rectangle (the square-to-disc map ``x = s sqrt(1 - t^2 / 2)``, ``y = t sqrt(1 - s^2 / 2)`` on
    ``s, t`` in [-1, 1]), so the border rows and columns lie on the ellipse and the corners at its 45
    degree points: the same grid and topology with a rounded border.

    ``foundation`` (N/m, default 0: none): a spring on each free vertex's three slides pulling it back to
    its rest position, the organ's content under its wall (a Winkler foundation): a pressed or pulled
    point moves and springs back when let go. Passive and linear, no constraint rows.
    """
    nu, nv = (int(shape[0]), int(shape[1]))
    if not np.isfinite(bulge) or abs(bulge) > 0.5 * max(size):
        raise LapsimError(f"membrane {name!r}: bulge must be finite and at most half the membrane's size, got {bulge}")
    if nu < 2 or nv < 2:
        raise LapsimError(f"membrane {name!r}: shape must be at least 2x2, got {shape}")
    if outline not in ("rectangle", "ellipse"):
        raise LapsimError(f"membrane {name!r}: outline must be 'rectangle' or 'ellipse', got {outline!r}")
    if not np.isfinite(foundation) or foundation < 0:
        raise LapsimError(f"membrane {name!r}: foundation (N/m) must be a non-negative number, got {foundation}")
    bad = [e for e in pinned if e not in _EDGES]
    if bad:
        raise LapsimError(f"membrane {name!r}: unknown pinned edge {bad[0]!r}; use {', '.join(_EDGES)}")
    origin = np.asarray(origin, dtype=float)
    u = np.asarray(u_axis, dtype=float)
    v = np.asarray(v_axis, dtype=float)
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    normal = np.cross(u, v)
    normal /= np.linalg.norm(normal)
    bpos, brot = body_world_pose(spec, anchor_body)
    anchor = spec.worldbody if anchor_body == "world" else spec.body(anchor_body)
    n_pinned_edges = {"u0": lambda i, j: i == 0, "u1": lambda i, j: i == nu - 1,
                      "v0": lambda i, j: j == 0, "v1": lambda i, j: j == nv - 1}
    is_pinned = [[any(n_pinned_edges[e](i, j) for e in pinned) for i in range(nu)] for j in range(nv)]
    n_free = sum(not is_pinned[j][i] for j in range(nv) for i in range(nu))
    if n_free == 0:
        raise LapsimError(f"membrane {name!r}: every vertex is pinned")
    vmass = mass / n_free
    names, free, fixed = [], [], []
    for j in range(nv):
        for i in range(nu):
            a, b = i / (nu - 1), j / (nv - 1)
            if outline == "ellipse":
                sa, sb = 2.0 * a - 1.0, 2.0 * b - 1.0
                a = 0.5 * (1.0 + sa * np.sqrt(1.0 - 0.5 * sb * sb))
                b = 0.5 * (1.0 + sb * np.sqrt(1.0 - 0.5 * sa * sa))
            p = origin + u * size[0] * a + v * size[1] * b
            p = p + normal * bulge * np.sin(np.pi * i / (nu - 1)) * np.sin(np.pi * j / (nv - 1))
            vname = f"{name}/v{i}_{j}"
            if is_pinned[j][i]:
                anchor.add_body(name=vname, pos=list(geometry.frame_points(bpos, brot, p)))
                fixed.append(vname)
            else:
                body = _add_vertex_body(spec, vname, p, vmass, 0.0, armature_ratio * vmass, thickness * 0.5, rgba,
                                        collide=False)
                if foundation > 0:
                    for joint in body.joints:  # qpos 0 is the rest position (world-aligned slides)
                        joint.stiffness = [float(foundation), 0.0, 0.0]
                free.append(vname)
            names.append(vname)
    elem = []
    for j in range(nv - 1):
        for i in range(nu - 1):
            a, b, c, d = j * nu + i, j * nu + i + 1, (j + 1) * nu + i, (j + 1) * nu + i + 1
            elem += [a, b, d, a, d, c]
    flex = spec.add_flex()
    flex.name = name
    flex.dim = 2
    flex.vertbody = names
    flex.elem = elem
    flex.radius = thickness * 0.5
    flex.rgba = list(rgba)
    flex.contype = TISSUE_CONTYPE
    flex.conaffinity = TISSUE_CONAFFINITY
    flex.condim = 3
    flex.selfcollide = mujoco.mjtFlexSelf.mjFLEXSELF_NONE
    flex.edgedamping = float(damping)
    eq_name = f"{name}/edges"
    spec.add_equality(name=eq_name, type=mujoco.mjtEq.mjEQ_FLEX, name1=name, objtype=mujoco.mjtObj.mjOBJ_FLEX,
                      solref=list(solref), solimp=list(solimp))
    return MembraneHandles(name=name, flex=name, equality=eq_name, shape=(nu, nv), vertex_bodies=tuple(names),
                           free_vertex_bodies=tuple(free), pinned_vertex_bodies=tuple(fixed),
                           anchor_body=anchor_body)
