"""`testbed bench --quick` runs and writes every field; the naive baseline flies the same."""

import json

import pytest
from statistics import median

import numpy as np

from testbed.experiments.bench import bench_scenario_dict, load_naive
from testbed.cli import main
from testbed.spec.scenario import parse_scenario
from testbed.loop.sim import simulate

FIELDS = {"controller", "n", "floor_us", "controller_us", "filter_us", "full_us", "norecord_us", "naive_us", "full_over_floor",
          "naive_over_full", "agent_steps_per_s", "peak_rss_mb", "scaling_exponent"}


def test_bench_quick_writes_every_field(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert isinstance(doc["machine"], str) and doc["machine"]
    assert "numba" in doc["machine"]
    assert [r["n"] for r in doc["results"]] == [5, 100]
    for r in doc["results"]:
        assert FIELDS <= set(r), FIELDS - set(r)
        for key in ("floor_us", "full_us", "norecord_us", "naive_us", "agent_steps_per_s"):
            assert r[key] > 0, key
        rounds = r["rounds"]
        assert len(rounds) == 1  # --quick: one round; ratios are per round
        assert abs(r["full_over_floor"] - rounds[0]["full_us"] / rounds[0]["floor_us"]) \
            < 1e-9 * r["full_over_floor"]
        assert abs(r["naive_over_full"] - rounds[0]["naive_us"] / rounds[0]["full_us"]) \
            < 1e-9 * r["naive_over_full"]
        assert r["full_us"] == rounds[0]["full_us"]
    assert doc["results"][0]["scaling_exponent"] is None
    assert doc["results"][1]["scaling_exponent"] is not None
    assert "full/floor" in capsys.readouterr().out


def test_bench_times_each_controller_named(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--controllers", "paper,apf,paper+orca", "--json",
                 str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    assert [(r["controller"], r["n"]) for r in rows] == [
        ("paper", 5), ("paper", 100), ("apf", 5), ("apf", 100), ("paper+orca", 5),
        ("paper+orca", 100)]
    for r in rows:
        assert FIELDS <= set(r), FIELDS - set(r)
        for key in ("floor_us", "full_us", "norecord_us", "full_over_floor"):
            assert r[key] > 0, (r["controller"], key)
    paper, apf, filtered = rows[:2], rows[2:4], rows[4:]
    for r in paper + apf:
        assert r["filter_us"] is None  # no filter named
    # in their compiled chunks (the paper's law; apf on a small swarm) the laws are not
    # measured alone; apf at N = 100 and a filtered law are called step by step
    for r in paper + apf[:1]:
        assert r["controller_us"] is None, r["controller"]
    for r in apf[1:] + filtered:
        assert r["controller_us"] > 0
        assert r["controller_us"] == median(x["controller_us"] for x in r["rounds"])
    for r in filtered:
        assert r["filter_us"] > 0
    for r in rows:  # the naive baseline is the paper's law's, in its rows only
        assert (r["naive_us"] is not None) == (r["controller"] == "paper")
    assert apf[0]["scaling_exponent"] is None  # from the controller's own previous size
    text = capsys.readouterr().out
    assert "ctrl us" in text and any(line.startswith("apf ") for line in text.splitlines())


def test_bench_times_the_same_runs_with_links(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--comms", "delay=0.05,drop=0.1", "--json",
                 str(out)]) == 0
    for r in json.loads(out.read_text())["results"]:
        rnd = r["rounds"][0]
        assert rnd["comms_us"] > 0 and r["comms_us"] == rnd["comms_us"]
        assert abs(r["comms_over_norecord"] - rnd["comms_us"] / rnd["norecord_us"]) \
            < 1e-9 * r["comms_over_norecord"]
    assert "comms/norec" in capsys.readouterr().out
    # without --comms the column is empty
    plain = tmp_path / "plain.json"
    assert main(["bench", "--quick", "--n", "5", "--json", str(plain)]) == 0
    assert json.loads(plain.read_text())["results"][0]["comms_over_norecord"] is None


@pytest.mark.parametrize("text", ["delay=-1", "delay", "drop=2", "speed=3", ""])
def test_bench_refuses_a_bad_comms_table(text, capsys):
    assert main(["bench", "--quick", "--comms", text]) == 2
    err = capsys.readouterr().err
    assert "--comms" in err and "Traceback" not in err


def test_bench_refuses_a_controller_it_does_not_bundle(capsys):
    assert main(["bench", "--quick", "--controllers", "paper,nope"]) == 2
    err = capsys.readouterr().err
    assert "--controllers" in err and "'nope'" in err and "Traceback" not in err


def test_bench_ratios_are_medians_of_rounds():
    from testbed.experiments.bench import run_bench

    (r,) = run_bench([5], steps=10, repeats=3, warmup=2, out=lambda *a: None)["results"]
    rounds = r["rounds"]
    assert len(rounds) == 3
    assert r["floor_us"] == median(x["floor_us"] for x in rounds)
    assert r["full_over_floor"] == median(x["full_us"] / x["floor_us"] for x in rounds)
    assert r["naive_over_full"] == median(x["naive_us"] / x["full_us"] for x in rounds)


def test_bench_scenario_is_valid_and_exercises_obstacles():
    for n in (5, 100, 1000):
        sc = parse_scenario(bench_scenario_dict(n, 10))
        assert sc.n_uavs == n and len(sc.obstacles) >= max(3, n // 20)
    r = simulate(parse_scenario(bench_scenario_dict(100, 50)))
    assert r.series["weight_on_count"].max() > 0  # the repulsion acts
    assert r.summary["contacts"]["uav_obstacle"] == 0


def test_naive_baseline_flies_the_same_trajectory():
    sc = parse_scenario(bench_scenario_dict(9, 60))
    fast = simulate(sc)
    naive = simulate(sc, controller=load_naive()(sc))
    np.testing.assert_allclose(naive.positions, fast.positions, rtol=0, atol=1e-9)


def test_bench_profile_says_where_the_time_goes(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--profile", "5", "--json", str(out)]) == 0
    (prof,) = json.loads(out.read_text())["profiles"]
    assert prof["n"] == 5 and 40 <= prof["steps"] <= 40 + 256  # (a chunk's steps together)
    assert prof["profiled_us_per_step"] > 0
    assert prof["floor_us"] > 0 and all(v > 0 for v in prof["stages_us"].values())
    groups = prof["groups"]
    assert abs(sum(groups.values()) - 1.0) < 1e-9
    # every part of the step is seen (at N = 5 eq. (14), the engine's substeps and the state
    # read run inside the compiled step, fast.stepper.FusedStep, so they are part of "compiled
    # kernels" there; the stages time them alone)
    for part in ("protocol", "compiled kernels", "world + audit", "metrics", "recording"):
        assert groups.get(part, 0.0) > 0.0, part
    assert prof["stages_us"]["limits"] > 0.0 and prof["stages_us"]["read"] > 0.0
    assert 0 < len(prof["top"]) <= 12
    assert "own time by part of the step" in capsys.readouterr().out


def test_stage_times_cover_every_part_and_change_nothing(tmp_path):
    from testbed.io.record import RerunRecorder
    from testbed.loop.sim import STAGES, simulate_timed

    sc = parse_scenario(bench_scenario_dict(9, 40))
    plain = simulate(sc, RerunRecorder(tmp_path / "a.rrd"))
    times: dict = {}
    timed = simulate_timed(sc, times, RerunRecorder(tmp_path / "b.rrd"))
    assert set(times) == set(STAGES)
    assert all(v > 0.0 for v in times.values()), times
    assert sum(times.values()) <= timed.summary["wall_time"]
    np.testing.assert_array_equal(timed.positions, plain.positions)  # the same run
    assert timed.ledger == plain.ledger


def test_the_timed_window_holds_every_step_even_when_one_chunk_runs_them_all(monkeypatch):
    """A clock that counts work, not seconds: one unit per step the run reported done, and
    CLOSE units after the last (the recording's close). The window of _time_loop must hold
    all n_steps steps, so the fixed cost is spread over all of them. At N = 5 the compiled
    step runs the whole run as one chunk, reported at its end: a clock started at the first
    report past a warm-up would hold one or two steps and the whole close."""
    from testbed.experiments import bench
    from testbed.loop import sim

    close = 10.0
    sc = parse_scenario(bench_scenario_dict(5, 45))
    real, seen = sim.simulate, {"work": 0.0}

    def reporting(scenario, *args, progress=None, **kw):
        def report(k, total):
            seen["work"] = float(k)
            progress(k, total)

        result = real(scenario, *args, progress=report, **kw)
        seen["work"] = scenario.n_steps + close
        return result

    monkeypatch.setattr(sim, "simulate", reporting)
    reports = []
    real(sc, progress=lambda k, t: reports.append(k), progress_every=1)
    assert len(reports) < sc.n_steps // 2  # the chunks: most steps are not reported one by one
    monkeypatch.setattr(bench.time, "perf_counter", lambda: seen["work"])
    per_step = bench._time_loop(sc)[0]
    monkeypatch.undo()
    assert per_step == (sc.n_steps + close) / sc.n_steps
