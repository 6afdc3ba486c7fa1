"""HalfCheetah's two gaits in the reference grid: which targets, training pools and 0-shot policies run on their backs.

SAC at mini's budgets sometimes finds HalfCheetah's well-known local optimum: flipped onto its back, running
that way at a third of the upright speed. A target that does it puts back-running trajectories in the
training pool of every fold it belongs to, and a fold method that imitates the pool without adapting
(Multi-Task and Meta-Learning at 0 shots) can learn the flip too, which then shows as a low return on an
upright evaluation target. This prints the evidence, from the data and the grid's pretrained cache:

- per fold: the evaluation variants' and every training variant's share of steps on its back (|root pitch|
  > pi/2, observation 1) over its 100 shipped rollouts, and the pool's share of back-running steps;
- per (fold, seed) of ``--method`` (default ``multitask``): the pretrained policy's 0-shot return over the
  reward blocks the grid uses (the same reset seeds; checked against ``--cells``, the grid's stored 0-shot
  cell, when given) and its share of steps on its back.

    python tools/gait.py --cells leaderboards/mini/cells.json     # with the grid's cache in the data home
    python tools/gait.py --method maml --seeds 3

Reads the shipped data and the checksummed pretrained cache of ``FSBENCH_HOME`` (no unpickling).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from maml_curves import cache_entries

from fsbench import pretrain_cache
from fsbench.envs import make_env
from fsbench.rollouts import rollout
from fsbench.runner import describe_method, reward_seed
from fsbench.store import Store
from fsbench.suite import get_suite

PITCH = 1
"""HalfCheetah's observation index of the root's pitch angle (``qpos[2]``; the observation drops ``qpos[0]``)."""


def on_back(obs: np.ndarray) -> float:
    """Share of steps (rows of ``obs[..., :]``) whose root pitch is beyond pi/2: the cheetah is on its back."""
    return float(np.mean(np.abs(np.asarray(obs)[..., PITCH]) > np.pi / 2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="mini")
    ap.add_argument("--env", default="HalfCheetah")
    ap.add_argument("--method", default="multitask", help="a fold method whose 0-shot policies to roll out")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=5, help="reward blocks per policy (the grid's --episodes)")
    ap.add_argument("--cells", type=Path, help="a cells.json of the grid: check each 0-shot return against it")
    args = ap.parse_args()
    torch.set_num_threads(1)
    suite = get_suite(args.suite)
    store = Store(suite)
    shares: dict[str, float] = {}

    def share(key: str) -> float:
        if key not in shares:
            shares[key] = on_back(store.load_trajectories(suite.unit(key)).obs)
        return shares[key]

    entries = cache_entries(args.method, args.suite, args.seeds, {}, envs={args.env})
    print(f"## {args.env} training pools (share of the 100 shipped rollouts' steps on the back)\n")
    print("| fold | evaluation variant | its share | pool variants | mostly on their backs | pool's share |")
    print("|---|---|---|---|---|---|")
    for job, _ in entries:
        if job.seed != 0:
            continue
        pool = [share(k) for k in job.train_variants]
        tests = ", ".join(k.split("/", 1)[1] for k in job.variants)
        print(f"| {job.fold} | {tests} | {', '.join(f'{share(k):.1%}' for k in job.variants)} | {len(pool)} | "
              f"{sum(v > 0.5 for v in pool)} | {np.mean(pool):.0%} |")
    stored = {}
    if args.cells:
        stored = {(c["variant"], int(c["seed"])): c for c in json.loads(args.cells.read_text())["cells"]
                  if c["method"] == args.method and int(c["shots"]) == 0 and c["status"] == "ok"}
    config_hash = describe_method(args.method, {}, None).config_hash
    print(f"\n## {args.method} at 0 shots ({args.episodes} reward blocks of {suite.evaluation.steps} steps)\n")
    print("| fold | seed | evaluation variant | return | target's return | normalised | on its back | stored cell |")
    print("|---|---|---|---|---|---|---|---|")
    mismatches = 0
    for job, path in entries:
        if path is None:
            continue
        method = pretrain_cache.load(path, name=args.method, config_hash=config_hash)
        for key in job.variants:
            unit = suite.unit(key)
            make = functools.partial(make_env, unit.env, unit.variant, getattr(unit, "models", "v5"))
            seed = reward_seed(suite.name, key, job.seed)
            traj, stats = rollout(make, lambda o: method.predict(o.copy()), args.episodes,  # noqa: B023 (used here)
                                  suite.evaluation.steps, seed)
            variant = key.split("/", 1)[1]
            cell = stored.get((variant, job.seed))
            check = "-"
            if cell is not None:
                same = abs(cell["reward"] - stats.mean_return) <= 1e-6 * max(1.0, abs(cell["reward"]))
                check = "same" if same else f"DIFFERS ({cell['reward']:.1f})"
                mismatches += not same
            target = f"{cell['target_reward']:.0f}" if cell else "-"
            norm = f"{stats.mean_return / cell['target_reward']:.3f}" if cell else "-"
            print(f"| {job.fold} | {job.seed} | {variant} | {stats.mean_return:.0f} | {target} | {norm} | "
                  f"{on_back(traj.obs):.0%} | {check} |")
    if mismatches:
        raise SystemExit(f"{mismatches} returns differ from --cells: another pretrained state than the grid's")


if __name__ == "__main__":
    main()
