"""``fsbench report``: figures, CI tables, the paper's findings and per-cell files from a results store."""

from __future__ import annotations

from pathlib import Path

import click

from fsbench.errors import DataError


@click.command("report")
@click.argument("results", type=click.Path(path_type=Path, dir_okay=False))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path, file_okay=False),
              help="Directory for report.md, the figures (PNG, SVG), stats.json, cells.csv and cells.json.")
@click.option("--method", "methods", multiple=True, help="Only these methods (repeatable).")
@click.option("--reps", default=None, type=click.IntRange(min=100), help="Bootstrap replicates (default 2000).")
@click.option("--seed", default=None, type=int, help="Bootstrap seed (default 0; fixed, so reruns agree).")
@click.option("--no-figures", "no_figures", is_flag=True, help="Skip the figures (no matplotlib needed).")
def report(results: Path, out_dir: Path, methods: tuple[str, ...], reps: int | None, seed: int | None,
           no_figures: bool) -> None:
    """Write the report of RESULTS (a results store or a cells.json) into --out."""
    from fsbench.cli.leaderboard import header_lines, select_methods
    from fsbench.report import export_rows_of, load_results, write_report
    from fsbench.results import ResultsStore

    cells, runs, kind = load_results(results)
    if kind == "scores":
        raise DataError("a scores.json holds only per-seed means; a report needs the per-cell results "
                        "(results store or cells.json)", results)
    if kind == "store":
        with ResultsStore(results, create=False) as store:
            rows = store.export_rows()
    else:
        rows = export_rows_of(cells, runs)
    cells, rows = select_methods(cells, rows, methods, results, "report on")
    args = ["fsbench report", str(results), f"--out {out_dir}", *(f"--method {m}" for m in methods),
            *([f"--reps {reps}"] if reps else []), *([f"--seed {seed}"] if seed is not None else []),
            *(["--no-figures"] if no_figures else [])]
    header = header_lines(runs, cells, results, " ".join(args))
    for path in write_report(cells, runs, out_dir, rows=rows, header=header, reps=reps, seed=seed,
                             figures=not no_figures):
        click.echo(str(path))
