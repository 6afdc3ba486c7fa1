"""Fine-Tuning (the paper's method) and Head Fine-Tuning: adapt the suite's base SAC actor by BC."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import torch
from torch import nn

from fsbench.method import PretrainContext
from fsbench_methods.common import AdaptationConfig, PolicyMethod


class FineTuning(PolicyMethod):
    """Start from the base SAC actor (trained online on the unmodified env); adapt every parameter.

    Pretraining is the suite's SAC run itself (``ctx.base_policy()``), so ``pretrain`` only copies it;
    0-shot predictions are exactly the base policy's deterministic actions.
    """

    @dataclass(frozen=True)
    class Config(AdaptationConfig):
        """Fine-Tuning has no hyperparameters beyond the shared adaptation protocol (paper, App. "Fine-Tuning")."""

    uses_folds = False

    def pretrain(self, ctx: PretrainContext) -> None:
        self.device = ctx.device
        self.net = ctx.base_policy().float().to(ctx.device)
        self.net.eval()


class HeadFineTuning(FineTuning):
    """Like Fine-Tuning, but adaptation trains only the last linear layer (``net.head``).

    The body is frozen (``requires_grad=False``) as well as left out of the optimiser, so its weights
    stay bit-identical and backward stops at the head.
    """

    @dataclass(frozen=True)
    class Config(AdaptationConfig):
        """Same schedule as Fine-Tuning: the paper tried others and found this one best (App. "Head Fine-Tuning")."""

    def pretrain(self, ctx: PretrainContext) -> None:
        super().pretrain(ctx)
        self.network.body.requires_grad_(False)

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        super().load_state_dict(state)
        self.network.body.requires_grad_(False)  # requires_grad is not part of a state dict

    def trainable_parameters(self) -> Iterable[nn.Parameter]:
        return self.network.head.parameters()
