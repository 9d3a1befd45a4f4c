"""Every command the README, docs/ and ``--help`` show pastes into bash as it is printed.

A shell line is read with ``shlex`` twice: once as bash splits words on blanks
(``shlex.split``) and once with the shell's operator characters split out
(``punctuation_chars``). An operator that bash would act on (``<``, ``>``, ``|``, ``;``,
``&``) is unsafe unless it stands alone, blanks on both sides, between two commands
(``&&``, ``||``, ``|``, ``;``) or after one (``&``); a redirect is never meant. An unquoted
``--expect all_arrived_time<=250`` is a redirect from a file named ``=250``.
"""

import argparse
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from testbed.cli.app import build_parser

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
OPERATORS = set("<>|;&")
BETWEEN_COMMANDS = {"&&", "||", "|", ";", "&"}  # lists, pipelines, a background job
FENCES = ("bash", "sh", "console")


def unsafe(line: str) -> list[str]:
    """The operators of one shell line that bash would act on inside an argument."""
    lex = shlex.shlex(line, posix=True, punctuation_chars=True)
    lex.whitespace_split = True
    tokens = list(lex)
    ops = [t for t in tokens if set(t) <= OPERATORS]
    words = shlex.split(line, comments=True)
    glued = len(ops) != sum(set(w) <= OPERATORS for w in words)
    bad = [t for t in ops if t not in BETWEEN_COMMANDS]
    if glued and not bad:  # `a|b`: an operator stuck to an argument
        bad = list(ops)
    return bad


def fenced_lines(text: str) -> list[str]:
    """The shell lines of a page's ```bash, ```sh and ```console blocks (a console block's
    commands are its `$ ` lines; a line ending in a backslash goes on)."""
    out = []
    for lang, body in re.findall(r"^ *```(\w*)\n(.*?)^ *```", text, flags=re.DOTALL | re.M):
        if lang not in FENCES:
            continue
        body = body.replace("\\\n", " ")
        for ln in body.splitlines():
            if lang == "console":
                if not ln.startswith("$ "):
                    continue
                ln = ln[2:]
            if ln.strip():
                out.append(ln.strip())
    return out


def inline_commands(text: str) -> list[str]:
    """The inline code of a page that is a command (it starts with `testbed `, `python`,
    `pip`, an environment assignment such as `PYTHONPATH=.`) or a flag with its value."""
    prose = re.sub(r"^ *```.*?^ *```", "", text, flags=re.DOTALL | re.M)
    spans = re.findall(r"`([^`\n]+)`", prose)
    starts = re.compile(r"^(testbed |python |python3 |pip |[A-Z_]+=\S* testbed |--[a-z])")
    return [s.strip() for s in spans if starts.match(s.strip())]


def page_lines(path: Path) -> list[str]:
    text = path.read_text()
    return fenced_lines(text) + inline_commands(text)


def help_texts() -> dict[str, str]:
    """The rendered ``--help`` of ``testbed`` and of each sub-command."""
    parser = build_parser()
    out = {"testbed": parser.format_help()}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out[f"testbed {name}"] = sub.format_help()
    return out


def help_lines(text: str) -> list[str]:
    """The example commands of a help text: lines that start with `testbed `, the
    command part only (a description follows after two or more blanks)."""
    out = []
    for ln in text.splitlines():
        ln = ln.strip()
        if ln.startswith("testbed "):
            out.append(re.split(r"\s{2,}", ln)[0])
    return out


def test_unsafe_catches_operators_inside_arguments():
    """The negative controls: each of these does something else in bash."""
    for line in ("testbed run case2 --expect a<=1",
                 "testbed run case2 --expect all_arrived_time<=250",
                 "testbed run case2 --expect min_clearance>=4",
                 "testbed compare case2 --controllers paper|apf",
                 "testbed run case2;echo",
                 "testbed run case2 --set x=1&"):
        assert unsafe(line), line
    for line in ("testbed run case2 --expect 'a<=1'",
                 'testbed run case2 --expect "all_arrived_time<=250"',
                 "testbed run case2 --expect contacts.uav_uav==0",
                 "python3 -m venv .venv && . .venv/bin/activate && pip install -e .",
                 "testbed list | head -3",
                 "dask worker tcp://127.0.0.1:8786 --nworkers 2 &",
                 "testbed falsify case2 --vary 'uavs.*.position=±3'",
                 "testbed list    # the bundled scenarios"):
        assert unsafe(line) == [], line


def test_a_planted_unquoted_expect_is_caught(tmp_path):
    """The page reader finds a bad line in each place a command can stand, and in the
    README itself with one line planted."""
    page = tmp_path / "page.md"
    page.write_text(
        "  ```sh\n  testbed run case2 --expect e<=1\n  ```\n\n"
        "Text `testbed run case2 --expect a<=1` text.\n\n"
        "```sh\ntestbed list\ntestbed run case2 --expect b<=1\n```\n\n"
        "```console\n$ testbed run case2 --expect c<=1\noutput <here>\n```\n\n"
        "```text\ntestbed sweep STUDY.toml [--jobs N | --dask-local N]\n```\n")
    assert [ln for ln in page_lines(page) if unsafe(ln)] == [
        "testbed run case2 --expect e<=1", "testbed run case2 --expect b<=1",
        "testbed run case2 --expect c<=1", "testbed run case2 --expect a<=1"]
    readme = (ROOT / "README.md").read_text()
    planted = tmp_path / "README.md"
    planted.write_text(readme.replace("```sh\ntestbed list", "```sh\ntestbed run case2 "
                                      "--expect a<=1\ntestbed list", 1))
    assert planted.read_text() != readme
    assert [ln for ln in page_lines(planted) if unsafe(ln)] == [
        "testbed run case2 --expect a<=1"]
    assert help_lines("examples:\n  testbed run x --expect d<=1    what it does\n") == [
        "testbed run x --expect d<=1"]


@pytest.mark.parametrize("path", PAGES, ids=lambda p: p.name)
def test_every_shell_line_of_a_page_pastes_into_bash(path):
    bad = [ln for ln in page_lines(path) if unsafe(ln)]
    assert bad == [], f"{path.name}: quote the argument in: {bad}"


def test_the_pages_show_commands():
    """The reader finds the commands it is meant to check (it did not go blind)."""
    readme = page_lines(ROOT / "README.md")
    assert len(readme) >= 20
    assert any("--expect" in ln for ln in readme)


def test_every_help_example_pastes_into_bash():
    texts = help_texts()
    lines = {name: help_lines(text) for name, text in texts.items()}
    assert len(lines["testbed"]) >= 8, lines["testbed"]  # the epilog's examples
    bad = {name: [ln for ln in ls if unsafe(ln)] for name, ls in lines.items()}
    assert {k: v for k, v in bad.items() if v} == {}


def bash_argv(line: str, cwd: Path) -> tuple[int, list[str]]:
    """What bash hands `testbed` for ``line`` (a shell function in its place prints its
    arguments, one per line): the exit status and the arguments."""
    script = 'testbed() { printf "%s\\n" "$@"; }\n' + line + "\n"
    done = subprocess.run(["bash", "-c", script], cwd=cwd, capture_output=True, text=True,
                          timeout=30)
    return done.returncode, done.stdout.splitlines()


@pytest.mark.skipif(shutil.which("bash") is None, reason="no bash on this machine")
def test_bash_itself_hands_every_example_over_whole(tmp_path):
    """The README's and the help's `testbed ...` lines, run by bash with `testbed` a
    function that prints its arguments: each arrives as shlex reads it, and no file is
    made; the unquoted form of the help's --expect (the negative control) loses its
    argument to a redirect."""
    lines = [ln for ln in page_lines(ROOT / "README.md") if ln.startswith("testbed ")]
    lines += [ln for text in help_texts().values() for ln in help_lines(text)]
    lines = [ln.split(" # ")[0].strip() for ln in lines]
    assert len(lines) >= 20
    for ln in lines:
        code, argv = bash_argv(ln, tmp_path)
        assert (code, argv) == (0, shlex.split(ln)[1:]), ln
    assert list(tmp_path.iterdir()) == []
    code, argv = bash_argv("testbed run case2 --expect all_arrived_time<=250", tmp_path)
    assert code != 0 and argv == []  # bash: =250: No such file or directory
