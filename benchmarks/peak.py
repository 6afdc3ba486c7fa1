"""The machine's measured float32 matmul peak: the ceiling that every benchmark's "% of peak" is against.

    python benchmarks/peak.py                  # one thread, CPU time: the single-core peak
    python benchmarks/peak.py --device cuda    # wall time after synchronising

One definition for all the benchmarks (``bench_adaptation``, ``bench_maml``, ``bench_sac``): the best
GFLOP/s of square ``torch.mm`` products (n = 512, 1024, 2048; 2 n^3 FLOPs each) at torch's current
thread count, timed by ``clock`` (default :func:`clock`: this process's CPU time on a CPU, so another
process on a shared core lowers it little, though it still shares caches and memory bandwidth; wall
time on a GPU). A benchmark with T threads compares against T x the one-thread figure. Measured
2026-12-21: 88-94 GFLOP/s on earlier sittings' 2-core EPYC machines, 30.6 on a first-generation EPYC
(``lscpu``: family 23 model 1, AVX2 on 128-bit units), which is why a long build should check it
first (a SAC piece's time scales with it).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch

SIZES = ((512, 20), (1024, 5), (2048, 2))
"""(n, timed products) of the peak's square matmuls; the best rate over all of them counts."""


def sync(device: str) -> None:
    """Wait for the GPU's queued work (a no-op on a CPU), so a timer reads finished work."""
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def clock(device: str) -> Callable[[], float]:
    """CPU time on a CPU (a shared machine's other processes do not count), wall time on a GPU."""
    return time.perf_counter if device.startswith("cuda") else time.process_time


def matmul_peak(device: str = "cpu", timer: Callable[[], float] | None = None) -> float:
    """Best float32 GFLOP/s of the :data:`SIZES` matmuls on ``device`` at torch's current thread count,
    timed by ``timer`` (default ``clock(device)``)."""
    now = timer or clock(device)
    best = 0.0
    for n, repeats in SIZES:
        a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
        out = torch.empty(n, n, device=device)
        torch.mm(a, b, out=out)  # warm-up: first-call costs, workspace
        for _ in range(repeats):
            sync(device)
            start = now()
            torch.mm(a, b, out=out)
            sync(device)
            best = max(best, 2 * n**3 / max(now() - start, 1e-9) / 1e9)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (CPU); the figure is per thread "
                        "in CPU time, so compare T threads against T x it")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    what = "wall time" if args.device.startswith("cuda") else f"CPU time, {args.threads} thread(s)"
    print(f"float32 matmul peak on {args.device}: {matmul_peak(args.device):.1f} GFLOP/s ({what})")


if __name__ == "__main__":
    main()
