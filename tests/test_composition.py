"""The composition matrix, through the command line: every event kind, a moving obstacle
and a run with neither, each flown by ``paper``, ``apf``, ``cbf``, ``orca`` and a plug-in
controller (``examples/avoid_obstacles.py:make``), with the recording on and off, and the
paper's law on both its steppers (its own law, ``controller.name = "paper"``, and the
same law by the plain contract, ``controller.name = "testbed.control:paper"``).

Each case is a 3 s run (300 control steps) of four UAVs, its event at t = 1 s. Every case
must exit 0 with a complete summary, the event named in the summary at its step and, with
the recording on, a whole recording (steps 0..K, no ``.part`` left) with the event's line
in ``log/events`` at that step (the moving obstacle: its centre at c0 + v t at every
step, and in the clearance); its sampled minima must be those of its true trajectory; and
its minima must agree with its contacts, kind by kind (``min_separation`` is a centre
distance: a UAV-UAV contact means <= r_i + r_j, none means more; a UAV-obstacle contact
means ``min_clearance`` <= 0, none means > 0).

Three more cases fly what a UAV knows: lossy, late links (``[comms]``, alone and with a
loss of a UAV) and short-range, noisy sensing (``[sensing]``); a case with links must
report its messages and, recorded, draw its stale links and the links' series.

The runs are flown by two worker processes (``main`` called in-process, many runs each),
once per session; the tests read what the runs left.
"""

from __future__ import annotations

import copy
import json
import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
DT, DURATION, EVENT_AT = 0.01, 3.0, 1.0
STEPS = round(DURATION / DT)

BASE = {
    "name": "composition", "duration": DURATION, "dt": DT, "substeps": 10,
    "uav": {"radius": 0.5, "max_speed": 15.0},
    "uavs": [{"position": p} for p in ([0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0])],
    "formation": {"offsets": [[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]],
                  "leader": 0},
    "topology": {"edges": [[0, 1], [1, 2], [2, 3], [3, 0]]},
    "target": {"position": [45.0, 5.0]},
    "obstacles": [{"center": [30.0, -12.0], "radius": 1.5}],
}
TOUCH = 2 * BASE["uav"]["radius"]  # [m] the centre distance of two UAVs touching
# "moving_obstacle": a disc of 3 m rammed at 20 m/s through the row y = 0 of the square
# (most laws cannot dodge it in time: real contacts for the minima's check)
MOVING = {"center": [40.0, 0.0], "radius": 3.0, "velocity": [-20.0, 0.0]}
# the case's one event, at EVENT_AT
EVENTS = {
    "uav_lost": {"kind": "uav_lost", "uav": 2},
    "uav_frozen": {"kind": "uav_frozen", "uav": 3},
    "link_down": {"kind": "link_down", "edge": [1, 2]},
    "link_up": {"kind": "link_up", "edge": [0, 2]},
    "leader_lost": {"kind": "leader_lost"},
    "sensor_noise": {"kind": "sensor_noise", "std": 0.05},
    "gust": {"kind": "gust", "force": [0.0, 20.0], "duration": 1.0},
}
# what the UAVs know: lossy, late links (alone and with a loss), and short-range noisy sensing
COMMS = {"delay": {"min": 0.05, "max": 0.2}, "drop": 0.1, "rate": 20.0, "range": 60.0}
KNOWING = {
    "comms": {"comms": COMMS},
    "comms_uav_lost": {"comms": COMMS, "events": [{"at": EVENT_AT, **EVENTS["uav_lost"]}]},
    "sensing": {"sensing": {"range": 12.0, "noise": 0.05}},
}
CASES = [*EVENTS, "moving_obstacle", *KNOWING, "none"]
# controller label -> [controller] name
CONTROLLERS = {
    "paper": "paper",
    "paper_plain": "testbed.control:paper",
    "apf": "apf",
    "cbf": "cbf",
    "orca": "orca",
    "plugin": "avoid_obstacles:make",
}
MATRIX = [(case, ctrl, record) for case in CASES for ctrl in CONTROLLERS
          for record in (True, False)]


def scenario(case: str, controller: str) -> dict:
    """The scenario of one case as a dict (written as a TOML file by :func:`toml`)."""
    d = copy.deepcopy(BASE)
    d["controller"] = {"name": controller}
    if case == "moving_obstacle":
        d["obstacles"].append(copy.deepcopy(MOVING))
    elif case in EVENTS:
        d["events"] = [{"at": EVENT_AT, **EVENTS[case]}]
    elif case in KNOWING:
        d.update(copy.deepcopy(KNOWING[case]))
    return d


def event_of(case: str) -> str | None:
    """The kind of the case's one event, or None."""
    if case in EVENTS:
        return case
    return KNOWING.get(case, {}).get("events", [{}])[0].get("kind")


def _value(v) -> str:
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return json.dumps(v)


def toml(d: dict) -> str:
    """``d`` as a TOML file: scalars and inline tables at the top, lists of tables as
    ``[[key]]`` blocks."""
    lines, blocks = [], []
    for k, v in d.items():
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for x in v:
                blocks += [f"[[{k}]]", *(f"{a} = {_value(b)}" for a, b in x.items())]
        else:
            lines.append(f"{k} = {_value(v)}")
    return "\n".join(lines + blocks) + "\n"


def case_id(case: str, ctrl: str, record: bool) -> str:
    return f"{case}-{ctrl}-{'rec' if record else 'norec'}"


def _fly(job: tuple[str, str, bool, str]) -> tuple[str, int]:
    """One case through ``testbed run`` in this (worker) process: its id and exit code."""
    case, ctrl, record, base = job
    from testbed.cli import main

    if str(EXAMPLES) not in sys.path:
        sys.path.insert(0, str(EXAMPLES))
    name = case_id(case, ctrl, record)
    path = Path(base) / f"{name}.toml"
    path.write_text(toml(scenario(case, CONTROLLERS[ctrl])))
    argv = ["run", str(path), "--out", str(Path(base) / name), "--quiet"]
    return name, main(argv + ([] if record else ["--no-record"]))


@pytest.fixture(scope="module")
def flown(tmp_path_factory) -> dict[str, tuple[int, Path]]:
    """Every case of :data:`MATRIX`, flown by two worker processes (spawned: the
    recorder's threads do not survive a fork): id -> (exit code, output directory)."""
    base = tmp_path_factory.mktemp("composition")
    jobs = [(c, k, r, str(base)) for c, k, r in MATRIX]
    with ProcessPoolExecutor(max_workers=2,
                             mp_context=multiprocessing.get_context("spawn")) as pool:
        codes = dict(pool.map(_fly, jobs, chunksize=1))
    return {name: (code, base / name) for name, code in codes.items()}


# ------------------------------------------------------------------ the checks
def check_minima(summary: dict, touch: float) -> None:
    """Contacts and minima agree, kind by kind (``min_separation`` is a centre distance,
    ``min_clearance`` a surface gap, both over the whole motion): a UAV-UAV contact
    implies min_separation <= touch (r_i + r_j [m]), none implies min_separation > touch;
    a UAV-obstacle contact implies min_clearance <= 0, none implies min_clearance > 0."""
    c = summary["contacts"]
    sep, clr = summary["min_separation"], summary["min_clearance"]
    if c["uav_uav"] > 0:
        assert sep <= touch, f"{c['uav_uav']} UAV-UAV contacts, min_separation {sep}"
    else:
        assert sep > touch, f"no UAV-UAV contact, min_separation {sep} <= {touch}"
    if c["uav_obstacle"] > 0:
        assert clr <= 0.0, f"{c['uav_obstacle']} UAV-obstacle contacts, min_clearance {clr}"
    else:
        assert clr > 0.0, f"no UAV-obstacle contact, min_clearance {clr} <= 0"


def check_steps(rrd: Path, steps: int) -> None:
    """The recording's ``step`` timeline holds exactly 0..steps."""
    from testbed.io.record import read_steps

    np.testing.assert_array_equal(read_steps(rrd), np.arange(steps + 1))


def event_lines(rrd: Path) -> list[tuple[int, str]]:
    """The ``log/events`` lines of a recording: (step, text)."""
    from testbed.io.record import read_columns

    cols = read_columns(rrd)
    steps = cols.get(("/log/events", "step"), [])
    texts = cols.get(("/log/events", "TextLog:text"), [])
    return [(int(k), str(t[0])) for k, t in zip(steps, texts)]


def check_event_summary(summary: dict, kind: str) -> dict:
    """The summary's ``events`` hold exactly the one event ``kind``, applied at EVENT_AT
    (its step); that entry."""
    ev = summary.get("events", [])
    assert [e["kind"] for e in ev] == [kind], ev
    e = ev[0]
    assert e["at"] == EVENT_AT and e["step"] == round(EVENT_AT / DT), e
    return e


def check_event_recorded(rrd: Path, entry: dict) -> None:
    """The recording's event log has the summary's event at its step, by its text."""
    lines = event_lines(rrd)
    assert (entry["step"], f"t={EVENT_AT:.2f} s: {entry['what']}") in lines, lines


def obstacles_at(case: str, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The case's obstacles where they are at the times ``t`` (K + 1,): centres
    (K + 1, M, 2) [m] (the moving one at c0 + v t), radii (M,) [m]."""
    obs = BASE["obstacles"] + ([MOVING] if case == "moving_obstacle" else [])
    centres = np.stack([np.array(o["center"])[None] + t[:, None] * np.array(
        o.get("velocity", [0.0, 0.0]))[None] for o in obs], axis=1)
    return centres, np.array([o["radius"] for o in obs])


def check_sampled_minima(case: str, out: Path) -> None:
    """The summary's ``min_separation_sampled`` and ``min_clearance_sampled`` are those of
    the true trajectory (series.npz: the UAVs in the world at each control step, a lost
    one's rows nan, a frozen one still a UAV) to the scenario's obstacles where they are:
    what the controller saw (noisy positions, frozen UAVs as discs) does not enter."""
    z = np.load(out / "series.npz")
    x, t = z["positions"], z["series_time"]
    centres, radii = obstacles_at(case, t)
    r_uav = BASE["uav"]["radius"]
    sep, clr = np.inf, np.inf
    for k in range(len(t)):
        xk = x[k][np.isfinite(x[k]).all(axis=1)]
        d = np.linalg.norm(xk[:, None] - xk[None], axis=2)
        sep = min(sep, d[np.triu_indices(len(xk), 1)].min())
        clr = min(clr, (np.linalg.norm(xk[:, None] - centres[k][None], axis=2)
                        - radii[None] - r_uav).min())
    s = json.loads((out / "summary.json").read_text())
    np.testing.assert_allclose([s["min_separation_sampled"], s["min_clearance_sampled"]],
                               [sep, clr], rtol=0, atol=1e-9)


def check_moving(out: Path, rrd: Path | None) -> None:
    """The moving obstacle in the run's outputs: the summary's ``min_clearance_sampled``
    is that of the UAVs' trajectory (series.npz) to the obstacles where they were at each
    control step (the moving one at c0 + v t), well below the clearance to it held at c0,
    and ``min_clearance`` (the whole motion) is at most that; with a recording, its centre
    at every step 0..K at c0 + v t (float32)."""
    z = np.load(out / "series.npz")
    x, t = z["positions"], z["series_time"]
    c0, v, r = np.array(MOVING["center"]), np.array(MOVING["velocity"]), MOVING["radius"]
    r_uav = BASE["uav"]["radius"]
    moving = c0[None] + t[:, None] * v[None]  # (K + 1, 2) [m]
    still = BASE["obstacles"][0]
    gap_moving = np.linalg.norm(x - moving[:, None], axis=2) - r - r_uav
    gap_held = np.linalg.norm(x - c0[None, None], axis=2) - r - r_uav
    gap_still = np.linalg.norm(x - np.array(still["center"]), axis=2) - still["radius"] - r_uav
    expect = min(gap_moving.min(), gap_still.min())
    s = json.loads((out / "summary.json").read_text())
    np.testing.assert_allclose(s["min_clearance_sampled"], expect, atol=1e-6)
    assert s["min_clearance"] <= s["min_clearance_sampled"]
    assert expect < gap_held.min() - 1.0, (expect, gap_held.min())
    if rrd is not None:
        cols = _columns(rrd)
        k = np.array(cols[("/world/moving_obstacles", "step")])
        np.testing.assert_array_equal(k, np.arange(STEPS + 1))
        centres = np.array([c[0] for c in cols[("/world/moving_obstacles",
                                                "Ellipses2D:centers")]])
        np.testing.assert_allclose(centres, moving, atol=1e-4)


# ------------------------------------------------------------------ the matrix
@pytest.mark.parametrize("case,ctrl,record", MATRIX,
                         ids=[case_id(*m) for m in MATRIX])
def test_every_composition_flies_whole_and_consistent(flown, case, ctrl, record):
    code, out = flown[case_id(case, ctrl, record)]
    s = json.loads((out / "summary.json").read_text())
    assert code == 0, s.get("failure")
    assert s["completed"] is True and "failure" not in s, s.get("failure")
    assert s["steps"] == STEPS
    rrd = out / "run.rrd"
    assert not (out / "run.rrd.part").exists()
    if record:
        check_steps(rrd, s["steps"])
        if ctrl.startswith("paper"):  # the two steppers: the plain contract records the
            # law's terms, the paper's own law does not
            terms = any(k[0].startswith("/world/terms/") for k in _columns(rrd))
            assert terms == (ctrl == "paper_plain"), ctrl
    else:
        assert not rrd.exists()
    if event_of(case) is not None:
        entry = check_event_summary(s, event_of(case))
        if record:
            check_event_recorded(rrd, entry)
    else:
        assert s.get("events", []) == []
        if record:
            assert [k for k, text in event_lines(rrd) if not text.startswith("verdict")] == []
    if case == "moving_obstacle":
        check_moving(out, rrd if record else None)
    check_links(case, s, rrd if record else None)
    check_sampled_minima(case, out)
    check_minima(s, TOUCH)


def check_links(case: str, summary: dict, rrd: Path | None) -> None:
    """A case with links: messages sent, some lost, their ages within the delays; with a
    recording, the links' series at every step and the stale links drawn. Any other case:
    no links' keys (the exact exchange)."""
    links = "comms" in KNOWING.get(case, {})
    assert any(k.startswith("comms.") for k in summary) == links, case
    if not links:
        return
    assert summary["comms.sent"] > 0 and summary["comms.dropped"] > 0
    assert 0.05 - 1e-9 <= summary["comms.age_mean"] <= summary["comms.age_max"]
    if rrd is not None:
        from testbed.io.record import read_recording, read_steps

        np.testing.assert_array_equal(read_steps(rrd, "metrics/comms_lambda2"),
                                      np.arange(STEPS + 1))
        assert read_recording(rrd).get("world/links_stale", 0) >= 1


def _columns(rrd: Path) -> dict:
    from testbed.io.record import read_columns

    return read_columns(rrd)


# ------------------------------------------------------------------ negative controls
def test_the_minima_check_flags_minima_that_contradict_the_contacts():
    none = {"uav_uav": 0, "uav_obstacle": 0, "missed_by_engine": 0}
    both = {"uav_uav": 1, "uav_obstacle": 2, "missed_by_engine": 1}
    check_minima({"contacts": none, "min_separation": 1.2, "min_clearance": 0.3}, 1.0)
    check_minima({"contacts": both, "min_separation": 1.0, "min_clearance": -0.0}, 1.0)
    for contacts, sep, clr in (
            (both, 1.01, -0.1),  # a UAV-UAV contact, the centres never within 2 r
            (both, 0.9, 0.05),  # a UAV-obstacle contact, a positive clearance
            ({**none, "uav_uav": 1}, 0.95, -0.2),  # no UAV-obstacle contact, clearance < 0
            (none, 1.0, 0.3),  # no contact, two UAVs touching
            (none, 1.2, 0.0)):  # no contact, a UAV touching an obstacle
        with pytest.raises(AssertionError):
            check_minima({"contacts": contacts, "min_separation": sep,
                          "min_clearance": clr}, 1.0)


def test_the_step_and_event_checks_flag_a_recording_that_lacks_them(tmp_path, monkeypatch):
    """A recorder that drops step 150, and the event's line: the run's own check keeps the
    file as ``run.rrd.part`` (exit 1), and this file's checks fail on it."""
    from testbed.cli import main
    from testbed.io.record import RerunRecorder

    log_step, log_event = RerunRecorder.log_step, RerunRecorder.log_event
    monkeypatch.setattr(RerunRecorder, "log_step",
                        lambda self, f: None if f.k == 150 else log_step(self, f))
    monkeypatch.setattr(RerunRecorder, "log_event",
                        lambda self, k, t, text: None if k == 100 else
                        log_event(self, k, t, text))
    path = tmp_path / "gust.toml"
    path.write_text(toml(scenario("gust", "apf")))
    out = tmp_path / "out"
    code = main(["run", str(path), "--out", str(out), "--quiet"])
    s = json.loads((out / "summary.json").read_text())
    assert code == 1 and s["completed"] is False
    part = out / "run.rrd.part"
    assert part.is_file() and not (out / "run.rrd").exists()
    with pytest.raises(AssertionError):
        check_steps(part, s["steps"])
    entry = check_event_summary(s, "gust")  # the summary still names it
    with pytest.raises(AssertionError):
        check_event_recorded(part, entry)


def test_the_event_and_moving_checks_flag_a_run_without_them(flown):
    """The run with neither event nor moving obstacle fails each case's event check and
    the moving obstacle's check."""
    _, out = flown[case_id("none", "apf", True)]
    s = json.loads((out / "summary.json").read_text())
    for kind in EVENTS:
        with pytest.raises(AssertionError):
            check_event_summary(s, kind)
    _, gusty = flown[case_id("gust", "apf", True)]
    entry = check_event_summary(json.loads((gusty / "summary.json").read_text()), "gust")
    with pytest.raises(AssertionError):
        check_event_recorded(out / "run.rrd", entry)
    with pytest.raises((AssertionError, KeyError)):
        check_moving(out, out / "run.rrd")
