"""The discrete hidden Markov model with the Bakis left-right topology (transitions i -> i, i + 1, i + 2
only) of the key-point method (paper 001): initialisation from one segmented sequence, Baum-Welch, the
forward pass and banded Viterbi over all the sequences, with Rabiner scaling and an optional end-state
constraint. See ``docs/learn/keypoints.md``.

The time-step recursions and the E-step's expected counts are compiled with numba (``cache=True``: compiled
once per install, about 3 CPU-s, then loaded from ``__pycache__``); the numpy versions they replaced stay as
``_forward_numpy``, ``_backward_numpy``, ``_expect_numpy`` and ``_viterbi_numpy``, the references the compiled
ones are tested against (``tests/test_learn_bakis_compiled.py``).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from numba import njit
from scipy import sparse

from lapsim.errors import LapsimError

__all__ = ["bakis_init", "bakis_baum_welch", "bakis_forward", "bakis_viterbi"]


def bakis_init(durations, symbols, n_symbols: int, skip: float = 0.1, floor: float = 1e-3):
    """Initial ``(startprob, transmat, emissionprob)`` from one segmented symbol sequence.

    ``durations`` (N,): samples in each state (>= 1); ``symbols``: the sequence (sum(durations),).
    """
    d = np.asarray(durations, dtype=np.float64)
    n = d.size
    sym = np.asarray(symbols, dtype=np.int64)
    A = np.zeros((n, n))
    for i in range(n):
        stay = d[i] / (d[i] + 1.0)
        if i == n - 1:
            A[i, i] = 1.0
        elif i == n - 2:
            A[i, i], A[i, i + 1] = stay, 1.0 - stay
        else:
            A[i, i], A[i, i + 1], A[i, i + 2] = stay, (1.0 - stay) * (1.0 - skip), (1.0 - stay) * skip
    state = np.repeat(np.arange(n), d.astype(np.int64))
    counts = np.zeros((n, n_symbols))
    np.add.at(counts, (state, sym), 1.0)
    B = (counts + floor) / (counts + floor).sum(axis=1, keepdims=True)
    pi = np.zeros(n)
    pi[0] = 1.0
    return pi, A, B


def _bands(transmat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = transmat.shape[0]
    a0 = np.diag(transmat).copy()
    a1 = np.zeros(n)
    a2 = np.zeros(n)
    a1[:-1] = np.diag(transmat, 1)
    if n > 2:
        a2[:-2] = np.diag(transmat, 2)
    off = transmat.copy()
    idx = np.arange(n)
    off[idx, idx] = 0
    off[idx[:-1], idx[:-1] + 1] = 0
    if n > 2:
        off[idx[:-2], idx[:-2] + 2] = 0
    if np.any(off != 0):
        raise LapsimError("Bakis HMM: transmat has transitions other than i -> i, i + 1, i + 2")
    return a0, a1, a2


def _pad(seqs: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    lengths = np.array([len(s) for s in seqs], dtype=np.int64)
    O = np.zeros((int(lengths.max()), len(seqs)), dtype=np.int64)
    for m, s in enumerate(seqs):
        O[: len(s), m] = s
    return O, lengths


_FLUSH = 1e-280  # scaled probabilities below this are set to 0 (avoids slow subnormals; see _forward)


def _emissions(O, lengths, B):
    """E[t, m, i] = b_i(o_t) for t < L_m, and 1 after the end (so that padding leaves alpha and beta unchanged)."""
    E = B.T[O]  # (T, M, N)
    E[np.arange(O.shape[0])[:, None] >= lengths[None, :]] = 1.0
    return E


def _forward_numpy(O, lengths, pi, A, B, end_state: bool = False):
    """Reference (numpy, one vectorised step per sample) of :func:`_forward`. Scaled forward pass over all sequences at once: alpha_hat (T, M, N), scales c (T, M), emissions E.

    Rabiner's scaling at every step (``alpha_hat_t`` sums to 1, ``sum_t log c[t, m] = log P(O_m)``); after
    scaling, probabilities below ``_FLUSH`` are set to 0 (a beam pruning of paths 1e-280 times less likely than
    the best, which keeps the arithmetic out of subnormals; the backward pass prunes the same states). With
    stochastic A and E = 1 after a sequence's end its probability mass stays constant there, so the padding
    contributes nothing. A sequence with zero probability raises a ``LapsimError`` naming it.
    """
    T, M = O.shape
    E = _emissions(O, lengths, B)
    alpha = np.empty_like(E)
    c = np.ones((T, M))
    ends: dict[int, list[int]] = {}
    if end_state:
        for m, L in enumerate(lengths):
            ends.setdefault(int(L) - 1, []).append(m)
    for t in range(T):
        a = alpha[t]
        if t == 0:
            np.multiply(pi[None, :], E[0], out=a)
        else:
            np.matmul(alpha[t - 1], A, out=a)
            a *= E[t]
        if t in ends:  # a left-right model ends in its last state
            a[np.asarray(ends[t])[:, None], np.arange(a.shape[1] - 1)[None, :]] = 0.0
        s = a.sum(axis=1)
        if not s.min() > 0:  # also catches NaN
            bad = int(np.flatnonzero(~(s > 0))[0])
            raise LapsimError(
                f"Bakis HMM: sequence {bad} has zero probability under the model at sample {t} "
                "(no left-right path explains it; more states than it has samples, or an emission of zero)"
            )
        a /= s[:, None]
        c[t] = s
        np.putmask(a, a < _FLUSH, 0.0)
    return alpha, c, E


def _backward_numpy(c, E, A, alpha):
    """Reference (numpy) of :func:`_backward`. Scaled backward pass with the forward pass's scales: beta_hat (T, M, N).

    States pruned by the forward pass (alpha_hat = 0) are pruned here too (beta_hat = 0): without that, the
    beta of a state the forward mass has not reached can grow as (1 / emission floor)^t and overflow, and
    with it ``sum_i alpha_hat beta_hat = 1`` bounds every kept beta_hat by 1 / _FLUSH.
    """
    T, M, n = E.shape
    beta = np.empty_like(E)
    keep = alpha > 0
    beta[T - 1] = keep[T - 1]
    q = np.empty((M, n))
    AT = np.ascontiguousarray(A.T)
    inv_c = 1.0 / c
    for t in range(T - 2, -1, -1):
        np.multiply(beta[t + 1], E[t + 1], out=q)
        q *= inv_c[t + 1][:, None]
        b = beta[t]
        np.matmul(q, AT, out=b)
        b *= keep[t]
    return beta


# --- the compiled recursions (numba): the same arithmetic as the numpy references above, one sample at a time,
# without the per-step Python and numpy-call overhead that dominated (about 60 us a step for 12 sequences).


@njit(cache=True)
def _forward_kernel(E, lengths, pi, a0, a1, a2, end_state, flush, alpha, c):  # pragma: no cover - compiled
    T, M, n = E.shape
    for t in range(T):
        for m in range(M):
            s = 0.0
            last = end_state and t == lengths[m] - 1
            for i in range(n):
                if t == 0:
                    v = pi[i] * E[0, m, i]
                else:
                    v = alpha[t - 1, m, i] * a0[i]
                    if i >= 1:
                        v += alpha[t - 1, m, i - 1] * a1[i - 1]
                    if i >= 2:
                        v += alpha[t - 1, m, i - 2] * a2[i - 2]
                    v *= E[t, m, i]
                if last and i < n - 1:
                    v = 0.0
                alpha[t, m, i] = v
                s += v
            if not s > 0:  # also catches NaN
                return t, m
            c[t, m] = s
            for i in range(n):
                v = alpha[t, m, i] / s
                if v < flush:
                    v = 0.0
                alpha[t, m, i] = v
    return -1, -1


@njit(cache=True)
def _backward_kernel(c, E, a0, a1, a2, alpha, beta):  # pragma: no cover - compiled
    T, M, n = E.shape
    q = np.empty(n)
    for m in range(M):
        for i in range(n):
            beta[T - 1, m, i] = 1.0 if alpha[T - 1, m, i] > 0 else 0.0
    for t in range(T - 2, -1, -1):
        for m in range(M):
            ic = 1.0 / c[t + 1, m]
            for i in range(n):
                q[i] = beta[t + 1, m, i] * E[t + 1, m, i] * ic
            for i in range(n):
                if alpha[t, m, i] > 0:
                    v = q[i] * a0[i]
                    if i + 1 < n:
                        v += q[i + 1] * a1[i]
                    if i + 2 < n:
                        v += q[i + 2] * a2[i]
                    beta[t, m, i] = v
                else:
                    beta[t, m, i] = 0.0


@njit(cache=True)
def _viterbi_kernel(O, lengths, lpi, la0, la1, la2, lB, end_state):  # pragma: no cover - compiled
    T, M = O.shape
    n = la0.size
    states = np.zeros((T, M), dtype=np.int64)
    logp = np.empty(M)
    back = np.zeros((T, n), dtype=np.int8)
    delta = np.empty(n)
    new = np.empty(n)
    for m in range(M):
        L = lengths[m]
        for i in range(n):
            delta[i] = lpi[i] + lB[O[0, m], i]
        for t in range(1, L):
            o = O[t, m]
            for i in range(n):  # ties go to the first candidate (stay, then i - 1, then i - 2), as np.argmax
                best = delta[i] + la0[i]
                k = 0
                if i >= 1:
                    v = delta[i - 1] + la1[i - 1]
                    if v > best:
                        best = v
                        k = 1
                if i >= 2:
                    v = delta[i - 2] + la2[i - 2]
                    if v > best:
                        best = v
                        k = 2
                back[t, i] = k
                new[i] = best + lB[o, i]
            for i in range(n):
                delta[i] = new[i]
        s = n - 1
        if not end_state:
            s = 0
            for i in range(1, n):
                if delta[i] > delta[s]:
                    s = i
        logp[m] = delta[s]
        for t in range(L - 1, -1, -1):
            states[t, m] = s
            if t > 0:
                s -= back[t, s]
    return states, logp


def _forward(O, lengths, pi, A, B, end_state: bool = False):
    """Scaled forward pass (compiled); the same contract and results as :func:`_forward_numpy`."""
    E = _emissions(O, lengths, B)
    a0, a1, a2 = _bands(A)
    alpha = np.empty_like(E)
    c = np.ones(O.shape)
    t, bad = _forward_kernel(E, lengths, np.ascontiguousarray(pi, dtype=np.float64), a0, a1, a2, bool(end_state),
                             _FLUSH, alpha, c)
    if t >= 0:
        raise LapsimError(
            f"Bakis HMM: sequence {bad} has zero probability under the model at sample {t} "
            "(no left-right path explains it; more states than it has samples, or an emission of zero)"
        )
    return alpha, c, E


def _backward(c, E, A, alpha):
    """Scaled backward pass (compiled); the same contract and results as :func:`_backward_numpy`."""
    a0, a1, a2 = _bands(A)
    beta = np.empty_like(E)
    _backward_kernel(c, E, a0, a1, a2, alpha, beta)
    return beta


def _expect_numpy(O, lengths, E, alpha, beta, c, A, n_symbols):
    """Reference (numpy) of :func:`_expect`: expected transition counts xi (N, N) and emission counts (N, K)."""
    T, M, n = E.shape
    tmask = (np.arange(T)[:, None] < lengths[None, :]).astype(np.float64)  # (T, M)
    xmask = (np.arange(T - 1)[:, None] < (lengths[None, :] - 1)).astype(np.float64)
    onehot = sparse.csr_matrix((tmask.ravel(), (O.ravel(), np.arange(T * M))), shape=(n_symbols, T * M))
    gamma = alpha * beta
    gamma *= tmask[:, :, None]
    # xi summed over time: S[i, j] = sum_t alpha_t(i) b_j(o_t+1) beta_t+1(j) / c_t+1, then xi = A * S
    Q = beta[1:] * E[1:]
    Q *= (xmask / c[1:])[:, :, None]
    S = alpha[:-1].reshape(-1, n).T @ Q.reshape(-1, n)
    counts = np.asarray(onehot @ gamma.reshape(T * M, n)).T  # (N, K)
    return A * S, counts


@njit(cache=True)
def _expect_kernel(O, lengths, E, alpha, beta, c, n_symbols):  # pragma: no cover - compiled
    T, M, n = E.shape
    S = np.zeros((n, 3))  # S[i, d] = S[i, i + d] of _expect_numpy, the only entries A keeps
    counts = np.zeros((n, n_symbols))
    for t in range(T):
        for m in range(M):
            L = lengths[m]
            if t >= L:
                continue
            o = O[t, m]
            for i in range(n):
                counts[i, o] += alpha[t, m, i] * beta[t, m, i]
            if t < L - 1:
                ic = 1.0 / c[t + 1, m]
                for i in range(n):
                    a = alpha[t, m, i] * ic
                    if a == 0.0:
                        continue
                    for d in range(3):
                        j = i + d
                        if j < n:
                            S[i, d] += a * beta[t + 1, m, j] * E[t + 1, m, j]
    return S, counts


def _expect(O, lengths, E, alpha, beta, c, A, n_symbols):
    """Expected counts of the E-step (compiled, banded); the same results as :func:`_expect_numpy`."""
    S, counts = _expect_kernel(O, lengths, E, alpha, beta, c, int(n_symbols))
    n = A.shape[0]
    xi = np.zeros((n, n))
    for d in range(3):
        idx = np.arange(n - d)
        xi[idx, idx + d] = A[idx, idx + d] * S[: n - d, d]
    return xi, counts


def bakis_forward(seqs: Sequence[np.ndarray], startprob, transmat, emissionprob, end_state: bool = False) -> np.ndarray:
    """Log-likelihood of every symbol sequence (M,) under a Bakis HMM (forward algorithm, scaled)."""
    O, lengths = _pad(seqs)
    A = np.asarray(transmat, dtype=np.float64)
    _bands(A)
    _, c, _ = _forward(O, lengths, np.asarray(startprob, float), A, np.asarray(emissionprob, float), end_state)
    return np.log(c).sum(axis=0)


def bakis_baum_welch(seqs: Sequence[np.ndarray], startprob, transmat, emissionprob, n_iter: int = 20,
                     tol: float = 1e-4, floor: float = 1e-3, end_state: bool = False):
    """Baum-Welch for a Bakis HMM on symbol sequences; start probabilities stay as given.

    The M-step is hmmlearn's for ``CategoricalHMM(params="te", transmat_prior=1, emissionprob_prior=1 + floor)``:
    transitions = normalised expected transition counts (zeros stay zero), emissions = (expected counts + floor)
    normalised. Stops after ``n_iter`` iterations or when the log-likelihood per sample gains less than ``tol``.
    Returns ``(transmat, emissionprob, history)``, ``history`` = total log-likelihood before each M-step.
    """
    O, lengths = _pad(seqs)
    pi = np.asarray(startprob, dtype=np.float64)
    A = np.asarray(transmat, dtype=np.float64).copy()
    B = np.asarray(emissionprob, dtype=np.float64).copy()
    K = B.shape[1]
    total = float(lengths.sum())
    history: list[float] = []
    for _ in range(int(n_iter)):
        _bands(A)
        alpha, c, E = _forward(O, lengths, pi, A, B, end_state)
        history.append(float(np.log(c).sum()))
        beta = _backward(c, E, A, alpha)
        xi, counts = _expect(O, lengths, E, alpha, beta, c, A, K)
        r = xi.sum(axis=1)
        A_new = A.copy()
        ok = r > 0
        A_new[ok] = xi[ok] / r[ok, None]
        B = (counts + floor) / (counts + floor).sum(axis=1, keepdims=True)
        A = A_new
        if len(history) > 1 and (history[-1] - history[-2]) / total < tol:
            break
    return A, B, history


def bakis_viterbi(seqs: Sequence[np.ndarray], startprob, transmat, emissionprob,
                  end_state: bool = False) -> tuple[list[np.ndarray], np.ndarray]:
    """Most likely state sequence of every symbol sequence (banded, log space); returns (paths, log-probs)."""
    O, lengths = _pad(seqs)
    with np.errstate(divide="ignore"):
        la0, la1, la2 = (np.log(v) for v in _bands(np.asarray(transmat, dtype=np.float64)))
        lB = np.ascontiguousarray(np.log(np.asarray(emissionprob, dtype=np.float64)).T)  # (K, N)
        lpi = np.log(np.asarray(startprob, dtype=np.float64))
    states, logp = _viterbi_kernel(O, lengths, lpi, la0, la1, la2, lB, bool(end_state))
    if not np.all(np.isfinite(logp)):
        bad = int(np.flatnonzero(~np.isfinite(logp))[0])
        raise LapsimError(f"Bakis HMM: sequence {bad} has no left-right path of non-zero probability "
                          f"({lengths[bad]} samples, {la0.size} states)")
    return [states[: lengths[m], m].copy() for m in range(len(lengths))], logp


def _viterbi_numpy(seqs: Sequence[np.ndarray], startprob, transmat, emissionprob,
                   end_state: bool = False) -> tuple[list[np.ndarray], np.ndarray]:
    """Reference (numpy, one vectorised step per sample) of :func:`bakis_viterbi`."""
    O, lengths = _pad(seqs)
    T, M = O.shape
    with np.errstate(divide="ignore"):
        la0, la1, la2 = (np.log(v) for v in _bands(np.asarray(transmat, dtype=np.float64)))
        lB = np.log(np.asarray(emissionprob, dtype=np.float64)).T  # (K, N)
        lpi = np.log(np.asarray(startprob, dtype=np.float64))
    n = la0.size
    lE = lB[O]  # (T, M, N)
    back = np.zeros((T, M, n), dtype=np.int8)
    final = np.empty((M, n))
    ends: dict[int, list[int]] = {}
    for m, L in enumerate(lengths):
        ends.setdefault(int(L) - 1, []).append(m)
    delta = lpi[None, :] + lE[0]
    cand = np.full((3, M, n), -np.inf)
    for t in range(1, T):
        if t - 1 in ends:
            final[ends[t - 1]] = delta[ends[t - 1]]
        np.add(delta, la0, out=cand[0])
        np.add(delta[:, :-1], la1[:-1], out=cand[1, :, 1:])
        np.add(delta[:, :-2], la2[:-2], out=cand[2, :, 2:])
        k = np.argmax(cand, axis=0)
        back[t] = k
        delta = np.max(cand, axis=0)
        delta += lE[t]
    final[ends[T - 1]] = delta[ends[T - 1]]
    s = np.full(M, n - 1) if end_state else np.argmax(final, axis=1)
    ar = np.arange(M)
    logp = final[ar, s]
    if not np.all(np.isfinite(logp)):
        bad = int(np.flatnonzero(~np.isfinite(logp))[0])
        raise LapsimError(f"Bakis HMM: sequence {bad} has no left-right path of non-zero probability "
                          f"({lengths[bad]} samples, {n} states)")
    states = np.zeros((T, M), dtype=np.int64)
    for t in range(T - 1, -1, -1):
        on = t <= lengths - 1
        states[t] = s
        if t > 0:
            s = np.where(on, s - back[t, ar, s], s)
    return [states[: lengths[m], m].copy() for m in range(M)], logp
