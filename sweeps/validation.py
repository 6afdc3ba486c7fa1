"""What the validation sweeps share: one task scored with the evaluation protocol, on data the leaderboard never reads.

A sweep chooses a hyperparameter on training data only (a fold's training variant, or a suite's
training-only variant), so it must score exactly as the runner does: the K-shot support and the query
drawn by :mod:`fsbench.tasks` for ``(suite, variant, K, seed)``, ``adapt`` on a fresh copy of the
pretrained method, the mean squared error of ``predict`` over the query steps and action dims.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from fsbench.batched import adapt_many, predict_many
from fsbench.envs import base_gym_id
from fsbench.method import PretrainContext, Support, TrainingTask
from fsbench.store import Store
from fsbench.suite import Unit
from fsbench.tasks import TaskKey, query_indices, support_indices, task_seed
from fsbench.trajectories import Trajectories


def env_spaces(env: str) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """The base env's observation and action spaces."""
    e = gym.make(base_gym_id(env))
    spaces = (e.observation_space, e.action_space)
    e.close()
    return spaces  # type: ignore[return-value]


def pretrain_context(suite: str, env: str, store: Store, spaces: tuple[gym.spaces.Box, gym.spaces.Box],
                     fold: str | None, seed: int, training_tasks: Callable[[], list[TrainingTask]] = list,
                     ) -> PretrainContext:
    """A :class:`PretrainContext` on the CPU whose base policy is the store's and whose training tasks are given."""
    return PretrainContext(suite=suite, env=env, base_env_id=base_gym_id(env), fold=fold, seed=seed, device="cpu",
                           cache_dir=Path("/tmp/fsbench-sweep"), observation_space=spaces[0], action_space=spaces[1],
                           _base_policy=lambda: store.load_policy(Unit(env, None)), _training_tasks=training_tasks)


def task_loss(method: Any, traj: Trajectories, task: TaskKey, spaces: tuple[gym.spaces.Box, gym.spaces.Box]) -> float:
    """The query loss of ``task`` (the runner's protocol) for a copy of the pretrained ``method`` adapted to its support."""
    m = copy.deepcopy(method)
    m.adapt(Support(traj[support_indices(task, len(traj))], spaces[0], spaces[1], task_seed(task)))
    q_obs, q_act = traj[query_indices(task, len(traj))].flat()
    return float(np.mean((m.predict(q_obs).astype(np.float64) - q_act) ** 2))


def task_losses(method: Any, trajs: Sequence[Trajectories], tasks: Sequence[TaskKey],
                spaces: tuple[gym.spaces.Box, gym.spaces.Box]) -> list[float]:
    """:func:`task_loss` of every ``(trajs[i], tasks[i])``, the copies adapted and scored together as the
    runner's batched cells are (:func:`fsbench.batched.adapt_many`, :func:`fsbench.batched.predict_many`;
    bitwise the one-task path on the CPU, ``tests/test_batched_adaptation.py``), which is several times
    cheaper at small adaptation minibatches."""
    if len(trajs) != len(tasks):
        raise ValueError(f"{len(trajs)} trajectory sets for {len(tasks)} tasks")
    methods = [copy.deepcopy(method) for _ in tasks]
    adapt_many(methods, [Support(t[support_indices(k, len(t))], spaces[0], spaces[1], task_seed(k))
                         for t, k in zip(trajs, tasks, strict=True)])
    queries = [t[query_indices(k, len(t))].flat() for t, k in zip(trajs, tasks, strict=True)]
    preds = predict_many(methods, [obs for obs, _ in queries])
    return [float(np.mean((p.astype(np.float64) - act) ** 2)) for p, (_, act) in zip(preds, queries, strict=True)]
