"""Meta-Learning: first-order MAML (Finn et al. 2017) on the training-fold variants (paper, App. "Meta-Learning").

Meta-training samples tasks from the training variants, takes one inner SGD step on each task's support
and moves the meta-parameters along the first-order gradient of the query loss at the adapted
parameters, all 100 tasks of a meta-batch at once (``torch.func.vmap``). At test time the meta-learned
network is adapted with the shared 20-epoch Adam protocol, as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, grad, grad_and_value, vmap

from fsbench.method import PretrainContext, TrainingTask, ranged
from fsbench.policy import PolicyNetwork
from fsbench.seeding import derive_seed, rng
from fsbench_methods.common import AdaptationConfig, PolicyMethod, glorot_network

TaskBatch = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
"""Support obs ``(B, S, d)``, support actions ``(B, S, a)``, query obs ``(B, Q, d)``, query actions ``(B, Q, a)``."""


class TaskSampler:
    """Draws meta-training tasks from training variants, with replacement (a fold has only a few variants).

    A task is one variant with a fresh random split of its trajectories: ``shots`` support trajectories
    and the rest as query, as at evaluation time. ``support_samples`` steps are drawn (uniformly, with
    replacement) from the support trajectories and ``query_samples`` from the query trajectories.
    """

    def __init__(self, tasks: list[TrainingTask], shots: int, support_samples: int, query_samples: int,
                 device: str | torch.device = "cpu"):
        if not tasks:
            raise ValueError("MAML needs at least one training variant (ctx.training_tasks() is empty)")
        steps = {t.trajectories.steps for t in tasks}
        if len(steps) != 1:
            raise ValueError(f"training variants have trajectories of different lengths: {sorted(steps)}")
        short = [t.key for t in tasks if len(t.trajectories) <= shots]
        if short:
            raise ValueError(f"meta_shots={shots} leaves no query trajectory in {short}: choose fewer shots")
        self.shots, self.support_samples, self.query_samples = shots, support_samples, query_samples
        self.steps = steps.pop()
        self.counts = np.array([len(t.trajectories) for t in tasks])
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)[:-1]])
        self.obs = torch.as_tensor(np.concatenate([t.trajectories.obs for t in tasks]), dtype=torch.float32, device=device)
        self.actions = torch.as_tensor(np.concatenate([t.trajectories.actions for t in tasks]), dtype=torch.float32,
                                       device=device)

    def sample(self, batch: int, generator: np.random.Generator) -> TaskBatch:
        """``batch`` tasks as stacked support and query tensors (see :data:`TaskBatch`)."""
        variants = generator.integers(len(self.counts), size=batch)
        support = np.empty((batch, self.support_samples), dtype=np.int64)
        query = np.empty((batch, self.query_samples), dtype=np.int64)
        for b, v in enumerate(variants):
            order = self.offsets[v] + generator.permutation(self.counts[v])
            support[b] = order[generator.integers(self.shots, size=self.support_samples)]
            query[b] = order[self.shots + generator.integers(self.counts[v] - self.shots, size=self.query_samples)]
        out = []
        for traj in (support, query):
            t = torch.as_tensor(traj, device=self.obs.device)
            s = torch.as_tensor(generator.integers(self.steps, size=traj.shape), device=self.obs.device)
            out += [self.obs[t, s], self.actions[t, s]]
        return out[0], out[1], out[2], out[3]


def first_order_meta_gradient(net: nn.Module, tasks: TaskBatch, inner_lr: float,
                              inner_steps: int = 1) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """First-order MAML: the meta-gradient (mean over tasks) and each task's post-adaptation query loss.

    For each task, ``inner_steps`` SGD steps of ``inner_lr`` on the support MSE give adapted parameters
    ``theta'``; the task's contribution is the gradient of the query MSE *at* ``theta'``, taken as if
    ``theta'`` did not depend on ``theta`` (the first-order approximation: no second derivatives).
    """
    params = {k: v.detach() for k, v in net.named_parameters()}

    def mse(p: dict[str, torch.Tensor], x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return torch.mean((functional_call(net, p, (x,)) - y) ** 2)

    def one_task(p: dict[str, torch.Tensor], xs: torch.Tensor, ys: torch.Tensor, xq: torch.Tensor,
                 yq: torch.Tensor) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        for _ in range(inner_steps):
            g = grad(mse)(p, xs, ys)
            p = {k: p[k] - inner_lr * g[k] for k in p}
        return grad_and_value(mse)(p, xq, yq)

    grads, losses = vmap(one_task, in_dims=(None, 0, 0, 0, 0), randomness="error")(params, *tasks)
    return {k: g.mean(0) for k, g in grads.items()}, losses


def meta_step(net: nn.Module, optimizer: torch.optim.Optimizer, tasks: TaskBatch, inner_lr: float,
              inner_steps: int = 1) -> float:
    """One outer step: set ``.grad`` to the first-order meta-gradient and step ``optimizer``.

    Returns the meta-batch's mean post-adaptation query loss (before this step).
    """
    grads, losses = first_order_meta_gradient(net, tasks, inner_lr, inner_steps)
    for name, p in net.named_parameters():
        p.grad = grads[name]
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    return float(losses.mean())


class MAML(PolicyMethod):
    """First-order MAML meta-trained on the training-fold variants, adapted like Fine-Tuning."""

    @dataclass(frozen=True)
    class Config(AdaptationConfig):
        """Meta-training hyperparameters (paper, App. "Meta-Learning") plus the shared adaptation protocol."""

        meta_iterations: int = ranged(300, ge=0)
        """Outer (meta-optimiser) steps. The paper gives none. 300 keeps pretraining near one CPU-core
        minute per (env, fold, seed) on the mini suite (about 0.15-0.2 s per meta-batch of 100 tasks
        with 64 + 64 samples each; independent of the data size, since tasks are sampled)."""
        meta_batch_size: int = ranged(100, ge=1)
        """Tasks per meta-batch (paper: 100)."""
        inner_lr: float = ranged(0.01, gt=0)
        """Inner SGD learning rate (paper: 0.01)."""
        inner_steps: int = ranged(1, ge=0)
        """Inner SGD steps per task (paper: 1-step MAML, as for regression in Finn et al. 2017)."""
        meta_lr: float = ranged(1e-3, gt=0)
        """Adam meta-optimiser learning rate (paper: 0.001); no weight decay (the paper names none)."""
        meta_shots: int = ranged(10, ge=1)
        """Support trajectories per meta-training task; the rest of the variant's trajectories are its
        query (the paper gives none). 10 is the middle of the evaluated shots (1, 10, 25, 50), and
        leaves 90 query trajectories per mini-suite variant."""
        support_samples: int = ranged(64, ge=1)
        """Steps drawn from a task's support trajectories for its inner step (the paper gives none; its
        trajectories are 1000 steps, too many for 100 tasks per meta-batch). 64 random steps from 10
        trajectories give an inner gradient from many states at a fraction of the cost; 128 would cost
        about 1.4x per meta-step on a CPU core for a marginally less noisy inner step."""
        query_samples: int = ranged(64, ge=1)
        """Steps drawn from a task's query trajectories for its outer loss (the paper gives none):
        100 tasks x 64 = 6400 query samples per meta-gradient."""
        init: str = ranged("glorot", choices=("glorot", "base"))
        """Meta-parameter initialisation: ``glorot`` (default; drawn from the pretrain seed) or ``base``
        (the suite's base SAC actor). The paper does not say; Glorot keeps Meta-Learning a baseline
        that learns only from the task distribution, separate from online pretraining, which is how
        the paper contrasts the two (Sec. "Offline Fine-Tuning")."""

    uses_folds = True

    def pretrain(self, ctx: PretrainContext) -> None:
        cfg = self.config
        self.device = ctx.device
        obs_dim, act_dim = int(ctx.observation_space.shape[0]), int(ctx.action_space.shape[0])
        if cfg.init == "glorot":
            net = glorot_network(obs_dim, act_dim, derive_seed("maml", "init", ctx.seed), ctx.device)
        elif cfg.init == "base":
            net = ctx.base_policy().float().to(ctx.device)
        else:
            raise ValueError(f"MAML init must be 'glorot' or 'base', got {cfg.init!r}")
        sampler = TaskSampler(ctx.training_tasks(), cfg.meta_shots, cfg.support_samples, cfg.query_samples,
                              ctx.device)
        # meta_losses: each meta-batch's mean post-adaptation query loss (a diagnostic, not used by adapt).
        self.net, self.meta_losses = meta_train(net, sampler, cfg, rng("maml", "tasks", ctx.seed))

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {**super().state_dict(), "meta_losses": torch.tensor(self.meta_losses, dtype=torch.float64)}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        super().load_state_dict(state)
        self.meta_losses = state["meta_losses"].cpu().tolist()  # float64: the Python floats exactly


def meta_train(net: PolicyNetwork, sampler: TaskSampler, cfg: MAML.Config,
               generator: np.random.Generator) -> tuple[PolicyNetwork, list[float]]:
    """Run ``cfg.meta_iterations`` first-order MAML steps on ``net``; return it and the per-step query losses."""
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.meta_lr)
    net.train()
    losses = [meta_step(net, optimizer, sampler.sample(cfg.meta_batch_size, generator), cfg.inner_lr, cfg.inner_steps)
              for _ in range(cfg.meta_iterations)]
    net.eval()
    return net, losses
