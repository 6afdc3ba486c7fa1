"""torch's default Adam step in one pass over memory, bit for bit: the kernel under :class:`~fsbench.batched.FlatAdam`.

Why: at protocol 2's adaptation minibatch (8 samples) Adam is about half of a batched step, and torch's
default (single-tensor) Adam is eight elementwise kernels, 21 array passes of 4 bytes per weight
(``benchmarks/bench_minibatch.py``). Its fused kernels (``fused=True``) are one pass but another rounding,
so they would change every stored number. This module computes the *same* per-element arithmetic as
the eight kernels in one pass (7 array passes, no temporaries), so the bits are the default Adam's and
the reference leaderboard stays what it is.

What torch 2.x computes per element on the CPU, read off its kernels and checked here (every Python
scalar is first rounded to float32, as torch rounds a scalar for a float32 tensor):

- ``d = grad.add(param, alpha=wd)``: ``fma(param, wd, grad)`` (the vectorised kernel's ``fmadd``);
- ``exp_avg.lerp_(d, w)``, ``w = 1 - beta1``: ``fma(w, d - m, m)`` for ``|w| < 0.5``, else
  ``fma(w - 1, d - m, d)``;
- ``exp_avg_sq.mul_(beta2).addcmul_(d, d, value=c)``: ``fma(c * d, d, v * beta2)``;
- ``exp_avg_sq.sqrt()``: MKL's VML square root (high-accuracy mode) where torch is built with MKL --
  not IEEE's correctly rounded ``sqrt``: the two differ in the last bit for ~16 % of elements on an AMD
  EPYC (9 % in [1, 2), 30 % in [2, 4); 0.7 % on an Intel Xeon, whose MKL runs another kernel). Calling
  MKL per block (``VMSSQRT_`` from ``libtorch_cpu``, the function torch calls) costs two thirds of the
  kernel's time on an AMD EPYC (0.55-0.65 ns per element, against ~0.2 ns for the rest of the pass).
  So the kernel computes MKL's result inline where it can: on AMD CPUs MKL runs its SSE kernel
  (``mkl_vml_kernel_sSqrt_EXHAynn``; seen with gdb), whose machine code is ``rsqrtps`` and one
  refinement, ``s = x y, h = y / 2, e = 1/2 - s h, s' = s e + s, h' = h e + h``, result
  ``(x - s' s') h' + s'``, each operation rounded, IEEE's ``sqrt`` for zero, subnormals, the largest
  floats (above ``0x7f7ff000``), inf and nan, computed with subnormals kept (MXCSR ``0x1f80``) whatever
  the thread's flush-to-zero setting. That formula, with the same CPU's ``rsqrtps``, gave MKL's bits for
  all 2**31 non-negative floats on the AMD EPYC of session 28 (``"rsqrt-newton"``). ``rsqrtps`` is each CPU
  model's own approximation and MKL picks its kernel by CPU, so this is checked, not assumed, on every
  machine (:func:`rsqrt_newton_matches_torch`: every float in [1, 4), the edges, random floats); where it
  fails, the kernel calls MKL (``"mkl"``), and without MKL it uses IEEE's ``sqrtf`` (``"ieee"``). Where the
  CPU has AVX and FMA, the inline square root runs in one loop with the rest of the step, in the thread's
  own MXCSR, which gives MKL's bits there too (:data:`SQRT_KINDS` says why and how that is checked);
- ``(root / bias_correction2_sqrt).add_(eps)`` and ``param.addcdiv_(m, denom, value=-s)``: IEEE division,
  ``param + (-s * m) / denom``.

The formulas are not trusted, they are checked: :func:`load` compiles the C source beside this file
(``adam_kernel.c``, ``-O3 -march=native -ffp-contract=off``) with the machine's C compiler, then steps a
random probe (several blocks and a ragged tail, magnitudes from 1e-30 to 10, exact zeros, with and
without weight decay, both ``lerp`` formulas, an lr change) with the kernel and with ``torch.optim.Adam`` itself, and
uses the kernel only if every parameter and moment agrees bit for bit. Otherwise -- another torch build
or CPU whose kernels round otherwise, no C compiler, no MKL symbol -- it returns ``None`` and
:class:`~fsbench.batched.FlatAdam` runs torch's kernels: the same bits, slower. ``load.reason()`` says
which happened.

Nothing is cached: each process compiles its own copy into a temporary directory that is deleted once
the library is loaded (~0.1-0.3 s; the inline square root's check ~0.1-0.3 s more), so no code written
earlier or elsewhere is ever loaded. ``FSBENCH_NATIVE_ADAM=0`` turns the kernel off, ``FSBENCH_NATIVE_ADAM=mkl``
(or another key of :data:`SQRT_KINDS`) allows only that square root (read whenever a
:class:`~fsbench.batched.FlatAdam` or :class:`OnePassAdam` is made); ``CC`` picks the compiler (default ``cc``).
"""

from __future__ import annotations

import ctypes
import functools
import glob
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("adam_kernel.c")
"""The kernel's C source, shipped with the package."""

CFLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math", "-shared", "-fPIC")
"""``-ffp-contract=off``: no fused multiply-add the source does not write (torch's own kernels decide where
those are); ``-fno-math-errno`` lets ``sqrtf`` vectorise (it sets no ``errno`` then, nothing else changes)."""

VML_MODE = 0x2 | 0x140000 | 0x100
"""The mode torch passes to MKL's VML functions: ``VML_HA | VML_FTZDAZ_OFF | VML_ERRMODE_IGNORE``."""

SQRT_KINDS = {"ieee": 0, "mkl": 1, "rsqrt-newton": 2, "rsqrt-newton-blocks": 3}
"""The kernel's square roots: IEEE's ``sqrtf``; a call of MKL's ``VMSSQRT_`` per block; MKL's SSE
high-accuracy algorithm computed inline (:func:`rsqrt_newton_matches_torch`), in one loop with the rest of
the step where the CPU has AVX and FMA and the thread's MXCSR is the default or torch's flush-to-zero
mode (``"rsqrt-newton"``; the block passes otherwise), or always in block passes (``"rsqrt-newton-blocks"``,
the kernel of session 28: the fallback if the one loop failed its check, and the benchmarks' baseline).

Why one loop: the block passes (moments, square roots into a buffer, update) set MXCSR twice per block,
because MKL computes its square roots with subnormals kept while the runner flushes them in torch's own
kernels; each ``ldmxcsr`` stalls the pipeline. The one loop computes the square root in the thread's
mode, which gives MKL's bits there too (every operand of the refinement is a normal float for inputs
>= 2**-100; smaller ones are recomputed with subnormals kept), so it needs no switch."""


@dataclass(frozen=True)
class AdamKernel:
    """The loaded kernel and the square root it was checked with (a key of :data:`SQRT_KINDS`)."""

    function: ctypes._CFuncPtr  # type: ignore[name-defined]
    sqrt: str
    _vml_sqrt: int | None

    def step(self, param: torch.Tensor, grad: torch.Tensor, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor,
             lr: float, betas: tuple[float, float], eps: float, weight_decay: float, step: int) -> None:
        """One Adam step (torch's ``_single_tensor_adam``, step count ``step`` >= 1) on contiguous float32
        CPU tensors of equal size, in place; the scalars as torch derives them from a float step count."""
        beta1, beta2 = betas
        bias_correction1 = 1 - beta1 ** float(step)
        bias_correction2_sqrt = (1 - beta2 ** float(step)) ** 0.5
        self.function(_ptr(param), _ptr(grad), _ptr(exp_avg), _ptr(exp_avg_sq), param.numel(),
                      weight_decay, 1 - beta1, beta2, 1 - beta2, bias_correction2_sqrt, eps,
                      -(lr / bias_correction1), SQRT_KINDS[self.sqrt], self._vml_sqrt, VML_MODE)


class OnePassAdam(torch.optim.Optimizer):
    """``torch.optim.Adam(params, lr, betas, eps, weight_decay)`` as torch runs it by default on the CPU (the
    single-tensor path), each tensor stepped by the one-pass kernel where :func:`load` offers one and the
    tensor suits it (:func:`usable`), by torch's kernels otherwise: the same bits either way, elementwise.

    :func:`fsbench.training.fit`'s optimiser. The per-parameter state is torch's (``step``, ``exp_avg``,
    ``exp_avg_sq``; ``step`` a Python int here, a float32 tensor in torch: equal below 2**24 steps) and
    ``native``, whether the kernel steps that parameter (decided once, off the step's hot path), read
    and written in place, and the lr is read from ``param_groups`` every step, so torch's lr schedulers
    drive it as they drive ``Adam``. No ``amsgrad``, ``maximize``, ``foreach`` or ``fused`` options.
    """

    def __init__(self, params: Iterable[torch.Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8, weight_decay: float = 0.0):
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps, "weight_decay": weight_decay})
        self.kernel = load()

    @torch.no_grad()
    def step(self, closure: None = None) -> None:  # type: ignore[override]
        if closure is not None:
            raise ValueError("OnePassAdam.step takes no closure")
        for group in self.param_groups:
            lr, betas, eps, wd = group["lr"], group["betas"], group["eps"], group["weight_decay"]
            for param in group["params"]:
                grad = param.grad
                if grad is None:
                    continue
                state = self.state[param]
                if not state:
                    state["step"] = 0
                    state["exp_avg"] = torch.zeros_like(param, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(param, memory_format=torch.preserve_format)
                    # checked once: the parameter and its moments keep their layout; a ``.grad`` always has
                    # the parameter's dtype, device and shape (torch enforces it), so only its layout is checked
                    state["native"] = self.kernel is not None and usable(param, state["exp_avg"], state["exp_avg_sq"])
                state["step"] += 1
                moments = (state["exp_avg"], state["exp_avg_sq"])
                if state["native"] and grad.is_contiguous():
                    assert self.kernel is not None
                    self.kernel.step(param, grad, *moments, lr, betas, eps, wd, state["step"])
                else:
                    _torch_step(param, grad, *moments, lr, betas, eps, wd, state["step"])


def usable(*tensors: torch.Tensor) -> bool:
    """Whether the kernel can step these tensors: contiguous float32 on the CPU, all of one size."""
    first = tensors[0]
    return all(t.device.type == "cpu" and t.dtype == torch.float32 and t.is_contiguous()
               and t.numel() == first.numel() for t in tensors)


def _ptr(t: torch.Tensor) -> ctypes.c_void_p:
    return ctypes.c_void_p(t.data_ptr())


def _torch_step(param: torch.Tensor, grad: torch.Tensor, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor,
                lr: float, betas: tuple[float, float], eps: float, weight_decay: float, step: int) -> None:
    """torch's single-tensor Adam step, kernel by kernel, as ``torch.optim.Adam`` runs it (the reference)."""
    beta1, beta2 = betas
    bias_correction1 = 1 - beta1 ** float(step)
    bias_correction2_sqrt = (1 - beta2 ** float(step)) ** 0.5
    if weight_decay != 0:
        grad = grad.add(param, alpha=weight_decay)
    exp_avg.lerp_(grad, 1 - beta1)
    exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
    denom = (exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(eps)
    param.addcdiv_(exp_avg, denom, value=-(lr / bias_correction1))


def _probe(n: int, seed: int) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Parameters and a few steps' gradients spanning the magnitudes Adam meets (tiny to large, zeros)."""
    g = torch.Generator().manual_seed(seed)
    scale = torch.pow(10.0, torch.randint(-30, 2, (n,), generator=g).float())
    param = torch.randn(n, generator=g) * torch.pow(10.0, torch.randint(-6, 1, (n,), generator=g).float())
    param[::97] = 0.0
    grads = []
    for _ in range(6):
        gr = torch.randn(n, generator=g) * scale
        gr[::89] = 0.0
        grads.append(gr)
    return param, grads


def self_check(kernel: AdamKernel, n: int = 3 * 2048 + 37) -> bool:
    """Whether ``kernel`` reproduces ``torch.optim.Adam`` itself (its default single-tensor path) bit for bit
    on a probe of ``n`` elements (parameters and both moments, after every step), over weight decays, both
    ``lerp`` formulas and an lr change: the check is against the installed torch, not a transcription."""
    for seed, (betas, weight_decay) in enumerate([((0.9, 0.999), 1e-5), ((0.9, 0.999), 0.0), ((0.3, 0.99), 1e-2)]):
        param, grads = _probe(n, seed)
        ours = [param.clone(), torch.empty(n), torch.zeros(n), torch.zeros(n)]
        ref = param.clone().requires_grad_()
        adam = torch.optim.Adam([ref], lr=1e-3, betas=betas, eps=1e-8, weight_decay=weight_decay, foreach=False)
        for step, grad in enumerate(grads, start=1):
            lr = 1e-3 if step < 4 else 5e-4
            adam.param_groups[0]["lr"] = lr
            ours[1].copy_(grad)
            ref.grad = grad.clone()
            kernel.step(ours[0], ours[1], ours[2], ours[3], lr, betas, 1e-8, weight_decay, step)
            adam.step()
            state = adam.state[ref]
            if not (torch.equal(ours[0], ref.detach()) and torch.equal(ours[2], state["exp_avg"])
                    and torch.equal(ours[3], state["exp_avg_sq"])):
                return False
    return True


def _mkl_sqrt() -> int | None:
    """The address of MKL's ``VMSSQRT_`` inside the loaded ``libtorch_cpu`` (None without MKL)."""
    if not torch.backends.mkl.is_available():
        return None
    for path in sorted(glob.glob(os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.*"))):
        try:
            address = ctypes.cast(ctypes.CDLL(path).VMSSQRT_, ctypes.c_void_p).value
        except (OSError, AttributeError):
            continue
        if address:
            return address
    return None


def _compile() -> ctypes.CDLL:
    """Compile :data:`SOURCE` in a fresh temporary directory, load it, and delete the directory."""
    compiler = os.environ.get("CC", "cc")
    build = tempfile.mkdtemp(prefix="fsbench-adam-")
    try:
        library = os.path.join(build, "adam_kernel.so")
        done = subprocess.run([compiler, *CFLAGS, str(SOURCE), "-o", library, "-lm"],
                              check=False, capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            raise OSError(f"{compiler} failed: {done.stderr.strip()[-500:]}")
        return ctypes.CDLL(library)
    finally:
        shutil.rmtree(build, ignore_errors=True)


_REASONS: dict[str | None, str] = {}
"""Why :func:`compiled` returned what it did, per ``only``."""


NATIVE_ENV = "FSBENCH_NATIVE_ADAM"
"""``0`` turns the kernel off; a key of :data:`SQRT_KINDS` (``mkl``, ``rsqrt-newton``, ``ieee``, ...) allows only that
square root (still checked: the kernel is off if it fails); unset, empty or ``1``: the first that passes."""


def _setting() -> str:
    value = os.environ.get(NATIVE_ENV, "1").strip() or "1"
    if value not in ("0", "1", *SQRT_KINDS):
        raise ValueError(f"{NATIVE_ENV}={value!r}: expected 0, 1 or one of {', '.join(SQRT_KINDS)}")
    return value


def load() -> AdamKernel | None:
    """The checked kernel, or None: when ``FSBENCH_NATIVE_ADAM=0`` (read at every call, so a process can
    switch it) or when :func:`compiled` has none (then :func:`reason` says why)."""
    setting = _setting()
    if setting == "0":
        return None
    return compiled(None if setting == "1" else setting)


@functools.cache
def compiled(only: str | None = None) -> AdamKernel | None:
    """The kernel, compiled and checked once per process, or None (then :func:`reason` says why): with the
    first square root that passes the checks, in the order inline MKL algorithm, MKL call, IEEE; with the
    square root ``only`` (a key of :data:`SQRT_KINDS`) if given."""
    try:
        library = _compile()
    except (OSError, subprocess.SubprocessError) as exc:
        _REASONS[only] = f"no kernel: {exc}"
        return None
    function = library.fsbench_adam_step
    function.restype = None
    function.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_size_t] + [ctypes.c_float] * 7 + [
        ctypes.c_int, ctypes.c_void_p, ctypes.c_longlong]
    vml = _mkl_sqrt()
    def wanted(name: str) -> bool:
        return only in (None, name)

    candidates = []
    if (vml is not None and (wanted("rsqrt-newton") or wanted("rsqrt-newton-blocks"))
            and library.fsbench_has_rsqrt_newton() and rsqrt_newton_matches_torch(library)):
        if wanted("rsqrt-newton") and rsqrt_newton_matches_torch(library, one_loop=True):
            candidates.append(("rsqrt-newton", None))
        if wanted("rsqrt-newton-blocks"):
            candidates.append(("rsqrt-newton-blocks", None))
    if vml is not None and wanted("mkl"):
        candidates.append(("mkl", vml))
    if wanted("ieee"):
        candidates.append(("ieee", None))
    tried = []
    for name, address in candidates:
        kernel = AdamKernel(function, name, address)
        if self_check(kernel):
            _REASONS[only] = f"on: one pass, {name} square root, bitwise torch's Adam on the probe"
            return kernel
        tried.append(name)
    _REASONS[only] = (f"off: torch's kernels round otherwise here (tried the {' and '.join(tried)} square root)"
                  if tried else f"off: no {only} square root here")
    return None


def rsqrt_newton_matches_torch(library: ctypes.CDLL, chunk: int = 1 << 20, one_loop: bool = False) -> bool:
    """Whether the kernel's inline square root (MKL's SSE algorithm: ``rsqrtps``, one refinement) gives
    ``torch.sqrt``'s bits here, on every float32 in [1, 4) (both exponent parities: the algorithm and
    ``rsqrtps`` are otherwise invariant under scaling by 4), on the edges where MKL switches to IEEE's
    sqrt (subnormals, the smallest normals, the largest finite floats, inf, nan), and on 2**20 random
    non-negative floats of every exponent. ~2**25 square roots, ~0.1 s.

    ``one_loop``: check the square root as the one-loop step computes it (in the thread's MXCSR, see
    :data:`SQRT_KINDS`) instead, on the edges (every float below 2**-90 among them, where flushing could
    matter) and the random floats, in both modes it runs in: with subnormals kept, and flushed to zero (there
    without subnormal inputs, which that mode reads as zero and the step never meets). The values in [1, 4)
    run the same instructions as the block passes' check. ~2**24 square roots.

    Why it is needed: ``rsqrtps`` is an approximation each CPU model defines for itself, and MKL picks
    its kernel by CPU (its SSE kernel on AMD EPYCs, others on Intel CPUs): the algorithm was read off
    MKL's machine code and checked on all 2**31 non-negative floats on one AMD EPYC, not on every CPU."""
    one, four = 0x3F800000, 0x40800000
    edges = [(0, 1 << 16), ((1 << 23) - (1 << 16), (1 << 23) + (1 << 16)), (0x7F7F0000, 0x7F800001),
             (0x7FC00000, 0x7FC00010)]
    g = torch.Generator().manual_seed(0)
    randoms = torch.randint(0, 0x7F800000, (1 << 20,), generator=g, dtype=torch.int32)
    if one_loop:
        tiny = torch.randint(1 << 23, 0x12800000, (1 << 20,), generator=g, dtype=torch.int32)  # [2**-126, 2**-90)
        samples = [torch.arange(lo, hi, dtype=torch.int32) for lo, hi in edges] + [randoms, tiny]
        modes = [False, True]
    else:
        ranges = [(start, min(start + chunk, four)) for start in range(one, four, chunk)] + edges
        samples = [torch.arange(lo, hi, dtype=torch.int32) for lo, hi in ranges] + [randoms]
        modes = [False]
    for flush in modes:
        for bits in samples:
            x = (bits[(bits >= 1 << 23) | (bits == 0)] if flush else bits).view(torch.float32)  # no subnormal reaches the flushed step
            ours = emulated_sqrt(library, x, one_loop=one_loop, flush=flush)
            if not torch.equal(ours.view(torch.int32), torch.sqrt(x).view(torch.int32)):
                return False
    return True


def emulated_sqrt(library: ctypes.CDLL, x: torch.Tensor, one_loop: bool = False, flush: bool = False) -> torch.Tensor:
    """The kernel's inline square root of the contiguous float32 CPU tensor ``x``, as the block passes compute
    it (``fsbench_rsqrt_newton``: MXCSR set per block, whatever the thread's) or, with ``one_loop``, as the
    one-loop step does (``fsbench_rsqrt_newton_one_loop``, in the flushed mode if ``flush``, else the default).
    For the checks against ``torch.sqrt`` (:func:`rsqrt_newton_matches_torch`, ``tools/check_inline_sqrt.py``)."""
    out = torch.empty_like(x)
    if one_loop:
        function = library.fsbench_rsqrt_newton_one_loop
        function.restype = None
        function.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        function(_ptr(x), _ptr(out), x.numel(), int(flush))
    else:
        function = library.fsbench_rsqrt_newton
        function.restype = None
        function.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t]
        function(_ptr(x), _ptr(out), x.numel())
    return out


def reason() -> str:
    """Why :func:`load` returns what it does now (``"not loaded yet"`` before the first call)."""
    setting = _setting()
    if setting == "0":
        return f"off: {NATIVE_ENV}=0"
    return _REASONS.get(None if setting == "1" else setting, "not loaded yet")
