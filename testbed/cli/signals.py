"""SIGINT / SIGTERM while a command runs: recorded, never raised (except inside a plug-in's
call, which may block: there it raises, :func:`testbed.loop.watchdog.interrupt`)."""

from __future__ import annotations

import signal

from ..loop import watchdog

SIGNALS = (signal.SIGINT, signal.SIGTERM)


def install(handler) -> dict:
    """``handler`` for SIGINT / SIGTERM; returns the old handlers (for :func:`restore`)."""
    return {sig: signal.signal(sig, handler) for sig in SIGNALS}


def restore(old: dict) -> None:
    for sig, handler in old.items():
        signal.signal(sig, handler)


class Signals:
    """SIGINT / SIGTERM recorded, never raised: the run stops at its next step boundary
    (after step 0 at the earliest) and writes its outputs; a second signal meanwhile is
    only counted, so the final writes are never cut. ``signum``: the first one. Inside a
    plug-in's call (which may block for ever) a signal raises
    :class:`testbed.loop.watchdog.UserCodeStopped` there: the run stops at that step."""

    def __init__(self):
        self.signum, self.count, self.old = 0, 0, {}

    def __call__(self, signum, frame=None) -> None:
        self.signum = self.signum or int(signum)
        self.count += 1
        watchdog.interrupt(signum)  # a plug-in's call that blocks is stopped in it

    def install(self) -> "Signals":
        self.old = install(self)
        return self

    def restore(self) -> None:
        restore(self.old)
        self.old = {}
