"""Wall time of the main job (``fsbench run --method finetune --shots 1,10,25,50``) with batched cells on and off.

Runs :func:`fsbench.runner.run` twice on the same data home (rollouts already cached: regenerate them
first with one run, or ``fsbench data build``), once with ``RunConfig(batch=False)`` (one cell at a
time, the one-task path) and once with batching on (:func:`fsbench.cells.pool_cells`, the
methods' ``adapt_batch``), each into a fresh results store and a fresh pretraining cache, then
checks that both stored bitwise the same query losses and prints the two wall times, their ratio
and the load average before each run (the machine may be shared).

    python benchmarks/bench_main_job.py                                  # the whole main job, 2 workers
    python benchmarks/bench_main_job.py --envs Hopper --seeds 1 --workers 1   # a ninth of it, one core
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from fsbench.results import ResultsStore
from fsbench.runner import RunConfig, run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--method", default="finetune")
    parser.add_argument("--suite", default="mini")
    parser.add_argument("--shots", default="1,10,25,50")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--envs", default=None, help="comma-separated envs (default: every env of the suite)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--order", default="off,on", help="the order of the two runs")
    args = parser.parse_args()
    shots = tuple(int(k) for k in args.shots.split(","))
    envs = tuple(args.envs.split(",")) if args.envs else None
    walls: dict[str, float] = {}
    losses: dict[str, dict[object, float | None]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-main-job-") as tmp:
        for mode in args.order.split(","):
            results = Path(tmp) / f"{mode}.sqlite"
            config = RunConfig(methods=(args.method,), suite=args.suite, shots=shots, seeds=args.seeds, envs=envs,
                               workers=args.workers, device=args.device, results=results, batch=mode == "on",
                               pretrain_cache=Path(tmp) / f"pretrained-{mode}", command=f"bench_main_job {mode}")
            load = os.getloadavg()[0]
            t0 = time.perf_counter()
            summary = run(config, progress=False)
            walls[mode] = time.perf_counter() - t0
            with ResultsStore(results) as store:
                losses[mode] = {c.key: c.query_loss for c in store.cells()}
            print(f"batching {mode:>3}: {summary['ok']} cells ok, {summary['error']} failed, "
                  f"{walls[mode]:6.1f} s wall ({args.workers} worker(s), load avg before {load:.2f})", flush=True)
    if "on" in walls and "off" in walls:  # with one mode there is nothing to compare
        print(f"stored query losses identical: {losses['on'] == losses['off']}")
        print(f"speed-up (off / on): {walls['off'] / walls['on']:.2f}x")


if __name__ == "__main__":
    main()
