"""A time limit on user code: a plug-in's factory, controller, filter and ``summary()``.

The design: the call runs in the calling thread, the main one, under a POSIX interval
timer (``signal.setitimer(ITIMER_REAL, limit)``). At the limit the kernel sends SIGALRM,
whose handler raises :class:`UserCodeTimeout` in that thread, inside the user's call. A
stop signal (SIGINT / SIGTERM) whose handler calls :func:`interrupt` while a user call
runs raises :class:`UserCodeStopped` there the same way. Both derive from BaseException,
so a user's ``except Exception`` does not swallow them.

What this interrupts: ``time.sleep``, blocking reads and waits that return to the
interpreter on a signal, and pure-Python loops (a signal handler runs between two
bytecodes). What it cannot interrupt: a C extension that holds the GIL and does not
return to the interpreter (a numpy call on a huge array, a compiled loop): the exception
lands when that call returns, which may be never. Python cannot kill a thread; a call in
a thread other than the main one (where signal handlers cannot be installed) runs with no
limit. ``os._exit`` inside user code ends the process and cannot be caught: a sweep runs
each run in a process of its own (:mod:`testbed.experiments.executors`) and reports it.

The bundled controllers and filters are trusted: the loop calls them directly, without a
timer.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import traceback

__all__ = ["BUILD_TIMEOUT", "STEP_TIMEOUT", "Held", "UserCodeError", "UserCodeStopped",
           "UserCodeTimeout", "build", "call", "describe", "inside", "interrupt", "where"]

STEP_TIMEOUT = 10.0  # [s] a controller's or filter's call, a summary() (--step-timeout)
BUILD_TIMEOUT = 60.0  # [s] a factory's call (--build-timeout)

_log = logging.getLogger("testbed")
_depth = [0]  # user calls running now (in the main thread)


class UserCodeTimeout(BaseException):
    """A user call that did not return within its limit [s]."""

    def __init__(self, limit: float):
        super().__init__(f"did not return within {limit:g} s")
        self.limit = limit


class UserCodeStopped(BaseException):
    """A stop signal that came while a user call ran."""

    def __init__(self, signum: int):
        super().__init__(f"interrupted by signal {signum}")
        self.signum = signum


class UserCodeError(Exception):
    """A factory that raised (or exited, or did not return in time): ``message`` is the
    one line naming the factory, where it raised and the error."""


def inside() -> bool:
    """True while a user call runs under :func:`call`."""
    return _depth[0] > 0


def interrupt(signum: int) -> None:
    """For a stop signal's handler: raise :class:`UserCodeStopped` when a user call runs
    (it would otherwise block the stop for as long as it blocks); else nothing."""
    if _depth[0] > 0:
        raise UserCodeStopped(int(signum))


def _alarm(signum, frame) -> None:
    if _depth[0] > 0:
        raise UserCodeTimeout(_limit[0])


_limit = [0.0]
_held = [False]  # SIGALRM's handler is in place (`Held`)


def call(limit: float | None, fn, *args):
    """``fn(*args)`` with a time limit [s] (None or 0: none; and none outside the main
    thread). Raises :class:`UserCodeTimeout` at the limit; what ``fn`` raises goes through."""
    timed = bool(limit) and threading.current_thread() is threading.main_thread()
    own = timed and not _held[0]  # under `Held`, the handler is in place
    if own:
        old = signal.signal(signal.SIGALRM, _alarm)
    if timed:
        _limit[0] = limit
        signal.setitimer(signal.ITIMER_REAL, limit)
    _depth[0] += 1
    try:
        return fn(*args)
    finally:
        _depth[0] -= 1
        if timed:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
        if own:
            signal.signal(signal.SIGALRM, old)


class Held:
    """SIGALRM's handler installed for the span of a ``with`` (in the main thread), so that
    each :func:`call` inside only sets and clears the timer (two ``setitimer`` calls, a
    few microseconds) rather than also installing and restoring the handler."""

    def __enter__(self) -> "Held":
        self.installed = threading.current_thread() is threading.main_thread() and not _held[0]
        if self.installed:
            self.old = signal.signal(signal.SIGALRM, _alarm)
            _held[0] = True
        return self

    def __exit__(self, *exc) -> None:
        if self.installed:
            _held[0] = False
            signal.signal(signal.SIGALRM, self.old)


def where(exc: BaseException) -> str:
    """`` at FILE:LINE in FUNCTION``: the innermost frame of ``exc``'s traceback, the line
    of the user's code that raised ('' without a traceback)."""
    frames = traceback.extract_tb(exc.__traceback__)
    if not frames:
        return ""
    f = frames[-1]
    return f" at {os.path.basename(f.filename)}:{f.lineno} in {f.name}"


def describe(exc: BaseException, flag: str = "--step-timeout") -> str:
    """What a user call did instead of returning, in words: ``raised ValueError: msg at
    FILE:LINE in FUNCTION``, ``called sys.exit(3)``, ``did not return within 10 s
    (--step-timeout)`` (``flag``: the option that sets the limit)."""
    if isinstance(exc, UserCodeTimeout):
        return f"{exc} ({flag})"
    if isinstance(exc, SystemExit):
        return f"called sys.exit({exc.code!r}){where(exc)}"
    return f"raised {type(exc).__name__}: {exc}{where(exc)}"


def build(limit: float | None, field: str, name: str, fn, *args):
    """``fn(*args)``, a factory's call (:func:`call` with ``limit``): a factory that raises,
    exits or does not return in time is a :class:`UserCodeError` naming ``field`` and the
    factory ``name``; a :class:`ChoiceError` (a name or params refused) goes through."""
    from ..control.base import ChoiceError

    try:
        return call(limit, fn, *args)
    except ChoiceError:
        raise
    except (Exception, SystemExit, UserCodeTimeout) as exc:  # noqa: BLE001 - user code
        _log.debug("the factory %r:", name, exc_info=exc)  # --debug shows the traceback
        raise UserCodeError(f"{field}: the factory {name!r} "
                            f"{describe(exc, '--build-timeout')}") from None
