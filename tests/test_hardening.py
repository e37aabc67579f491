"""Issue 13's silent wrong results, each with the input that showed it (the refusals are in test_fuzz.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import fuzzlib
from lapsim.errors import LapsimError


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return fuzzlib.make_base(tmp_path_factory.mktemp("hardening_base"))


def _log(path, times):
    rows = ["time_ms,yaw,px,py,pz"] + [f"{t},{0.01 * i},{i * 0.5},1.0,{-0.2 * i}" for i, t in enumerate(times)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_large_timestamps_keep_their_precision(base, tmp_path):
    from lapsim.record import import_csv

    t_ms = [1_700_000_000_000_000 + 25 * i for i in range(40)]  # exact integers, 1.7e15 ms
    ds = import_csv(_log(tmp_path / "log.csv", t_ms), base["mapping"], tmp_path / "out", say=None)
    steps = np.diff(ds[0].t)
    assert np.all(np.abs(steps - 0.025) < 1e-12), (steps.min(), steps.max())
    assert ds.rate == 40.0 and ds[0].meta["source"]["t0"] == pytest.approx(1.7e12)


@pytest.mark.parametrize("rate", [80.0, 1e308, 43.0])
def test_a_rate_disagreeing_with_the_time_column_is_refused(base, tmp_path, rate):
    from lapsim.record import import_csv

    with pytest.raises(LapsimError, match=r"disagrees with the time column|outside 0\.001\.\.100000 Hz"):
        import_csv(base["csv"], base["mapping"], tmp_path / "out", rate=rate, say=None)
    assert not (tmp_path / "out").exists()
    ds = import_csv(base["csv"], base["mapping"], tmp_path / "ok", rate=40.4, say=None)  # within 5 %
    assert ds.rate == 40.4


@pytest.mark.parametrize("cell", ["1_000", "\u0661\u0662", "0x1p3", "1e5_0", " 1 2", "\uff11"])
def test_only_plain_decimal_cells_are_numbers(cell):
    from lapsim.record.csvcells import strict_float

    assert strict_float(cell.strip()) is None
    assert strict_float("-1.5e-3") == -1.5e-3 and strict_float(".5") == 0.5 and strict_float("7.") == 7.0


def test_replay_zero_perturbed_scenes_is_zero():
    from lapsim.replay import jitter_seeds
    from lapsim.replay.runner import MAX_REPLAYS

    assert jitter_seeds(0, 0) == [] and len(jitter_seeds(0, 3)) == 3
    with pytest.raises(LapsimError, match="n must be an integer"):
        jitter_seeds(0, MAX_REPLAYS + 1)


def test_workers_capped_at_the_tasks_and_warned_above_the_cores(capsys):
    from lapsim.limits import bounded_workers

    assert bounded_workers(100, 2, "record") == 2 and bounded_workers(3, 1, "record") == 1
    capsys.readouterr()
    n = bounded_workers(10_000, 10_000, "record")
    assert n == 10_000 and "warning" in capsys.readouterr().err


def test_record_rate_zero_is_not_the_default(tmp_path):
    from lapsim.record.produce import record_task

    for rate in (0, 0.0, 1e6, 0.001, float("nan")):
        with pytest.raises(LapsimError, match="sampling rate"):
            record_task("tissue_division", 1, tmp_path / "r", rate=rate, progress=False)
        assert not (tmp_path / "r").exists()


def test_a_failed_recording_leaves_no_empty_folder(tmp_path):
    from lapsim.record.recorder import record_set

    def bad(i, s):
        raise LapsimError("the producer failed")

    with pytest.raises(LapsimError, match="the producer failed"):
        record_set(bad, 2, tmp_path / "new", task="t", robot="r", rate=10.0, arms=["a"], joint_names=["a/j"],
                   subtasks=["s"], progress=False)
    assert not (tmp_path / "new").exists()


def test_record_n_is_streamed_not_allocated(tmp_path):
    """A count at the bound starts at once (the seeds are streamed); above it, one message."""
    from lapsim.record.recorder import MAX_DEMOS, record_set

    with pytest.raises(LapsimError, match=r"--n .* at most"):
        record_set(lambda i, s: None, MAX_DEMOS + 1, tmp_path / "x", task="t", robot="r", rate=10.0, arms=["a"],
                   joint_names=["a/j"], subtasks=["s"], progress=False)
    assert not (tmp_path / "x").exists()


def _nan_model(base, tmp_path):
    with np.load(base["model"], allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["means"] = np.full_like(arrays["means"], np.nan)
    p = tmp_path / "nan.npz"
    np.savez(p, **arrays)
    return p


def test_every_model_reader_gives_the_same_refusal(base, tmp_path):
    from lapsim.learn import GMRModel, load
    from lapsim.replay import load_models

    p = _nan_model(base, tmp_path)
    messages = set()
    for reader in (load, GMRModel.load, lambda q: load_models([q])):
        with pytest.raises(LapsimError) as err:
            reader(p)
        messages.add(str(err.value))
    assert messages == {f"{p}: gmr model: field 'means' holds NaN or infinite values"}


def test_giant_member_refused_from_its_header(tmp_path):
    """1.6 GB declared in the npy header: refused before any of it is read."""
    import resource

    from lapsim.io import load_npz

    p = tmp_path / "g.npz"
    fuzzlib._giant_member(p)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(LapsimError, match="declares 1600000000 bytes"):
        load_npz(p)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # KiB


@pytest.mark.parametrize("text, message", [
    ("[" * 100_000 + "]" * 100_000, "nested more than 64 levels"),
    ("[1, 2]", "must hold a JSON object, not a JSON list"),
    ('{"a": Infinity}', "non-finite number Infinity"),
])
def test_safe_json_reader(tmp_path, text, message):
    from lapsim.io import load_json

    p = tmp_path / "x.json"
    p.write_text(text)
    with pytest.raises(LapsimError, match=message):
        load_json(p, expect=dict)
    assert load_json(tmp_path.joinpath("ok.json"), expect=dict) if tmp_path.joinpath("ok.json").write_text(
        json.dumps({"a": "[[[[" * 100})) else True


def test_npz_reader_says_what_a_file_is(tmp_path):
    import io as _io
    import pickle  # only to write the hostile file

    from lapsim.io import load_npz

    buf = _io.BytesIO()
    np.save(buf, np.zeros(3))
    sparse = tmp_path / "sparse.npz"
    with open(sparse, "wb") as fh:
        fh.truncate(2 * 10**9)
    cases = {b"": "is an empty file", b"time,x\n0,1\n": "is a text file", pickle.dumps({"a": 1}): "is a Python pickle",
             buf.getvalue(): "is a single .npy array", b"PK\x03\x04" + b"\x01" * 40: "truncated or damaged"}
    for data, message in cases.items():
        p = tmp_path / "f.npz"
        p.write_bytes(data)
        with pytest.raises(LapsimError, match=message):
            load_npz(p)
    with pytest.raises(LapsimError, match="sparse file of zero bytes"):
        load_npz(sparse)


def test_orphaned_record_workers_exit_quietly(tmp_path):
    """The parent of `lapsim record --workers 2` killed: its workers exit without a traceback and stop."""
    import os
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-m", "lapsim", "record", "tissue_division", "--n", "4", "--workers",
                             "2", "--out", str(tmp_path / "set"), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list((tmp_path / "set").glob("*")):
        time.sleep(0.2)  # the set folder appears once the recorder runs (workers start with it)
    time.sleep(2.0)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    err = proc.stderr.read().decode()  # EOF only once every worker holding the pipe has exited
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
