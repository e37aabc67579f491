"""Scores of a GMR model: the RMS error of the paper's Eq. 14, per dimension, in display units, and by
leave-one-out.

Eq. 14: RMS = sqrt( 1 / (M N) sum_j sum_i (X_hat_s,i - X_s,i)^2 ) over the M demonstrations after DTW
(aligned on the model's time base, N samples each). With several dimensions the squares are averaged over
the dimensions as well (``rms_error`` divides by M N D), so that the figure is in the unit of one joint, as
the paper's Table 1 (degrees over the rotational joints).

Rotational joints (unit "rad", or a name ending in pitch, yaw, roll, handle, jaw) are reported in degrees,
translations (unit "m", or a name ending in insertion, translation, x, y, z) in millimetres.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from lapsim.errors import LapsimError
from lapsim.learn import dtw as _dtw
from lapsim.learn.sequences import check_demonstrations

__all__ = ["rms_error", "per_dimension_rms", "dimension_kinds", "rms_report", "align_to_model", "leave_one_out",
           "dtw_rmse", "mean_dtw_rmse", "linear_time_mean", "relative_score", "best_single_demo_score",
           "generalization_scores", "eq14_rms", "align_to_reference", "paired_comparison"]

_ROT_SUFFIX = ("pitch", "yaw", "roll", "handle", "jaw")
_LIN_SUFFIX = ("insertion", "translation", "tip_x", "tip_y", "tip_z")


def _aligned_array(aligned) -> np.ndarray:
    a = np.asarray(aligned, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3:
        raise LapsimError(f"RMS: aligned demonstrations must be (M, N, D), got shape {a.shape}")
    return a


def _errors(mean, aligned, dims: Sequence[int] | None) -> np.ndarray:
    """(M, N, d) generalized minus demonstrated, over the chosen dimensions (checked shapes)."""
    a = _aligned_array(aligned)
    mu = np.asarray(mean, dtype=np.float64)
    if mu.shape != a.shape[1:]:
        raise LapsimError(f"RMS: generalized trajectory {mu.shape} does not match demonstrations {a.shape[1:]}")
    err = a - mu[None]
    if dims is not None:
        err = err[:, :, list(dims)]
    if err.size == 0:
        raise LapsimError("RMS: no dimension selected")
    return err


def rms_error(mean, aligned, dims: Sequence[int] | None = None) -> float:
    """Eq. 14: RMS of (generalized - demonstrated) over demonstrations, samples and the chosen dimensions."""
    return float(np.sqrt(np.mean(_errors(mean, aligned, dims) ** 2)))


def per_dimension_rms(mean, aligned) -> np.ndarray:
    """RMS of every dimension over demonstrations and samples, (D,)."""
    a = _aligned_array(aligned)
    mu = np.asarray(mean, dtype=np.float64)
    if mu.shape != a.shape[1:]:
        raise LapsimError(f"RMS: generalized trajectory {mu.shape} does not match demonstrations {a.shape[1:]}")
    return np.sqrt(np.mean((a - mu[None]) ** 2, axis=(0, 1)))


def dimension_kinds(names: Sequence[str], units: Sequence[str] | None = None) -> list[str]:
    """'rotational', 'translation' or 'other' for every dimension, from its unit (preferred) or its name."""
    out = []
    for i, n in enumerate(names):
        u = (units[i] if units is not None and i < len(units) else "") or ""
        base = str(n).lower().rsplit("/", 1)[-1]
        if u == "rad":
            out.append("rotational")
        elif u == "m":
            out.append("translation")
        elif base.endswith(_ROT_SUFFIX):
            out.append("rotational")
        elif base.endswith(_LIN_SUFFIX) or base in ("x", "y", "z"):
            out.append("translation")
        else:
            out.append("other")
    return out


def rms_report(mean, aligned, names: Sequence[str], units: Sequence[str] | None = None) -> dict[str, Any]:
    """Eq. 14 over the rotational joints in degrees and over the translations in mm, and per dimension."""
    per = per_dimension_rms(mean, aligned)
    if len(names) != per.size:
        raise LapsimError(f"RMS: {len(names)} names for {per.size} dimensions")
    kinds = dimension_kinds(names, units)
    rot = [i for i, k in enumerate(kinds) if k == "rotational"]
    lin = [i for i, k in enumerate(kinds) if k == "translation"]
    per_dim = {}
    for i, n in enumerate(names):
        if kinds[i] == "rotational":
            per_dim[str(n)] = {"rms": float(math.degrees(per[i])), "unit": "deg"}
        elif kinds[i] == "translation":
            per_dim[str(n)] = {"rms": float(per[i] * 1000.0), "unit": "mm"}
        else:
            per_dim[str(n)] = {"rms": float(per[i]), "unit": (units[i] if units else "") or ""}
    return {
        "rotational_deg": float(math.degrees(rms_error(mean, aligned, rot))) if rot else None,
        "translation_mm": float(rms_error(mean, aligned, lin) * 1000.0) if lin else None,
        "all": rms_error(mean, aligned),
        "per_dimension": per_dim,
    }


def align_to_model(model, x, labels=None) -> np.ndarray:
    """A new demonstration (T, D) aligned to a fitted GMRModel's time base: per-subtask DTW (labels) against
    the model's generalized trajectory, on the model's standardized scale. Returns (N, D)."""
    from lapsim.learn.gmr import GMRModel

    if not isinstance(model, GMRModel) or not hasattr(model, "priors_"):
        raise LapsimError("align_to_model: needs a fitted GMRModel")
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    D = model.means_.shape[1] - 1
    if a.ndim != 2 or a.shape[1] != D:
        raise LapsimError(f"align_to_model: demonstration has shape {a.shape}, the model has {D} dimensions")
    if not np.all(np.isfinite(a)):
        raise LapsimError("align_to_model: demonstration has NaN or infinite values")
    lab = np.zeros(a.shape[0], dtype=np.int64) if labels is None else np.asarray(labels).astype(np.int64)
    if lab.shape != (a.shape[0],):
        raise LapsimError(f"align_to_model: labels have shape {lab.shape}, expected ({a.shape[0]},)")
    mean, _ = model.predict()
    ref_lab = np.asarray(model.ref_labels_)
    if labels is None:
        ref_lab = np.zeros_like(ref_lab)
    out = np.empty_like(mean)
    s = model.scale_
    for k in np.unique(ref_lab):
        sr = np.nonzero(ref_lab == k)[0]
        sm = np.nonzero(lab == k)[0]
        if sm.size == 0:
            raise LapsimError(f"align_to_model: the demonstration has no sample of subtask {int(k)}")
        seg_r = slice(int(sr[0]), int(sr[-1]) + 1)
        seg_m = slice(int(sm[0]), int(sm[-1]) + 1)
        path = _dtw.warping_path(mean[seg_r] / s, a[seg_m] / s)
        out[seg_r] = _dtw.warp_onto(path, a[seg_m], seg_r.stop - seg_r.start)
    return out


def leave_one_out(demos, labels=None, rate: float | None = None, times=None, *, names=None, units=None,
                  **params) -> dict[str, Any]:
    """Fit on all demonstrations but one, align the left-out one to the model (DTW), score it (Eq. 14).

    ``demos``, ``labels``, ``rate``/``times``: as :meth:`GMRModel.fit` (a demonstration set goes through
    :func:`lapsim.learn.adapters.demoset_arrays`). ``params`` go to GMRModel. Returns {"per_demo":
    [rms_report, ...], "rotational_deg": mean, "translation_mm": mean, "all": mean, "K": [K of each fit]}.
    """
    from lapsim.learn.gmr import GMRModel

    X, L, T = check_demonstrations(demos, labels, rate, times)
    M = len(X)
    if M < 3:
        raise LapsimError(f"leave-one-out: needs at least 3 demonstrations (2 to fit, 1 to score), got {M}")
    D = X[0].shape[1]
    names = list(names) if names is not None else [f"x{d}" for d in range(D)]
    reports, Ks = [], []
    for k in range(M):
        idx = [j for j in range(M) if j != k]
        model = GMRModel(**params).fit([X[j] for j in idx], [L[j] for j in idx], times=[T[j] for j in idx],
                                       names=names, units=units)
        al = align_to_model(model, X[k], L[k])
        mean, _ = model.predict()
        reports.append(rms_report(mean, al[None], names, units))
        Ks.append(model.K_)

    def avg(key):
        vals = [r[key] for r in reports if r[key] is not None]
        return float(np.mean(vals)) if vals else None

    return {"per_demo": reports, "rotational_deg": avg("rotational_deg"), "translation_mm": avg("translation_mm"),
            "all": avg("all"), "K": Ks}


# ------------------------------------------------------------------------------- generalization scores
# DTW-RMSE of a trajectory x (n, D) against a demonstration y (m, D): the optimal DTW path P (squared-Euclidean
# local cost, lapsim.learn.dtw) and sqrt( sum_{(i, j) in P} ||x_i - y_j||^2 / (|P| D) ): the RMS, per dimension,
# of the matched differences, in the units of the data. The score of a generalized trajectory is the mean of
# its DTW-RMSE against every demonstration; the relative score divides it by the same mean for the plain mean
# of the linearly time-normalised demonstrations (< 1: better than that naive mean).


def _series(x, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] == 0:
        raise LapsimError(f"{what}: expected a (T, D) array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise LapsimError(f"{what}: contains NaN or infinite values")
    return a


def dtw_rmse(x, y, window: int | None = None) -> float:
    """RMS (per dimension) of the differences matched by the optimal DTW path between ``x`` and ``y``."""
    a, b = _series(x, "dtw_rmse x"), _series(y, "dtw_rmse y")
    path = _dtw.warping_path(a, b, window=window)
    cost = _dtw.path_cost(path, a, b)
    return float(math.sqrt(cost / (path.shape[0] * a.shape[1])))


def mean_dtw_rmse(trajectory, demos, window: int | None = None) -> float:
    """Mean DTW-RMSE of ``trajectory`` against every demonstration of ``demos``."""
    if len(demos) == 0:
        raise LapsimError("mean_dtw_rmse: no demonstrations")
    return float(np.mean([dtw_rmse(trajectory, d, window) for d in demos]))


def linear_time_mean(demos, n_samples: int | None = None) -> np.ndarray:
    """The naive mean: every demonstration linearly resampled onto normalised time [0, 1] with ``n_samples``
    samples (default: the mean length, rounded) and averaged sample by sample."""
    X = [_series(d, f"demonstration {k}") for k, d in enumerate(demos)]
    if len(X) == 0:
        raise LapsimError("linear_time_mean: no demonstrations")
    if len({x.shape[1] for x in X}) != 1:
        raise LapsimError("linear_time_mean: the demonstrations have different dimensions")
    n = int(round(np.mean([x.shape[0] for x in X]))) if n_samples is None else int(n_samples)
    u = np.linspace(0.0, 1.0, n)
    out = np.zeros((n, X[0].shape[1]))
    for x in X:
        s = np.linspace(0.0, 1.0, x.shape[0])
        out += np.stack([np.interp(u, s, x[:, d]) for d in range(x.shape[1])], axis=1)
    return out / len(X)


def relative_score(trajectory, demos, window: int | None = None) -> float:
    """mean_dtw_rmse(trajectory) / mean_dtw_rmse(linear_time_mean(demos)) (< 1: better than the naive mean)."""
    return mean_dtw_rmse(trajectory, demos, window) / mean_dtw_rmse(linear_time_mean(demos), demos, window)


def best_single_demo_score(demos, window: int | None = None) -> tuple[float, int]:
    """The lowest mean DTW-RMSE of one demonstration against all the others, and its index."""
    if len(demos) < 2:
        raise LapsimError("best_single_demo_score: needs at least 2 demonstrations")
    scores = [mean_dtw_rmse(d, [e for j, e in enumerate(demos) if j != k], window) for k, d in enumerate(demos)]
    k = int(np.argmin(scores))
    return float(scores[k]), k


def generalization_scores(trajectory, demos, template=None, window: int | None = None) -> dict[str, Any]:
    """Every score of one generalized trajectory: its mean DTW-RMSE, the naive mean's, their ratio
    (``relative``), the best single demonstration's (against the others), and with a known ``template`` the
    DTW-RMSE of the trajectory and of the naive mean to it."""
    naive = linear_time_mean(demos)
    own = mean_dtw_rmse(trajectory, demos, window)
    base = mean_dtw_rmse(naive, demos, window)
    best, k = best_single_demo_score(demos, window)
    out: dict[str, Any] = {"dtw_rmse": own, "naive_dtw_rmse": base, "relative": own / base,
                           "best_demo_dtw_rmse": best, "best_demo": k}
    if template is not None:
        out["template_dtw_rmse"] = dtw_rmse(trajectory, template, window)
        out["naive_template_dtw_rmse"] = dtw_rmse(naive, template, window)
    return out


# ------------------------------------------------------------------------------- Eq. 14 as written, reference
# alignment, paired comparisons


def eq14_rms(mean, aligned, dims: Sequence[int] | None = None) -> float:
    """Eq. 14 as paper 000 writes it: sqrt( 1/(M N) sum_j sum_i ||X_hat_s,i - X_s,i||^2 ), the squared
    Euclidean norm over the chosen dimensions summed, divided by M N only (``rms_error`` also divides by the
    number of dimensions D: the two differ by a factor sqrt(D))."""
    err = _errors(mean, aligned, dims)
    return float(np.sqrt(np.sum(err**2) / (err.shape[0] * err.shape[1])))


def align_to_reference(model, reference, reference_labels, reference_times, x, labels, times) -> np.ndarray:
    """A held-out demonstration ``x`` (T, D) aligned as the training demonstrations were: per-subtask DTW onto
    the model's reference demonstration (``reference`` (N, D), the training demonstration
    ``model.reference_index_``), on the model's DTW scale (``model.scale_``) and window. Returns (N, D) on the
    model's time base. Unlike :func:`align_to_model`, the alignment does not see the model's mean, so it cannot
    lower the error it is scored with."""
    from lapsim.learn.gmr import GMRModel, align_demonstrations

    if not isinstance(model, GMRModel) or not hasattr(model, "priors_"):
        raise LapsimError("align_to_reference: needs a fitted GMRModel")
    ref = _series(reference, "align_to_reference reference")
    a = _series(x, "align_to_reference demonstration")
    if ref.shape != model.aligned_.shape[1:]:
        raise LapsimError(f"align_to_reference: reference has shape {ref.shape}, the model's time base is "
                          f"{model.aligned_.shape[1:]} (pass the training demonstration model.reference_index_)")
    if a.shape[1] != ref.shape[1]:
        raise LapsimError(f"align_to_reference: demonstration has {a.shape[1]} dimensions, the model {ref.shape[1]}")
    L = [np.asarray(reference_labels).astype(np.int64), np.asarray(labels).astype(np.int64)]
    if set(np.unique(L[1]).tolist()) != set(np.unique(L[0]).tolist()):
        raise LapsimError("align_to_reference: the demonstration and the reference have different subtasks")
    T = [np.asarray(reference_times, dtype=np.float64), np.asarray(times, dtype=np.float64)]
    out, _, _, _ = align_demonstrations([ref, a], L, T, scale=model.scale_, window=model.dtw_window, reference=0)
    return out[1]


def paired_comparison(a, b, *, factor: float = 1.0) -> dict[str, Any]:
    """Paired comparison of two methods' scores over the same folds or seeds (lower is better).

    d_f = b_f - a_f for every fold f where both exist. The difference *exceeds its spread* when
    |mean(d)| > ``factor`` * sd(d) (sample sd, ddof=1) with at least 2 pairs; otherwise it is *within
    spread*. Also the sign count (folds where a < b) and the two-sided exact sign-test p-value (ties dropped).
    Returns {"n", "mean_diff", "sd_diff", "a_better", "sign_p", "verdict"} with verdict "exceeds",
    "within spread" or "n/a" (fewer than 2 pairs); "better" ("a" | "b" | None) when it exceeds."""
    pairs = [(float(x), float(y)) for x, y in zip(a, b)
             if x is not None and y is not None and np.isfinite(x) and np.isfinite(y)]
    n = len(pairs)
    if n == 0:
        return {"n": 0, "mean_diff": None, "sd_diff": None, "a_better": 0, "sign_p": None, "verdict": "n/a",
                "better": None}
    d = np.array([y - x for x, y in pairs])
    mean = float(d.mean())
    sd = float(d.std(ddof=1)) if n > 1 else None
    pos, neg = int(np.sum(d > 0)), int(np.sum(d < 0))
    m = pos + neg
    if m:
        k = min(pos, neg)
        p = min(1.0, 2.0 * sum(math.comb(m, i) for i in range(k + 1)) / 2.0**m)
    else:
        p = 1.0
    if n < 2:
        verdict = "n/a"
    else:
        verdict = "exceeds" if abs(mean) > float(factor) * sd and mean != 0.0 else "within spread"
    better = None if verdict != "exceeds" else ("a" if mean > 0 else "b")
    return {"n": n, "mean_diff": mean, "sd_diff": sd, "a_better": pos, "sign_p": float(p), "verdict": verdict,
            "better": better}
