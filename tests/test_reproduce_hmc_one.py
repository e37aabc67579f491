"""lapsim reproduce hmc-table --one K: its input is checked before any fit (exit status 2, one message)."""

import pytest

from lapsim.cli import main


@pytest.mark.parametrize("k", ["7", "-1"])
def test_one_names_a_successful_demonstration(k, capsys):
    try:
        rc = main(["reproduce", "hmc-table", "--tasks", "running_suture", "--one", k, "--no-progress"])
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2
    assert f"--one {k}" in err and "successful: 0, 1, 2, 3, 4" in err and "Traceback" not in err
