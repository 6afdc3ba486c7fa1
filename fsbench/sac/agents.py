"""The stacked networks of N SB3 SAC agents and one ``SAC.train`` gradient step for all of them at once.

Every agent is exactly SB3's ``SAC("MlpPolicy")``: an actor MLP (ReLU, ``net_arch`` [256, 256]) with
``mu`` and ``log_std`` heads (log-std clamped to [-20, 2], tanh squashing, SB3's log-prob correction
with epsilon 1e-6), twin critics and their polyak-averaged targets, a learned entropy coefficient
(target -dim(A), ``log_ent_coef`` starting at log 1), and three torch-semantics Adam optimisers (lr
3e-4, betas (0.9, 0.999), eps 1e-8: SB3 passes no optimizer kwargs for SAC). The N agents' layers are
stacked along a leading axis and run as batched matmuls (``torch.baddbmm``); the two critics of all
agents are one stack of 2N (index ``q * N + agent``). Losses are summed over agents, which leaves every
agent's gradient its own (agents share no parameter).

:meth:`BatchedSAC.update` is SB3's ``train`` loop body in SB3's order, with the batch and the Gaussian
noise passed in, so a test can feed SB3 and this class the very same samples. The one liberty taken:
the actor loss runs through *detached* critic weights, so no critic weight gradient is computed there
(SB3 computes it and throws it away: the actor optimiser steps only actor parameters and the critic's
gradients are zeroed before its next backward); the actor's gradient is the same.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any, NamedTuple

import torch
from torch import Tensor

from fsbench.errors import FsbenchError

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
"""SB3's ``sac/policies.py`` clamp of the actor's log-std."""
SQUASH_EPS = 1e-6
"""SB3's ``SquashedDiagGaussianDistribution`` epsilon in ``log(1 - tanh(u)^2 + eps)``."""
ADAM_BETAS, ADAM_EPS = (0.9, 0.999), 1e-8
"""``torch.optim.Adam`` defaults; SB3's SAC policy passes no ``optimizer_kwargs``."""


@dataclass(frozen=True)
class Hyper:
    """The SB3 ``SAC`` keyword arguments the batched trainer honours; every default is SB3's."""

    learning_rate: float = 3e-4
    """Adam learning rate of actor, critics and entropy coefficient (constant schedule)."""
    buffer_size: int = 1_000_000
    """Replay buffer rows per agent."""
    learning_starts: int = 100
    """Steps of uniform random actions (``action_space.sample()``) before the first gradient step."""
    batch_size: int = 256
    """Minibatch size per agent per gradient step."""
    tau: float = 0.005
    """Polyak coefficient of the target critics (updated every gradient step)."""
    gamma: float = 0.99
    """Discount factor."""
    hidden: tuple[int, ...] = (256, 256)
    """``net_arch`` of actor and critics (SB3's ``MlpPolicy`` default; not an SB3 keyword)."""

    @classmethod
    def from_sb3_kwargs(cls, kwargs: dict[str, Any], where: str = "[sac] kwargs") -> Hyper:
        """The hyperparameters for SB3 ``SAC(**kwargs)``; anything the batched trainer does not implement is an error."""
        known = {f.name for f in fields(cls)} - {"hidden"}
        bad = sorted(set(kwargs) - known)
        if bad:
            raise FsbenchError(f"{where}: the batched SAC trainer does not support {', '.join(bad)} (it supports "
                               f"{', '.join(sorted(known))}); remove them or use trainer = \"sb3\"")
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


SB3_SAC_DEFAULTS = Hyper()


class Batch(NamedTuple):
    """One replay minibatch per agent: ``(N, B, ·)`` float32 tensors, ``dones`` already masked by timeouts."""

    observations: Tensor
    actions: Tensor
    next_observations: Tensor
    dones: Tensor
    rewards: Tensor


def _linear_stack(n: int, sizes: Sequence[int], device: torch.device) -> list[Tensor]:
    """``[W0, b0, W1, b1, ...]`` with ``W (n, in, out)`` (``x @ W``) and ``b (n, 1, out)``, zero-initialised."""
    out: list[Tensor] = []
    for fan_in, fan_out in itertools.pairwise(sizes):
        out += [torch.zeros(n, fan_in, fan_out, device=device), torch.zeros(n, 1, fan_out, device=device)]
    return out


class _Head(torch.autograd.Function):
    """``x @ w + b`` for the narrow last layer of stacked MLPs (``w (N, 256, out)``, ``out`` = 1 for a
    critic, 2 x dim(A) for the actor), with matmuls oriented so that the narrow side is never the
    operand BLAS handles badly.

    As a plain ``baddbmm`` (and its autograd backward) this layer costs far more than its FLOPs: with
    torch's MKL on this project's CPU, ``(10, 256, 256) @ (10, 256, 1)`` runs at ~2 GFLOP/s (0.55 ms),
    the weight gradient ``x^T @ g`` 0.66 ms and the input gradient ``g @ w^T`` (an outer product as a
    bmm with inner size 1) 0.7 ms, ~18 % of a whole N = 5 update (``torch.profiler``, 2026-12-20).
    Computed as ``(w^T x^T)^T``, ``(g^T x)^T`` and, for ``out = 1``, the broadcast product ``g * w^T``,
    the same sums take 0.05-0.2 ms. Only the summation order differs (parameters after 50 updates agree
    to ~1e-6 relative); ``tests/test_sac_batched.py`` still matches SB3 step for step.
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor, w: Tensor, b: Tensor) -> Tensor:
        ctx.save_for_backward(x, w)
        return torch.baddbmm(b.transpose(1, 2), w.transpose(1, 2), x.transpose(1, 2)).transpose(1, 2)

    @staticmethod
    def backward(ctx: Any, g: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        x, w = ctx.saved_tensors
        dx = dw = db = None
        if ctx.needs_input_grad[0]:
            dx = g * w.transpose(1, 2) if w.shape[-1] == 1 else torch.bmm(g, w.transpose(1, 2))
        if ctx.needs_input_grad[1]:
            dw = torch.bmm(g.transpose(1, 2), x).transpose(1, 2)
        if ctx.needs_input_grad[2]:
            db = g.sum(dim=1, keepdim=True)
        return dx, dw, db


def _mlp(x: Tensor, params: Sequence[Tensor]) -> Tensor:
    """ReLU MLP over stacked layers; no activation after the last layer (:class:`_Head`)."""
    for k in range(0, len(params) - 2, 2):
        x = torch.relu(torch.baddbmm(params[k + 1], x, params[k]))
    return _Head.apply(x, params[-2], params[-1])


class _Adam:
    """``torch.optim.Adam`` (no weight decay, no amsgrad) over a list of stacked tensors, with foreach ops.

    The arithmetic is that of torch's single-tensor Adam, op for op, so each agent's slice evolves as if
    it had its own ``torch.optim.Adam``; all agents take their steps together, so one step count serves.
    """

    def __init__(self, params: list[Tensor], lr: float):
        self.params, self.lr = params, lr
        self.exp_avg = [torch.zeros_like(p) for p in params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in params]
        self.step_count = 0

    @torch.no_grad()
    def step(self, grads: Sequence[Tensor]) -> None:
        b1, b2 = ADAM_BETAS
        self.step_count += 1
        torch._foreach_lerp_(self.exp_avg, grads, 1 - b1)
        torch._foreach_mul_(self.exp_avg_sq, b2)
        torch._foreach_addcmul_(self.exp_avg_sq, grads, grads, value=1 - b2)
        step_size = self.lr / (1 - b1 ** self.step_count)
        bias_correction2_sqrt = (1 - b2 ** self.step_count) ** 0.5
        denom = torch._foreach_sqrt(self.exp_avg_sq)
        torch._foreach_div_(denom, bias_correction2_sqrt)
        torch._foreach_add_(denom, ADAM_EPS)
        torch._foreach_addcdiv_(self.params, self.exp_avg, denom, value=-step_size)


class BatchedSAC:
    """The networks, entropy coefficients and optimisers of ``n`` SAC agents (see the module docstring).

    Parameters start at zero: load each agent's initial weights (e.g. from the SB3 ``SAC`` of its seed,
    :func:`fsbench.sac.sb3.initial_agent`) with :meth:`set_agent`.
    """

    def __init__(self, n: int, obs_dim: int, act_dim: int, hyper: Hyper = SB3_SAC_DEFAULTS,
                 device: str | torch.device = "cpu"):
        self.n, self.obs_dim, self.act_dim, self.hyper = int(n), int(obs_dim), int(act_dim), hyper
        self.device = torch.device(device)
        h = list(hyper.hidden)
        self.actor = _linear_stack(n, [obs_dim, *h, 2 * act_dim], self.device)  # head = [mu | log_std]
        self.critic = _linear_stack(2 * n, [obs_dim + act_dim, *h, 1], self.device)
        self.critic_target = [p.clone() for p in self.critic]
        self.log_ent_coef = torch.zeros(n, device=self.device)
        self.target_entropy = -float(act_dim)
        for p in self.actor + self.critic + [self.log_ent_coef]:
            p.requires_grad_(True)
        self.actor_optim = _Adam(self.actor, hyper.learning_rate)
        self.critic_optim = _Adam(self.critic, hyper.learning_rate)
        self.ent_optim = _Adam([self.log_ent_coef], hyper.learning_rate)

    # ---------------------------------------------------------------------------------- policy

    def _dist_params(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        out = _mlp(obs, self.actor)
        return out[..., :self.act_dim], out[..., self.act_dim:].clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _sample(self, obs: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
        """SB3's ``actor.action_log_prob``: tanh-squashed reparametrised sample and its log-prob ``(N, B, 1)``."""
        mean, log_std = self._dist_params(obs)
        std = torch.ones_like(mean) * log_std.exp()
        gaussian = mean + noise * std
        action = torch.tanh(gaussian)
        # torch.distributions.Normal.log_prob, term by term, then SB3's squash correction
        log_prob = (-((gaussian - mean) ** 2) / (2 * std ** 2) - std.log() - math.log(math.sqrt(2 * math.pi))).sum(-1)
        log_prob = log_prob - torch.log(1 - action ** 2 + SQUASH_EPS).sum(-1)
        return action, log_prob.unsqueeze(-1)

    @torch.no_grad()
    def act(self, obs: Tensor, noise: Tensor | None = None) -> Tensor:
        """Actions in [-1, 1] for observations ``(N, k, obs_dim)``: tanh of the mean, or of a sample with ``noise``."""
        mean, log_std = self._dist_params(obs)
        if noise is None:
            return torch.tanh(mean)
        return torch.tanh(mean + noise * (torch.ones_like(mean) * log_std.exp()))

    # ---------------------------------------------------------------------------------- critics

    def _q(self, params: Sequence[Tensor], obs: Tensor, actions: Tensor) -> Tensor:
        """Both critics of every agent: ``(2, N, B, 1)``."""
        x = torch.cat([obs, actions], dim=-1)
        x = x.unsqueeze(0).expand(2, *x.shape).reshape(2 * self.n, *x.shape[1:])
        return _mlp(x, params).view(2, self.n, *x.shape[1:-1], 1)

    # ---------------------------------------------------------------------------------- update

    def update(self, batch: Batch, noise: Tensor, next_noise: Tensor) -> dict[str, Tensor]:
        """One gradient step of every agent, in SB3 ``SAC.train``'s order; returns per-agent losses ``(N,)``.

        ``noise`` and ``next_noise`` are the standard-normal draws ``(N, B, A)`` of the actor's samples on
        the observations and on the next observations (SB3 draws them in that order).
        """
        actions_pi, log_prob = self._sample(batch.observations, noise)
        # entropy coefficient: its loss is -(log_alpha * (log_prob + target).detach()).mean()
        ent_coef = self.log_ent_coef.detach().exp().view(-1, 1, 1)
        ent_grad = -(log_prob.detach() + self.target_entropy).mean(dim=(1, 2))
        ent_loss = (-(self.log_ent_coef.detach() * (log_prob.detach() + self.target_entropy))).mean(dim=(1, 2))
        self.ent_optim.step([ent_grad])

        with torch.no_grad():
            next_actions, next_log_prob = self._sample(batch.next_observations, next_noise)
            next_q = self._q(self.critic_target, batch.next_observations, next_actions).min(dim=0).values
            next_q = next_q - ent_coef * next_log_prob
            target_q = batch.rewards + (1 - batch.dones) * self.hyper.gamma * next_q

        current_q = self._q(self.critic, batch.observations, batch.actions)
        critic_loss = 0.5 * ((current_q - target_q) ** 2).mean(dim=(2, 3)).sum(dim=0)
        self.critic_optim.step(torch.autograd.grad(critic_loss.sum(), self.critic))

        q_pi = self._q([p.detach() for p in self.critic], batch.observations, actions_pi).min(dim=0).values
        actor_loss = (ent_coef * log_prob - q_pi).mean(dim=(1, 2))
        self.actor_optim.step(torch.autograd.grad(actor_loss.sum(), self.actor))

        with torch.no_grad():  # SB3's polyak_update: target = target * (1 - tau) + tau * param
            torch._foreach_mul_(self.critic_target, 1 - self.hyper.tau)
            torch._foreach_add_(self.critic_target, self.critic, alpha=self.hyper.tau)
        return {"ent_coef_loss": ent_loss, "critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(),
                "ent_coef": ent_coef.view(-1)}

    @property
    def n_updates(self) -> int:
        return self.actor_optim.step_count

    # ---------------------------------------------------------------------------------- per-agent access

    def _groups(self) -> dict[str, tuple[list[Tensor], _Adam | None, bool]]:
        """name -> (tensors, optimiser, stacked 2N-wise)."""
        return {"actor": (self.actor, self.actor_optim, False), "critic": (self.critic, self.critic_optim, True),
                "critic_target": (self.critic_target, None, True), "ent": ([self.log_ent_coef], self.ent_optim, False)}

    def get_agent(self, i: int) -> dict[str, Tensor]:
        """Agent ``i``'s tensors in SB3's layout (see :mod:`fsbench.sac.sb3`), with its Adam moments."""
        out: dict[str, Tensor] = {}
        for name, (params, opt, twin) in self._groups().items():
            rows = [i, self.n + i] if twin else [i]
            for k, p in enumerate(params):
                out[f"{name}.{k}"] = p.detach()[rows].cpu().clone()
                if opt is not None:
                    out[f"{name}.{k}.exp_avg"] = opt.exp_avg[k][rows].cpu().clone()
                    out[f"{name}.{k}.exp_avg_sq"] = opt.exp_avg_sq[k][rows].cpu().clone()
        return out

    @torch.no_grad()
    def set_agent(self, i: int, tensors: dict[str, Tensor]) -> None:
        """Overwrite agent ``i`` with :meth:`get_agent`'s layout (missing Adam moments are left alone)."""
        for name, (params, opt, twin) in self._groups().items():
            rows = [i, self.n + i] if twin else [i]
            for k, p in enumerate(params):
                p[rows] = tensors[f"{name}.{k}"].to(self.device, p.dtype)
                if opt is not None and f"{name}.{k}.exp_avg" in tensors:
                    opt.exp_avg[k][rows] = tensors[f"{name}.{k}.exp_avg"].to(self.device)
                    opt.exp_avg_sq[k][rows] = tensors[f"{name}.{k}.exp_avg_sq"].to(self.device)

    # ---------------------------------------------------------------------------------- checkpoints

    def state_tensors(self) -> dict[str, Tensor]:
        """Every tensor of the state (parameters and Adam moments of all agents), for a checkpoint."""
        out: dict[str, Tensor] = {}
        for name, (params, opt, _) in self._groups().items():
            for k, p in enumerate(params):
                out[f"{name}.{k}"] = p.detach()
                if opt is not None:
                    out[f"{name}.{k}.exp_avg"], out[f"{name}.{k}.exp_avg_sq"] = opt.exp_avg[k], opt.exp_avg_sq[k]
        return out

    @torch.no_grad()
    def load_state_tensors(self, tensors: dict[str, Tensor], n_updates: int) -> None:
        """Restore :meth:`state_tensors` (and the optimisers' shared step count ``n_updates``)."""
        for name, (params, opt, _) in self._groups().items():
            for k, p in enumerate(params):
                p.copy_(tensors[f"{name}.{k}"])
                if opt is not None:
                    opt.exp_avg[k].copy_(tensors[f"{name}.{k}.exp_avg"])
                    opt.exp_avg_sq[k].copy_(tensors[f"{name}.{k}.exp_avg_sq"])
                    opt.step_count = int(n_updates)
