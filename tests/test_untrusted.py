"""Plug-in code as untrusted, and states that blow up after the start.

Each case runs ``python -m testbed`` in a process of its own (a plug-in may call
``sys.exit`` or block), with a plug-in module written to a temporary directory. Each
asserts the exit code, one line on stderr besides the warnings (naming what failed), no
traceback and nothing lost: a run that began has its summary.json (``completed: false``,
the failure named) and a recording complete to its last step (frames = steps + 1). The
negative controls show each mechanism is what makes the difference: the same plug-in with
the limit off, the same file with a sane value, the same sweep without the isolation.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from test_cli import BASE  # the tiny scenario (tests/ is on the path under pytest)

ROOT = Path(__file__).resolve().parent.parent

PLUGIN = '''
import os, sys, time
import numpy as np

def _zero(state, t):
    return np.zeros_like(state.positions)

def ok(scenario):
    return _zero

def raises(scenario):
    raise ValueError("factory boom")

def exits(scenario):
    sys.exit(0)

def blocks(scenario):
    time.sleep(1000)

def _after(what):
    def make(scenario):
        def c(state, t):
            if t > 0.1:
                what()
            return _zero(state, t)
        return c
    return make

def _boom():
    raise RuntimeError("step boom")

def _spin():
    while True:
        pass

step_raises = _after(_boom)
step_exit0 = _after(lambda: sys.exit(0))
step_exit3 = _after(lambda: sys.exit(3))
step_sleeps = _after(lambda: time.sleep(1000))
step_spins = _after(_spin)
step_keyerror = _after(lambda: {}["missing"])

def step_nap(scenario):
    """Sleeps 2 s once, at t = 0.2 s: a slow step, not a stuck one."""
    def c(state, t):
        if abs(t - 0.2) < 1e-9:
            time.sleep(2.0)
        return _zero(state, t)
    return c

def step_shape(scenario):
    return lambda state, t: np.zeros(3) if t > 0.1 else _zero(state, t)

def step_nan(scenario):
    return lambda state, t: np.full_like(state.positions, np.nan) if t > 0.1 else _zero(state, t)

class _Sum:
    def __init__(self, mode):
        self.mode = mode
    def __call__(self, state, t):
        return _zero(state, t)
    def summary(self):
        if self.mode == "raise":
            raise KeyError("summary boom")
        if self.mode == "sleep":
            time.sleep(1000)
        return 3

def summary_raises(scenario):
    return _Sum("raise")

def summary_sleeps(scenario):
    return _Sum("sleep")

def summary_notdict(scenario):
    return _Sum("int")

def filter_raises(scenario):
    def f(state, t, u):
        if t > 0.1:
            raise ZeroDivisionError("filter boom")
        return u
    return f

def filter_factory_raises(scenario):
    raise OSError("filter factory boom")

_built = []

def second_build_raises(scenario):
    """Builds once (the check before the run), raises when built again for the run."""
    _built.append(1)
    if len(_built) > 1:
        raise RuntimeError("second build")
    return _zero

def step_osexit(scenario):
    def c(state, t):
        if t > 0.1:
            os._exit(3)
        return _zero(state, t)
    return c
'''


def sub(old: str, new: str, text: str = BASE) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def plug(name: str, text: str = BASE) -> str:
    return text + f'[controller]\nname = "plug:{name}"\n'


def plug_filter(name: str) -> str:
    return BASE + f'[controller]\nname = "apf"\nfilter = "plug:{name}"\n'


FAST = ("--step-timeout", "1", "--build-timeout", "2")
FAR = plug("ok", sub("[20.0, 0.0]\n[[uavs]]", "[97.0, 0.0]\nvelocity = [15.0, 0.0]\n[[uavs]]"))
NOISE = BASE + '[[events]]\nat = 0.1\nkind = "sensor_noise"\nstd = 1e300\n'

# (id, scenario text, flags, exit code, what the one line holds, began: the run began)
RUNS = [
    ("factory-raises", plug("raises"), (), 1,
     "controller.name: the factory 'plug:raises' raised ValueError: factory boom at", False),
    ("factory-sys-exit", plug("exits"), (), 1, "the factory 'plug:exits' called sys.exit(0)",
     False),
    ("factory-blocks", plug("blocks"), FAST, 1,
     "the factory 'plug:blocks' did not return within 2 s (--build-timeout)", False),
    ("second-build-raises", plug("second_build_raises"), (), 1,
     "run failed: controller.name: the factory 'plug:second_build_raises' raised", False),
    ("filter-factory-raises", plug_filter("filter_factory_raises"), (), 1,
     "controller.filter: the factory 'plug:filter_factory_raises' raised OSError", False),
    ("step-raises", plug("step_raises"), (), 1,
     "the controller 'plug:step_raises' raised RuntimeError: step boom at", True),
    ("step-keyerror", plug("step_keyerror"), (), 1, "raised KeyError: 'missing'", True),
    ("step-sys-exit-0", plug("step_exit0"), (), 1,
     "the controller 'plug:step_exit0' called sys.exit(0)", True),
    ("step-sys-exit-3", plug("step_exit3"), (), 1, "called sys.exit(3)", True),
    ("step-sleeps", plug("step_sleeps"), FAST, 1,
     "the controller 'plug:step_sleeps' did not return within 1 s (--step-timeout)", True),
    ("step-spins", plug("step_spins"), FAST, 1,
     "the controller 'plug:step_spins' did not return within 1 s (--step-timeout)", True),
    ("step-wrong-shape", plug("step_shape"), (), 1, "returned array of shape (3,)", True),
    ("step-nan", plug("step_nan"), (), 1, "UAV1 control is non-finite", True),
    ("summary-raises", plug("summary_raises"), (), 1,
     "the summary() of the controller 'plug:summary_raises' raised KeyError", True),
    ("summary-sleeps", plug("summary_sleeps"), FAST, 1,
     "the summary() of the controller 'plug:summary_sleeps' did not return within 1 s", True),
    ("summary-not-dict", plug("summary_notdict"), (), 1, "returned int, not a dict", True),
    ("filter-raises", plug_filter("filter_raises"), (), 1,
     "the safety filter 'plug:filter_raises' raised ZeroDivisionError: filter boom", True),
    ("initial-speed-1e300", sub("[20.0, 0.0]\n[[uavs]]", "[20.0, 0.0]\nvelocity = [1e300, 0.0]"
                                "\n[[uavs]]"), (), 2,
     "uavs.1.velocity: initial speed 1e+300 m/s is above max_speed", False),
    ("initial-speed-1e6", sub("[0.0, 20.0]\n[formation]", "[0.0, 20.0]\nvelocity = [0.0, -1e6]"
                              "\n[formation]"), (), 2,
     "uavs.2.velocity: initial speed 1e+06 m/s is above max_speed", False),
    ("beyond-max-coordinate", FAR, ("--max-coordinate", "100"), 1,
     "state beyond the coordinate limit: step", True),
    ("gain-1e308", BASE + "[protocol]\nk3 = 1e308\n", (), 1, "non-finite state: step 0", True),
]


def _env(d: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(d)])
    return env


def _cli(d: Path, argv, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "testbed", *map(str, argv)],
                          capture_output=True, text=True, timeout=timeout, env=_env(d), cwd=d)


def _errors(stderr: str) -> list[str]:
    """stderr's lines that are not warnings."""
    return [ln for ln in stderr.splitlines()
            if ln.strip() and not ln.startswith("warning: ") and ": warning: " not in ln]


def _frames(path: Path) -> int:
    from testbed.io.record import read_recording

    return read_recording(path).get("world/uavs", 0)


@pytest.fixture(scope="module")
def plugdir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("untrusted")
    (d / "plug.py").write_text(PLUGIN)
    return d


@pytest.fixture(scope="module")
def ran(plugdir):
    """Every case of RUNS, three at a time: id -> (CompletedProcess, out dir)."""
    def one(case):
        cid, text, flags, *_ = case
        f = plugdir / f"{cid}.toml"
        f.write_text(text)
        out = plugdir / f"out-{cid}"
        return cid, (_cli(plugdir, ["run", f, "--out", out, "--quiet", *flags]), out)

    with ThreadPoolExecutor(3) as pool:
        return dict(pool.map(one, RUNS))


def check_directory(out: Path, fragment: str) -> dict:
    """A run that began: summary.json says it failed (naming it), the recording holds
    every sample up to its last step, no part left."""
    s = json.loads((out / "summary.json").read_text())
    assert s["completed"] is False and fragment in s["failure"], s.get("failure")
    assert not (out / "run.rrd.part").exists()
    assert _frames(out / "run.rrd") == s["steps"] + 1
    return s


@pytest.mark.parametrize("case", RUNS, ids=[c[0] for c in RUNS])
def test_run(ran, case):
    cid, _, _, code, fragment, began = case
    proc, out = ran[cid]
    err = proc.stderr
    assert proc.returncode == code, err
    assert "Traceback" not in err, err
    lines = _errors(err)
    assert len(lines) == 1 and fragment in lines[0], err
    if began:
        check_directory(out, fragment)
    else:
        assert not (out / "summary.json").exists() and not (out / "run.rrd.part").exists()


def test_controls_of_the_run_cases(plugdir):
    """Negative controls: the same plug-in that naps 2 s in one step, under a 1 s limit,
    fails; with the limit off (0) it completes. The start beyond the limit of 100 m passes
    under the default limit; the same initial velocity at max_speed is valid."""
    f = plugdir / "nap.toml"
    f.write_text(plug("step_nap"))
    limited = _cli(plugdir, ["run", f, "--out", plugdir / "nap1", "--quiet",
                             "--step-timeout", "1"])
    assert limited.returncode == 1 and "did not return within 1 s" in limited.stderr
    off = _cli(plugdir, ["run", f, "--out", plugdir / "nap0", "--quiet", "--step-timeout", "0"])
    assert off.returncode == 0, off.stderr
    assert json.loads((plugdir / "nap0" / "summary.json").read_text())["completed"] is True
    g = plugdir / "far.toml"
    g.write_text(FAR)
    free = _cli(plugdir, ["run", g, "--out", plugdir / "far", "--quiet", "--no-record"])
    assert free.returncode == 0, free.stderr


def test_bundled_controllers_take_no_timer():
    """The bundled controllers are called as they are (no watchdog on their hot path); a
    plug-in's calls go through the watchdog with the step limit."""
    import inspect
    import tomllib

    from testbed.loop import sim, watchdog
    from testbed.spec.scenario import parse_scenario

    def parts(sc, **kw):
        bound = inspect.signature(sim.simulate).bind(sc, None, compiled=False,
                                                     step_timeout=5.0, **kw)
        bound.apply_defaults()
        return sim._Run(sim._Options(**bound.arguments), None).control

    apf = parts(parse_scenario(tomllib.loads(BASE + '[controller]\nname = "apf"\n')))
    assert apf.call is apf.ctrl and apf.climit is None
    own = parts(parse_scenario(tomllib.loads(BASE)), controller=lambda s, t: s.positions * 0.0)
    assert own.climit == 5.0 and own.call.func is watchdog.call


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_a_blocking_controller(plugdir, signum):
    """SIGINT / SIGTERM while the controller blocks (under the default 10 s limit): exit
    130 / 143 at once, the directory consistent up to the last step."""
    f = plugdir / "sleeps.toml"
    f.write_text(plug("step_sleeps"))
    out = plugdir / f"sig{int(signum)}"
    proc = subprocess.Popen([sys.executable, "-m", "testbed", "run", str(f), "--out", str(out),
                             "--quiet"], env=_env(plugdir), cwd=plugdir,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "run.rrd.part").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(3.0)  # into the blocking call (t > 0.1 s comes after ~0.05 s of stepping)
    proc.send_signal(signum)
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 128 + signum, err
    assert "Traceback" not in err and len(_errors(err)) == 1, err
    s = json.loads((out / "summary.json").read_text())
    assert s["completed"] is False and s["interrupted"] == signum
    assert _frames(out / "run.rrd") == s["steps"] + 1


def test_validate_goes_on_after_a_failing_factory(plugdir):
    bad, good, step = plugdir / "v_bad.toml", plugdir / "v_good.toml", plugdir / "v_step.toml"
    bad.write_text(plug("raises"))
    good.write_text(plug("ok"))
    step.write_text(plug("step_raises").replace("dt = 0.01", "dt = 0.25"))
    proc = _cli(plugdir, ["validate", bad, good, step])
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = _errors(proc.stderr)
    assert len(lines) == 2, proc.stderr
    assert lines[0].startswith(f"{bad}: controller.name: the factory 'plug:raises' raised")
    assert "step_raises" in lines[1] and "step boom" in lines[1], lines
    assert f"{good}: ok" in proc.stdout


def test_validate_stops_a_blocking_factory(plugdir):
    f = plugdir / "v_blocks.toml"
    f.write_text(plug("blocks"))
    proc = _cli(plugdir, ["validate", f, "--build-timeout", "1"])
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "did not return within 1 s (--build-timeout)" in _errors(proc.stderr)[0]


def test_debug_shows_the_traceback(plugdir):
    f = plugdir / "d.toml"
    f.write_text(plug("raises"))
    quiet = _cli(plugdir, ["validate", f])
    debug = _cli(plugdir, ["validate", f, "--debug"])
    assert "Traceback" not in quiet.stderr
    assert debug.returncode == 1 and "Traceback" in debug.stderr, debug.stderr
    assert 'raise ValueError("factory boom")' in debug.stderr


@pytest.mark.parametrize("text,key", [
    (NOISE, "events.0.std"),
    (sub("radius = 5.0", "radius = 5.0\nvelocity = [1e9, 0.0]"), "obstacles.0.velocity"),
    (BASE + "[protocol]\nk1 = 1e300\n", "protocol.k1"),
    (BASE + "[protocol]\nv0 = { speed = 1.0, period = 1e-300 }\n", "protocol.v0.period"),
])
def test_plausibility_warnings_far_outside_the_scale(tmp_path, text, key):
    """Each value far outside the scene's scale warns; the control (a sane value) not."""
    from testbed.spec.plausibility import scale_warnings
    from testbed.spec.scenario import parse_scenario
    import tomllib

    warned = scale_warnings(parse_scenario(tomllib.loads(text)))
    assert len(warned) == 1 and warned[0].startswith(key), warned
    sane = (text.replace("1e300", "1.0").replace("1e9", "1.0").replace("1e-300", "10.0"))
    assert scale_warnings(parse_scenario(tomllib.loads(sane))) == []


def test_sensor_noise_1e300_warns_and_no_metric_is_left_unexplained(plugdir):
    """A noise of 1e300 m: the run completes, warned about; every summary value that is
    non-finite or a null final metric has a warning that names it; stderr has no numpy
    RuntimeWarning."""
    f = plugdir / "noise.toml"
    f.write_text(NOISE)
    out = plugdir / "noise"
    proc = _cli(plugdir, ["run", f, "--out", out, "--quiet"])
    assert proc.returncode == 0, proc.stderr
    assert "RuntimeWarning" not in proc.stderr and "Traceback" not in proc.stderr
    s = json.loads((out / "summary.json").read_text())
    warned = " ".join(s.get("warnings", []))
    assert "events.0.std" in warned
    for key, v in s.items():
        if (isinstance(v, float) and v != v) or v in (float("inf"), float("-inf")) \
                or (v is None and key.endswith("_final") and key != "energy_ratio_final"):
            assert f"summary {key}" in warned, (key, v)


def test_unusable_metrics_names_each():
    from testbed.loop.sim import unusable_metrics

    got = unusable_metrics({"energy_final": float("inf"), "formation_error_final": None,
                            "goal_distance_final": None, "min_separation": 2.0,
                            "wall_time": float("inf")}, has_target=False)
    assert len(got) == 2 and "energy_final = inf" in got[0]
    assert "formation_error_final is null" in got[1]
    assert unusable_metrics({"min_separation": 2.0, "formation_error_final": 0.1}, True) == []


# ----------------------------------------------------------------------------- sweeps
def _osexit():
    os._exit(3)


def _sleep():
    time.sleep(1000)


def _fine():
    return {"status": "ok"}


def test_isolated_tasks_name_how_they_ended():
    from testbed.experiments.executors import Isolated, TaskFailed, run_isolated

    assert run_isolated(_fine) == {"status": "ok"}
    died = run_isolated(_osexit)
    assert isinstance(died, TaskFailed) and "exit status 3" in died.message
    late = Isolated(_sleep, 1.0)()
    assert isinstance(late, TaskFailed) and "within 1 s (--run-timeout)" in late.message
    raised = run_isolated(functools.partial(int, "x"))
    assert isinstance(raised, TaskFailed) and "ValueError" in raised.message


def test_a_sweep_keeps_going_past_dead_and_stuck_runs(plugdir):
    """A sweep over a controller that calls os._exit and one that blocks: failed rows
    naming the exit status and the limit; the good runs are rows as usual."""
    (plugdir / "base.toml").write_text(BASE)
    study = plugdir / "study.toml"
    study.write_text(f'scenario = "{plugdir / "base.toml"}"\nseeds = "0"\n[grid]\n'
                     '"controller.name" = ["plug:ok", "plug:step_osexit", '
                     '"plug:step_sleeps"]\n')
    out = plugdir / "sweep"
    proc = _cli(plugdir, ["sweep", study, "--out", out, "--jobs", "2", "--run-timeout", "5",
                          "--quiet"], timeout=300)
    # the sweep ends (exit 1: some runs failed, counted), its rows all there
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "2 of 3 runs failed" in proc.stderr, proc.stderr
    rows = {json.loads(ln)["controller"]: json.loads(ln)
            for ln in (out / "results.jsonl").read_text().splitlines()}
    assert rows["plug:ok"]["status"] == "ok"
    assert "died (exit status 3)" in rows["plug:step_osexit"]["failure"]
    assert "within 5 s (--run-timeout)" in rows["plug:step_sleeps"]["failure"]


def test_control_without_isolation_a_dead_worker_breaks_the_pool():
    """Negative control: the same os._exit run straight on the pool (not Isolated) takes
    the pool down: every run in flight with it is an error, the good one included."""
    from testbed.experiments.executors import LocalPool, TaskFailed, run_many

    with LocalPool(1) as pool:
        got = dict(run_many([_osexit, _fine], pool))
    assert isinstance(got[0], TaskFailed) and isinstance(got[1], TaskFailed)
    assert "BrokenProcessPool" in got[1].message


@pytest.mark.parametrize("raise_inside", [True, False])
def test_a_stop_signal_raises_inside_a_blocking_call(monkeypatch, raise_inside):
    """A SIGINT while the controller sleeps (1.5 s at step 20): the stop lands inside the
    call, so the run ends before sample 20. Negative control: with the watchdog's
    interrupt off, the sleep runs on (Python resumes it after the handler) and the run only
    stops at the next step boundary, after sample 20."""
    import threading
    import tomllib

    import numpy as np

    from testbed.loop import watchdog
    from testbed.loop.sim import StopRequest, simulate
    from testbed.spec.scenario import parse_scenario

    if not raise_inside:
        monkeypatch.setattr(watchdog, "interrupt", lambda signum: None)
    sc = parse_scenario(tomllib.loads(BASE))
    asleep = threading.Event()

    def ctrl(state, t):
        if abs(t - 0.2) < 1e-9:
            asleep.set()
            time.sleep(1.5)
        return np.zeros_like(state.positions)

    def kick():
        asleep.wait(60)
        time.sleep(0.3)
        os.kill(os.getpid(), signal.SIGINT)

    stop = StopRequest()
    old = signal.signal(signal.SIGINT, stop)
    threading.Thread(target=kick, daemon=True).start()
    try:
        s = simulate(sc, controller=ctrl, stop=stop, compiled=False).summary
    finally:
        signal.signal(signal.SIGINT, old)
    assert s["interrupted"] == signal.SIGINT and s["completed"] is False
    assert s["steps"] == (19 if raise_inside else 20)
