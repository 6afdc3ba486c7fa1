"""How far the reference Meta-Learning is from converged: a longer-capped rerun against the grid's cells.

Protocol 2's first grid capped MAML at ``meta_iterations = 8000`` meta-steps and most of its 33
pretrainings were still improving there; the eight checks this tool made (``leaderboards/mini/maml_cap16000.json``,
2026-12-24, against that grid's cells) led to the grid's rerun with a cap of 20000, the default since, where
the plateau rule stopped all 33. It still serves any cap against the committed grid. This compares a rerun of one
(env, fold, seed) with a higher cap, so that the plateau rule (``Plateau`` in ``fsbench_methods.maml``)
decides, against the committed grid:

- the meta-validation curve (the stopping rule's proxy on training-fold data) of the rerun, from the
  pretrained-method cache (:func:`maml_curves.curves`), next to the committed curve of the same
  pretraining;
- the evaluated cells, paired: the same seed gives the same support and query, so the ratio
  rerun / grid isolates the longer meta-training;
- with several seeds in a rerun's store, per shots the seeds' mean loss of the grid and of the rerun,
  next to the grid's Fine-Tuning on the same cells (the Meta-Learning / Fine-Tuning ratio the README
  compares, before and after converging).

    fsbench run --method maml --envs Hopper --variants Hopper/massinc-200-torsogeom --shots 0,1,10,25,50 \\
        --seeds 1 --episodes 5 --method-config meta_iterations=16000 --results hopper-mass-16k.sqlite
    python tools/maml_cap_check.py --cap 16000 --run Hopper mass hopper-mass-16k.sqlite \\
        --out leaderboards/mini/maml_cap16000.json

``--seeds 3`` instead reruns seeds 0-2 (a store that has seed 0's cells already skips them). It reads the
cache of the data home the run used (``FSBENCH_HOME``) and prints Markdown tables; the JSON has one
record per (env, fold, seed).
"""

from __future__ import annotations

import argparse
import csv
import json
import sqlite3
import statistics
import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
REPO = TOOLS.parent
sys.path.insert(0, str(TOOLS))

import maml_curves  # tools/ is on sys.path (not a package)


def mean_val(curve: dict, step: int) -> float | None:
    """The validation loss (mean over the validated K) at ``step``, or None if not validated there."""
    steps = curve["val_steps"]
    return float(maml_curves.mean_val(curve)[steps.index(step)]) if step in steps else None


def _cell(grid: list[dict], method: str, env: str, variant: str, seed: int, shots: int) -> dict:
    """The committed grid's cell of ``method`` (exactly one)."""
    (g,) = [r for r in grid if r["method"] == method and r["env"] == env and r["variant"] == variant
            and int(r["seed"]) == seed and int(r["shots"]) == shots]
    return g


def _record(env: str, fold: str, new: dict, old: dict, cap: int, grid: list[dict], rows: list[tuple]) -> dict:
    """One rerun pretraining (env, fold, seed) against the grid's: its curve and its cells, paired; prints both."""
    marks = [s for s in range(2000, cap + 1, 2000) if mean_val(new, s) is not None]
    print(f"\n{env}, fold {fold}, seed {new['seed']}: cap {cap} ran {new['steps']} steps, kept step "
          f"{new['best_step']} (grid: {old['steps']} steps, kept {old['best_step']})")
    print("validation loss: " + ", ".join(f"{s}: {mean_val(new, s):.5f}" for s in marks)
          + f"; at the kept step {mean_val(new, new['best_step']):.5f}"
          + f" (grid at its kept step {mean_val(old, old['best_step']):.5f})")
    print("\n| variant | shots | grid query MSE | rerun | rerun / grid | grid return | rerun return |\n|---|---|---|---|---|---|---|")
    cells = []
    for variant, seed, shots, loss, reward in sorted(rows, key=lambda r: (r[0], r[2])):
        g = _cell(grid, "maml", env, variant, seed, shots)
        gl, gr = float(g["query_loss"]), float(g["reward"]) if g["reward"] else None
        cells.append({"variant": variant, "seed": seed, "shots": shots, "grid_loss": gl, "loss": loss,
                      "ratio": loss / gl, "grid_reward": gr, "reward": reward})
        print(f"| {variant} | {shots} | {gl:.5g} | {loss:.5g} | {loss / gl:.3f} | "
              f"{'' if gr is None else f'{gr:.0f}'} | {'' if reward is None else f'{reward:.0f}'} |")
    return {"env": env, "fold": fold, "seed": new["seed"], "cap": cap, "steps": new["steps"],
            "best_step": new["best_step"], "val_steps": new["val_steps"], "val_losses": new["val_losses"],
            "grid_steps": old["steps"], "grid_best_step": old["best_step"], "cells": cells}


def _summary(env: str, fold: str, records: list[dict], grid: list[dict]) -> str:
    """Over the seeds of one (env, fold): per shots, the mean query loss of the grid's and the rerun's
    cells, their ratio and the per-seed ratios, next to Fine-Tuning's mean on the same cells (the grid's;
    same seeds, so the same supports and queries): the Meta-Learning / Fine-Tuning ratio before and after."""
    seeds = [r["seed"] for r in records]
    variants = {c["variant"] for r in records for c in r["cells"]}
    lines = [f"\n{env}, fold {fold}, seeds {', '.join(map(str, seeds))} ({len(variants)} variant(s)):",
             "\n| shots | grid MAML | rerun MAML | rerun / grid (per seed) | Fine-Tuning | grid MAML / FT | rerun MAML / FT |",
             "|---|---|---|---|---|---|---|"]
    for shots in sorted({c["shots"] for r in records for c in r["cells"]}):
        cells = [c for r in records for c in r["cells"] if c["shots"] == shots]
        ft = [_cell(grid, "finetune", env, c["variant"], c["seed"], shots)["query_loss"] for c in cells]
        old, new, fine = (statistics.fmean(float(x) for x in v) for v in ([c["grid_loss"] for c in cells],
                                                                          [c["loss"] for c in cells], ft))
        per_seed = ", ".join(f"{c['ratio']:.3f}" for c in cells)
        lines.append(f"| {shots} | {old:.5g} | {new:.5g} | {new / old:.3f} ({per_seed}) | {fine:.5g} | "
                     f"{old / fine:.3f} | {new / fine:.3f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cap", type=int, required=True, help="the rerun's meta_iterations")
    ap.add_argument("--run", nargs=3, action="append", metavar=("ENV", "FOLD", "RESULTS"), required=True,
                    help="a rerun: env, fold (category) and its results store (one evaluated variant, any seeds)")
    ap.add_argument("--grid", type=Path, default=REPO / "leaderboards" / "mini")
    ap.add_argument("--out", type=Path, help="write the curves and paired cells as JSON")
    args = ap.parse_args()
    grid = [r for r in csv.DictReader((args.grid / "cells.csv").open()) if r["status"] == "ok"]
    committed = {(c["env"], c["fold"], int(c["seed"])): c for c in json.loads((args.grid / "maml_curves.json").read_text())}
    out = []
    for env, fold, results in args.run:
        with sqlite3.connect(results) as con:
            rows = list(con.execute("select variant, seed, shots, query_loss, reward from cells "
                                    "where status = 'ok' and method = 'maml' and env = ? and fold = ?", (env, fold)))
        seeds = sorted({seed for _, seed, *_ in rows})
        reruns = {c["seed"]: c for c in maml_curves.curves("mini", max(seeds) + 1, {"meta_iterations": str(args.cap)},
                                                           envs={env}, folds={fold}) if c["seed"] in seeds}
        missing = [s for s in seeds if s not in reruns]
        if missing:
            raise SystemExit(f"{env} fold {fold}: no cached cap-{args.cap} pretraining of seed(s) {missing} in the "
                             f"data home (FSBENCH_HOME): run this with the data home the rerun used")
        records = [_record(env, fold, reruns[seed], committed[(env, fold, seed)], args.cap, grid,
                           [r for r in rows if r[1] == seed]) for seed in seeds]
        out += records
        if len(records) > 1:
            print(_summary(env, fold, records, grid))
    if args.out:
        args.out.write_text(json.dumps(out, indent=1) + "\n")
        print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
