"""Where a batch of independent tasks runs: a local process pool or a Dask cluster.

The only module that imports ``dask`` / ``distributed``. The interface is small:

- ``make_executor(jobs=None, dask_local=None, scheduler=None)`` -> an :class:`Executor`
  (a context manager): a local process pool of ``jobs`` workers (default: one per core),
  a ``distributed.LocalCluster`` of ``dask_local`` worker processes on 127.0.0.1, or a
  client of the running Dask scheduler at ``scheduler`` (``tcp://HOST:PORT``).
- ``run_many(tasks, executor, stop=None)`` -> an iterator of ``(index, result)`` in the
  order the tasks finish. A task is a picklable callable of no arguments (e.g.
  ``functools.partial(fn, spec)``); a task that raised gives a :class:`TaskFailed`
  result. At most ``executor.window`` tasks are in flight at once, so stopping (``stop()``
  true, checked twice a second, or closing the iterator) loses only those.

Results do not depend on the executor: a task is a pure function of its arguments.

``Isolated(task, timeout)`` runs a task in a process of its own, forked from the worker
that took it, which the worker waits for: a run whose process dies (``os._exit``, a
crash, the kernel's OOM killer) or passes ``timeout`` seconds (then killed) is a
:class:`TaskFailed` result naming its exit status or the limit, and the worker, the pool
and the other runs go on.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import multiprocessing.context
import os
import pickle
import select
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

__all__ = ["Executor", "LocalPool", "DaskExecutor", "Isolated", "TaskFailed", "make_executor",
           "run_isolated", "run_many"]

POLL = 0.5  # [s] between checks of stop()


@dataclass(frozen=True)
class TaskFailed:
    """A task that raised: the exception's type and message (and its traceback's text)."""

    message: str
    traceback: str = ""


def _call(task):
    """Run one task in a worker; an exception becomes a TaskFailed result (it pickles)."""
    try:
        return task()
    except Exception as exc:  # noqa: BLE001 - any failure of a task is a result
        return TaskFailed(f"{type(exc).__name__}: {exc}", traceback.format_exc())


@dataclass(frozen=True)
class Isolated:
    """``task`` run in a forked process of its own (:func:`run_isolated`), stopped after
    ``timeout`` seconds (None: never); picklable when ``task`` is. ``warm``: called once in
    each worker before its first fork, so that what it loads (the compiled kernels) is
    there in every forked process rather than loaded again in each."""

    task: Callable
    timeout: float | None = None
    warm: Callable | None = None

    def __call__(self):
        if self.warm is not None and not _warmed:
            _warmed.append(True)
            self.warm()
        return run_isolated(self.task, self.timeout)


_warmed: list = []  # [True] once this worker ran an Isolated task's ``warm``


def _child(task, w: int) -> None:  # pragma: no cover - runs in the forked process
    """The forked process: the task's result (or TaskFailed) pickled to ``w``, then exit 0."""
    try:
        data = pickle.dumps(_call(task))
    except BaseException as exc:  # noqa: BLE001 - SystemExit, an unpicklable result
        data = pickle.dumps(TaskFailed(f"{type(exc).__name__}: {exc}"))
    with os.fdopen(w, "wb") as f:
        f.write(data)
    os._exit(0)


def _read_until(r: int, deadline: float | None) -> tuple[bytes, bool]:
    """(what the pipe ``r`` held until its end, False) or (so far, True) at the deadline."""
    chunks = []
    while True:
        wait = None if deadline is None else max(0.0, deadline - time.monotonic())
        if not select.select([r], [], [], wait)[0]:
            return b"".join(chunks), True
        b = os.read(r, 1 << 16)
        if not b:
            return b"".join(chunks), False
        chunks.append(b)


def _ended(status: int) -> str:
    code = os.waitstatus_to_exitcode(status)
    if code < 0:
        return f"killed by signal {-code} ({signal.Signals(-code).name})"
    return f"exit status {code}"


def run_isolated(task, timeout: float | None = None):
    """``task()`` in a forked process: its result, or a :class:`TaskFailed` naming how the
    process ended (it died, or ran past ``timeout`` [s] and was killed). A SIGTERM to the
    waiting process kills the forked one first."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        os.close(r)
        _child(task, w)
    os.close(w)
    main = threading.current_thread() is threading.main_thread()

    def term(signum, frame):  # the worker stopped: its run with it
        os.kill(pid, signal.SIGKILL)
        os._exit(128 + signum)

    old = signal.signal(signal.SIGTERM, term) if main else None
    try:
        data, late = _read_until(r, None if not timeout else time.monotonic() + timeout)
        if late:
            os.kill(pid, signal.SIGKILL)
        status = os.waitpid(pid, 0)[1]
    finally:
        os.close(r)
        if main:
            signal.signal(signal.SIGTERM, old)
    if late:
        return TaskFailed(f"the run did not finish within {timeout:g} s (--run-timeout); "
                          "its process was killed")
    if status == 0 and data:
        return pickle.loads(data)
    return TaskFailed(f"the run's process died ({_ended(status)}) before its result")


def _worker_init() -> None:
    # Ctrl-C goes to the whole process group: the parent decides what stops, not the workers
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class Executor:
    """Base of the executors: ``submit(task) -> future``, ``wait(futures)``, ``close()``."""

    name = "executor"
    workers = 1

    @property
    def window(self) -> int:
        """Tasks kept in flight: enough to keep every worker busy, few enough to lose."""
        return 2 * self.workers

    def submit(self, task):
        raise NotImplementedError

    def wait(self, futures, timeout: float):
        """(done, pending) sets, returning when one finishes or after timeout."""
        raise NotImplementedError

    def result(self, future):
        """The task's result; a future that failed outside the task (a lost worker, a
        broken pool) gives a TaskFailed too."""
        try:
            return future.result()
        except Exception as exc:  # noqa: BLE001
            return TaskFailed(f"{type(exc).__name__}: {exc}")

    def cancel(self, futures) -> None:
        for f in futures:
            f.cancel()

    def close(self, kill: bool = False) -> None:
        pass

    def describe(self) -> str:
        return f"{self.name} ({self.workers} worker{'s' * (self.workers != 1)})"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close(kill=exc[0] is not None)


class _WorkerContext(multiprocessing.context.ForkServerContext):
    """The forkserver context that keeps the processes it makes (``started``): the
    pool's workers, which the pool launches through its ``mp_context``."""

    def __init__(self) -> None:
        super().__init__()
        self.started: list[multiprocessing.context.ForkServerProcess] = []

    def Process(self, *args, **kwargs):  # noqa: N802 - the context's process factory
        p = multiprocessing.context.ForkServerProcess(*args, **kwargs)
        self.started.append(p)
        return p


class LocalPool(Executor):
    """A local process pool (forkserver workers with the testbed preloaded)."""

    name = "local pool"

    def __init__(self, jobs: int | None = None):
        self.workers = max(1, int(jobs or os.cpu_count() or 1))
        self._ctx = _WorkerContext()
        self._ctx.set_forkserver_preload(["testbed.experiments.sweep"])
        self._pool = cf.ProcessPoolExecutor(self.workers, mp_context=self._ctx,
                                            initializer=_worker_init)

    def submit(self, task):
        return self._pool.submit(_call, task)

    def wait(self, futures, timeout: float):
        return cf.wait(futures, timeout=timeout, return_when=cf.FIRST_COMPLETED)

    def close(self, kill: bool = False) -> None:
        if kill:  # the runs in flight are lost: stop their processes now
            procs = [p for p in self._ctx.started if p.pid is not None]  # (started ones)
            self._pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(5)
        else:
            self._pool.shutdown(wait=True)


class DaskExecutor(Executor):
    """A Dask ``distributed`` client: of a LocalCluster it started, or of a running scheduler."""

    def __init__(self, n_workers: int | None = None, scheduler: str | None = None,
                 timeout: float = 30.0):
        from distributed import Client, LocalCluster

        self._cluster = None
        if scheduler is None:
            self.name = "dask LocalCluster"
            self._cluster = LocalCluster(n_workers=int(n_workers or 1), threads_per_worker=1,
                                         processes=True, host="127.0.0.1",
                                         dashboard_address=None,
                                         silence_logs=logging.ERROR)
            self.client = Client(self._cluster)
        else:
            self.name = f"dask scheduler {scheduler}"
            self.client = Client(scheduler, timeout=timeout)
        self.workers = max(1, sum(w.get("nthreads", 1) for w in
                                  self.client.scheduler_info()["workers"].values()))

    def submit(self, task):
        return self.client.submit(_call, task, pure=False)

    def wait(self, futures, timeout: float):
        from distributed import wait

        try:
            res = wait(list(futures), timeout=timeout, return_when="FIRST_COMPLETED")
        except (TimeoutError, cf.TimeoutError):
            return set(), set(futures)
        return set(res.done), set(res.not_done)

    def cancel(self, futures) -> None:
        if futures:
            self.client.cancel(list(futures))

    def close(self, kill: bool = False) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def make_executor(jobs: int | None = None, dask_local: int | None = None,
                  scheduler: str | None = None) -> Executor:
    """The executor the flags ask for (at most one of them): the local pool by default."""
    given = [x is not None for x in (jobs, dask_local, scheduler)]
    if sum(given) > 1:
        raise ValueError("give at most one of --jobs, --dask-local, --scheduler")
    if dask_local is not None:
        return DaskExecutor(n_workers=dask_local)
    if scheduler is not None:
        return DaskExecutor(scheduler=scheduler)
    return LocalPool(jobs)


def run_many(tasks: Sequence[Callable], executor: Executor,
             stop: Callable[[], int] | None = None,
             grace: float = 10.0) -> Iterator[tuple[int, object]]:
    """Run tasks on executor; yield ``(index, result)`` as each finishes (see the module).

    stop: checked between waits; 1 = submit nothing more and let the tasks in flight
    finish (for at most ``grace`` seconds), 2 = stop now. What is left in flight is
    cancelled; ``executor.close(kill=True)`` then stops the processes running it.
    """
    pending: dict = {}
    nxt = 0
    since = None
    try:
        while nxt < len(tasks) or pending:
            level = stop() if stop is not None else 0
            if level >= 2:
                return
            if level >= 1:
                since = time.monotonic() if since is None else since
                if not pending or time.monotonic() - since > grace:
                    return
            while not level and nxt < len(tasks) and len(pending) < executor.window:
                pending[executor.submit(tasks[nxt])] = nxt
                nxt += 1
            done, _ = executor.wait(set(pending), POLL)
            for f in sorted(done, key=pending.get):
                yield pending.pop(f), executor.result(f)
    finally:
        executor.cancel(list(pending))
