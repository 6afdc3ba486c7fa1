"""Adaptation throughput of the reference methods against the machine's float32 matmul peak.

Times the one adaptation routine all five methods share (``PolicyMethod.adapt`` -> ``fsbench.training.fit``
with the paper's protocol: 20 epochs, Adam, batch 256) on K = 1, 10, 25, 50 support trajectories of
1000 steps, for Fine-Tuning (all parameters; Scratch, MAML and Multi-Task adapt the same way) and Head
Fine-Tuning (head only), and a large square float32 matmul for the peak.

FLOPs counted (multiply-adds x 2; biases, activations, loss and Adam ignored):
- ``W`` = weights of the Linear layers = obs*256 + 256*256 + 256*act (Hopper: 69,120); ``H`` = head weights.
- forward: 2W per sample; full backward: 4W (input and weight gradients); so a training sample of
  Fine-Tuning costs 6W FLOPs, of Head Fine-Tuning 2W + 2H (backward stops at the head: weight gradient only).
- matmul peak: 2 n^3 FLOPs for an (n, n) @ (n, n) product.

    python benchmarks/bench_adaptation.py                   # 1 thread and torch's default thread count
    python benchmarks/bench_adaptation.py --threads 1 --shots 1,10 --epochs 5 --device cuda

Timings are wall-clock best-of ``--repeats``; on a loaded machine they are noisy and, with several
threads, can collapse (threads wait for preempted peers), which the 1-thread row makes visible.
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

import fsbench
from fsbench.method import PretrainContext, Support, method_config
from fsbench.policy import PolicyNetwork
from fsbench.trajectories import Trajectories

STEPS = 1000
"""Steps per trajectory (one shot) in the imujoco and mini suites."""


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def best_time(fn: Callable[[], object], repeats: int, device: str, warmup: bool = True) -> float:
    """Best wall-clock seconds of ``repeats`` calls (after one untimed warm-up call if ``warmup``)."""
    if warmup:
        fn()
        _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - start)
    return min(times)


def matmul_peak(n: int, repeats: int, device: str) -> float:
    """Measured float32 GFLOP/s of an (n, n) @ (n, n) matmul."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    return 2 * n**3 / best_time(lambda: a @ b, repeats, device) / 1e9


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
    parser.add_argument("--matmul", type=int, default=2048, help="n of the peak matmul")
    parser.add_argument("--device", default="cpu")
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
          f"{args.epochs} epochs, batch 256, best of {args.repeats}")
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
        peak = matmul_peak(args.matmul, 3, args.device)
        print(f"threads {t}: float32 matmul {args.matmul}^3 peak {peak:.1f} GFLOP/s")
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


if __name__ == "__main__":
    main()
