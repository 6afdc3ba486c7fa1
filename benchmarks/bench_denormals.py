"""Why the runner flushes denormals: a Multi-Task-shaped fit with and without ``torch.set_flush_denormal``.

Multi-Task pretrains with Adam at lr 0.01 and weight decay 1e-5 for thousands of steps. Weight decay
pulls the weights of dead ReLU units towards zero, into the float32 denormal range (below ~1.2e-38),
and MKL's sgemm is several times slower on denormal operands, so the fit slows down as it goes.
:func:`fsbench.runner.worker_torch_settings` (used by every runner task) flushes them to zero.

This script runs the same fit (same data, init and minibatch order) twice, in fresh subprocesses so
the process-wide flag cannot leak, and prints the samples/s of every block of Adam steps and the
number of denormal weights. It spells out the minibatch loop instead of calling
:func:`fsbench.training.fit` because the slowdown builds up *within* one optimizer run, and ``fit``
reports nothing until it returns:

    python benchmarks/bench_denormals.py --samples 100000 --steps 6000

Data: the pooled trajectories of mini's Hopper joint, length and friction variants (a Multi-Task
fold's training data; the first run regenerates them from the shipped policies, ~30 s each), cut to
``--samples``. Wall-clock; noisy on a loaded machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

VARIANTS = ("Hopper/jointdec-50-thighjoint", "Hopper/lengthdec-50-footgeom", "Hopper/frictiondec-50-footgeom")


def child(flush: bool, samples: int, steps: int, block: int) -> None:
    import numpy as np
    import torch
    from torch import nn

    from fsbench.policy import PolicyNetwork
    from fsbench.runner import ensure_data
    from fsbench.store import Store
    from fsbench.suite import get_suite

    torch.set_num_threads(1)
    if flush:
        torch.set_flush_denormal(True)
    suite = get_suite("mini")
    store = Store(suite)
    units = [suite.unit(k) for k in VARIANTS]
    ensure_data(store, units, workers=1, progress=False)
    flats = [store.load_trajectories(u).flat() for u in units]
    x = torch.as_tensor(np.concatenate([o for o, _ in flats]))[:samples]
    y = torch.as_tensor(np.concatenate([a for _, a in flats]))[:samples]
    net = PolicyNetwork(x.shape[1], y.shape[1])
    net.reset_glorot(torch.Generator().manual_seed(0))
    opt = torch.optim.Adam(net.parameters(), lr=0.01, weight_decay=1e-5)  # Multi-Task's pretraining
    gen = torch.Generator().manual_seed(0)
    step, t = 0, time.perf_counter()
    while step < steps:
        order = torch.randperm(len(x), generator=gen)
        for start in range(0, len(x), 1024):
            idx = order[start:start + 1024]
            loss = nn.functional.mse_loss(net(x[idx]), y[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            if step % block == 0:
                dt, t = time.perf_counter() - t, time.perf_counter()
                denormal = sum(int(((p.abs() < 1.1754944e-38) & (p != 0)).sum()) for p in net.parameters())
                print(json.dumps({"step": step, "samples_per_s": block * 1024 / dt, "loss": float(loss),
                                  "denormal_weights": denormal}), flush=True)
            if step >= steps:
                break


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--steps", type=int, default=6000, help="Adam steps of batch 1024")
    ap.add_argument("--block", type=int, default=1000, help="report every this many steps")
    ap.add_argument("--child", choices=["flush", "noflush"], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child == "flush", args.samples, args.steps, args.block)
        return
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; {args.samples} samples, batch 1024, "
          f"lr 0.01, weight decay 1e-5, {args.steps} steps")
    for mode in ("noflush", "flush"):
        proc = subprocess.run([sys.executable, __file__, "--child", mode, "--samples", str(args.samples),
                               "--steps", str(args.steps), "--block", str(args.block)],
                              capture_output=True, text=True, check=True)
        for line in proc.stdout.splitlines():
            r = json.loads(line)
            print(f"{mode:8s} step {r['step']:6d}: {r['samples_per_s']:8.0f} samples/s, loss {r['loss']:.4f}, "
                  f"{r['denormal_weights']} denormal weights")


if __name__ == "__main__":
    main()
