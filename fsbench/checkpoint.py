"""Resumable pretraining: a method's checkpoint in its pretraining's ``cache_dir``, safetensors and JSON.

A long pretraining (the reference Meta-Learning meta-trains for up to 20000 steps, tens of CPU-minutes)
cut by a task timeout, Ctrl-C, a killed worker or a session's end would otherwise start again from
step 0 when the run is resumed. A method that calls :meth:`fsbench.method.PretrainContext.save_checkpoint`
every so often and :meth:`~fsbench.method.PretrainContext.load_checkpoint` when it starts resumes where
it stopped instead; if its state is complete (parameters, optimiser moments, RNG states, step), the
resumed pretraining ends with the same bits as an uninterrupted one.

A checkpoint is named tensors (safetensors) and a JSON document, tied together by a sidecar
(:data:`SIDECAR`) holding the tensors' sha256 and size. Reading one decodes nothing executable (no
pickle), and a partial, damaged or foreign one is ignored with one line on stderr, so pretraining
starts over: a checkpoint can cost time, never correctness. Each save writes the tensors under a new
name first and replaces the sidecar last, so a crash at any point leaves the previous checkpoint or
the new one, never a mix. The runner removes the checkpoint once the finished state is in the
pretrained cache (:func:`clear`), so only an interrupted pretraining leaves one behind. Like the cache
entries, a checkpoint is keyed by method, config hash and data, not by the method's code.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from fsbench.errors import DataError
from fsbench.store import atomic_write, atomic_write_json, read_regular

FORMAT = "fsbench.checkpoint/1"
"""The sidecar's ``format`` field."""

SIDECAR = "checkpoint.json"
"""The file in ``cache_dir`` that names the current checkpoint's tensors and holds its JSON document."""

MAX_SIDECAR_BYTES = 64 << 20
"""Larger sidecars are refused unread (Meta-Learning's, with a 20000-step curve, is ~0.45 MB)."""

_PAYLOAD = re.compile(r"^checkpoint-[0-9a-f]{16}\.safetensors$")


def save(cache_dir: Path, tensors: Mapping[str, torch.Tensor], meta: Mapping[str, Any]) -> None:
    """Write a checkpoint of ``tensors`` and the JSON-serialisable ``meta`` into ``cache_dir`` (atomic:
    the sidecar is replaced last), then remove the previous checkpoint's tensors.

    ``meta`` is stored with :func:`json.dumps`, so Python floats round-trip exactly (their repr) and
    ints of any size (an RNG's state) are kept; raises ``TypeError`` for anything JSON cannot hold."""
    from safetensors.torch import save as encode

    cache_dir = Path(cache_dir)
    doc_meta = json.loads(json.dumps(dict(meta)))  # fail before writing anything, and keep a plain copy
    data = encode({k: v.detach().cpu().contiguous() for k, v in tensors.items()})
    digest = hashlib.sha256(data).hexdigest()
    payload = cache_dir / f"checkpoint-{digest[:16]}.safetensors"
    atomic_write(payload, data)
    atomic_write_json(cache_dir / SIDECAR, {"format": FORMAT, "tensors": payload.name, "sha256": digest,
                                            "size": len(data), "meta": doc_meta})
    for old in cache_dir.glob("checkpoint-*.safetensors"):
        if old.name != payload.name:
            old.unlink(missing_ok=True)


class CheckpointError(ValueError):
    """A checkpoint that is partial, damaged or not in :data:`FORMAT` (it is ignored)."""


def read(cache_dir: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The checkpoint in ``cache_dir`` as ``(tensors, meta)``, checked before anything is decoded.

    Raises ``FileNotFoundError`` when there is none and :class:`CheckpointError` naming the file when
    it fails a check."""
    from safetensors.torch import load as decode

    sidecar = Path(cache_dir) / SIDECAR
    if not sidecar.exists() and not sidecar.is_symlink():
        raise FileNotFoundError(sidecar)
    try:
        doc = json.loads(_read(sidecar, MAX_SIDECAR_BYTES))
    except ValueError as exc:
        raise CheckpointError(f"{sidecar}: unreadable ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("meta"), dict) or \
            not isinstance(doc.get("tensors"), str) or not _PAYLOAD.match(doc["tensors"]) or \
            not isinstance(doc.get("size"), int) or not isinstance(doc.get("sha256"), str):
        raise CheckpointError(f"{sidecar}: not a checkpoint in format {FORMAT}")
    payload = Path(cache_dir) / doc["tensors"]
    if not payload.exists() and not payload.is_symlink():
        raise CheckpointError(f"{payload}: missing (the checkpoint is incomplete)")
    data = _read(payload, doc["size"])
    if len(data) != doc["size"]:
        raise CheckpointError(f"{payload}: not a regular file of {doc['size']} bytes (truncated or modified)")
    if hashlib.sha256(data).hexdigest() != doc["sha256"]:
        raise CheckpointError(f"{payload}: does not match the sha256 in {SIDECAR} (damaged or modified)")
    try:
        tensors = decode(data)
    except Exception as exc:  # a payload safetensors cannot parse: damaged, like a wrong checksum
        raise CheckpointError(f"{payload}: not safetensors ({type(exc).__name__}: {exc})") from exc
    return tensors, doc["meta"]


def _read(path: Path, limit: int) -> bytes:
    """``path``'s bytes through :func:`fsbench.store.read_regular` (FIFOs, devices and files over ``limit``
    refused unread), never through a symlink; any refusal is a :class:`CheckpointError`."""
    if path.is_symlink():
        raise CheckpointError(f"{path}: a symlink, not a checkpoint file")
    try:
        return read_regular(path, limit)
    except DataError as exc:
        raise CheckpointError(f"{path}: {exc}") from exc


def load(cache_dir: Path | None) -> tuple[dict[str, torch.Tensor], dict[str, Any]] | None:
    """:func:`read`, or None when there is no checkpoint (or no ``cache_dir``); a checkpoint that fails a
    check is reported on stderr in one line and removed, and None is returned: pretraining starts over."""
    if cache_dir is None:
        return None
    try:
        return read(Path(cache_dir))
    except FileNotFoundError:
        return None
    except CheckpointError as exc:
        print(f"warning: pretraining checkpoint is unusable, starting over: {exc}", file=sys.stderr)
        clear(Path(cache_dir))
        return None


def clear(cache_dir: Path) -> None:
    """Remove the checkpoint in ``cache_dir`` (the sidecar first, so no half of one is ever read)."""
    cache_dir = Path(cache_dir)
    (cache_dir / SIDECAR).unlink(missing_ok=True)
    for payload in cache_dir.glob("checkpoint-*.safetensors"):
        payload.unlink(missing_ok=True)
