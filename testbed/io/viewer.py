"""Rerun viewers for a run: checked before the run, and a web viewer served on loopback.

``testbed run --connect ADDR`` streams to a running viewer, ``--spawn`` starts a native
one (it needs a display), ``--serve`` starts Rerun's web viewer bound to 127.0.0.1 so a
run on a machine without a display can be watched in a browser (through an SSH tunnel
from elsewhere). Each is checked before the first step: a viewer that cannot be reached
is a :class:`ViewerError` (the command line's exit 2), not minutes of connection errors.

This module runs the ``rerun`` executable that rerun-sdk installs; it does not import
the ``rerun`` package (``record.py`` does).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Self
from urllib.parse import quote, urlsplit

__all__ = ["ViewerError", "WebViewer", "check_connect", "check_spawn", "grpc_url",
           "reachable", "rerun_executable"]

LOOPBACK = "127.0.0.1"
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090


class ViewerError(Exception):
    """A viewer that cannot be reached or started (one line)."""


def grpc_url(addr: str) -> str:
    """``host:port`` or a full ``rerun+http://host:port/proxy`` URL -> a gRPC proxy URL."""
    if "://" in addr:
        return addr
    return f"rerun+http://{addr.strip('/')}/proxy"


def _host_port(url: str) -> tuple[str, int]:
    parts = urlsplit(url.replace("rerun+", "", 1))
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None:
        raise ViewerError(f"{url}: expected HOST:PORT or rerun+http://HOST:PORT/proxy")
    return parts.hostname, port


def reachable(host: str, port: int, timeout: float = 1.0) -> bool:
    """Whether something accepts TCP connections at host:port within timeout [s]."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def _wait(host: str, port: int, timeout: float, alive=lambda: True) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end and alive():
        if reachable(host, port, timeout=0.5):
            return True
        time.sleep(0.1)
    return False


def check_connect(addr: str, timeout: float = 2.0) -> str:
    """The gRPC URL of ``--connect ADDR``; ViewerError if nothing answers there."""
    url = grpc_url(addr)
    host, port = _host_port(url)
    if not reachable(host, port, timeout):
        raise ViewerError(f"--connect {addr}: no Rerun viewer answers at {host}:{port} "
                          "(start one with `rerun`, or use --spawn / --serve)")
    return url


def rerun_executable() -> str | None:
    """The ``rerun`` executable of this environment (beside the interpreter), else PATH's."""
    here = Path(sys.executable).parent / "rerun"
    return str(here) if here.is_file() and os.access(here, os.X_OK) else shutil.which("rerun")


def check_spawn() -> str:
    """The executable ``--spawn`` will start; ViewerError where a native viewer cannot run."""
    exe = rerun_executable()
    if exe is None:
        raise ViewerError("--spawn: no `rerun` executable found (it comes with rerun-sdk)")
    if sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ViewerError("--spawn: no display here (DISPLAY and WAYLAND_DISPLAY unset); "
                          "use --serve to watch the run in a browser")
    if reachable(LOOPBACK, DEFAULT_GRPC_PORT, 0.3):
        raise ViewerError(f"--spawn: port {DEFAULT_GRPC_PORT} is taken (a viewer already "
                          f"running? use --connect 127.0.0.1:{DEFAULT_GRPC_PORT})")
    return exe


def wait_for_spawned(timeout: float = 10.0) -> None:
    """ViewerError unless the spawned viewer answers on its port within timeout [s]."""
    if not _wait(LOOPBACK, DEFAULT_GRPC_PORT, timeout):
        raise ViewerError(f"--spawn: the Rerun viewer did not start (nothing on "
                          f"{LOOPBACK}:{DEFAULT_GRPC_PORT} after {timeout:g} s)")


class WebViewer:
    """Rerun's web viewer and its gRPC proxy, bound to 127.0.0.1, in a process group of
    their own (the ``rerun`` wrapper starts a separate binary; stopping the group stops
    both and frees the ports). A run streams to :attr:`grpc`; a browser opens :attr:`url`.
    The proxy keeps what it received, so a browser that connects late sees the whole run.
    """

    def __init__(self, web_port: int = DEFAULT_WEB_PORT, grpc_port: int = DEFAULT_GRPC_PORT,
                 timeout: float = 20.0):
        exe = rerun_executable()
        if exe is None:
            raise ViewerError("--serve: no `rerun` executable found (it comes with rerun-sdk)")
        for flag, port in (("--web-port", web_port), ("--grpc-port", grpc_port)):
            if reachable(LOOPBACK, port, 0.3):
                raise ViewerError(f"--serve: port {port} on {LOOPBACK} is taken "
                                  f"(choose another with {flag} N)")
        self.grpc = f"rerun+http://{LOOPBACK}:{grpc_port}/proxy"
        self.url = f"http://{LOOPBACK}:{web_port}/?url={quote(self.grpc, safe='')}"
        self.web_port, self.grpc_port = web_port, grpc_port
        env = dict(os.environ, RERUN_ANALYTICS="0")
        self._proc = subprocess.Popen(
            [exe, "--serve-web", "--bind", LOOPBACK, "--port", str(grpc_port),
             "--web-viewer-port", str(web_port)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True, env=env)
        if not (_wait(LOOPBACK, grpc_port, timeout, self.alive)
                and _wait(LOOPBACK, web_port, timeout, self.alive)):
            code = self._proc.poll()
            self.stop()
            why = f"exited with code {code}" if code is not None else f"not up after {timeout:g} s"
            raise ViewerError(f"--serve: Rerun's web viewer did not start ({why})")

    def alive(self) -> bool:
        return self._proc.poll() is None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the server's process group (idempotent)."""
        if self._proc.poll() is not None:
            return
        try:
            os.killpg(self._proc.pid, signal.SIGTERM)
            self._proc.wait(timeout)
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            os.killpg(self._proc.pid, signal.SIGKILL)
            self._proc.wait(timeout)
