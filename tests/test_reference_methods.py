"""The five reference methods (the ``fsbench-methods`` plugin): protocol, schedules and invariants.

Pretraining contexts are built here from real Hopper rollouts of random networks (a few short
trajectories per variant), with a fixed random network standing in for the base SAC actor.
"""

from __future__ import annotations

import copy
import dataclasses
from importlib.metadata import entry_points
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import fsbench  # noqa: F401  (registers the fsbench/* envs)
from fsbench.method import Method, PretrainContext, Support, TrainingTask, method_config
from fsbench.policy import PolicyNetwork
from fsbench.registry import instantiate
from fsbench.report import load_results
from fsbench.rollouts import rollout
from fsbench.training import BCConfig
from fsbench.trajectories import Trajectories

fsbench_methods = pytest.importorskip("fsbench_methods", reason="install the plugin: pip install -e methods --no-deps")
from fsbench_methods import MAML, FineTuning, HeadFineTuning, MultiTask, Scratch
from fsbench_methods import maml as maml_module
from fsbench_methods import multitask as multitask_module

ENTRY_POINTS = {"scratch": Scratch, "finetune": FineTuning, "headft": HeadFineTuning, "maml": MAML,
                "multitask": MultiTask}
BASE_ID = "fsbench/Hopper-base-v0"
TRAINING = {"Hopper/massinc-200-torsogeom": "mass", "Hopper/jointdec-50-thighjoint": "joint"}
HELD_OUT = "Hopper/lengthinc-100-footgeom"
TRAJ, STEPS = 4, 40


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """These networks and batches are tiny: one intra-op thread is fastest, and on a machine whose cores
    are busy more threads mostly wait for each other (measured: a 20-epoch fit of 150 samples takes
    60 ms on one thread, 2-3 s on two)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _random_net(seed: int, obs_dim: int = 11, act_dim: int = 3) -> PolicyNetwork:
    net = PolicyNetwork(obs_dim, act_dim)
    net.reset_glorot(torch.Generator().manual_seed(seed))
    with torch.no_grad():  # non-zero biases, so a bias that is (not) trained shows
        for layer in net.linear_layers():
            layer.bias.uniform_(-0.1, 0.1, generator=torch.Generator().manual_seed(seed + 1))
    return net.eval()


def _gym_id(key: str) -> str:
    env, variant = key.split("/")
    return f"fsbench/{env}-{variant}-v0"


@pytest.fixture(scope="module")
def data() -> dict[str, Trajectories]:
    """A few short rollouts of a random network in two training variants, one held-out variant and the base env."""
    actor = _random_net(7)
    out = {}
    for key in [*TRAINING, HELD_OUT, "Hopper/base"]:
        traj, _ = rollout(lambda k=key: gym.make(_gym_id(k)), actor.act, n=TRAJ, steps=STEPS, seed=("test", key))
        out[key] = traj
    return out


@pytest.fixture(scope="module")
def base_policy() -> PolicyNetwork:
    return _random_net(3)


def make_ctx(data: dict[str, Trajectories], base_policy: PolicyNetwork, tmp_path, seed: int = 0,
             training: dict[str, str] | None = None, fold: str | None = "length") -> PretrainContext:
    env = gym.make(BASE_ID)
    tasks = [TrainingTask(k, c, data[k]) for k, c in (TRAINING if training is None else training).items()]
    return PretrainContext(
        suite="test", env="Hopper", base_env_id=BASE_ID, fold=fold, seed=seed, device="cpu", cache_dir=tmp_path,
        observation_space=env.observation_space, action_space=env.action_space,
        _base_policy=lambda: copy.deepcopy(base_policy), _training_tasks=lambda: list(tasks))


def make_support(data: dict[str, Trajectories], seed: int = 11, shots: int = 2) -> Support:
    env = gym.make(BASE_ID)
    return Support(data[HELD_OUT][list(range(shots))], env.observation_space, env.action_space, seed=seed)


SMALL = {
    "maml": {"meta_iterations": 3, "meta_batch_size": 8, "meta_shots": 1, "support_samples": 16, "query_samples": 16},
    "multitask": {"pretrain_epochs": 2, "pretrain_batch_size": 64},
}


def small(name: str, **overrides) -> Method:
    cls = ENTRY_POINTS[name]
    return cls(method_config(cls, {**SMALL.get(name, {}), **overrides}))


def state(net: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


# --- registration and protocol ---------------------------------------------------------------------


def test_entry_points_name_the_five_classes_and_the_two_baselines():
    from fsbench_methods import LinearPolicy, MeanAction

    found = {ep.name: ep for ep in entry_points(group="fsbench.methods") if ep.value.startswith("fsbench_methods.")}
    assert set(found) == {*ENTRY_POINTS, "mean", "linear"}
    for name, cls in {**ENTRY_POINTS, "mean": MeanAction, "linear": LinearPolicy}.items():
        assert found[name].load() is cls
        assert found[name].dist is not None and found[name].dist.name == "fsbench-methods"


@pytest.mark.parametrize("name", sorted(ENTRY_POINTS))
def test_config_is_a_documented_dataclass_with_paper_adaptation(name):
    registry = pytest.importorskip("fsbench.registry")
    cls = ENTRY_POINTS[name]
    assert registry.load_method(name) is cls
    assert dataclasses.is_dataclass(cls.Config)
    docs = registry.field_docs(cls.Config)
    assert [f.name for f in dataclasses.fields(cls.Config) if not docs.get(f.name)] == []
    cfg = method_config(cls, {"adapt_epochs": "20"})
    a = cfg.adaptation()
    assert (a.epochs, a.lr, a.weight_decay, a.milestones, a.gamma, a.batch_size, a.fused_adam) == \
        (20, 1e-3, 1e-5, (0.5, 0.75), 0.5, 8, False)  # protocol 2: batch 8 (sweeps/README.md), default Adam
    assert method_config(cls, {}).adaptation() == BCConfig()  # one protocol: the methods' and fsbench's defaults
    p1 = method_config(cls, {"adapt_batch_size": "256"}).adaptation()
    assert (p1.batch_size, p1.fused_adam) == (256, False)  # protocol 1 stays one override away
    assert cls.uses_folds is (name in ("maml", "multitask"))
    assert isinstance(cls(cfg), Method)


@pytest.mark.parametrize("name", sorted(ENTRY_POINTS))
def test_predict_contract_adapt_and_schedule(name, data, base_policy, tmp_path):
    method = small(name)
    method.pretrain(make_ctx(data, base_policy, tmp_path))
    obs = data[HELD_OUT].obs[2, :7].copy()
    before = obs.copy()
    zero_shot = method.predict(obs)
    assert zero_shot.dtype == np.float32 and zero_shot.shape == (7, 3)
    assert np.all(np.abs(zero_shot) <= 1) and np.array_equal(obs, before)
    np.testing.assert_array_equal(method.predict(obs.astype(np.float64)), zero_shot)
    with pytest.raises(ValueError):
        method.predict(obs[0])

    pretrained = copy.deepcopy(method)  # what the runner does per task
    method.adapt(make_support(data))
    assert method.fit_result.lrs == [1e-3] * 10 + [5e-4] * 5 + [2.5e-4] * 5
    assert method.fit_result.steps == 200  # 2 shots x 40 steps = 80 samples: 10 minibatches of 8 per epoch
    assert not np.array_equal(method.predict(obs), zero_shot)
    np.testing.assert_array_equal(pretrained.predict(obs), zero_shot)  # the copy is untouched

    again = copy.deepcopy(pretrained)
    again.adapt(make_support(data))
    np.testing.assert_array_equal(again.predict(obs), method.predict(obs))  # adaptation is reproducible


def test_check_method_passes_for_all_five():
    """The conformance checks a third party runs (``fsbench.testing.check_method``) pass for every reference
    method. Four adaptation epochs instead of 20 (the milestones still fall at epochs 2 and 3): the checks
    are about the protocol (shapes, determinism, no carry-over between tasks), not accuracy, and its eight
    adaptations at protocol 2's minibatch 8 were most of this test's ~50 s on the 2-core machine."""
    testing = pytest.importorskip("fsbench.testing", reason="fsbench.testing.check_method is not written yet")
    for name, cls in ENTRY_POINTS.items():
        testing.check_method(cls, config=method_config(cls, {**SMALL.get(name, {}), "adapt_epochs": 4}))


# --- Fine-Tuning, Head Fine-Tuning, Scratch --------------------------------------------------------


def test_finetune_starts_exactly_at_base_policy(data, base_policy, tmp_path):
    method = small("finetune")
    method.pretrain(make_ctx(data, base_policy, tmp_path))
    obs = data[HELD_OUT].flat()[0]
    np.testing.assert_array_equal(method.predict(obs), base_policy.act(obs))
    method.adapt(make_support(data))
    changed = {k for k, v in state(method.net).items() if not torch.equal(v, base_policy.state_dict()[k])}
    assert changed == set(base_policy.state_dict())  # every parameter is adapted


def test_headft_changes_only_the_head(data, base_policy, tmp_path):
    method = small("headft")
    method.pretrain(make_ctx(data, base_policy, tmp_path))
    obs = data[HELD_OUT].flat()[0]
    np.testing.assert_array_equal(method.predict(obs), base_policy.act(obs))
    before = state(method.net)
    method.adapt(make_support(data))
    after = state(method.net)
    for k in before:
        if k.startswith("head."):
            assert not torch.equal(before[k], after[k]), k
        else:
            assert torch.equal(before[k], after[k]), k
            assert method.net.get_parameter(k).grad is None  # backward never reached the body


def test_scratch_init_depends_on_both_seeds(data, base_policy, tmp_path):
    def init(pretrain_seed: int, support_seed: int | None) -> dict[str, torch.Tensor]:
        method = small("scratch", adapt_epochs=0)
        method.pretrain(make_ctx(data, base_policy, tmp_path, seed=pretrain_seed))
        if support_seed is not None:
            method.adapt(make_support(data, seed=support_seed))  # 0 epochs: the fresh init itself
        return state(method.net)

    def same(a, b):
        return all(torch.equal(a[k], b[k]) for k in a)

    assert same(init(0, None), init(0, None))
    assert not same(init(0, None), init(1, None))
    assert same(init(0, 5), init(0, 5))
    assert not same(init(0, 5), init(1, 5))
    assert not same(init(0, 5), init(0, 6))
    assert not same(init(0, 5), init(0, None))
    net = PolicyNetwork(11, 3)  # it is a Glorot init: zero biases, uniform weights within the Glorot bound
    net.load_state_dict(init(0, 5))
    for layer in net.linear_layers():
        bound = float(np.sqrt(6 / (layer.in_features + layer.out_features)))
        assert torch.all(layer.bias == 0) and layer.weight.abs().max() <= bound


def test_scratch_adapt_does_not_depend_on_earlier_tasks(data, base_policy, tmp_path):
    method = small("scratch")
    method.pretrain(make_ctx(data, base_policy, tmp_path))
    fresh = copy.deepcopy(method)
    method.adapt(make_support(data, seed=1))
    method.adapt(make_support(data, seed=2))
    fresh.adapt(make_support(data, seed=2))
    assert all(torch.equal(a, b) for a, b in zip(state(method.net).values(), state(fresh.net).values(), strict=True))


# --- Multi-Task ------------------------------------------------------------------------------------


def test_multitask_schedule_halves_after_epochs_25_and_37():
    schedule = MultiTask(MultiTask.Config()).pretraining()
    assert schedule.milestone_epochs() == [25, 37]
    assert (schedule.epochs, schedule.lr, schedule.weight_decay) == (50, 0.01, 1e-5)


def test_multitask_pretrain_lrs(data, base_policy, tmp_path):
    method = small("multitask", pretrain_epochs=50, pretrain_batch_size=1024)
    method.pretrain(make_ctx(data, base_policy, tmp_path))
    assert method.pretrain_result.lrs == [0.01] * 25 + [0.005] * 12 + [0.0025] * 13


def _marked(marker: float, n: int = 3, steps: int = 5, obs_dim: int = 11, act_dim: int = 3) -> Trajectories:
    """Trajectories whose obs[..., 0] is ``marker`` and obs[..., 1] the trajectory index."""
    obs = np.zeros((n, steps, obs_dim), np.float32)
    obs[..., 0] = marker
    obs[..., 1] = np.arange(n)[:, None]
    z = np.zeros((n, steps))
    return Trajectories(obs, np.full((n, steps, act_dim), 0.1 * marker, np.float32), z.astype(np.float32),
                        z.astype(bool), z.astype(bool), np.full((n, steps), -1, np.int64))


def test_multitask_pools_exactly_the_training_variants(monkeypatch, tmp_path):
    seen = []
    real_fit = multitask_module.fit

    def spy(net, obs, actions, config, seed, params=None):
        seen.append(np.array(obs))
        return real_fit(net, obs, actions, config, seed, params)

    monkeypatch.setattr(multitask_module, "fit", spy)
    data = {"Hopper/a": _marked(1.0), "Hopper/b": _marked(2.0, n=2), HELD_OUT: _marked(99.0)}

    def no_base_policy():
        raise AssertionError("Multi-Task must not use the base SAC policy")

    env = gym.make(BASE_ID)
    tasks = [TrainingTask("Hopper/a", "mass", data["Hopper/a"]), TrainingTask("Hopper/b", "joint", data["Hopper/b"])]
    ctx = PretrainContext(suite="test", env="Hopper", base_env_id=BASE_ID, fold="length", seed=0, device="cpu",
                          cache_dir=tmp_path, observation_space=env.observation_space, action_space=env.action_space,
                          _base_policy=no_base_policy, _training_tasks=lambda: tasks)
    method = small("multitask")
    method.pretrain(ctx)
    assert len(seen) == 1
    pooled = seen[0]
    assert pooled.shape == (5 * 5, 11)
    assert sorted(np.unique(pooled[:, 0])) == [1.0, 2.0]
    assert method.pretrain_keys == ["Hopper/a", "Hopper/b"]


# --- MAML ------------------------------------------------------------------------------------------


def test_task_sampler_splits_each_variant_into_support_and_query():
    tasks = [TrainingTask("Hopper/a", "mass", _marked(1.0, n=6, steps=50)),
             TrainingTask("Hopper/b", "joint", _marked(2.0, n=4, steps=50))]
    sampler = maml_module.TaskSampler(tasks, shots=2, support_samples=32, query_samples=32)
    xs, ys, xq, _ = sampler.sample(200, np.random.default_rng(0))
    assert xs.shape == (200, 32, 11) and ys.shape == (200, 32, 3) and xq.shape == (200, 32, 11)
    variants = set()
    for b in range(200):
        (v,) = set(xs[b, :, 0].tolist()) | set(xq[b, :, 0].tolist())  # one variant per task
        variants.add(v)
        support, query = set(xs[b, :, 1].tolist()), set(xq[b, :, 1].tolist())
        assert len(support) <= 2 and not support & query
        torch.testing.assert_close(ys[b], torch.full_like(ys[b], 0.1 * v))
    assert variants == {1.0, 2.0}
    with pytest.raises(ValueError, match="meta_shots=4"):
        maml_module.TaskSampler(tasks, shots=4, support_samples=8, query_samples=8)


def _linear_tasks(shared: torch.Tensor, n: int, samples: int, gen: torch.Generator) -> maml_module.TaskBatch:
    """Toy tasks: y = tanh(W x) with W = shared + a small task-specific perturbation."""
    a, d = shared.shape
    w = shared + 0.3 * torch.randn(n, a, d, generator=gen)
    xs, xq = torch.randn(n, samples, d, generator=gen), torch.randn(n, samples, d, generator=gen)
    return xs, torch.tanh(xs @ w.transpose(1, 2)), xq, torch.tanh(xq @ w.transpose(1, 2))


def _toy_net(seed: int = 0) -> PolicyNetwork:
    net = PolicyNetwork(4, 2, hidden=(32, 32))
    net.reset_glorot(torch.Generator().manual_seed(seed))
    return net


def test_first_order_gradient_matches_an_explicit_loop():
    gen = torch.Generator().manual_seed(0)
    net, batch = _toy_net(), _linear_tasks(torch.randn(2, 4, generator=gen), 3, 20, gen)
    grads, losses = maml_module.first_order_meta_gradient(net, batch, inner_lr=0.01)
    expected = {k: torch.zeros_like(v) for k, v in net.named_parameters()}
    for b in range(3):
        task_net = copy.deepcopy(net)
        sgd = torch.optim.SGD(task_net.parameters(), lr=0.01)
        torch.nn.functional.mse_loss(task_net(batch[0][b]), batch[1][b]).backward()
        sgd.step()
        sgd.zero_grad()
        query = torch.nn.functional.mse_loss(task_net(batch[2][b]), batch[3][b])
        query.backward()
        torch.testing.assert_close(losses[b], query.detach())
        for k, p in task_net.named_parameters():
            expected[k] += p.grad / 3
    for k, value in expected.items():
        torch.testing.assert_close(grads[k], value, rtol=1e-4, atol=1e-6)


def test_first_order_step_descends_the_true_maml_objective():
    from torch.func import functional_call, grad, vmap

    gen = torch.Generator().manual_seed(1)
    net, batch = _toy_net(1), _linear_tasks(torch.randn(2, 4, generator=gen), 50, 32, gen)
    inner_lr = 0.01

    def mse(p, x, y):
        return torch.mean((functional_call(net, p, (x,)) - y) ** 2)

    def post_adaptation(p, xs, ys, xq, yq):
        g = grad(mse)(p, xs, ys)
        return mse({k: p[k] - inner_lr * g[k] for k in p}, xq, yq)

    def objective(p):  # the exact (second-order) MAML objective
        return vmap(post_adaptation, in_dims=(None, 0, 0, 0, 0))(p, *batch).mean()

    params = {k: v.detach() for k, v in net.named_parameters()}
    true = grad(objective)(params)
    fo, losses = maml_module.first_order_meta_gradient(net, batch, inner_lr)
    torch.testing.assert_close(losses.mean(), objective(params))
    dot = sum((fo[k] * true[k]).sum() for k in params)
    norm = torch.sqrt(sum((fo[k] ** 2).sum() for k in params) * sum((true[k] ** 2).sum() for k in params))
    assert dot / norm > 0.9  # -fo points downhill: negative inner product with the true gradient
    step = {k: params[k] - 0.05 * fo[k] for k in params}
    assert objective(step) < objective(params)


def test_meta_training_lowers_post_adaptation_query_loss():
    gen = torch.Generator().manual_seed(2)
    shared = torch.randn(2, 4, generator=gen)
    held_out = _linear_tasks(shared, 100, 64, gen)
    net = _toy_net(2)

    def evaluate() -> float:
        return float(maml_module.first_order_meta_gradient(net, held_out, inner_lr=0.01)[1].mean())

    before = evaluate()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = [maml_module.meta_step(net, opt, _linear_tasks(shared, 100, 32, gen), inner_lr=0.01) for _ in range(60)]
    after = evaluate()
    assert after < 0.5 * before
    assert np.mean(losses[-10:]) < np.mean(losses[:10])


def test_maml_pretrain_meta_trains_on_training_variants(data, base_policy, tmp_path):
    method = small("maml", meta_iterations=20)
    ctx = make_ctx(data, base_policy, tmp_path)
    initial = small("maml", meta_iterations=0)
    initial.pretrain(ctx)
    method.pretrain(ctx)
    assert len(method.meta_losses) == 20 and np.all(np.isfinite(method.meta_losses))
    assert not all(torch.equal(a, b) for a, b in zip(state(initial.net).values(), state(method.net).values(), strict=True))
    again = small("maml", meta_iterations=20)
    again.pretrain(ctx)
    assert again.meta_losses == method.meta_losses  # seeded: reproducible

    from_base = small("maml", meta_iterations=0, init="base")
    from_base.pretrain(ctx)
    obs = data[HELD_OUT].flat()[0]
    np.testing.assert_array_equal(from_base.predict(obs), base_policy.act(obs))
    with pytest.raises(ValueError, match="init"):
        small("maml", init="sac").pretrain(ctx)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("name", sorted(ENTRY_POINTS))
def test_methods_honour_cuda_device(name, data, base_policy, tmp_path):
    ctx = dataclasses.replace(make_ctx(data, base_policy, tmp_path), device="cuda")
    method = small(name)
    method.pretrain(ctx)
    assert next(method.net.parameters()).is_cuda
    method.adapt(make_support(data))
    assert next(method.net.parameters()).is_cuda
    out = method.predict(data[HELD_OUT].obs[0])
    assert out.dtype == np.float32 and out.shape == (STEPS, 3)


def test_the_reference_grid_ran_every_method_at_its_default_config():
    """``leaderboards/mini/cells.json``: every method's cells carry one config hash, its default's, so
    ``fsbench run --method NAME`` with no ``--method-config`` runs the configuration the leaderboard shows
    (Meta-Learning's rerun used ``meta_iterations=20000`` as an override before it became the default:
    the same hash). A default changed without rerunning its method's cells fails here."""
    cells, _, _ = load_results(Path(__file__).resolve().parents[1] / "leaderboards" / "mini" / "cells.json")
    hashes: dict[str, set[str | None]] = {}
    for cell in cells:
        hashes.setdefault(cell.key.method, set()).add(cell.config_hash)
    assert set(hashes) == {"finetune", "headft", "maml", "multitask", "scratch", "mean", "linear"}
    for name, found in sorted(hashes.items()):
        assert found == {instantiate(name, {})[2]}, name
