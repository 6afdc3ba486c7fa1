"""Running a policy in an env the way the official iMuJoCo README does: fixed blocks of steps,
resetting whenever an episode ends, deterministic actions. One loop serves the dataset builder
(trajectories of the target policy), policy evaluation (return and forward distance) and the runner's
reward metric for adapted policies.

All ``n`` blocks run in lock-step, one env each, so the policy is queried once per step on a batch of
``n`` observations. Reset seeds are derived from names (:mod:`fsbench.seeding`), never from global state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from fsbench.seeding import derive_seed
from fsbench.trajectories import Trajectories

ActFn = Callable[[np.ndarray], np.ndarray]
"""A batched policy: observations ``(n, obs_dim)`` -> actions ``(n, act_dim)``."""


@dataclass(frozen=True)
class RolloutStats:
    """Per-block return (sum of rewards over the block) and forward distance (torso x travelled)."""

    returns: np.ndarray
    distances: np.ndarray
    episodes: np.ndarray

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def mean_distance(self) -> float:
        return float(np.mean(self.distances))

    def to_dict(self) -> dict[str, float]:
        return {
            "mean_return": self.mean_return, "std_return": float(np.std(self.returns)),
            "mean_forward_distance": self.mean_distance, "mean_episodes": float(np.mean(self.episodes)),
            "blocks": len(self.returns),
        }


def _x(env: gym.Env) -> float:
    return float(env.unwrapped.data.qpos[0])  # type: ignore[attr-defined]


def rollout(make_env: Callable[[], gym.Env], act: ActFn, n: int, steps: int, seed: object,
            record: bool = True, progress: Callable[[int], None] | None = None) -> tuple[Trajectories | None, RolloutStats]:
    """Run ``n`` blocks of ``steps`` steps of ``act``; return the trajectories (if ``record``) and stats.

    ``seed`` names the blocks: the reset of episode ``j`` in block ``i`` uses ``derive_seed(seed, i, j)``.
    ``progress`` is called with the number of lock-step steps done, every 50 steps and at the end.
    """
    envs = [make_env() for _ in range(n)]
    try:
        episode = np.zeros(n, dtype=np.int64)
        obs_now = []
        first_seeds = np.array([derive_seed(seed, i, 0) for i in range(n)], dtype=np.int64)
        for i, env in enumerate(envs):
            o, _ = env.reset(seed=int(first_seeds[i]))
            obs_now.append(o)
        obs_dim = envs[0].observation_space.shape[0]  # type: ignore[index]
        act_dim = envs[0].action_space.shape[0]  # type: ignore[index]
        shape = (n, steps)
        obs = np.zeros((*shape, obs_dim), np.float32) if record else None
        actions = np.zeros((*shape, act_dim), np.float32) if record else None
        rewards = np.zeros(shape, np.float32)
        terminated = np.zeros(shape, bool)
        truncated = np.zeros(shape, bool)
        reset_seeds = np.full(shape, -1, np.int64)
        reset_seeds[:, 0] = first_seeds
        distance = np.zeros(n)
        x_start = np.array([_x(e) for e in envs])
        current = np.stack(obs_now).astype(np.float32)
        for t in range(steps):
            a = np.asarray(act(current), dtype=np.float32)
            if a.shape != (n, act_dim):
                raise ValueError(f"policy returned actions of shape {a.shape}, expected {(n, act_dim)}")
            if record:
                obs[:, t] = current  # type: ignore[index]
                actions[:, t] = a  # type: ignore[index]
            for i, env in enumerate(envs):
                o, r, term, trunc, _ = env.step(a[i])
                rewards[i, t], terminated[i, t], truncated[i, t] = r, term, trunc
                if (term or trunc) and t + 1 < steps:
                    distance[i] += _x(env) - x_start[i]
                    episode[i] += 1
                    s = derive_seed(seed, i, int(episode[i]))
                    o, _ = env.reset(seed=s)
                    reset_seeds[i, t + 1] = s
                    x_start[i] = _x(env)
                current[i] = o
            if progress is not None and ((t + 1) % 50 == 0 or t + 1 == steps):
                progress(t + 1)
        distance += np.array([_x(e) for e in envs]) - x_start
        stats = RolloutStats(rewards.sum(axis=1), distance, episode + 1)
        traj = Trajectories(obs, actions, rewards, terminated, truncated, reset_seeds) if record else None  # type: ignore[arg-type]
        return traj, stats
    finally:
        for env in envs:
            env.close()
