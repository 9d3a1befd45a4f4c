"""The import layering of docs/architecture.md: each outside library has one owner module,
the laws import none of the heavy ones, and the speed code lives in testbed/fast/."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "testbed"

# library -> the modules (paths under testbed/) allowed to import it
OWNERS = {
    "numba": ("fast/",),
    "pymunk": ("core/world.py",),
    "rerun": ("io/record.py",),
    "matplotlib": ("io/plots.py",),
    "dask": ("experiments/executors.py",),
    "distributed": ("experiments/executors.py",),
    "plotly": ("io/report.py",),
    "cma": ("experiments/falsify.py",),
    "tomli_w": ("experiments/falsify.py",),
    "pyarrow": ("io/record.py", "io/results.py"),  # rerun speaks Arrow; the rows as Parquet
    "pettingzoo": ("env.py",),
    "gymnasium": ("env.py",),
    "daqp": ("control/cbf.py",),
}
# the pure laws: numpy (and scipy) only, never an engine, a recorder or a plotter
PURE = ("control/", "core/limits.py", "core/graph.py", "core/state.py", "core/arrays.py",
        "core/metrics.py", "core/spatial.py")
HEAVY = ("pymunk", "rerun", "matplotlib", "numba")


def _modules():
    return sorted(p for p in PACKAGE.rglob("*.py"))


def _imports(path: Path) -> set[str]:
    """Top-level package names imported anywhere in the file (module level or inside
    functions)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def _rel(path: Path) -> str:
    return path.relative_to(PACKAGE).as_posix()


@pytest.mark.parametrize("path", _modules(), ids=_rel)
def test_each_outside_library_is_imported_by_its_owner_only(path):
    rel = _rel(path)
    for lib in _imports(path):
        owners = OWNERS.get(lib)
        if owners is not None:
            assert any(rel == o or (o.endswith("/") and rel.startswith(o)) for o in owners), \
                f"testbed/{rel} imports {lib}, owned by {', '.join(owners)}"


@pytest.mark.parametrize("path", [p for p in _modules()
                                  if any(_rel(p) == m or (m.endswith("/") and
                                                          _rel(p).startswith(m))
                                         for m in PURE)], ids=_rel)
def test_the_laws_import_no_engine_recorder_plotter_or_compiler(path):
    assert not (_imports(path) & set(HEAVY)), f"testbed/{_rel(path)}"


def test_the_layering_check_sees_a_violation(tmp_path):
    # the check itself can fail: a file that imports pymunk inside a function is seen
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    import pymunk.batch\n    from rerun import chunk\n")
    assert {"pymunk", "rerun"} <= _imports(bad)


def test_the_fused_step_is_chosen_in_one_place():
    # the loop asks make_stepper; nothing outside testbed/fast builds the fused stepper
    for path in _modules():
        rel = _rel(path)
        if rel.startswith("fast/"):
            continue
        text = path.read_text()
        assert "FusedStep(" not in text and "FusedStep.make" not in text, rel
        for probe in ("hasattr(ctrl", "inspect.signature(ctrl", "type(self).__call__"):
            assert probe not in text, f"{rel}: {probe}"


# readable modules that carry no speed code: they import nothing from testbed.fast, and
# the world has none of the phases of a step that a kernel runs
NO_FAST = ("core/world.py", "core/limits.py", "core/metrics.py", "core/spatial.py",
           "io/record.py", "core/state.py", "core/graph.py", "control/base.py", "control/paper.py", "control/potentials.py",
           "control/consensus.py", "control/apf.py", "control/cbf.py", "control/orca.py")
KERNEL_FACING = tuple(f"def {name}(" for name in (
    "step_kernel_args", "begin_step", "at_step", "steps_done", "end_step", "adopt",
    "audits_in_kernel", "rows_state", "step_output", "evaluated_elsewhere", "prepare",
    "complete_for"))


def _imports_fast(path: Path) -> bool:
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if (node.level and (mod == "fast" or mod.startswith("fast."))) or \
                    mod.startswith("testbed.fast") or \
                    (node.level and not mod and any(a.name == "fast" for a in node.names)):
                return True
        elif isinstance(node, ast.Import) and any(a.name.startswith("testbed.fast")
                                                  for a in node.names):
            return True
    return False


@pytest.mark.parametrize("rel", NO_FAST)
def test_the_readable_modules_carry_no_speed_code(rel):
    path = PACKAGE / rel
    assert not _imports_fast(path), f"testbed/{rel} imports testbed.fast"
    text = path.read_text()
    for name in KERNEL_FACING:
        assert name not in text, f"testbed/{rel}: {name}"


def test_the_speed_code_check_sees_a_violation(tmp_path):
    for line in ("from .fast import kernels", "from .fast.world import CompiledWorld",
                 "from . import fast", "import testbed.fast.kernels"):
        bad = tmp_path / "bad.py"
        bad.write_text(f"def f():\n    {line}\n")
        assert _imports_fast(bad), line
    ok = tmp_path / "ok.py"
    ok.write_text("from .state import built\nfrom .fastpath import x\n")
    assert not _imports_fast(ok)
