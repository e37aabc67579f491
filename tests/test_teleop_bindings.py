"""lapsim teleop's keyboard bindings and wrist rotation, and a run kept when the window closes.

The rotation is checked against MuJoCo's own frames (the endoscope camera's axes and the tip site's
orientation), not against the session's arithmetic; bindings files against the documented format."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from lapsim.cli import main
from lapsim.demos import load_set, read_manifest
from lapsim.errors import LapsimError
from lapsim.teleop.bindings import KEY_CODES, bindings_from, default_bindings, load_bindings
from lapsim.teleop.session import TeleopRun, replay_input, save_run

from test_teleop import camera_in_task

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "teleop" / "bindings.example.json"


def press(run: TeleopRun, name: str, every: int = 5) -> None:
    run.tick([{"source": "keyboard", "data": {"key": KEY_CODES[name]}}])
    for _ in range(every - 1):
        run.tick([])


def settle(run: TeleopRun, n: int = 80) -> None:
    for _ in range(n):
        run.tick([])


def tip_rotation(run: TeleopRun, arm: str) -> np.ndarray:
    q = run.scene.tip_pose(arm)[1]
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=float))
    return R.reshape(3, 3)


def rotvec(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R.reshape(-1))
    v = np.zeros(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


@pytest.fixture(scope="module")
def davinci():
    return TeleopRun("pin_transfer")


@pytest.mark.parametrize("plus, minus, axis", [("KP_DIVIDE", "KP_MULTIPLY", 2), ("KP_ENTER", "KP_DECIMAL", 0),
                                               ("MINUS", "EQUAL", 1)])
def test_wrist_keys_turn_the_tip_about_the_camera_axes(davinci, plus, minus, axis):
    run = davinci
    run.reset()
    arm = run.active
    settle(run, 20)
    p0, R0 = run.scene.tip_pose(arm)[0], tip_rotation(run, arm)
    for _ in range(4):
        press(run, plus)
    settle(run)
    turned = rotvec(tip_rotation(run, arm) @ R0.T)  # in the task frame
    expected = camera_in_task(run)[:, axis] * np.radians(4 * 5.0)
    assert np.linalg.norm(turned - expected) < np.radians(1.0), (np.degrees(turned), np.degrees(expected))
    assert np.linalg.norm(run.scene.tip_pose(arm)[0] - p0) < 1e-3  # about the tip: it stays where it was
    for _ in range(4):
        press(run, minus)
    settle(run)
    assert np.linalg.norm(rotvec(tip_rotation(run, arm) @ R0.T)) < np.radians(1.0)


def test_the_documented_example_file_rebinds_and_moves_keys():
    b = load_bindings(EXAMPLE)
    assert b.keys["move_right"] == ("RIGHT",) and b.keys["yaw_right"] == ("END",)
    assert b.keys["jaw_close"] == ("KP_1",)  # END moved to yaw_right; its other default stays
    assert b.keys["move_up"] == default_bindings().keys["move_up"]  # not named in the file: the defaults
    assert (b.move_step_mm, b.turn_step_deg, b.jaw_step) == (4.0, 3.0, 0.2)
    assert len(b.action_of()) == sum(len(v) for v in b.keys.values())  # every key does one thing


@pytest.mark.parametrize("content, field", [
    ({"keys": {"fly": ["A"]}}, "'keys.fly'"),
    ({"keys": {"move_up": ["NOT_A_KEY"]}}, "'keys.move_up[0]'"),
    ({"keys": {"move_up": "UP"}}, "'keys.move_up'"),
    ({"keys": {"move_up": ["W"], "save": ["W"]}}, "'keys.save[0]'"),
    ({"turn_step_deg": 90}, "'turn_step_deg'"),
    ({"move_step_mm": True}, "'move_step_mm'"),
    ({"bindings": {}}, "'bindings'"),
    ([1, 2], ""),
])
def test_a_bad_bindings_file_is_refused_in_one_line_naming_file_and_field(content, field, tmp_path, capsys):
    f = tmp_path / "keys.json"
    f.write_text(json.dumps(content))
    out = tmp_path / "set"
    assert main(["teleop", "tissue_division", "--out", str(out), "--bindings", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(f) in err[0] and field in err[0], err
    assert not out.exists()


def test_a_run_with_its_own_bindings_replays_byte_for_byte(tmp_path):
    b = bindings_from({"keys": {"move_right": ["D"], "save": ["S"], "roll_left": ["Q"]}, "move_step_mm": 3},
                      "test")
    run = TeleopRun("pin_transfer", bindings=b)
    tip0 = run.scene.tip_pose(run.active)[0]
    assert "KP_6" not in b.keys["move_right"] and b.keys["move_up"] == ("KP_8", "UP")  # named: replaced; not: kept
    for name in ("D", "D", "KP_8", "Q"):
        press(run, name)
    settle(run, 40)
    assert np.linalg.norm(run.scene.tip_pose(run.active)[0] - tip0) > 1e-3
    run.tick([{"source": "keyboard", "data": {"key": KEY_CODES["S"]}}])
    assert run.finished == "save"
    path = save_run(run, tmp_path / "set")
    log = json.loads(path.with_suffix(".input.json").read_text())
    assert log["bindings"]["keys"]["move_right"] == ["D"] and log["bindings"]["move_step_mm"] == 3.0
    _, again = replay_input(path.with_suffix(".input.json"), tmp_path / "again")
    assert again.read_bytes() == path.read_bytes()
    log["bindings"]["keys"]["move_right"] = ["NOPE"]  # a tampered log: refused before any simulation
    bad = tmp_path / "bad.input.json"
    bad.write_text(json.dumps(log))
    with pytest.raises(LapsimError, match=r"bad.input.json: field 'bindings'.*'keys.move_right\[0\]'"):
        replay_input(bad, tmp_path / "x")


def test_a_run_in_progress_when_the_window_closes_is_kept_and_replays(tmp_path, capsys):
    from lapsim.teleop.live import _recover

    run = TeleopRun("tissue_division")
    for name in ("KP_6", "KP_8", "KP_7"):
        press(run, name)
    settle(run, 40)
    out = tmp_path / "set"
    path = _recover(run, out)
    said = capsys.readouterr().out
    assert path is not None and path.name == "tissue_division_teleop_0000_recovered.npz"
    assert "window closed during a run: kept it as" in said and str(path) in said
    entry = read_manifest(out)["files"][0]
    assert entry["recovered"] is True and entry["name"] == path.name
    assert len(load_set(out)) == 1
    _, again = replay_input(path.with_suffix("").with_suffix(".input.json"), tmp_path / "again")
    assert again.read_bytes() == path.read_bytes()
