"""Two regressions of the reference Fine-Tuning, shipped as a third-party plugin for ``tests/test_gate.py``.

Each subclasses :class:`fsbench_methods.FineTuning` and registers under its own name; the gate test
compares their runs against the *reference* of ``finetune`` (``compare(..., method_map=...)``).
"""

from __future__ import annotations

from dataclasses import dataclass

from fsbench_methods import FineTuning
from fsbench_methods.common import glorot_network

from fsbench.method import PretrainContext, Support
from fsbench.seeding import derive_seed
from fsbench.training import BCConfig, fit


class GlorotInitFineTuning(FineTuning):
    """Fine-Tuning with a broken initialisation: a random Glorot network instead of the base SAC actor."""

    @dataclass(frozen=True)
    class Config(FineTuning.Config):
        """Same schedule as Fine-Tuning."""

    def pretrain(self, ctx: PretrainContext) -> None:
        self.device = ctx.device
        obs_dim, act_dim = int(ctx.observation_space.shape[0]), int(ctx.action_space.shape[0])
        self.net = glorot_network(obs_dim, act_dim, derive_seed("finetune-glorot", ctx.seed), ctx.device)


class FewStepsFineTuning(FineTuning):
    """Fine-Tuning whose adaptation stops after ``steps`` full-batch gradient steps (a truncated loop)."""

    @dataclass(frozen=True)
    class Config(FineTuning.Config):
        """Same schedule as Fine-Tuning, but adaptation runs only ``steps`` steps."""

        steps: int = 2
        """Full-batch Adam steps per adaptation (the reference runs ``adapt_epochs`` epochs of minibatches)."""

    def adapt(self, support: Support) -> None:
        cfg = self.config
        schedule = BCConfig(epochs=cfg.steps, lr=cfg.adapt_lr, weight_decay=cfg.adapt_weight_decay,
                            milestones=(), batch_size=max(1, len(support.obs)))
        self.fit_result = fit(self.network, support.obs, support.actions, schedule, seed=support.seed,
                              params=self.trainable_parameters())
