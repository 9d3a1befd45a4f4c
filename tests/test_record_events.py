"""Recordings of runs with events, through the command line: a run of K steps records the
K + 1 steps 0..K whatever its events add, the check counts steps (not the rows of one
entity), and a recording that fails the check keeps its ``.part`` name and is named in
the summary's ``failure``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from testbed.cli import main
from testbed.io.record import RerunRecorder, read_recording, read_steps

ROOT = Path(__file__).resolve().parent.parent

EVERY_KIND = """
name = "every_event_kind"
duration = 3.0
dt = 0.01
substeps = 10
[uav]
radius = 0.5
max_speed = 15.0
[[uavs]]
position = [0.0, 0.0]
[[uavs]]
position = [10.0, 0.0]
[[uavs]]
position = [10.0, 10.0]
[[uavs]]
position = [0.0, 10.0]
[[uavs]]
position = [5.0, -8.0]
[formation]
offsets = [[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0], [0.0, -12.0]]
leader = 0
[topology]
edges = [[0, 1], [1, 2], [2, 3], [3, 0], [4, 1], [4, 0]]
[target]
position = [45.0, 5.0]
[[obstacles]]
center = [30.0, 30.0]
radius = 1.0
velocity = [0.0, -2.0]
[[events]]
at = 0.3
kind = "sensor_noise"
std = 0.05
[[events]]
at = 0.5
kind = "link_down"
edge = [1, 2]
[[events]]
at = 0.8
kind = "link_up"
edge = [1, 2]
[[events]]
at = 1.0
kind = "gust"
force = [0.0, 5.0]
duration = 0.5
[[events]]
at = 1.2
kind = "uav_frozen"
uav = 3
[[events]]
at = 1.6
kind = "uav_lost"
uav = 4
[[events]]
at = 2.0
kind = "leader_lost"
"""


def _run(tmp_path, scenario, *extra):
    out = tmp_path / "out"
    code = main(["run", str(scenario), "--out", str(out), "--quiet", *extra])
    summary = json.loads((out / "summary.json").read_text())
    return code, out, summary


def _whole(out: Path, summary: dict) -> None:
    steps = summary["steps"]
    k = read_steps(out / "run.rrd")
    np.testing.assert_array_equal(k, np.arange(steps + 1))
    assert not (out / "run.rrd.part").exists()


@pytest.fixture
def every_kind(tmp_path):
    p = tmp_path / "every_kind.toml"
    p.write_text(EVERY_KIND)
    return p


def test_a_run_with_every_event_kind_records_every_step(tmp_path, every_kind):
    code, out, s = _run(tmp_path, every_kind)
    assert code == 0 and s["completed"] is True and "failure" not in s, s.get("failure")
    assert sorted({e["kind"] for e in s["events"]}) == sorted(
        ["sensor_noise", "link_down", "link_up", "gust", "uav_frozen", "uav_lost",
         "leader_lost"])
    _whole(out, s)
    # the losses add rows to world/uavs (a style row at each): the check is not a row count
    assert read_recording(out / "run.rrd")["world/uavs"] > s["steps"] + 1


@pytest.mark.parametrize("name,duration", [("stress_follower_loss", 25.0),
                                           ("stress_leader_loss", 41.0)])
def test_the_bundled_loss_scenarios_record_every_step(tmp_path, name, duration):
    """The bundled scenarios by name, cut short after their loss (at 22 s and 40 s)."""
    code, out, s = _run(tmp_path, name, "--set", f"duration={duration}")
    assert code == 0 and s["completed"] is True, s.get("failure")
    assert s["uavs_lost"] == 1
    _whole(out, s)


def test_a_recording_cut_short_fails_its_check_and_is_kept(tmp_path, every_kind, monkeypatch):
    """Negative control: a recorder that stops sending at step 150 (of 300)."""
    log_step, log_steps = RerunRecorder.log_step, RerunRecorder.log_steps

    def step(self, frame):
        if frame.k < 150:
            log_step(self, frame)

    def steps(self, cols):
        if cols.k < 150:
            log_steps(self, cols)

    monkeypatch.setattr(RerunRecorder, "log_step", step)
    monkeypatch.setattr(RerunRecorder, "log_steps", steps)
    code, out, s = _run(tmp_path, every_kind)
    assert code == 1 and s["completed"] is False
    assert not (out / "run.rrd").exists() and (out / "run.rrd.part").is_file()
    assert "holds" in s["failure"] and "of the steps 0..300" in s["failure"]
    assert "kept as run.rrd.part" in s["failure"]
    k = read_steps(out / "run.rrd.part")
    assert 0 < len(k) < s["steps"] + 1


def test_a_truncated_recording_is_kept_as_part(tmp_path, every_kind, monkeypatch):
    """Negative control: the file cut to two thirds after the recorder's close."""
    close = RerunRecorder.close

    def cut(self):
        close(self)
        p = Path(self.path)
        data = p.read_bytes()
        p.write_bytes(data[: len(data) * 2 // 3])

    monkeypatch.setattr(RerunRecorder, "close", cut)
    code, out, s = _run(tmp_path, every_kind)
    assert code == 1 and s["completed"] is False
    assert (out / "run.rrd.part").is_file() and not (out / "run.rrd").exists()
    assert "kept as run.rrd.part" in s["failure"]
