"""The compiled (numba) Bakis recursions against the numpy references they replaced, hmmlearn and brute force."""

import numpy as np
import pytest
from hmmlearn.hmm import CategoricalHMM
from hmmlib import enumerate_paths

from lapsim.errors import LapsimError
from lapsim.learn import bakis
from lapsim.learn.bakis import bakis_baum_welch, bakis_forward, bakis_viterbi


def _random_bakis(rng, n, k, sparse_emissions=False):
    pi = rng.dirichlet(np.ones(n))
    A = np.zeros((n, n))
    for i in range(n):
        w = rng.dirichlet(np.ones(3))[: n - i]
        A[i, i:i + w.size] = w / w.sum()
    B = rng.dirichlet(np.ones(k), size=n)
    if sparse_emissions:  # some exact zeros, so that pruning and zero paths are exercised
        B[rng.random(B.shape) < 0.3] = 0.0
        B[:, 0] += 1e-3
        B /= B.sum(axis=1, keepdims=True)
    return pi, A, B


def _seqs(rng, k, lengths):
    return [rng.integers(0, k, size=L) for L in lengths]


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("end_state", [False, True])
def test_compiled_passes_equal_the_numpy_references(seed, end_state):
    rng = np.random.default_rng(seed)
    n, k = int(rng.integers(3, 12)), int(rng.integers(2, 7))
    pi, A, B = _random_bakis(rng, n, k, sparse_emissions=seed % 2 == 1)
    pi = np.eye(n)[0]  # left-right start, so that a path usually exists
    seqs = _seqs(rng, k, rng.integers(n + 2, 300, size=int(rng.integers(1, 6))))
    O, lengths = bakis._pad(seqs)
    try:
        ref = bakis._forward_numpy(O, lengths, pi, A, B, end_state)
    except LapsimError as err:  # the compiled pass must refuse the same sequence at the same sample
        with pytest.raises(LapsimError) as got:
            bakis._forward(O, lengths, pi, A, B, end_state)
        assert str(got.value) == str(err)
        return
    alpha, c, E = bakis._forward(O, lengths, pi, A, B, end_state)
    np.testing.assert_array_equal(E, ref[2])
    np.testing.assert_allclose(alpha, ref[0], rtol=1e-10, atol=1e-300)
    np.testing.assert_allclose(c, ref[1], rtol=1e-10)
    np.testing.assert_allclose(bakis._backward(c, E, A, alpha), bakis._backward_numpy(*ref[1:], A, ref[0]),
                               rtol=1e-10, atol=1e-300)
    beta = bakis._backward(c, E, A, alpha)
    for got, want in zip(bakis._expect(O, lengths, E, alpha, beta, c, A, k),
                         bakis._expect_numpy(O, lengths, E, alpha, beta, c, A, k)):
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    paths, logp = bakis_viterbi(seqs, pi, A, B, end_state)
    ref_paths, ref_logp = bakis._viterbi_numpy(seqs, pi, A, B, end_state)
    np.testing.assert_allclose(logp, ref_logp, rtol=1e-12)
    for p, q in zip(paths, ref_paths):
        np.testing.assert_array_equal(p, q)


def test_forward_equals_hmmlearn_score():
    rng = np.random.default_rng(11)
    for n, k in [(2, 2), (5, 3), (9, 6)]:
        pi, A, B = _random_bakis(rng, n, k)
        h = CategoricalHMM(n_components=n, n_features=k, init_params="")
        h.startprob_, h.transmat_, h.emissionprob_ = pi, A, B
        seqs = _seqs(rng, k, [1, 7, 150, 600])
        np.testing.assert_allclose(bakis_forward(seqs, pi, A, B), [h.score(s[:, None]) for s in seqs], rtol=1e-10)


@pytest.mark.parametrize("end_state", [False, True])
def test_viterbi_and_forward_equal_brute_force_enumeration(end_state):
    rng = np.random.default_rng(5)
    for n in range(1, 5):
        for T in range(1, 7):
            k = 3
            pi, A, B = _random_bakis(rng, n, k)
            seq = rng.integers(0, k, size=T)
            total, arg, best_p = enumerate_paths(pi, A, B, seq, end_state)
            if arg is None:  # no path ends in the last state: the compiled passes say so
                with pytest.raises(LapsimError):
                    bakis_viterbi([seq], pi, A, B, end_state)
                continue
            paths, logp = bakis_viterbi([seq], pi, A, B, end_state)
            best = np.log(best_p)
            assert logp[0] == pytest.approx(best, rel=1e-10, abs=1e-12)
            path_p = pi[paths[0][0]] * B[paths[0][0], seq[0]] * np.prod(
                [A[paths[0][t - 1], paths[0][t]] * B[paths[0][t], seq[t]] for t in range(1, T)])
            assert np.log(path_p) == pytest.approx(best, rel=1e-10, abs=1e-12)  # ties may pick another best path
            assert bakis_forward([seq], pi, A, B, end_state)[0] == pytest.approx(np.log(total), rel=1e-10)


def test_baum_welch_equals_the_numpy_reference_pipeline(monkeypatch):
    rng = np.random.default_rng(3)
    pi, A, B = _random_bakis(rng, 8, 5)
    pi = np.eye(8)[0]
    seqs = _seqs(rng, 5, [400, 250, 333])
    A1, B1, hist = bakis_baum_welch(seqs, pi, A, B, n_iter=6, tol=-np.inf, end_state=True)
    monkeypatch.setattr(bakis, "_forward", bakis._forward_numpy)
    monkeypatch.setattr(bakis, "_backward", bakis._backward_numpy)
    monkeypatch.setattr(bakis, "_expect", bakis._expect_numpy)
    A2, B2, hist2 = bakis_baum_welch(seqs, pi, A, B, n_iter=6, tol=-np.inf, end_state=True)
    np.testing.assert_allclose(A1, A2, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(B1, B2, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(hist, hist2, rtol=1e-12)


def test_zero_probability_sequence_is_named():
    pi, A, B = np.array([1.0, 0.0]), np.array([[0.5, 0.5], [0.0, 1.0]]), np.array([[1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(LapsimError, match="sequence 1 has zero probability .* at sample 3 "):
        bakis_forward([np.array([0, 1, 1]), np.array([0, 0, 1, 0, 1])], pi, A, B)  # state 1 never emits 0
