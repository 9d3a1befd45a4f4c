"""SIGINT / SIGTERM while a command runs: recorded, never raised."""

from __future__ import annotations

import signal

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
    only counted, so the final writes are never cut. ``signum``: the first one."""

    def __init__(self):
        self.signum, self.count, self.old = 0, 0, {}

    def __call__(self, signum, frame=None) -> None:
        self.signum = self.signum or int(signum)
        self.count += 1

    def install(self) -> "Signals":
        self.old = install(self)
        return self

    def restore(self) -> None:
        restore(self.old)
        self.old = {}
