"""The k-d tree / sparse-matrix mean shift against a plain O(N^2) loop over every point (Eq. 4, 5, 7 with the
kernel cut at ``cutoff`` bandwidths), iterated to convergence: same bandwidths, same modes, same iterations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lapsim.learn.meanshift import AdaptiveMeanShift


def _data(seed=7):
    # clusters of very different spread, so that the adaptive bandwidths fall into several bands
    rng = np.random.default_rng(seed)
    parts = [rng.normal((0, 0, 0), 0.15, size=(120, 3)), rng.normal((2, 0, 1), 0.5, size=(90, 3)),
             rng.normal((0, 3, -1), 1.1, size=(70, 3)), rng.uniform(-3, 5, size=(20, 3))]
    X = np.concatenate(parts)
    w = rng.uniform(0.5, 2.0, size=X.shape[0])
    return X, w


def _brute(X, w, h0, cutoff, tol, max_iter, adaptive):
    n, D = X.shape
    d2 = ((X[:, None, :] - X[None, :, :]) ** 2).sum(axis=2)
    if adaptive:
        k = np.where(d2 <= (max(cutoff, 3.0) * h0) ** 2, np.exp(-0.5 * d2 / h0**2), 0.0)
        f = (k * w[None, :]).sum(axis=1) / (w.sum() * h0**D * (2 * math.pi) ** (D / 2))
        h = h0 * np.sqrt(math.exp(np.mean(np.log(f))) / f)
    else:
        h = np.full(n, h0)
    modes = X.copy()
    iters = np.zeros(n, dtype=int)
    for s in range(n):
        y = X[s].copy()
        for it in range(1, max_iter + 1):
            u = ((y - X) ** 2).sum(axis=1) / h**2
            kv = np.where(u <= cutoff**2, np.exp(-0.5 * u), 0.0) * w / h ** (D + 2)
            new = (kv[:, None] * X).sum(axis=0) / kv.sum()
            step = np.linalg.norm(new - y)
            y = new
            iters[s] = it
            if step <= tol * h0:
                break
        modes[s] = y
    return h, modes, iters


@pytest.mark.parametrize("adaptive", [True, False])
def test_tree_mean_shift_equals_brute_force(adaptive):
    X, w = _data()
    h0, cutoff, tol = 0.4, 3.0, 1e-7
    ms = AdaptiveMeanShift(bandwidth=h0, adaptive=adaptive, cutoff=cutoff, tol=tol, max_iter=500, seeding="all",
                           ref_max=None, capture=None).fit(X, sample_weight=w)
    h, modes, iters = _brute(X, w, h0, cutoff, tol, 500, adaptive)
    if adaptive:
        # the bandwidths span several bands of the neighbour search (ratio 1.5 each)
        assert h.max() / h.min() > 1.5**3
    np.testing.assert_allclose(ms.bandwidths_, h, rtol=1e-12)
    np.testing.assert_allclose(ms.seed_modes_, modes, rtol=0, atol=1e-10)
    assert ms.n_iter_ == iters.max()


def test_grid_cells_equal_numpy_unique_rows():
    from lapsim.learn.meanshift import _unique_rows

    rng = np.random.default_rng(3)
    for trial in range(40):
        n, D = int(rng.integers(1, 500)), int(rng.integers(1, 7))
        cells = rng.integers(-int(rng.integers(1, 20)), int(rng.integers(1, 20)), size=(n, D))
        rows, counts = _unique_rows(cells)
        want_rows, want_counts = np.unique(cells, axis=0, return_counts=True)
        np.testing.assert_array_equal(rows, want_rows)
        np.testing.assert_array_equal(counts, want_counts)
        assert counts.sum() == n
