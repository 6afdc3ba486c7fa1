"""Validation sweep of Multi-Task's pretraining batch size and weight decay, on training-fold data only.

The paper gives neither (App. "Multi-Task" names 50 epochs and lr 0.01 halved at epochs 25 and 37).
Choosing them on the evaluation queries would tune the baseline to the test set, so this sweep never
touches an evaluated variant: it takes one fold of one env (Hopper, held-out category ``mass``: its
evaluated variant is never loaded), and inside the fold's *training* variants holds one out
(``--validate``, default the friction variant) as a validation task. Multi-Task is pretrained on the
other training variants and scored with the evaluation protocol on the validation variant: K-shot
supports and queries drawn by :func:`fsbench.tasks.support_indices` / ``query_indices`` (seed 0),
K in ``--shots`` (default 0, 1, 10), the shared 20-epoch adaptation. The criterion is the geometric
mean of the query losses over the K (each K counts the same whatever its scale).

    python sweeps/multitask.py --out sweeps/multitask.json      # ~12 CPU-minutes on one core

prints one row per configuration and writes them (with the command and data hashes) as JSON.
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
from validation import env_spaces, pretrain_context, task_loss

import fsbench
from fsbench.method import TrainingTask, method_config
from fsbench.registry import load_method
from fsbench.store import Store
from fsbench.suite import get_suite
from fsbench.tasks import TaskKey, folds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="Hopper")
    ap.add_argument("--fold", default="mass", help="held-out category whose evaluated variants are never loaded")
    ap.add_argument("--validate", default="friction", help="category of the training variant held out for validation")
    ap.add_argument("--shots", default="0,1,10")
    ap.add_argument("--batch-sizes", default="256,1024,4096")
    ap.add_argument("--weight-decays", default="0,1e-5,1e-4")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as the runner's workers do (fsbench.runner.worker_torch_settings)

    suite = get_suite("mini")
    store = Store(suite)
    fold = next(f for f in folds(suite, args.env) if f.category == args.fold)
    held = [v for v in fold.train if v.category == args.validate]
    if len(held) != 1:
        sys.exit(f"--validate {args.validate}: the fold's training variants are {[v.key for v in fold.train]}")
    val, train = held[0], [v for v in fold.train if v.category != args.validate]
    tasks = [TrainingTask(v.key, v.category, store.load_trajectories(suite.unit(v.key))) for v in train]
    val_traj = store.load_trajectories(suite.unit(val.key))
    spaces = env_spaces(args.env)
    cls = load_method("multitask")
    shots = [int(k) for k in args.shots.split(",")]
    print(f"Multi-Task validation sweep: {args.env}, fold {args.fold} (never loaded: {[v.key for v in fold.test]}); "
          f"pretrain on {[v.key for v in train]}, validate on {val.key}, K = {shots}", flush=True)
    rows: list[dict] = []
    header = {"command": "python " + " ".join(sys.argv), "fsbench": fsbench.__version__, "machine": platform.platform(),
              "env": args.env, "fold": args.fold, "pretrain_variants": [v.key for v in train],
              "validation_variant": val.key, "shots": shots, "seed": args.seed}
    if args.out and args.out.exists():  # resume: keep the rows of an interrupted sweep with the same setup
        old = json.loads(args.out.read_text())
        if all(old.get(k) == header[k] for k in ("env", "fold", "pretrain_variants", "validation_variant", "shots", "seed")):
            rows = old["rows"]
    done = {(r["pretrain_batch_size"], r["pretrain_weight_decay"]) for r in rows}
    for bs, wd in itertools.product(args.batch_sizes.split(","), args.weight_decays.split(",")):
        if (int(bs), float(wd)) in done:
            continue
        # protocol 1's optimiser and adaptation (the committed rows'); only the pretraining batch and
        # weight decay vary between rows
        overrides = {"pretrain_batch_size": bs, "pretrain_weight_decay": wd, "pretrain_fused_adam": "false",
                     "adapt_batch_size": "256", "adapt_fused_adam": "false"}
        method = cls(method_config(cls, overrides))
        ctx = pretrain_context(suite.name, args.env, store, spaces, fold=args.fold, seed=args.seed,
                               training_tasks=lambda: list(tasks))
        t0 = time.perf_counter()
        method.pretrain(ctx)
        pretrain_s = time.perf_counter() - t0
        losses = {}
        for k in shots:
            losses[k] = task_loss(method, val_traj, TaskKey(suite.name, val.key, k, args.seed), spaces)
        score = float(np.exp(np.mean(np.log(list(losses.values())))))
        rows.append({"pretrain_batch_size": int(bs), "pretrain_weight_decay": float(wd), "pretrain_s": pretrain_s,
                     "final_train_loss": method.pretrain_result.losses[-1],
                     "validation_loss": {str(k): v for k, v in losses.items()}, "geomean": score})
        print(f"batch {bs:>5} wd {wd:>6}: " + "  ".join(f"K={k} {v:.5f}" for k, v in losses.items())
              + f"  geomean {score:.5f}  (train loss {method.pretrain_result.losses[-1]:.5f}, {pretrain_s:.0f} s)",
              flush=True)
        if args.out:  # after every row, so an interrupted sweep keeps what it measured
            best = min(rows, key=lambda r: r["geomean"])
            args.out.write_text(json.dumps({**header, "rows": rows, "best": best}, indent=1) + "\n")
    best = min(rows, key=lambda r: r["geomean"])
    print(f"best: batch {best['pretrain_batch_size']} weight decay {best['pretrain_weight_decay']}")


if __name__ == "__main__":
    main()
