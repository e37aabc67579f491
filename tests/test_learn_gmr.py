"""GMR pipeline: recovering a known function and its noise, regression formulas, EM, bad input, save/load."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lapsim.errors import LapsimError
from lapsim.learn import metrics
from lapsim.learn.gmr import GMRModel, _FullGMM, gmr_predict

DURATION = 20.0


def f_true(t):
    """A known 3-D function of time (s); the third dimension is a mix of the first two.

    The motion moves along a path in 6 strokes and comes to rest between them (smoothstep progress), as
    demonstrated motion does: the rests are the motion primitives mean shift finds."""
    v = np.clip(np.asarray(t, float) / DURATION, 0.0, 1.0) * 6.0
    k = np.minimum(np.floor(v), 5.0)
    r = v - k
    u = (k + r * r * (3.0 - 2.0 * r)) / 6.0
    a = np.sin(2 * np.pi * u)
    b = np.cos(np.pi * u) + 0.8 * u
    return np.stack([a, b, 0.5 * a - 0.3 * b], axis=1)


def make_demos(M=8, n_ref=320, noise=0.03, warp=True, seed=0, rate=16.0):
    """Demonstration 0 (the longest) runs on the true time base; the others are time-warped, shorter
    copies. Labels split the motion into 3 subtasks at u = 1/3, 2/3 of the true time."""
    rng = np.random.default_rng(seed)
    demos, labels = [], []
    for m in range(M):
        n = n_ref if (m == 0 or not warp) else int(n_ref * rng.uniform(0.75, 0.95))
        s = np.linspace(0.0, 1.0, n)
        if warp and m > 0:
            a = rng.uniform(-0.6, 0.6)
            w = s + a * s * (1 - s) * 0.5  # monotone warp of [0, 1] onto itself
        else:
            w = s
        t_true = w * DURATION
        x = f_true(t_true) + noise * rng.normal(size=(n, 3))
        demos.append(x)
        labels.append(np.minimum((w * 3).astype(int), 2))
    return demos, labels, rate




def _rate_for(n_ref):
    return (n_ref - 1) / DURATION  # so that the reference spans exactly DURATION seconds


def test_recovers_known_function_from_time_warped_demos():
    demos, labels, _ = make_demos(noise=0.02)
    model = GMRModel().fit(demos, labels, rate=_rate_for(320))
    assert model.reference_index_ == 0
    mean, cov = model.predict()
    truth = f_true(model.t_)
    err = np.abs(mean - truth)
    amp = np.ptp(truth, axis=0)
    assert np.sqrt(np.mean(err**2)) < 0.04
    assert np.all(err.max(axis=0) < 0.15 * amp)
    assert 3 <= model.K_ <= 40
    # every covariance is positive definite, in the model and in the regression
    assert np.all(np.linalg.eigvalsh(model.covariances_) > 0)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_recovers_noise_variance_without_warps():
    # equal lengths and a DTW band of 1 make the alignment the identity, so the aligned noise is known;
    # enough primitives (k-means, K = 14) for the mixture to follow f, so what the covariance holds is the noise
    sigma = 0.05
    demos, labels, _ = make_demos(M=12, noise=sigma, warp=False, seed=3)
    model = GMRModel(dtw_window=1, pca=False, primitives="kmeans", n_components=14).fit(
        demos, labels, rate=_rate_for(320))
    np.testing.assert_array_equal(model.aligned_, np.stack(demos))
    mean, cov = model.predict()
    truth = f_true(model.t_)
    assert np.sqrt(np.mean((mean - truth) ** 2)) < 0.012  # about sigma / sqrt(M) = 0.014
    var = np.diagonal(cov, axis1=1, axis2=2)  # (T, D)
    # away from the two ends, where the GMM's time coverage is thin, every dimension's variance is the
    # noise variance to within the model's own bias
    ratio = np.mean(var[20:-20], axis=0) / sigma**2
    assert np.all((ratio > 0.8) & (ratio < 1.4))
    assert np.mean(ratio) == pytest.approx(1.0, abs=0.2)


def test_gmr_formulas_against_direct_conditioning():
    rng = np.random.default_rng(0)
    K, D = 3, 2
    priors = np.array([0.2, 0.5, 0.3])
    means = rng.normal(size=(K, 1 + D))
    means[:, 0] = [0.0, 1.0, 2.0]
    covs = []
    for _ in range(K):
        a = rng.normal(size=(1 + D, 1 + D))
        covs.append(a @ a.T + 0.3 * np.eye(1 + D))
    covs = np.array(covs)
    t = np.array([-0.5, 0.3, 1.1, 2.5])
    mean, cov_total = gmr_predict(priors, means, covs, t, cov="total")
    _, cov_eq13 = gmr_predict(priors, means, covs, t, cov="eq13")
    for i, ti in enumerate(t):
        w = np.array([priors[k] * math.exp(-0.5 * (ti - means[k, 0]) ** 2 / covs[k, 0, 0])
                      / math.sqrt(2 * math.pi * covs[k, 0, 0]) for k in range(K)])
        beta = w / w.sum()
        mus, Ss = [], []
        for k in range(K):
            S = covs[k]
            mus.append(means[k, 1:] + S[1:, 0] / S[0, 0] * (ti - means[k, 0]))
            Ss.append(S[1:, 1:] - np.outer(S[1:, 0], S[0, 1:]) / S[0, 0])
        m = sum(b * mu for b, mu in zip(beta, mus))
        np.testing.assert_allclose(mean[i], m, rtol=1e-10)
        np.testing.assert_allclose(cov_eq13[i], sum(b**2 * S for b, S in zip(beta, Ss)), rtol=1e-10)
        # the covariance of the conditional mixture, by sampling-free moment identity
        second = sum(b * (S + np.outer(mu, mu)) for b, S, mu in zip(beta, Ss, mus))
        np.testing.assert_allclose(cov_total[i], second - np.outer(m, m), rtol=1e-9, atol=1e-12)


def test_own_em_equals_sklearn():
    from sklearn.mixture import GaussianMixture

    rng = np.random.default_rng(1)
    X = np.concatenate([rng.normal([0, 0], 0.5, (300, 2)), rng.normal([3, 1], 0.8, (200, 2)),
                        rng.normal([0, 4], 0.6, (250, 2))])
    w0 = np.array([0.3, 0.3, 0.4])
    mu0 = np.array([[0.5, 0.5], [2.5, 0.5], [0.5, 3.0]])
    S0 = np.tile(np.eye(2), (3, 1, 1))
    sk = GaussianMixture(3, covariance_type="full", weights_init=w0, means_init=mu0,
                         precisions_init=np.linalg.inv(S0), reg_covar=1e-6, max_iter=500, tol=1e-10).fit(X)
    # double-precision responsibilities: the same fixed point; single (the default, 3x faster exp): within
    # the rounding of float32 responsibilities (1e-7 relative), carried over 500 iterations
    for single, atol in ((False, 1e-6), (True, 1e-5)):
        ours = _FullGMM(w0, mu0, S0, reg_covar=1e-6, max_iter=500, tol=1e-10, single=single).fit(X)
        np.testing.assert_allclose(ours.weights_, sk.weights_, atol=atol)
        np.testing.assert_allclose(ours.means_, sk.means_, atol=atol)
        np.testing.assert_allclose(ours.covariances_, sk.covariances_, atol=atol)
        assert abs(ours.lower_bound_ - sk.lower_bound_) < atol


def test_pipeline_with_sklearn_em_matches_own_em():
    demos, labels, _ = make_demos(M=5, n_ref=200, seed=2)
    a = GMRModel(em="lapsim").fit(demos, labels, rate=_rate_for(200))
    b = GMRModel(em="sklearn").fit(demos, labels, rate=_rate_for(200))
    assert a.K_ == b.K_
    np.testing.assert_allclose(a.predict()[0], b.predict()[0], atol=1e-4)


@pytest.mark.parametrize("primitives, pca", [("fixed", True), ("kmeans", True), ("adaptive", False)])
def test_baselines_run_and_fit(primitives, pca):
    demos, labels, _ = make_demos(M=6, n_ref=240, seed=4)
    adaptive = GMRModel().fit(demos, labels, rate=_rate_for(240))
    model = GMRModel(primitives=primitives, pca=pca).fit(demos, labels, rate=_rate_for(240))
    if primitives == "kmeans":
        assert model.K_ == adaptive.K_
    mean, _ = model.predict()
    assert np.sqrt(np.mean((mean - f_true(model.t_)) ** 2)) < 0.08


def test_kmeans_with_given_k():
    demos, labels, _ = make_demos(M=5, n_ref=200, seed=5)
    model = GMRModel(primitives="kmeans", n_components=7).fit(demos, labels, rate=_rate_for(200))
    assert model.K_ == 7


def test_save_load_round_trip(tmp_path):
    demos, labels, _ = make_demos(M=5, n_ref=200, seed=6)
    model = GMRModel().fit(demos, labels, rate=_rate_for(200), names=["a/pitch", "a/yaw", "a/insertion"],
                           units=["rad", "rad", "m"])
    path = model.save(tmp_path / "model.npz")
    back = GMRModel.load(path)
    m1, c1 = model.predict()
    m2, c2 = back.predict()
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_array_equal(c1, c2)
    tq = np.linspace(-1.0, 25.0, 17)
    np.testing.assert_array_equal(model.predict(tq)[0], back.predict(tq)[0])
    assert back.K_ == model.K_ and back.dim_names_ == model.dim_names_ and back.h0_ == model.h0_
    from lapsim.learn._persist import save_model

    save_model(tmp_path / "other.npz", "keypoints", {"x": np.zeros(2)}, {})
    with pytest.raises(LapsimError, match="kind"):
        GMRModel.load(tmp_path / "other.npz")


def test_constant_dimension_is_reproduced():
    demos, labels, _ = make_demos(M=5, n_ref=200, seed=7)
    demos = [np.column_stack([d, np.full(len(d), 0.25)]) for d in demos]
    model = GMRModel().fit(demos, labels, rate=_rate_for(200))
    mean, cov = model.predict()
    np.testing.assert_allclose(mean[:, 3], 0.25, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_metrics_rms_and_units():
    demos, labels, _ = make_demos(M=5, n_ref=200, seed=8)
    model = GMRModel().fit(demos, labels, rate=_rate_for(200), names=["L/pitch", "L/yaw", "L/insertion"],
                           units=["rad", "rad", "m"])
    mean, _ = model.predict()
    a = model.aligned_
    direct = math.sqrt(np.mean((a - mean[None]) ** 2))
    assert metrics.rms_error(mean, a) == pytest.approx(direct, rel=1e-12)
    rep = metrics.rms_report(mean, a, model.dim_names_, model.dim_units_)
    rot = math.degrees(math.sqrt(np.mean((a[:, :, :2] - mean[None, :, :2]) ** 2)))
    assert rep["rotational_deg"] == pytest.approx(rot, rel=1e-12)
    assert rep["translation_mm"] == pytest.approx(1000 * math.sqrt(np.mean((a[:, :, 2] - mean[:, 2]) ** 2)))
    assert rep["per_dimension"]["L/insertion"]["unit"] == "mm"
    assert metrics.dimension_kinds(["R/roll", "R/handle", "x0"]) == ["rotational", "rotational", "other"]


def test_leave_one_out():
    demos, labels, _ = make_demos(M=4, n_ref=160, seed=9, noise=0.02)
    out = metrics.leave_one_out(demos, labels, rate=_rate_for(160))
    assert len(out["per_demo"]) == 4 and len(out["K"]) == 4
    # a left-out demonstration is scored against a model that never saw it: close to the noise level
    assert 0.005 < out["all"] < 0.1


def test_align_to_model_recovers_truth_on_reference_time_base():
    demos, labels, _ = make_demos(M=6, n_ref=240, seed=10, noise=0.0)
    model = GMRModel().fit(demos[:5], labels[:5], rate=_rate_for(240))
    al = metrics.align_to_model(model, demos[5], labels[5])
    assert np.sqrt(np.mean((al - f_true(model.t_)) ** 2)) < 0.05


# ---------------------------------------------------------------------------------------------- bad input


def _ok():
    demos, labels, _ = make_demos(M=4, n_ref=120, seed=11)
    return demos, labels


def test_single_demonstration_refused():
    demos, labels = _ok()
    with pytest.raises(LapsimError, match="at least 2"):
        GMRModel().fit(demos[:1], labels[:1], rate=10.0)


def test_ragged_dimensions_refused():
    demos, labels = _ok()
    demos[2] = demos[2][:, :2]
    with pytest.raises(LapsimError, match="demonstration 2 has 2 dimensions"):
        GMRModel().fit(demos, labels, rate=10.0)


def test_nan_block_refused_with_location():
    demos, labels = _ok()
    demos[1][30:35, 1] = np.nan
    with pytest.raises(LapsimError, match=r"demonstration 1 .*samples 30\.\.34"):
        GMRModel().fit(demos, labels, rate=10.0)


def test_all_constant_refused():
    demos = [np.ones((50, 3)) for _ in range(3)]
    with pytest.raises(LapsimError, match="constant"):
        GMRModel().fit(demos, None, rate=10.0)


def test_mismatched_lengths_refused():
    demos, labels = _ok()
    labels[0] = labels[0][:-1]
    with pytest.raises(LapsimError, match="labels have shape"):
        GMRModel().fit(demos, labels, rate=10.0)
    demos, labels = _ok()
    times = [np.arange(len(d)) / 10.0 for d in demos]
    times[3] = times[3][:10]
    with pytest.raises(LapsimError, match="times have shape"):
        GMRModel().fit(demos, labels, times=times)
    with pytest.raises(LapsimError, match="sample rate"):
        GMRModel().fit(demos, labels)
    with pytest.raises(LapsimError, match="names"):
        GMRModel().fit(demos, labels, rate=10.0, names=["a", "b"])


def test_decreasing_labels_refused():
    demos, labels = _ok()
    labels[1] = labels[1][::-1].copy()
    with pytest.raises(LapsimError, match="decrease"):
        GMRModel().fit(demos, labels, rate=10.0)


def test_missing_subtask_refused_or_dropped():
    demos, labels = _ok()
    labels[2] = np.where(labels[2] == 1, 0, labels[2])  # demonstration 2 has no subtask 1
    with pytest.raises(LapsimError, match=r"demonstration 2 has no sample of subtask\(s\) \[1\]"):
        GMRModel().fit(demos, labels, rate=10.0)
    model = GMRModel(missing="drop").fit(demos, labels, rate=10.0)
    assert model.dropped_ == [2]
    assert model.aligned_.shape[0] == 3


def test_bad_parameters_refused():
    demos, labels = _ok()
    for kw in ({"primitives": "bogus"}, {"variance": 0.0}, {"cov": "x"}, {"em": "x"}, {"bandwidth": -1.0}):
        with pytest.raises(LapsimError):
            GMRModel(**kw).fit(demos, labels, rate=10.0)
    with pytest.raises(LapsimError):
        GMRModel().predict()


def test_demoset_adapter():
    from lapsim.demos import Demonstration

    demos, labels, _ = make_demos(M=4, n_ref=150, seed=12)
    names = ("L/pitch", "L/yaw", "L/insertion", "R/pitch", "R/yaw", "R/insertion")

    def demo(x, lab):
        T = len(x)
        q = np.column_stack([x, 2.0 * x])
        tip = np.zeros((T, 2, 3))
        tip[:, 0] = x
        tip[:, 1] = -x
        z3 = np.zeros((T, 2, 3))
        quat = np.tile([1.0, 0, 0, 0], (T, 2, 1))
        return Demonstration(t=np.arange(T) / 7.45, qpos=q, qvel=np.zeros_like(q), jaw=np.zeros((T, 2)),
                             tip_pos=tip, tip_quat=quat, tip_linvel=z3, tip_angvel=z3, master_pos=z3,
                             master_quat=quat, clutch=np.zeros((T, 2), bool), label=lab, joint_names=names,
                             arms=("L", "R"))

    class _Set:  # the attributes of lapsim.demos.DemoSet that the adapter reads
        rate = 7.45
        arms = ("L", "R")
        joint_names = names
        joint_units = ("rad", "rad", "m") * 2
        subtasks = ("a", "b", "c")

    ds = _Set()
    ds.demos = [demo(x, lab) for x, lab in zip(demos, labels)]
    mj = GMRModel().fit_demoset(ds, arm="R", space="joint")
    assert mj.dim_names_ == ["R/pitch", "R/yaw", "R/insertion"]
    assert mj.dim_units_ == ["rad", "rad", "m"]
    ma = GMRModel().fit([2.0 * d for d in demos], labels, times=[d.t for d in ds.demos])
    np.testing.assert_allclose(mj.predict()[0], ma.predict()[0], atol=1e-9)
    mt = GMRModel().fit_demoset(ds, arm="L", space="tip")
    assert mt.dim_units_ == ["m", "m", "m"]
    with pytest.raises(LapsimError):
        GMRModel().fit_demoset(ds, arm="X")
    with pytest.raises(LapsimError):
        GMRModel().fit_demoset(ds, arm="L", space="cartesian")


def test_average_reference_fits_every_sample_and_round_trips(tmp_path):
    from lapsim.learn.gmr import GMRModel
    from lapsim.learn.metrics import generalization_scores
    from lapsim.learn.synthetic import make_demonstrations

    s = make_demonstrations(6, 2, 300, seed=11)
    g = GMRModel(projection="moments", reference="average", primitives="kmeans", n_components=12)
    g.fit(s.demos, rate=s.rate)
    assert g.reference_index_ is None and g.labels_.size == sum(len(d) for d in s.demos)  # every sample, once
    sc = generalization_scores(g.predict()[0], s.demos, s.template)
    assert sc["relative"] < 1.0 and sc["template_dtw_rmse"] < sc["naive_template_dtw_rmse"], sc
    g.save(tmp_path / "m.npz")
    h = GMRModel.load(tmp_path / "m.npz")
    assert h.reference == "average" and h.reference_index_ is None
    assert np.allclose(h.predict()[0], g.predict()[0])


def test_split_in_time_gives_a_revisited_place_two_primitives():
    from lapsim.learn.gmr import GMRModel

    # out and back: the withdrawal revisits the approach's poses, so mean shift sees one mode for both
    rng = np.random.default_rng(3)
    demos = []
    for _ in range(6):
        s = np.linspace(0.0, 1.0, 300)
        x = np.stack([np.sin(np.pi * s), 0.3 * np.sin(np.pi * s) ** 2], axis=1) + rng.normal(0, 0.01, (300, 2))
        demos.append(x)
    plain = GMRModel(primitives="fixed", bandwidth=0.6).fit(demos, rate=100.0)
    split = GMRModel(primitives="fixed", bandwidth=0.6, split_in_time=True).fit(demos, rate=100.0)
    assert split.K_ > plain.K_
    err = [np.sqrt(np.mean((m.predict()[0][None] - m.aligned_) ** 2)) for m in (plain, split)]
    assert err[1] < 0.7 * err[0], err


def test_reference_used_is_stored_and_checked(tmp_path):
    """reference="auto" keeps the reference it chose (reference_used_) through save/load; a file whose field is
    missing or names no reference is refused, naming the field."""
    from lapsim.learn._persist import load_model, save_model
    from lapsim.learn.synthetic import make_demonstrations

    s = make_demonstrations(6, 2, 250, seed=4)
    model = GMRModel(projection="moments", select_k="dtw", reference="auto", k_max=12).fit(s.demos, rate=s.rate)
    assert model.reference_used_ in ("longest", "average")
    path = model.save(tmp_path / "auto.npz")
    back = GMRModel.load(path)
    assert back.reference == "auto" and back.reference_used_ == model.reference_used_
    assert back.report()["reference"] == model.reference_used_
    np.testing.assert_array_equal(back.predict()[0], model.predict()[0])
    arrays, meta, kind = load_model(path)
    for bad, match in (({k: v for k, v in meta.items() if k != "reference_used"}, "'reference_used' is missing"),
                       ({**meta, "reference_used": "median"}, "'reference_used' must be")):
        save_model(tmp_path / "bad.npz", kind, arrays, bad)
        with pytest.raises(LapsimError, match=match):
            GMRModel.load(tmp_path / "bad.npz")
