"""Learned models saved as plain data: one ``.npz`` of numeric arrays plus a JSON header stored in it.

Nothing is pickled. Every file carries the model kind and a schema version; loading another kind or
another version is refused with a message naming the file and the field.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from lapsim.errors import LapsimError
from lapsim.io import atomic_save_npz, load_npz, parse_json
from lapsim.limits import MAX_DEMOS

MODEL_SCHEMA_VERSION = 1
_HEADER = "__header__"


def save_model(path: str | Path, kind: str, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> Path:
    """Write a model of ``kind`` with its numeric ``arrays`` and JSON-serialisable ``meta``."""
    header = {"schema_version": MODEL_SCHEMA_VERSION, "kind": kind, "meta": dict(meta)}
    payload = {k: np.asarray(v) for k, v in arrays.items()}
    if _HEADER in payload:
        raise ValueError(f"array name {_HEADER!r} is reserved")
    payload[_HEADER] = np.array(json.dumps(header, allow_nan=False))
    return atomic_save_npz(path, payload)


def load_model(path: str | Path, kind: str | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any], str]:
    """Read a model file; returns ``(arrays, meta, kind)``. ``kind`` given: the file must be of that kind."""
    arrays = load_npz(path)
    if _HEADER not in arrays:
        raise LapsimError(f"{path}: not a lapsim model file (field {_HEADER!r} missing)")
    raw = arrays.pop(_HEADER)
    if raw.shape != () or raw.dtype.kind != "U":
        raise LapsimError(f"{path}: field {_HEADER!r} must be a unicode scalar holding a JSON object")
    header = parse_json(str(raw), str(path), expect=dict, field=_HEADER)
    version = header.get("schema_version")
    if version != MODEL_SCHEMA_VERSION or isinstance(version, bool):
        raise LapsimError(
            f"{path}: field 'schema_version' is {version!r}; this lapsim reads model schema {MODEL_SCHEMA_VERSION}"
        )
    file_kind = header.get("kind")
    if not isinstance(file_kind, str):
        raise LapsimError(f"{path}: field 'kind' must be a string, got {file_kind!r}")
    if kind is not None and file_kind != kind:
        raise LapsimError(f"{path}: field 'kind' is {file_kind!r}, expected a {kind!r} model")
    meta = header.get("meta", {})
    if not isinstance(meta, dict):
        raise LapsimError(f"{path}: field 'meta' of {_HEADER!r} must be a JSON object, not {type(meta).__name__}")
    for name, arr in arrays.items():
        if arr.dtype.kind not in "biuf":
            raise LapsimError(f"{path}: field {name!r} has dtype {arr.dtype}; a model stores numbers only")
    return arrays, dict(meta), file_kind


# --------------------------------------------------------------------------------------------------
# the one validation of a loaded model's content, run by every reader (lapsim.learn.load and each class's load)

def _arr(model, attr: str) -> np.ndarray | None:
    v = getattr(model, attr, None)
    return None if v is None else np.asarray(v)


def _probabilities(name: str, p: np.ndarray, axis: int = -1) -> None:
    if np.any(p < 0) or np.any(p > 1 + 1e-9) or not np.allclose(p.sum(axis=axis), 1.0, atol=1e-6):
        raise LapsimError(f"field {name!r} is not a probability vector (entries in [0, 1] summing to 1)")


def _positive_definite(name: str, cov: np.ndarray) -> None:
    if cov.ndim < 2 or cov.shape[-1] != cov.shape[-2]:
        raise LapsimError(f"field {name!r} has shape {cov.shape}; expected square covariance matrices")
    if not np.allclose(cov, np.swapaxes(cov, -1, -2), rtol=1e-6, atol=1e-12 * max(1.0, float(np.abs(cov).max(initial=0)))):
        raise LapsimError(f"field {name!r} holds a covariance that is not symmetric")
    try:
        np.linalg.cholesky(cov.reshape(-1, cov.shape[-1], cov.shape[-1]))
    except np.linalg.LinAlgError:
        raise LapsimError(f"field {name!r} holds a covariance that is not positive definite") from None


def _increasing(name: str, t: np.ndarray) -> None:
    if t.ndim != 1:
        raise LapsimError(f"field {name!r} has shape {t.shape}; expected (T,)")
    if t.size > 1 and np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0))
        raise LapsimError(f"field {name!r} is not strictly increasing at sample {i + 1}")


def _positive_number(name: str, v, none: bool = False) -> None:
    if v is None and none:
        return
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not np.isfinite(v) or v <= 0:
        raise LapsimError(f"field {name!r} must be a positive finite number, got {v!r}")


def _names(name: str, v, n: int | None = None) -> None:
    if v is None:
        return
    if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) for x in v):
        raise LapsimError(f"field {name!r} must be a list of names")
    if n is not None and len(v) != n:
        raise LapsimError(f"field {name!r} lists {len(v)} names for {n} dimensions")


def check_model_content(model, path) -> None:
    """Refuse a model whose stored content no reader can use: NaN or infinite numbers, inconsistent shapes,
    priors that are not a probability vector, covariances that are not positive definite, time that does
    not strictly increase, names of the wrong type. One LapsimError naming the file and the field."""
    try:
        _check_content(model)
    except LapsimError as exc:
        raise LapsimError(f"{path}: {model.model_kind} model: {exc}") from None
    except (TypeError, ValueError, IndexError, AttributeError) as exc:
        raise LapsimError(f"{path}: {model.model_kind} model: a field has a bad value ({exc})") from None


MAX_MODEL_SECONDS = 3600.0  # a learned trajectory lasts minutes; a longer one is a damaged file

_KEYPOINT_FINITE = ("mean_", "scale_", "components_", "explained_variance_", "keypoint_centers_", "symbol_centers_",
                    "startprob_", "transmat_", "emissionprob_", "weights_", "generalized_trajectory_")


def _check_content(model) -> None:
    kind = model.model_kind
    fields = type(model)._fitted_arrays
    if kind == "keypoints":  # its per-demonstration diagnostics may hold NaN (key points a demo lacks)
        fields = {f: a for f, a in fields.items() if f in _KEYPOINT_FINITE}
    for field, attr in fields.items():
        a = _arr(model, attr)
        if a is not None and a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise LapsimError(f"field {field!r} holds NaN or infinite values")
    if kind == "gmr":
        K, D = model.K_, model.n_features_in_
        if isinstance(K, bool) or not isinstance(K, int) or K < 1:
            raise LapsimError(f"field 'K' must be a positive integer, got {K!r}")
        if isinstance(D, bool) or not isinstance(D, int) or D < 1:
            raise LapsimError(f"field 'n_features_in' must be a positive integer, got {D!r}")
        _probabilities("priors", model.priors_)
        _positive_definite("covariances", model.covariances_)
        if _arr(model, "priors_latent_") is not None and model.priors_latent_.size:
            _probabilities("priors_latent", model.priors_latent_)
        if _arr(model, "covariances_latent_") is not None and model.covariances_latent_.size:
            _positive_definite("covariances_latent", model.covariances_latent_)
        _increasing("t", model.t_)
        if model.t_.size < 2:
            raise LapsimError(f"field 't' holds {model.t_.size} time(s); a trajectory needs at least 2")
        if float(model.t_[-1] - model.t_[0]) > MAX_MODEL_SECONDS or abs(float(model.t_[0])) > MAX_MODEL_SECONDS:
            raise LapsimError(f"field 't' spans {float(model.t_[0]):g}..{float(model.t_[-1]):g} s; a model's "
                              f"trajectory lies within {MAX_MODEL_SECONDS:g} s")
        _positive_number("h0", model.h0_, none=True)
        for name, v in (("n_modes", model.n_modes_), ("n_iter", model.n_iter_),
                        ("reference_index", model.reference_index_)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
                raise LapsimError(f"field {name!r} must be a non-negative integer, got {v!r}")
        if model.reference_index_ is not None and model.reference_index_ >= MAX_DEMOS:
            raise LapsimError(f"field 'reference_index' is {model.reference_index_}; a set holds at most "
                              f"{MAX_DEMOS} demonstrations")
        if model.reference_used_ not in ("longest", "average"):
            raise LapsimError(f"field 'reference_used' must be 'longest' or 'average', got {model.reference_used_!r}")
        if model.converged_ is not None and not isinstance(model.converged_, bool):
            raise LapsimError(f"field 'converged' must be true or false, got {model.converged_!r}")
        if not isinstance(model.dropped_, list):
            raise LapsimError(f"field 'dropped' must be a list, got {model.dropped_!r}")
        _names("dim_names", model.dim_names_, D)
        _names("dim_units", model.dim_units_, D)
    elif kind == "curve_average":
        _positive_number("rate", model.rate_, none=True)
        if model.average_.shape[0] < 2:
            raise LapsimError(f"field 'average' holds {model.average_.shape[0]} sample(s); at least 2 are needed")
        if model.average_.shape[1] == 7:
            norm = np.linalg.norm(model.average_[:, 3:7], axis=1)
            if np.any(np.abs(norm - 1.0) > 1e-3):
                raise LapsimError("field 'average' holds orientations that are not unit quaternions")
    elif kind == "completion_recognizer":
        _positive_number("rate", model.rate_)
        _probabilities("startprob", model.startprob_)
        _probabilities("transmat", model.transmat_)
        _probabilities("weights", model.weights_)
        if model.covariance_type == "diag":
            if np.any(model.covars_ <= 0):
                raise LapsimError("field 'covars' holds variances that are not positive")
        else:
            _positive_definite("covars", model.covars_)
        if np.any(model.obs_scale_ <= 0):
            raise LapsimError("field 'obs_scale' holds scales that are not positive")
    elif kind == "keypoints":
        _positive_number("rate", model.rate_, none=True)
        for name in ("startprob", "transmat", "emissionprob"):
            a = _arr(model, name + "_")
            if a is not None and a.size:
                _probabilities(name, a)
        traj = _arr(model, "generalized_trajectory_")
        if traj is None or traj.ndim != 2 or traj.shape[0] < 2:
            raise LapsimError("field 'generalized_trajectory_' must be a (T, D) trajectory with T >= 2")
        n_avg = model.n_samples_avg_
        if isinstance(n_avg, bool) or not isinstance(n_avg, int) or not 2 <= n_avg <= traj.shape[0]:
            raise LapsimError(f"field 'n_samples_avg_' is {n_avg!r}; expected an integer in [2, {traj.shape[0]}]")
        _names("feature_names_", model.feature_names_, traj.shape[1])


_TIP_DIMS = tuple(f"tip_{c}" for c in ("x", "y", "z", "rx", "ry", "rz", "qw", "qx", "qy", "qz"))


def check_model_robot(model, path, robots: Mapping[str, tuple[Sequence[str], Sequence[str]]]) -> None:
    """For a reader that drives or draws a robot (replay, review): the model's dimension names must be
    ``{arm}/{joint}`` (or ``{arm}/tip_*``) of one arm of a known robot. ``robots``: name -> (arms, joints)."""
    kind = model.model_kind
    if kind == "gmr":
        names, field = list(model.dim_names_ or []), "dim_names"
    elif kind == "keypoints" and model.feature_names_ and model.space_ != "tip":
        names, field = list(model.feature_names_), "feature_names_"
    else:
        return
    for n in names:
        arm, sep, joint = str(n).partition("/")
        ok = [r for r, (arms, joints) in robots.items() if sep and arm in arms and (joint in joints or joint in _TIP_DIMS)]
        if not ok:
            known = "; ".join(f"{r}: arms {', '.join(a)}, joints {', '.join(j)}" for r, (a, j) in robots.items())
            raise LapsimError(f"{path}: {kind} model: field {field!r} entry {n!r} is not a joint of a known robot "
                              f"({known})")
