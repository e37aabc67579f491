"""Repair of missing samples (NaN) in a recorded trajectory, dimension by dimension.

The key-point paper (001, Sect. 2.1/3) interpolates the NaN points of every demonstration from the raw data
before anything else. :func:`interpolate_nans` does that per column of a ``(T, D)`` array:

- an *interior* gap (NaN samples with valid samples on both sides) is filled by interpolation in the sample
  index, ``"linear"`` (straight line between the two neighbours) or ``"cubic"`` (a not-a-knot cubic spline
  through every valid sample of that column, scipy's ``CubicSpline``);
- a *leading* or *trailing* gap (NaN up to the first / from the last valid sample) cannot be interpolated: it
  is filled with the nearest valid value (held constant) and reported with ``kind`` ``"leading"`` /
  ``"trailing"``;
- a column with no valid sample at all cannot be repaired: :class:`~lapsim.errors.LapsimError`.

Infinite values are refused (they are not "missing", they are wrong). Every repaired gap is reported as a
dict ``{"dimension": d, "start": i, "length": n, "kind": "interior" | "leading" | "trailing"}`` (plain JSON
types), in order of dimension, then start.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from lapsim.errors import LapsimError

__all__ = ["interpolate_nans", "nan_gaps"]

_METHODS = ("linear", "cubic")


def nan_gaps(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs of ``True`` in a 1-D boolean mask as ``(start, length)`` pairs."""
    m = np.asarray(mask, dtype=bool).ravel()
    if m.size == 0:
        return []
    d = np.diff(np.concatenate(([0], m.view(np.int8), [0])))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    return [(int(s), int(e - s)) for s, e in zip(starts, ends)]


def interpolate_nans(x, method: str = "linear", *, name: str = "trajectory") -> tuple[np.ndarray, list[dict]]:
    """Fill the NaN samples of ``x`` ((T,) or (T, D)); returns ``(x_repaired, report)``.

    ``x_repaired`` has the shape of ``x`` (float64, a new array; ``x`` is not modified). ``report`` lists
    the gaps repaired (see the module docstring). ``name`` is used in error messages (e.g. the file or the
    demonstration the array came from).
    """
    if method not in _METHODS:
        raise LapsimError(f"{name}: NaN interpolation method must be one of {_METHODS}, got {method!r}")
    try:
        arr = np.array(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise LapsimError(f"{name}: not a numeric array (ragged rows or non-numeric values)") from None
    squeeze = arr.ndim == 1
    if squeeze:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise LapsimError(f"{name}: expected shape (T,) or (T, D), got {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise LapsimError(f"{name}: empty array (shape {arr.shape})")
    if np.any(np.isinf(arr)):
        bad = np.argwhere(np.isinf(arr))[0]
        raise LapsimError(f"{name}: infinite value at sample {int(bad[0])}, dimension {int(bad[1])}")
    report: list[dict] = []
    t_all = np.arange(arr.shape[0], dtype=np.float64)
    for d in range(arr.shape[1]):
        col = arr[:, d]
        missing = np.isnan(col)
        if not missing.any():
            continue
        valid = np.flatnonzero(~missing)
        if valid.size == 0:
            raise LapsimError(f"{name}: dimension {d} is NaN in every sample; it cannot be interpolated")
        first, last = int(valid[0]), int(valid[-1])
        gaps = nan_gaps(missing)
        interior = [(s, n) for s, n in gaps if s > first and s + n - 1 < last]
        if interior:
            idx = np.concatenate([np.arange(s, s + n) for s, n in interior])
            if method == "cubic" and valid.size >= 2:
                col[idx] = CubicSpline(t_all[valid], col[valid])(t_all[idx])
            else:
                col[idx] = np.interp(t_all[idx], t_all[valid], col[valid])
        for s, n in gaps:
            if s + n - 1 < first:
                col[s : s + n] = col[first]
                kind = "leading"
            elif s > last:
                col[s : s + n] = col[last]
                kind = "trailing"
            else:
                kind = "interior"
            report.append({"dimension": d, "start": s, "length": n, "kind": kind})
    return (arr[:, 0] if squeeze else arr), report
