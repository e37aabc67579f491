"""The real-data path of issue 11 (lapsim.bench.learn_real): logs whose files each have their own sampling step
import (resampled onto the set's rate), the JIGSAWS-like stand-in has JIGSAWS's layout, and on the LASA
handwriting set (when a copy is present: LAPSIM_REAL_DATA=<folder with lasa/*.mat>) the user path scores."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from lapsim.bench import learn_real
from lapsim.demos import load_set
from lapsim.record.importer import import_csv


def _log(path: Path, t: np.ndarray) -> None:
    x = 0.002 * t + 0.01  # m, linear in time: linear interpolation reproduces it exactly
    lab = (t >= 0.5).astype(int)
    rows = ["t,x,y,z,phase"] + [f"{a:.9f},{b:.9f},0.5,{0.1 * a:.9f},{c}" for a, b, c in zip(t, x, lab)]
    path.write_text("\n".join(rows) + "\n")


def test_files_with_their_own_step_are_resampled_onto_the_set_rate(tmp_path):
    for name, n in (("a", 101), ("b", 101), ("c", 51)):  # 100, 100 and 50 Hz over 1 s
        _log(tmp_path / f"{name}.csv", np.linspace(0.0, 1.0, n))
    mp = tmp_path / "map.json"
    mp.write_text(json.dumps({"task": "t", "robot": "r", "time": "t", "subtasks": ["one", "two"],
                              "label": "phase", "arms": {"R": {"tip_position": ["x", "y", "z"]}}}))
    lines: list[str] = []
    s = import_csv(sorted(tmp_path.glob("*.csv")), mp, tmp_path / "set", say=lines.append)
    assert s.rate == pytest.approx(100.0)
    assert any("c.csv: sampled at 50 Hz, resampled" in line for line in lines)
    c = s.demos[2]
    assert len(c) == 101 and np.allclose(np.diff(c.t), 0.01)
    assert np.allclose(c.tip_pos[:, 0, 0], 0.002 * c.t + 0.01, atol=1e-9)
    assert np.allclose(c.tip_pos[:, 0, 2], 0.1 * c.t, atol=1e-9)
    assert np.array_equal(c.label, (c.t >= 0.5 - 1e-9).astype(int))
    assert c.meta["import"]["resampled"] == {"from_hz": 50.0, "from_samples": 51, "to_hz": 100.0}
    assert "resampled" not in s.demos[0].meta["import"]
    assert np.allclose(np.linalg.norm(c.tip_quat, axis=-1), 1.0)


def test_jigsaws_like_set_has_the_layout_and_imports(tmp_path):
    csvs, mp = learn_real.write_jigsaws_like(tmp_path / "csv", n_trials=25, seed=0)
    lengths = [sum(1 for _ in open(p)) - 1 for p in csvs]
    assert len(csvs) == 25 and len(set(lengths)) >= 20 and 1000 <= min(lengths) and max(lengths) <= 6000
    s = import_csv(csvs, mp, tmp_path / "set", say=None)
    assert s.rate == pytest.approx(30.0) and list(s.arms) == ["PSM1", "PSM2"]
    R = s.demos[0].tip_quat
    assert np.allclose(np.linalg.norm(R, axis=-1), 1.0) and np.ptp(s.demos[0].jaw) > 0.1
    again, _ = learn_real.write_jigsaws_like(tmp_path / "again", n_trials=25, seed=0)
    assert all(a.read_bytes() == b.read_bytes() for a, b in zip(csvs, again))


REAL = os.environ.get("LAPSIM_REAL_DATA")


@pytest.mark.skipif(not REAL or not list((Path(REAL or ".") / "lasa").glob("*.mat")),
                    reason="no LASA copy (set LAPSIM_REAL_DATA; lapsim bench learn-real --fetch --data DIR)")
def test_lasa_shape_through_the_user_path(tmp_path):
    mat = Path(REAL) / "lasa" / "Angle.mat"
    demos = learn_real.lasa_demos(mat)
    assert len(demos) == 7 and all(p.shape == (1000, 2) for _, p in demos)
    csvs, mp = learn_real.write_lasa_csvs(mat, tmp_path / "csv")
    rows = learn_real.score_user_path(csvs, mp, tmp_path, {"hand": ["x", "y", "z"]}, methods=("average",))
    assert rows[0]["relative"] <= 0.95 and rows[0]["beats_best"], rows
    assert len(load_set(tmp_path / "set")) == 7
