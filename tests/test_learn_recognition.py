"""Completion recognizer: the online forward filter against hmmlearn's own forward pass on the same
concatenated model, the exit probability against the absorbing-chain formula, detection on synthetic
sequences whose phase change is known, leave-one-out metrics, and bad input."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from hmmlearn.hmm import GMMHMM

from lapsim.errors import LapsimError
from lapsim.learn.adapters import observations_from_demo, segment_pairs
from lapsim.learn.recognition import CompletionRecognizer, exit_probability
from lapsim.learn.recognition_eval import evaluate_recognition, leave_one_out

RATE = 20.0
D = 14


def _pair(rng):
    """Manual phase: small slow motions with the gripper closed (jaw 1); automated phase: a steady
    transport velocity with the gripper open (jaw 0). Lengths vary, as demonstrations do."""
    tm, ta = int(rng.integers(60, 80)), int(rng.integers(50, 70))
    man = rng.normal(0.0, 0.01, (tm, D))
    man[:, 0] += 0.02 * np.sin(np.linspace(0, 6, tm))
    man[:, 6] += 1.0
    aut = rng.normal(0.0, 0.01, (ta, D))
    aut[:, 0:3] += [0.1, 0.05, -0.05]
    return man, aut


def _data(seed, n=6):
    rng = np.random.default_rng(seed)
    pairs = [_pair(rng) for _ in range(n)]
    return [p[0] for p in pairs], [p[1] for p in pairs]


def _fit(man, aut, **kw):
    params = dict(rate=RATE, n_states_manual=4, n_states_auto=3, n_iter=5, random_state=0)
    params.update(kw)
    return CompletionRecognizer(**params).fit(man, aut)


@pytest.fixture(scope="module")
def fitted():
    man, aut = _data(0)
    return _fit(man[:5], aut[:5]), man, aut


def _hmmlearn_copy(rec):
    h = GMMHMM(n_components=rec.n_states_, n_mix=rec.n_mix, covariance_type=rec.covariance_type)
    h.n_features = rec.n_features_in_
    h.startprob_, h.transmat_ = rec.startprob_, rec.transmat_
    h.means_, h.covars_, h.weights_ = rec.means_, rec.covars_, rec.weights_
    return h


def test_stream_log_likelihood_equals_hmmlearn_score(fitted):
    rec, man, aut = fitted
    h = _hmmlearn_copy(rec)
    for k in (4, 5):
        X = np.concatenate([man[k], aut[k]])
        st = rec.stream()
        for o in X:
            st.update(o)
        ref = h.score(X)
        assert abs(st.log_likelihood - ref) <= 1e-6 * abs(ref)
        assert abs(rec.score(X) - ref) <= 1e-6 * abs(ref)


def test_theta_is_the_filtered_posterior_of_hmmlearn(fitted):
    rec, man, aut = fitted
    h = _hmmlearn_copy(rec)
    X = np.concatenate([man[5], aut[5]])
    gamma = np.r_[np.zeros(rec.n_states_manual_), np.ones(rec.n_states_auto_)]  # Eq. 1
    st = rec.stream()
    online = np.array([st.update(o) for o in X])
    batch = rec.theta(X)
    assert np.allclose(online, batch, atol=1e-12)
    b = len(man[5])
    for t in (0, 3, b - 2, b, b + 2, b + 6, len(X) - 1):
        # the smoothed posterior at the last sample of a prefix is the filtered one
        ref = h.predict_proba(X[: t + 1])[-1] @ gamma
        assert abs(online[t] - ref) < 1e-9


def test_theta_matches_hmmlearn_where_the_phases_overlap():
    # unit-noise observations whose phases differ by 0.7 sigma in one dimension: theta takes
    # intermediate values, where a wrong recursion would show
    rng = np.random.default_rng(7)
    man = [rng.normal(0, 1, (int(rng.integers(60, 80)), D)) for _ in range(6)]
    aut = [rng.normal(0, 1, (int(rng.integers(50, 70)), D)) + np.r_[0.7, np.zeros(D - 1)] for _ in range(6)]
    rec = _fit(man[:5], aut[:5])
    h = _hmmlearn_copy(rec)
    X = np.concatenate([man[5], aut[5]])
    st = rec.stream()
    online = np.array([st.update(o) for o in X])
    mid = np.flatnonzero((online > 0.01) & (online < 0.99))
    assert mid.size >= 10
    for t in mid:
        assert abs(online[t] - h.predict_proba(X[: t + 1])[-1] @ rec.gamma_) < 1e-9
    assert abs(st.log_likelihood - h.score(X)) <= 1e-6 * abs(h.score(X))


def test_stream_decision_equals_batch_detect_and_reset(fitted):
    rec, man, aut = fitted
    X = np.concatenate([man[5], aut[5]])
    st = rec.stream()
    for o in X:
        st.update(o)
    assert st.completed and st.completion_index == rec.detect(X)
    pred = rec.predict(X)
    assert not pred[: st.completion_index].any() and pred[st.completion_index]
    # the ring-buffer mean equals a brute-force mean of the last n_delta thetas
    th = rec.theta(X)
    assert abs(st.theta_mean - th[-rec.n_delta_:].mean()) < 1e-12
    st.reset()
    assert st.n_seen == 0 and not st.completed and st.log_likelihood == 0.0
    rec.reset()
    for o in X[:10]:
        rec.update(o)
    assert rec.state.n_seen == 10 and not rec.state.completed  # fewer than n_delta samples: no decision


def test_detection_within_a_second_after_the_boundary_and_not_before(fitted):
    rec, man, aut = fitted
    assert rec.n_delta_ == 20
    X = np.concatenate([man[5], aut[5]])
    idx = rec.detect(X)
    boundary = len(man[5])
    assert idx is not None
    delay = (idx - boundary) / RATE
    # theta rises within a few samples; the 1 s mean passes 0.9 after ~0.9 s of it
    assert 0.0 <= delay <= rec.delta + 0.25
    assert rec.detect(man[5]) is None  # the manual phase alone never triggers


def test_left_right_structure_and_expected_manual_duration(fitted):
    rec, man, _ = fitted
    A = rec.transmat_
    assert np.all(np.tril(A, -1) == 0) and np.all(np.triu(A, 2) == 0)  # zeros kept through EM
    assert np.allclose(A.sum(axis=1), 1.0)
    assert rec.startprob_[0] == 1.0
    S0 = rec.n_states_manual_
    # expected number of steps in the transient states 0..S0-1 of an absorbing chain: fundamental matrix
    N = np.linalg.inv(np.eye(S0) - A[:S0, :S0])
    assert not rec.exit_clamped_
    assert abs(N[0].sum() - np.mean([len(m) for m in man[:5]])) < 1e-8
    assert abs(rec.expected_manual_duration_ - rec.manual_duration_) < 1e-8


def test_exit_probability_hand_values():
    # two states staying 2 samples each on average (a_ii = 0.5), then the last one
    p, clamped, e = exit_probability([0.5, 0.5, 0.9], 10.0)
    assert p == pytest.approx(1.0 / 6.0) and not clamped and e == 10.0  # 2 + 2 + 6
    p, clamped, e = exit_probability([0.5, 0.5, 0.9], 4.5)  # 4 samples already used: 0.5 left < 1
    assert p == 1.0 and clamped and e == 5.0
    assert exit_probability([0.3], 7.0)[0] == pytest.approx(1.0 / 7.0)  # one state: p = 1 / D


def test_one_sample_per_state_still_fits_and_is_consistent():
    # sequences of 8 samples on 8 manual states: every state lasts one sample in every sequence
    man, aut = _data(1, n=3)
    rec = _fit([m[:8] for m in man], aut, n_states_manual=8)
    A = rec.transmat_
    assert np.allclose(A.sum(axis=1), 1.0) and np.all(np.tril(A, -1) == 0) and np.all(np.triu(A, 2) == 0)
    S0 = rec.n_states_manual_
    N = np.linalg.inv(np.eye(S0) - A[:S0, :S0])
    assert abs(N[0].sum() - rec.expected_manual_duration_) < 1e-6
    assert rec.expected_manual_duration_ >= rec.manual_duration_ - 1e-9


def test_default_state_counts_follow_the_lengths():
    man, aut = _data(2, n=3)
    rec = CompletionRecognizer(rate=RATE, samples_per_state=20, n_iter=3).fit(man, aut)
    assert rec.n_states_manual_ == round(np.mean([len(m) for m in man]) / 20)
    assert rec.n_states_auto_ == round(np.mean([len(a) for a in aut]) / 20)


def test_save_load_round_trip(tmp_path, fitted):
    rec, man, aut = fitted
    back = CompletionRecognizer.load(rec.save(tmp_path / "rec.npz"))
    X = np.concatenate([man[5], aut[5]])
    assert np.array_equal(back.theta(X), rec.theta(X))
    assert back.detect(X) == rec.detect(X) and back.n_delta_ == rec.n_delta_


def test_leave_one_out_metrics():
    man, aut = _data(3, n=4)
    out = leave_one_out(man, aut, rate=RATE, n_states_manual=4, n_states_auto=3, n_iter=5)
    assert out["n"] == 4 and out["n_false"] == 0 and out["n_missed"] == 0
    assert 0.0 <= out["mean_delay"] <= out["max_delay"] <= 1.25


def test_evaluate_counts_false_and_missed_triggers(fitted):
    rec, man, aut = fitted
    # a "manual" segment that already moves like the automated phase triggers long before its end
    early = evaluate_recognition(rec, [np.concatenate([man[5][:10], aut[4]])], [aut[5]], tolerance=0.5)
    assert early["n_false"] == 1 and early["per_sequence"][0]["outcome"] == "false"
    # an "automated" segment that keeps moving like the manual phase is never recognised
    late = evaluate_recognition(rec, [man[5]], [man[4]], tolerance=0.5)
    assert late["n_missed"] == 1 and np.isnan(late["mean_delay"])


def test_demo_set_adapter():
    rng = np.random.default_rng(4)
    demos = []
    for _ in range(3):
        man, aut = _pair(rng)
        tail = rng.normal(0, 0.01, (10, D))
        obs = np.concatenate([man, aut, tail])
        label = np.r_[np.zeros(len(man), int), np.ones(len(aut), int), np.full(10, 2)]
        arr = obs.reshape(len(obs), 2, 7)  # per arm: linvel 3, angvel 3, jaw 1
        demos.append(SimpleNamespace(label=label, tip_linvel=arr[:, :, 0:3], tip_angvel=arr[:, :, 3:6],
                                     jaw=arr[:, :, 6], obs=obs, n=(len(man), len(aut))))
    demoset = SimpleNamespace(demos=demos, rate=RATE, automatable=(False, True, False))
    assert np.array_equal(observations_from_demo(demos[0]), demos[0].obs)
    manual, automated, s = segment_pairs(demoset)
    assert s == 0
    for d, m, a in zip(demos, manual, automated):
        assert np.array_equal(m, d.obs[: d.n[0]]) and np.array_equal(a, d.obs[d.n[0]: d.n[0] + d.n[1]])
    rec = CompletionRecognizer(n_states_manual=3, n_states_auto=3, n_iter=3).fit_demoset(demoset)
    assert rec.rate_ == RATE and rec.n_features_in_ == 14
    named = SimpleNamespace(**vars(demos[0]), arms=("left", "right"))
    assert np.array_equal(observations_from_demo(named, arms=["right"]), demos[0].obs[:, 7:])
    with pytest.raises(LapsimError, match="unknown arm"):
        observations_from_demo(named, arms=["middle"])
    with pytest.raises(LapsimError, match="must be manual"):
        segment_pairs(demoset, subtask=1)
    demos[1].label = np.where(demos[1].label == 1, 2, demos[1].label)
    with pytest.raises(LapsimError, match="demonstration 1: subtask 1 is missing"):
        segment_pairs(demoset)


def test_bad_input():
    man, aut = _data(5, n=3)
    with pytest.raises(LapsimError, match="at least 2 training sequences"):
        _fit(man[:1], aut[:1])
    with pytest.raises(LapsimError, match="dimensions"):
        _fit(man, [a[:, :7] for a in aut])
    bad = [m.copy() for m in man]
    bad[1][5:9] = np.nan
    with pytest.raises(LapsimError, match="NaN"):
        _fit(bad, aut)
    with pytest.raises(LapsimError, match="constant"):
        _fit([np.ones((70, D))] * 3, [np.ones((60, D))] * 3)
    with pytest.raises(LapsimError, match="rate"):
        CompletionRecognizer(n_states_manual=3).fit(man, aut)
    with pytest.raises(LapsimError, match="beta"):
        _fit(man, aut, beta=1.5)
    with pytest.raises(LapsimError, match="exceeds the shortest"):
        _fit(man, aut, n_states_manual=500)
    with pytest.raises(LapsimError, match="not fitted"):
        CompletionRecognizer(rate=RATE).stream()
    rec = _fit(man, aut)
    st = rec.stream()
    with pytest.raises(LapsimError, match="shape"):
        st.update(np.zeros(7))
    with pytest.raises(LapsimError, match="NaN"):
        st.update(np.full(D, np.nan))
    with pytest.raises(LapsimError, match="dimensions"):
        rec.theta(np.zeros((10, 7)))


def test_a_constant_dimension_is_handled():
    man, aut = _data(6, n=3)
    for x in man + aut:
        x[:, 13] = 0.25  # e.g. the gripper of an arm that never moves
    rec = _fit(man, aut)
    assert rec.constant_dims_ == [13]
    X = np.concatenate([man[0], aut[0]])
    shifted = X.copy()
    shifted[:, 13] = 0.3  # the same shift in every state's density: theta unchanged
    assert np.allclose(rec.theta(X), rec.theta(shifted), atol=1e-9)


def test_full_covariances_match_hmmlearn():
    man, aut = _data(8, n=4)
    man = [m[:, :5] for m in man]
    aut = [a[:, :5] for a in aut]
    rec = _fit(man[:3], aut[:3], covariance_type="full", n_states_manual=3, n_states_auto=2)
    assert rec.covars_.shape == (5, 2, 5, 5)
    h = _hmmlearn_copy(rec)
    X = np.concatenate([man[3], aut[3]])
    st = rec.stream()
    online = np.array([st.update(o) for o in X])
    assert abs(st.log_likelihood - h.score(X)) <= 1e-6 * abs(h.score(X))
    assert np.allclose(online, rec.theta(X), atol=1e-12)
    for t in (0, len(man[3]) + 3, len(X) - 1):
        assert abs(online[t] - h.predict_proba(X[: t + 1])[-1] @ rec.gamma_) < 1e-9


def test_a_dimension_constant_in_training_is_ignored_not_fatal():
    """A tool that never moves (the idle arm of the one-handed pin task, a jaw held still) gives
    constant columns; fitting must work and those columns must not move theta at inference."""
    rng = np.random.default_rng(3)
    manual = [np.c_[rng.normal(0, 1, (80, 6)), np.full((80, 1), 0.2)] for _ in range(3)]
    auto = [np.c_[rng.normal(3, 1, (60, 6)), np.full((60, 1), 0.2)] for _ in range(3)]
    rec = CompletionRecognizer(rate=40.0, random_state=0).fit(manual, auto)
    assert rec.constant_dims_ == [6]
    x = np.r_[manual[0], auto[0]]
    moved = x.copy()
    moved[:, 6] = 5.0
    np.testing.assert_allclose(rec.theta(moved), rec.theta(x), atol=1e-12)
    idx = rec.detect(x)
    assert idx is not None and 80 <= idx <= 80 + 60


def test_em_that_empties_a_mixture_component_keeps_the_last_good_parameters():
    """On the shipped suture set, EM on one pair drives a mixture weight to zero and its variance to NaN
    (it used to end in 'EM ... diverged'); the fit must keep the last finite parameters and still detect
    the completion after the labelled boundary."""
    from pathlib import Path

    from lapsim.demos import load_set
    from lapsim.learn.adapters import segment_pairs

    ds = load_set(Path(__file__).resolve().parents[1] / "demos" / "running_suture")
    manual, auto, _ = segment_pairs(ds, 4)
    rec = CompletionRecognizer(rate=ds.rate, max_states=20, n_mix=2).fit(manual[:4], auto[:4])
    for a in (rec.transmat_, rec.means_, rec.covars_, rec.weights_):
        assert np.all(np.isfinite(a))
    idx = rec.detect(np.r_[manual[4], auto[4]])
    assert idx is not None and len(manual[4]) <= idx <= len(manual[4]) + int(2.0 * ds.rate)
