"""Hostile output targets, limit flags and counts: every case exits 2 (bad input) or 1 (runs
that failed) with one line on stderr naming the flag or file, no traceback, and nothing
outside the named outputs touched: a FIFO planted where an output goes is still a FIFO,
a planted symbolic link is still a link and its target is unchanged.

The cases run through ``testbed.cli`` in the driver process of tests/test_hostile.py (a
memory cap of 1 GiB over the libraries, fd 2 captured per case). No real device node is
ever a target here: FIFOs (``os.mkfifo``) and links in a temporary directory stand for
``/dev/null`` and ``/dev/full`` (a rename over either would replace the node). The
negative controls at the end switch each mechanism off and show the failure it prevents.
"""

from __future__ import annotations

import os
import stat
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from test_cli import BASE
from test_hostile import _drive

TARGET_TEXT = "do not touch\n"


def _fifo(p: Path) -> Path:
    p.parent.mkdir(parents=True, exist_ok=True)
    os.mkfifo(p)
    return p


def _link(p: Path, d: Path) -> Path:
    """A symbolic link at p to a file of TARGET_TEXT (outside every output)."""
    p.parent.mkdir(parents=True, exist_ok=True)
    target = d / "targets" / f"{p.parent.name}-{p.name}"
    target.parent.mkdir(exist_ok=True)
    target.write_text(TARGET_TEXT)
    os.symlink(target, p)
    return p


def _dir_link(p: Path, d: Path) -> Path:
    """A symbolic link at p to an empty directory outside every output."""
    p.parent.mkdir(parents=True, exist_ok=True)
    target = d / "targets" / f"{p.parent.name}-{p.name}-dir"
    target.mkdir(parents=True)
    os.symlink(target, p)
    return p


def _study(d: Path, name: str, scenario: Path, seeds: str = "0-1") -> Path:
    p = d / f"{name}.toml"
    p.write_text(f'scenario = "{scenario}"\nseeds = "{seeds}"\n')
    return p


def build_cases(d: Path) -> list[dict]:
    """Every case as {"id", "argv", "code", "fragment", "guards"} (guards: the planted
    paths, each [path, "fifo" | "link" | "dirlink"], checked after the case)."""
    base = d / "base.toml"
    base.write_text(BASE)
    cases: list[dict] = []

    def add(cid, argv, code, fragment, guards=(), file=None):
        cases.append({"id": cid, "argv": [str(a) for a in argv], "code": code,
                      "fragment": fragment, "file": file,
                      "guards": [[str(p), kind] for p, kind in guards]})

    # --json of repeat and bench: a FIFO or a link where the file goes
    for cmd, pre in (("repeat", ["repeat", base, "--seeds", "0-1", "--workers", "1"]),
                     ("bench", ["bench", "--quick"])):
        f = _fifo(d / f"{cmd}-json" / "out.json")
        add(f"{cmd}-json-fifo", [*pre, "--json", f], 2, "is a FIFO: refused", [(f, "fifo")])
        f = _link(d / f"{cmd}-json-l" / "out.json", d)
        add(f"{cmd}-json-symlink", [*pre, "--json", f], 2, "is a symbolic link: refused",
            [(f, "link")])
    # compare --out: compare.json, a replay, figures/
    cmp = ["compare", base, "--controllers", "paper", "--seeds", "0", "--jobs", "1"]
    o = d / "cmp-fifo"
    add("compare-json-fifo", [*cmp, "--out", o], 2, "compare.json is a FIFO",
        [(_fifo(o / "compare.json"), "fifo")])
    o = d / "cmp-link"
    add("compare-json-symlink", [*cmp, "--out", o], 2, "compare.json is a symbolic link",
        [(_link(o / "compare.json", d), "link")])
    o = d / "cmp-rrd"
    add("compare-rrd-symlink", [*cmp, "--out", o], 2, "tiny.rrd is a symbolic link",
        [(_link(o / "tiny.rrd", d), "link")])
    o = d / "cmp-fig"
    add("compare-figures-symlink", [*cmp, "--out", o], 2, "figures is a symbolic link",
        [(_dir_link(o / "figures", d), "dirlink")])
    o = d / "cmp-png"
    add("compare-png-fifo", [*cmp, "--out", o], 2, "success.png is a FIFO",
        [(_fifo(o / "figures" / "success.png"), "fifo")])
    # sweep --out and --run-log
    study = _study(d, "study", base)
    sw = ["sweep", study, "--quiet", "--jobs", "1"]
    o = d / "sw-fifo"
    add("sweep-results-fifo", [*sw, "--out", o], 2, "results.jsonl is a FIFO",
        [(_fifo(o / "results.jsonl"), "fifo")])
    o = d / "sw-link"
    add("sweep-study-symlink", [*sw, "--out", o], 2, "study.json is a symbolic link",
        [(_link(o / "study.json", d), "link")])
    o = d / "sw-report"
    add("sweep-report-symlink", [*sw, "--out", o], 2, "report.html is a symbolic link",
        [(_link(o / "report.html", d), "link")])
    (d / "logdir").mkdir()
    # (refused before the first run: the sweep's --out is not even made)
    add("sweep-run-log-directory", [*sw, "--out", d / "sw-logdir", "--run-log", d / "logdir"],
        2, "--run-log", [(d / "sw-logdir", "absent")])
    f = _fifo(d / "logs" / "runs.log")
    add("sweep-run-log-fifo", [*sw, "--out", d / "sw-logfifo", "--run-log", f], 2,
        "--run-log", [(f, "fifo"), (d / "sw-logfifo", "absent")])
    f = _link(d / "logs-l" / "runs.log", d)
    add("sweep-run-log-symlink", [*sw, "--out", d / "sw-loglink", "--run-log", f], 2,
        "--run-log", [(f, "link"), (d / "sw-loglink", "absent")])
    # falsify --out
    fz = ["falsify", base, "--vary", "uavs.1.position=±0.5", "--minimize", "min_separation",
          "--budget", "2", "--quiet", "--jobs", "1"]
    o = d / "fz-hist"
    add("falsify-history-fifo", [*fz, "--out", o], 2, "history.json is a FIFO",
        [(_fifo(o / "history.json"), "fifo")])
    o = d / "fz-worst"
    add("falsify-worst-toml-symlink", [*fz, "--out", o], 2, "worst.toml is a symbolic link",
        [(_link(o / "worst.toml", d), "link")])
    o = d / "fz-rrd"
    add("falsify-worst-run-symlink", [*fz, "--out", o], 2, "run.rrd is a symbolic link",
        [(_link(o / "worst" / "run.rrd", d), "link")])
    # report of a study directory with hostile files
    rep = d / "rep-link"
    rep.mkdir()
    (rep / "study.json").write_text('{"kind": "sweep", "name": "x"}\n')
    add("report-html-symlink", ["report", rep], 2, "report.html is a symbolic link",
        [(_link(rep / "report.html", d), "link")])
    rep = d / "rep-fifo"
    rep.mkdir()
    (rep / "study.json").write_text('{"kind": "sweep", "name": "x"}\n')
    add("report-results-fifo", ["report", rep], 2, "not a regular file",
        [(_fifo(rep / "results.jsonl"), "fifo")])
    rep = d / "rep-line"
    rep.mkdir()
    (rep / "study.json").write_text('{"kind": "sweep", "name": "x"}\n')
    (rep / "results.jsonl").write_text('{"run": 0, "pad": "' + "x" * (2 << 20) + '"}\n')
    add("report-results-long-line", ["report", rep], 2, "a line over")
    rep = d / "rep-study-fifo"
    rep.mkdir()
    add("report-study-fifo", ["report", rep], 2, "not a regular file",
        [(_fifo(rep / "study.json"), "fifo")])
    # plot of a real run, with hostile figure names
    good = d / "good-run"
    from testbed.cli import main

    assert main(["run", str(base), "--out", str(good), "--quiet", "--no-record"]) == 0
    o = d / "plot-fifo"
    add("plot-png-fifo", ["plot", good, "--out", o], 2, "trajectories.png is a FIFO",
        [(_fifo(o / "trajectories.png"), "fifo")])
    o = d / "plot-link"
    add("plot-png-symlink", ["plot", good, "--out", o], 2, "errors.png is a symbolic link",
        [(_link(o / "errors.png", d), "link")])
    (d / "good-run-2").mkdir()
    for name in ("summary.json", "scenario.json", "contacts.json", "series.npz"):
        (d / "good-run-2" / name).write_bytes((good / name).read_bytes())
    add("plot-figures-symlink", ["plot", d / "good-run-2"], 2, "figures is a symbolic link",
        [(_dir_link(d / "good-run-2" / "figures", d), "dirlink")])
    # limit flags: nan, zero, negative, before any work
    run = ["run", base, "--quiet", "--no-record", "--out", d / "never"]
    for cid, argv, flag in (
            ("run-max-coordinate-nan", [*run, "--max-coordinate", "nan"], "--max-coordinate"),
            ("run-max-coordinate-inf", [*run, "--max-coordinate", "inf"], "--max-coordinate"),
            ("run-recorder-timeout-0", [*run, "--recorder-timeout", "0"], "--recorder-timeout"),
            ("run-recorder-timeout-neg", [*run, "--recorder-timeout=-1"], "--recorder-timeout"),
            ("run-recorder-timeout-nan", [*run, "--recorder-timeout", "nan"],
             "--recorder-timeout"),
            ("validate-max-file-bytes-neg", ["validate", base, "--max-file-bytes=-1"],
             "--max-file-bytes"),
            ("validate-max-uavs-neg", ["validate", base, "--max-uavs=-5"], "--max-uavs"),
            ("validate-max-uavs-0", ["validate", base, "--max-uavs", "0"], "--max-uavs"),
            ("validate-max-agent-steps-nan", ["validate", base, "--max-agent-steps", "nan"],
             "--max-agent-steps"),
            ("sweep-max-runs-0", [*sw, "--out", d / "never-sw", "--max-runs", "0"],
             "--max-runs"),
            ("repeat-workers-0", ["repeat", base, "--workers", "0"], "--workers"),
            ("repeat-max-seeds-0", ["repeat", base, "--max-seeds", "0"], "--max-seeds"),
            ("compare-jitter-nan", [*cmp, "--jitter", "nan", "--out", d / "never-c"],
             "--jitter"),
            ("plot-max-read-bytes-0", ["plot", good, "--max-read-bytes", "0"],
             "--max-read-bytes"),
            ("falsify-budget-0", ["falsify", base, "--vary", "uavs.1.position=±0.5",
                                  "--minimize", "min_separation", "--budget", "0",
                                  "--out", d / "never-f"], "--budget")):
        add(f"flag-{cid}", argv, 2, flag, [(d / n, "absent") for n in
                                           ("never", "never-sw", "never-c", "never-f")])
    # counts: a sweep whose every run fails; link_down on no edge; UAVs counted pre-parse
    bad = d / "nonfinite.toml"
    bad.write_text(BASE + "[uav]\nmass = 1e-320\n")
    add("sweep-every-run-failed", ["sweep", _study(d, "bad-study", bad), "--quiet", "--jobs",
                                   "1", "--out", d / "sw-bad"], 1, "2 of 2 runs failed")
    p = d / "link-down-no-edge.toml"
    p.write_text(BASE + '[[events]]\nat = 0.1\nkind = "link_down"\nedge = [0, 2]\n')
    add("validate-link-down-no-edge", ["validate", p], 2, "events.0.edge", file=str(p))
    head, _, tail = BASE.partition("[[uavs]]")
    many = head + "".join(f"[[uavs]]\nposition = [{i}.0, 0.0]\n" for i in range(30_001))
    p = d / "uavs-30001.toml"
    p.write_text(many + "[formation]" + tail.partition("[formation]")[2])
    add("validate-uavs-30001-headers", ["validate", p, "--max-file-bytes", "100000000"], 2,
        "--max-uavs", file=str(p))
    p = d / "offsets-30001.toml"
    p.write_text(BASE.replace("offsets = [", "offsets = [" + "[0.0, 0.0], " * 30_000))
    add("validate-offsets-30001-inline", ["validate", p, "--max-file-bytes", "100000000"], 2,
        "--max-uavs", file=str(p))
    return cases


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile-writers")
    cases = build_cases(d)
    halves = [cases[0::2], cases[1::2]]
    with ThreadPoolExecutor(2) as pool:
        got = [r for part in pool.map(_drive, halves) for r in part]
    by_id = {c["id"]: c for c in cases}
    assert sorted(by_id) == sorted(r["id"] for r in got)
    return {r["id"]: (by_id[r["id"]], r) for r in got}


CASE_IDS = (
    ["repeat-json-fifo", "repeat-json-symlink", "bench-json-fifo", "bench-json-symlink"]
    + [f"compare-{c}" for c in ("json-fifo", "json-symlink", "rrd-symlink", "figures-symlink",
                                 "png-fifo")]
    + [f"sweep-{c}" for c in ("results-fifo", "study-symlink", "report-symlink",
                               "run-log-directory", "run-log-fifo", "run-log-symlink")]
    + [f"falsify-{c}" for c in ("history-fifo", "worst-toml-symlink", "worst-run-symlink")]
    + [f"report-{c}" for c in ("html-symlink", "results-fifo", "results-long-line",
                                "study-fifo")]
    + [f"plot-{c}" for c in ("png-fifo", "png-symlink", "figures-symlink")]
    + [f"flag-{c}" for c in (
        "run-max-coordinate-nan", "run-max-coordinate-inf", "run-recorder-timeout-0",
        "run-recorder-timeout-neg", "run-recorder-timeout-nan", "validate-max-file-bytes-neg",
        "validate-max-uavs-neg", "validate-max-uavs-0", "validate-max-agent-steps-nan",
        "sweep-max-runs-0", "repeat-workers-0", "repeat-max-seeds-0", "compare-jitter-nan",
        "plot-max-read-bytes-0", "falsify-budget-0")]
    + ["sweep-every-run-failed", "validate-link-down-no-edge", "validate-uavs-30001-headers",
       "validate-offsets-30001-inline"])


def test_the_suite_has_at_least_25_cases():
    assert len(CASE_IDS) >= 25 and len(set(CASE_IDS)) == len(CASE_IDS)


@pytest.mark.parametrize("cid", CASE_IDS)
def test_hostile_writer_case(results, cid):
    case, got = results[cid]
    err = got["stderr"]
    lines = [ln for ln in err.splitlines() if ln.strip()
             and not ln.startswith("warning: ") and ": warning: " not in ln]
    assert got["code"] == case["code"], err
    assert "Traceback" not in err, err
    if case["code"] == 2:
        assert len(lines) == 1, err
        assert case["fragment"] in lines[0], lines[0]
    else:  # a sweep that ran: its summary line, then the one line saying it failed
        assert case["fragment"] in lines[-1], err
    if case["file"]:
        assert lines[0].startswith(case["file"] + ":"), lines[0]
    if case["code"] == 2 and "--" in case["fragment"] and not case["file"]:
        assert case["fragment"] in lines[0]  # names the flag
    for path, kind in case["guards"]:  # nothing planted was replaced or written through
        if kind == "absent":  # refused before any work: no output directory made
            assert not os.path.lexists(path), path
            continue
        mode = os.lstat(path).st_mode
        if kind == "fifo":
            assert stat.S_ISFIFO(mode), path
        else:
            assert stat.S_ISLNK(mode), path
            target = Path(os.readlink(path))
            if kind == "link":
                assert target.read_text() == TARGET_TEXT, path
            else:
                assert target.is_dir() and not any(target.iterdir()), path


def test_every_refused_target_named_its_path(results):
    for cid, (case, got) in results.items():
        for path, kind in case["guards"]:
            if kind == "absent":
                continue
            line = [ln for ln in got["stderr"].splitlines() if ln.strip()][-1]
            assert Path(path).name in line and (Path(path).parent.name in line
                                                or path in line), (cid, line)


# ----------------------------------------------------------------------------- controls
def test_negative_control_without_the_check_a_rename_replaces_a_fifo(tmp_path, monkeypatch):
    """The writer's rename over a FIFO (standing for /dev/null) turns it into a regular
    file when the check is off; with it the FIFO stays and the write is refused."""
    from testbed.io import rundir

    fifo = _fifo(tmp_path / "null")
    with pytest.raises(rundir.OutputError, match="is a FIFO: refused"):
        rundir.atomic_write(fifo, b"x")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    monkeypatch.setattr(rundir, "refuse_odd", lambda *a, **k: None)
    rundir.atomic_write(fifo, b"x")
    assert stat.S_ISREG(os.lstat(fifo).st_mode)


def test_negative_control_without_the_check_report_loses_the_link(tmp_path, monkeypatch):
    pytest.importorskip("plotly")
    from testbed.io import report, rundir

    (tmp_path / "study.json").write_text('{"kind": "sweep", "name": "x"}\n')
    link = _link(tmp_path / "report.html", tmp_path)
    with pytest.raises(report.ReportError, match="symbolic link"):
        report.write_report(tmp_path)
    assert link.is_symlink()
    monkeypatch.setattr(report, "refuse_odd", lambda *a, **k: None)
    monkeypatch.setattr(rundir, "refuse_odd", lambda *a, **k: None)
    report.write_report(tmp_path)
    assert not link.is_symlink()  # the planted link replaced by the page


def test_negative_control_append_without_the_check_writes_through_a_link(tmp_path):
    from testbed.io import rundir

    link = _link(tmp_path / "log", tmp_path)
    with pytest.raises(rundir.OutputError, match="symbolic link"):
        rundir.open_append(link)
    with open(link, "ab") as f:  # the plain append the log used: through the link
        f.write(b"x")
    assert Path(os.readlink(link)).read_text() == TARGET_TEXT + "x"


def test_negative_control_nan_switches_the_coordinate_limit_off(tmp_path):
    """What --max-coordinate nan would do were it accepted: a coordinate of 2e9 m, beyond
    the default limit of 1e9 m, passes."""
    from testbed.spec.model import Limits
    from testbed.spec.scenario import ScenarioError, load_scenario

    p = tmp_path / "far.toml"
    p.write_text(BASE.replace("[20.0, 0.0]\n[[uavs]]", "[2e9, 0.0]\n[[uavs]]", 1))
    with pytest.raises(ScenarioError, match="uavs.1.position"):
        load_scenario(p)
    assert load_scenario(p, limits=Limits(max_coordinate=float("nan"))).uavs[1].position[0] \
        == 2e9


def test_negative_control_the_count_scan_is_what_refuses_before_the_parse(tmp_path,
                                                                          monkeypatch):
    """30,001 [[uavs]]: the scan refuses them before tomllib sees the text; with the scan's
    count off the whole file is parsed first (and refused only after)."""
    import tomllib

    from testbed.spec import bounds, scenario
    from testbed.spec.model import Limits

    head, _, tail = BASE.partition("[[uavs]]")
    p = tmp_path / "many.toml"
    p.write_text(head + "".join(f"[[uavs]]\nposition = [{i}.0, 0.0]\n" for i in range(30_001))
                 + "[formation]" + tail.partition("[formation]")[2])
    parsed = []
    loads = tomllib.loads
    monkeypatch.setattr(scenario.tomllib, "loads", lambda text: parsed.append(1) or loads(text))
    limits = Limits(max_file_bytes=10**8)
    with pytest.raises(scenario.ScenarioError, match="max-uavs"):
        scenario.load_scenario(p, limits=limits)
    assert parsed == []
    monkeypatch.setattr(bounds, "_count_entries", lambda *a: None)
    with pytest.raises(scenario.ScenarioError, match="max-uavs"):
        scenario.load_scenario(p, limits=limits)
    assert parsed == [1]


def test_control_link_down_on_an_edge_of_the_topology_is_valid(tmp_path):
    from testbed.spec.scenario import load_scenario

    p = tmp_path / "ok.toml"
    p.write_text(BASE + '[[events]]\nat = 0.1\nkind = "link_down"\nedge = [2, 1]\n')
    assert load_scenario(p).events[0].edge == (1, 2)


def test_duplicate_edges_warn_and_are_dropped(tmp_path, capsys):
    from testbed.cli import main

    p = tmp_path / "dup.toml"
    p.write_text(BASE.replace("edges = [[0, 1], [1, 2]]", "edges = [[0, 1], [1, 2], [1, 0]]"))
    assert main(["validate", str(p)]) == 0
    err = capsys.readouterr().err
    assert f"{p}: warning: topology.edges.2: edge [1, 0] repeats topology.edges.0" in err
    q = tmp_path / "nodup.toml"
    q.write_text(BASE)
    assert main(["validate", str(q)]) == 0
    assert "repeats" not in capsys.readouterr().err


def test_control_a_sweep_whose_runs_succeed_exits_0(tmp_path, capsys):
    from testbed.cli import main

    base = tmp_path / "base.toml"
    base.write_text(BASE)
    study = _study(tmp_path, "ok", base)
    assert main(["sweep", str(study), "--quiet", "--jobs", "1", "--out",
                 str(tmp_path / "o")]) == 0
    assert "0 failed" in capsys.readouterr().err


def test_an_interrupt_at_start_up_is_one_line(monkeypatch, capsys):
    """Ctrl-C while the parser is built (before any command's handling): exit 130, one
    line, no traceback."""
    from testbed.cli import app

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(app, "build_parser", interrupted)
    assert app.main(["validate", "x.toml"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "testbed: interrupted" and "Traceback" not in err
