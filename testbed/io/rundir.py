"""A run directory: prepared, locked, written atomically, read back with bounds.

Writing. Every file is written to a temporary name in the same directory, flushed,
``fsync``-ed and renamed over its final name (then the directory is ``fsync``-ed), so at
any instant a name holds either the previous complete file or the new complete one, never
a part. ``summary.json`` is written last: a directory with a summary holds the run the
summary describes. When any output cannot be written (disk full, a file-size limit,
permissions) the summary says ``"completed": false`` and ``failure`` names the file and
the error, and :class:`OutputError` is raised (the command line exits 1 with one line).
The recording is written by Rerun to ``run.rrd.part`` and renamed to ``run.rrd`` once
it is closed and read back whole (:func:`finish_recording`).

The directory is locked while a run uses it (``.testbed.lock``, an exclusive
``flock``): a second run into it is refused, naming the holder. Every output of every
command (a run's files, ``--json``, a study's files, figures, reports) is written by
:func:`atomic_write` (appended by :func:`open_append`), which refuses a name that is a
symbolic link, a FIFO, a device node or a socket (a planted link would be written
through; a rename over ``/dev/null`` would replace the device with a file);
:func:`check_target` and :func:`check_names` make the same checks before any work.

Replacing a run. A directory that holds a run of the same scenario and nothing else
(:func:`holds_run_of`) can be replaced (``RunDir(..., replace=NAME)``): the new run is
written to ``.NAME.next`` beside it and :meth:`RunDir.commit` swaps the two directories in
one ``renameat2(RENAME_EXCHANGE)`` (two renames where the kernel lacks it), then removes
the old run. Until then the old run is intact; a new run that is not committed (stopped,
failed to write, killed) leaves it as it was.

Reading. :func:`read_json` and :func:`read_series` read what a run directory holds
with every size taken from a header checked first (a crafted ``.npz`` header or a zip
bomb is refused before anything is allocated); :class:`RunDirError` names the file.

Recorder start and close run under a watchdog (:class:`GuardedRecorder`): Rerun's file
sink can block for ever when the file cannot be written (a tiny file-size limit); after
``timeout`` seconds the recorder is abandoned, the run goes on without it and fails.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import json
import math
import os
import shutil
import stat
import threading
import time
import warnings
import zipfile
from pathlib import Path

import numpy as np

from ..core.recorder import Recorder, as_recorder

__all__ = ["OUTPUT_FILES", "LOCK_NAME", "OutputError", "RunDirError", "RecorderHung",
           "atomic_write", "open_append", "check_target", "check_names", "refuse_odd",
           "odd_kind", "write_outputs", "RunDir", "holds_run_of", "GuardedRecorder", "within",
           "finish_recording", "read_json", "read_series", "regular"]

OUTPUT_FILES = ("summary.json", "scenario.json", "contacts.json", "series.npz", "run.rrd")
RECORDING_PART = "run.rrd.part"  # the recording while Rerun writes it
LOCK_NAME = ".testbed.lock"
RUN_NAMES = (*OUTPUT_FILES, "figures", LOCK_NAME)  # what a finished run's directory holds
RECORDER_TIMEOUT = 20.0  # [s] for the recorder's start and close (--recorder-timeout)
MAX_JSON_BYTES = 64 << 20  # a run directory's JSON file, read back
MAX_READ_BYTES = 2 << 30  # series.npz's arrays, uncompressed, read back (--max-read-bytes)


class OutputError(Exception):
    """An output that could not be written or a run directory that cannot be used; the
    message is one line naming the path."""


class RunDirError(Exception):
    """A damaged or crafted run directory (one line naming the file)."""


class RecorderHung(Exception):
    """The recorder did not start or close within its watchdog's timeout."""


def _why(err: OSError) -> str:
    return err.strerror or str(err)


# ----------------------------------------------------------------------------- writing
def odd_kind(path: Path) -> str | None:
    """What ``path`` is when it is there and not a regular file ("a symbolic link", "a
    FIFO", "a device", "a socket", "a directory"); None when it is absent or regular.
    The name itself is looked at (``lstat``): a link is not followed."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return None
    except OSError as err:
        return f"unusable ({_why(err)})"
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "a directory" if stat.S_ISDIR(mode) else "not a regular file"


def refuse_odd(path: Path, where: str, name: str | None = None) -> None:
    """OutputError ``where: [name ]is KIND: refused (remove it)`` unless ``path`` is absent
    or a regular file: a write never replaces or follows a link, a FIFO, a device node."""
    kind = odd_kind(path)
    if kind is not None:
        what = f"{name} is" if name else "is"
        fix = "name a file" if kind == "a directory" else "remove it"
        raise OutputError(f"{where}: {what} {kind}: refused ({fix})")


def check_target(path: Path, flag: str) -> None:
    """A file a command will write (``flag path``), checked before any work: absent or a
    regular file, its folder there and writable. OutputError, one line naming both."""
    path = Path(path)
    where = f"{flag} {path}"
    refuse_odd(path, where)
    parent = path.parent
    if not parent.is_dir():
        raise OutputError(f"{where}: its directory {parent} does not exist")
    probe_writable(parent, where)


def check_names(directory: Path, files=(), dirs=(), where: str = "") -> None:
    """A directory a command will write into: each of ``files`` absent or a regular file,
    each of ``dirs`` absent or a directory (not a link to one). OutputError naming it."""
    directory = Path(directory)
    where = where or str(directory)
    for name in files:
        refuse_odd(directory / name, where, name)
    for name in dirs:
        kind = odd_kind(directory / name)
        if kind is not None and kind != "a directory":
            raise OutputError(f"{where}: {name} is {kind}: refused (remove it)")


def atomic_write(path: Path, write, where: str | None = None) -> None:
    """The one writer of every output file: ``write(f)`` into a temporary file beside
    ``path``, then fsync and rename it over ``path``. ``path`` must be absent or a regular
    file (:func:`refuse_odd`: a link, FIFO or device node is neither followed nor replaced).
    Raises OutputError (``where``, default the path; the temporary file removed) when any
    of it fails. ``write`` may also be bytes."""
    path = Path(path)
    where = where or str(path)
    refuse_odd(path, where)
    if isinstance(write, (bytes, bytearray)):
        write = _writes(bytes(write))
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o644)
        try:
            with os.fdopen(fd, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"{where}: could not write: {_why(err)}") from None


def _writes(data: bytes):
    def write(f):
        f.write(data)
    return write


def open_append(path: Path, where: str | None = None):
    """``path`` opened to append (binary), created if absent; OutputError unless it is a
    regular file (opened without following a link and without blocking on a FIFO, then
    checked: a device or FIFO is closed unwritten)."""
    where = where or str(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW
                     | os.O_NONBLOCK, 0o644)
    except OSError as err:
        if err.errno in (errno.ELOOP, errno.ENXIO, errno.EISDIR):
            refuse_odd(Path(path), where)
        raise OutputError(f"{where}: could not write: {_why(err)}") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        refuse_odd(Path(path), where)
        raise OutputError(f"{where}: not a regular file: refused")
    os.set_blocking(fd, True)
    return os.fdopen(fd, "ab")


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _json_bytes(obj, indent: int) -> bytes:
    return (json.dumps(obj, indent=indent) + "\n").encode()


def write_outputs(result, out_dir: str | os.PathLike) -> Path:
    """Write scenario.json (the scenario as run, file format), contacts.json (the ledger),
    series.npz when kept (``positions``, ``velocities`` (K+1, N, 2) and ``series_<name>``
    (K+1,) per metric) and, last, summary.json into out_dir, each atomically.

    When one cannot be written the others are still tried, the summary (``result.summary``
    itself) gets ``"completed": false`` and ``failure``, and OutputError is raised."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"{out}: cannot create the output directory: {_why(err)}") from None
    errors: list[str] = []
    arrays = {f"series_{k}": v for k, v in result.series.items()}
    if result.positions is not None:
        arrays["positions"] = result.positions
        arrays["velocities"] = result.velocities
    parts = [
        ("scenario.json", lambda f: f.write(_json_bytes(result.scenario.to_dict(), 1))),
        ("contacts.json", lambda f: f.write(_json_bytes([e.to_dict() for e in result.ledger],
                                                        1))),
    ]
    if arrays:
        parts.append(("series.npz", lambda f: np.savez_compressed(f, **arrays)))
    for name, write in parts:
        try:
            atomic_write(out / name, write)
        except OutputError as err:
            errors.append(str(err))
    return _write_summary(result.summary, out, errors)


def _write_summary(summary: dict, out: Path, errors: list[str]) -> Path:
    if errors:
        mark_failed(summary, "; ".join(errors))
    try:
        atomic_write(out / "summary.json", lambda f: f.write(_json_bytes(_jsonable(summary), 2)))
    except OutputError as err:
        errors.append(str(err))
    if errors:
        raise OutputError(errors[0] if len(errors) == 1 else
                          f"{errors[0]} (and {len(errors) - 1} more)")
    return out


def mark_failed(summary: dict, why: str) -> None:
    """The summary of a run whose outputs are not all there: completed false (and so no
    success), failure."""
    summary["completed"] = False
    if "success" in summary:
        summary["success"] = False
    before = summary.get("failure")
    summary["failure"] = why if not before or why in before else f"{before}; {why}"


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return x.item()
    return x


# ----------------------------------------------------------------------------- the directory
def probe_writable(directory: Path, where: str) -> None:
    """OutputError ``where: cannot be written: why`` unless a file can be created in
    ``directory`` (permission bits alone do not tell: root ignores them, a read-only
    mount or an immutable directory does not)."""
    probe = Path(directory) / f".testbed.probe{os.getpid()}"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW))
        probe.unlink()
    except OSError as err:
        raise OutputError(f"{where}: cannot be written: {_why(err)}") from None


def holds_run_of(out: Path, name: str) -> bool:
    """Whether directory ``out`` holds a run of scenario ``name`` and nothing else: a
    readable ``summary.json`` whose ``scenario`` is ``name``, no ``run.rrd.part`` (a run
    cut short) and no name outside :data:`RUN_NAMES` (a file of the user's)."""
    try:
        names = os.listdir(out)
    except OSError:
        return False
    if "summary.json" not in names or any(n not in RUN_NAMES for n in names):
        return False
    if any((Path(out) / n).is_symlink() for n in names):
        return False
    try:
        summary = read_json(Path(out) / "summary.json")
    except RunDirError:
        return False
    return isinstance(summary, dict) and summary.get("scenario") == name


class RunDir:
    """An output directory, created, checked and locked for one run (``release()`` or a
    ``with`` block frees it; the process's end does too). ``path`` is where the run writes.

    Refused with OutputError: a path that exists and is not a directory, one that cannot be
    created or written (under a file, read-only, immutable, no permission), an output name
    that is a symbolic link, a directory in use by another run (the lock's holder is
    named), one that holds a run already unless ``force`` (its outputs are removed) or,
    with ``replace`` a scenario name, it holds a run of that scenario and nothing else
    (:func:`holds_run_of`): then ``path`` is the staging directory ``.NAME.next`` beside
    it (locked too), :meth:`commit` swaps it in and ``release()`` without a commit
    removes it, the old run untouched."""

    def __init__(self, out: str | os.PathLike, force: bool = False,
                 flag: str = "--out", replace: str | None = None) -> None:
        self.path = self.final = out = Path(out)
        self.staging: Path | None = None
        self._fds: list[int] = []
        where = f"{flag} {out}"
        try:
            odd = out.exists() and not out.is_dir()
        except OSError as err:  # a name too long, a loop of links
            raise OutputError(f"{where}: cannot be used: {_why(err)}") from None
        if odd:
            raise OutputError(f"{where}: exists and is not a directory")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise OutputError(f"{where}: exists and is not a directory") from None
        except NotADirectoryError:
            raise OutputError(f"{where}: cannot be created: a part of the path is a file, "
                              "not a directory") from None
        except OSError as err:
            raise OutputError(f"{where}: cannot be created: {_why(err)}") from None
        self._lock(out, where)
        try:
            if replace is not None and not force and holds_run_of(out, replace):
                self._stage(where)
            else:
                self._check(where, force, replace)
        except BaseException:
            self.release()
            raise

    def _lock(self, directory: Path, where: str) -> None:
        lock = directory / LOCK_NAME
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as err:
            if err.errno == errno.ELOOP:
                raise OutputError(f"{where}: {LOCK_NAME} is a symbolic link: refused") from None
            raise OutputError(f"{where}: cannot be written: {_why(err)}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "unknown"
            os.close(fd)
            raise OutputError(f"{where}: in use by another run ({holder}); wait for it or "
                              "choose another --out") from None
        except OSError as err:
            os.close(fd)
            raise OutputError(f"{where}: cannot be locked: {_why(err)}") from None
        self._fds.append(fd)
        stamp = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()} since {stamp}\n".encode(), 0)
        except OSError as err:
            raise OutputError(f"{where}: cannot be written: {_why(err)}") from None

    def _stage(self, where: str) -> None:
        """``path`` := a fresh, locked ``.NAME.next`` beside the run (one left by a run
        that was killed is removed first: the run's own lock is held, so it is no one's)."""
        staging = self.final.parent / f".{self.final.name}.next"
        try:
            if staging.is_symlink() or staging.is_file():
                staging.unlink()
            elif staging.exists():
                shutil.rmtree(staging)
            staging.mkdir()
        except OSError as err:
            raise OutputError(f"{where}: cannot prepare {staging}: {_why(err)}") from None
        self.staging = self.path = staging
        self._lock(staging, where)
        probe_writable(staging, where)

    def _check(self, where: str, force: bool, replace: str | None = None) -> None:
        out = self.path
        check_names(out, (*OUTPUT_FILES, RECORDING_PART), ("figures",), where)
        probe_writable(out, where)
        held = [f for f in ("summary.json", "run.rrd") if (out / f).exists()]
        if held and not force:
            what = "" if replace is None else (f", not a run of {replace} alone (another "
                                               "scenario's, cut short, or other files)")
            raise OutputError(f"{where}: already holds a run ({' / '.join(held)}){what}; use "
                              "--force to overwrite or choose another --out")
        if force:  # the summary first: the directory no longer claims a run
            for f in (*OUTPUT_FILES, RECORDING_PART):
                try:
                    (out / f).unlink(missing_ok=True)
                except IsADirectoryError:
                    raise OutputError(f"{where}: {f} is a directory: refused") from None
                except OSError as err:
                    raise OutputError(f"{where}: cannot remove {f}: {_why(err)}") from None

    def commit(self) -> None:
        """The staged run swapped in for the old one (nothing to do without staging), the
        old one removed. OutputError naming the directory when the swap fails (the old
        run is then still in place)."""
        if self.staging is None:
            return
        staging, final = self.staging, self.final
        try:
            _exchange(staging, final)
        except OSError as err:
            raise OutputError(f"{final}: the new run could not replace the old one: "
                              f"{_why(err)} (the old run is kept)") from None
        self.staging, self.path = None, final
        _fsync_dir(final.parent)
        shutil.rmtree(staging, ignore_errors=True)  # the old run, now under the staging name

    def release(self) -> None:
        while self._fds:
            fd = self._fds.pop()
            try:
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)
        if self.staging is not None:  # not committed: the new run is dropped, the old kept
            shutil.rmtree(self.staging, ignore_errors=True)
            self.staging = None

    def __enter__(self) -> RunDir:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


_RENAME_EXCHANGE = 2  # renameat2(2)'s flag: swap the two names atomically
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> None:
    """Swap directories ``a`` and ``b``: one ``renameat2(RENAME_EXCHANGE)`` (Linux >= 3.15,
    glibc >= 2.28); elsewhere ``b`` is renamed aside, ``a`` onto ``b``, the aside onto ``a``
    (a crash between them leaves ``b`` missing for an instant, the old run under ``a``)."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        renameat2 = None
    if renameat2 is not None:
        if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b),
                     _RENAME_EXCHANGE) == 0:
            return
        code = ctypes.get_errno()
        if code not in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
            raise OSError(code, os.strerror(code), str(b))
    aside = a.with_name(a.name + ".old")
    os.rename(b, aside)
    try:
        os.rename(a, b)
    except OSError:
        os.rename(aside, b)
        raise
    os.rename(aside, a)


# ----------------------------------------------------------------------------- the recorder
def within(seconds: float, fn, what: str):
    """``fn()`` in a helper thread, waited for ``seconds`` at most: its value, or its
    exception; RecorderHung when it has not returned by then (it is left behind: a daemon
    thread)."""
    box: dict = {}

    def call():
        try:
            box["value"] = fn()
        except BaseException as err:  # handed to the caller
            box["error"] = err

    t = threading.Thread(target=call, name=f"testbed-{what}", daemon=True)
    t.start()
    deadline = time.monotonic() + seconds
    while t.is_alive() and time.monotonic() < deadline:
        t.join(min(0.05, max(0.0, deadline - time.monotonic())))
    if t.is_alive():
        raise RecorderHung(f"the recorder's {what} did not return within {seconds:g} s")
    if "error" in box:
        raise box["error"]
    return box.get("value")


class GuardedRecorder(Recorder):
    """A recorder (``recorder``, a :class:`testbed.core.recorder.Recorder` or None) whose
    ``begin`` and ``close`` run under :func:`within`; a hang or an error there abandons
    the recorder: the run goes on without it. Logging calls go to the recorder as they are
    (they only buffer and send in this thread).

    Always has: ``path``, the recorder's file (None without one); ``problem``, None or the
    line saying why the recorder was abandoned; ``hung``, whether it was abandoned in a
    call that did not return (its threads may block the interpreter's exit).
    """

    def __init__(self, recorder: Recorder | None, timeout: float = RECORDER_TIMEOUT) -> None:
        self.inner, self.timeout = as_recorder(recorder), timeout
        self.problem: str | None = None
        self.hung = False
        self.path = None if self.inner is None else self.inner.path
        self.takes_columns = self.inner is None or self.inner.takes_columns

    def _guard(self, what: str, fn) -> None:
        if self.inner is None:
            return
        try:
            within(self.timeout, fn, what)
        except RecorderHung as err:
            self.problem, self.hung, self.inner = str(err), True, None
        except (OSError, RuntimeError, ValueError) as err:
            self.problem, self.inner = f"the recorder's {what} failed: {err}", None

    def begin(self, scenario) -> None:
        self._guard("start", lambda: self.inner.begin(scenario))

    def close(self) -> None:
        self._guard("close", self.inner.close if self.inner is not None else None)

    def log_step(self, frame) -> None:
        if self.inner is not None:
            self.inner.log_step(frame)

    def log_steps(self, steps) -> None:
        if self.inner is not None:
            self.inner.log_steps(steps)

    def log_warning(self, text, k=None, t=None) -> None:
        if self.inner is not None:
            self.inner.log_warning(text, k, t)

    # the recording of events and of the verdict (testbed.loop.events, testbed.core.verdict)
    def log_event(self, k, t, text) -> None:
        if self.inner is not None:
            self.inner.log_event(k, t, text)

    def set_active(self, active, k, t) -> None:
        if self.inner is not None:
            self.inner.set_active(active, k, t)

    def log_obstacles(self, k, t, centres, radii) -> None:
        if self.inner is not None:
            self.inner.log_obstacles(k, t, centres, radii)

    def log_scalar(self, name, k, t, value) -> None:
        if self.inner is not None:
            self.inner.log_scalar(name, k, t, value)

    def log_series(self, name, k, t, values) -> None:
        if self.inner is not None:
            self.inner.log_series(name, k, t, values)

    def log_links(self, k, t, positions, stale) -> None:
        if self.inner is not None:
            self.inner.log_links(k, t, positions, stale)

    def flush(self) -> None:
        if self.inner is not None:
            self.inner.flush()


def _recorded_steps(part: Path, steps: int) -> str | None:
    """None when the recording ``part`` holds every step 0..steps of ``world/uavs``, else
    what it holds."""
    from .record import read_steps  # the rerun owner reads it

    if not part.is_file():
        return "not written"
    try:
        with warnings.catch_warnings():  # a cut file: "no footer" (we say what it is)
            warnings.simplefilter("ignore")
            k = read_steps(part)
    except Exception as err:  # a cut or unreadable file: rerun's reader raises anything
        return f"unreadable ({str(err).splitlines()[0][:120]})"
    if len(k) == steps + 1 and k[0] == 0 and k[-1] == steps:
        return None
    if len(k) == 0:
        return f"holds no step of 0..{steps}"
    return (f"holds {len(k)} of the steps 0..{steps} (from {int(k[0])} to {int(k[-1])}): "
            "the file ends early")


def finish_recording(part: Path, final: Path, steps: int, problem: str | None) -> str | None:
    """After the recorder's close: the recording ``part`` read back; when it holds every
    step 0..``steps`` (the distinct values of its ``step`` timeline, one frame per step
    whatever events added) it is renamed to ``final`` and None returned, else it keeps its
    ``.part`` name (the evidence is never deleted) and what was found is returned."""
    if problem is None:
        problem = _recorded_steps(part, steps)
    if problem is None:
        try:
            os.replace(part, final)
            _fsync_dir(final.parent)
            return None
        except OSError as err:
            problem = f"could not be renamed: {_why(err)}"
    kept = f"; kept as {part.name}" if part.is_file() else ""
    return f"{final}: recording {problem}{kept}"


# ----------------------------------------------------------------------------- reading
def regular(path: Path) -> os.stat_result:
    """``path``'s stat when it is a regular file; RunDirError naming it otherwise (absent,
    unreadable, a directory, a FIFO that would block a read, a device)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise RunDirError(f"{path}: not found") from None
    except OSError as err:
        raise RunDirError(f"{path}: cannot be read: {_why(err)}") from None
    if not stat.S_ISREG(st.st_mode):
        raise RunDirError(f"{path}: not a regular file")
    return st


def read_json(path: Path, max_bytes: int = MAX_JSON_BYTES):
    """The JSON value in ``path`` (at most ``max_bytes``); RunDirError naming the file."""
    st = regular(path)
    if st.st_size > max_bytes:
        raise RunDirError(f"{path}: {st.st_size} bytes exceed the limit of {max_bytes} bytes")
    try:
        with open(path, "rb") as f:
            raw = f.read(max_bytes + 1)
        return json.loads(raw.decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as err:
        msg = str(err).splitlines()[0][:160] if str(err) else type(err).__name__
        raise RunDirError(f"{path}: not valid JSON: {msg}") from None


_NUMERIC = "biuf"  # bool, signed, unsigned, float dtypes


def read_series(path: Path, max_bytes: int = MAX_READ_BYTES) -> dict[str, np.ndarray]:
    """The arrays of a run's ``series.npz``, each checked before it is read: a member's
    declared size, its ``.npy`` header (shape, dtype: numeric only, no pickles) against
    that size, the total against ``max_bytes``. RunDirError naming the file and array."""
    regular(path)
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError) as err:
        raise RunDirError(f"{path}: not a readable .npz (zip) file: {err}") from None
    with zf:
        infos = zf.infolist()
        if len(infos) > 10_000:
            raise RunDirError(f"{path}: {len(infos)} members: not a run's series.npz")
        total = sum(i.file_size for i in infos)
        if total > max_bytes:
            raise RunDirError(f"{path}: its arrays would take {total} bytes, over the limit of "
                              f"{max_bytes} bytes (raise it with --max-read-bytes N)")
        out = {}
        for info in infos:
            name = info.filename.removesuffix(".npy")
            where = f"{path}: array {name!r}"
            try:
                with zf.open(info) as f:
                    fmt = np.lib.format
                    version = fmt.read_magic(f)
                    header = {(1, 0): fmt.read_array_header_1_0,
                              (2, 0): fmt.read_array_header_2_0}.get(version)
                    if header is None:
                        raise ValueError(f"unsupported .npy version {version}")
                    shape, fortran, dtype = header(f, max_header_size=10_000)
                    if dtype.kind not in _NUMERIC or dtype.hasobject:
                        raise ValueError(f"dtype {dtype} is not numeric")
                    nbytes = math.prod(shape) * dtype.itemsize
                    if nbytes + f.tell() != info.file_size:
                        raise ValueError(f"its header claims {nbytes} bytes of data, the "
                                         f"member holds {info.file_size - f.tell()}")
                    data = f.read(nbytes)
                if len(data) != nbytes:
                    raise ValueError("cut short")
                a = np.frombuffer(data, dtype=dtype)
                out[name] = a.reshape(shape, order="F" if fortran else "C")
            except (ValueError, OSError, EOFError, zipfile.BadZipFile, SyntaxError,
                    OverflowError, TypeError, MemoryError) as err:
                msg = str(err).splitlines()[0][:160] if str(err) else type(err).__name__
                raise RunDirError(f"{where}: damaged: {msg}") from None
    return out
