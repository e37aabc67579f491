"""The CSV importer: units, orientations, labels, NaN repair, and malformed logs/mappings rejected."""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from lapsim.demos import load_set
from lapsim.errors import LapsimError
from lapsim.commands.import_logs import add_import_arguments, run_import
from lapsim.record import import_csv

SUBTASKS = ["reach", "grab", "carry"]
T = 60
DT = 0.025  # 40 Hz


def truth():
    """Ground truth in SI: t, joints, tip path (piecewise linear in x so that gaps are recovered exactly)."""
    t = np.arange(T) * DT
    yaw = 0.2 * np.sin(2.0 * t)
    ins = 0.05 + 0.01 * t
    x = 0.01 + 0.02 * t
    y = 0.03 * np.cos(t)
    z = -0.01 * t
    a = 0.8 * t  # rotation about z, rate 0.8 rad/s
    grip = 0.3 + 0.1 * np.sin(3 * t)
    label = np.repeat([0, 1, 2], T // 3)
    return dict(t=t, yaw=yaw, ins=ins, x=x, y=y, z=z, a=a, grip=grip, label=label)


def num(v) -> str:
    return repr(float(v))


def write_csv(path: Path, columns: dict[str, list]) -> Path:
    names = list(columns)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for i in range(len(columns[names[0]])):
            w.writerow([columns[n][i] for n in names])
    return path


def base_columns(g=None, orientation="quat_xyzw"):
    g = g or truth()
    cols = {
        "time_ms": [f"{v * 1000:.6f}" for v in g["t"]],
        "r_yaw_deg": [num(math.degrees(v)) for v in g["yaw"]],
        "r_ins_mm": [num(v * 1000) for v in g["ins"]],
        "px": [num(v * 1000) for v in g["x"]],
        "py": [num(v * 1000) for v in g["y"]],
        "pz": [num(v * 1000) for v in g["z"]],
        "grip": [num(v) for v in g["grip"]],
        "phase": [SUBTASKS[k] for k in g["label"]],
        "comment": ["free text, ignored"] * T,
    }
    c, s = np.cos(g["a"]), np.sin(g["a"])
    if orientation == "quat_xyzw":
        cols.update(qx=["0"] * T, qy=["0"] * T, qz=[num(v) for v in np.sin(g["a"] / 2)],
                    qw=[num(v) for v in np.cos(g["a"] / 2)])
    else:
        R = np.zeros((T, 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1
        for k in range(9):
            cols[f"r{k}"] = [num(v) for v in R[:, k // 3, k % 3]]
    return cols


def base_mapping(orientation="quat_xyzw"):
    ori = ({"quaternion": ["qx", "qy", "qz", "qw"], "order": "xyzw"} if orientation == "quat_xyzw"
           else {"matrix": [f"r{k}" for k in range(9)]})
    return {
        "task": "pin_transfer", "robot": "davinci", "time": {"column": "time_ms", "unit": "ms"},
        "subtasks": SUBTASKS, "automatable": [False, True, False], "label": "phase", "subject": "S2",
        "length_unit": "mm",
        "arms": {"R": {
            "joints": [{"name": "yaw", "column": "r_yaw_deg", "unit": "deg"},
                       {"name": "insertion", "column": "r_ins_mm", "unit": "mm"}],
            "tip_position": ["px", "py", "pz"], "tip_orientation": ori, "jaw": "grip",
        }},
    }


def setup(tmp_path, cols=None, mapping=None, name="log1.csv"):
    csv_path = write_csv(tmp_path / name, cols if cols is not None else base_columns())
    map_path = tmp_path / "map.json"
    map_path.write_text(json.dumps(mapping if mapping is not None else base_mapping()))
    return csv_path, map_path


def test_import_units_labels_and_derived_velocities(tmp_path, capsys):
    csv_path, map_path = setup(tmp_path)
    s = import_csv(csv_path, map_path, tmp_path / "out")
    g = truth()
    assert (s.task, s.robot, s.arms, s.joint_names) == ("pin_transfer", "davinci", ("R",), ("R/yaw", "R/insertion"))
    assert s.joint_units == ("rad", "m") and s.subtasks == tuple(SUBTASKS) and s.automatable == (False, True, False)
    assert s.rate == pytest.approx(40.0) and s.subjects == ("S2",)
    d = s[0]
    assert d.name == "log1" and len(d) == T
    np.testing.assert_allclose(d.t, g["t"], atol=1e-9)
    np.testing.assert_allclose(d.qpos[:, 0], g["yaw"], atol=1e-12)
    np.testing.assert_allclose(d.qpos[:, 1], g["ins"], atol=1e-12)
    np.testing.assert_allclose(d.tip_pos[:, 0], np.stack([g["x"], g["y"], g["z"]], 1), atol=1e-12)
    np.testing.assert_allclose(d.tip_quat[:, 0], np.stack(
        [np.cos(g["a"] / 2), 0 * g["a"], 0 * g["a"], np.sin(g["a"] / 2)], 1), atol=1e-12)
    np.testing.assert_allclose(d.jaw[:, 0], g["grip"], atol=1e-12)
    np.testing.assert_array_equal(d.label, g["label"])
    assert d.segment(1) == slice(20, 40)
    # derived by finite differences: compare with the analytic derivatives (interior, O(dt^2))
    np.testing.assert_allclose(d.qvel[1:-1, 0], 0.4 * np.cos(2 * g["t"][1:-1]), atol=1e-3)
    np.testing.assert_allclose(d.tip_linvel[:, 0, 0], 0.02, atol=1e-9)
    np.testing.assert_allclose(d.tip_angvel[1:-1, 0], np.tile([0, 0, 0.8], (T - 2, 1)), atol=1e-4)
    np.testing.assert_array_equal(d.master_pos, d.tip_pos)  # filled, and said so
    derived = d.meta["import"]["derived"]
    assert "arms.R.joint_velocities" in derived and "arms.R.tip_angular_velocity" in derived
    assert any("master_position" in f for f in d.meta["import"]["filled"])
    out = capsys.readouterr().out
    assert "derived by finite differences" in out and "master_position (copied from the tip)" in out
    assert d.meta["source"]["file"] == "log1.csv" and d.meta["import"]["nan_repair"] == []


def test_rotation_matrix_columns(tmp_path):
    csv_path, map_path = setup(tmp_path, base_columns(orientation="matrix"), base_mapping("matrix"))
    d = import_csv(csv_path, map_path, tmp_path / "out", say=None)[0]
    a = truth()["a"]
    np.testing.assert_allclose(d.tip_quat[:, 0], np.stack([np.cos(a / 2), 0 * a, 0 * a, np.sin(a / 2)], 1),
                               atol=1e-9)


def test_nan_gaps_repaired_and_reported(tmp_path, capsys):
    cols = base_columns()
    for i in range(10, 14):
        cols["px"][i] = ""  # x is linear in t: interpolation must give it back exactly
    cols["py"][30] = "NaN"
    cols["qz"][45] = "nan"
    cols["r_ins_mm"][0] = ""  # leading gap: held at the first valid value
    csv_path, map_path = setup(tmp_path, cols)
    s = import_csv(csv_path, map_path, tmp_path / "out")
    d, g = s[0], truth()
    np.testing.assert_allclose(d.tip_pos[:, 0, 0], g["x"], atol=1e-12)
    y_fix = 0.5 * (g["y"][29] + g["y"][31])
    assert d.tip_pos[30, 0, 1] == pytest.approx(y_fix, abs=1e-12)
    assert d.qpos[0, 1] == pytest.approx(g["ins"][1], abs=1e-12)
    assert np.linalg.norm(d.tip_quat[45, 0]) == pytest.approx(1.0, abs=1e-12)
    rep = {(r["field"], r["data_row"], r["n_samples"], r["kind"]) for r in d.meta["import"]["nan_repair"]}
    assert rep == {("arms.R.tip_position[px]", 11, 4, "interior"), ("arms.R.tip_position[py]", 31, 1, "interior"),
                   ("arms.R.tip_orientation[qw]", 46, 1, "interior"),
                   ("arms.R.tip_orientation[qx]", 46, 1, "interior"),
                   ("arms.R.tip_orientation[qy]", 46, 1, "interior"),
                   ("arms.R.tip_orientation[qz]", 46, 1, "interior"),
                   ("arms.R.joints[r_ins_mm]", 1, 1, "leading")}
    assert s.manifest["files"][0]["nan_repaired"] == 4 + 1 + 4 + 1
    out = capsys.readouterr().out
    assert "repaired 7 NaN gap(s), 10 cell(s)" in out and "data rows 11..14" in out


def test_several_files_glob_rate_and_integer_labels(tmp_path):
    g = truth()
    mapping = base_mapping()
    del mapping["time"]
    mapping["rate"] = 40.0
    mapping["label"] = {"column": "phase", "first": 1}
    for k in range(3):
        cols = base_columns()
        cols["phase"] = [str(v + 1) for v in g["label"]]
        cols["px"] = [num((v + k * 0.001) * 1000) for v in g["x"]]
        write_csv(tmp_path / f"trial_{k}.csv", cols)
    (tmp_path / "map.json").write_text(json.dumps(mapping))
    s = import_csv([str(tmp_path / "trial_*.csv")], tmp_path / "map.json", tmp_path / "out", say=None)
    assert [d.name for d in s] == ["trial_0", "trial_1", "trial_2"]
    for k, d in enumerate(s):
        np.testing.assert_allclose(d.t, np.arange(T) / 40.0)
        np.testing.assert_allclose(d.tip_pos[:, 0, 0], g["x"] + k * 0.001, atol=1e-12)
        np.testing.assert_array_equal(d.label, g["label"])


def test_cli_functions(tmp_path, capsys):
    csv_path, map_path = setup(tmp_path)
    parser = add_import_arguments(argparse.ArgumentParser(prog="lapsim import"))
    args = parser.parse_args([str(csv_path), "--mapping", str(map_path), "--out", str(tmp_path / "o"), "--quiet"])
    assert run_import(args) == 0
    out = capsys.readouterr().out
    assert "imported 1 demonstration(s) of pin_transfer" in out and "derived" not in out
    assert len(load_set(tmp_path / "o")) == 1


# ------------------------------------------------------------------------------------------------
# malformed logs and mappings: one clear message naming the file and the field; nothing written

def _cols(change):
    def f():
        c = base_columns()
        change(c)
        return c
    return f


def _map(change):
    def f():
        m = copy.deepcopy(base_mapping())
        change(m)
        return m
    return f


def _set_cell(col, row, value):
    def change(c):
        c[col][row] = value
    return change


def _time_back(c):
    c["time_ms"][7] = c["time_ms"][6]


def _bad_quat(c):
    c["qw"][9] = "2.0"


def _labels_back(c):
    c["phase"][50] = "reach"


BAD = [
    ("missing column", _cols(lambda c: c.pop("py")), None, r"log1\.csv: column 'py' \(named in .*map\.json field 'arms\.R\.tip_position'\) is not in the file"),
    ("mapping column typo", None, _map(lambda m: m["arms"]["R"].update(jaw="Grip")), r"column 'Grip' .*field 'arms\.R\.jaw'.*did you mean 'grip'"),
    ("unknown mapping field", None, _map(lambda m: m["arms"]["R"].update(tip_postion=["px", "py", "pz"])), r"map\.json: field 'arms\.R\.tip_postion' unknown"),
    ("unknown top field", None, _map(lambda m: m.update(sampling=40)), r"map\.json: field 'sampling' unknown"),
    ("non-numeric cell", _cols(_set_cell("px", 5, "12,5mm")), None, r"log1\.csv: data row 6, column 'px' \(arms\.R\.tip_position\): '12,5mm' is not a number"),
    ("time not increasing", _cols(_time_back), None, r"log1\.csv: data row 8, column 'time_ms' \(time\): time is not strictly increasing"),
    ("time gap", _cols(_set_cell("time_ms", 3, "")), None, r"data row 4, column 'time_ms' \(time\) is empty"),
    ("bad quaternion", _cols(_bad_quat), None, r"data row 10, columns \['qx', 'qy', 'qz', 'qw'\] \(arms\.R\.tip_orientation\): not a unit quaternion"),
    ("quaternion order", None, _map(lambda m: m["arms"]["R"]["tip_orientation"].update(order="zyxw")), r"field 'arms\.R\.tip_orientation\.order' must be 'wxyz' or 'xyzw'"),
    ("matrix column count", None, _map(lambda m: m["arms"]["R"].update(tip_orientation={"matrix": ["a"] * 8})), r"field 'arms\.R\.tip_orientation\.matrix' lists 8 columns, expected 9"),
    ("labels out of order", _cols(_labels_back), None, r"data row 51, column 'phase' \(label\): subtask goes back from 'carry' to 'reach'"),
    ("unknown label", _cols(_set_cell("phase", 4, "sew")), None, r"data row 5, column 'phase' \(label\): 'sew' is neither a subtask name"),
    ("label out of range", _cols(_set_cell("phase", 59, "3")), None, r"data row 60, column 'phase' \(label\): '3' is outside the 3 subtasks"),
    ("missing task", None, _map(lambda m: m.pop("task")), r"map\.json: field 'task' missing"),
    ("no time no rate", None, _map(lambda m: m.pop("time")), r"field 'time' and field 'rate' both missing"),
    ("whole column empty", _cols(lambda c: c.update(grip=[""] * T)), None, r"log1\.csv: column 'grip' \(arms\.R\.jaw\) is empty in every row"),
    ("infinite cell", _cols(_set_cell("pz", 2, "inf")), None, r"data row 3, column 'pz' \(arms\.R\.tip_position\) is infinite"),
    ("bad length unit", None, _map(lambda m: m.update(length_unit="inch")), r"field 'length_unit' is 'inch'"),
    ("automatable count", None, _map(lambda m: m.update(automatable=[True])), r"field 'automatable' must be a list of 3 booleans"),
]


@pytest.mark.parametrize("case, cols, mapping, message", BAD, ids=[b[0] for b in BAD])
def test_malformed_input_rejected_nothing_written(tmp_path, case, cols, mapping, message):
    csv_path, map_path = setup(tmp_path, cols() if cols else None, mapping() if mapping else None)
    with pytest.raises(LapsimError, match=message):
        import_csv(csv_path, map_path, tmp_path / "out", say=None)
    assert not (tmp_path / "out").exists()


def test_ragged_row_duplicate_header_and_bad_json(tmp_path):
    csv_path, map_path = setup(tmp_path)
    lines = csv_path.read_text().splitlines()
    csv_path.write_text("\n".join(lines[:5] + [lines[5] + ",extra"] + lines[6:]) + "\n")
    with pytest.raises(LapsimError, match=r"log1\.csv: data row 5 has 14 cells, the header has 13"):
        import_csv(csv_path, map_path, tmp_path / "out", say=None)
    csv_path.write_text("a,b,a\n1,2,3\n4,5,6\n")
    with pytest.raises(LapsimError, match=r"log1\.csv: column 'a' appears twice in the header"):
        import_csv(csv_path, map_path, tmp_path / "out", say=None)
    map_path.write_text("{'task': 'x'}")
    with pytest.raises(LapsimError, match=r"map\.json: not valid JSON"):
        import_csv(csv_path, map_path, tmp_path / "out", say=None)


def test_rotation_matrix_not_orthonormal(tmp_path):
    cols = base_columns(orientation="matrix")
    cols["r0"][12] = "1.5"
    csv_path, map_path = setup(tmp_path, cols, base_mapping("matrix"))
    with pytest.raises(LapsimError, match=r"data row 13, columns r0\.\.r8 \(arms\.R\.tip_orientation\): the rotation "
                                          r"matrix is not orthonormal"):
        import_csv(csv_path, map_path, tmp_path / "out", say=None)


def test_existing_output_untouched(tmp_path):
    csv_path, map_path = setup(tmp_path)
    import_csv(csv_path, map_path, tmp_path / "out", say=None)
    before = {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()}
    with pytest.raises(LapsimError, match=r"out: already holds a demonstration set; import into a new or empty"):
        import_csv(csv_path, map_path, tmp_path / "out", say=None)
    assert {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()} == before
    # a second, bad log among several: nothing at all is written
    cols = base_columns()
    cols["px"][3] = "oops"
    write_csv(tmp_path / "log2.csv", cols)
    with pytest.raises(LapsimError, match=r"log2\.csv: data row 4, column 'px'"):
        import_csv([csv_path, tmp_path / "log2.csv"], map_path, tmp_path / "new", say=None)
    assert not (tmp_path / "new").exists()
    with pytest.raises(LapsimError, match=r"nomatch_\*\.csv: no file matches"):
        import_csv([str(tmp_path / "nomatch_*.csv")], map_path, tmp_path / "new", say=None)


def test_readme_mapping_example_works(tmp_path):
    """The mapping shown in demos/README.md is accepted, with every optional field in use."""
    text = (Path(__file__).resolve().parents[1] / "demos" / "README.md").read_text()
    mapping = json.loads(text.split("```json", 1)[1].split("```", 1)[0])
    g = truth()
    a = g["a"]
    c, s = np.cos(a), np.sin(a)
    cols = {"timestamp": [num(v * 1000) for v in g["t"]], "phase": [str(k + 1) for k in g["label"]],
            "psm1_yaw": [num(v) for v in g["yaw"]], "psm1_ins": [num(v * 1000) for v in g["ins"]],
            "psm1_yaw_v": [num(v) for v in 0.4 * np.cos(2 * g["t"])], "psm1_ins_v": ["10.0"] * T,
            "x": [num(v * 1000) for v in g["x"]], "y": [num(v * 1000) for v in g["y"]],
            "z": [num(v * 1000) for v in g["z"]], "qx": ["0"] * T, "qy": ["0"] * T,
            "qz": [num(v) for v in np.sin(a / 2)], "qw": [num(v) for v in np.cos(a / 2)],
            "grip": [num(math.degrees(v)) for v in g["grip"]], "vx": ["20"] * T, "vy": ["0"] * T, "vz": ["-10"] * T,
            "wx": ["0"] * T, "wy": ["0"] * T, "wz": [num(math.degrees(0.8))] * T,
            "mx": [num(v) for v in g["x"]], "my": ["0"] * T, "mz": ["0"] * T,
            "m00": [num(v) for v in c], "m01": [num(-v) for v in s], "m02": ["0"] * T,
            "m10": [num(v) for v in s], "m11": [num(v) for v in c], "m12": ["0"] * T,
            "m20": ["0"] * T, "m21": ["0"] * T, "m22": ["1"] * T, "clutch": ["0"] * (T - 5) + ["1"] * 5}
    write_csv(tmp_path / "run.csv", cols)
    (tmp_path / "m.json").write_text(json.dumps(mapping))
    d = import_csv(tmp_path / "run.csv", tmp_path / "m.json", tmp_path / "out", say=None)[0]
    assert d.meta["import"]["derived"] == [] and d.meta["import"]["filled"] == []
    np.testing.assert_allclose(d.qvel[:, 1], 0.01)
    np.testing.assert_allclose(d.jaw[:, 0], g["grip"], atol=1e-12)
    np.testing.assert_allclose(d.tip_linvel[:, 0], np.tile([0.02, 0, -0.01], (T, 1)))
    np.testing.assert_allclose(d.tip_angvel[:, 0, 2], 0.8)
    np.testing.assert_allclose(d.master_quat[:, 0], d.tip_quat[:, 0], atol=1e-9)
    np.testing.assert_array_equal(d.clutch[:, 0], np.arange(T) >= T - 5)
    assert d.label[0] == 0 and d.label[-1] == 2  # integer labels with first = 1


def test_semicolon_csv(tmp_path):
    csv_path, map_path = setup(tmp_path)
    text = csv_path.read_text().replace(",", ";")
    (tmp_path / "semi.csv").write_text(text)
    a = import_csv(csv_path, map_path, tmp_path / "a", say=None)[0]
    b = import_csv(tmp_path / "semi.csv", map_path, tmp_path / "b", say=None)[0]
    np.testing.assert_array_equal(a.tip_pos, b.tip_pos)
    np.testing.assert_array_equal(a.qpos, b.qpos)


def test_time_offset_shifted_to_zero(tmp_path):
    cols = base_columns()
    cols["time_ms"] = [f"{1.7e12 + v * 1000:.3f}" for v in truth()["t"]]  # epoch milliseconds
    csv_path, map_path = setup(tmp_path, cols)
    d = import_csv(csv_path, map_path, tmp_path / "out", say=None)[0]
    np.testing.assert_allclose(d.t, truth()["t"], atol=1e-6)
    assert d.t[0] == 0.0 and d.meta["source"]["t0"] == pytest.approx(1.7e9)
