"""Atomic file writing: every file lapsim writes goes to a temporary name in the same folder first,
then is renamed over the target, so that an interrupted or failing write never leaves a truncated
file and never destroys what the user already had."""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Literal, Mapping

import numpy as np

from lapsim.errors import LapsimError

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed member timestamp: identical inputs give identical bytes


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_output_path(path: str | os.PathLike, what: str = "file") -> Path:
    """Refuse, before any work, an output path that cannot be written: its folder missing, not a folder
    or not writable, the path itself a folder or a read-only file. ``what`` names the output in messages."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise LapsimError(f"{path}: the folder {parent} for the {what} does not exist")
    if not parent.is_dir():
        raise LapsimError(f"{path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise LapsimError(f"{path}: the folder {parent} for the {what} is not writable")
    if path.is_dir():
        raise LapsimError(f"{path}: is a folder, expected a file path for the {what}")
    if path.exists() and not os.access(path, os.W_OK):
        raise LapsimError(f"{path}: the {what} exists and is not writable")
    return path


def atomic_write_bytes(path: str | os.PathLike, payload: bytes) -> Path:
    """Write ``payload`` to ``path`` through a temporary file in the same folder and a rename."""
    path = check_output_path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def json_ready(obj: Any, *, nonfinite: Literal["null", "raise"] = "null", where: str = "value") -> Any:
    """``obj`` as plain JSON data: mappings (keys made strings), lists, numpy scalars and arrays, paths.

    The one JSON cleaner of the package. ``nonfinite="null"`` (reports) writes NaN and infinities as
    ``null``; ``nonfinite="raise"`` (stored data, such as a demonstration's meta) refuses them, naming
    ``where`` (the field, extended with the keys on the way down). A value of any other type is refused
    the same way.
    """
    if isinstance(obj, Mapping):
        return {str(k): json_ready(v, nonfinite=nonfinite, where=f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v, nonfinite=nonfinite, where=where) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist(), nonfinite=nonfinite, where=where)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        if math.isfinite(v):
            return v
        if nonfinite == "raise":
            raise LapsimError(f"{where}: non-finite number {obj!r} cannot be stored as JSON")
        return None
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    raise LapsimError(f"{where}: value of type {type(obj).__name__} cannot be stored as JSON")


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON (keys in insertion order, a trailing newline)."""
    return atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def npz_bytes(arrays: Mapping[str, Any], compressed: bool = True) -> bytes:
    """Encode ``arrays`` as ``.npz`` bytes that depend on the arrays only (fixed zip timestamps).

    ``np.savez`` stamps every member with the current time, so two saves of the same arrays differ;
    this writer does not. Object arrays are refused (they would need pickling)."""
    buf = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if compressed else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, mode="w", compression=method, allowZip64=True) as zf:
        for key, value in arrays.items():
            arr = np.asanyarray(value)
            if arr.dtype == object:
                raise LapsimError(f"field {key!r} is an object array; only plain numeric/string arrays are stored")
            info = zipfile.ZipInfo(key + ".npy", date_time=_ZIP_DATE)
            info.compress_type = method
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, arr, allow_pickle=False)
    return buf.getvalue()


def atomic_save_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], compressed: bool = True) -> Path:
    """Save arrays to an ``.npz`` atomically and deterministically (same arrays, same bytes).
    Object arrays are refused (they would need pickling)."""
    try:
        payload = npz_bytes(arrays, compressed)
    except LapsimError as exc:
        raise LapsimError(f"{path}: {exc}") from None
    return atomic_write_bytes(path, payload)


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Load every array of an ``.npz`` file without pickling; a damaged file gets a clear message."""
    path = Path(path)
    if not path.is_file():
        raise LapsimError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except ValueError as exc:  # object arrays refused without pickle
        raise LapsimError(f"{path}: holds data that would need unpickling ({exc}); refused") from None
    except Exception as exc:  # zipfile.BadZipFile, EOFError, OSError on truncation
        raise LapsimError(f"{path}: not a readable .npz file (truncated or damaged: {exc})") from None


def load_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.is_file():
        raise LapsimError(f"{path}: no such file")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise LapsimError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except UnicodeDecodeError:
        raise LapsimError(f"{path}: not a UTF-8 text file") from None
