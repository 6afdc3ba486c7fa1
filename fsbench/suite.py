"""Suites: declarative specs (``fsbench/suites/*.toml``) of which policies and rollouts a dataset holds.

A suite names its envs and variants, the SAC configuration (SB3 keyword arguments that differ from
SB3's defaults, total steps, checkpoint interval), the rollout configuration (trajectories per variant,
steps per trajectory, deterministic actions) and the evaluation protocol used to record each policy's
return and forward distance. ``tiny`` is for tests, ``mini`` is shipped, ``imujoco`` is the paper's.

**One way to find a suite** (:func:`get_suite`, used by ``fsbench data``, ``run``, ``leaderboard``, the
gate, the pytest plugin and :mod:`fsbench.loading`): a name is, in this order,

1. a suite shipped with fsbench (``fsbench/suites/<name>.toml``);
2. a suite imported with ``fsbench data import-imujoco`` (its ``suite.json`` at the store root,
   ``<data home>/suites/<name>`` or ``--root``; :mod:`fsbench.imujoco_format`);
3. a user's own suite: a ``suite.toml`` in the same format as the shipped ones, at the store root
   (``<data home>/suites/<name>/suite.toml`` or ``<root>/suite.toml``), whose ``name`` must be ``<name>``.

**Base models** (``base_models = "v5" | "v3"``, default ``"v5"``): which Gymnasium model the variants
are applied to. ``"v5"`` is Gymnasium's v5 XML (what ``mini`` and ``tiny`` are built on); ``"v3"`` is
the v3-era XML the paper's release was generated with (Hopper and HalfCheetah are the same file;
Walker2d's right foot has friction 0.9 instead of 1.9). See README, "Base models: v3 and v5".

**Training-only variants** (``training_variants = [...]``): targets that only the methods which learn
from other variants (``uses_folds``: Meta-Learning, Multi-Task) see, in the folds of the other
categories. They are never evaluated and never a query, so the evaluation variants, their cells and the
main job (Fine-Tuning, which reads no fold) stay what they were; they exist so a leave-one-category-out
fold trains on more than the one variant per category that ``mini`` evaluates (the paper's folds train
on ~100). A training-only variant's unit is built, shipped and checked like any other; its role is
:attr:`Unit.role` ``"training"``. ``[sac] training_trainer`` may train them with another SAC trainer
than the evaluation targets (``mini``: the batched trainer, so the round-1 SB3 units stay valid).
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
import tomllib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from fsbench.errors import DataError, FsbenchError, UnknownNameError
from fsbench.paths import data_home
from fsbench.variants import BASE_MODELS, ENVS, VariantSpec, all_variants, parse_variant

SAC_TRAINERS = ("sb3", "batched")
"""The values of ``[sac] trainer``."""


@dataclass(frozen=True)
class SACConfig:
    """How every policy of the suite (base and targets) is trained with SB3 SAC."""

    total_timesteps: int | dict[str, int]
    """Environment steps per policy (the paper: 1e6), or a table of steps per env."""
    checkpoint_every: int
    """Steps between resumable checkpoints (model + replay buffer)."""
    kwargs: dict[str, Any] = field(default_factory=dict)
    """SB3 ``SAC(...)`` keyword arguments that differ from SB3's defaults."""
    trainer: str = "sb3"
    """``"sb3"``: one SB3 ``SAC.learn`` per unit. ``"batched"``: :mod:`fsbench.sac`, the same algorithm with
    the units of one env trained together as the agents of one process (see README, "Batched SAC").
    The default stays SB3 itself: the batched trainer is faster only when several units share a task."""
    training_trainer: str | None = None
    """The trainer of the training-only variants' targets (``None``: :attr:`trainer`)."""

    def __post_init__(self) -> None:
        for name, value in (("trainer", self.trainer), ("training_trainer", self.training_trainer)):
            if value is not None and value not in SAC_TRAINERS:
                raise FsbenchError(f"[sac] {name} = {value!r} is not a SAC trainer: choose one of "
                                   f"{', '.join(repr(t) for t in SAC_TRAINERS)}")

    def trainer_for(self, unit: Unit) -> str:
        """The SAC trainer that builds ``unit`` (``"sb3"`` or ``"batched"``)."""
        if unit.role == "training" and self.training_trainer is not None:
            return self.training_trainer
        return self.trainer

    def steps_for(self, env: str) -> int:
        """The training budget of a policy of ``env``."""
        if isinstance(self.total_timesteps, dict):
            return int(self.total_timesteps[env])
        return int(self.total_timesteps)


@dataclass(frozen=True)
class RolloutConfig:
    """How the offline trajectories of each variant are generated from its target policy.

    An iMuJoCo trajectory is ``steps`` consecutive env steps; when an episode ends inside it the env is
    reset and the trajectory carries on (the official ``sampler.py`` slices files into 1000-step blocks).
    """

    trajectories: int
    steps: int
    deterministic: bool = True


@dataclass(frozen=True)
class EvalConfig:
    """How a policy's return and forward distance are measured (the official README's loop)."""

    runs: int
    steps: int = 1000


@dataclass(frozen=True)
class Unit:
    """One policy of a suite: the base policy of ``env`` (``variant is None``) or a variant's target."""

    env: str
    variant: VariantSpec | None
    models: str = "v5"
    """The base models of the suite (``"v5"`` or ``"v3"``): which base env a base unit is trained in. A
    variant carries its own (:attr:`VariantSpec.models`)."""
    training_only: bool = False
    """A training-only variant's target (see the module docstring): in folds, never evaluated."""

    @property
    def role(self) -> str:
        """``"base"`` (the env's base policy, what Fine-Tuning pretrains on), ``"evaluation"`` (a variant
        whose tasks are evaluated) or ``"training"`` (a training-only variant)."""
        return "base" if self.variant is None else "training" if self.training_only else "evaluation"

    @property
    def key(self) -> str:
        """``Env/base`` or ``Env/<variant-id>``; the unit's directory in the store."""
        return f"{self.env}/base" if self.variant is None else self.variant.key

    @property
    def is_base(self) -> bool:
        return self.variant is None

    def __str__(self) -> str:
        return self.key


@dataclass(frozen=True)
class Suite:
    """A dataset definition; see the module docstring."""

    name: str
    description: str
    envs: tuple[str, ...]
    variants: tuple[VariantSpec, ...]
    """The evaluation variants: every one is evaluated, in the fold of its own category."""
    seed: int
    sac: SACConfig
    rollouts: RolloutConfig
    evaluation: EvalConfig
    ship: bool = False
    """Whether the suite's policies are committed inside the package (``fsbench/shipped/<name>``)."""
    base_models: str = "v5"
    """The Gymnasium models the variants are applied to (see the module docstring)."""
    training_variants: tuple[VariantSpec, ...] = ()
    """Training-only variants (see the module docstring): in the training side of folds, never evaluated."""

    def variants_of(self, env: str) -> list[VariantSpec]:
        """The evaluation variants of ``env``."""
        return [v for v in self.variants if v.env == env]

    def training_variants_of(self, env: str) -> list[VariantSpec]:
        """The training-only variants of ``env``."""
        return [v for v in self.training_variants if v.env == env]

    def units(self) -> list[Unit]:
        """Every policy the suite holds: per env the base policy, the evaluation variants' targets, then
        the training-only variants' targets."""
        out: list[Unit] = []
        for env in self.envs:
            out.append(Unit(env, None, self.base_models))
            out.extend(Unit(env, v, self.base_models) for v in self.variants_of(env))
            out.extend(Unit(env, v, self.base_models, training_only=True) for v in self.training_variants_of(env))
        return out

    def unit(self, key: str) -> Unit:
        for u in self.units():
            if u.key == key:
                return u
        raise UnknownNameError(f"unit of suite {self.name}", key, [u.key for u in self.units()],
                               f"fsbench data status --suite {self.name}")

    def select(self, only: str | Sequence[str] | None) -> list[Unit]:
        """Units matching ``--only ENV`` or ``--only ENV/VARIANT`` (``ENV/base`` for the base policy).

        Several selections (``--only`` given more than once) give their union, in the order named, each
        unit once: ``fsbench data build --only Hopper/a --only Hopper/b`` trains exactly those two
        targets (one batched group with ``--workers 1``), which is how a build is cut into pieces
        that each finish within a sitting."""
        if not only:
            return self.units()
        if not isinstance(only, str):
            out: list[Unit] = []
            for one in only:
                out += [u for u in self.select(one) if u not in out]
            return out
        if "/" not in only:
            if only not in self.envs:
                raise UnknownNameError(f"env of suite {self.name}", only, self.envs)
            return [u for u in self.units() if u.env == only]
        return [self.unit(only)]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["variants"] = [v.key for v in self.variants]
        d["envs"] = list(self.envs)
        # defaults are left out, so the hashes of suites that predate a field stay what they were
        if self.base_models == "v5":
            del d["base_models"]
        if self.training_variants:
            d["training_variants"] = [v.key for v in self.training_variants]
        else:
            del d["training_variants"]
        if d["sac"]["training_trainer"] is None:
            del d["sac"]["training_trainer"]
        return d

    def config_hash(self) -> str:
        """SHA-256 of the suite's full configuration."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()

    def unit_config(self, unit: Unit) -> dict[str, Any]:
        """Everything one unit's artifacts depend on: adding a variant to a suite, or editing its
        description, leaves the units already built valid."""
        return {"suite": self.name, "seed": self.seed, "unit": unit.key,
                "sac": {"total_timesteps": self.sac.steps_for(unit.env), "checkpoint_every": self.sac.checkpoint_every,
                        "kwargs": self.sac.kwargs,
                        # only a non-default trainer is recorded, so units built before the field existed stay valid
                        **({} if self.sac.trainer_for(unit) == "sb3" else {"trainer": self.sac.trainer_for(unit)})},
                "rollouts": asdict(self.rollouts), "evaluation": asdict(self.evaluation),
                **({} if self.base_models == "v5" else {"base_models": self.base_models})}

    def unit_config_hash(self, unit: Unit) -> str:
        return hashlib.sha256(json.dumps(self.unit_config(unit), sort_keys=True).encode()).hexdigest()


def _from_toml(data: dict[str, Any]) -> Suite:
    envs = tuple(data["envs"])
    for env in envs:
        if env not in ENVS:
            raise UnknownNameError("env", env, ENVS)
    if data["variants"] == "all":
        variants = tuple(v for v in all_variants() if v.env in envs)
    else:
        variants = tuple(parse_variant(v) for v in data["variants"])
    for v in variants:
        if v.env not in envs:
            raise FsbenchError(f"suite {data['name']}: variant {v.key} is not of one of its envs {envs}")
    models = str(data.get("base_models", "v5"))
    if models not in BASE_MODELS:
        raise FsbenchError(f"suite {data['name']}: base_models = {models!r}: choose one of "
                           f"{', '.join(repr(m) for m in BASE_MODELS)}")
    variants = tuple(replace(v, models=models) for v in variants)
    training = tuple(replace(parse_variant(v), models=models) for v in data.get("training_variants", []))
    for v in training:
        if v.env not in envs:
            raise FsbenchError(f"suite {data['name']}: training variant {v.key} is not of one of its envs {envs}")
    both = {v.key for v in variants} & {v.key for v in training}
    if both:
        raise FsbenchError(f"suite {data['name']}: {', '.join(sorted(both))} cannot be both an evaluation and a "
                           "training-only variant")
    return Suite(
        name=data["name"], description=data.get("description", ""), envs=envs, variants=variants,
        seed=int(data.get("seed", 0)), sac=SACConfig(**data["sac"]), rollouts=RolloutConfig(**data["rollouts"]),
        evaluation=EvalConfig(**data["evaluation"]), ship=bool(data.get("ship", False)), base_models=models,
        training_variants=training,
    )


SUITE_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
"""What a suite name may be: it names a directory under ``<data home>/suites``, so no path separators,
no leading dot (``.``, ``..``) and nothing a shell or file system treats specially."""


def check_suite_name(name: str) -> str:
    """``name`` if it is a valid suite name (:data:`SUITE_NAME_RE`); :class:`FsbenchError` otherwise.

    Checked before a store path is built from the name, so ``--suite ../../x`` can never read or write
    outside the data home.
    """
    if not isinstance(name, str) or not SUITE_NAME_RE.match(name):
        raise FsbenchError(f"invalid suite name {name!r}: use 1-64 letters, digits, '-', '_' or '.', starting with a "
                           "letter or digit (e.g. imujoco-official)")
    return name


USER_SUITE_FILE = "suite.toml"
"""A user's own suite definition, at its store root (see the module docstring)."""


def suite_names() -> list[str]:
    """The suites shipped with fsbench."""
    return sorted(p.name[:-5] for p in resources.files("fsbench.suites").iterdir() if p.name.endswith(".toml"))


@functools.cache
def _shipped_suite(name: str) -> Suite:
    text = resources.files("fsbench.suites").joinpath(f"{name}.toml").read_text()
    return _from_toml(tomllib.loads(text))


def store_root(name: str, root: str | Path | None = None) -> Path:
    """Where the store of suite ``name`` lives: ``root`` if given, else ``<data home>/suites/<name>``.

    The name is checked first (:func:`check_suite_name`): it becomes a directory name.
    """
    check_suite_name(name)
    return Path(root) if root is not None else data_home() / "suites" / name


def load_suite_file(path: str | Path) -> Suite:
    """A suite from a TOML file in the format of ``fsbench/suites/*.toml`` (a user's own suite)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
        suite = _from_toml(data)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, KeyError, TypeError) as exc:
        raise DataError(f"{path.name} does not define a suite ({type(exc).__name__}: {exc})", path) from exc
    check_suite_name(suite.name)
    return suite


def local_suite_names(root: str | Path | None = None) -> list[str]:
    """Suites found in the data home (or in ``root``, a directory of store roots): imported ones
    (``suite.json``) and users' own (``suite.toml``)."""
    from fsbench.imujoco_format import SUITE_FILE

    base = Path(root) if root is not None else data_home() / "suites"
    try:
        return sorted(p.name for p in base.iterdir()
                      if SUITE_NAME_RE.match(p.name) and ((p / SUITE_FILE).is_file() or (p / USER_SUITE_FILE).is_file()))
    except OSError:
        return []


def get_suite(name: str, root: str | Path | None = None) -> Suite:
    """The suite ``name``: shipped, imported, or a user's ``suite.toml`` (see the module docstring).

    ``root`` is the suite's store root (``--root``) when it is not ``<data home>/suites/<name>``.
    Shipped suites are parsed once per process; imported and user suites are read from disk on every
    call (a re-import is seen at once; ``suite.json`` is a few KB). An unknown name raises
    :class:`~fsbench.errors.UnknownNameError` listing the shipped and local suites.
    """
    if name in suite_names():
        return _shipped_suite(name)
    from fsbench.imujoco_format import load_imported_suite

    where = store_root(name, root)
    imported = load_imported_suite(name, where)
    if imported is not None:
        return imported
    user = where / USER_SUITE_FILE
    if user.is_file():
        suite = load_suite_file(user)
        if suite.name != name:
            raise DataError(f"{USER_SUITE_FILE} defines suite {suite.name!r}, not {name!r}", user)
        return suite
    raise UnknownNameError("suite", name, suite_names() + local_suite_names(),
                           f"ls fsbench/suites {data_home() / 'suites'}`; import the official release with "
                           f"`fsbench data import-imujoco DIR`, or write `{where / USER_SUITE_FILE}")


resolve_suite = get_suite
"""Another name of :func:`get_suite` (what ``fsbench data`` called its own resolver)."""
