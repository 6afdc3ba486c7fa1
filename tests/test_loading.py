"""The Python loading API: a unit's trajectories, a fold's train/test data, a task's support and query."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fsbench
from fsbench.errors import DataError, UnknownNameError
from fsbench.imujoco_format import import_imujoco
from fsbench.store import TRAJECTORIES, Store
from fsbench.suite import get_suite
from fsbench.tasks import TaskKey, support_indices
from fsbench.variants import get_variant, variant_xml

UNITS = {"hopper-massdec_25_leggeom": "massdec-25-leggeom", "hopper-jointdec_25_thighjoint": "jointdec-25-thighjoint",
         "hopper-frictioninc_50_footgeom": "frictioninc-50-footgeom"}


@pytest.fixture
def imported(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, np.ndarray]:
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path / "home"))
    src = tmp_path / "rel"
    (src / "dataset").mkdir(parents=True)
    (src / "xml").mkdir()
    r = np.random.default_rng(0)
    out = {}
    for stem, vid in UNITS.items():
        data = r.normal(size=(4 * 10, 14))
        np.savez(src / "dataset" / f"sac-{stem}.npz", data=data)
        (src / "xml" / f"{stem}.xml").write_text(variant_xml(get_variant("Hopper", vid)))
        out[f"Hopper/{vid}"] = data
    import_imujoco(src, steps=10)
    return out


def test_load_trajectories_fold_and_task(imported: dict[str, np.ndarray]) -> None:
    key = "Hopper/massdec-25-leggeom"
    traj = fsbench.load_trajectories("imujoco-official", key)
    assert traj.obs.shape == (4, 10, 11)
    np.testing.assert_array_equal(traj.obs.reshape(-1, 11), imported[key][:, :11].astype(np.float32))
    fold = fsbench.load_fold("imujoco-official", "Hopper", "mass")
    assert list(fold.test) == [key] and sorted(fold.train) == ["Hopper/frictioninc-50-footgeom", "Hopper/jointdec-25-thighjoint"]
    support, query = fsbench.load_task("imujoco-official", key, shots=1, seed=0)
    idx = support_indices(TaskKey("imujoco-official", key, 1, 0), 4)
    np.testing.assert_array_equal(support.obs, traj.obs[idx])
    assert len(support) == 1 and len(query) == 3
    with pytest.raises(UnknownNameError, match="fold"):
        fsbench.load_fold("imujoco-official", "Hopper", "length")
    with pytest.raises(UnknownNameError, match="Did you mean"):
        fsbench.load_trajectories("imujoco-official", "Hopper/massdec-25-leggeon")


def test_a_corrupt_file_is_the_cli_error(imported: dict[str, np.ndarray], tmp_path: Path) -> None:
    path = tmp_path / "home" / "suites" / "imujoco-official" / "Hopper" / "massdec-25-leggeom" / TRAJECTORIES
    data = bytearray(path.read_bytes())
    data[-5] ^= 1
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match="corrupt") as info:
        fsbench.load_trajectories("imujoco-official", "Hopper/massdec-25-leggeom")
    assert "import-imujoco" in str(info.value)


def test_shipped_trajectories_are_regenerated_from_the_policy_and_verified(tmp_path: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """``mini``'s policies ship without rollouts: the first load regenerates them (100 x 1000 steps) and
    the builder checks them against the shipped sha256. A HalfCheetah unit: its steps are the cheapest
    (~15 s on one core), and the CI gate already regenerates the Hopper ones, in another home."""
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path / "home"))
    store = Store(get_suite("mini"))
    unit = get_suite("mini").unit("HalfCheetah/massinc-200-bthigh")
    assert store.rollouts_pending(unit)
    traj = fsbench.load_trajectories("mini", "HalfCheetah/massinc-200-bthigh")
    assert traj.obs.shape == (100, 1000, 17) and not store.rollouts_pending(unit)
    assert store.manifest(unit)["rollouts"]["regenerated"]["matches_reference"] is True
