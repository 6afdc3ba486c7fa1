"""SAC training throughput of fsbench's builder against plain Stable-Baselines3, same machine, same run.

The builder wraps SB3 SAC (checkpointing every ``checkpoint_every`` steps, a progress callback, the
fsbench env id) and must not be meaningfully slower than SB3 itself, or building ``mini``/``imujoco``
would cost more than the paper's recipe. Both sides train Hopper for ``--steps`` env steps with SB3's
default hyperparameters, on CPU, with ``torch.set_num_threads(1)`` (the builder's worker setting):

- fsbench: :func:`fsbench.builder.build_unit` on a throwaway one-unit suite (``Hopper/base``), timed by
  the manifest's ``training.steps_per_s`` (the SAC ``learn`` calls only: checkpoint writes, evaluation
  and rollouts are excluded; with ``--checkpoint-every`` < steps the chunking is included).
- SB3: ``SAC("MlpPolicy", gym.make("Hopper-v5"), seed=0, device="cpu").learn(steps)``, wall-clock.

The builder caps the replay buffer at the step budget (``min(1e6, total)``), SB3 allocates 1e6 rows:
the buffer never wraps within 1e6 steps, so updates are the same. Runs alternate ``--repeats`` times
and the best of each is reported; on a loaded machine the figures are noisy.

    python benchmarks/bench_sac.py --steps 2000 --repeats 1

``--batched 1,4,8,16`` adds the batched trainer (:class:`fsbench.sac.BatchedTrainer`, N Hopper agents
with seeds 0..N-1, ``--batched-steps`` env steps each, ``--threads`` torch threads) against plain SB3
measured in the same run: env steps/s per agent and in aggregate, the ratio to SB3, and the share of
the FLOP ceiling its updates reach (the update's matmul FLOPs, :func:`update_flops`, over the time of
the whole loop, against a big single-core ``torch.mm`` measured in the same run, times the threads).

It also prints the share of one core's FLOP ceiling that SB3 itself reaches by the same FLOP count:
``100 %`` over that share bounds any trainer's speed-up per core (SB3's actor loss does ~12 % more
arithmetic than counted, so the bound is generous to SB3's side). Give ``--batched-steps`` equal to
``--steps``: the first 100 steps of every run take no gradient step.

    python benchmarks/bench_sac.py --steps 1000 --batched 1,4,8,16 --batched-steps 1000 --skip-builder

``--update 1,5,8`` times one gradient step of N agents (:meth:`fsbench.sac.BatchedSAC.update`, HalfCheetah's
17 -> 256 -> 256 -> 12 actor and 23 -> 256 -> 256 -> 1 critics, random batches) in CPU time, four ways
interleaved, best of ``--repeats`` rounds of 15 updates: the narrow last layer as a plain ``baddbmm``
(the trainer before 2026-12-20, kept below as ``_mlp_baddbmm``) or as :class:`fsbench.sac.agents._Head`,
each with glibc's default allocator settings and with :func:`fsbench.sac.trainer.retain_freed_memory`
(two subprocesses), against a float32 matmul peak measured in CPU time in each subprocess.

    python benchmarks/bench_sac.py --update 1,5,8 --repeats 5

``--device cuda`` runs the batched trainer's networks, Adam and replay buffers on the GPU (the envs
step on the CPU, one after another, as on a CPU); SB3 stays on one CPU core, the baseline. It then
prints, instead of the CPU FLOP ceiling, the projection the issue asks for: the paper's dataset
(156 agents x 1e6 steps) at each N's aggregate rate, in GPU-hours.

    python benchmarks/bench_sac.py --steps 300 --skip-builder --batched 16,156 --batched-steps 400 --device cuda
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def bench_fsbench(steps: int, checkpoint_every: int, workdir: Path) -> float:
    """Env steps/s of the builder's SAC stage (from the manifest), in this process."""
    from fsbench import builder
    from fsbench.suite import EvalConfig, RolloutConfig, SACConfig, Suite

    suite = Suite(name="bench-sac", description="throwaway", envs=("Hopper",), variants=(), seed=0,
                  sac=SACConfig(total_timesteps=steps, checkpoint_every=checkpoint_every, kwargs={}),
                  rollouts=RolloutConfig(trajectories=1, steps=10), evaluation=EvalConfig(runs=1, steps=10))
    original = builder.get_suite
    builder.get_suite = lambda name: suite  # build_unit looks suites up by name; this one is not shipped
    try:
        root = Path(tempfile.mkdtemp(dir=workdir, prefix="fsbench-"))
        result: dict[str, Any] = builder.build_unit(suite.name, "Hopper/base", str(root))
    finally:
        builder.get_suite = original
    return float(result["manifest"]["training"]["steps_per_s"])


def bench_sb3(steps: int) -> float:
    """Env steps/s of plain SB3 SAC on Gymnasium's Hopper-v5 (wall-clock of ``learn``)."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC

    from fsbench.sac.sb3 import quiet_logger

    torch.set_num_threads(1)
    model = quiet_logger(SAC("MlpPolicy", gym.make("Hopper-v5"), seed=0, device="cpu", verbose=0))
    t0 = time.perf_counter()
    model.learn(steps)
    return steps / (time.perf_counter() - t0)


def update_flops(obs_dim: int, act_dim: int, batch: int = 256, hidden: tuple[int, int] = (256, 256)) -> float:
    """Matmul FLOPs of one batched-trainer gradient step of one agent (SB3 adds one critic weight-gradient
    pass in its actor loss, ~ +12 %): actor forward on obs and next obs and its backward; target, current
    and actor-loss passes of the twin critics, backward through the current critics (weights and inputs)
    and, for the actor loss, through their inputs only."""
    h1, h2 = hidden
    actor = 2 * batch * (obs_dim * h1 + h1 * h2 + h2 * 2 * act_dim)
    critics = 2 * 2 * batch * ((obs_dim + act_dim) * h1 + h1 * h2 + h2)
    actor_first, critic_first = 2 * batch * obs_dim * h1, 2 * 2 * batch * (obs_dim + act_dim) * h1
    return 4 * actor - actor_first + 6 * critics - critic_first


def learning_fraction(steps: int, learning_starts: int = 100) -> float:
    """Share of a run's env steps that also take a gradient step (none before ``learning_starts``)."""
    return max(0, steps - learning_starts) / steps


def bench_batched(n: int, steps: int, threads: int, device: str = "cpu") -> float:
    """Env steps/s per agent of ``n`` batched SB3-default SAC agents on Hopper (wall-clock of ``learn``)."""
    import torch

    from fsbench.envs import make_env
    from fsbench.sac import BatchedTrainer, Hyper

    torch.set_num_threads(threads)
    trainer = BatchedTrainer([lambda: make_env("Hopper")] * n, list(range(n)), Hyper(buffer_size=steps), device)
    t0 = time.perf_counter()
    trainer.learn(steps)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return steps / (time.perf_counter() - t0)


def _mlp_baddbmm(x: Any, params: Any) -> Any:
    """The trainer's MLP before :class:`fsbench.sac.agents._Head`: every layer a plain ``baddbmm``."""
    import torch

    for k in range(0, len(params), 2):
        x = torch.baddbmm(params[k + 1], x, params[k])
        if k + 2 < len(params):
            x = torch.relu(x)
    return x


def update_worker(sizes: list[int], repeats: int, retain: bool) -> dict[str, Any]:
    """CPU ms per update of N HalfCheetah-sized agents, old and new last layer interleaved (one process)."""
    import torch
    from peak import matmul_peak

    from fsbench.sac import agents
    from fsbench.sac.agents import Batch, BatchedSAC
    from fsbench.sac.trainer import retain_freed_memory

    torch.set_num_threads(1)
    if retain:
        retain_freed_memory()
    peak = matmul_peak()  # one thread, CPU time (benchmarks/peak.py)
    new_mlp = agents._mlp
    out: dict[str, Any] = {"peak": peak, "ms": {}}
    od, ad, bsz = 17, 6, 256
    for n in sizes:
        torch.manual_seed(0)
        batches = [Batch(torch.randn(n, bsz, od), torch.rand(n, bsz, ad) * 2 - 1, torch.randn(n, bsz, od),
                         torch.zeros(n, bsz, 1), torch.randn(n, bsz, 1)) for _ in range(4)]
        noise = [torch.randn(n, bsz, ad) for _ in range(8)]
        best = {"baddbmm": float("inf"), "head": float("inf")}
        for _ in range(repeats):
            for name, mlp in (("baddbmm", _mlp_baddbmm), ("head", new_mlp)):
                agents._mlp = mlp
                sac = BatchedSAC(n, od, ad)
                with torch.no_grad():
                    for p in sac.actor + sac.critic:
                        p.normal_(0, 0.05)
                for i in range(3):
                    sac.update(batches[i % 4], noise[i % 8], noise[(i + 1) % 8])
                t0 = time.process_time()
                for i in range(15):
                    sac.update(batches[i % 4], noise[i % 8], noise[(i + 1) % 8])
                best[name] = min(best[name], (time.process_time() - t0) / 15 * 1e3)
        agents._mlp = new_mlp
        out["ms"][str(n)] = best
    return out


def bench_update(sizes: list[int], repeats: int) -> None:
    """Print :func:`update_worker`'s figures with and without :func:`retain_freed_memory` (subprocesses)."""
    import json
    import subprocess

    runs = {}
    for retain in (False, True):
        cmd = [sys.executable, __file__, "--update-worker", ",".join(map(str, sizes)), "--repeats", str(repeats)]
        runs[retain] = json.loads(subprocess.run(cmd + (["--retain"] if retain else []), check=True,
                                                 capture_output=True, text=True).stdout.splitlines()[-1])
    flops = update_flops(17, 6)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"batched SAC update, HalfCheetah sizes, {flops / 1e6:.0f} MFLOP per agent, CPU time, 1 thread, "
          f"best of {repeats} x 15 updates; load avg {load:.2f}; matmul peak (CPU time) "
          f"{runs[False]['peak']:.0f} / {runs[True]['peak']:.0f} GFLOP/s (default / retained allocator)")
    print("      N  allocator  last layer  ms/update  % of peak  x first row")
    for n in sizes:
        base = runs[False]["ms"][str(n)]["baddbmm"]
        for retain in (False, True):
            for name in ("baddbmm", "head"):
                ms = runs[retain]["ms"][str(n)][name]
                pct = 100 * n * flops / (ms / 1e3) / 1e9 / runs[retain]["peak"]
                print(f"  {n:5d}  {'retained' if retain else 'default':9s}  {name:10s}  {ms:9.1f}  {pct:8.1f} %  "
                      f"{base / ms:10.2f}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000, help="SAC env steps per run (SB3 default learning_starts=100)")
    ap.add_argument("--checkpoint-every", type=int, default=None, help="builder checkpoint interval (default: steps)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--batched", default="", help="comma-separated N of batched-trainer runs (e.g. 1,4,8,16)")
    ap.add_argument("--batched-steps", type=int, default=600, help="env steps per agent of each batched run")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the batched runs")
    ap.add_argument("--skip-builder", action="store_true", help="leave out the build_unit run")
    ap.add_argument("--device", default="cpu", help="device of the batched runs (cpu, cuda)")
    ap.add_argument("--update", default="", help="comma-separated N: time the gradient step alone (see above)")
    ap.add_argument("--update-worker", default="", help=argparse.SUPPRESS)
    ap.add_argument("--retain", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.update_worker:
        import json

        print(json.dumps(update_worker([int(x) for x in args.update_worker.split(",")], args.repeats, args.retain)))
        return
    if args.update:
        bench_update([int(x) for x in args.update.split(",")], args.repeats)
        return

    import torch
    from peak import matmul_peak

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="bench-sac-") as tmp:
        os.environ["FSBENCH_HOME"] = str(Path(tmp) / "home")  # variant XMLs etc. never touch the user's cache
        every = args.checkpoint_every or args.steps
        fs, sb = [], []
        sizes = [int(x) for x in args.batched.split(",") if x]
        batched: dict[int, list[float]] = {n: [] for n in sizes}
        # Untimed warm-up: the first SAC run in a process pays one-time costs (lazy imports, MKL's and the
        # allocator's first calls); measured 2026-12-20, a cold SB3 run was 59.6 env-steps/s, a warm one 83.3.
        bench_sb3(200)
        for _ in range(args.repeats):
            if not args.skip_builder:
                fs.append(bench_fsbench(args.steps, every, Path(tmp)))
            sb.append(bench_sb3(args.steps))
            for n in sizes:
                batched[n].append(bench_batched(n, args.batched_steps, args.threads, args.device))
        torch.set_num_threads(1)
        peak = matmul_peak() * args.threads  # the one-thread peak (benchmarks/peak.py) x threads
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load avg {load:.2f}; "
          f"torch {torch.__version__}, {torch.get_num_threads()} thread; python {sys.version.split()[0]}")
    print(f"SAC Hopper, {args.steps} env steps (learning_starts=100, batch 256), best of {args.repeats}:")
    rows = ([] if args.skip_builder else [(f"fsbench build_unit (checkpoint every {every})", fs)])
    rows.append(("plain SB3 SAC.learn", sb))
    width = max(len(name) for name, _ in rows)
    for name, runs in rows:
        print(f"  {name:<{width}}  {max(runs):8.1f} env steps/s   runs: " + ", ".join(f"{x:.1f}" for x in runs))
    if fs:
        print(f"  ratio fsbench / SB3: {max(fs) / max(sb):.3f}")
    if sizes and args.device != "cpu":
        name = torch.cuda.get_device_name() if args.device.startswith("cuda") else args.device
        print(f"batched trainer on {args.device} ({name}), {args.batched_steps} env steps per agent "
              f"(envs stepped on the CPU):")
        print("      N  steps/s per agent  aggregate  x SB3 (1 CPU core)  156 agents x 1e6 steps")
        for n in sizes:
            per = max(batched[n])
            hours = 156 * 1e6 / (per * n) / 3600
            print(f"  {n:5d}  {per:17.1f}  {per * n:9.1f}  {per * n / max(sb):18.2f}  {hours:8.1f} GPU-hours")
    elif sizes:
        flops = update_flops(11, 3)
        print(f"batched trainer, {args.batched_steps} env steps per agent, {args.threads} thread(s); matmul peak "
              f"{peak:.0f} GFLOP/s ({args.threads} x single-core torch.mm); update {flops / 1e6:.0f} MFLOP per agent:")
        sb3_pct = 100 * max(sb) * learning_fraction(args.steps) * flops / 1e9 / (peak / args.threads)
        print(f"  SB3 (one core) reaches {sb3_pct:.1f} % of one core's FLOP ceiling by the same count, so no trainer "
              f"can beat it by more than {100 / sb3_pct:.2f}x per core")
        if args.batched_steps != args.steps:
            print(f"  note: {args.batched_steps} batched vs {args.steps} SB3 steps: the first 100 steps of each take no "
                  f"gradient step, so 'x SB3' is fair only with --batched-steps equal to --steps")
        print("      N  steps/s per agent  aggregate  x SB3  % of FLOP ceiling")
        learn_frac = learning_fraction(args.batched_steps)
        for n in sizes:
            per = max(batched[n])
            gflops = per * n * learn_frac * flops / 1e9
            print(f"  {n:5d}  {per:17.1f}  {per * n:9.1f}  {per * n / max(sb):5.2f}  {100 * gflops / peak:6.1f} %")

if __name__ == "__main__":
    main()
