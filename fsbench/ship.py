"""Shipping a built suite inside the package: what maintainers run to commit ``fsbench/shipped/<suite>``.

The shipped copy holds, per unit, the manifest, the actor weights (``policy.safetensors``), the
variant XML and a *slim* SB3 zip: the same policy and critics, with the Adam moments zeroed so the
file compresses (``SAC.load`` works and predicts the same actions; continuing training restarts the
optimizer moments). Trajectories are not shipped (about 6-9 MB per variant), nor their episodes' final
observations (``final_obs.npz``, recorded by the same rollout); the manifest keeps their sha256 and the
runner regenerates them deterministically from the shipped policy on first use, caching them in the
data home and checking them against that sha256. Shipped manifests are sealed
with their own checksum like every other (:func:`fsbench.store.write_manifest_file`); the committed
``fsbench/shipped/mini`` manifests were resealed in place by :func:`reseal_shipped` when sealing was
introduced, which changes no file they record.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path
from typing import Any

from fsbench.errors import FsbenchError
from fsbench.paths import shipped_dir
from fsbench.store import MANIFEST, POLICY, POLICY_SB3, VARIANT_XML, Store, atomic_write, write_manifest_file
from fsbench.suite import Suite

SHIPPED_FILES = (POLICY, POLICY_SB3, VARIANT_XML)
SHIPPED_FILES_TRAINING = (POLICY, VARIANT_XML)
"""A training-only target (:attr:`fsbench.suite.Unit.role` ``"training"``) ships without its SB3 zip: only
its rollouts are ever read (by fold methods), they are regenerated from the actor, and the zip (1.3 MB
slimmed, mostly critics) would be most of the unit's size. Its manifest moves the zip's entry to
``shipped.not_shipped``; ``fsbench data build`` in a home of one's own rebuilds it (SAC again) if needed."""
SHIPPED_NOTE = ("trajectories.npz and final_obs.npz are not shipped: they are regenerated from policy.safetensors on "
                "first use and checked against files['trajectories.npz'] and files['final_obs.npz']; policy_sb3.zip "
                "has its Adam moments zeroed")
"""What a shipped manifest says about the files it records but the package does not hold."""


def slim_sb3_zip(data: bytes) -> bytes:
    """The SB3 zip with every optimizer state tensor zeroed (and deflate-compressed).

    Byte-deterministic: each member keeps the source member's name and timestamp (not the time of
    shipping), so reshipping an unchanged unit rewrites identical bytes and its sha256 stays put.
    """
    import torch

    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as dst:
        for info in src.infolist():
            content = src.read(info.filename)
            if info.filename.endswith("optimizer.pth"):
                state = torch.load(io.BytesIO(content), map_location="cpu", weights_only=True)
                for per_param in state.get("state", {}).values():
                    for k, v in per_param.items():
                        if torch.is_tensor(v) and k != "step":
                            v.zero_()
                buf = io.BytesIO()
                torch.save(state, buf)
                content = buf.getvalue()
            member = zipfile.ZipInfo(info.filename, date_time=info.date_time)
            member.external_attr = info.external_attr
            dst.writestr(member, content, compress_type=zipfile.ZIP_DEFLATED, compresslevel=9)
    return out.getvalue()


def ship(suite: Suite, store: Store | None = None, dest: Path | None = None) -> dict[str, Any]:
    """Copy every complete unit of ``suite`` from ``store`` into ``dest`` (default the package's
    ``shipped/<suite>``); returns {unit: bytes shipped}. Incomplete units are left out."""
    from fsbench.builder import unit_complete

    store = store or Store(suite)
    dest = dest or shipped_dir() / suite.name
    if dest.resolve() == store.root.resolve():
        raise FsbenchError("ship copies from a build root into the package; they are the same directory")
    shipped: dict[str, Any] = {}
    for unit in suite.units():
        if not unit_complete(store, unit):
            continue
        manifest = json.loads(json.dumps(store.manifest(unit)))
        out = dest / unit.key
        total = 0
        names = SHIPPED_FILES
        if unit.role == "training" and suite.rollouts.deterministic:
            names = SHIPPED_FILES_TRAINING
            if POLICY_SB3 in manifest["files"]:
                manifest.setdefault("shipped", {})["not_shipped"] = {POLICY_SB3: manifest["files"].pop(POLICY_SB3)}
            (out / POLICY_SB3).unlink(missing_ok=True)
        for name in names:
            if name not in manifest["files"]:
                continue
            data = store.verified_path(unit, name).read_bytes()
            if name == POLICY_SB3:
                manifest.setdefault("shipped", {}).setdefault("policy_sb3_full_sha256", manifest["files"][name]["sha256"])
                data = slim_sb3_zip(data)
                manifest["files"][name] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
            atomic_write(out / name, data)
            total += len(data)
        manifest.setdefault("shipped", {})["note"] = SHIPPED_NOTE
        write_manifest_file(out / MANIFEST, manifest)  # sealed: an edit of the shipped copy is caught too
        shipped[unit.key] = total
    return shipped


def reseal_shipped(dest: Path) -> list[Path]:
    """Add the manifest checksum to every manifest under ``dest`` that lacks one (content otherwise kept).

    For shipped copies written before manifests were sealed; deterministic (the same JSON formatting
    as every manifest), so running it twice changes nothing. Returns the manifests rewritten.
    """
    from fsbench.store import MANIFEST_CHECKSUM

    done = []
    for path in sorted(dest.rglob(MANIFEST)):
        manifest = json.loads(path.read_text())
        if MANIFEST_CHECKSUM not in manifest:
            write_manifest_file(path, manifest)
            done.append(path)
    return done


def rehash_shipped_rollouts(suite: Suite, store: Store, dest: Path | None = None) -> dict[str, tuple[str, str]]:
    """Record the rollouts regenerated in ``store`` as the shipped reference, unit by unit.

    For maintainers, after a deliberate change to how rollouts are generated (e.g. the data-generating
    actor, :func:`fsbench.policy.reproducible_actor`): regenerate them from the shipped policies into a
    fresh data home (``fsbench data build --suite mini``), then call this. It copies the regenerated
    ``trajectories.npz`` / ``final_obs.npz`` entries, the rollout statistics and the final-observation
    record into each shipped manifest and reseals it; the policy, SB3 zip, XML and SAC evaluation
    entries must be the shipped ones (checked), so nothing but the rollouts' identity changes.
    Returns ``{unit: (old trajectories sha256, new)}``.
    """
    from fsbench.store import FINAL_OBS, MANIFEST_CHECKSUM, TRAJECTORIES

    dest = dest or shipped_dir() / suite.name
    changed: dict[str, tuple[str, str]] = {}
    for unit in suite.units():
        path = dest / unit.key / MANIFEST
        if not path.is_file():
            continue
        shipped = json.loads(path.read_text())
        shipped.pop(MANIFEST_CHECKSUM, None)
        fresh = store.manifest(unit)
        for name in SHIPPED_FILES:
            if shipped["files"].get(name) != fresh["files"].get(name):
                raise FsbenchError(f"{unit.key}: {name} of the regenerated store differs from the shipped one; "
                                   "rehash only rollouts regenerated from the shipped policies")
        for name in (TRAJECTORIES, FINAL_OBS):
            if name not in fresh["files"]:
                raise FsbenchError(f"{unit.key}: the store has no regenerated {name}")
        old = shipped["files"].get(TRAJECTORIES, {}).get("sha256", "")
        for name in (TRAJECTORIES, FINAL_OBS):
            shipped["files"][name] = fresh["files"][name]
        rollouts = {k: v for k, v in fresh["rollouts"].items() if k != "regenerated"}
        shipped["rollouts"] = {**rollouts, "actor": "fsbench.policy.reproducible_actor"}
        shipped["final_obs"] = {k: v for k, v in fresh["final_obs"].items() if k != "regenerated"}
        shipped.setdefault("shipped", {})["note"] = SHIPPED_NOTE
        write_manifest_file(path, shipped)
        changed[unit.key] = (old, fresh["files"][TRAJECTORIES]["sha256"])
    return changed
