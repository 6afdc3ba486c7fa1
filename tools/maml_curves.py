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

A grid run in pieces over several sessions cannot count on the cache surviving until the end (it
lives in the data home, not the repository), so each Meta-Learning piece keeps its curves beside its
cells, and the final figure is drawn from those files::

    python tools/maml_curves.py --envs Hopper --folds joint,length \
        --curves leaderboards/mini/pieces/curves/Hopper-maml-joint-length.json      # after a piece
    python tools/maml_curves.py --from leaderboards/mini/pieces/curves/*.json --out leaderboards/mini
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from fsbench import pretrain_cache
from fsbench.cells import units_of
from fsbench.paths import data_home
from fsbench.runner import PretrainJob, RunConfig, describe_method, plan
from fsbench.store import Store
from fsbench.suite import get_suite


def entry_path(root: Path, suite: object, store: Store, job: PretrainJob, device: str = "cpu") -> Path:
    """The name the runner gives ``job``'s cache entry under ``root`` (``<key>.pkl``; its payload, sidecar
    and ``<key>.d`` directory sit beside it): the job and the sha256 of the data it reads."""
    return root / f"{job.cache_name(store.dataset_hash(units_of(suite, [job])), device)}.pkl"  # type: ignore[arg-type]


def cache_entries(method: str, suite_name: str, seeds: int, overrides: dict[str, str], device: str = "cpu",
                  envs: set[str] | None = None, folds: set[str] | None = None) -> list[tuple[PretrainJob, Path | None]]:
    """Every pretraining ``method`` does in a ``seeds``-seed grid over the suite (optionally only some envs /
    folds), with its entry in the data home's pretrained cache (None where there is no usable one).

    A cache entry's name hashes the data of its job (:attr:`fsbench.runner.RunPlan.job_data`); stores
    written before that hashed the data of the whole run, so a grid run in one piece and one run per
    env (``--envs E``) named their entries differently: all three names are looked up.
    """
    suite = get_suite(suite_name)
    store = Store(suite)
    desc = describe_method(method, overrides, None)
    if desc.error:
        raise SystemExit(desc.error)
    methods = {method: (True, desc.config_hash)}
    root = data_home() / "pretrained" / suite.name / method

    def run_hash(envs: tuple[str, ...] | None) -> str:  # the older whole-run names
        config = RunConfig(methods=(method,), suite=suite_name, seeds=seeds, envs=envs)
        return store.dataset_hash(units_of(suite, plan(suite, config, methods)))

    whole = run_hash(None)
    older = {env: [whole, run_hash((env,))] for env in suite.envs}  # the suite in one run, or this env alone
    out: list[tuple[PretrainJob, Path | None]] = []
    for job in plan(suite, RunConfig(methods=(method,), suite=suite_name, seeds=seeds), methods):
        if (envs and job.env not in envs) or (folds and job.fold not in folds):
            continue
        paths = [entry_path(root, suite, store, job, device),
                 *(root / f"{job.cache_name(h, device)}.pkl" for h in older[job.env])]
        found = next((p for p in paths if pretrain_cache.usable(p, name=method, config_hash=desc.config_hash)), None)
        if found is None:
            print(f"missing: {method} {job.env} fold {job.fold} seed {job.seed} (cache keys {', '.join(p.stem for p in paths)})")
        out.append((job, found))
    return out


def curves(suite_name: str, seeds: int, overrides: dict[str, str], device: str = "cpu",
           envs: set[str] | None = None, folds: set[str] | None = None) -> list[dict]:
    """The curve of every MAML pretraining of a ``seeds``-seed grid over the suite, from the cache
    (:func:`cache_entries`)."""
    desc = describe_method("maml", overrides, None)
    out = []
    for job, path in cache_entries("maml", suite_name, seeds, overrides, device, envs, folds):
        if path is None:
            continue
        curve = pretrain_cache.load(path, name="maml", config_hash=desc.config_hash).meta_curve
        out.append({"env": job.env, "fold": job.fold, "seed": job.seed, "train_variants": list(job.train_variants),
                    "steps": curve.steps, "best_step": curve.best_step, "val_shots": curve.val_shots,
                    "val_steps": curve.val_steps, "val_losses": curve.val_losses, "train_losses": curve.train_losses})
    return out


def from_files(paths: list[Path]) -> list[dict]:
    """Curves from files written by ``--curves`` (one per piece), sorted by (env, fold, seed); the same
    (env, fold, seed) in two files must be the same curve."""
    seen: dict[tuple[str, str, int], dict] = {}
    for path in paths:
        for c in json.loads(path.read_text()):
            key = (c["env"], c["fold"], int(c["seed"]))
            if key in seen and seen[key] != c:
                raise SystemExit(f"{path}: {key} differs from an earlier file's curve: pieces of two runs")
            seen[key] = c
    return [seen[k] for k in sorted(seen)]


def _marks(rows: list[dict]) -> list[int]:
    """The steps the table shows: every 500 up to protocol 1's 2000, then 2000 apart up to the longest run."""
    longest = max(c["steps"] for c in rows)
    return [0, 500, 1000, 1500, 2000] if longest <= 2000 else [0, 500, 1000, 2000, *range(4000, longest + 1, 2000)]


def mean_val(c: dict) -> np.ndarray:
    """The validation loss of each validation of curve ``c``, averaged over the validated K."""
    return np.asarray(c["val_losses"], dtype=np.float64).mean(axis=1)


def table(rows: list[dict]) -> str:
    marks = _marks(rows)
    lines = ["| env | fold | seed | steps run | kept step | " + " | ".join(f"val @ {m}" for m in marks)
             + " | change over the last 500 steps |", "|" + "---|" * (6 + len(marks))]
    for c in rows:
        val, steps = mean_val(c), np.asarray(c["val_steps"])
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
            ax.plot(c["val_steps"], mean_val(c), lw=1, label=f"{c['fold']} s{c['seed']}")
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


def _names(text: str | None) -> set[str] | None:
    return set(text.split(",")) if text else None


def overrides(items: list[str] | None, method: str = "maml") -> dict[str, str]:
    """``--method-config`` items (``KEY=VALUE`` or ``METHOD.KEY=VALUE``) as ``fsbench run`` reads them, so
    the same items give the same config hash (and so the same cache entries)."""
    import click

    from fsbench.cli.run import _method_config

    try:
        return _method_config(tuple(items or ()), (method,)).get(method, {})
    except click.BadParameter as exc:
        raise SystemExit(f"--method-config: {exc.message}") from exc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="mini")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", type=Path, help="write maml_curves.{json,md,png,svg} here")
    ap.add_argument("--curves", type=Path, help="write only the curves JSON to this file (one grid piece)")
    ap.add_argument("--envs", help="comma-separated envs to read from the cache (default: all)")
    ap.add_argument("--folds", help="comma-separated folds (categories) to read from the cache (default: all)")
    ap.add_argument("--from", dest="sources", type=Path, nargs="+", help="read curves from --curves files, not the cache")
    ap.add_argument("--method-config", action="append", metavar="KEY=VALUE",
                    help="the run's --method-config (its pretrainings are cached under that config's hash)")
    args = ap.parse_args()
    if (args.out is None) == (args.curves is None):
        raise SystemExit("give one of --out (the leaderboard's files) and --curves (one piece's JSON)")
    if args.sources:
        rows = from_files(args.sources)
    else:
        rows = curves(args.suite, args.seeds, overrides(args.method_config), envs=_names(args.envs), folds=_names(args.folds))
    if not rows:
        raise SystemExit(f"no MAML pretraining of suite {args.suite} in {data_home() / 'pretrained'}: run the grid first")
    if args.curves is not None:
        args.curves.parent.mkdir(parents=True, exist_ok=True)
        args.curves.write_text(json.dumps(rows) + "\n")
        print(table(rows))
        return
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
