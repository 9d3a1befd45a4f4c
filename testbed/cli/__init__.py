"""The command line: ``testbed COMMAND ...``. One module per command (``run``, ``validate``,
``repeat``, ``sweep``, ``falsify``, ``report``, ``compare``, ``plot``, ``bench``,
``listing`` for ``list``), each with its ``add_parser`` and its ``cmd_*``; ``app``
assembles the parser and holds ``main``. What they compute lives below them
(``testbed.loop.expectations``, ``testbed.io.tables``); these modules read argv and print."""

from .app import main

__all__ = ["main"]
