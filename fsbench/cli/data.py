"""``fsbench data``: build, inspect, verify, import and export a suite's policies and trajectories.

``build`` runs :func:`fsbench.builder.build` (local process pool or Ray; finished units are reused and
killed builds resume from their last checkpoint), ``status`` shows one row per unit, ``verify``
re-checks every file against its manifest's sha256, ``import-imujoco`` / ``export --format imujoco``
convert to and from the official iMuJoCo release layout (:mod:`fsbench.imujoco_format`), and
``export --format minari`` writes Minari datasets (:mod:`fsbench.minari_export`).

``--suite`` names a shipped suite (``tiny``, ``mini``, ``imujoco``), one imported with
``import-imujoco`` (found through the ``suite.json`` at its store root) or a user's ``suite.toml``:
:func:`fsbench.suite.get_suite` resolves it, as for every other command. Failures a user can act on
raise :class:`~fsbench.errors.FsbenchError`; commands whose outcome is "something is wrong" (a unit
failed to build, a checksum does not match) exit with status 1 via :class:`SystemExit`, which, unlike
``ctx.exit``, also sets the process status under the non-standalone ``fsbench.cli.main``.

``status`` tells a dead build at once: a build's ``progress.json`` records its pid, the pid's start
time and the host, so a build whose process is gone from this host is ``interrupted`` (with the
command that resumes it) the moment it dies; only a build on another host (a Ray worker) falls back
to the age of its last report (:data:`STALE_AFTER_S`). ``--suite`` names are checked before any path
is built from them (:func:`fsbench.suite.check_suite_name`).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import click

from fsbench.errors import DataError, FsbenchError
from fsbench.paths import shipped_dir
from fsbench.store import MANIFEST, TRAJECTORIES, Store
from fsbench.suite import Suite, Unit, get_suite

ROOT_HELP = "Store root of the suite (default: <data home>/suites/<suite>; FSBENCH_HOME sets the data home)."
STALE_AFTER_S = 300.0
"""A progress report from another host (whose pid cannot be checked here) older than this counts as interrupted."""


# ------------------------------------------------------------------------------------------ helpers


def resolve_suite(name: str, root: str | Path | None = None) -> Suite:
    """The suite ``name`` (shipped, imported into ``root`` or the data home, or a user's ``suite.toml``):
    :func:`fsbench.suite.get_suite`, the one resolver every command shares."""
    return get_suite(name, root)


def open_store(suite: Suite, root: str | Path | None) -> Store:
    from fsbench.imujoco_format import open_store as _open

    return _open(suite, root)


def _fmt_float(x: Any, digits: int = 1) -> str:
    return "-" if x is None else f"{float(x):.{digits}f}"


def _fmt_duration(seconds: Any) -> str:
    if seconds is None:
        return "-"
    s = float(seconds)
    if s < 60:
        return f"{s:.1f}s"
    if s < 3600:
        return f"{s / 60:.1f}m"
    return f"{s / 3600:.2f}h"


def _alive(progress: dict[str, Any]) -> bool:
    """Whether the worker that wrote ``progress`` is alive: its pid on this host decides at once
    (:func:`fsbench.builder.progress_owner_alive`); a record from another host (a Ray worker) or from an
    older fsbench (no host) counts as alive while it reported within :data:`STALE_AFTER_S`."""
    from fsbench.builder import progress_owner_alive

    owner = progress_owner_alive(progress)
    if owner is not None:
        return owner
    try:
        return time.time() - float(progress.get("time", 0.0)) < STALE_AFTER_S
    except (TypeError, ValueError):
        return False


def _where(store: Store, unit: Unit, manifest: dict[str, Any]) -> str:
    """``home``, ``shipped`` or ``home+shipped``: which read root holds the unit's files."""
    labels = []
    for name in [MANIFEST, *manifest.get("files", {})]:
        path = store.file_path(unit, name)
        if path is None:
            continue
        label = "home" if path.is_relative_to(store.root) else "shipped"
        if label not in labels:
            labels.append(label)
    return "+".join(labels) or "-"


def unit_row(store: Store, unit: Unit) -> tuple[str, list[str]]:
    """(state, table row) of one unit for ``fsbench data status``."""
    from fsbench.builder import checkpoint_steps, progress_rate, read_progress, unit_complete
    from fsbench.imujoco_format import ImportedStore

    try:
        manifest = store.manifest(unit)
        complete = manifest is not None and (
            TRAJECTORIES in manifest.get("files", {}) and store.has(unit, TRAJECTORIES)
            if isinstance(store, ImportedStore) else unit_complete(store, unit, verify=False))
    except DataError:
        return "corrupt", [unit.key, "corrupt", "manifest.json unreadable or not this unit's (see data verify)",
                           "-", "-", "-", "-", "-"]
    progress = read_progress(store, unit)
    detail = ""
    if complete:
        state = "imported" if isinstance(store, ImportedStore) else "built"
    elif progress is not None and progress.get("stage") != "done":
        alive = _alive(progress)
        state = "in progress" if alive else "interrupted"
        stage = progress.get("stage", "?")
        if stage == "sac":
            detail = f"sac {progress.get('done', 0)}/{progress.get('total', '?')} steps"
            rate = progress_rate(progress) if alive else None
            if rate is not None:
                left = max(0, int(progress.get("total", 0)) - int(progress.get("done", 0))) / rate
                detail += f", {rate * 60:.0f}/min, ~{_fmt_duration(left)} left"
        else:
            detail = f"{stage} (sac done)"
        ckpt = checkpoint_steps(store, unit)
        if ckpt:
            detail += f", checkpoint at {ckpt}"
        if not alive and progress.get("host"):
            detail += f", pid {progress.get('pid')} on {progress.get('host')} is gone"
    elif manifest is not None and store.rollouts_pending(unit) and unit_complete(store, unit, verify=False,
                                                                                 skip=(TRAJECTORIES,)):
        state, detail = "shipped", "rollouts regenerated on first use"
    elif manifest is not None:
        state, detail = "partial", "some artifacts missing"
    else:
        state = "missing"
    m = manifest or {}
    ev = m.get("evaluation") or {}
    per_block = ev.get("steps_per_block")
    scale = 1000.0 / per_block if per_block else None
    ret = None if scale is None or ev.get("mean_return") is None else ev["mean_return"] * scale
    dist = None if scale is None or ev.get("mean_forward_distance") is None else ev["mean_forward_distance"] * scale
    traj_ret = (m.get("rollouts") or {}).get("mean_return")
    wall = (m.get("training") or {}).get("wall_time_s")
    where = _where(store, unit, m) if manifest is not None else "-"
    return state, [unit.key, state, detail or "-", _fmt_float(ret), _fmt_float(dist, 2), _fmt_float(traj_ret),
                   _fmt_duration(wall), where]


# ------------------------------------------------------------------------------------------ commands


@click.group()
def data() -> None:
    """Build, inspect, verify, import and export the policies and trajectories of a suite."""


@data.command("build")
@click.option("--suite", "suite_name", required=True, metavar="SUITE", help="Suite to build (tiny, mini, imujoco).")
@click.option("--backend", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local: a process pool on this machine; ray: Ray tasks (pip install 'fsbench[ray]').")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Units built in parallel (local processes, or CPUs of a local Ray).")
@click.option("--only", metavar="ENV[/VARIANT]", multiple=True,
              help="Build only this env's units, or one unit (ENV/base for the base policy); repeat it to build "
                   "several (their union).")
@click.option("--role", type=click.Choice(["base", "evaluation", "training"]), default=None,
              help="Build only the units of this role (training: a suite's training-only variants).")
@click.option("--address", metavar="ADDR", default=None, help="Ray cluster to join (e.g. auto); ray backend only.")
@click.option("--root", type=click.Path(file_okay=False, path_type=Path), default=None, help=ROOT_HELP)
@click.option("--progress/--no-progress", default=True, show_default=True, help="Draw progress bars (stderr).")
def build_cmd(suite_name: str, backend: str, workers: int, only: tuple[str, ...], role: str | None, address: str | None,
              root: Path | None, progress: bool) -> None:
    """Build every missing artifact of a suite; finished units are skipped, killed ones resume."""
    from fsbench.builder import build
    from fsbench.imujoco_format import ImportedSuite

    suite = resolve_suite(suite_name, root)
    if isinstance(suite, ImportedSuite):
        raise FsbenchError(f"suite {suite.name} was imported, not built by fsbench: re-import it with "
                           f"`fsbench data import-imujoco {suite.source or 'DIR'} --suite {suite.name}`")
    if address and backend != "ray":
        raise FsbenchError("--address joins a Ray cluster: add --backend ray")
    import shlex

    from fsbench.backends import stop_on_signals
    from fsbench.builder import BuildInterrupted

    units = [u for u in suite.select(only) if role is None or u.role == role]
    if not units:
        raise FsbenchError(f"suite {suite.name} has no {role} unit{' in ' + ', '.join(only) if only else ''}")
    try:
        with stop_on_signals():
            report = build(suite, backend=backend, workers=workers, root=root, address=address,
                           progress=progress, units=units)
    except BuildInterrupted as stop:  # what was kept, and how to go on
        steps = "; ".join(f"{k}: resumes from its checkpoint at {n} SAC steps" if n else f"{k}: no checkpoint yet, starts over"
                          for k, n in stop.in_progress.items())
        click.echo(f"\nInterrupted by {stop.signal}: the workers are stopped. {len(stop.built)} unit(s) built and stored; "
                   f"{len(stop.in_progress)} in progress stopped{' (' + steps + ')' if steps else ''}; "
                   f"{len(stop.queued_units)} queued unit(s) not started.", err=True)
        argv = sys.argv[1:] if sys.argv[1:3] == ["data", "build"] else ["data", "build", "--suite", suite.name]
        click.echo(f"Resume with: fsbench {shlex.join(argv)}  (finished units are skipped; SAC resumes from its "
                   "checkpoint)", err=True)
        sys.exit(stop.exit_code)
    click.echo(f"{suite.name}: {len(report.built)} built, {len(report.skipped)} skipped (already complete), "
               f"{len(report.failed)} failed in {_fmt_duration(report.wall_time_s)}")
    for key in report.built:
        click.echo(f"  built    {key}")
    for key, err in report.failed.items():
        click.echo(f"  FAILED   {key}: {err}")
    if report.failed:
        click.echo("Re-run the same command to retry (finished units are kept; SAC resumes from its checkpoint).")
        sys.exit(1)


@data.command("status")
@click.option("--suite", "suite_name", required=True, metavar="SUITE")
@click.option("--root", type=click.Path(file_okay=False, path_type=Path), default=None, help=ROOT_HELP)
def status_cmd(suite_name: str, root: Path | None) -> None:
    """One row per unit: state, build progress, policy return and forward distance, where the files are.

    return/1k and dist/1k are the evaluation's mean return and forward distance per block, scaled to
    1000 steps (the official protocol's block; tiny evaluates 50-step blocks). traj return is the mean
    return of the stored trajectories (per trajectory; unknown for imported data). A suite with
    training-only variants gets a role column (base, evaluation, training). Status does not
    hash the files (``fsbench data verify`` does), so it stays quick on the full imujoco suite.
    """
    from tabulate import tabulate

    suite = resolve_suite(suite_name, root)
    store = open_store(suite, root)
    rows: list[list[str]] = []
    counts: dict[str, int] = {}
    roles = bool(suite.training_variants)
    for unit in suite.units():
        state, row = unit_row(store, unit)
        counts[state] = counts.get(state, 0) + 1
        rows.append([row[0], unit.role, *row[1:]] if roles else row)
    headers = ["unit", "state", "progress", "return/1k", "dist/1k", "traj return", "train time", "files"]
    if roles:
        headers.insert(1, "role")
    click.echo(tabulate(rows, headers=headers, tablefmt="simple", disable_numparse=True))
    order = ["built", "shipped", "imported", "in progress", "interrupted", "partial", "corrupt", "missing"]
    parts = [f"{counts[s]} {s}" for s in order if counts.get(s)]
    where = f"home: {store.root}"
    shipped = shipped_dir() / suite.name
    if shipped.is_dir():
        where += f"; shipped: {shipped}"
    n_train = len(suite.training_variants)
    of_which = f" ({n_train} training-only)" if n_train else ""
    click.echo(f"{suite.name}: {len(rows)} units{of_which}: {', '.join(parts)} ({where})")
    if counts.get("interrupted"):
        root_arg = f" --root {root}" if root is not None else ""
        click.echo(f"{counts['interrupted']} interrupted: their build process is gone. Resume with `fsbench data build "
                   f"--suite {suite.name}{root_arg}` (SAC continues from its last checkpoint).")


@data.command("verify")
@click.option("--suite", "suite_name", required=True, metavar="SUITE")
@click.option("--root", type=click.Path(file_okay=False, path_type=Path), default=None, help=ROOT_HELP)
def verify_cmd(suite_name: str, root: Path | None) -> None:
    """Check every file of every unit against the sha256 in its manifest; exit 1 on any problem."""
    suite = resolve_suite(suite_name, root)
    store = open_store(suite, root)
    units = suite.units()
    problems = store.verify(units)
    pending = [u for u in units if store.rollouts_pending(u)]
    bad_units = {p.unit for p in problems}
    unsealed = [u for u in units if u.key not in bad_units and not store.manifest_sealed(u)]
    for p in problems:
        click.echo(str(p))
    note = ""
    if pending:
        note = (f"; the rollouts of {len(pending)} shipped units are not generated yet (`fsbench run` regenerates "
                f"them on first use, `fsbench data build --suite {suite.name}` now; both check them against the "
                "shipped sha256)")
    if unsealed:
        note += (f"; {len(unsealed)} manifests carry no checksum of their own (written by an older fsbench; sealed "
                 "when fsbench next rewrites them)")
    if problems:
        bad = len({p.unit for p in problems})
        click.echo(f"{len(problems)} problem(s) in {bad} of {len(units)} units of {suite.name}{note}")
        sys.exit(1)
    click.echo(f"{len(units)} units verified, all checksums match{note}")


@data.command("import-imujoco")
@click.argument("src", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--suite", "suite_name", default="imujoco-official", show_default=True, metavar="NAME",
              help="Name of the suite the imported data form.")
@click.option("--root", type=click.Path(file_okay=False, path_type=Path), default=None, help=ROOT_HELP)
@click.option("--steps", type=click.IntRange(min=1), default=1000, show_default=True,
              help="Steps per trajectory in the data files.")
@click.option("--skip-bad-policies", is_flag=True,
              help="Import a unit's trajectories even when its SB3 zip does not load (without a policy).")
def import_cmd(src: Path, suite_name: str, root: Path | None, steps: int, skip_bad_policies: bool) -> None:
    """Import a directory in the official iMuJoCo release layout (dataset/, xml/, policies/)."""
    from fsbench.imujoco_format import import_imujoco

    report = import_imujoco(src, suite_name, root, steps=steps, skip_bad_policies=skip_bad_policies)
    click.echo(f"imported {len(report.units)} units ({len(report.policies)} with policies) into suite "
               f"{report.suite.name} at {report.root}")
    for key, why in report.skipped_policies.items():
        click.echo(f"  policy skipped for {key}: {why}")
    for path, err in report.failed.items():
        click.echo(f"  NOT IMPORTED {Path(path).name}: {err}", err=True)
    if report.failed:
        click.echo(f"{len(report.failed)} release file(s) could not be imported (the rest were); fix or re-download "
                   f"them and run the same command again", err=True)
        sys.exit(1)


@data.command("export")
@click.option("--suite", "suite_name", required=True, metavar="SUITE")
@click.option("--format", "fmt", type=click.Choice(["imujoco", "minari"]), default="imujoco", show_default=True,
              help="imujoco: the official release layout (dataset/, xml/, policies/); minari: one Minari dataset "
                   "per unit, fsbench/<suite>/<Env>-<variant>-v0 (pip install 'fsbench[minari]').")
@click.option("--only", metavar="ENV[/VARIANT]", default=None, help="Export only this env's units, or one unit (minari).")
@click.option("--overwrite", is_flag=True, help="Replace Minari datasets of the same id under OUT (minari).")
@click.option("--root", type=click.Path(file_okay=False, path_type=Path), default=None, help=ROOT_HELP)
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
def export_cmd(suite_name: str, fmt: str, only: str | None, overwrite: bool, root: Path | None, out: Path) -> None:
    """Write a suite's trajectories, variant XMLs and SB3 policies in another layout under OUT.

    With ``--format minari`` OUT is the Minari datasets directory (what ``MINARI_DATASETS_PATH`` names
    when reading them back: ``MINARI_DATASETS_PATH=OUT python -c "import minari; minari.load_dataset(ID)"``).
    Each episode keeps its final observation (``final_obs.npz``; a store built before fsbench kept them
    regenerates them first, from the policy, one rollout per unit).
    """
    suite = resolve_suite(suite_name, root)
    if fmt == "minari":
        _export_minari(suite, open_store(suite, root), out, only, overwrite)
        return
    if only is not None or overwrite:
        raise FsbenchError("--only and --overwrite apply to --format minari")
    from fsbench.imujoco_format import export_imujoco

    report = export_imujoco(open_store(suite, root), out)
    if not report.units:
        raise DataError(f"nothing to export: no unit of {suite.name} is built", None,
                        f"fsbench data build --suite {suite.name}")
    click.echo(f"exported {len(report.units)} units ({len(report.policies)} with policies) of {suite.name} to {out}")
    for key, why in report.skipped.items():
        click.echo(f"  skipped {key}: {why}")


def _export_minari(suite: Suite, store: Store, out: Path, only: str | None, overwrite: bool) -> None:
    from fsbench.minari_export import export_minari

    report = export_minari(store, out, suite.select(only), overwrite=overwrite, progress=True)
    if not report.datasets and not report.failed:
        raise DataError(f"nothing to export: no unit of {suite.name} is built", None,
                        f"fsbench data build --suite {suite.name}")
    click.echo(f"exported {len(report.datasets)} Minari datasets of {suite.name} to {out}")
    for key, ident in report.datasets.items():
        click.echo(f"  {ident}  ({key})")
    for key, why in report.skipped.items():
        click.echo(f"  skipped {key}: {why}")
    for key, why in report.failed.items():
        click.echo(f"  FAILED {key}: {why}", err=True)
    if report.failed:
        sys.exit(1)


@data.command("ship")
@click.option("--suite", "suite_name", required=True, metavar="SUITE")
@click.option("--root", type=click.Path(file_okay=False, path_type=Path), default=None, help=ROOT_HELP)
@click.option("--dest", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where to write (default: the package's fsbench/shipped/<suite>).")
def ship_cmd(suite_name: str, root: Path | None, dest: Path | None) -> None:
    """Copy the suite's complete units into the package (maintainers; then commit fsbench/shipped/).

    Ships manifests, actor weights, variant XML and slim SB3 zips; trajectories are regenerated from
    the shipped policies on first use and checked against the manifest's sha256.
    """
    from fsbench.ship import ship

    suite = resolve_suite(suite_name, root)
    shipped = ship(suite, open_store(suite, root), dest)
    for key, size in shipped.items():
        click.echo(f"{key}: {size / 1e6:.2f} MB")
    click.echo(f"shipped {len(shipped)} of {len(suite.units())} units, {sum(shipped.values()) / 1e6:.1f} MB")
