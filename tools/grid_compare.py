"""Old vs new reference numbers, per method, env and shots, on the cells both hold: the README's tables.

When the reference grid is rerun (a new protocol, bigger folds), the README and the closing notes
report, per method, the mean query loss of every env and shot count before and after, and the overall
normalised loss (MSE / zero-action MSE, so envs do not mix scales). This prints those tables as
Markdown from any two results sources (``cells.json``, results store, ``scores.json``)::

    python tools/grid_compare.py OLD NEW                          # every method both hold
    python tools/grid_compare.py leaderboards/mini/cells.json leaderboards/mini/pieces/Hopper-maml-*.json
    python tools/grid_compare.py OLD NEW --methods maml,scratch --ratios

NEW may be several files (grid pieces), pooled. Each entry is ``old -> new``, the means over the
(variant, seed) cells both sides hold (so a partial NEW is compared on its own cells, never against the
old grid's other variants). **Bold**: the paired ratio new/old (:func:`fsbench.stats.compare_sources`,
geometric mean over the pairs, 95 % bootstrap CI, variants fixed, seeds and query trajectories
resampled) lies wholly below 1; *italics*: wholly above 1 (worse). ``--ratios`` adds the ratio and its CI
under each entry. The last row of each table is the normalised return (adapted / target, mean over the
same cells; no interval), where both sides measured rewards. A method whose cells are the same on both
sides, cell for cell (same cells, same query and trajectory losses, same returns: a rerun of other
methods kept it), gets one line instead of a table of 1.00s. Reads data without unpickling; writes
nothing.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

from fsbench.leaderboard import format_entry, format_interval
from fsbench.report import load_results
from fsbench.results import CellKey, CellResult
from fsbench.stats import OVERALL, Comparison, compare_sources

DIGITS = 4
LEGEND = ("Each entry is `old -> new`, the means over the (variant, seed) cells both grids hold. **Bold**: the "
          "paired ratio new/old (geometric mean over the pairs; in brackets its 95 % bootstrap CI, variants fixed, "
          "seeds and query trajectories resampled) lies wholly below 1; *italics*: wholly above 1. Per env the raw "
          "query MSE; overall the normalised query loss (MSE / zero-action MSE); the last row the normalised "
          "return (adapted / target), without interval.")
"""What the tables' entries mean, for a file that holds them (``tools/assemble_grid.py``'s ``changes.md``)."""


def fmt(value: float) -> str:
    """``value`` to :data:`DIGITS` significant digits, fixed-point, as the leaderboards print a mean."""
    return format_entry(value, 0.0, 0, DIGITS).split(" ")[0]


def mark(text: str, c: Comparison) -> str:
    """``text`` in bold when the ratio's CI is wholly below 1, in italics when wholly above."""
    low, high = c.ratio[1], c.ratio[2]
    if high < 1.0:
        return f"**{text}**"
    if low > 1.0:
        return f"*{text}*"
    return text


def return_means(old: Sequence[CellResult], new: Sequence[CellResult], method: str) -> dict[int, tuple[float, float]]:
    """Per shots: mean normalised reward (adapted / target) of ``method`` over the cells both sides hold."""
    def by_key(cells: Sequence[CellResult]) -> dict[tuple[str, str, int, int], float]:
        return {(c.key.env, c.key.variant, c.key.shots, c.key.seed): float(c.normalized_reward) for c in cells
                if c.key.method == method and c.status == "ok" and c.normalized_reward is not None}

    a, b = by_key(old), by_key(new)
    pooled: dict[int, list[tuple[float, float]]] = defaultdict(list)
    for key in sorted(set(a) & set(b)):
        pooled[key[2]].append((a[key], b[key]))
    return {s: (sum(p[0] for p in v) / len(v), sum(p[1] for p in v) / len(v)) for s, v in sorted(pooled.items())}


def _measured(c: CellResult) -> tuple[object, ...]:
    """What a cell measured: two cells with equal tuples agree on every number a table or the stats read."""
    return (c.status, c.query_loss, c.reward, c.target_reward, c.normalized_reward, c.zero_action_loss,
            c.random_reward, c.trajectory_losses, c.trajectory_zero_losses)


def unchanged_methods(old: Sequence[CellResult], new: Sequence[CellResult]) -> list[str]:
    """The methods both sides hold with the same cells measuring the same numbers (bit for bit)."""
    def by_method(cells: Sequence[CellResult]) -> dict[str, dict[tuple[CellKey, str | None], tuple[object, ...]]]:
        out: dict[str, dict[tuple[CellKey, str | None], tuple[object, ...]]] = defaultdict(dict)
        for c in cells:  # keyed with the config: a method run under two configs keeps both cells
            out[c.key.method][(c.key, c.config_hash)] = _measured(c)
        return out

    a, b = by_method(old), by_method(new)
    return sorted(m for m in set(a) & set(b) if a[m] == b[m])


def tables(old: Sequence[CellResult], new: Sequence[CellResult], methods: Sequence[str] | None = None,
           ratios: bool = False, reps: int = 2000) -> str:
    """The Markdown tables, one per method both sources hold (a line for the methods that did not change)."""
    same = [m for m in unchanged_methods(old, new) if not methods or m in methods]
    out = []
    if same:
        n = sum(1 for c in new if c.key.method in same)
        out += [(f"Unchanged, cell for cell ({n} cells with the same query losses, per-trajectory losses and "
                 f"returns on both sides): {', '.join(same)}."), ""]
    # Filtered after the bootstrap, by label (``method`` or ``method@hash``), so the other methods'
    # intervals are the ones a comparison of everything prints.
    comparisons = [c for c in compare_sources(old, new, methods=methods, reps=reps)
                   if c.a.split("@", 1)[0] not in same]
    by_method: dict[str, dict[tuple[str, int], Comparison]] = defaultdict(dict)
    for c in comparisons:
        by_method[c.a][(c.env, c.shots)] = c
    for method, cells in by_method.items():
        shots = sorted({s for _, s in cells})
        envs = [e for e in dict.fromkeys(e for e, _ in cells) if e != OVERALL] + (
            [OVERALL] if any(e == OVERALL for e, _ in cells) else [])
        n_pairs = max(c.n_pairs for (e, _), c in cells.items() if e != OVERALL)
        out.append(f"### {method} (old -> new, mean over the cells both hold; up to {n_pairs} per env and shots)")
        out.append("")
        out.append("| env | " + " | ".join(f"{s} shot{'s' if s != 1 else ''}" for s in shots) + " |")
        out.append("|---" * (len(shots) + 1) + "|")
        for env in envs:
            row = []
            for s in shots:
                c = cells.get((env, s))
                if c is None:
                    row.append("-")
                    continue
                entry = f"{fmt(c.mean_b)} -> " + mark(fmt(c.mean_a), c)
                if ratios:
                    entry += f" ({format_interval(*c.ratio, digits=3)})"
                row.append(entry)
            label = "overall, normalised" if env == OVERALL else env
            out.append(f"| {label} | " + " | ".join(row) + " |")
        returns = return_means(old, new, method)
        if returns:
            out.append("| normalised return | " + " | ".join(
                f"{returns[s][0]:.4f} -> {returns[s][1]:.4f}" if s in returns else "-" for s in shots) + " |")
        out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("old", type=Path, help="the old results (cells.json, results store or scores.json)")
    parser.add_argument("new", type=Path, nargs="+", help="the new results (several files are pooled)")
    parser.add_argument("--methods", default="", help="comma-separated methods (default: every one both hold)")
    parser.add_argument("--ratios", action="store_true", help="print the paired ratio new/old and its 95 %% CI")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap replicates")
    args = parser.parse_args(argv)
    old = load_results(args.old)[0]
    new = [c for path in args.new for c in load_results(path)[0]]
    text = tables(old, new, methods=[m for m in args.methods.split(",") if m] or None, ratios=args.ratios,
                  reps=args.reps)
    print(text or "no method is in both sources")
    return 0 if text else 1


if __name__ == "__main__":
    raise SystemExit(main())
