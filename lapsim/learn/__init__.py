"""Learning from demonstration on plain arrays and demonstration sets. Imports no MuJoCo.

- :class:`GMRModel` -- GMM/GMR with adaptive-mean-shift motion primitives (the IRAS trainer paper);
- :class:`KeypointModel` -- PCA key points with a discrete Bakis HMM (the key-point paper);
- :class:`CompletionRecognizer` -- HMM recognition of subtask completion, online (:class:`CompletionStream`; the HMC paper);
- :class:`CurveAverager` -- iterative DTW temporal curve averaging with SLERP (the HMC paper);
- building blocks: :mod:`lapsim.learn.dtw`, :mod:`~lapsim.learn.bandwidth` (Sheather-Jones),
  :mod:`~lapsim.learn.meanshift` (fixed and variable bandwidth), :mod:`~lapsim.geometry`,
  :mod:`~lapsim.preprocess` (NaN repair), metrics;
- :func:`load` -- any saved model file, as its fitted estimator;
- :mod:`~lapsim.learn.adapters` -- demonstration sets as arrays (``fit_demoset`` of every estimator).

Every estimator follows one contract (:mod:`lapsim.learn.base`); design notes: ``docs/learn/*.md``.

Names are imported on first use, so ``import lapsim.learn`` stays cheap.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "GMRModel": "lapsim.learn.gmr",
    "KeypointModel": "lapsim.learn.keypoints",
    "CompletionRecognizer": "lapsim.learn.recognition",
    "CurveAverager": "lapsim.learn.averaging",
    "TaskModel": "lapsim.learn.task_model",
    "TPGMMModel": "lapsim.learn.tpgmm",
    "execute_relative": "lapsim.learn.averaging",
    "AdaptiveMeanShift": "lapsim.learn.meanshift",
    "bw_sj": "lapsim.learn.bandwidth",
    "warping_path": "lapsim.learn.dtw",
    "dtw_cost": "lapsim.learn.dtw",
    "interpolate_nans": "lapsim.preprocess",
    "cumulative_rmse": "lapsim.learn.kp_metrics",
    "quat_mean": "lapsim.geometry",
    "load_model": "lapsim.learn._persist",
    "load": "lapsim.learn.base",
    "demoset_arrays": "lapsim.learn.adapters",
    "CompletionStream": "lapsim.learn.completion_stream",
    "evaluate_recognition": "lapsim.learn.recognition_eval",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'lapsim.learn' has no attribute {name!r}")
