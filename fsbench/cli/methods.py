"""``fsbench methods``: list the installed method plugins and show one method's hyperparameters.

``list`` imports every plugin to describe it, so it is also the quickest way to find a broken one: a
plugin that fails to import, or two distributions claiming one name, shows up as an error row while
the other methods are listed normally (and the command still succeeds, since the installation as a
whole is usable).
"""

from __future__ import annotations

import click
from tabulate import tabulate  # type: ignore[import-untyped]

from fsbench import registry

DOC_WIDTH = 72
"""Wrap width of a config field's description in ``methods show`` (some are a paragraph long)."""


def _rows() -> list[list[str]]:
    rows: list[list[str]] = []
    for name, entry in registry.available_methods().items():
        try:
            cls = registry.load_method(name)
        except registry.PluginLoadError as exc:
            rows.append([name, entry.distribution, entry.version, f"ERROR: failed to load: {exc.reason}"])
            continue
        rows.append([name, entry.distribution, entry.version, registry.class_summary(cls)])
    for name, entries in registry.method_collisions().items():
        dists = " and ".join(e.distribution for e in entries)
        rows.append([name, ", ".join(e.distribution for e in entries), ", ".join(e.version for e in entries),
                     f"ERROR: name registered by {dists}; uninstall one"])
    return sorted(rows, key=lambda r: r[0])


@click.group("methods")
def methods() -> None:
    """List and inspect the few-shot imitation methods installed as plugins."""


@methods.command("list")
def list_methods() -> None:
    """Every method registered under the `fsbench.methods` entry-point group."""
    rows = _rows()
    if not rows:
        click.echo(f"No methods installed. Install a distribution that registers the '{registry.GROUP}' "
                   "entry-point group (the reference methods: `pip install -e methods`).")
        return
    click.echo(tabulate(rows, headers=["name", "distribution", "version", "description"], tablefmt="simple"))


@methods.command("show")
@click.argument("name")
def show(name: str) -> None:
    """Entry point, distribution and hyperparameters (with defaults and docs) of method NAME."""
    entry = registry.get_method(name)
    cls = registry.load_method(name)
    click.echo(f"{entry.name}: {registry.class_summary(cls)}")
    click.echo(f"  entry point:  {entry.name} = {entry.value}")
    click.echo(f"  distribution: {entry.distribution} {entry.version}")
    click.echo(f"  uses folds:   {'yes (pretrained per held-out category)' if cls.uses_folds else 'no'}")  # type: ignore[attr-defined]
    fields = registry.config_fields(cls)
    if not fields:
        click.echo("  config: (no hyperparameters)")
        return
    click.echo("  config (override with --method-config KEY=VALUE):")
    table = [[f.name, f.type, f.default, f.doc.replace("\n", " ")] for f in fields]
    text = tabulate(table, headers=["key", "type", "default", "description"], tablefmt="simple",
                    maxcolwidths=[None, None, None, DOC_WIDTH])
    click.echo("\n".join("    " + line for line in text.splitlines()))
