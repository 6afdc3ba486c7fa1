"""What the five reference methods share: the paper's adaptation protocol and a one-network method base.

Every method imitates with one :class:`~fsbench.policy.PolicyNetwork` and adapts it the same way
(``fsbench.training.fit`` with the paper's schedule), so only ``pretrain`` differs between them.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from fsbench.method import PretrainContext, Support
from fsbench.policy import PolicyNetwork
from fsbench.training import BCConfig, FitResult, fit


@dataclass(frozen=True)
class AdaptationConfig:
    """The paper's adaptation protocol (Setup), the same for all five methods and every K >= 1.

    Each method's ``Config`` extends this, so ``--method-config adapt_epochs=...`` works for all of
    them and the values enter every result's config hash.
    """

    adapt_epochs: int = 20
    """Passes over the support (paper, Setup: 20 epochs)."""
    adapt_lr: float = 1e-3
    """Initial Adam learning rate (paper, Setup: 1e-3)."""
    adapt_weight_decay: float = 1e-5
    """Adam weight decay (paper, Setup: 1e-5)."""
    adapt_milestones: tuple[float, ...] = (0.5, 0.75)
    """Fractions of the epochs after which the lr is halved (paper, Setup: 50 % and 75 %; 20 epochs ->
    lr 1e-3 in epochs 0-9, 5e-4 in 10-14, 2.5e-4 in 15-19)."""
    adapt_batch_size: int = 256
    """Minibatch size (the paper gives none). 256 is SB3 SAC's batch size and BCConfig's default: a
    1-shot support (1000 samples) gets 4 Adam steps per epoch, 80 in all; 50-shot gets 196 per epoch.
    Full-batch would leave 1-shot with only 20 steps; much smaller batches multiply the step count
    (and CPU time) at high shots."""

    def adaptation(self) -> BCConfig:
        """The adaptation schedule as a :class:`fsbench.training.BCConfig`."""
        return BCConfig(epochs=self.adapt_epochs, lr=self.adapt_lr, weight_decay=self.adapt_weight_decay,
                        milestones=tuple(self.adapt_milestones), batch_size=self.adapt_batch_size)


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
        net = self.network
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != net.obs_dim:
            raise ValueError(f"{type(self).__name__}.predict expects obs of shape (N, {net.obs_dim}), got {x.shape}")
        net.eval()
        return net.act(x)
