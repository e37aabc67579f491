"""Human-like demonstration sets with a known template, for testing and benchmarking generalization.

:func:`make_demonstrations` draws one smooth template curve (D dimensions, a cubic spline through random
way points, optionally with a few sharp corners) and M demonstrations of it. Every demonstration is the
template

    x_k(t) = c + a_k * (template(w_k(t)) - c) + o_k + tremor_k(t) + noise

with

- ``w_k``: a smooth, strictly monotone time warp from the demonstration's own clock to the template's phase
  in [0, 1]; its local speed is ``exp(g(s))`` with ``g`` a random smooth curve of amplitude ``warp``
  (``warp=0.3``: the local speed varies by about +-30 %), plus ``n_pauses`` pauses (the phase stands nearly
  still for ``pause`` of the duration each);
- a length drawn uniformly in ``n_samples * [1 - length_spread, 1 + length_spread]``;
- ``a_k`` (D,) per-dimension amplitude factors ``1 + N(0, amplitude)`` about the template's centre ``c``,
  ``o_k`` (D,) offsets ``N(0, offset)`` in units of the template's per-dimension standard deviation;
- ``tremor_k``: a sinusoid of 8-12 Hz (at ``rate``) of amplitude ``tremor`` (same units), random phase per
  dimension; ``noise``: white measurement noise (same units).

Every random choice comes from ``seed`` (numpy's default_rng). The generator does not know any method of
:mod:`lapsim.learn`; the score functions are in :mod:`lapsim.learn.metrics`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from lapsim.errors import LapsimError

__all__ = ["SyntheticSet", "make_template", "make_demonstrations"]


@dataclass
class SyntheticSet:
    """A generated set: ``demos`` (list of (T_k, D)), ``template`` (n_template, D) sampled at phases
    ``phase`` (n_template,) in [0, 1], ``phases`` (list of (T_k,) the template phase of every sample of every
    demonstration), ``amplitudes`` (M, D), ``offsets`` (M, D), ``rate`` (Hz) and the generator's ``params``."""

    demos: list[np.ndarray]
    template: np.ndarray
    phase: np.ndarray
    phases: list[np.ndarray]
    amplitudes: np.ndarray
    offsets: np.ndarray
    rate: float
    params: dict = field(default_factory=dict)


def _check(name: str, value, lo, hi=None, integer: bool = False):
    ok = isinstance(value, (int, np.integer)) if integer else isinstance(value, (int, float, np.integer, np.floating))
    if isinstance(value, bool) or not ok or not np.isfinite(value) or value < lo or (hi is not None and value > hi):
        rng = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise LapsimError(f"synthetic demonstrations: {name} must be {'an integer' if integer else 'a number'} "
                          f"{rng}, got {value!r}")


def make_template(n_dims: int = 2, n_samples: int = 1000, n_waypoints: int = 8, corners: int = 0,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth template (n_samples, n_dims) at phases linspace(0, 1): a cubic spline through ``n_waypoints``
    random way points (the first and last at rest), with ``corners`` of them made sharp (a corner: the curve
    is the polyline there, blended over 2 % of the phase). Returns (phase, template)."""
    _check("n_dims", n_dims, 1, integer=True)
    _check("n_samples", n_samples, 10, integer=True)
    _check("n_waypoints", n_waypoints, 3, integer=True)
    _check("corners", corners, 0, n_waypoints - 2, integer=True)
    rng = np.random.default_rng(seed)
    knots = np.linspace(0.0, 1.0, n_waypoints)
    pts = np.cumsum(rng.normal(0.0, 1.0, (n_waypoints, n_dims)), axis=0)
    phase = np.linspace(0.0, 1.0, n_samples)
    smooth = CubicSpline(knots, pts, bc_type="clamped")(phase)
    if corners:
        inner = rng.choice(np.arange(1, n_waypoints - 1), size=corners, replace=False)
        poly = np.stack([np.interp(phase, knots, pts[:, d]) for d in range(n_dims)], axis=1)
        width = 2.5 / (n_waypoints - 1)
        for i in inner:
            # near a corner way point the curve follows the polyline (sharp turn), blending smoothly outwards
            b = np.clip(1.0 - np.abs(phase - knots[i]) / (0.5 * width), 0.0, 1.0)
            b = b * b * (3 - 2 * b)
            smooth = smooth * (1 - b[:, None]) + poly * b[:, None]
    return phase, smooth


def _smooth_curve(rng: np.random.Generator, s: np.ndarray, n_modes: int = 4) -> np.ndarray:
    """A random smooth curve on s in [0, 1], normalised to max |g| = 1."""
    g = np.zeros_like(s)
    for j in range(1, n_modes + 1):
        g += rng.normal(0.0, 1.0 / j) * np.sin(np.pi * j * s + rng.uniform(0, 2 * np.pi))
    m = np.max(np.abs(g))
    return g / m if m > 0 else g


def make_demonstrations(n_demos: int = 7, n_dims: int = 2, n_samples: int = 1000, *, warp: float = 0.3,
                        length_spread: float = 0.2, n_pauses: int = 1, pause: float = 0.05,
                        amplitude: float = 0.05, offset: float = 0.05, tremor: float = 0.01, noise: float = 0.005,
                        n_waypoints: int = 8, corners: int = 0, rate: float = 100.0, seed: int = 0) -> SyntheticSet:
    """M human-like demonstrations of one known template (the model: module docstring). Seeded."""
    _check("n_demos", n_demos, 2, integer=True)
    _check("n_samples", n_samples, 20, integer=True)
    _check("warp", warp, 0.0, 2.0)
    _check("length_spread", length_spread, 0.0, 0.9)
    _check("n_pauses", n_pauses, 0, 10, integer=True)
    _check("pause", pause, 0.0, 0.5 / max(n_pauses, 1))
    for name, v in (("amplitude", amplitude), ("offset", offset), ("tremor", tremor), ("noise", noise)):
        _check(name, v, 0.0)
    _check("rate", rate, 1e-9)
    ss = np.random.SeedSequence(seed)
    s_tmpl, s_demos = ss.spawn(2)
    n_tmpl = max(2000, n_samples)
    phase, tmpl = make_template(n_dims, n_tmpl, n_waypoints, corners, seed=int(s_tmpl.generate_state(1)[0]))
    centre = tmpl.mean(axis=0)
    sd = tmpl.std(axis=0)
    sd = np.where(sd > 0, sd, 1.0)
    demos, phases, amps, offs = [], [], [], []
    for child in s_demos.spawn(n_demos):
        rng = np.random.default_rng(child)
        T = max(20, int(round(n_samples * rng.uniform(1 - length_spread, 1 + length_spread))))
        u = np.linspace(0.0, 1.0, T)
        speed = np.exp(warp * _smooth_curve(rng, u))
        for _ in range(n_pauses):
            c = rng.uniform(0.15, 0.85)
            inside = np.abs(u - c) < 0.5 * pause
            speed[inside] *= 0.01
        w = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(u))])
        w /= w[-1]
        x = np.stack([np.interp(w, phase, tmpl[:, d]) for d in range(n_dims)], axis=1)
        a = 1.0 + rng.normal(0.0, amplitude, n_dims)
        o = rng.normal(0.0, offset, n_dims) * sd
        t = np.arange(T) / rate
        f = rng.uniform(8.0, 12.0)
        trem = tremor * sd * np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 2 * np.pi, n_dims))
        x = centre + a * (x - centre) + o + trem + rng.normal(0.0, 1.0, x.shape) * noise * sd
        demos.append(x)
        phases.append(w)
        amps.append(a)
        offs.append(o)
    params = dict(n_demos=n_demos, n_dims=n_dims, n_samples=n_samples, warp=warp, length_spread=length_spread,
                  n_pauses=n_pauses, pause=pause, amplitude=amplitude, offset=offset, tremor=tremor, noise=noise,
                  n_waypoints=n_waypoints, corners=corners, rate=rate, seed=seed)
    return SyntheticSet(demos, tmpl, phase, phases, np.array(amps), np.array(offs), float(rate), params)
