"""GMM/GMR learning of a generalized trajectory with motion primitives from adaptive mean shift.

The pipeline of the paper (000, Fig. 1), as :class:`GMRModel`:

1. **Alignment.** Every demonstration is split at its subtask landmarks (labels) and each subtask is aligned
   to the same subtask of the reference, the demonstration with the longest time span, by multi-dimensional
   DTW (``lapsim.learn.dtw``; on per-dimension standardized signals so that radians and metres weigh alike);
   the aligned pieces are joined back on the reference time base ``t_`` (T = {T_t, T_s}).
2. **PCA** of the spatial components (time kept out) keeping ``variance`` (95 %) of the variance, on the
   standardized signals (Eq. 2-3): x_s = A z, z = (T_s - m) / s.
3. **Initial bandwidth** h0 by the Sheather-Jones plug-in rule (solve-the-equation) on latent-space
   distances (``lapsim.learn.bandwidth.latent_bandwidth``, rule "distance": distances between random pairs
   of latent points). The M aligned demonstrations repeat one curve and neighbouring samples nearly repeat
   each other, so the rule is given N pairs (the samples of one aligned demonstration), not M N.
4. **Primitives**: adaptive mean shift (Eq. 4-7) of the latent spatial data; its modes are the motion
   primitives, their number is K. Baselines sharing everything else: ``primitives="fixed"`` (mean shift with
   the fixed bandwidth h0) and ``"kmeans"`` (k-means with ``n_components`` clusters, by default the K the
   adaptive method finds); ``pca=False`` skips step 2 (the latent space is then the standardized signals).
5. **GMM** on [time, latent] by EM initialised from the clusters (weights, means and covariances of each
   cluster); ``em="sklearn"`` runs scikit-learn's ``GaussianMixture`` (weights_init, means_init,
   precisions_init), the default runs the same EM vectorised (``_FullGMM``, tested equal to it).
6. **Projection back** (Eq. 9): mu_k = [mu_t; m + W mu''_s], Sigma_k = B Sigma''_k B' with
   B = blockdiag(1, W), W = diag(s) A'; the PCA residual covariance of each component (weighted by the EM
   responsibilities) and a small ridge are added to the spatial block so that Sigma_k stays positive definite.
7. **GMR** (Eq. 10-13): for every time t the conditional mean sum_k beta_k(t) [mu_s,k + Sigma_st,k
   Sigma_tt,k^-1 (t - mu_t,k)] and covariance. ``cov="total"`` (default) is the covariance of the Gaussian
   mixture of Eq. 12 (sum_k beta_k (Sigma_hat_k + mu_hat_k mu_hat_k') - mu_hat mu_hat'), which is what
   recovers the demonstrations' variance; ``cov="eq13"`` is the paper's Eq. 13, sum_k beta_k^2 Sigma_hat_k.
   Eq. 11 in the paper prints "+" before Sigma_st Sigma_tt^-1 Sigma_ts; the conditional covariance has "-".

Time is seconds from the first sample of each demonstration. Inputs: a list of (T_k, D) arrays with label
arrays (T_k,) (non-decreasing subtask indices; None: one subtask) and either ``rate`` (Hz) or ``times``;
or a demonstration set (``lapsim.demos.DemoSet``) with ``arm=`` and ``space="joint"`` (the arm's joints) or
``"tip"`` (its tool-tip position, x y z in m).

Bad input is refused with a LapsimError naming the demonstration and field: fewer than two
demonstrations, ragged dimensions, NaN or infinite values (the first bad block is named), labels or times
of the wrong length, decreasing labels or times, a demonstration too short, all signals constant, and a
subtask missing from some demonstration (``missing="drop"`` drops such demonstrations instead and records
them in ``dropped_``). A constant dimension is kept: its standardization scale is set to 1, PCA gives it no
latent axis, and the model reproduces the constant.
"""

from __future__ import annotations

import math
import time as _time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from lapsim.errors import LapsimError
from lapsim.learn import dtw as _dtw
from lapsim.learn._persist import load_model, save_model
from lapsim.learn.bandwidth import latent_bandwidth
from lapsim.learn.meanshift import AdaptiveMeanShift

__all__ = ["GMRModel", "gmr_predict", "demoset_arrays", "align_demonstrations"]

MODEL_KIND = "gmr"
_PRIMITIVES = ("adaptive", "fixed", "kmeans")


# ------------------------------------------------------------------------------------------------
# inputs


def demoset_arrays(ds, arm: str | None = None, space: str = "joint"):
    """A demonstration set as (arrays, labels, times, names, units) for one arm.

    ``space="joint"``: the arm's joint columns (``demo.joints(arm)``), names '{arm}/{joint}' and the set's
    joint units; ``"tip"``: the arm's tool-tip position (x, y, z in m).
    """
    arms = tuple(getattr(ds, "arms", ()))
    if arm is None:
        if len(arms) != 1:
            raise LapsimError(f"demonstration set: it has arms {', '.join(arms) or '(none)'}; pass arm=")
        arm = arms[0]
    if arm not in arms:
        raise LapsimError(f"demonstration set: unknown arm {arm!r} (arms: {', '.join(map(str, arms))})")
    demos = list(getattr(ds, "demos", []))
    arrays, labels, times = [], [], []
    if space == "joint":
        all_names = tuple(getattr(ds, "joint_names", ()))
        all_units = tuple(getattr(ds, "joint_units", ())) or ("",) * len(all_names)
        cols = [i for i, n in enumerate(all_names) if n.split("/", 1)[0] == arm]
        names = [all_names[i] for i in cols]
        units = [all_units[i] if i < len(all_units) else "" for i in cols]
        for d in demos:
            arrays.append(np.asarray(d.joints(arm, all_names or None), dtype=np.float64))
    elif space == "tip":
        a_idx = arms.index(arm)
        names = [f"{arm}/tip_{c}" for c in "xyz"]
        units = ["m", "m", "m"]
        for d in demos:
            arrays.append(np.asarray(d.tip_pos, dtype=np.float64)[:, a_idx, :])
    else:
        raise LapsimError(f"space must be 'joint' or 'tip', got {space!r}")
    for d in demos:
        labels.append(np.asarray(d.label))
        times.append(np.asarray(d.t, dtype=np.float64))
    return arrays, labels, times, names, units


def _first_bad_block(bad: np.ndarray) -> tuple[int, int]:
    rows = np.nonzero(bad.any(axis=1))[0]
    start = int(rows[0])
    end = start
    while end + 1 < bad.shape[0] and bad[end + 1].any():
        end += 1
    return start, end


def _check_inputs(demos, labels, rate, times):
    if not isinstance(demos, (list, tuple)):
        if isinstance(demos, np.ndarray) and demos.ndim == 3:
            demos = list(demos)
        else:
            raise LapsimError("GMR: demonstrations must be a list of (T_k, D) arrays or a demonstration set")
    M = len(demos)
    if M < 2:
        raise LapsimError(f"GMR: need at least 2 demonstrations to generalize, got {M}")
    X = []
    D = None
    for k, x in enumerate(demos):
        try:
            a = np.array(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise LapsimError(f"GMR: demonstration {k} is not a numeric (T, D) array (ragged or non-numeric)") from None
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2:
            raise LapsimError(f"GMR: demonstration {k}: expected shape (T, D), got {a.shape}")
        if a.shape[0] < 2:
            raise LapsimError(f"GMR: demonstration {k} has {a.shape[0]} sample(s); at least 2 are needed")
        if D is None:
            D = a.shape[1]
        elif a.shape[1] != D:
            raise LapsimError(f"GMR: demonstration {k} has {a.shape[1]} dimensions, demonstration 0 has {D}")
        bad = ~np.isfinite(a)
        if bad.any():
            s, e = _first_bad_block(bad)
            cols = sorted(set(np.nonzero(bad[s : e + 1].any(axis=0))[0].tolist()))
            raise LapsimError(
                f"GMR: demonstration {k} has NaN/infinite values in samples {s}..{e} (dimensions {cols}); "
                "interpolate them first (lapsim.preprocess.interpolate_nans)"
            )
        X.append(a)
    L = []
    for k, a in enumerate(X):
        if labels is None:
            lab = np.zeros(a.shape[0], dtype=np.int64)
        else:
            if len(labels) != M:
                raise LapsimError(f"GMR: {len(labels)} label arrays for {M} demonstrations")
            lab = np.asarray(labels[k])
            if lab.shape != (a.shape[0],):
                raise LapsimError(f"GMR: demonstration {k}: labels have shape {lab.shape}, expected ({a.shape[0]},)")
            if not np.issubdtype(lab.dtype, np.integer):
                if not np.all(np.isfinite(lab)) or np.any(lab != np.round(lab)):
                    raise LapsimError(f"GMR: demonstration {k}: labels must be integer subtask indices")
            lab = lab.astype(np.int64)
            if np.any(np.diff(lab) < 0):
                i = int(np.nonzero(np.diff(lab) < 0)[0][0])
                raise LapsimError(f"GMR: demonstration {k}: labels decrease at sample {i + 1} (must be non-decreasing)")
        L.append(lab)
    T = []
    if times is not None:
        if len(times) != M:
            raise LapsimError(f"GMR: {len(times)} time arrays for {M} demonstrations")
        for k, a in enumerate(X):
            t = np.asarray(times[k], dtype=np.float64)
            if t.shape != (a.shape[0],):
                raise LapsimError(f"GMR: demonstration {k}: times have shape {t.shape}, expected ({a.shape[0]},)")
            if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
                raise LapsimError(f"GMR: demonstration {k}: times must be finite and strictly increasing")
            T.append(t - t[0])
    else:
        if rate is None or not (np.isfinite(rate) and rate > 0):
            raise LapsimError(f"GMR: give the sample rate (Hz, > 0) or the time arrays; got rate={rate!r}")
        T = [np.arange(a.shape[0]) / float(rate) for a in X]
    return X, L, T


# ------------------------------------------------------------------------------------------------
# alignment


def align_demonstrations(X: Sequence[np.ndarray], L: Sequence[np.ndarray], T: Sequence[np.ndarray],
                         scale: np.ndarray | None = None, window: int | None = None, reference: int | None = None):
    """Per-subtask DTW of every demonstration to the reference (longest time span); joined back.

    Returns (aligned (M, N, D), reference index, reference time base (N,), reference labels (N,)).
    ``scale`` (D,) divides every dimension before DTW (the warping is computed on standardized signals, the
    aligned values are the original ones).
    """
    M = len(X)
    D = X[0].shape[1]
    s = np.ones(D) if scale is None else np.asarray(scale, dtype=np.float64)
    r = int(np.argmax([t[-1] - t[0] for t in T])) if reference is None else int(reference)
    ref_lab = L[r]
    subtasks = np.unique(ref_lab)
    n = X[r].shape[0]
    out = np.empty((M, n, D))
    for m in range(M):
        if m == r:
            out[m] = X[r]
            continue
        for k in subtasks:
            sr = np.nonzero(ref_lab == k)[0]
            sm = np.nonzero(L[m] == k)[0]
            seg_r = slice(int(sr[0]), int(sr[-1]) + 1)
            seg_m = slice(int(sm[0]), int(sm[-1]) + 1)
            path = _dtw.warping_path(X[r][seg_r] / s, X[m][seg_m] / s, window=window)
            out[m, seg_r] = _dtw.warp_onto(path, X[m][seg_m], seg_r.stop - seg_r.start)
    return out, r, T[r].copy(), ref_lab.copy()


# ------------------------------------------------------------------------------------------------
# regression


def gmr_predict(priors, means, covariances, t, cov: str = "total"):
    """GMR (Eq. 10-13) of the spatial part given time (column 0) for a GMM in the original space.

    priors (K,), means (K, 1+D), covariances (K, 1+D, 1+D), t (T,). Returns mean (T, D), cov (T, D, D).
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    pi = np.asarray(priors, dtype=np.float64)
    mu = np.asarray(means, dtype=np.float64)
    S = np.asarray(covariances, dtype=np.float64)
    mu_t = mu[:, 0]
    mu_s = mu[:, 1:]
    s_tt = S[:, 0, 0]
    s_st = S[:, 1:, 0]  # (K, D)
    s_ss = S[:, 1:, 1:]
    # beta_k(t) in log space (Eq. 12)
    logp = (np.log(np.maximum(pi, 1e-300))[None, :] - 0.5 * np.log(2.0 * math.pi * s_tt)[None, :]
            - 0.5 * (t[:, None] - mu_t[None, :]) ** 2 / s_tt[None, :])
    logp -= logp.max(axis=1, keepdims=True)
    beta = np.exp(logp)
    beta /= beta.sum(axis=1, keepdims=True)
    gain = s_st / s_tt[:, None]  # (K, D)
    mu_hat = mu_s[None, :, :] + gain[None, :, :] * (t[:, None, None] - mu_t[None, :, None])  # (T, K, D)
    cond = s_ss - np.einsum("ki,kj->kij", s_st, s_st) / s_tt[:, None, None]  # (K, D, D), Eq. 11
    mean = np.einsum("tk,tkd->td", beta, mu_hat)
    if cov == "eq13":
        C = np.einsum("tk,kij->tij", beta**2, cond)
    elif cov == "total":
        C = np.einsum("tk,kij->tij", beta, cond) + np.einsum("tk,tki,tkj->tij", beta, mu_hat, mu_hat)
        C -= np.einsum("ti,tj->tij", mean, mean)
        C = 0.5 * (C + np.transpose(C, (0, 2, 1)))
    else:
        raise LapsimError(f"GMR: cov must be 'total' or 'eq13', got {cov!r}")
    return mean, C


# ------------------------------------------------------------------------------------------------
# EM for a full-covariance Gaussian mixture


def _single_thread_blas():
    """BLAS and OpenMP (scikit-learn's k-means) limited to one thread for the fit: on a shared 2-core machine,
    threaded BLAS on (N x 36) @ (36 x K) products was measured 100x slower than one thread, and threaded
    k-means about 10x slower (oversubscription)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(limits=1)


class _FullGMM:
    """EM for a Gaussian mixture with full covariances from a given start (weights, means, covariances).

    The same algorithm as scikit-learn's ``GaussianMixture`` (E-step, M-step with ``reg_covar`` added to the
    diagonal, stop when the mean log-likelihood changes by less than ``tol``), vectorised over components;
    about 3x faster on trajectory-sized data. Tested equal to scikit-learn's result.
    """

    def __init__(self, weights, means, covariances, reg_covar=1e-6, max_iter=100, tol=1e-3):
        self.weights_ = np.asarray(weights, dtype=np.float64).copy()
        self.means_ = np.asarray(means, dtype=np.float64).copy()
        self.covariances_ = np.asarray(covariances, dtype=np.float64).copy()
        self.reg_covar = float(reg_covar)
        self.max_iter = int(max_iter)
        self.tol = float(tol)

    # Both steps are matrix products over the N x p(p+1)/2 table of x x' (computed once per data set): the
    # Mahalanobis terms are x'Px - 2 mu'Px + mu'P mu and the scatter matrices are R (x x') / n_k - mu mu'.
    # The data are centred first (EM is shift-equivariant) to keep these sums well conditioned.
    def _prepare(self, X):
        X = np.asarray(X, dtype=np.float64)
        c = X - self._offset
        p = c.shape[1]
        self._iu = np.triu_indices(p)
        xx = c[:, self._iu[0]] * c[:, self._iu[1]]  # upper triangle of x x' (N, p (p + 1) / 2)
        return c, xx

    def _log_prob(self, c, xx):
        K, p = self.means_.shape
        mu = self.means_ - self._offset
        try:
            Lc = np.linalg.cholesky(self.covariances_)
        except np.linalg.LinAlgError:
            raise LapsimError("GMR: a mixture component collapsed (singular covariance); "
                              "raise reg_covar or use fewer primitives") from None
        Linv = np.linalg.inv(Lc)
        P = np.einsum("kji,kjl->kil", Linv, Linv)  # precisions (L L')^-1 = L^-T L^-1
        logdet = 2.0 * np.sum(np.log(np.diagonal(Lc, axis1=1, axis2=2)), axis=1)
        Pm = np.einsum("kij,kj->ki", P, mu)  # (K, p)
        i, j = self._iu
        Pu = P[:, i, j] * np.where(i == j, 1.0, 2.0)[None, :]  # x'Px from the upper triangle
        lp = xx @ Pu.T  # (N, K): x'Px
        lp -= 2.0 * (c @ Pm.T)
        lp += np.einsum("ki,ki->k", mu, Pm)[None, :]
        np.maximum(lp, 0.0, out=lp)  # Mahalanobis distances (>= 0 up to rounding)
        lp *= -0.5
        lp += (np.log(np.maximum(self.weights_, 1e-300)) - 0.5 * (p * math.log(2.0 * math.pi) + logdet))[None, :]
        return lp  # log(pi_k N(x; mu_k, Sigma_k)), (N, K)

    def _e_step(self, c, xx):
        lp = self._log_prob(c, xx)
        mx = lp.max(axis=1, keepdims=True)
        lp -= mx
        np.exp(lp, out=lp)
        s = lp.sum(axis=1, keepdims=True)
        lp /= s
        return float(np.mean(mx + np.log(s))), lp  # mean log-likelihood, responsibilities (N, K)

    def _m_step(self, c, xx, R):
        K, p = self.means_.shape
        nk = R.sum(axis=0) + 10.0 * np.finfo(float).eps
        self.weights_ = nk / nk.sum()
        mu = (R.T @ c) / nk[:, None]
        i, j = self._iu
        su = (R.T @ xx) / nk[:, None]
        second = np.empty((K, p, p))
        second[:, i, j] = su
        second[:, j, i] = su
        C = second - np.einsum("ki,kj->kij", mu, mu)
        C = 0.5 * (C + np.transpose(C, (0, 2, 1)))
        C[:, np.arange(p), np.arange(p)] += self.reg_covar
        self.means_ = mu + self._offset
        self.covariances_ = C

    def fit(self, X):
        with _single_thread_blas():
            return self._fit(X)

    def _fit(self, X):
        X = np.asarray(X, dtype=np.float64)
        self._offset = X.mean(axis=0)
        c, xx = self._prepare(X)
        prev = -np.inf
        self.converged_ = False
        self.n_iter_ = 0
        ll = prev
        for it in range(1, self.max_iter + 1):
            ll, R = self._e_step(c, xx)
            self._m_step(c, xx, R)
            self.n_iter_ = it
            if abs(ll - prev) < self.tol:
                self.converged_ = True
                break
            prev = ll
        self.lower_bound_ = ll
        return self

    def predict_proba(self, X):
        if not hasattr(self, "_offset"):
            self._offset = np.asarray(X, dtype=np.float64).mean(axis=0)
        return self._e_step(*self._prepare(X))[1]


# ------------------------------------------------------------------------------------------------
# the estimator


class GMRModel:
    """GMM/GMR model of a set of demonstrations with motion primitives from mean shift (see module doc).

    Parameters: ``primitives`` ("adaptive" | "fixed" | "kmeans"), ``n_components`` (K for k-means; None: the
    K found by adaptive mean shift), ``pca`` (True/False), ``variance`` (PCA variance kept), ``bandwidth``
    (h0; None: plug-in rule), ``bandwidth_rule`` ("distance" | "marginal" | "pooled"), ``bandwidth_pairs`` (distance pairs for the
    "distance" rule; None: N, the samples of one aligned demonstration), ``standardize`` (divide every
    dimension by its pooled standard deviation before DTW and PCA), ``dtw_window``, ``min_cluster`` (clusters
    with fewer points, as a fraction of all points, are dissolved into the nearest remaining one before EM),
    ``reg_covar`` (EM ridge, in latent units), ``ridge`` (relative ridge of the projected covariances),
    ``max_iter``/``tol`` (EM), ``em`` ("lapsim": our vectorised EM, the same algorithm as scikit-learn's,
    or "sklearn": ``GaussianMixture`` itself), ``cov`` ("total" | "eq13"), ``missing`` ("error" | "drop"), ``meanshift``
    (extra keyword arguments for AdaptiveMeanShift), ``random_state``.

    Fitted attributes (paper's names): ``priors_`` (K,), ``means_`` (K, 1+D) [t, X_s], ``covariances_``
    (K, 1+D, 1+D) in the original space; ``priors_latent_``, ``means_latent_``, ``covariances_latent_``;
    ``K_``, ``n_modes_`` (mean-shift modes before small clusters are dissolved), ``h0_``, ``bandwidths_``,
    ``A_`` (d, D) PCA components, ``pca_mean_``, ``scale_``, ``explained_variance_ratio_``, ``t_``
    (reference time base), ``ref_labels_``, ``reference_index_``, ``aligned_`` (M, N, D), ``labels_``
    (primitive of every aligned sample), ``dim_names_``, ``dim_units_``, ``timings_`` (s per stage),
    ``dropped_``.
    """

    model_kind = MODEL_KIND

    def __init__(self, primitives: str = "adaptive", n_components: int | None = None, pca: bool = True,
                 variance: float = 0.95, bandwidth: float | None = None, bandwidth_rule: str = "distance",
                 bandwidth_pairs: int | None = None, standardize: bool = True, dtw_window: int | None = None, min_cluster: float = 0.005,
                 reg_covar: float = 1e-6, ridge: float = 1e-9, max_iter: int = 100, tol: float = 1e-3,
                 cov: str = "total", em: str = "lapsim", missing: str = "error", meanshift: dict | None = None, random_state: int = 0):
        self.primitives = primitives
        self.n_components = n_components
        self.pca = pca
        self.variance = variance
        self.bandwidth = bandwidth
        self.bandwidth_rule = bandwidth_rule
        self.bandwidth_pairs = bandwidth_pairs
        self.standardize = standardize
        self.dtw_window = dtw_window
        self.min_cluster = min_cluster
        self.reg_covar = reg_covar
        self.ridge = ridge
        self.max_iter = max_iter
        self.tol = tol
        self.cov = cov
        self.em = em
        self.missing = missing
        self.meanshift = meanshift
        self.random_state = random_state

    # -- parameters ------------------------------------------------------------------------------------
    def get_params(self, deep: bool = True) -> dict[str, Any]:
        keys = ("primitives", "n_components", "pca", "variance", "bandwidth", "bandwidth_rule", "bandwidth_pairs",
                "standardize",
                "dtw_window", "min_cluster", "reg_covar", "ridge", "max_iter", "tol", "cov", "em", "missing",
                "meanshift", "random_state")
        return {k: getattr(self, k) for k in keys}

    def set_params(self, **params) -> "GMRModel":
        for k, v in params.items():
            if k not in self.get_params():
                raise LapsimError(f"GMR: unknown parameter {k!r}")
            setattr(self, k, v)
        return self

    def _validate_params(self):
        if self.primitives not in _PRIMITIVES:
            raise LapsimError(f"GMR: primitives must be one of {', '.join(_PRIMITIVES)}, got {self.primitives!r}")
        if not (0.0 < float(self.variance) <= 1.0):
            raise LapsimError(f"GMR: variance must be in (0, 1], got {self.variance!r}")
        if self.n_components is not None and (int(self.n_components) != self.n_components or self.n_components < 1):
            raise LapsimError(f"GMR: n_components must be a positive integer, got {self.n_components!r}")
        if self.missing not in ("error", "drop"):
            raise LapsimError(f"GMR: missing must be 'error' or 'drop', got {self.missing!r}")
        if self.em not in ("lapsim", "sklearn"):
            raise LapsimError(f"GMR: em must be 'lapsim' or 'sklearn', got {self.em!r}")
        if self.cov not in ("total", "eq13"):
            raise LapsimError(f"GMR: cov must be 'total' or 'eq13', got {self.cov!r}")
        if self.bandwidth is not None and not (np.isfinite(self.bandwidth) and self.bandwidth > 0):
            raise LapsimError(f"GMR: bandwidth must be a positive number, got {self.bandwidth!r}")

    # -- fitting ---------------------------------------------------------------------------------------
    def fit(self, demos, labels=None, rate: float | None = None, times=None, *, arm: str | None = None,
            space: str = "joint", names: Sequence[str] | None = None, units: Sequence[str] | None = None):
        """Fit on arrays (list of (T_k, D), labels, rate or times) or on a demonstration set (arm=, space=)."""
        with _single_thread_blas():
            return self._fit(demos, labels, rate, times, arm=arm, space=space, names=names, units=units)

    def _fit(self, demos, labels, rate, times, *, arm, space, names, units):
        self._validate_params()
        timings: dict[str, float] = {}
        t0 = _time.perf_counter()
        if hasattr(demos, "demos") and hasattr(demos, "rate"):
            arrays, labels, times, ds_names, ds_units = demoset_arrays(demos, arm=arm, space=space)
            names = ds_names if names is None else names
            units = ds_units if units is None else units
            demos = arrays
        X, L, T = _check_inputs(demos, labels, rate, times)
        D = X[0].shape[1]
        self.dim_names_ = [str(n) for n in names] if names is not None else [f"x{d}" for d in range(D)]
        if len(self.dim_names_) != D:
            raise LapsimError(f"GMR: {len(self.dim_names_)} dimension names for {D} dimensions")
        self.dim_units_ = [str(u) for u in units] if units is not None else [""] * D
        if len(self.dim_units_) != D:
            raise LapsimError(f"GMR: {len(self.dim_units_)} dimension units for {D} dimensions")

        # subtasks: every demonstration must have the same set of subtasks
        sets = [tuple(np.unique(lab).tolist()) for lab in L]
        full = sorted(set().union(*map(set, sets)))
        missing = [k for k, s in enumerate(sets) if list(s) != full]
        self.dropped_ = []
        if missing:
            if self.missing == "error":
                k = missing[0]
                absent = sorted(set(full) - set(sets[k]))
                raise LapsimError(
                    f"GMR: demonstration {k} has no sample of subtask(s) {absent} that other demonstrations have; "
                    "fix its labels or fit with missing='drop'"
                )
            keep = [k for k in range(len(X)) if k not in missing]
            if len(keep) < 2:
                raise LapsimError("GMR: fewer than 2 demonstrations have every subtask; nothing to generalize")
            self.dropped_ = missing
            X = [X[k] for k in keep]
            L = [L[k] for k in keep]
            T = [T[k] for k in keep]

        allx = np.concatenate(X, axis=0)
        sd = allx.std(axis=0)
        span = np.abs(allx).max(axis=0)
        constant = sd <= 1e-12 * np.maximum(span, 1.0)
        if np.all(constant):
            raise LapsimError("GMR: every dimension is constant over all demonstrations; there is no motion to model")
        scale = np.where(constant, 1.0, sd) if self.standardize else np.ones(D)
        timings["validate"] = _time.perf_counter() - t0

        # 1. alignment
        t1 = _time.perf_counter()
        aligned, r, t_ref, ref_lab = align_demonstrations(X, L, T, scale=scale, window=self.dtw_window)
        timings["dtw"] = _time.perf_counter() - t1
        M, N, _ = aligned.shape
        Ts = aligned.reshape(M * N, D)
        tt = np.tile(t_ref, M)

        # 2. PCA (on standardized signals)
        t2 = _time.perf_counter()
        m = Ts.mean(axis=0)
        Z = (Ts - m) / scale
        if self.pca:
            from sklearn.decomposition import PCA

            p = PCA(n_components=float(self.variance) if self.variance < 1.0 else None, svd_solver="full")
            p.fit(Z)
            A = p.components_.copy()
            evr = p.explained_variance_ratio_.copy()
            keep = evr > 1e-12
            A, evr = A[keep], evr[keep]
        else:
            idx = np.nonzero(~constant)[0]
            A = np.zeros((idx.size, D))
            A[np.arange(idx.size), idx] = 1.0
            var = Z.var(axis=0)
            evr = var[idx] / var.sum()
        x_s = Z @ A.T
        timings["pca"] = _time.perf_counter() - t2

        # 3. bandwidth
        t3 = _time.perf_counter()
        if self.bandwidth is not None:
            h0 = float(self.bandwidth)
        else:
            # the M aligned demonstrations repeat one curve: draw as many distance pairs as one demonstration
            # has samples (N), not M N (the plug-in rule assumes independent observations)
            n_pairs = int(self.bandwidth_pairs) if self.bandwidth_pairs is not None else N
            h0 = latent_bandwidth(x_s, rule=self.bandwidth_rule, n_pairs=n_pairs, random_state=self.random_state)
        timings["bandwidth"] = _time.perf_counter() - t3

        # 4. primitives
        t4 = _time.perf_counter()
        labels_pts, n_modes, bws = self._primitives(x_s, h0)
        labels_pts = self._dissolve_small(x_s, labels_pts)
        timings["primitives"] = _time.perf_counter() - t4

        # 5. GMM by EM on [t, x_s]
        t5 = _time.perf_counter()
        data = np.column_stack([tt, x_s])
        gm = self._em(data, labels_pts)
        timings["gmm"] = _time.perf_counter() - t5

        # 6. back to the original space (Eq. 9)
        t6 = _time.perf_counter()
        resp = gm.predict_proba(data)
        W = scale[:, None] * A.T  # (D, d)
        d = A.shape[0]
        B = np.zeros((1 + D, 1 + d))
        B[0, 0] = 1.0
        B[1:, 1:] = W
        mu_lat = gm.means_
        S_lat = gm.covariances_
        means = np.empty((mu_lat.shape[0], 1 + D))
        means[:, 0] = mu_lat[:, 0]
        means[:, 1:] = m + mu_lat[:, 1:] @ W.T
        covs = np.einsum("ij,kjl,ml->kim", B, S_lat, B)
        resid = Ts - (m + x_s @ W.T)  # PCA reconstruction error, original units
        nk = resp.sum(axis=0)
        ee = (resid[:, :, None] * resid[:, None, :]).reshape(resid.shape[0], -1)
        R = (resp.T @ ee).reshape(-1, D, D) / np.maximum(nk, 1e-300)[:, None, None]
        var_d = Ts.var(axis=0)
        ridge_d = float(self.ridge) * np.where(var_d > 0, var_d, 1.0)
        covs[:, 1:, 1:] += R + np.diag(ridge_d)[None, :, :]
        covs = 0.5 * (covs + np.transpose(covs, (0, 2, 1)))
        timings["project"] = _time.perf_counter() - t6

        self.priors_ = gm.weights_.copy()
        self.means_ = means
        self.covariances_ = covs
        self.priors_latent_ = gm.weights_.copy()
        self.means_latent_ = mu_lat.copy()
        self.covariances_latent_ = S_lat.copy()
        self.K_ = int(self.priors_.size)
        self.n_modes_ = int(n_modes)
        self.h0_ = h0
        self.bandwidths_ = bws
        self.A_ = A
        self.pca_mean_ = m
        self.scale_ = scale
        self.explained_variance_ratio_ = evr
        self.t_ = t_ref
        self.ref_labels_ = ref_lab
        self.reference_index_ = int(r)
        self.aligned_ = aligned
        self.labels_ = labels_pts
        self.converged_ = bool(gm.converged_)
        self.n_iter_ = int(gm.n_iter_)
        self.n_features_in_ = D
        timings["total"] = _time.perf_counter() - t0
        self.timings_ = timings
        return self

    def _primitives(self, x_s: np.ndarray, h0: float):
        ms_kw = dict(self.meanshift or {})
        ms_kw.setdefault("random_state", self.random_state)
        if self.primitives in ("adaptive", "fixed") or self.n_components is None:
            ms = AdaptiveMeanShift(bandwidth=h0, adaptive=(self.primitives != "fixed"), **ms_kw).fit(x_s)
            labels, n_modes, bws = ms.labels_, ms.n_clusters_, ms.bandwidths_
        if self.primitives == "kmeans":
            from sklearn.cluster import KMeans

            if self.n_components is None:
                # the K the adaptive method finds (after small clusters are dissolved)
                K = int(np.unique(self._dissolve_small(x_s, labels)).size)
            else:
                K = int(self.n_components)
            if K > x_s.shape[0]:
                raise LapsimError(f"GMR: n_components={K} exceeds the {x_s.shape[0]} aligned samples")
            km = KMeans(n_clusters=K, n_init=4, random_state=self.random_state).fit(x_s)
            labels, n_modes = km.labels_, K
            bws = np.full(x_s.shape[0], h0)
        return np.asarray(labels, dtype=np.int64), n_modes, bws

    def _dissolve_small(self, x_s: np.ndarray, labels: np.ndarray) -> np.ndarray:
        n, d = x_s.shape
        min_size = max(d + 2, int(math.ceil(float(self.min_cluster) * n)))
        labels = np.asarray(labels, dtype=np.int64).copy()
        ids, counts = np.unique(labels, return_counts=True)
        big = ids[counts >= min_size]
        if big.size == 0:
            big = ids[[int(np.argmax(counts))]]
        small = np.isin(labels, big, invert=True)
        if small.any():
            cent = np.array([x_s[labels == k].mean(axis=0) for k in big])
            dist = ((x_s[small][:, None, :] - cent[None, :, :]) ** 2).sum(axis=2)
            labels[small] = big[np.argmin(dist, axis=1)]
        # renumber 0..K-1 in order of first time of appearance
        _, inv = np.unique(labels, return_inverse=True)
        return inv.astype(np.int64)

    def _em(self, data: np.ndarray, labels: np.ndarray):
        K = int(labels.max()) + 1
        n, p = data.shape
        weights = np.bincount(labels, minlength=K) / n
        means = np.array([data[labels == k].mean(axis=0) for k in range(K)])
        covs = np.empty((K, p, p))
        for k in range(K):
            c = np.cov(data[labels == k].T).reshape(p, p) + self.reg_covar * np.eye(p)
            # keep the initial covariance well conditioned: floor each variance at 1e-6 of the overall one
            covs[k] = c + np.diag(1e-6 * data.var(axis=0))
        order = np.argsort(means[:, 0], kind="stable")  # components in time order
        if self.em == "sklearn":
            from sklearn.mixture import GaussianMixture

            gm = GaussianMixture(n_components=K, covariance_type="full", weights_init=weights[order],
                                 means_init=means[order], precisions_init=np.linalg.inv(covs[order]),
                                 reg_covar=self.reg_covar, max_iter=self.max_iter, tol=self.tol,
                                 random_state=self.random_state)
        else:
            gm = _FullGMM(weights[order], means[order], covs[order],
                          reg_covar=self.reg_covar, max_iter=self.max_iter, tol=self.tol)
        try:
            gm.fit(data)
        except ValueError as exc:
            raise LapsimError(f"GMR: EM failed ({exc}); try a larger reg_covar or fewer primitives") from None
        return gm

    # -- prediction ------------------------------------------------------------------------------------
    def _check_fitted(self):
        if not hasattr(self, "priors_"):
            raise LapsimError("GMR: the model is not fitted (call fit or GMRModel.load)")

    def predict(self, t=None):
        """Generalized trajectory: GMR mean (T, D) and covariance (T, D, D) at times ``t`` (default ``t_``)."""
        self._check_fitted()
        tq = self.t_ if t is None else np.asarray(t, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(tq)):
            raise LapsimError("GMR: query times contain NaN or infinite values")
        return gmr_predict(self.priors_, self.means_, self.covariances_, tq, cov=self.cov)

    def trajectory(self):
        """(t, mean, cov) on the reference time base."""
        mean, cov = self.predict()
        return self.t_.copy(), mean, cov

    def report(self) -> dict[str, Any]:
        """Plain-JSON summary: K, h0, bandwidth range, latent dimension, timings."""
        self._check_fitted()
        return {
            "primitives": self.primitives, "pca": bool(self.pca), "K": self.K_, "n_modes": self.n_modes_,
            "h0": self.h0_, "bandwidth_min": float(np.min(self.bandwidths_)),
            "bandwidth_max": float(np.max(self.bandwidths_)), "latent_dim": int(self.A_.shape[0]),
            "explained_variance": float(np.sum(self.explained_variance_ratio_)),
            "n_demos": int(self.aligned_.shape[0]) if hasattr(self, "aligned_") else None,
            "reference_index": self.reference_index_, "dropped": list(self.dropped_),
            "em_converged": self.converged_, "timings_s": dict(self.timings_),
        }

    # -- persistence -----------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the fitted model as plain data (npz + JSON header, no pickle)."""
        self._check_fitted()
        arrays = {
            "priors": self.priors_, "means": self.means_, "covariances": self.covariances_,
            "priors_latent": self.priors_latent_, "means_latent": self.means_latent_,
            "covariances_latent": self.covariances_latent_, "A": self.A_, "pca_mean": self.pca_mean_,
            "scale": self.scale_, "explained_variance_ratio": self.explained_variance_ratio_, "t": self.t_,
            "ref_labels": self.ref_labels_, "bandwidths": self.bandwidths_,
        }
        params = self.get_params()
        meta = {
            "params": params, "K": self.K_, "n_modes": self.n_modes_, "h0": self.h0_,
            "reference_index": self.reference_index_, "dim_names": self.dim_names_, "dim_units": self.dim_units_,
            "dropped": [int(k) for k in self.dropped_], "converged": self.converged_, "n_iter": self.n_iter_,
            "timings": self.timings_, "n_features_in": self.n_features_in_,
        }
        return save_model(path, MODEL_KIND, arrays, meta)

    @classmethod
    def load(cls, path: str | Path) -> "GMRModel":
        """Read a model written by :meth:`save` (predict works; ``aligned_`` and ``labels_`` are not stored)."""
        arrays, meta, _ = load_model(path, kind=MODEL_KIND)
        need = ("priors", "means", "covariances", "A", "pca_mean", "scale", "t", "ref_labels")
        for k in need:
            if k not in arrays:
                raise LapsimError(f"{path}: field {k!r} missing from the GMR model")
        params = dict(meta.get("params", {}))
        model = cls(**{k: v for k, v in params.items() if k in cls().get_params()})
        K = int(meta.get("K", arrays["priors"].size))
        D = int(meta.get("n_features_in", arrays["means"].shape[1] - 1))
        if arrays["priors"].shape != (K,) or arrays["means"].shape != (K, 1 + D) or \
                arrays["covariances"].shape != (K, 1 + D, 1 + D):
            raise LapsimError(f"{path}: fields 'priors'/'means'/'covariances' have inconsistent shapes")
        model.priors_ = arrays["priors"]
        model.means_ = arrays["means"]
        model.covariances_ = arrays["covariances"]
        model.priors_latent_ = arrays.get("priors_latent")
        model.means_latent_ = arrays.get("means_latent")
        model.covariances_latent_ = arrays.get("covariances_latent")
        model.A_ = arrays["A"]
        model.pca_mean_ = arrays["pca_mean"]
        model.scale_ = arrays["scale"]
        model.explained_variance_ratio_ = arrays.get("explained_variance_ratio")
        model.t_ = arrays["t"]
        model.ref_labels_ = arrays["ref_labels"]
        model.bandwidths_ = arrays.get("bandwidths")
        model.K_ = K
        model.n_modes_ = int(meta.get("n_modes", K))
        model.h0_ = float(meta.get("h0", float("nan")))
        model.reference_index_ = int(meta.get("reference_index", 0))
        model.dim_names_ = list(meta.get("dim_names", [f"x{d}" for d in range(D)]))
        model.dim_units_ = list(meta.get("dim_units", [""] * D))
        model.dropped_ = list(meta.get("dropped", []))
        model.converged_ = bool(meta.get("converged", True))
        model.n_iter_ = int(meta.get("n_iter", 0))
        model.timings_ = dict(meta.get("timings", {}))
        model.n_features_in_ = D
        return model
