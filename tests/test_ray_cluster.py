"""``fsbench data build`` and ``fsbench run`` on a real multi-process Ray cluster, with a worker node killed mid-task.

The cluster is two Ray nodes on this machine, each its own ``ray start`` in its own session: a head
(``--head``, 1 CPU) and a worker node (``--address``, 1 CPU). A node is killed the way a machine dies:
SIGKILL to every process of its session (raylet, agents, the Ray workers running our tasks). The
drivers are the real CLI in subprocesses (``--backend ray --address HOST:PORT``), so the tasks run in
Ray's worker processes, never in the test.

What must hold (issue #15, "Scale-out on a real cluster"):

- a build whose worker node dies mid-SAC reports that unit as failed and stores the others (the cluster
  builds two units, one per node; the rest of the store is the session's ``built_tiny``, which the build
  skips as complete); the same command then resumes the unit from its SAC checkpoint
  (``training.resumed_from``), and the store ends with every unit once, ``fsbench data verify`` clean
  and no build leftovers in ``_work``;
- a run whose worker node dies mid-task records that task's cells as errors; the same command then
  redoes exactly those cells (no duplicate rows), and every loss equals the local backend's.

Ray 2.61 requires token authentication: every node and driver gets the same ``RAY_AUTH_TOKEN``. The
ports Ray would otherwise fix (GCS 6379, client server 10001, dashboard 8265, dashboard agent 52365)
are picked free, so two test sessions on one machine do not collide. Tear-down kills both sessions
even when a test fails. It runs by default; deselect it with ``-m 'not slow and not ray_cluster'`` (the
``-m`` given replaces the default ``not slow``).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("ray")

pytestmark = [
    pytest.mark.ray_cluster,
    pytest.mark.xdist_group("ray"),  # with pytest -n: Ray's tests run one after another in one worker
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="kills node processes through /proc"),
    pytest.mark.skipif(shutil.which("ray") is None and not (Path(sys.executable).parent / "ray").exists(),
                       reason="the ray CLI is not installed"),
]

RAY = str(Path(sys.executable).parent / "ray") if (Path(sys.executable).parent / "ray").exists() else "ray"
CLI = "from fsbench.cli import main; main()"
SUITE = "tiny"
SPY_PLUGIN = Path(__file__).parent / "plugins" / "spy"
CHECKPOINT_EVERY = 200
"""tiny's ``[sac] checkpoint_every`` (of 400 steps): a unit whose checkpoint says 200 is mid-SAC."""
TO_BUILD = ("Hopper/massinc-200-torsogeom", "Hopper/jointdec-50-thighjoint")
"""The units the cluster builds: the others are copied from the session's ``built_tiny`` (the build skips
them), so the cluster trains SAC for one unit per node (the head's and the worker node's) instead of the
whole suite, and the kill still lands in one of them: one task per node, as two 1-CPU nodes run two."""
RUN_SHOTS = (1, 10)
SPY_SLEEP_S = 1.0
"""The spy method (tests/plugins/spy) sleeps this long in every ``adapt`` and then writes a record: a record
from a Ray worker of the worker node means that its task is between its 1-shot and its 10-shot adapt, with
a second ``SPY_SLEEP_S`` to go, so a kill a few tens of ms later lands inside the task."""


# ------------------------------------------------------------------------------------------ the cluster


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def session_of(pid: int) -> int | None:
    """The session id of ``pid`` (``/proc/<pid>/stat`` field 6), None if it is gone or a zombie."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if fields[0] == "Z" else int(fields[3])


def session_processes(sid: int) -> list[int]:
    """Live processes of session ``sid``: a node's raylet, agents and Ray workers."""
    return [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit() and session_of(int(p.name)) == sid]


def cpu_seconds(pid: int) -> float:
    """CPU time of ``pid`` and of the children it has reaped (utime + stime + cutime + cstime), 0 if gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return 0.0
    return sum(int(f) for f in fields[11:15]) / os.sysconf("SC_CLK_TCK")


def proc_title(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
    except OSError:
        return ""


class Node:
    """One Ray node: the session (``sid``) its ``ray start`` opened, which holds all of the node's processes."""

    def __init__(self, sid: int):
        self.sid = sid
        self.cpu_s = 0.0
        """CPU seconds the node's processes had used when :meth:`kill` ended them (its tasks included)."""

    def processes(self) -> list[int]:
        return session_processes(self.sid)

    def kill(self) -> list[str]:
        """SIGKILL every process of the node's session until none is left; returns what was killed."""
        killed: list[str] = []
        deadline = time.monotonic() + 30
        while (pids := self.processes()) and time.monotonic() < deadline:
            for pid in pids:
                title = proc_title(pid)
                self.cpu_s += cpu_seconds(pid)
                try:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(f"{pid} {os.path.basename(title)}")
                except ProcessLookupError:
                    pass
            time.sleep(0.2)
        return killed


class Cluster:
    """A Ray head and worker nodes on this machine, sharing one token, temp dir and data home."""

    def __init__(self, base: Path):
        self.base = base
        # Ray's session dirs and sockets: its own (nothing shared with another Ray on this machine), and short,
        # since a Unix socket path may not exceed 107 bytes and pytest's temp paths are long.
        self.temp = Path(tempfile.mkdtemp(prefix="fsray-", dir="/tmp"))
        self.home = base / "home"
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.spy_dir = base / "spy"
        # Every node and driver: the token, the data home, and the spy plugin (its records and its sleep).
        self.env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0",
                    "FSBENCH_HOME": str(self.home), "PYTHONUNBUFFERED": "1",
                    "PYTHONPATH": os.pathsep.join([str(SPY_PLUGIN), *filter(None, [os.environ.get("PYTHONPATH")])]),
                    "FSBENCH_SPY_DIR": str(self.spy_dir), "FSBENCH_SPY_SLEEP": str(SPY_SLEEP_S)}
        # The GCS marks a node dead after this many failed health checks, one a second: a killed raylet
        # refuses the check at once, so its tasks fail after ~3 s instead of the default ~15 s (5 x 3 s); a
        # live but busy raylet still has the default 10 s to answer each check.
        self.head_env = {**self.env, "RAY_health_check_period_ms": "1000", "RAY_health_check_failure_threshold": "3"}
        self.nodes: list[Node] = []
        self.workers: list[Node] = []

    def _start(self, args: list[str], name: str, env: dict[str, str]) -> Node:
        common = ["--num-cpus=1", "--object-store-memory=80000000", "--disable-usage-stats",
                  f"--temp-dir={self.temp}", f"--dashboard-agent-listen-port={free_port()}"]
        t0 = time.monotonic()
        node = start_node([*args, *common], env, self.base / f"{name}.log")
        print(f"\n{name} node up in {time.monotonic() - t0:.1f} s")
        self.nodes.append(node)
        return node

    def start_head(self) -> None:
        self._start(["--head", f"--port={self.port}", "--include-dashboard=false",
                     f"--ray-client-server-port={free_port()}", f"--dashboard-port={free_port()}"], "head", self.head_env)

    def add_worker(self) -> Node:
        node = self._start([f"--address={self.address}"], f"worker{len(self.workers)}", self.env)
        self.workers.append(node)
        return node

    def stop(self) -> None:
        for node in reversed(self.nodes):
            node.kill()
        shutil.rmtree(self.temp, ignore_errors=True)
        import resource

        drivers = resource.getrusage(resource.RUSAGE_CHILDREN)
        print(f"\nCPU time: Ray nodes {sum(n.cpu_s for n in self.nodes):.0f} s, drivers and ray start "
              f"{drivers.ru_utime + drivers.ru_stime:.0f} s")


def start_node(args: list[str], env: dict[str, str], log: Path) -> Node:
    """``ray start ARGS`` (it returns once the node is up; the node's processes stay in its session)."""
    with log.open("ab") as out:
        proc = subprocess.Popen([RAY, "start", *args], env=env, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            code = proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            code = None
    node = Node(proc.pid)  # start_new_session: the session id is the ray start process's pid
    if code != 0:
        node.kill()
        raise RuntimeError(f"ray start {' '.join(args)} failed ({code}):\n{log.read_text()[-3000:]}")
    return node


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    c = Cluster(tmp_path_factory.mktemp("cluster"))
    try:
        c.start_head()
        c.add_worker()
        yield c
    finally:
        c.stop()


# ------------------------------------------------------------------------------------------ helpers


def fsbench(cluster: Cluster, *args: str, env: dict[str, str] | None = None,
            timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", CLI, *args], cwd=cluster.base, env={**cluster.env, **(env or {})},
                          capture_output=True, text=True, timeout=timeout, check=False)


def background(cluster: Cluster, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", CLI, *args], cwd=cluster.base, env=cluster.env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def wait_for(what: str, predicate, driver: subprocess.Popen[str], timeout: float = 120):  # type: ignore[no-untyped-def]
    """Poll ``predicate()`` every 50 ms until it returns something truthy; fail if the driver ends first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = predicate()
        if found:
            return found
        if driver.poll() is not None:
            out, err = driver.communicate()
            pytest.fail(f"the driver ended (exit {driver.returncode}) before {what}:\n{out[-2000:]}\n{err[-3000:]}")
        time.sleep(0.05)
    pytest.fail(f"timed out waiting for {what}")


def read_json(path: Path) -> dict | None:  # type: ignore[type-arg]
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def unit_dirs(root: Path) -> list[str]:
    """``Env/unit`` of every unit directory in the store (a manifest in it)."""
    return sorted(str(p.parent.relative_to(root)) for p in root.glob("*/*/manifest.json"))


def seed_store(built_tiny: Any, root: Path, leave_out: tuple[str, ...] = ()) -> None:
    """``root``: a copy of the session's built ``tiny`` without the units ``leave_out`` (for the cluster to build)."""
    built_tiny.copy(root)
    for key in leave_out:
        shutil.rmtree(root / key)


def cell_rows(results: Path) -> list[tuple[str, str, int, int, str, float | None]]:
    with sqlite3.connect(results) as db:
        return db.execute("SELECT method, variant, shots, seed, status, query_loss FROM cells "
                          "ORDER BY method, variant, shots, seed").fetchall()


# ------------------------------------------------------------------------------------------ build


def test_build_on_the_cluster_survives_a_killed_worker_node(cluster: Cluster, built_tiny: Any) -> None:
    from fsbench.builder import unit_complete
    from fsbench.store import Store
    from fsbench.suite import get_suite

    suite = get_suite(SUITE)
    root = cluster.base / "store"
    seed_store(built_tiny, root, TO_BUILD)
    copied = [u.key for u in suite.units() if u.key not in TO_BUILD]
    build = ["data", "build", "--suite", SUITE, "--backend", "ray", "--address", cluster.address, "--root", str(root),
             "--no-progress"]
    worker = cluster.workers[-1]

    def unit_mid_sac_on_worker() -> str | None:
        """A unit whose SAC checkpoint is written and whose builder runs on the worker node."""
        for unit in suite.units():
            work = root / unit.key / "_work"
            progress, ckpt = read_json(work / "progress.json"), read_json(work / "checkpoint.json")
            if (progress and ckpt and ckpt.get("steps") == CHECKPOINT_EVERY and progress.get("stage") == "sac"
                    and session_of(int(progress["pid"])) == worker.sid):
                return unit.key
        return None

    t0 = time.monotonic()
    driver = background(cluster, *build)
    try:
        victim = wait_for("a unit checkpointed on the worker node", unit_mid_sac_on_worker, driver)
        killed = worker.kill()
        t_kill = time.monotonic()
        out, err = driver.communicate(timeout=240)
        print(f"\nthe driver ended {time.monotonic() - t_kill:.1f} s after the kill")
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    first_s = time.monotonic() - t0
    print(f"\nkilled the worker node while {victim} was mid-SAC (checkpoint at {CHECKPOINT_EVERY} steps): "
          f"{len(killed)} processes: {', '.join(killed)}")
    print(f"first build ({first_s:.1f} s), exit {driver.returncode}:\n{out}{err[-1500:]}")
    assert driver.returncode == 1, err[-3000:]
    assert victim in TO_BUILD, victim
    others = [u.key for u in suite.units() if u.key != victim]
    assert f"{len(TO_BUILD) - 1} built, {len(copied)} skipped (already complete), 1 failed" in out
    assert f"FAILED   {victim}:" in out
    store = Store(suite, root)
    assert [u.key for u in suite.units() if unit_complete(store, u)] == others
    assert read_json(root / victim / "_work" / "checkpoint.json")["steps"] >= CHECKPOINT_EVERY  # type: ignore[index]

    # The same command resumes the victim from its checkpoint, on the node that is left (the head).
    t0 = time.monotonic()
    again = fsbench(cluster, *build)
    print(f"rerun ({time.monotonic() - t0:.1f} s), exit {again.returncode}:\n{again.stdout}")
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"1 built, {len(others)} skipped (already complete), 0 failed" in again.stdout
    assert f"built    {victim}" in again.stdout
    resumed = store.manifest(suite.unit(victim))["training"]["resumed_from"]  # type: ignore[index]
    assert resumed and resumed[0] >= CHECKPOINT_EVERY, resumed
    assert all(store.manifest(u)["training"]["resumed_from"] == [] for u in map(suite.unit, others))  # type: ignore[index]

    # One store, every unit once, every file matching its manifest, nothing left of the build in _work.
    assert unit_dirs(root) == sorted(u.key for u in suite.units())
    verify = fsbench(cluster, "data", "verify", "--suite", SUITE, "--root", str(root))
    print(verify.stdout)
    assert verify.returncode == 0 and f"{len(suite.units())} units verified, all checksums match" in verify.stdout
    for unit in suite.units():
        work = root / unit.key / "_work"
        assert sorted(p.name for p in work.iterdir()) == ["progress.json"], (unit.key, list(work.iterdir()))
        assert read_json(work / "progress.json")["stage"] == "done"  # type: ignore[index]
        leftovers = [p.name for p in (root / unit.key).iterdir() if p.name.startswith(".") or p.suffix == ".tmp"]
        assert leftovers == [], (unit.key, leftovers)


# ------------------------------------------------------------------------------------------ run


def test_run_on_the_cluster_survives_a_killed_worker_node_and_matches_local(cluster: Cluster, built_tiny: Any) -> None:
    from fsbench.builder import unit_complete
    from fsbench.store import Store
    from fsbench.suite import get_suite

    suite = get_suite(SUITE)
    root = cluster.base / "store"
    if not root.exists():  # run alone: the session's built tiny
        seed_store(built_tiny, root)
    if not all(unit_complete(Store(suite, root), u) for u in suite.units()):  # left incomplete by a failed build test
        build = fsbench(cluster, "data", "build", "--suite", SUITE, "--backend", "ray", "--address", cluster.address,
                        "--root", str(root), "--no-progress")
        assert build.returncode == 0, build.stdout + build.stderr[-3000:]
    if not any(session_processes(w.sid) for w in cluster.workers):
        cluster.add_worker()  # the build test killed the worker node: join a fresh one
    worker = cluster.workers[-1]
    results = cluster.base / "ray.sqlite"
    args = ["run", "--method", "finetune,spy", "--suite", SUITE, "--shots", ",".join(map(str, RUN_SHOTS)),
            "--seeds", "1", "--no-batch-cells", "--root", str(root)]
    on_ray = [*args, "--results", str(results), "--backend", "ray", "--address", cluster.address]
    n_cells = 2 * len(suite.variants) * len(RUN_SHOTS)

    def spy_adapt_on_worker() -> int | None:
        for record in (cluster.spy_dir.glob("adapt-*.json") if cluster.spy_dir.is_dir() else []):
            pid = int((read_json(record) or {}).get("pid", 0))
            if pid and session_of(pid) == worker.sid:
                return pid
        return None

    t0 = time.monotonic()
    driver = background(cluster, *on_ray)
    try:
        pid = wait_for("a spy task half done on the worker node", spy_adapt_on_worker, driver)
        before_kill = len(cell_rows(results))
        killed = worker.kill()
        t_kill = time.monotonic()
        out, err = driver.communicate(timeout=240)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    print(f"\nkilled the worker node while its Ray worker {pid} was between two adapts of a spy task "
          f"({before_kill} cells stored): {len(killed)} processes: {', '.join(killed)}")
    print(f"first run ({time.monotonic() - t0:.1f} s; the driver ended {time.monotonic() - t_kill:.1f} s after the "
          f"kill), exit {driver.returncode}:\n{out[-300:]}{err[-1500:]}")
    rows = cell_rows(results)
    failed = [r for r in rows if r[4] == "error"]
    ok = [r for r in rows if r[4] == "ok"]
    assert driver.returncode == 1, err[-3000:]
    assert len(rows) == n_cells, rows
    assert [r[0] for r in failed] == ["spy"] * len(RUN_SHOTS) and len({r[1] for r in failed}) == 1, failed
    assert f"{len(ok)} cells ok, {len(failed)} failed, 0 already done" in out
    with sqlite3.connect(results) as db:
        errors = [e for (e,) in db.execute("SELECT error FROM cells WHERE status = 'error'")]
    assert all("NodeDiedError" in e for e in errors), errors

    # The same command redoes exactly the failed cells (no pretraining: it is cached); one row per cell.
    t0 = time.monotonic()
    again = fsbench(cluster, *on_ray)
    print(f"rerun ({time.monotonic() - t0:.1f} s), exit {again.returncode}:\n{again.stdout[-200:]}")
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"{len(failed)} cells ok, 0 failed, {len(ok)} already done" in again.stdout
    rows = cell_rows(results)
    assert len(rows) == n_cells and all(r[4] == "ok" for r in rows), rows
    assert len({r[:4] for r in rows}) == n_cells  # no cell twice
    assert [r for r in rows if r[:4] in {o[:4] for o in ok}] == ok  # the cells kept from the first run are untouched

    # The local backend, with its own data home (so its own pretraining cache), gives the same losses.
    local = cluster.base / "local.sqlite"
    t0 = time.monotonic()
    proc = fsbench(cluster, *args, "--results", str(local), "--backend", "local", "--workers", "2",
                   env={"FSBENCH_HOME": str(cluster.base / "local-home"), "FSBENCH_SPY_SLEEP": "",
                        "FSBENCH_SPY_DIR": str(cluster.base / "local-spy")})
    print(f"local run ({time.monotonic() - t0:.1f} s), exit {proc.returncode}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert cell_rows(local) == rows


# ------------------------------------------------------------------------------------------ no cluster


@pytest.mark.parametrize("command", ["build", "run"])
def test_an_address_where_no_cluster_listens_fails_at_once(command: str, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """``ray.init`` retries an address with no GCS for minutes; fsbench says so within seconds, with the fix."""
    from cli_helpers import cli

    address = f"127.0.0.1:{free_port()}"
    args = (["data", "build", "--suite", SUITE, "--no-progress"] if command == "build" else
            ["run", "--method", "finetune", "--suite", SUITE, "--results", str(tmp_path / "r.sqlite")])
    t0 = time.monotonic()
    code, _, err = cli(capsys, *args, "--backend", "ray", "--address", address, "--root", str(tmp_path / "store"))
    assert time.monotonic() - t0 < 30
    assert code == 2, err
    assert err.startswith(f"Error: no Ray cluster answers at {address}") and "ray start --head" in err
    assert "Traceback" not in err
