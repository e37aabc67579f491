"""Quaternions (w, x, y, z) against scipy's Rotation (x, y, z, w) and hand-computed rotations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from lapsim.errors import LapsimError
from lapsim import geometry as Q


def _random_quats(n, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _angle(q1, q2):
    """Rotation angle between quaternions computed through scipy (independent of the module)."""
    r1 = Rotation.from_quat(np.atleast_2d(q1), scalar_first=True)
    r2 = Rotation.from_quat(np.atleast_2d(q2), scalar_first=True)
    return (r1.inv() * r2).magnitude()


def test_order_conversion_and_matrix_match_scipy():
    q = _random_quats(20, 0)
    xyzw = Q.to_xyzw(q)
    assert np.allclose(xyzw[:, 3], q[:, 0]) and np.allclose(xyzw[:, :3], q[:, 1:])
    assert np.allclose(Q.from_xyzw(xyzw), q)
    assert np.allclose(Q.to_matrix(q), Rotation.from_quat(xyzw).as_matrix(), atol=1e-12)
    back = Q.from_matrix(Q.to_matrix(q))
    assert np.allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)


def test_hand_rotation_about_z():
    c = np.cos(np.pi / 4)
    q = np.array([c, 0.0, 0.0, c])  # 90 degrees about z
    assert np.allclose(Q.to_matrix(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert np.allclose(Q.rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-12)


def test_multiply_is_matrix_product_and_relative_frames():
    a, b = _random_quats(2, 1)
    ra, rb = Rotation.from_quat(a, scalar_first=True), Rotation.from_quat(b, scalar_first=True)
    assert np.allclose(Q.to_matrix(Q.multiply(a, b)), (ra * rb).as_matrix(), atol=1e-12)
    dq_s = Q.relative(a, b, "spatial")  # b = dq a
    dq_b = Q.relative(a, b, "body")  # b = a dq
    assert np.allclose(Q.to_matrix(dq_s) @ ra.as_matrix(), rb.as_matrix(), atol=1e-12)
    assert np.allclose(ra.as_matrix() @ Q.to_matrix(dq_b), rb.as_matrix(), atol=1e-12)
    assert np.allclose(Q.to_matrix(Q.inverse(a)), ra.inv().as_matrix(), atol=1e-12)


def test_make_continuous_keeps_rotations_and_hemisphere():
    rv = np.stack([np.linspace(0, 3.0, 50), np.zeros(50), np.linspace(0, 1.0, 50)], axis=1)
    q = Rotation.from_rotvec(rv).as_quat(scalar_first=True)
    rng = np.random.default_rng(2)
    flipped = q * rng.choice([-1.0, 1.0], size=(50, 1))
    out = Q.make_continuous(flipped)
    assert np.all(np.sum(out[1:] * out[:-1], axis=1) >= 0)
    assert np.allclose(np.abs(np.sum(out * q, axis=1)), 1.0)
    ref = -out[0]
    assert np.dot(Q.make_continuous(flipped, reference=ref)[0], ref) > 0


def test_slerp_resample_matches_scipy_and_hand_midpoint():
    q = _random_quats(6, 3)
    s = np.array([0.0, 0.25, 1.5, 2.0, 3.7, 4.999, 5.0])
    ours = Q.slerp_resample(q, s)
    ref = Slerp(np.arange(6.0), Rotation.from_quat(q, scalar_first=True))(s).as_quat(scalar_first=True)
    assert np.all(_angle(ours, ref) < 1e-9)
    # hand case: identity to 90 deg about z; a quarter of the way is 22.5 deg about z
    c = np.cos(np.pi / 4)
    pair = np.array([[1.0, 0, 0, 0], [c, 0, 0, c]])
    mid = Q.slerp_resample(pair, np.array([0.25]))[0]
    assert np.allclose(mid, [np.cos(np.pi / 16), 0, 0, np.sin(np.pi / 16)], atol=1e-12)
    assert np.allclose(Q.slerp(pair[0], pair[1], np.array([0.25]))[0], mid, atol=1e-12)
    with pytest.raises(LapsimError):
        Q.slerp_resample(q, np.array([6.5]))


def test_quat_mean_equals_scipy_weighted_and_sign_invariant():
    base = Rotation.from_rotvec([0.3, -0.2, 0.5])
    rng = np.random.default_rng(4)
    noise = Rotation.from_rotvec(rng.normal(scale=0.3, size=(15, 3)))
    q = (noise * base).as_quat(scalar_first=True)
    w = rng.uniform(0.1, 2.0, size=15)
    ours = Q.quat_mean(q, w)
    ref = Rotation.from_quat(q, scalar_first=True).mean(weights=w).as_quat(scalar_first=True)
    assert _angle(ours, ref)[0] < 1e-9
    signs = rng.choice([-1.0, 1.0], size=(15, 1))
    assert _angle(Q.quat_mean(q * signs, w), ref)[0] < 1e-9
    unweighted = Rotation.from_quat(q, scalar_first=True).mean().as_quat(scalar_first=True)
    assert _angle(Q.quat_mean(q), unweighted)[0] < 1e-9


def test_quat_mean_batch_equals_pointwise_means():
    q = np.stack([_random_quats(7, 10 + k) for k in range(5)])  # (5 sets, 7 times, 4)
    w = np.array([1.0, 2.0, 0.5, 1.0, 3.0])
    batch = Q.quat_mean_batch(q, w)
    for t in range(7):
        ref = Rotation.from_quat(q[:, t], scalar_first=True).mean(weights=w).as_quat(scalar_first=True)
        assert _angle(batch[t], ref)[0] < 1e-8


def test_quat_mean_of_symmetric_pair_is_refused():
    with pytest.raises(LapsimError, match="not unique"):
        Q.quat_mean(np.array([[1.0, 0, 0, 0], [0.0, 1.0, 0, 0]]))


@pytest.mark.parametrize("bad", [np.zeros((3, 4)), np.full((2, 4), np.nan), np.ones((3, 3))])
def test_bad_quaternions_raise(bad):
    with pytest.raises(LapsimError):
        Q.normalize(bad)
