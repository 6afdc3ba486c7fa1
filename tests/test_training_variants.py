"""Training-only variants (issue #14): in the training side of folds, built like any unit, never evaluated."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from cli_helpers import cli, plugins_on_path

from fsbench.builder import build
from fsbench.cells import units_of
from fsbench.errors import FsbenchError
from fsbench.results import ResultsStore
from fsbench.runner import RunConfig, plan, run
from fsbench.store import Store
from fsbench.suite import USER_SUITE_FILE, get_suite, load_suite_file
from fsbench.tasks import folds, split_manifest

PLUGINS = Path(__file__).parent / "plugins"

SUITE_TOML = """
name = "withtrain"
envs = ["Hopper"]
variants = ["Hopper/massinc-200-torsogeom", "Hopper/jointdec-50-thighjoint"]
training_variants = ["Hopper/massdec-50-thighgeom", "Hopper/jointdec-25-legjoint"]
[sac]
total_timesteps = 200
checkpoint_every = 100
kwargs = { learning_starts = 50, batch_size = 32 }
training_trainer = "batched"
[rollouts]
trajectories = 6
steps = 10
[evaluation]
runs = 1
steps = 10
"""


def _suite(tmp_path: Path, text: str = SUITE_TOML) -> Path:
    tmp_path.mkdir(parents=True, exist_ok=True)
    (tmp_path / USER_SUITE_FILE).write_text(text)
    return tmp_path


def test_roles_folds_and_split_manifest(tmp_path: Path) -> None:
    suite = load_suite_file(_suite(tmp_path) / USER_SUITE_FILE)
    roles = {u.key: u.role for u in suite.units()}
    assert roles == {"Hopper/base": "base", "Hopper/massinc-200-torsogeom": "evaluation",
                     "Hopper/jointdec-50-thighjoint": "evaluation", "Hopper/massdec-50-thighgeom": "training",
                     "Hopper/jointdec-25-legjoint": "training"}
    by_cat = {f.category: f for f in folds(suite, "Hopper")}
    assert list(by_cat) == ["mass", "joint"]  # a category with only training-only variants is no fold
    assert [v.key for v in by_cat["mass"].test] == ["Hopper/massinc-200-torsogeom"]
    # the other category's evaluation and training-only variants; never the held-out category's training-only one
    assert [v.key for v in by_cat["mass"].train] == ["Hopper/jointdec-50-thighjoint", "Hopper/jointdec-25-legjoint"]
    assert [v.key for v in by_cat["joint"].train] == ["Hopper/massinc-200-torsogeom", "Hopper/massdec-50-thighgeom"]
    m = split_manifest(suite)
    assert m["training_only"] == ["Hopper/massdec-50-thighgeom", "Hopper/jointdec-25-legjoint"]
    assert set(m["supports"]) == {v.key for v in suite.variants}  # no task is ever drawn from a training-only variant
    # per-role trainer, recorded in the unit's config (the evaluation units' configs do not mention it)
    train_unit, eval_unit = suite.unit("Hopper/massdec-50-thighgeom"), suite.unit("Hopper/massinc-200-torsogeom")
    assert suite.sac.trainer_for(train_unit) == "batched" and suite.unit_config(train_unit)["sac"]["trainer"] == "batched"
    assert suite.sac.trainer_for(eval_unit) == "sb3" and "trainer" not in suite.unit_config(eval_unit)["sac"]


def test_training_variants_leave_existing_hashes_alone() -> None:
    """A suite without training-only variants hashes as before the field existed (mini's units stay valid)."""
    tiny = get_suite("tiny")
    d = tiny.to_dict()
    assert "training_variants" not in d and "training_trainer" not in d["sac"]
    assert "training_only" not in split_manifest(tiny)


def test_non_fold_methods_read_no_training_variant(tmp_path: Path) -> None:
    suite = load_suite_file(_suite(tmp_path) / USER_SUITE_FILE)
    cfg = RunConfig(methods=("a", "b"), suite="withtrain", shots=(0, 1), seeds=1)
    no_folds = units_of(suite, plan(suite, cfg, {"a": (False, "h")}))
    assert [u.key for u in no_folds] == ["Hopper/base", "Hopper/jointdec-50-thighjoint", "Hopper/massinc-200-torsogeom"]
    with_folds = units_of(suite, plan(suite, cfg, {"b": (True, "h")}))
    assert {u.role for u in with_folds} == {"base", "evaluation", "training"}


@pytest.mark.parametrize(("text", "match"), [
    (SUITE_TOML.replace('"Hopper/jointdec-25-legjoint"]', '"Hopper/massinc-200-torsogeom"]'),
     "cannot be both an evaluation and a training-only variant"),
    (SUITE_TOML.replace('"Hopper/jointdec-25-legjoint"]', '"Walker2d/jointdec-25-legjoint"]'), "is not of one of its envs"),
    (SUITE_TOML.replace('training_trainer = "batched"', 'training_trainer = "fast"'), "is not a SAC trainer"),
])
def test_bad_training_variants_are_refused(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(FsbenchError, match=match):
        load_suite_file(_suite(tmp_path, text) / USER_SUITE_FILE)


@pytest.fixture(scope="module")
def _spy_plugin() -> Iterator[None]:
    with plugins_on_path(("spy",), ("fsbench_spy_plugin",)):
        yield


@pytest.fixture(scope="module")
def built_withtrain(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The user suite above, built (SB3 for base and evaluation targets, the batched trainer for the training-only ones)."""
    root = _suite(tmp_path_factory.mktemp("withtrain") / "store")
    report = build(get_suite("withtrain", root), root=root, workers=2, progress=False)
    assert not report.failed and len(report.built) == 5
    return root


def test_training_only_variants_are_pretrained_on_and_never_evaluated(
        built_withtrain: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        _spy_plugin: None) -> None:
    """A real run: the training-only units are built (by the batched trainer), handed to pretraining in
    the other category's fold, and no cell, support or query comes from them."""
    root = built_withtrain
    spy_dir = tmp_path / "spy"
    monkeypatch.setenv("FSBENCH_SPY_DIR", str(spy_dir))
    suite = get_suite("withtrain", root)
    code, out, _ = cli(capsys, "data", "status", "--suite", "withtrain", "--root", str(root))
    lines = out.splitlines()
    assert code == 0 and lines[0].split()[:3] == ["unit", "role", "state"], out
    assert next(x for x in lines if x.startswith("Hopper/jointdec-25-legjoint ")).split()[1:3] == ["training", "built"]
    assert lines[-1].startswith("withtrain: 5 units (2 training-only): 5 built")
    with pytest.raises(FsbenchError, match="training-only variant of suite withtrain"):
        run(RunConfig(methods=("spy",), suite="withtrain", shots=(0,), seeds=1, variants=("massdec-50-thighgeom",),
                      results=tmp_path / "r0.sqlite", store_root=str(root)), progress=False)
    summary = run(RunConfig(methods=("spy",), suite="withtrain", shots=(0, 1), seeds=1, workers=1,
                            results=tmp_path / "r.sqlite", store_root=str(root)), progress=False)
    assert (summary["ok"], summary["error"]) == (4, 0)
    with ResultsStore(tmp_path / "r.sqlite", create=False) as results:
        assert {c.key.variant for c in results.cells()} == {"massinc-200-torsogeom", "jointdec-50-thighjoint"}
    store = Store(suite, root)
    built = store.manifest(suite.unit("Hopper/massdec-50-thighgeom"))
    assert built is not None and built["sac_config"]["trainer"] == "batched"
    pretrain = {r["fold"]: r for r in (json.loads(p.read_text()) for p in spy_dir.glob("pretrain-*.json"))}
    assert [t["key"] for t in pretrain["mass"]["training"]] == ["Hopper/jointdec-50-thighjoint",
                                                                "Hopper/jointdec-25-legjoint"]
    assert [t["key"] for t in pretrain["joint"]["training"]] == ["Hopper/massinc-200-torsogeom",
                                                                 "Hopper/massdec-50-thighgeom"]
    training_only = {v.key for v in suite.training_variants}
    train_obs = {h for r in pretrain.values() for t in r["training"] if t["key"] in training_only for h in t["obs_sha"]}
    adapted = {h for p in spy_dir.glob("adapt-*.json") for h in json.loads(p.read_text())["obs_sha"]}
    assert train_obs and not train_obs & adapted  # no support trajectory came from a training-only variant


def test_shipped_training_units_need_no_sb3_zip(built_withtrain: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """Shipping leaves a training-only unit's SB3 zip out; a fresh home regenerates its rollouts from the
    shipped actor (bit for bit) without running SAC again, and ``--role`` builds only such units."""
    from fsbench.builder import unit_complete
    from fsbench.ship import ship
    from fsbench.store import POLICY, POLICY_SB3, TRAJECTORIES

    suite = get_suite("withtrain", built_withtrain)
    dest = tmp_path / "shipped"
    shipped = ship(suite, Store(suite, built_withtrain), dest)
    assert len(shipped) == 5
    unit = suite.unit("Hopper/jointdec-25-legjoint")
    assert not (dest / unit.key / POLICY_SB3).exists() and (dest / suite.unit("Hopper/base").key / POLICY_SB3).exists()
    manifest = json.loads((dest / unit.key / "manifest.json").read_text())
    assert POLICY_SB3 not in manifest["files"] and POLICY_SB3 in manifest["shipped"]["not_shipped"]
    assert shipped[unit.key] < shipped["Hopper/massinc-200-torsogeom"] / 3  # the zip was most of it
    fresh_root = _suite(tmp_path / "fresh")
    fresh = Store(suite, fresh_root, dest)
    assert not unit_complete(fresh, unit)  # its rollouts are not shipped
    report = build(suite, root=fresh_root, shipped_root=dest, progress=False,
                   units=[u for u in suite.units() if u.role == "training"])
    assert not report.failed and sorted(report.built) == sorted(v.key for v in suite.training_variants)
    m = fresh.manifest(unit)
    assert unit_complete(fresh, unit) and m["rollouts"]["regenerated"]["matches_reference"] is True
    assert m["files"][POLICY] == manifest["files"][POLICY] and POLICY_SB3 not in m["files"]
    assert m["training"] == manifest["training"]  # the shipped training record: SAC did not run again
    assert m["files"][TRAJECTORIES] == Store(suite, built_withtrain).manifest(unit)["files"][TRAJECTORIES]
    code, out, _ = cli(capsys, "data", "build", "--suite", "withtrain", "--root", str(fresh_root), "--role", "base",
                       "--only", "Hopper/jointdec-25-legjoint", "--no-progress")
    assert code != 0 and "has no base unit in Hopper/jointdec-25-legjoint" in out + _


def test_a_fold_whose_pool_grew_is_recomputed(built_withtrain: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              _spy_plugin: None) -> None:
    """Cells remember the data their job read (``data_hash``): after the suite gains a training-only
    variant, a resumed run recomputes the folds whose pool grew and skips the others."""
    import shutil

    root = tmp_path / "store"
    shutil.copytree(built_withtrain, root)
    monkeypatch.setenv("FSBENCH_SPY_DIR", str(tmp_path / "spy"))
    results = tmp_path / "r.sqlite"

    def spy_run() -> dict:
        return run(RunConfig(methods=("spy",), suite="withtrain", shots=(0, 1), seeds=1, workers=1, results=results,
                             store_root=str(root)), progress=False)

    first = spy_run()
    assert (first["ok"], first["skipped"]) == (4, 0)
    with ResultsStore(results, create=False) as store:
        before = {c.key.fold: c.data_hash for c in store.cells()}
    assert spy_run()["skipped"] == 4  # nothing changed: everything is done
    # a third training-only variant, of the joint category: the mass fold's pool grows, the joint fold's does not
    (root / USER_SUITE_FILE).write_text(SUITE_TOML.replace('"Hopper/jointdec-25-legjoint"]',
                                                           '"Hopper/jointdec-25-legjoint", "Hopper/jointdec-50-footjoint"]'))
    suite = get_suite("withtrain", root)
    assert build(suite, root=root, progress=False).built == ["Hopper/jointdec-50-footjoint"]
    again = spy_run()
    assert (again["ok"], again["skipped"]) == (2, 2)
    with ResultsStore(results, create=False) as store:
        after = {c.key.fold: c.data_hash for c in store.cells()}
    assert after["joint"] == before["joint"] and after["mass"] != before["mass"]


def test_batched_groups_fill_the_workers_and_keep_a_checkpointed_group(tmp_path: Path) -> None:
    """One env's batched agents are split to fill the workers; a group with a checkpoint keeps its members
    (its checkpoint is named by them), so a rerun with another ``--workers`` resumes it."""
    from fsbench.builder import _batched_groups

    text = SUITE_TOML.replace('"Hopper/jointdec-25-legjoint"]',
                              '"Hopper/jointdec-25-legjoint", "Hopper/massinc-300-leggeom"]')
    root = _suite(tmp_path, text)
    suite = get_suite("withtrain", root)
    store = Store(suite, root)
    train = [u for u in suite.units() if u.role == "training"]
    keys = [[u.key for u in g] for g in _batched_groups(store, train, workers=1)]
    assert keys == [[u.key for u in train]]
    keys = [[u.key for u in g] for g in _batched_groups(store, train, workers=2)]
    assert keys == [[train[0].key, train[1].key], [train[2].key]]
    assert len(_batched_groups(store, train, workers=8)) == 3  # never more groups than agents
    # a checkpointed group of the last two: kept whole at any worker count; the first agent is its own group
    ckpt = store.work_dir(train[1]) / "ckpt-batched-group-x"
    ckpt.mkdir(parents=True)
    (ckpt / "checkpoint.json").write_text(json.dumps({"steps": 100, "keys": [train[1].key, train[2].key]}))
    for workers in (1, 2, 4):
        keys = [[u.key for u in g] for g in _batched_groups(store, train, workers=workers)]
        assert keys == [[train[1].key, train[2].key], [train[0].key]]


def test_only_given_several_times_selects_their_union(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """A build is cut into pieces with repeated ``--only``: the union of the selections, in the order
    named, each unit once; a bad name anywhere in it is refused before anything is built."""
    suite = get_suite("mini")
    keys = [u.key for u in suite.select(["Hopper/base", "Hopper", "HalfCheetah/base"])]
    assert keys == ["Hopper/base", *(u.key for u in suite.select("Hopper") if u.key != "Hopper/base"), "HalfCheetah/base"]
    assert [u.key for u in suite.select(("Walker2d/base",))] == ["Walker2d/base"]
    code, _, err = cli(capsys, "data", "build", "--suite", "mini", "--root", str(tmp_path), "--only", "Hopper/base",
                       "--only", "Hoper/base", "--no-progress")
    assert code != 0 and "'Hoper/base'" in err and "Did you mean 'Hopper/base'" in err
    assert not any(tmp_path.iterdir())  # nothing was built
