"""The figures' layout: the trajectory legend leaves wide scenarios their width, the
separation's log axis has readable ticks, chattering speeds are drawn as bands."""

import numpy as np
import pytest
from matplotlib.collections import PolyCollection

from testbed import load_scenario, simulate
from testbed.io import plots


@pytest.fixture
def figures(monkeypatch):
    """Every figure drawn, by file name (``_save`` still writes it)."""
    drawn = {}
    save = plots._save

    def keep(fig, path):
        drawn[path.name] = fig
        return save(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    return drawn


@pytest.fixture(scope="module")
def corridor():
    return simulate(load_scenario("corridor"))


def test_the_trajectory_legend_sits_below_a_wide_scenario(corridor, figures, tmp_path):
    plots._trajectories(plots._Run.from_result(corridor), tmp_path / "trajectories.png")
    fig = figures["trajectories.png"]
    fig.canvas.draw()
    ax = fig.axes[0]
    box = ax.get_window_extent()
    legend = fig.legends[0].get_window_extent()
    width = fig.get_window_extent().width
    assert legend.y1 <= box.y0 + 1  # below the axes, not beside them
    assert box.width >= 0.8 * width, (box.width, width)  # the axes keep the figure's width


def test_the_separation_axis_has_readable_ticks(corridor, figures, tmp_path):
    plots._separation(plots._Run.from_result(corridor), tmp_path / "separation.png")
    ax = figures["separation.png"].axes[0]
    figures["separation.png"].canvas.draw()
    lo, hi = ax.get_ylim()
    shown = [t for t in ax.get_yticks() if lo <= t <= hi]
    labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
    assert len(shown) >= 4, (shown, lo, hi)
    assert all("^" not in s and "$" not in s for s in labels), labels  # plain numbers


def test_chatter_is_told_from_smooth_motion():
    t = np.arange(20_000) * 0.01
    smooth = np.stack([5 + 5 * np.sin(t / 20), 6 + 4 * np.cos(t / 30)], axis=1)
    chatter = smooth.copy()
    chatter[:8_000:2] = 0.0  # every other step to zero for the first 80 s
    assert not plots._chatters(smooth)
    assert plots._chatters(chatter)
    tb, lo, mean, hi = plots._envelope(t, chatter[:, 0])
    assert len(tb) == plots.ENVELOPE_BUCKETS
    assert np.all(lo <= mean) and np.all(mean <= hi) and hi.max() > 9 and lo.min() == 0.0


def test_chattering_speeds_are_drawn_as_bands(figures, tmp_path):
    case2 = simulate(load_scenario("case2", overrides=["duration=60"]))
    plots._velocities(plots._Run.from_result(case2), tmp_path / "velocities.png")
    speed_ax = figures["velocities.png"].axes[0]
    assert any(isinstance(c, PolyCollection) for c in speed_ax.collections)
    assert "chatter" in speed_ax.get_title()
