"""``fsbench leaderboard``: render the leaderboard of a results store to stdout or to files.

The header of every written file says which command, commit and dataset produced the numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import click

from fsbench.errors import DataError, UnknownNameError
from fsbench.leaderboard import render_csv, render_json, render_markdown, write_leaderboards
from fsbench.provenance import utc_now
from fsbench.report import write_cell_files
from fsbench.results import CellResult, ResultsStore, RunRecord


def _distinct(values: Sequence[str | None]) -> list[str]:
    """Distinct values in first-seen order, ``None`` shown as "unknown"."""
    seen: dict[str, None] = {}
    for v in values:
        seen.setdefault(v if v else "unknown", None)
    return list(seen)


def select_methods(cells: list[CellResult], rows: list[dict], methods: Sequence[str], results: Path,
                   purpose: str) -> tuple[list[CellResult], list[dict]]:
    """The cells and export rows of ``methods`` (all when empty); an unknown method is a one-line error,
    and so is a selection without one finished cell (``purpose``: what the cells are for)."""
    if methods:
        known = sorted({c.key.method for c in cells})
        missing = [m for m in methods if m not in known]
        if missing:
            raise UnknownNameError("method in the results", missing[0], known)
        cells = [c for c in cells if c.key.method in methods]
        rows = [r for r in rows if r["method"] in methods]
    if not any(c.status == "ok" for c in cells):
        raise DataError(f"no finished (status ok) cells to {purpose}", results)
    return cells, rows


def header_lines(
    runs: Sequence[RunRecord], cells: Sequence[CellResult], results: Path, rendered_by: str = "fsbench leaderboard"
) -> list[str]:
    """Provenance lines for a leaderboard: the run commands, commits, manifest hashes and dates.

    Only the runs that produced the shown cells are named, so a filtered leaderboard (``--method``,
    or one env's file) does not cite unrelated runs. ``rendered_by`` is the exact command that
    rendered the file, so a reader can regenerate it from the store.
    """
    used = {c.run_id for c in cells}
    runs = [r for r in runs if r.run_id in used]
    lines = [f"Results produced by: `{cmd}`" for cmd in _distinct([r.command for r in runs])]
    lines.append("fsbench commit: " + ", ".join(f"`{c}`" for c in _distinct([r.git_commit for r in runs])))
    lines.append("fsbench version: " + ", ".join(_distinct([r.fsbench_version for r in runs])))
    lines.append("Dataset manifest hash: " + ", ".join(f"`{h}`" for h in _distinct([r.manifest_hash for r in runs])))
    stamps = sorted(s for r in runs for s in (r.started_at, r.finished_at) if s)
    if stamps:
        lines.append(f"Results recorded: {stamps[0]} to {stamps[-1]}")
    lines.append(f"Rendered: {utc_now()} from `{results}` by `{rendered_by}`")
    return lines


@click.command("leaderboard")
@click.option(
    "--results",
    "results",
    required=True,
    type=click.Path(path_type=Path, dir_okay=False),
    help="The results store (SQLite) written by `fsbench run`.",
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["md", "csv", "json"]),
    default="md",
    show_default=True,
    help="What to print to stdout (ignored with --write, which writes Markdown and scores.json).",
)
@click.option("--method", "methods", multiple=True, help="Only these methods (repeatable).")
@click.option(
    "--write",
    "write_dir",
    type=click.Path(path_type=Path, file_okay=False),
    help="Write <env>.md, overall.md, README.md, scores.json, cells.csv and cells.json into this directory.",
)
def leaderboard(results: Path, fmt: str, methods: tuple[str, ...], write_dir: Path | None) -> None:
    """Aggregate the finished cells of a results store into per-env and overall leaderboards."""
    if not results.is_file():
        raise DataError("results file not found", results, rebuild="fsbench run ... --results PATH")
    with ResultsStore(results, create=False) as store:
        cells = store.cells()
        runs = store.runs()
        rows = store.export_rows() if write_dir is not None else []
    cells, rows = select_methods(cells, rows, methods, results, "rank")
    args = ["fsbench leaderboard", f"--results {results}", *(f"--method {m}" for m in methods)]
    if write_dir is not None:
        rendered_by = " ".join([*args, f"--write {write_dir}"])
        for path in write_leaderboards(cells, write_dir, lambda shown: header_lines(runs, shown, results, rendered_by)):
            click.echo(str(path))
        # The per-cell results (with per-trajectory losses and provenance), so every statistic can be recomputed.
        for path in write_cell_files(rows, runs, write_dir, header_lines(runs, cells, results, rendered_by)):
            click.echo(str(path))
        return
    lines = header_lines(runs, cells, results, " ".join(args + ([f"--format {fmt}"] if fmt != "md" else [])))
    if fmt == "md":
        text = render_markdown(cells, header_lines=lines, intervals=True)
    elif fmt == "csv":
        text = render_csv(cells)
    else:
        text = render_json(cells)
    click.echo(text, nl=False)
