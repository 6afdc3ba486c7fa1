"""Where a batched adaptation step's time goes at small minibatches, and the ceiling that sets.

    python benchmarks/bench_minibatch.py                          # Hopper, B = 1, 8, 12, 32, minibatch 8, 32, 256
    python benchmarks/bench_minibatch.py --tasks 8 --minibatches 8 --repeats 500

One thread, CPU time. For ``B`` stacked Hopper-sized networks (``W`` = 69,120 weights each) and minibatch
``m`` it times the parts of one step of :func:`fsbench.batched.fit_batch` separately: the forward and
hand-written backward (``6 m W`` FLOPs per task) and four Adams over the same buffer:
:class:`fsbench.batched.FlatAdam` with its one-pass kernel (:mod:`fsbench.adam_kernel`, the default where
it loads), ``FlatAdam`` with torch's eight kernels (``native=False``; the same bits), torch's single-tensor
Adam over 64k-element slices (the engine before ``FlatAdam``; the same bits) and torch's fused Adam as the
engine runs it with ``adapt_fused_adam=true`` (over each task's tensors: bitwise the one-task fused path,
but another rounding than the default Adam). It also measures the memory bandwidth of an elementwise
kernel at the buffer's size (``add(a, b, out=c)``, three arrays) and prints two rooflines:

- the matmuls' time at the measured matmul peak (``benchmarks/peak.py``);
- Adam's floor as torch's kernels run it: eight elementwise kernels, 21 array passes of 4 bytes per weight
  per step (``add`` 3, ``lerp_`` 3, ``mul_`` 2, ``addcmul_`` 3, ``sqrt`` 2, ``div_`` 2, ``add_`` 2,
  ``addcdiv_`` 4), and as one pass runs it: 7 (parameter, gradient and two moments read, three written),
  at the measured bandwidth;
- the ceilings ``matmul / (matmul + Adam floor)``: the % of peak that Adam's traffic leaves.

The arithmetic per weight grows with ``m`` (``6 m`` FLOPs) while Adam's traffic does not (84 or 28 bytes), so
at protocol 2's minibatch 8 the step is memory-bound and the 70 %-of-peak goal of issue #16 (set at batch
256) is out of reach by construction; the figures say by how much.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import torch
from peak import matmul_peak

from fsbench import adam_kernel
from fsbench.batched import ADAM_CHUNK, FlatAdam, StackedPolicy, _step, _Workspace
from fsbench.policy import PolicyNetwork

ADAM_PASSES = 21
"""Array passes (4 bytes per weight each) of one step of torch's default Adam with weight decay."""
ONE_PASS = 7
"""The same Adam as :mod:`fsbench.adam_kernel` runs it: parameter, gradient and two moments read, three written."""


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
    adam_kernel.load()
    print(f"FlatAdam's one-pass kernel: {adam_kernel.reason()}")
    print(f"{'B':>3s} {'m':>4s} {'fwd+bwd':>9s} {'1-pass':>9s} {'blocks':>9s} {'VML call':>9s} {'FlatAdam':>9s} {'Adam old':>9s} {'fused':>9s} "
          f"{'GB/s':>6s} {'% peak':>7s} {'ceil 21':>8s} {'ceil 7':>7s} {'Adam share':>10s} {'vs FlatAdam':>11s} "
          f"{'vs old':>7s} {'fused step':>10s}")
    for b in (int(t) for t in args.tasks.split(",")):
        nets = [PolicyNetwork(obs_dim, act_dim) for _ in range(b)]
        stack = StackedPolicy(nets, {(i, k) for i in range(3) for k in ("weight", "bias")})
        weights = stack.flat.numel() // b
        stack.flat_grad.normal_(std=1e-3)
        one_pass = FlatAdam(stack.flat, stack.flat_grad, lr=1e-3, weight_decay=1e-4)
        flat = FlatAdam(stack.flat, stack.flat_grad, lr=1e-3, weight_decay=1e-4, native=False)
        vml_call = FlatAdam(stack.flat, stack.flat_grad, lr=1e-3, weight_decay=1e-4)
        t_vml = t_blocks = float("nan")
        if vml_call.kernel is not None and adam_kernel._mkl_sqrt() is not None:  # the kernel calling MKL per block
            function = vml_call.kernel.function
            vml_call.kernel = adam_kernel.AdamKernel(function, "mkl", adam_kernel._mkl_sqrt())
            t_vml = per_call(vml_call.step, args.repeats)
            if one_pass.kernel is not None and one_pass.kernel.sqrt == "rsqrt-newton":  # its square root in block passes
                vml_call.kernel = adam_kernel.AdamKernel(function, "rsqrt-newton-blocks", None)
                t_blocks = per_call(vml_call.step, args.repeats)
        old = torch.optim.Adam(stack.parameters(ADAM_CHUNK), lr=1e-3, weight_decay=1e-4)
        fused = torch.optim.Adam(stack.task_parameters(), lr=1e-3, weight_decay=1e-4, fused=True)
        t_one, t_flat, t_old, t_fused = (per_call(o.step, args.repeats) for o in (one_pass, flat, old, fused))
        gbs = bandwidth(stack.flat.numel(), args.repeats)
        for m in (int(v) for v in args.minibatches.split(",")):
            x, y = torch.randn(b, m, obs_dim), torch.rand(b, m, act_dim) * 2 - 1
            ws = _Workspace(stack, m, x)
            t_step = per_call(lambda: _step(stack, ws, x, y), args.repeats)  # noqa: B023 (called here)
            flops = 6 * m * weights * b
            t_mm = flops / (peak * 1e9)
            ceilings = [t_mm / (t_mm + passes * 4 * weights * b / (gbs * 1e9)) for passes in (ADAM_PASSES, ONE_PASS)]
            print(f"{b:3d} {m:4d} {1e6 * t_step:7.0f}us {1e6 * t_one:7.0f}us {1e6 * t_blocks:7.0f}us {1e6 * t_vml:7.0f}us {1e6 * t_flat:7.0f}us {1e6 * t_old:7.0f}us "
                  f"{1e6 * t_fused:7.0f}us {gbs:6.1f} {100 * t_mm / (t_step + t_one):6.1f}% {100 * ceilings[0]:7.1f}% "
                  f"{100 * ceilings[1]:6.1f}% {100 * t_one / (t_step + t_one):9.0f}% "
                  f"{(t_step + t_flat) / (t_step + t_one):10.2f}x {(t_step + t_old) / (t_step + t_one):6.2f}x "
                  f"{(t_step + t_one) / (t_step + t_fused):9.2f}x")
    print("1-pass: FlatAdam with its one-pass kernel (fsbench.adam_kernel; the default where it loads; the same bits); "
          "blocks: the same kernel with its inline square root in block passes (rsqrt-newton-blocks, session 28's; the same "
          "bits); VML call: the one-pass kernel calling MKL's VMSSQRT_ per 2048-element block (its square root before the "
          "inline rsqrt-newton one; the same bits); FlatAdam: the same with torch's eight kernels (native=False); Adam old: torch's Adam over "
          f"{ADAM_CHUNK}-element slices, the engine's Adam before FlatAdam (same bits); fused: torch's fused Adam over "
          "each task's tensors (other bits). % peak: the step's matmul FLOPs (6 m W per task) / (fwd+bwd + 1-pass) / "
          f"peak; ceil 21 / ceil 7: matmul time at peak / (that + {ADAM_PASSES} or {ONE_PASS} x 4 bytes per weight at "
          "the GB/s column), torch's kernels' traffic and the one pass's; vs FlatAdam, vs old: a whole step with "
          "1-pass against one with those; fused step: a whole step with 1-pass against one with fused.")


if __name__ == "__main__":
    main()
