"""Generalization quality on generated human-like sets (lapsim.learn.synthetic) with a known template.

With the settings ``lapsim learn`` uses on a user's data (``gmr.USER_DEFAULTS``, ``keypoints.USER_DEFAULTS``;
docs/learn/defaults.md) every method's generalized trajectory beats the naive linear-time mean by 5 % (mean
DTW-RMSE against the demonstrations <= 0.95 of the mean's), beats the best single demonstration against the
others, and lies closer to the known template than the naive mean, over a spread of sets: 2-12 dimensions,
5-25 demonstrations, 200-1500 samples, warps of +-30 % and +-45 %, corners. The scores come from
lapsim.learn.metrics (DTW-RMSE checked against brute force there), the template from the generator, which
knows no method. The papers' own pipelines are shown losing where they do, so that these options stay needed.
"""

from __future__ import annotations

import numpy as np
import pytest

from lapsim.errors import LapsimError
from lapsim.learn import gmr as gmr_mod
from lapsim.learn import keypoints as kp_mod
from lapsim.learn.averaging import CurveAverager
from lapsim.learn.gmr import GMRModel
from lapsim.learn.keypoints import KeypointModel
from lapsim.learn.metrics import generalization_scores
from lapsim.learn.synthetic import make_demonstrations

# D, M, N, seed, extra generator options
SETS = [
    (2, 7, 500, 1, {}),
    (6, 10, 400, 2, {}),
    (12, 8, 300, 3, {}),
    (3, 5, 200, 5, {}),
    (2, 25, 250, 8, {"warp": 0.45, "corners": 2}),
    (3, 5, 1500, 9, {"n_pauses": 2}),
]
IDS = [f"D{d}-M{m}-N{n}-s{s}" for d, m, n, s, _ in SETS]


def _set(D, M, N, seed, extra):
    return make_demonstrations(M, D, N, seed=seed, **extra)


def _check_beats_everything(traj, s):
    sc = generalization_scores(traj, s.demos, s.template)
    assert sc["relative"] <= 0.95, sc
    assert sc["dtw_rmse"] < sc["best_demo_dtw_rmse"], sc
    assert sc["template_dtw_rmse"] < sc["naive_template_dtw_rmse"], sc
    return sc


@pytest.mark.parametrize("D,M,N,seed,extra", SETS, ids=IDS)
def test_gmr_user_defaults_beat_the_naive_mean(D, M, N, seed, extra):
    s = _set(D, M, N, seed, extra)
    g = GMRModel(**gmr_mod.USER_DEFAULTS).fit(s.demos, rate=s.rate)
    _check_beats_everything(g.predict()[0], s)
    # K is the grid's K of the lowest held-out DTW-RMSE (select_k="dtw")
    assert 2 <= g.K_ <= g.k_max and g.K_ in g.k_scores_
    assert g.k_scores_[g.K_] == min(g.k_scores_.values())


@pytest.mark.parametrize("D,M,N,seed,extra", SETS, ids=IDS)
def test_keypoints_user_defaults_beat_the_naive_mean(D, M, N, seed, extra):
    s = _set(D, M, N, seed, extra)
    k = KeypointModel(rate=s.rate, **kp_mod.USER_DEFAULTS).fit(s.demos)
    _check_beats_everything(k.generalized_trajectory_, s)


@pytest.mark.parametrize("D,M,N,seed,extra", [x for x in SETS if x[0] == 3] + [(3, 10, 400, 2, {})])
def test_curve_average_beats_the_naive_mean(D, M, N, seed, extra):
    s = _set(D, M, N, seed, extra)  # the averager reads 3-D positions (or 7-D poses)
    a = CurveAverager(rate=s.rate).fit(s.demos)
    _check_beats_everything(a.average_, s)


@pytest.mark.parametrize("D,M,N,seed,extra", [x for x in SETS if x[0] == 3] + [(3, 10, 400, 2, {})])
def test_curve_average_user_defaults_beat_the_naive_mean(D, M, N, seed, extra):
    from lapsim.learn.averaging import USER_DEFAULTS

    s = _set(D, M, N, seed, extra)
    a = CurveAverager(rate=s.rate, **USER_DEFAULTS).fit(s.demos)
    _check_beats_everything(a.average_, s)
    assert a.converged_ and len(a.refine_history_) >= 2  # the refinement's stopping rule was reached
    assert np.all(np.diff(a.refine_history_) <= 0.0)


def test_the_papers_pipelines_lose_where_the_options_win():
    # short, fast set: the paper's smoothing p = 0.975 (t in seconds) smooths over its turns; GMR's K from mean
    # shift and Eq. 9 after a truncated PCA (12-D) lose to the naive mean on the 12-D set
    s = _set(3, 5, 200, 5, {})
    paper = generalization_scores(KeypointModel(rate=s.rate).fit(s.demos).generalized_trajectory_, s.demos)
    assert paper["relative"] > 1.0, paper
    s = _set(12, 8, 300, 3, {})
    g = GMRModel().fit(s.demos, rate=s.rate)
    assert g.A_.shape[0] < 12
    assert generalization_scores(g.predict()[0], s.demos)["relative"] > 0.95


def test_bic_hits_its_bound_and_held_out_choices_do_not():
    # BIC counts the M N samples as independent: the aligned samples of one curve keep asking for components
    s = _set(2, 7, 500, 1, {})
    bic = GMRModel(projection="moments", select_k="bic", k_max=30).fit(s.demos, rate=s.rate)
    assert bic.K_ == 30
    cv = GMRModel(projection="moments", select_k="cv", k_max=30).fit(s.demos, rate=s.rate)
    ll = GMRModel(projection="moments", select_k="heldout", k_max=30).fit(s.demos, rate=s.rate)
    assert cv.K_ < 30 and ll.K_ < 30
    # the one-standard-error rule: the chosen K's held-out error is within reach of the lowest, a smaller K's not
    errs = cv.k_scores_
    assert errs[cv.K_] <= 1.5 * min(errs.values())
    assert all(errs[k] > errs[cv.K_] for k in errs if k < cv.K_)
    # the held-out likelihood of the chosen K is the highest (k_scores_ holds minus the log-likelihood)
    assert ll.k_scores_[ll.K_] == min(ll.k_scores_.values())


def test_select_k_is_seeded_and_rejects_n_components():
    s = _set(2, 6, 200, 4, {})
    a = GMRModel(**gmr_mod.USER_DEFAULTS, random_state=2).fit(s.demos, rate=s.rate)
    b = GMRModel(**gmr_mod.USER_DEFAULTS, random_state=2).fit(s.demos, rate=s.rate)
    assert a.K_ == b.K_ and np.array_equal(a.predict()[0], b.predict()[0])
    from lapsim.errors import LapsimError
    with pytest.raises(LapsimError, match="select_k"):
        GMRModel(select_k="cv", n_components=5).fit(s.demos, rate=s.rate)


def test_gmr_moments_keeps_what_a_truncated_pca_drops():
    # 6-D: the paper's 95 % of standardized variance drops directions that eq9 fixes at their mean
    s = make_demonstrations(10, 6, 400, seed=0)
    eq9 = GMRModel().fit(s.demos, rate=s.rate)
    mom = GMRModel(projection="moments").fit(s.demos, rate=s.rate)
    assert eq9.A_.shape[0] < 6 and mom.K_ == eq9.K_
    a = generalization_scores(eq9.predict()[0], s.demos, s.template)
    b = generalization_scores(mom.predict()[0], s.demos, s.template)
    assert b["template_dtw_rmse"] < 0.7 * a["template_dtw_rmse"]
    # with every component kept the two projections agree (EM's fixed point: the moments are the projected ones)
    full_a = GMRModel(variance=1.0, tol=1e-8, max_iter=500).fit(s.demos, rate=s.rate)
    full_b = GMRModel(variance=1.0, tol=1e-8, max_iter=500, projection="moments").fit(s.demos, rate=s.rate)
    np.testing.assert_allclose(full_a.predict()[0], full_b.predict()[0], atol=1e-3 * np.ptp(s.template))


def test_keypoint_smoothing_by_cross_validation_is_on_its_grid_and_beats_the_papers_p():
    s = _set(3, 5, 200, 5, {})
    p = KeypointModel(rate=s.rate).fit(s.demos)
    cv = KeypointModel(rate=s.rate, smoothing_rule="cv").fit(s.demos)
    grid = np.geomspace(1e-2, (cv.n_samples_avg_ / 4.0) ** 4, 13)
    assert np.min(np.abs(grid - cv.smoothing_lam_) / grid) < 1e-12
    assert cv.smoothing_lam_ < p.smoothing_lam_  # less smoothing than p = 0.975 in seconds on a 2 s set
    # everything before the spline is the same fit
    np.testing.assert_array_equal(cv.keypoints_, p.keypoints_)
    # smoothing_lam given explicitly wins over the rule
    fixed = KeypointModel(rate=s.rate, smoothing_rule="cv", smoothing_lam=5.0).fit(s.demos)
    assert fixed.smoothing_lam_ == 5.0


def test_keypoints_per_trajectory_pca_is_a_real_difference_and_pooled_is_a_rotation():
    s = make_demonstrations(7, 3, 400, seed=4)
    per = KeypointModel(rate=s.rate).fit(s.demos)
    pooled = KeypointModel(rate=s.rate, pca_scope="pooled").fit(s.demos)
    none = KeypointModel(rate=s.rate, pca=False).fit(s.demos)
    assert per.components_.shape == (7, 3, 3) and per.mean_.shape == (7, 3)
    # every demonstration's own PCA: its scores are uncorrelated, with the demonstration's own eigenvalues
    y0 = ((s.demos[0] / per.scale_) - per.mean_[0] / per.scale_) @ per.components_[0]
    c = np.cov(y0, rowvar=False)
    np.testing.assert_allclose(c, np.diag(per.explained_variance_[0]), atol=1e-9 * c.max())
    # pooled PCA is one rotation of all the data: k-means and DTW see the same distances as without PCA
    assert pooled.n_states_ == none.n_states_
    np.testing.assert_allclose(pooled.generalized_trajectory_, none.generalized_trajectory_, atol=1e-6)
    n = min(len(per.generalized_trajectory_), len(none.generalized_trajectory_))
    assert np.max(np.abs(per.generalized_trajectory_[:n] - none.generalized_trajectory_[:n])) > 1e-3


def test_select_k_on_a_set_too_small_for_its_grid_falls_back_to_the_primitives():
    # 2 demonstrations of 7 samples, 2-D: a training fold holds 7 samples, fewer than K = 2 components of
    # [t, x, y] need (2 x 4), so no K of the grid can be fitted and mean shift decides, as without select_k
    u = np.linspace(0.0, 1.0, 7)
    demos = [np.c_[np.sin(3 * u), np.cos(2 * u)], np.c_[np.sin(3 * u ** 1.2), np.cos(2 * u ** 1.2) + 0.01]]
    g = GMRModel(**gmr_mod.USER_DEFAULTS).fit(demos, rate=10.0)
    ms = GMRModel(**{**gmr_mod.USER_DEFAULTS, "select_k": None, "reference": "longest"}).fit(demos, rate=10.0)
    assert g.k_scores_ == {} and g.K_ == ms.K_ and g.reference_used_ == "longest"
    np.testing.assert_array_equal(g.predict()[0], ms.predict()[0])


def test_select_k_dtw_scores_are_held_out_dtw_rmse_in_the_data_units():
    # the DTW-RMSE is in the units of the data: demonstrations scaled by c give every held-out score times c
    # (standardization and PCA see the same shapes) and the same K; and on a set with sharp turns the K of the
    # lowest held-out DTW-RMSE is at least the one-standard-error K of "cv", with a score no worse
    s = _set(2, 25, 250, 8, {"warp": 0.45, "corners": 2})
    kw = {**gmr_mod.USER_DEFAULTS, "k_max": 40}
    a = GMRModel(**kw).fit(s.demos, rate=s.rate)
    b = GMRModel(**kw).fit([1000.0 * d for d in s.demos], rate=s.rate)
    assert a.K_ == b.K_ and sorted(a.k_scores_) == sorted(b.k_scores_)
    for k, v in a.k_scores_.items():
        assert b.k_scores_[k] == pytest.approx(1000.0 * v, rel=1e-6)
    assert a.reference_used_ == b.reference_used_
    cv = GMRModel(**{**kw, "select_k": "cv", "reference": a.reference_used_}).fit(s.demos, rate=s.rate)
    assert a.K_ >= cv.K_
    assert generalization_scores(a.predict()[0], s.demos)["relative"] <= \
        generalization_scores(cv.predict()[0], s.demos)["relative"] + 1e-9


def test_reference_auto_keeps_the_reference_of_the_lower_held_out_dtw_rmse():
    # the two fixed references fitted on their own: "auto" is the one whose lowest held-out score is lower,
    # and gives exactly its trajectory
    s = _set(2, 7, 500, 1, {})
    kw = {**gmr_mod.USER_DEFAULTS, "k_max": 40}
    fixed = {r: GMRModel(**{**kw, "reference": r}).fit(s.demos, rate=s.rate) for r in ("longest", "average")}
    auto = GMRModel(**kw).fit(s.demos, rate=s.rate)
    want = min(fixed, key=lambda r: min(fixed[r].k_scores_.values()))
    assert auto.reference_used_ == want and auto.reference == "auto" and auto.report()["reference"] == want
    np.testing.assert_array_equal(auto.predict()[0], fixed[want].predict()[0])
    with pytest.raises(LapsimError, match="select_k='dtw'"):
        GMRModel(select_k="cv", reference="auto").fit(s.demos, rate=s.rate)
