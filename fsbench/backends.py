"""Execution backends shared by the dataset builder and the benchmark runner.

Both map a picklable, module-level function over a list of argument tuples and report each task's
result or error by index; one failed task never stops the others.

- ``local`` (:class:`LocalPool`): a small supervisor of worker processes (forked from a server that
  imported torch once, or spawned: :func:`worker_context`), one task at a time per worker over a pipe,
  workers reused across tasks. Tasks never run in the calling (driver)
  process, also with one worker, so a task that kills its process (``os._exit``, a segfault, the OOM
  killer) or hangs fails alone: the supervisor sees the worker's exit (or the ``timeout``), records
  the cause for exactly that task ("worker died (exit code 3) ..."; "killed by signal 11 (SIGSEGV)";
  "timed out after N s"), kills the worker and starts a fresh one for the tasks still queued.
  ``concurrent.futures.ProcessPoolExecutor`` cannot do this: one dead worker marks its whole pool
  broken and fails every queued task.
- ``ray`` (:func:`run_ray`): Ray tasks (``pip install fsbench[ray]``; ``address`` joins a cluster,
  otherwise a local Ray starts with ``workers`` CPUs), ``max_retries=0``; Ray reports a dead worker
  as the task's error (``WorkerCrashedError``; ``NodeDiedError`` when its whole node died), and the
  caller's rerun redoes that task (a build resumes the unit from its SAC checkpoint; a run redoes the
  cells not stored as ok): Ray never reruns a task on its own, since in ``fsbench run`` a task that
  kills its worker is the method's fault. At most as many tasks as there are CPUs are submitted at
  once, so a task's ``timeout`` runs from its submission; one that runs over is cancelled with
  ``force=True`` (Ray kills its worker). ``tests/test_ray_cluster.py`` runs builds and runs on a real
  two-node cluster and kills a node mid-task.

**Stops.** A ``KeyboardInterrupt`` in the driver (Ctrl-C; SIGTERM and SIGHUP too under
:func:`stop_on_signals`) kills every worker at once, with its process group, and raises
:class:`Interrupted`, which says which tasks were running and which were never started. Results
already reported through ``on_done`` are the caller's to keep. Workers ignore SIGINT (the driver
decides) and die with their driver even when it is killed with SIGKILL (``PR_SET_PDEATHSIG`` on
Linux, else a watchdog thread), so no worker outlives its run.

``poll`` is called about once a second with the set of finished indices (for progress bars).
"""

from __future__ import annotations

import functools
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, Self

from fsbench.errors import FsbenchError

Poll = Callable[[set[int]], None] | None
OnDone = Callable[[int, Any, str | None], None] | None
"""Called in the driver as each task ends: ``(index, result or None, error text or None)``."""
Map = Callable[..., tuple[list[Any], dict[int, str]]]
"""``map(fn, tasks, poll=None, on_done=None) -> (results in index order, {index: error})``."""

WORKER_START_ENV = "FSBENCH_WORKER_START"
"""Environment variable choosing how :class:`LocalPool` starts workers: ``forkserver`` (the default where
the platform has it) or ``spawn``."""
FORKSERVER_PRELOAD = ("fsbench._preload",)
"""What the fork server imports once (:mod:`fsbench._preload`: NumPy, torch and the TorchDynamo its
optimizers import, Gymnasium, MuJoCo) before it forks workers, so a worker starts in milliseconds
instead of importing torch again."""

STOP_GRACE_S = 2.0
"""How long a worker asked to exit (end of a map) may take before it is killed."""
STARTUP_GRACE_S = 120.0
"""Extra time a task's ``timeout`` allows before its worker reports the start (a fresh worker imports
torch first, which takes seconds on a loaded machine; the task's own clock starts after that)."""


DEFAULT_TASK_TIMEOUT_S = 3600.0
"""``fsbench run``'s per-task time limit. The reference methods' slowest task on ``mini`` (Multi-Task's
pretraining, ~15M samples at ~100k samples/s on one core) takes minutes, so an hour is generous on a
loaded machine while a hung method still costs at most an hour per task; pass ``--timeout 0`` for
suites as large as ``imujoco``, whose pretraining on ~100 variants can take hours."""


class Interrupted(KeyboardInterrupt):
    """The driver was stopped (``signal``: SIGINT, SIGTERM or SIGHUP) while tasks were running.

    ``running`` and ``queued`` are the indices of the tasks that were stopped mid-way and of those
    never started (filled in by the backend that was mapping them).
    """

    def __init__(self, signal_name: str = "SIGINT", running: Sequence[int] = (), queued: Sequence[int] = ()):
        super().__init__(signal_name)
        self.signal = signal_name
        self.running = list(running)
        self.queued = list(queued)

    @property
    def exit_code(self) -> int:
        """The shell's convention: 128 + the signal's number (130 for Ctrl-C, 143 for SIGTERM)."""
        return 128 + int(getattr(signal, self.signal, signal.SIGINT))


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """Turn SIGINT, SIGTERM and SIGHUP into :class:`Interrupted` in the driver, for the duration.

    A SIGTERM would otherwise end the driver without cleanup and leave its workers running. Only the
    main thread can set signal handlers; elsewhere this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise Interrupted(signal.Signals(signum).name)

    names = [n for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n)]
    previous = {n: signal.signal(getattr(signal, n), handler) for n in names}
    try:
        yield
    finally:
        for n, h in previous.items():
            signal.signal(getattr(signal, n), h)


def _describe(exc: BaseException) -> str:
    exc = getattr(exc, "cause", None) or exc  # a Ray task error wraps the task's own exception
    return "".join(traceback.format_exception_only(type(exc), exc)).strip()


def describe_exit(exitcode: int | None) -> str:
    """What a worker's exit code says: ``exit code 3`` or ``killed by signal 11 (SIGSEGV)``."""
    if exitcode is None:
        return "no exit code"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = "unknown signal"
        return f"killed by signal {-exitcode} ({name})"
    return f"exit code {exitcode}"


class _Outcomes:
    """Results and errors by task index, reported to ``on_done`` as each task ends (both backends)."""

    def __init__(self, on_done: OnDone, poll: Poll):
        self.results: dict[int, Any] = {}
        self.failed: dict[int, str] = {}
        self.on_done, self.poll = on_done, poll

    def ok(self, i: int, result: Any) -> None:
        self.results[i] = result
        if self.on_done:
            self.on_done(i, result, None)

    def fail(self, i: int, error: str) -> None:
        self.failed[i] = error
        if self.on_done:
            self.on_done(i, None, error)

    def settle(self, i: int, get: Callable[[], Any]) -> None:
        try:
            result = get()
        except Exception as exc:  # noqa: BLE001 - one failed task must not stop the others
            self.fail(i, _describe(exc))
        else:
            self.ok(i, result)

    def tick(self) -> None:
        if self.poll:
            self.poll(set(self.results) | set(self.failed))

    def ordered(self) -> tuple[list[Any], dict[int, str]]:
        return [self.results[i] for i in sorted(self.results)], self.failed


# ------------------------------------------------------------------------------------------ local workers


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _die_with_parent(driver: int) -> None:
    """Make this worker die as soon as its driver does, however the driver ends.

    The worker's parent is the driver (spawn) or the fork server, which exits as soon as its driver
    does (its end of a pipe only the driver holds reaches end of file), so the kernel's parent-death
    signal on the parent covers both."""
    parent = os.getppid()
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(1, signal.SIGKILL, 0, 0, 0) == 0:  # PR_SET_PDEATHSIG
                if os.getppid() != parent or not _alive(driver):  # it died before prctl took effect
                    os._exit(1)
                return
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while os.getppid() == parent and _alive(driver):
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="fsbench-parent-watch", daemon=True).start()


BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Environment variables that size the BLAS / OpenMP thread pools of libraries loaded after a worker starts."""


def one_thread_per_worker() -> None:
    """Give this worker process's BLAS and OpenMP libraries one thread each.

    Workers run one task per core side by side, and NumPy's OpenBLAS otherwise starts a thread per
    core in every one of them: the policy forward pass of every rollout (float64 NumPy, see
    :func:`fsbench.policy.reproducible_actor`) then has 2 workers x 2 threads spinning on 2 cores.
    Measured on this project's 2-core machine: regenerating 2 Hopper units' rollouts on 2 workers took
    44.2 s, against 19.2 s for one unit on one worker; limited to one thread, 19.9 s. The libraries
    already loaded (NumPy imports with fsbench) are limited with ``threadpoolctl``; the environment
    variables cover the ones a task loads later. Torch's own pool is set per task
    (:func:`fsbench.runner.worker_torch_settings`). An explicit setting of the variables is kept."""
    from threadpoolctl import threadpool_limits

    for name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
    threadpool_limits(limits=1)


def worker_context() -> Any:
    """The multiprocessing context :class:`LocalPool` starts its workers with.

    ``forkserver`` where the platform has it (Linux, macOS): a server process started once per driver,
    which imports :data:`FORKSERVER_PRELOAD` and forks each worker from itself. A spawned worker instead
    imports torch anew: ~2.5 s of CPU each on the project's 2-core machine, paid by every ``fsbench
    run`` and ``fsbench data build`` per worker, and again for every worker replaced after a crash
    (``python benchmarks/bench_isolation.py --pool-only``). The workers are as isolated as spawned ones
    (own processes, own address spaces, nothing of the driver's state but what each task is sent), and
    each starts as a spawned one would: multiprocessing gives it the driver's ``sys.path`` and working
    directory and imports the driver's ``__main__`` script (as ``__mp_main__``, so functions defined there
    can be tasks), and :func:`_adopt` gives it the driver's environment as it is when the worker starts
    (the server's is the driver's as it was when the server started). ``FSBENCH_WORKER_START=spawn``
    restores spawned workers.
    """
    import multiprocessing as mp

    method = os.environ.get(WORKER_START_ENV, "").strip() or (
        "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
    if method not in ("forkserver", "spawn"):
        raise FsbenchError(f"{WORKER_START_ENV}={method!r}: expected 'forkserver' or 'spawn'")
    context = mp.get_context(method)
    if method == "forkserver":
        context.set_forkserver_preload(list(FORKSERVER_PRELOAD))
    return context


def _adopt(environ: dict[str, str]) -> None:
    """Take the driver's environment (a forked worker has the fork server's: the driver's as it was when
    the server started, without what the driver set since, e.g. ``FSBENCH_HOME`` in a test)."""
    if dict(os.environ) != environ:
        os.environ.clear()
        os.environ.update(environ)


def _release_fork_server() -> None:
    """Close this forked worker's copy of the driver's end of the fork server's liveness pipe.

    multiprocessing hands every process forked from the server that end (so that it could ask the same
    server for processes of its own); the server exits when every copy is closed. Kept open here, a
    worker whose driver was killed (SIGKILL) would keep the server alive, and the server, the parent
    whose death kills the worker (:func:`_die_with_parent`), would keep it alive: neither would ever end
    (``tests/test_faults_exec.py``, the SIGKILL stop). A pool this worker starts itself gets a server of
    its own (multiprocessing starts one when the process has none). No-op in a spawned worker."""
    try:
        from multiprocessing import forkserver

        server = forkserver._forkserver  # type: ignore[attr-defined]
        fd = server._forkserver_alive_fd
        if fd is not None and server._forkserver_pid is None:  # inherited: not a server this process started
            server._forkserver_alive_fd = None
            os.close(fd)
    except (ImportError, AttributeError, OSError):
        pass


def _worker_main(conn: Any, driver: int, environ: dict[str, str]) -> None:
    """A worker's loop: receive ``(fn, args)``, run it, send ``("ok", result)`` or ``("error", text)``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole terminal group: the driver decides
    _release_fork_server()
    _adopt(environ)
    one_thread_per_worker()
    if hasattr(os, "setpgrp"):
        os.setpgrp()  # a group of its own, so the driver can kill whatever the task started with it
    _die_with_parent(driver)
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        except Exception as exc:  # noqa: BLE001 - a task that does not unpickle here fails alone
            conn.send(("started", None))
            conn.send(("error", f"the task could not be unpickled in the worker: {_describe(exc)}"))
            continue
        if message is None:
            return
        fn, args = message
        conn.send(("started", None))  # the task's clock starts now, after start-up and unpickling
        try:
            reply: tuple[str, Any] = ("ok", fn(*args))
        except BaseException as exc:  # noqa: BLE001 - SystemExit from a plugin fails its task, not the worker
            reply = ("error", _describe(exc))
        try:
            conn.send(reply)
        except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable result
            conn.send(("error", f"the task's result could not be sent back: {_describe(exc)}"))


class _Worker:
    def __init__(self, context: Any) -> None:
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_worker_main, args=(child, os.getpid(), dict(os.environ)),
                                       name="fsbench-worker")
        self.process.start()
        child.close()
        self.task: int | None = None
        self.started = 0.0
        self.ran = False
        """Whether the worker ever began a task (sent "started"); one that dies before then died starting up."""

    def kill(self) -> None:
        """SIGKILL the worker and its process group (what its task started), then reap it."""
        pid = self.process.pid
        if pid is not None and self.process.exitcode is None:
            try:
                os.killpg(pid, signal.SIGKILL)
            except (OSError, AttributeError):  # its own group not made yet, or not POSIX
                pass
            self.process.kill()
        self.process.join(timeout=5)
        self.conn.close()

    def stop(self) -> None:
        """Ask an idle worker to exit; kill it if it does not within :data:`STOP_GRACE_S`."""
        try:
            self.conn.send(None)
        except OSError:
            pass
        self.process.join(timeout=STOP_GRACE_S)
        self.kill()


def _kill_stray_workers() -> None:
    """Kill every worker process this process started that no pool holds any more.

    A signal can land between a worker's spawn and its registration in a pool (inside ``_Worker``'s
    constructor, or before the task is recorded): that worker is in neither the busy nor the idle
    list, and multiprocessing's exit handler would then wait forever for it (it waits on its pipe for
    a task), so the stopped driver would hang after printing its summary."""
    import multiprocessing as mp

    for proc in mp.active_children():
        if proc.name == "fsbench-worker":
            proc.kill()
            proc.join(timeout=5)


class LocalPool:
    """Worker processes that run tasks one at a time each (see the module docstring), forked from a
    server that imported torch once, or spawned (:func:`worker_context`).

    Use as a context manager; :meth:`map` may be called several times (the runner pretrains and then
    evaluates with the same workers, so a worker's start-up is paid once per run).
    """

    def __init__(self, workers: int = 1, timeout: float | None = None):
        self.size = max(1, workers)
        self.timeout = timeout if timeout and timeout > 0 else None
        self._context = worker_context()
        self._idle: list[_Worker] = []

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the idle workers (busy ones are killed by :meth:`map` before it returns or raises)."""
        idle, self._idle = self._idle, []
        for w in idle:
            w.stop()

    def map(self, fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], poll: Poll = None,
            on_done: OnDone = None) -> tuple[list[Any], dict[int, str]]:
        """Run ``fn(*task)`` for every task; returns ``(results in index order, {index: error})``."""
        from multiprocessing.connection import wait

        out = _Outcomes(on_done, poll)
        queue = deque(range(len(tasks)))
        busy: list[_Worker] = []
        try:
            while queue or busy:
                while queue and len(busy) < self.size:
                    worker = self._idle.pop() if self._idle else _Worker(self._context)
                    i = queue.popleft()
                    try:
                        worker.conn.send((fn, tasks[i]))
                    except OSError:  # the worker died while idle: the task never started there
                        worker.kill()
                        queue.appendleft(i)
                        continue
                    worker.task, worker.started = i, time.monotonic() + STARTUP_GRACE_S
                    busy.append(worker)
                wait_s = 1.0
                if self.timeout is not None:
                    first = min(w.started for w in busy) + self.timeout
                    wait_s = max(0.0, min(wait_s, first - time.monotonic()))
                wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=wait_s)
                for worker in list(busy):
                    outcome = self._outcome(worker)
                    if outcome is None:
                        continue
                    busy.remove(worker)
                    task, worker.task = worker.task, None
                    assert task is not None
                    i = task
                    kind, value = outcome
                    if kind == "ok":
                        self._idle.append(worker)
                        out.ok(i, value)
                    else:
                        if kind != "error":  # the worker is gone or was killed: never reuse it
                            worker.kill()
                        else:
                            self._idle.append(worker)
                        out.fail(i, value)
                out.tick()
        except KeyboardInterrupt as exc:
            running = sorted(w.task for w in busy if w.task is not None)
            for worker in busy + self._idle:  # no waiting for anyone: a stop must be quick
                worker.kill()
            busy.clear()
            self._idle.clear()
            _kill_stray_workers()
            stopped = exc if isinstance(exc, Interrupted) else Interrupted("SIGINT")
            stopped.running, stopped.queued = running, list(queue)
            if stopped is exc:
                raise
            raise stopped from exc
        finally:
            for worker in busy:  # an exception in a callback: no worker may outlive the map
                worker.kill()
        return out.ordered()

    def _outcome(self, worker: _Worker) -> tuple[str, Any] | None:
        """``("ok", result)``, ``("error", text)``, ``("died" | "timeout" | "broken", text)``, or None while
        the task runs (a ``("started", None)`` message restarts its clock)."""
        while worker.conn.poll():  # also true at end of file: recv then raises EOFError
            try:
                reply = worker.conn.recv()
            except (EOFError, OSError):
                break  # the pipe closed without a reply: the worker died, see below
            except Exception as exc:  # noqa: BLE001 - a reply that does not unpickle in the driver
                return "broken", f"the task's result could not be read: {_describe(exc)}"
            if reply[0] != "started":
                return reply  # type: ignore[no-any-return]
            worker.started, worker.ran = time.monotonic(), True
        if not worker.process.is_alive():
            worker.process.join(timeout=5)
            exit_ = describe_exit(worker.process.exitcode)
            if not worker.ran:
                return "died", (f"worker process died ({exit_}) before it began this task, while starting up or "
                                f"unpickling it (its traceback is on stderr). fsbench's workers import the script that "
                                f"starts them, as spawned processes do: it must keep its top-level code under "
                                f"`if __name__ == \"__main__\":`")
            return "died", f"worker process died ({exit_}) while running this task"
        if self.timeout is not None and time.monotonic() - worker.started >= self.timeout:
            return "timeout", f"timed out after {self.timeout:g} s (its worker process was killed)"
        return None


def run_local(fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], workers: int = 1,
              poll: Poll = None, on_done: OnDone = None, timeout: float | None = None) -> tuple[list[Any], dict[int, str]]:
    """Run ``fn(*task)`` for every task on ``workers`` spawned worker processes (never in this one);
    ``timeout`` seconds per task (None: none). Returns ``(results in index order, {index: error})``."""
    if not tasks:
        return [], {}
    with LocalPool(min(max(1, workers), len(tasks)), timeout) as pool:
        return pool.map(fn, tasks, poll, on_done)


# ------------------------------------------------------------------------------------------ Ray


def check_reachable(address: str, timeout: float = 5.0) -> None:
    """Fail at once when nothing listens at a ``HOST:PORT`` Ray address (``ray.init`` would retry for
    minutes, printing only Ray's own connection warnings). ``auto`` and ``ray://`` addresses are Ray's
    to resolve and are not checked."""
    import socket

    host, sep, port = address.rpartition(":")
    if "://" in address or not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout).close()
    except OSError as exc:
        raise FsbenchError(f"no Ray cluster answers at {address} ({exc.strerror or exc}): start its head with "
                           f"`ray start --head --port={port}` and its workers with `ray start --address={address}` "
                           "(README, \"Building and running on a cluster\"), or pass --address auto on a node of "
                           "a running cluster") from exc


@contextmanager
def _ray_session(workers: int, address: str | None) -> Iterator[Any]:
    """A Ray session for the ``with`` block: joins the cluster at ``address`` or starts a local Ray.

    Ray starts a node's workers with the environment of that node's ``ray start``, not the driver's:
    on a cluster, ``FSBENCH_HOME`` (and ``RAY_AUTH_TOKEN``) must be set before ``ray start`` on every
    node, and the store root the driver passes to the tasks must be the same path everywhere (README,
    "Building and running on a cluster").

    A local Ray runs its workers at the driver's priority (``worker_niceness`` 0), as the local
    backend's workers run: Ray's default starts workers at nice 15, so on a machine with any other
    busy process they got a small share of the CPU (measured here: a 6-cell run that takes 25 s alone
    took 290-400 s beside the test suite's other process). A cluster's workers take the niceness of
    each node's ``ray start`` (``RAY_worker_niceness=0 ray start ...`` sets it there)."""
    try:
        import ray
    except ImportError as exc:
        raise FsbenchError("the ray backend needs Ray: pip install 'fsbench[ray]'") from exc
    started = False
    if not ray.is_initialized():
        if address:
            check_reachable(address)
            try:
                ray.init(address=address, log_to_driver=False)
            except (ConnectionError, RuntimeError, ValueError) as exc:  # e.g. no token, a Ray version mismatch
                raise FsbenchError(f"could not join the Ray cluster at {address}: {exc}") from exc
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False,
                     _system_config={"worker_niceness": 0})
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _one_thread_task(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a Ray worker, after :func:`one_thread_per_worker` (as a local worker runs it)."""
    one_thread_per_worker()
    return fn(*args)


def _ray_map(ray: Any, fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], in_flight: int, poll: Poll,
             on_done: OnDone, timeout: float | None) -> tuple[list[Any], dict[int, str]]:
    remote = ray.remote(num_cpus=1, max_retries=0)(_one_thread_task)
    out = _Outcomes(on_done, poll)
    queue = deque(range(len(tasks)))
    pending: dict[Any, tuple[int, float]] = {}
    try:
        while queue or pending:
            while queue and len(pending) < in_flight:
                i = queue.popleft()
                pending[remote.remote(fn, *tasks[i])] = (i, time.monotonic())
            done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in done:
                i, _ = pending.pop(ref)
                out.settle(i, functools.partial(ray.get, ref))
            if timeout:
                now = time.monotonic()
                for ref, (i, started) in list(pending.items()):
                    if now - started >= timeout:
                        ray.cancel(ref, force=True)
                        del pending[ref]
                        out.fail(i, f"timed out after {timeout:g} s (its Ray task was cancelled)")
            out.tick()
    except KeyboardInterrupt as exc:
        running = sorted(i for i, _ in pending.values())
        for ref in pending:
            ray.cancel(ref, force=True)
        stopped = exc if isinstance(exc, Interrupted) else Interrupted("SIGINT")
        stopped.running, stopped.queued = running, list(queue)
        if stopped is exc:
            raise
        raise stopped from exc
    return out.ordered()


def run_ray(fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], workers: int = 1, address: str | None = None,
            poll: Poll = None, on_done: OnDone = None, timeout: float | None = None) -> tuple[list[Any], dict[int, str]]:
    """Run ``fn(*task)`` as Ray tasks (one CPU each); same contract as :func:`run_local`."""
    with _ray_session(workers, address) as ray:
        return _ray_map(ray, fn, tasks, _ray_slots(ray, workers, address), poll, on_done, timeout)


def _ray_slots(ray: Any, workers: int, address: str | None) -> int:
    """Tasks in flight at once: the cluster's CPUs when joining one, else ``workers``."""
    if address:
        return max(1, int(ray.cluster_resources().get("CPU", workers)))
    return max(1, workers)


@contextmanager
def executor(backend: str, workers: int = 1, address: str | None = None,
             timeout: float | None = None) -> Iterator[Map]:
    """A ``map(fn, tasks, poll=None, on_done=None)`` on ``backend`` (``local`` or ``ray``) whose workers (or
    Ray session) live for the ``with`` block, so several maps share them."""
    if backend == "local":
        with LocalPool(workers, timeout) as pool:
            yield pool.map
    elif backend == "ray":
        with _ray_session(workers, address) as ray:
            slots = _ray_slots(ray, workers, address)

            def ray_map(fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], poll: Poll = None,
                        on_done: OnDone = None) -> tuple[list[Any], dict[int, str]]:
                return _ray_map(ray, fn, tasks, slots, poll, on_done, timeout)

            yield ray_map
    else:
        raise FsbenchError(f"unknown backend {backend!r}: choose local or ray")


__all__ = ["Interrupted", "LocalPool", "check_reachable", "describe_exit", "executor", "run_local", "run_ray",
           "stop_on_signals"]
