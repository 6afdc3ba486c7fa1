"""Shipping a suite in the package and regenerating its rollouts from the shipped policies."""

from __future__ import annotations

import io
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
    assert store.verify([unit]) != []  # missing trajectories are a problem until regenerated
    report = build(suite, units=[unit], root=store.root, progress=False, shipped_root=shipped)
    store = Store(suite, tmp_path / "home", shipped_root=shipped)
    assert report.built == [unit.key]
    m = store.manifest(unit)
    assert m is not None and m["rollouts"]["regenerated"]["matches_reference"] is True
    assert store.verify([unit]) == []
    # the policy was read from the shipped copy, not trained again or copied
    assert not (store.root / unit.key / POLICY).exists()
    assert store.load_trajectories(unit).obs.shape == (60, 50, 11)
