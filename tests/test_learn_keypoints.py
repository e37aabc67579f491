"""The key-point pipeline (paper 001) against synthetic ground truth, hmmlearn, and brute force."""

from __future__ import annotations

import types

import numpy as np
import pytest
from hmmlearn.hmm import CategoricalHMM
from hmmlib import enumerate_paths
from scipy.spatial.transform import Rotation

from lapsim.errors import LapsimError
from lapsim.learn._persist import save_model
from lapsim.learn.adapters import demoset_arrays
from lapsim.learn.bakis import bakis_baum_welch, bakis_forward, bakis_init, bakis_viterbi
from lapsim.learn.keypoints import STAGES, KeypointModel, label_keypoints, state_keypoints
from lapsim.learn.smoothing import csaps_lam, smoothing_spline
from lapsim.learn.kp_metrics import cumulative_rmse, dtw_rmse, resample_linear, trajectory_rmse
from lapsim.preprocess import interpolate_nans

NOISE = 0.003
D = 6


def _template(s):
    """A smooth 6-D curve of the phase s in [0, 1] (positions ~ 0.1 m, angles ~ 0.1 rad)."""
    return np.stack(
        [0.1 * np.sin(2 * np.pi * (d % 3 + 1) * s + d) + 0.05 * np.cos(2 * np.pi * (d + 2) * s) * (1 + s) for d in range(D)],
        axis=1,
    )


def _demos(M=10, T=500, seed=7):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(M):
        n = int(T * rng.uniform(0.85, 1.15))
        u = np.linspace(0.0, 1.0, n)
        warp = u + 0.05 * rng.uniform(-1, 1) * np.sin(np.pi * u) + 0.02 * rng.uniform(-1, 1) * np.sin(2 * np.pi * u)
        x = _template(warp) + NOISE * rng.normal(size=(n, D))
        for _ in range(2):
            a = int(rng.integers(10, n - 30))
            x[a : a + int(rng.integers(2, 10)), int(rng.integers(D))] = np.nan
        out.append(x)
    return out


@pytest.fixture(scope="module")
def demos():
    return _demos()


@pytest.fixture(scope="module")
def model(demos):
    # 20 Hz: p = 0.975 for t in seconds (the default smoothing unit)
    return KeypointModel(rate=20.0, random_state=1).fit(demos)


def _repaired(demos):
    return [interpolate_nans(x)[0] for x in demos]


# --- the generalized trajectory ----------------------------------------------------------------------------


def test_generalized_has_the_average_length_and_the_input_width(model, demos):
    T_avg = int(round(np.mean([len(x) for x in demos])))
    assert model.generalized_trajectory_.shape == (T_avg, D)
    assert np.all(np.isfinite(model.generalized_trajectory_))
    np.testing.assert_allclose(model.generalized_time_, np.arange(T_avg) / 20.0)


def test_cumulative_rmse_after_dtw_is_lower_than_every_demonstration(model, demos):
    c = cumulative_rmse(model.generalized_trajectory_, _repaired(demos), align="dtw", window=None)
    assert c["generalized"] < min(c["demos"])


def test_linear_scaling_rmse_per_comparison_is_lower_than_every_demonstration(model, demos):
    # linear scaling (the paper's Sect. 4): Gen is compared with M demonstrations, each X_m with M - 1 others
    c = cumulative_rmse(model.generalized_trajectory_, _repaired(demos), align="linear")
    m = len(demos)
    assert c["generalized"] / m < min(c["demos"]) / (m - 1)


def test_generalized_is_close_to_the_template(model, demos):
    g = model.generalized_trajectory_
    truth = _template(np.linspace(0, 1, 4000))
    err = dtw_rmse(truth, g)
    # one demonstration is about noise sigma * sqrt(D) away from the template; the average of 10 is much closer
    closest_demo = min(dtw_rmse(truth, x) for x in _repaired(demos))
    assert closest_demo > 0.8 * NOISE * np.sqrt(D)
    assert err < 0.6 * closest_demo


def test_pipeline_without_pca_also_generalises(demos):
    m = KeypointModel(pca=False, rate=20.0, random_state=1).fit(demos)
    np.testing.assert_array_equal(m.components_, np.eye(D))
    c = cumulative_rmse(m.generalized_trajectory_, _repaired(demos), align="dtw", window=None)
    assert c["generalized"] < min(c["demos"])


# --- the pieces of the fitted model ------------------------------------------------------------------------


def test_pca_is_the_eigen_decomposition_of_the_scaled_pooled_covariance(demos):
    model = KeypointModel(rate=20.0, random_state=1, pca_scope="pooled").fit(demos)
    # standardize="pose" (default): positions and rotations each divided by their group's RMS standard deviation
    pooled = np.concatenate(_repaired(demos))
    sd = pooled.std(axis=0)
    expect = np.r_[[np.sqrt(np.mean(sd[:3] ** 2))] * 3, [np.sqrt(np.mean(sd[3:] ** 2))] * 3]
    np.testing.assert_allclose(model.scale_, expect, rtol=1e-12)
    np.testing.assert_allclose(model.mean_, pooled.mean(axis=0), atol=1e-12)
    V = model.components_
    np.testing.assert_allclose(V.T @ V, np.eye(D), atol=1e-10)
    cov = np.cov(pooled / expect, rowvar=False)
    np.testing.assert_allclose(cov @ V, V * model.explained_variance_, atol=1e-9)
    assert np.all(np.diff(model.explained_variance_) <= 0)


def test_pca_with_per_dimension_scaling_is_the_correlation_matrix_decomposition(demos):
    m = KeypointModel(standardize="dim", n_keypoint_clusters=16, n_symbols=32, rate=20.0, random_state=0, pca_scope="pooled")
    m.fit(demos[:4])
    pooled = np.concatenate(_repaired(demos[:4]))
    np.testing.assert_allclose(m.scale_, pooled.std(axis=0), rtol=1e-12)
    n = len(pooled)
    corr = np.corrcoef(pooled, rowvar=False) * n / (n - 1)  # covariance of the z-scores (std with ddof 0)
    np.testing.assert_allclose(corr @ m.components_, m.components_ * m.explained_variance_, atol=1e-9)


def test_pca_without_standardization_is_the_covariance_eigen_decomposition(demos):
    m = KeypointModel(standardize="none", n_keypoint_clusters=16, n_symbols=32, rate=20.0, random_state=0, pca_scope="pooled")
    m.fit(demos[:4])
    pooled = np.concatenate(_repaired(demos[:4]))
    V = m.components_
    np.testing.assert_allclose(np.cov(pooled, rowvar=False) @ V, V * m.explained_variance_, atol=1e-10)
    np.testing.assert_array_equal(m.scale_, np.ones(D))


def test_states_are_key_points_of_the_min_distortion_demo_plus_one(model, demos):
    X = _repaired(demos)
    # the default PCA is per trajectory (paper 001, Sect. 3): every demonstration has its mean and components
    assert model.components_.shape == (len(X), D, D)
    Y = [((x - model.mean_[k]) / model.scale_) @ model.components_[k] for k, x in enumerate(X)]
    C = model.symbol_centers_
    brute = [np.mean(np.min(((y[:, None, :] - C[None]) ** 2).sum(axis=2), axis=1)) for y in Y]
    assert model.min_distortion_index_ == int(np.argmin(brute))
    np.testing.assert_allclose(model.distortions_, brute, rtol=1e-8)
    assert model.n_states_ == len(model.initial_keypoints_[model.min_distortion_index_]) + 1
    assert model.transmat_.shape == (model.n_states_, model.n_states_)
    assert model.emissionprob_.shape == (model.n_states_, model.n_symbols)


def test_bakis_structure_survives_em(model):
    A = model.transmat_
    n = A.shape[0]
    i, j = np.indices(A.shape)
    assert np.all(A[(j < i) | (j > i + 2)] == 0.0)
    np.testing.assert_allclose(A.sum(axis=1), 1.0, atol=1e-12)
    assert A[n - 1, n - 1] == 1.0
    np.testing.assert_array_equal(model.startprob_, np.eye(n)[0])
    np.testing.assert_allclose(model.emissionprob_.sum(axis=1), 1.0, atol=1e-12)


def test_refined_key_points_are_the_viterbi_state_entries(model, demos):
    seqs = [model.symbols(x) for x in demos]
    paths, _ = bakis_viterbi(seqs, model.startprob_, model.transmat_, model.emissionprob_, model.end_state)
    for k, s in enumerate(paths):
        for j in range(1, model.n_states_):
            entry = np.flatnonzero(s == j)  # a skipped or never reached state has no key point
            expect = int(entry[0]) if entry.size else -1
            assert model.keypoints_[k, j - 1] == expect
        np.testing.assert_array_equal(model.state_durations_[k], np.bincount(s, minlength=model.n_states_))


def test_aligned_key_points_are_ordered_in_time(model):
    t = model.aligned_keypoint_times_
    assert np.all(t[:, 0] == 0) and np.all(t[:, -1] == model.n_samples_avg_ - 1)
    for row in t:
        r = row[~np.isnan(row)]
        assert np.all(np.diff(r) >= 0)
    r = model.reference_index_
    assert r == int(np.argmax(model.loglik_ / model.lengths_))
    np.testing.assert_allclose(model.mean_state_durations_.sum(), model.lengths_.mean())


def test_weights_are_positive_with_mean_one(model):
    w = model.weights_
    assert np.all(w > 0) and np.all(np.isfinite(w))
    np.testing.assert_allclose(w.mean(), 1.0)
    # the set with the largest spread gets the smallest weight
    assert np.argmin(w) == np.nanargmax(model.keypoint_rmse_)


def test_timings_cover_every_stage(model):
    assert set(model.timings_) == set(STAGES) | {"total"}
    assert all(v >= 0 for v in model.timings_.values())
    np.testing.assert_allclose(model.timings_["total"], sum(model.timings_[s] for s in STAGES))


def test_smoothing_factor_mapping(model):
    assert csaps_lam(0.975) == pytest.approx(0.025 / 0.975)
    assert model.smoothing_lam_ == pytest.approx(csaps_lam(0.975) * 20.0**3)


# --- the batched HMM against hmmlearn -----------------------------------------------------------------------


def _random_bakis(rng, N=7, K=5):
    A = np.zeros((N, N))
    for i in range(N):
        js = [j for j in (i, i + 1, i + 2) if j < N]
        A[i, js] = rng.random(len(js)) + 0.2
    A /= A.sum(axis=1, keepdims=True)
    return np.eye(N)[0], A, rng.dirichlet(np.ones(K), size=N)


def _hmmlearn(pi, A, B, **kw):
    h = CategoricalHMM(A.shape[0], n_features=B.shape[1], init_params="", implementation="log", **kw)
    h.startprob_, h.transmat_, h.emissionprob_ = pi, A, B
    return h


def test_batched_baum_welch_equals_hmmlearn():
    rng = np.random.default_rng(11)
    pi, A, B = _random_bakis(rng)
    seqs = [rng.integers(0, 5, size=n) for n in (41, 23, 30, 57)]
    floor = 1e-3
    for n_iter in (1, 3):
        A1, B1, hist = bakis_baum_welch(seqs, pi, A, B, n_iter=n_iter, tol=-np.inf, floor=floor)
        h = _hmmlearn(pi, A, B, emissionprob_prior=1 + floor, n_iter=n_iter, tol=-np.inf, params="te")
        h.fit(np.concatenate(seqs)[:, None], [len(s) for s in seqs])
        np.testing.assert_allclose(A1, h.transmat_, atol=1e-10)
        np.testing.assert_allclose(B1, h.emissionprob_, atol=1e-10)
        np.testing.assert_allclose(hist, list(h.monitor_.history), rtol=1e-10)


def test_batched_forward_and_viterbi_equal_hmmlearn():
    rng = np.random.default_rng(5)
    pi, A, B = _random_bakis(rng, N=9, K=4)
    seqs = [rng.integers(0, 4, size=n) for n in (60, 17, 33)]
    h = _hmmlearn(pi, A, B)
    np.testing.assert_allclose(bakis_forward(seqs, pi, A, B), [h.score(s[:, None]) for s in seqs], rtol=1e-10)
    paths, logp = bakis_viterbi(seqs, pi, A, B)
    for s, p, lp in zip(seqs, paths, logp):
        lp2, st = h.decode(s[:, None], algorithm="viterbi")
        assert lp == pytest.approx(lp2, rel=1e-10)
        np.testing.assert_array_equal(p, st)


def test_bakis_init_from_a_segmentation():
    pi, A, B = bakis_init([3, 1, 2], [0, 0, 1, 2, 1, 1], n_symbols=3, skip=0.1, floor=0.0)
    np.testing.assert_allclose(A[0], [0.75, 0.25 * 0.9, 0.25 * 0.1])
    np.testing.assert_allclose(A[1], [0.0, 0.5, 0.5])
    np.testing.assert_allclose(A[2], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(B, [[2 / 3, 1 / 3, 0], [0, 0, 1], [0, 1, 0]])


def test_hmmlearn_backend_keeps_the_structure_and_agrees():
    demos = _demos(M=4, T=160, seed=2)
    # hmmlearn cannot constrain the last state in Baum-Welch: both run the unconstrained model here
    kw = dict(n_keypoint_clusters=8, n_symbols=16, rate=20.0, random_state=0, hmm_n_iter=3, hmm_tol=-1.0,
              end_state=False)
    c = KeypointModel(hmm_backend="hmmlearn", **{**kw, "end_state": True}).fit(demos)
    assert np.all(c.keypoints_[:, -1] >= 0)  # every path ends in the last state
    a = KeypointModel(hmm_backend="batched", **kw).fit(demos)
    b = KeypointModel(hmm_backend="hmmlearn", **kw).fit(demos)
    i, j = np.indices(b.transmat_.shape)
    assert np.all(b.transmat_[(j < i) | (j > i + 2)] == 0.0)
    np.testing.assert_allclose(a.transmat_, b.transmat_, atol=1e-8)
    np.testing.assert_allclose(a.emissionprob_, b.emissionprob_, atol=1e-8)
    np.testing.assert_array_equal(a.keypoints_, b.keypoints_)
    np.testing.assert_allclose(a.generalized_trajectory_, b.generalized_trajectory_, atol=1e-10)


# --- small pieces ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "labels, min_dwell, expect",
    [
        ([0, 0, 1, 1, 1, 2, 2], 1, [2, 5]),
        ([5, 5, 5], 1, []),
        ([0, 0, 1, 0, 0, 2, 2, 2], 2, [5]),  # the single '1' is absorbed into the 0 run
        ([0, 0, 0, 1, 2, 2, 2], 2, [4]),  # the single '1' is absorbed; the boundary moves to the '2'
        ([0, 1, 1, 1], 3, [1]),  # the first run always counts
    ],
)
def test_label_keypoints(labels, min_dwell, expect):
    np.testing.assert_array_equal(label_keypoints(labels, min_dwell), expect)


def test_state_keypoints_mark_skipped_and_unreached_states():
    # 0 0 | 2 2 (state 1 skipped) | 3 ; states 4, 5 never reached
    np.testing.assert_array_equal(state_keypoints([0, 0, 2, 2, 3], 6), [-1, 2, 4, -1, -1])
    np.testing.assert_array_equal(state_keypoints([0, 1, 1, 2], 3), [1, 3])


def test_heavily_smoothed_spline_is_the_weighted_least_squares_line():
    rng = np.random.default_rng(0)
    x = np.sort(rng.uniform(0, 100, 40))
    x[5] = x[4]  # a repeated site is merged
    y = (2.0 * x + 1.0 + rng.normal(0, 3, x.size))[:, None]
    w = rng.uniform(0.2, 3.0, x.size)
    t = np.linspace(0, 100, 11)
    fit = smoothing_spline(x, y, w, 1e8, t)[:, 0]
    coef = np.polyfit(x, y[:, 0], 1, w=np.sqrt(w))
    np.testing.assert_allclose(fit, np.polyval(coef, t), atol=1e-2)
    # no smoothing: the spline passes through the (distinct) data sites
    xs = np.arange(10.0)
    ys = np.sin(xs)[:, None]
    np.testing.assert_allclose(smoothing_spline(xs, ys, np.ones(10), 0.0, xs)[:, 0], ys[:, 0], atol=1e-8)


def test_trajectory_rmse_and_linear_resampling():
    a = np.zeros((4, 2))
    b = np.array([[3.0, 4.0]] * 4)
    assert trajectory_rmse(a, b) == pytest.approx(5.0)
    line = np.stack([np.linspace(0, 1, 7), np.linspace(2, 4, 7)], axis=1)
    np.testing.assert_allclose(resample_linear(line, 13), np.stack([np.linspace(0, 1, 13), np.linspace(2, 4, 13)], 1))
    with pytest.raises(LapsimError, match="align"):
        cumulative_rmse(a, [a, b], align="spline")


# --- demonstration sets ------------------------------------------------------------------------------------


def _fake_set():
    def demo(theta, T):
        t = np.arange(T) / 10.0
        ang = theta + 0.1 * t
        quat = Rotation.from_rotvec(np.stack([0 * ang, 0 * ang, ang], 1)).as_quat(scalar_first=True)
        tip_pos = np.zeros((T, 2, 3))
        tip_pos[:, 1, 0] = t
        tip_quat = np.tile(np.array([1.0, 0, 0, 0]), (T, 2, 1))
        tip_quat[:, 1] = quat
        qpos = np.stack([t, 2 * t, 3 * t], 1)
        d = types.SimpleNamespace(t=t, tip_pos=tip_pos, tip_quat=tip_quat, qpos=qpos, name="d", label=np.zeros(T, int))
        d.joints = lambda arm, names=None: qpos[:, [i for i, n in enumerate(names) if n.split("/")[0] == arm]]
        return d

    return types.SimpleNamespace(rate=10.0, arms=("L", "R"), joint_names=("L/a", "R/b", "R/c"),
                                 demos=[demo(0.2, 30), demo(0.5, 25)])


def test_demo_set_tip_space_is_position_and_rotation_vector_from_the_first_sample():
    data = demoset_arrays(_fake_set(), arm="R", space="tip", orientation=True)
    arrays = data.arrays
    assert data.rate == 10.0 and data.names == ["R/tip_x", "R/tip_y", "R/tip_z", "R/tip_rx", "R/tip_ry", "R/tip_rz"]
    assert data.units == ["m", "m", "m", "rad", "rad", "rad"]
    t0, t1 = np.arange(30) / 10.0, np.arange(25) / 10.0
    np.testing.assert_allclose(arrays[0][:, 0], t0)
    np.testing.assert_allclose(arrays[0][:, 5], 0.1 * t0, atol=1e-12)  # relative to its own first sample
    np.testing.assert_allclose(arrays[1][:, 5], 0.3 + 0.1 * t1, atol=1e-12)  # relative to demo 0's first sample
    np.testing.assert_allclose(arrays[1][:, 3:5], 0.0, atol=1e-12)


def test_demo_set_joint_space_and_unknown_arm():
    data = demoset_arrays(_fake_set(), arm="R", space="joint")
    assert data.arrays[0].shape == (30, 2) and data.names == ["R/b", "R/c"]
    with pytest.raises(LapsimError, match="unknown arm"):
        demoset_arrays(_fake_set(), arm="X")
    with pytest.raises(LapsimError, match="pass arm="):
        demoset_arrays(_fake_set())


# --- bad input ---------------------------------------------------------------------------------------------


def _ok(T=60, seed=0):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=(T, 3)), axis=0)


@pytest.mark.parametrize(
    "demos, match",
    [
        ([_ok()], "at least 2 demonstrations"),
        (_ok(), "one array"),
        ([_ok(), _ok()[:, :2]], "different dimensions"),
        ([_ok(), np.ones((60, 3))], "demonstration 1: constant signal"),
        ([_ok(), _ok()[:5]], "demonstration 1: only 5 samples"),
        ([_ok(), [[1.0, 2.0, 3.0], [1.0, 2.0]]], "demonstration 1: not a numeric"),
        ("demos.npz", "expected a list"),
    ],
)
def test_bad_demonstrations_are_refused(demos, match):
    with pytest.raises(LapsimError, match=match):
        KeypointModel(n_keypoint_clusters=4, n_symbols=8).fit(demos)


def test_all_nan_column_is_refused():
    bad = _ok()
    bad[:, 2] = np.nan
    with pytest.raises(LapsimError, match="demonstration 1: dimension 2 is NaN in every sample"):
        KeypointModel(n_keypoint_clusters=4, n_symbols=8).fit([_ok(), bad])


@pytest.mark.parametrize(
    "params, match",
    [
        ({"n_keypoint_clusters": 1}, "n_keypoint_clusters"),
        ({"n_symbols": 1000}, "1000 clusters asked for"),
        ({"smoothing": 1.5}, r"parameter smoothing must be a number in \(0, 1\]"),
        ({"hmm_backend": "torch"}, "hmm_backend"),
        ({"dtw_window": 2.0}, "dtw_window"),
        ({"rate": -1.0}, "rate"),
    ],
)
def test_bad_hyper_parameters_are_refused(params, match):
    with pytest.raises(LapsimError, match=match):
        KeypointModel(**{"n_keypoint_clusters": 4, "n_symbols": 8, **params}).fit([_ok(), _ok(seed=1)])


def test_unfitted_model_refuses_results():
    with pytest.raises(LapsimError, match="not fitted"):
        KeypointModel().save("x.npz")


# --- persistence -------------------------------------------------------------------------------------------


def test_save_load_round_trip(model, tmp_path):
    path = model.save(tmp_path / "kp.npz")
    back = KeypointModel.load(path)
    assert back.get_params() == model.get_params()
    for name in ("generalized_trajectory_", "transmat_", "emissionprob_", "keypoints_", "aligned_keypoint_times_",
                 "weights_", "components_", "lengths_"):
        np.testing.assert_array_equal(getattr(back, name), getattr(model, name))
    for a, b in zip(back.initial_keypoints_, model.initial_keypoints_):
        np.testing.assert_array_equal(a, b)
    assert back.n_states_ == model.n_states_ and back.timings_ == {}
    assert back.nan_reports_ == model.nan_reports_
    np.testing.assert_allclose(back.generalized_time_, model.generalized_time_)
    with np.load(path, allow_pickle=False) as npz:  # plain data
        assert "generalized_trajectory_" in npz.files


def test_load_refuses_another_kind(tmp_path):
    path = save_model(tmp_path / "other.npz", "gmr", {"a": np.zeros(2)}, {})
    with pytest.raises(LapsimError, match="'kind' is 'gmr'"):
        KeypointModel.load(path)


def test_fit_on_a_demo_set_uses_its_rate_and_tip_pose():
    demos = []
    for x in _demos(M=4, T=200, seed=9):
        x = interpolate_nans(x)[0]
        tip_pos = np.zeros((len(x), 1, 3))
        tip_pos[:, 0] = x[:, :3]
        quat = Rotation.from_rotvec(x[:, 3:]).as_quat(scalar_first=True)
        demos.append(types.SimpleNamespace(tip_pos=tip_pos, tip_quat=quat[:, None, :], name=f"d{len(demos)}",
                                           t=np.arange(len(x)) / 25.0, label=np.zeros(len(x), int)))
    ds = types.SimpleNamespace(rate=25.0, arms=("L",), joint_names=(), demos=demos)
    m = KeypointModel(n_keypoint_clusters=10, n_symbols=20, random_state=0).fit_demoset(ds)
    assert m.rate_ == 25.0 and m.smoothing_rate_ == 25.0 and m.arm_ == "L" and m.space_ == "tip"
    assert m.feature_names_ == ["L/tip_x", "L/tip_y", "L/tip_z", "L/tip_rx", "L/tip_ry", "L/tip_rz"]
    assert m.generalized_trajectory_.shape == (int(round(np.mean([len(d.tip_pos) for d in demos]))), 6)
    np.testing.assert_allclose(m.reference_quat_, demos[0].tip_quat[0, 0])
    pos, quat = m.generalized_pose()
    g = m.generalized_trajectory_
    np.testing.assert_allclose(pos, g[:, :3])
    # every demonstration starts and ends at the template's pose (+ noise): so does the generalized one
    for k, t_k in ((0, 0), (-1, -1)):
        truth = Rotation.from_rotvec(_template(np.array([float(k != 0)]))[:, 3:])
        angle = (Rotation.from_quat(quat[t_k], scalar_first=True) * truth.inv()).magnitude()
        assert angle[0] < 4 * NOISE * np.sqrt(3)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-12)
    with pytest.raises(LapsimError, match="rate=10.0 Hz but the demonstration set says 25.0 Hz"):
        KeypointModel(n_keypoint_clusters=10, n_symbols=20, rate=10.0).fit_demoset(ds)


def test_pca_with_fewer_components_rotates_onto_the_leading_axes(demos):
    m = KeypointModel(n_components=2, n_keypoint_clusters=16, n_symbols=32, rate=20.0, random_state=0,
                      pca_scope="pooled").fit(demos[:4])
    assert m.components_.shape == (D, 2) and m.keypoint_centers_.shape == (16, 2)
    assert m.generalized_trajectory_.shape[1] == D  # values come from the original domain


# --- regressions found on recorded sets -------------------------------------------------------------------


def test_end_state_forward_and_viterbi_equal_brute_force():
    rng = np.random.default_rng(5)
    pi, A, B = _random_bakis(rng, N=4, K=3)
    seqs = [rng.integers(0, 3, size=n) for n in (6, 4, 7)]
    ll = bakis_forward(seqs, pi, A, B, end_state=True)
    paths, logp = bakis_viterbi(seqs, pi, A, B, end_state=True)
    for m, s in enumerate(seqs):
        total, best, best_p = enumerate_paths(pi, A, B, s, end_state=True)
        assert ll[m] == pytest.approx(np.log(total), rel=1e-12)
        np.testing.assert_array_equal(paths[m], best)
        assert logp[m] == pytest.approx(np.log(best_p), rel=1e-12)
        assert paths[m][-1] == A.shape[0] - 1
    # unconstrained: the brute force over all end states
    ll_free = bakis_forward(seqs, pi, A, B)
    assert ll_free[0] == pytest.approx(np.log(enumerate_paths(pi, A, B, seqs[0], end_state=False)[0]), rel=1e-12)


def test_end_state_baum_welch_equals_brute_force_posteriors():
    # one EM step by hand from brute-force path posteriors (constrained to end in the last state)
    import itertools

    rng = np.random.default_rng(8)
    pi, A, B = _random_bakis(rng, N=4, K=3)
    seqs = [rng.integers(0, 3, size=n) for n in (6, 5)]
    floor = 1e-3
    n = A.shape[0]
    xi = np.zeros((n, n))
    gam = np.zeros((n, 3))
    for s in seqs:
        paths, probs = [], []
        for path in itertools.product(range(n), repeat=len(s)):
            if path[-1] != n - 1:
                continue
            p = pi[path[0]] * B[path[0], s[0]]
            for t in range(1, len(s)):
                p *= A[path[t - 1], path[t]] * B[path[t], s[t]]
            paths.append(path)
            probs.append(p)
        probs = np.array(probs) / np.sum(probs)
        for path, p in zip(paths, probs):
            for t in range(len(s)):
                gam[path[t], s[t]] += p
                if t:
                    xi[path[t - 1], path[t]] += p
    A_bf = A.copy()
    rows = xi.sum(axis=1) > 0
    A_bf[rows] = xi[rows] / xi[rows].sum(axis=1, keepdims=True)
    B_bf = (gam + floor) / (gam + floor).sum(axis=1, keepdims=True)
    A1, B1, _ = bakis_baum_welch(seqs, pi, A, B, n_iter=1, tol=-np.inf, floor=floor, end_state=True)
    np.testing.assert_allclose(A1, A_bf, atol=1e-12)
    np.testing.assert_allclose(B1, B_bf, atol=1e-12)


def test_backward_pass_does_not_overflow_when_a_sequence_runs_ahead_of_the_model():
    # the 40 Hz pin-transfer failure: a sequence reaches the last state early, then shows symbols of an early
    # state for a long time; the early state's backward variable grew as (1 / emission floor)^t, overflowed
    # and the next E-step raised "a sequence has zero probability under the model"
    import warnings

    for n, Q in ((70, 96), (100, 128)):
        ref = np.repeat(np.arange(n), 10)
        pi, A, B = bakis_init(np.full(n, 10), ref, Q)
        s = np.r_[np.arange(n), np.zeros(400, dtype=np.int64)]
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no overflow / invalid-value warnings either
            A1, B1, hist = bakis_baum_welch([ref, s], pi, A, B, n_iter=3, tol=-np.inf)
        assert np.all(np.isfinite(A1)) and np.all(np.isfinite(B1)) and np.all(np.isfinite(hist))
        np.testing.assert_allclose(A1.sum(axis=1), 1.0, atol=1e-12)
        if n == 70:
            # the staying-in-state-0 path is 1e-200 times less likely after the first n samples (not pruned),
            # and wins later: the first M-step equals hmmlearn's log-space one (no scaling, no pruning)
            h = _hmmlearn(pi, A, B, emissionprob_prior=1 + 1e-3, n_iter=1, tol=-np.inf, params="te")
            h.fit(np.r_[ref, s][:, None], [len(ref), len(s)])
            A_1, B_1, _ = bakis_baum_welch([ref, s], pi, A, B, n_iter=1, tol=-np.inf)
            np.testing.assert_allclose(A_1, h.transmat_, atol=1e-9)
            np.testing.assert_allclose(B_1, h.emissionprob_, atol=1e-9)


def test_unseen_symbols_and_short_demonstrations_keep_a_nonzero_probability():
    # X_e's segmentation never emits symbol 7; a short demonstration (fewer samples than states - 2 key points
    # would need at one per sample) and one with the unseen symbol still get finite log-likelihoods and
    # full left-right paths
    d = np.array([4, 4, 4, 4, 4, 4])
    ref = np.repeat(np.arange(6), 4)
    pi, A, B = bakis_init(d, ref, 8)
    assert np.all(B > 0)
    short = np.array([0, 2, 3, 5])  # 4 samples through 6 states: needs the i -> i + 2 skips
    unseen = np.r_[ref[:10], [7, 7, 7], ref[10:]]
    seqs = [ref, short, unseen]
    A1, B1, _ = bakis_baum_welch(seqs, pi, A, B, n_iter=3, end_state=True)
    ll = bakis_forward(seqs, pi, A1, B1, end_state=True)
    assert np.all(np.isfinite(ll))
    paths, _ = bakis_viterbi(seqs, pi, A1, B1, end_state=True)
    assert all(p[0] == 0 and p[-1] == 5 and np.all(np.diff(p) >= 0) and np.all(np.diff(p) <= 2) for p in paths)
    # a sequence too short to reach the last state at all is refused by name
    with pytest.raises(LapsimError, match="sequence 1 has zero probability"):
        bakis_forward([ref, np.array([0, 1])], pi, A, B, end_state=True)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _trainer_like_demos(M=12, rate=8.3, seed=0):
    """Like the recorded tissue-division sets: 8.3 Hz, ~250 samples, a reach of varying timing, a long hold, a
    final motion, positions of a few cm (m) and a rotation vector (rad) whose roll differs per demonstration."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(M):
        n = int(30.0 * rng.uniform(0.8, 1.2) * rate)
        t = np.linspace(0.0, 1.0, n)
        a0, a1 = 0.04 + 0.03 * rng.uniform(-1, 1), 0.25 + 0.08 * rng.uniform(-1, 1)  # strong time warps
        b0 = 0.82 + 0.06 * rng.uniform(-1, 1)
        reach = _smoothstep((t - a0) / (a1 - a0))
        final = _smoothstep((t - b0) / 0.1)
        wob = 0.002 * np.sin(2 * np.pi * 3 * (t - a0) / (a1 - a0)) * (reach > 0) * (reach < 1)
        pos = np.stack([-0.006 - 0.013 * reach - 0.009 * final + wob, -0.008 + 0.026 * reach - 0.004 * final,
                        0.058 - 0.034 * reach + 0.011 * final], axis=1)
        rot = np.stack([-0.04 * reach - 0.02 * final, -0.15 * reach - 0.04 * final,
                        rng.uniform(0.02, 0.2) * reach], axis=1)
        x = np.concatenate([pos, rot], axis=1)
        out.append(x + np.r_[[3e-4] * 3, [3e-3] * 3] * rng.normal(size=x.shape))
    return out


@pytest.mark.parametrize("seed", [0, 3])
def test_generalized_beats_every_demonstration_on_trainer_like_data(seed):
    # the cumulative RMSE of Fig. 4/5 as `lapsim reproduce keypoints` scores it: linear time scaling, mm and deg
    X = _trainer_like_demos(seed=seed)
    m = KeypointModel(rate=8.3, random_state=0).fit(X)
    sc = np.r_[[1e3] * 3, [180 / np.pi] * 3]
    c = cumulative_rmse(m.generalized_trajectory_ * sc, [x * sc for x in X], align="linear")
    assert c["generalized"] < min(c["demos"])
    # every demonstration passes through the whole model, and its key points are ordered in aligned time
    assert np.all(m.keypoints_[:, -1] >= 0)
    t = m.aligned_keypoint_times_
    for row in t:
        r = row[np.isfinite(row)]
        assert np.all(np.diff(r) >= -1e-9)
