"""Interop with the official iMuJoCo release layout (import it into a store, export a store as it).

The official release (https://github.com/mpatacchiola/imujoco, files from zenodo) unzips into::

    dataset/sac-<env>-<variant>.npz     key ``data``: rows ``[obs | action | ...]``, trajectories back to back
    xml/<env>-<variant>.xml             the variant's MJCF
    policies/sac-<env>-<variant>.zip    the SB3 SAC model that generated the trajectories

Conventions, as in the release's ``sampler.py`` (``sac-hopper-massdec_25_leggeom.npz``):

- ``<env>`` is lowercase: ``hopper``, ``halfcheetah``, ``walker2d``. Export writes exactly that; import
  accepts any case (``HalfCheetah``, ``half_cheetah``). The release's naming of the base envs is not
  documented: fsbench writes and reads ``<variant>`` = ``base`` for them (an assumption).
- ``<variant>`` is the catalog id with underscores for dashes (``massdec_25_leggeom``); import accepts
  either separator.
- The rows of ``data`` start with the observation (Hopper 11 columns, HalfCheetah and Walker2d 17)
  and the action (3, 6, 6): ``sampler.py`` reads exactly ``data[:, :obs]`` and ``data[:, obs:obs+act]``.
  Import accepts rows of obs + act + 0, 1 or 2 columns (:data:`EXTRA_COLUMNS`: nothing, a reward, a
  reward and a done flag; they are ignored) and refuses any other width: a Walker2d file (23-25
  columns) misnamed as Hopper (14-16) would otherwise pass as Hopper data. Export writes one extra
  column, the reward, so a file fsbench wrote reads in ``sampler.py`` unchanged.
- Rows are ``trajectories x steps`` (100 x 1000 in the release), trajectory after trajectory.

**Untrusted input.** A release directory comes from elsewhere, so import reads it as data only and
checks everything before writing anything:

- ``.npz``: every member's declared uncompressed size is read from the zip directory and refused above
  :data:`MAX_NPZ_MEMBER_BYTES` before anything is decompressed (a 1 MB file that inflates to 3 GB is
  refused without allocating); the ``.npy`` header is read first, so non-real dtypes (complex, object,
  bool, strings) and wrong widths are refused before the array is; no pickles (``allow_pickle=False``).
- MJCF: at most :data:`MAX_XML_BYTES`, no ``<include>`` and no ``file=`` attribute (MuJoCo would read
  those files from this machine), and it must compile on its own with MuJoCo into a model with the
  env's number of actuators.
- SB3 zips are never given to SB3's loader, which unpickles: :mod:`fsbench.sb3_zip` reads the weights
  with ``torch.load(weights_only=True)`` and ``data`` as plain JSON, the actor is rebuilt from the
  weights (:func:`fsbench.policy.from_sb3_state_dict`), and the stored ``policy_sb3.zip`` is a fresh
  zip SB3 wrote in this process from those weights, so no byte of the original's pickles is stored or
  exported (the manifest records the original's sha256 under ``import.files``).
- Suite names are checked (:func:`fsbench.suite.check_suite_name`) before any path is built from them.

The release records neither rewards nor episode boundaries, so imported :class:`Trajectories` have
``rewards`` NaN, ``terminated``/``truncated`` False and ``reset_seeds`` -1 everywhere: they are good
for imitation (obs/action pairs), not for scoring a return. Imported data are a *suite* of their own
(default name ``imujoco-official``): :func:`import_imujoco` writes a ``suite.json`` at the store root
describing it (:class:`ImportedSuite`, the variants found), which :func:`load_imported_suite` reads
back. :func:`fsbench.suite.get_suite` finds it there, so every command (``fsbench data``, ``run``,
``leaderboard``, the gate, the pytest plugin) and :mod:`fsbench.loading` take ``--suite
imujoco-official`` like a built suite.

**A first-class suite.** Next to ``suite.json`` the import writes ``splits.json``: the folds (leave one
category out per env) and the support indices of every variant, K and seed
(:func:`fsbench.tasks.split_manifest` of the imported suite, with its sha256), so the splits of that
copy of the data are fixed and ``fsbench data verify`` reports when fsbench would now choose others.
Rewards are measured in envs built from **the release's own XMLs** (the stored ``variant.xml``,
checksum-verified whenever an env is made; :func:`make_imported_env`), with Gymnasium's v5 env
classes, whose constructor defaults equal the v3 ones (README, "Base models: v3 and v5"): every
imported variant is registered as ``fsbench-<suite>/<Env>-<variant-id>-v0`` when the suite is loaded.

**A damaged file does not stop the import.** Each unit is read and checked before anything of it is
written; a unit with a damaged or missing file is left out and reported (:attr:`ImportReport.failed`,
a :class:`DataError` naming the file), the others are imported (``fsbench data import-imujoco`` exits
1 after listing them). ``strict=True`` refuses the whole import on the first bad file instead.

The release ships no base policy (Fine-Tuning's starting point) and no base trajectories. Import
reads them when present as ``sac-<env>-base.npz`` / ``.zip`` (the names fsbench's export writes);
without them a run of a method that needs a base policy stops with an error naming the missing unit.
"""

from __future__ import annotations

import io
import json
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fsbench.errors import DataError, FsbenchError, UnknownNameError
from fsbench.store import (
    POLICY,
    POLICY_SB3,
    TRAJECTORIES,
    VARIANT_XML,
    Problem,
    Store,
    atomic_write,
    atomic_write_json,
    read_regular,
)
from fsbench.suite import EvalConfig, RolloutConfig, SACConfig, Suite, Unit, check_suite_name
from fsbench.trajectories import Trajectories
from fsbench.variants import ENVS, VariantSpec, all_variants, get_variant

DEFAULT_SUITE = "imujoco-official"
"""The suite name imported official data are stored under unless told otherwise."""

OFFICIAL_STEPS = 1000
"""Steps per trajectory in the official release (``sampler.py``'s ``tot_steps``)."""

DIMS: dict[str, tuple[int, int]] = {"Hopper": (11, 3), "HalfCheetah": (17, 6), "Walker2d": (17, 6)}
"""(obs columns, action columns) at the start of every ``data`` row, per env."""

FILE_ENV: dict[str, str] = {"Hopper": "hopper", "HalfCheetah": "halfcheetah", "Walker2d": "walker2d"}
"""How each env is spelled in the release's file names (lowercase, as in ``sampler.py``)."""

EXTRA_COLUMNS: tuple[int, ...] = (0, 1, 2)
"""Columns accepted after obs + action: none (the pairs ``sampler.py`` reads), a reward (what export
writes), a reward and a done flag. Other widths are refused (see the module docstring)."""

MAX_NPZ_MEMBER_BYTES = 1 << 30
"""Largest declared uncompressed size of an ``.npz`` member (a release file is ~20 MB: 1e5 rows x 25 float64)."""

MAX_XML_BYTES = 4 << 20
"""Largest MJCF file read (a variant's XML is a few KB)."""

MAX_ZIP_BYTES = 512 << 20
"""Largest SB3 zip read (a 1e6-step SAC zip is a few MB)."""

SUITE_FILE = "suite.json"
"""The description of an imported suite, at its store root."""

SUITE_FORMAT = "fsbench.imported-suite/1"

SPLITS_FILE = "splits.json"
"""The folds and supports of an imported suite, at its store root (see the module docstring)."""

_NAME_RE = re.compile(r"^(?:sac-)?(?P<env>[A-Za-z0-9_]+)-(?P<variant>[A-Za-z0-9_-]+)$")


# ------------------------------------------------------------------------------------------ names


def _canonical_env(token: str) -> str | None:
    """``Hopper`` for ``hopper``/``HOPPER``, ``HalfCheetah`` for ``half_cheetah``...; None if unknown."""
    folded = token.lower().replace("_", "")
    for env in ENVS:
        if env.lower() == folded:
            return env
    return None


def file_stem(unit: Unit) -> str:
    """``<env>-<variant>`` as the release spells it (``hopper-massdec_25_leggeom``, ``hopper-base``)."""
    variant = "base" if unit.variant is None else unit.variant.id.replace("-", "_")
    return f"{FILE_ENV[unit.env]}-{variant}"


def parse_file_name(path: Path) -> Unit:
    """The unit a release file (``sac-<env>-<variant>.npz``, ``<env>-<variant>.xml``...) belongs to.

    Raises :class:`DataError` naming the file when the name does not follow the layout or names an
    env or variant that is not in the iMuJoCo catalog.
    """
    m = _NAME_RE.match(path.stem)
    env = _canonical_env(m["env"]) if m else None
    if m is None or env is None:
        raise DataError(f"cannot tell the env and variant from the file name {path.name!r} (expected "
                        f"sac-<env>-<variant>{path.suffix} with env one of {', '.join(FILE_ENV.values())})", path)
    vid = m["variant"].lower().replace("_", "-")
    if vid == "base":
        return Unit(env, None)
    try:
        return Unit(env, get_variant(env, vid))
    except UnknownNameError as exc:
        raise DataError(f"{path.name} names no iMuJoCo variant: {exc}", path) from exc


def _index(folder: Path, suffix: str) -> dict[str, Path]:
    """Release files of ``folder`` by unit key (files that do not parse are left to the caller)."""
    out: dict[str, Path] = {}
    if not folder.is_dir():
        return out
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() == suffix:
            try:
                out[parse_file_name(p).key] = p
            except DataError:
                continue
    return out


# ------------------------------------------------------------------------------------------ suites


@dataclass(frozen=True, order=True)
class ImportedVariant(VariantSpec):
    """A variant of an imported suite: the catalog variant, with its env built from the release's XML.

    Only :attr:`gym_id` differs from the catalog's spec: ``fsbench-<suite>/<Env>-<id>-v0``, registered
    by :func:`register_imported_envs` with :func:`make_imported_env` as entry point, so the runner and
    the builder (which ``gym.make(variant.gym_id)``) evaluate in the release's model.
    """

    suite: str = ""

    @property
    def gym_id(self) -> str:
        return f"fsbench-{self.suite}/{self.env}-{self.id}-v0"


def _imported_variant(v: VariantSpec, suite: str) -> ImportedVariant:
    return ImportedVariant(v.env, v.kind, v.percent, v.part, suite=suite)


@dataclass(frozen=True)
class ImportedSuite(Suite):
    """A suite whose data were imported rather than built: only the units found exist.

    :meth:`Suite.units` lists a base unit for every env; the release may hold no base files, so
    ``bases`` names the envs whose base unit was imported and :meth:`units` lists only those.
    """

    bases: tuple[str, ...] = ()
    source: str = ""
    """The directory the data were imported from (for the re-import command in error messages)."""

    def units(self) -> list[Unit]:
        out: list[Unit] = []
        for env in self.envs:
            if env in self.bases:
                out.append(Unit(env, None))
            out.extend(Unit(env, v) for v in self.variants_of(env))
        return out


def make_imported_suite(name: str, units: list[Unit], trajectories: int, steps: int, source: str = "") -> ImportedSuite:
    """The :class:`ImportedSuite` holding ``units`` (any order; stored in catalog order).

    The SAC configuration records what the paper states for the release (SB3 SAC defaults, 1e6
    steps); fsbench never trains it.
    """
    order = {v.key: i for i, v in enumerate(all_variants())}
    envs = tuple(e for e in ENVS if any(u.env == e for u in units))
    found = {u.variant.key: u.variant for u in units if u.variant is not None}
    variants = tuple(_imported_variant(found[k], name) for k in sorted(found, key=order.__getitem__))
    bases = tuple(e for e in envs if any(u.env == e and u.is_base for u in units))
    return ImportedSuite(
        name=name, description=f"iMuJoCo data imported from the official release layout ({source or 'unknown source'})",
        envs=envs, variants=variants, seed=0, sac=SACConfig(total_timesteps=1_000_000, checkpoint_every=50_000),
        rollouts=RolloutConfig(trajectories=trajectories, steps=steps, deterministic=True),
        evaluation=EvalConfig(runs=5, steps=OFFICIAL_STEPS), bases=bases, source=source)


def _suite_to_json(suite: ImportedSuite) -> dict[str, Any]:
    return {"format": SUITE_FORMAT, "suite": suite.to_dict()}


def _suite_from_json(data: dict[str, Any], path: Path) -> ImportedSuite:
    try:
        if data.get("format") != SUITE_FORMAT:
            raise ValueError(f"format {data.get('format')!r}, expected {SUITE_FORMAT!r}")
        d = data["suite"]
        from fsbench.variants import parse_variant

        return ImportedSuite(
            name=d["name"], description=d.get("description", ""), envs=tuple(d["envs"]),
            variants=tuple(_imported_variant(parse_variant(v), d["name"]) for v in d["variants"]), seed=int(d.get("seed", 0)),
            sac=SACConfig(**d["sac"]), rollouts=RolloutConfig(**d["rollouts"]), evaluation=EvalConfig(**d["evaluation"]),
            ship=bool(d.get("ship", False)), bases=tuple(d.get("bases", ())), source=str(d.get("source", "")))
    except (KeyError, TypeError, ValueError, FsbenchError) as exc:
        raise DataError(f"{SUITE_FILE} does not describe an imported suite ({exc})", path) from exc


def suite_root(name: str, root: str | Path | None = None) -> Path:
    """Where the store of suite ``name`` lives (:func:`fsbench.suite.store_root`)."""
    from fsbench.suite import store_root

    return store_root(name, root)


def load_imported_suite(name: str, root: str | Path | None = None) -> ImportedSuite | None:
    """The imported suite ``name`` (from ``suite.json`` at its store root), or None if there is none.

    Registers its variants' envs with Gymnasium (:func:`register_imported_envs`) as a side effect, so
    any process that resolves the suite (a runner worker included) can ``gym.make`` them.
    """
    path = suite_root(name, root) / SUITE_FILE
    data = _read_json(path, 16 << 20)
    if data is None:
        return None
    if not isinstance(data, dict):
        raise DataError(f"{SUITE_FILE} does not describe an imported suite (not a JSON object)", path)
    suite = _suite_from_json(data, path)
    if suite.name != name:
        raise DataError(f"{SUITE_FILE} describes suite {suite.name!r}, not {name!r}", path)
    register_imported_envs(suite, None if root is None else str(Path(root).resolve()))
    return suite


def register_imported_envs(suite: ImportedSuite, root: str | None = None) -> None:
    """Register ``fsbench-<suite>/<Env>-<id>-v0`` for every variant of ``suite`` (idempotent; an entry
    registered for another store root is replaced)."""
    import gymnasium as gym

    from fsbench.envs import MAX_EPISODE_STEPS

    for v in suite.variants:
        kwargs = {"env": v.env, "suite": suite.name, "unit": v.key, "root": root}
        spec = gym.registry.get(v.gym_id)
        if spec is not None and spec.kwargs == kwargs:
            continue
        if spec is not None:
            del gym.registry[v.gym_id]
        gym.register(v.gym_id, entry_point="fsbench.imujoco_format:make_imported_env", kwargs=kwargs,
                     max_episode_steps=MAX_EPISODE_STEPS)


def make_imported_env(env: str, suite: str, unit: str, root: str | None = None, **kwargs: Any) -> Any:
    """The unwrapped env of an imported variant, on the release's own MJCF (the registered entry point).

    The stored ``variant.xml`` is checked against its manifest's sha256 every time (a few KB), so an
    env is never built from an edited model. The env class is Gymnasium's v5 one, whose constructor
    defaults (frame skip, reset noise, healthy ranges, control cost, observation) equal the v3 env's;
    README "Base models: v3 and v5" lists what still differs.
    """
    from fsbench.envs import _env_class
    from fsbench.variants import quiet_settotalmass

    imported = load_imported_suite(suite, root)
    if imported is None:
        raise DataError(f"suite {suite} is not imported here (no {SUITE_FILE})", suite_root(suite, root) / SUITE_FILE)
    store = ImportedStore(imported, root)
    path = store.verified_path(imported.unit(unit), VARIANT_XML)
    kwargs.setdefault("xml_file", str(path.resolve()))
    with quiet_settotalmass():
        return _env_class(env)(**kwargs)


class ImportedStore(Store):
    """A :class:`Store` of imported data: errors say to re-import, and policies are optional.

    The release may lack a unit's SB3 zip (or fsbench was told to skip one that does not load), so a
    unit is only expected to hold the policy files its manifest records.
    """

    suite: ImportedSuite

    def __init__(self, suite: ImportedSuite, root: str | Path | None = None):
        super().__init__(suite, root)

    def rebuild_command(self, unit: Unit) -> str:
        src = self.suite.source or "DIR"
        return f"fsbench data import-imujoco {src} --suite {self.suite.name} --root {self.root}"

    def verify(self, units: list[Unit] | None = None) -> list[Problem]:
        problems = super().verify(units)
        out = []
        for p in problems:
            if p.file == POLICY:
                try:
                    m = self.manifest(self.suite.unit(p.unit)) or {}
                except DataError:
                    m = {}
                if m.get("import", {}).get("policy") is False:
                    continue  # the release had no (usable) policy for this unit: not a fault of the store
            out.append(p)
        return out + split_problems(self.suite, self.root)


def open_store(suite: Suite, root: str | Path | None = None) -> Store:
    """The right store class for ``suite``: :class:`ImportedStore` for imported suites."""
    if isinstance(suite, ImportedSuite):
        return ImportedStore(suite, root)
    return Store(suite, root)


# ------------------------------------------------------------------------------------------ import


def _data_header(path: Path, env: str) -> None:
    """Check the ``.npz`` from its zip directory and its ``data`` array's ``.npy`` header, before any data
    is decompressed: declared sizes, dtype and width (see the module docstring); DataError naming ``path``."""
    import zipfile

    obs_dim, act_dim = DIMS[env]
    widths = [obs_dim + act_dim + k for k in EXTRA_COLUMNS]
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
            for info in infos:
                if info.file_size > MAX_NPZ_MEMBER_BYTES:
                    raise DataError(f"{path.name}: member {info.filename} declares {info.file_size} bytes uncompressed, "
                                    f"more than the {MAX_NPZ_MEMBER_BYTES} fsbench reads (checked before decompressing)",
                                    path)
            names = [i.filename for i in infos]
            if "data.npy" not in names:
                held = ", ".join(n.removesuffix(".npy") for n in names) or "nothing"
                raise DataError(f"{path.name} has no array 'data' (it holds {held})", path)
            with z.open("data.npy") as fh:
                version = np.lib.format.read_magic(fh)
                read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, dtype = read_header(fh)  # the header only: no data is read
    except DataError:
        raise
    except Exception as exc:  # zipfile.BadZipFile, a bad .npy header, OSError...
        raise DataError(f"cannot read {path.name} as an .npz file ({type(exc).__name__}: {exc})", path) from exc
    if dtype.kind not in "fiu":
        what = "complex numbers" if dtype.kind == "c" else "Python objects (pickled)" if dtype.kind == "O" else "not numbers"
        raise DataError(f"{path.name}: 'data' holds {dtype} ({what}); it must hold real numbers (float or int)", path)
    if len(shape) != 2 or shape[1] not in widths:
        raise DataError(f"{path.name}: 'data' has shape {shape}; a {env} file has rows of {obs_dim} obs + {act_dim} "
                        f"action columns, optionally followed by a reward and a done flag: "
                        f"{' or '.join(map(str, widths))} columns", path)


def read_data_file(path: Path, env: str, steps: int = OFFICIAL_STEPS) -> Trajectories:
    """The trajectories of one release ``.npz`` (see the module docstring for what is unknown and refused)."""
    obs_dim, act_dim = DIMS[env]
    _data_header(path, env)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = z["data"]
    except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError, EOFError (truncated member)...
        raise DataError(f"cannot read {path.name} as an .npz file ({type(exc).__name__}: {exc})", path) from exc
    rows = data.shape[0]
    if rows == 0 or rows % steps:
        raise DataError(f"{path.name}: {rows} rows is not a whole number of {steps}-step trajectories", path)
    head = np.asarray(data[:, :obs_dim + act_dim], dtype=np.float32)
    if not np.all(np.isfinite(head)):
        raise DataError(f"{path.name}: the obs/action columns hold NaN or infinite values", path)
    n = rows // steps
    obs = np.ascontiguousarray(head[:, :obs_dim].reshape(n, steps, obs_dim))
    actions = np.ascontiguousarray(head[:, obs_dim:].reshape(n, steps, act_dim))
    shape = (n, steps)
    return Trajectories(obs, actions, np.full(shape, np.nan, np.float32), np.zeros(shape, bool), np.zeros(shape, bool),
                        np.full(shape, -1, np.int64))


def _check_xml(path: Path, env: str) -> bytes:
    """The MJCF's bytes after checking it is self-contained and compiles (see the module docstring)."""
    import mujoco

    try:
        data = read_regular(path, MAX_XML_BYTES)
        tree = ET.fromstring(data)
    except (OSError, ET.ParseError) as exc:
        raise DataError(f"{path.name} is not a readable MJCF XML file ({exc})", path) from exc
    for el in tree.iter():
        if el.tag == "include":
            raise DataError(f"{path.name} includes {el.get('file')!r}: fsbench imports only self-contained MJCF (an "
                            "<include> would read a file of this machine)", path)
        if "file" in el.attrib:
            raise DataError(f"{path.name}: <{el.tag} file={el.get('file')!r}> reads a file of this machine; fsbench "
                            "imports only self-contained MJCF", path)
    try:
        model = mujoco.MjModel.from_xml_string(data.decode())
    except (ValueError, UnicodeDecodeError) as exc:
        raise DataError(f"{path.name} does not compile with MuJoCo ({str(exc).strip().splitlines()[0]})", path) from exc
    if model.nu != DIMS[env][1]:
        raise DataError(f"{path.name} compiles to a model with {model.nu} actuators; {env} has {DIMS[env][1]}", path)
    return data


def _convert_policy(path: Path, env: str, unit: Unit) -> tuple[bytes, bytes]:
    """(a rebuilt SB3 zip, the actor as policy.safetensors bytes) of a release zip; DataError naming the zip.

    Nothing of the zip is unpickled and its ``data`` is not stored (see the module docstring).
    """
    import tempfile

    from fsbench.builder import canonical_safetensors, unit_env_factory
    from fsbench.policy import from_sb3_state_dict, save_weights
    from fsbench.sb3_zip import read_sb3_zip, rebuild_sb3_zip

    hint = "; pass --skip-bad-policies to import the trajectories without it"
    z = read_sb3_zip(path, read_regular(path, MAX_ZIP_BYTES), hint)
    try:
        net = from_sb3_state_dict(z.params["policy"])
    except ValueError as exc:
        raise DataError(f"{path.name}: {exc}{hint}", path) from exc
    if (net.obs_dim, net.act_dim) != DIMS[env]:
        raise DataError(f"{path.name}: the policy maps {net.obs_dim} obs to {net.act_dim} actions, {env} has "
                        f"{DIMS[env][0]} and {DIMS[env][1]}", path)
    try:
        rebuilt = rebuild_sb3_zip(z, unit_env_factory(unit)(), net.hidden)
    except Exception as exc:  # weights or settings SB3's SAC does not accept (shapes, unknown policy_kwargs...)
        raise DataError(f"{path.name}: its weights do not fit an SB3 SAC of {env} ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''}){hint}", path) from exc
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / POLICY
        save_weights(net, out, {"unit": unit.key, "source": path.name})
        return rebuilt, canonical_safetensors(out.read_bytes())


@dataclass
class ImportReport:
    """What :func:`import_imujoco` stored, per unit key, and the release files it could not import."""

    suite: ImportedSuite
    root: Path
    units: list[str] = field(default_factory=list)
    policies: list[str] = field(default_factory=list)
    skipped_policies: dict[str, str] = field(default_factory=dict)
    failed: dict[str, DataError] = field(default_factory=dict)
    """Release file (path) -> the error that left its unit out; each error names the file."""


@dataclass
class _Staged:
    """One unit read and checked from the release, not yet written."""

    unit: Unit
    path: Path
    traj: Trajectories
    xml_file: Path | None
    xml_bytes: bytes | None
    zip_file: Path | None
    policy: tuple[bytes, bytes] | None
    skipped_policy: str | None


def _stage(path: Path, unit: Unit, src: Path, steps: int, xmls: dict[str, Path], zips: dict[str, Path],
           skip_bad_policies: bool) -> _Staged:
    """Read and check every release file of ``unit`` (DataError naming the first bad one)."""
    traj = read_data_file(path, unit.env, steps)
    xml_file = xmls.get(unit.key)
    if unit.variant is not None and xml_file is None:
        raise DataError(f"the MJCF of {unit.key} is missing", src / "xml" / f"{file_stem(unit)}.xml")
    xml_bytes = _check_xml(xml_file, unit.env) if xml_file is not None and unit.variant is not None else None
    zip_file = zips.get(unit.key)
    policy, skipped = None, None
    if zip_file is not None:
        try:
            policy = _convert_policy(zip_file, unit.env, unit)
        except DataError as exc:
            if not skip_bad_policies:
                raise
            skipped = str(exc)
    return _Staged(unit, path, traj, xml_file, xml_bytes, zip_file, policy, skipped)


def _rows(path: Path, env: str) -> int:
    """The number of rows of a release ``.npz`` from its header (nothing decompressed); DataError if bad."""
    import zipfile

    _data_header(path, env)
    with zipfile.ZipFile(path) as z, z.open("data.npy") as fh:
        version = np.lib.format.read_magic(fh)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        return int(read_header(fh)[0][0])


def import_imujoco(src: str | Path, suite_name: str = DEFAULT_SUITE, root: str | Path | None = None,
                   steps: int = OFFICIAL_STEPS, skip_bad_policies: bool = False, strict: bool = False) -> ImportReport:
    """Import a release directory ``src`` into the store of ``suite_name`` (see the module docstring).

    Every ``dataset/*.npz`` becomes a unit; its ``xml/`` file is required for variants, its
    ``policies/`` zip is optional (copied as ``policy_sb3.zip`` and converted to ``policy.safetensors``).
    Each unit is read and checked before any of its files is written. A unit with a bad file is left
    out and listed in :attr:`ImportReport.failed`; with ``strict`` the first bad file raises
    :class:`DataError` before anything is written. When no unit can be imported the first error is
    raised either way. Writes ``suite.json`` and ``splits.json`` at the store root.
    """
    from fsbench.suite import suite_names

    check_suite_name(suite_name)
    if suite_name in suite_names():
        raise FsbenchError(f"{suite_name!r} is a shipped suite fsbench builds; import into another --suite name "
                           f"(default {DEFAULT_SUITE})")
    src = Path(src).expanduser().resolve()
    dataset = src / "dataset"
    files = sorted(p for p in dataset.glob("*") if p.is_file() and p.suffix.lower() == ".npz") if dataset.is_dir() else []
    if not files:
        raise DataError(f"no iMuJoCo data files (dataset/sac-<env>-<variant>.npz) in {src}", dataset)
    xmls, zips = _index(src / "xml", ".xml"), _index(src / "policies", ".zip")

    # 1. names and headers only (nothing decompressed): which units, and how many trajectories each
    failed: dict[str, DataError] = {}
    todo: list[tuple[Path, Unit]] = []
    seen: dict[str, Path] = {}
    rows: list[int] = []
    for path in files:
        try:
            unit = parse_file_name(path)
            if unit.key in seen:
                raise DataError(f"{path.name} and {seen[unit.key].name} hold the same unit {unit.key}", path)
            seen[unit.key] = path
            n_rows = _rows(path, unit.env)
        except DataError as exc:
            if strict:
                raise
            failed[str(path)] = exc
            continue
        todo.append((path, unit))
        rows.append(n_rows)
    if not todo:
        raise next(iter(failed.values()))
    n_traj = max(1, min(rows) // steps)
    suite = make_imported_suite(suite_name, [u for _, u in todo], n_traj, steps, str(src))
    store = ImportedStore(suite, root)
    existing = load_imported_suite(suite_name, store.root) if (store.root / SUITE_FILE).exists() else None
    if existing is None and store.root.is_dir() and any(store.root.iterdir()):
        raise FsbenchError(f"{store.root} already holds data that were not imported (suite {suite_name}); "
                           f"import into another --suite or --root")

    # 2. read and check each unit fully, then write it (strict: check all first)
    report = ImportReport(suite, store.root)
    staged: list[_Staged] = []
    for path, unit in todo:
        try:
            one = _stage(path, unit, src, steps, xmls, zips, skip_bad_policies)
        except DataError as exc:
            if strict:
                raise
            failed[str(path)] = exc
            continue
        if strict:
            staged.append(one)
        else:
            _write_unit(store, suite, src, one, report)
    for one in staged:
        _write_unit(store, suite, src, one, report)
    if not report.units:
        raise next(iter(failed.values()))
    if len(report.units) != len(todo):  # the suite holds only what was imported
        suite = make_imported_suite(suite_name, [suite.unit(k) for k in report.units], n_traj, steps, str(src))
        report.suite = suite
    report.failed = failed
    atomic_write_json(store.root / SUITE_FILE, _suite_to_json(suite))
    write_splits(suite, store.root)
    return report


def _write_unit(store: ImportedStore, suite: ImportedSuite, src: Path, one: _Staged, report: ImportReport) -> None:
    from fsbench.builder import package_versions
    from fsbench.store import sha256_file

    unit, traj, policy = one.unit, one.traj, one.policy
    manifest: dict[str, Any] = {
        "suite": suite.name, "unit": unit.key, "env": unit.env,
        "variant": None if unit.variant is None else unit.variant.to_dict(),
        "unit_config": suite.unit_config(unit), "unit_config_hash": suite.unit_config_hash(unit),
        "versions": package_versions(),
        "import": {"format": "imujoco-official", "source": str(src),
                   "files": {str(p.relative_to(src)): sha256_file(p) for p in (one.path, one.xml_file, one.zip_file) if p},
                   "policy": policy is not None,
                   "policy_sb3": "rebuilt by fsbench from the release zip's weights; its pickled entries were "
                                 "never read" if policy is not None else None,
                   "note": "the release records no rewards and no episode boundaries: rewards are NaN, "
                           "terminated/truncated False, reset_seeds -1"},
        "rollouts": {"trajectories": len(traj), "steps": traj.steps, "mean_return": None, "deterministic": True},
    }
    for old in (POLICY, POLICY_SB3, VARIANT_XML):  # a re-import must not keep files the source lost
        (store.unit_dir(unit) / old).unlink(missing_ok=True)
    store.put_file(unit, TRAJECTORIES, traj.to_bytes(), manifest)
    if one.xml_bytes is not None:
        store.put_file(unit, VARIANT_XML, one.xml_bytes, manifest)
    if policy is not None:
        store.put_file(unit, POLICY_SB3, policy[0], manifest)
        store.put_file(unit, POLICY, policy[1], manifest)
        report.policies.append(unit.key)
    if one.skipped_policy is not None:
        report.skipped_policies[unit.key] = one.skipped_policy
    store.write_manifest(unit, manifest)
    report.units.append(unit.key)


# ------------------------------------------------------------------------------------------ splits


def write_splits(suite: Suite, root: str | Path) -> dict[str, Any]:
    """Write ``splits.json`` (folds and supports, :func:`fsbench.tasks.split_manifest`) at ``root``."""
    from fsbench.tasks import split_manifest

    manifest = split_manifest(suite)
    atomic_write(Path(root) / SPLITS_FILE, (json.dumps(manifest, sort_keys=True, separators=(",", ":")) + "\n").encode())
    return manifest


def _read_json(path: Path, limit: int) -> Any:
    """The JSON in ``path`` (a regular file of at most ``limit`` bytes), None if it does not exist; a
    DataError naming the file if it cannot be read or parsed."""
    if not path.exists():
        return None
    try:
        return json.loads(read_regular(path, limit))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path.name} is not valid JSON ({exc})", path) from exc


def read_splits(suite: Suite, root: str | Path) -> dict[str, Any] | None:
    """The ``splits.json`` of an imported suite (None if it has none); DataError if it is not valid JSON."""
    path = Path(root) / SPLITS_FILE
    data = _read_json(path, 64 << 20)
    if data is None:
        return None
    if not isinstance(data, dict) or data.get("suite") != suite.name:
        raise DataError(f"{SPLITS_FILE} does not hold the splits of suite {suite.name}", path)
    return data


def split_problems(suite: Suite, root: str | Path) -> list[Problem]:
    """Differences between the recorded ``splits.json`` and the splits fsbench computes now (for ``data verify``)."""
    from fsbench.tasks import split_manifest

    try:
        recorded = read_splits(suite, root)
    except DataError as exc:
        return [Problem("(suite)", SPLITS_FILE, str(exc))]
    if recorded is None:
        return [Problem("(suite)", SPLITS_FILE, "missing: re-import the release to record the folds and supports")]
    now = split_manifest(suite, tuple(recorded.get("shots", ())), tuple(recorded.get("seeds", ())))
    if now != recorded:
        return [Problem("(suite)", SPLITS_FILE, f"recorded splits (sha256 {str(recorded.get('sha256'))[:12]}...) differ from "
                                                f"the ones fsbench computes now ({now['sha256'][:12]}...)")]
    return []


# ------------------------------------------------------------------------------------------ export


def trajectories_to_rows(traj: Trajectories) -> np.ndarray:
    """``data`` rows ``[obs | action | reward]`` (float32), trajectory after trajectory."""
    n, t = len(traj), traj.steps
    return np.concatenate([traj.obs.reshape(n * t, -1), traj.actions.reshape(n * t, -1),
                           traj.rewards.reshape(n * t, 1)], axis=1).astype(np.float32)


@dataclass
class ExportReport:
    """What :func:`export_imujoco` wrote (unit keys) and which units it left out, and why."""

    out: Path
    units: list[str] = field(default_factory=list)
    policies: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)


def export_imujoco(store: Store, out: str | Path) -> ExportReport:
    """Write the store's units in the release layout under ``out`` (see the module docstring).

    Units never built are skipped (and listed); a unit whose files fail their checksums raises
    :class:`DataError`. Base units have no XML in fsbench (their model is Gymnasium's), so none is written.
    """
    out = Path(out)
    report = ExportReport(out)
    for unit in store.suite.units():
        if store.manifest(unit) is None:
            report.skipped[unit.key] = "not built"
            continue
        stem = file_stem(unit)
        traj = store.load_trajectories(unit)
        buf = io.BytesIO()
        np.savez(buf, data=trajectories_to_rows(traj))
        atomic_write(out / "dataset" / f"sac-{stem}.npz", buf.getvalue())
        if not unit.is_base:
            atomic_write(out / "xml" / f"{stem}.xml", store.verified_path(unit, VARIANT_XML).read_bytes())
        if store.has(unit, POLICY_SB3):
            atomic_write(out / "policies" / f"sac-{stem}.zip", store.verified_path(unit, POLICY_SB3).read_bytes())
            report.policies.append(unit.key)
        report.units.append(unit.key)
    return report
