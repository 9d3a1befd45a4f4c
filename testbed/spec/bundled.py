"""The bundled scenarios: the repository's top-level ``scenarios/*.toml``, installed as the
package data ``testbed.scenarios`` (``setup.py`` maps the folder there; its
``__init__.py`` makes it a regular package, which editable installs need), so they are found
by name from any working directory, with an editable or a regular install.

Python use::

    from testbed.spec.bundled import bundled_scenarios, resolve_scenario
    [p.stem for p in bundled_scenarios()]     # ['case1', 'case1_energy', 'case2', ...]
    resolve_scenario("case2")                 # .../testbed/scenarios/case2.toml
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

__all__ = ["bundled_scenarios", "is_scenario_name", "resolve_scenario"]

PACKAGE = "testbed.scenarios"


def bundled_scenarios() -> list[Path]:
    """Every bundled scenario file, sorted by name."""
    try:
        root = resources.files(PACKAGE)
    except ModuleNotFoundError:  # not installed (the package imported from a bare checkout)
        return []
    return sorted((Path(str(p)) for p in root.iterdir() if p.name.endswith(".toml")),
                  key=lambda p: p.stem)


def is_scenario_name(arg: str | os.PathLike) -> bool:
    """True for text that can only mean a bundled name: no ``.toml``, no directory part."""
    text = os.fspath(arg)
    return bool(text) and not text.endswith(".toml") and os.sep not in text \
        and (os.altsep is None or os.altsep not in text)


def resolve_scenario(arg: str | os.PathLike) -> Path:
    """A path as given, or the bundled file of a name (``case2`` -> .../case2.toml).

    An existing file of that name in the working directory wins; a name that is neither
    is returned as a path (loading it then reports 'no such file' and the known names)."""
    p = Path(arg)
    if p.exists() or not is_scenario_name(arg):
        return p
    for f in bundled_scenarios():
        if f.stem == p.name:
            return f
    return p
