"""Meta-Learning: first-order MAML (Finn et al. 2017) on the training-fold variants (paper, App. "Meta-Learning").

Meta-training samples tasks from the training variants, takes one inner SGD step on each task's support
and moves the meta-parameters along the first-order gradient of the query loss at the adapted
parameters, all 100 tasks of a meta-batch at once (:func:`stacked_meta_gradient`: hand-written batched
matmuls, equal to the ``torch.func.vmap`` reference :func:`first_order_meta_gradient` to float rounding).

How long to meta-train is chosen on training-fold data only: a few trajectories of every training
variant are held out as meta-validation (:func:`split_validation`), never drawn for meta-training
tasks; every ``meta_eval_interval`` steps the post-adaptation loss on fixed validation tasks (K = 1 and
10 shots) is measured, and meta-training stops when it has not improved for ``meta_patience``
evaluations (:class:`Plateau`), keeping the best meta-parameters. The curve is kept with the pretrained
state (:class:`MetaCurve`). At test time the meta-learned network is adapted with the shared 20-epoch
Adam protocol, as in the paper.
"""

from __future__ import annotations

import copy
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, grad, grad_and_value, vmap

from fsbench.batched import fit_batch, predict_stacked
from fsbench.method import PretrainContext, TrainingTask, ranged
from fsbench.policy import PolicyNetwork
from fsbench.seeding import derive_seed, rng
from fsbench_methods.common import AdaptationConfig, PolicyMethod, glorot_network

TaskBatch = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
"""Support obs ``(B, S, d)``, support actions ``(B, S, a)``, query obs ``(B, Q, d)``, query actions ``(B, Q, a)``."""


# ------------------------------------------------------------------------------------------ tasks


@dataclass(frozen=True)
class TaskDraw:
    """Which trajectories a batch of tasks uses: per task its variant, shot count and trajectory order.

    ``order[b, :shots[b]]`` are task ``b``'s support trajectories and ``order[b, shots[b]:counts[v]]``
    its query trajectories, as rows of the sampler's concatenated arrays (see :attr:`TaskSampler.source`).
    """

    variants: np.ndarray
    shots: np.ndarray
    order: np.ndarray


class TaskSampler:
    """Draws meta-training tasks from training variants, with replacement (a fold has only a few variants).

    A task is one variant with a fresh random split of its trajectories: K whole support trajectories
    (K drawn uniformly from ``shots`` per task) and the rest as query, as at evaluation time.
    ``support_samples`` steps are drawn (uniformly, with replacement) from the K support trajectories for
    the inner step and ``query_samples`` from the query trajectories. ``rows[v]`` restricts variant
    ``v`` to those trajectory indices (the meta-training or meta-validation part of it); only they are
    copied, so memory grows with the trajectories used, and :attr:`source` maps every row back to
    ``(variant key, trajectory index)``. All indices of a batch are drawn in a few vectorised NumPy calls.
    """

    def __init__(self, tasks: list[TrainingTask], shots: int | Sequence[int], support_samples: int, query_samples: int,
                 device: str | torch.device = "cpu", rows: Sequence[np.ndarray] | None = None):
        if not tasks:
            raise ValueError("MAML needs at least one training variant (ctx.training_tasks() is empty)")
        steps = {t.trajectories.steps for t in tasks}
        if len(steps) != 1:
            raise ValueError(f"training variants have trajectories of different lengths: {sorted(steps)}")
        self.shot_choices = np.array([shots] if isinstance(shots, int) else list(shots), dtype=np.int64)
        if not len(self.shot_choices):
            raise ValueError("MAML needs at least one meta-shot count")
        rows = [np.arange(len(t.trajectories)) for t in tasks] if rows is None else [np.asarray(r) for r in rows]
        worst = int(self.shot_choices.max())
        short = [t.key for t, r in zip(tasks, rows, strict=True) if len(r) <= worst]
        if short:
            raise ValueError(f"meta_shots={worst} leaves no query trajectory in {short}: choose fewer shots")
        self.keys = [t.key for t in tasks]
        self.shots, self.support_samples, self.query_samples = shots, support_samples, query_samples
        self.steps = steps.pop()
        self.counts = np.array([len(r) for r in rows], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)[:-1]]).astype(np.int64)
        self.source = [(t.key, int(i)) for t, r in zip(tasks, rows, strict=True) for i in r]
        """``(variant key, trajectory index in that variant)`` of every row of :attr:`obs`."""
        self.obs = torch.as_tensor(np.concatenate([t.trajectories.obs[r] for t, r in zip(tasks, rows, strict=True)]),
                                   dtype=torch.float32, device=device)
        self.actions = torch.as_tensor(np.concatenate([t.trajectories.actions[r] for t, r in zip(tasks, rows, strict=True)]),
                                       dtype=torch.float32, device=device)

    def draw(self, batch: int, generator: np.random.Generator, variants: np.ndarray | None = None,
             shots: np.ndarray | None = None) -> TaskDraw:
        """``batch`` tasks' variants (uniform, or ``variants``), shot counts (from the choices, or ``shots``)
        and trajectory orders (a uniform permutation of each task's variant, one ``argsort`` for all)."""
        v = generator.integers(len(self.counts), size=batch) if variants is None else np.asarray(variants, np.int64)
        k = self.shot_choices[generator.integers(len(self.shot_choices), size=batch)] if shots is None \
            else np.asarray(shots, np.int64)
        keys = generator.random((batch, int(self.counts.max())))
        keys[np.arange(keys.shape[1])[None, :] >= self.counts[v][:, None]] = np.inf  # other variants' sizes
        order = self.offsets[v][:, None] + np.argsort(keys, axis=1)
        return TaskDraw(v, k, order)

    def tensors(self, draw: TaskDraw, generator: np.random.Generator, support_samples: int,
                query_samples: int) -> TaskBatch:
        """Sampled steps of ``draw``'s tasks as stacked tensors (see :data:`TaskBatch`)."""
        b = np.arange(len(draw.variants))[:, None]
        k, n = draw.shots[:, None], self.counts[draw.variants][:, None]
        support = draw.order[b, (generator.random((len(b), support_samples)) * k).astype(np.int64)]
        query = draw.order[b, k + (generator.random((len(b), query_samples)) * (n - k)).astype(np.int64)]
        out = []
        obs, actions = self.obs.view(-1, self.obs.shape[-1]), self.actions.view(-1, self.actions.shape[-1])
        for traj in (support, query):
            rows = traj * self.steps + generator.integers(self.steps, size=traj.shape)  # (trajectory, step) -> row
            flat = torch.as_tensor(rows.reshape(-1), device=self.obs.device)
            out += [obs.index_select(0, flat).view(*traj.shape, -1), actions.index_select(0, flat).view(*traj.shape, -1)]
        return out[0], out[1], out[2], out[3]

    def sample(self, batch: int, generator: np.random.Generator) -> TaskBatch:
        """``batch`` tasks as stacked support and query tensors (see :data:`TaskBatch`)."""
        return self.tensors(self.draw(batch, generator), generator, self.support_samples, self.query_samples)


def split_validation(tasks: list[TrainingTask], per_variant: int, train_shots: int,
                     generator: np.random.Generator) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per variant, the trajectory indices for meta-training and for meta-validation (disjoint).

    ``per_variant`` random trajectories of each variant are held out, but never so many that
    meta-training loses its ``train_shots`` support trajectories plus one query trajectory. A variant
    left with fewer than 2 validation trajectories (one support, one query) gets none.
    """
    train, val = [], []
    for t in tasks:
        n = len(t.trajectories)
        held = min(per_variant, max(n - train_shots - 1, 0))
        held = held if held >= 2 else 0
        order = generator.permutation(n)
        val.append(np.sort(order[:held]))
        train.append(np.sort(order[held:]))
    return train, val


# ------------------------------------------------------------------------------------------ meta-gradient


def first_order_meta_gradient(net: nn.Module, tasks: TaskBatch, inner_lr: float,
                              inner_steps: int = 1) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """First-order MAML: the meta-gradient (mean over tasks) and each task's post-adaptation query loss.

    For each task, ``inner_steps`` SGD steps of ``inner_lr`` on the support MSE give adapted parameters
    ``theta'``; the task's contribution is the gradient of the query MSE *at* ``theta'``, taken as if
    ``theta'`` did not depend on ``theta`` (the first-order approximation: no second derivatives).
    The straightforward ``torch.func`` version: the reference :func:`stacked_meta_gradient` is tested
    against (and ``benchmarks/bench_maml.py``'s "old" row).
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


class Workspace:
    """Reused output buffers for :func:`stacked_meta_gradient`, keyed by role and shape.

    A meta-step writes ~20 activation-sized tensors (``(100, 64, 256)`` floats, 6.5 MB each); freshly
    allocated, each costs its page faults every step (measured: an out-of-place ReLU backward of that
    size takes 3.2 ms, in place 0.3 ms), so meta-training keeps one workspace for all its steps.
    Without one (``None``) every call allocates, which is fine for occasional calls (validation).
    """

    def __init__(self) -> None:
        self.buffers: dict[tuple[str, tuple[int, ...]], torch.Tensor] = {}

    def get(self, key: str, shape: Sequence[int], like: torch.Tensor) -> torch.Tensor:
        k = (key, tuple(int(x) for x in shape))
        buf = self.buffers.get(k)
        if buf is None or buf.device != like.device or buf.dtype != like.dtype:
            buf = self.buffers[k] = torch.empty(k[1], dtype=like.dtype, device=like.device)
        return buf


def _buf(ws: Workspace | None, key: str, shape: Sequence[int], like: torch.Tensor) -> torch.Tensor:
    return torch.empty(tuple(shape), dtype=like.dtype, device=like.device) if ws is None else ws.get(key, shape, like)


class _Adapted:
    """One Linear layer's per-task weights after inner steps.

    Every inner step subtracts ``lr dz_j^T h_j`` (rank <= S per task) from the weight. A wide layer
    keeps the shared ``w`` and those factors: ``h W'^T = h w^T - lr sum_j (h h_j^T) dz_j`` and
    ``dz W' = dz w - lr sum_j (dz dz_j^T) h_j``, so the big products stay single matmuls over all
    tasks' rows, the per-task ones have inner size S (efficient ``bmm``s), and no per-task
    ``(B, 256, 256)`` weight is written (that write alone, 26 MB, cost more than the matmuls it
    replaces). A layer whose per-task weight is small against those corrections is materialised per
    task instead, ``(B, out, in)`` with one ``baddbmm`` (:meth:`per_task_is_cheaper`): the head
    (3-6 outputs) and the first layer (11-17 inputs), where ``(h h_j^T) dz_j`` costs ~3x the
    multiply-adds of ``h (h_j^T dz_j)``.
    """

    def __init__(self, w: torch.Tensor, b: torch.Tensor, lr: float, index: int, ws: Workspace | None):
        self.w, self.b, self.lr, self.index, self.ws = w, b, lr, index, ws  # b: (out,) then (B, out)
        self.factors: list[tuple[torch.Tensor, torch.Tensor]] = []  # (h_j (B, S, in), dz_j (B, S, out))

    def per_task_is_cheaper(self, samples: int) -> bool:
        """Whether per-task weights cost fewer multiply-adds than low-rank factors of ``samples`` rows.

        Per task and per inner step, with as many rows ``N = S`` pushed through the adapted layer as were
        in the support: the factors cost ``S N (in + out)`` per pass, a per-task weight ``S in out`` to
        build and ``N in out`` per pass. The first layer makes one pass (forward; no gradient flows to
        the observations), the others two (forward and backward).
        """
        out, inp = self.w.shape[-2], self.w.shape[-1]
        passes = 1 if self.index == 0 else 2
        return inp * out * (1 + passes) < passes * samples * (inp + out)

    def step(self, h: torch.Tensor, dz: torch.Tensor) -> None:
        """Apply one inner SGD step with per-task gradient ``dz^T h`` (weight) and ``sum dz`` (bias)."""
        self.b = self.b - self.lr * dz.sum(1)
        if self.w.dim() == 3 or (not self.factors and self.per_task_is_cheaper(h.shape[1])):
            if self.w.shape[-1] < self.w.shape[-2]:  # few inputs: build W'^T (B, in, out), the wide side as columns
                wt = torch.baddbmm(self.w.transpose(-2, -1), h.transpose(1, 2), dz, alpha=-self.lr)
                self.w = wt.transpose(1, 2)  # (B, out, in) view; forward multiplies by the contiguous W'^T
            else:
                self.w = torch.baddbmm(self.w, dz.transpose(1, 2), h, alpha=-self.lr)
        else:
            self.factors.append((h, dz))

    def forward(self, h: torch.Tensor, phase: str) -> torch.Tensor:
        """``h W'^T + b'`` for ``h (B, N, in)``."""
        b, n = h.shape[0], h.shape[1]
        z = _buf(self.ws, f"z{self.index}{phase}", (b, n, self.w.shape[-2]), h)
        if self.b.dim() == 2:  # per-task biases (after an inner step)
            bias = self.b.unsqueeze(1)
            if self.w.dim() == 3:
                torch.baddbmm(bias, h, self.w.transpose(1, 2), out=z)
            else:
                torch.mm(h.view(b * n, -1), self.w.t(), out=z.view(b * n, -1))
                z.add_(bias)
        else:  # shared: the bias rides in the one matmul over all rows
            torch.addmm(self.b, h.view(b * n, -1), self.w.t(), out=z.view(b * n, -1))
        for j, (hj, dzj) in enumerate(self.factors):
            a = torch.bmm(h, hj.transpose(1, 2), out=_buf(self.ws, f"a{self.index}{phase}{j}", (b, n, hj.shape[1]), h))
            z.baddbmm_(a, dzj, alpha=-self.lr)
        return z

    def backward(self, dz: torch.Tensor, phase: str) -> torch.Tensor:
        """``dz W'`` for ``dz (B, N, out)``: the gradient at the layer's input."""
        b, n = dz.shape[0], dz.shape[1]
        dh = _buf(self.ws, f"dh{self.index}{phase}", (b, n, self.w.shape[-1]), dz)
        if self.w.dim() == 3:
            torch.bmm(dz, self.w, out=dh)
        else:
            torch.mm(dz.view(b * n, -1), self.w, out=dh.view(b * n, -1))
        for j, (hj, dzj) in enumerate(self.factors):
            a = torch.bmm(dz, dzj.transpose(1, 2), out=_buf(self.ws, f"c{self.index}{phase}{j}", (b, n, hj.shape[1]), dz))
            dh.baddbmm_(a, hj, alpha=-self.lr)
        return dh


def _task_gradients(layers: list[_Adapted], x: torch.Tensor, y: torch.Tensor, phase: str,
                    ws: Workspace | None) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
    """Forward and per-task backward of each task's MSE through ``layers``.

    Autograd's gradient of ``mean((tanh(head(body(x))) - y) ** 2)`` with autograd's own kernels:
    ``2 (pred - y) / (N a)``, tanh's ``1 - pred^2``, per layer ``dh = dz W`` masked where the ReLU
    output is 0. Returns per layer the ``dz`` ``(B, N, out)`` and the input it multiplies
    (``dW = dz^T h``, ``db = sum dz``), and each task's loss ``(B,)``.
    """
    inputs = [x]
    h = x
    for i, layer in enumerate(layers):
        z = layer.forward(h, phase)
        h = z.relu_() if i + 1 < len(layers) else z.tanh_()
        inputs.append(h)
    pred = inputs.pop()
    diff = torch.sub(pred, y, out=_buf(ws, f"diff{phase}", pred.shape, pred))
    losses = (diff * diff).mean(dim=(1, 2))
    dz = torch.ops.aten.tanh_backward.grad_input(diff.mul_(2.0 / (y.shape[1] * y.shape[2])), pred, grad_input=diff)
    dzs = [dz]
    for i in range(len(layers) - 1, 0, -1):
        dh = layers[i].backward(dz, phase)
        dz = torch.ops.aten.threshold_backward.grad_input(dh, inputs[i], 0, grad_input=dh)  # ReLU's backward kernel
        dzs.append(dz)
    return dzs[::-1], inputs, losses


def _outer_sum(dz: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """``dz^T h`` for ``dz (R, out)``, ``h (R, in)``, computed with the narrower side as the result's rows
    (a (256, R) x (R, 11) product is ~5x slower than (11, R) x (R, 256) on MKL)."""
    if h.shape[1] < dz.shape[1]:
        return torch.mm(h.t(), dz).t().contiguous()
    return torch.mm(dz.t(), h)


@torch.no_grad()
def stacked_meta_gradient(weights: list[torch.Tensor], biases: list[torch.Tensor], tasks: TaskBatch, inner_lr: float,
                          inner_steps: int = 1, workspace: Workspace | None = None,
                          ) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
    """:func:`first_order_meta_gradient` for a PolicyNetwork's layers, with hand-written batched matmuls.

    ``weights``/``biases`` are the Linear layers' tensors (:meth:`PolicyNetwork.linear_layers` order).
    Each inner step keeps the per-task adapted weights as low-rank corrections of the shared ones
    (:class:`_Adapted`; the head and first layer per task), so every large product is one matmul over all tasks' rows; the meta-gradient,
    a mean over tasks, is one matmul over all query rows per layer (``h^T dz / B``), never per task.
    Returns the meta-gradients of the weights and biases (fresh tensors) and each task's
    post-adaptation query loss ``(B,)``. ``workspace`` (:class:`Workspace`) reuses the activation buffers.
    """
    xs, ys, xq, yq = tasks
    layers = [_Adapted(w, b, inner_lr, i, workspace) for i, (w, b) in enumerate(zip(weights, biases, strict=True))]
    for step in range(inner_steps):
        dzs, inputs, _ = _task_gradients(layers, xs, ys, f"s{step}", workspace)
        for layer, dz, h in zip(layers, dzs, inputs, strict=True):
            layer.step(h, dz)
    dzs, inputs, losses = _task_gradients(layers, xq, yq, "q", workspace)
    scale = 1.0 / xq.shape[0]
    gw = [_outer_sum(dz.reshape(-1, dz.shape[-1]), h.reshape(-1, h.shape[-1])).mul_(scale)
          for dz, h in zip(dzs, inputs, strict=True)]
    gb = [dz.sum(dim=(0, 1)).mul_(scale) for dz in dzs]
    return gw, gb, losses


def meta_step(net: PolicyNetwork, optimizer: torch.optim.Optimizer, tasks: TaskBatch, inner_lr: float,
              inner_steps: int = 1, workspace: Workspace | None = None) -> float:
    """One outer step: set ``.grad`` to the first-order meta-gradient (:func:`stacked_meta_gradient`)
    and step ``optimizer``.

    Returns the meta-batch's mean post-adaptation query loss (before this step).
    """
    layers = net.linear_layers()
    gw, gb, losses = stacked_meta_gradient([m.weight.detach() for m in layers], [m.bias.detach() for m in layers],
                                           tasks, inner_lr, inner_steps, workspace)
    for m, w, b in zip(layers, gw, gb, strict=True):
        m.weight.grad, m.bias.grad = w, b
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    return float(losses.mean())


# ------------------------------------------------------------------------------------------ stopping


@dataclass
class Plateau:
    """Early stopping on a validation loss: stop after ``patience`` evaluations without a new best.

    A loss counts as a new best when it is below ``best * (1 - min_delta)`` (a relative margin, so the
    rule reads the same for losses of any scale and noise-level wiggles do not reset the count).
    """

    patience: int
    min_delta: float = 0.0
    best: float = math.inf
    best_step: int = -1
    waited: int = 0

    def update(self, step: int, loss: float) -> bool:
        """Record the validation ``loss`` at ``step``; True if it is a new best (keep these parameters)."""
        if loss < self.best * (1.0 - self.min_delta) or (self.best_step < 0 and math.isfinite(loss)):
            self.best, self.best_step, self.waited = loss, step, 0
            return True
        self.waited += 1
        return False

    @property
    def stop(self) -> bool:
        """Whether the last ``patience`` evaluations brought no new best."""
        return self.waited >= self.patience


# ------------------------------------------------------------------------------------------ validation


@dataclass(frozen=True)
class ValidationTask:
    """One fixed meta-validation task: its shots, support rows and sampled query steps (sampler rows)."""

    shots: int
    support_rows: np.ndarray
    query: tuple[torch.Tensor, torch.Tensor]


class Validation:
    """Fixed meta-validation tasks on the held-out trajectories and the loss they give a network.

    ``tasks`` tasks per variant and per K in ``shots`` (K capped so one query trajectory remains),
    drawn once. ``protocol="inner"`` (the cheap proxy, default) scores the meta-training objective
    itself: the query loss after ``inner_steps`` SGD steps on ``samples`` steps of the support;
    ``protocol="adapt"`` scores the evaluation-time protocol: the shared 20-epoch Adam fit on the whole
    K support trajectories (:func:`fsbench.batched.fit_batch`), then the query loss.
    """

    def __init__(self, sampler: TaskSampler, shots: Sequence[int], tasks: int, samples: int, seed: int):
        self.sampler, self.samples = sampler, samples
        gen = np.random.default_rng(seed)
        variants = np.repeat(np.arange(len(sampler.counts)), len(shots) * tasks)
        wanted = np.tile(np.repeat(np.asarray(shots, np.int64), tasks), len(sampler.counts))
        k = np.minimum(wanted, sampler.counts[variants] - 1)
        self.draw = sampler.draw(len(variants), gen, variants, k)
        self.batch = sampler.tensors(self.draw, gen, samples, samples)
        self.shots = [int(s) for s in shots]
        self.task_shots = wanted  # the K each task stands for (its real K may be capped on small variants)

    def loss(self, net: PolicyNetwork, protocol: str, inner_lr: float, inner_steps: int,
             adapt_config: object | None = None) -> np.ndarray:
        """Mean post-adaptation query loss per K of :attr:`shots` (float64 array)."""
        if protocol == "inner":
            layers = net.linear_layers()
            _, _, per_task = stacked_meta_gradient([m.weight.detach() for m in layers],
                                                   [m.bias.detach() for m in layers], self.batch, inner_lr, inner_steps)
            per_task_np = per_task.double().cpu().numpy()
        elif protocol == "adapt":
            per_task_np = self._adapted(net, adapt_config)
        else:
            raise ValueError(f"meta_val_protocol must be 'inner' or 'adapt', got {protocol!r}")
        return np.array([per_task_np[self.task_shots == k].mean() for k in self.shots])

    def _adapted(self, net: PolicyNetwork, config: object) -> np.ndarray:
        s = self.sampler
        obs, actions = [], []
        for b, k in enumerate(self.draw.shots):
            rows = torch.as_tensor(self.draw.order[b, :k], device=s.obs.device)
            obs.append(s.obs[rows].reshape(-1, s.obs.shape[-1]))
            actions.append(s.actions[rows].reshape(-1, s.actions.shape[-1]))
        nets = [copy.deepcopy(net) for _ in obs]
        fit_batch(nets, obs, actions, config, [derive_seed("maml", "val", b) for b in range(len(nets))])  # type: ignore[arg-type]
        xq, yq = self.batch[2], self.batch[3]
        preds = predict_stacked(nets, [x.cpu().numpy() for x in xq])
        return np.array([np.mean((p.astype(np.float64) - y.double().cpu().numpy()) ** 2) for p, y in zip(preds, yq, strict=True)])


@dataclass
class MetaCurve:
    """The meta-training curve kept with the pretrained state.

    ``train_losses[i]``: meta-batch ``i``'s mean post-adaptation query loss (before step ``i``);
    ``val_steps[j]``: the meta-steps taken before validation ``j`` (0: the initialisation);
    ``val_losses[j, s]``: validation ``j``'s mean loss on the K = ``val_shots[s]`` tasks;
    ``best_step``: the meta-steps of the kept parameters; ``steps``: the meta-steps run.
    """

    train_losses: list[float] = field(default_factory=list)
    val_steps: list[int] = field(default_factory=list)
    val_losses: list[list[float]] = field(default_factory=list)
    val_shots: list[int] = field(default_factory=list)
    best_step: int = 0
    steps: int = 0

    def to_tensors(self) -> dict[str, torch.Tensor]:
        return {"meta_losses": torch.tensor(self.train_losses, dtype=torch.float64),
                "meta_val_steps": torch.tensor(self.val_steps, dtype=torch.int64),
                "meta_val_losses": torch.tensor(self.val_losses, dtype=torch.float64).reshape(len(self.val_steps),
                                                                                               len(self.val_shots)),
                "meta_val_shots": torch.tensor(self.val_shots, dtype=torch.int64),
                "meta_steps": torch.tensor([self.best_step, self.steps], dtype=torch.int64)}

    @classmethod
    def from_tensors(cls, state: dict[str, torch.Tensor]) -> MetaCurve:
        best, steps = (int(x) for x in state["meta_steps"].tolist())
        return cls(state["meta_losses"].cpu().tolist(), [int(x) for x in state["meta_val_steps"].tolist()],
                   state["meta_val_losses"].cpu().tolist(), [int(x) for x in state["meta_val_shots"].tolist()], best, steps)


# ------------------------------------------------------------------------------------------ method


class MAML(PolicyMethod):
    """First-order MAML meta-trained on the training-fold variants, adapted like Fine-Tuning."""

    @dataclass(frozen=True)
    class Config(AdaptationConfig):
        """Meta-training hyperparameters (paper, App. "Meta-Learning") plus the shared adaptation protocol.

        The paper gives the meta-batch (100 tasks), the inner lr (0.01), one inner step and the Adam
        meta-lr (0.001); everything else was chosen with the validation sweep in the README
        ("Meta-Learning: stopping rule and sweep"), on Hopper's training folds, by the held-out
        meta-validation loss, never on evaluation queries.
        """

        meta_iterations: int = ranged(20000, ge=0)
        """The most outer (meta-optimiser) steps; the plateau rule stops earlier when the validation
        loss stops improving. The paper gives none. The old fixed 300 were far from converged (issue
        #12: 1-shot Hopper query loss 0.057 -> 0.047 at 3000), and so were protocol 1's cap of 2000
        (all 33 runs of its grid still fell 9-20 % over the last 500 steps, fsbench-methods 0.1.0) and
        protocol 2's first cap of 8000 (32 of 33 ran to it, most still falling). 20000 is a cap the
        plateau rule beats: in the reference grid's rerun (2026-12-25, README "Meta-Learning's
        convergence") all 33 pretrainings stopped on the plateau, at 7500-18,100 steps, and the
        committed curves (``leaderboards/mini/maml_curves.md``) show where each stopped. A meta-step
        costs 83-225 ms on one core (``benchmarks/bench_maml.py``, by machine), so a pretraining that
        ran to the cap would take 28-75 CPU-minutes; Meta-Learning is the largest part of the grid.
        ``meta_iterations=8000`` is protocol 2's first grid's cap, 2000 protocol 1's. The default
        changed from 8000 without a version bump: the value is part of the config hash, so a cell
        run with either cap names it."""
        meta_batch_size: int = ranged(100, ge=1)
        """Tasks per meta-batch (paper: 100)."""
        inner_lr: float = ranged(0.01, gt=0)
        """Inner SGD learning rate (paper: 0.01)."""
        inner_steps: int = ranged(1, ge=0)
        """Inner SGD steps per task (paper: 1-step MAML, as for regression in Finn et al. 2017)."""
        meta_lr: float = ranged(1e-3, gt=0)
        """Adam meta-optimiser learning rate (paper: 0.001; the README's sweep compares 3e-3); no weight
        decay (the paper names none)."""
        meta_shots: tuple[int, ...] = ranged((1, 10), ge=1)
        """Support trajectories of a meta-training task, drawn uniformly per task from these values; the
        rest of the variant's meta-training trajectories are its query (the paper gives none). (1, 10)
        covers the low- and mid-shot settings evaluation draws (K = 1 and 10 are where Meta-Learning is
        compared with Fine-Tuning); supports are whole trajectories, as at evaluation, subsampled for
        the inner step (``support_samples``). A single int is accepted."""
        support_samples: int = ranged(64, ge=1)
        """Steps drawn from a task's K support trajectories for its inner step (the paper gives none; its
        trajectories are 1000 steps: a 10-shot inner step on all 10,000 steps of 100 tasks would cost
        ~80x the meta-step). 64 random steps give an unbiased estimate of the whole-support gradient
        at a sixteenth of the cost of one whole trajectory; the README's sweep compares 256."""
        query_samples: int = ranged(64, ge=1)
        """Steps drawn from a task's query trajectories for its outer loss (the paper gives none):
        100 tasks x 64 = 6400 query samples per meta-gradient."""
        init: str = ranged("glorot", choices=("glorot", "base"))
        """Meta-parameter initialisation: ``glorot`` (default; drawn from the pretrain seed) or ``base``
        (the suite's base SAC actor). The paper does not say; Glorot keeps Meta-Learning a baseline
        that learns only from the task distribution, separate from online pretraining, which is how
        the paper contrasts the two (Sec. "Offline Fine-Tuning")."""
        meta_val_trajectories: int = ranged(12, ge=0)
        """Trajectories of each training variant held out as meta-validation (never in a meta-training
        task). 12 of the mini suite's 100 leave 88 for meta-training and let a 10-shot validation task
        keep 2 query trajectories. Capped so meta-training keeps ``max(meta_shots) + 1``; a variant left
        with fewer than 2 gets none, and with no validation data at all (or 0 here) meta-training runs
        ``meta_iterations`` steps (the small test contexts)."""
        meta_val_shots: tuple[int, ...] = ranged((1, 10), ge=1)
        """K of the validation tasks, each scored separately and averaged with equal weight (the stopping
        criterion): the low- and mid-shot settings, as ``meta_shots``."""
        meta_val_tasks: int = ranged(8, ge=1)
        """Validation tasks per variant and K (fixed once per pretraining): 2-3 variants x 2 K x 8 = 32-48
        tasks, enough that the criterion's task-sampling noise is below the improvements it has to see."""
        meta_val_samples: int = ranged(256, ge=1)
        """Support and query steps sampled per validation task (fixed once): 48 tasks x (256 + 256) cost
        about two meta-steps per validation (1000 cost ~2.7 s, a quarter of an evaluation interval)."""
        meta_val_protocol: str = ranged("inner", choices=("inner", "adapt"))
        """How a validation task is scored: ``inner`` (default), the documented cheap proxy, the
        post-inner-step query loss on held-out trajectories (MAML's own objective; ~0.3 s per
        validation); ``adapt``, the evaluation protocol (the 20-epoch Adam fit on the whole K support
        trajectories, then the query loss): measured 42 CPU-s per validation of the 48 default tasks on
        mini Hopper, 4x a whole evaluation interval, so it is the sweep's final check, not the stopping
        rule's."""
        meta_eval_interval: int = ranged(100, ge=1)
        """Meta-steps between validations: short against the curve's time scale (hundreds of steps),
        long enough that validation costs a few % of meta-training."""
        meta_patience: int = ranged(6, ge=1)
        """Validations without a new best (by ``meta_min_delta``) before meta-training stops: 6 x 100 steps,
        so a plateau is judged over 600 steps."""
        meta_min_delta: float = ranged(0.005, ge=0, lt=1)
        """Relative improvement that counts as a new best (0.5 %): below that the curve is flat, and the
        patience counter is not reset by noise."""

        def __post_init__(self) -> None:
            for name in ("meta_shots", "meta_val_shots"):
                value = getattr(self, name)
                if isinstance(value, int) and not isinstance(value, bool):
                    object.__setattr__(self, name, (value,))
                elif isinstance(value, list):
                    object.__setattr__(self, name, tuple(value))
            super().__post_init__()

    uses_folds = True

    def __init__(self, config: object = None) -> None:
        super().__init__(config)
        self.meta_curve = MetaCurve()

    @property
    def meta_losses(self) -> list[float]:
        """Each meta-batch's mean post-adaptation query loss (the curve's training part)."""
        return self.meta_curve.train_losses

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
        tasks = ctx.training_tasks()
        train_rows, val_rows = split_validation(tasks, cfg.meta_val_trajectories, max(cfg.meta_shots),
                                                rng("maml", "validation split", ctx.seed))
        sampler = TaskSampler(tasks, cfg.meta_shots, cfg.support_samples, cfg.query_samples, ctx.device, train_rows)
        keep = [i for i, r in enumerate(val_rows) if len(r)]
        validation = None
        if keep:
            val_sampler = TaskSampler([tasks[i] for i in keep], 1, cfg.meta_val_samples, cfg.meta_val_samples,
                                      ctx.device, [val_rows[i] for i in keep])
            validation = Validation(val_sampler, cfg.meta_val_shots, cfg.meta_val_tasks, cfg.meta_val_samples,
                                    derive_seed("maml", "validation tasks", ctx.seed))
        self.samplers = (sampler, validation)  # what meta-training drew from (for inspection; not state)
        self.net, self.meta_curve = meta_train(net, sampler, validation, cfg, rng("maml", "tasks", ctx.seed),
                                               ctx.report_progress, ctx)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {**super().state_dict(), **self.meta_curve.to_tensors()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        super().load_state_dict(state)
        self.meta_curve = MetaCurve.from_tensors(state)  # float64: the Python floats exactly


def meta_train(net: PolicyNetwork, sampler: TaskSampler, validation: Validation | None, cfg: MAML.Config,
               generator: np.random.Generator,
               progress: Callable[[int, int, str], None] | None = None,
               checkpoints: PretrainContext | None = None) -> tuple[PolicyNetwork, MetaCurve]:
    """First-order MAML on ``net`` until the validation loss plateaus (or ``cfg.meta_iterations`` steps).

    Validates at step 0 and every ``cfg.meta_eval_interval`` steps (and after the last); returns the
    network with the best validated parameters and the curve. Without ``validation`` it runs all
    ``cfg.meta_iterations`` steps and keeps the last parameters. ``progress(step, cap, note)`` is called
    after each validation (:meth:`fsbench.method.PretrainContext.report_progress`). With ``checkpoints``
    (the pretraining's context) it saves its whole state every ``cfg.meta_eval_interval`` steps and, if
    a checkpoint is there when it starts, resumes from it: parameters, Adam's moments and step counts,
    the best parameters, the plateau rule's state, the curve so far and the task generator's state, so
    an interrupted and resumed meta-training ends with the same bits as one that ran through.
    """
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.meta_lr)
    curve = MetaCurve(val_shots=list(validation.shots) if validation else [])
    plateau = Plateau(cfg.meta_patience, cfg.meta_min_delta)
    best: dict[str, torch.Tensor] | None = None
    workspace = Workspace()

    def save(step: int) -> None:
        tensors = {f"net.{k}": v for k, v in net.state_dict().items()}
        tensors.update({f"best.{k}": v for k, v in (best or {}).items()})
        for i, moments in optimizer.state_dict()["state"].items():
            tensors.update({f"adam.{i}.{k}": v.reshape(1) if k == "step" else v for k, v in moments.items()})
        checkpoints.save_checkpoint(tensors, {  # type: ignore[union-attr]
            "step": step, "generator": generator.bit_generator.state, "has_best": best is not None,
            "plateau": [plateau.best, plateau.best_step, plateau.waited], "train_losses": curve.train_losses,
            "val_steps": curve.val_steps, "val_losses": curve.val_losses})

    def resume() -> int | None:
        found = checkpoints.load_checkpoint() if checkpoints is not None else None
        if found is None:
            return None
        start = (copy.deepcopy(net.state_dict()), copy.deepcopy(optimizer.state_dict()), generator.bit_generator.state)
        try:
            return restore(*found)
        except (KeyError, ValueError, TypeError, RuntimeError, IndexError) as exc:  # intact, but not this run's
            print(f"warning: MAML checkpoint does not fit this pretraining ({type(exc).__name__}: {exc}); "
                  "starting over", file=sys.stderr)
            net.load_state_dict(start[0])
            optimizer.load_state_dict(start[1])
            generator.bit_generator.state = start[2]
            reset()
            return None

    def reset() -> None:
        nonlocal best, curve, plateau
        best, curve = None, MetaCurve(val_shots=list(validation.shots) if validation else [])
        plateau = Plateau(cfg.meta_patience, cfg.meta_min_delta)

    def restore(tensors: dict[str, torch.Tensor], meta: dict) -> int:
        nonlocal best
        net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
        if meta["has_best"]:
            best = {k[5:]: v for k, v in tensors.items() if k.startswith("best.")}
        state = optimizer.state_dict()
        moments: dict[int, dict[str, torch.Tensor]] = {}
        for k, v in tensors.items():
            if k.startswith("adam."):
                _, i, name = k.split(".", 2)
                moments.setdefault(int(i), {})[name] = v.reshape(()) if name == "step" else v
        optimizer.load_state_dict({**state, "state": moments})
        generator.bit_generator.state = meta["generator"]
        plateau.best, plateau.best_step, plateau.waited = float(meta["plateau"][0]), *map(int, meta["plateau"][1:])
        curve.train_losses = [float(x) for x in meta["train_losses"]]
        curve.val_steps = [int(x) for x in meta["val_steps"]]
        curve.val_losses = [[float(x) for x in row] for row in meta["val_losses"]]
        return int(meta["step"])

    def validate(step: int) -> None:
        nonlocal best
        assert validation is not None
        per_k = validation.loss(net, cfg.meta_val_protocol, cfg.inner_lr, cfg.inner_steps, cfg.adaptation())
        curve.val_steps.append(step)
        curve.val_losses.append([float(x) for x in per_k])
        if plateau.update(step, float(per_k.mean())):
            best = {k: v.detach().clone() for k, v in net.state_dict().items()}
        if progress is not None:
            progress(step, cfg.meta_iterations, f"val {float(per_k.mean()):.4f} (best {plateau.best:.4f} @ {plateau.best_step})")

    net.train()
    resumed = resume()
    step = resumed or 0
    if resumed is not None and progress is not None:
        progress(step, cfg.meta_iterations, f"resumed from its checkpoint at step {step}")
    if validation is not None and resumed is None:
        validate(0)
    while step < cfg.meta_iterations and not (validation is not None and plateau.stop):
        curve.train_losses.append(meta_step(net, optimizer, sampler.sample(cfg.meta_batch_size, generator),
                                            cfg.inner_lr, cfg.inner_steps, workspace))
        step += 1
        if validation is not None and (step % cfg.meta_eval_interval == 0 or step == cfg.meta_iterations):
            validate(step)
        if checkpoints is not None and step % cfg.meta_eval_interval == 0 and step < cfg.meta_iterations:
            save(step)
    curve.steps = step
    curve.best_step = step
    if validation is not None and best is not None:
        net.load_state_dict(best)
        curve.best_step = plateau.best_step
    net.eval()
    return net, curve
