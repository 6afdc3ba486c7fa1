"""Shipping a suite in the package and regenerating its rollouts from the shipped policies."""

from __future__ import annotations

import io
import shutil
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fsbench.builder import build
from fsbench.errors import DataError
from fsbench.ship import ship, slim_sb3_zip
from fsbench.store import POLICY, POLICY_SB3, TRAJECTORIES, Store
from fsbench.suite import get_suite


@pytest.fixture(scope="module")
def shipped(built_tiny: Any, tmp_path_factory: pytest.TempPathFactory) -> Path:
    suite = get_suite("tiny")
    dest = tmp_path_factory.mktemp("shipped") / "tiny"
    sizes = ship(suite, Store(suite, built_tiny.root), dest)
    assert set(sizes) == {u.key for u in suite.units()}
    return dest


def test_shipped_copy_has_no_trajectories_and_a_slim_zip(shipped: Path, built_tiny: Any) -> None:
    for unit_dir in shipped.glob("Hopper/*"):
        names = {p.name for p in unit_dir.iterdir()}
        assert TRAJECTORIES not in names and POLICY in names and POLICY_SB3 in names
        full = (Path(built_tiny.root) / "Hopper" / unit_dir.name / POLICY_SB3).stat().st_size
        assert (unit_dir / POLICY_SB3).stat().st_size < 0.6 * full


def test_slim_zip_loads_and_predicts_like_the_full_one(built_tiny: Any, tmp_path: Path) -> None:
    from stable_baselines3 import SAC

    full = Path(built_tiny.root) / "Hopper" / "base" / POLICY_SB3
    slim = tmp_path / "slim.zip"
    slim.write_bytes(slim_sb3_zip(full.read_bytes()))
    with zipfile.ZipFile(io.BytesIO(slim.read_bytes())) as z, zipfile.ZipFile(full) as src:
        assert any(n.endswith("optimizer.pth") for n in z.namelist())
        # members keep the source's timestamps, so reshipping an unchanged unit gives identical bytes
        assert [(i.filename, i.date_time) for i in z.infolist()] == [(i.filename, i.date_time) for i in src.infolist()]
    obs = np.random.default_rng(0).normal(size=(7, 11)).astype(np.float32)
    a = SAC.load(full, device="cpu").predict(obs, deterministic=True)[0]
    b = SAC.load(slim, device="cpu").predict(obs, deterministic=True)[0]
    np.testing.assert_array_equal(a, b)


def test_rollouts_regenerate_from_shipped_policies_and_match_the_reference(shipped: Path, tmp_path: Path) -> None:
    suite = get_suite("tiny")
    store = Store(suite, tmp_path / "home", shipped_root=shipped)
    unit = suite.unit("Hopper/massinc-200-torsogeom")
    with pytest.raises(DataError, match="trajectories.npz"):
        store.load_trajectories(unit)
    # a fresh clone: the shipped files verify, the rollouts are pending (not a problem)
    assert store.rollouts_pending(unit) and store.verify([unit]) == []
    report = build(suite, units=[unit], root=store.root, progress=False, shipped_root=shipped)
    store = Store(suite, tmp_path / "home", shipped_root=shipped)
    assert report.built == [unit.key]
    m = store.manifest(unit)
    assert m is not None and m["rollouts"]["regenerated"]["matches_reference"] is True
    assert store.verify([unit]) == [] and not store.rollouts_pending(unit)
    # the policy was read from the shipped copy, not trained again or copied
    assert not (store.root / unit.key / POLICY).exists()
    assert store.load_trajectories(unit).obs.shape == (60, 50, 11)


def test_status_and_verify_on_a_fresh_clone(shipped: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """What a user sees before the first run: every shipped unit is "shipped" and ``verify`` passes;
    a flipped byte in a shipped file still fails it, naming the file."""
    from cli_helpers import cli

    copy = tmp_path / "pkg" / "tiny"
    shutil.copytree(shipped, copy)
    monkeypatch.setattr("fsbench.store.shipped_dir", lambda: copy.parent)
    monkeypatch.setattr("fsbench.cli.data.shipped_dir", lambda: copy.parent)
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path / "home"))
    code, out, _ = cli(capsys, "data", "status", "--suite", "tiny")
    n = len(get_suite("tiny").units())
    assert code == 0 and f"tiny: {n} units: {n} shipped" in out and "rollouts regenerated on first use" in out
    code, out, _ = cli(capsys, "data", "verify", "--suite", "tiny")
    assert code == 0 and f"{n} units verified, all checksums match" in out
    assert f"the rollouts of {n} shipped units are not generated yet" in out  # the base unit has rollouts too
    policy = copy / "Hopper" / "jointdec-50-thighjoint" / POLICY
    data = bytearray(policy.read_bytes())
    data[len(data) // 2] ^= 0xFF
    policy.write_bytes(bytes(data))
    code, out, _ = cli(capsys, "data", "verify", "--suite", "tiny")
    assert code == 1 and "Hopper/jointdec-50-thighjoint: policy.safetensors" in out and "corrupt" in out
