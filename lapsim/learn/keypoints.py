"""Key-point trajectory generalisation with PCA preprocessing (paper 001, after Vakanski et al. [5]).

Pipeline of :class:`KeypointModel` (stage names are those of ``timings_``, as Table 1):

1. ``preprocessing``: NaN gaps of every demonstration interpolated (:func:`lapsim.preprocess.interpolate_nans`);
   every dimension divided by a unit scale (``standardize``, see "Units" below); PCA of the scaled pose: the mean
   of every dimension is subtracted (``X^AD``), the covariance matrix's eigenvectors, sorted by decreasing
   eigenvalue, form the feature vector ``fV`` and the scores are ``Y = X^AD fV`` (Eq. 1). All components are
   kept unless ``n_components`` asks for fewer. ``pca=False`` skips the rotation (``Y`` = the scaled ``X``): that
   is the earlier method the paper compares with.
2. ``initial_keypoints``: k-means with ``n_keypoint_clusters`` (64) clusters on the scores; the initial key
   points of a demonstration are the samples where its cluster label changes (label runs shorter than
   ``min_dwell`` samples are absorbed into the run before them, so that noise chattering on a cluster border does
   not make a key point per sample).
3. ``hmm_discretization``: k-means with ``n_symbols`` (256) clusters on the scores maps every sample to an
   observation symbol. The minimum-distortion demonstration ``X_e`` is the one with the smallest mean squared
   quantisation error against that codebook.
4. ``hmm_training_inference``: a discrete HMM with the Bakis left-right topology (transitions i -> i, i + 1,
   i + 2 only, start in state 0 and, with ``end_state=True`` (default), end in the last state N - 1, as a
   left-right model does in Rabiner's formulation), ``N = (key points of X_e) + 1`` states, initialised from
   ``X_e``'s segmentation (state i = the samples between its key points i - 1 and i: self-transition
   ``d / (d + 1)`` for a segment of ``d`` samples, the rest split ``1 - bakis_skip : bakis_skip`` between i + 1 and
   i + 2; emissions = the symbol histogram of the segment plus the pseudo-count ``emission_floor``, so that no
   symbol has probability zero in any state), trained by Baum-Welch on all demonstrations, then Viterbi on every
   demonstration. Its refined key points are the samples where it enters states 1 .. N - 1 (a state skipped by
   an i -> i + 2 jump gives no key point: marked -1). Without the end constraint a demonstration whose symbols
   the model explains badly may stay in an early state to its end, give no key points after it, and distort
   the average state durations; with it every demonstration passes through the whole model. A demonstration
   with fewer than ``ceil((N - 1) / 2) + 1`` samples cannot reach the last state: a ``LapsimError`` names it.
5. ``dtw_alignment``: the reference is the demonstration with the highest log-likelihood per sample (the
   total log-likelihood would always favour the shortest demonstration). Every demonstration is warped onto it
   by DTW on the scores (``lapsim.learn.dtw``, band ``dtw_window``). The reference's time axis is re-timed so
   that each of its states (its Viterbi segments) lasts ``tau_i``, the duration of that state averaged over all
   demonstrations, scaled to ``T_avg`` samples (the average length); a demonstration's duration of state i is
   the number of its samples DTW matches to the reference's state-i samples (fractionally, where one sample
   matches several). The paper reads each demonstration's durations off its own Viterbi path; on recorded sets
   that path can collapse (one state holding most of a demonstration, others skipped), and averaging such
   durations stretched the reference's early motion over most of the time axis (the generalized trajectory
   "lagged behind" every demonstration). Every sample of every demonstration gets an aligned time (its DTW match
   on the re-timed axis), and so do its key points.
6. ``weighting_interpolation``: the key points of one index j (one per demonstration, plus the first and last
   samples as key points 0 and N) form a set; its RMSE ``e_j`` is the root mean squared distance of its members
   to their mean (in the scaled units of step 1, so that metres and radians do not mix) and its weighting
   coefficient ``w_j = 1 / (e_j^2 + e_0^2)`` (inverse variance, ``e_0 = weight_eps`` times the median ``e_j``,
   1 by default: a set of identical key points, such as the common start, weighs at most twice a typical set),
   normalised to mean 1. Gaps: where a demonstration's aligned key points are more than ``max_gap_factor`` (1.5)
   times the typical spacing ``h`` (median spacing of the sets' mean times) apart -- a hold, in which no k-means
   label changes -- it contributes its own samples at the points of a common grid of spacing ``h`` inside the gap
   (weight: the median set weight); without them a cubic spline through key points on both sides of a long hold
   swings far away from it, and where only a few demonstrations have key points the spline follows those few.
   A weighted cubic smoothing spline per dimension through all these sites (values from the original, un-rotated
   data) evaluated at ``0 .. T_avg - 1`` is the generalized trajectory.

**Units.** The 6-D tip pose mixes metres and radians: on the trainer sets the rotation vector varies about
five times more (in rad) than the position (in m), so an unscaled PCA and k-means see mostly the rotation --
and there mostly the tool roll, which differs between demonstrations by a constant offset -- and the symbols of
one demonstration were never seen in another. ``standardize="pose"`` (default) divides the three position and
the three rotation columns each by their group's pooled RMS standard deviation (the geometry within a group is
kept; other widths than 6 get one scale per column); ``"dim"`` divides every column by its own standard deviation
(correlation-matrix PCA; it lifts the noise of a nearly constant column to full weight, and on the benchmark's
painting set quadruples the HMM states and its cost); ``"none"`` is the paper's unscaled covariance. The scale
is ``scale_``; the values of the key points and the generalized trajectory stay in the original units.

**Smoothing factor.** The paper's 0.975 is MATLAB's ``csaps`` parameter ``p``, which minimises
``p sum w_i (y_i - f(x_i))^2 + (1 - p) int f''(t)^2 dt``; scipy's ``make_smoothing_spline`` minimises
``sum w_i (y_i - f(x_i))^2 + lam int f''(t)^2 dt``, so ``lam = (1 - p) / p`` (0.0256 for 0.975) for the same
unit of t. ``p`` depends on that unit (the roughness term scales with unit^-3), and the paper does not say it.
``smoothing_unit="second"`` (default) reads p with t in seconds; the spline is fitted on the sample index
``n = t * rate``, so ``lam = (1 - p) / p * rate^3`` (samples^3): 25 641 at 100 Hz, 14.7 at the trainer's 8.3 Hz
(the same smoothing in seconds at every rate). ``smoothing_unit="sample"`` reads p with t in samples
(``lam = 0.0256``): then the spline nearly interpolates the key points, which scatter by a few samples in time
between demonstrations, and the result oscillates between them (measured on the benchmark's synthetic
12 x 5500 set at 100 Hz: DTW RMSE to the true template 0.21 against 0.0065 with the default, the
demonstrations themselves 0.016). Arrays given without a rate are taken as ``DEFAULT_RATE`` = 100 Hz for this
purpose (``smoothing_rate_`` says which rate was used). ``smoothing_lam`` sets scipy's lam (samples^3)
directly. Key points of different demonstrations at the same aligned time are merged into one data site
(weighted mean value, summed weight), as csaps does for repeated sites.

**Deviations from the paper, on purpose.** One PCA is fitted to the pooled samples of all demonstrations
(the paper fits PCA per trajectory; per-trajectory eigenvectors differ in sign and order between
demonstrations, which would make the one 256-symbol codebook the HMM needs meaningless). The unit scaling, the
end-state constraint, the DTW-measured state durations and the gap sites are ours (see above). Baum-Welch and
Viterbi are our own numpy code, batched over the demonstrations (one vectorised step advances all of them, so a
pass costs max T_k Python steps instead of sum T_k, with Rabiner scaling at every step and the backward pass
pruned where the forward pass is: a state the forward mass has not reached would otherwise get a backward
variable growing as (1 / emission floor)^t, overflow to inf and turn the posteriors into NaN -- the "zero
probability" failure on 40 Hz pin-transfer sets), the Viterbi recursion banded (i -> i, i + 1, i + 2); with
``end_state=False`` it gives the same updates, likelihoods and paths as hmmlearn's ``CategoricalHMM`` (tested).
``hmm_backend="hmmlearn"`` uses hmmlearn's Baum-Welch instead (which cannot constrain the last state; with
``end_state=True`` the paths and likelihoods are then computed by our constrained Viterbi and forward pass on
hmmlearn's parameters). ``min_dwell`` (default 3) is ours: ``min_dwell=1`` is the paper's rule (every label
change is a key point).

Note that with all components kept, PCA is an orthogonal rotation plus a shift, and k-means (k-means++
seeding included) and DTW on squared Euclidean distances are invariant to it: ``pca=True`` and ``pca=False``
(with the same ``standardize``) then differ only by floating-point rounding, so the gain the paper reports
cannot come from the all-component rotation itself. ``n_components`` < D makes a real difference.

Demonstration sets (``lapsim.demos.DemoSet``, duck-typed): ``space="tip"`` uses the tool tip of ``arm``: the
position (m, task frame) and the orientation as the rotation vector (rad) of ``R_ref^-1 R_t``, ``R_ref`` the
first sample of the first demonstration (one common reference, so the six columns mean the same in every
demonstration); ``space="joint"`` uses ``demo.joints(arm)``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy import sparse
from scipy.interpolate import make_smoothing_spline
from sklearn.base import BaseEstimator
from sklearn.cluster import KMeans
from threadpoolctl import threadpool_limits

from lapsim.errors import LapsimError
from lapsim.learn._persist import load_model, save_model
from lapsim.learn.dtw import warping_path
from lapsim.preprocess import interpolate_nans

__all__ = [
    "KeypointModel",
    "demo_arrays",
    "label_keypoints",
    "state_keypoints",
    "csaps_lam",
    "bakis_init",
    "bakis_baum_welch",
    "bakis_forward",
    "bakis_viterbi",
    "STAGES",
]

MODEL_KIND = "keypoints"
DEFAULT_RATE = 100.0  # Hz assumed for the smoothing factor when plain arrays come without a rate
STAGES = (
    "preprocessing",
    "initial_keypoints",
    "hmm_discretization",
    "hmm_training_inference",
    "dtw_alignment",
    "weighting_interpolation",
)


# ---------------------------------------------------------------------------------------------------------
# input


def demo_arrays(demos, *, arm: str | None = None, space: str = "tip") -> tuple[list[np.ndarray], dict]:
    """The demonstrations as a list of float arrays (T_k, D) (NaN kept), and a dict of what was read.

    ``demos``: a list/tuple of arrays (T_k, D), a 3-D array (M, T, D), or a demonstration set (an object with
    ``.demos`` and ``.rate``; see the module docstring for ``arm`` and ``space``). The dict has ``rate`` (Hz or
    None), ``feature_names``, ``space``, ``arm`` and ``reference_quat`` (wxyz or None).
    """
    info: dict[str, Any] = {"rate": None, "feature_names": None, "space": "array", "arm": None, "reference_quat": None}
    if hasattr(demos, "demos") and hasattr(demos, "rate"):
        return _demoset_arrays(demos, arm, space)
    if isinstance(demos, np.ndarray):
        if demos.ndim == 2:
            raise LapsimError(
                f"demonstrations: got one array of shape {demos.shape}; pass a list of (T, D) arrays "
                "(at least 2 demonstrations)"
            )
        if demos.ndim != 3:
            raise LapsimError(f"demonstrations: expected a list of (T, D) arrays or an (M, T, D) array, got {demos.shape}")
        demos = list(demos)
    if not isinstance(demos, (list, tuple)):
        raise LapsimError(f"demonstrations: expected a list of (T, D) arrays or a demonstration set, got {type(demos).__name__}")
    out = []
    for k, x in enumerate(demos):
        try:
            a = np.array(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise LapsimError(f"demonstration {k}: not a numeric (T, D) array (ragged rows or non-numeric values)") from None
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2:
            raise LapsimError(f"demonstration {k}: expected shape (T, D), got {a.shape}")
        out.append(a)
    return out, info


def _demoset_arrays(ds, arm, space) -> tuple[list[np.ndarray], dict]:
    arms = tuple(getattr(ds, "arms", ()))
    if arm is None:
        if not arms:
            raise LapsimError("demonstration set: it names no arms; pass arm=")
        arm = arms[0]
    if arm not in arms:
        raise LapsimError(f"demonstration set: unknown arm {arm!r} (arms: {', '.join(map(str, arms))})")
    a_idx = arms.index(arm)
    info: dict[str, Any] = {"rate": float(ds.rate), "space": space, "arm": str(arm), "reference_quat": None}
    out = []
    if space == "tip":
        from scipy.spatial.transform import Rotation

        ref = None
        for k, d in enumerate(ds.demos):
            pos = np.asarray(d.tip_pos, dtype=np.float64)[:, a_idx, :]
            quat = np.asarray(d.tip_quat, dtype=np.float64)[:, a_idx, :]
            if not np.all(np.isfinite(quat)):
                raise LapsimError(f"demonstration {k} ({getattr(d, 'name', '')}): tip_quat has NaN values")
            if ref is None:
                ref = quat[0] / np.linalg.norm(quat[0])
                r_ref_inv = Rotation.from_quat(ref, scalar_first=True).inv()
            rv = (r_ref_inv * Rotation.from_quat(quat, scalar_first=True)).as_rotvec()
            out.append(np.concatenate([pos, rv], axis=1))
        info["reference_quat"] = None if ref is None else [float(v) for v in ref]
        info["feature_names"] = [f"{arm}.{c}" for c in ("x", "y", "z", "rx", "ry", "rz")]
    elif space == "joint":
        names = tuple(getattr(ds, "joint_names", ()))
        for d in ds.demos:
            out.append(np.asarray(d.joints(arm, names or None), dtype=np.float64))
        info["feature_names"] = [n for n in names if n.split("/", 1)[0] == arm] or None
    else:
        raise LapsimError(f"space must be 'tip' or 'joint', got {space!r}")
    return out, info


# ---------------------------------------------------------------------------------------------------------
# key points from a label sequence


def label_keypoints(labels, min_dwell: int = 1) -> np.ndarray:
    """Samples where the label sequence changes (the first sample of every new run), as int indices.

    Runs shorter than ``min_dwell`` samples (other than the first run) are absorbed into the run before them
    before the transitions are taken; a run that, after that, has the label of the run before it is merged.
    """
    lab = np.asarray(labels).ravel()
    if lab.size == 0:
        return np.zeros(0, dtype=np.int64)
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    lengths = np.diff(np.r_[starts, lab.size])
    keep = lengths >= max(1, int(min_dwell))
    keep[0] = True
    kept_starts = starts[keep]
    kept_labels = lab[kept_starts]
    change = np.r_[False, kept_labels[1:] != kept_labels[:-1]]
    return kept_starts[change].astype(np.int64)


def state_keypoints(states, n_states: int) -> np.ndarray:
    """Key points from a left-right state sequence: entry sample of states 1 .. n_states - 1 (-1: not entered)."""
    s = np.asarray(states, dtype=np.int64)
    out = np.full(n_states - 1, -1, dtype=np.int64)
    entries = np.flatnonzero(np.r_[False, s[1:] != s[:-1]])
    out[s[entries] - 1] = entries
    return out


# ---------------------------------------------------------------------------------------------------------
# the Bakis left-right discrete HMM (transitions i -> i, i+1, i+2 only), batched over the sequences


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


def _forward(O, lengths, pi, A, B, end_state: bool = False):
    """Scaled forward pass over all sequences at once: alpha_hat (T, M, N), scales c (T, M), emissions E.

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


def _backward(c, E, A, alpha):
    """Scaled backward pass with the forward pass's scales: beta_hat (T, M, N).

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
    T, M = O.shape
    pi = np.asarray(startprob, dtype=np.float64)
    A = np.asarray(transmat, dtype=np.float64).copy()
    B = np.asarray(emissionprob, dtype=np.float64).copy()
    n, K = B.shape
    total = float(lengths.sum())
    tmask = (np.arange(T)[:, None] < lengths[None, :]).astype(np.float64)  # (T, M)
    xmask = (np.arange(T - 1)[:, None] < (lengths[None, :] - 1)).astype(np.float64)
    rows = np.arange(T * M)
    onehot = sparse.csr_matrix((tmask.ravel(), (O.ravel(), rows)), shape=(K, T * M))
    history: list[float] = []
    for _ in range(int(n_iter)):
        _bands(A)
        alpha, c, E = _forward(O, lengths, pi, A, B, end_state)
        history.append(float(np.log(c).sum()))
        beta = _backward(c, E, A, alpha)
        gamma = alpha * beta
        gamma *= tmask[:, :, None]
        # xi summed over time: S[i, j] = sum_t alpha_t(i) b_j(o_t+1) beta_t+1(j) / c_t+1, then xi = A * S
        Q = beta[1:]
        Q *= E[1:]
        Q *= (xmask / c[1:])[:, :, None]
        S = alpha[:-1].reshape(-1, n).T @ Q.reshape(-1, n)
        xi = A * S
        r = xi.sum(axis=1)
        A_new = A.copy()
        ok = r > 0
        A_new[ok] = xi[ok] / r[ok, None]
        counts = np.asarray(onehot @ gamma.reshape(T * M, n)).T  # (N, K)
        B = (counts + floor) / (counts + floor).sum(axis=1, keepdims=True)
        A = A_new
        if len(history) > 1 and (history[-1] - history[-2]) / total < tol:
            break
    return A, B, history


def bakis_viterbi(seqs: Sequence[np.ndarray], startprob, transmat, emissionprob,
                  end_state: bool = False) -> tuple[list[np.ndarray], np.ndarray]:
    """Most likely state sequence of every symbol sequence (banded, log space); returns (paths, log-probs)."""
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


# ---------------------------------------------------------------------------------------------------------
# smoothing spline


def csaps_lam(p: float) -> float:
    """scipy ``make_smoothing_spline`` ``lam`` equal to MATLAB ``csaps`` smoothing parameter ``p`` (same x unit)."""
    if not 0 < p <= 1:
        raise LapsimError(f"smoothing factor p must be in (0, 1], got {p!r}")
    return (1.0 - p) / p


def _merge_sites(x: np.ndarray, y: np.ndarray, w: np.ndarray, tol: float = 1e-9):
    order = np.argsort(x, kind="stable")
    x, y, w = x[order], y[order], w[order]
    new = np.r_[True, np.diff(x) > tol]
    group = np.cumsum(new) - 1
    g = int(group[-1]) + 1
    ws = np.bincount(group, weights=w, minlength=g)
    xs = x[new]
    ys = np.stack([np.bincount(group, weights=w * y[:, d], minlength=g) for d in range(y.shape[1])], axis=1) / ws[:, None]
    return xs, ys, ws


def _smoothing_spline(x, y, w, lam, t_eval):
    xs, ys, ws = _merge_sites(x, y, w)
    if xs.size < 5:
        raise LapsimError(
            f"key-point spline: only {xs.size} distinct aligned key-point times (need >= 5); "
            "the demonstrations have too few key points (lower n_keypoint_clusters or min_dwell)"
        )
    out = np.empty((t_eval.size, ys.shape[1]))
    for d in range(ys.shape[1]):
        out[:, d] = make_smoothing_spline(xs, ys[:, d], w=ws, lam=lam)(t_eval)
    return out


# ---------------------------------------------------------------------------------------------------------
# the estimator

_ARRAY_ATTRS = (
    "lengths_", "mean_", "scale_", "components_", "explained_variance_", "keypoint_centers_", "symbol_centers_",
    "distortions_", "startprob_", "transmat_", "emissionprob_", "hmm_loglik_history_", "loglik_",
    "keypoints_", "state_durations_", "mean_state_durations_", "reference_times_", "aligned_keypoint_times_",
    "keypoint_values_", "keypoint_rmse_", "weights_", "generalized_trajectory_",
)
_RAGGED_ATTRS = ("initial_keypoints_",)
_SCALAR_ATTRS = (
    "n_demos_", "n_features_in_", "n_samples_avg_", "n_states_", "min_distortion_index_", "reference_index_",
    "hmm_n_iter_", "smoothing_lam_", "smoothing_rate_", "rate_", "feature_names_", "space_", "arm_",
    "reference_quat_", "timings_", "nan_reports_",
)


class KeypointModel(BaseEstimator):
    """Key-point trajectory generalisation (paper 001); see the module docstring for every step.

    Hyper-parameters: ``n_keypoint_clusters`` (64) and ``n_symbols`` (256) k-means sizes; ``pca`` (True) and
    ``n_components`` (None = all); ``smoothing`` (0.975, csaps p) or ``smoothing_lam`` (scipy lam, overrides);
    ``min_dwell`` (label runs shorter than this do not make key points); ``nan_method`` ("linear"/"cubic");
    ``kmeans_max_iter``, ``kmeans_n_init``, ``kmeans_max_samples`` (k-means is fitted on at most this many pooled
    samples, drawn with ``random_state``, then every sample is labelled); ``hmm_n_iter``, ``hmm_tol`` (per sample),
    ``bakis_skip``, ``emission_floor``, ``hmm_backend`` ("batched" or "hmmlearn"); ``dtw_window`` (band as a
    fraction of the longer length, None = full); ``rate`` (Hz, for plain arrays; a set brings its own) and
    ``smoothing_unit`` ("second" or "sample", the unit of t in which ``smoothing`` is read); ``arm`` and ``space``
    for demonstration sets; ``n_threads`` (BLAS/OpenMP threads during fit, 1 by default: on a small shared machine
    sklearn's threaded k-means was 5-7x slower than one thread; None leaves the libraries' default);
    ``random_state`` (seeds both k-means runs); ``standardize`` ("pose", "dim" or "none": the unit scaling before
    PCA); ``end_state`` (True: every path ends in the last state); ``max_gap_factor`` (1.5; None: no gap sites)
    and ``weight_eps`` (1.0: e_0 of the weighting coefficients, as a fraction of the median set RMSE).

    Fitted attributes (trailing underscore): ``generalized_trajectory_`` (T_avg, D), ``generalized_time_`` (s if
    the rate is known, else samples), ``timings_`` (stage -> s, and "total"), ``n_states_``, ``transmat_``,
    ``emissionprob_``, ``startprob_``, ``keypoints_`` (M, N - 1) refined key points (-1 = none),
    ``initial_keypoints_`` (list), ``min_distortion_index_``, ``reference_index_``, ``loglik_`` (M,),
    ``aligned_keypoint_times_`` and ``keypoint_values_`` (M, N + 1[, D], NaN = none; sets 0 and N are the first
    and last samples), ``keypoint_rmse_`` and ``weights_`` (N + 1,), ``scale_`` (D,) unit scale, PCA ``mean_``, ``components_`` (D, n),
    ``explained_variance_``, ``nan_reports_`` and more (see ``_ARRAY_ATTRS``).

    Methods: ``fit(demos)``, ``generalized_pose()`` (tip space: positions and wxyz quaternions),
    ``symbols(x)`` (observation symbols of a trajectory), ``to_hmmlearn()``, ``save(path)``, ``load(path)``.
    """

    model_kind = MODEL_KIND

    def __init__(self, n_keypoint_clusters: int = 64, n_symbols: int = 256, pca: bool = True,
                 n_components: int | None = None, smoothing: float = 0.975, smoothing_lam: float | None = None,
                 min_dwell: int = 3, nan_method: str = "linear", kmeans_max_iter: int = 100, kmeans_n_init: int = 1,
                 kmeans_max_samples: int | None = 10000, hmm_n_iter: int = 10, hmm_tol: float = 1e-3,
                 bakis_skip: float = 0.1, emission_floor: float = 1e-3, hmm_backend: str = "batched",
                 dtw_window: float | None = 0.1, rate: float | None = None, smoothing_unit: str = "second",
                 arm: str | None = None, space: str = "tip", n_threads: int | None = 1,
                 random_state: int | None = 0, standardize: str = "pose", end_state: bool = True,
                 max_gap_factor: float | None = 1.5, weight_eps: float = 1.0):
        self.n_keypoint_clusters = n_keypoint_clusters
        self.n_symbols = n_symbols
        self.pca = pca
        self.n_components = n_components
        self.smoothing = smoothing
        self.smoothing_lam = smoothing_lam
        self.min_dwell = min_dwell
        self.nan_method = nan_method
        self.kmeans_max_iter = kmeans_max_iter
        self.kmeans_n_init = kmeans_n_init
        self.kmeans_max_samples = kmeans_max_samples
        self.hmm_n_iter = hmm_n_iter
        self.hmm_tol = hmm_tol
        self.bakis_skip = bakis_skip
        self.emission_floor = emission_floor
        self.hmm_backend = hmm_backend
        self.dtw_window = dtw_window
        self.rate = rate
        self.smoothing_unit = smoothing_unit
        self.arm = arm
        self.space = space
        self.n_threads = n_threads
        self.random_state = random_state
        self.standardize = standardize
        self.end_state = end_state
        self.max_gap_factor = max_gap_factor
        self.weight_eps = weight_eps

    # -- checks ------------------------------------------------------------------------------------------
    def _check_params(self) -> None:
        def pos_int(name, lo=1):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise LapsimError(f"KeypointModel: {name} must be an integer >= {lo}, got {v!r}")

        pos_int("n_keypoint_clusters", 2)
        pos_int("n_symbols", 2)
        pos_int("min_dwell", 1)
        pos_int("kmeans_max_iter")
        pos_int("kmeans_n_init")
        pos_int("hmm_n_iter")
        if self.n_threads is not None:
            pos_int("n_threads")
        if self.kmeans_max_samples is not None:
            pos_int("kmeans_max_samples", 2)
        if self.n_components is not None:
            pos_int("n_components")
        if self.smoothing_lam is None:
            csaps_lam(self.smoothing)
        elif not self.smoothing_lam >= 0:
            raise LapsimError(f"KeypointModel: smoothing_lam must be >= 0, got {self.smoothing_lam!r}")
        if self.hmm_backend not in ("batched", "hmmlearn"):
            raise LapsimError(f"KeypointModel: hmm_backend must be 'batched' or 'hmmlearn', got {self.hmm_backend!r}")
        if not 0 <= self.bakis_skip < 1:
            raise LapsimError(f"KeypointModel: bakis_skip must be in [0, 1), got {self.bakis_skip!r}")
        if not self.emission_floor > 0:
            raise LapsimError(f"KeypointModel: emission_floor must be > 0, got {self.emission_floor!r}")
        if self.smoothing_unit not in ("second", "sample"):
            raise LapsimError(f"KeypointModel: smoothing_unit must be 'second' or 'sample', got {self.smoothing_unit!r}")
        if self.rate is not None and not (np.isfinite(self.rate) and self.rate > 0):
            raise LapsimError(f"KeypointModel: rate must be a positive number of Hz or None, got {self.rate!r}")
        if self.standardize not in ("pose", "dim", "none"):
            raise LapsimError(f"KeypointModel: standardize must be 'pose', 'dim' or 'none', got {self.standardize!r}")
        if self.max_gap_factor is not None and not (np.isfinite(self.max_gap_factor) and self.max_gap_factor >= 1):
            raise LapsimError(f"KeypointModel: max_gap_factor must be >= 1 or None, got {self.max_gap_factor!r}")
        if not (np.isfinite(self.weight_eps) and self.weight_eps > 0):
            raise LapsimError(f"KeypointModel: weight_eps must be > 0, got {self.weight_eps!r}")
        if self.dtw_window is not None and not 0 < self.dtw_window <= 1:
            raise LapsimError(f"KeypointModel: dtw_window must be a fraction in (0, 1] or None, got {self.dtw_window!r}")

    def _prepare(self, demos) -> tuple[list[np.ndarray], dict, list[list[dict]]]:
        arrays, info = demo_arrays(demos, arm=self.arm, space=self.space)
        if len(arrays) < 2:
            raise LapsimError(f"KeypointModel: needs at least 2 demonstrations, got {len(arrays)}")
        widths = {a.shape[1] for a in arrays}
        if len(widths) != 1:
            detail = ", ".join(f"{k}: {a.shape[1]}" for k, a in enumerate(arrays))
            raise LapsimError(f"KeypointModel: the demonstrations have different dimensions ({detail})")
        repaired, reports = [], []
        for k, a in enumerate(arrays):
            if a.shape[0] < 10:
                raise LapsimError(f"demonstration {k}: only {a.shape[0]} samples; at least 10 are needed")
            x, rep = interpolate_nans(a, self.nan_method, name=f"demonstration {k}")
            if np.all(np.ptp(x, axis=0) == 0):
                raise LapsimError(f"demonstration {k}: constant signal (no motion in any dimension); drop it")
            repaired.append(x)
            reports.append(rep)
        return repaired, info, reports

    def _kmeans(self, Y: np.ndarray, k: int, seed: int) -> KMeans:
        if Y.shape[0] < k:
            raise LapsimError(f"KeypointModel: {k} clusters asked for but only {Y.shape[0]} samples in all")
        rng = np.random.default_rng(seed)
        fit_on = Y
        if self.kmeans_max_samples is not None and Y.shape[0] > self.kmeans_max_samples:
            fit_on = Y[np.sort(rng.choice(Y.shape[0], self.kmeans_max_samples, replace=False))]
        km = KMeans(n_clusters=k, n_init=self.kmeans_n_init, max_iter=self.kmeans_max_iter,
                    random_state=int(rng.integers(2**31 - 1)))
        km.fit(fit_on)
        return km

    # -- fit ---------------------------------------------------------------------------------------------
    def fit(self, demos, y=None) -> "KeypointModel":
        """Learn the generalized trajectory from ``demos`` (list of (T_k, D) arrays, NaN allowed, or a set)."""
        self._check_params()
        if self.n_threads is None:
            return self._fit(demos)
        with threadpool_limits(limits=int(self.n_threads)):
            return self._fit(demos)

    def _fit(self, demos) -> "KeypointModel":
        timings: dict[str, float] = {}
        ss = np.random.SeedSequence(self.random_state)
        seed_kp, seed_sym = (int(s.generate_state(1)[0]) for s in ss.spawn(2))

        # 1. preprocessing --------------------------------------------------------------------------------
        t0 = time.perf_counter()
        X, info, reports = self._prepare(demos)
        if info["rate"] is None:
            info["rate"] = None if self.rate is None else float(self.rate)
        elif self.rate is not None and float(self.rate) != info["rate"]:
            raise LapsimError(f"KeypointModel: rate={self.rate} Hz but the demonstration set says {info['rate']} Hz")
        smoothing_rate = info["rate"] if info["rate"] is not None else DEFAULT_RATE
        M, D = len(X), X[0].shape[1]
        lengths = np.array([x.shape[0] for x in X], dtype=np.int64)
        bounds = np.r_[0, np.cumsum(lengths)]
        pooled = np.concatenate(X, axis=0)
        scale = _feature_scale(pooled, self.standardize)
        if self.pca:
            mean = pooled.mean(axis=0)
            Z = (pooled - mean) / scale
            cov = np.cov(Z, rowvar=False).reshape(D, D)
            evals, evecs = np.linalg.eigh(cov)
            order = np.argsort(evals)[::-1]
            evals, evecs = evals[order], evecs[:, order]
            flip = np.sign(evecs[np.argmax(np.abs(evecs), axis=0), np.arange(D)])
            evecs = evecs * np.where(flip == 0, 1.0, flip)
            nc = D if self.n_components is None else min(int(self.n_components), D)
            components = evecs[:, :nc]
            explained = np.clip(evals[:nc], 0.0, None)
            Ypool = Z @ components
        else:
            mean, components, explained = np.zeros(D), np.eye(D), np.zeros(0)
            Ypool = pooled / scale
        Y = [Ypool[bounds[k] : bounds[k + 1]] for k in range(M)]
        timings["preprocessing"] = time.perf_counter() - t0

        # 2. initial key points ---------------------------------------------------------------------------
        t0 = time.perf_counter()
        km_kp = self._kmeans(Ypool, self.n_keypoint_clusters, seed_kp)
        labels = km_kp.predict(Ypool)
        initial = [label_keypoints(labels[bounds[k] : bounds[k + 1]], self.min_dwell) for k in range(M)]
        timings["initial_keypoints"] = time.perf_counter() - t0

        # 3. discretisation into observation symbols -------------------------------------------------------
        t0 = time.perf_counter()
        km_sym = self._kmeans(Ypool, self.n_symbols, seed_sym)
        symbols_pool = km_sym.predict(Ypool)
        sq = np.sum((Ypool - km_sym.cluster_centers_[symbols_pool]) ** 2, axis=1)
        distortions = np.array([sq[bounds[k] : bounds[k + 1]].mean() for k in range(M)])
        symbols = [symbols_pool[bounds[k] : bounds[k + 1]] for k in range(M)]
        e = int(np.argmin(distortions))
        timings["hmm_discretization"] = time.perf_counter() - t0

        # 4. HMM training and inference --------------------------------------------------------------------
        t0 = time.perf_counter()
        kp_e = initial[e]
        if kp_e.size == 0:
            raise LapsimError(
                f"KeypointModel: the minimum-distortion demonstration ({e}) has no key points "
                "(its k-means label never changes); use more clusters or a smaller min_dwell"
            )
        n_states = kp_e.size + 1
        durations = np.diff(np.r_[0, kp_e, lengths[e]])
        pi, A0, B0 = bakis_init(durations, symbols[e], self.n_symbols, self.bakis_skip, self.emission_floor)
        if self.hmm_backend == "batched":
            A, B, history = bakis_baum_welch(symbols, pi, A0, B0, self.hmm_n_iter, self.hmm_tol, self.emission_floor,
                                             self.end_state)
            paths, _ = bakis_viterbi(symbols, pi, A, B, self.end_state)
            loglik = bakis_forward(symbols, pi, A, B, self.end_state)
            n_iter_done = len(history)
        else:
            A, B, history, paths, loglik, n_iter_done = self._hmmlearn(symbols, lengths, pi, A0, B0)
        keypoints = np.stack([state_keypoints(s, n_states) for s in paths])
        state_durations = np.stack([np.bincount(s, minlength=n_states) for s in paths]).astype(np.float64)
        timings["hmm_training_inference"] = time.perf_counter() - t0

        # 5. DTW alignment ---------------------------------------------------------------------------------
        t0 = time.perf_counter()
        r = int(np.argmax(loglik / lengths))
        T_avg = int(round(lengths.mean()))
        L_r = int(lengths[r])
        # DTW of every demonstration to the reference: u[k] = matched reference time of every sample of k,
        # rho[k] = samples of k matched to every reference sample (fractional, sums to len(k))
        u_all, rho = [], np.zeros((M, L_r))
        for k in range(M):
            if k == r:
                u, wk = np.arange(L_r, dtype=np.float64), np.ones(L_r)
            else:
                w = None
                if self.dtw_window is not None:
                    w = max(1, int(np.ceil(self.dtw_window * max(lengths[k], L_r))))
                path = warping_path(Y[r], Y[k], window=w)
                cnt = np.bincount(path[:, 1], minlength=lengths[k]).astype(np.float64)
                u = np.bincount(path[:, 1], weights=path[:, 0].astype(float), minlength=lengths[k]) / cnt
                wk = np.bincount(path[:, 0], weights=1.0 / cnt[path[:, 1]], minlength=L_r)
            u_all.append(u)
            rho[k] = wk
        # the reference's states (its Viterbi segments), each re-timed to its average duration over all
        # demonstrations: tau_i = mean_k (samples of k matched to the reference's state-i samples)
        ref_states = paths[r]
        tau = np.bincount(ref_states, weights=rho.mean(axis=0), minlength=n_states)
        entry_avg = np.cumsum(np.r_[0.0, tau[:-1]])  # average entry time of every state, samples
        stretch = (T_avg - 1) / max(tau.sum() - 1, 1e-12)
        ref_kp = keypoints[r]
        have = ref_kp >= 0
        knots_src = np.r_[0.0, ref_kp[have].astype(float), L_r - 1.0]
        knots_dst = np.r_[0.0, entry_avg[1:][have] * stretch, T_avg - 1.0]
        knots_src, knots_dst = _monotone_knots(knots_src, knots_dst)
        n_sets = n_states + 1
        times = np.full((M, n_sets), np.nan)
        values = np.full((M, n_sets, D), np.nan)
        tmaps = []  # aligned time of every sample of every demonstration
        for k in range(M):
            tmap = np.interp(u_all[k], knots_src, knots_dst)
            tmaps.append(tmap)
            idx = np.r_[0, keypoints[k], lengths[k] - 1]
            ok = idx >= 0
            times[k, ok] = tmap[idx[ok]]
            values[k, ok] = X[k][idx[ok]]
        times[:, 0], times[:, -1] = 0.0, T_avg - 1.0
        timings["dtw_alignment"] = time.perf_counter() - t0

        # 6. weighting and interpolation -------------------------------------------------------------------
        t0 = time.perf_counter()
        present = ~np.isnan(times)
        rmse = np.full(n_sets, np.nan)
        for j in range(n_sets):
            v = values[present[:, j], j] / scale  # in the units of the scores (see the module docstring)
            if v.shape[0] >= 2:
                rmse[j] = np.sqrt(np.mean(np.sum((v - v.mean(axis=0)) ** 2, axis=1)))
        med = float(np.nanmedian(rmse)) if np.any(~np.isnan(rmse)) else 1.0
        rmse_f = np.where(np.isnan(rmse), med, rmse)
        eps0 = self.weight_eps * med if med > 0 else 1.0
        wts = 1.0 / (rmse_f**2 + eps0**2)
        used = present.any(axis=0)
        wts = wts / wts[used].mean()
        if self.smoothing_lam is not None:
            lam = float(self.smoothing_lam)
        elif self.smoothing_unit == "sample":
            lam = csaps_lam(self.smoothing)
        else:  # p given for t in seconds: int f''(t_s)^2 dt_s = rate^3 int f''(t_n)^2 dt_n (t_n = samples)
            lam = csaps_lam(self.smoothing) * smoothing_rate**3
        fill_t, fill_v, _ = self._fill_gaps(times, values, tmaps, X)
        fill_w = np.full(fill_t.size, float(np.median(wts[used])))
        pts_w = np.r_[np.broadcast_to(wts, times.shape)[present], fill_w]
        pts_t = np.r_[times[present], fill_t]
        pts_v = np.concatenate([values[present], fill_v], axis=0)
        gen = _smoothing_spline(pts_t, pts_v, pts_w, lam, np.arange(T_avg, dtype=np.float64))
        timings["weighting_interpolation"] = time.perf_counter() - t0
        timings["total"] = float(sum(timings[s] for s in STAGES))

        # fitted state --------------------------------------------------------------------------------------
        self.n_demos_, self.n_features_in_, self.lengths_, self.n_samples_avg_ = M, D, lengths, T_avg
        self.nan_reports_ = reports
        self.mean_, self.components_, self.explained_variance_ = mean, components, explained
        self.scale_ = scale
        self.keypoint_centers_, self.symbol_centers_ = km_kp.cluster_centers_, km_sym.cluster_centers_
        self.initial_keypoints_ = initial
        self.distortions_, self.min_distortion_index_ = distortions, e
        self.n_states_, self.startprob_, self.transmat_, self.emissionprob_ = n_states, pi, A, B
        self.hmm_loglik_history_, self.hmm_n_iter_ = np.asarray(history, dtype=np.float64), int(n_iter_done)
        self.loglik_, self.reference_index_ = np.asarray(loglik, dtype=np.float64), r
        self.keypoints_, self.state_durations_, self.mean_state_durations_ = keypoints, state_durations, tau
        self.reference_times_ = np.stack([knots_src, knots_dst])
        self.aligned_keypoint_times_, self.keypoint_values_ = times, values
        self.keypoint_rmse_, self.weights_, self.smoothing_lam_ = rmse, wts, lam
        self.smoothing_rate_ = float(smoothing_rate)
        self.generalized_trajectory_ = gen
        self.rate_ = info["rate"]
        self.feature_names_ = info["feature_names"]
        self.space_, self.arm_, self.reference_quat_ = info["space"], info["arm"], info["reference_quat"]
        self.timings_ = timings
        return self

    def _fill_gaps(self, times, values, tmaps, X):
        """Extra sites inside every demonstration's long gaps between its aligned key points (module docstring).

        Returns ``(fill_times, fill_values, h)``: 1-D times, (n, D) values, and the typical key-point spacing h.
        """
        D = values.shape[2]
        empty = (np.zeros(0), np.zeros((0, D)), float("nan"))
        if self.max_gap_factor is None:
            return empty
        have = np.isfinite(times)
        n_have = have.sum(axis=0)
        centre = np.sort(np.where(have, times, 0.0).sum(axis=0)[n_have > 0] / n_have[n_have > 0])
        steps = np.diff(centre)
        steps = steps[steps > 0]
        if steps.size == 0:
            return empty
        h = float(np.median(steps))
        limit = self.max_gap_factor * h
        grid = np.arange(h, centre[-1] - 0.5 * h, h)  # one common grid, so that no two sites are closer than h
        ft, fv = [], []
        for k in range(times.shape[0]):
            tk = np.unique(times[k][np.isfinite(times[k])])
            inside = np.zeros(grid.size, dtype=bool)
            for a, b in zip(tk[:-1], tk[1:]):
                if b - a > limit:
                    inside |= (grid > a + 0.5 * h) & (grid < b - 0.5 * h)
            if not inside.any():
                continue
            new_t = grid[inside]
            # the demonstration's value at each aligned time (its time map is non-decreasing; ties broken by order)
            tm = tmaps[k] + 1e-9 * np.arange(tmaps[k].size)
            ft.append(new_t)
            fv.append(np.stack([np.interp(new_t, tm, X[k][:, d]) for d in range(D)], axis=1))
        if not ft:
            return (np.zeros(0), np.zeros((0, D)), h)
        return np.concatenate(ft), np.concatenate(fv, axis=0), h

    def _hmmlearn(self, symbols, lengths, pi, A0, B0):
        from hmmlearn.hmm import CategoricalHMM

        n = A0.shape[0]
        hmm = CategoricalHMM(n_components=n, n_features=self.n_symbols, emissionprob_prior=1.0 + self.emission_floor,
                             n_iter=self.hmm_n_iter, tol=self.hmm_tol * float(np.sum(lengths)), params="te",
                             init_params="", implementation="scaling", random_state=self.random_state)
        hmm.startprob_, hmm.transmat_, hmm.emissionprob_ = pi, A0, B0
        obs = np.concatenate(symbols)[:, None]
        log = logging.getLogger("hmmlearn.base")  # its "degenerate solution" parameter-count warning
        level = log.level
        log.setLevel(logging.ERROR)
        try:
            hmm.fit(obs, lengths)
        finally:
            log.setLevel(level)
        if self.end_state:  # hmmlearn cannot constrain the last state: decode and score with our code
            paths, _ = bakis_viterbi(symbols, pi, hmm.transmat_, hmm.emissionprob_, True)
            loglik = bakis_forward(symbols, pi, hmm.transmat_, hmm.emissionprob_, True)
        else:
            paths = [hmm.decode(s[:, None], algorithm="viterbi")[1] for s in symbols]
            loglik = np.array([hmm.score(s[:, None]) for s in symbols])
        # hmmlearn's monitor keeps the last two log-likelihoods only
        return (hmm.transmat_.copy(), hmm.emissionprob_.copy(), list(hmm.monitor_.history), paths, loglik,
                hmm.monitor_.iter)

    # -- results -----------------------------------------------------------------------------------------
    @property
    def generalized_time_(self) -> np.ndarray:
        """Time of every sample of the generalized trajectory: seconds if the rate is known, else samples."""
        self._check_fitted()
        t = np.arange(self.n_samples_avg_, dtype=np.float64)
        return t / self.rate_ if self.rate_ else t

    def generalized_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Tip space only: the generalized trajectory as positions (T, 3) m and unit quaternions (T, 4) wxyz."""
        self._check_fitted()
        if self.space_ != "tip" or self.reference_quat_ is None:
            raise LapsimError("KeypointModel.generalized_pose: the model was not fitted on tip poses of a demonstration set")
        from scipy.spatial.transform import Rotation

        g = np.asarray(self.generalized_trajectory_)
        r = Rotation.from_quat(np.asarray(self.reference_quat_), scalar_first=True) * Rotation.from_rotvec(g[:, 3:6])
        return g[:, :3].copy(), r.as_quat(scalar_first=True, canonical=True)

    def to_hmmlearn(self):
        """The fitted HMM as an ``hmmlearn.hmm.CategoricalHMM`` (for scoring or sampling outside lapsim)."""
        self._check_fitted()
        from hmmlearn.hmm import CategoricalHMM

        hmm = CategoricalHMM(n_components=self.n_states_, n_features=self.n_symbols, init_params="",
                             implementation="scaling")
        hmm.startprob_, hmm.transmat_, hmm.emissionprob_ = self.startprob_, self.transmat_, self.emissionprob_
        return hmm

    def symbols(self, x) -> np.ndarray:
        """Observation symbols of one trajectory (T, D) (NaN interpolated) under the fitted PCA and codebook."""
        self._check_fitted()
        a, _ = interpolate_nans(x, self.nan_method, name="trajectory")
        a = a[:, None] if a.ndim == 1 else a
        if a.shape[1] != self.n_features_in_:
            raise LapsimError(f"trajectory has {a.shape[1]} dimensions, the model {self.n_features_in_}")
        from sklearn.metrics import pairwise_distances_argmin

        return pairwise_distances_argmin(((a - self.mean_) / self.scale_) @ self.components_, self.symbol_centers_)

    def _check_fitted(self) -> None:
        if not hasattr(self, "generalized_trajectory_"):
            raise LapsimError("KeypointModel: not fitted yet; call fit(demos) first")

    # -- persistence -------------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the fitted model as plain data (npz + JSON header, schema-versioned)."""
        self._check_fitted()
        arrays = {name: np.asarray(getattr(self, name)) for name in _ARRAY_ATTRS}
        for name in _RAGGED_ATTRS:
            parts = getattr(self, name)
            arrays[name + "data"] = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
            arrays[name + "lengths"] = np.array([len(p) for p in parts], dtype=np.int64)
        scalars = {}
        for name in _SCALAR_ATTRS:
            v = getattr(self, name)
            scalars[name] = v.item() if isinstance(v, np.generic) else v
        params = {}
        for key, v in self.get_params().items():
            v = v.item() if isinstance(v, np.generic) else v
            if not (v is None or isinstance(v, (bool, int, float, str))):
                raise LapsimError(f"KeypointModel.save: parameter {key!r} = {v!r} cannot be stored as plain data")
            params[key] = v
        meta = {"params": params, "fitted": scalars}
        return save_model(path, MODEL_KIND, arrays, meta)

    @classmethod
    def load(cls, path: str | Path) -> "KeypointModel":
        """Read a model written by :meth:`save`."""
        arrays, meta, _ = load_model(path, MODEL_KIND)
        try:
            model = cls(**meta["params"])
            for name in _ARRAY_ATTRS:
                setattr(model, name, arrays[name])
            for name in _RAGGED_ATTRS:
                data, lens = arrays[name + "data"], arrays[name + "lengths"]
                setattr(model, name, list(np.split(data, np.cumsum(lens)[:-1])))
            for name in _SCALAR_ATTRS:
                setattr(model, name, meta["fitted"][name])
        except (KeyError, TypeError) as exc:
            raise LapsimError(f"{path}: keypoints model is missing field {exc}") from None
        return model


def _feature_scale(pooled: np.ndarray, how) -> np.ndarray:
    """Divisor of every dimension before PCA (see the module docstring, "Units")."""
    D = pooled.shape[1]
    sd = pooled.std(axis=0)
    if how == "none":
        return np.ones(D)
    if how == "dim" or (how == "pose" and D != 6):
        return np.where(sd > 0, sd, 1.0)
    groups = (slice(0, 3), slice(3, 6))  # "pose": positions and rotation vectors, one scale per group
    out = np.ones(D)
    for g in groups:
        v = float(np.sqrt(np.mean(sd[g] ** 2)))
        out[g] = v if v > 0 else 1.0
    return out


def _monotone_knots(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep the knots of a piecewise-linear time map that are strictly increasing in both coordinates."""
    ks, kd = [src[0]], [dst[0]]
    for a, b in zip(src[1:-1], dst[1:-1]):
        if ks[-1] < a < src[-1] and kd[-1] < b < dst[-1]:
            ks.append(a)
            kd.append(b)
    ks.append(src[-1])  # always end at the last sample
    kd.append(dst[-1])
    return np.array(ks), np.array(kd)
