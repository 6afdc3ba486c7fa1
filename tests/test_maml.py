"""Meta-Learning (first-order MAML): the stopping rule, the meta-validation split, the fast meta-step.

Training data here are small marked trajectories (observation 0 = the variant's number, observation 1
= the trajectory's index in its variant), so every sampled step tells where it came from.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import fsbench  # noqa: F401  (registers the fsbench/* envs)
from fsbench.method import PretrainContext, TrainingTask, method_config, read_progress
from fsbench.policy import PolicyNetwork
from fsbench.trajectories import Trajectories

pytest.importorskip("fsbench_methods", reason="install the plugin: pip install -e methods --no-deps")
from fsbench_methods import MAML
from fsbench_methods import maml as maml_module

BASE_ID = "fsbench/Hopper-base-v0"
TRAINING = {"Hopper/massinc-200-torsogeom": ("mass", 1.0), "Hopper/jointdec-50-thighjoint": ("joint", 2.0)}
EVALUATED = "Hopper/lengthdec-50-footgeom"
SMALL = {"meta_batch_size": 16, "meta_shots": (1, 3), "support_samples": 16, "query_samples": 16,
         "meta_val_trajectories": 6, "meta_val_shots": (1, 3), "meta_val_tasks": 2, "meta_val_samples": 32,
         "meta_eval_interval": 5, "meta_patience": 3, "meta_iterations": 30}


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def marked(value: float, n: int = 20, steps: int = 30, seed: int = 0) -> Trajectories:
    g = np.random.default_rng(seed)
    obs = g.standard_normal((n, steps, 11)).astype(np.float32)
    obs[:, :, 0] = value
    obs[:, :, 1] = np.arange(n)[:, None]
    actions = np.tanh(obs[:, :, 2:5] * 0.5 + 0.1 * value).astype(np.float32)
    z = np.zeros((n, steps))
    return Trajectories(obs, actions, z.astype(np.float32), z.astype(bool), z.astype(bool), np.full((n, steps), -1))


def make_ctx(seed: int = 0, n: int = 20, seen: list[str] | None = None) -> PretrainContext:
    env = gym.make(BASE_ID)
    tasks = [TrainingTask(k, c, marked(v, n=n, seed=i)) for i, (k, (c, v)) in enumerate(TRAINING.items())]

    def training_tasks() -> list[TrainingTask]:  # the spy: which keys the method was handed
        if seen is not None:
            seen.extend(t.key for t in tasks)
        return list(tasks)

    return PretrainContext(
        suite="test", env="Hopper", base_env_id=BASE_ID, fold="length", seed=seed, device="cpu", cache_dir=None,  # type: ignore[arg-type]
        observation_space=env.observation_space, action_space=env.action_space,  # type: ignore[arg-type]
        _base_policy=lambda: PolicyNetwork(11, 3), _training_tasks=training_tasks)


def small(**overrides) -> MAML:
    return MAML(method_config(MAML, {**SMALL, **overrides}))


# --- the stopping rule -----------------------------------------------------------------------------


def test_plateau_waits_while_the_loss_falls_and_stops_on_a_plateau():
    rule = maml_module.Plateau(patience=3, min_delta=0.01)
    for step in range(50):  # falls 5 % per evaluation: never stops
        assert rule.update(step, 0.95**step)
        assert not rule.stop
    flat = [rule.best * (1 + 0.001 * (-1) ** i) for i in range(3)]  # wiggles below the 1 % margin
    assert [rule.update(50 + i, v) for i, v in enumerate(flat)] == [False, False, False]
    assert rule.stop and rule.best_step == 49
    noisy = maml_module.Plateau(patience=2)
    assert noisy.update(0, math.inf) is False or noisy.best_step == -1  # a non-finite first loss is no best
    assert noisy.update(1, 1.0) and noisy.best_step == 1


def test_meta_training_stops_at_a_plateau_and_keeps_the_best_parameters():
    ctx = make_ctx()
    flat = small(meta_lr=1e-12, meta_iterations=200)  # the loss cannot move: a plateau from the start
    flat.pretrain(ctx)
    c = flat.meta_curve
    assert c.steps == 3 * 5 < 200  # patience 3 validations x 5 steps after the first
    assert c.val_steps == [0, 5, 10, 15] and c.best_step == 0
    learning = small(meta_lr=3e-3, meta_iterations=40, meta_patience=40)  # falls: runs to the maximum
    learning.pretrain(ctx)
    c = learning.meta_curve
    assert c.steps == 40 and c.val_steps[-1] == 40
    means = [np.mean(v) for v in c.val_losses]
    assert means[-1] < 0.7 * means[0]
    best = c.val_steps[int(np.argmin(means))]
    assert c.best_step == best
    # the kept parameters are the best validated ones: re-scoring them gives the best loss
    val = learning.samplers[1]
    again = val.loss(learning.net, "inner", learning.config.inner_lr, 1)
    np.testing.assert_allclose(again, c.val_losses[c.val_steps.index(best)], rtol=1e-5)


def test_meta_training_reports_its_progress_to_the_runner(tmp_path):
    """Each validation is reported through the context (what ``fsbench run`` shows beside its bar)."""
    ctx = dataclasses.replace(make_ctx(), cache_dir=tmp_path)
    small(meta_lr=3e-3, meta_iterations=40, meta_patience=40).pretrain(ctx)
    done, total, note = read_progress(tmp_path)
    assert (done, total) == (40, 40) and note.startswith("val ") and "best" in note


# --- what meta-training and meta-validation read ---------------------------------------------------


def test_validation_trajectories_are_held_out_and_never_the_evaluated_variants(monkeypatch):
    seen_keys: list[str] = []
    touched: dict[int, set[tuple[float, int]]] = {}
    original = maml_module.TaskSampler.tensors

    def spy(self, draw, generator, support_samples, query_samples):
        out = original(self, draw, generator, support_samples, query_samples)
        rows = touched.setdefault(id(self), set())
        for x in (out[0], out[2]):
            rows |= {(float(v), int(i)) for v, i in x[..., :2].reshape(-1, 2).tolist()}
        return out

    monkeypatch.setattr(maml_module.TaskSampler, "tensors", spy)
    method = small(meta_iterations=20, meta_patience=10)
    method.pretrain(make_ctx(seen=seen_keys))
    train_sampler, validation = method.samplers
    assert validation is not None
    assert EVALUATED not in seen_keys and set(seen_keys) == set(TRAINING)
    assert EVALUATED not in train_sampler.keys + validation.sampler.keys
    train_rows, val_rows = touched[id(train_sampler)], touched[id(validation.sampler)]
    assert train_rows and val_rows and not train_rows & val_rows  # disjoint trajectories
    for (v, i) in val_rows | train_rows:
        assert v in (1.0, 2.0) and 0 <= i < 20
    per_variant = {v: {i for w, i in val_rows if w == v} for v in (1.0, 2.0)}
    assert all(len(s) <= 6 for s in per_variant.values())  # meta_val_trajectories per variant
    assert {(k, i) for k, i in validation.sampler.source}.isdisjoint(train_sampler.source)


def test_task_sampler_draws_whole_trajectory_supports_with_k_from_the_choices():
    tasks = [TrainingTask("Hopper/a", "mass", marked(1.0, n=30)), TrainingTask("Hopper/b", "joint", marked(2.0, n=12))]
    sampler = maml_module.TaskSampler(tasks, (1, 10), 200, 64)
    gen = np.random.default_rng(0)
    draw = sampler.draw(400, gen)
    assert set(draw.shots.tolist()) == {1, 10}
    xs, _, xq, _ = sampler.tensors(draw, gen, 200, 64)
    for b in range(400):
        support, query = set(xs[b, :, 1].tolist()), set(xq[b, :, 1].tolist())
        assert len(support) <= draw.shots[b] and not support & query
        assert len(set(xs[b, :, 0].tolist()) | set(xq[b, :, 0].tolist())) == 1
    k10 = [b for b in range(400) if draw.shots[b] == 10]
    assert max(len(set(xs[b, :, 1].tolist())) for b in k10) == 10  # 200 samples reach all 10 trajectories


def test_split_validation_caps_the_holdout_for_small_variants():
    tasks = [TrainingTask("Hopper/a", "mass", marked(1.0, n=40)), TrainingTask("Hopper/b", "joint", marked(2.0, n=4))]
    train, val = maml_module.split_validation(tasks, 12, 1, np.random.default_rng(0))
    assert len(val[0]) == 12 and len(train[0]) == 28 and not set(val[0]) & set(train[0])
    assert len(val[1]) == 2 and len(train[1]) == 2  # keeps 1 support + 1 query for meta-training
    _, none = maml_module.split_validation(tasks, 12, 2, np.random.default_rng(0))
    assert len(none[1]) == 0  # 4 - 3 = 1 held out would be no task: none


# --- the fast meta-step ----------------------------------------------------------------------------


def _random_tasks(b: int, s: int, q: int, d: int, a: int, seed: int) -> maml_module.TaskBatch:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, s, d, generator=g), torch.rand(b, s, a, generator=g) * 2 - 1,
            torch.randn(b, q, d, generator=g), torch.rand(b, q, a, generator=g) * 2 - 1)


@pytest.mark.parametrize("shape,inner_steps", [((11, 3, (256, 256)), 1), ((11, 3, (256, 256)), 2),
                                              ((17, 6, (64, 48)), 0), ((4, 2, (32, 40)), 3)])
def test_stacked_meta_gradient_equals_the_vmap_reference(shape, inner_steps):
    obs, act, hidden = shape
    net = PolicyNetwork(obs, act, hidden)
    net.reset_glorot(torch.Generator().manual_seed(1))
    with torch.no_grad():
        for layer in net.linear_layers():
            layer.bias.uniform_(-0.1, 0.1)
    tasks = _random_tasks(12, 24, 20, obs, act, seed=2)
    ref, ref_losses = maml_module.first_order_meta_gradient(net, tasks, inner_lr=0.05, inner_steps=inner_steps)
    layers = net.linear_layers()
    ws = maml_module.Workspace()
    for _ in range(2):  # the second call reuses the workspace's buffers
        gw, gb, losses = maml_module.stacked_meta_gradient([m.weight.detach() for m in layers],
                                                           [m.bias.detach() for m in layers], tasks, 0.05, inner_steps, ws)
        torch.testing.assert_close(losses, ref_losses, rtol=1e-5, atol=1e-7)
        names = [n for n, _ in net.named_parameters()]
        for name, got in zip(names, [t for pair in zip(gw, gb, strict=True) for t in pair], strict=True):
            scale = float(ref[name].abs().max())
            torch.testing.assert_close(got / scale, ref[name] / scale, rtol=0, atol=1e-5)


def test_meta_step_matches_a_reference_step_on_the_hopper_configuration():
    net = PolicyNetwork(11, 3)
    net.reset_glorot(torch.Generator().manual_seed(0))
    ref = copy.deepcopy(net)
    opt, ref_opt = torch.optim.Adam(net.parameters(), lr=1e-3), torch.optim.Adam(ref.parameters(), lr=1e-3)
    ws = maml_module.Workspace()
    for step in range(3):
        tasks = _random_tasks(100, 64, 64, 11, 3, seed=10 + step)
        loss = maml_module.meta_step(net, opt, tasks, 0.01, 1, ws)
        grads, losses = maml_module.first_order_meta_gradient(ref, tasks, 0.01)
        for name, p in ref.named_parameters():
            p.grad = grads[name]
        ref_opt.step()
        assert loss == pytest.approx(float(losses.mean()), rel=1e-5)
    for a, b in zip(net.parameters(), ref.parameters(), strict=True):
        # Adam divides by sqrt(v): where a gradient is ~0 its float rounding moves the update; 3 steps of lr 1e-3
        torch.testing.assert_close(a, b, rtol=0, atol=3e-5)


# --- state and reproducibility ---------------------------------------------------------------------


def test_state_dict_round_trip_keeps_the_curve():
    method = small()
    method.pretrain(make_ctx())
    state = method.state_dict()
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    restored = MAML(method.config)
    restored.load_state_dict(state)
    assert restored.meta_curve == method.meta_curve
    assert restored.meta_losses == method.meta_losses and len(method.meta_losses) == method.meta_curve.steps
    obs = marked(3.0, n=2).flat()[0]
    np.testing.assert_array_equal(restored.predict(obs), method.predict(obs))
    from safetensors.torch import load, save  # the runner caches the state as safetensors

    again = MAML(method.config)
    again.load_state_dict(load(save({k: v.contiguous() for k, v in state.items()})))
    assert again.meta_curve == method.meta_curve


def test_pretraining_is_reproducible_for_a_seed():
    a, b, other = small(), small(), small()
    a.pretrain(make_ctx(seed=3))
    b.pretrain(make_ctx(seed=3))
    other.pretrain(make_ctx(seed=4))
    assert a.meta_curve == b.meta_curve
    for x, y in zip(a.net.state_dict().values(), b.net.state_dict().values(), strict=True):
        assert torch.equal(x, y)
    assert other.meta_curve.train_losses != a.meta_curve.train_losses


def test_an_interrupted_meta_training_resumes_from_its_checkpoint_with_the_same_bits(tmp_path, monkeypatch, capsys):
    """Cut at step 23 (after the checkpoint of step 20), rerun: it goes on from step 20 and ends exactly
    as a run that was never cut (parameters, kept step, every curve point), without revalidating step 0."""
    cfg = {"meta_lr": 3e-3, "meta_iterations": 40, "meta_patience": 40}
    whole = small(**cfg)
    whole.pretrain(make_ctx(seed=2))
    ctx = dataclasses.replace(make_ctx(seed=2), cache_dir=tmp_path, checkpoint_dir=tmp_path)
    real_step, calls = maml_module.meta_step, [0]

    def cut(*args, **kwargs):
        calls[0] += 1
        if calls[0] == 23:
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    monkeypatch.setattr(maml_module, "meta_step", cut)
    with pytest.raises(KeyboardInterrupt):
        small(**cfg).pretrain(ctx)
    assert ctx.load_checkpoint()[1]["step"] == 20
    calls[0], validated = -10**9, []
    real_loss = maml_module.Validation.loss
    monkeypatch.setattr(maml_module.Validation, "loss", lambda self, *a, **k: validated.append(1) or real_loss(self, *a, **k))
    resumed = small(**cfg)
    resumed.pretrain(ctx)
    assert calls[0] == -10**9 + 20 and len(validated) == 4  # steps 21-40 only; validations at 25, 30, 35, 40
    assert resumed.meta_curve == whole.meta_curve
    for x, y in zip(resumed.net.state_dict().values(), whole.net.state_dict().values(), strict=True):
        assert torch.equal(x, y)
    (tmp_path / "checkpoint.json").write_text("{}")  # a damaged checkpoint: ignored, removed, started over
    fresh = small(**cfg)
    fresh.pretrain(ctx)
    assert fresh.meta_curve == whole.meta_curve
    assert ctx.load_checkpoint()[1]["step"] == 35  # its own checkpoints replaced it (the runner clears the last)
    ctx.save_checkpoint({"net.0.weight": torch.zeros(1)}, {"step": 5})  # intact, but not this pretraining's
    again = small(**cfg)
    again.pretrain(ctx)
    assert again.meta_curve == whole.meta_curve and "does not fit this pretraining" in capsys.readouterr().err


def test_config_accepts_one_shot_count_and_documents_every_field():
    from fsbench.registry import field_docs

    assert method_config(MAML, {"meta_shots": "1"}).meta_shots == (1,)
    assert method_config(MAML, {"meta_shots": 10}).meta_shots == (10,)
    assert method_config(MAML, {"meta_shots": "1,10,25"}).meta_shots == (1, 10, 25)
    docs = field_docs(MAML.Config)
    assert [f.name for f in dataclasses.fields(MAML.Config) if not docs.get(f.name)] == []
    with pytest.raises(ValueError, match="meta_val_protocol"):
        method_config(MAML, {"meta_val_protocol": "queries"})


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_meta_training_runs_on_cuda_and_matches_the_reference():
    ctx = dataclasses.replace(make_ctx(), device="cuda")
    method = small()
    method.pretrain(ctx)
    assert next(method.net.parameters()).is_cuda and method.samplers[0].obs.is_cuda
    net = PolicyNetwork(11, 3).cuda()
    tasks = tuple(t.cuda() for t in _random_tasks(100, 64, 64, 11, 3, seed=5))
    ref, _ = maml_module.first_order_meta_gradient(net, tasks, 0.01)
    layers = net.linear_layers()
    gw, _, _ = maml_module.stacked_meta_gradient([m.weight.detach() for m in layers], [m.bias.detach() for m in layers],
                                                 tasks, 0.01, 1, maml_module.Workspace())
    scale = float(ref["body.2.weight"].abs().max())
    torch.testing.assert_close(gw[1] / scale, ref["body.2.weight"] / scale, rtol=0, atol=1e-4)
