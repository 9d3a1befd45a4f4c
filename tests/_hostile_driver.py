"""Runs hostile-input cases through ``testbed.cli`` in one process (started by
tests/test_hostile.py under a memory cap), one case after another.

stdin: a JSON list of {"id", "argv", "hold_lock"?}. For each case the process's file
descriptor 2 goes to a file (so every line anyone writes there is seen, the native
libraries' too), a watchdog ends the process if the case takes longer than the limit,
and the case's exit code, its stderr and its wall time are written to stdout as one
JSON line. The cases share the process. Memory: every library a case may load is
imported first, then the address space is capped at what the process has mapped plus
the cap (argv[1], default 1 GiB), so each case allocates at most that much.
"""

import faulthandler
import fcntl
import json
import os
import sys
import tempfile
import time

LIMIT_S = 300.0  # a hang guard (a case that never returns ends the driver), not a speed check


def _vm_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmSize")


def main() -> None:
    import resource

    cases = json.loads(sys.stdin.read())
    # every library a case can load, loaded first: the cap then bounds what a case
    # allocates (its address space beyond the libraries' own) by MEMORY_CAP
    import matplotlib.backends.backend_agg  # noqa: F401
    import PIL.Image  # noqa: F401

    import testbed.io.plots  # noqa: F401
    import testbed.loop.preflight  # noqa: F401
    import testbed.io.record  # noqa: F401
    import testbed.loop.sim  # noqa: F401
    from testbed.cli import main as cli

    cap = int(sys.argv[1]) if len(sys.argv) > 1 else 1 << 30
    base = _vm_bytes()
    resource.setrlimit(resource.RLIMIT_AS, (base + cap, base + cap))
    print(json.dumps({"baseline_vm": base, "cap": cap}), flush=True)

    for case in cases:
        held = None
        if case.get("hold_lock"):  # another run holds the directory (a second open file)
            os.makedirs(case["hold_lock"], exist_ok=True)
            held = os.open(os.path.join(case["hold_lock"], ".testbed.lock"),
                           os.O_RDWR | os.O_CREAT)
            fcntl.flock(held, fcntl.LOCK_EX)
            os.pwrite(held, b"pid 424242 since a test\n", 0)
        with tempfile.TemporaryFile() as err:
            sys.stderr.flush()
            saved = os.dup(2)
            os.dup2(err.fileno(), 2)
            # a hang or an endless case ends the whole process (the test then fails)
            faulthandler.dump_traceback_later(LIMIT_S, exit=True, file=sys.__stdout__)
            t0 = time.perf_counter()
            try:
                code = cli(case["argv"])
            except BaseException as exc:  # reported as what it is
                import traceback

                traceback.print_exc()
                code = f"raised {type(exc).__name__}"
            elapsed = time.perf_counter() - t0
            faulthandler.cancel_dump_traceback_later()
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            err.seek(0)
            text = err.read().decode("utf-8", "replace")
        if held is not None:
            os.close(held)
        print(json.dumps({"id": case["id"], "code": code, "stderr": text,
                          "seconds": elapsed}), flush=True)


if __name__ == "__main__":
    main()
