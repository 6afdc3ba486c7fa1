"""Time fsbench's statistics on a results store shaped like the full mini grid.

The store is synthetic (5 methods x 11 variants x 5 shots x 3 seeds = 825 cells, ``--trajectories``
query losses per cell) but written and read through the real :class:`~fsbench.results.ResultsStore`;
the timed part is what ``fsbench report`` computes: every mean and IQM interval (per env and overall),
and every paper claim. Usage: ``python benchmarks/bench_stats.py [--trajectories 50] [--reps 2000]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from fsbench.results import CellKey, CellResult, ResultsStore, RunRecord
from fsbench.stats import Bootstrap, decide_claims

METHODS = ("scratch", "finetune", "headft", "maml", "multitask")
VARIANTS = {
    "Hopper": [("mass", "massinc-200-torsogeom"), ("joint", "jointdec-50-thighjoint"),
               ("length", "lengthdec-50-footgeom"), ("friction", "frictiondec-50-footgeom")],
    "HalfCheetah": [("mass", "massinc-200-bthigh"), ("joint", "jointdec-50-fthigh"), ("length", "lengthinc-50-head")],
    "Walker2d": [("mass", "massinc-200-thighgeom"), ("joint", "jointdec-50-legjoint"),
                 ("length", "lengthinc-100-torsogeom"), ("friction", "frictiondec-50-footleftgeom")],
}
SHOTS = (0, 1, 10, 25, 50)


def synthetic_store(path: Path, trajectories: int, seeds: int = 3) -> int:
    """Write a mini-shaped store of log-normal losses; returns the number of cells."""
    gen = np.random.default_rng(0)
    n = 0
    with ResultsStore(path) as store:
        for m, method in enumerate(METHODS):
            run = store.start_run(RunRecord("", "0.1.0", "synthetic", method, {}, f"h{m}", "mini", "synthetic"))
            for env, variants in VARIANTS.items():
                for category, variant in variants:
                    for shots in SHOTS:
                        for seed in range(seeds):
                            scale = 0.7 / (1 + shots) ** 0.9 * (1 + 0.1 * m)
                            losses = scale * gen.lognormal(0.0, 0.5, trajectories)
                            zero = gen.uniform(0.4, 0.6, trajectories)
                            store.record(CellResult(
                                CellKey(method, "mini", env, category, variant, shots, seed), "ok", run,
                                query_loss=float(losses.mean()), zero_action_loss=float(zero.mean()),
                                trajectory_losses=tuple(losses), trajectory_zero_losses=tuple(zero)))
                            n += 1
    return n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trajectories", type=int, default=50)
    parser.add_argument("--reps", type=int, default=2000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "grid.sqlite"
        n = synthetic_store(path, args.trajectories)
        t0 = time.perf_counter()
        with ResultsStore(path, create=False) as store:
            cells = store.cells()
        t1 = time.perf_counter()
        boot = Bootstrap(cells, reps=args.reps)
        estimates = boot.estimates()
        t2 = time.perf_counter()
        claims = decide_claims(boot)
        t3 = time.perf_counter()
    print(f"{n} cells x {args.trajectories} trajectories, {args.reps} bootstrap replicates")
    print(f"read the store:            {t1 - t0:6.2f} s")
    print(f"{len(estimates)} interval estimates: {t2 - t1:6.2f} s")
    print(f"{len(claims)} paper claims:           {t3 - t2:6.2f} s")
    print(f"total statistics:          {t3 - t0:6.2f} s")


if __name__ == "__main__":
    main()
