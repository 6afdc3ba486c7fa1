"""The pretrained-method cache: each pretraining job's result under ``<data home>/pretrained/``, checksummed.

An entry is a payload and a JSON sidecar recording the payload's sha256 and size, each written
atomically, the sidecar last (so a crash in between leaves an entry without a sidecar: incomplete).

- **safetensors** (the default, and what the five reference methods use): for methods with
  ``state_dict()`` / ``load_state_dict()`` (:class:`fsbench.method.StatefulMethod`) that are
  registered. Reading it re-instantiates the registered method from its name and ``--method-config``
  overrides (kept in the sidecar, checked against the config hash) and loads the tensors: nothing in
  the file is executed.
- **pickle** (the fallback, for third-party methods without ``state_dict``, and for unregistered
  classes the pytest plugin pretrains). The pickle is unpickled only when its sha256 matches the
  sidecar. This trusts the local data home: the checksum catches a truncated or damaged file, not
  someone who can write there (they could write a matching sidecar too). Such entries are written by
  fsbench itself, in an earlier process, from a method the user chose to run.

An entry that fails any check (missing sidecar, wrong checksum or size, another method's or
config's entry, unreadable) is reported in one line naming the file, removed, and pretrained again
(:func:`usable`); it never fails the cells.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import stat
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from fsbench.errors import DataError
from fsbench.method import has_state_dict
from fsbench.sandbox import IntegrityError, plugin_code
from fsbench.store import atomic_write, atomic_write_json

FORMAT = "fsbench.pretrain-cache/1"
"""The sidecar's ``format`` field (a changed layout gets a new version; older entries are recomputed)."""

SAFETENSORS, PICKLE = "safetensors", "pickle"
_SUFFIX = {SAFETENSORS: ".safetensors", PICKLE: ".pkl"}


class CacheEntryError(DataError):
    """A cache entry that is incomplete, damaged or not the one asked for (it is recomputed)."""


def sidecar_path(path: Path) -> Path:
    """The JSON sidecar of the entry named ``path`` (the runner's ``<key>.pkl``): ``<key>.json``."""
    return Path(path).with_suffix(".json")


def payload_path(path: Path, kind: str) -> Path:
    """The payload of the entry named ``path`` in format ``kind``: ``<key>.safetensors`` or ``<key>.pkl``."""
    return Path(path).with_suffix(_SUFFIX[kind])


def encode_state(method: Any) -> bytes:
    """``method.state_dict()`` as safetensors bytes (tensors moved to the CPU, made contiguous)."""
    from safetensors.torch import save

    state = method.state_dict()
    return save({k: v.detach().cpu().contiguous() for k, v in state.items()})


def restore_state(method: Any, data: bytes, device: str) -> Any:
    """Load safetensors ``data`` (from :func:`encode_state`) into a fresh ``method`` on ``device``; returns it."""
    from safetensors.torch import load

    method.load_state_dict({k: v.to(device) for k, v in load(data).items()})
    return method


def save(path: Path, method: Any, *, name: str, config_hash: str, device: str,
         overrides: Mapping[str, str] | None = None) -> Path:
    """Write ``method`` (pretrained) as the entry named ``path``; returns the payload's path.

    ``overrides`` are the ``--method-config`` values the *registered* method ``name`` was built with;
    pass ``None`` when ``name`` is not a registered method (such a method can only be pickled, since
    reading a safetensors entry rebuilds the method from the registry).
    """
    path = Path(path)
    kind = SAFETENSORS if overrides is not None and has_state_dict(method) else PICKLE
    with plugin_code():  # state_dict() and pickling (__reduce__, __getstate__) run the method's code
        data = encode_state(method) if kind == SAFETENSORS else pickle.dumps(method)
    payload = payload_path(path, kind)
    sidecar = sidecar_path(path)
    sidecar.unlink(missing_ok=True)  # the entry is incomplete until the new sidecar is written
    for other in _SUFFIX.values():  # an entry has one payload: drop one of the other format
        if path.with_suffix(other) != payload:
            path.with_suffix(other).unlink(missing_ok=True)
    atomic_write(payload, data)
    atomic_write_json(sidecar, {
        "format": FORMAT, "kind": kind, "payload": payload.name, "sha256": hashlib.sha256(data).hexdigest(),
        "size": len(data), "method": name, "config_hash": config_hash, "device": device,
        "overrides": None if overrides is None else dict(overrides)})
    return payload


def _read_regular(path: Path, size: int | None = None) -> bytes:
    """The bytes of a regular file (never a FIFO, device or symlink out of the cache), size checked first."""
    try:
        st = os.lstat(path)
    except FileNotFoundError as exc:
        raise CacheEntryError("cache entry file is missing", path) from exc
    if not stat.S_ISREG(st.st_mode):
        raise CacheEntryError("cache entry is not a regular file", path)
    if size is not None and st.st_size != size:
        raise CacheEntryError(f"cache entry has {st.st_size} bytes, its checksum file says {size} (truncated or "
                              "modified)", path)
    return path.read_bytes()


def _sidecar(path: Path, name: str, config_hash: str) -> dict[str, Any]:
    sidecar = sidecar_path(path)
    if not sidecar.exists() and not sidecar.is_symlink():
        raise CacheEntryError("cache entry has no checksum file (written by an older fsbench, or interrupted)",
                              next((p for p in (payload_path(path, k) for k in _SUFFIX) if p.exists()), path))
    try:
        meta = json.loads(_read_regular(sidecar, None))
    except (ValueError, UnicodeDecodeError) as exc:
        raise CacheEntryError(f"cache checksum file is not valid JSON ({exc})", sidecar) from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("kind") not in _SUFFIX:
        raise CacheEntryError(f"cache checksum file is not in format {FORMAT}", sidecar)
    if meta.get("method") != name or meta.get("config_hash") != config_hash:
        raise CacheEntryError(f"cache entry belongs to method {meta.get('method')!r} config "
                              f"{meta.get('config_hash')!r}, not {name!r} {config_hash!r}", sidecar)
    if not isinstance(meta.get("size"), int) or not isinstance(meta.get("sha256"), str):
        raise CacheEntryError("cache checksum file lacks the payload's size or sha256", sidecar)
    return meta


def _payload(path: Path, meta: dict[str, Any]) -> tuple[Path, bytes]:
    payload = payload_path(path, meta["kind"])
    data = _read_regular(payload, meta["size"])
    if hashlib.sha256(data).hexdigest() != meta["sha256"]:
        raise CacheEntryError("cache entry does not match the sha256 in its checksum file (damaged or modified)", payload)
    return payload, data


def verify(path: Path, *, name: str, config_hash: str) -> None:
    """Check the entry named ``path`` is complete and intact (reads and hashes its payload, decodes nothing).

    Raises :class:`CacheEntryError` naming the offending file.
    """
    _payload(Path(path), _sidecar(Path(path), name, config_hash))


def load(path: Path, *, name: str, config_hash: str) -> Any:
    """The pretrained method of the entry named ``path``, checked before anything is decoded.

    safetensors entries rebuild the registered method ``name`` from the overrides in the sidecar (its
    config hash must be ``config_hash``) and load the tensors; pickle entries are unpickled only when
    their sha256 matches. Raises :class:`CacheEntryError` when the entry fails a check.
    """
    path = Path(path)
    meta = _sidecar(path, name, config_hash)
    payload, data = _payload(path, meta)
    if meta["kind"] == PICKLE:
        with plugin_code():  # unpickling runs the method's __setstate__/__reduce__ targets
            return pickle.loads(data)  # checksummed, written by fsbench (see the module docstring)
    from fsbench.registry import instantiate

    overrides = meta.get("overrides") or {}
    if not isinstance(overrides, dict) or not all(isinstance(v, str | int | float | list) for v in overrides.values()):
        raise CacheEntryError("cache checksum file holds no valid --method-config overrides", sidecar_path(path))
    with plugin_code():  # importing and constructing the method run its code
        method, _, rebuilt_hash = instantiate(name, overrides)
    if rebuilt_hash != config_hash:
        raise CacheEntryError(f"cache entry's overrides rebuild config {rebuilt_hash}, not {config_hash}", payload)
    try:
        with plugin_code():
            return restore_state(method, data, str(meta.get("device") or "cpu"))
    except IntegrityError:
        raise
    except Exception as exc:  # a state the method cannot load is a damaged entry, not a failed cell
        raise CacheEntryError(f"cache entry could not be loaded into {name!r} ({type(exc).__name__}: {exc})",
                              payload) from exc


def remove(path: Path) -> None:
    """Delete the entry named ``path`` (its payloads and sidecar; the method's own ``.d`` dir is kept)."""
    for p in (sidecar_path(path), *(payload_path(path, k) for k in _SUFFIX)):
        p.unlink(missing_ok=True)


def usable(path: Path, *, name: str, config_hash: str, warn: Callable[[str], None] | None = None) -> bool:
    """Whether the entry named ``path`` can be used as is. A missing entry gives ``False``; a damaged or
    incomplete one is reported with one line naming the file (``warn``, default: stderr), removed,
    and gives ``False``, so the caller pretrains it again."""
    path = Path(path)
    if not any(p.exists() or p.is_symlink() for p in (sidecar_path(path), *(payload_path(path, k) for k in _SUFFIX))):
        return False
    try:
        verify(path, name=name, config_hash=config_hash)
        return True
    except CacheEntryError as exc:
        (warn or _stderr)(f"warning: pretrain cache entry is unusable, pretraining it again: {exc}")
        remove(path)
        return False


def _stderr(line: str) -> None:
    print(line, file=sys.stderr)


__all__ = ["FORMAT", "CacheEntryError", "encode_state", "load", "remove", "restore_state", "save", "usable",
           "verify"]
