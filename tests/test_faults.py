"""Faults of the disk and the process, on real subprocesses of ``testbed run``.

- A file-size limit (``RLIMIT_FSIZE``, the stand-in for a full disk): the run never says
  ``"completed": true``, never hangs (the recorder's start blocks for ever under a tiny
  limit: its watchdog ends that), and every file left is complete or absent.
- A read-only directory, two runs into one directory.
- SIGINT / SIGTERM at 20 seeded random moments, start-up and the final writes included,
  and a double SIGTERM during the final writes: every directory left is readable and
  consistent (recorded frames = series rows = summary steps + 1).
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from testbed.io.rundir import read_json, read_series
from testbed.io.record import read_recording

ROOT = Path(__file__).resolve().parent.parent
CASE2 = ROOT / "scenarios" / "case2.toml"
SHORT = ["--set", "duration=1"]  # 100 steps: the process's start-up is most of its time


def _child_setup(fsize: int | None = None, uid: int | None = None):
    def setup():  # pragma: no cover - runs in the child before exec
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
        if uid is not None:
            os.setgid(uid)
            os.setuid(uid)
    return setup


def _popen(args, fsize=None, uid=None, env=None, code=None) -> subprocess.Popen:
    cmd = [sys.executable, "-c", code] if code else [sys.executable, "-m", "testbed"]
    return subprocess.Popen([*cmd, *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            preexec_fn=_child_setup(fsize, uid), env=env)


def _finish(proc: subprocess.Popen, timeout: float) -> tuple[int, str, float]:
    t0 = time.monotonic()
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail(f"the run did not end within {timeout} s: it hangs")
    return proc.returncode, err, time.monotonic() - t0


def _lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("warning: ")]


def check_run_dir(out: Path) -> dict | None:
    """Every file in ``out`` complete (or absent), and the run's outputs consistent:
    recorded frames = series rows = summary steps + 1. Returns the summary (None: none)."""
    if not out.exists():
        return None
    names = set(os.listdir(out))
    assert not [n for n in names if ".tmp" in n or (n.endswith(".part") and n != "run.rrd.part")
                ], names
    summary = read_json(out / "summary.json") if "summary.json" in names else None
    if "run.rrd.part" in names and summary is not None:  # kept, and the summary says why
        assert summary["completed"] is False and "run.rrd.part" in summary["failure"], summary
    for name in ("scenario.json", "contacts.json"):
        if name in names:
            read_json(out / name)  # complete JSON
    arrays = read_series(out / "series.npz") if "series.npz" in names else None
    frames = read_recording(out / "run.rrd").get("world/uavs") if "run.rrd" in names else None
    if summary is None:
        return None
    steps = summary["steps"]
    if frames is not None:
        assert frames == steps + 1, (frames, steps)
    if arrays is not None:
        assert {len(v) for v in arrays.values()} == {steps + 1}, steps
    if summary["completed"]:
        assert arrays is not None and "failure" not in summary
    return summary


# ----------------------------------------------------------------------------- the disk
FSIZES = [100, 5_000, 40_000, 100_000]


def _fsize_run(tmp: Path, fsize: int | None):
    out = tmp / f"fs{fsize}"
    proc = _popen(["run", CASE2, "--out", out, "--quiet", "--set", "duration=2",
                   "--recorder-timeout", "2"], fsize=fsize)
    code, err, seconds = _finish(proc, 120)
    return out, code, err, seconds


def test_file_size_limit_never_completed_never_hangs_files_complete_or_absent(tmp_path):
    with ThreadPoolExecutor(2) as pool:
        runs = list(pool.map(lambda f: (f, *_fsize_run(tmp_path, f)), [None, *FSIZES]))
    (_, out, code, err, _), *limited = runs
    # negative control: without the limit the same run completes, recording and all
    assert code == 0, err
    assert check_run_dir(out)["completed"] is True
    largest = max(p.stat().st_size for p in out.iterdir())
    for fsize, out, code, err, _ in limited:  # each ended: _finish fails a run that hangs
        assert fsize < largest
        assert code == 1, (fsize, err)
        assert "Traceback" not in err, err
        assert len(_lines(err)) == 1 and "run failed" in err, err
        summary = check_run_dir(out)
        if summary is not None:  # a summary that fits: it says what failed
            assert summary["completed"] is False and summary["failure"], summary
            assert any(w in summary["failure"] for w in ("File too large", "within",
                                                         "recording"))


# ----------------------------------------------------------------------------- permissions
def _can_bind_read_only() -> bool:
    import shutil

    return os.geteuid() == 0 and bool(shutil.which("unshare")) and subprocess.run(
        ["unshare", "-m", "sh", "-c", 'mount --bind -o ro "$0" "$0"', "/tmp"],
        capture_output=True).returncode == 0


@pytest.mark.parametrize("how", ["read-only", "immutable"])
def test_unwritable_directory_is_refused_before_the_run(tmp_path, how):
    """A read-only file system (a bind mount in a private mount namespace, for root, who
    writes through permission bits) and an immutable directory (chattr +i)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    (ro / "keep.txt").write_text("x")
    prefix: list[str] = []
    if how == "read-only":
        if _can_bind_read_only():
            prefix = ["unshare", "-m", "sh", "-c", 'mount --bind -o ro "$0" "$0" && exec "$@"',
                      str(ro)]
        elif os.geteuid() != 0:
            os.chmod(ro, 0o555)
        else:
            pytest.skip("no way to make a read-only directory here")
    elif os.geteuid() != 0 or subprocess.run(["chattr", "+i", str(ro)],
                                             capture_output=True).returncode != 0:
        pytest.skip("chattr +i needs root and a file system that has it")
    try:
        for out, word in ((ro, "cannot be written"), (ro / "new", "cannot be created")):
            proc = subprocess.Popen(
                [*prefix, sys.executable, "-m", "testbed", "run", str(CASE2), "--out",
                 str(out), "--quiet", "--no-record", *SHORT], stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True, cwd=ROOT)
            code, err, _ = _finish(proc, 120)
            assert code == 2, err
            lines = _lines(err)
            assert len(lines) == 1 and word in lines[0] and str(out) in lines[0], err
            assert "Traceback" not in err
        assert sorted(os.listdir(ro)) == ["keep.txt"]
    finally:
        if how == "immutable":
            subprocess.run(["chattr", "-i", str(ro)], capture_output=True)
        os.chmod(ro, 0o755)


def test_two_runs_into_one_directory(tmp_path):
    out = tmp_path / "o"
    first = _popen(["run", CASE2, "--out", out, "--quiet", "--no-record",
                    "--set", "duration=30"])
    lock = out / ".testbed.lock"
    t0 = time.monotonic()
    while not (lock.exists() and f"pid {first.pid}" in lock.read_text()):
        assert first.poll() is None and time.monotonic() - t0 < 60, "the first run never began"
        time.sleep(0.02)
    first.send_signal(signal.SIGSTOP)  # it holds the directory while the second starts
    try:
        second = _popen(["run", CASE2, "--out", out, "--quiet", "--no-record", "--force",
                         *SHORT])
        code, err, _ = _finish(second, 120)
    finally:
        first.send_signal(signal.SIGCONT)
    assert code == 2, err
    assert len(_lines(err)) == 1 and f"in use by another run (pid {first.pid}" in err, err
    code, err, _ = _finish(first, 300)
    assert code == 0, err
    assert check_run_dir(out)["steps"] == 3000  # the first run's, whole
    # once free, the directory takes the next run (--force: it holds one)
    third = _popen(["run", CASE2, "--out", out, "--quiet", "--no-record", "--force", *SHORT])
    code, err, _ = _finish(third, 120)
    assert code == 0, err
    assert check_run_dir(out)["steps"] == 100


# ----------------------------------------------------------------------------- signals
def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120) -> bool:
    t0 = time.monotonic()
    while not path.exists():
        if proc.poll() is not None or time.monotonic() - t0 > timeout:
            return False
        time.sleep(0.001)
    return True


# the command, with a line on stdout just before it begins (the interpreter's own start-up
# is not ours to handle: a signal then ends Python before any of our code runs)
READY = """
import sys
from testbed.cli import main
print("ready", flush=True)
sys.exit(main(sys.argv[1:]))
"""


def _signalled_run(out: Path, sig: int, at: float | str) -> tuple[int, str, float]:
    """A run signalled ``at`` seconds after its command began, or once its final writes
    began (``"final"``: the recording has its final name, the other outputs follow)."""
    proc = _popen(["run", CASE2, "--out", out, "--quiet", *SHORT], code=READY)
    assert proc.stdout.readline().strip() == "ready"
    t0 = time.monotonic()
    if at == "final":
        if _wait_for(out / "run.rrd", proc):
            proc.send_signal(sig)
    else:
        time.sleep(at)
        if proc.poll() is None:
            proc.send_signal(sig)
    code, err, _ = _finish(proc, 120)
    return code, err, time.monotonic() - t0


# many runs in one process, one after another (the libraries load once): each run is the
# command's main(), whose handlers come first; between runs the child notes a signal
SEQUENCE = """
import json, signal, sys
from testbed.cli import main
late = []
for sig in (signal.SIGINT, signal.SIGTERM):
    signal.signal(sig, lambda s, f: late.append(s))
for line in sys.stdin:
    print("begin", flush=True)
    code = main(["run", sys.argv[1], "--out", line.strip(), "--quiet", *sys.argv[2:]])
    print(json.dumps({"code": code, "late": late[:]}), flush=True)
    late.clear()
"""


def _check_signalled(out: Path, sig: int, at, code: int, err: str) -> bool:
    """The directory a signalled run left is consistent; True if the run was stopped."""
    what = f"{signal.Signals(sig).name} at {at}: exit {code}\n{err}"
    assert code in (0, 128 + sig), what
    assert "Traceback" not in err, what
    summary = check_run_dir(out)
    assert summary is not None, what
    if code == 128 + sig and "interrupted" in summary:
        assert summary["completed"] is False and summary["interrupted"] == sig, what
        return True
    return code == 128 + sig


def test_signals_at_random_moments_leave_consistent_directories(tmp_path):
    """20 moments, SIGINT or SIGTERM drawn by a seeded generator: 3 in fresh processes
    (the command's own start-up: its handlers, then the libraries' loading), 17 in runs
    one after another in one process, drawn over a run's length, 2 of them once the final
    writes began."""
    rng = np.random.default_rng(20261220)
    sigs = [int(s) for s in rng.choice([signal.SIGINT, signal.SIGTERM], size=20)]
    fresh = [(tmp_path / f"f{i}", sigs[i], at) for i, at in enumerate([0.02, 0.3, "final"])]
    stopped = 0
    with ThreadPoolExecutor(1) as pool:
        fresh_results = pool.map(lambda j: (j, _signalled_run(*j)), fresh)
        # the sequence, meanwhile: two runs unsignalled measure a run's length
        child = subprocess.Popen([sys.executable, "-c", SEQUENCE, str(CASE2), *SHORT],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                 preexec_fn=_child_setup())
        try:
            def one(out: Path, sig: int | None, at) -> tuple[dict, float]:
                child.stdin.write(f"{out}\n")
                child.stdin.flush()
                assert child.stdout.readline().strip() == "begin"
                t0 = time.monotonic()
                if sig is not None:
                    if at == "final":
                        deadline = t0 + 120
                        while not (out / "run.rrd").exists() and time.monotonic() < deadline:
                            time.sleep(0.001)
                    else:
                        time.sleep(at)
                    child.send_signal(sig)
                line = child.stdout.readline()
                assert line, child.stderr.read()
                return json.loads(line), time.monotonic() - t0

            for warm in ("a", "b"):  # the second, warm, run's length is a run's length
                first, length = one(tmp_path / f"s-whole-{warm}", None, None)
                assert first["code"] == 0
            moments = ["final", "final"] + [float(x) for x in rng.uniform(0, length, 15)]
            for i, at in enumerate(moments):
                out, sig = tmp_path / f"s{i}", sigs[3 + i]
                got, _ = one(out, sig, at)
                stopped += _check_signalled(out, sig, at, got["code"], "")
        finally:
            child.stdin.close()
            try:
                child.wait(timeout=120)
            finally:
                if child.poll() is None:
                    child.kill()
            err = child.stderr.read()
        assert child.returncode == 0 and "Traceback" not in err, err
        for (out, sig, at), (code, err, _) in fresh_results:
            stopped += _check_signalled(out, sig, at, code, err)
    assert stopped >= 8, f"only {stopped} of 20 moments landed inside a run"


def test_double_sigterm_during_the_final_writes_is_deferred(tmp_path):
    # deterministic: the child signals itself twice in the middle of writing series.npz
    code = """
import os, signal, sys
import testbed.io.rundir as o
write = o.atomic_write
def twice(path, fn):
    def cut(f):
        if path.name == "series.npz":
            f.write(b"x" * 1000)  # a part of the file is written, then the signals come
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)
            f.seek(0)
            f.truncate()
        fn(f)
    return write(path, cut)
o.atomic_write = twice
from testbed.cli import main
sys.exit(main(sys.argv[1:]))
"""
    out = tmp_path / "o"
    got, err, _ = _finish(_popen(["run", CASE2, "--out", out, "--quiet", *SHORT], code=code),
                          120)
    assert got == 143, err
    summary = check_run_dir(out)
    assert summary["completed"] is True and summary["steps"] == 100
    assert "Traceback" not in err
    # and by the clock: two SIGTERMs once the recording has its final name
    out = tmp_path / "p"
    proc = _popen(["run", CASE2, "--out", out, "--quiet", "--plots", *SHORT])
    assert _wait_for(out / "run.rrd", proc)
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    got, err, _ = _finish(proc, 120)
    assert got == 143 and "Traceback" not in err, err
    summary = check_run_dir(out)
    assert summary["steps"] == 100 and len(list((out / "figures").glob("*.png"))) == 5


def test_interrupt_before_step_0_records_step_0(tmp_path, capsys):
    """A signal that came before the run began (during loading): the run records step 0,
    then stops; frames = steps + 1 = 1."""
    from testbed.cli import main, run as cli_run

    real = cli_run.load

    def load(args, path):
        os.kill(os.getpid(), signal.SIGTERM)  # our handler is already installed
        return real(args, path)

    out = tmp_path / "o"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cli_run, "load", load)
        code = main(["run", str(CASE2), "--out", str(out), "--quiet", *SHORT])
    err = capsys.readouterr().err
    assert code == 143, err
    summary = check_run_dir(out)
    assert summary["steps"] == 0 and summary["interrupted"] == signal.SIGTERM
    assert read_recording(out / "run.rrd")["world/uavs"] == 1
    assert json.loads((out / "summary.json").read_text())["completed"] is False
