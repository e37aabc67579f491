"""Known skill levels beside an assessment: how well the score ranks them (``lapsim assess --skill FILE``).

A *skill file* names, one run a line, the run (the demonstration's name in the set: an imported log's file
stem), its skill level and optionally a numeric rating. The JIGSAWS ``meta_file_<Task>.txt`` is one
as it is shipped: ``Suturing_B001  N  13  2 2 2 2 2 3`` (name, self-proclaimed level N/I/E, the GRS total,
then its six elements, which are read as numbers and otherwise ignored). Cells are separated by tabs,
commas or spaces; empty lines and lines starting with ``#`` are skipped. Levels: ``N``/``novice``,
``I``/``intermediate``, ``E``/``expert`` (any case), ranked 0, 1, 2 from least to most skilled.

:func:`skill_agreement` gives, for the score and for the completion time alone (the baseline):

- Spearman's rho with the level rank (the score is higher for worse runs, so a score that ranks skill
  gives rho near -1);
- Spearman's rho with the rating, where the file gives one (a higher GRS is better, so again near -1);
- the AUC of novice against expert: the probability that a novice run scores worse than an expert run
  (ties one half).

:func:`centre_runs` (``lapsim assess --centre``) moves every run so that its mean tip position (over its
samples and arms) is at the origin: logs of several sessions, whose robots were set up in different
places, then meet the model-based metrics (DTW, GMR) in one frame. Every standard metric is unchanged by a
translation (path, speed, jerk, idle, economy).

Nothing here imports the simulator.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from lapsim.errors import LapsimError

__all__ = ["LEVELS", "read_skill_file", "check_runs", "spearman", "auc", "skill_agreement", "format_agreement",
           "centre_runs"]

LEVELS = ("novice", "intermediate", "expert")
_LEVEL_NAMES = {"n": 0, "novice": 0, "i": 1, "intermediate": 1, "e": 2, "expert": 2}
MAX_SKILL_FILE_BYTES = 2**24


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rho (average ranks for ties); NaN with fewer than 3 pairs or when either is constant."""
    from scipy.stats import spearmanr
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return math.nan
    return float(spearmanr(x, y).statistic)


def auc(worse: Sequence[float], better: Sequence[float]) -> float:
    """P(a value of ``worse`` exceeds one of ``better``), ties one half (the Mann-Whitney AUC); NaN if either is empty."""
    a, b = np.asarray(worse, dtype=float)[:, None], np.asarray(better, dtype=float)[None, :]
    if a.size == 0 or b.size == 0:
        return math.nan
    return float(np.mean((a > b) + 0.5 * (a == b)))


def _number(cell: str) -> float | None:
    try:
        v = float(cell)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def read_skill_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """{run name: {"level": name, "rank": 0..2, "rating": float or None, "line": n}}; one message per bad line."""
    path = Path(path)
    if not path.is_file():
        raise LapsimError(f"{path}: no such skill file (--skill)")
    if path.stat().st_size > MAX_SKILL_FILE_BYTES:
        raise LapsimError(f"{path}: {path.stat().st_size} bytes, too large for a skill file (--skill)")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError:
        raise LapsimError(f"{path}: not a UTF-8 text file (--skill)") from None
    out: dict[str, dict[str, Any]] = {}
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cells = [c for c in re.split(r"[\t,; ]+", line.strip()) if c]
        if len(cells) < 2:
            raise LapsimError(f"{path}: line {n}: a run name and its skill level are needed, got {line.strip()!r}")
        name, level = cells[0], cells[1].lower()
        if level not in _LEVEL_NAMES:
            raise LapsimError(f"{path}: line {n}: skill level {cells[1]!r} of {name!r} is none of "
                              f"N, I, E, novice, intermediate, expert")
        rest = [_number(c) for c in cells[2:]]
        bad = next((c for c, v in zip(cells[2:], rest) if v is None), None)
        if bad is not None:
            raise LapsimError(f"{path}: line {n}: {bad!r} after the level of {name!r} is not a finite number "
                              f"(the rating, e.g. the GRS total, and its elements)")
        if name in out:
            raise LapsimError(f"{path}: line {n}: run {name!r} is named again (first on line {out[name]['line']})")
        rank = _LEVEL_NAMES[level]
        out[name] = {"level": LEVELS[rank], "rank": rank, "rating": rest[0] if rest else None, "line": n}
    if not out:
        raise LapsimError(f"{path}: names no run (--skill)")
    return out


def check_runs(labels: dict[str, dict[str, Any]], names: Sequence[str], path: str | Path) -> None:
    """Every trainee run must have a level in the file (extra names, e.g. the reference's runs, are allowed)."""
    missing = [n for n in names if n not in labels]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise LapsimError(f"{path}: no skill level for run {missing[0]!r}{more} of the trainee set (--skill); "
                          f"the file names runs such as {next(iter(labels))!r}")


def _figures(values: list[float], ranks: list[int], ratings: list[float | None]) -> dict[str, Any]:
    ok = [i for i, v in enumerate(values) if v is not None and math.isfinite(v)]
    v = [values[i] for i in ok]
    r = [ranks[i] for i in ok]
    rated = [i for i in ok if ratings[i] is not None]
    return {"spearman_level": spearman(v, r),
            "spearman_rating": spearman([values[i] for i in rated], [ratings[i] for i in rated])
            if len(rated) == len(ok) else math.nan,
            "auc_novice_expert": auc([x for x, k in zip(v, r) if k == 0], [x for x, k in zip(v, r) if k == 2]),
            "per_level": {LEVELS[k]: [x for x, kk in zip(v, r) if kk == k] for k in range(3)}}


def skill_agreement(report: dict, labels: dict[str, dict[str, Any]], path: str | Path = "--skill") -> dict[str, Any]:
    """How the score and the completion time alone rank the known skill of the report's runs."""
    runs = report["runs"]
    check_runs(labels, [r["name"] for r in runs], path)
    ranks = [labels[r["name"]]["rank"] for r in runs]
    ratings = [labels[r["name"]]["rating"] for r in runs]
    times = [(r["metrics"].get("completion_time") or {}).get("value") for r in runs]
    return {"file": str(path), "n_runs": len(runs),
            "levels": {lv: sum(k == i for k in ranks) for i, lv in enumerate(LEVELS)},
            "score": _figures([r["score"] for r in runs], ranks, ratings),
            "completion_time": _figures(times, ranks, ratings)}


def format_agreement(agr: dict[str, Any]) -> str:
    def f(v):
        return "-" if v is None or not math.isfinite(v) else f"{v:+.2f}"

    def ms(xs):
        return "-" if not xs else f"{np.mean(xs):.2f} +- {np.std(xs, ddof=1) if len(xs) > 1 else 0.0:.2f}"

    counts = ", ".join(f"{n} {lv}" for lv, n in agr["levels"].items())
    lines = [f"skill levels from {agr['file']} ({counts}); higher score and longer time are worse, so a "
             f"measure that ranks skill has Spearman near -1 and AUC(novice worse than expert) near 1",
             f"{'measure':<16} " + " ".join(f"{lv:>18}" for lv in LEVELS)
             + f" {'Spearman(level)':>16} {'Spearman(rating)':>17} {'AUC':>6}"]
    for key in ("score", "completion_time"):
        g = agr[key]
        cells = " ".join(f"{ms(g['per_level'][lv]):>18}" for lv in LEVELS)
        a = g["auc_novice_expert"]
        lines.append(f"{key:<16} {cells} {f(g['spearman_level']):>16} {f(g['spearman_rating']):>17} "
                     f"{'-' if not math.isfinite(a) else f'{a:.2f}':>6}")
    return "\n".join(lines)


def centre_runs(ds):
    """A copy of the set whose every run is translated by minus its mean tip position (over samples and arms;
    the arms keep their positions relative to each other). The arrays of ``ds`` are not changed."""
    out = copy.copy(ds)
    out.demos = []
    for d in ds.demos:
        p = np.asarray(d.tip_pos, dtype=np.float64)
        out.demos.append(dataclasses.replace(d, tip_pos=p - p.reshape(-1, 3).mean(axis=0)))
    return out
