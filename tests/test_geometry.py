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


# ------------------------------------------------------------------ rotation and frame utilities, MuJoCo kernels

def test_axis_angle_matrix_and_z_rotation_match_scipy():
    rng = np.random.default_rng(3)
    for _ in range(50):
        axis, angle = rng.normal(size=3), rng.uniform(-4, 4)
        ref = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
        assert np.allclose(Q.axis_angle_matrix(axis, angle), ref, atol=1e-12)
        ref_q = Rotation.from_rotvec([0, 0, angle]).as_quat(scalar_first=True)
        q = Q.z_rotation_quat(angle)
        assert np.allclose(q, ref_q, atol=1e-12) or np.allclose(q, -ref_q, atol=1e-12)


def test_orthonormalize_and_diagonal_conversion():
    q = _random_quats(200, 11)
    R = Rotation.from_quat(q, scalar_first=True).as_matrix()
    noisy = R + 1e-4 * np.random.default_rng(1).normal(size=R.shape)
    ortho = Q.orthonormalize(noisy)
    assert np.allclose(np.einsum("kji,kjl->kil", ortho, ortho), np.eye(3), atol=1e-12)
    assert np.allclose(ortho, R, atol=1e-3)
    # brute force: the nearest rotation is never farther than the true one
    assert np.all(np.linalg.norm(ortho - noisy, axis=(1, 2)) <= np.linalg.norm(R - noisy, axis=(1, 2)) + 1e-12)
    back = Q.from_matrix_diagonal(R)
    assert np.allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)


def test_frame_helpers_invert_the_frame_pose():
    rng = np.random.default_rng(5)
    origin = rng.normal(size=3)
    rot = Rotation.from_quat(_random_quats(1, 2)[0], scalar_first=True)
    local = rng.normal(size=(20, 3))
    world = rot.apply(local) + origin
    R = rot.as_matrix()
    assert np.allclose(Q.frame_points(origin, R, world), local, atol=1e-12)
    assert np.allclose(Q.frame_points(origin, R, world[0]), local[0], atol=1e-12)
    assert np.allclose(Q.frame_vectors(R, rot.apply(local)), local, atol=1e-12)
    assert np.allclose(Q.frame_vectors(R, rot.apply(local[3])), local[3], atol=1e-12)
    M = Rotation.random(4, random_state=4).as_matrix()
    assert np.allclose(Q.frame_matrices(R, M), (rot.inv() * Rotation.from_matrix(M)).as_matrix(), atol=1e-12)


def _mj_inputs(n, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q[::3] /= np.linalg.norm(q[::3], axis=1, keepdims=True)
    q[::7, 1] = 0.0
    q[::11] = [1.0, 0.0, 0.0, 0.0]
    return rng, q


def test_mujoco_kernels_are_bit_identical_to_mujoco():
    mujoco = pytest.importorskip("mujoco")
    rng, qs = _mj_inputs(3000, 8)
    mats, prods = [], []
    for q in qs:
        m = np.empty(9)
        mujoco.mju_quat2Mat(m, q)
        assert np.array_equal(Q.mj_quat2mat(q), m.reshape(3, 3))
        mats.append(m)
        for R in (m, Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix().reshape(9), rng.normal(size=9)):
            out = np.empty(4)
            mujoco.mju_mat2Quat(out, R)
            assert np.array_equal(Q.mj_mat2quat(R.reshape(3, 3)), out, equal_nan=True)
        b = rng.normal(size=4)
        out = np.empty(4)
        mujoco.mju_mulQuat(out, q, b)
        assert np.array_equal(Q.mj_mulquat(q, b), out)
        prods.append((b, out))
        v = rng.normal(size=3)
        out = np.empty(3)
        mujoco.mju_rotVecQuat(out, v, q)
        assert np.array_equal(Q.mj_rotvecquat(q, v), out)
        out = np.empty(4)
        mujoco.mju_negQuat(out, q)
        assert np.array_equal(Q.mj_negquat(q), out)
    # the batched forms agree with the scalar ones
    assert np.array_equal(Q.mj_quat2mat(qs).reshape(-1, 9), np.array(mats))
    assert np.array_equal(Q.mj_mulquat(qs, np.array([b for b, _ in prods])), np.array([p for _, p in prods]))
    assert np.array_equal(Q.mj_mat2quat(np.array(mats).reshape(-1, 3, 3)),
                          np.array([Q.mj_mat2quat(m) for m in mats]))
    # degenerate input behaves like C (no exception): zero and non-finite matrices
    for m in (np.zeros(9), np.full(9, np.nan), np.array([np.inf, 0, 0, 0, 0, 0, 0, 0, 0.0])):
        out = np.empty(4)
        mujoco.mju_mat2Quat(out, m)
        assert np.array_equal(Q.mj_mat2quat(m), out, equal_nan=True)


def test_mujoco_kernels_agree_with_scipy():
    q = _random_quats(100, 9)
    ref = Rotation.from_quat(q, scalar_first=True)
    assert np.allclose(Q.mj_quat2mat(q), ref.as_matrix(), atol=1e-12)
    back = Q.mj_mat2quat(ref.as_matrix())
    assert np.allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)
    p = _random_quats(100, 10)
    prod = (ref * Rotation.from_quat(p, scalar_first=True)).as_quat(scalar_first=True)
    got = Q.mj_mulquat(q, p)
    assert np.allclose(np.abs(np.sum(got * prod, axis=1)), 1.0, atol=1e-12)
    v = np.random.default_rng(0).normal(size=3)
    assert np.allclose(Q.mj_rotvecquat(q[0], v), ref[0].apply(v), atol=1e-12)


def test_slerp_nlerp_matches_scipy_and_slerp():
    q = _random_quats(60, 21)
    p = q + 0.4 * np.random.default_rng(2).normal(size=q.shape)
    near = q + 1e-4 * np.random.default_rng(3).normal(size=q.shape)  # the linear branch
    for a, b in zip(np.concatenate([q, q]), np.concatenate([p, near])):
        b = b / np.linalg.norm(b)
        for u in (0.0, 0.3, 0.5, 1.0):
            got = Q.slerp_nlerp(a, b if a @ b >= 0 else -b, u)
            ref = Slerp([0.0, 1.0], Rotation.from_quat([a, b], scalar_first=True))([u]).as_quat(scalar_first=True)[0]
            assert abs(abs(got @ ref) - 1.0) < 1e-9 and abs(np.linalg.norm(got) - 1.0) < 1e-9
            assert abs(abs(got @ Q.slerp(a, -b, u)) - 1.0) < 1e-9  # the short arc whatever b's sign
