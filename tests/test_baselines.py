"""The interpretation baselines (``mean``, ``linear``) and Scratch's per-task 0-shot network, end to end on ``tiny``.

The runner calls ``adapt`` for every task, 0-shot included (with an empty support), so Scratch draws
a fresh Glorot network per evaluation task at 0 shots too (paper, App. "Scratch"), and ``mean`` and
``linear`` predict zeros at 0 shots. Both are checked against numbers recomputed here from the stored data
with the public API, not against recorded constants.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from fsbench.results import ResultsStore
from fsbench.runner import RunConfig, run
from fsbench.seeding import derive_seed
from fsbench.store import Store
from fsbench.suite import get_suite
from fsbench.tasks import TaskKey, query_indices, support_indices, task_seed

fsbench_methods = pytest.importorskip("fsbench_methods", reason="install the plugin: pip install -e methods --no-deps")
from fsbench_methods.common import glorot_network

SUITE = get_suite("tiny")
VARIANTS = ("massinc-200-torsogeom", "frictiondec-50-footgeom")
KEYS = tuple(f"Hopper/{v}" for v in VARIANTS)


@pytest.fixture(scope="module")
def cells(built_tiny: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str, int, int], Any]:
    results = tmp_path_factory.mktemp("baselines") / "r.sqlite"
    run(RunConfig(methods=("scratch", "mean", "linear"), suite="tiny", shots=(0, 2), seeds=2, envs=("Hopper",), variants=VARIANTS,
                  results=results, store_root=str(built_tiny.root), pretrain_cache=results.parent / "cache"),
        progress=False)
    with ResultsStore(results) as store:
        rows = store.cells()
    assert len(rows) == 3 * 2 * 2 * 2 and all(r.status == "ok" for r in rows), [r.error for r in rows if r.status != "ok"]
    return {(r.key.method, f"{r.key.env}/{r.key.variant}", r.key.shots, r.key.seed): r for r in rows}


def _query(built_tiny: Any, key: str, shots: int, seed: int) -> tuple[np.ndarray, np.ndarray, Any]:
    traj = Store(SUITE, built_tiny.root).load_trajectories(SUITE.unit(key))
    task = TaskKey(SUITE.name, key, shots, seed)
    q_obs, q_act = traj[query_indices(task, len(traj))].flat()
    return q_obs, q_act, traj[support_indices(task, len(traj))]


def test_scratch_zero_shot_is_a_fresh_network_per_task(cells: dict, built_tiny: Any) -> None:
    nets = {}
    for key in KEYS:
        for seed in (0, 1):
            task = TaskKey(SUITE.name, key, 0, seed)
            q_obs, q_act, support = _query(built_tiny, key, 0, seed)
            assert len(support) == 0
            net = glorot_network(q_obs.shape[1], q_act.shape[1], derive_seed("scratch", "init", seed, task_seed(task)))
            pred = net.act(q_obs).astype(np.float64)
            assert cells["scratch", key, 0, seed].query_loss == pytest.approx(float(np.mean((pred - q_act) ** 2)), rel=1e-6)
            nets[key, seed] = net
    w = {k: n.linear_layers()[0].weight for k, n in nets.items()}
    assert not torch.equal(w[KEYS[0], 0], w[KEYS[1], 0])  # two variants of one seed: two draws
    assert not torch.equal(w[KEYS[0], 0], w[KEYS[0], 1])  # one variant, two seeds: two draws


def test_mean_predicts_zeros_at_zero_shots_and_the_support_mean_after(cells: dict, built_tiny: Any) -> None:
    for key in KEYS:
        for seed in (0, 1):
            _, q_act, _ = _query(built_tiny, key, 0, seed)
            zero = cells["mean", key, 0, seed]
            assert zero.query_loss == pytest.approx(float(np.mean(q_act.astype(np.float64) ** 2)), rel=1e-6)
            assert zero.query_loss == pytest.approx(zero.zero_action_loss, rel=1e-9)
            _, q_act, support = _query(built_tiny, key, 2, seed)
            mean = support.flat()[1].astype(np.float64).mean(axis=0).astype(np.float32)
            expected = float(np.mean((mean.astype(np.float64) - q_act) ** 2))
            assert cells["mean", key, 2, seed].query_loss == pytest.approx(expected, rel=1e-6)
            assert cells["mean", key, 2, seed].query_loss < zero.query_loss * 1.5  # sanity: same scale as the floor


def test_mean_passes_the_conformance_checks() -> None:
    from fsbench_methods import MeanAction

    from fsbench.testing import check_method

    report = check_method(MeanAction)
    assert "zero_shot" in report.passed and "adapt" in report.passed


def test_linear_predicts_zeros_at_zero_shots_and_the_least_squares_fit_after(cells: dict, built_tiny: Any) -> None:
    for key in KEYS:
        for seed in (0, 1):
            zero = cells["linear", key, 0, seed]
            assert zero.query_loss == pytest.approx(zero.zero_action_loss, rel=1e-9)
            q_obs, q_act, support = _query(built_tiny, key, 2, seed)
            s_obs, s_act = support.flat()
            x = np.hstack([s_obs.astype(np.float64), np.ones((len(s_obs), 1))])
            coef = np.linalg.lstsq(x, s_act.astype(np.float64), rcond=None)[0]
            pred = np.clip(np.hstack([q_obs.astype(np.float64), np.ones((len(q_obs), 1))]) @ coef, -1, 1).astype(np.float32)
            expected = float(np.mean((pred.astype(np.float64) - q_act) ** 2))
            assert cells["linear", key, 2, seed].query_loss == pytest.approx(expected, rel=1e-6)
            assert cells["linear", key, 2, seed].query_loss < cells["mean", key, 2, seed].query_loss  # it uses the state


def test_linear_recovers_an_affine_target_and_passes_the_conformance_checks() -> None:
    import gymnasium as gym
    from fsbench_methods import LinearPolicy

    from fsbench.method import Support
    from fsbench.testing import check_method
    from fsbench.trajectories import Trajectories

    gen = np.random.default_rng(0)
    obs = gen.normal(size=(2, 50, 4)).astype(np.float32)
    w, b = gen.normal(scale=0.1, size=(4, 2)), np.array([0.2, -0.1])
    actions = (obs.astype(np.float64) @ w + b).astype(np.float32)
    shape = obs.shape[:2]
    traj = Trajectories(obs, actions, np.zeros(shape, np.float32), np.zeros(shape, bool), np.zeros(shape, bool),
                        np.full(shape, -1, np.int64))
    box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    method = LinearPolicy()
    method.obs_dim, method.act_dim, method.low, method.high = 4, 2, box.low.astype(np.float64), box.high.astype(np.float64)
    method.adapt(Support(traj, gym.spaces.Box(-np.inf, np.inf, (4,), np.float32), box, seed=0))
    test = gen.normal(size=(100, 4)).astype(np.float32)
    want = np.clip(test.astype(np.float64) @ w + b, -1, 1)
    assert np.allclose(method.predict(test), want, atol=1e-5)
    report = check_method(LinearPolicy)
    assert "zero_shot" in report.passed and "adapt" in report.passed
