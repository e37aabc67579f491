"""How :class:`lapsim.learn.gmr.GMRModel` chooses its number of components K (``select_k``; docs/learn/defaults.md).

- ``"bic"``: the Bayesian information criterion of k-means-started EM on [t, latent];
- ``"heldout"``: the held-out demonstrations' log-likelihood of [t, latent];
- ``"cv"``: the held-out mean squared error of the GMR mean at the held-out samples' aligned times, with the
  one-standard-error rule;
- ``"dtw"``: the held-out demonstrations' mean DTW-RMSE against the GMR mean of the other folds, in the
  original units and on the original (unaligned) samples, both taken every s-th sample as the search's
  rows: the score the generalized trajectory is judged by; the K of the lowest mean (no one-standard-error
  rule: the score is what the user asks to be low, and a smaller K that is "as good" smooths corners off).

The held-out rules hold whole demonstrations out: F = min(3, M) folds, demonstration j in fold j mod F.
"""

from __future__ import annotations

import math

import numpy as np

from lapsim.errors import LapsimError

__all__ = ["select_bic", "select_heldout", "SELECT_EM_ITER"]

# EM iterations of every fold fit of the held-out rules: they rank K, the chosen K is then refitted to
# convergence. From its k-means start EM moves the GMR mean little: 10 iterations chose the K of EM to
# convergence on every arm of the shipped sets and on LASA WShape/Zshape; 5 did too except on the running
# suture's psm2, where the scores of K = 42-100 lie within 2 % and 5 iterations took K = 42 (0.350 of the
# naive mean in-sample, against 0.233 at K = 100)
SELECT_EM_ITER = 10


def select_heldout(model, data: np.ndarray, h0: float, M: int, context: dict | None = None):
    """K by held-out demonstrations: the M aligned demonstrations (rows demonstration-major) in F = min(3, M)
    folds, every sample kept when the set is small, else every s-th sample (s = ceil(M N / 12000)) for the
    search; for every K of a geometric grid 2..k_max, k-means-started EM (tolerance at least 1e-2) on the
    other folds, scored on the held-out demonstrations (module docstring). ``context`` (for ``"dtw"``): the
    original demonstrations ``X`` (list of (T_k, D)), the reference time base ``t``, and the back-projection
    ``mean`` (D,), ``A`` (d, D), ``scale`` (D,) with x = mean + (latent @ A) * scale. The chosen K is refitted
    on every sample. Returns (labels, K, bandwidths, fitted mixture), or None where no K of the grid can be
    fitted (a set too small: K then comes from the primitives, as without select_k)."""
    from lapsim.learn.gmr import _FullGMM, gmr_predict
    from lapsim.learn.metrics import mean_dtw_rmse

    n, p = data.shape
    demo, pos = model._rows  # rows demonstration-major (_dtw.sample_rows)
    stride = max(1, int(math.ceil(n / 12000.0)))
    keep = (pos % stride) == 0
    sub, sub_demo = data[keep], demo[keep]
    F = min(3, M)
    rule = model.select_k
    if rule == "dtw" and context is None:
        raise LapsimError("GMR: select_k='dtw' needs the original demonstrations")
    scores: dict[int, tuple[float, float]] = {}
    forced = getattr(model, "_forced_k", None)  # reference="auto": K already chosen on this reference
    if forced is not None:
        lab, gm = model._kmeans_em(data, int(forced))
        return lab, int(forced), np.full(n, h0), gm
    for K in model._k_grid(int(np.sum((sub_demo % F) != 0)), p):
        vals = []
        for f in range(F):
            test = (sub_demo % F) == f
            try:
                _, gm = model._kmeans_em(sub[~test], int(K), tol=max(float(model.tol), 1e-2),
                                         max_iter=SELECT_EM_ITER)
            except LapsimError:
                vals = []
                break
            if rule == "heldout":
                vals.append(-gm._e_step(*gm._prepare(sub[test]))[0] if isinstance(gm, _FullGMM)
                            else -float(gm.score(sub[test])))
            elif rule == "cv":
                mu, _ = gmr_predict(gm.weights_, gm.means_, gm.covariances_, sub[test, 0], cov="eq13")
                vals.append(float(np.mean((mu - sub[test, 1:]) ** 2)))
            else:
                mu, _ = gmr_predict(gm.weights_, gm.means_, gm.covariances_, context["t"][::stride], cov="eq13")
                traj = context["mean"] + (mu @ context["A"]) * context["scale"]
                held = [context["X"][j][::stride] for j in range(M) if j % F == f]
                vals.append(mean_dtw_rmse(traj, held))
        if not vals:
            break
        scores[int(K)] = (float(np.mean(vals)), float(np.std(vals, ddof=1)) / math.sqrt(F) if F > 1 else 0.0)
    if not scores:
        return None
    k_best = min(scores, key=lambda k: scores[k][0])
    if rule == "cv":
        bound = scores[k_best][0] + scores[k_best][1]
        K = min(k for k in scores if scores[k][0] <= bound)
    else:
        K = k_best
    model.k_scores_ = {k: v[0] for k, v in scores.items()}
    if getattr(model, "_select_only", False):  # reference="auto" compares the scores before the final fit
        return None, K, None, None
    lab, gm = model._kmeans_em(data, K)
    return lab, K, np.full(n, h0), gm


def select_bic(model, data: np.ndarray, h0: float, M: int):
    """K by BIC over a geometric grid 2..k_max (8 values): k-means-started EM on [t, latent], BIC =
    -2 log L + (free parameters) log n with n every sample. Returns (labels, K, bandwidths, fitted mixture),
    or None where no K of the grid can be fitted."""
    n, p = data.shape
    best = None
    for K in np.unique(np.round(np.geomspace(2, int(model.k_max), 8)).astype(int)):
        if K * (p + 1) > n:
            break
        try:
            lab, gm = model._kmeans_em(data, int(K))
        except LapsimError:
            continue
        n_par = K * (p + p * (p + 1) / 2) + K - 1
        bic = -2.0 * n * float(gm.lower_bound_) + n_par * math.log(n)
        if best is None or bic < best[0]:
            best = (bic, lab, int(K), gm)
    if best is None:
        return None
    _, lab, K, gm = best
    return lab, K, np.full(n, h0), gm
