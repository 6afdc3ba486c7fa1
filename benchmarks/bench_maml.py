"""Meta-Learning (first-order MAML): meta-step throughput old vs new, and the meta-validation sweep.

**Speed** (default): one meta-step = sample a meta-batch of tasks, compute the first-order
meta-gradient, one Adam step. "old" is the pre-issue-#12 step: the per-task Python sampling loop
(kept below as ``old_sample``) and ``torch.func.vmap`` + ``functional_call``
(:func:`fsbench_methods.maml.first_order_meta_gradient`); "new" is :class:`TaskSampler` (vectorised)
and :func:`stacked_meta_gradient` (hand-written batched matmuls, low-rank adapted weights, reused
buffers), both at the same configuration (default: 100 tasks x (64 + 64) samples, 1 inner step,
Hopper's 11 -> 256 -> 256 -> 3 network). Both rows run in the same process, interleaved, best of
``--repeats`` rounds, against a float32 matmul peak measured right before them, all in CPU time on a
CPU (``time.process_time``: on a machine whose cores are shared, wall time counts other processes'
time slices) and in wall time on a GPU.

FLOPs counted per meta-step (multiply-adds x 2; biases, activations, loss and Adam ignored), ``W`` =
weights of the Linear layers, ``W1`` = the first layer's: support forward 2W and backward 4W - 2W1
(no input gradient at layer 1) per support sample, the same per query sample: (6W - 2W1)(S + Q) B.
Hopper: 6 x 69,120 - 2 x 2,816 = 409,088 per sample, 5.24 GFLOP per meta-step.

    python benchmarks/bench_maml.py --threads 1                      # speed, CPU
    MALLOC_MMAP_THRESHOLD_=4294967296 MALLOC_TRIM_THRESHOLD_=4294967296 \
        python benchmarks/bench_maml.py --threads 1                  # the old step at its fastest
    python benchmarks/bench_maml.py --threads 1 --device cuda
    FSBENCH_HOME=... python benchmarks/bench_maml.py sweep --env Hopper --fold length   # validation sweep

**The old step's time depends on glibc's allocator, the new one's does not.** ``vmap`` allocates
~20 activation-sized temporaries (6.5 MB each) per meta-step. glibc serves an allocation that large
from ``mmap`` (fresh pages: a page fault per 4 KiB, every step) until its dynamic threshold has risen
above it, and it trims the heap back when the top is free, so whether the old step pays the page faults
depends on the history of the process: measured 2026-12-25 on a Zen 3 EPYC, the old step took 122-189
ms in nine processes of the default command (the new one 78-86 ms: 1.48-2.32x), 120-122 ms in three
with the two variables above (every temporary from the heap, nothing trimmed: 1.42-1.48x) and 276-292
ms in three with ``MALLOC_MMAP_THRESHOLD_=131072`` (every temporary mmapped: 3.55-3.66x). The new step
reuses its buffers (:class:`fsbench_methods.maml.Workspace`), so its time is the same in all three.
The speed-up against the old step's best case is the honest one to quote.

**Sweep**: pretrains MAML on the training folds of one (env, fold) of the mini suite for each
configuration of ``SWEEP`` (with ``--max-iterations``), and prints the held-out meta-validation loss
(training-fold trajectories only), the chosen stop step and the CPU time. Never touches the
evaluation variant's data.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from fsbench_methods import MAML
from fsbench_methods import maml as maml_module
from peak import clock, matmul_peak, sync

import fsbench
from fsbench.policy import PolicyNetwork
from fsbench.seeding import derive_seed


def old_sample(sampler: maml_module.TaskSampler, batch: int, generator: np.random.Generator,
               shots: int) -> maml_module.TaskBatch:
    """The pre-#12 ``TaskSampler.sample``: a Python loop over tasks, one permutation each (fixed ``shots``)."""
    variants = generator.integers(len(sampler.counts), size=batch)
    support = np.empty((batch, sampler.support_samples), dtype=np.int64)
    query = np.empty((batch, sampler.query_samples), dtype=np.int64)
    for b, v in enumerate(variants):
        order = sampler.offsets[v] + generator.permutation(sampler.counts[v])
        support[b] = order[generator.integers(shots, size=sampler.support_samples)]
        query[b] = order[shots + generator.integers(sampler.counts[v] - shots, size=sampler.query_samples)]
    out = []
    for traj in (support, query):
        t = torch.as_tensor(traj, device=sampler.obs.device)
        s = torch.as_tensor(generator.integers(sampler.steps, size=traj.shape), device=sampler.obs.device)
        out += [sampler.obs[t, s], sampler.actions[t, s]]
    return out[0], out[1], out[2], out[3]


def old_meta_step(net: PolicyNetwork, opt: torch.optim.Optimizer, tasks: maml_module.TaskBatch, inner_lr: float,
                  inner_steps: int) -> float:
    """The pre-#12 outer step: vmap meta-gradient into ``.grad``, Adam step."""
    grads, losses = maml_module.first_order_meta_gradient(net, tasks, inner_lr, inner_steps)
    for name, p in net.named_parameters():
        p.grad = grads[name]
    opt.step()
    opt.zero_grad(set_to_none=True)
    return float(losses.mean())


def fake_tasks(obs_dim: int, act_dim: int, variants: int, trajectories: int, steps: int) -> list:
    from fsbench.method import TrainingTask
    from fsbench.trajectories import Trajectories

    g = np.random.default_rng(0)
    out = []
    for v in range(variants):
        z = np.zeros((trajectories, steps))
        traj = Trajectories(g.standard_normal((trajectories, steps, obs_dim)).astype(np.float32),
                            g.uniform(-1, 1, (trajectories, steps, act_dim)).astype(np.float32), z.astype(np.float32),
                            z.astype(bool), z.astype(bool), np.full((trajectories, steps), -1, np.int64))
        out.append(TrainingTask(f"Bench/v{v}", f"c{v}", traj))
    return out


def speed(args: argparse.Namespace) -> None:
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the runner's tasks (fsbench.runner.worker_torch_settings)
    dims = {"Hopper": (11, 3), "HalfCheetah": (17, 6), "Walker2d": (17, 6)}
    obs_dim, act_dim = dims[args.env]
    net = PolicyNetwork(obs_dim, act_dim)
    w = sum(m.weight.numel() for m in net.linear_layers())
    w1 = net.linear_layers()[0].weight.numel()
    flops = (6 * w - 2 * w1) * (args.support + args.query) * args.batch * 1.0
    sampler = maml_module.TaskSampler(fake_tasks(obs_dim, act_dim, 3, 100, 1000), args.shots, args.support, args.query,
                                      args.device)
    print(f"fsbench {fsbench.__version__}, torch {torch.__version__}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, device {args.device}, {args.threads} thread(s)")
    malloc = " ".join(f"{k}={v}" for k, v in sorted(os.environ.items()) if k.startswith("MALLOC_"))
    print(f"allocator: {malloc or 'glibc default'} (the old step's time depends on it; see this file's docstring)")
    print(f"{args.env} {obs_dim}->256->256->{act_dim}: {args.batch} tasks x ({args.support} + {args.query}) samples, "
          f"{args.inner_steps} inner step(s), {args.shots} support trajectories; {flops / 1e9:.2f} GFLOP per meta-step")

    def make(kind: str):
        model = PolicyNetwork(obs_dim, act_dim).to(args.device)
        model.reset_glorot(torch.Generator().manual_seed(0))
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        gen = np.random.default_rng(0)
        if kind == "old":
            return lambda: old_meta_step(model, opt, old_sample(sampler, args.batch, gen, args.shots), 0.01, args.inner_steps)
        ws = maml_module.Workspace()
        return lambda: maml_module.meta_step(model, opt, sampler.sample(args.batch, gen), 0.01, args.inner_steps, ws)

    steps = {"old": make("old"), "new": make("new")}
    for fn in steps.values():
        fn()  # warm-up: first-call costs, workspace allocation
    best = {k: float("inf") for k in steps}
    peak = 0.0
    now = clock(args.device)
    for _ in range(args.repeats):
        peak = max(peak, matmul_peak(args.device))
        for name, fn in steps.items():
            sync(args.device)
            start = now()
            for _ in range(args.steps):
                fn()
            sync(args.device)
            best[name] = min(best[name], (now() - start) / args.steps)
    print(f"float32 matmul peak {peak:.1f} GFLOP/s (benchmarks/peak.py, best over the rounds); best of {args.repeats} rounds "
          f"of {args.steps} meta-steps each; {'wall' if args.device.startswith('cuda') else 'CPU'} time")
    for name, seconds in best.items():
        gflops = flops / seconds / 1e9
        print(f"  {name:<4} {1e3 * seconds:7.1f} ms/meta-step  {1 / seconds:6.2f} meta-steps/s  {gflops:6.1f} GFLOP/s  "
              f"{100 * gflops / peak:5.1f} % of peak  {best['old'] / seconds:5.2f}x old")


SWEEP: list[tuple[str, dict[str, object]]] = [
    ("default", {}),
    ("meta_lr=3e-3", {"meta_lr": 3e-3}),
    ("meta_shots=10 (old)", {"meta_shots": (10,)}),
    ("support_samples=256", {"support_samples": 256}),
    ("meta_lr=3e-4", {"meta_lr": 3e-4}),
    ("meta_shots=1,5,10,25", {"meta_shots": (1, 5, 10, 25)}),
]
"""The validation sweep: one change from the defaults per row (judged by the meta-validation loss)."""


def sweep(args: argparse.Namespace) -> None:
    from fsbench.method import method_config
    from fsbench.runner import PretrainJob, pretrain_context
    from fsbench.store import Store
    from fsbench.suite import get_suite
    from fsbench.tasks import folds

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    suite = get_suite(args.suite)
    fold = next(f for f in folds(suite, args.env) if f.category == args.fold)
    job = PretrainJob("maml", "sweep", args.env, fold.category, args.seed, tuple(v.key for v in fold.test),
                      tuple(v.key for v in fold.train))
    ctx = pretrain_context(Store(suite), job, "cpu", Path(tempfile.mkdtemp()))
    print(f"{args.suite} {args.env}, fold {fold.category} (training variants {', '.join(job.train_variants)}; "
          f"the held-out {', '.join(job.variants)} is never read), seed {args.seed}, "
          f"max {args.max_iterations} meta-steps, 1 thread")
    rows = [r for r in SWEEP if not args.only or r[0] in args.only.split(";")]
    print("inner: the stopping rule's proxy (post-inner-step query loss, 48 tasks); adapt: the evaluation protocol "
          "(20-epoch Adam fit on the whole support) on 12 held-out tasks, at the kept parameters")
    print("| configuration | inner K=1 | inner K=10 | adapt K=1 | adapt K=10 | best step | steps run | CPU s |")
    print("|---|---|---|---|---|---|---|---|")
    for name, overrides in rows:
        method = MAML(method_config(MAML, {"meta_iterations": args.max_iterations, **overrides}))
        start = time.process_time()
        method.pretrain(ctx)
        cpu = time.process_time() - start
        c = method.meta_curve
        j = c.val_steps.index(c.best_step)
        losses = c.val_losses[j]
        val = method.samplers[1]
        check = maml_module.Validation(val.sampler, (1, 10), 2, 1000, derive_seed("bench_maml", "adapt check"))
        adapted = check.loss(method.net, "adapt", method.config.inner_lr, 1, method.config.adaptation())
        print(f"| {name} | {losses[0]:.4f} | {losses[1]:.4f} | {adapted[0]:.4f} | {adapted[1]:.4f} | {c.best_step} | "
              f"{c.steps} | {cpu:.0f} |", flush=True)
        if args.curves:
            print("    val curve (step: mean):", ", ".join(f"{s}: {np.mean(v):.4f}" for s, v in zip(c.val_steps, c.val_losses)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="mode")
    parser.add_argument("--env", default="Hopper", choices=["Hopper", "HalfCheetah", "Walker2d"])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, default=100, help="tasks per meta-batch")
    parser.add_argument("--support", type=int, default=64, help="support samples per task")
    parser.add_argument("--query", type=int, default=64, help="query samples per task")
    parser.add_argument("--inner-steps", type=int, default=1)
    parser.add_argument("--shots", type=int, default=10, help="support trajectories per task")
    parser.add_argument("--steps", type=int, default=10, help="meta-steps per timed round")
    parser.add_argument("--repeats", type=int, default=3, help="timed rounds (best is kept)")
    s = sub.add_parser("sweep", help="the meta-validation sweep on real mini data")
    s.add_argument("--env", default="Hopper", choices=["Hopper", "HalfCheetah", "Walker2d"])
    s.add_argument("--suite", default="mini")
    s.add_argument("--fold", default="length")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--max-iterations", type=int, default=3000)
    s.add_argument("--only", default="", help="';'-separated row names of SWEEP to run")
    s.add_argument("--curves", action="store_true", help="also print each validation curve")
    args = parser.parse_args()
    sweep(args) if args.mode == "sweep" else speed(args)


if __name__ == "__main__":
    main()
