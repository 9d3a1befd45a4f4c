"""The README is a working document: its links stay inside the project, every command it
shows parses, every scenario it names validates, and its examples run."""

import re
import shlex
import sys
import tomllib
from pathlib import Path

import pytest

from testbed import load_scenario
from testbed.cli.app import build_parser
from testbed.loop.expectations import parse_expect, summary_keys

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
DOCS = sorted((ROOT / "docs").glob("*.md"))


def code_blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", text, flags=re.DOTALL)


def inline_code(text: str) -> list[str]:
    return re.findall(r"`([^`\n]+)`", re.sub(r"```.*?```", "", text, flags=re.DOTALL))


def commands() -> list[str]:
    """Every `testbed ...` command line the README and docs/reproduction.md (the README's
    tables, moved) show (blocks and inline code)."""
    lines = []
    for text in (README, (ROOT / "docs" / "reproduction.md").read_text()):
        lines += [ln for block in code_blocks(text, "sh") for ln in block.splitlines()]
        lines += inline_code(text)
    out = []
    for ln in lines:
        ln = ln.split(" # ")[0].strip()
        if "testbed " in ln and not ln.startswith(("python", "pip")):
            ln = ln[ln.index("testbed "):]
            out.append(ln)
    return out


def _all_flags(parser) -> set[str]:
    import argparse

    flags = set()
    for a in parser._actions:
        flags |= set(a.option_strings)
        if isinstance(a, argparse._SubParsersAction):
            for sub in a.choices.values():
                flags |= _all_flags(sub)
    return flags


@pytest.mark.parametrize("path", [ROOT / "README.md", *DOCS], ids=lambda p: p.name)
def test_links_stay_inside_the_project(path):
    text = path.read_text()
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        assert "://" not in target, f"{path.name}: link out of the project: {target}"
        resolved = (path.parent / target.split("#")[0]).resolve()
        assert resolved.is_relative_to(ROOT), f"{path.name}: {target} leaves the project"
        assert resolved.exists(), f"{path.name}: {target} does not exist"
    assert "shared/" not in text
    for url in re.findall(r"https?://[^\s)`'\"]+", text):
        assert url.startswith("http://127.0.0.1"), f"{path.name}: names a host: {url}"


def test_every_flag_shown_exists():
    known = _all_flags(build_parser())
    shown = set(re.findall(r"(?<![\w-])(--[a-z][a-z-]*)", " ".join(inline_code(README)) + " "
                           + " ".join(code_blocks(README, "sh"))))
    assert shown, "no flags found: the extraction broke"
    assert sorted(shown - known) == []


def test_every_command_parses_and_every_scenario_it_names_validates(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    parser = build_parser()
    cmds = commands()
    assert len(cmds) >= 15, cmds
    checked = 0
    for cmd in cmds:
        # the command table's placeholders stand for a bundled scenario and its run
        argv = [{"FILE": "case2", "FILE...": "case2", "DIR": "runs/case2"}.get(a, a)
                for a in shlex.split(cmd)[1:]]
        if argv in (["--version"], ["COMMAND", "--help"]) or argv in (["run"], ["repeat"]):
            continue  # the version, the help, and the commands named in prose
        if "mine.toml" in argv:  # the custom controller's file: the test below
            continue
        args = parser.parse_args(argv)  # exits (a failure) on an unknown flag or value
        files = getattr(args, "files", None) or ([args.file] if hasattr(args, "file") else [])
        for f in files:
            sc = load_scenario(f, overrides=args.set or ())
            assert sc.n_uavs >= 1
            checked += 1
            for text in getattr(args, "expect", None) or ():  # keys a run of it writes
                assert parse_expect(text)[0] in summary_keys(sc), cmd
    assert checked >= 10


def test_the_test_command_is_what_ci_runs():
    assert "python -m pytest -q" in code_blocks(README, "sh")[1]
    assert ".venv/bin/python -m pytest -q" in (ROOT / ".ci" / "run").read_text()
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    for extra in re.findall(r'pip install -e "\.\[(\w+)\]"', README):
        assert extra in extras


def test_the_scenario_example_validates(tmp_path):
    blocks = [b for b in code_blocks(README, "toml") if b.startswith("name = ")]
    assert blocks
    for k, text in enumerate(blocks):
        p = tmp_path / f"example{k}.toml"
        p.write_text(text)
        assert load_scenario(p).n_uavs >= 1


def test_the_python_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    block = next(b for b in code_blocks(README, "python") if "simulate(" in b)
    scope: dict = {}
    exec(compile(block, "README.md", "exec"), scope)
    assert scope["result"].summary["completed"]
    assert len(list((tmp_path / "figures").glob("*.png"))) == 5


def test_the_custom_controller_example_validates_and_flies(tmp_path, monkeypatch, capsys):
    """The README's my_controller.py and its [controller] table, written to a directory
    on the Python path as the README says, then validated and flown."""
    code = next(b for b in code_blocks(README, "python") if "def make(scenario" in b)
    table = next(b for b in code_blocks(README, "toml") if "[controller]" in b)
    (tmp_path / "my_controller.py").write_text(code)
    scenario = (ROOT / "scenarios" / "case2.toml").read_text()
    (tmp_path / "mine.toml").write_text(scenario.replace('name = "case2"', 'name = "mine"')
                                        + "\n" + table)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("my_controller", None)
    sc = load_scenario("mine.toml")
    assert sc.controller.name == "my_controller:make" and sc.controller.params == {"gain": 0.5}
    from testbed.cli import main

    assert main(["validate", "mine.toml"]) == 0
    assert main(["run", "mine.toml", "--set", "duration=1", "--no-record", "--quiet"]) == 0
    # a parameter the factory does not take is refused
    assert main(["validate", "mine.toml", "--set", "controller.params.gian=1"]) == 2
    capsys.readouterr()
