"""The CLI, in process: exit codes, messages, outputs."""

import json
import os
from pathlib import Path

import pytest

from testbed.cli import main

ROOT = Path(__file__).resolve().parent.parent
CASE2 = ROOT / "scenarios" / "case2.toml"

BASE = """
name = "tiny"
duration = 0.5
dt = 0.01
substeps = 2
[[uavs]]
position = [0.0, 0.0]
[[uavs]]
position = [20.0, 0.0]
[[uavs]]
position = [0.0, 20.0]
[formation]
offsets = [[0.0, 0.0], [20.0, 0.0], [0.0, 20.0]]
[topology]
edges = [[0, 1], [1, 2]]
[target]
position = [100.0, 100.0]
[[obstacles]]
center = [50.0, 50.0]
radius = 5.0
"""


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def run_cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_invalid(code, err, path_fragment, file_fragment):
    assert code == 2
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines, "no message"
    assert any(path_fragment in ln and file_fragment in ln for ln in lines), err


# Every rejection listed in scenario-format.md, through the CLI: (id, mutation, dotted path)
REJECTIONS = [
    ("toml-syntax", lambda s: s + "\nbad = [1, 2\n", "line"),
    ("unknown-key", lambda s: s.replace("[topology]", "[topology]\nedgez = []"), "topology.edgez"),
    ("misspelt-key", lambda s: s.replace("dt = 0.01", "dt = 0.01\nduraton = 3"), "duraton"),
    ("wrong-type", lambda s: s.replace("duration = 0.5", 'duration = "long"'), "duration"),
    ("missing-required", lambda s: s.replace('name = "tiny"', ""), "name"),
    ("non-finite", lambda s: s.replace("dt = 0.01", "dt = nan"), "dt"),
    ("out-of-range", lambda s: s.replace("dt = 0.01", "dt = -0.01"), "dt"),
    ("offsets-count", lambda s: s.replace("[0.0, 20.0]]", "]", 1).replace(
        "offsets = [[0.0, 0.0], [20.0, 0.0], ]", "offsets = [[0.0, 0.0], [20.0, 0.0]]"),
     "formation.offsets"),
    ("edge-out-of-range", lambda s: s.replace("[1, 2]]", "[1, 7]]"), "topology.edges.1"),
    ("self-loop", lambda s: s.replace("[1, 2]]", "[2, 2]]"), "topology.edges.1"),
    ("uav-overlap", lambda s: s.replace("position = [20.0, 0.0]", "position = [0.5, 0.0]"), "uavs."),
    ("uav-in-obstacle", lambda s: s.replace("position = [0.0, 20.0]", "position = [50.0, 52.0]"),
     "uavs.2"),
    ("target-in-obstacle", lambda s: s.replace("position = [100.0, 100.0]", "position = [51.0, 50.0]"),
     "target.position"),
    ("disconnected", lambda s: s.replace("edges = [[0, 1], [1, 2]]", "edges = [[0, 1]]"),
     "topology"),
    ("switch-not-jointly-connected", lambda s: s.replace(
        "edges = [[0, 1], [1, 2]]",
        "edges = [[0, 1]]\n[[topology.switch]]\nat = 0.2\nedges = [[0, 1]]"), "topology"),
    ("bad-substeps", lambda s: s.replace("substeps = 2", "substeps = 0"), "substeps"),
    ("bad-enum", lambda s: s + '\n[protocol]\nattraction = "magnet"\n', "protocol.attraction"),
]


@pytest.mark.parametrize("mutate,path", [r[1:] for r in REJECTIONS], ids=[r[0] for r in REJECTIONS])
@pytest.mark.parametrize("command", ["validate", "run"])
def test_every_rejection_exits_2_with_dotted_path_and_no_traceback(tmp_path, capsys, command,
                                                                   mutate, path):
    p = write(tmp_path, mutate(BASE))
    argv = [command, p] + (["--out", tmp_path / "out", "--quiet"] if command == "run" else [])
    code, out, err = run_cli(capsys, *argv)
    assert_invalid(code, err, path, str(p))
    if command == "run":
        assert not (tmp_path / "out" / "summary.json").exists()


def test_misspelt_key_suggests_the_right_one(tmp_path, capsys):
    p = write(tmp_path, BASE + "\n[protocol]\nk_colision = 1.0\n")
    code, _, err = run_cli(capsys, "validate", p)
    assert code == 2 and "did you mean k_collision" in err


def test_bad_set_override_is_rejected(tmp_path, capsys):
    p = write(tmp_path, BASE)
    code, _, err = run_cli(capsys, "run", p, "--set", "protocol.k2=-1", "--out", tmp_path / "o")
    assert_invalid(code, err, "protocol.k2", str(p))
    code, _, err = run_cli(capsys, "run", p, "--set", "protocol.k_rpe=1", "--out", tmp_path / "o")
    assert_invalid(code, err, "protocol.k_rpe", str(p))


@pytest.mark.parametrize("kind", ["missing", "directory", "empty", "binary", "latin1"])
def test_unreadable_inputs_exit_2(tmp_path, capsys, kind):
    p = tmp_path / "x.toml"
    if kind == "directory":
        p.mkdir()
    elif kind == "empty":
        p.write_text("")
    elif kind == "binary":
        p.write_bytes(b"\x00\x01\x02name")
    elif kind == "latin1":
        p.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    code, _, err = run_cli(capsys, "validate", p)
    assert code == 2 and "Traceback" not in err and str(p) in err


def test_run_writes_summary_and_recording(tmp_path, capsys):
    p = write(tmp_path, BASE)
    out = tmp_path / "out"
    code, stdout, err = run_cli(capsys, "run", p, "--out", out)
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["scenario"] == "tiny" and s["completed"] is True and s["steps"] == 50
    for key in ("contacts", "min_separation", "min_clearance", "formation_error_final",
                "velocity_error_final", "time_to_formation", "goal_distance_final",
                "centre_goal_time", "goal_reached", "trapped_count", "arrived_count"):
        assert key in s
    assert (out / "run.rrd").stat().st_size > 1000
    assert "contacts uav-obstacle" in stdout


def test_run_refuses_to_overwrite_without_force(tmp_path, capsys):
    p = write(tmp_path, BASE)
    out = tmp_path / "out"
    assert run_cli(capsys, "run", p, "--out", out, "--no-record", "--quiet")[0] == 0
    code, _, err = run_cli(capsys, "run", p, "--out", out, "--no-record", "--quiet")
    assert code == 2 and "--force" in err
    assert run_cli(capsys, "run", p, "--out", out, "--no-record", "--quiet", "--force")[0] == 0


def _tree(d: Path) -> dict:
    """A run directory's files and their bytes (the lock, rewritten by each holder, aside)."""
    return {f.name: f.read_bytes() for f in sorted(d.iterdir())
            if f.is_file() and f.name != ".testbed.lock"}


def test_run_twice_replaces_the_run_in_the_default_out(tmp_path, capsys, monkeypatch):
    p = write(tmp_path, BASE)
    monkeypatch.chdir(tmp_path)
    assert run_cli(capsys, "run", p, "--quiet")[0] == 0
    first = json.loads((tmp_path / "runs" / "tiny" / "summary.json").read_text())
    code, _, err = run_cli(capsys, "run", p, "--quiet", "--set", "duration=0.3")
    assert code == 0, err
    second = json.loads((tmp_path / "runs" / "tiny" / "summary.json").read_text())
    assert (first["steps"], second["steps"]) == (50, 30)  # the second replaced the first
    assert (tmp_path / "runs" / "tiny" / "run.rrd").is_file()
    assert sorted(os.listdir(tmp_path / "runs")) == ["tiny"]  # no staging directory left
    # control: an explicit --out keeps refusing a second run without --force
    code, _, err = run_cli(capsys, "run", p, "--quiet", "--out", "runs/tiny")
    assert code == 2 and "--force" in err


@pytest.mark.parametrize("intruder", ["another scenario", "a foreign file", "a cut run"])
def test_the_default_out_is_refused_when_it_holds_more_than_a_run_of_this_scenario(
        tmp_path, capsys, monkeypatch, intruder):
    p = write(tmp_path, BASE)
    other = write(tmp_path, BASE.replace('"tiny"', '"other"'), "other.toml")
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "runs" / "tiny"
    if intruder == "another scenario":
        assert run_cli(capsys, "run", other, "--quiet", "--out", out)[0] == 0
    else:
        assert run_cli(capsys, "run", p, "--quiet")[0] == 0
        if intruder == "a foreign file":
            (out / "notes.txt").write_text("mine\n")
        else:
            (out / "run.rrd.part").write_bytes(b"half")
    before = _tree(out)
    code, _, err = run_cli(capsys, "run", p, "--quiet", "--set", "duration=0.3")
    assert code == 2 and "already holds a run" in err and "--force" in err
    assert "Traceback" not in err
    assert _tree(out) == before
    assert run_cli(capsys, "run", p, "--quiet", "--force", "--set", "duration=0.3")[0] == 0
    assert json.loads((out / "summary.json").read_text())["steps"] == 30


def test_a_stopped_second_run_leaves_the_first_intact(tmp_path, capsys, monkeypatch):
    import signal

    from testbed.loop import sim

    p = write(tmp_path, BASE)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "runs" / "tiny"
    assert run_cli(capsys, "run", p, "--quiet")[0] == 0
    before = _tree(out)
    real = sim.simulate

    def stopped(sc, recorder=None, **kw):  # Ctrl-C as the run starts: it stops after step 0
        kw["stop"].signum = int(signal.SIGINT)
        return real(sc, recorder, **kw)

    monkeypatch.setattr(sim, "simulate", stopped)
    code, _, err = run_cli(capsys, "run", p, "--quiet", "--set", "duration=0.3")
    assert code == 128 + signal.SIGINT and "still holds the previous run" in err
    assert _tree(out) == before
    assert sorted(os.listdir(tmp_path / "runs")) == ["tiny"]
    # control: the same run not stopped replaces it
    monkeypatch.setattr(sim, "simulate", real)
    assert run_cli(capsys, "run", p, "--quiet", "--set", "duration=0.3")[0] == 0
    assert _tree(out) != before


def test_no_record_writes_no_rrd(tmp_path, capsys):
    p = write(tmp_path, BASE)
    code, _, _ = run_cli(capsys, "run", p, "--out", tmp_path / "o", "--no-record", "--quiet")
    assert code == 0
    assert not (tmp_path / "o" / "run.rrd").exists()
    assert (tmp_path / "o" / "summary.json").exists()


def test_expect_checks_pass_and_fail(tmp_path, capsys):
    p = write(tmp_path, BASE)
    code, out, _ = run_cli(capsys, "run", p, "--out", tmp_path / "a", "--no-record",
                           "--expect", "contacts.uav_uav==0", "--expect", "steps>=50")
    assert code == 0 and out.count("PASS") == 2
    code, out, _ = run_cli(capsys, "run", p, "--out", tmp_path / "b", "--no-record",
                           "--expect", "min_separation<=0.1")
    assert code == 1 and "FAIL" in out
    code, _, err = run_cli(capsys, "run", p, "--out", tmp_path / "c", "--no-record",
                           "--expect", "steps~50")
    assert code == 2 and "Traceback" not in err


def test_expect_success_is_a_summary_key(tmp_path, capsys):
    p = write(tmp_path, BASE)  # 0.5 s: the goal 140 m away is not reached
    code, out, _ = run_cli(capsys, "run", p, "--out", tmp_path / "a", "--no-record",
                           "--expect", "success==false")
    assert code == 0 and "PASS" in out
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["success"] is False
    code, out, _ = run_cli(capsys, "run", p, "--out", tmp_path / "b", "--no-record",
                           "--expect", "success==true")
    assert code == 1 and "FAIL" in out


def test_set_override_reaches_the_run(tmp_path, capsys):
    p = write(tmp_path, BASE)
    code, _, _ = run_cli(capsys, "run", p, "--out", tmp_path / "o", "--no-record", "--quiet",
                         "--set", "duration=0.2")
    assert code == 0
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["steps"] == 20


def test_blow_up_exits_1_and_keeps_outputs(tmp_path, capsys):
    p = write(tmp_path, BASE)
    out = tmp_path / "o"
    code, _, err = run_cli(capsys, "run", p, "--out", out, "--quiet", "--set", "duration=5",
                           "--set", "protocol.k1=1e308", "--set", "uav.max_speed=1e308",
                           "--set", "formation.offsets=[[0.0, 0.0], [21.0, 0.0], [0.0, 20.0]]")
    assert code == 1, err
    s = json.loads((out / "summary.json").read_text())
    assert s["completed"] is False and "non-finite" in s["failure"] and "UAV" in s["failure"]
    assert (out / "run.rrd").exists()
    assert "Traceback" not in err


def test_list_and_validate_bundled(capsys):
    code, out, _ = run_cli(capsys, "list")
    assert code == 0 and "case2" in out and "case1" in out
    code, out, err = run_cli(capsys, "validate", *sorted((ROOT / "scenarios").glob("*.toml")))
    assert code == 0, err


def test_validate_prints_each_warning_once(capsys):
    code, _, err = run_cli(capsys, "validate", "stress_switch_not_joint")
    lines = [ln for ln in err.splitlines() if ": warning: " in ln]
    assert code == 0 and any("not jointly connected" in ln for ln in lines), err
    assert len(lines) == len(set(lines)), err


def test_bundled_name_resolves(tmp_path, capsys):
    code, _, err = run_cli(capsys, "run", "case2", "--out", tmp_path / "o", "--no-record",
                           "--quiet", "--set", "duration=0.05")
    assert code == 0, err


def test_usage_error_exits_2(capsys):
    code, _, err = run_cli(capsys, "frobnicate")
    assert code == 2


def test_tables_print_full_key_names_wider_than_80_columns(capsys):
    from testbed.cli.display import print_table

    key = "formation_error_max_during_avoidance.with_a_longer_dotted_name_than_fits"
    cols = [("key", "left"), ("unit", "left"), ("min", "right"), ("median", "right"),
            ("max", "right")]
    print_table(None, cols, [(key, "m", "0.000456825", "0.000723466", "0.000990107")])
    out = capsys.readouterr().out
    assert key in out and "…" not in out
    assert max(len(ln) for ln in out.splitlines()) > 80  # wider than rich's default


@pytest.mark.parametrize("command, words", [
    ("sweep", "Run a study file's runs"), ("falsify", "Search the box --vary spans"),
    ("report", "Write DIR/report.html")])
def test_study_commands_describe_themselves_in_help(capsys, command, words):
    assert main([command, "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())  # rich wraps the description
    assert words in out and 'pip install "testbed[sweep]"' in out


def test_report_refuses_a_compare_directory_naming_what_it_holds(tmp_path, capsys):
    (tmp_path / "compare.json").write_text("{}\n")
    code, _, err = run_cli(capsys, "report", tmp_path)
    assert code == 2 and "a compare directory" in err and "figures" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    (tmp_path / "compare.json").unlink()  # control: an empty directory is simply not a study
    code, _, err = run_cli(capsys, "report", tmp_path)
    assert code == 2 and "no study.json" in err
