"""Rollout generation throughput: fsbench's lock-step batched loop against a naive per-env loop.

:func:`fsbench.rollouts.rollout` runs ``n`` envs in lock-step and queries the policy once per step on
all ``n`` observations; the naive loop runs the envs one after another and queries the policy on one
observation per step (what a straightforward ``sampler.py``-style generator does). Both make their
envs the same way (``fsbench.envs.make_env``: ``gym.make`` with Gymnasium's PassiveEnvChecker,
OrderEnforcing and TimeLimit wrappers), reset with the same derived seeds, record obs/actions/rewards,
and use the same untrained :class:`~fsbench.policy.PolicyNetwork` on Hopper (which falls within
tens of steps, so resets are frequent: a worst case for per-step overhead). Env creation is included,
since ``rollout`` creates its envs, and reported separately.

A third section splits one env step's cost by wrapper (raw MuJoCo env, TimeLimit only, without the
env checker, the full ``gym.make`` stack) and times the policy call for batches of 1 and ``n``, which
is where the batched loop's win comes from.

    python benchmarks/bench_rollouts.py --steps 100 --sizes 1,10,100
    python benchmarks/bench_rollouts.py --lean-steps 300 --lean-n 20     # lean vs Gymnasium step, 3 envs

The "lean vs env.step" section times :func:`fsbench.rollouts.rollout` with its lean stepping path
(the default) against ``lean=False`` (every step through ``env.step``) on Hopper, HalfCheetah and
Walker2d in the same run, in CPU time (``time.process_time``: on shared cores wall time counts
other processes' slices), best of ``--repeats``, and checks the two give identical trajectories.

Wall-clock best of ``--repeats``; noisy on a loaded machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from collections.abc import Callable

import numpy as np


def naive_rollout(make: Callable[[], object], act: Callable[[np.ndarray], np.ndarray], n: int, steps: int,
                  seed: object) -> np.ndarray:
    """One env at a time, one unbatched policy call per step; returns obs ``(n, steps, obs_dim)``."""
    from fsbench.seeding import derive_seed

    out = None
    for i in range(n):
        env = make()
        obs, _ = env.reset(seed=derive_seed(seed, i, 0))  # type: ignore[attr-defined]
        if out is None:
            out = np.zeros((n, steps, obs.shape[0]), np.float32)
            actions = np.zeros((n, steps, env.action_space.shape[0]), np.float32)  # type: ignore[attr-defined]
            rewards = np.zeros((n, steps), np.float32)
        episode = 0
        for t in range(steps):
            a = act(np.asarray(obs, np.float32)[None])[0]
            out[i, t], actions[i, t] = obs, a
            obs, r, term, trunc, _ = env.step(a)  # type: ignore[attr-defined]
            rewards[i, t] = r
            if (term or trunc) and t + 1 < steps:
                episode += 1
                obs, _ = env.reset(seed=derive_seed(seed, i, episode))  # type: ignore[attr-defined]
        env.close()  # type: ignore[attr-defined]
    assert out is not None
    return out


def best_of(repeats: int, fn: Callable[[], object]) -> tuple[float, object]:
    best, result = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def step_costs(steps: int, rounds: int = 3) -> dict[str, float]:
    """Microseconds per env step (random actions, resets excluded from the count) per wrapper stack."""
    import gymnasium as gym
    from gymnasium.wrappers import TimeLimit

    from fsbench.envs import make_env, make_mujoco_env

    stacks: dict[str, Callable[[], gym.Env]] = {
        "raw HopperEnv (unwrapped)": lambda: make_mujoco_env("Hopper"),
        "TimeLimit(HopperEnv)": lambda: TimeLimit(make_mujoco_env("Hopper"), 1000),
        "gym.make, disable_env_checker=True": lambda: gym.make("fsbench/Hopper-base-v0", disable_env_checker=True),
        "gym.make (fsbench.envs.make_env)": lambda: make_env("Hopper"),
    }
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, size=(steps, 3)).astype(np.float32)
    out: dict[str, float] = {}
    for _ in range(rounds):  # interleaved rounds, best of each: load spikes hit every stack alike
        for name, make in stacks.items():
            env = make()
            env.reset(seed=0)
            t0 = time.perf_counter()
            for t in range(steps):
                _, _, term, trunc, _ = env.step(acts[t])
                if term or trunc:
                    env.reset()
            us = (time.perf_counter() - t0) / steps * 1e6
            out[name] = min(out.get(name, float("inf")), us)
            env.close()
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100, help="steps per trajectory")
    ap.add_argument("--sizes", default="1,10,100", help="numbers of trajectories n, comma separated")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--lean-steps", type=int, default=300, help="steps per block in the lean-vs-env.step section")
    ap.add_argument("--lean-n", type=int, default=20, help="blocks (lock-step envs) in the lean-vs-env.step section")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]

    import torch

    torch.set_num_threads(1)
    tmp = tempfile.TemporaryDirectory(prefix="bench-rollouts-")
    os.environ["FSBENCH_HOME"] = tmp.name

    from fsbench.envs import make_env
    from fsbench.policy import PolicyNetwork
    from fsbench.rollouts import rollout

    torch.manual_seed(0)
    net = PolicyNetwork(11, 3)
    make = lambda: make_env("Hopper")

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, load avg {load:.2f}; torch {torch.__version__}, "
          f"1 thread")
    print(f"Hopper, untrained PolicyNetwork, {args.steps} steps per trajectory, best of {args.repeats} "
          f"(env creation included)")
    rollout(make, net.act, 2, 5, "warm-up")  # first-call costs (MuJoCo, torch kernels) out of the timings
    naive_rollout(make, net.act, 2, 5, "warm-up")
    print(f"{'n':>5} {'env steps':>10} {'batched rollout':>17} {'naive loop':>14} {'speed-up':>9} {'same obs':>9}")
    for n in sizes:
        tb, res = best_of(args.repeats, lambda n=n: rollout(make, net.act, n, args.steps, "bench"))
        tn, naive_obs = best_of(args.repeats, lambda n=n: naive_rollout(make, net.act, n, args.steps, "bench"))
        traj = res[0]  # type: ignore[index]
        same = bool(np.array_equal(traj.obs, naive_obs))
        total = n * args.steps
        print(f"{n:>5} {total:>10} {total / tb:>11.0f} st/s {total / tn:>9.0f} st/s {tn / tb:>8.2f}x {same!s:>9}")

    t0 = time.perf_counter()
    envs = [make() for _ in range(20)]
    create = (time.perf_counter() - t0) / 20 * 1e3
    for e in envs:
        e.close()
    print(f"\nenv creation (make_env('Hopper')): {create:.2f} ms per env")
    print("cost of one env step by wrapper stack (random actions):")
    for name, us in step_costs(max(2000, args.steps * 10)).items():
        print(f"  {name:<38} {us:7.1f} us/step")
    print("policy call (PolicyNetwork.act):")
    for b in sorted({1, *sizes}):
        obs = np.zeros((b, 11), np.float32)
        reps = 2000 if b <= 10 else 300
        net.act(obs)
        t0 = time.perf_counter()
        for _ in range(reps):
            net.act(obs)
        dt = (time.perf_counter() - t0) / reps
        print(f"  batch {b:>4}: {dt * 1e6:8.1f} us per call, {dt / b * 1e6:7.2f} us per observation")
    lean_vs_gymnasium(args.lean_n, args.lean_steps, args.repeats)
    tmp.cleanup()


def lean_vs_gymnasium(n: int, steps: int, repeats: int) -> None:
    """env-steps/s (CPU time) of rollout's lean stepping path and of env.step, per env, same run."""
    import gymnasium as gym
    import torch

    from fsbench.policy import PolicyNetwork
    from fsbench.rollouts import rollout

    print(f"\nrollout, lean stepping vs env.step ({n} envs x {steps} steps, untrained policy, CPU time, "
          f"best of {max(repeats, 1)}):")
    print(f"  {'env':<12} {'env.step':>12} {'lean':>12} {'speed-up':>9} {'identical':>10}")
    for env in ("Hopper", "HalfCheetah", "Walker2d"):
        probe = gym.make(f"fsbench/{env}-base-v0")
        torch.manual_seed(0)
        net = PolicyNetwork(probe.observation_space.shape[0], probe.action_space.shape[0])  # type: ignore[index]
        probe.close()

        def make(env: str = env) -> gym.Env:
            return gym.make(f"fsbench/{env}-base-v0")

        best: dict[bool, float] = {}
        out: dict[bool, object] = {}
        for _ in range(max(repeats, 1)):
            for lean in (False, True):  # interleaved, so a load spike hits both
                t0 = time.process_time()
                out[lean] = rollout(make, net.act, n, steps, "bench-lean", lean=lean)[0]
                best[lean] = min(best.get(lean, float("inf")), time.process_time() - t0)
        same = all(np.array_equal(getattr(out[True], f), getattr(out[False], f))
                   for f in ("obs", "actions", "rewards", "terminated", "truncated", "reset_seeds"))
        total = n * steps
        print(f"  {env:<12} {total / best[False]:>8.0f} st/s {total / best[True]:>8.0f} st/s "
              f"{best[False] / best[True]:>8.2f}x {same!s:>10}")


if __name__ == "__main__":
    main()
