"""Validation sweep of the adaptation minibatch size, on training-only variants (never evaluated).

The paper's adaptation protocol (Setup: 20 epochs, Adam lr 1e-3 halved at 50 % and 75 %, weight decay
1e-5) gives no batch size; protocol 1 used 256 (this sweep chose 8 for protocol 2), and the README's sensitivity check shows the choice
matters (Fine-Tuning's 1-shot loss falls by 40 % at 64). That check ran on evaluation queries, so it
cannot choose. The suite's training-only variants (``Suite.training_variants``, issue #14) are never
evaluated, no task or query of the leaderboard is drawn from them, so they are where a protocol
choice can be made: this sweep adapts the methods that need no fold pretraining (Fine-Tuning from the
env's base SAC policy, Scratch from a fresh Glorot network; ``--methods``) on K-shot supports of
every training-only variant of ``--env`` (drawn by :func:`fsbench.tasks.support_indices`, as the
runner draws them, but for variants the runner never evaluates) and scores them on the rest of the
variant's trajectories (:func:`fsbench.tasks.query_indices`). Criterion: per batch size, the
geometric mean of the query losses over methods, variants, K and seeds (every task counts the same
whatever its scale), and per K the paired ratio to 256.

    python sweeps/adaptation.py --env HalfCheetah --out sweeps/adaptation-HalfCheetah.json

All of a row's tasks are adapted together (:func:`validation.task_losses`, the runner's batched path,
bitwise its one-task path). Needs the env's training-only variants in the suite (``training_variants`` active in ``mini.toml``)
and their policies built or shipped; their rollouts are regenerated on first use (~20 s each). Rows
are written after every (method, batch size) and an interrupted sweep resumes from ``--out``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from validation import env_spaces, pretrain_context, task_losses

import fsbench
from fsbench.method import method_config
from fsbench.provenance import sha256_json
from fsbench.registry import load_method
from fsbench.store import Store
from fsbench.suite import get_suite
from fsbench.tasks import TaskKey

FULL = 1 << 30
"""``--batch-sizes full``: one minibatch holds the whole support (one Adam step per epoch)."""


def geomean(values: list[float]) -> float:
    return float(np.exp(np.mean(np.log(values))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="mini")
    ap.add_argument("--env", default="HalfCheetah")
    ap.add_argument("--methods", default="finetune,scratch")
    ap.add_argument("--shots", default="1,10,50")
    ap.add_argument("--batch-sizes", default="64,128,256,full")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--only", action="append", default=[], help="ENV/VARIANT (repeatable): these training-only "
                    "variants instead of all of the env's")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as the runner's workers do (fsbench.runner.worker_torch_settings)

    suite = get_suite(args.suite)
    store = Store(suite)
    variants = [v for v in suite.training_variants_of(args.env) if not args.only or v.key in args.only]
    if not variants:
        sys.exit(f"suite {suite.name} has no training-only variants of {args.env} (is `training_variants` active?)")
    shots, seeds = [int(k) for k in args.shots.split(",")], [int(s) for s in args.seeds.split(",")]
    sizes = [FULL if b == "full" else int(b) for b in args.batch_sizes.split(",")]
    spaces = env_spaces(args.env)
    print(f"adaptation batch-size sweep: {args.env}, {len(variants)} training-only variants, K = {shots}, "
          f"seeds {seeds}, methods {args.methods}", flush=True)
    trajectories = {v.key: fsbench.load_trajectories(suite, v.key) for v in variants}  # regenerated on first use
    header = {"command": "python " + " ".join(sys.argv), "fsbench": fsbench.__version__, "machine": platform.platform(),
              "suite": suite.name, "env": args.env, "variants": [v.key for v in variants], "shots": shots,
              "seeds": seeds, "manifests": {v.key: sha256_json(store.manifest(suite.unit(v.key))) for v in variants}}
    rows: list[dict] = []
    if args.out and args.out.exists():  # resume: keep the rows of an interrupted sweep with the same setup
        old = json.loads(args.out.read_text())
        if all(old.get(k) == header[k] for k in ("suite", "env", "variants", "shots", "seeds", "manifests")):
            rows = old["rows"]
    done = {(r["method"], r["batch_size"]) for r in rows}
    for name, bs in itertools.product(args.methods.split(","), sizes):
        if (name, bs) in done:
            continue
        cls = load_method(name)
        # the default Adam, as when the committed rows were measured (protocol 1's optimiser; only the
        # batch size varies between rows)
        method = cls(method_config(cls, {"adapt_batch_size": str(bs), "adapt_fused_adam": "false"}))
        method.pretrain(pretrain_context(suite.name, args.env, store, spaces, fold=None, seed=0))
        t0 = time.process_time()
        tasks = [TaskKey(suite.name, v.key, k, seed) for v, k, seed in itertools.product(variants, shots, seeds)]
        # adapted together, as the runner's batched cells (bitwise the one-task path: sweeps/validation.py)
        scores = task_losses(method, [trajectories[t.variant] for t in tasks], tasks, spaces)
        losses = {f"{t.variant}|{t.shots}|{t.seed}": x for t, x in zip(tasks, scores, strict=True)}
        per_k = {str(k): geomean([x for key, x in losses.items() if key.split("|")[1] == str(k)]) for k in shots}
        row = {"method": name, "batch_size": bs, "cpu_s": time.process_time() - t0, "losses": losses,
               "geomean_per_k": per_k, "geomean": geomean(list(losses.values()))}
        rows.append(row)
        label = "full" if bs == FULL else bs
        print(f"{name:>9} batch {label:>5}: " + "  ".join(f"K={k} {v:.5f}" for k, v in per_k.items())
              + f"  geomean {row['geomean']:.5f}  ({row['cpu_s']:.0f} CPU-s)", flush=True)
        if args.out:  # after every row, so an interrupted sweep keeps what it measured
            args.out.write_text(json.dumps({**header, "rows": rows}, indent=1) + "\n")
    summary(rows, shots)


def summary(rows: list[dict], shots: list[int]) -> None:
    """Per batch size: the geomean over every method's tasks, and per K the paired ratio to batch 256."""
    by_size: dict[int, list[dict]] = {}
    for r in rows:
        by_size.setdefault(r["batch_size"], []).append(r)
    ref = {r["method"]: r for r in by_size.get(256, [])}
    print("batch | geomean over methods, variants, K, seeds | paired ratio to 256 per K (geomean)")
    for bs, rs in sorted(by_size.items()):
        allv = [x for r in rs for x in r["losses"].values()]
        ratios = []
        for k in shots:
            pairs = [x / ref[r["method"]]["losses"][key] for r in rs if r["method"] in ref
                     for key, x in r["losses"].items() if key.split("|")[1] == str(k)]
            ratios.append(f"K={k} {geomean(pairs):.3f}" if pairs else f"K={k} -")
        print(f"{'full' if bs == FULL else bs} | {geomean(allv):.5f} | " + "  ".join(ratios))


if __name__ == "__main__":
    main()
