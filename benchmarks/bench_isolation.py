"""Wall time of a small ``fsbench run`` on a built ``tiny`` store: the cost of running every task in
isolated worker processes (spawn, import, one task at a time per worker) against another source tree.

    python benchmarks/bench_isolation.py --root TINY_ROOT                      # this checkout
    python benchmarks/bench_isolation.py --root TINY_ROOT --src /tmp/old       # another fsbench tree
    # (e.g. ``git archive <commit> fsbench | tar -x -C /tmp/old``)

Each repeat runs the whole CLI in a fresh interpreter with a fresh data home (so pretraining is
redone and nothing is cached) and a fresh results store, from a neutral working directory; ``--src``
goes first on ``PYTHONPATH`` so its ``fsbench`` is imported instead of this one. Prints the wall time
of every repeat and the best and median per worker count. Build the store once with ``fsbench data
build --suite tiny --root TINY_ROOT``. Compare trees on the same machine, interleaved, and with the
same load: on a shared machine the figures are noisy, hence the repeats.

``--pool-only`` times the supervisor alone, spawned and forked from the fork server
(``fsbench.backends.worker_context``): starting ``--workers`` workers that import the runner and torch
(what every ``fsbench run`` pays once), three pools one after another in one process (a test session or
a script that runs several grids), and the round trip of a trivial task.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CLI = "from fsbench.cli import main; main()"


def one_run(root: str, src: str | None, workers: int, methods: str, shots: str, seeds: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "FSBENCH_HOME": str(Path(tmp) / "home")}
        if src:
            env["PYTHONPATH"] = os.pathsep.join([src, *filter(None, [os.environ.get("PYTHONPATH")])])
        args = ["run", "--method", methods, "--suite", "tiny", "--shots", shots, "--seeds", str(seeds),
                "--workers", str(workers), "--root", root, "--results", str(Path(tmp) / "r.sqlite")]
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", CLI, *args], cwd=tmp, env=env, capture_output=True, text=True,
                              check=False)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(f"fsbench run failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
        return wall


def _noop(i: int) -> int:
    return i


def _import_runner() -> float:
    """Imports what a runner task's first call imports; returns this worker's CPU seconds since it started
    (a forked process's CPU clock starts at the fork)."""
    import torch  # noqa: F401

    import fsbench.runner  # noqa: F401

    return time.process_time()


def pool_only(workers: int, tasks: int, start: str) -> None:
    """Start-up of one pool of ``workers`` with workers started by ``start``: wall seconds until each has
    imported torch and the runner, and the CPU seconds the workers spent on it (the fork server's own
    one-time import, in the first forkserver pool of a process, is not in that figure: it is in the wall)."""
    from fsbench.backends import LocalPool

    os.environ["FSBENCH_WORKER_START"] = start
    with LocalPool(workers) as pool:
        t0 = time.perf_counter()
        cpu, _ = pool.map(_import_runner, [()] * workers)
        start_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        pool.map(_noop, [(i,) for i in range(tasks)])
        per_task = (time.perf_counter() - t0) / tasks
    print(f"{start:10s} LocalPool({workers}): start-up with torch + fsbench.runner imported {start_s:.2f} s wall, "
          f"{sum(cpu):.2f} CPU-s in the workers; {per_task * 1e3:.2f} ms per trivial task ({tasks} tasks)", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", default=None, help="store root of a built tiny suite")
    parser.add_argument("--src", default=None, help="directory holding the fsbench package to time (default: this one)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--methods", default="finetune,scratch")
    parser.add_argument("--shots", default="0,1,10")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--pool-only", action="store_true", help="time the worker pool alone (no --root needed)")
    a = parser.parse_args()
    if a.pool_only:
        # Each start method in a fresh interpreter (the fork server lives as long as its driver), three
        # pools one after another in it: the first forkserver pool starts the server, the next ones fork.
        for start in ("spawn", "forkserver"):
            for w in a.workers:
                code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import bench_isolation as b; "
                        f"[b.pool_only({w}, 200, {start!r}) for _ in range(3)]")
                subprocess.run([sys.executable, "-c", code], check=True)
        return
    if not a.root:
        parser.error("--root is required (a built tiny store)")
    label = a.src or "this checkout"
    for w in a.workers:
        walls = [one_run(a.root, a.src, w, a.methods, a.shots, a.seeds) for _ in range(a.repeats)]
        print(f"{label}: --workers {w}: " + ", ".join(f"{t:.1f}" for t in walls)
              + f" s; best {min(walls):.1f} s, median {statistics.median(walls):.1f} s")


if __name__ == "__main__":
    main()
