"""``fsbench run``: evaluate methods over a suite's variants x shots x seeds and print the leaderboard."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import click

from fsbench.backends import DEFAULT_TASK_TIMEOUT_S, stop_on_signals
from fsbench.errors import FsbenchError

if TYPE_CHECKING:  # the runner (and torch with it) is imported when the command runs, not for --help
    from fsbench.runner import RunInterrupted

MAX_FAILURES_SHOWN = 20
"""Failed cells named one per line at the end of ``fsbench run`` (the rest are counted)."""


def leaderboard_path(results: Path) -> Path:
    """Where ``fsbench run`` writes the leaderboard: next to the results store, suffix ``.md``
    (``results/mini.sqlite`` -> ``results/mini.md``). A store that itself ends in ``.md`` gets
    ``.md`` appended instead, so the leaderboard never overwrites the results."""
    out = results.with_suffix(".md")
    return out if out != results else results.with_name(results.name + ".md")


def _csv(value: str | None) -> tuple[str, ...] | None:
    if value is None:
        return None
    items = tuple(v.strip() for v in value.split(",") if v.strip())
    return items or None


def _shots(value: str) -> tuple[int, ...]:
    try:
        shots = tuple(sorted({int(v) for v in value.split(",") if v.strip()}))
    except ValueError as exc:
        raise click.BadParameter(f"expected comma-separated integers, got {value!r}") from exc
    if not shots:
        raise click.BadParameter("give at least one number of shots")
    if shots[0] < 0:
        raise click.BadParameter(f"numbers of shots must be 0 or more, got {shots[0]}")
    return shots


def _method_config(items: tuple[str, ...], methods: tuple[str, ...]) -> dict[str, dict[str, str]]:
    """``KEY=VALUE`` applies to every method given; ``METHOD.KEY=VALUE`` to one."""
    out: dict[str, dict[str, str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise click.BadParameter(f"expected KEY=VALUE or METHOD.KEY=VALUE, got {item!r}")
        target, dot, field = key.strip().partition(".")
        names = (target,) if dot else methods
        field = field if dot else target
        if not field or (dot and not target):
            raise click.BadParameter(f"expected KEY=VALUE or METHOD.KEY=VALUE, got {item!r}")
        for name in names:
            if name not in methods:
                raise click.BadParameter(f"--method-config {item!r} names method {name!r}, which is not in --method")
            out.setdefault(name, {})[field] = value
    return out


def _report_stop(stop: RunInterrupted) -> None:
    """What an interrupted run kept, and the command that completes it."""
    kept = stop.kept_ok + stop.kept_error
    running = f"stopped {len(stop.running)} running task(s)" if stop.running else "no task was running"
    click.echo(f"\nInterrupted by {stop.signal}: {running}; {len(stop.queued)} queued task(s) not started. "
               "The workers are stopped.", err=True)
    click.echo(f"Kept {kept} cell(s) finished by this run ({stop.kept_ok} ok, {stop.kept_error} failed) in "
               f"{stop.results}; {stop.skipped} were done before; {stop.cells - kept} cell(s) left.", err=True)
    click.echo(f"Resume with: {stop.command or 'the same command'}  (finished cells are skipped)", err=True)


def _check_output_paths(results: Path) -> Path:
    """The leaderboard path of ``results``, after refusing a results or leaderboard path that is a
    directory: found before any cell runs, not after every cell was computed."""
    out = leaderboard_path(results)
    for path, what, option in ((results, "results store", "--results"), (out, "leaderboard", "--results")):
        if path.is_dir():
            raise FsbenchError(f"the {what} path {path} is a directory; remove or rename it, or pass another "
                               f"{option} PATH (the leaderboard is written next to the store, suffix .md)")
    return out


@click.command()
@click.option("--method", "methods", required=True, help="Comma-separated method names (see `fsbench methods list`).")
@click.option("--shots", default="0,1,10,25,50", show_default=True, help="Comma-separated numbers of support trajectories.")
@click.option("--suite", default="mini", show_default=True, help="Dataset suite (tiny, mini, imujoco).")
@click.option("--envs", default=None, help="Comma-separated envs (default: all envs of the suite).")
@click.option("--variants", default=None, help="Comma-separated variant ids or Env/id keys (default: all).")
@click.option("--seeds", default=3, show_default=True, type=click.IntRange(min=1), help="Seeds 0..N-1.")
@click.option("--episodes", default=0, show_default=True, type=click.IntRange(min=0),
              help="1000-step reward blocks per cell for the adapted and the target policy (0: no reward; "
                   "with E > 0, cells stored without a reward are redone).")
@click.option("--workers", default=None, type=click.IntRange(min=1), help="Parallel workers (default: CPU count).")
@click.option("--backend", type=click.Choice(["local", "ray"]), default="local", show_default=True)
@click.option("--address", default=None, help="Ray cluster address (ray backend; default: start a local Ray).")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option("--results", "results_path", default=None, type=click.Path(path_type=Path),
              help="SQLite results store (default: results/<suite>.sqlite).")
@click.option("--method-config", "method_config", multiple=True, metavar="[METHOD.]KEY=VALUE",
              help="Override a hyperparameter of the methods (repeatable).")
@click.option("--force", is_flag=True, help="Redo cells that are already in the results store.")
@click.option("--timeout", default=DEFAULT_TASK_TIMEOUT_S, show_default=True, type=click.FloatRange(min=0),
              metavar="SECONDS",
              help="Time limit of one task (a pretraining, or one batch of cells: a variant's shots, or one K of "
                   "several seeds and variants for a batch-adaptable method): a task "
                   "that runs longer is killed and its cells are recorded as errors; 0: no limit.")
@click.option("--root", default=None, help="Data root of the suite (default: the data home / shipped data).")
@click.option("--batch-cells/--no-batch-cells", "batch", default=True, show_default=True,
              help="Adapt cells together, pooled across a method's seeds and folds of one env (methods "
                   "implementing BatchAdaptable); the stored numbers are the same either way, --no-batch-cells "
                   "adapts one cell at a time.")
@click.option("--batch-memory", "batch_memory", default=None, type=click.IntRange(min=1), metavar="MIB",
              help="Memory budget of one batched task in MiB (default: 1024).")
def run(methods: str, shots: str, suite: str, envs: str | None, variants: str | None, seeds: int, episodes: int,
        workers: int | None, backend: str, address: str | None, device: str, results_path: Path | None,
        method_config: tuple[str, ...], force: bool, timeout: float, root: str | None, batch: bool,
        batch_memory: int | None) -> None:
    """Adapt and score METHODS on every (variant, shots, seed) cell of a suite; print the leaderboard.

    Rerunning the same command completes only the missing cells. The leaderboard is written next to
    the results store (``<results>.md``); ``fsbench leaderboard --results PATH`` renders it again.

    Every task runs in a worker process: a method that crashes its worker, hangs past --timeout or
    opens data it must not see fails only its own cells. Ctrl-C or SIGTERM stops the workers at once,
    keeps every finished cell and prints the command that resumes the run (exit status 130 / 143).
    """
    import os

    from fsbench.cli.leaderboard import header_lines
    from fsbench.leaderboard import render_markdown
    from fsbench.results import ResultsStore
    from fsbench.runner import RunConfig, RunInterrupted, no_methods_message
    from fsbench.runner import run as run_grid

    names = _csv(methods) or ()
    if not names:
        raise FsbenchError(no_methods_message(methods))
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise FsbenchError("--device cuda was given but torch sees no CUDA device")
    config = RunConfig(
        methods=names, suite=suite, shots=_shots(shots), seeds=seeds, envs=_csv(envs), variants=_csv(variants),
        episodes=episodes, workers=workers or max(1, os.cpu_count() or 1), backend=backend, address=address,
        device=device, results=results_path or Path("results") / f"{suite}.sqlite", force=force,
        method_config=_method_config(method_config, names), store_root=root, timeout=timeout or None,
        batch=batch, batch_bytes=batch_memory << 20 if batch_memory else None,
        command="fsbench " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["run"] else "",
    )
    out = _check_output_paths(config.results)
    try:
        with stop_on_signals():
            summary = run_grid(config)
    except RunInterrupted as stop:
        _report_stop(stop)
        sys.exit(stop.exit_code)
    with ResultsStore(config.results) as store:
        cells = store.cells(suite=suite)
        runs = store.runs()
    cells = [c for c in cells if c.key.method in names]
    # The same provenance header as `fsbench leaderboard --write`: the runs behind these cells, rendered by this run.
    provenance = header_lines(runs, cells, config.results, config.command or "fsbench run")
    table = render_markdown(cells, title=f"fsbench {suite}: query loss (MSE), mean ± std over variants and seeds (cells)",
                            header_lines=provenance)
    click.echo(table)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(table)
    except OSError as exc:  # the cells are safe in the store: say how to render the table again
        raise FsbenchError(f"could not write the leaderboard {out} ({exc.strerror or exc}); the cells are saved in "
                           f"{config.results}: render it with `fsbench leaderboard --results {config.results}`") from exc
    click.echo(f"{summary['ok']} cells ok, {summary['error']} failed, {summary['skipped']} already done; "
               f"{summary['wall_time_s']:.0f} s. Results: {config.results}; leaderboard: {out}")
    if summary["error"]:
        # Only this run's failures: error cells an earlier run left for other shots or seeds are not news.
        run_ids = set(summary["run_ids"].values())
        with ResultsStore(config.results) as store:
            errors = [c for c in store.cells(suite=suite, status="error") if c.run_id in run_ids]
        for c in errors[:MAX_FAILURES_SHOWN]:
            first = (c.error or "").strip().splitlines()[-1:] or [""]
            click.echo(f"  failed: {c.key.method} {c.key.env}/{c.key.variant} {c.key.shots}-shot seed {c.key.seed}: {first[0]}", err=True)
        if len(errors) > MAX_FAILURES_SHOWN:
            click.echo(f"  ... and {len(errors) - MAX_FAILURES_SHOWN} more failed cells "
                       f"(status 'error' in {config.results})", err=True)
        sys.exit(1)
