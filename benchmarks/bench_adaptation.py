"""Adaptation throughput of the reference methods against the machine's float32 matmul peak.

Times the one adaptation routine all five methods share (``PolicyMethod.adapt`` -> ``fsbench.training.fit``
with the reference protocol: the paper's 20 epochs and Adam schedule, protocol 2's minibatch 8) on K = 1, 10, 25, 50 support trajectories of
1000 steps, for Fine-Tuning (all parameters; Scratch, MAML and Multi-Task adapt the same way) and Head
Fine-Tuning (head only), and a large square float32 matmul for the peak.

FLOPs counted (multiply-adds x 2; biases, activations, loss and Adam ignored):
- ``W`` = weights of the Linear layers = obs*256 + 256*256 + 256*act (Hopper: 69,120); ``H`` = head weights.
- forward: 2W per sample; full backward: 4W (input and weight gradients); so a training sample of
  Fine-Tuning costs 6W FLOPs, of Head Fine-Tuning 2W + 2H (backward stops at the head: weight gradient only).
- matmul peak: ``benchmarks/peak.py`` (best of square products, 2 n^3 FLOPs each).

    python benchmarks/bench_adaptation.py                   # 1 thread and torch's default thread count
    python benchmarks/bench_adaptation.py --threads 1 --shots 1,10 --epochs 5 --device cuda
    python benchmarks/bench_adaptation.py --batched 1,8,32 --shots 1,10,50 --epochs 2   # batched mode
    python benchmarks/bench_adaptation.py --threads 1 --shots 1,50 --epochs 2 --batched 8 --minibatches 32,64,256

Timings are wall-clock best-of ``--repeats``; on a loaded machine they are noisy and, with several
threads, can collapse (threads wait for preempted peers), which the 1-thread row makes visible.

``--batched B1,B2,...`` adds the batched path (:func:`fsbench.batched.adapt_many` on B deep copies
of Fine-Tuning, B supports of K shots each; bitwise the one-task result), with torch's default Adam
(the protocol's; run by ``FlatAdam``'s one-pass kernel where it loads, and again with torch's eight kernels,
"torch kernels": the same bits) and with its fused Adam kernel (``adapt_fused_adam=true``: faster, float-close but
not bitwise), next to the one-task path (default Adam), all at 1 thread. Those rows report CPU time (``time.process_time``) as
well as wall time, against a peak also measured in CPU time right before each row: on a machine
whose cores are shared, wall time counts other processes' time slices, CPU time does not.
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from fsbench_methods import FineTuning, HeadFineTuning
from peak import clock, matmul_peak, sync

import fsbench
from fsbench.method import PretrainContext, Support, method_config
from fsbench.policy import PolicyNetwork
from fsbench.trajectories import Trajectories

STEPS = 1000
"""Steps per trajectory (one shot) in the imujoco and mini suites."""


def best_time(fn: Callable[[], object], repeats: int, device: str, warmup: bool = True) -> float:
    """Best wall-clock seconds of ``repeats`` calls (after one untimed warm-up call if ``warmup``)."""
    if warmup:
        fn()
        sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - start)
    return min(times)


def fake_trajectories(k: int, obs_dim: int, act_dim: int, seed: int) -> Trajectories:
    g = np.random.default_rng(seed)
    z = np.zeros((k, STEPS))
    return Trajectories(g.standard_normal((k, STEPS, obs_dim)).astype(np.float32),
                        g.uniform(-1, 1, (k, STEPS, act_dim)).astype(np.float32), z.astype(np.float32),
                        z.astype(bool), z.astype(bool), np.full((k, STEPS), -1, np.int64))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper", choices=["Hopper", "HalfCheetah", "Walker2d"])
    parser.add_argument("--shots", default="1,10,25,50", help="comma-separated K")
    parser.add_argument("--threads", default=f"1,{torch.get_num_threads()}", help="comma-separated torch thread counts")
    parser.add_argument("--epochs", type=int, default=20, help="adaptation epochs (paper: 20)")
    parser.add_argument("--repeats", type=int, default=1, help="timed adaptations per setting (best is kept)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batched", default="", help="comma-separated batch sizes B: add the batched mode")
    parser.add_argument("--minibatches", default="8", help="comma-separated adaptation minibatch sizes "
                        "(the method's adapt_batch_size) of the batched mode's rows")
    args = parser.parse_args()

    env = gym.make(f"fsbench/{args.env}-base-v0")
    obs_dim, act_dim = int(env.observation_space.shape[0]), int(env.action_space.shape[0])
    base = PolicyNetwork(obs_dim, act_dim)
    weights = sum(layer.weight.numel() for layer in base.linear_layers())
    head = base.head.weight.numel()
    flops = {"finetune": 6 * weights, "headft": 2 * weights + 2 * head}
    shots = [int(k) for k in args.shots.split(",")]
    threads = [int(t) for t in args.threads.split(",")]

    print(f"fsbench {fsbench.__version__}, torch {torch.__version__}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, device {args.device}")
    print(f"{args.env}: obs {obs_dim}, act {act_dim}, W = {weights:,} weights (head {head:,}); FLOPs/sample: "
          f"finetune 6W = {flops['finetune']:,}, headft 2W+2H = {flops['headft']:,}; "
          f"{args.epochs} epochs, batch {FineTuning.Config().adapt_batch_size}, "
          f"{'fused' if FineTuning.Config().adapt_fused_adam else 'default'} Adam, best of {args.repeats}")
    ctx = PretrainContext(
        suite="bench", env=args.env, base_env_id=f"fsbench/{args.env}-base-v0", fold=None, seed=0,
        device=args.device, cache_dir=Path(tempfile.gettempdir()), observation_space=env.observation_space,  # type: ignore[arg-type]
        action_space=env.action_space, _base_policy=lambda: PolicyNetwork(obs_dim, act_dim),  # type: ignore[arg-type]
        _training_tasks=list)
    methods = {}
    for name, cls in (("finetune", FineTuning), ("headft", HeadFineTuning)):
        methods[name] = cls(method_config(cls, {"adapt_epochs": args.epochs}))
        methods[name].pretrain(ctx)

    def adapt(method: FineTuning, support: Support) -> None:
        copy.deepcopy(method).adapt(support)  # what the runner does per task

    torch.set_flush_denormal(True)  # as the runner's tasks (fsbench.runner.worker_torch_settings)
    for t in threads:
        torch.set_num_threads(t)
        peak = matmul_peak(args.device, timer=time.perf_counter)  # wall time at t threads, as the rows below
        print(f"threads {t}: float32 matmul peak {peak:.1f} GFLOP/s (benchmarks/peak.py, wall time)")
        warm = Support(fake_trajectories(1, obs_dim, act_dim, 0), env.observation_space, env.action_space, 0)  # type: ignore[arg-type]
        for method in methods.values():
            adapt(method, warm)
        for k in shots:
            support = Support(fake_trajectories(k, obs_dim, act_dim, seed=k), env.observation_space,  # type: ignore[arg-type]
                              env.action_space, seed=k)  # type: ignore[arg-type]
            for name, method in methods.items():
                seconds = best_time(lambda m=method, s=support: adapt(m, s), args.repeats, args.device, warmup=False)
                samples = args.epochs * k * STEPS / seconds
                gflops = samples * flops[name] / 1e9
                print(f"  K={k:>2} {name:<8} {seconds:7.2f} s  {samples:10,.0f} samples/s  {gflops:6.1f} GFLOP/s"
                      f"  {100 * gflops / peak:5.1f} % of peak", flush=True)
    if args.batched:
        torch.set_num_threads(1)
        for mb in [int(m) for m in args.minibatches.split(",")]:
            pair = []
            for fused in ("false", "true"):
                method = FineTuning(method_config(FineTuning, {"adapt_epochs": args.epochs, "adapt_batch_size": mb,
                                                               "adapt_fused_adam": fused}))
                method.pretrain(ctx)
                pair.append(method)
            batched_mode(pair[0], pair[1], env, shots, [int(b) for b in args.batched.split(",")], args.epochs,
                         flops["finetune"], max(args.repeats, 1), args.device, mb)


def without_kernel(fn: Callable[[], object]) -> object:
    """``fn()`` with :class:`fsbench.batched.FlatAdam`'s one-pass kernel switched off (torch's eight kernels;
    the same bits, ``fsbench.adam_kernel``)."""
    before = os.environ.get("FSBENCH_NATIVE_ADAM")
    os.environ["FSBENCH_NATIVE_ADAM"] = "0"
    try:
        return fn()
    finally:
        if before is None:
            del os.environ["FSBENCH_NATIVE_ADAM"]
        else:
            os.environ["FSBENCH_NATIVE_ADAM"] = before


def batched_mode(method: FineTuning, fused: FineTuning, env: gym.Env, shots: list[int], sizes: list[int], epochs: int,
                 flops: int, repeats: int, device: str, minibatch: int = 256) -> None:
    """Samples/s and % of peak of the batched path (B tasks at once) and the one-task path, side by side,
    at adaptation minibatch ``minibatch`` (the methods' ``adapt_batch_size``; ``method`` with the default
    Adam, ``fused`` the same with the fused Adam). The FLOPs per sample do not
    depend on it (an epoch is the same arithmetic in more, smaller steps), so samples/s compares costs."""
    from fsbench.batched import adapt_many

    obs_dim, act_dim = int(env.observation_space.shape[0]), int(env.action_space.shape[0])  # type: ignore[index]
    gpu = device.startswith("cuda")
    now = clock(device)
    print(f"\nbatched mode: Fine-Tuning, {epochs} epochs, minibatch {minibatch}, 1 thread; "
          f"{'wall' if gpu else 'CPU'} time, best of {repeats}; peak re-measured before each row")
    from fsbench import adam_kernel

    adam_kernel.load()
    print(f"FlatAdam's one-pass kernel: {adam_kernel.reason()}")
    print(f"{'K':>3} {'path':<22} {'B':>3} {'wall s':>8} {'samples/s':>11} {'GFLOP/s':>8} {'% peak':>7} {'speed-up':>8}")
    for k in shots:
        supports = [Support(fake_trajectories(k, obs_dim, act_dim, seed=1000 * k + i), env.observation_space,  # type: ignore[arg-type]
                            env.action_space, seed=i) for i in range(max(sizes))]  # type: ignore[arg-type]
        baseline = None
        rows: list[tuple[str, int, Callable[[], object]]] = [
            ("one task (adapt)", 1, lambda s=supports[0]: copy.deepcopy(method).adapt(s))]
        for b in sizes:
            rows.append(("batched (adapt_many)", b,
                         lambda b=b, ss=supports: adapt_many([copy.deepcopy(method) for _ in range(b)], ss[:b])))
            rows.append(("batched, torch kernels", b,
                         lambda b=b, ss=supports: without_kernel(
                             lambda: adapt_many([copy.deepcopy(method) for _ in range(b)], ss[:b]))))
            rows.append(("batched, fused Adam", b,
                         lambda b=b, ss=supports: adapt_many([copy.deepcopy(fused) for _ in range(b)], ss[:b])))
        for name, b, fn in rows:
            peak = matmul_peak(device)
            fn()  # warm-up (first-call costs, allocations)
            sync(device)
            best_cpu, best_wall = float("inf"), float("inf")
            for _ in range(repeats):
                c0, w0 = now(), time.perf_counter()
                fn()
                sync(device)
                best_cpu, best_wall = min(best_cpu, now() - c0), min(best_wall, time.perf_counter() - w0)
            samples = b * epochs * k * STEPS / best_cpu
            gflops = samples * flops / 1e9
            baseline = baseline or samples
            print(f"{k:>3} {name:<22} {b:>3} {best_wall:8.2f} {samples:11,.0f} {gflops:8.1f} {100 * gflops / peak:6.1f}%"
                  f" {samples / baseline:7.2f}x   (peak {peak:.0f})", flush=True)


if __name__ == "__main__":
    main()
