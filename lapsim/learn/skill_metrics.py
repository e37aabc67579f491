"""Standard objective metrics of surgical skill, computed from a demonstration's own arrays (SI units).

The building blocks of :mod:`lapsim.learn.assessment` (``lapsim assess``); docs/assessment.md defines each:

- :func:`path_length` -- the sum of the lengths of the tip's steps (m);
- :func:`economy_of_motion` -- path length over the straight-line distance from start to end (1 for a straight line);
- :func:`tip_speed` -- the tip's speed from its positions (central differences on the sample times, m/s);
- :func:`dimensionless_jerk` -- Hogan & Sternad (2009): ``D^5 / L^2 * integral |d^3x/dt^3|^2 dt`` for
  duration D and path length L; 720 for a minimum-jerk point-to-point movement; reported as its natural log;
- :func:`idle_mask` -- the samples where every tip moves slower than a threshold (5 mm/s by default);
- :func:`rising_edges` -- clutch uses (presses of the pedal);
- :func:`jaw_transitions` -- jaw openings and closings with hysteresis;
- :func:`speed_correlation` -- bimanual dexterity, Pearson's r of the two tips' speeds.

Nothing here imports the simulator.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from lapsim.errors import LapsimError

__all__ = [
    "IDLE_SPEED", "JAW_CLOSE", "JAW_OPEN", "ERROR_EVENTS", "MIN_CHORD", "path_length", "economy_of_motion",
    "tip_speed", "dimensionless_jerk", "log_dimensionless_jerk", "idle_mask", "sample_durations",
    "rising_edges", "jaw_transitions", "speed_correlation",
]

IDLE_SPEED = 0.005  # m/s: a tip slower than this is still (5 mm/s)
JAW_OPEN = 0.2  # rad: the jaw counts as open above this ...
JAW_CLOSE = 0.1  # rad: ... and as closed again below this (hysteresis band 0.1-0.2 rad)
MIN_CHORD = 0.005  # m: economy of motion is absent when start and end lie closer than this
# event kinds that are errors (tissue damage, missed or lost grasps); every kind is also counted on its own
ERROR_EVENTS = ("tear", "excess_tension", "missed_grasp", "failed_grasp", "drop", "slip", "collision")


def _positions(p, what: str = "positions") -> np.ndarray:
    a = np.asarray(p, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or not np.all(np.isfinite(a)):
        raise LapsimError(f"{what}: expected a finite (T, d) array, got shape {np.shape(p)}")
    return a


def _times(t, n: int) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if t.shape[0] != n:
        raise LapsimError(f"times: {t.shape[0]} sample times for {n} samples")
    if n > 1 and not np.all(np.diff(t) > 0):
        raise LapsimError("times: not strictly increasing")
    return t


def path_length(p) -> float:
    """Sum of ``||p[i+1] - p[i]||`` over the samples of a (T, d) path (0 for fewer than 2 samples)."""
    a = _positions(p)
    if a.shape[0] < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(a, axis=0), axis=1)))


def economy_of_motion(p, min_chord: float = MIN_CHORD) -> float:
    """Path length over the straight-line distance between the first and the last sample; NaN (absent)
    when they lie closer than ``min_chord`` (the ratio would only measure noise)."""
    a = _positions(p)
    if a.shape[0] < 2:
        return math.nan
    chord = float(np.linalg.norm(a[-1] - a[0]))
    if chord < min_chord:
        return math.nan
    return path_length(a) / chord


def tip_speed(t, p) -> np.ndarray:
    """Speed (T,) of a (T, d) path sampled at times ``t``: the norm of ``numpy.gradient`` along t."""
    a = _positions(p)
    if a.shape[0] < 2:
        return np.zeros(a.shape[0])
    t = _times(t, a.shape[0])
    return np.linalg.norm(np.gradient(a, t, axis=0), axis=1)


def dimensionless_jerk(t, p) -> float:
    """Hogan & Sternad's (2009) dimensionless squared jerk ``D^5 / L^2 * integral ||x'''(t)||^2 dt``.

    D: duration, L: path length (their amplitude; for a straight movement the distance moved). The third
    derivative is three ``numpy.gradient`` passes on the sample times; the integral is the trapezoid rule.
    720 for the minimum-jerk movement ``x = L (10 s^3 - 15 s^4 + 6 s^5)``, s = t/D; larger is less smooth.
    NaN with fewer than 4 samples or no motion.
    """
    a = _positions(p)
    if a.shape[0] < 4:
        return math.nan
    t = _times(t, a.shape[0])
    L = path_length(a)
    D = float(t[-1] - t[0])
    if L <= 0 or D <= 0:
        return math.nan
    j = a
    for _ in range(3):
        j = np.gradient(j, t, axis=0)
    sq = np.sum(j * j, axis=1)
    integral = float(np.sum(0.5 * (sq[1:] + sq[:-1]) * np.diff(t)))
    return D ** 5 / L ** 2 * integral


def log_dimensionless_jerk(t, p) -> float:
    """Natural log of :func:`dimensionless_jerk` (ln 720 = 6.58 for minimum jerk): jerk spans decades."""
    dj = dimensionless_jerk(t, p)
    return math.log(dj) if math.isfinite(dj) and dj > 0 else math.nan


def sample_durations(t) -> np.ndarray:
    """The time each sample stands for: half the gaps to its neighbours (sums to ``t[-1] - t[0]``)."""
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if t.shape[0] < 2:
        return np.zeros(t.shape[0])
    d = np.diff(t)
    w = np.zeros(t.shape[0])
    w[:-1] += 0.5 * d
    w[1:] += 0.5 * d
    return w


def idle_mask(speeds: Sequence[np.ndarray], threshold: float = IDLE_SPEED) -> np.ndarray:
    """Samples where every tip's speed is under ``threshold`` (both hands still)."""
    s = np.stack([np.asarray(v, dtype=np.float64) for v in speeds], axis=0)
    return np.all(s < threshold, axis=0)


def rising_edges(flags) -> int:
    """Number of False -> True changes (a flag already set at the first sample counts as one use)."""
    f = np.asarray(flags, dtype=bool).reshape(-1)
    if f.size == 0:
        return 0
    return int(f[0]) + int(np.sum(f[1:] & ~f[:-1]))


def jaw_transitions(jaw, open_above: float = JAW_OPEN, close_below: float = JAW_CLOSE) -> tuple[int, int]:
    """(openings, closings) of a jaw angle series with hysteresis: the state turns open when the angle
    rises above ``open_above`` and closed when it falls below ``close_below``; the first sample sets the
    initial state (open if above ``open_above``) and counts as no transition."""
    if not close_below < open_above:
        raise LapsimError(f"jaw hysteresis: close_below ({close_below:g}) must be under open_above ({open_above:g})")
    x = np.asarray(jaw, dtype=np.float64).reshape(-1)
    if x.size == 0:
        return 0, 0
    is_open = bool(x[0] > open_above)
    opened = closed = 0
    for v in x[1:]:
        if not is_open and v > open_above:
            is_open, opened = True, opened + 1
        elif is_open and v < close_below:
            is_open, closed = False, closed + 1
    return opened, closed


def speed_correlation(a, b) -> float:
    """Pearson's r of two speed series; NaN (absent) when either is constant or shorter than 3."""
    x = np.asarray(a, dtype=np.float64).reshape(-1)
    y = np.asarray(b, dtype=np.float64).reshape(-1)
    if x.shape != y.shape or x.size < 3:
        return math.nan
    x = x - x.mean()
    y = y - y.mean()
    den = math.sqrt(float(np.dot(x, x)) * float(np.dot(y, y)))
    if den <= 1e-300:
        return math.nan
    return float(np.dot(x, y) / den)
