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

``--pool-only`` times the supervisor alone: starting ``--workers`` spawned workers that import the
runner and torch (what every ``fsbench run`` pays once), and the round trip of a trivial task.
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


def _import_runner() -> int:
    import torch  # noqa: F401 - what a runner task's first call imports

    import fsbench.runner  # noqa: F401

    return 0


def pool_only(workers: int, tasks: int) -> None:
    from fsbench.backends import LocalPool

    with LocalPool(workers) as pool:
        t0 = time.perf_counter()
        pool.map(_import_runner, [()] * workers)
        start = time.perf_counter() - t0
        t0 = time.perf_counter()
        pool.map(_noop, [(i,) for i in range(tasks)])
        per_task = (time.perf_counter() - t0) / tasks
    print(f"LocalPool({workers}): start-up with torch + fsbench.runner imported {start:.2f} s; "
          f"{per_task * 1e3:.2f} ms per trivial task ({tasks} tasks)")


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
        for w in a.workers:
            pool_only(w, 200)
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
