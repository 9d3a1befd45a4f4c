"""testbed.io.rundir in process: atomic files, failures in the summary, the lock, the
recording's check, the bounded readers."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest

from testbed.io import rundir as outputs
from testbed.io.rundir import OutputError, RunDir, RunDirError, atomic_write, read_series

ROOT = Path(__file__).resolve().parent.parent
CASE2 = ROOT / "scenarios" / "case2.toml"


def test_atomic_write_keeps_the_previous_file_when_the_writer_fails(tmp_path):
    p = tmp_path / "f.json"
    atomic_write(p, lambda f: f.write(b"old\n"))

    def broken(f):
        f.write(b"new, half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OutputError, match="No space left"):
        atomic_write(p, broken)
    assert p.read_bytes() == b"old\n"
    assert sorted(os.listdir(tmp_path)) == ["f.json"]  # no temporary file left


@pytest.fixture(scope="module")
def short_result():
    from testbed import load_scenario, simulate

    return simulate(load_scenario(CASE2, overrides=["duration=0.5"]))


def test_a_failed_output_is_in_the_summary_and_raised(tmp_path, monkeypatch, short_result):
    import copy

    result = copy.deepcopy(short_result)

    def full_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", full_disk)
    with pytest.raises(OutputError, match="series.npz.*No space left"):
        outputs.write_outputs(result, tmp_path)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["completed"] is False and "series.npz" in s["failure"]
    assert not (tmp_path / "series.npz").exists()
    json.loads((tmp_path / "scenario.json").read_text())  # the others are whole
    monkeypatch.undo()
    # control: the same result written without the fault is complete
    outputs.write_outputs(copy.deepcopy(short_result), tmp_path / "ok")
    assert json.loads((tmp_path / "ok" / "summary.json").read_text())["completed"] is True


def test_the_lock_refuses_a_second_holder_and_frees_on_release(tmp_path):
    first = RunDir(tmp_path / "o")
    with pytest.raises(OutputError, match=f"in use by another run \\(pid {os.getpid()}"):
        RunDir(tmp_path / "o")
    first.release()
    RunDir(tmp_path / "o").release()


def test_finish_recording_keeps_only_a_whole_recording(tmp_path):
    from testbed.cli import main

    out = tmp_path / "run"
    assert main(["run", str(CASE2), "--out", str(out), "--quiet", "--set", "duration=0.5"]) == 0
    whole = (out / "run.rrd").read_bytes()
    part = tmp_path / "a.rrd.part"
    part.write_bytes(whole)
    assert outputs.finish_recording(part, tmp_path / "a.rrd", 50, None) is None
    assert (tmp_path / "a.rrd").read_bytes() == whole and not part.exists()
    part.write_bytes(whole)  # the right file, the wrong count: refused, kept as .part
    why = outputs.finish_recording(part, tmp_path / "b.rrd", 60, None)
    assert "holds 51 of the steps 0..60 (from 0 to 50)" in why and "kept as a.rrd.part" in why
    assert part.read_bytes() == whole and not (tmp_path / "b.rrd").exists()
    part.write_bytes(whole[: len(whole) * 2 // 3])  # cut
    why = outputs.finish_recording(part, tmp_path / "c.rrd", 50, None)
    assert why and "kept as a.rrd.part" in why and part.is_file()
    assert not (tmp_path / "c.rrd").exists()


def test_read_series_reads_a_real_file_and_refuses_a_lying_header(tmp_path):
    a = np.arange(12.0).reshape(2, 3, 2)
    np.savez_compressed(tmp_path / "s.npz", positions=a, series_x=np.arange(2.0))
    got = read_series(tmp_path / "s.npz")
    np.testing.assert_array_equal(got["positions"], a)
    assert sorted(got) == ["positions", "series_x"]
    with pytest.raises(RunDirError, match="--max-read-bytes"):
        read_series(tmp_path / "s.npz", max_bytes=100)


def test_watchdog_returns_values_and_times_out():
    import threading

    assert outputs.within(5, lambda: 7, "x") == 7
    gate = threading.Event()
    with pytest.raises(outputs.RecorderHung, match="did not return within 0.2 s"):
        outputs.within(0.2, gate.wait, "start")
    gate.set()
