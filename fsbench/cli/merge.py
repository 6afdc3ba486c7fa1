"""``fsbench merge``: fold the pieces of a grid (results stores or ``cells.json`` files) into one.

A grid too long for one sitting, or spread over machines that share no disk, is run in pieces
(``fsbench run --envs Hopper --method maml --results piece.sqlite`` ...); each piece travels as a
store or a ``cells.json`` (``fsbench merge piece.sqlite --into piece.json``), and the pieces are
merged into the store the leaderboard is rendered from. Conflicting results for one cell are
refused, never overwritten (:meth:`fsbench.results.ResultsStore.merge`).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import click

from fsbench.errors import DataError


@click.command("merge")
@click.argument("sources", nargs=-1, required=True, type=click.Path(path_type=Path, dir_okay=False))
@click.option("--into", "into", required=True, type=click.Path(path_type=Path, dir_okay=False),
              help="The results store to merge into (created if missing), or a path ending in .json: "
                   "write the merged cells as a cells.json (an existing one is merged in first).")
def merge(sources: tuple[Path, ...], into: Path) -> None:
    """Merge the cells of SOURCES (results stores or cells.json files) into --into."""
    from fsbench.cli.leaderboard import header_lines
    from fsbench.report import load_results, write_cells_json
    from fsbench.results import ResultsStore

    loaded = []
    for src in sources:
        cells, runs, kind = load_results(src)
        if kind == "scores":
            raise DataError("a scores.json holds only per-seed means, not cells; merge results stores or "
                            "cells.json files", src)
        loaded.append((src, cells, runs))
    as_json = into.suffix == ".json"
    with tempfile.TemporaryDirectory() as tmp:
        target = Path(tmp) / "merged.sqlite" if as_json else into
        with ResultsStore(target) as store:
            if as_json and into.is_file():
                cells, runs, _ = load_results(into)
                store.merge(cells, runs)
            for src, cells, runs in loaded:
                done = store.merge(cells, runs)
                click.echo(f"{src}: {done.added} cells added, {done.replaced} error cells replaced, "
                           f"{done.identical} identical skipped, {done.runs} runs added")
            if as_json:
                rows, runs, cells = store.export_rows(), store.runs(), store.cells()
                command = " ".join(["fsbench merge", *map(str, sources), f"--into {into}"])
                write_cells_json(rows, runs, into, header_lines(runs, cells, into, command))
            click.echo(f"{into}: {store.count()} cells ({store.count(status='ok')} ok)")
