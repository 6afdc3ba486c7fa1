"""The one-pass Adam kernel (fsbench.adam_kernel) is torch's default Adam bit for bit, or it is not used.

On the platform CI runs on (Linux x86-64, torch built with MKL, a C compiler) the kernel must load, so
these tests fail if it silently stops being used; elsewhere they check that it falls back cleanly.
"""

from __future__ import annotations

import ctypes
import platform
import shutil

import numpy as np
import pytest
import torch

from fsbench import adam_kernel
from fsbench.batched import FlatAdam

EXPECTED = platform.system() == "Linux" and platform.machine() == "x86_64" and torch.backends.mkl.is_available() \
    and shutil.which("cc") is not None
"""Where the kernel is expected to pass its self-check (this project's CI machines)."""


def test_the_kernel_loads_where_expected():
    kernel = adam_kernel.load()
    if EXPECTED:
        assert kernel is not None, adam_kernel.reason()
        # torch.sqrt is MKL's VML square root on these builds: computed inline where MKL's algorithm is
        # reproduced on this CPU (AMD EPYCs; in one loop with the rest of the step, or in block passes if
        # the one loop failed its check), MKL called per block otherwise
        assert kernel.sqrt in ("rsqrt-newton", "rsqrt-newton-blocks", "mkl")
        assert adam_kernel.reason().startswith("on:")
    elif kernel is None:
        assert adam_kernel.reason().startswith(("off:", "no kernel:"))


@pytest.mark.skipif(not EXPECTED, reason="needs the kernel (Linux x86-64, torch with MKL, cc)")
def test_the_self_check_rejects_another_rounding():
    """The self-check has teeth: the same kernel with IEEE's correctly rounded sqrt differs from
    torch.sqrt (MKL) in the last bit often enough that the probe catches it."""
    kernel = adam_kernel.load()
    assert adam_kernel.self_check(kernel)
    assert not adam_kernel.self_check(adam_kernel.AdamKernel(kernel.function, "ieee", None))


@pytest.mark.skipif(not EXPECTED, reason="needs the kernel (Linux x86-64, torch with MKL, cc)")
@pytest.mark.parametrize("flush", [False, True])
def test_the_inline_square_root_is_torch_sqrt_or_unused(flush):
    """Where the kernel takes its square roots inline (MKL's SSE algorithm), they are torch.sqrt's bits on
    random floats of every exponent, subnormals included, with and without flush-to-zero (MKL computes
    with subnormals kept either way, and so must the kernel); where they are not, the check says so and
    the kernel calls MKL. Either way both square roots pass the whole-Adam self-check here."""
    kernel = adam_kernel.load()
    library = adam_kernel._compile()
    emulate = library.fsbench_rsqrt_newton
    emulate.restype, emulate.argtypes = None, [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t]
    g = torch.Generator().manual_seed(7)
    bits = torch.cat([torch.randint(0, 0x7F800000, (200_003,), generator=g, dtype=torch.int32),
                      torch.randint(1, 0x00800000, (5_000,), generator=g, dtype=torch.int32)])
    x = bits.view(torch.float32)
    ours = torch.empty_like(x)
    torch.set_flush_denormal(flush)
    try:
        emulate(ctypes.c_void_p(x.data_ptr()), ctypes.c_void_p(ours.data_ptr()), x.numel())
        same = torch.equal(ours.view(torch.int32), torch.sqrt(x).view(torch.int32))
        matches = adam_kernel.rsqrt_newton_matches_torch(library)
    finally:
        torch.set_flush_denormal(False)  # (set_flush_denormal returns whether it is supported, not the old mode)
    assert matches == kernel.sqrt.startswith("rsqrt-newton")
    if matches:
        assert same
        assert not torch.equal(ours, torch.from_numpy(np.sqrt(x.numpy())))  # not IEEE's sqrt: MKL's bits
    assert adam_kernel.self_check(adam_kernel.AdamKernel(kernel.function, "mkl", adam_kernel._mkl_sqrt()))


@pytest.mark.skipif(not EXPECTED, reason="needs the kernel (Linux x86-64, torch with MKL, cc)")
@pytest.mark.parametrize("flush", [False, True])
def test_the_one_loop_is_torch_adam_with_and_without_flush(flush):
    """The one-loop step (square root in the thread's MXCSR) and the block passes (MXCSR switched per block)
    both give torch.optim.Adam's bits with flush-to-zero off and on -- including second moments in
    (0, 2**-100), which the flushed one loop recomputes with subnormals kept: gradients of ~1e-17 put v
    there, beside ordinary lanes of the same vectors."""
    kernel = adam_kernel.load()
    if not kernel.sqrt.startswith("rsqrt-newton"):
        pytest.skip(f"the inline square root is not MKL's on this CPU ({adam_kernel.reason()})")
    library = adam_kernel._compile()
    assert library.fsbench_has_one_loop() == 1  # x86-64 CI machines have AVX and FMA
    g = torch.Generator().manual_seed(5)
    n = 4099
    start = torch.randn(n, generator=g) * 0.05
    scale = torch.where(torch.rand(n, generator=g) < 0.5, 1e-17, 1e-3)
    torch.set_flush_denormal(flush)
    try:
        assert adam_kernel.rsqrt_newton_matches_torch(library, one_loop=True)
        for sqrt in ("rsqrt-newton", "rsqrt-newton-blocks"):
            assert adam_kernel.self_check(adam_kernel.AdamKernel(kernel.function, sqrt, None))
            ours = [start.clone(), torch.empty(n), torch.zeros(n), torch.zeros(n)]
            ref = start.clone().requires_grad_()
            adam = torch.optim.Adam([ref], lr=1e-3, foreach=False)  # no decay: it would swamp the tiny gradients
            tiny = 0
            for step in range(1, 6):
                gr = torch.randn(n, generator=g) * scale
                ours[1].copy_(gr)
                ref.grad = gr.clone()
                adam_kernel.AdamKernel(kernel.function, sqrt, None).step(*ours, 1e-3, (0.9, 0.999), 1e-8, 0.0, step)
                adam.step()
                assert torch.equal(ours[0], ref.detach()) and torch.equal(ours[3], adam.state[ref]["exp_avg_sq"])
                tiny += int(((ours[3] > 0) & (ours[3] < 2.0 ** -100)).sum())
            assert tiny > 1000  # the recomputed lanes were there
    finally:
        torch.set_flush_denormal(False)


@pytest.mark.skipif(not EXPECTED, reason="needs the kernel (Linux x86-64, torch with MKL, cc)")
@pytest.mark.parametrize("betas", [(0.9, 0.999), (0.2, 0.95)])
def test_flat_adam_native_equals_torch_kernels_over_many_steps(betas):
    """A Hopper-sized stack of 3 networks (not a multiple of the kernel's block), 300 steps with an lr
    drop and the runner's flush-to-zero setting: parameters and moments identical to torch's kernels."""
    n = 3 * 69_123
    g = torch.Generator().manual_seed(3)
    start = torch.randn(n, generator=g) * 0.05
    torch.set_flush_denormal(True)
    try:
        opts = []
        for native in (True, False):
            flat, grad = start.clone(), torch.zeros(n)
            opts.append((FlatAdam(flat, grad, lr=1e-3, weight_decay=1e-5, betas=betas, native=native), flat, grad))
        assert opts[0][0].kernel is not None and opts[1][0].kernel is None
        for step in range(300):
            gr = torch.randn(n, generator=g) * 10.0 ** float(-(step % 7))
            for opt, _, grad in opts:
                if step == 150:
                    opt.param_groups[0]["lr"] = 5e-4
                grad.copy_(gr)
                opt.update()
    finally:
        torch.set_flush_denormal(False)
    (a, fa, _), (b, fb, _) = opts
    assert torch.equal(fa, fb)
    assert all(torch.equal(x, y) for x, y in zip(a._moments, b._moments, strict=True))
    assert not torch.equal(fa, start)


def test_off_switch_and_unusable_buffers(monkeypatch):
    monkeypatch.setenv("FSBENCH_NATIVE_ADAM", "0")
    assert adam_kernel.load() is None
    assert adam_kernel.reason() == "off: FSBENCH_NATIVE_ADAM=0"
    assert FlatAdam(torch.zeros(8), torch.zeros(8), lr=1e-3).kernel is None
    monkeypatch.delenv("FSBENCH_NATIVE_ADAM")
    assert (FlatAdam(torch.zeros(8), torch.zeros(8), lr=1e-3).kernel is None) == (adam_kernel.compiled() is None)
    assert not adam_kernel.usable(torch.zeros(4, dtype=torch.float64), torch.zeros(4, dtype=torch.float64))
    assert not adam_kernel.usable(torch.zeros(4, 2).T, torch.zeros(4, 2).T)
    assert not adam_kernel.usable(torch.zeros(4), torch.zeros(5))
    assert FlatAdam(torch.zeros(8, dtype=torch.float64), torch.zeros(8, dtype=torch.float64), lr=1e-3).kernel is None
    with pytest.raises(RuntimeError, match="no one-pass Adam kernel"):
        FlatAdam(torch.zeros(8, dtype=torch.float64), torch.zeros(8, dtype=torch.float64), lr=1e-3, native=True)


def test_a_missing_compiler_falls_back(monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    try:
        assert adam_kernel.compiled.__wrapped__() is None
        assert adam_kernel.reason().startswith("no kernel:")
    finally:
        adam_kernel.compiled.cache_clear()  # the next load() compiles again, under the real environment


@pytest.mark.parametrize("weight_decay", [0.0, 1e-5])
def test_fit_with_one_pass_adam_is_fit_with_torch_adam(monkeypatch, weight_decay):
    """fsbench.training.fit's optimiser (OnePassAdam, the kernel where it loads) gives the bits of fit with
    torch.optim.Adam itself: parameters, per-epoch losses and lrs, through the schedule's drops, with a
    partial last minibatch; for the whole network and for the head only (Head Fine-Tuning)."""
    from fsbench import training
    from fsbench.policy import PolicyNetwork
    from fsbench.training import BCConfig, fit

    g = torch.Generator().manual_seed(11)
    obs, actions = torch.randn(203, 11, generator=g), torch.rand(203, 3, generator=g) * 2 - 1
    config = BCConfig(epochs=4, lr=3e-3, weight_decay=weight_decay)
    torch.manual_seed(0)
    start = PolicyNetwork(11, 3)
    for head_only in (False, True):
        runs = []
        for reference in (False, True):
            if reference:
                monkeypatch.setattr(training, "OnePassAdam", torch.optim.Adam)
            net = PolicyNetwork(11, 3)
            net.load_state_dict(start.state_dict())
            params = list(net.linear_layers()[-1].parameters()) if head_only else None
            result = fit(net, obs, actions, config, seed=5, params=params)
            runs.append((result, [p.detach().clone() for p in net.parameters()]))
            monkeypatch.undo()
        (ours, ours_params), (ref, ref_params) = runs
        assert ours.losses == ref.losses and ours.lrs == ref.lrs and ours.steps == ref.steps
        assert all(torch.equal(a, b) for a, b in zip(ours_params, ref_params, strict=True))
        assert ours.lrs[-1] < ours.lrs[0]


def test_one_pass_adam_steps_what_has_a_gradient_and_falls_back_per_tensor():
    """Parameters without a gradient are skipped (state untouched); a float64 tensor, which the kernel
    cannot step, is stepped by torch's kernels beside float32 ones -- both equal to torch.optim.Adam."""
    g = torch.Generator().manual_seed(2)
    tensors = [torch.randn(300, generator=g), torch.randn(7, dtype=torch.float64, generator=g), torch.randn(5, generator=g)]
    ours = [t.clone().requires_grad_() for t in tensors]
    ref = [t.clone().requires_grad_() for t in tensors]
    opt, opt_ref = adam_kernel.OnePassAdam(ours, lr=1e-2, weight_decay=1e-3), torch.optim.Adam(ref, lr=1e-2, weight_decay=1e-3)
    for _ in range(20):
        grads = [torch.randn(t.shape, dtype=t.dtype, generator=g) for t in tensors]
        for group in (ours, ref):
            for i, (p, gr) in enumerate(zip(group, grads, strict=True)):
                p.grad = None if i == 2 else gr.clone()
        opt.step()
        opt_ref.step()
    assert all(torch.equal(a, b) for a, b in zip(ours, ref, strict=True))
    assert ours[2].detach().equal(tensors[2]) and not opt.state[ours[2]]


def test_the_square_root_can_be_pinned(monkeypatch):
    """FSBENCH_NATIVE_ADAM names one square root (still checked) or is refused with the valid values."""
    monkeypatch.setenv("FSBENCH_NATIVE_ADAM", "mkl")
    kernel = adam_kernel.load()
    if EXPECTED:
        assert kernel is not None and kernel.sqrt == "mkl", adam_kernel.reason()
        assert adam_kernel.reason() == "on: one pass, mkl square root, bitwise torch's Adam on the probe"
    monkeypatch.setenv("FSBENCH_NATIVE_ADAM", "ieee")
    if EXPECTED:  # torch.sqrt is MKL's here, so IEEE's sqrt fails the check and the kernel is off
        assert adam_kernel.load() is None
        assert adam_kernel.reason() == "off: torch's kernels round otherwise here (tried the ieee square root)"
    monkeypatch.setenv("FSBENCH_NATIVE_ADAM", "fast")
    with pytest.raises(ValueError, match="expected 0, 1 or one of ieee, mkl, rsqrt-newton"):
        adam_kernel.load()
