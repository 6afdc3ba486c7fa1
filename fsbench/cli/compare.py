"""``fsbench compare``: paired comparison of two result sets without rerunning; fails on a regression.

The offline counterpart of the regression gate: every (method, env, shots) both sets hold is compared
by paired bootstrap intervals (:mod:`fsbench.stats`), and the command exits 1 when a checked method's
loss in NEW is higher than in BASE beyond its interval.
"""

from __future__ import annotations

import json
from pathlib import Path

import click
from tabulate import tabulate  # type: ignore[import-untyped]

from fsbench.errors import FsbenchError


@click.command("compare")
@click.argument("base", type=click.Path(path_type=Path, dir_okay=False))
@click.argument("new", type=click.Path(path_type=Path, dir_okay=False))
@click.option("--method", "methods", multiple=True,
              help="Fail only when one of these methods got worse (repeatable; default: every method).")
@click.option("--tolerance", default=0.01, show_default=True, type=click.FloatRange(min=0.0),
              help="Relative slack: worse means the whole CI of the loss ratio NEW/BASE is above 1 + tolerance.")
@click.option("--reps", default=None, type=click.IntRange(min=100), help="Bootstrap replicates (default 2000).")
@click.option("--seed", default=None, type=int, help="Bootstrap seed (default 0).")
@click.option("--format", "fmt", type=click.Choice(["md", "json"]), default="md", show_default=True)
def compare(base: Path, new: Path, methods: tuple[str, ...], tolerance: float, reps: int | None, seed: int | None,
            fmt: str) -> None:
    """Compare NEW with BASE (each a results store, cells.json or scores.json), paired per (variant, seed)."""
    from fsbench.leaderboard import format_interval
    from fsbench.report import load_results
    from fsbench.stats import DEFAULT_REPS, DEFAULT_SEED, compare_sources, regressed

    base_cells, _, base_kind = load_results(base)
    new_cells, _, new_kind = load_results(new)
    if methods:
        known = {c.key.method for c in base_cells} & {c.key.method for c in new_cells}
        missing = [m for m in methods if m not in known]
        if missing:
            raise FsbenchError(f"method {missing[0]!r} is not in both {base} and {new} "
                               f"(in both: {', '.join(sorted(known)) or 'none'})")
    if (base_kind == "scores") != (new_kind == "scores"):
        # a scores.json pairs seeds over variants: both sides must be at the same level
        raise FsbenchError(f"cannot pair {base} ({base_kind}) with {new} ({new_kind}): compare two scores.json files "
                           "or two per-cell result sets (store or cells.json)")
    comparisons = compare_sources(base_cells, new_cells, methods or None,
                                  reps=DEFAULT_REPS if reps is None else reps, seed=DEFAULT_SEED if seed is None else seed)
    if not comparisons:
        raise FsbenchError(f"{base} and {new} share no (method, env, shots) cells to compare")
    worse = [c for c in comparisons if regressed(c, tolerance)]
    if fmt == "json":
        click.echo(json.dumps({"tolerance": tolerance, "comparisons": [
            {**c.to_dict(), "worse": regressed(c, tolerance)} for c in comparisons]}, indent=1))
    else:
        body = [[c.a, c.env, c.shots, c.metric, f"{c.mean_b:.4g}", f"{c.mean_a:.4g}",
                 format_interval(*c.diff, digits=3), format_interval(*c.ratio, digits=3),
                 format_interval(*c.p_improvement, digits=2), c.n_pairs,
                 "WORSE" if regressed(c, tolerance) else "ok"] for c in comparisons]
        click.echo(tabulate(body, headers=["method", "env", "shots", "metric", "base", "new", "new - base [95 % CI]",
                                           "new / base [95 % CI]", "P(new < base)", "pairs", ""],
                            tablefmt="github", disable_numparse=True))
        level = sorted({c.level for c in comparisons})
        click.echo(f"\n{len(comparisons)} comparisons (paired per (variant, seed); resampled: {', '.join(level)}); "
                   f"{len(worse)} worse beyond their interval (ratio CI above 1 + {tolerance:g}).")
    if worse:
        for c in worse:
            click.echo(f"  worse: {c.a} {c.env} {c.shots}-shot: new/base {format_interval(*c.ratio, digits=3)}", err=True)
        raise SystemExit(1)
