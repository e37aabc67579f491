"""Task-parameterized GMM/GMR (Calinon 2016, "A tutorial on task-parameterized movement learning and
retrieval", Intelligent Service Robotics 9(1)): :class:`TPGMMModel` learns a motion in the frames of the
objects it acts on and reproduces it for frames never demonstrated. Formulation, parameters and the replay's
use of it: ``docs/learn/tpgmm.md``.

Frames: every demonstration m has P frames, each an (A, b) pair -- A (D, D) a rotation (or any invertible
linear map) and b (D,) its origin, constant over the demonstration or given per sample ((T_m, D, D) and
(T_m, D)). The data are seen from every frame, X^(p) = A^-1 (x - b); the mixture has one mean and covariance
per component and frame, and the responsibilities come from the product over frames of the Gaussians.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from lapsim.errors import LapsimError
from lapsim.learn.base import Estimator, integer, options, real
from lapsim.learn.sequences import check_sequences

__all__ = ["TPGMMModel", "gaussian_product", "project", "tpgmm_em", "initial_parameters", "frames_from_poses",
           "time_gmr"]

MODEL_KIND = "tpgmm"
_NAME = "TPGMMModel"
_MAX_COND = 1e12  # a frame's A with a larger condition number is refused as not invertible


# ------------------------------------------------------------------------------------------------ frames
def frames_from_poses(origins, quaternions) -> tuple[np.ndarray, np.ndarray]:
    """Frames (A, b) of P poses: ``origins`` (P, 3) or (P, T, 3), ``quaternions`` (P, 4) or (P, T, 4), wxyz.
    A is the rotation matrix of each quaternion (:func:`lapsim.geometry.to_matrix`)."""
    from lapsim.geometry import to_matrix

    return to_matrix(np.asarray(quaternions, dtype=np.float64)), np.asarray(origins, dtype=np.float64)


def _check_frames(frames, T: int, D: int, what: str, names: Sequence[str] | None = None,
                  n_frames: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One demonstration's (A, b) frames as per-sample arrays A (T, P, D, D), b (T, P, D). A LapsimError names
    ``what`` (the demonstration), the frame and the problem."""
    if not isinstance(frames, (tuple, list)) or len(frames) != 2:
        raise LapsimError(f"{_NAME}: {what}: frames must be a pair (A, b) with A[p] (D, D) or (T, D, D) and b[p] "
                          f"(D,) or (T, D) for every frame p")
    A_in, b_in = frames
    try:
        A_list, b_list = list(A_in), list(b_in)
    except TypeError:
        raise LapsimError(f"{_NAME}: {what}: frames A and b must be sequences over the frames") from None
    P = len(A_list)
    if P == 0:
        raise LapsimError(f"{_NAME}: {what}: no frame given")
    if len(b_list) != P:
        raise LapsimError(f"{_NAME}: {what}: {P} frame matrices A but {len(b_list)} origins b")
    if n_frames is not None and P != n_frames:
        raise LapsimError(f"{_NAME}: {what}: {P} frame(s) given, expected {n_frames}")
    A_out = np.empty((T, P, D, D))
    b_out = np.empty((T, P, D))
    for p in range(P):
        fname = f"frame {p}" + (f" ({names[p]!r})" if names is not None and p < len(names) else "")
        try:
            A = np.asarray(A_list[p], dtype=np.float64)
            b = np.asarray(b_list[p], dtype=np.float64)
        except (TypeError, ValueError):
            raise LapsimError(f"{_NAME}: {what}, {fname}: A and b must be numeric arrays") from None
        if A.shape not in ((D, D), (T, D, D)):
            raise LapsimError(f"{_NAME}: {what}, {fname}: A has shape {A.shape}, expected ({D}, {D}) or "
                              f"({T}, {D}, {D})")
        if b.shape not in ((D,), (T, D)):
            raise LapsimError(f"{_NAME}: {what}, {fname}: b has shape {b.shape}, expected ({D},) or ({T}, {D})")
        for name, arr in (("A", A), ("b", b)):
            if not np.all(np.isfinite(arr)):
                where = ""
                if arr.ndim == (3 if name == "A" else 2):
                    bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
                    where = f" at sample {int(np.argmax(bad))}"
                raise LapsimError(f"{_NAME}: {what}, {fname}: {name} holds NaN or infinite values{where}")
        cond = np.linalg.cond(A.reshape(-1, D, D))
        bad = ~(cond < _MAX_COND)
        if bad.any():
            i = int(np.argmax(bad))
            where = f" at sample {i}" if A.ndim == 3 else ""
            raise LapsimError(f"{_NAME}: {what}, {fname}: A is not invertible{where} (condition number "
                              f"{float(cond[i]):.3g})")
        A_out[:, p] = A
        b_out[:, p] = b
    return A_out, b_out


def project(x, A, b) -> np.ndarray:
    """The points x (N, D) seen from P frames: X^(p)_n = A_{n,p}^-1 (x_n - b_{n,p}); A (N, P, D, D) or
    (P, D, D), b (N, P, D) or (P, D). Returns (P, N, D)."""
    x = np.asarray(x, dtype=np.float64)
    A = np.asarray(A, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if A.ndim == 3:
        A = np.broadcast_to(A, (x.shape[0],) + A.shape)
        b = np.broadcast_to(b, (x.shape[0],) + b.shape)
    d = x[:, None, :] - b  # (N, P, D)
    local = np.linalg.solve(A, d[..., None])[..., 0]
    return np.transpose(local, (1, 0, 2))


def gaussian_product(means, covariances) -> tuple[np.ndarray, np.ndarray]:
    """Product of P Gaussians (up to its normalisation): means (..., P, d), covariances (..., P, d, d) ->
    mean (..., d), covariance (..., d, d); Sigma = (sum_p Sigma_p^-1)^-1, mu = Sigma sum_p Sigma_p^-1 mu_p."""
    mu = np.asarray(means, dtype=np.float64)
    S = np.asarray(covariances, dtype=np.float64)
    prec = np.linalg.inv(S)
    lam = prec.sum(axis=-3)
    cov = np.linalg.inv(lam)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    eta = np.einsum("...pij,...pj->...i", prec, mu)
    return np.einsum("...ij,...j->...i", cov, eta), cov


def time_gmr(priors, means, covariances, t, cov: str = "total") -> tuple[np.ndarray, np.ndarray]:
    """GMR of dimensions 1: given dimension 0 (time) for mixtures that may change with the query: priors (K,),
    means (T, K, d) or (K, d), covariances (T, K, d, d) or (K, d, d), t (T,). Returns mean (T, d-1) and
    covariance (T, d-1, d-1) ("total": the mixture's covariance; "eq13": sum_k beta_k^2 Sigma_k)."""
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    mu = np.asarray(means, dtype=np.float64)
    S = np.asarray(covariances, dtype=np.float64)
    if mu.ndim == 2:
        mu = np.broadcast_to(mu, (t.size,) + mu.shape)
        S = np.broadcast_to(S, (t.size,) + S.shape)
    pi = np.asarray(priors, dtype=np.float64)
    mu_t, mu_x = mu[..., 0], mu[..., 1:]
    s_tt, s_xt, s_xx = S[..., 0, 0], S[..., 1:, 0], S[..., 1:, 1:]
    logp = np.log(np.maximum(pi, 1e-300))[None] - 0.5 * np.log(2.0 * math.pi * s_tt) \
        - 0.5 * (t[:, None] - mu_t) ** 2 / s_tt
    logp -= logp.max(axis=1, keepdims=True)
    beta = np.exp(logp)
    beta /= beta.sum(axis=1, keepdims=True)  # (T, K)
    mu_hat = mu_x + s_xt / s_tt[..., None] * (t[:, None] - mu_t)[..., None]  # (T, K, D)
    cond = s_xx - np.einsum("tki,tkj->tkij", s_xt, s_xt) / s_tt[..., None, None]
    mean = np.einsum("tk,tkd->td", beta, mu_hat)
    if cov == "eq13":
        C = np.einsum("tk,tkij->tij", beta ** 2, cond)
    else:
        C = np.einsum("tk,tkij->tij", beta, cond + np.einsum("tki,tkj->tkij", mu_hat, mu_hat))
        C -= np.einsum("ti,tj->tij", mean, mean)
    return mean, 0.5 * (C + np.swapaxes(C, 1, 2))


# ------------------------------------------------------------------------------------------------ EM
def _log_gauss(Xp, means, covariances) -> np.ndarray:
    """sum_p log N(X^(p)_n; mu_k^(p), Sigma_k^(p)) as (N, K); Xp (P, N, d), means (K, P, d), covs (K, P, d, d)."""
    d = Xp.shape[2]
    try:
        L = np.linalg.cholesky(covariances)
    except np.linalg.LinAlgError:
        raise LapsimError(f"{_NAME}: a component's covariance became singular in a frame; raise reg_covar or "
                          "use fewer components") from None
    Linv = np.linalg.inv(L)  # (K, P, d, d)
    diff = Xp[None, :, :, :] - means[:, :, None, :]  # (K, P, N, d)
    z = np.einsum("kpij,kpnj->kpni", Linv, diff)
    maha = np.sum(z * z, axis=3)  # (K, P, N)
    logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=2, axis2=3)), axis=2)  # (K, P)
    lg = -0.5 * (maha + (d * math.log(2.0 * math.pi) + logdet)[:, :, None])
    return lg.sum(axis=1).T


def _e_step(Xp, weights, means, covariances) -> tuple[float, np.ndarray]:
    """Mean log-likelihood of the data and the responsibilities (N, K) from the product over the frames."""
    lp = _log_gauss(Xp, means, covariances) + np.log(np.maximum(weights, 1e-300))[None, :]
    mx = lp.max(axis=1, keepdims=True)
    r = np.exp(lp - mx)
    s = r.sum(axis=1, keepdims=True)
    return float(np.mean(mx[:, 0] + np.log(s[:, 0]))), r / s


def _m_step(Xp, R, reg_covar: float):
    """Priors, per-frame means and covariances (+ reg_covar on the diagonal) from the responsibilities."""
    P, N, d = Xp.shape
    nk = R.sum(axis=0) + 10.0 * np.finfo(float).eps
    weights = nk / nk.sum()
    means = np.einsum("nk,pnd->kpd", R, Xp) / nk[:, None, None]
    diff = Xp[None] - means[:, :, None, :]  # (K, P, N, d)
    covs = np.einsum("nk,kpni,kpnj->kpij", R, diff, diff) / nk[:, None, None, None]
    covs = 0.5 * (covs + np.swapaxes(covs, 2, 3))
    covs[..., np.arange(d), np.arange(d)] += reg_covar
    return weights, means, covs


def tpgmm_em(Xp, weights, means, covariances, reg_covar: float = 1e-6, max_iter: int = 100,
             tol: float = 1e-6) -> dict[str, Any]:
    """EM of a task-parameterized GMM from a start. Xp (P, N, d): the data seen from every frame; weights (K,),
    means (K, P, d), covariances (K, P, d, d). Every iteration is an E-step (log-likelihood recorded) and an
    M-step; it stops when the mean log-likelihood changes by less than ``tol`` (scikit-learn's rule).
    Returns weights, means, covariances, log_likelihoods (one per E-step), n_iter, converged."""
    Xp = np.asarray(Xp, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64).copy()
    mu = np.asarray(means, dtype=np.float64).copy()
    S = np.asarray(covariances, dtype=np.float64).copy()
    lls: list[float] = []
    prev = -np.inf
    converged = False
    for _ in range(int(max_iter)):
        ll, R = _e_step(Xp, w, mu, S)
        lls.append(ll)
        w, mu, S = _m_step(Xp, R, float(reg_covar))
        if abs(ll - prev) < tol:
            converged = True
            break
        prev = ll
    return {"weights": w, "means": mu, "covariances": S, "log_likelihoods": np.array(lls),
            "n_iter": len(lls), "converged": converged}


def initial_parameters(Xp, phase, n_components: int, init: str = "time", reg_covar: float = 1e-6,
                       random_state: int | None = 0):
    """A start for EM: ``init="time"`` splits the phase (0..1 within each demonstration, (N,)) into K equal
    bins; ``"kmeans"`` runs k-means (seeded) on the frames' data side by side, each column standardised.
    Components are ordered by mean phase. Returns weights (K,), means (K, P, d), covariances (K, P, d, d)."""
    P, N, d = Xp.shape
    K = int(n_components)
    phase = np.asarray(phase, dtype=np.float64)
    if init == "time":
        labels = np.minimum((phase * K).astype(np.int64), K - 1)
    else:
        from sklearn.cluster import KMeans

        Z = np.transpose(Xp, (1, 0, 2)).reshape(N, P * d)
        sd = Z.std(axis=0)
        Z = (Z - Z.mean(axis=0)) / np.where(sd > 0, sd, 1.0)
        labels = KMeans(n_clusters=K, n_init=4, random_state=random_state).fit(Z).labels_
        order = np.argsort([phase[labels == k].mean() if np.any(labels == k) else 2.0 for k in range(K)],
                           kind="stable")
        labels = np.argsort(order)[labels]
    counts = np.bincount(labels, minlength=K)
    if np.any(counts == 0):
        raise LapsimError(f"{_NAME}: component {int(np.argmin(counts))} of {K} gets no sample at initialisation "
                          f"(init={init!r}); use fewer components")
    weights = counts / N
    floor = 1e-6 * Xp.var(axis=1)  # (P, d): keeps a one-sample or flat segment's start well conditioned
    means = np.empty((K, P, d))
    covs = np.empty((K, P, d, d))
    for k in range(K):
        seg = Xp[:, labels == k]  # (P, n_k, d)
        means[k] = seg.mean(axis=1)
        c = seg - means[k][:, None, :]
        covs[k] = np.einsum("pni,pnj->pij", c, c) / max(seg.shape[1] - 1, 1)
        covs[k][:, np.arange(d), np.arange(d)] += reg_covar + floor
    return weights, means, covs


# ------------------------------------------------------------------------------------------------ estimator
class TPGMMModel(Estimator):
    """Task-parameterized GMM with GMR on time (see docs/learn/tpgmm.md).

    Parameters: ``n_components`` (K), ``timing`` ("phase": the input is each demonstration's phase 0..1;
    "seconds": time since the first sample; "none": no input, a mixture of the positions only -- reproduce
    with :meth:`world_mixture`), ``init`` ("time" | "kmeans"), ``reg_covar`` (added to the diagonal of every
    per-frame covariance, data units squared), ``max_iter``/``tol`` (EM; tol on the mean log-likelihood),
    ``fusion`` ("components": every component's per-frame Gaussians mapped to the world and multiplied, then
    GMR; "trajectories": GMR in every frame, then the product of the mapped per-frame estimates), ``cov``
    ("total" | "eq13", the GMR covariance), ``random_state`` (k-means seed).

    Fitted: ``priors_`` (K,), ``means_`` (K, P, d), ``covariances_`` (K, P, d, d) with d = D + 1 (time first)
    or D; ``t_`` (the default query times), ``log_likelihoods_`` (mean log-likelihood at every E-step),
    ``K_``, ``n_frames_``, ``n_features_in_`` (D), ``n_iter_``, ``converged_``, ``frame_names_``,
    ``dim_names_``, ``dim_units_``.
    """

    model_kind = MODEL_KIND
    _parameters = {
        "n_components": integer(1), "timing": options("phase", "seconds", "none"), "init": options("time", "kmeans"),
        "reg_covar": real(0.0), "max_iter": integer(1), "tol": real(0.0),
        "fusion": options("components", "trajectories"), "cov": options("total", "eq13"),
        "random_state": integer(0, none=True),
    }
    _fitted_arrays = {"priors": "priors_", "means": "means_", "covariances": "covariances_", "t": "t_",
                      "log_likelihoods": "log_likelihoods_"}
    _fitted_meta = {"K": "K_", "n_frames": "n_frames_", "n_features_in": "n_features_in_", "n_iter": "n_iter_",
                    "converged": "converged_", "frame_names": "frame_names_", "dim_names": "dim_names_",
                    "dim_units": "dim_units_"}

    def __init__(self, n_components: int = 5, timing: str = "phase", init: str = "time", reg_covar: float = 1e-5,
                 max_iter: int = 100, tol: float = 1e-6, fusion: str = "components", cov: str = "total",
                 random_state: int | None = 0):
        self.n_components = n_components
        self.timing = timing
        self.init = init
        self.reg_covar = reg_covar
        self.max_iter = max_iter
        self.tol = tol
        self.fusion = fusion
        self.cov = cov
        self.random_state = random_state

    def _check_param_combination(self) -> None:
        if self.timing == "none" and self.fusion == "trajectories":
            raise LapsimError(f"{_NAME}: fusion='trajectories' runs GMR on time; it needs timing 'phase' or "
                              "'seconds'")

    # -- data ------------------------------------------------------------------------------------------
    @property
    def _has_time(self) -> bool:
        return self.timing != "none"

    def _inputs(self, X: list[np.ndarray], rate, times) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Per demonstration: (the input column or None, phase 0..1)."""
        if times is not None:
            if len(times) != len(X):
                raise LapsimError(f"{_NAME}: {len(times)} time arrays for {len(X)} demonstrations")
            T = []
            for m, x in enumerate(X):
                t = np.asarray(times[m], dtype=np.float64)
                if t.shape != (x.shape[0],) or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
                    raise LapsimError(f"{_NAME}: demonstration {m}: times must be ({x.shape[0]},), finite and "
                                      "strictly increasing")
                T.append(t - t[0])
        elif rate is not None:
            if isinstance(rate, bool) or not isinstance(rate, (int, float, np.number)) or not np.isfinite(rate) \
                    or rate <= 0:
                raise LapsimError(f"{_NAME}: rate must be a positive number (Hz), got {rate!r}")
            T = [np.arange(x.shape[0]) / float(rate) for x in X]
        elif self.timing == "seconds":
            raise LapsimError(f"{_NAME}: timing='seconds' needs the sample rate (Hz) or the time arrays")
        else:
            T = [np.arange(x.shape[0], dtype=np.float64) for x in X]
        phase = [t / t[-1] for t in T]
        return (T if self.timing == "seconds" else phase), phase

    def _local(self, X, frames, rate, times, names=None, n_frames=None):
        """The data of all demonstrations seen from every frame: Xp (P, N, d) and the phase (N,)."""
        D = X[0].shape[1]
        if not isinstance(frames, (list, tuple)) or len(frames) != len(X):
            n = len(frames) if isinstance(frames, (list, tuple)) else type(frames).__name__
            raise LapsimError(f"{_NAME}: frames must be a list with one (A, b) pair per demonstration; got {n} "
                              f"for {len(X)} demonstrations")
        inputs, phase = self._inputs(X, rate, times)
        parts = []
        P = n_frames
        for m, x in enumerate(X):
            A, b = _check_frames(frames[m], x.shape[0], D, f"demonstration {m}", names, P)
            P = A.shape[1]
            loc = project(x, A, b)
            if self._has_time:
                loc = np.concatenate([np.broadcast_to(inputs[m][None, :, None], (P, x.shape[0], 1)), loc], axis=2)
            parts.append(loc)
        return np.concatenate(parts, axis=1), np.concatenate(phase), inputs

    # -- fitting ---------------------------------------------------------------------------------------
    def fit(self, demos, frames, *, rate: float | None = None, times=None, frame_names: Sequence[str] | None = None,
            names: Sequence[str] | None = None, units: Sequence[str] | None = None) -> "TPGMMModel":
        """Fit on demonstrations (a list of (T_m, D) arrays) and their frames (a list, per demonstration, of a
        pair (A, b): A[p] (D, D) or (T_m, D, D), b[p] (D,) or (T_m, D) for the P frames). ``rate`` (Hz) or
        ``times`` give the time (needed for timing='seconds'; for 'phase' the sample index serves).
        ``frame_names`` (P), ``names``/``units`` (D) label the frames and the dimensions."""
        self._validate_params()
        X = check_sequences(demos, f"{_NAME}: demonstrations")
        if not X:
            raise LapsimError(f"{_NAME}: no demonstration given")
        for m, x in enumerate(X):
            if x.shape[0] < 2:
                raise LapsimError(f"{_NAME}: demonstration {m} has {x.shape[0]} sample(s); at least 2 are needed")
        D = X[0].shape[1]
        Xp, phase, inputs = self._local(X, frames, rate, times,
                                        None if frame_names is None else [str(n) for n in frame_names])
        P, N, d = Xp.shape
        K = int(self.n_components)
        if N < K * 2:
            raise LapsimError(f"{_NAME}: n_components={K} needs at least {2 * K} samples, got {N}")
        fn = [f"frame{p}" for p in range(P)] if frame_names is None else [str(n) for n in frame_names]
        dn = [f"x{i}" for i in range(D)] if names is None else [str(n) for n in names]
        du = [""] * D if units is None else [str(u) for u in units]
        for what, lst, n in (("frame_names", fn, P), ("names", dn, D), ("units", du, D)):
            if len(lst) != n:
                raise LapsimError(f"{_NAME}: {len(lst)} {what} for {n} {'frames' if what == 'frame_names' else 'dimensions'}")
        from lapsim.learn.gmr import _single_thread_blas  # k-means and small BLAS products: one thread

        with _single_thread_blas():
            w0, mu0, S0 = initial_parameters(Xp, phase, K, self.init, float(self.reg_covar), self.random_state)
            res = tpgmm_em(Xp, w0, mu0, S0, float(self.reg_covar), int(self.max_iter), float(self.tol))
        self.priors_ = res["weights"]
        self.means_ = res["means"]
        self.covariances_ = res["covariances"]
        self.log_likelihoods_ = res["log_likelihoods"]
        self.n_iter_ = int(res["n_iter"])
        self.converged_ = bool(res["converged"])
        self.K_, self.n_frames_, self.n_features_in_ = K, int(P), int(D)
        self.frame_names_, self.dim_names_, self.dim_units_ = fn, dn, du
        n_t = int(round(float(np.mean([x.shape[0] for x in X]))))
        if self.timing == "phase":
            self.t_ = np.linspace(0.0, 1.0, n_t)
        elif self.timing == "seconds":
            self.t_ = np.linspace(0.0, float(np.mean([t[-1] for t in inputs])), n_t)
        else:
            self.t_ = np.zeros(0)
        return self

    # -- reproduction ----------------------------------------------------------------------------------
    def _world_frames(self, frames, T: int) -> tuple[np.ndarray, np.ndarray]:
        """New frames as (T, P, d, d), (T, P, d) in the model's space (time block identity)."""
        D = self.n_features_in_
        A, b = _check_frames(frames, T, D, "new frames", self.frame_names_, self.n_frames_)
        if not self._has_time:
            return A, b
        Af = np.zeros((T, self.n_frames_, D + 1, D + 1))
        Af[..., 0, 0] = 1.0
        Af[..., 1:, 1:] = A
        bf = np.zeros((T, self.n_frames_, D + 1))
        bf[..., 1:] = b
        return Af, bf

    def world_mixture(self, frames) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The mixture in the world for constant frames (A[p] (D, D), b[p] (D,)): every component's per-frame
        Gaussians mapped by (A_p, b_p) and multiplied. Returns priors (K,), means (K, d), covariances (K, d, d)."""
        self._check_fitted()
        A, b = self._world_frames(frames, 1)
        mu, S = self._fused(A[0], b[0])
        return self.priors_.copy(), mu, S

    def _fused(self, A, b):
        """Components fused for frames A (..., P, d, d), b (..., P, d): means (..., K, d), covs (..., K, d, d)."""
        mu = np.einsum("...pij,kpj->...kpi", A, self.means_) + b[..., None, :, :]
        S = np.einsum("...pij,kpjl,...pml->...kpim", A, self.covariances_, A)
        return gaussian_product(mu, S)

    def predict(self, frames, t=None) -> tuple[np.ndarray, np.ndarray]:
        """The generalized trajectory for new frames: mean (T, D) and covariance (T, D, D) at the inputs ``t``
        (phase or seconds, as fitted; default ``t_``). ``frames``: a pair (A, b) as for one demonstration,
        per-sample frames with T = len(t)."""
        self._check_fitted()
        if not self._has_time:
            raise LapsimError(f"{_NAME}: fitted with timing='none' (no input); use world_mixture(frames)")
        tq = self.t_ if t is None else np.asarray(t, dtype=np.float64).reshape(-1)
        if tq.size == 0 or not np.all(np.isfinite(tq)):
            raise LapsimError(f"{_NAME}: query times must be finite and non-empty")
        A, b = self._world_frames(frames, tq.size)
        if self.fusion == "components":
            return self._predict_components(A, b, tq)
        P = self.n_frames_
        means, covs = np.empty((tq.size, P, self.n_features_in_)), np.empty((tq.size, P) + (self.n_features_in_,) * 2)
        for p in range(P):
            m, c = time_gmr(self.priors_, self.means_[:, p], self.covariances_[:, p], tq, cov=self.cov)
            Ap = A[:, p, 1:, 1:]
            means[:, p] = np.einsum("tij,tj->ti", Ap, m) + b[:, p, 1:]
            covs[:, p] = np.einsum("tij,tjl,tml->tim", Ap, c, Ap)
        return gaussian_product(means, covs)

    def _predict_components(self, A, b, tq):
        """GMR of the fused components with the input counted once. Every frame's copy of a component has the
        same time marginal (the time column is the same in every frame), so the product of the P joint
        Gaussians is f(t)^P prod_p f_p(x | t): its conditional on t is the product of the per-frame
        conditionals, computed here, and the input's weight beta_k(t) comes from the learned f(t), not from
        f(t)^P and the frames' agreement (which sharpen and shift it; measured worse, docs/learn/tpgmm.md)."""
        mu, S = self.means_, self.covariances_
        mu_t, s_tt = mu[:, 0, 0], S[:, 0, 0, 0]  # (K,): the same in every frame
        gain = S[:, :, 1:, 0] / S[:, :, :1, 0]  # (K, P, D)
        cond = S[:, :, 1:, 1:] - np.einsum("kpi,kpj->kpij", gain, S[:, :, 1:, 0])
        loc = mu[None, :, :, 1:] + gain[None] * (tq[:, None] - mu_t[None, :])[:, :, None, None]  # (T, K, P, D)
        Ax, bx = A[:, :, 1:, 1:], b[:, :, 1:]  # (T, P, D, D), (T, P, D)
        wm = np.einsum("tpij,tkpj->tkpi", Ax, loc) + bx[:, None]
        wS = np.einsum("tpij,kpjl,tpml->tkpim", Ax, cond, Ax)
        m_k, c_k = gaussian_product(wm, wS)  # (T, K, D), (T, K, D, D)
        logp = np.log(np.maximum(self.priors_, 1e-300))[None] - 0.5 * np.log(2.0 * math.pi * s_tt)[None] \
            - 0.5 * (tq[:, None] - mu_t[None]) ** 2 / s_tt[None]
        logp -= logp.max(axis=1, keepdims=True)
        beta = np.exp(logp)
        beta /= beta.sum(axis=1, keepdims=True)
        mean = np.einsum("tk,tkd->td", beta, m_k)
        if self.cov == "eq13":
            C = np.einsum("tk,tkij->tij", beta ** 2, c_k)
        else:
            C = np.einsum("tk,tkij->tij", beta, c_k + np.einsum("tki,tkj->tkij", m_k, m_k))
            C -= np.einsum("ti,tj->tij", mean, mean)
        return mean, 0.5 * (C + np.swapaxes(C, 1, 2))

    def score(self, demos, frames, *, rate: float | None = None, times=None) -> float:
        """Mean log-likelihood per sample of demonstrations with their frames under the fitted model (the
        product over frames of the per-frame densities, as EM maximises)."""
        self._check_fitted()
        X = check_sequences(demos, f"{_NAME}: demonstrations", self.n_features_in_)
        Xp, _, _ = self._local(X, frames, rate, times, self.frame_names_, self.n_frames_)
        return _e_step(Xp, self.priors_, self.means_, self.covariances_)[0]

    def report(self) -> dict[str, Any]:
        """Plain-JSON summary."""
        self._check_fitted()
        return {"K": self.K_, "n_frames": self.n_frames_, "frame_names": list(self.frame_names_),
                "timing": self.timing, "fusion": self.fusion, "n_iter": self.n_iter_, "converged": self.converged_,
                "log_likelihood": float(self.log_likelihoods_[-1]) if self.log_likelihoods_.size else None}

    # -- persistence -----------------------------------------------------------------------------------
    def _restore(self) -> None:
        """After load: types and shapes checked (a LapsimError names the field)."""
        for key in ("K_", "n_frames_", "n_features_in_", "n_iter_"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if key == "n_iter_" else 1):
                raise LapsimError(f"field {key.rstrip('_')!r} must be a positive integer, got {v!r}")
        if not isinstance(self.converged_, bool):
            raise LapsimError(f"field 'converged' must be true or false, got {self.converged_!r}")
        K, P, D = self.K_, self.n_frames_, self.n_features_in_
        d = D + 1 if self._has_time else D
        for field, attr, shape in (("priors", "priors_", (K,)), ("means", "means_", (K, P, d)),
                                   ("covariances", "covariances_", (K, P, d, d))):
            a = getattr(self, attr)
            if a.shape != shape or a.dtype.kind != "f":
                raise LapsimError(f"field {field!r} has shape {a.shape} ({a.dtype}), expected {shape} floats")
        if not np.all(np.isfinite(self.priors_)) or np.any(self.priors_ < 0) \
                or abs(float(self.priors_.sum()) - 1.0) > 1e-6:
            raise LapsimError("field 'priors' is not a probability vector")
        S = self.covariances_
        if not np.all(np.isfinite(S)) or not np.allclose(S, np.swapaxes(S, -1, -2), rtol=1e-9, atol=0.0):
            raise LapsimError("field 'covariances' holds a covariance that is not symmetric and finite")
        try:
            np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            raise LapsimError("field 'covariances' holds a covariance that is not positive definite") from None
        t = self.t_
        if t.ndim != 1 or (self._has_time and (t.size < 2 or np.any(np.diff(t) <= 0))):
            raise LapsimError("field 't' must be strictly increasing query times (at least 2)")
        if self.log_likelihoods_.ndim != 1:
            raise LapsimError("field 'log_likelihoods' must be 1-D")
        for field, v, n in (("frame_names", self.frame_names_, P), ("dim_names", self.dim_names_, D),
                            ("dim_units", self.dim_units_, D)):
            if not isinstance(v, list) or len(v) != n or not all(isinstance(s, str) for s in v):
                raise LapsimError(f"field {field!r} must be a list of {n} strings")
