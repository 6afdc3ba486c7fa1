"""Check the one-pass Adam's inline square root against ``torch.sqrt`` on every non-negative float32.

``fsbench.adam_kernel`` computes MKL's square root inline (``"rsqrt-newton"``: ``rsqrtps`` and one
refinement, the arithmetic of MKL's SSE kernel) where a sample check at load time says it matches. This
is the exhaustive check behind that sample, to run once on a new CPU model::

    python tools/check_inline_sqrt.py              # 2**31 floats, 4 settings, ~3-4 min

It checks both forms of the square root: the block passes' (``fsbench_rsqrt_newton``, which sets MXCSR
itself), with the thread's flush-to-zero off and on, and the one-loop step's (``fsbench_rsqrt_newton_one_loop``,
computed in the thread's mode), in the default mode and in the flushed one (there without the subnormal
inputs, which that mode reads as zero and the step never meets: its input is a result computed in that
mode). It prints, per setting, how many of the 2**31 bit patterns from +0 to nan (0x7fffffff) give other
bits than ``torch.sqrt`` (0 means identical everywhere), and the first few that do.
"""

from __future__ import annotations

import argparse
import time

import torch

from fsbench import adam_kernel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chunk", type=int, default=1 << 24, help="floats per comparison")
    args = parser.parse_args()
    torch.set_num_threads(1)
    library = adam_kernel._compile()
    print(f"kernel: {adam_kernel.load() and adam_kernel.reason()}; torch {torch.__version__}, "
          f"MKL {torch.backends.mkl.is_available()}")
    for form, flush in (("blocks", False), ("blocks", True), ("one loop", False), ("one loop", True)):
        start, bad, checked, first = time.perf_counter(), 0, 0, []
        torch.set_flush_denormal(flush and form == "blocks")  # the one loop's function sets the mode itself
        try:
            for lo in range(0, 1 << 31, args.chunk):
                bits = torch.arange(lo, min(lo + args.chunk, 1 << 31), dtype=torch.int32)
                if flush and form == "one loop":
                    bits = bits[(bits >= 1 << 23) | (bits == 0)]
                x = bits.view(torch.float32)
                ours = adam_kernel.emulated_sqrt(library, x, one_loop=form == "one loop", flush=flush)
                differ = ours.view(torch.int32) != torch.sqrt(x).view(torch.int32)
                count, checked = int(differ.sum()), checked + x.numel()
                if count:
                    bad += count
                    first += [hex(int(b)) for b in bits[differ][: 5 - len(first)]] if len(first) < 5 else []
        finally:
            torch.set_flush_denormal(False)
        print(f"{form}, flush-to-zero {'on ' if flush else 'off'}: {bad} of {checked} floats differ from torch.sqrt"
              f"{' (first: ' + ', '.join(first) + ')' if first else ''}; {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
