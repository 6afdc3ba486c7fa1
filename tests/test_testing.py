"""Tests of :mod:`fsbench.testing`: a correct method passes, and each broken method is caught by the check
made for its bug (not by whichever check happens to run first), since the check name is what tells a
plugin author what to fix.
"""

from __future__ import annotations

import copy
import random
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import pytest
import torch

from fsbench.method import PretrainContext, Support
from fsbench.policy import PolicyNetwork
from fsbench.testing import (
    LARGE_BATCH,
    CheckData,
    MethodCheckError,
    check_determinism,
    check_finite,
    check_method,
    check_no_carry_over,
    check_predict_shapes,
    check_protocol,
    global_rng,
    make_check_data,
)
from fsbench.training import BCConfig, fit


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """Tiny networks: a thread pool only adds contention (10x slower on a busy 2-core machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data() -> CheckData:
    return make_check_data()


class GoodBC:
    """Behavioural cloning from the base policy, adapted with the shared BC loop (2 epochs)."""

    @dataclass(frozen=True)
    class Config:
        epochs: int = 2
        """BC epochs over the support."""

    uses_folds: ClassVar[bool] = False

    def __init__(self, config: Config) -> None:
        self.config = config
        self.net: PolicyNetwork | None = None

    def pretrain(self, ctx: PretrainContext) -> None:
        self.net = ctx.base_policy()

    def adapt(self, support: Support) -> None:
        assert self.net is not None
        fit(self.net, support.obs, support.actions, BCConfig(epochs=self.config.epochs), seed=support.seed)

    def predict(self, obs: np.ndarray) -> np.ndarray:
        assert self.net is not None
        return self.net.act(obs)


class WrongShape(GoodBC):
    """Drops the last action dimension."""

    def predict(self, obs: np.ndarray) -> np.ndarray:
        return super().predict(obs)[:, :-1]


class ReturnsTensor(GoodBC):
    """Returns a torch tensor instead of an ndarray."""

    def predict(self, obs: np.ndarray) -> np.ndarray:
        return torch.as_tensor(super().predict(obs))  # type: ignore[return-value]


class NaNOutput(GoodBC):
    """A NaN in every prediction (a diverged network)."""

    def predict(self, obs: np.ndarray) -> np.ndarray:
        out = super().predict(obs)
        out[:, 0] = np.nan
        return out


class OutOfRange(GoodBC):
    """Forgets the tanh squashing."""

    def predict(self, obs: np.ndarray) -> np.ndarray:
        return super().predict(obs) * 3.0


class MutatesInput(GoodBC):
    """Normalises the observations in place."""

    def predict(self, obs: np.ndarray) -> np.ndarray:
        obs -= 0.5
        return super().predict(obs)


class Nondeterministic(GoodBC):
    """Perturbs its weights with the *global* torch generator during adapt (unseeded randomness)."""

    def adapt(self, support: Support) -> None:
        super().adapt(support)
        assert self.net is not None
        with torch.no_grad():
            for p in self.net.parameters():
                p.add_(torch.randn_like(p) * 1e-2)


class NoisyPredict(GoodBC):
    """Samples actions instead of returning the deterministic one."""

    def predict(self, obs: np.ndarray) -> np.ndarray:
        out = super().predict(obs)
        return np.clip(out + np.random.normal(0, 0.01, out.shape), -1, 1).astype(np.float32)


class CarriesOver(GoodBC):
    """Keeps every support it has seen in a class-level list and trains on all of them."""

    seen: ClassVar[list[tuple[np.ndarray, np.ndarray]]] = []

    def adapt(self, support: Support) -> None:
        assert self.net is not None
        type(self).seen.append((support.obs, support.actions))
        obs = np.concatenate([o for o, _ in self.seen])
        act = np.concatenate([a for _, a in self.seen])
        fit(self.net, obs, act, BCConfig(epochs=self.config.epochs), seed=support.seed)


class SharesWeights(GoodBC):
    """A ``__deepcopy__`` that shares the network, so adapting one task's copy changes every copy."""

    def __deepcopy__(self, memo: dict[int, Any]) -> SharesWeights:
        return copy.copy(self)


class GlobalCache(GoodBC):
    """Adapts a module-global network (state outside the instance)."""

    def pretrain(self, ctx: PretrainContext) -> None:
        global _GLOBAL_NET
        _GLOBAL_NET = ctx.base_policy()

    def adapt(self, support: Support) -> None:
        fit(_GLOBAL_NET, support.obs, support.actions, BCConfig(epochs=self.config.epochs), seed=support.seed)

    def predict(self, obs: np.ndarray) -> np.ndarray:
        return _GLOBAL_NET.act(obs)


_GLOBAL_NET: Any = None


class NotCopyable(GoodBC):
    """Holds a lock, which cannot be deep-copied."""

    def pretrain(self, ctx: PretrainContext) -> None:
        super().pretrain(ctx)
        self.lock = threading.Lock()


class NotPicklable(GoodBC):
    """Keeps a lambda: deep-copies fine (functions are copied by reference) but cannot be pickled."""

    def pretrain(self, ctx: PretrainContext) -> None:
        super().pretrain(ctx)
        self.transform = lambda x: x


class BatchStatistics(GoodBC):
    """Centres observations with the batch mean (batch-dependent predictions)."""

    def predict(self, obs: np.ndarray) -> np.ndarray:
        return super().predict(obs - obs.mean(axis=0, keepdims=True))


class NoConfig:
    """Misses the protocol's Config and uses_folds."""

    def pretrain(self, ctx: PretrainContext) -> None: ...

    def adapt(self, support: Support) -> None: ...

    def predict(self, obs: np.ndarray) -> np.ndarray:
        return obs


class CrashesInAdapt(GoodBC):
    """Raises inside adapt."""

    def adapt(self, support: Support) -> None:
        raise RuntimeError("boom")


class WritesSupport(GoodBC):
    """Normalises the support's observations in place."""

    def adapt(self, support: Support) -> None:
        support.trajectories.obs[...] *= 2.0
        super().adapt(support)


def test_correct_method_passes(data: CheckData) -> None:
    report = check_method(GoodBC, ctx=data.ctx, supports=data.supports, query_obs=data.query_obs)
    for name in ("protocol", "pretrain", "deepcopy", "pickle", "adapt", "predict_shapes", "finite", "action_range",
                 "input_unmodified", "zero_shot", "no_carry_over", "determinism", "batch_independence"):
        assert name in report.passed
    assert "checks passed" in str(report)


def test_default_data_needs_no_dataset() -> None:
    """The default path builds its own data from real envs (Hopper base env and two variants)."""
    report = check_method(GoodBC)
    assert "no_carry_over" in report.passed


def test_check_data_is_real_env_data(data: CheckData) -> None:
    assert data.ctx.base_env_id == "fsbench/Hopper-base-v0"
    tasks = data.ctx.training_tasks()
    assert len(tasks) == 2 and all(t.key.startswith("Hopper/") for t in tasks)
    assert data.ctx.fold not in {t.category for t in tasks}
    assert [s.shots for s in data.supports] == [3, 3]
    assert data.query_obs.shape == (LARGE_BATCH, data.ctx.observation_space.shape[0])
    # Two tasks must have different targets, or the carry-over check could not see a leak.
    assert not np.allclose(data.supports[0].actions, data.supports[1].actions)
    # Copies per call: corrupting one CheckData does not reach the next.
    data2 = make_check_data()
    data2.supports[0].trajectories.obs[...] = 0
    assert make_check_data().supports[0].obs.any()


def test_factory_and_config(data: CheckData) -> None:
    report = check_method(lambda: GoodBC(GoodBC.Config(epochs=1)), ctx=data.ctx, supports=data.supports)
    assert "determinism" in report.passed
    check_method(GoodBC, overrides={"epochs": "1"}, ctx=data.ctx, supports=data.supports)


@pytest.mark.parametrize(
    ("method", "check"),
    [
        (NoConfig, "protocol"),
        (WrongShape, "predict_shapes"),
        (ReturnsTensor, "predict_shapes"),
        (NaNOutput, "finite"),
        (OutOfRange, "action_range"),
        (MutatesInput, "input_unmodified"),
        (NotCopyable, "deepcopy"),
        (NotPicklable, "pickle"),
        (CrashesInAdapt, "adapt"),
        (WritesSupport, "adapt"),
        (Nondeterministic, "determinism"),
        (NoisyPredict, "determinism"),
        (CarriesOver, "no_carry_over"),
        (SharesWeights, "no_carry_over"),
        (GlobalCache, "no_carry_over"),
        (BatchStatistics, "batch_independence"),
    ],
)
def test_broken_method_caught_by_its_check(method: type, check: str, data: CheckData) -> None:
    with pytest.raises(MethodCheckError) as info:
        check_method(method, ctx=data.ctx, supports=data.supports, query_obs=data.query_obs)
    assert info.value.check == check, str(info.value)
    assert str(info.value).startswith(f"[{check}]")


def test_shared_weights_message_names_the_cause(data: CheckData) -> None:
    with pytest.raises(MethodCheckError, match="pretrained.*share mutable state"):
        check_method(SharesWeights, ctx=data.ctx, supports=data.supports)


def test_carry_over_message_names_the_cause(data: CheckData) -> None:
    with pytest.raises(MethodCheckError, match="state from one task reaches the next"):
        check_method(CarriesOver, ctx=data.ctx, supports=data.supports)


def test_individual_checks_callable_alone(data: CheckData) -> None:
    check_protocol(GoodBC)
    good = GoodBC(GoodBC.Config())
    good.pretrain(data.ctx)
    good.adapt(data.supports[0])
    act_dim = data.ctx.action_space.shape[0]
    check_predict_shapes(good, data.query_obs, act_dim)
    check_finite(good, data.query_obs)
    check_no_carry_over(good, data.supports[0], data.supports[1], data.query_obs[:32])
    check_determinism(lambda: GoodBC(GoodBC.Config()), data.ctx, data.supports[0], data.query_obs[:32])
    bad = WrongShape(WrongShape.Config())
    bad.pretrain(data.ctx)
    with pytest.raises(MethodCheckError, match=r"expected \(1, 3\)"):
        check_predict_shapes(bad, data.query_obs, act_dim)


def test_global_rng_restored() -> None:
    """The checks seed the global generators; the caller's streams must continue as if untouched."""
    random.seed(5)
    np.random.seed(5)
    torch.manual_seed(5)
    expected = (random.random(), np.random.rand(), torch.rand(1).item())
    random.seed(5)
    np.random.seed(5)
    torch.manual_seed(5)
    with global_rng(99):
        np.random.rand(10)
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected


class NeedsSupport(GoodBC):
    """Cannot predict before adapt (module level: the pickle check cannot pickle a local class)."""

    def pretrain(self, ctx: PretrainContext) -> None:
        self.base = ctx.base_policy()

    def adapt(self, support: Support) -> None:
        self.net = copy.deepcopy(self.base)
        super().adapt(support)


def test_zero_shot_optional(data: CheckData) -> None:
    with pytest.raises(MethodCheckError, match="zero_shot=False") as info:
        check_method(NeedsSupport, ctx=data.ctx, supports=data.supports)
    assert info.value.check == "zero_shot"
    report = check_method(NeedsSupport, ctx=data.ctx, supports=data.supports, zero_shot=False)
    assert "zero_shot" in report.skipped and "no_carry_over" in report.passed
