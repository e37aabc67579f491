"""Strict reading of CSV cells for the importer: only the decimal formats CSV writers produce, and times read
exactly (large timestamps lose no precision on their way to seconds)."""

from __future__ import annotations

import math
import os
import re
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from lapsim.errors import LapsimError

__all__ = ["NUMBER", "check_out_dir", "check_rate_agrees", "exact_times", "strict_float"]

# ASCII digits only, an optional sign, decimal point and exponent: no '1_000', no Arabic-Indic digits, no 'inf'
NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
RATE_TOLERANCE = 0.05  # a rate may differ from the time column's by this fraction at most


def strict_float(cell: str) -> float | None:
    """The number in ``cell`` (``inf`` for an infinity), or None when it is not a plain decimal number."""
    if not NUMBER.fullmatch(cell):
        return math.inf if cell.lower().lstrip("+-") in ("inf", "infinity") else None
    return float(cell)  # may be infinite (1e999): the caller says so


def exact_times(cells: list[str], scale: float, where: str, column: str) -> tuple[np.ndarray, float]:
    """Times from a column: ``(t - t[0]) * scale`` in seconds, computed exactly in decimal before the
    conversion to float, and ``t[0] * scale`` (s). A cell that is not a plain decimal number: an error."""
    if not cells:
        return np.zeros(0), 0.0
    values = []
    for i, c in enumerate(cells):
        if not NUMBER.fullmatch(c):
            raise LapsimError(f"{where}: data row {i + 1}, column {column!r} (time): {c!r} is not a number")
        try:
            values.append(Decimal(c))
        except InvalidOperation:
            raise LapsimError(f"{where}: data row {i + 1}, column {column!r} (time): {c!r} is not a number") from None
    first = values[0]
    s = Decimal(repr(scale))
    t = np.array([float((v - first) * s) for v in values], dtype=np.float64)
    t0 = float(first * s)
    if not (math.isfinite(t0) and np.all(np.isfinite(t))):
        raise LapsimError(f"{where}: column {column!r} (time) holds times too large to use")
    return t, t0


def check_rate_agrees(rate: float, t: np.ndarray, where: str, source: str) -> None:
    """Refuse a rate given beside a time column that disagrees with it by more than RATE_TOLERANCE."""
    if t.size < 2:
        return
    measured = 1.0 / float(np.median(np.diff(t)))
    if abs(rate - measured) > RATE_TOLERANCE * measured:
        raise LapsimError(f"{where}: the rate {rate:g} Hz ({source}) disagrees with the time column, sampled at "
                          f"{measured:.6g} Hz; give the right rate or leave it out (the time column decides)")


def check_out_dir(out: Path) -> None:
    """The output folder of an import: new (its parent an existing, writable folder) or an existing, writable
    folder; checked before any work."""
    if out.exists():
        if out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
            raise LapsimError(f"{out}: the output folder is not writable; nothing was written")
        return
    parent = out.parent if str(out.parent) else Path(".")
    if parent.is_dir() and not os.access(parent, os.W_OK | os.X_OK):
        raise LapsimError(f"{out}: the folder {parent} is not writable; cannot create the output folder")
