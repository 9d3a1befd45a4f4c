"""The generated scenario reference is current and covers every key; the README is within
300 lines; the tables of docs/reproduction.md and docs/stress.md are the runs that assert
them; read_positions returns what docs/outputs.md says."""

import re
from pathlib import Path

import numpy as np

from testbed.spec import reference as docs

ROOT = Path(__file__).resolve().parent.parent


def test_scenario_reference_is_current(capsys):
    assert docs.main(["--root", str(ROOT), "--check"]) == 0, capsys.readouterr().err


def test_a_stale_reference_is_noticed(tmp_path, monkeypatch, capsys):
    ref = tmp_path / docs.REFERENCE
    ref.parent.mkdir(parents=True)
    assert docs.main(["--root", str(tmp_path), "--check"]) == 1  # missing
    ref.write_text(docs.scenario_reference())
    assert docs.main(["--root", str(tmp_path), "--check"]) == 0
    # the schema's text changes (a meaning edited): the file on disk is now stale
    monkeypatch.setitem(docs.MEANINGS, "dt", ("s", "something else"))
    assert docs.main(["--root", str(tmp_path), "--check"]) == 1
    assert "stale" in capsys.readouterr().err


def test_every_key_has_a_meaning_and_every_meaning_a_key():
    keys = docs.scenario_keys()
    assert [k.key for k in keys if not k.meaning] == []
    names = {k.key for k in keys}
    assert sorted(set(docs.MEANINGS) - names) == []
    for dotted in ("dt", "uavs[].position", "protocol.v0.period", "topology.switch[].at"):
        assert dotted in names


# ------------------------------------------------------------------ the pages' own claims
def table_rows(text: str, header: str) -> list[list[str]]:
    """The body rows of the markdown table whose header line starts with ``header``, each
    as its cells."""
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(header))
    rows = []
    for ln in lines[start + 2:]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip() for c in ln.strip().strip("|").split("|")])
    return rows


def test_the_readme_is_within_300_lines():
    n = len((ROOT / "README.md").read_text().splitlines())
    assert n <= 300, f"README.md has {n} lines"


def test_the_case2_table_is_the_criteria_the_tests_hold_every_seed_to():
    """docs/reproduction.md's Case 2 criteria, read as (key, op, value), are exactly
    tests/test_reproduction.py's CASE2_CRITERIA."""
    from test_reproduction import CASE2_CRITERIA

    text = (ROOT / "docs" / "reproduction.md").read_text()
    shown = {}
    for row in table_rows(text, "| claim (paper) | criterion |"):
        for crit in re.findall(r"`([^`]+)`", row[1]):
            key, op, value = re.fullmatch(r"([\w.]+) (==|>=|<=|>|<) (\S+)", crit).groups()
            shown[key] = (op, {"true": True, "false": False}.get(value) if value in
                               ("true", "false") else float(value))
    assert shown == {k: (op, v) for k, (op, v) in CASE2_CRITERIA.items()}


def test_the_case1_checks_hold_as_written(tmp_path, capsys):
    """Every --expect of docs/reproduction.md's Case 1 table, flown as the table writes it
    (one run per scenario, every check of that scenario at once), each exit 0; a check the
    run does not meet is exit 1."""
    import shlex

    from testbed.cli import main

    text = (ROOT / "docs" / "reproduction.md").read_text()
    expects: dict[str, list[str]] = {}
    scenario = "case1"
    for row in table_rows(text, "| claim (paper) | check |"):
        argv = shlex.split(" ".join(re.findall(r"`([^`]+)`", row[1])))
        if argv[:2] == ["testbed", "run"]:
            scenario = argv[2]
            if "--set" in argv:
                continue  # a variation with its own command: not a check
        expects.setdefault(scenario, []).extend(
            argv[i + 1] for i, a in enumerate(argv) if a == "--expect")
    assert sorted(expects) == ["case1", "case1_energy"] and len(expects["case1"]) == 7
    for name, checks in expects.items():
        flags = [f for e in checks for f in ("--expect", e)]
        out = str(tmp_path / name)
        assert main(["run", name, "--out", out, "--no-record", "--quiet", *flags]) == 0, \
            capsys.readouterr()
    # the negative control: an expectation the run does not meet is exit 1
    assert main(["run", "case1", "--set", "duration=20", "--out", str(tmp_path / "neg"),
                 "--no-record", "--quiet", "--expect", "contacts.uav_uav>=1"]) == 1
    capsys.readouterr()


def test_every_stress_row_is_a_run_of_the_script_and_a_tested_scenario():
    """Each row of docs/stress.md is one of benchmarks/stress_table.py's runs (the command
    that regenerates it), and each scenario it names is flown by a test."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "stress_table", ROOT / "benchmarks" / "stress_table.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    runs = {(name, tuple(sets)) for name, sets in script.RUNS}
    tests = "".join((ROOT / "tests" / f).read_text()
                    for f in ("test_stress.py", "test_stress_rows.py"))
    rows = table_rows((ROOT / "docs" / "stress.md").read_text(), "| scenario |")
    assert len(rows) >= 15
    for row in rows:
        words = re.findall(r"`([^`]+)`", row[0])[0].split()
        name = words[0].removeprefix("stress_")
        sets = tuple(words[i + 1].strip("'") for i, w in enumerate(words) if w == "--set")
        sets = tuple(s for s in sets if not s.startswith("seed="))
        assert (name, sets) in runs, row[0]
        assert f'"{name}"' in tests or f"stress_{name}" in tests, name


def test_read_positions_returns_what_outputs_md_says(tmp_path):
    """(steps, list of (n, 2) float32), n dropping after a uav_lost event."""
    from testbed import load_scenario, simulate
    from testbed.io.record import RerunRecorder, read_positions

    sc = load_scenario("stress_follower_loss", overrides=["duration=1", "events.0.at=0.5"])
    rrd = tmp_path / "run.rrd"
    simulate(sc, RerunRecorder(rrd))
    steps, points = read_positions(rrd)
    assert steps.dtype == np.int64 and list(steps) == list(range(sc.n_steps + 1))
    assert isinstance(points, list) and points[0].dtype == np.float32
    assert points[0].shape == (sc.n_uavs, 2) and points[-1].shape == (sc.n_uavs - 1, 2)
    np.testing.assert_allclose(points[0], sc.positions0, atol=1e-4)
    assert read_positions(rrd, "world/obstacles")[1] == []
