"""Check the one-pass Adam's inline square root against ``torch.sqrt`` on every non-negative float32.

``fsbench.adam_kernel`` computes MKL's square root inline (``"rsqrt-newton"``: ``rsqrtps`` and one
refinement, the arithmetic of MKL's SSE kernel) where a sample check at load time says it matches. This
is the exhaustive check behind that sample, to run once on a new CPU model::

    python tools/check_inline_sqrt.py              # 2**31 floats, with and without flush-to-zero, ~1-2 min

It prints, per setting, how many of the 2**31 bit patterns from +0 to nan (0x7fffffff) give other bits
than ``torch.sqrt`` (0 means identical everywhere), and the first few that do.
"""

from __future__ import annotations

import argparse
import ctypes
import time

import torch

from fsbench import adam_kernel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chunk", type=int, default=1 << 24, help="floats per comparison")
    args = parser.parse_args()
    torch.set_num_threads(1)
    library = adam_kernel._compile()
    emulate = library.fsbench_rsqrt_newton
    emulate.restype, emulate.argtypes = None, [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t]
    print(f"kernel: {adam_kernel.load() and adam_kernel.reason()}; torch {torch.__version__}, "
          f"MKL {torch.backends.mkl.is_available()}")
    for flush in (False, True):
        before = torch.set_flush_denormal(flush)
        start, bad, first = time.perf_counter(), 0, []
        try:
            for lo in range(0, 1 << 31, args.chunk):
                x = torch.arange(lo, min(lo + args.chunk, 1 << 31), dtype=torch.int32).view(torch.float32)
                ours = torch.empty_like(x)
                emulate(ctypes.c_void_p(x.data_ptr()), ctypes.c_void_p(ours.data_ptr()), x.numel())
                differ = ours.view(torch.int32) != torch.sqrt(x).view(torch.int32)
                count = int(differ.sum())
                if count:
                    bad += count
                    first += [hex(int(b)) for b in x.view(torch.int32)[differ][: 5 - len(first)]] if len(first) < 5 else []
        finally:
            torch.set_flush_denormal(before)
        print(f"flush-to-zero {'on ' if flush else 'off'}: {bad} of {1 << 31} floats differ from torch.sqrt"
              f"{' (first: ' + ', '.join(first) + ')' if first else ''}; {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
