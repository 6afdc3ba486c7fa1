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

    torch.set_num_threads(1)
    model = SAC("MlpPolicy", gym.make("Hopper-v5"), seed=0, device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(steps)
    return steps / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000, help="SAC env steps per run (SB3 default learning_starts=100)")
    ap.add_argument("--checkpoint-every", type=int, default=None, help="builder checkpoint interval (default: steps)")
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="bench-sac-") as tmp:
        os.environ["FSBENCH_HOME"] = str(Path(tmp) / "home")  # variant XMLs etc. never touch the user's cache
        every = args.checkpoint_every or args.steps
        fs, sb = [], []
        for _ in range(args.repeats):
            fs.append(bench_fsbench(args.steps, every, Path(tmp)))
            sb.append(bench_sb3(args.steps))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load avg {load:.2f}; "
          f"torch {torch.__version__}, {torch.get_num_threads()} thread; python {sys.version.split()[0]}")
    print(f"SAC Hopper, {args.steps} env steps (learning_starts=100, batch 256), best of {args.repeats}:")
    rows = [(f"fsbench build_unit (checkpoint every {every})", fs), ("plain SB3 SAC.learn", sb)]
    width = max(len(name) for name, _ in rows)
    for name, runs in rows:
        print(f"  {name:<{width}}  {max(runs):8.1f} env steps/s   runs: " + ", ".join(f"{x:.1f}" for x in runs))
    print(f"  ratio fsbench / SB3: {max(fs) / max(sb):.3f}")


if __name__ == "__main__":
    main()
