"""Behavioural cloning: the one supervised training loop the paper's methods share (public API).

The paper adapts every method the same way: 20 epochs over the support, Adam (lr 1e-3, weight decay
1e-5), the lr halved at 50 % and 75 % of the epochs, MSE between predicted and target actions.
Multi-Task pretraining is the same loop with another schedule (50 epochs, lr 1e-2 halved at epochs
25 and 37). Third-party methods can use :func:`fit` too, so "adapted like Fine-Tuning" means the
same code, not a copy of it.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from fsbench.adam_kernel import OnePassAdam
from fsbench.seeding import derive_seed


@dataclass(frozen=True)
class BCConfig:
    """A behavioural-cloning schedule. Defaults are the paper's adaptation protocol."""

    epochs: int = 20
    """Passes over the data (paper: 20)."""
    lr: float = 1e-3
    """Initial Adam learning rate (paper: 1e-3)."""
    weight_decay: float = 1e-5
    """Adam weight decay (paper: 1e-5)."""
    milestones: tuple[float, ...] = (0.5, 0.75)
    """Fractions of ``epochs`` after which the lr is multiplied by ``gamma`` (paper: 50 % and 75 %)."""
    gamma: float = 0.5
    """lr multiplier at each milestone (paper: halved)."""
    batch_size: int = 8
    """Minibatch size. The paper gives none; 8 is what the pre-registered validation sweep on the
    training folds chose (``sweeps/README.md``, protocol 2: 1.9x lower pooled query loss than 256, SB3
    SAC's batch and protocol 1's choice). A 1-shot support (1000 samples) gives 125 steps per epoch and
    2500 in all, a 50-shot support 6250 per epoch."""
    epoch_samples: int | None = None
    """At most this many samples per epoch: the first ``epoch_samples`` of the epoch's random
    permutation, so each epoch trains on a fresh random subset (``None``, or a value of at least the
    data's size: every sample, bitwise the loop without the option). Bounds the cost of a pass over a
    large pool (Multi-Task pretraining on big folds) without changing the schedule's shape."""
    fused_adam: bool = False
    """Use torch's fused Adam kernel (one pass over the parameters, faster than the default
    single-tensor Adam on a CPU: ~1.8x per Adam step of stacked Hopper networks, 1.1-1.4x for a whole
    adaptation at batch 8). The same update as the default Adam up to float rounding, not bitwise (so
    other numbers than the reference grid's, which ran the default). :func:`fsbench.batched.fit_batch`
    is bitwise ``fit`` with either: it hands the fused kernel each task's tensors as ``fit`` does
    (:meth:`fsbench.batched.StackedPolicy.task_parameters`; the kernel rounds an element by its index
    within the tensor it is given), so a cell's numbers never depend on how many cells were stacked with
    it. Off by default because the committed reference numbers were made with the default Adam."""

    def __post_init__(self) -> None:
        if self.epoch_samples is not None and self.epoch_samples < 1:
            raise ValueError(f"epoch_samples must be at least 1 (or None for every sample), got {self.epoch_samples}")

    def samples_per_epoch(self, n: int) -> int:
        """How many of ``n`` samples an epoch trains on."""
        return n if self.epoch_samples is None else min(n, self.epoch_samples)

    def milestone_epochs(self) -> list[int]:
        """Epoch indices (0-based, after which the lr drops): 20 epochs -> [10, 15]; 50 -> [25, 37]."""
        return sorted({int(self.epochs * m) for m in self.milestones if 0 < int(self.epochs * m) < self.epochs})


@dataclass(frozen=True)
class FitResult:
    """Per-epoch mean training loss and the lr used in each epoch (to check the schedule)."""

    losses: list[float]
    lrs: list[float]
    steps: int


def optimizer(params: Sequence[torch.Tensor], config: BCConfig) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.MultiStepLR]:
    """``config``'s Adam (L2 weight decay added to the gradient) over ``params`` and its per-epoch lr
    schedule: the one place both :func:`fit` and :func:`fsbench.batched.fit_batch` build them.

    torch's default Adam on the CPU is :class:`fsbench.adam_kernel.OnePassAdam` (its bits, one pass per
    tensor where the checked kernel loads); ``fused_adam`` and parameters on another device get
    ``torch.optim.Adam`` itself, as before."""
    opt: torch.optim.Optimizer
    if config.fused_adam or any(p.device.type != "cpu" for p in params):
        opt = torch.optim.Adam(params, lr=config.lr, weight_decay=config.weight_decay, fused=config.fused_adam or None)
    else:
        opt = OnePassAdam(params, lr=config.lr, weight_decay=config.weight_decay)
    return opt, lr_schedule(opt, config)


def lr_schedule(opt: torch.optim.Optimizer, config: BCConfig) -> torch.optim.lr_scheduler.MultiStepLR:
    """``config``'s per-epoch lr schedule on ``opt`` (:func:`optimizer`'s, also for
    :class:`fsbench.batched.FlatAdam`)."""
    return torch.optim.lr_scheduler.MultiStepLR(opt, milestones=config.milestone_epochs(), gamma=config.gamma)


def step_schedule(sched: torch.optim.lr_scheduler.LRScheduler) -> None:
    """End an epoch of the lr schedule. An empty support has epochs without an optimiser step, which
    is meant (the schedule still runs its course), so torch's warning about that order is silenced."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", re.escape("Detected call of `lr_scheduler.step()` before"), UserWarning)
        sched.step()


def fit(net: nn.Module, obs: np.ndarray | torch.Tensor, actions: np.ndarray | torch.Tensor, config: BCConfig,
        seed: int, params: Iterable[nn.Parameter] | None = None) -> FitResult:
    """Minimise the MSE between ``net(obs)`` and ``actions`` with ``config``'s schedule.

    ``params`` restricts what is trained (Head Fine-Tuning passes only the head); the rest of the
    network is left untouched. Minibatch order comes from ``seed``, so a run is reproducible. Data and
    network stay on the network's device. Called outside the runner, consider
    ``torch.set_flush_denormal(True)`` as the runner does (:func:`fsbench.runner.worker_torch_settings`):
    long runs with weight decay otherwise slow down several-fold on denormal weights.
    """
    device = next(net.parameters()).device
    x = torch.as_tensor(obs, dtype=torch.float32, device=device)
    y = torch.as_tensor(actions, dtype=torch.float32, device=device)
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y):
        raise ValueError(f"fit expects obs (N, d) and actions (N, a); got {tuple(x.shape)} and {tuple(y.shape)}")
    trainable = list(params) if params is not None else [p for p in net.parameters() if p.requires_grad]
    opt, sched = optimizer(trainable, config)
    gen = torch.Generator(device="cpu").manual_seed(derive_seed("fit", seed))
    losses, lrs, steps = [], [], 0
    n = len(x)
    used = config.samples_per_epoch(n)
    net.train()
    for _ in range(config.epochs):
        lrs.append(opt.param_groups[0]["lr"])
        order = torch.randperm(n, generator=gen).to(device)
        total = 0.0
        for start in range(0, used, config.batch_size):
            idx = order[start:min(start + config.batch_size, used)]
            loss = nn.functional.mse_loss(net(x[idx]), y[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
            steps += 1
        losses.append(total / max(used, 1))
        step_schedule(sched)
    net.eval()
    return FitResult(losses, lrs, steps)
