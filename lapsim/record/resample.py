"""Resampling an imported demonstration onto a set's common rate.

A demonstration set has one sampling rate (``manifest['rate']``, checked against every file's time steps).
Logs of one data set may each have their own uniform step: the LASA handwriting demonstrations, for example,
are 1000 samples each over different durations. The importer then brings every file whose rate differs from
the set's onto the set's grid ``t = 0, 1/rate, ...`` up to its own last time: continuous fields by linear
interpolation in time (quaternions interpolated component-wise and normalised; they are continuous, each in
the hemisphere of the one before), labels and clutch by the sample at or before each new time.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lapsim.demos import Demonstration

_CONTINUOUS = ("qpos", "qvel", "jaw", "tip_pos", "tip_linvel", "tip_angvel", "master_pos")
_QUATS = ("tip_quat", "master_quat")
_HELD = ("clutch", "label")


def _interp(t_new: np.ndarray, t: np.ndarray, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    flat = a.reshape(len(t), -1)
    out = np.empty((len(t_new), flat.shape[1]))
    for j in range(flat.shape[1]):
        out[:, j] = np.interp(t_new, t, flat[:, j])
    return out.reshape((len(t_new),) + a.shape[1:])


def resample_demo(demo: Demonstration, rate: float) -> Demonstration:
    """``demo`` on the uniform grid ``k / rate`` (s) from 0 to its last time; the original rate and sample
    count are kept in ``meta['import']['resampled']``."""
    t = np.asarray(demo.t, dtype=float)
    n = int(np.floor((t[-1] - t[0]) * rate + 1e-9)) + 1
    t_new = t[0] + np.arange(n) / rate
    held_idx = np.searchsorted(t, t_new, side="right") - 1
    changes: dict = {"t": t_new}
    for name in _CONTINUOUS:
        changes[name] = _interp(t_new, t, getattr(demo, name))
    for name in _QUATS:
        q = _interp(t_new, t, getattr(demo, name))
        changes[name] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    for name in _HELD:
        changes[name] = np.asarray(getattr(demo, name))[held_idx]
    if demo.frame_pos is not None:
        changes["frame_pos"] = _interp(t_new, t, demo.frame_pos)
        fq = _interp(t_new, t, demo.frame_quat)
        changes["frame_quat"] = fq / np.linalg.norm(fq, axis=-1, keepdims=True)
    meta = dict(demo.meta)
    meta["import"] = dict(meta.get("import", {}), resampled={"from_hz": float(meta.get("rate", 0.0)),
                                                             "from_samples": int(len(t)), "to_hz": float(rate)})
    meta["rate"] = float(rate)
    return dataclasses.replace(demo, meta=meta, **changes)
