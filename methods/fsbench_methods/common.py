"""What the five reference methods share: the paper's adaptation protocol and a one-network method base.

Every method imitates with one :class:`~fsbench.policy.PolicyNetwork` and adapts it the same way
(``fsbench.training.fit`` with the paper's schedule), so only ``pretrain`` differs between them.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from fsbench.batched import fit_batch, predict_stacked
from fsbench.method import PretrainContext, Support, check_config, ranged
from fsbench.policy import PolicyNetwork
from fsbench.training import BCConfig, FitResult, fit


@dataclass(frozen=True)
class AdaptationConfig:
    """The paper's adaptation protocol (Setup), the same for all five methods and every K >= 1.

    Each method's ``Config`` extends this, so ``--method-config adapt_epochs=...`` works for all of
    them and the values enter every result's config hash. Every field declares its range
    (:func:`fsbench.method.ranged`) and ``__post_init__`` checks it, so ``adapt_epochs=-5`` or
    ``adapt_lr=nan`` is refused before any cell runs. ``adapt_epochs=0`` is allowed: K-shot cells then
    score the pretrained (or, for Scratch, freshly initialised) network, an ablation whose config
    hash keeps it apart from the paper's 20 epochs.
    """

    adapt_epochs: int = ranged(20, ge=0)
    """Passes over the support (paper, Setup: 20 epochs)."""
    adapt_lr: float = ranged(1e-3, gt=0)
    """Initial Adam learning rate (paper, Setup: 1e-3)."""
    adapt_weight_decay: float = ranged(1e-5, ge=0)
    """Adam weight decay (paper, Setup: 1e-5)."""
    adapt_milestones: tuple[float, ...] = ranged((0.5, 0.75), ge=0, le=1)
    """Fractions of the epochs after which the lr is halved (paper, Setup: 50 % and 75 %; 20 epochs ->
    lr 1e-3 in epochs 0-9, 5e-4 in 10-14, 2.5e-4 in 15-19)."""
    adapt_batch_size: int = ranged(8, ge=1)
    """Minibatch size (the paper gives none). 8 is the choice of the pre-registered validation sweep
    on the training folds (``sweeps/README.md``, protocol 2): the pooled geomean query loss of
    Fine-Tuning and Scratch over 126 training-variant tasks was lowest at 8 (0.00781), with 4 (0.00820)
    and 16 (0.00805) both above it and no larger batch within 3 %; protocol 1's 256 (SB3 SAC's batch)
    scored 0.01453, 1.9x worse. A 1-shot support (1000 samples) gets 125 Adam steps per epoch, 2500 in
    all; 50-shot 6250 per epoch. That costs ~4-5x protocol 1's adaptation CPU, bought for the accuracy.
    ``--method-config adapt_batch_size=256`` reproduces protocol 1's adaptation (fsbench-methods 0.1.0)."""
    adapt_fused_adam: bool = False
    """Adapt with torch's fused Adam kernel (:attr:`fsbench.training.BCConfig.fused_adam`): 1.1-1.4x
    faster adaptation at batch 8 on a CPU (``benchmarks/bench_adaptation.py --batched``), the same
    update up to float rounding. Batched or one task at a time, bitwise the same cell (as with the
    default Adam). Off by default: the reference grid ran the default Adam, and the fused kernel's
    other rounding gives other numbers (seed-noise level, not bit for bit the leaderboard's)."""

    def __post_init__(self) -> None:
        check_config(self)

    def adaptation(self) -> BCConfig:
        """The adaptation schedule as a :class:`fsbench.training.BCConfig`."""
        return BCConfig(epochs=self.adapt_epochs, lr=self.adapt_lr, weight_decay=self.adapt_weight_decay,
                        milestones=tuple(self.adapt_milestones), batch_size=self.adapt_batch_size,
                        fused_adam=self.adapt_fused_adam)


def glorot_network(obs_dim: int, act_dim: int, seed: int, device: str | torch.device = "cpu") -> PolicyNetwork:
    """A Glorot-uniform :class:`PolicyNetwork` drawn from ``seed`` on the CPU, then moved to ``device``.

    Drawing on the CPU makes the initialisation identical on every device (a CUDA generator would
    give other numbers for the same seed).
    """
    net = PolicyNetwork(obs_dim, act_dim)
    net.reset_glorot(torch.Generator(device="cpu").manual_seed(int(seed)))
    return net.to(device)


class PolicyMethod:
    """Base of the reference methods: holds ``net``, predicts with it and adapts it with ``fit``.

    Subclasses set ``net`` in :meth:`pretrain`; they may override :meth:`trainable_parameters` (what
    adaptation trains) and :meth:`prepare_adaptation` (what happens to ``net`` before it is trained).
    The runner deep-copies the pretrained method for each task, so ``adapt`` may change ``net`` in place.
    :meth:`adapt_batch` / :meth:`predict_batch` (:class:`fsbench.method.BatchAdaptable`) do the same
    for many copies at once with stacked parameters; they call the same hooks.

    The pretrained state is tensors only (:meth:`state_dict` / :meth:`load_state_dict`, the optional
    :class:`fsbench.method.StatefulMethod` protocol), so the runner caches it as safetensors; a
    subclass that keeps more pretrained state extends both.
    """

    Config: ClassVar[type] = AdaptationConfig
    uses_folds: ClassVar[bool] = False

    def __init__(self, config: Any = None) -> None:
        self.config = config if config is not None else self.Config()
        self.net: PolicyNetwork | None = None
        self.device: str = "cpu"
        self.fit_result: FitResult | None = None  # the last adapt's per-epoch losses and lrs

    def pretrain(self, ctx: PretrainContext) -> None:
        raise NotImplementedError

    def trainable_parameters(self) -> Iterable[nn.Parameter]:
        """What adaptation trains: every parameter (Head Fine-Tuning narrows it to the head)."""
        return self.network.parameters()

    def prepare_adaptation(self, support: Support) -> None:
        """Hook run before the support is fitted (Scratch draws a fresh network here)."""

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The pretrained network: its tensors under ``net.``, its layer sizes under ``net_shape``."""
        net = self.network
        state = {f"net.{k}": v for k, v in net.state_dict().items()}
        state["net_shape"] = torch.tensor([net.obs_dim, *net.hidden, net.act_dim], dtype=torch.int64)
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Rebuild the network :meth:`state_dict` describes, on the device its tensors are on."""
        shape = [int(x) for x in state["net_shape"].tolist()]
        net = PolicyNetwork(shape[0], shape[-1], shape[1:-1])
        net.load_state_dict({k.removeprefix("net."): v for k, v in state.items() if k.startswith("net.")})
        self.device = str(state["net_shape"].device)
        self.net = net.to(self.device).eval()

    @property
    def network(self) -> PolicyNetwork:
        if self.net is None:
            raise RuntimeError(f"{type(self).__name__}: call pretrain(ctx) before adapt or predict")
        return self.net

    def adapt(self, support: Support) -> None:
        """Fit the support with the shared schedule (``config.adaptation()``), minibatch order from its seed."""
        self.prepare_adaptation(support)
        self.fit_result = fit(self.network, support.obs, support.actions, self.config.adaptation(),
                              seed=support.seed, params=self.trainable_parameters())

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions ``(N, obs_dim)`` -> ``(N, act_dim)`` float32 in ``[-1, 1]``; ``obs`` is not modified."""
        x = self._query(obs)
        self.network.eval()
        return self.network.act(x)

    def _query(self, obs: np.ndarray) -> np.ndarray:
        net = self.network
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != net.obs_dim:
            raise ValueError(f"{type(self).__name__}.predict expects obs of shape (N, {net.obs_dim}), got {x.shape}")
        return x

    @classmethod
    def adapt_batch(cls, methods: Sequence[PolicyMethod], supports: Sequence[Support]) -> None:
        """``methods[i].adapt(supports[i])`` for all ``i`` at once (:class:`fsbench.method.BatchAdaptable`):
        the same hooks, then :func:`fsbench.batched.fit_batch`, bitwise equal to ``fit`` on the CPU."""
        if len(methods) != len(supports):
            raise ValueError(f"{cls.__name__}.adapt_batch: {len(methods)} methods for {len(supports)} supports")
        if not methods:
            return
        schedules = {m.config.adaptation() for m in methods}
        if len(schedules) != 1:
            raise ValueError(f"{cls.__name__}.adapt_batch: the methods have {len(schedules)} different adaptation "
                             "configs; batch copies of pretrained methods of one config only")
        for method, support in zip(methods, supports, strict=True):
            method.prepare_adaptation(support)
        results = fit_batch([m.network for m in methods], [s.obs for s in supports], [s.actions for s in supports],
                            schedules.pop(), [s.seed for s in supports], [m.trainable_parameters() for m in methods])
        for method, result in zip(methods, results, strict=True):
            method.fit_result = result

    @classmethod
    def predict_batch(cls, methods: Sequence[PolicyMethod], obs: Sequence[np.ndarray]) -> list[np.ndarray]:
        """``[methods[i].predict(obs[i]) ...]`` as stacked forwards (:func:`fsbench.batched.predict_stacked`)."""
        if len(methods) != len(obs):
            raise ValueError(f"{cls.__name__}.predict_batch: {len(methods)} methods for {len(obs)} observation arrays")
        queries = [m._query(o) for m, o in zip(methods, obs, strict=True)]
        return predict_stacked([m.network for m in methods], queries)
