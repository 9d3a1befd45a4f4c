"""Figures of a finished run: every PNG is written, readable as PNG, and not empty;
missing inputs give errors that name the file."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from testbed import parse_scenario, simulate, write_outputs
from testbed.io.plots import FIGURES, _minmax, write_figures
from testbed.core.state import ContactEvent

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

SMALL = {
    "name": "plots-small", "duration": 2.0, "dt": 0.01, "substeps": 4,
    "uav": {"radius": 0.5, "max_speed": 15.0},
    "uavs": [
        {"position": [0.0, 0.0], "velocity": [5.0, 0.0]},
        {"position": [-5.0, 5.0], "velocity": [4.0, 1.0]},
        {"position": [-5.0, -5.0], "velocity": [4.0, -1.0]},
    ],
    "formation": {"offsets": [[0.0, 0.0], [-6.0, 6.0], [-6.0, -6.0]], "leader": 0},
    "topology": {"edges": [[0, 1], [0, 2], [1, 2]]},
    "target": {"position": [30.0, 0.0], "tolerance": 2.0},
    "obstacles": [{"center": [14.0, 1.0], "radius": 2.0}],
}


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    result = simulate(parse_scenario(SMALL))
    run_dir = tmp_path_factory.mktemp("run")
    write_outputs(result, run_dir)
    return result, run_dir


def _assert_pngs(paths, out_dir):
    assert [p.name for p in paths] == list(FIGURES)
    for name in FIGURES:
        p = out_dir / name
        assert p.is_file(), name
        assert p.stat().st_size > 10_000, (name, p.stat().st_size)
        assert p.read_bytes()[:8] == PNG_MAGIC, name


def test_write_figures_writes_every_png(small_run):
    _, run_dir = small_run
    paths = write_figures(run_dir)
    _assert_pngs(paths, run_dir / "figures")


def test_write_figures_accepts_a_run_result_with_contacts(small_run, tmp_path):
    """An in-memory RunResult (what `testbed run --plots` passes) into another
    directory; contact episodes of both kinds are drawn without breaking the figures."""
    result, _ = small_run
    ledger = (
        ContactEvent(step=50, time=0.5, kind="uav_uav", a=0, b=1, point=(1.0, 1.0),
                     depth=0.01, end_step=52),
        ContactEvent(step=80, time=0.8, kind="uav_obstacle", a=2, b=0, point=(12.0, 0.0),
                     depth=0.02, source="swept"),
    )
    out = tmp_path / "figs"
    _assert_pngs(write_figures(dataclasses.replace(result, ledger=ledger), out), out)
    with pytest.raises(ValueError, match="out_dir"):
        write_figures(result)


def test_missing_series_is_a_clear_error(small_run, tmp_path):
    _, run_dir = small_run
    for name in ("summary.json", "scenario.json", "contacts.json"):
        (tmp_path / name).write_bytes((run_dir / name).read_bytes())
    with pytest.raises(FileNotFoundError, match="series.npz"):
        write_figures(tmp_path)
    with pytest.raises(FileNotFoundError, match="run directory"):
        write_figures(tmp_path / "nowhere")


def test_series_without_positions_is_a_clear_error(small_run, tmp_path):
    _, run_dir = small_run
    (tmp_path / "scenario.json").write_bytes((run_dir / "scenario.json").read_bytes())
    with np.load(run_dir / "series.npz") as z:
        np.savez(tmp_path / "series.npz",
                 **{k: z[k] for k in z.files if k not in ("positions", "velocities")})
    with pytest.raises(ValueError, match="positions"):
        write_figures(tmp_path)


def test_decimation_keeps_the_extremes():
    y = np.sin(np.linspace(0.0, 60.0, 100_001))
    y[12_345] = -5.0
    y[77_777] = 9.0
    y[500] = np.nan
    i = _minmax(y, 1000)
    assert len(i) <= 1002
    assert 12_345 in i and 77_777 in i and 0 in i and 100_000 in i
    assert np.array_equal(_minmax(y[:10], 1000), np.arange(10))


class _ObstacleLog:
    """A recorder that keeps where the engine had the moving obstacles at each step."""

    def __init__(self):
        from testbed.core.recorder import Recorder

        log = self.log = []

        class Keep(Recorder):
            def log_obstacles(self, k, t, centres, radii):
                log.append((t, np.array(centres, dtype=float)))

        self.recorder = Keep()


@pytest.mark.parametrize("path", [None, [[85.0, -22.0], [95.0, -22.0]]])
def test_obstacle_track_is_where_the_engine_flies_a_moving_obstacle(path):
    from testbed import load_scenario
    from testbed.io.plots import obstacle_track
    from testbed.spec.bundled import resolve_scenario

    sets = ["duration=8"] + ([f"obstacles.0.path={path}"] if path else [])
    sc = load_scenario(resolve_scenario("stress_moving_obstacle"), overrides=sets)
    keep = _ObstacleLog()
    simulate(sc, keep.recorder)
    (k,) = [k for k, o in enumerate(sc.obstacles) if o.velocity is not None]
    times = np.array([t for t, _ in keep.log])
    engine = np.array([c[0] for _, c in keep.log])
    assert len(times) > 100 and np.ptp(engine[:, 1]) > 10.0  # it moved
    speed = float(np.hypot(*sc.obstacles[k].velocity))
    # a waypoint is passed within one control step (the velocity is set per step)
    tol = 1e-6 if path is None else speed * sc.dt
    assert np.abs(obstacle_track(sc.obstacles[k], times) - engine).max() <= tol
    if path:
        assert np.allclose(engine[-1], path[-1], atol=tol)  # stopped at the last waypoint
    # control: the obstacle's start, held, is not where it flew
    assert np.abs(np.asarray(sc.obstacles[k].center) - engine).max() > 10.0


def test_the_trajectory_figure_draws_a_moving_obstacle_along_its_path(tmp_path, monkeypatch):
    from testbed import load_scenario
    from testbed.io import plots
    from testbed.spec.bundled import resolve_scenario

    figures = {}
    real_save = plots._save

    def keep(fig, path):
        figures[Path(path).name] = fig
        return real_save(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    sc = load_scenario(resolve_scenario("stress_moving_obstacle"), overrides=["duration=8"])
    result = simulate(sc)
    write_figures(result, tmp_path / "moving")
    ax = figures["trajectories.png"].axes[0]
    k = next(k for k, o in enumerate(sc.obstacles) if o.velocity is not None)
    (line,) = [ln for ln in ax.lines if ln.get_gid() == f"obstacle-path-{k}"]
    time = plots._Run.from_result(result).time
    track = plots.obstacle_track(sc.obstacles[k], time)
    assert line.get_linestyle() == "--"
    assert np.allclose(line.get_xydata()[-1], track[-1])  # the path reaches its end
    discs = [p for p in ax.patches if p.get_gid() == f"obstacle-at-{k}"]
    snaps = plots._snapshot_indices(result.positions, sc.offsets, time)
    later = track[snaps[snaps > 0]]
    assert len(discs) == len(later) > 0
    assert np.allclose([d.center for d in discs], later)
    # control: a scenario of fixed obstacles draws no path and no moved disc
    figures.clear()
    write_figures(simulate(parse_scenario(SMALL)), tmp_path / "fixed")
    ax = figures["trajectories.png"].axes[0]
    assert not [a for a in (*ax.lines, *ax.patches) if (a.get_gid() or "").startswith("obstacle")]
