"""The weighted cubic smoothing spline of the key-point method (paper 001), with MATLAB ``csaps``'s smoothing
parameter ``p`` translated to scipy's ``lam``. See ``docs/learn/keypoints.md`` ("Smoothing factor").
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import make_smoothing_spline

from lapsim.errors import LapsimError

__all__ = ["csaps_lam", "smoothing_spline"]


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


def smoothing_spline(x, y, w, lam, t_eval):
    """Weighted cubic smoothing spline of every column of ``y`` (n, D) at sites ``x`` (n,), weights ``w``,
    scipy ``lam``, evaluated at ``t_eval``; sites closer than 1e-9 are merged (weighted mean, summed weight)."""
    xs, ys, ws = _merge_sites(x, y, w)
    if xs.size < 5:
        raise LapsimError(
            f"key-point spline: only {xs.size} distinct aligned key-point times (need >= 5); "
            "the demonstrations have too few key points (lower n_keypoint_clusters or min_dwell)"
        )
    # every column in one call: scipy builds the banded system once per site set (its per-site Python loop was
    # 6/7 of the cost with one call per column); the same numbers as column by column
    return make_smoothing_spline(xs, ys, w=ws, lam=lam)(t_eval).reshape(t_eval.size, ys.shape[1])
