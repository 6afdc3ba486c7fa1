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
from cli_helpers import cli

from fsbench import registry
from fsbench.builder import checkpoint_steps, read_progress
from fsbench.results import CellKey, ResultsStore
from fsbench.runner import RunConfig, run
from fsbench.store import Store
from fsbench.suite import get_suite

PLUGINS = Path(__file__).parent / "plugins"
PLUGIN_DIRS = ("hostile", "spy")
PLUGIN_PACKAGES = ("fsbench_hostile_plugin", "fsbench_spy_plugin")
SUITE = get_suite("tiny")
MASS = "massinc-200-torsogeom"
TWO_VARIANTS = (MASS, "frictiondec-50-footgeom")
CLI = "from fsbench.cli import main; main()"
DIED_EXIT_3 = "worker process died (exit code 3) while running this task"


@pytest.fixture(scope="module", autouse=True)
def _plugins_on_path() -> Iterator[None]:
    """The test plugins on ``sys.path`` for this module (spawned workers inherit it), undone afterwards."""
    with pytest.MonkeyPatch.context() as mp:
        for d in PLUGIN_DIRS:
            mp.syspath_prepend(str(PLUGINS / d))
        registry.refresh()
        yield
    for mod in [m for m in sys.modules if m.split(".")[0] in PLUGIN_PACKAGES]:
        del sys.modules[mod]
    registry.refresh()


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


# ------------------------------------------------------------------------------------------ crashes and hangs


def test_a_worker_that_exits_fails_only_its_own_task(built_tiny: Any, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """``h-exit`` next to ``finetune`` on 2 workers: its cells record the exit code, the pool is rebuilt
    and every finetune cell is ok (it was 8 BrokenProcessPool errors)."""
    results = tmp_path / "exit.sqlite"
    code, out, err = cli(capsys, *run_args(built_tiny.root, results, "h-exit,finetune", TWO_VARIANTS))
    assert code == 1
    cells = cells_of(results)
    assert len(cells) == 8
    for (method, variant, shots), c in cells.items():
        if method == "finetune":
            assert c.status == "ok" and np.isfinite(c.query_loss), c.error
        else:  # the whole task died: its 0-shot cell went with it
            assert c.status == "error" and c.error == DIED_EXIT_3, c.error
            assert f"failed: h-exit Hopper/{variant} {shots}-shot seed 0: {DIED_EXIT_3}" in err
    assert "4 cells ok, 4 failed, 0 already done" in out


def test_one_worker_survives_an_exit_and_a_segfault(built_tiny: Any, tmp_path: Path) -> None:
    """With ``--workers 1`` plugin code still runs in a worker: the run outlives ``os._exit(3)`` and a
    SIGSEGV (it used to die with exit status 3 and no message)."""
    results = tmp_path / "one.sqlite"
    proc = subprocess.run([sys.executable, "-c", CLI, *run_args(built_tiny.root, results, "h-exit,h-segv,finetune",
                                                                workers=1)],
                          cwd=tmp_path, env=subprocess_env(tmp_path), capture_output=True, text=True, timeout=300,
                          check=False)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "2 cells ok, 4 failed, 0 already done" in proc.stdout
    segv = "worker process died (killed by signal 11 (SIGSEGV)) while running this task"
    for shots in (0, 1):
        assert f"failed: h-exit Hopper/{MASS} {shots}-shot seed 0: {DIED_EXIT_3}" in proc.stderr
        assert f"failed: h-segv Hopper/{MASS} {shots}-shot seed 0: {segv}" in proc.stderr
    cells = cells_of(results)
    assert all(cells[("finetune", MASS, k)].status == "ok" for k in (0, 1))


def test_hangs_time_out_and_the_run_goes_on(built_tiny: Any, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """A method sleeping in ``adapt`` or in ``pretrain`` fails its cells after ``--timeout``; the run ends
    (it used to hang forever) and the other method's cells are ok."""
    results = tmp_path / "hang.sqlite"
    timeout = 15  # the finetune tasks must fit too, on a loaded 2-core machine
    t0 = time.monotonic()
    code, out, err = cli(capsys, *run_args(built_tiny.root, results, "h-sleep,h-sleep-pretrain,finetune", (MASS,),
                                           (0, 1), 2, "--timeout", str(timeout)))
    assert time.monotonic() - t0 < 120
    assert code == 1 and "2 cells ok, 4 failed, 0 already done" in out
    cells = cells_of(results)
    hint = "; `fsbench run --timeout SECONDS` gives tasks longer (0: no limit)"
    for k in (0, 1):
        assert cells[("finetune", MASS, k)].status == "ok"
        assert cells[("h-sleep", MASS, k)].error == f"timed out after {timeout} s (its worker process was killed){hint}"
        assert cells[("h-sleep-pretrain", MASS, k)].error == (
            f"pretrain failed: timed out after {timeout} s (its worker process was killed)")
    assert f"failed: h-sleep Hopper/{MASS} 1-shot seed 0: timed out after {timeout} s" in err


def test_ray_backend_reports_a_dead_worker_and_goes_on(built_tiny: Any, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    results = tmp_path / "ray.sqlite"
    args = run_args(built_tiny.root, results, "h-exit,finetune", (MASS,), (0, 1), 2, "--backend", "ray")
    proc = subprocess.run([sys.executable, "-c", CLI, *args], cwd=tmp_path, env=subprocess_env(tmp_path),
                          capture_output=True, text=True, timeout=400, check=False)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "2 cells ok, 2 failed, 0 already done" in proc.stdout
    cells = cells_of(results)
    assert all(cells[("finetune", MASS, k)].status == "ok" for k in (0, 1))
    assert all("WorkerCrashedError" in (cells[("h-exit", MASS, k)].error or "") for k in (0, 1))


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


@pytest.mark.parametrize(("where", "swallow", "target"), [
    ("adapt", False, "query"), ("predict", True, "query"), ("pretrain", False, "results")])
def test_a_snooping_method_gets_an_integrity_error(built_tiny: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   where: str, swallow: bool, target: str) -> None:
    """``h-snoop`` opening the query trajectories of the very variant it is evaluated on (also when it
    catches the refusal), or the results store, fails the cell with an integrity error; nothing is read."""
    results = tmp_path / "snoop.sqlite"
    query = Path(Store(SUITE, built_tiny.root).file_path(SUITE.unit(f"Hopper/{MASS}"), "trajectories.npz") or "")
    path = (query if target == "query" else results).resolve()
    log = tmp_path / "snoop.log"
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("FSBENCH_SNOOP_PATH", str(path))
    monkeypatch.setenv("FSBENCH_SNOOP_LOG", str(log))
    config = RunConfig(methods=("h-snoop",), suite="tiny", shots=(0, 1), seeds=1, variants=(MASS,), workers=1,
                       results=results, store_root=str(built_tiny.root),
                       method_config={"h-snoop": {"where": where, "swallow": str(swallow).lower()}})
    summary = run(config, progress=False)
    message = f"integrity: method tried to open {path}, which plugin code may not read"
    cells = cells_of(results)
    failing = (1,) if where == "adapt" else (0, 1)  # a 0-shot cell never adapts
    assert summary["error"] == len(failing)
    for k in (0, 1):
        c = cells[("h-snoop", MASS, k)]
        if k in failing:
            assert c.status == "error" and message in (c.error or ""), c.error
            if where == "pretrain":
                assert c.error == f"pretrain failed: fsbench.sandbox.IntegrityError: {message}"
        else:
            assert c.status == "ok"
    if swallow:
        assert log.read_text().splitlines()[0] == f"{where} {path}: refused: {message}"
    assert " bytes" not in (log.read_text() if log.exists() else "")  # what a successful read logs


# ------------------------------------------------------------------------------------------ clean stops


def _stoppable_run(root: Path, results: Path) -> list[str]:
    """finetune (fast) and spy (slowed by FSBENCH_SPY_SLEEP) on two variants: 12 cells, 2 workers
    (``uninterrupted`` runs the same grid)."""
    return run_args(root, results, "finetune,spy", TWO_VARIANTS, (0, 1, 2), 2)


def _losses(results: Path) -> dict[CellKey, float]:
    with ResultsStore(results, create=False) as store:
        cells = store.cells()
    assert all(c.status == "ok" for c in cells), [c.error for c in cells if c.status != "ok"]
    return {c.key: c.query_loss for c in cells}  # type: ignore[misc]


@pytest.fixture(scope="module")
def uninterrupted(built_tiny: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[CellKey, float]:
    """The losses of the stoppable grid run without interruption (in this process's CLI)."""
    base = tmp_path_factory.mktemp("uninterrupted")
    results = base / "all.sqlite"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FSBENCH_HOME", str(base / "home"))
        summary = run(RunConfig(methods=("finetune", "spy"), suite="tiny", shots=(0, 1, 2), seeds=1,
                                variants=TWO_VARIANTS, workers=2, results=results, store_root=str(built_tiny.root)),
                      progress=False)
    assert summary["ok"] == 12
    losses = _losses(results)
    assert len(losses) == 12
    return losses


@pytest.mark.parametrize(("sig", "group"), [(signal.SIGINT, True), (signal.SIGTERM, False)])
def test_a_stopped_run_keeps_its_cells_and_resumes_to_the_same_store(
        built_tiny: Any, tmp_path: Path, uninterrupted: dict[CellKey, float], sig: signal.Signals, group: bool) -> None:
    """Ctrl-C (SIGINT to the whole session) or SIGTERM to the main process during ``--workers 2``: the run
    stops within seconds, keeps its finished cells, leaves no process behind and says how to resume;
    the resumed store equals an uninterrupted run's."""
    results = tmp_path / "stopped.sqlite"
    args = _stoppable_run(built_tiny.root, results)
    env = subprocess_env(tmp_path, FSBENCH_SPY_SLEEP="2")
    log = tmp_path / "stopped.log"
    proc = start(args, tmp_path, env, log)
    wait_until(proc, log, lambda: ok_cells(results) >= 3, "3 cells were done")
    took = stop(proc, sig, group)
    text = log.read_text()
    assert took < 10, text[-2000:]
    assert proc.returncode == 128 + sig, text[-3000:]
    assert not no_processes_left(env["FSBENCH_TEST_MARKER"]), "workers outlived the run"
    kept = _losses(results)
    assert 3 <= len(kept) < 12, "the stop did not land mid-way"
    assert f"Interrupted by {sig.name}: stopped " in text and "queued task(s) not started. The workers are stopped." in text
    assert f"Kept {len(kept)} cell(s) finished by this run ({len(kept)} ok, 0 failed) in {results}; 0 were done before; " \
           f"{12 - len(kept)} cell(s) left." in text
    assert f"Resume with: fsbench {' '.join(args)}  (finished cells are skipped)" in text
    assert "Traceback" not in text

    again = subprocess.run([sys.executable, "-c", CLI, *args], cwd=tmp_path, env={**env, "FSBENCH_SPY_SLEEP": "0"},
                           capture_output=True, text=True, timeout=300, check=False)
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"{12 - len(kept)} cells ok, 0 failed, {len(kept)} already done" in again.stdout
    assert _losses(results) == uninterrupted


def test_a_killed_driver_leaves_no_workers(built_tiny: Any, tmp_path: Path) -> None:
    """SIGKILL to the main process alone (no cleanup can run there): its workers die with it."""
    results = tmp_path / "killed.sqlite"
    env = subprocess_env(tmp_path, FSBENCH_SPY_SLEEP="2")
    log = tmp_path / "killed.log"
    proc = start(_stoppable_run(built_tiny.root, results), tmp_path, env, log)
    wait_until(proc, log, lambda: ok_cells(results) >= 1, "a cell was done")
    assert len(marked_processes(env["FSBENCH_TEST_MARKER"])) >= 3  # the driver and its two workers
    stop(proc, signal.SIGKILL, group=False)
    assert not no_processes_left(env["FSBENCH_TEST_MARKER"]), "workers outlived their killed driver"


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
    assert "Interrupted by SIGINT: the workers are stopped. 0 unit(s) built and stored; 2 in progress stopped (kept " \
           "their last checkpoint: " in text and "1 queued unit(s) not started." in text
    for key, n in steps.items():
        assert (f"{key} at {n} SAC steps" if n else f"{key} before its first checkpoint") in text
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
