"""Atomic file writing: every file lapsim writes goes to a temporary name in the same folder first,
then is renamed over the target, so that an interrupted or failing write never leaves a truncated
file and never destroys what the user already had."""

from __future__ import annotations

import io
import json
import math
import os
import re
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
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise LapsimError(f"{path}: cannot be written ({exc.strerror or exc})") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError):  # a full disk, a quota, a permission changed under us
            raise LapsimError(f"{path}: cannot be written ({exc.strerror or exc}); nothing was changed") from None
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


# --------------------------------------------------------------------------------------------------
# safe readers: every JSON and .npz file lapsim reads goes through these, with bounds checked before reading

MAX_JSON_BYTES = 64 * 2**20   # a manifest, a mapping, a model header: far below this
MAX_JSON_DEPTH = 64           # nesting of objects and lists
MAX_NPZ_BYTES = 2**30         # declared size of all arrays of one .npz together
MAX_NPZ_MEMBERS = 4096
MAX_MEMBER_NAME = 255

_JSON_TOKENS = re.compile(r'"(?:[^"\\]|\\.)*"|[\[\]{}]')
_TYPE_WORDS = {dict: "a JSON object", list: "a JSON list", str: "a JSON string"}


def _json_depth(text: str) -> int:
    depth = best = 0
    for m in _JSON_TOKENS.finditer(text):
        c = m.group()
        if c in "[{":
            depth += 1
            if depth > best:
                best = depth
                if best > MAX_JSON_DEPTH:
                    return best
        elif c in "]}":
            depth -= 1
    return best


def _no_constant(name: str):
    raise ValueError(f"the non-finite number {name} is not JSON")


def parse_json(text: str, where: str, expect: type | None = None, max_depth: int = MAX_JSON_DEPTH, *,
               field: str | None = None) -> Any:
    """Parse JSON ``text`` safely: bounded size and nesting depth, no NaN/Infinity, and with ``expect``
    (dict, list, str) the top-level value of that type. ``where`` (a file) and ``field`` (the field of that
    file holding the text, if any) start every message."""
    subj, is_ = (f"{where}: field {field!r}", " is") if field else (f"{where}", ":")
    if not isinstance(text, str):
        raise LapsimError(f"{subj}{is_} not JSON text ({type(text).__name__})")
    if len(text) > MAX_JSON_BYTES:
        raise LapsimError(f"{subj}{is_} JSON of {len(text)} characters, over the {MAX_JSON_BYTES} limit")
    if "[" in text or "{" in text:
        depth = _json_depth(text)
        if depth > max_depth:
            raise LapsimError(f"{subj}{is_} JSON nested more than {max_depth} levels deep; refused")
    try:
        value = json.loads(text, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise LapsimError(f"{subj}{is_} not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except ValueError as exc:
        raise LapsimError(f"{subj}{is_} not valid JSON ({exc})") from None
    except RecursionError:
        raise LapsimError(f"{subj}{is_} JSON nested too deep; refused") from None
    if expect is not None and not isinstance(value, expect):
        raise LapsimError(f"{subj}{':' if not field else ''} must hold {_TYPE_WORDS.get(expect, expect.__name__)}, "
                          f"not {_json_kind(value)}")
    return value


def _json_kind(value: Any) -> str:
    if isinstance(value, dict):
        return "a JSON object"
    if isinstance(value, list):
        return "a JSON list"
    if isinstance(value, str):
        return "a JSON string"
    if isinstance(value, bool):
        return "a JSON boolean"
    if value is None:
        return "null"
    return "a JSON number"


def load_json(path: str | os.PathLike, expect: type | None = None, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """Read a JSON file safely (see :func:`parse_json`); the size is checked before the file is read."""
    path = Path(path)
    _check_input_path(path)
    size = path.stat().st_size
    if size > max_bytes:
        raise LapsimError(f"{path}: {size} bytes, over the {max_bytes}-byte limit for a JSON file")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise LapsimError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise LapsimError(f"{path}: not a UTF-8 text file") from None
    return parse_json(text, str(path), expect)


def _check_input_path(path: Path) -> None:
    s = os.fspath(path)
    if "\x00" in s:
        raise LapsimError(f"{s!r}: a file name may not hold a NUL byte")
    try:
        if not path.is_file():
            raise LapsimError(f"{path}: no such file")
    except (OSError, ValueError) as exc:  # a name too long, ...
        raise LapsimError(f"{path!s:.300}: not a usable file name ({exc})") from None
    if not os.access(path, os.R_OK):
        raise LapsimError(f"{path}: not readable (permission denied)")


def _what_file(path: Path, head: bytes, size: int) -> str:
    """What a file that is not a zip archive is, in words."""
    if size == 0:
        return "an empty file"
    if head.startswith(b"PK"):
        return "a zip archive cut short or damaged (no zip directory at its end)"
    if head.startswith(b"\x93NUMPY"):
        return "a single .npy array, not an .npz archive of arrays"
    if len(head) > 1 and head[0] == 0x80 and 2 <= head[1] <= 5:
        return "a Python pickle (lapsim never unpickles)"
    if not head.strip(b"\x00"):
        try:
            blocks = os.stat(path).st_blocks * 512
        except (OSError, AttributeError):
            blocks = size
        return ("a sparse file of zero bytes" if blocks < size else "a file of zero bytes") + \
            " (not an .npz archive)"
    try:
        head.decode("utf-8")
        if all(c >= 32 or c in (9, 10, 13) for c in head):
            return "a text file, not an .npz archive"
    except UnicodeDecodeError:
        pass
    return "not a zip archive (an .npz is a zip of .npy arrays)"


def _member_header(zf: zipfile.ZipFile, info: zipfile.ZipInfo, where: str) -> tuple[tuple, np.dtype, int]:
    """The declared shape, dtype and byte count of one .npy member, read from its header only."""
    with zf.open(info) as fh:
        try:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, _fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version in ((2, 0), (3, 0)):
                shape, _fortran, dtype = np.lib.format.read_array_header_2_0(fh)
            else:
                raise ValueError(f"npy format version {version}")
        except ValueError as exc:
            raise LapsimError(f"{where}: member {info.filename!r} is not a readable .npy array ({exc})") from None
    if dtype.hasobject:
        raise LapsimError(f"{where}: holds data that would need unpickling (member {info.filename!r} is an "
                          "array of Python objects); refused, lapsim stores plain numeric and string arrays only")
    if any(not isinstance(d, int) or d < 0 for d in shape):
        raise LapsimError(f"{where}: member {info.filename!r} declares a bad shape {shape}")
    n = 1
    for d in shape:
        n *= d
    return shape, dtype, n * dtype.itemsize


def load_npz(path: str | os.PathLike, max_bytes: int = MAX_NPZ_BYTES) -> dict[str, np.ndarray]:
    """Load every array of an ``.npz`` file safely: never unpickles; says what a file that is not an
    ``.npz`` is (empty, sparse, text, a .npy, a pickle); checks member names and each member's declared
    shape, dtype and size from its header before reading it (``max_bytes`` for all arrays together)."""
    path = Path(path)
    _check_input_path(path)
    where = str(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(512)
        is_zip = size > 0 and zipfile.is_zipfile(path)
    except OSError as exc:
        raise LapsimError(f"{where}: cannot be read ({exc.strerror or exc})") from None
    if not is_zip:
        what = _what_file(path, head, size)
        if what.startswith("a zip archive cut short"):
            raise LapsimError(f"{where}: not a readable .npz file (truncated or damaged: {what[14:]})")
        raise LapsimError(f"{where}: is {what}; expected an .npz file")
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            if len(infos) > MAX_NPZ_MEMBERS:
                raise LapsimError(f"{where}: holds {len(infos)} members, over the {MAX_NPZ_MEMBERS} limit")
            total = 0
            plan = []
            for info in infos:
                name = info.filename
                if (not name.endswith(".npy") or "/" in name or "\\" in name or "\x00" in name
                        or len(name) > MAX_MEMBER_NAME or name.startswith(".")):
                    raise LapsimError(f"{where}: member {name[:80]!r} is not a plain '<field>.npy' array name")
                if info.flag_bits & 0x1:
                    raise LapsimError(f"{where}: member {name!r} is encrypted")
                _shape, _dtype, nbytes = _member_header(zf, info, where)
                total += nbytes
                if total > max_bytes or info.file_size > max_bytes + 4096:
                    raise LapsimError(f"{where}: member {name!r} declares {nbytes} bytes of data; the arrays of "
                                      f"one file may hold at most {max_bytes} bytes")
                plan.append(info)
            for info in plan:
                key = info.filename[:-4]
                if key in out:
                    raise LapsimError(f"{where}: member {info.filename!r} appears twice")
                with zf.open(info) as fh:
                    out[key] = np.lib.format.read_array(fh, allow_pickle=False)
    except LapsimError:
        raise
    except ValueError as exc:  # object arrays refused without pickle, bad headers
        raise LapsimError(f"{where}: holds data that cannot be read without unpickling or is damaged ({exc}); "
                          "refused") from None
    except Exception as exc:  # zipfile.BadZipFile, zlib.error, EOFError, OSError on truncation
        raise LapsimError(f"{where}: not a readable .npz file (truncated or damaged: {exc})") from None
    return out
