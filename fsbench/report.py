"""``fsbench report``: the paper's figures, tables with confidence intervals, the paper's claims decided
by paired intervals, and the per-cell results files anyone can recompute every statistic from.

Figures need matplotlib (``pip install 'fsbench[plots]'``) and use its Agg backend. Every figure has a
JSON sidecar (``figures.json``) holding the numbers read back from its Axes, so what a figure shows can
be checked against the tables (the tests do).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Iterable, Sequence
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from fsbench import __version__
from fsbench.errors import DataError, FsbenchError
from fsbench.leaderboard import GENERATED_NOTE, ci_table, format_interval
from fsbench.results import LIST_FIELDS, SCHEMA_VERSION, CellKey, CellResult, ResultsStore, RunRecord
from fsbench.stats import (
    LEVEL_TRAJECTORIES,
    LOWER_IS_BETTER,
    OVERALL,
    TRAJECTORY_METRICS,
    Bootstrap,
    ClaimResult,
    Estimate,
    decide_claims,
)

CELLS_CSV = "cells.csv"
CELLS_JSON = "cells.json"
CELLS_FORMAT = "fsbench-cells"
"""The ``format`` field of a per-cell JSON file (what :func:`load_results` recognises)."""
FIGURE_FORMATS: tuple[str, ...] = ("png", "svg")
FIGURES_JSON = "figures.json"
STATS_JSON = "stats.json"
REPORT_MD = "report.md"
REFERENCE = "finetune"
"""The method the scatter figure puts on the x axis (the paper's Fig. 2 compares everything with Fine-Tuning)."""
LOW_SHOTS, HIGH_SHOTS = (1, 10), (25, 50)
"""The paper's low-shot and high-shot groups (the per-category figure's two rows)."""
DERIVED_COLUMNS: tuple[str, ...] = ("normalized_query_loss", "normalized_return")


# ------------------------------------------------------------------------------------------ per-cell files


def _derived(row: dict[str, Any]) -> dict[str, Any]:
    cell = CellResult.from_dict(row)
    return {**row, "normalized_query_loss": cell.normalized_query_loss, "normalized_return": cell.normalized_return}


def write_cell_files(rows: Sequence[dict[str, Any]], runs: Sequence[RunRecord], out_dir: str | PathLike[str],
                     header: Sequence[str] = ()) -> list[Path]:
    """Write ``cells.csv`` and ``cells.json``: one row per cell (:meth:`ResultsStore.export_rows` rows plus
    the normalised scores), and in the JSON the schema version, ``lower_is_better`` per column and the
    provenance (``header`` lines and the run records: commit, versions, command, dataset hash)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    full = [_derived(r) for r in rows]
    json_path = write_cells_json(rows, runs, out / CELLS_JSON, header)
    csv_path = out / CELLS_CSV
    columns = list(full[0]) if full else []
    with csv_path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        for r in full:
            writer.writerow({k: json.dumps(v) if k in LIST_FIELDS and v is not None else v for k, v in r.items()})
    return [csv_path, json_path]


def write_cells_json(rows: Sequence[dict[str, Any]], runs: Sequence[RunRecord], path: str | PathLike[str],
                     header: Sequence[str] = ()) -> Path:
    """Write one ``cells.json`` (the format :func:`load_results` reads) at ``path``: the rows with their
    normalised scores, the schema version, ``lower_is_better`` and the provenance of the runs they name."""
    used = {r["run_id"] for r in rows}
    payload = {
        "format": CELLS_FORMAT,
        "schema_version": SCHEMA_VERSION,
        "fsbench_version": __version__,
        "lower_is_better": LOWER_IS_BETTER,
        "provenance": {"header": list(header), "runs": [r.to_dict() for r in runs if r.run_id in used]},
        "cells": [_derived(r) for r in rows],
    }
    out = Path(path)
    out.write_text(json.dumps(payload, indent=1) + "\n")
    return out


def load_results(path: str | PathLike[str]) -> tuple[list[CellResult], list[RunRecord], str]:
    """Cells and runs of a results store, a ``cells.json`` or a ``scores.json``; the third item says which.

    A ``scores.json`` holds per-seed means over variants only: each (method, env, shots, seed) becomes one
    cell of variant ``all``, so comparisons pair seeds, not (variant, seed) cells.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError("results file not found", p, rebuild="fsbench run ... --results PATH")
    with p.open("rb") as fh:
        magic = fh.read(16)
    if magic.startswith(b"SQLite format 3"):
        with ResultsStore(p, create=False) as store:
            return store.cells(), store.runs(), "store"
    try:
        data = json.loads(p.read_text())
    except (UnicodeDecodeError, ValueError) as exc:
        raise DataError(f"neither an fsbench results store nor a cells/scores JSON file ({exc})", p) from exc
    if isinstance(data, dict) and data.get("format") == CELLS_FORMAT:
        if int(data.get("schema_version", 0)) > SCHEMA_VERSION:
            raise DataError(f"cells file has schema version {data['schema_version']}, this fsbench reads up to "
                            f"{SCHEMA_VERSION}; upgrade fsbench", p)
        try:
            cells = [CellResult.from_dict(r) for r in data["cells"]]
            runs = [RunRecord.from_dict(r) for r in data["provenance"]["runs"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"malformed fsbench cells file ({exc!r})", p) from exc
        return cells, runs, "cells"
    if isinstance(data, dict) and isinstance(data.get("scores"), dict):
        return _score_cells(data["scores"], p), [], "scores"
    raise DataError("neither an fsbench results store nor a cells/scores JSON file (no 'format' or 'scores' key); "
                    "give results.sqlite, cells.json or scores.json", p)


def _score_cells(scores: dict[str, Any], path: Path) -> list[CellResult]:
    cells = []
    try:
        for key, entry in scores.items():
            label, env, shots = key.rsplit("/", 2)
            if env == OVERALL:
                continue
            for seed, value in zip(entry["seeds"], entry["seed_means"], strict=True):
                cells.append(CellResult(CellKey(label, "", env, "all", "all", int(shots), int(seed)), "ok",
                                        "scores.json", query_loss=float(value), config_hash=None))
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"malformed fsbench scores file ({exc!r})", path) from exc
    return cells


# ------------------------------------------------------------------------------------------ figures


def _pyplot() -> Any:
    try:
        import matplotlib
    except ModuleNotFoundError as exc:
        raise FsbenchError("figures need matplotlib: pip install 'fsbench[plots]' (or pass --no-figures)") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, out: Path, name: str) -> list[Path]:
    import matplotlib

    paths = []
    with matplotlib.rc_context({"svg.hashsalt": "fsbench"}):  # fixed clip-path ids: the same figure, the same bytes
        for fmt in FIGURE_FORMATS:
            path = out / f"{name}.{fmt}"
            fig.savefig(path, format=fmt, dpi=120, bbox_inches="tight", metadata={"Date": None} if fmt == "svg" else None)
            paths.append(path)
    return paths


def _major_labels_only(ax: Any) -> None:
    """Log axes label their minor ticks when a decade is short, and the labels then overlap."""
    from matplotlib.ticker import NullFormatter

    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_minor_formatter(NullFormatter())


def _lines_of(fig: Any) -> list[dict[str, Any]]:
    """The labelled lines and point sets of every Axes, read back from matplotlib (the figure's sidecar)."""
    panels = []
    for ax in fig.axes:
        lines = [{"label": ln.get_label(), "x": [float(v) for v in ln.get_xdata()],
                  "y": [float(v) for v in ln.get_ydata()]}
                 for ln in ax.get_lines() if not ln.get_label().startswith("_")]
        points = [{"label": col.get_label(), "xy": np.asarray(col.get_offsets(), dtype=float).tolist()}
                  for col in ax.collections if col.get_label() and not col.get_label().startswith("_")]
        panels.append({"title": ax.get_title(), "yscale": ax.get_yscale(), "xticklabels":
                       [t.get_text() for t in ax.get_xticklabels()], "lines": lines, "points": points})
    return panels


def loss_vs_shots(plt: Any, boot: Bootstrap) -> tuple[Any, dict[str, Any]]:
    """The paper's Fig. 3: mean query loss vs shots per env (and normalised overall), 95 % CI bands, log y."""
    panels = [(env, "query_loss") for env in boot.envs] + [(OVERALL, "normalized_query_loss")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    bands: dict[str, dict[str, Any]] = {}
    for ax, (env, metric) in zip(axes[0], panels, strict=True):
        for label in boot.labels:
            ests = [e for k in boot.shots if (e := boot.estimate(label, k, metric, "mean", env)) is not None]
            if not ests:
                continue
            x = [boot.shots.index(e.shots) for e in ests]
            ax.plot(x, [e.value for e in ests], marker="o", label=label)
            ax.fill_between(x, [e.low for e in ests], [e.high for e in ests], alpha=0.2)
            bands.setdefault(f"{env}/{metric}", {})[label] = {
                "shots": [e.shots for e in ests], "low": [e.low for e in ests], "high": [e.high for e in ests]}
        ax.set_yscale("log")
        ax.set_xticks(range(len(boot.shots)), [str(k) for k in boot.shots])
        ax.set_xlabel("shots")
        ax.set_title(f"{env} ({'MSE / zero-action MSE' if metric != 'query_loss' else 'query MSE'})")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("query loss (mean, 95 % CI)")
    axes[0][-1].legend(fontsize=8)
    return fig, {"bands": bands}


def per_category(plt: Any, boot: Bootstrap) -> tuple[Any, dict[str, Any]]:
    """The paper's Fig. 4: mean query loss per variant category, low-shot and high-shot rows, per env (log y)."""
    groups = [(name, [k for k in ks if k in boot.shots]) for name, ks in (("low-shot", LOW_SHOTS), ("high-shot", HIGH_SHOTS))]
    groups = [(n, ks) for n, ks in groups if ks]
    fig, axes = plt.subplots(max(len(groups), 1), len(boot.envs), figsize=(4.2 * len(boot.envs), 3.2 * len(groups)),
                             squeeze=False)
    bars: dict[str, Any] = {}
    width = 0.8 / max(len(boot.labels), 1)
    for row, (name, ks) in enumerate(groups):
        for col, env in enumerate(boot.envs):
            ax = axes[row][col]
            cats = sorted({s.category for lab in boot.labels for k in ks for s in boot.strata(lab, k, [env])})
            for i, label in enumerate(boot.labels):
                xs, ys, lo, hi = [], [], [], []
                for j, cat in enumerate(cats):
                    got = [g for k in ks if (g := boot.replicates(label, k, "query_loss", [env], [cat])) is not None]
                    if not got:
                        continue
                    points = np.concatenate([g[0] for g in got])
                    reps = np.concatenate([g[1] for g in got], axis=1).mean(axis=1)
                    low, high = np.quantile(reps, [(1 - boot.confidence) / 2, (1 + boot.confidence) / 2])
                    xs.append(j + (i - (len(boot.labels) - 1) / 2) * width)
                    ys.append(float(points.mean()))
                    lo.append(float(low))
                    hi.append(float(high))
                if xs:
                    err = np.array([np.subtract(ys, lo), np.subtract(hi, ys)])
                    ax.bar(xs, ys, width=width, yerr=err, label=label, capsize=2)
                    bars[f"{name}/{env}/{label}"] = {"categories": [c for c in cats], "mean": ys, "low": lo, "high": hi}
            ax.set_yscale("log")
            _major_labels_only(ax)
            ax.set_xticks(range(len(cats)), cats)
            ax.set_title(f"{env}, {name} ({', '.join(str(k) for k in ks)})")
            ax.grid(True, axis="y", which="both", alpha=0.3)
    axes[0][0].set_ylabel("query MSE (mean, 95 % CI)")
    axes[0][-1].legend(fontsize=8)
    return fig, {"bars": bars}


def scatter_vs_reference(plt: Any, boot: Bootstrap, reference: str = REFERENCE) -> tuple[Any, dict[str, Any]] | None:
    """The paper's Fig. 2: each dot one (variant, shots >= 1), Fine-Tuning's seed-mean loss (x) vs another
    method's (y), log-log, identity dotted: below the line the other method is better."""
    if reference not in boot.labels or len(boot.labels) < 2:
        return None
    others = [lab for lab in boot.labels if lab != reference]
    fig, axes = plt.subplots(1, len(others), figsize=(3.8 * len(others), 3.8), squeeze=False)
    dots: dict[str, Any] = {}
    for ax, other in zip(axes[0], others, strict=True):
        lo, hi = np.inf, 0.0
        for env in boot.envs:
            xy = []
            for k in boot.shots:
                if k == 0:
                    continue
                ref = {(s.env, s.variant): s for s in boot.strata(reference, k, [env])}
                for st in boot.strata(other, k, [env]):
                    if (st.env, st.variant) not in ref:
                        continue
                    x = float(np.mean([c.query_loss for c in boot.cells(reference, k, ref[(st.env, st.variant)])]))
                    y = float(np.mean([c.query_loss for c in boot.cells(other, k, st)]))
                    xy.append((x, y))
                    dots.setdefault(other, []).append({"env": env, "variant": st.variant, "shots": k, "x": x, "y": y})
            if xy:
                arr = np.asarray(xy)
                ax.scatter(arr[:, 0], arr[:, 1], s=14, label=env)
                lo, hi = min(lo, arr.min()), max(hi, arr.max())
        if hi > 0:
            ax.plot([lo, hi], [lo, hi], "k:", linewidth=1)
            ax.set_xlim(lo / 1.3, hi * 1.3)
            ax.set_ylim(lo / 1.3, hi * 1.3)
        ax.set_xscale("log")
        ax.set_yscale("log")
        _major_labels_only(ax)
        ax.set_xlabel(f"{reference} query MSE")
        ax.set_ylabel(f"{other} query MSE")
        ax.set_title(f"{other} vs {reference}")
        ax.legend(fontsize=7)
    return fig, {"dots": dots}


def write_figures(boot: Bootstrap, out: Path) -> tuple[list[Path], dict[str, Any]]:
    """The three figures as PNG and SVG, and their sidecar data (lines read back from the Axes)."""
    plt = _pyplot()
    written: list[Path] = []
    sidecar: dict[str, Any] = {}
    makers: dict[str, Callable[[Any, Bootstrap], tuple[Any, dict[str, Any]] | None]] = {
        "loss_vs_shots": loss_vs_shots, "per_category": per_category, "scatter_vs_finetune": scatter_vs_reference}
    for name, make in makers.items():
        made = make(plt, boot)
        if made is None:
            continue
        fig, extra = made
        sidecar[name] = {"axes": _lines_of(fig), **extra}
        written += _save(fig, out, name)
        plt.close(fig)
    path = out / FIGURES_JSON
    path.write_text(json.dumps(sidecar, indent=1) + "\n")
    return [*written, path], sidecar


# ------------------------------------------------------------------------------------------ report.md


_COUNTED = {"holds": "hold", "does not hold": "do not hold", "undecided": "undecided", "not measured": "not measured"}
"""A verdict as the summary line counts it, for more than one claim ("10 hold, 1 does not hold")."""


def _verdict_line(result: ClaimResult) -> list[str]:
    shown = []
    for r in result.contrasts:
        where = "" if r.env == OVERALL else f" {r.env}"
        ratio = "—" if r.ratio is None else format_interval(*r.ratio, digits=3)
        shown.append(f"{r.contrast.describe()}{where}: {ratio} ({r.verdict})")
    decided = [s for s in shown if "(holds)" not in s] if result.verdict != "holds" else shown
    if len(decided) > 6:
        decided = decided[:6] + [f"... {len(shown) - 6} more in stats.json"]
    return [f"`{result.claim.id}`", f"\"{result.claim.quote}\" ({result.claim.where})", result.claim.relation,
            "<br>".join(decided), f"**{result.verdict}**"]


def findings_section(results: Sequence[ClaimResult], reps: int, seed: int) -> str:
    """The paper's claims, each decided by the paired ratio interval of the losses it compares."""
    from tabulate import tabulate  # type: ignore[import-untyped]

    counts = {v: sum(r.verdict == v for r in results) for v in ("holds", "does not hold", "undecided", "not measured")}
    head = ("## The paper's findings, measured\n\n"
            "Each claim is a list of contrasts A vs B (`method@shots`); a contrast is the geometric mean over "
            "paired (variant, seed) cells of A's query loss / B's, with its 95 % paired bootstrap CI "
            f"({reps} replicates, seed {seed}). `less`: A's loss is lower (the whole CI below 1); `greater`: "
            "higher; `similar`: the CI lies inside [1/1.1, 1.1]; `not_less`: A is not more than 10 % better. "
            "A claim holds when every contrast holds, does not hold when any contrast contradicts it, and is "
            "undecided otherwise (the CI straddles the line at this sample size). Per-env claims are decided in "
            "every env. The contrasts shown are the ones that did not hold (all of them when the claim holds).\n\n"
            + ", ".join(f"{n} {_COUNTED[v] if n != 1 else v}" for v, n in counts.items()) + ".")
    body = [_verdict_line(r) for r in results]
    table = tabulate(body, headers=["claim", "the paper says", "relation", "measured (ratio A/B [95 % CI])", "verdict"],
                     tablefmt="github", disable_numparse=True)
    return head + "\n\n" + table


def _estimate_tables(estimates: Sequence[Estimate], env: str, metric: str, title: str) -> list[str]:
    chosen = [e for e in estimates if e.env == env and e.metric == metric]
    if not chosen:
        return []
    return [f"{title}, mean [95 % CI]:", ci_table(chosen, metric, "mean"),
            f"{title}, IQM [95 % CI]:", ci_table(chosen, metric, "iqm")]


def render_report(boot: Bootstrap, estimates: Sequence[Estimate], claims: Sequence[ClaimResult],
                  figures: Sequence[Path], header: Sequence[str], notes: Sequence[str] = ()) -> str:
    """``report.md``: provenance, the figures, the CI tables per env and overall, and the findings."""
    parts = ["# fsbench report", GENERATED_NOTE.replace("fsbench leaderboard", "fsbench report")]
    if header:
        parts.append("\n".join(f"- {line}" for line in header))
    levels = {e.level for e in estimates if e.metric in TRAJECTORY_METRICS}  # returns are always seed-level
    resampling = ("Intervals: 95 % percentile bootstrap, variants fixed (strata), seeds resampled within each "
                  "variant and query trajectories within each drawn cell, paired across methods "
                  f"({boot.reps} replicates, seed {boot.seed}; see `fsbench/stats.py`); returns, one mean per "
                  "cell, are resampled at the seed level.")
    if levels - {LEVEL_TRAJECTORIES}:
        resampling += (" Some or all cells have no per-trajectory losses (recorded before results schema 2 or "
                       "read from scores.json): their variants were resampled at the seed level only.")
    parts.append(resampling)
    parts.extend(notes)
    names = {p.stem for p in figures if p.suffix == ".png"}
    captions = {"loss_vs_shots": "Query loss vs shots (log scale), mean and 95 % CI band; the last panel pools all "
                                 "envs by the normalised loss.",
                "per_category": "Query loss per variant category, low-shot and high-shot (log scale), 95 % CI bars.",
                "scatter_vs_finetune": "Each dot one variant and shot count (seed means): Fine-Tuning (x) vs another "
                                       "method (y); below the dotted identity line the other method is better."}
    if names:
        parts.append("## Figures")
        for name in ("loss_vs_shots", "per_category", "scatter_vs_finetune"):
            if name in names:
                parts.append(f"![{name}]({name}.png)\n\n{captions[name]} ([SVG]({name}.svg))")
    for env in boot.envs:
        parts.append(f"## {env}")
        parts += _estimate_tables(estimates, env, "query_loss", "Query loss (MSE; lower is better)")
        parts += _estimate_tables(estimates, env, "normalized_return", "Normalised return (higher is better)")
    parts.append("## Overall (all envs, normalised)")
    overall = _estimate_tables(estimates, OVERALL, "normalized_query_loss",
                               "Normalised query loss (MSE / zero-action MSE; 1 = predicting zeros, lower is better)")
    parts += overall or [("Normalised query loss: not available (no cell has a zero-action loss: recorded before "
                          "results schema 2). Raw MSE is not pooled across envs.")]
    parts += _estimate_tables(estimates, OVERALL, "normalized_return",
                              "Normalised return ((R - R_random) / (R_target - R_random); higher is better)")
    if not any(e.metric == "normalized_return" for e in estimates):
        parts += _estimate_tables(estimates, OVERALL, "normalized_reward",
                                  "Normalized reward (R / R_target; no random-policy returns recorded)")
    parts.append(findings_section(claims, boot.reps, boot.seed))
    parts.append("## Files\n\n- `cells.csv`, `cells.json`: every cell (per-trajectory losses, provenance, "
                 "`lower_is_better`)\n- `stats.json`: every estimate and claim above\n- `figures.json`: the numbers "
                 "each figure shows, read back from its axes")
    return "\n\n".join(parts) + "\n"


APPENDIX_MARK = "<!-- fsbench report: figure and findings (appended by `fsbench report`) -->"
"""Where ``fsbench report`` starts what it appends to a leaderboard README.md in its output directory."""


def append_to_leaderboard(readme: Path, findings: str, figure: str | None) -> bool:
    """Append the main figure and the findings section to a README.md written by ``fsbench leaderboard``
    (replacing an earlier appendix, so reruns do not stack); a README.md of any other origin is left alone."""
    if not readme.is_file():
        return False
    text = readme.read_text()
    if GENERATED_NOTE not in text:
        return False
    text = text.split("\n\n" + APPENDIX_MARK, 1)[0].rstrip("\n")
    parts = [text, APPENDIX_MARK]
    if figure:
        parts.append(f"![{figure}]({figure}.png)\n\nQuery loss vs shots, 95 % CI bands ([report](report.md)).")
    parts.append(findings.replace("## The paper's findings, measured", "## The paper's findings, measured (see report.md)"))
    readme.write_text("\n\n".join(parts) + "\n")
    return True


def write_report(cells: Iterable[CellResult], runs: Sequence[RunRecord], out_dir: str | PathLike[str], *,
                 rows: Sequence[dict[str, Any]] | None = None, header: Sequence[str] = (), reps: int | None = None,
                 seed: int | None = None, figures: bool = True) -> list[Path]:
    """Write ``report.md``, the figures (``figures``), ``stats.json`` and, given export ``rows``, the per-cell files."""
    from fsbench.stats import DEFAULT_REPS, DEFAULT_SEED

    cells = list(cells)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    boot = Bootstrap(cells, reps=DEFAULT_REPS if reps is None else reps, seed=DEFAULT_SEED if seed is None else seed)
    if not boot.labels:
        raise FsbenchError("no finished (status ok) cells to report on")
    estimates = boot.estimates()
    claims = decide_claims(boot)
    written: list[Path] = []
    fig_paths: list[Path] = []
    if figures:
        fig_paths, _ = write_figures(boot, out)
        written += fig_paths
    stats_path = out / STATS_JSON
    stats_path.write_text(json.dumps({
        "reps": boot.reps, "seed": boot.seed, "confidence": boot.confidence,
        "estimates": [e.to_dict() for e in estimates], "claims": [c.to_dict() for c in claims]}, indent=1) + "\n")
    written.append(stats_path)
    if rows is not None:
        written += write_cell_files(rows, runs, out, header)
    n_err = sum(c.status != "ok" for c in cells)
    notes = [f"{n_err} cell(s) with status error are not included."] if n_err else []
    md = out / REPORT_MD
    md.write_text(render_report(boot, estimates, claims, fig_paths, header, notes))
    written.append(md)
    figure = "loss_vs_shots" if any(p.name == "loss_vs_shots.png" for p in fig_paths) else None
    if append_to_leaderboard(out / "README.md", findings_section(claims, boot.reps, boot.seed), figure):
        written.append(out / "README.md")
    return written


def export_rows_of(cells: Sequence[CellResult], runs: Sequence[RunRecord]) -> list[dict[str, Any]]:
    """Export-style rows (cell columns plus ``run_*`` provenance) for cells read from a cells.json file."""
    by_id = {r.run_id: r for r in runs}
    out = []
    for c in cells:
        row = c.to_dict()
        run = by_id.get(c.run_id)
        if run is not None:
            for k, v in run.to_dict().items():
                if k not in ("run_id", "method", "config_hash", "suite"):
                    row[f"run_{k}"] = json.dumps(v, sort_keys=True) if isinstance(v, dict) else v
        out.append({k: list(v) if isinstance(v, tuple) else v for k, v in row.items()})
    return out


__all__ = ["append_to_leaderboard", "export_rows_of", "load_results", "render_report", "write_cell_files",
           "write_cells_json", "write_figures", "write_report"]
