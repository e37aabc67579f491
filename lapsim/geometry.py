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
"""

from __future__ import annotations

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
    "quat_mean",
    "quat_mean_batch",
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

