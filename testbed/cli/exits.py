"""Exit codes and the error of bad command-line input."""

from __future__ import annotations

import os
import sys

EXIT_OK, EXIT_FAILED, EXIT_INVALID = 0, 1, 2


class UsageError(Exception):
    """Bad command-line input (exit 2)."""


def exit_now(code: int, hard: bool) -> int:
    """code; with ``hard`` (a recorder left hanging in a native call, whose threads would
    block the interpreter's exit) the process ends here, its outputs written."""
    if hard:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code
