"""The command line: ``testbed COMMAND ...``."""

from .app import main

__all__ = ["main"]
