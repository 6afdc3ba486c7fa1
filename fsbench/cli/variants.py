"""``fsbench variants``: browse the iMuJoCo variant catalog.

``fsbench variants list [--env ENV] [--category CAT]``, ``fsbench variants show ID`` and
``fsbench variants xml ID [--out PATH]``. IDs may be spelled any way :func:`fsbench.variants.parse_variant`
accepts (``Hopper/massinc-200-torsogeom``, ``Hopper-massinc-200-torsogeom``,
``fsbench/Hopper-massinc-200-torsogeom-v0``). Unknown names raise :class:`~fsbench.errors.UnknownNameError`,
which the console entry point prints as a one-line error with the closest valid names.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import click

from fsbench.errors import UnknownNameError
from fsbench.variants import (
    CATEGORIES,
    ENVS,
    GYM_BASE_IDS,
    base_model,
    categories,
    describe,
    list_variants,
    parse_variant,
    variant_xml,
)


def _canonical(what: str, name: str | None, choices: tuple[str, ...]) -> str | None:
    """``name`` as spelled in ``choices`` (case-insensitive); unknown names list the valid ones."""
    if name is None:
        return None
    if name in choices:
        return name
    folded = {c.lower(): c for c in choices}
    if name.lower() in folded:
        return folded[name.lower()]
    raise UnknownNameError(what, name, choices)


@click.group()
def variants() -> None:
    """Browse the iMuJoCo variant catalog (153 variants of Hopper, HalfCheetah and Walker2d)."""


@variants.command("list")
@click.option("--env", "env", metavar="ENV", default=None, help=f"Only this env ({', '.join(ENVS)}).")
@click.option("--category", metavar="CAT", default=None, help=f"Only this category ({', '.join(CATEGORIES)}).")
@click.option("-q", "--quiet", is_flag=True, help="Print only the variant ids, without the summary line.")
def list_cmd(env: str | None, category: str | None, quiet: bool) -> None:
    """List variants as Env/variant-id, one per line, then a summary of the counts per env."""
    env = _canonical("env", env, ENVS)
    category = _canonical("category", category, CATEGORIES)
    specs = list_variants(env, category)
    for spec in specs:
        click.echo(spec.key)
    if quiet:
        return
    counts = Counter(spec.env for spec in specs)
    scope = [env] if env is not None else list(ENVS)
    noun = "variant" if len(specs) == 1 else "variants"
    summary = f"{len(specs)} {noun}: " + ", ".join(f"{e} {counts[e]}" for e in scope)
    if env is not None and category is not None and not specs:
        summary += f" ({env} has no {category} variants; it has {', '.join(categories(env))})"
    click.echo(summary)


@variants.command("show")
@click.argument("variant_id", metavar="ID")
def show_cmd(variant_id: str) -> None:
    """Show what variant ID changes, with base and new values read from the compiled MuJoCo models."""
    import mujoco

    spec = parse_variant(variant_id)
    model = base_model(spec.env)
    if spec.element == "joint":
        obj, bodyid = mujoco.mjtObj.mjOBJ_JOINT, model.jnt_bodyid
    else:
        obj, bodyid = mujoco.mjtObj.mjOBJ_GEOM, model.geom_bodyid
    index = mujoco.mj_name2id(model, obj, spec.mj_name)
    body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(bodyid[index]))
    rows = [
        ("variant", spec.key),
        ("env", f"{spec.env} (Gymnasium {GYM_BASE_IDS[spec.env]})"),
        ("category", spec.category),
        ("kind", f"{spec.kind} ({'increase' if spec.direction == 'inc' else 'decrease'})"),
        ("percent", f"{spec.percent}%"),
        ("factor", f"x{spec.factor:g}"),
        ("part", spec.part),
        ("mujoco", f"{spec.element} {spec.mj_name!r} (body {body!r})"),
        ("gym id", spec.gym_id),
    ]
    width = max(len(k) for k, _ in rows) + 1
    for key, value in rows:
        click.echo(f"{key + ':':<{width}} {value}")
    click.echo("changes (compiled MuJoCo model, base -> variant):")
    for change in describe(spec):
        click.echo(f"  {change}")


@variants.command("xml")
@click.argument("variant_id", metavar="ID")
@click.option(
    "--out", "out", type=click.Path(dir_okay=False, writable=True, path_type=Path), default=None,
    help="Write the XML to this file instead of printing it.",
)
def xml_cmd(variant_id: str, out: Path | None) -> None:
    """Print (or write with --out) the MJCF XML of variant ID."""
    spec = parse_variant(variant_id)
    text = variant_xml(spec)
    if out is None:
        click.echo(text, nl=False)
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    click.echo(f"wrote {spec.key} to {out}", err=True)
