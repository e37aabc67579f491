"""What every estimator of :mod:`lapsim.learn` shares, and :func:`load` for any saved model."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from lapsim.errors import LapsimError
from lapsim.learn._persist import load_model

__all__ = ["MODEL_KINDS", "load"]

# the kind written in a model file's header -> the estimator class that reads it
MODEL_KINDS: dict[str, tuple[str, str]] = {
    "gmr": ("lapsim.learn.gmr", "GMRModel"),
    "keypoints": ("lapsim.learn.keypoints", "KeypointModel"),
    "curve_average": ("lapsim.learn.averaging", "CurveAverager"),
    "completion_recognizer": ("lapsim.learn.recognition", "CompletionRecognizer"),
}


def _estimator_class(kind: str, path) -> type:
    if kind not in MODEL_KINDS:
        raise LapsimError(f"{path}: field 'kind' is {kind!r}; lapsim reads {', '.join(sorted(MODEL_KINDS))} models")
    module, name = MODEL_KINDS[kind]
    return getattr(importlib.import_module(module), name)


def load(path: str | Path) -> Any:
    """The fitted estimator saved in ``path``, whatever its kind.

    The file's kind is ``type(model).model_kind``; the JSON meta of its header is ``model.meta_`` (a dict).
    A file that is not a lapsim model, of another schema version or of an unknown kind raises LapsimError
    naming the file and the field.
    """
    _, meta, kind = load_model(path)
    model = _estimator_class(kind, path).load(path)
    model.meta_ = meta
    return model
