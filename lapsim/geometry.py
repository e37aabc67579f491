"""Unit quaternions in lapsim's convention: scalar first, ``q = (w, x, y, z)``.

scipy's :class:`~scipy.spatial.transform.Rotation` stores quaternions scalar last ``(x, y, z, w)`` by
default; every call here passes ``scalar_first=True`` (or converts with :func:`to_xyzw` / :func:`from_xyzw`),
so that nothing in lapsim ever sees the scipy order.

A rotation ``R`` acts on column vectors, ``v' = R v``; ``multiply(q1, q2)`` is the quaternion of ``R1 R2``
(apply ``R2`` first). ``q`` and ``-q`` are the same rotation; :func:`make_continuous` picks, along a
sequence, the sign that keeps consecutive quaternions in the same hemisphere (``<q_t, q_{t-1}> >= 0``), which
interpolation and averaging need.

Contents: normalisation, sign continuity, the Hamilton product, conjugate/inverse, relative rotations,
conversion to and from rotation matrices, rotating vectors, SLERP re-sampling of a sequence at fractional
indices (scipy ``Slerp``), and the quaternion mean of Markley et al. (2007, "Averaging quaternions", J.
Guidance, Control and Dynamics 30(4)): the eigenvector of the largest eigenvalue of ``M = sum_k w_k q_k q_k^T``,
which is the rotation minimising the weighted sum of squared chordal (Frobenius) distances; scipy's
``Rotation.mean(weights=)`` is the same estimator.

Frames: :func:`frame_points`, :func:`frame_vectors` and :func:`frame_matrices` express world points, free
vectors and rotation matrices in a frame given by its world origin and rotation matrix (the task frame of a
scene, see :meth:`lapsim.sim.scene.Scene.to_task`); :func:`axis_angle_matrix` (Rodrigues),
:func:`z_rotation_quat`, :func:`orthonormalize` (nearest rotation, SVD) and :func:`from_matrix_diagonal`
(largest-diagonal conversion of many matrices) complete the set.

The ``mj_*`` kernels compute exactly what MuJoCo's ``mju_quat2Mat``, ``mju_mat2Quat``, ``mju_mulQuat``,
``mju_negQuat`` and ``mju_rotVecQuat`` compute, bit for bit (the same operations in the order the MuJoCo 4.0
library evaluates them), in numpy, without importing mujoco. The simulator, the task oracles and the recorder
use them, so that recorded demonstrations do not change by a bit; they neither validate nor normalise their
input (like MuJoCo). ``tests/test_geometry.py`` checks them against mujoco itself.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from lapsim.errors import LapsimError

__all__ = [
    "IDENTITY",
    "as_quaternions",
    "normalize",
    "make_continuous",
    "align_to",
    "to_xyzw",
    "from_xyzw",
    "conjugate",
    "inverse",
    "multiply",
    "relative",
    "to_matrix",
    "from_matrix",
    "rotate",
    "angle_between",
    "slerp",
    "slerp_resample",
    "slerp_nlerp",
    "quat_mean",
    "quat_mean_batch",
    "axis_angle_matrix",
    "z_rotation_quat",
    "orthonormalize",
    "from_matrix_diagonal",
    "frame_points",
    "frame_vectors",
    "frame_matrices",
    "mj_quat2mat",
    "mj_mat2quat",
    "mj_mulquat",
    "mj_negquat",
    "mj_rotvecquat",
]

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])

_NORM_TOL = 1e-9


def as_quaternions(q, name: str = "quaternions") -> np.ndarray:
    """``q`` as a float array (..., 4) of finite values with non-zero norm (not yet normalised)."""
    try:
        arr = np.asarray(q, dtype=np.float64)
    except (TypeError, ValueError):
        raise LapsimError(f"{name}: not a numeric array") from None
    if arr.ndim == 0 or arr.shape[-1] != 4:
        raise LapsimError(f"{name}: expected quaternions (..., 4) in (w, x, y, z) order, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise LapsimError(f"{name}: contains NaN or infinite values")
    norms = np.linalg.norm(arr, axis=-1)
    if np.any(norms < _NORM_TOL):
        raise LapsimError(f"{name}: contains a zero quaternion (norm below {_NORM_TOL:g}); not a rotation")
    return arr


def normalize(q, name: str = "quaternions") -> np.ndarray:
    """Unit quaternions (..., 4); a zero, NaN or wrongly shaped input raises :class:`LapsimError`."""
    arr = as_quaternions(q, name)
    return arr / np.linalg.norm(arr, axis=-1, keepdims=True)


def make_continuous(q, reference=None) -> np.ndarray:
    """Flip signs along a sequence (T, 4) so that consecutive quaternions lie in the same hemisphere.

    The first quaternion keeps its sign unless ``reference`` (4,) is given, in which case it is aligned with
    ``reference``. Returns unit quaternions; the rotations are unchanged.
    """
    arr = normalize(q)
    if arr.ndim != 2:
        raise LapsimError(f"make_continuous: expected a sequence (T, 4), got shape {arr.shape}")
    if arr.shape[0] == 0:
        return arr.copy()
    # sign of each step relative to the previous raw sample, accumulated
    dots = np.einsum("ij,ij->i", arr[1:], arr[:-1])
    signs = np.concatenate([[1.0], np.cumprod(np.where(dots < 0.0, -1.0, 1.0))])
    if reference is not None and float(np.dot(arr[0], normalize(reference, "reference"))) < 0.0:
        signs = -signs
    return arr * signs[:, None]


def align_to(q, reference) -> np.ndarray:
    """Each quaternion of ``q`` (..., 4) with the sign that puts it in ``reference``'s hemisphere."""
    arr = normalize(q)
    ref = normalize(reference, "reference")
    d = np.sum(arr * ref, axis=-1, keepdims=True)
    return np.where(d < 0.0, -arr, arr)


def to_xyzw(q) -> np.ndarray:
    """lapsim (w, x, y, z) -> scipy's default (x, y, z, w)."""
    arr = np.asarray(q, dtype=np.float64)
    return np.concatenate([arr[..., 1:4], arr[..., :1]], axis=-1)


def from_xyzw(q) -> np.ndarray:
    """scipy's default (x, y, z, w) -> lapsim (w, x, y, z)."""
    arr = np.asarray(q, dtype=np.float64)
    return np.concatenate([arr[..., 3:4], arr[..., :3]], axis=-1)


def conjugate(q) -> np.ndarray:
    arr = np.asarray(q, dtype=np.float64)
    return arr * np.array([1.0, -1.0, -1.0, -1.0])


def inverse(q) -> np.ndarray:
    """Inverse rotation of unit (or non-unit) quaternions."""
    arr = as_quaternions(q)
    return conjugate(arr) / np.sum(arr * arr, axis=-1, keepdims=True)


def multiply(q1, q2) -> np.ndarray:
    """Hamilton product ``q1 * q2`` (broadcast over leading axes): the rotation ``R1 R2``."""
    a = np.asarray(q1, dtype=np.float64)
    b = np.asarray(q2, dtype=np.float64)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def relative(q_from, q_to, frame: str = "spatial") -> np.ndarray:
    """The rotation taking ``q_from`` to ``q_to``.

    ``frame="spatial"``: ``dq`` with ``q_to = dq * q_from`` (``dq = q_to q_from^-1``, a change expressed in the
    fixed frame); ``frame="body"``: ``q_to = q_from * dq`` (``dq = q_from^-1 q_to``, in the moving frame).
    """
    a = normalize(q_from, "q_from")
    b = normalize(q_to, "q_to")
    if frame == "spatial":
        return multiply(b, conjugate(a))
    if frame == "body":
        return multiply(conjugate(a), b)
    raise LapsimError(f"relative: frame must be 'spatial' or 'body', got {frame!r}")


def to_matrix(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4)."""
    arr = normalize(q)
    shape = arr.shape[:-1]
    mats = Rotation.from_quat(arr.reshape(-1, 4), scalar_first=True).as_matrix()
    return mats.reshape(shape + (3, 3))


def from_matrix(m) -> np.ndarray:
    """Unit quaternions (..., 4), ``w >= 0``, of rotation matrices (..., 3, 3)."""
    arr = np.asarray(m, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] != (3, 3):
        raise LapsimError(f"from_matrix: expected rotation matrices (..., 3, 3), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise LapsimError("from_matrix: contains NaN or infinite values")
    flat = arr.reshape(-1, 3, 3)
    err = np.abs(np.einsum("kji,kjl->kil", flat, flat) - np.eye(3)).max() if flat.size else 0.0
    if err > 1e-6:
        raise LapsimError(f"from_matrix: not a rotation matrix (|R^T R - I| = {err:.2e})")
    q = Rotation.from_matrix(flat).as_quat(canonical=True, scalar_first=True)
    return q.reshape(arr.shape[:-2] + (4,))


def rotate(q, v) -> np.ndarray:
    """``R(q) v`` for vectors (..., 3)."""
    return np.einsum("...ij,...j->...i", to_matrix(q), np.asarray(v, dtype=np.float64))


def angle_between(q1, q2) -> np.ndarray:
    """Rotation angle (rad, in [0, pi]) of ``q1^-1 q2``; insensitive to the sign of either quaternion."""
    a = normalize(q1, "q1")
    b = normalize(q2, "q2")
    d = np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)
    return 2.0 * np.arccos(d)


def slerp(q0, q1, s) -> np.ndarray:
    """Spherical linear interpolation between two quaternions at fractions ``s`` (0 -> q0, 1 -> q1).

    Takes the short arc (``q1`` is sign-aligned with ``q0`` first). Returns (..., 4) for ``s`` of shape (...).
    """
    a = normalize(q0, "q0")
    b = align_to(q1, a)
    s = np.asarray(s, dtype=np.float64)
    d = float(np.clip(np.dot(a, b), -1.0, 1.0))
    omega = np.arccos(d)
    if omega < 1e-10:
        out = a + s[..., None] * (b - a)
    else:
        so = np.sin(omega)
        out = (np.sin((1.0 - s) * omega) / so)[..., None] * a + (np.sin(s * omega) / so)[..., None] * b
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def slerp_nlerp(q0, q1, u: float, nlerp_above: float = 0.9995) -> np.ndarray:
    """One interpolated quaternion at fraction ``u``, the short way round: SLERP, or the normalised linear
    interpolation when ``<q0, q1> > nlerp_above`` (the two within about 3.6 degrees), where SLERP's
    ``1 / sin`` loses precision. Inputs are normalised; no validation (the task oracles' interpolation,
    kept in its own arithmetic so that recorded demonstrations do not change; :func:`slerp` is the
    validated, vectorised one)."""
    q0 = np.asarray(q0, dtype=float) / np.linalg.norm(q0)
    q1 = np.asarray(q1, dtype=float) / np.linalg.norm(q1)
    dot = float(q0 @ q1)
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > nlerp_above:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(min(1.0, dot))
    return (np.sin((1.0 - u) * theta) * q0 + np.sin(u * theta) * q1) / np.sin(theta)


def slerp_resample(q, s) -> np.ndarray:
    """Re-sample a quaternion sequence ``q`` (T, 4) at fractional indices ``s`` (n,) in ``[0, T - 1]``.

    Between samples ``floor(s)`` and ``floor(s) + 1`` the rotation moves along the short great arc
    (scipy ``Slerp`` on the key times ``0, 1, ..., T - 1``). The result is hemisphere-continuous and aligned
    with the input's first quaternion (scipy's own output sign is arbitrary).
    """
    arr = make_continuous(q)
    s = np.asarray(s, dtype=np.float64)
    if s.ndim != 1:
        raise LapsimError(f"slerp_resample: indices must be 1-D, got shape {s.shape}")
    if not np.all(np.isfinite(s)):
        raise LapsimError("slerp_resample: indices contain NaN or infinite values")
    n = arr.shape[0]
    if n == 0:
        raise LapsimError("slerp_resample: empty quaternion sequence")
    if s.size and (s.min() < -1e-9 or s.max() > n - 1 + 1e-9):
        raise LapsimError(f"slerp_resample: indices must lie in [0, {n - 1}], got [{s.min():g}, {s.max():g}]")
    if s.size == 0:
        return np.empty((0, 4))
    s = np.clip(s, 0.0, n - 1)
    if n == 1:
        return np.repeat(arr, s.size, axis=0)
    interp = Slerp(np.arange(n, dtype=np.float64), Rotation.from_quat(arr, scalar_first=True))
    out = interp(s).as_quat(scalar_first=True)
    # carry the sign of the sequence: align each output with the key quaternion just below it
    lower = arr[np.minimum(np.floor(s).astype(np.int64), n - 1)]
    d = np.sum(out * lower, axis=-1)
    return np.where(d[:, None] < 0.0, -out, out)


def quat_mean(q, weights=None, reference=None) -> np.ndarray:
    """Markley's quaternion mean of ``q`` (N, 4) with optional non-negative ``weights`` (N,).

    The principal eigenvector of ``M = sum_k w_k q_k q_k^T`` (invariant to the sign of every ``q_k``). The
    returned unit quaternion is sign-aligned with ``reference`` when given, else with the weighted majority of
    the inputs (``sum_k w_k <mean, q_k> >= 0``). A mean that is not unique (two equal top eigenvalues, e.g. two
    rotations 180 degrees apart with equal weights) raises :class:`LapsimError`.
    """
    arr = normalize(q)
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise LapsimError(f"quat_mean: expected quaternions (N, 4) with N >= 1, got shape {arr.shape}")
    if weights is None:
        w = np.ones(arr.shape[0])
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (arr.shape[0],):
            raise LapsimError(f"quat_mean: weights must have shape ({arr.shape[0]},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise LapsimError("quat_mean: weights must be finite, non-negative and not all zero")
    m = np.einsum("k,ki,kj->ij", w, arr, arr)
    vals, vecs = np.linalg.eigh(m)
    if vals[-1] - vals[-2] <= 1e-12 * max(vals[-1], 1e-300):
        raise LapsimError("quat_mean: the mean rotation is not unique (the inputs are spread symmetrically)")
    mean = vecs[:, -1]
    if reference is not None:
        if float(np.dot(mean, normalize(reference, "reference"))) < 0.0:
            mean = -mean
    elif float(np.sum(w * (arr @ mean))) < 0.0:
        mean = -mean
    return mean / np.linalg.norm(mean)


def quat_mean_batch(q, weights=None, reference=None) -> np.ndarray:
    """Markley means of many sets at once: ``q`` (N, T, 4) -> (T, 4), the mean over axis 0 for each ``t``.

    ``weights`` (N,) applies to every ``t``; ``reference`` (T, 4) fixes the output signs (else the weighted
    majority of the inputs at each ``t``).
    """
    arr = normalize(q)
    if arr.ndim != 3:
        raise LapsimError(f"quat_mean_batch: expected (N, T, 4), got shape {arr.shape}")
    n = arr.shape[0]
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise LapsimError(f"quat_mean_batch: weights must be ({n},), finite, non-negative, not all zero")
    m = np.einsum("k,kti,ktj->tij", w, arr, arr)
    vals, vecs = np.linalg.eigh(m)
    gap = vals[:, -1] - vals[:, -2]
    if np.any(gap <= 1e-12 * np.maximum(vals[:, -1], 1e-300)):
        bad = int(np.argmax(gap <= 1e-12 * np.maximum(vals[:, -1], 1e-300)))
        raise LapsimError(f"quat_mean_batch: the mean rotation at index {bad} is not unique (symmetric inputs)")
    mean = vecs[:, :, -1]
    if reference is not None:
        ref = normalize(reference, "reference")
        s = np.sum(mean * ref, axis=-1)
    else:
        s = np.einsum("k,kt->t", w, np.einsum("kti,ti->kt", arr, mean))
    mean = np.where(s[:, None] < 0.0, -mean, mean)
    return mean / np.linalg.norm(mean, axis=-1, keepdims=True)



# --------------------------------------------------------------------------------------------------
# rotation utilities

def axis_angle_matrix(axis, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about ``axis`` (normalised here) by ``angle`` rad (Rodrigues' formula)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def z_rotation_quat(angle: float) -> np.ndarray:
    """Unit quaternion (4,) of a rotation by ``angle`` rad about the z axis (a yaw)."""
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def orthonormalize(m) -> np.ndarray:
    """The rotation matrices (..., 3, 3) nearest (Frobenius) to ``m``: ``U V^T`` of the SVD ``m = U S V^T``."""
    U, _, Vt = np.linalg.svd(np.asarray(m, dtype=np.float64))
    return U @ Vt


def from_matrix_diagonal(m) -> np.ndarray:
    """Unit quaternions (N, 4) of rotation matrices (N, 3, 3) by the largest-diagonal method (the trace or
    the largest diagonal entry picks the component computed from a square root), normalised; the sign is
    whatever that component's positive root gives (not canonical). Used by the log importer."""
    R = np.asarray(m, dtype=np.float64)
    q = np.empty(R.shape[:-2] + (4,))
    tr = np.trace(R, axis1=-2, axis2=-1)
    diag = np.stack([tr, R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]], axis=-1)
    k = np.argmax(diag, axis=-1)
    for n in range(R.shape[0]):
        r = R[n]
        if k[n] == 0:
            s = 2.0 * math.sqrt(max(1.0 + tr[n], 0.0))
            q[n] = (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
        elif k[n] == 1:
            s = 2.0 * math.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 0.0))
            q[n] = ((r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s)
        elif k[n] == 2:
            s = 2.0 * math.sqrt(max(1.0 + r[1, 1] - r[0, 0] - r[2, 2], 0.0))
            q[n] = ((r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s)
        else:
            s = 2.0 * math.sqrt(max(1.0 + r[2, 2] - r[0, 0] - r[1, 1], 0.0))
            q[n] = ((r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q


# --------------------------------------------------------------------------------------------------
# frames: world -> a frame given by its world origin (3,) and rotation matrix (3, 3)

def frame_points(origin, rot, points) -> np.ndarray:
    """World points (3,) or (N, 3) expressed in the frame (``R^T (p - o)``)."""
    p = np.asarray(points, dtype=float)
    R = np.asarray(rot, dtype=float)
    if p.ndim == 1:
        return R.T @ (p - origin)
    return (p - origin) @ R


def frame_vectors(rot, vectors) -> np.ndarray:
    """World free vectors (3,) or (N, 3) (directions, velocities) expressed in the frame (``R^T v``)."""
    v = np.asarray(vectors, dtype=float)
    R = np.asarray(rot, dtype=float)
    if v.ndim == 1:
        return R.T @ v
    return v @ R


def frame_matrices(rot, mats) -> np.ndarray:
    """World rotation matrices (3, 3) or (N, 3, 3) expressed in the frame (``R^T M``)."""
    return np.asarray(rot, dtype=float).T @ np.asarray(mats, dtype=float)


# --------------------------------------------------------------------------------------------------
# MuJoCo's own arithmetic, in numpy (see the module docstring); (4,)/(3, 3) inputs take a float fast path

_MJ_MINVAL = 1e-15  # mjMINVAL


def mj_quat2mat(q) -> np.ndarray:
    """``mujoco.mju_quat2Mat``: rotation matrix (..., 3, 3) of quaternions (..., 4), not normalised first."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape == (4,):
        w, x, y, z = q.tolist()
        if w == 1 and x == 0 and y == 0 and z == 0:
            return np.eye(3)
        ww, xx, yy, zz = w * w, x * x, y * y, z * z
        return np.array([[(ww - yy) + (xx - zz), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), (ww + yy) - (xx + zz), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), (ww - yy) - (xx - zz)]])
    w, x, y, z = np.moveaxis(q, -1, 0)
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    out = np.stack([(ww - yy) + (xx - zz), 2 * (x * y - w * z), 2 * (x * z + w * y),
                    2 * (x * y + w * z), (ww + yy) - (xx + zz), 2 * (y * z - w * x),
                    2 * (x * z - w * y), 2 * (y * z + w * x), (ww - yy) - (xx - zz)], axis=-1)
    ident = (w == 1) & (x == 0) & (y == 0) & (z == 0)
    out = np.where(ident[..., None], np.eye(3).reshape(9), out)
    return out.reshape(q.shape[:-1] + (3, 3))


def _mj_mat2quat_one(m: list) -> list:
    finite = all(map(math.isfinite, m))
    if not finite or (m[0] + m[4] + m[8] <= 0 and min(
            abs(1 + m[0] - m[4] - m[8]), abs(1 - m[0] + m[4] - m[8]), abs(1 - m[0] - m[4] + m[8])) == 0):
        with np.errstate(all="ignore"):  # C arithmetic on the odd input: NaN/inf, no exception
            return [float(c) for c in _mj_mat2quat_rows(list(np.array(m, dtype=np.float64)), np.sqrt)]
    return _mj_mat2quat_rows(m, math.sqrt)


def _mj_mat2quat_rows(m: list, sqrt) -> list:
    """MuJoCo's branches of mat2Quat, in its order of operations; ``sqrt``: math.sqrt on Python floats, or
    np.sqrt on numpy scalars (IEEE division by zero and square roots of negatives, as in C)."""
    m0, m1, m2, m3, m4, m5, m6, m7, m8 = m
    if m0 + m4 + m8 > 0:
        a = 0.5 * sqrt(1 + m0 + m4 + m8)
        q = [a, 0.25 * (m7 - m5) / a, 0.25 * (m2 - m6) / a, 0.25 * (m3 - m1) / a]
    elif m0 > m4 and m0 > m8:
        a = 0.5 * sqrt(1 + m0 - m4 - m8)
        q = [0.25 * (m7 - m5) / a, a, 0.25 * (m1 + m3) / a, 0.25 * (m2 + m6) / a]
    elif m4 > m8:
        a = 0.5 * sqrt(1 - m0 + m4 - m8)
        q = [0.25 * (m2 - m6) / a, 0.25 * (m1 + m3) / a, a, 0.25 * (m5 + m7) / a]
    else:
        a = 0.5 * sqrt(1 - m0 - m4 + m8)
        q = [0.25 * (m3 - m1) / a, 0.25 * (m2 + m6) / a, 0.25 * (m5 + m7) / a, a]
    norm = sqrt((q[0] * q[0] + q[1] * q[1]) + (q[2] * q[2] + q[3] * q[3]))
    if norm < _MJ_MINVAL:
        return [1.0, 0.0, 0.0, 0.0]
    if abs(norm - 1) > _MJ_MINVAL:
        inv = 1 / norm
        q = [c * inv for c in q]
    return q


def mj_mat2quat(m) -> np.ndarray:
    """``mujoco.mju_mat2Quat``: unit quaternions (..., 4) of rotation matrices (..., 3, 3) (or (..., 9))."""
    arr = np.asarray(m, dtype=np.float64)
    lead = arr.shape[:-2] if arr.shape[-2:] == (3, 3) else arr.shape[:-1]
    flat = arr.reshape(-1, 9)
    out = np.array([_mj_mat2quat_one(r) for r in flat.tolist()]).reshape(lead + (4,))
    return out


def mj_mulquat(a, b) -> np.ndarray:
    """``mujoco.mju_mulQuat``: the Hamilton product ``a * b`` (..., 4)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape == (4,) and b.shape == (4,):
        a0, a1, a2, a3 = a.tolist()
        b0, b1, b2, b3 = b.tolist()
        return np.array([(a0 * b0 - a1 * b1) + (-(a2 * b2) - a3 * b3),
                         (a0 * b1 + a1 * b0) + (a2 * b3 - a3 * b2),
                         (a0 * b2 - a1 * b3) + (a2 * b0 + a3 * b1),
                         (a0 * b3 + a1 * b2) + (-(a2 * b1) + a3 * b0)])
    a0, a1, a2, a3 = np.moveaxis(a, -1, 0)
    b0, b1, b2, b3 = np.moveaxis(b, -1, 0)
    return np.stack([(a0 * b0 - a1 * b1) + (-(a2 * b2) - a3 * b3),
                     (a0 * b1 + a1 * b0) + (a2 * b3 - a3 * b2),
                     (a0 * b2 - a1 * b3) + (a2 * b0 + a3 * b1),
                     (a0 * b3 + a1 * b2) + (-(a2 * b1) + a3 * b0)], axis=-1)


def mj_negquat(q) -> np.ndarray:
    """``mujoco.mju_negQuat``: the conjugate ``(w, -x, -y, -z)``."""
    return conjugate(q)


def mj_rotvecquat(q, v) -> np.ndarray:
    """``mujoco.mju_rotVecQuat``: the vector ``v`` (3,) rotated by the quaternion ``q`` (4,)."""
    w, x, y, z = np.asarray(q, dtype=np.float64).tolist()
    v0, v1, v2 = np.asarray(v, dtype=np.float64).tolist()
    if v0 == 0 and v1 == 0 and v2 == 0:
        return np.zeros(3)
    if w == 1 and x == 0 and y == 0 and z == 0:
        return np.array([v0, v1, v2])
    t0 = w * v0 + y * v2 - z * v1
    t1 = w * v1 + z * v0 - x * v2
    t2 = w * v2 + x * v1 - y * v0
    return np.array([v0 + 2 * (y * t2 - z * t1), v1 + 2 * (z * t0 - x * t2), v2 + 2 * (x * t1 - y * t0)])
