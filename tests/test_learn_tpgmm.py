"""Task-parameterized GMM/GMR: generalization to frames never demonstrated (against the template that generated
the demonstrations, and against a plain GMR in world coordinates), the product of Gaussians against a grid,
equality with scikit-learn's GaussianMixture for one identity frame, EM's monotone log-likelihood, the
likelihood against a block-diagonal GMM on the stacked frames, per-sample frames, save/load and bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.linalg import block_diag
from scipy.stats import multivariate_normal
from sklearn.base import clone

import lapsim.learn as learn
from lapsim.errors import LapsimError
from lapsim.geometry import axis_angle_matrix, from_matrix
from lapsim.learn.gmr import gmr_predict
from lapsim.learn.tpgmm import (TPGMMModel, frames_from_poses, gaussian_product, initial_parameters, project,
                                time_gmr, tpgmm_em)

T = 100


# ------------------------------------------------------------------------------------------------ the template
def _rotation(rng, yaw=0.8, tilt=0.25):
    R = axis_angle_matrix([0.0, 0.0, 1.0], rng.uniform(-yaw, yaw))
    ax = rng.normal(size=3)
    ax[2] = 0.0
    return R @ axis_angle_matrix(ax / np.linalg.norm(ax), rng.uniform(-tilt, tilt))


def _frames(rng):
    """A start frame near the origin and a target frame near (0.1, 0, 0) m, both rotated (yaw +-46 deg, tilt
    +-14 deg), positions +-3 cm."""
    o_s = rng.uniform(-0.03, 0.03, 3)
    o_t = np.array([0.10, 0.0, 0.0]) + rng.uniform(-0.03, 0.03, 3)
    return [_rotation(rng), _rotation(rng)], [o_s, o_t]


def _truth(A, b, n=T):
    """The reach: leaves the start along its x axis with a lift (start frame), arrives along the target's z
    axis with a sideways sway (target frame), blended by a smoothstep of the phase; x(0) = o_s, x(1) = o_t."""
    s = np.linspace(0.0, 1.0, n)
    w = (s * s * (3 - 2 * s))[:, None]
    a = np.stack([0.04 * s, 0 * s, 0.02 * np.sin(np.pi * s)], 1)
    c = np.stack([0 * s, 0.01 * np.sin(np.pi * s), 0.05 * (1 - s)], 1)
    return (1 - w) * (b[0] + a @ A[0].T) + w * (b[1] + c @ A[1].T)


def _reaches(M=8, seed=0, noise=0.0005):
    rng = np.random.default_rng(seed)
    F = [_frames(rng) for _ in range(M)]
    return [_truth(*f) + rng.normal(0.0, noise, (T, 3)) for f in F], F


# ------------------------------------------------------------------------------------------------ (a)
@pytest.mark.parametrize("fusion", ["components", "trajectories"])
def test_reproduces_a_reach_for_new_frames_and_beats_plain_gmr(fusion):
    from sklearn.mixture import GaussianMixture

    demos, F = _reaches()
    model = TPGMMModel(n_components=6, reg_covar=1e-5, fusion=fusion).fit(demos, F, frame_names=["start", "target"])
    s = np.linspace(0.0, 1.0, T)
    world = np.concatenate([np.column_stack([s, d]) for d in demos])
    # the baseline: a GMM of [phase, x] in world coordinates, started from the same time-based segmentation
    w0, mu0, S0 = initial_parameters(world[None], world[:, 0], 6, "time", 1e-5)
    plain = GaussianMixture(6, covariance_type="full", reg_covar=1e-5, weights_init=w0, means_init=mu0[:, 0],
                            precisions_init=np.linalg.inv(S0[:, 0])).fit(world)
    base_mean, _ = gmr_predict(plain.weights_, plain.means_, plain.covariances_, s)
    rng = np.random.default_rng(99)  # frame configurations not seen in training
    tp_err, base_err = [], []
    for _ in range(10):
        A, b = _frames(rng)
        gt = _truth(A, b)
        mean, cov = model.predict((A, b))
        assert mean.shape == (T, 3) and cov.shape == (T, 3, 3)
        assert np.all(np.linalg.eigvalsh(cov) > 0)
        tp_err.append(np.linalg.norm(mean - gt, axis=1))
        base_err.append(np.linalg.norm(base_mean - gt, axis=1))
    tp_err, base_err = np.array(tp_err) * 1e3, np.array(base_err) * 1e3  # mm
    # measured (seed 0): start <= 2.0 mm, end <= 3.4 mm, RMS 9.8-10.0 mm; plain GMR: start 54, end 42, RMS 26
    assert tp_err[:, 0].max() < 5.0 and tp_err[:, -1].max() < 5.0
    assert base_err[:, 0].max() > 30.0 and base_err[:, -1].max() > 30.0
    rms_tp, rms_base = np.sqrt(np.mean(tp_err ** 2)), np.sqrt(np.mean(base_err ** 2))
    assert rms_tp < 13.0 and rms_tp < 0.5 * rms_base


def test_quaternion_frames_and_per_sample_frames_agree_with_constant_ones():
    demos, F = _reaches(M=5, seed=3)
    quat = [(np.asarray(b), from_matrix(np.asarray(A))) for A, b in F]
    Fq = [frames_from_poses(o, q) for o, q in quat]
    for (A, b), (Aq, bq) in zip(F, Fq):
        np.testing.assert_allclose(Aq, A, atol=1e-12)
    per_sample = [([np.repeat(a[None], T, 0) for a in A], [np.repeat(v[None], T, 0) for v in b]) for A, b in F]
    a = TPGMMModel(n_components=4).fit(demos, F)
    b = TPGMMModel(n_components=4).fit(demos, per_sample)
    np.testing.assert_allclose(b.means_, a.means_, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(b.covariances_, a.covariances_, rtol=1e-10, atol=1e-14)
    A, bb = _frames(np.random.default_rng(5))
    m1, c1 = a.predict((A, bb))
    m2, c2 = a.predict(([np.repeat(x[None], T, 0) for x in A], [np.repeat(x[None], T, 0) for x in bb]))
    np.testing.assert_allclose(m2, m1, atol=1e-12)
    np.testing.assert_allclose(c2, c1, atol=1e-15)


def test_a_target_moving_during_the_motion_is_followed():
    """Per-sample frames: the target slides up to 4 cm along y while the reach runs (8 demonstrations); the
    reproduction for a target sliding 3 cm the other way ends where the target is at the end."""
    rng = np.random.default_rng(4)
    s = np.linspace(0.0, 1.0, T)[:, None]
    demos, frames = [], []
    for _ in range(8):
        A, b = _frames(rng)
        slide = b[1] + s * np.array([0.0, 0.04, 0.0]) * rng.uniform(-1, 1)
        x = np.array([_truth(A, [b[0], slide[i]])[i] for i in range(T)])
        demos.append(x + rng.normal(0, 0.0003, x.shape))
        frames.append(([A[0], A[1]], [b[0], slide]))
    model = TPGMMModel(n_components=6).fit(demos, frames)
    r = np.random.default_rng(40)
    for _ in range(5):
        A, b = _frames(r)
        slide = b[1] + s * np.array([0.0, -0.03, 0.0])
        mean, _ = model.predict(([A[0], A[1]], [b[0], slide]))
        # measured: start <= 4.0 mm, end <= 1.9 mm
        assert np.linalg.norm(mean[-1] - slide[-1]) < 0.004
        assert np.linalg.norm(mean[0] - b[0]) < 0.006
        assert np.linalg.norm(mean[-1] - b[1]) > 0.02  # the static target would be wrong


# ------------------------------------------------------------------------------------------------ (b)
def test_gaussian_product_against_a_dense_grid():
    rng = np.random.default_rng(1)
    means = rng.normal(0.0, 1.0, (3, 2))
    covs = []
    for _ in range(3):
        L = rng.normal(0.0, 1.0, (2, 2))
        covs.append(L @ L.T + 0.5 * np.eye(2))
    covs = np.array(covs)
    mu, S = gaussian_product(means, covs)
    g = np.linspace(-8.0, 8.0, 401)
    X, Y = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    logd = sum(multivariate_normal(means[p], covs[p]).logpdf(pts) for p in range(3))
    w = np.exp(logd - logd.max())
    w /= w.sum()
    m_num = w @ pts
    c = pts - m_num
    S_num = (w[:, None] * c).T @ c
    np.testing.assert_allclose(mu, m_num, atol=1e-6)
    np.testing.assert_allclose(S, S_num, atol=1e-5)
    # 1-D, by sampling-free quadrature as well, batched over a leading axis
    m1, s1 = gaussian_product(np.array([[[0.0], [2.0]], [[1.0], [-1.0]]]), np.array([[[[1.0]], [[3.0]]],
                                                                                      [[[0.5]], [[0.5]]]]))
    x = np.linspace(-10, 10, 200001)
    d = np.exp(-0.5 * x ** 2 / 1.0 - 0.5 * (x - 2.0) ** 2 / 3.0)
    d /= d.sum()
    assert abs(m1[0, 0] - d @ x) < 1e-9 and abs(s1[0, 0, 0] - d @ (x - d @ x) ** 2) < 1e-8
    assert abs(m1[1, 0]) < 1e-12 and abs(s1[1, 0, 0] - 0.25) < 1e-12


def test_time_gmr_equals_the_gmr_of_the_gmr_module():
    rng = np.random.default_rng(2)
    K, d = 3, 4
    mu = rng.normal(size=(K, d))
    S = np.array([(lambda L: L @ L.T + 0.1 * np.eye(d))(rng.normal(size=(d, d))) for _ in range(K)])
    pi = np.array([0.2, 0.5, 0.3])
    t = np.linspace(-2, 2, 17)
    for cov in ("total", "eq13"):
        a = time_gmr(pi, mu, S, t, cov=cov)
        b = gmr_predict(pi, mu, S, t, cov=cov)
        np.testing.assert_allclose(a[0], b[0], atol=1e-12)
        np.testing.assert_allclose(a[1], b[1], atol=1e-12)


def test_component_fusion_is_the_joint_product_followed_by_gmr():
    """With one component, predict's fusion (the per-frame conditionals on t multiplied) equals the GMR of
    the product of the joint Gaussians (world_mixture), mean and covariance; with one identity frame it is
    the plain GMR of the fitted mixture (gmr.gmr_predict)."""
    demos, F = _reaches(M=5, seed=2)
    A, b = _frames(np.random.default_rng(11))
    one = TPGMMModel(n_components=1).fit(demos, F)
    pi, mu, S = one.world_mixture((A, b))
    for u, v in zip(one.predict((A, b)), gmr_predict(pi, mu, S, one.t_)):
        np.testing.assert_allclose(u, v, rtol=1e-9, atol=1e-15)
    ident = [([np.eye(3)], [np.zeros(3)]) for _ in demos]
    flat = TPGMMModel(n_components=4).fit(demos, ident)
    ref = gmr_predict(flat.priors_, flat.means_[:, 0], flat.covariances_[:, 0], flat.t_)
    for u, v in zip(flat.predict(ident[0]), ref):
        np.testing.assert_allclose(u, v, rtol=1e-9, atol=1e-15)


# ------------------------------------------------------------------------------------------------ (c), (d)
def _curves(M=4, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for m in range(M):
        s = np.linspace(0.0, 1.0, 60 + 4 * m)
        out.append(np.stack([np.sin(3 * s), np.cos(2 * s) + 0.1 * m], 1) + rng.normal(0, 0.02, (s.size, 2)))
    return out


def _identity(X, P=1):
    D = X[0].shape[1]
    return [([np.eye(D)] * P, [np.zeros(D)] * P) for _ in X]


@pytest.mark.parametrize("init", ["time", "kmeans"])
def test_one_identity_frame_is_a_plain_gmm_as_sklearn_fits_it(init):
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    X = _curves()
    model = TPGMMModel(n_components=3, init=init, reg_covar=1e-6, max_iter=25, tol=0.0).fit(X, _identity(X))
    data = np.concatenate([np.column_stack([np.linspace(0, 1, x.shape[0]), x]) for x in X])
    phase = data[:, 0]
    w0, mu0, S0 = initial_parameters(data[None], phase, 3, init, 1e-6, 0)
    gm = GaussianMixture(3, covariance_type="full", weights_init=w0, means_init=mu0[:, 0],
                         precisions_init=np.linalg.inv(S0[:, 0]), reg_covar=1e-6, max_iter=25, tol=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gm.fit(data)
    assert model.n_iter_ == gm.n_iter_ == 25
    np.testing.assert_allclose(model.priors_, gm.weights_, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(model.means_[:, 0], gm.means_, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(model.covariances_[:, 0], gm.covariances_, rtol=1e-7, atol=1e-12)
    assert model.score(X, _identity(X)) == pytest.approx(gm.score(data), rel=1e-10)


def test_two_identical_frames_likelihood_is_a_block_diagonal_gmm_on_the_stacked_frames():
    """The TP-GMM likelihood: sum_n log sum_k pi_k prod_p N(X^(p)_n) -- a GMM on [X^(1), X^(2)] with
    block-diagonal covariances, evaluated here with scipy."""
    X = _curves(seed=1)
    rng = np.random.default_rng(6)
    frames = [([axis_angle_matrix([0, 0, 1], 0.3)[:2, :2], np.eye(2) * 1.5], [rng.normal(size=2), rng.normal(size=2)])
              for _ in X]
    model = TPGMMModel(n_components=3, max_iter=5).fit(X, frames)
    Xp = np.concatenate([np.concatenate([np.linspace(0, 1, x.shape[0])[None, :, None].repeat(2, 0),
                                         project(x, np.array(f[0]), np.array(f[1]))], 2)
                         for x, f in zip(X, frames)], axis=1)
    stacked = np.concatenate([Xp[0], Xp[1]], axis=1)
    dens = sum(model.priors_[k] * multivariate_normal(np.concatenate(model.means_[k]),
                                                       block_diag(*model.covariances_[k])).pdf(stacked)
               for k in range(3))
    assert model.score(X, frames) == pytest.approx(float(np.mean(np.log(dens))), rel=1e-10)
    # and project() against the definition
    x, (A, b) = X[0], frames[0]
    np.testing.assert_allclose(project(x, np.array(A), np.array(b))[1], (x - b[1]) @ np.linalg.inv(A[1]).T)


@pytest.mark.parametrize("reg_covar,init", [(0.0, "time"), (1e-5, "kmeans")])
def test_em_log_likelihood_never_decreases(reg_covar, init):
    demos, F = _reaches(M=5, seed=2)
    model = TPGMMModel(n_components=5, init=init, reg_covar=reg_covar, max_iter=60, tol=0.0).fit(demos, F)
    ll = model.log_likelihoods_
    assert ll.size == 60
    assert np.all(np.diff(ll) >= -1e-9 * np.abs(ll[1:]))
    assert ll[-1] > ll[0] + 0.1  # it did climb
    # tpgmm_em on the same start gives the same history
    s = np.tile(np.linspace(0, 1, T), len(demos))
    Xp = np.concatenate([np.concatenate([np.linspace(0, 1, T)[None, :, None].repeat(2, 0),
                                         project(x, np.array(f[0]), np.array(f[1]))], 2)
                         for x, f in zip(demos, F)], axis=1)
    res = tpgmm_em(Xp, *initial_parameters(Xp, s, 5, init, reg_covar, 0), reg_covar=reg_covar, max_iter=60, tol=0.0)
    np.testing.assert_allclose(res["log_likelihoods"], ll, rtol=1e-12)


# ------------------------------------------------------------------------------------------------ (e)
def test_save_load_clone_and_timing_variants(tmp_path):
    demos, F = _reaches(M=5, seed=1)
    model = TPGMMModel(n_components=4, timing="seconds").fit(demos, F, rate=50.0, frame_names=["start", "target"],
                                                              names=["x", "y", "z"], units=["m"] * 3)
    assert model.t_[-1] == pytest.approx((T - 1) / 50.0)
    path = model.save(tmp_path / "tp.npz")
    back = learn.load(path)
    assert type(back) is TPGMMModel and back.frame_names_ == ["start", "target"]
    A, b = _frames(np.random.default_rng(8))
    for u, v in zip(model.predict((A, b)), back.predict((A, b))):
        np.testing.assert_array_equal(u, v)
    assert back.save(tmp_path / "again.npz").read_bytes() == path.read_bytes()
    twin = clone(model)
    assert twin.get_params() == model.get_params() and not twin.__sklearn_is_fitted__()
    with pytest.raises(LapsimError, match="timing='seconds' needs the sample rate"):
        twin.fit(demos, F)
    # no input: a mixture of positions, reproduced by world_mixture
    flat = TPGMMModel(n_components=3, timing="none").fit(demos, F)
    pi, mu, S = flat.world_mixture((A, b))
    assert mu.shape == (3, 3) and S.shape == (3, 3, 3) and pi.sum() == pytest.approx(1.0)
    with pytest.raises(LapsimError, match="timing='none'"):
        flat.predict((A, b))
    flat_back = learn.load(flat.save(tmp_path / "flat.npz"))
    np.testing.assert_array_equal(flat_back.world_mixture((A, b))[1], mu)


def test_a_damaged_file_is_refused_naming_the_field(tmp_path):
    demos, F = _reaches(M=4, seed=1)
    model = TPGMMModel(n_components=3).fit(demos, F)
    model.covariances_ = model.covariances_.copy()
    model.covariances_[1, 0] = -np.eye(4)
    path = model.save(tmp_path / "bad.npz")
    with pytest.raises(LapsimError, match="bad.npz.*'covariances'.*not positive definite"):
        learn.load(path)
    model.covariances_ = model.covariances_[:, :1]
    with pytest.raises(LapsimError, match="field 'covariances' has shape"):
        learn.load(model.save(tmp_path / "bad2.npz"))


@pytest.mark.parametrize("name,value", [("n_components", 0), ("timing", "hours"), ("reg_covar", -1.0),
                                        ("init", "random"), ("fusion", "sum"), ("tol", float("nan"))])
def test_bad_parameters_are_refused_at_fit_naming_them(name, value):
    demos, F = _reaches(M=3, seed=1)
    model = TPGMMModel(**{name: value})
    with pytest.raises(LapsimError, match=f"TPGMMModel: parameter {name} must be"):
        model.fit(demos, F)
    with pytest.raises(LapsimError, match="fusion='trajectories' runs GMR on time"):
        TPGMMModel(timing="none", fusion="trajectories").fit(demos, F)


def _damaged(F, m, p, what):
    F = [([np.array(a) for a in A], [np.array(v) for v in b]) for A, b in F]
    A, b = F[m]
    if what == "singular":
        A[p] = np.diag([1.0, 1.0, 0.0])
    elif what == "nan_A":
        A[p] = np.repeat(A[p][None], T, 0)
        A[p][17, 1, 2] = np.nan
    elif what == "nan_b":
        b[p] = b[p].copy()
        b[p][0] = np.inf
    elif what == "shape_A":
        A[p] = A[p][:2]
    elif what == "shape_b":
        b[p] = np.zeros(4)
    elif what == "missing":
        del A[p]
        del b[p]
    return F


@pytest.mark.parametrize("what,message", [
    ("singular", r"demonstration 2, frame 1 \('target'\): A is not invertible"),
    ("nan_A", r"demonstration 2, frame 1 \('target'\): A holds NaN or infinite values at sample 17"),
    ("nan_b", r"demonstration 2, frame 1 \('target'\): b holds NaN or infinite values"),
    ("shape_A", r"demonstration 2, frame 1 \('target'\): A has shape \(2, 3\), expected \(3, 3\) or \(100, 3, 3\)"),
    ("shape_b", r"demonstration 2, frame 1 \('target'\): b has shape \(4,\)"),
    ("missing", r"demonstration 2: 1 frame\(s\) given, expected 2"),
])
def test_bad_frames_are_refused_naming_the_demonstration_and_the_frame(what, message):
    demos, F = _reaches(M=4, seed=1)
    with pytest.raises(LapsimError, match=message):
        TPGMMModel(n_components=3).fit(demos, _damaged(F, 2, 1, what), frame_names=["start", "target"])


def test_other_bad_input_is_refused():
    demos, F = _reaches(M=3, seed=1)
    with pytest.raises(LapsimError, match="one \\(A, b\\) pair per demonstration; got 2 for 3"):
        TPGMMModel().fit(demos, F[:2])
    with pytest.raises(LapsimError, match="demonstration 0: frames must be a pair"):
        TPGMMModel().fit(demos, [np.eye(3)] * 3)
    bad = [d.copy() for d in demos]
    bad[1][5, 0] = np.nan
    with pytest.raises(LapsimError, match=r"demonstrations\[1\].*NaN"):
        TPGMMModel().fit(bad, F)
    with pytest.raises(LapsimError, match="TPGMMModel is not fitted"):
        TPGMMModel().predict(F[0])
    model = TPGMMModel(n_components=3).fit(demos, F, frame_names=["start", "target"])
    with pytest.raises(LapsimError, match=r"new frames, frame 0 \('start'\): A is not invertible"):
        model.predict(([np.zeros((3, 3)), np.eye(3)], [np.zeros(3)] * 2))
    with pytest.raises(LapsimError, match=r"new frames: 1 frame\(s\) given, expected 2"):
        model.predict(([np.eye(3)], [np.zeros(3)]))
    with pytest.raises(LapsimError, match="query times"):
        model.predict(F[0], t=[0.0, np.nan])
    with pytest.raises(LapsimError, match="3 frame_names for 2 frames"):
        TPGMMModel(n_components=3).fit(demos, F, frame_names=["a", "b", "c"])
