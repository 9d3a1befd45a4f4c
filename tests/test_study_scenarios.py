"""A study over several scenarios: its run order, its rows' scenario column, the stats and
the table grouped by scenario, resume, validation naming the scenario an override breaks;
the success figure of a study's rows against stats.json; the delay margin study file."""

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from testbed.cli import main
from testbed.experiments.sweep import group_stats, stats_table
from testbed.io.plots import success_figure, success_points
from testbed.io.results import RESULTS_JSONL, read_rows
from testbed.spec.bundled import resolve_scenario
from testbed.spec.scenario import ScenarioError
from testbed.spec.study import load_study

ROOT = Path(__file__).resolve().parent.parent
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# success is 0 with the bundled tolerance (2 m, 2 s of flight) and 1 with 1000 m
TINY = """
scenario = ["case2", "ring20"]
seeds = "0-1"
controllers = ["paper", "apf"]
[set]
duration = 2.0
[grid]
"protocol.k2" = [6.0, 18.0]
"target.tolerance" = [2.0, 1000.0]
"""


def _study(tmp_path, text, name="study.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_runs_are_ordered_scenario_point_controller_seed(tmp_path):
    s = load_study(_study(tmp_path, TINY), resolve=resolve_scenario)
    runs = s.runs()
    assert s.n_runs == len(runs) == 2 * 4 * 2 * 2
    assert [(r.scenario_name, r.point, r.controller, r.seed) for r in runs[:5]] == [
        ("case2", 0, "paper", 0), ("case2", 0, "paper", 1), ("case2", 0, "apf", 0),
        ("case2", 0, "apf", 1), ("case2", 1, "paper", 0)]
    assert {r.scenario_name for r in runs[:16]} == {"case2"}
    assert {r.scenario_name for r in runs[16:]} == {"ring20"}
    assert [len(r.scenario.uavs) for r in (runs[0], runs[16])] == [5, 20]
    assert runs[16].point == 0 and runs[31].point == 3
    assert runs[16].scenario.duration == 2.0  # [set] on every scenario
    assert s.run(21).scenario == runs[21].scenario


def test_a_single_scenario_study_is_as_before(tmp_path):
    one = load_study(_study(tmp_path, TINY.replace('["case2", "ring20"]', '"case2"')),
                     resolve=resolve_scenario)
    listed = load_study(_study(tmp_path, TINY.replace('["case2", "ring20"]', '["case2"]'),
                               "listed.toml"), resolve=resolve_scenario)
    assert one.scenario_names is None and listed.scenario_names == ("case2",)
    a, b = one.runs(), listed.runs()
    assert [r.scenario for r in a] == [r.scenario for r in b]
    assert all(r.scenario_name is None for r in a)
    doc = json.dumps({"study": one.raw, "base": one.base}, sort_keys=True, default=str)
    assert one.fingerprint() == hashlib.sha256(doc.encode()).hexdigest()[:16]
    assert one.fingerprint() != listed.fingerprint()
    assert isinstance(one.to_dict()["scenario"], str)


@pytest.mark.parametrize("text, field, words", [
    ('scenario = []\n', "scenario", "non-empty array"),
    ('scenario = ["case2", "case2"]\n', "scenario", "listed twice"),
    ('scenario = ["case2", 3]\n', "scenario", "array of scenarios"),
    # ring20 has 20 UAVs: a fifth UAV's index 19 breaks case2 only
    ('scenario = ["ring20", "case2"]\n[grid]\n"uavs.19.velocity" = [[1.0, 0.0]]\n',
     "grid.uavs.19.velocity", "scenario case2: "),
    # five offsets fit case2's five UAVs, not ring20's twenty
    ('scenario = ["case2", "ring20"]\n[set]\n"formation.offsets" = '
     '[[0.0, 0.0], [15.0, -15.0], [-15.0, 15.0], [15.0, 15.0], [-15.0, -15.0]]\n',
     "set.formation.offsets", "scenario ring20: "),
])
def test_bad_lists_are_exit_2_naming_the_scenario(tmp_path, capsys, text, field, words):
    p = _study(tmp_path, text)
    assert main(["sweep", str(p), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith(f"{p}: {field}: "), err
    assert words in err[0], err
    assert "Traceback" not in "\n".join(err)
    assert not (tmp_path / "out").exists()


def test_the_override_in_one_scenario_is_fine_in_the_other(tmp_path):
    """Negative control of the case above: the same override with ring20 alone loads."""
    s = load_study(_study(tmp_path, 'scenario = ["ring20"]\n[grid]\n'
                          '"uavs.19.velocity" = [[1.0, 0.0]]\n'), resolve=resolve_scenario)
    assert s.runs()[0].scenario.uavs[19].velocity == (1.0, 0.0)
    with pytest.raises(ScenarioError, match="scenario case2: "):
        load_study(_study(tmp_path, 'scenario = ["ring20", "case2"]\n[grid]\n'
                          '"uavs.19.velocity" = [[1.0, 0.0]]\n', "two.toml"),
                   resolve=resolve_scenario).runs()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("studies")
    p = _study(root, TINY)
    out = root / "out"
    assert main(["sweep", str(p), "--out", str(out), "--jobs", "1", "--quiet"]) == 0
    return p, out, read_rows(out)


def test_rows_and_stats_are_grouped_by_scenario(tiny, capsys):
    _, out, rows = tiny
    assert [r["scenario"] for r in rows] == ["case2"] * 16 + ["ring20"] * 16
    stats = json.loads((out / "stats.json").read_text())
    assert stats["scenarios"] == ["case2", "ring20"]
    groups = stats["groups"]
    assert [(g["scenario"], g["point"], g["controller"]) for g in groups[:3]] == [
        ("case2", 0, "paper"), ("case2", 0, "apf"), ("case2", 1, "paper")]
    assert len(groups) == 2 * 4 * 2 and all(g["runs"] == 2 for g in groups)
    for g in groups:
        rs = [r for r in rows if r["scenario"] == g["scenario"] and r["point"] == g["point"]
              and r["controller"] == g["controller"]]
        assert g["success"]["k"] == sum(r["success"] for r in rs)
    assert {g["success"]["rate"] for g in groups} == {0.0, 1.0}  # the tolerance decides
    n20 = [g for g in groups if g["scenario"] == "ring20"]
    assert all(g["keys"]["min_separation"]["max"] < 11.0 for g in n20)  # ring20's own rows
    table = stats_table(groups, stats["grid"]).splitlines()
    assert table[0].split()[0] == "scenario" and table[1].split()[0] == "case2"
    assert table[-1].split()[0] == "ring20"
    html = (out / "report.html").read_text()
    assert "<th>scenario</th>" in html and "ring20 apf" in html


def test_stats_without_a_scenario_column_are_unchanged(tiny):
    _, _, rows = tiny
    plain = [{k: v for k, v in r.items() if k != "scenario"} for r in rows if
             r["scenario"] == "case2"]
    groups = group_stats(plain, ["protocol.k2", "target.tolerance"])
    assert all("scenario" not in g for g in groups)
    assert "scenario" not in stats_table(groups, ["protocol.k2"]).splitlines()[0]


def test_resume_runs_only_the_missing_rows_and_refuses_another_order(tiny, tmp_path, capsys):
    p, out, rows = tiny
    copy = tmp_path / "out"
    copy.mkdir()
    for f in ("study.json", RESULTS_JSONL):
        (copy / f).write_bytes((out / f).read_bytes())
    lines = (copy / RESULTS_JSONL).read_text().splitlines()
    kept = [ln for ln in lines if json.loads(ln)["run"] not in (3, 20)]
    (copy / RESULTS_JSONL).write_text("\n".join(kept) + "\n")
    assert main(["sweep", str(p), "--out", str(copy), "--resume", "--jobs", "1",
                 "--quiet"]) == 0
    assert "(2 now, 30 before)" in capsys.readouterr().err
    again = read_rows(copy)
    assert [r["run"] for r in again] == list(range(32))
    for a, b in zip(rows, again):
        assert (a["scenario"], a["success"], a["min_separation"]) == \
            (b["scenario"], b["success"], b["min_separation"])
    swapped = _study(tmp_path, TINY.replace('["case2", "ring20"]', '["ring20", "case2"]'),
                     "swapped.toml")
    assert main(["sweep", str(swapped), "--out", str(copy), "--resume", "--quiet"]) == 2
    assert "different study" in capsys.readouterr().err


def test_the_success_figure_draws_the_stats(tiny, tmp_path):
    _, out, rows = tiny
    path, pts = success_figure(rows, tmp_path / "success.png", "grid.protocol.k2",
                               "grid.target.tolerance", title="tiny")
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 20_000
    from PIL import Image

    img = np.asarray(Image.open(path).convert("L"), dtype=float)
    assert img.std() > 10  # not a blank page
    groups = json.loads((out / "stats.json").read_text())["groups"]
    assert len(pts) == len(groups)
    for g in groups:  # one point per group: the same counts, rate and interval
        q = [q for q in pts if q["scenario"] == g["scenario"] and q["controller"] ==
             g["controller"] and q["x"] == g["values"]["protocol.k2"]
             and q["line"] == g["values"]["target.tolerance"]]
        assert len(q) == 1
        s = g["success"]
        assert (q[0]["k"], q[0]["n"]) == (s["k"], s["n"])
        assert q[0]["rate"] == s["rate"] and q[0]["lo"] == s["lo"] and q[0]["hi"] == s["hi"]


def test_the_figure_pools_the_keys_it_does_not_draw(tiny):
    _, _, rows = tiny
    pts = success_points(rows, "protocol.k2")  # no lines: pooled over the tolerance
    assert len(pts) == 2 * 2 * 2 and all(q["n"] == 4 and q["k"] == 2 for q in pts)
    assert all(q["lo"] < 0.5 < q["hi"] for q in pts)
    with pytest.raises(ValueError, match="not a column"):
        success_points(rows, "comms.delay")


def test_testbed_plot_draws_a_sweep_directory(tiny, tmp_path, capsys):
    _, out, _ = tiny
    fig = tmp_path / "fig"
    assert main(["plot", str(out), "--out", str(fig), "--x", "grid.protocol.k2",
                 "--lines", "grid.target.tolerance"]) == 0
    assert (fig / "success.png").read_bytes().startswith(PNG_MAGIC)
    capsys.readouterr()
    assert main(["plot", str(out), "--out", str(fig), "--x", "protocol.k_2"]) == 2
    err = capsys.readouterr().err
    assert "protocol.k_2" in err and "grid.protocol.k2" in err and "Traceback" not in err


def test_the_delay_margin_study_loads_and_builds_every_run():
    path = ROOT / "scenarios" / "studies" / "delay_margin.toml"
    s = load_study(path, resolve=resolve_scenario)
    assert s.scenario_names == ("case2", "ring20")
    assert s.n_runs == 2 * 6 * 3 * 4 * 3
    runs = s.runs()
    per_point = 4 * 3  # controllers x seeds
    assert math.isclose(runs[3 * per_point].scenario.comms.delay_max, 0.05)  # point 3
    assert runs[3 * per_point].scenario.comms.drop.p == 0.0
    assert runs[per_point].scenario.comms.drop.p == 0.25  # point 1: delay 0, drop 0.25
    assert runs[18 * per_point - 1].scenario_name == "case2"
    assert runs[18 * per_point].scenario_name == "ring20"
    assert [r.controller for r in runs[:12:3]] == ["paper", "apf", "cbf", "orca"]
