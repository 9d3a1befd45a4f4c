"""Sweeps: study validation, runs fixed by the study and the index, the same rows on a
local pool and a real Dask LocalCluster, an interrupted sweep resumed, the statistics."""

import json
import math
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from testbed.cli import main
from testbed.spec.bundled import resolve_scenario
from testbed.spec.study import load_study
from testbed.experiments.sweep import TIMING_KEYS, mean_ci, wilson
from testbed.io.results import RESULTS_JSONL, read_rows

ROOT = Path(__file__).resolve().parent.parent
CASE2 = ROOT / "scenarios" / "case2.toml"

STUDY = f"""
scenario = "{CASE2}"
seeds = "0-7"
[set]
duration = 20.0
[grid]
"protocol.k2" = [6.0, 18.0]
[random]
"uavs.*.position" = {{ jitter = 0.5 }}
"""


def comparable(rows):
    """Rows without the wall-clock keys, keyed by run."""
    return {r["run"]: {k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows}


def study_file(tmp_path, text, name="study.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


# ----------------------------------------------------------------------------- validation
@pytest.mark.parametrize("text, field, words", [
    ('scenario = "case2"\nseed = "0-3"\n', "seed", "did you mean seeds?"),
    ('scenario = "case2"\n[grid]\n"protocol.k2" = 6.0\n', "grid.protocol.k2", "array"),
    ('scenario = "case2"\n[grid]\n"protocol.k2" = [6.0, -1.0]\n', "grid.protocol.k2",
     "must be >= 0"),
    ('scenario = "case2"\n[grid]\n"protocol.k_2" = [6.0]\n', "grid.protocol.k_2",
     "unknown key"),
    ('scenario = "case2"\n[set]\n"protocl.k2" = 6.0\n', "set.protocl.k2", "did you mean protocol?"),
    ('scenario = "case2"\n[random]\n"uavs.*.position" = { jiter = 1.0 }\n',
     "random.uavs.*.position.jiter", "did you mean jitter?"),
    ('scenario = "case2"\n[random]\n"uavs.*.positon" = { jitter = 1.0 }\n',
     "random.uavs.*.positon", "jitter needs a value"),
    ('scenario = "case2"\n[random]\n"obstacles.*.center" = { jitter = -1.0 }\n',
     "random.obstacles.*.center.jitter", "must be >= 0"),
    ('scenario = "case2"\nseeds = "5-2"\n', "seeds", "empty"),
    ('scenario = "case2"\ncontrollers = ["paper", "papr"]\n', "controllers.1", "papr"),
    ('scenario = "case2"\ncontrollers = ["paper", "no_such_mod:make"]\n', "controllers.1",
     "cannot import"),
    ('scenario = "no-such-case"\n', "scenario", "no such file"),
    ('scenario = "case2"\n[grid]\nseed = [1, 2]\n', "grid.seed", "seeds"),
    ('scenario = "case2"\n[random]\n"obstacles.*.center" = { uniform = [0.0, 1.0] }\n',
     "random.obstacles.*.center", "overlaps"),
    ('scenario = "case2"\nseeds = [1, 2\n', "(file)", "TOML syntax error"),
])
def test_bad_studies_are_exit_2_with_one_line_naming_file_and_field(tmp_path, capsys, text,
                                                                    field, words):
    p = study_file(tmp_path, text)
    assert main(["sweep", str(p), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith(f"{p}: {field}: "), err
    assert words in err[0], err
    assert "Traceback" not in "\n".join(err)
    assert not (tmp_path / "out").exists()  # nothing started


def test_too_many_runs_are_refused_before_anything_is_built(tmp_path, capsys, monkeypatch):
    from testbed.spec import study as study_mod

    real, loaded = study_mod._base, []

    def base(*args, **kwargs):  # the base scenario loaded: the first thing a study builds
        loaded.append(args[0])
        return real(*args, **kwargs)

    monkeypatch.setattr(study_mod, "_base", base)
    p = study_file(tmp_path, 'scenario = "case2"\nseeds = "0-99999"\n[grid]\n'
                   '"protocol.k2" = [1.0, 2.0]\n')
    assert main(["sweep", str(p), "--quiet"]) == 2
    assert "exceed the limit" in capsys.readouterr().err
    assert loaded == []
    load_study(study_file(tmp_path, STUDY, "small.toml"))  # control: a study in the limit
    assert len(loaded) == 1


def test_a_run_is_fixed_by_the_study_and_its_index(tmp_path):
    s = load_study(study_file(tmp_path, STUDY))
    assert s.n_runs == 16
    a, b = s.runs(), s.runs()
    assert [r.scenario for r in a] == [r.scenario for r in b]
    assert s.run(11).scenario == a[11].scenario
    # order: grid point, then seed; the draws depend on the seed only (common random numbers)
    assert [(r.point, r.seed) for r in a[:3]] == [(0, 0), (0, 1), (0, 2)]
    assert a[8].scenario.protocol.k2 == 18.0 and a[0].scenario.protocol.k2 == 6.0
    assert a[3].scenario.uavs == a[11].scenario.uavs  # seed 3 at both grid points
    assert a[3].scenario.uavs != a[4].scenario.uavs
    base = load_study(study_file(tmp_path, STUDY.replace("jitter = 0.5", "jitter = 0.0"),
                                 "flat.toml")).run(3).scenario
    moved = [math.dist(u.position, v.position) for u, v in zip(a[3].scenario.uavs, base.uavs)]
    assert 0 < max(moved) < 0.5 * 5  # a Gaussian of 0.5 m


# ----------------------------------------------------------------------------- executors
@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    study = study_file(root, STUDY)
    out = root / "pool"
    assert main(["sweep", str(study), "--out", str(out), "--jobs", "2", "--quiet"]) == 0
    return study, out, read_rows(out)


def test_local_pool_rows_are_complete_and_have_the_stats(reference):
    study, out, rows = reference
    assert [r["run"] for r in rows] == list(range(16))
    assert all(r["status"] == "ok" for r in rows)
    assert {r["grid.protocol.k2"] for r in rows} == {6.0, 18.0}
    for key in ("min_separation", "contacts.uav_uav", "goal_distance_final", "wall_time"):
        assert all(isinstance(r[key], float) for r in rows), key
    stats = json.loads((out / "stats.json").read_text())["groups"]
    assert [(g["values"]["protocol.k2"], g["runs"]) for g in stats] == [(6.0, 8), (18.0, 8)]
    ms = [r["min_separation"] for r in rows if r["point"] == 0]
    g = stats[0]["keys"]["min_separation"]
    assert g["mean"] == pytest.approx(sum(ms) / 8) and g["ci95"][0] < g["mean"] < g["ci95"][1]
    assert (out / "results.parquet").exists() and (out / "report.html").exists()


def test_a_real_dask_local_cluster_gives_the_same_rows(reference, tmp_path):
    study, _, rows = reference
    out = tmp_path / "dask"
    assert main(["sweep", str(study), "--out", str(out), "--dask-local", "2", "--quiet"]) == 0
    assert comparable(read_rows(out)) == comparable(rows)


def test_sigterm_then_resume_gives_the_rows_of_one_run_and_runs_nothing_twice(reference,
                                                                          tmp_path):
    study, _, rows = reference
    out, log = tmp_path / "killed", tmp_path / "runs.log"
    cmd = [sys.executable, "-m", "testbed", "sweep", str(study), "--out", str(out), "--jobs",
           "2", "--quiet", "--run-log", str(log)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            jsonl = out / RESULTS_JSONL
            if jsonl.exists() and jsonl.read_text().count("\n") >= 3:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    before = (out / RESULTS_JSONL).read_text().count("\n")
    assert 3 <= before < 16, before  # stopped mid-way
    assert "--resume" in err
    assert main(["sweep", str(study), "--out", str(out), "--jobs", "2", "--quiet"]) == 2
    assert main(["sweep", str(study), "--out", str(out), "--jobs", "2", "--quiet", "--resume",
                 "--run-log", str(log)]) == 0
    assert comparable(read_rows(out)) == comparable(rows)
    ran = Counter(json.loads(line)["run"] for line in log.read_text().splitlines())
    assert sorted(ran) == list(range(16))
    assert set(ran.values()) == {1}, ran  # no finished run ran twice
    assert (out / RESULTS_JSONL).read_text().count("\n") == 16


def test_resume_refuses_a_changed_study(reference, tmp_path, capsys):
    study, out, _ = reference
    changed = study_file(tmp_path, STUDY.replace("duration = 20.0", "duration = 30.0"))
    assert main(["sweep", str(changed), "--out", str(out), "--resume", "--quiet"]) == 2
    assert "different study" in capsys.readouterr().err


def test_repeat_is_the_one_point_case(tmp_path, capsys):
    path = tmp_path / "r.json"
    assert main(["repeat", str(CASE2), "--seeds", "0-3", "--set", "duration=5",
                 "--set", "jitter=0.3", "--json", str(path)]) == 0
    doc = json.loads(path.read_text())
    assert [s["seed"] for s in doc["summaries"]] == [0, 1, 2, 3]
    assert len({s["min_separation"] for s in doc["summaries"]}) == 4


# ----------------------------------------------------------------------------- statistics
def test_wilson_interval_and_t_interval_known_values():
    lo, hi = wilson(8, 10)  # the textbook example: 0.49 .. 0.94
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    lo, hi = wilson(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-4)
    m, lo, hi = mean_ci([1.0, 2.0, 3.0, 4.0])  # t(0.975, 3) = 3.182, s = 1.291
    assert m == 2.5 and hi - m == pytest.approx(3.1824 * 1.2910 / 2, rel=1e-3)
    assert mean_ci([5.0]) == (5.0, None, None)


def test_controllers_are_an_axis_between_grid_points_and_seeds(tmp_path):
    s = load_study(study_file(tmp_path, 'scenario = "case2"\nseeds = "0-1"\n'
                              'controllers = ["paper", "testbed.control:paper"]\n'
                              '[grid]\n"protocol.k2" = [6.0, 18.0]\n'),
                   resolve=resolve_scenario)
    runs = s.runs()
    assert len(runs) == 8
    assert [(r.point, r.controller, r.seed) for r in runs[:4]] == [
        (0, "paper", 0), (0, "paper", 1), (0, "testbed.control:paper", 0),
        (0, "testbed.control:paper", 1)]
    assert [r.scenario.controller.name for r in runs[:4]] == [
        "paper", "paper", "testbed.control:paper", "testbed.control:paper"]
