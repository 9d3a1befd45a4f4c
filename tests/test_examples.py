"""The worked controllers of docs/controllers.md (examples/consensus_pd.py and
examples/avoiding_pd.py), flown by the commands the page shows, through `testbed run`."""

import json
import shlex
import sys
from pathlib import Path

import pytest

from testbed import load_scenario
from testbed.cli import main
from testbed.cli.app import build_parser

ROOT = Path(__file__).resolve().parent.parent
PAGE = (ROOT / "docs" / "controllers.md").read_text()
EXAMPLES = ROOT / "examples"


def page_commands() -> list[list[str]]:
    """The page's `PYTHONPATH=examples testbed ...` lines, as argv after `testbed`."""
    out = []
    for ln in PAGE.splitlines():
        if ln.startswith("PYTHONPATH=examples testbed "):
            out.append(shlex.split(ln)[2:])
    return out


def command_for(module: str) -> list[str]:
    runs = [a for a in page_commands() if a[0] == "run" and f'"{module}:make"' in " ".join(a)]
    assert len(runs) == 1, (module, page_commands())
    return runs[0]


@pytest.fixture
def examples_on_path(tmp_path, monkeypatch):
    """As `PYTHONPATH=examples`: the examples importable, the run's outputs in tmp_path."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(EXAMPLES))
    for name in ("consensus_pd", "avoiding_pd"):
        sys.modules.pop(name, None)
    return tmp_path


def fly(argv: list[str], capsys) -> dict:
    """`testbed run` as the page writes it (its --out), 200 s of the 300 s run (every
    UAV is at its slot before), no recording; the run's summary.json."""
    out = argv[argv.index("--out") + 1]
    assert main([*argv, "--set", "duration=200", "--no-record", "--quiet"]) == 0, \
        capsys.readouterr().err
    return json.loads((Path(out) / "summary.json").read_text())


def test_every_command_of_the_page_parses_and_names_a_factory(examples_on_path):
    cmds = page_commands()
    assert {a[0] for a in cmds} == {"run", "compare"}
    parser = build_parser()
    for argv in cmds:
        args = parser.parse_args(argv)
        names = [s.split("=", 1)[1].strip('"') for s in (args.set or [])
                 if s.startswith("controller.name=")]
        if args.command == "compare":
            names = [c for c in args.controllers.split(",") if ":" in c]
        assert names, argv
        for name in names:
            module, _, attr = name.partition(":")
            assert callable(getattr(__import__(module), attr)), name


def test_consensus_pd_arrives_but_touches_the_obstacles(examples_on_path, capsys):
    """No avoidance: the negative control of the next test, on the same scenario."""
    s = fly(command_for("consensus_pd"), capsys)
    assert s["completed"] and s["goal_reached"] is True
    assert s["contacts"]["uav_obstacle"] >= 1 and s["min_clearance"] <= 0.0
    # it reports no obstacle weight and no summary(): none of their keys
    assert "avoidance_time" not in s and "repulsion_steps" not in s


def test_avoiding_pd_arrives_without_a_contact(examples_on_path, capsys):
    s = fly(command_for("avoiding_pd"), capsys)
    assert s["completed"] and s["goal_reached"] is True and s["trapped_count"] == 0
    assert s["contacts"] == {"uav_obstacle": 0, "uav_uav": 0, "missed_by_engine": 0}
    # the field acted (weight_on -> avoidance_time; summary() -> repulsion_*)
    assert s["avoidance_time"] > 0 and s["repulsion_steps"] > 0
    assert s["avoidance_time"] == pytest.approx(s["repulsion_steps"] * load_scenario("case2").dt)
    # the controller's gap at the control steps is never below the run's exact clearance
    assert 0.0 < s["min_clearance"] <= s["repulsion_gap_min"] + 1e-9
