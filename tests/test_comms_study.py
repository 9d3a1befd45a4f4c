"""The delay-margin study's shape on both executors: a study over scenario families with
links swept (``comms.delay`` x ``comms.drop``) gives the same rows on a local process pool
and on a Dask LocalCluster, and its rows say what the links did.

A shortened copy of ``scenarios/studies/delay_margin.toml`` (4 s runs, two delays, one
drop, every bundled controller, one seed: 16 runs) keeps it to about a minute.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from testbed.cli import main
from testbed.io.results import read_rows

from test_sweep import comparable

ROOT = Path(__file__).resolve().parent.parent
STUDY = """\
scenario = ["case2", "ring20"]
name = "delay-margin-short"
seeds = "0"
controllers = ["paper", "apf", "cbf", "orca"]

[set]
duration = 4.0

[grid]
"comms.delay" = [0.0, 0.5]
"comms.drop" = [0.25]
"""


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    root = tmp_path_factory.mktemp("comms_study")
    study = root / "study.toml"
    study.write_text(STUDY)
    out = root / "pool"
    assert main(["sweep", str(study), "--out", str(out), "--jobs", "2", "--quiet"]) == 0
    return study, read_rows(out)


def test_the_rows_say_what_the_links_did(pool):
    _, rows = pool
    assert len(rows) == 16 and all(r["status"] == "ok" for r in rows)
    assert {r["scenario"] for r in rows} == {"case2", "ring20"}
    for r in rows:
        assert r["comms.sent"] > 0 and r["comms.dropped"] > 0, r["run"]
        assert r["comms.age_max"] >= r["grid.comms.delay"] - 1e-9
    # the delay changes the flight: the same run at 0 and 0.5 s differs
    by = {(r["scenario"], r["controller"], r["grid.comms.delay"]): r for r in rows}
    for (scenario, controller, delay), r in by.items():
        if delay == 0.0:
            late = by[(scenario, controller, 0.5)]
            assert late["formation_error_final"] != r["formation_error_final"], (scenario,
                                                                                 controller)


def test_a_dask_local_cluster_gives_the_same_rows(pool, tmp_path):
    study, rows = pool
    out = tmp_path / "dask"
    assert main(["sweep", str(study), "--out", str(out), "--dask-local", "2", "--quiet"]) == 0
    assert comparable(read_rows(out)) == comparable(rows)
