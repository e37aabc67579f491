"""Checks of sequence inputs shared by the estimators and their scores (one LapsimError naming the
demonstration, the field and the problem)."""

from __future__ import annotations

import numpy as np

from lapsim.errors import LapsimError

__all__ = ["check_demonstrations", "check_sequences"]


def _first_bad_block(bad: np.ndarray) -> tuple[int, int]:
    rows = np.nonzero(bad.any(axis=1))[0]
    start = int(rows[0])
    end = start
    while end + 1 < bad.shape[0] and bad[end + 1].any():
        end += 1
    return start, end


def check_demonstrations(demos, labels=None, rate=None, times=None):
    """Labelled demonstrations for GMR and its scores: ``(X, L, T)``, lists of (T_k, D) float arrays, (T_k,)
    int labels (non-decreasing; None: one subtask) and (T_k,) times in s from each first sample (from
    ``times`` or ``rate``). A LapsimError names the demonstration and field of the first problem."""
    if not isinstance(demos, (list, tuple)):
        if isinstance(demos, np.ndarray) and demos.ndim == 3:
            demos = list(demos)
        else:
            raise LapsimError("GMR: demonstrations must be a list of (T_k, D) arrays (a demonstration set: fit_demoset)")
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


def check_sequences(seqs, name: str, n_features: int | None = None) -> list[np.ndarray]:
    """A sequence of finite (T_k, D) float arrays of one width (``n_features`` when given), named ``name``."""
    if isinstance(seqs, np.ndarray) and seqs.ndim == 2:
        raise LapsimError(f"{name}: expected a sequence of (T_k, D) arrays, got one 2-D array; wrap it in a list")
    try:
        items = list(seqs)
    except TypeError:
        raise LapsimError(f"{name}: expected a sequence of (T_k, D) arrays") from None
    out = []
    for k, x in enumerate(items):
        try:
            a = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise LapsimError(f"{name}[{k}]: not a numeric array") from None
        if a.ndim != 2 or a.shape[0] < 1:
            raise LapsimError(f"{name}[{k}]: expected shape (T, D) with T >= 1, got {a.shape}")
        if n_features is None:
            n_features = a.shape[1]
        elif a.shape[1] != n_features:
            raise LapsimError(f"{name}[{k}]: has {a.shape[1]} dimensions, expected {n_features}")
        if not np.all(np.isfinite(a)):
            bad = int(np.count_nonzero(~np.all(np.isfinite(a), axis=1)))
            raise LapsimError(
                f"{name}[{k}]: {bad} sample(s) contain NaN or infinite values; interpolate or drop them first"
            )
        out.append(a)
    return out
