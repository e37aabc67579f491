"""The lapsim command as a user meets it: --help everywhere, one-line errors, exit codes."""

import subprocess
import sys

import pytest

from lapsim.cli import build_parser, main


def _subcommands():
    parser = build_parser()
    action = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return list(action.choices)


def test_the_contract_commands_exist():
    assert {"scenes", "record", "import", "bench", "demo"} <= set(_subcommands())


@pytest.mark.parametrize("command", _subcommands())
def test_every_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: lapsim {command}")
    assert len(out.splitlines()) > 3


def test_user_errors_are_one_line_without_traceback():
    proc = subprocess.run([sys.executable, "-m", "lapsim", "scenes", "no_such_scene"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown scene 'no_such_scene'" in lines[0] and "davinci_pin_transfer" in lines[0]


def test_scenes_table_lists_every_scene_with_its_dof(capsys):
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in out.splitlines()[2:]}
    assert set(rows) == {"laptrainer", "davinci", "laptrainer_tissue_division", "laptrainer_clip_deployment",
                         "davinci_pin_transfer", "davinci_running_suture", "davinci_running_suture_tissue"}
    for name, cells in rows.items():
        assert cells[1] == ("laptrainer" if name.startswith("laptrainer") else "davinci")
        assert int(cells[2]) == (10 if name.startswith("laptrainer") else 14)
        assert float(cells[5]) <= 0.0025  # the scene contract's bound (tests/test_contract_scenes.py)


def test_record_refuses_bad_arguments_cleanly(tmp_path, capsys):
    assert main(["record", "pin_transfer", "--n", "0", "--out", str(tmp_path / "x")]) == 2
    assert "--n" in capsys.readouterr().err


def test_default_sets_are_the_shipped_ones_from_any_folder(tmp_path, monkeypatch):
    """The commands find the shipped sets through lapsim.demos.shipped_sets_dir, not the working folder."""
    from pathlib import Path

    from lapsim.commands.reproduce.learning import shipped_set
    from lapsim.demos import MANIFEST_NAME, shipped_sets_dir

    monkeypatch.chdir(tmp_path)
    repo_demos = Path(__file__).resolve().parents[1] / "demos"
    assert shipped_sets_dir() == repo_demos
    parser = build_parser()
    assert Path(parser.parse_args(["demo"]).demos) == repo_demos
    hmc = parser.parse_args(["reproduce", "hmc-table"])
    for path in (hmc.pin_set, hmc.suture_set, shipped_set("tissue_division")):
        assert (Path(path) / MANIFEST_NAME).is_file(), path


def test_a_reader_that_goes_away_ends_the_command_quietly():
    """`lapsim scenes | head -1`: the closed pipe ends the command without a traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "lapsim", "scenes", "laptrainer"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    proc.wait(timeout=120)
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    assert proc.returncode == 141
