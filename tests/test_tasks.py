"""Tests of the fixed splits: supports by SHA-256 ranking, queries, folds and the committed manifests."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from fsbench.suite import get_suite
from fsbench.tasks import (
    DEFAULT_SEEDS,
    DEFAULT_SHOTS,
    TaskKey,
    committed_split_manifest,
    folds,
    query_indices,
    split_manifest,
    support_indices,
    task_seed,
)
from fsbench.variants import CATEGORIES

SUITES = ("tiny", "mini", "imujoco")
N = 60
VARIANT = "Hopper/massinc-200-torsogeom"


def task(shots: int, seed: int = 0, variant: str = VARIANT, suite: str = "tiny") -> TaskKey:
    return TaskKey(suite, variant, shots, seed)


@pytest.mark.parametrize("name", SUITES)
def test_committed_split_manifest_is_current(name: str) -> None:
    """``fsbench/splits/<suite>.json`` is exactly what the code generates today, hash included."""
    committed = committed_split_manifest(name)
    assert committed is not None, f"fsbench/splits/{name}.json is missing; run fsbench.tasks.write_split_manifests()"
    fresh = split_manifest(get_suite(name))
    assert fresh["sha256"] == committed["sha256"]
    assert fresh == committed
    assert fresh["shots"] == list(DEFAULT_SHOTS) and fresh["seeds"] == list(DEFAULT_SEEDS)
    suite = get_suite(name)
    assert set(fresh["supports"]) == {v.key for v in suite.variants}


def test_committed_manifest_hash_covers_content() -> None:
    import hashlib

    m = committed_split_manifest("tiny")
    assert m is not None
    body = {k: v for k, v in m.items() if k != "sha256"}
    assert hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest() == m["sha256"]
    body["supports"][VARIANT]["0"]["1"] = [(body["supports"][VARIANT]["0"]["1"][0] + 1) % N]
    assert hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest() != m["sha256"]


def test_committed_manifest_absent_for_unknown_suite() -> None:
    assert committed_split_manifest("no-such-suite") is None


def test_supports_are_deterministic() -> None:
    first = {(k, s): support_indices(task(k, s), N) for k in (1, 2, 10, 25) for s in (0, 1, 2)}
    again = {(k, s): support_indices(TaskKey("tiny", VARIANT, k, s), N) for k in (1, 2, 10, 25) for s in (0, 1, 2)}
    assert first == again
    for (k, _), idx in first.items():
        assert len(idx) == k and idx == sorted(idx) and len(set(idx)) == k and all(0 <= i < N for i in idx)


def test_supports_nested_across_shots() -> None:
    for seed in (0, 1, 2):
        previous: set[int] = set()
        for k in range(N):
            current = set(support_indices(task(k, seed), N))
            assert previous <= current and len(current) == k
            previous = current


def test_support_and_query_disjoint_and_cover_everything() -> None:
    for k in (0, 1, 2, 10, 59):
        for seed in (0, 1):
            s, q = support_indices(task(k, seed), N), query_indices(task(k, seed), N)
            assert not set(s) & set(q)
            assert sorted(s + q) == list(range(N))
            assert q == sorted(q) and len(q) == N - k


def test_different_seeds_variants_and_suites_give_different_supports() -> None:
    by_seed = [support_indices(task(10, seed), N) for seed in range(5)]
    assert len({tuple(s) for s in by_seed}) == 5
    other_variant = support_indices(task(10, 0, "Hopper/jointdec-50-thighjoint"), N)
    other_suite = support_indices(task(10, 0, suite="mini"), N)
    assert other_variant != by_seed[0] and other_suite != by_seed[0]


def test_zero_shot_has_empty_support_and_full_query() -> None:
    assert support_indices(task(0), N) == []
    assert query_indices(task(0), N) == list(range(N))


@pytest.mark.parametrize("shots", [N, N + 1, -1])
def test_impossible_shots_rejected(shots: int) -> None:
    with pytest.raises(ValueError, match=r"needs at least .* trajectories \(one left for the query\)") as info:
        support_indices(task(shots), N)
    assert VARIANT in str(info.value) and f"has {N}" in str(info.value)
    with pytest.raises(ValueError):
        query_indices(task(shots), N)


def test_largest_possible_support_leaves_one_query() -> None:
    assert len(query_indices(task(N - 1), N)) == 1


def test_task_seed_is_per_task() -> None:
    seeds = {task_seed(task(k, s, v)) for k in (0, 1, 2) for s in (0, 1)
             for v in (VARIANT, "Hopper/jointdec-50-thighjoint")}
    assert len(seeds) == 12
    assert task_seed(task(1)) == task_seed(TaskKey("tiny", VARIANT, 1, 0))


def test_task_key_roundtrip_and_order() -> None:
    t = task(10, 2)
    assert TaskKey.from_dict(t.to_dict()) == t
    assert TaskKey.from_dict({"suite": "tiny", "variant": VARIANT, "shots": "10", "seed": "2"}) == t
    assert sorted([task(10), task(1)]) == [task(1), task(10)]


@pytest.mark.parametrize("name", SUITES)
def test_folds_put_every_variant_in_exactly_its_own_category(name: str) -> None:
    suite = get_suite(name)
    for env in suite.envs:
        env_variants = {v.key for v in suite.variants_of(env)}
        fs = folds(suite, env)
        categories = [f.category for f in fs]
        assert len(set(categories)) == len(categories) and set(categories) <= set(CATEGORIES)
        assert categories == [c for c in CATEGORIES if c in categories]  # catalog order
        tested = [v.key for f in fs for v in f.test]
        assert sorted(tested) == sorted(env_variants)  # each variant once
        for f in fs:
            assert f.env == env and f.test
            assert all(v.category == f.category and v.env == env for v in f.test)
            assert all(v.category != f.category for v in f.train)
            # training: the other categories' evaluation variants and training-only variants, never the held-out category's
            training_only = {v.key for v in suite.training_variants if v.env == env and v.category != f.category}
            assert {v.key for v in f.train} == (env_variants - {v.key for v in f.test}) | training_only


def test_mini_halfcheetah_has_no_friction_fold() -> None:
    suite = get_suite("mini")
    assert [f.category for f in folds(suite, "HalfCheetah")] == ["mass", "joint", "length"]
    assert [f.category for f in folds(suite, "Hopper")] == ["mass", "joint", "length", "friction"]
    assert "friction" not in {f.category for f in folds(get_suite("imujoco"), "HalfCheetah")}


def test_manifest_folds_match_folds() -> None:
    suite = get_suite("mini")
    m = split_manifest(suite)
    for env in suite.envs:
        assert m["folds"][env] == {f.category: {"test": [v.key for v in f.test], "train": [v.key for v in f.train]}
                                   for f in folds(suite, env)}


def test_manifest_leaves_out_impossible_shots() -> None:
    m = split_manifest(get_suite("tiny"), shots=(0, 1, 59, 60, 100), seeds=(0,))
    assert set(m["supports"][VARIANT]["0"]) == {"0", "1", "59"}


_CHILD = """
import json, sys
from fsbench.tasks import TaskKey, support_indices
keys = [TaskKey(*k) for k in json.loads(sys.argv[1])]
print(json.dumps([support_indices(k, 100) for k in keys]))
"""


def test_supports_do_not_depend_on_python_hash_seed() -> None:
    """The ranking is SHA-256 of the task, not ``hash()``: other PYTHONHASHSEEDs give the same supports."""
    keys = [("mini", "Hopper/massinc-200-torsogeom", 10, 0), ("imujoco", "Walker2d/jointdec-50-legjoint", 25, 2),
            ("mini", "HalfCheetah/lengthinc-50-head", 1, 1)]
    here = [support_indices(TaskKey(*k), 100) for k in keys]
    for hash_seed in ("1", "4242"):
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        out = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(keys)], env=env, capture_output=True,
                             text=True, check=True, timeout=120)
        assert json.loads(out.stdout) == here
