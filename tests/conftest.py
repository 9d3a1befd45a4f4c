import sys
from pathlib import Path

# the plain-loop reference protocol lives with the benchmarks (it is also their baseline)
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def case2_cli_run(tmp_path_factory):
    """The README's main command, once per session: `testbed run scenarios/case2.toml`
    (with --plots), into a temporary --out. Returns the output directory."""
    from testbed.cli import main

    root = Path(__file__).resolve().parent.parent
    out = tmp_path_factory.mktemp("case2") / "run"
    code = main(["run", str(root / "scenarios" / "case2.toml"), "--out", str(out), "--plots",
                 "--quiet"])
    assert code == 0
    return out


def importable_module(tmp_path, monkeypatch, name: str, source: str):
    """Write ``source`` as module ``name`` into tmp_path and put it on sys.path (a user's
    own controller, filter or policy on PYTHONPATH); yields the name, then forgets it."""
    (tmp_path / f"{name}.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield name
    sys.modules.pop(name, None)
