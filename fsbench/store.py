"""The artifact store: where a suite's policies and trajectories live, checksummed and written atomically.

Layout, per suite root (``<data home>/suites/<suite>``, and for shipped suites also the read-only
``fsbench/shipped/<suite>``)::

    <Env>/<unit>/manifest.json        config, seeds, versions, metrics, sha256 + size of every file
    <Env>/<unit>/variant.xml          the variant's MJCF (targets only)
    <Env>/<unit>/policy.safetensors   the actor as a PolicyNetwork (loaded without unpickling)
    <Env>/<unit>/policy_sb3.zip       the full SB3 SAC model (``SAC.load`` works)
    <Env>/<unit>/trajectories.npz     the rollouts (``np.load(allow_pickle=False)``)
    <Env>/<unit>/_work/               checkpoints and progress of a build in progress

``<unit>`` is ``base`` or the variant id. Every file is written to a temp file and renamed, so a killed
build leaves either the old file or the new one. Reads verify the manifest's sha256 and fail with a
:class:`~fsbench.errors.DataError` naming the file and the command that rebuilds it.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fsbench.errors import DataError
from fsbench.paths import data_home, shipped_dir
from fsbench.suite import Suite, Unit

MANIFEST = "manifest.json"
POLICY = "policy.safetensors"
POLICY_SB3 = "policy_sb3.zip"
TRAJECTORIES = "trajectories.npz"
VARIANT_XML = "variant.xml"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same directory and ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a stored artifact (for ``fsbench data verify``)."""

    unit: str
    file: str
    message: str

    def __str__(self) -> str:
        return f"{self.unit}: {self.file}: {self.message}"


class Store:
    """Read and write the artifacts of one suite.

    Writes go to ``root`` (default ``<data home>/suites/<suite>``). Reads look in ``root`` first and
    then, for shipped suites, in the package's ``shipped/<suite>`` directory, file by file: a user's
    cache can hold the regenerated trajectories of a suite whose policies ship with fsbench.
    """

    def __init__(self, suite: Suite, root: str | Path | None = None, shipped_root: str | Path | None = None):
        self.suite = suite
        self.root = Path(root) if root is not None else data_home() / "suites" / suite.name
        self.read_roots = [self.root]
        shipped = Path(shipped_root) if shipped_root is not None else shipped_dir() / suite.name
        if shipped.is_dir() and shipped.resolve() != self.root.resolve():
            self.read_roots.append(shipped)

    # ---------------------------------------------------------------- paths and manifests
    def rebuild_command(self, unit: Unit) -> str:
        return f"fsbench data build --suite {self.suite.name} --only {unit.key}"

    def unit_dir(self, unit: Unit) -> Path:
        """The writable directory of ``unit``."""
        return self.root / unit.key

    def work_dir(self, unit: Unit) -> Path:
        return self.unit_dir(unit) / "_work"

    def _manifest_path(self, unit: Unit) -> Path | None:
        for r in self.read_roots:
            p = r / unit.key / MANIFEST
            if p.exists():
                return p
        return None

    def manifest(self, unit: Unit) -> dict[str, Any] | None:
        """The unit's manifest (writable root first, then shipped), or None if never built."""
        p = self._manifest_path(unit)
        if p is None:
            return None
        try:
            return json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataError(f"manifest of {unit.key} is not valid JSON ({exc})", p, self.rebuild_command(unit)) from exc

    def write_manifest(self, unit: Unit, manifest: dict[str, Any]) -> None:
        atomic_write_json(self.unit_dir(unit) / MANIFEST, manifest)

    def file_path(self, unit: Unit, name: str) -> Path | None:
        """Where ``name`` of ``unit`` is readable, or None."""
        for r in self.read_roots:
            p = r / unit.key / name
            if p.exists():
                return p
        return None

    def put_file(self, unit: Unit, name: str, data: bytes, manifest: dict[str, Any]) -> None:
        """Atomically write ``name`` and record its checksum in ``manifest`` (caller writes it)."""
        atomic_write(self.unit_dir(unit) / name, data)
        manifest.setdefault("files", {})[name] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}

    def has(self, unit: Unit, name: str) -> bool:
        """Whether ``name`` is recorded in the manifest and present on disk (not verified)."""
        m = self.manifest(unit)
        return bool(m and name in m.get("files", {}) and self.file_path(unit, name) is not None)

    # ---------------------------------------------------------------- verified reads
    def verified_path(self, unit: Unit, name: str) -> Path:
        """The path of ``name`` after checking its sha256 against the manifest."""
        m = self.manifest(unit)
        cmd = self.rebuild_command(unit)
        if m is None:
            raise DataError(f"{unit.key} of suite {self.suite.name} is not built (no {MANIFEST})",
                            self.root / unit.key / MANIFEST, cmd)
        entry = m.get("files", {}).get(name)
        path = self.file_path(unit, name)
        if entry is None or path is None:
            raise DataError(f"{name} of {unit.key} (suite {self.suite.name}) is missing",
                            path or self.unit_dir(unit) / name, cmd)
        actual = sha256_file(path)
        if actual != entry["sha256"]:
            raise DataError(f"{name} of {unit.key} is corrupt: sha256 {actual[:12]}... does not match the manifest's "
                            f"{entry['sha256'][:12]}...", path, cmd)
        return path

    def load_policy(self, unit: Unit, device: str = "cpu") -> Any:
        """The unit's actor as a :class:`~fsbench.policy.PolicyNetwork` (checksum verified)."""
        from fsbench.policy import load_weights

        path = self.verified_path(unit, POLICY)
        try:
            return load_weights(path, device)
        except Exception as exc:  # a file that passes the checksum but does not parse: manifest is wrong too
            raise DataError(f"cannot read {POLICY} of {unit.key}: {exc}", path, self.rebuild_command(unit)) from exc

    def load_trajectories(self, unit: Unit) -> Any:
        """The unit's :class:`~fsbench.trajectories.Trajectories` (checksum verified)."""
        from fsbench.trajectories import Trajectories

        path = self.verified_path(unit, TRAJECTORIES)
        try:
            return Trajectories.load(path)
        except Exception as exc:
            raise DataError(f"cannot read {TRAJECTORIES} of {unit.key}: {exc}", path, self.rebuild_command(unit)) from exc

    # ---------------------------------------------------------------- status and verification
    def rollouts_pending(self, unit: Unit) -> bool:
        """Whether ``unit`` is a shipped unit whose trajectories were never generated on this machine.

        The package ships policies, not trajectories: their manifest (marked ``shipped``) keeps the
        trajectories' sha256 and ``fsbench run`` or ``fsbench data build`` regenerates them from the
        shipped policy on first use, checked against it. Until then the missing file is expected, not
        a problem; a corrupt or missing *shipped* file still is.
        """
        try:
            m = self.manifest(unit)
        except DataError:
            return False
        return bool(m and "shipped" in m and TRAJECTORIES in m.get("files", {})
                    and self.file_path(unit, TRAJECTORIES) is None)

    def verify(self, units: list[Unit] | None = None) -> list[Problem]:
        """Check every recorded file of every unit against its manifest; missing units are problems too.

        The trajectories of shipped units not generated yet (:meth:`rollouts_pending`) are skipped.
        """
        problems: list[Problem] = []
        for unit in units or self.suite.units():
            try:
                m = self.manifest(unit)
            except DataError as exc:
                problems.append(Problem(unit.key, MANIFEST, str(exc)))
                continue
            if m is None:
                problems.append(Problem(unit.key, MANIFEST, "not built"))
                continue
            expected = [POLICY, TRAJECTORIES] + ([] if unit.is_base else [VARIANT_XML])
            pending = {TRAJECTORIES} if self.rollouts_pending(unit) else set()
            for name in sorted((set(m.get("files", {})) | set(expected)) - pending):
                try:
                    self.verified_path(unit, name)
                except DataError as exc:
                    problems.append(Problem(unit.key, name, str(exc)))
        return problems

    def dataset_hash(self, units: list[Unit] | None = None) -> str:
        """One hash over the checksums of the files the benchmark reads (actor weights, trajectories,
        variant XML): what results are tied to. The SB3 zip is left out: SB3 writes wall-clock times
        into it, so two builds of identical policies never share its checksum."""
        h = hashlib.sha256(self.suite.name.encode())
        for unit in units or self.suite.units():
            m = self.manifest(unit) or {}
            for name, entry in sorted(m.get("files", {}).items()):
                if name == POLICY_SB3:
                    continue
                h.update(f"{unit.key}/{name}:{entry['sha256']}".encode())
        return h.hexdigest()
