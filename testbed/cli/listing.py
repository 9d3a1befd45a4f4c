"""``testbed list``: the bundled scenarios, one line each (name, description)."""

from __future__ import annotations

from ..spec.bundled import bundled_scenarios
from .exits import EXIT_OK


def add_parser(sub, fmt) -> None:
    p = sub.add_parser("list", help="print the bundled scenarios",
                       description="The bundled scenarios: names to give run, validate, "
                       "repeat.", formatter_class=fmt)
    p.set_defaults(func=cmd_list)


def cmd_list(args) -> int:
    import tomllib

    for p in bundled_scenarios():
        try:
            desc = tomllib.loads(p.read_text()).get("description", "")
        except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
            desc = "(unreadable)"
        print(f"{p.stem:<20} {desc}")
    return EXIT_OK
