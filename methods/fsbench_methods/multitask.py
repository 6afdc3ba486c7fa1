"""Multi-Task: behavioural cloning on the pooled training-fold variants, then the shared adaptation (paper, App. "Multi-Task")."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import torch

from fsbench.method import PretrainContext, ranged
from fsbench.seeding import derive_seed
from fsbench.training import BCConfig, FitResult, fit
from fsbench_methods.common import AdaptationConfig, PolicyMethod, glorot_network


class MultiTask(PolicyMethod):
    """One network fitted to every training-fold variant's trajectories at once (the same data
    Meta-Learning sees), from a Glorot initialisation drawn from the pretrain seed."""

    @dataclass(frozen=True)
    class Config(AdaptationConfig):
        """Pretraining schedule (paper, App. "Multi-Task") plus the shared adaptation protocol."""

        pretrain_epochs: int = ranged(50, ge=0)
        """Passes over the pooled training data (paper: 50)."""
        pretrain_lr: float = ranged(0.01, gt=0)
        """Initial Adam learning rate (paper: 0.01)."""
        pretrain_milestones: tuple[float, ...] = ranged((0.5, 0.74), ge=0, le=1)
        """Fractions of the epochs after which the lr is halved: 50 epochs -> after epochs 25 and 37
        (paper: "divided by half at 25 and 37 epochs"; 0.75 would give 37 too, 0.74 states it exactly)."""
        pretrain_weight_decay: float = ranged(1e-5, ge=0)
        """Adam weight decay (the paper names none for Multi-Task; the adaptation protocol's 1e-5). Kept
        by the validation sweep on Hopper's training folds (``sweeps/README.md``): 1e-5 beat 0 and
        1e-4 at batch 1024 and 4096 on a held-out training variant (geomean of the K = 0, 1, 10 query
        losses 0.064 vs 0.078 / 0.081 at batch 1024)."""
        pretrain_batch_size: int = ranged(1024, ge=1)
        """Minibatch size (the paper gives none). A mini-suite fold pools ~3 variants x 100 x 1000 =
        300k samples, so 50 epochs are 15M samples: ~59k Adam steps at 256 but ~15k at 1024, which
        runs ~1.9x faster on a CPU core (measured on one loaded core: ~2.5 min vs ~4.6 min per (env,
        fold, seed)) and far better on a GPU. The larger batch also damps the noise of the high
        lr 0.01; 293 steps per epoch are still plenty for the milestone schedule. The validation sweep
        (``sweeps/README.md``, training folds only) kept it: batch 4096 was 16 % worse on the criterion
        (geomean 0.0745 vs 0.0642 at weight decay 1e-5), batch 256 (weight decay 0) 27 % worse than
        1024 at the same decay."""
        pretrain_epoch_samples: int = ranged(300_000, ge=1)
        """Samples per pretraining epoch, a fresh random subset of the pool each epoch
        (:attr:`fsbench.training.BCConfig.epoch_samples`). It bounds the cost on big folds: a fold of
        12 training variants pools 1.2M samples, and 50 full passes would cost ~4x a small fold's. The
        paper's epochs are full passes (over ~100 variants, on a GPU); 300k is a small mini fold's whole
        pool (3 variants x 100 x 1000 steps; HalfCheetah's 2 pool 200k), so on those folds every epoch is
        still a full pass, bitwise what it was before the option, and pretraining costs the same
        (~15M samples, ~15k Adam steps at batch 1024) whatever the pool."""
        pretrain_fused_adam: bool = True
        """Pretrain with torch's fused Adam kernel (:attr:`fsbench.training.BCConfig.fused_adam`): the
        same update up to float rounding, faster on a CPU. Protocol 2 (fsbench-methods 0.2.0) turns it
        on; ``pretrain_fused_adam=false`` is protocol 1's default Adam (the Multi-Task sweep's setting)."""

    uses_folds = True

    def pretrain(self, ctx: PretrainContext) -> None:
        self.device = ctx.device
        tasks = ctx.training_tasks()
        if not tasks:
            raise ValueError("Multi-Task needs at least one training variant (ctx.training_tasks() is empty)")
        flats = [t.trajectories.flat() for t in tasks]
        obs = np.concatenate([o for o, _ in flats])
        actions = np.concatenate([a for _, a in flats])
        self.pretrain_keys = [t.key for t in tasks]
        self.net = glorot_network(obs.shape[1], actions.shape[1], derive_seed("multitask", "init", ctx.seed), ctx.device)
        self.pretrain_result: FitResult = fit(self.net, obs, actions, self.pretraining(),
                                              seed=derive_seed("multitask", "pretrain", ctx.seed))

    def state_dict(self) -> dict[str, torch.Tensor]:
        result = self.pretrain_result
        return {**super().state_dict(),
                "pretrain_losses": torch.tensor(result.losses, dtype=torch.float64),
                "pretrain_lrs": torch.tensor(result.lrs, dtype=torch.float64),
                "pretrain_steps": torch.tensor(result.steps, dtype=torch.int64),
                # the pooled variants' keys, as UTF-8 JSON bytes (safetensors holds tensors only)
                "pretrain_keys": torch.tensor(list(json.dumps(self.pretrain_keys).encode()), dtype=torch.uint8)}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        super().load_state_dict(state)
        self.pretrain_result = FitResult(state["pretrain_losses"].cpu().tolist(), state["pretrain_lrs"].cpu().tolist(),
                                         int(state["pretrain_steps"]))
        self.pretrain_keys = json.loads(bytes(state["pretrain_keys"].cpu().tolist()).decode())

    def pretraining(self) -> BCConfig:
        """The pretraining schedule as a :class:`fsbench.training.BCConfig`."""
        cfg = self.config
        return BCConfig(epochs=cfg.pretrain_epochs, lr=cfg.pretrain_lr, weight_decay=cfg.pretrain_weight_decay,
                        milestones=tuple(cfg.pretrain_milestones), batch_size=cfg.pretrain_batch_size,
                        epoch_samples=cfg.pretrain_epoch_samples, fused_adam=cfg.pretrain_fused_adam)
