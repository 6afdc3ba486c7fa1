"""Fault injection on the execution side: plugins that crash, hang or snoop, and runs or builds stopped
by Ctrl-C, SIGTERM or SIGKILL (issue 17's probes, each a test).

The misbehaving methods are the ``hostile`` test plugin (``tests/plugins/hostile``): ``h-exit``
(``os._exit(3)`` in ``adapt``), ``h-segv`` (a real segfault), ``h-sleep`` / ``h-sleep-pretrain`` and
``h-snoop`` (opens ``$FSBENCH_SNOOP_PATH``); the ``spy`` plugin's ``FSBENCH_SPY_SLEEP`` slows a run
down so that a signal lands mid-way. Runs that are signalled or that kill their own process run the
real CLI in a fresh interpreter, in a session of its own (as a terminal would run it).
"""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_helpers import cli, plugins_on_path

from fsbench.builder import checkpoint_steps, read_progress
from fsbench.results import CellKey, ResultsStore
from fsbench.store import Store
from fsbench.suite import get_suite

PLUGINS = Path(__file__).parent / "plugins"
PLUGIN_DIRS = ("hostile", "spy")
PLUGIN_PACKAGES = ("fsbench_hostile_plugin", "fsbench_spy_plugin")
SUITE = get_suite("tiny")
MASS = "massinc-200-torsogeom"
TWO_VARIANTS = (MASS, "frictiondec-50-footgeom")
SUITE_VARIANTS = tuple(v.id for v in SUITE.variants)
CLI = "from fsbench.cli import main; main()"
DIED_EXIT_3 = "worker process died (exit code 3) while running this task"


@pytest.fixture(scope="module", autouse=True)
def _plugins_on_path() -> Iterator[None]:
    with plugins_on_path(PLUGIN_DIRS, PLUGIN_PACKAGES):
        yield


def run_args(root: Path, results: Path, methods: str, variants: tuple[str, ...] = (MASS,),
             shots: tuple[int, ...] = (0, 1), workers: int = 2, *extra: str) -> list[str]:
    return ["run", "--method", methods, "--suite", "tiny", "--shots", ",".join(map(str, shots)), "--seeds", "1",
            "--variants", ",".join(variants), "--workers", str(workers), "--results", str(results), "--root", str(root),
            *extra]


def cells_of(results: Path) -> dict[tuple[str, str, int], Any]:
    with ResultsStore(results, create=False) as store:
        return {(c.key.method, c.key.variant, c.key.shots): c for c in store.cells()}


def subprocess_env(tmp_path: Path, **extra: str) -> dict[str, str]:
    """This process's environment with the plugins on PYTHONPATH, a private data home and a marker that
    every process of the run inherits (how :func:`marked_processes` finds them)."""
    path = os.pathsep.join([*(str(PLUGINS / d) for d in PLUGIN_DIRS), *filter(None, [os.environ.get("PYTHONPATH")])])
    return {**os.environ, "PYTHONPATH": path, "FSBENCH_HOME": str(tmp_path / "home"),
            "FSBENCH_TEST_MARKER": uuid.uuid4().hex, **extra}


def marked_processes(marker: str) -> list[int]:
    """Live processes (not zombies) whose environment carries ``FSBENCH_TEST_MARKER=marker``."""
    found = []
    needle = f"FSBENCH_TEST_MARKER={marker}".encode()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if needle in (entry / "environ").read_bytes().split(b"\0"):
                state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
                if state != "Z":
                    found.append(int(entry.name))
        except OSError:
            continue
    return found


def no_processes_left(marker: str, within: float = 5.0) -> list[int]:
    deadline = time.monotonic() + within
    while (left := marked_processes(marker)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


def ok_cells(results: Path) -> int:
    try:
        with sqlite3.connect(results, timeout=5) as conn:
            return int(conn.execute("SELECT count(*) FROM cells WHERE status = 'ok'").fetchone()[0])
    except sqlite3.Error:  # not created yet
        return 0


def start(args: list[str], cwd: Path, env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    """``fsbench ARGS`` in a fresh interpreter and a session of its own, output to ``log`` (a file: an
    unread pipe could fill up and stall it)."""
    with log.open("w") as fh:
        return subprocess.Popen([sys.executable, "-c", CLI, *args], cwd=cwd, env=env, stdout=fh, stderr=fh,
                                start_new_session=True)


def wait_until(proc: subprocess.Popen[bytes], log: Path, ready: Any, what: str, timeout: float = 240) -> None:
    deadline = time.monotonic() + timeout
    while not ready():
        if proc.poll() is not None:
            pytest.fail(f"it ended before {what}: {log.read_text()[-3000:]}")
        assert time.monotonic() < deadline, f"not {what} within {timeout} s: {log.read_text()[-3000:]}"
        time.sleep(0.05)


def stop(proc: subprocess.Popen[bytes], sig: signal.Signals, group: bool) -> float:
    """Send ``sig`` (to the whole session, as a terminal's Ctrl-C does, or to the main process only);
    returns how long the process took to exit."""
    t0 = time.monotonic()
    if group:
        os.killpg(proc.pid, sig)
    else:
        os.kill(proc.pid, sig)
    try:
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return time.monotonic() - t0


# ------------------------------------------------------------------------------------------ the supervisor


def _task(kind: str, arg: Any = None) -> Any:
    """A worker task for the backend tests (module-level, so spawned workers can unpickle it).

    Unpickling it imports this module in every worker the pool (re)starts, so the module imports
    nothing that pulls in torch (``fsbench.runner`` is imported by the tests that run tasks): torch's
    ~3 s of CPU per worker start was most of what the pool tests cost."""
    if kind == "exit":
        os._exit(arg)
    if kind == "segv":
        import ctypes

        ctypes.string_at(0)
    if kind == "sleep":
        Path(arg).write_text(str(os.getpid()))
        time.sleep(600)
    if kind == "raise":
        raise ValueError("boom")
    if kind == "env":  # what the worker sees of the driver: an environment variable, its parent, torch loaded
        return os.environ.get(arg), os.getppid(), {"torch", "torch._dynamo"} <= set(sys.modules)  # preloaded
    if kind == "threads":  # the BLAS / OpenMP pools loaded in this worker, and their sizes
        import numpy  # noqa: F401 - loaded with fsbench already; named so the check cannot pass on an empty list
        from threadpoolctl import threadpool_info

        return [(p["internal_api"], p["num_threads"]) for p in threadpool_info()]
    return arg * 2


def test_the_pool_attributes_each_death_and_hang_to_its_own_task() -> None:
    """The local backend on its own: a task that exits, segfaults, hangs or raises fails alone, with its
    cause, and the other tasks (queued behind them on the same two workers) all succeed."""
    from fsbench.backends import run_local

    tasks = [("ok", 1), ("exit", 3), ("ok", 2), ("segv",), ("ok", 3), ("sleep", os.devnull), ("raise",), ("ok", 4)]
    seen: list[int] = []
    t0 = time.monotonic()
    results, failed = run_local(_task, tasks, workers=2, timeout=4, on_done=lambda i, r, e: seen.append(i))
    assert time.monotonic() - t0 < 60
    assert results == [2, 4, 6, 8] and sorted(seen) == list(range(len(tasks)))
    assert failed == {1: DIED_EXIT_3, 3: "worker process died (killed by signal 11 (SIGSEGV)) while running this task",
                      5: "timed out after 4 s (its worker process was killed)", 6: "ValueError: boom"}


@pytest.mark.parametrize("start", ["forkserver", "spawn"])
def test_a_script_without_a_main_guard_is_told_why_its_workers_die(tmp_path: Path, start: str) -> None:
    """Workers import the script that started them (spawned ones, and forked ones as multiprocessing
    prepares them): one that calls fsbench at its top level (no ``if __name__ == "__main__":``) kills each
    worker before its task begins. The task's error says so, instead of a bare "died while running this task"."""
    script = tmp_path / "unguarded.py"
    script.write_text("from fsbench.backends import run_local\n"
                      "print('FAILED', run_local(abs, [(-1,)])[1][0])\n")
    out = subprocess.run([sys.executable, str(script)], check=True, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "FSBENCH_WORKER_START": start})
    line = next(x for x in out.stdout.splitlines() if x.startswith("FAILED"))
    assert "before it began this task" in line and 'if __name__ == "__main__":' in line, out.stdout


def test_forked_workers_see_the_drivers_environment_as_it_is_now(monkeypatch: pytest.MonkeyPatch) -> None:
    """Workers fork from a server that imported torch once (``fsbench.backends.worker_context``), and the
    server is started by the first pool: a second pool's workers still see what the driver set since
    (an environment variable, as tests set ``FSBENCH_HOME``), have torch (and TorchDynamo, which torch.optim imports) loaded before their task, and
    their parent is the server, not the driver. ``FSBENCH_WORKER_START=spawn`` spawns them instead, and
    an unknown value is refused by name."""
    from fsbench.backends import run_local
    from fsbench.errors import FsbenchError

    monkeypatch.delenv("FSBENCH_WORKER_START", raising=False)
    first, failed = run_local(_task, [("env", "FSBENCH_TEST_LATER")])
    assert failed == {} and first[0][0] is None
    monkeypatch.setenv("FSBENCH_TEST_LATER", "set after the server started")
    (value, parent, torch_loaded), = run_local(_task, [("env", "FSBENCH_TEST_LATER")])[0]
    assert value == "set after the server started" and torch_loaded and parent != os.getpid()
    assert parent == first[0][1]  # the same server forked both pools' workers
    monkeypatch.setenv("FSBENCH_WORKER_START", "spawn")
    (value, parent, _), = run_local(_task, [("env", "FSBENCH_TEST_LATER")])[0]
    assert value == "set after the server started" and parent == os.getpid()
    monkeypatch.setenv("FSBENCH_WORKER_START", "fork")
    with pytest.raises(FsbenchError, match="FSBENCH_WORKER_START='fork': expected 'forkserver' or 'spawn'"):
        run_local(_task, [("ok", 1)])


def test_pool_workers_run_one_blas_thread_each() -> None:
    """Every worker's BLAS / OpenMP pools have one thread (:func:`fsbench.backends.one_thread_per_worker`):
    with NumPy's default of one OpenBLAS thread per core, two workers' rollouts ran 2.3x slower than one's."""
    from fsbench.backends import run_local

    results, failed = run_local(_task, [("threads",), ("threads",)], workers=2)
    assert failed == {}
    for pools in results:
        assert any(api == "openblas" for api, _ in pools), pools  # NumPy's OpenBLAS is loaded and seen
        assert all(n == 1 for _, n in pools), pools


@pytest.mark.xdist_group("ray")
def test_ray_workers_run_at_the_drivers_priority_like_local_workers() -> None:
    """A local Ray's workers run at the driver's niceness, as the local pool's do. Ray's default, 15,
    left them a few per cent of a core beside any other busy process (the test suite's second process
    made a 25 s Ray run take 290-400 s)."""
    pytest.importorskip("ray")
    from fsbench.backends import run_local, run_ray

    results, failed = run_ray(os.nice, [(0,)], workers=1)  # os.nice(0): the worker's niceness
    assert failed == {}
    assert results == [os.nice(0)] == run_local(os.nice, [(0,)])[0]


def test_ctrl_c_stops_the_pool_at_once(tmp_path: Path) -> None:
    """A KeyboardInterrupt in the driver kills the busy workers (no waiting for their tasks), reports
    which tasks ran and which never started, and leaves no worker alive."""
    import threading

    from fsbench.backends import Interrupted, run_local

    pids = [tmp_path / f"pid{i}" for i in range(4)]

    def interrupt_when_both_run() -> None:
        deadline = time.monotonic() + 120
        while sum(p.exists() for p in pids) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)

    # Python's own Ctrl-C handler, even where this process inherited SIGINT ignored (a shell starts
    # background jobs that way, and Python then leaves it ignored).
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Thread(target=interrupt_when_both_run, daemon=True).start()
        t0 = time.monotonic()
        with pytest.raises(Interrupted) as info:
            run_local(_task, [("sleep", str(p)) for p in pids], workers=2)
        stopped = time.monotonic()
    finally:
        signal.signal(signal.SIGINT, previous)
    assert (info.value.signal, info.value.running, info.value.queued) == ("SIGINT", [0, 1], [2, 3])
    assert stopped - t0 < 120
    for pid in (int(p.read_text()) for p in pids[:2]):
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)  # reaped: not even a zombie is left
    assert not pids[2].exists() and not pids[3].exists()


# ------------------------------------------------------------------------------------------ crashes and hangs


def test_crashing_and_hanging_methods_fail_only_their_own_cells(built_tiny: Any, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    """``h-exit`` (``os._exit(3)`` in adapt) and ``h-sleep`` (sleeps in adapt) next to ``finetune`` on 2
    workers: their cells record the exit code and the timeout, the pool is rebuilt, the run ends and
    every finetune cell is ok (it used to be BrokenProcessPool errors, and a hang forever)."""
    results = tmp_path / "crash.sqlite"
    timeout = 10  # the finetune tasks must fit too, on a loaded 2-core machine
    code, out, err = cli(capsys, *run_args(built_tiny.root, results, "h-exit,h-sleep,finetune", TWO_VARIANTS, (0, 1), 2,
                                           "--timeout", str(timeout)))
    assert code == 1 and "4 cells ok, 8 failed, 0 already done" in out
    timed_out = (f"timed out after {timeout} s (its worker process was killed); `fsbench run --timeout SECONDS` gives "
                 "tasks longer (0: no limit)")
    for (method, variant, shots), c in cells_of(results).items():
        if method == "finetune":
            assert c.status == "ok" and np.isfinite(c.query_loss), c.error
        else:  # the whole task died: its 0-shot cell went with it
            expected = DIED_EXIT_3 if method == "h-exit" else timed_out
            assert c.status == "error" and c.error == expected, c.error
            assert f"failed: {method} Hopper/{variant} {shots}-shot seed 0: {expected}" in err


def test_one_worker_survives_a_crash_a_segfault_and_a_hung_pretraining(built_tiny: Any, tmp_path: Path) -> None:
    """With ``--workers 1`` plugin code still runs in a worker: the run outlives ``os._exit(3)`` (it used
    to die with exit status 3 and no message), a SIGSEGV and a pretraining that hangs; and no plugin
    code (``h-where``'s module import and constructor) ever runs in the driver process."""
    results = tmp_path / "one.sqlite"
    where = tmp_path / "where.log"
    args = run_args(built_tiny.root, results, "h-exit,h-segv,h-sleep-pretrain,h-where,finetune", (MASS,), (0, 1), 1,
                    "--timeout", "10")
    with subprocess.Popen([sys.executable, "-c", CLI, *args], cwd=tmp_path, text=True,
                          env=subprocess_env(tmp_path, FSBENCH_WHERE_LOG=str(where)),
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE) as driver:
        out, err = driver.communicate(timeout=300)
    proc = subprocess.CompletedProcess(driver.args, driver.returncode, out, err)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "4 cells ok, 6 failed, 0 already done" in proc.stdout
    ran = [line.split() for line in where.read_text().splitlines()]
    assert {what for what, _ in ran} == {"import", "init"}
    assert str(driver.pid) not in {pid for _, pid in ran}, "plugin code ran in the driver process"
    segv = "worker process died (killed by signal 11 (SIGSEGV)) while running this task"
    hung = "pretrain failed: timed out after 10 s (its worker process was killed)"
    for shots in (0, 1):
        assert f"failed: h-exit Hopper/{MASS} {shots}-shot seed 0: {DIED_EXIT_3}" in proc.stderr
        assert f"failed: h-segv Hopper/{MASS} {shots}-shot seed 0: {segv}" in proc.stderr
        assert f"failed: h-sleep-pretrain Hopper/{MASS} {shots}-shot seed 0: {hung}" in proc.stderr
    cells = cells_of(results)
    assert all(cells[("finetune", MASS, k)].status == "ok" for k in (0, 1))


@pytest.mark.xdist_group("ray")
@pytest.mark.slow  # Ray's start-up: ~20 s on 2 cores
def test_ray_backend_reports_a_dead_worker_and_goes_on(built_tiny: Any, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    results = tmp_path / "ray.sqlite"
    args = run_args(built_tiny.root, results, "h-exit,h-sleep,finetune", (MASS,), (0, 1), 2, "--backend", "ray",
                    "--timeout", "20")
    proc = subprocess.run([sys.executable, "-c", CLI, *args], cwd=tmp_path, env=subprocess_env(tmp_path),
                          capture_output=True, text=True, timeout=400, check=False)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "2 cells ok, 4 failed, 0 already done" in proc.stdout
    cells = cells_of(results)
    assert all(cells[("finetune", MASS, k)].status == "ok" for k in (0, 1))
    assert all("WorkerCrashedError" in (cells[("h-exit", MASS, k)].error or "") for k in (0, 1))
    assert all((cells[("h-sleep", MASS, k)].error or "").startswith("timed out after 20 s (its Ray task was cancelled)")
               for k in (0, 1))


# ------------------------------------------------------------------------------------------ integrity


SANDBOX_PROBE = r"""
import json, os, sqlite3, sys
from fsbench.sandbox import IntegrityError, enforcing, harness_code, plugin_code, policy_for

root, results, allowed, outside = sys.argv[1:5]
query = os.path.join(root, "Hopper", "v", "trajectories.npz")
link = os.path.join(outside, "link.npz")
os.symlink(query, link)
out = {}

def relative():
    os.chdir(os.path.dirname(query))
    open("trajectories.npz", "rb")

def suspended():
    with harness_code():
        open(query, "rb").close()

def swallowed():
    try:
        open(query, "rb")
    except OSError:
        pass  # the cell must fail anyway, when control comes back to the harness

def attempt(name, fn, guarded=True):
    cwd = os.getcwd()
    try:
        if guarded:
            with plugin_code():
                fn()
        else:
            fn()
        out[name] = "ok"
    except IntegrityError as exc:
        out[name] = str(exc)
    os.chdir(cwd)

with enforcing(policy_for([root], [results], [allowed])):
    attempt("harness", lambda: open(query, "rb").read(), guarded=False)
    attempt("open", lambda: open(query, "rb"))
    attempt("os.open", lambda: os.open(query, os.O_RDONLY))
    attempt("listdir", lambda: os.listdir(os.path.dirname(query)))
    attempt("symlink", lambda: open(link, "rb"))
    attempt("sqlite", lambda: sqlite3.connect(results))
    attempt("wal", lambda: open(results + "-wal", "rb"))
    attempt("allowed", lambda: open(os.path.join(allowed, "mine.bin"), "wb").close())
    attempt("outside", lambda: open(os.path.join(outside, "free.bin"), "wb").close())
    attempt("suspended", suspended)
    attempt("relative", relative)
    attempt("swallowed", swallowed)
with enforcing(None):
    attempt("no policy", lambda: open(query, "rb").close())
print(json.dumps(out))
"""


def test_the_audit_hook_refuses_what_the_policy_denies(tmp_path: Path) -> None:
    import json

    tmp_path = tmp_path.resolve()  # the hook reports paths with symlinks resolved
    root, allowed, outside = tmp_path / "store", tmp_path / "store" / "cache" / "mine.d", tmp_path / "free"
    for d in (root / "Hopper" / "v", allowed, outside):
        d.mkdir(parents=True)
    query = root / "Hopper" / "v" / "trajectories.npz"
    query.write_bytes(b"secret")
    results = tmp_path / "results.sqlite"
    results.write_bytes(b"")
    proc = subprocess.run([sys.executable, "-c", SANDBOX_PROBE, str(root), str(results), str(allowed), str(outside)],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    refused = "integrity: method tried to open {}{}, which plugin code may not read"
    assert out.pop("harness") == out.pop("allowed") == out.pop("outside") == out.pop("suspended") == "ok"
    assert out.pop("no policy") == "ok"
    assert out.pop("listdir") == refused.format(query.parent, " (os.listdir)")
    assert out.pop("sqlite") == refused.format(results, " (sqlite3.connect)")
    assert out.pop("wal") == refused.format(f"{results}-wal", "")
    assert out == {k: refused.format(query, "") for k in ("open", "os.open", "symlink", "relative", "swallowed")}


def test_snooping_methods_get_integrity_errors(built_tiny: Any, tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """Methods that open the query trajectories of the very variant they are evaluated on (in ``adapt``;
    in ``predict``, catching the refusal) or the results store (in ``pretrain``) fail with an integrity
    error naming the file; nothing is read, and the rest of the run is unaffected."""
    from fsbench.runner import RunConfig, run

    results = tmp_path / "snoop.sqlite"
    query = Path(Store(SUITE, built_tiny.root).file_path(SUITE.unit(f"Hopper/{MASS}"), "trajectories.npz") or "")
    query, store = query.resolve(), results.resolve()
    log = tmp_path / "snoop.log"
    for name, value in (("FSBENCH_HOME", tmp_path / "home"), ("FSBENCH_SNOOP_QUERY", query),
                        ("FSBENCH_SNOOP_RESULTS", store), ("FSBENCH_SNOOP_LOG", log)):
        monkeypatch.setenv(name, str(value))
    config = RunConfig(methods=("h-snoop", "h-snoop-sly", "h-snoop-results", "finetune"), suite="tiny", shots=(0, 1),
                       seeds=1, variants=(MASS,), workers=2, results=results, store_root=str(built_tiny.root))
    summary = run(config, progress=False)
    assert (summary["ok"], summary["error"]) == (2, 6)
    cells = cells_of(results)

    def refused(path: Path) -> str:
        return f"integrity: method tried to open {path}, which plugin code may not read"

    for k in (0, 1):  # 0-shot tasks adapt too (on an empty support), so the snooping adapt fails both
        assert cells[("h-snoop", MASS, k)].status == "error"
        assert (cells[("h-snoop", MASS, k)].error or "").endswith(f"fsbench.sandbox.IntegrityError: {refused(query)}")
    for k in (0, 1):
        assert (cells[("h-snoop-sly", MASS, k)].error or "").endswith(f"fsbench.sandbox.IntegrityError: {refused(query)}")
        assert cells[("h-snoop-results", MASS, k)].error == (
            f"pretrain failed: fsbench.sandbox.IntegrityError: {refused(store)}")
        assert cells[("finetune", MASS, k)].status == "ok"
    attempts = log.read_text().splitlines()  # only the sly one lives to log its (refused) attempts
    assert attempts and all(line == f"SlySnoop predict {query}: refused: {refused(query)}" for line in attempts)


# ------------------------------------------------------------------------------------------ clean stops


STOP_METHODS, STOP_SHOTS = ("finetune", "spy"), (0, 1, 2)
"""The grid the stop tests interrupt: finetune (fast) and spy (slowed down by ``FSBENCH_SPY_SLEEP``)
on every tiny variant, 24 cells in 8 evaluation tasks (every cell is one adapt, 0-shot included, and
each of the spy's sleeps; measured stops kept 12, then 15, then 18 cells)."""


def _stoppable_args(root: Path, results: Path) -> list[str]:
    return run_args(root, results, ",".join(STOP_METHODS), SUITE_VARIANTS, STOP_SHOTS, 2)


def _losses(results: Path) -> dict[CellKey, float]:
    with ResultsStore(results, create=False) as store:
        cells = store.cells()
    assert all(c.status == "ok" for c in cells), [c.error for c in cells if c.status != "ok"]
    return {c.key: c.query_loss for c in cells}  # type: ignore[misc]


def _stop_mid_way(args: list[str], tmp_path: Path, env: dict[str, str], results: Path, sig: signal.Signals,
                  group: bool, name: str) -> tuple[int, str]:
    """Start the run, wait until 3 more cells than before are done, send ``sig``; returns (cells kept, output)."""
    before = ok_cells(results)
    log = tmp_path / f"{name}.log"
    proc = start(args, tmp_path, env, log)
    wait_until(proc, log, lambda: ok_cells(results) >= before + 3, f"{name}: 3 more cells were done")
    took = stop(proc, sig, group)
    text = log.read_text()
    assert took < 10, f"{name}: took {took:.1f} s to stop: {text[-2000:]}"
    assert proc.returncode == (128 + sig if sig != signal.SIGKILL else -sig), text[-3000:]
    assert not no_processes_left(env["FSBENCH_TEST_MARKER"]), f"{name}: workers outlived the run"
    kept = len(_losses(results))
    assert before + 3 <= kept < 24, f"{name}: the stop did not land mid-way"
    return kept, text


def test_stopped_runs_keep_their_cells_and_resume_to_the_uninterrupted_store(built_tiny: Any, tmp_path: Path) -> None:
    """``fsbench run --workers 2`` stopped three times: Ctrl-C (SIGINT to its whole session, as a
    terminal sends it), SIGTERM to the main process only, and SIGKILL to the main process only. Each
    time it stops within seconds, keeps every finished cell and leaves no process behind; the first
    two say what they kept and how to resume. The final rerun completes the grid, and its store equals
    an uninterrupted run's (same cells, same query losses)."""
    from fsbench.runner import RunConfig, run

    results = tmp_path / "stopped.sqlite"
    args = _stoppable_args(built_tiny.root, results)
    # The spy's adapts sleep 2 s each and take turns across the two workers, so two spy tasks finish
    # at least 2 s apart and each stop lands between two of them (a fast machine once finished the
    # last two tasks together, in parallel, before the SIGKILL landed).
    env = subprocess_env(tmp_path, FSBENCH_SPY_SLEEP="2", FSBENCH_SPY_LOCK=str(tmp_path / "spy.lock"))
    resume = f"Resume with: fsbench {' '.join(args)}  (finished cells are skipped)"
    done = 0
    for sig, group, name in ((signal.SIGINT, True, "ctrl-c"), (signal.SIGTERM, False, "sigterm")):
        kept, text = _stop_mid_way(args, tmp_path, env, results, sig, group, name)
        assert f"Interrupted by {sig.name}: stopped " in text, text[-3000:]
        assert "queued task(s) not started. The workers are stopped." in text
        assert (f"Kept {kept - done} cell(s) finished by this run ({kept - done} ok, 0 failed) in {results}; "
                f"{done} were done before; {24 - kept} cell(s) left.") in text
        assert resume in text and "Traceback" not in text
        done = kept
    done, _ = _stop_mid_way(args, tmp_path, env, results, signal.SIGKILL, False, "sigkill")

    again = subprocess.run([sys.executable, "-c", CLI, *args], cwd=tmp_path, env={**env, "FSBENCH_SPY_SLEEP": "0"},
                           capture_output=True, text=True, timeout=300, check=False)
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"{24 - done} cells ok, 0 failed, {done} already done" in again.stdout

    reference = tmp_path / "uninterrupted.sqlite"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FSBENCH_HOME", str(tmp_path / "home-uninterrupted"))
        summary = run(RunConfig(methods=STOP_METHODS, suite="tiny", shots=STOP_SHOTS, seeds=1,
                                variants=SUITE_VARIANTS, workers=2, results=reference,
                                store_root=str(built_tiny.root)), progress=False)
    assert summary["ok"] == 24
    assert _losses(results) == _losses(reference)


def test_a_stopped_build_keeps_its_checkpoints_and_resumes(built_tiny: Any, tmp_path: Path) -> None:
    """Ctrl-C during ``fsbench data build --workers 2`` with three units to build: both workers stop at
    once, the unit that reached a checkpoint keeps it, the queued unit is never started, and the same
    command resumes and completes the build."""
    root = built_tiny.copy(tmp_path / "tiny")
    todo = [SUITE.unit(f"Hopper/{v}") for v in ("massinc-200-torsogeom", "jointdec-50-thighjoint",
                                                 "lengthdec-50-footgeom")]
    for unit in todo:
        shutil.rmtree(root / unit.key)
    store = Store(SUITE, root)
    args = ["data", "build", "--suite", "tiny", "--root", str(root), "--workers", "2", "--no-progress"]
    env = subprocess_env(tmp_path)
    log = tmp_path / "build.log"
    proc = start(args, tmp_path, env, log)
    wait_until(proc, log, lambda: any(checkpoint_steps(store, u) > 0 for u in todo[:2]), "a unit checkpointed")
    took = stop(proc, signal.SIGINT, group=True)
    text = log.read_text()
    assert took < 10 and proc.returncode == 130, text[-3000:]
    assert not no_processes_left(env["FSBENCH_TEST_MARKER"]), "workers outlived the build"
    steps = {u.key: checkpoint_steps(store, u) for u in todo[:2]}
    assert max(steps.values()) >= 200
    assert read_progress(store, todo[2]) is None and store.manifest(todo[2]) is None  # never started
    assert "Interrupted by SIGINT: the workers are stopped. 0 unit(s) built and stored; 2 in progress stopped (" in text
    assert "1 queued unit(s) not started." in text
    for key, n in steps.items():
        assert (f"{key}: resumes from its checkpoint at {n} SAC steps" if n else f"{key}: no checkpoint yet, starts over") \
            in text
    assert f"Resume with: fsbench {' '.join(args)}  (finished units are skipped; SAC resumes from its checkpoint)" in text

    again = subprocess.run([sys.executable, "-c", CLI, *args], cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=600, check=False)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert "3 built, 2 skipped (already complete), 0 failed" in again.stdout
    for key, n in steps.items():
        manifest = store.manifest(SUITE.unit(key))
        assert manifest is not None
        assert manifest["training"]["resumed_from"] == ([n] if n else [])
    assert store.verify() == []
