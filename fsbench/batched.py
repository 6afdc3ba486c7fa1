"""Batched adaptation: many tasks' :class:`~fsbench.policy.PolicyNetwork` copies trained at once (public API).

A grid adapts thousands of small networks with the same shapes and schedule. One task at a time, each
Adam step pays more in Python and small-kernel overhead than in arithmetic; stacked, ``B`` networks
share every kernel launch. :func:`fit_batch` is :func:`fsbench.training.fit` for ``B`` networks: the
same schedule, the same per-task minibatch order, results equal to float rounding. :func:`adapt_many`
and :func:`predict_many` are what a caller (the runner) uses: they take the batched path when a method
class opts in (:class:`fsbench.method.BatchAdaptable`) and the one-task path otherwise.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from fsbench import adam_kernel
from fsbench.method import Support
from fsbench.policy import PolicyNetwork
from fsbench.seeding import derive_seed
from fsbench.training import BCConfig, FitResult, lr_schedule, optimizer, step_schedule

ADAM_CHUNK = 1 << 16
"""Elements per leaf tensor of :meth:`StackedPolicy.parameters` (the engine before :class:`FlatAdam` ran
torch's Adam over such slices; ``benchmarks/bench_minibatch.py`` still times it). :func:`fit_batch` runs
the default Adam as :class:`FlatAdam` and torch's fused Adam over :meth:`StackedPolicy.task_parameters`."""

PREDICT_ROWS = 1 << 20
"""Rows (tasks x observations) per stacked forward in :func:`predict_stacked` (bounds its memory:
two hidden activations of 256 floats per row, ~2 GiB at this size)."""


@dataclass(frozen=True)
class _Tensor:
    """Where one stacked parameter lives: layer index, ``weight`` or ``bias``, and whether it is trained."""

    layer: int
    kind: str
    trained: bool


def _leaf(view: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """``view`` as a leaf tensor sharing its storage, with ``grad`` (a view too) as its ``.grad``."""
    leaf = view.detach().requires_grad_()
    leaf.grad = grad
    return leaf


class StackedPolicy:
    """``B`` PolicyNetworks of one shape as stacked tensors: weights ``(B, out, in)``, biases ``(B, out)``.

    The trained tensors are views into one flat buffer ``flat`` (their gradients into ``flat_grad``),
    so one optimiser step over :meth:`parameters` updates all of them; frozen tensors are stacked
    copies. ``trained`` names the trained tensors as ``(layer, "weight" | "bias")`` (layers in
    :meth:`PolicyNetwork.linear_layers` order), the same for every network.
    """

    def __init__(self, nets: Sequence[PolicyNetwork], trained: set[tuple[int, str]]):
        first = nets[0]
        for net in nets:
            if not isinstance(net, PolicyNetwork):
                raise TypeError(f"batched adaptation trains fsbench.policy.PolicyNetwork only, got "
                                f"{type(net).__name__}: adapt it one task at a time with fsbench.training.fit")
            if (net.obs_dim, net.act_dim, net.hidden) != (first.obs_dim, first.act_dim, first.hidden):
                raise ValueError("batched adaptation needs networks of one shape; got "
                                 f"{(first.obs_dim, first.act_dim, first.hidden)} and {(net.obs_dim, net.act_dim, net.hidden)}")
        self.size = len(nets)
        layers = [net.linear_layers() for net in nets]
        p = layers[0][0].weight
        self.specs = [_Tensor(i, kind, (i, kind) in trained) for i in range(len(layers[0])) for kind in ("weight", "bias")]
        numel = sum(self.size * getattr(layers[0][s.layer], s.kind).numel() for s in self.specs if s.trained)
        self.flat = data = torch.zeros(numel, dtype=p.dtype, device=p.device)
        self.flat_grad = grad = torch.zeros_like(data)
        self.tensors: dict[tuple[int, str], torch.Tensor] = {}
        self.grads: dict[tuple[int, str], torch.Tensor] = {}
        offset = 0
        with torch.no_grad():
            for s in self.specs:
                stacked = torch.stack([getattr(ls[s.layer], s.kind).detach() for ls in layers])
                if s.trained:
                    n = stacked.numel()
                    view = data[offset:offset + n].view(stacked.shape)
                    view.copy_(stacked)
                    self.grads[(s.layer, s.kind)] = grad[offset:offset + n].view(stacked.shape)
                    offset += n
                    stacked = view
                self.tensors[(s.layer, s.kind)] = stacked
        self.depth = len(layers[0])
        # Per-layer views used every step, made once (the flat buffer never moves).
        self.weights_t = [self.weight(i).transpose(1, 2) for i in range(self.depth)]  # (B, in, out)
        self.biases_row = [self.bias(i).unsqueeze(1) for i in range(self.depth)]  # (B, 1, out)
        self.weight_grads = [self.grads.get((i, "weight")) for i in range(self.depth)]
        self.bias_grads = [self.grads.get((i, "bias")) for i in range(self.depth)]
        trained_layers = [s.layer for s in self.specs if s.trained]
        self.first_trained = min(trained_layers) if trained_layers else self.depth

    def parameters(self, chunk: int = ADAM_CHUNK) -> list[torch.Tensor]:
        """The flat buffer as leaf tensors of ``chunk`` elements (views: an optimiser stepping them
        updates the stacked weights), each with its slice of ``flat_grad`` as ``.grad``."""
        return [_leaf(self.flat[start:start + chunk], self.flat_grad[start:start + chunk])
                for start in range(0, self.flat.numel(), chunk)]

    def task_parameters(self) -> list[torch.Tensor]:
        """Every task's trained tensors as leaf tensors of their own shape (views: an optimiser stepping
        them updates the stacked weights), each with its gradient's view as ``.grad``; task by task.

        For torch's fused Adam: its kernel rounds an element by its index within the tensor it is
        handed (vectorised body or scalar tail), never by the tensor's address, so handing it each
        task's tensors as the one-task path's ``fit`` does gives ``fit``'s bits, whatever the stack
        (``tests/test_batched_adaptation.py``); slices of the flat buffer would not."""
        keys = [(s.layer, s.kind) for s in self.specs if s.trained]
        return [_leaf(self.tensors[key][i], self.grads[key][i]) for i in range(self.size) for key in keys]

    def weight(self, layer: int) -> torch.Tensor:
        return self.tensors[(layer, "weight")]

    def bias(self, layer: int) -> torch.Tensor:
        return self.tensors[(layer, "bias")]

    @torch.no_grad()
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``tanh(head(body(x)))`` for every network: ``x (B, N, obs_dim)`` -> ``(B, N, act_dim)``."""
        h = x
        for i in range(self.depth):
            h = torch.baddbmm(self.bias(i).unsqueeze(1), h, self.weight(i).transpose(1, 2))
            h = h.relu_() if i + 1 < self.depth else h.tanh_()
        return h

    @torch.no_grad()
    def write_back(self, nets: Sequence[PolicyNetwork]) -> None:
        """Copy the (trained) stacked tensors back into ``nets``, in place."""
        for b, net in enumerate(nets):
            for s, layer in ((s, net.linear_layers()[s.layer]) for s in self.specs if s.trained):
                getattr(layer, s.kind).copy_(self.tensors[(s.layer, s.kind)][b])


class _Workspace:
    """Preallocated activations and gradients for one minibatch size (``B`` tasks x ``m`` samples)."""

    def __init__(self, stack: StackedPolicy, m: int, like: torch.Tensor):
        b, kw = stack.size, {"dtype": like.dtype, "device": like.device}
        shapes = [stack.weight(i).shape[1:] for i in range(stack.depth)]  # (out, in) per layer
        self.acts = [torch.empty(b, m, out, **kw) for out, _ in shapes]  # layer i's output (after ReLU / tanh)
        self.grads = [torch.empty(b, m, inp, **kw) for _, inp in shapes]  # gradient at layer i's input
        self.sq = torch.empty(b, **kw)


FLAT_ADAM_CHUNK = 1 << 19
"""Elements per slice that :class:`FlatAdam` runs torch's eight kernels over before moving to the next, when
it runs them (no one-pass kernel, :mod:`fsbench.adam_kernel`, which blocks by 2048 elements itself): its
six arrays of a slice (12 MiB) stay in the last-level cache between kernels. Measured 2026-12-22 (one
thread, the other core busy, 32 MiB L3): 2.0-2.9 ns per weight and step from 8 to 64 stacked Hopper
networks, against 2.0-3.8 for one pass over the whole buffer and 2.4-3.8 for 64k-element slices.
On a CPU whose last-level cache (8 MiB) is smaller than a slice's arrays, smaller slices did not help
either (2026-12-24, one thread, a whole minibatch-8 step of 4-16 Hopper networks with 32k-512k slices:
0.78-1.36 ms per network and step with no order by slice size, run-to-run noise larger than any trend):
per-kernel dispatch (~10 us here) eats what the cache saves, and ``sqrt`` and the divisions are bound
by arithmetic (~1 ns per element each on that core), not by memory."""


class FlatAdam(torch.optim.Optimizer):
    """torch's default (single-tensor) Adam with L2 weight decay, stepping one flat buffer in place.

    ``torch.optim.Adam`` without ``fused`` / ``foreach`` allocates three temporaries per tensor and
    step (the decayed gradient, ``sqrt(v)``, the denominator) and runs its Python loop once per
    tensor. At the small minibatches of protocol 2 (8 samples) Adam is most of a batched step and is
    bound by memory traffic, not arithmetic (``benchmarks/bench_adaptation.py``, README "One cell engine"), so
    this runs the same kernels in the same order -- ``add(grad, param, alpha=wd)``, ``lerp_``,
    ``mul_`` + ``addcmul_``, ``sqrt``, ``div_`` + ``add_(eps)``, ``addcdiv_`` with the same Python
    scalars (bias corrections from a float step count, as torch computes them) -- into two preallocated
    buffers, once over all tasks' parameters. Elementwise, so the bits are torch's Adam's on each task's
    tensors (``tests/test_batched_adaptation.py::test_flat_adam_is_torch_adam``). The lr is read from
    ``param_groups`` every step, so torch's lr schedulers drive it as they drive ``Adam``. The moments
    live in the object, not in ``state``, so ``state_dict`` does not checkpoint them (a fit is never resumed).

    Where it can, it runs all eight kernels' arithmetic as one pass of :mod:`fsbench.adam_kernel` (checked
    bit for bit against ``torch.optim.Adam`` when loaded; ``native=False`` keeps torch's kernels, ``native=None``
    uses the kernel when :func:`fsbench.adam_kernel.load` offers one and the buffers suit it).
    """

    def __init__(self, flat: torch.Tensor, grad: torch.Tensor, lr: float, weight_decay: float = 0.0,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8, chunk: int = FLAT_ADAM_CHUNK,
                 native: bool | None = None):
        leaf = flat.detach().requires_grad_()
        leaf.grad = grad
        super().__init__([leaf], {"lr": lr, "betas": betas, "eps": eps, "weight_decay": weight_decay})
        self.steps = 0
        self._moments = (torch.zeros_like(flat), torch.zeros_like(flat))
        self.kernel = adam_kernel.load() if native is not False and adam_kernel.usable(flat, grad) else None
        if native and self.kernel is None:
            raise RuntimeError(f"FlatAdam(native=True): no one-pass Adam kernel here ({adam_kernel.reason()})")
        self._flat, self._grad = flat, grad
        self._slices = []
        if self.kernel is None:
            state = [flat, grad, *self._moments, torch.empty_like(flat), torch.empty_like(flat)]
            self._slices = [tuple(t[start:start + chunk] for t in state) for start in range(0, flat.numel(), chunk)]

    @torch.no_grad()
    def step(self, closure: None = None) -> None:  # type: ignore[override]
        if closure is not None:
            raise ValueError("FlatAdam.step takes no closure")
        self.update()

    def update(self) -> None:
        """:meth:`step` without what wraps it: torch's optimizer profiling hook (a ``record_function``
        per call), the lr scheduler's call tracking and the ``no_grad`` switch, ~90-140 us per step on
        the slower 2-core machine, 23 % of one Hopper network's Adam step (``python
        benchmarks/bench_minibatch.py``). For a caller that is under ``no_grad`` already and registers no
        optimizer hooks (:func:`fit_batch`); the same arithmetic, so the same bits."""
        group = self.param_groups[0]
        lr, (beta1, beta2), eps, wd = group["lr"], group["betas"], group["eps"], group["weight_decay"]
        self.steps += 1
        if self.kernel is not None:
            self.kernel.step(self._flat, self._grad, *self._moments, lr=lr, betas=(beta1, beta2), eps=eps,
                             weight_decay=wd, step=self.steps)
            return
        step = float(self.steps)  # torch keeps a float32 step tensor and reads it back as a float
        bias_correction1 = 1 - beta1 ** step
        bias_correction2_sqrt = (1 - beta2 ** step) ** 0.5
        step_size = lr / bias_correction1
        for param, grad, exp_avg, exp_avg_sq, decayed, denom in self._slices:
            if wd != 0:
                grad = torch.add(grad, param, alpha=wd, out=decayed)
            exp_avg.lerp_(grad, 1 - beta1)
            exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            torch.sqrt(exp_avg_sq, out=denom).div_(bias_correction2_sqrt).add_(eps)
            param.addcdiv_(exp_avg, denom, value=-step_size)


def _trained_names(net: nn.Module, params: Iterable[nn.Parameter] | None) -> set[tuple[int, str]]:
    """``params`` (or, as in :func:`fsbench.training.fit`, every parameter with ``requires_grad``) as
    ``(layer, kind)`` names of ``net``'s linear layers."""
    chosen = list(params) if params is not None else [p for p in net.parameters() if p.requires_grad]
    ids = {id(p) for p in chosen}
    names = {(i, kind) for i, layer in enumerate(net.linear_layers())  # type: ignore[operator]
             for kind in ("weight", "bias") if id(getattr(layer, kind)) in ids}
    if len(names) != len(ids):
        raise ValueError("fit_batch: params must be parameters of the network's linear layers")
    return names


def fit_batch(nets: Sequence[PolicyNetwork], obs: Sequence[np.ndarray | torch.Tensor],
              actions: Sequence[np.ndarray | torch.Tensor], config: BCConfig, seeds: Sequence[int],
              params: Sequence[Iterable[nn.Parameter] | None] | None = None) -> list[FitResult]:
    """:func:`fsbench.training.fit` for ``len(nets)`` tasks at once; trains ``nets[i]`` on ``(obs[i],
    actions[i])`` in place and returns each task's :class:`FitResult`.

    Equal to ``fit(nets[i], obs[i], actions[i], config, seeds[i], params[i])`` for every ``i``: the same
    Adam and MultiStepLR schedule (:func:`fsbench.training.optimizer`, stepping one flat buffer of all
    tasks' parameters), per task the same minibatch sequence (the permutation from ``derive_seed("fit",
    seed)`` each epoch, the last partial batch included), and a hand-written backward that uses
    autograd's kernels. On the CPU the adapted parameters and losses are bitwise those of ``fit``
    (``tests/test_batched_adaptation.py``); a BLAS whose batched and single matmuls round differently
    (e.g. some GPU kernels) agrees to float rounding, which BC's many Adam steps then amplify. Tasks are grouped by
    sample count (every task of a group has the same step and epoch structure); ``params[i]`` must name
    the same tensors for every network (Head Fine-Tuning: the head only; backward then stops there).
    """
    if not (len(nets) == len(obs) == len(actions) == len(seeds)):
        raise ValueError(f"fit_batch: {len(nets)} nets, {len(obs)} obs, {len(actions)} actions, {len(seeds)} seeds")
    if params is not None and len(params) != len(nets):
        raise ValueError(f"fit_batch: {len(params)} params for {len(nets)} nets")
    if not nets:
        return []
    names = [_trained_names(net, None if params is None else params[i]) for i, net in enumerate(nets)]
    if any(n != names[0] for n in names):
        raise ValueError("fit_batch: every network must train the same parameters")
    device = next(nets[0].parameters()).device
    xs = [torch.as_tensor(o, dtype=torch.float32, device=device) for o in obs]
    ys = [torch.as_tensor(a, dtype=torch.float32, device=device) for a in actions]
    for x, y in zip(xs, ys, strict=True):
        if x.ndim != 2 or y.ndim != 2 or len(x) != len(y):
            raise ValueError(f"fit_batch expects obs (N, d) and actions (N, a); got {tuple(x.shape)} and {tuple(y.shape)}")
    groups: dict[int, list[int]] = {}
    for i, x in enumerate(xs):
        groups.setdefault(len(x), []).append(i)
    results: list[FitResult | None] = [None] * len(nets)
    for idx in groups.values():
        group = [nets[i] for i in idx]
        for i, r in zip(idx, _fit_group(group, [xs[i] for i in idx], [ys[i] for i in idx], config,
                                        [int(seeds[i]) for i in idx], names[0]), strict=True):
            results[i] = r
    return results  # type: ignore[return-value]


def _fit_group(nets: list[PolicyNetwork], xs: list[torch.Tensor], ys: list[torch.Tensor], config: BCConfig,
               seeds: list[int], trained: set[tuple[int, str]]) -> list[FitResult]:
    """:func:`fit_batch` for tasks with the same number of samples ``n``."""
    b, n = len(nets), len(xs[0])
    stack = StackedPolicy(nets, trained)
    x_all, y_all = torch.cat(xs), torch.cat(ys)  # (B * n, d): task i owns rows [i * n, (i + 1) * n)
    device = x_all.device
    opt: torch.optim.Optimizer
    if config.fused_adam:  # torch's fused kernel over each task's tensors, as fit hands them to it
        opt, sched = optimizer(stack.task_parameters(), config)
    else:  # fit's Adam (torch's default) as one in-place step over the flat buffer, fit's schedule
        opt = FlatAdam(stack.flat, stack.flat_grad, lr=config.lr, weight_decay=config.weight_decay)
        sched = lr_schedule(opt, config)
    update = opt.update if isinstance(opt, FlatAdam) else opt.step
    gens = [torch.Generator(device="cpu").manual_seed(derive_seed("fit", s)) for s in seeds]
    offsets = (torch.arange(b, device=device) * n).unsqueeze(1)
    bs = config.batch_size
    spaces: dict[int, _Workspace] = {}
    # Each epoch's permuted data, gathered once; a minibatch is then a strided view, no copy per step.
    x_perm = torch.empty(b, n, x_all.shape[1], dtype=x_all.dtype, device=device)
    y_perm = torch.empty(b, n, y_all.shape[1], dtype=y_all.dtype, device=device)
    used = config.samples_per_epoch(n)
    batches = [(x_perm[:, s:min(s + bs, used)], y_perm[:, s:min(s + bs, used)], min(bs, used - s))
               for s in range(0, used, bs)]
    losses = torch.zeros(config.epochs, b, dtype=torch.float64, device=device)
    lrs: list[float] = []
    steps = 0
    with torch.no_grad():  # FlatAdam.update runs outside step's no_grad; write_back copies in place
        for epoch in range(config.epochs):
            lrs.append(opt.param_groups[0]["lr"])
            if n:
                order = torch.stack([torch.randperm(n, generator=g) for g in gens]).to(device) + offsets
                torch.index_select(x_all, 0, order.view(-1), out=x_perm.view(b * n, -1))
                torch.index_select(y_all, 0, order.view(-1), out=y_perm.view(b * n, -1))
            for x, y, m in batches:
                ws = spaces.get(m) or spaces.setdefault(m, _Workspace(stack, m, x_all))
                _step(stack, ws, x, y)
                losses[epoch].add_(ws.sq.double(), alpha=m)
                update()
                steps += 1
            step_schedule(sched)
        stack.write_back(nets)
    per_task = (losses / max(used, 1)).T.tolist()  # fit's per-epoch mean: sum over steps of mean * size, / samples used
    for net in nets:
        net.eval()
    return [FitResult([float(v) for v in per_task[i]], list(lrs), steps) for i in range(b)]


@torch.no_grad()
def _step(stack: StackedPolicy, ws: _Workspace, x: torch.Tensor, y: torch.Tensor) -> None:
    """Forward and hand-written backward of the MSE for one minibatch; gradients land in ``stack.grads``
    and ``ws.sq`` gets each task's loss.

    The gradient is autograd's for ``mse_loss(tanh(head(body(x))), y)``: ``2 (pred - y) / numel``,
    tanh's ``1 - pred^2``, and per layer ``dW = g^T h``, ``db = sum g``, ``dh = g W`` masked where ReLU's
    output is 0; it stops at the first trained layer.
    """
    depth = stack.depth
    acts = ws.acts
    h = x
    for i in range(depth):
        torch.baddbmm(stack.biases_row[i], h, stack.weights_t[i], out=acts[i])
        h = acts[i].relu_() if i + 1 < depth else acts[i].tanh_()
    pred = h
    diff = pred - y
    m, a = y.shape[1], y.shape[2]
    torch.mean((diff * diff).view(len(diff), -1), dim=1, out=ws.sq)  # each task's mse_loss
    # mse_loss's and tanh's backward kernels, so the bits are autograd's
    g = torch.ops.aten.tanh_backward(diff.mul_(2.0 / (m * a)), pred)
    for i in range(depth - 1, stack.first_trained - 1, -1):
        inp = acts[i - 1] if i > 0 else x
        if stack.weight_grads[i] is not None:
            torch.bmm(g.transpose(1, 2), inp, out=stack.weight_grads[i])
        if stack.bias_grads[i] is not None:
            torch.sum(g, dim=1, out=stack.bias_grads[i])
        if i > stack.first_trained:
            gi = torch.bmm(g, stack.weight(i), out=ws.grads[i])
            g = torch.ops.aten.threshold_backward.grad_input(gi, inp, 0, grad_input=gi)  # ReLU's backward kernel


def predict_stacked(nets: Sequence[PolicyNetwork], obs: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Each ``nets[i].act(obs[i])`` (float32 ``(N_i, act_dim)``), computed as stacked forwards over all
    networks at once; shorter queries are zero-padded to the longest (the padding's outputs are dropped)."""
    if len(nets) != len(obs):
        raise ValueError(f"predict_stacked: {len(nets)} nets, {len(obs)} observation arrays")
    if not nets:
        return []
    stack = StackedPolicy(nets, set())
    p = stack.weight(0)
    lengths = [len(o) for o in obs]
    out = [np.empty((n, nets[0].act_dim), np.float32) for n in lengths]
    chunk = max(256, PREDICT_ROWS // len(nets))
    for start in range(0, max(lengths), chunk):
        rows = min(chunk, max(lengths) - start)
        x = torch.zeros(len(nets), rows, nets[0].obs_dim, dtype=p.dtype)
        for i, o in enumerate(obs):
            part = np.asarray(o[start:start + rows], dtype=np.float32)
            x[i, :len(part)] = torch.from_numpy(part)
        y = stack.forward(x.to(p.device)).cpu().numpy()
        for i, n in enumerate(lengths):
            k = max(0, min(rows, n - start))
            out[i][start:start + k] = y[i, :k]
    return out


# ------------------------------------------------------------------------------------------ dispatch


def _definer(cls: type, name: str) -> int | None:
    """The MRO index of the class that defines ``name`` for ``cls`` (None when none does)."""
    for i, klass in enumerate(cls.__mro__):
        if name in vars(klass):
            return i
    return None


def batch_adaptable(method: Any) -> bool:
    """Whether ``method`` (an instance or a class) implements :class:`fsbench.method.BatchAdaptable`.

    Only where the batched methods are at least as derived as the one-task ones they stand for: a
    subclass that overrides ``adapt`` (or ``predict``) but inherits ``adapt_batch`` (``predict_batch``)
    would otherwise be adapted by its parent's batched code, not its own, so it is adapted one task
    at a time.
    """
    cls = method if isinstance(method, type) else type(method)
    if not (callable(getattr(cls, "adapt_batch", None)) and callable(getattr(cls, "predict_batch", None))):
        return False
    for one, many in (("adapt", "adapt_batch"), ("predict", "predict_batch")):
        i_one, i_many = _definer(cls, one), _definer(cls, many)
        if i_one is not None and i_many is not None and i_many > i_one:
            return False
    return True


def _one_class(methods: Sequence[Any]) -> type:
    classes = {type(m) for m in methods}
    if len(classes) != 1:
        raise TypeError(f"a batch must hold copies of one method, got {sorted(c.__name__ for c in classes)}")
    return classes.pop()


def adapt_many(methods: Sequence[Any], supports: Sequence[Support]) -> None:
    """Adapt ``methods[i]`` (fresh deep copies of one pretrained method) on ``supports[i]``, in place.

    Calls ``cls.adapt_batch(methods, supports)`` when the class opts in, else ``adapt`` one by one.
    An exception fails the whole batch: the caller attributes it to cells by redoing them one at a
    time on fresh copies (``adapt`` is the reference path).
    """
    if len(methods) != len(supports):
        raise ValueError(f"adapt_many: {len(methods)} methods for {len(supports)} supports")
    if not methods:
        return
    cls = _one_class(methods)
    if batch_adaptable(cls):
        cls.adapt_batch(list(methods), list(supports))
    else:
        for method, support in zip(methods, supports, strict=True):
            method.adapt(support)


def predict_many(methods: Sequence[Any], obs: Sequence[np.ndarray]) -> list[np.ndarray]:
    """``methods[i].predict(obs[i])`` for every ``i``, through ``cls.predict_batch`` when the class opts in."""
    if len(methods) != len(obs):
        raise ValueError(f"predict_many: {len(methods)} methods for {len(obs)} observation arrays")
    if not methods:
        return []
    cls = _one_class(methods)
    if batch_adaptable(cls):
        return list(cls.predict_batch(list(methods), list(obs)))
    return [method.predict(o) for method, o in zip(methods, obs, strict=True)]


