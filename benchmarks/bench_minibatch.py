"""Where a batched adaptation step's time goes at small minibatches, and the ceiling that sets.

    python benchmarks/bench_minibatch.py                          # Hopper, B = 1, 8, 12, 32, minibatch 8, 32, 256
    python benchmarks/bench_minibatch.py --tasks 8 --minibatches 8 --repeats 500

One thread, CPU time. For ``B`` stacked Hopper-sized networks (``W`` = 69,120 weights each) and minibatch
``m`` it times the parts of one step of :func:`fsbench.batched.fit_batch` separately: the forward and
hand-written backward (``6 m W`` FLOPs per task), :class:`fsbench.batched.FlatAdam` (the default Adam
since this benchmark was written), torch's single-tensor Adam over 64k-element slices of the flat buffer
(the engine before it; the same bits) and torch's fused Adam as the engine runs it with
``adapt_fused_adam=true`` (over each task's tensors, :meth:`fsbench.batched.StackedPolicy.task_parameters`:
bitwise the one-task fused path, but another rounding than the default Adam, so not the default). It also measures the memory bandwidth of an
elementwise kernel at the buffer's size (``add(a, b, out=c)``, three arrays) and prints the roofline:

- the matmuls' time at the measured matmul peak (``benchmarks/peak.py``);
- Adam's floor: torch's default Adam is eight elementwise kernels, 21 array passes of 4 bytes per weight
  per step (``add`` 3, ``lerp_`` 3, ``mul_`` 2, ``addcmul_`` 3, ``sqrt`` 2, ``div_`` 2, ``add_`` 2,
  ``addcdiv_`` 4), at the measured bandwidth;
- the ceiling ``matmul / (matmul + Adam floor)``: the % of peak no implementation of that Adam can beat.

The arithmetic per weight grows with ``m`` (``6 m`` FLOPs) while Adam's traffic does not (84 bytes), so at
protocol 2's minibatch 8 the step is memory-bound and the 70 %-of-peak goal of issue #16 (set at batch
256) is out of reach by construction; the figures say by how much.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import torch
from peak import matmul_peak

from fsbench.batched import ADAM_CHUNK, FlatAdam, StackedPolicy, _step, _Workspace
from fsbench.policy import PolicyNetwork

ADAM_PASSES = 21
"""Array passes (4 bytes per weight each) of one step of torch's default Adam with weight decay."""


def per_call(fn: Callable[[], object], repeats: int) -> float:
    """Best-of-3 mean CPU seconds per call of ``fn`` over ``repeats`` calls, after a warm-up."""
    for _ in range(max(3, repeats // 10)):
        fn()
    best = float("inf")
    for _ in range(3):
        start = time.process_time()
        for _ in range(repeats):
            fn()
        best = min(best, (time.process_time() - start) / repeats)
    return best


def bandwidth(numel: int, repeats: int) -> float:
    """GB/s of ``torch.add(a, b, out=c)`` on ``numel`` float32 elements (3 arrays: 2 read, 1 written)."""
    a, b, c = torch.randn(numel), torch.randn(numel), torch.empty(numel)
    return 12 * numel / per_call(lambda: torch.add(a, b, out=c), repeats) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="1,8,12,32", help="comma-separated B (stacked networks)")
    parser.add_argument("--minibatches", default="8,32,256", help="comma-separated minibatch sizes m")
    parser.add_argument("--repeats", type=int, default=200, help="timed calls per part (best of 3 rounds)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    obs_dim, act_dim = 11, 3
    peak = matmul_peak()
    print(f"Hopper networks ({obs_dim} obs, {act_dim} actions, hidden 256, 256); 1 thread, CPU time; load average "
          f"{os.getloadavg()[0]:.1f}; float32 matmul peak {peak:.1f} GFLOP/s")
    print(f"{'B':>3s} {'m':>4s} {'fwd+bwd':>9s} {'FlatAdam':>9s} {'Adam old':>9s} {'fused':>9s} {'GB/s':>6s} "
          f"{'% peak':>7s} {'ceiling':>8s} {'Adam share':>10s} {'step vs old':>11s} {'fused step':>10s}")
    for b in (int(t) for t in args.tasks.split(",")):
        nets = [PolicyNetwork(obs_dim, act_dim) for _ in range(b)]
        stack = StackedPolicy(nets, {(i, k) for i in range(3) for k in ("weight", "bias")})
        weights = stack.flat.numel() // b
        stack.flat_grad.normal_(std=1e-3)
        flat = FlatAdam(stack.flat, stack.flat_grad, lr=1e-3, weight_decay=1e-4)
        old = torch.optim.Adam(stack.parameters(ADAM_CHUNK), lr=1e-3, weight_decay=1e-4)
        fused = torch.optim.Adam(stack.task_parameters(), lr=1e-3, weight_decay=1e-4, fused=True)
        t_flat, t_old, t_fused = (per_call(o.step, args.repeats) for o in (flat, old, fused))
        gbs = bandwidth(stack.flat.numel(), args.repeats)
        for m in (int(v) for v in args.minibatches.split(",")):
            x, y = torch.randn(b, m, obs_dim), torch.rand(b, m, act_dim) * 2 - 1
            ws = _Workspace(stack, m, x)
            t_step = per_call(lambda: _step(stack, ws, x, y), args.repeats)  # noqa: B023 (called here)
            flops = 6 * m * weights * b
            t_mm = flops / (peak * 1e9)
            t_floor = ADAM_PASSES * 4 * weights * b / (gbs * 1e9)
            print(f"{b:3d} {m:4d} {1e6 * t_step:7.0f}us {1e6 * t_flat:7.0f}us {1e6 * t_old:7.0f}us {1e6 * t_fused:7.0f}us "
                  f"{gbs:6.1f} {100 * t_mm / (t_step + t_flat):6.1f}% {100 * t_mm / (t_mm + t_floor):7.1f}% "
                  f"{100 * t_flat / (t_step + t_flat):9.0f}% {(t_step + t_old) / (t_step + t_flat):10.2f}x "
                  f"{(t_step + t_flat) / (t_step + t_fused):9.2f}x")
    print("% peak: the step's matmul FLOPs (6 m W per task) / (fwd+bwd + FlatAdam) / peak; ceiling: matmul time at "
          f"peak / (that + {ADAM_PASSES} x 4 bytes per weight at the GB/s column); Adam old: torch's Adam over "
          f"{ADAM_CHUNK}-element slices, the engine's Adam before FlatAdam (same bits); fused: torch's fused Adam over "
          "each task's tensors; fused step: a whole step with it against one with FlatAdam (other bits).")


if __name__ == "__main__":
    main()
