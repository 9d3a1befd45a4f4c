"""The falsifier finds what exists: a scenario whose nominal run has no contact, but where
a start inside the search box (proved by a direct run) collides; CMA-ES finds a contact
within its budget, writes the worst scenario as a valid file, and is deterministic."""

import json

import pytest

from testbed import load_scenario, simulate
from testbed.cli import main
from testbed.experiments.executors import LocalPool
from testbed.experiments.falsify import build_search, falsify, parse_vary

# Two UAVs flying side by side 4 m apart at v0, with the inter-UAV collision term off
# (k4 = 0) and a weak formation gain: a sideways start velocity toward the other UAV (within
# the box below) closes the gap before the formation term can correct it.
PAIR = """
name = "pair"
duration = 8.0
dt = 0.01
substeps = 5
[uav]
radius = 0.5
max_speed = 12.0
[[uavs]]
position = [0.0, 0.0]
velocity = [5.0, 0.0]
[[uavs]]
position = [0.0, 4.0]
velocity = [5.0, 0.0]
[formation]
offsets = [[0.0, 0.0], [0.0, 4.0]]
[topology]
edges = [[0, 1]]
[protocol]
k1 = 0.3
k4 = 0.0
v0 = [5.0, 0.0]
"""
BOX = "uavs.1.velocity=±5"


def summary(path, *sets):
    return simulate(load_scenario(path, overrides=list(sets)), keep_trajectory=False,
                    keep_series=False).summary


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    p = tmp_path_factory.mktemp("pair") / "pair.toml"
    p.write_text(PAIR)
    return p


def test_the_box_holds_a_contact_that_the_nominal_run_does_not_have(pair):
    nominal = summary(pair)
    assert nominal["contacts"]["uav_uav"] == 0 and nominal["min_separation"] > 3.0
    corner = summary(pair, "uavs.1.velocity=[5.0, -5.0]")  # inside the box (±5)
    assert corner["contacts"]["uav_uav"] >= 1, corner["min_separation"]


def test_cma_es_finds_the_contact_within_its_budget(pair, tmp_path, capsys):
    out = tmp_path / "search"
    assert main(["falsify", str(pair), "--vary", BOX, "--minimize", "min_separation",
                 "--budget", "36", "--seed", "1", "--jobs", "2", "--out", str(out),
                 "--quiet"]) == 0
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 36
    assert max(r["contacts.uav_uav"] for r in rows if r["status"] == "ok") >= 1  # found
    worst = load_scenario(out / "worst.toml")  # a valid scenario file
    assert worst.uavs[1].velocity != (5.0, 0.0)
    again = simulate(worst, keep_trajectory=False, keep_series=False).summary
    best = min((r for r in rows if r["objective"] is not None), key=lambda r: r["objective"])
    assert again["min_separation"] == best["min_separation"]
    assert again["contacts"]["uav_uav"] >= 1
    assert (out / "worst" / "run.rrd").exists() and (out / "report.html").exists()
    history = json.loads((out / "history.json").read_text())["generations"]
    so_far = [g["best_so_far"] for g in history]
    assert so_far == sorted(so_far, reverse=True) and so_far[-1] == best["objective"]
    assert "contacts uav-uav" in capsys.readouterr().out


def test_the_search_is_deterministic_for_a_seed_and_depends_on_it(pair, tmp_path):
    sc = load_scenario(pair)
    search = build_search(sc, [parse_vary(BOX)], "min_separation")
    assert [d.key for d in search.dims] == ["uavs.1.velocity.0", "uavs.1.velocity.1"]
    runs = {}
    with LocalPool(2) as ex:
        for name, seed in (("a", 3), ("b", 3), ("c", 4)):
            falsify(search, ex, tmp_path / name, budget=8, seed=seed, popsize=4,
                    record_worst=False)
            runs[name] = [(r["vary.uavs.1.velocity.0"], r["vary.uavs.1.velocity.1"],
                           r["min_separation"]) for r in map(
                json.loads, (tmp_path / name / "results.jsonl").read_text().splitlines())]
    assert runs["a"] == runs["b"]
    assert runs["a"] != runs["c"]


@pytest.mark.parametrize("argv, words", [
    (["--vary", "uavs.1.velocity=±0"], "DELTA > 0"),
    (["--vary", "uavs.1.velocty=±1"], "matches no number"),
    (["--vary", "uavs.1.velocity=±1", "--maximize", "goal_time"], "one of --minimize"),
    (["--vary", "uavs.1.velocity=±1", "--minimize", "min_seperation"],
     "did you mean 'min_separation'"),
])
def test_bad_falsify_input_is_exit_2(pair, tmp_path, capsys, argv, words):
    args = ["falsify", str(pair), "--out", str(tmp_path / "o"), "--quiet", *argv]
    if "--minimize" not in argv:
        args += ["--minimize", "min_separation"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err
