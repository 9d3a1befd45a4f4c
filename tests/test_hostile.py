"""Hostile input: every case exits 2 (bad input) or 1 (a run that fails) with one line on
stderr naming the file and the field, no traceback, within 10 s, under a 1 GiB memory cap.

The cases (generated into a temporary directory) run through ``testbed.cli`` in two
driver processes at once (tests/_hostile_driver.py): each imports the libraries first,
then caps its address space (``RLIMIT_AS``) at what it has mapped plus 1 GiB, so no case
can allocate more than 1 GiB; file descriptor 2 is captured per case, so a line printed
by a native library counts too. The negative controls at the end show that the caps are real:
the same pathological dotted key with the limit raised exhausts the memory cap, and a
file over the size limit passes once the limit is raised.
"""

from __future__ import annotations

import json
import os
import resource
import struct
import subprocess
import sys
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from test_cli import BASE  # the tiny scenario (tests/ is on the path under pytest)

ROOT = Path(__file__).resolve().parent.parent
DRIVER = Path(__file__).resolve().parent / "_hostile_driver.py"
MEMORY_CAP = 1 << 30


def _cap_memory() -> None:  # pragma: no cover - runs in the child
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))


def sub(old: str, new: str, text: str = BASE) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def top(line: str) -> str:
    """BASE with a top-level line added after the name."""
    return sub('name = "tiny"\n', f'name = "tiny"\n{line}\n')


# ----------------------------------------------------------------------------- the cases
# (id, scenario text or a callable making the input in d, command line after the file,
#  expected exit code, text the one line must hold)
FILES = [
    ("dotted-key-30000", BASE + ".".join(["a"] * 30000) + " = 1\n", 2, "--max-key-segments"),
    ("dotted-key-quoted", BASE + ".".join(['"a"'] * 20000) + " = 1\n", 2, "--max-key-segments"),
    ("dotted-key-spaced", BASE + " . ".join(["a"] * 20000) + " = 1\n", 2, "--max-key-segments"),
    ("dotted-table-header", BASE + "[" + ".".join(["t"] * 20000) + "]\n", 2,
     "--max-key-segments"),
    ("dotted-array-header", BASE + "[[" + ".".join(["t"] * 20000) + "]]\n", 2,
     "--max-key-segments"),
    ("dotted-inline", BASE + "x = {" + ".".join(["a"] * 20000) + " = 1}\n", 2,
     "--max-key-segments"),
    ("nested-arrays", BASE + "x = " + "[" * 5000 + "]" * 5000 + "\n", 2, "--max-nesting"),
    ("nested-inline-tables", BASE + "x = " + "{a = " * 3000 + "1" + "}" * 3000 + "\n", 2,
     "--max-nesting"),
    ("nested-unclosed", BASE + "x = " + "[{a = " * 2000 + "\n", 2, "--max-nesting"),
    ("nested-in-value-list", BASE + "x = [1, " + "[" * 40 + "]" * 40 + "]\n", 2,
     "--max-nesting"),
    ("int-5000-digits", top("seed = " + "9" * 5000), 2, "--max-number-digits"),
    ("int-200-digits-position", sub("[0.0, 0.0]\n[[uavs]]", "[" + "1" * 200 + ", 0.0]\n[[uavs]]"),
     2, "--max-number-digits"),
    ("int-underscored", top("seed = " + "1_" * 120 + "1"), 2, "--max-number-digits"),
    ("int-negative-huge", top("jitter = -" + "7" * 4400), 2, "--max-number-digits"),
    ("int-hex-beyond-64-bits", top("seed = 0x" + "f" * 40), 2, "seed"),
    ("int-octal-beyond-64-bits", top("seed = 0o" + "7" * 30), 2, "seed"),
    ("seed-2-pow-64", top(f"seed = {2**64}"), 2, "seed"),
    ("seed-2-pow-63", top(f"seed = {2**63}"), 2, "seed"),
    ("float-long-fraction", top("jitter = 0." + "0" * 150 + "1"), 2, "--max-number-digits"),
    ("key-10000-bare", BASE + "k" * 10000 + " = 1\n", 2, "--max-key-length"),
    ("key-10000-quoted", BASE + '"' + "q" * 10000 + '" = 1\n', 2, "--max-key-length"),
    ("coordinate-1e300", sub("[20.0, 0.0]\n[[uavs]]", "[1e300, 1e300]\n[[uavs]]"), 2,
     "uavs.1.position"),
    ("coordinate-near-max-float", sub("[20.0, 0.0]\n[[uavs]]", "[1.7e308, 0.0]\n[[uavs]]"),
     2, "uavs.1.position"),
    ("obstacle-centre-1e300", sub("[50.0, 50.0]", "[1e300, 50.0]"), 2, "obstacles.0.center"),
    ("obstacle-radius-1e300", sub("radius = 5.0", "radius = 1e300"), 2, "obstacles.0.radius"),
    ("target-1e300", sub("[100.0, 100.0]", "[-1e300, 100.0]"), 2, "target.position"),
    ("offset-1e300", sub("[20.0, 0.0], [0.0, 20.0]]", "[1e300, 0.0], [0.0, 20.0]]"), 2,
     "formation.offsets.1"),
    ("uav-radius-1e299", BASE + "[uav]\nradius = 1e299\n", 2, "uav.radius"),
    ("name-300-chars", sub('"tiny"', '"' + "n" * 300 + '"'), 2, "name"),
    ("jitter-1e300", top("jitter = 1e300"), 2, "jitter"),
    ("jitter-into-obstacle", sub("[0.0, 20.0]\n[formation]", "[50.0, 44.4]\n[formation]",
                                 top("jitter = 0.5\nseed = 0")), 2, "after jitter"),
    ("jitter-into-uav", sub("[20.0, 0.0]\n[[uavs]]", "[1.1, 0.0]\n[[uavs]]",
                            top("jitter = 0.3\nseed = 3")), 2, "after jitter"),
    ("dt-longer-than-duration", sub("dt = 0.01", "dt = 0.8"), 2, "dt"),
    ("mass-denormal-overflow", BASE + "[uav]\nmass = 1e-320\n", 2, "first step"),
    ("period-tiny-overflow", BASE + "[protocol]\nv0 = { speed = 1.0, period = 1e-308 }\n", 2,
     "first step"),
    ("gain-overflow", BASE + "[protocol]\nk3 = 1e308\nepsilon = 1e308\n", 2, "first step"),
    ("file-over-size-limit", BASE + ("# padding\n" * 250_000), 2, "--max-file-bytes"),
]


def _fifo(d: Path) -> Path:
    p = d / "fifo.toml"
    os.mkfifo(p)
    return p


def _npz_member(name: str, header: dict, data: bytes) -> tuple[str, bytes]:
    h = repr(header).encode()
    pad = 64 - (10 + len(h) + 1) % 64
    body = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h) + pad + 1) + h + b" " * pad + b"\n"
    return name + ".npy", body + data


def _write_zip(path: Path, members) -> None:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, body in members:
            zf.writestr(name, body)


def _patch_declared_size(path: Path, size: int) -> None:
    """Every member's declared uncompressed size set to ``size`` (a zip bomb's claim)."""
    raw = bytearray(path.read_bytes())
    i = 0
    while (i := raw.find(b"PK\x01\x02", i)) >= 0:  # central directory entries
        struct.pack_into("<I", raw, i + 24, size)
        i += 4
    i = 0
    while (i := raw.find(b"PK\x03\x04", i)) >= 0:  # local headers
        struct.pack_into("<I", raw, i + 22, size)
        i += 4
    path.write_bytes(bytes(raw))


def _plot_cases(d: Path, good: Path) -> list[tuple[str, list, int, str]]:
    """Damaged copies of the good run directory ``good``."""
    import shutil

    cases = []

    def copy(name: str) -> Path:
        out = d / f"plot-{name}"
        shutil.copytree(good, out)
        return out

    o = copy("scenario-not-json")
    (o / "scenario.json").write_text("{ nope")
    cases.append(("plot-scenario-not-json", [o], 2, "scenario.json"))
    o = copy("scenario-invalid")
    (o / "scenario.json").write_text(json.dumps({"name": "x", "dt": -1}))
    cases.append(("plot-scenario-invalid", [o], 2, "scenario.json"))
    o = copy("scenario-a-list")
    (o / "scenario.json").write_text("[1, 2, 3]")
    cases.append(("plot-scenario-a-list", [o], 2, "scenario.json"))
    o = copy("scenario-deep-json")
    (o / "scenario.json").write_text("[" * 100_000 + "]" * 100_000)
    cases.append(("plot-scenario-deep-json", [o], 2, "scenario.json"))
    o = copy("npz-truncated")
    raw = (o / "series.npz").read_bytes()
    (o / "series.npz").write_bytes(raw[: len(raw) // 2])
    cases.append(("plot-npz-truncated", [o], 2, "series.npz"))
    o = copy("npz-not-a-zip")
    (o / "series.npz").write_bytes(os.urandom(5000))
    cases.append(("plot-npz-not-a-zip", [o], 2, "series.npz"))
    o = copy("npz-header-terabytes")
    hdr = {"descr": "<f8", "fortran_order": False, "shape": (10**7, 10**5, 2)}
    _write_zip(o / "series.npz", [_npz_member("positions", hdr, b"\0" * 64),
                                  _npz_member("velocities", hdr, b"\0" * 64)])
    cases.append(("plot-npz-header-terabytes", [o], 2, "positions"))
    o = copy("npz-header-negative-shape")
    hdr = {"descr": "<f8", "fortran_order": False, "shape": (-5, 3, 2)}
    _write_zip(o / "series.npz", [_npz_member("positions", hdr, b"\0" * 64)])
    cases.append(("plot-npz-header-negative-shape", [o], 2, "positions"))
    o = copy("npz-header-huge")
    _write_zip(o / "series.npz", [("positions.npy", b"\x93NUMPY\x01\x00\xff\xff" + b" " * 65535)])
    cases.append(("plot-npz-header-huge", [o], 2, "positions"))
    o = copy("npz-object-dtype")
    hdr = {"descr": "|O", "fortran_order": False, "shape": (3,)}
    _write_zip(o / "series.npz", [_npz_member("positions", hdr, b"\x80\x04N." * 3)])
    cases.append(("plot-npz-object-dtype", [o], 2, "positions"))
    o = copy("npz-zip-bomb-declared")  # members claiming 3.9 GB each
    _patch_declared_size(o / "series.npz", 3_900_000_000)
    cases.append(("plot-npz-zip-bomb-declared", [o], 2, "--max-read-bytes"))
    o = copy("npz-zip-bomb-real")  # 256 MiB of zeros in ~250 kB: over a lowered cap
    with zipfile.ZipFile(o / "series.npz", "w", zipfile.ZIP_DEFLATED) as zf:
        hdr = {"descr": "<f8", "fortran_order": False, "shape": (1 << 22, 4, 2)}
        with zf.open("positions.npy", "w", force_zip64=True) as f:
            f.write(_npz_member("p", hdr, b"")[1])
            for _ in range(16):
                f.write(bytes(16 << 20))
    cases.append(("plot-npz-zip-bomb-real", [o, "--max-read-bytes", str(64 << 20)], 2,
                  "--max-read-bytes"))
    o = copy("zero-frames")
    with np.load(good / "series.npz") as z:
        arrays = {k: z[k][:0] for k in z.files}
    np.savez_compressed(o / "series.npz", **arrays)
    cases.append(("plot-zero-frames", [o], 2, "no sample"))
    o = copy("uav-count-mismatch")
    with np.load(good / "series.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["positions"] = arrays["positions"][:, :2]
    arrays["velocities"] = arrays["velocities"][:, :2]
    np.savez_compressed(o / "series.npz", **arrays)
    cases.append(("plot-uav-count-mismatch", [o], 2, "series.npz"))
    o = copy("contacts-not-a-list")
    (o / "contacts.json").write_text('{"a": 1}')
    cases.append(("plot-contacts-not-a-list", [o], 2, "contacts.json"))
    o = copy("summary-binary")
    (o / "summary.json").write_bytes(b"\xff\xfe\x00garbage")
    cases.append(("plot-summary-binary", [o], 2, "summary.json"))
    o = copy("npz-a-directory")
    (o / "series.npz").unlink()
    (o / "series.npz").mkdir()
    cases.append(("plot-npz-a-directory", [o], 2, "series.npz"))
    cases.append(("plot-no-such-dir", [d / "nowhere"], 2, "nowhere"))
    return cases


def build_cases(d: Path) -> list[dict]:
    """Every case as {"id", "argv", "code", "fragment", "hold_lock"?} with its inputs in d."""
    base = d / "base.toml"
    base.write_text(BASE)
    cases = []

    def add(cid, argv, code, fragment, **extra):
        cases.append({"id": cid, "argv": [str(a) for a in argv], "code": code,
                      "fragment": fragment, **extra})

    for cid, text, code, fragment in FILES:
        p = d / f"{cid}.toml"
        p.write_text(text)
        add(f"validate-{cid}", ["validate", p], code, fragment, file=str(p))
    # the same classes through run (exit 2 before anything is written, or 1 at step 1)
    for cid in ("dotted-key-30000", "int-5000-digits", "coordinate-1e300", "name-300-chars",
                "jitter-1e300", "jitter-into-obstacle", "dt-longer-than-duration",
                "file-over-size-limit"):
        p = d / f"{cid}.toml"
        add(f"run-{cid}", ["run", p, "--out", d / f"out-{cid}", "--quiet", "--no-record"], 2,
            dict((c[0], c[3]) for c in FILES)[cid], file=str(p))
    p = d / "mass-denormal-overflow.toml"
    add("run-mass-denormal-overflow", ["run", p, "--out", d / "out-mass", "--quiet",
                                       "--no-record"], 1, "non-finite", file=str(p))
    # inputs that are not files
    add("validate-dev-zero", ["validate", "/dev/zero"], 2, "--max-file-bytes", file="/dev/zero")
    add("validate-dev-urandom", ["validate", "/dev/urandom"], 2, "--max-file-bytes",
        file="/dev/urandom")
    fifo = _fifo(d)
    add("validate-fifo", ["validate", fifo], 2, "not a regular file", file=str(fifo))
    # --set keys and values
    sets = [
        ("set-key-5000-segments", ".".join(["a"] * 5000) + "=1", "--max-key-segments"),
        ("set-key-10000-chars", "k" * 10000 + "=1", "--max-key-length"),
        ("set-value-nested", "seed=" + "[" * 5000, "--max-nesting"),
        ("set-value-5000-digits", "seed=" + "9" * 5000, "--max-number-digits"),
        ("set-value-hex-huge", "seed=0x" + "f" * 30, "seed"),
        ("set-seed-2-pow-64", f"seed={2**64}", "seed"),
        ("set-coordinate-1e300", "uavs.0.position=[1e300, 0.0]", "uavs.0.position"),
        ("set-name-long", "name=\"" + "n" * 400 + "\"", "name"),
        ("set-jitter-1e300", "jitter=1e300", "jitter"),
        ("set-dt-over-duration", "dt=0.9", "dt"),
        ("set-period-tiny", "protocol.v0={speed=1.0, period=1e-308}", "first step"),
        ("set-value-dotted", "seed=" + ".".join(["1"] * 5000), "--max-key-segments"),
        ("set-offsets-1e300", "formation.offsets.2=[0.0, 1e300]", "formation.offsets.2"),
    ]
    for cid, text, fragment in sets:
        add(f"validate-{cid}", ["validate", base, "--set", text], 2, fragment, file=str(base))
    add("run-set-key-5000-segments", ["run", base, "--out", d / "out-set", "--quiet",
                                      "--no-record", "--set", ".".join(["a"] * 5000) + "=1"],
        2, "--max-key-segments", file=str(base))
    # repeat
    add("repeat-seeds-enormous-range", ["repeat", base, "--seeds", "0-99999999999999"], 2,
        "--max-seeds")
    add("repeat-seeds-many-singles", ["repeat", base, "--seeds", ",".join(["1"] * 20000)], 2,
        "--max-seeds")
    add("repeat-seeds-5000-digits", ["repeat", base, "--seeds", "9" * 5000], 2, "--seeds")
    add("repeat-seeds-beyond-64-bits", ["repeat", base, "--seeds", str(2**64)], 2, "--seeds")
    add("repeat-seeds-reversed", ["repeat", base, "--seeds", "9-2"], 2, "--seeds")
    (d / "jsondir").mkdir()
    add("repeat-json-a-directory", ["repeat", base, "--seeds", "0-1", "--json", d / "jsondir"],
        2, "is a directory")
    add("repeat-json-no-folder", ["repeat", base, "--seeds", "0-1", "--json",
                                  d / "none" / "r.json"], 2, "does not exist")
    add("repeat-scenario-hostile", ["repeat", d / "dotted-key-30000.toml", "--seeds", "0-1"], 2,
        "--max-key-segments", file=str(d / "dotted-key-30000.toml"))
    # --out that cannot be used
    (d / "a-file").write_text("x")
    run = ["run", base, "--quiet", "--no-record", "--out"]
    add("out-under-a-file", [*run, d / "a-file" / "sub"], 2, "a-file")
    add("out-is-a-file", [*run, d / "a-file"], 2, "not a directory")
    add("out-dev-null", [*run, "/dev/null"], 2, "not a directory")
    add("out-under-dev-null", [*run, "/dev/null/x"], 2, "/dev/null")
    add("out-name-too-long", [*run, d / ("o" * 300)], 2, "too long")
    add("out-under-proc", [*run, "/proc/testbed-out"], 2, "/proc/testbed-out")
    for name in ("scenario.json", "summary.json", "series.npz", ".testbed.lock"):
        o = d / f"out-link-{name}"
        o.mkdir()
        (d / f"target-{name}").write_text("do not touch\n")
        os.symlink(d / f"target-{name}", o / name)
        add(f"out-symlink-{name}", [*run, o, "--force"], 2, "symbolic link")
    add("out-in-use", [*run, d / "out-busy"], 2, "pid 424242", hold_lock=str(d / "out-busy"))
    # plot of damaged run directories (from one real run)
    good = d / "good-run"
    from testbed.cli import main

    assert main(["run", str(base), "--out", str(good), "--quiet"]) == 0
    for cid, argv, code, fragment in _plot_cases(d, good):
        add(cid, ["plot", *argv], code, fragment)
    return cases


CASE_IDS = ([f"validate-{c[0]}" for c in FILES]
            + [f"run-{c}" for c in ("dotted-key-30000", "int-5000-digits", "coordinate-1e300",
                                    "name-300-chars", "jitter-1e300", "jitter-into-obstacle",
                                    "dt-longer-than-duration", "file-over-size-limit",
                                    "mass-denormal-overflow")]
            + ["validate-dev-zero", "validate-dev-urandom", "validate-fifo"]
            + [f"validate-set-{c}" for c in (
                "key-5000-segments", "key-10000-chars", "value-nested", "value-5000-digits",
                "value-hex-huge", "seed-2-pow-64", "coordinate-1e300", "name-long",
                "jitter-1e300", "dt-over-duration", "period-tiny", "value-dotted",
                "offsets-1e300")]
            + ["run-set-key-5000-segments"]
            + [f"repeat-{c}" for c in ("seeds-enormous-range", "seeds-many-singles",
                                       "seeds-5000-digits", "seeds-beyond-64-bits",
                                       "seeds-reversed", "json-a-directory", "json-no-folder",
                                       "scenario-hostile")]
            + [f"out-{c}" for c in ("under-a-file", "is-a-file", "dev-null", "under-dev-null",
                                    "name-too-long", "under-proc")]
            + [f"out-symlink-{n}" for n in ("scenario.json", "summary.json", "series.npz",
                                            ".testbed.lock")]
            + ["out-in-use"]
            + [f"plot-{c}" for c in (
                "scenario-not-json", "scenario-invalid", "scenario-a-list", "scenario-deep-json",
                "npz-truncated", "npz-not-a-zip", "npz-header-terabytes",
                "npz-header-negative-shape", "npz-header-huge", "npz-object-dtype",
                "npz-zip-bomb-declared", "npz-zip-bomb-real", "zero-frames",
                "uav-count-mismatch", "contacts-not-a-list", "summary-binary",
                "npz-a-directory", "no-such-dir")])


def _drive(cases: list[dict]) -> list[dict]:
    proc = subprocess.run([sys.executable, str(DRIVER), str(MEMORY_CAP)],
                          input=json.dumps(cases), capture_output=True, text=True, timeout=600)
    lines = [json.loads(ln) for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines and lines[0].get("cap") == MEMORY_CAP, proc.stdout[-2000:] + proc.stderr[-2000:]
    lines = lines[1:]
    if len(lines) != len(cases):
        raise AssertionError(f"the driver stopped after {len(lines)} of {len(cases)} cases "
                             f"(exit {proc.returncode}):\n{proc.stdout[-3000:]}\n"
                             f"{proc.stderr[-3000:]}")
    return lines


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    cases = build_cases(d)
    assert [c["id"] for c in cases] == CASE_IDS
    halves = [cases[0::2], cases[1::2]]  # two processes, one per core
    with ThreadPoolExecutor(2) as pool:
        got = [r for part in pool.map(_drive, halves) for r in part]
    by_id = {c["id"]: c for c in cases}
    return {r["id"]: (by_id[r["id"]], r) for r in got}


def test_the_suite_has_at_least_60_cases():
    assert len(CASE_IDS) >= 60 and len(set(CASE_IDS)) == len(CASE_IDS)


@pytest.mark.parametrize("cid", CASE_IDS)
def test_hostile_case_exits_with_one_line(results, cid):
    case, got = results[cid]
    err = got["stderr"]
    # one line of error; plausibility warnings ("warning: ...", "FILE: warning: ...") may
    # come before it, on lines of their own
    lines = [ln for ln in err.splitlines() if ln.strip()
             and not ln.startswith("warning: ") and ": warning: " not in ln]
    assert got["code"] == case["code"], err
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    assert case["fragment"] in lines[0], lines[0]
    if "file" in case:  # names the file
        assert lines[0].startswith(case["file"] + ":"), lines[0]


def test_symlink_targets_untouched(results):
    for cid, (case, _) in results.items():
        if cid.startswith("out-symlink-"):
            name = cid.removeprefix("out-symlink-")
            target = Path(case["argv"][-2]).parent / f"target-{name}"
            assert target.read_text() == "do not touch\n"


# ----------------------------------------------------------------------------- controls
def test_negative_control_the_key_scan_is_what_keeps_the_parse_bounded(tmp_path):
    """The same 30,000-segment key with the scan's limit raised: the TOML parse itself
    exhausts the 1 GiB cap (a MemoryError, reported as "out of memory"), where the scan
    refuses it in milliseconds."""
    p = tmp_path / "k.toml"
    p.write_text(BASE + ".".join(["a"] * 30000) + " = 1\n")
    proc = subprocess.run([sys.executable, "-m", "testbed", "validate", str(p),
                           "--max-key-segments", "100000"], capture_output=True, text=True,
                          timeout=120, preexec_fn=_cap_memory)
    assert proc.returncode == 1 and "out of memory" in proc.stderr, proc.stderr[-2000:]


def test_negative_control_the_size_limit_is_a_limit(tmp_path, capsys):
    from testbed.cli import main

    p = tmp_path / "big.toml"
    p.write_text(BASE + "# padding\n" * 250_000)
    assert main(["validate", str(p)]) == 2
    assert main(["validate", str(p), "--max-file-bytes", str(4 << 20)]) == 0
    capsys.readouterr()


@pytest.mark.parametrize("cid", ["jitter-into-obstacle", "jitter-into-uav"])
def test_control_the_same_start_without_jitter_is_valid(tmp_path, capsys, cid):
    """The jittered starts above are refused for the jitter alone."""
    from testbed.cli import main

    text = dict((c[0], c[1]) for c in FILES)[cid]
    p = tmp_path / "s.toml"
    p.write_text(text.replace("jitter = 0.5", "jitter = 0.0").replace("jitter = 0.3",
                                                                      "jitter = 0.0"))
    assert main(["validate", str(p)]) == 0, capsys.readouterr().err


def test_duration_not_a_multiple_of_dt_is_a_warning(tmp_path, capsys):
    from testbed.cli import main

    p = tmp_path / "s.toml"
    p.write_text(sub("duration = 0.5", "duration = 0.555"))
    assert main(["validate", str(p)]) == 0
    err = capsys.readouterr().err
    assert "not a whole number of control steps" in err and "56 steps, to t = 0.56 s" in err
    out = tmp_path / "o"
    assert main(["run", str(p), "--out", str(out), "--quiet", "--no-record"]) == 0
    err = capsys.readouterr().err
    assert "not a whole number of control steps" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 56 and any("whole number" in w for w in summary["warnings"])
