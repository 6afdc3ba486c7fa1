"""The artifact store on a built ``tiny``: checksums catch a flipped byte in every artifact, missing files
and a corrupt manifest are reported by ``verify`` and raise DataError (naming the file and the command
that rebuilds it) on load, and writes are atomic.

The suite is built once per session (``built_tiny`` in conftest.py); tests that damage files copy it.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from fsbench.errors import DataError
from fsbench.store import MANIFEST, POLICY, POLICY_SB3, TRAJECTORIES, VARIANT_XML, Store, atomic_write, sha256_file
from fsbench.suite import get_suite

TARGET_KEY = "Hopper/massinc-200-torsogeom"
ARTIFACTS = [POLICY, POLICY_SB3, TRAJECTORIES, VARIANT_XML]


def _store(root: Path) -> Store:
    return Store(get_suite("tiny"), root)


def _load(store: Store, name: str) -> object:
    """Read ``name`` the way consumers do: the loaders for policy and trajectories, else a verified path."""
    unit = store.suite.unit(TARGET_KEY)
    if name == POLICY:
        return store.load_policy(unit)
    if name == TRAJECTORIES:
        return store.load_trajectories(unit)
    return store.verified_path(unit, name)


def _verify_cli(root: Path) -> tuple[int, str]:
    from fsbench.cli import cli

    res = CliRunner().invoke(cli, ["data", "verify", "--suite", "tiny", "--root", str(root)])
    return res.exit_code, res.output


def test_built_store_verifies(built_tiny) -> None:
    store = _store(built_tiny.root)
    assert store.verify() == []
    for unit in store.suite.units():
        m = store.manifest(unit)
        assert m is not None
        for name, entry in m["files"].items():
            path = store.file_path(unit, name)
            assert path is not None and sha256_file(path) == entry["sha256"] and path.stat().st_size == entry["bytes"]
    code, out = _verify_cli(built_tiny.root)
    assert code == 0 and "5 units verified, all checksums match" in out


@pytest.mark.parametrize("name", ARTIFACTS)
def test_flipped_byte_is_caught(built_tiny, tmp_path: Path, name: str) -> None:
    root = built_tiny.copy(tmp_path / "tiny")
    store = _store(root)
    path = store.unit_dir(store.suite.unit(TARGET_KEY)) / name
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))

    problems = store.verify()
    assert [(p.unit, p.file) for p in problems] == [(TARGET_KEY, name)]
    assert "corrupt" in problems[0].message
    with pytest.raises(DataError) as info:
        _load(store, name)
    msg = str(info.value)
    assert Path(info.value.path) == path and str(path) in msg
    assert f"fsbench data build --suite tiny --only {TARGET_KEY}" in msg
    code, out = _verify_cli(root)
    assert code == 1 and name in out and TARGET_KEY in out


@pytest.mark.parametrize("name", ARTIFACTS)
def test_missing_file_is_caught(built_tiny, tmp_path: Path, name: str) -> None:
    root = built_tiny.copy(tmp_path / "tiny")
    store = _store(root)
    (store.unit_dir(store.suite.unit(TARGET_KEY)) / name).unlink()
    problems = store.verify()
    assert [(p.unit, p.file) for p in problems] == [(TARGET_KEY, name)]
    assert "missing" in problems[0].message
    with pytest.raises(DataError, match="missing") as info:
        _load(store, name)
    assert name in str(info.value) and "fsbench data build --suite tiny --only" in str(info.value)
    assert _verify_cli(root)[0] == 1


def test_corrupt_manifest(built_tiny, tmp_path: Path) -> None:
    root = built_tiny.copy(tmp_path / "tiny")
    store = _store(root)
    unit = store.suite.unit(TARGET_KEY)
    path = store.unit_dir(unit) / MANIFEST
    path.write_bytes(path.read_bytes()[:-40])  # truncated mid-write by something that is not atomic_write
    with pytest.raises(DataError, match="not valid JSON") as info:
        store.manifest(unit)
    assert Path(info.value.path) == path and "fsbench data build" in str(info.value)
    with pytest.raises(DataError, match=MANIFEST):
        store.load_policy(unit)
    problems = store.verify()
    assert [(p.unit, p.file) for p in problems] == [(TARGET_KEY, MANIFEST)]
    code, out = _verify_cli(root)
    assert code == 1 and MANIFEST in out


def test_unit_never_built(built_tiny, tmp_path: Path) -> None:
    import shutil

    root = built_tiny.copy(tmp_path / "tiny")
    store = _store(root)
    unit = store.suite.unit("Hopper/base")
    shutil.rmtree(store.unit_dir(unit))
    assert [(p.unit, p.message) for p in store.verify()] == [("Hopper/base", "not built")]
    with pytest.raises(DataError, match="not built"):
        store.load_trajectories(unit)


def test_manifest_file_entry_that_lies_about_the_hash(built_tiny, tmp_path: Path) -> None:
    """A manifest edited by hand (hash of another file) is caught by its own checksum; resealed by a
    tool that knows the format, the lie still fails like a corrupt file."""
    import json

    from fsbench.store import write_manifest_file

    root = built_tiny.copy(tmp_path / "tiny")
    store = _store(root)
    unit = store.suite.unit(TARGET_KEY)
    m = store.manifest(unit)
    assert m is not None
    m["files"][POLICY]["sha256"] = "0" * 64
    (store.unit_dir(unit) / MANIFEST).write_text(json.dumps({**m, "manifest_sha256": "1" * 64}))
    with pytest.raises(DataError, match="was modified after fsbench wrote it"):
        store.load_policy(unit)
    write_manifest_file(store.unit_dir(unit) / MANIFEST, m)
    with pytest.raises(DataError, match="does not match the manifest"):
        store.load_policy(unit)


def test_atomic_write_leaves_old_file_or_new(tmp_path: Path) -> None:
    path = tmp_path / "d" / "f.bin"
    atomic_write(path, b"old")
    with pytest.raises(TypeError):
        atomic_write(path, "not bytes")  # type: ignore[arg-type]
    assert path.read_bytes() == b"old"
    assert sorted(os.listdir(path.parent)) == ["f.bin"]  # no temp file left behind
    atomic_write(path, b"new")
    assert path.read_bytes() == b"new" and sorted(os.listdir(path.parent)) == ["f.bin"]
