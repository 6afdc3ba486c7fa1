"""The reference grid's Meta-Learning curves: how far each (env, fold, seed) meta-training got.

MAML keeps its meta-training curve in the pretrained state (``fsbench_methods.maml.MetaCurve``: the
train loss per meta-step, the meta-validation loss per validation and K, the kept step and the steps
run). This reads the pretrained-method cache of a finished ``fsbench run`` (checksummed safetensors,
loaded through :func:`fsbench.pretrain_cache.load`: no unpickling) and writes, for the committed
reference leaderboard,

- ``maml_curves.json``: every curve, keyed by env, fold and seed;
- ``maml_curves.md``: one row per pretraining (steps run, kept step, validation loss at a few
  steps, its relative change over the last 500 steps: near 0 means converged, negative means it was
  still falling when the cap stopped it);
- ``maml_curves.png`` / ``.svg`` (with ``fsbench[plots]``): validation loss vs meta-step, one panel
  per env, one line per fold and seed.

    python tools/maml_curves.py --out leaderboards/mini      # after the reference grid ran
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from fsbench import pretrain_cache
from fsbench.cells import units_of
from fsbench.paths import data_home
from fsbench.runner import RunConfig, describe_method, plan
from fsbench.store import Store
from fsbench.suite import get_suite


def curves(suite_name: str, seeds: int, overrides: dict[str, str], device: str = "cpu") -> list[dict]:
    """The curve of every MAML pretraining of a ``seeds``-seed grid over the suite, from the cache.

    A cache entry's name hashes the data of its job (:attr:`fsbench.runner.RunPlan.job_data`); stores
    written before that hashed the data of the whole run, so a grid run in one piece and one run per
    env (``--envs E``) named their entries differently: all three names are looked up.
    """
    suite = get_suite(suite_name)
    store = Store(suite)
    desc = describe_method("maml", overrides, None)
    if desc.error:
        raise SystemExit(desc.error)
    methods = {"maml": (True, desc.config_hash)}
    root = data_home() / "pretrained" / suite.name / "maml"

    def run_hash(envs: tuple[str, ...] | None) -> str:  # the older whole-run names
        config = RunConfig(methods=("maml",), suite=suite_name, seeds=seeds, envs=envs)
        return store.dataset_hash(units_of(suite, plan(suite, config, methods)))

    whole = run_hash(None)
    older = {env: [whole, run_hash((env,))] for env in suite.envs}  # the suite in one run, or this env alone
    out = []
    for job in plan(suite, RunConfig(methods=("maml",), suite=suite_name, seeds=seeds), methods):
        hashes = [store.dataset_hash(units_of(suite, [job])), *older[job.env]]
        paths = [root / f"{job.cache_name(h, device)}.pkl" for h in hashes]
        path = next((p for p in paths if pretrain_cache.usable(p, name="maml", config_hash=desc.config_hash)), None)
        if path is None:
            print(f"missing: {job.env} fold {job.fold} seed {job.seed} ({', '.join(p.name for p in paths)})")
            continue
        curve = pretrain_cache.load(path, name="maml", config_hash=desc.config_hash).meta_curve
        out.append({"env": job.env, "fold": job.fold, "seed": job.seed, "train_variants": list(job.train_variants),
                    "steps": curve.steps, "best_step": curve.best_step, "val_shots": curve.val_shots,
                    "val_steps": curve.val_steps, "val_losses": curve.val_losses, "train_losses": curve.train_losses})
    return out


def _mean_val(c: dict) -> np.ndarray:
    return np.asarray(c["val_losses"], dtype=np.float64).mean(axis=1)


def table(rows: list[dict]) -> str:
    marks = [0, 500, 1000, 1500, 2000]
    lines = ["| env | fold | seed | steps run | kept step | " + " | ".join(f"val @ {m}" for m in marks)
             + " | change over the last 500 steps |", "|" + "---|" * (6 + len(marks))]
    for c in rows:
        val, steps = _mean_val(c), np.asarray(c["val_steps"])
        at = [f"{val[steps == m][0]:.4f}" if (steps == m).any() else "" for m in marks]
        last = steps[-1]
        before = val[steps <= last - 500]
        change = f"{val[-1] / before[-1] - 1:+.1%}" if len(before) else ""
        lines.append(f"| {c['env']} | {c['fold']} | {c['seed']} | {c['steps']} | {c['best_step']} | " + " | ".join(at)
                     + f" | {change} |")
    return "\n".join(lines) + "\n"


def figure(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({c["env"] for c in rows})
    fig, axes = plt.subplots(1, len(envs), figsize=(4.2 * len(envs), 3.4), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=True):
        for c in (c for c in rows if c["env"] == env):
            ax.plot(c["val_steps"], _mean_val(c), lw=1, label=f"{c['fold']} s{c['seed']}")
        ax.set_yscale("log")
        ax.set_title(f"{env}: MAML meta-validation loss")
        ax.set_xlabel("meta-step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    axes[0][0].set_ylabel("post-inner-step query MSE (K = 1, 10)")
    fig.tight_layout()
    for ext in ("png", "svg"):
        fig.savefig(out / f"maml_curves.{ext}", dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="mini")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    rows = curves(args.suite, args.seeds, {})
    if not rows:
        raise SystemExit(f"no MAML pretraining of suite {args.suite} in {data_home() / 'pretrained'}: run the grid first")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "maml_curves.json").write_text(json.dumps(rows) + "\n")
    md = table(rows)
    (args.out / "maml_curves.md").write_text(
        "# Meta-Learning curves of the reference grid\n\n<!-- Generated by `python tools/maml_curves.py`; do not edit. -->\n\n"
        "Validation loss: MAML's stopping-rule proxy (post-inner-step query MSE on held-out trajectories of the "
        "training-fold variants, mean of K = 1 and K = 10). The plateau rule stops after 6 validations (600 steps) "
        "without a 0.5 % improvement; the cap is `meta_iterations`.\n\n" + md
        + "\n![MAML meta-validation curves](maml_curves.png)\n")
    print(md)
    try:
        figure(rows, args.out)
    except ImportError:
        print("matplotlib is missing (pip install 'fsbench[plots]'): no figure")


if __name__ == "__main__":
    main()
