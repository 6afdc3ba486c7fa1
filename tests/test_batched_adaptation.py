"""Batched adaptation (fsbench.batched, BatchAdaptable) equals the one-task path for every reference method.

The reference methods are pretrained (with small budgets) on synthetic Hopper-shaped data whose
actions come from a teacher PolicyNetwork, then each task is adapted twice: ``adapt`` on its own
deep copy and ``adapt_batch`` over copies for a batch mixing K = 0, 1 and 10 supports. On the CPU
the batched path is bitwise the one-task path (parameters, per-epoch losses, lrs, step counts).
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from fsbench_methods import MAML, FineTuning, HeadFineTuning, MultiTask, Scratch

from fsbench import adam_kernel
from fsbench.batched import FlatAdam, adapt_many, batch_adaptable, fit_batch, predict_many
from fsbench.cells import adapt_batch_bytes
from fsbench.method import BatchAdaptable, PretrainContext, Support, TrainingTask, method_config
from fsbench.policy import PolicyNetwork
from fsbench.training import BCConfig, fit, lr_schedule
from fsbench.trajectories import Trajectories

OBS, ACT, STEPS = 11, 3, 1000
"""Hopper's sizes; 1000-step trajectories (at the default minibatch 8, 125 minibatches per shot and epoch;
partial last minibatches are covered at batch 256 below: 700 = 2 x 256 + 188)."""
OBS_SPACE = gym.spaces.Box(-np.inf, np.inf, (OBS,), np.float64)
ACT_SPACE = gym.spaces.Box(-1.0, 1.0, (ACT,), np.float32)
TEACHER_SEED = 7
SMALL = {  # pretraining budgets small enough for a test; adaptation keeps the paper's schedule shape
    MAML: {"meta_iterations": 2, "meta_batch_size": 4, "meta_shots": 1, "support_samples": 16, "query_samples": 16},
    MultiTask: {"pretrain_epochs": 1},
}
METHODS = [FineTuning, HeadFineTuning, Scratch, MAML, MultiTask]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One torch thread, as the runner's tasks use: on shared cores, small ops with several threads
    spin-wait for preempted peers and run many times slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def teacher() -> PolicyNetwork:
    torch.manual_seed(TEACHER_SEED)
    return PolicyNetwork(OBS, ACT)


def trajectories(k: int, seed: int, steps: int = STEPS) -> Trajectories:
    """``k`` trajectories of random observations labelled by the teacher (smooth, policy-like targets)."""
    g = np.random.default_rng(seed)
    obs = g.standard_normal((k, steps, OBS)).astype(np.float32)
    actions = teacher().act(obs.reshape(-1, OBS)).reshape(k, steps, ACT)
    z = np.zeros((k, steps))
    return Trajectories(obs, actions, z.astype(np.float32), z.astype(bool), z.astype(bool),
                        np.full((k, steps), -1, np.int64))


def support(k: int, seed: int) -> Support:
    return Support(trajectories(k, 1000 + seed), OBS_SPACE, ACT_SPACE, seed)


def pretrained(cls: type, epochs: int = 3, **overrides: object) -> object:
    base = PolicyNetwork(OBS, ACT)
    with torch.no_grad():  # the "base policy": the teacher, perturbed (so Fine-Tuning has something to fit)
        for p, q in zip(base.parameters(), teacher().parameters(), strict=True):
            p.copy_(q + 0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(3)))
    tasks = [TrainingTask(f"Hopper/train-{i}", "mass", trajectories(3, 50 + i, 200)) for i in range(2)]
    ctx = PretrainContext(suite="test", env="Hopper", base_env_id="fsbench/Hopper-base-v0", fold="joint", seed=0,
                          device="cpu", cache_dir=Path(tempfile.gettempdir()), observation_space=OBS_SPACE,
                          action_space=ACT_SPACE, _base_policy=lambda: copy.deepcopy(base),
                          _training_tasks=lambda: tasks)
    method = cls(method_config(cls, {"adapt_epochs": epochs, **SMALL.get(cls, {}), **overrides}))
    method.pretrain(ctx)
    return method


def assert_same_adaptation(one, batched) -> None:
    for (name, p), q in zip(one.network.named_parameters(), batched.network.parameters(), strict=True):
        assert torch.equal(p, q), f"{name}: max diff {float((p - q).abs().max())}"
    assert batched.fit_result.losses == one.fit_result.losses
    assert batched.fit_result.lrs == one.fit_result.lrs
    assert batched.fit_result.steps == one.fit_result.steps


def adapt_both(method: object, supports: list[Support]) -> tuple[list, list]:
    """Copies of ``method`` adapted one task at a time and together (:func:`adapt_many`), checked equal."""
    one = [copy.deepcopy(method) for _ in supports]
    for m, s in zip(one, supports, strict=True):
        m.adapt(s)
    batched = [copy.deepcopy(method) for _ in supports]
    adapt_many(batched, supports)
    for a, b in zip(one, batched, strict=True):
        assert_same_adaptation(a, b)
    return one, batched


@pytest.mark.parametrize("cls", METHODS, ids=lambda c: c.__name__)
def test_batched_equals_one_task(cls):
    method = pretrained(cls)
    assert batch_adaptable(method) and isinstance(method, BatchAdaptable)
    supports = [support(1, 0), support(2, 1), support(0, 2), support(1, 3)]
    one, batched = adapt_both(method, supports)
    # the schedule really ran: 125 minibatches of 8 per epoch at K = 1, 250 at K = 2, none at 0
    assert [m.fit_result.steps for m in batched] == [375, 750, 0, 375]
    assert batched[0].fit_result.lrs == [1e-3, 5e-4, 2.5e-4]
    query = [trajectories(2, 9000 + i).flat()[0] for i in range(len(supports))]
    query[2] = query[2][:1234]  # queries of different lengths in one batch
    got = predict_many(batched, query)
    for a, q, p in zip(one, query, got, strict=True):
        assert p.dtype == np.float32 and p.shape == (len(q), ACT)
        np.testing.assert_array_equal(p, a.predict(q))  # bitwise, as the parameters
    if cls is HeadFineTuning:  # the body stays the pretrained one, bit for bit
        for m in batched:
            for p, q in zip(m.network.body.parameters(), method.network.body.parameters(), strict=True):
                assert torch.equal(p, q)
    if cls is not Scratch:  # adaptation moved the pretrained parameters (Scratch starts elsewhere anyway)
        assert not torch.equal(batched[1].network.head.weight, method.network.head.weight)


@pytest.mark.parametrize("cls", [FineTuning, HeadFineTuning], ids=lambda c: c.__name__)
def test_batched_equals_one_task_with_fused_adam(cls):
    """``adapt_fused_adam=true`` (torch's fused Adam, not the default) is bitwise the one-task path too,
    for a method training every layer and one training the head only."""
    method = pretrained(cls, epochs=1, adapt_fused_adam=True)
    supports = [support(1, 0), support(2, 1), support(1, 3)]
    one, _ = adapt_both(method, supports)
    default = pretrained(cls, epochs=1)
    default.adapt(supports[0])  # the fused kernel is another rounding of the same update: other bits
    assert not torch.equal(default.network.head.weight, one[0].network.head.weight)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("fused", [False, True])
def test_fit_batch_equals_fit_over_seeds(seed, fused):
    """The engine alone, with both Adam kernels: the same bits as ``fit`` per task, a partial last
    minibatch (700 = 2 x 256 + 188) and unequal sizes in one call."""
    config = BCConfig(epochs=4, batch_size=256, fused_adam=fused, lr=3e-3, milestones=(0.5, 0.75))
    g = np.random.default_rng(seed)
    sizes = [700, 1000, 700]
    nets = [PolicyNetwork(OBS, ACT) for _ in sizes]
    data = [(g.standard_normal((n, OBS)).astype(np.float32), g.uniform(-1, 1, (n, ACT)).astype(np.float32))
            for n in sizes]
    ref = [copy.deepcopy(n) for n in nets]
    ref_results = [fit(r, o, a, config, seed=seed * 10 + i) for i, (r, (o, a)) in enumerate(zip(ref, data, strict=True))]
    results = fit_batch(nets, [o for o, _ in data], [a for _, a in data], config, [seed * 10 + i for i in range(3)])
    assert results == ref_results
    for r, n in zip(ref, nets, strict=True):
        for p, q in zip(r.parameters(), n.parameters(), strict=True):
            assert torch.equal(p, q)


@pytest.mark.parametrize("fused", [False, True])
def test_adam_is_bitwise_whatever_the_stack_over_many_small_steps(fused):
    """Over the protocol's many minibatch-8 steps, a network adapted alone and the same network stacked
    with 2 others (at every position, and in a stack of another size) end bitwise equal, with either
    Adam, so a cell's numbers never depend on how many cells the runner stacked beside it. (The fused
    kernel rounds an element by its index within the tensor it is handed: over 64k-element slices of the
    flat buffer, as the engine once ran it, the stacked copies drifted by ~6e-8 after 250 steps.)"""
    g = np.random.default_rng(0)
    obs = g.standard_normal((1000, OBS)).astype(np.float32)
    act = np.tanh(g.standard_normal((1000, ACT))).astype(np.float32)
    net = PolicyNetwork(OBS, ACT)
    config = BCConfig(epochs=2, fused_adam=fused)
    assert config.batch_size == 8 and BCConfig().fused_adam is False
    alone = copy.deepcopy(net)
    fit(alone, obs, act, config, seed=3)
    for size in (3, 5):
        stacked = [copy.deepcopy(net) for _ in range(size)]
        fit_batch(stacked, [obs] * size, [act] * size, config, [3] * size)
        for other in stacked:
            for p, q in zip(alone.parameters(), other.parameters(), strict=True):
                assert torch.equal(p, q)


def test_fused_adam_over_flat_slices_is_not_bitwise():
    """The counterfactual that makes :meth:`StackedPolicy.task_parameters` necessary: torch's fused Adam
    over 64k-element slices of the stacked buffer (:meth:`StackedPolicy.parameters`) rounds some elements
    differently from the same tensors stepped one network at a time. If torch ever stops doing so this
    test fails, and the note in :meth:`~fsbench.batched.StackedPolicy.task_parameters` is out of date."""
    from fsbench.batched import StackedPolicy

    g = torch.Generator().manual_seed(0)
    nets = [PolicyNetwork(OBS, ACT) for _ in range(3)]
    trained = {(i, k) for i in range(len(nets[0].linear_layers())) for k in ("weight", "bias")}
    sliced, per_task = StackedPolicy(nets, trained), StackedPolicy(nets, trained)
    opts = [torch.optim.Adam(sliced.parameters(), lr=1e-3, fused=True),
            torch.optim.Adam(per_task.task_parameters(), lr=1e-3, fused=True)]
    for _ in range(250):
        grad = torch.randn(sliced.flat_grad.shape, generator=g) * 1e-2
        for stack, opt in zip((sliced, per_task), opts, strict=True):
            stack.flat_grad.copy_(grad)
            opt.step()
    assert not torch.equal(sliced.flat, per_task.flat)


@pytest.mark.parametrize("native", [False, None])
@pytest.mark.parametrize("weight_decay", [0.0, 1e-4])
def test_flat_adam_is_torch_adam(weight_decay, native):
    """FlatAdam over one flat buffer gives torch's default Adam's bits on the tensors it stands for,
    through an lr schedule's drops (lr read from param_groups), with and without weight decay, with
    torch's kernels (``native=False``) and with the one-pass kernel where this machine has it."""
    g = torch.Generator().manual_seed(0)
    shapes = [(256, 11), (256,), (256, 256), (256,), (3, 256), (3,)]
    tensors = [torch.randn(s, generator=g) for s in shapes]
    ref = [t.clone().requires_grad_() for t in tensors]
    flat = torch.cat([t.reshape(-1) for t in tensors])
    grad = torch.zeros_like(flat)
    config = BCConfig(epochs=6, lr=3e-3, weight_decay=weight_decay, milestones=(0.5, 0.75))
    opt_ref = torch.optim.Adam(ref, lr=config.lr, weight_decay=weight_decay)
    opt = FlatAdam(flat, grad, lr=config.lr, weight_decay=weight_decay, native=native)
    assert (opt.kernel is None) == (native is False or adam_kernel.load() is None)
    sched_ref, sched = lr_schedule(opt_ref, config), lr_schedule(opt, config)
    for epoch in range(config.epochs):
        for _ in range(5):
            grads = [torch.randn(t.shape, generator=g) * 1e-2 for t in tensors]
            for r, gr in zip(ref, grads, strict=True):
                r.grad = gr.clone()
            grad.copy_(torch.cat([gr.reshape(-1) for gr in grads]))
            opt_ref.step()
            opt.step()
        sched_ref.step()
        sched.step()
        assert opt.param_groups[0]["lr"] == opt_ref.param_groups[0]["lr"]
    assert opt.param_groups[0]["lr"] < config.lr  # the schedule dropped it
    assert torch.equal(flat, torch.cat([r.detach().reshape(-1) for r in ref]))


@pytest.mark.parametrize("cap", [None, 5000, 450, 256])
def test_epoch_samples(cap):
    """``epoch_samples`` trains on the first ``cap`` samples of each epoch's permutation (a fresh subset
    each epoch) and changes nothing at or above the data's size; ``fit_batch`` honours it bitwise."""
    config = BCConfig(epochs=3, batch_size=128, lr=3e-3, epoch_samples=cap)
    g = np.random.default_rng(5)
    sizes = [700, 1000]
    data = [(g.standard_normal((n, OBS)).astype(np.float32), g.uniform(-1, 1, (n, ACT)).astype(np.float32))
            for n in sizes]
    nets = [PolicyNetwork(OBS, ACT) for _ in sizes]
    ref = [copy.deepcopy(n) for n in nets]
    ref_results = [fit(r, o, a, config, seed=i) for i, (r, (o, a)) in enumerate(zip(ref, data, strict=True))]
    used = [n if cap is None else min(n, cap) for n in sizes]
    assert [r.steps for r in ref_results] == [3 * -(-u // 128) for u in used]
    full = [copy.deepcopy(n) for n in nets]
    full_results = [fit(f, o, a, BCConfig(epochs=3, batch_size=128, lr=3e-3), seed=i)
                    for i, (f, (o, a)) in enumerate(zip(full, data, strict=True))]
    for u, n, r, f, fr in zip(used, sizes, ref, full, full_results, strict=True):
        same = all(torch.equal(p, q) for p, q in zip(r.parameters(), f.parameters(), strict=True))
        assert same == (u == n)  # a cap at or above the size is bitwise the full pass
        if u == n:
            assert fr == ref_results[sizes.index(n)]
    results = fit_batch(nets, [o for o, _ in data], [a for _, a in data], config, [0, 1])
    assert results == ref_results
    for r, n in zip(ref, nets, strict=True):
        for p, q in zip(r.parameters(), n.parameters(), strict=True):
            assert torch.equal(p, q)
    with pytest.raises(ValueError, match="epoch_samples must be at least 1"):
        BCConfig(epoch_samples=0)


def test_zero_shot_and_empty_batches():
    method = pretrained(FineTuning)
    adapt_many([], [])
    assert predict_many([], []) == []
    copies = [copy.deepcopy(method) for _ in range(3)]  # 0-shot cells: no adapt, the pretrained network
    obs = [trajectories(1, i, 300).flat()[0] for i in range(3)]
    for p, o in zip(predict_many(copies, obs), obs, strict=True):
        np.testing.assert_array_equal(p, method.predict(o))
    before = [p.clone() for p in method.network.parameters()]
    adapt_many([copy.deepcopy(method)], [support(0, 0)])  # an empty support trains nothing
    assert all(torch.equal(a, b) for a, b in zip(before, method.network.parameters(), strict=True))


class OneAtATime:
    """A method without the extension: adapt_many and predict_many fall back to adapt / predict."""

    def __init__(self) -> None:
        self.seen: list[int] = []

    def adapt(self, s: Support) -> None:
        self.seen.append(s.shots)

    def predict(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((len(obs), ACT), np.float32) + len(self.seen)


def test_dispatch_fallback_and_errors():
    plain = [OneAtATime(), OneAtATime()]
    assert not batch_adaptable(OneAtATime)
    adapt_many(plain, [support(1, 0), support(0, 1)])
    assert [m.seen for m in plain] == [[1], [0]]
    assert [p.shape for p in predict_many(plain, [np.zeros((5, OBS)), np.zeros((2, OBS))])] == [(5, ACT), (2, ACT)]
    ft = pretrained(FineTuning)
    with pytest.raises(TypeError, match="copies of one method"):
        adapt_many([copy.deepcopy(ft), OneAtATime()], [support(1, 0), support(1, 1)])
    with pytest.raises(ValueError, match="2 methods for 1 supports"):
        adapt_many([copy.deepcopy(ft), copy.deepcopy(ft)], [support(1, 0)])
    other = FineTuning(method_config(FineTuning, {"adapt_epochs": 2}))
    other.net = copy.deepcopy(ft.net)
    with pytest.raises(ValueError, match="different adaptation configs"):
        FineTuning.adapt_batch([copy.deepcopy(ft), other], [support(1, 0), support(1, 1)])
    with pytest.raises(ValueError, match=r"expects obs of shape \(N, 11\)"):
        FineTuning.predict_batch([ft], [np.zeros((4, 5), np.float32)])
    assert adapt_batch_bytes(OBS, ACT, 50_000, 32) > 32 * 2 * 50_000 * (OBS + ACT) * 4


def test_a_subclass_overriding_adapt_alone_is_adapted_one_task_at_a_time() -> None:
    """Inheriting ``adapt_batch`` while overriding ``adapt`` would run the parent's batched code, not the
    subclass's: such a class is not batch-adaptable, so the runner takes its own ``adapt``."""

    class OwnAdapt(FineTuning):
        def adapt(self, support: Support) -> None:
            super().adapt(support)

    class OwnPredict(FineTuning):
        def predict(self, obs: np.ndarray) -> np.ndarray:
            return super().predict(obs)

    class Both(OwnAdapt):
        adapt_batch = FineTuning.adapt_batch

    assert batch_adaptable(FineTuning) and batch_adaptable(Scratch)
    assert not batch_adaptable(OwnAdapt) and not batch_adaptable(OwnPredict)
    assert batch_adaptable(Both)


def test_importing_fsbench_turns_on_mkl_strict_reproducibility_unless_the_user_chose():
    """MKL picks small-matrix kernels by operand alignment unless its strict CNR mode is on, and the
    batched engine's stacked views are aligned differently from the one-task path's fresh tensors (the
    runner tests caught a 1e-6 drift on a 2-row minibatch); ``import fsbench`` sets ``MKL_CBWR`` before
    torch's first product, spawned workers inherit it, and a value the user exported is kept."""
    code = "import os, fsbench; print(os.environ['MKL_CBWR'])"
    env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "AUTO,STRICT"
    out = subprocess.run([sys.executable, "-c", code], env={**env, "MKL_CBWR": "COMPATIBLE"}, capture_output=True,
                         text=True, check=True)
    assert out.stdout.strip() == "COMPATIBLE"
