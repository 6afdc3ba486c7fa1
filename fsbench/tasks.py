"""Tasks and fixed splits: which trajectories are a task's support and query, and the leave-one-category-out folds.

A task is (suite, variant, shots K, seed). Its support is K of the variant's trajectories and its
query is *all the others* (the paper: "the remaining trajectories are used to estimate the test
loss"). The choice is a fixed function of the four values, computed from SHA-256 hashes (not from a
NumPy stream, whose algorithms may change between releases), so every machine gets the same supports.

- **Nested supports**: for one (variant, seed) the trajectories are ranked once and the K-shot support
  is the first K of that ranking, so the 10-shot support contains the 1-shot one. This makes the shots
  axis of a leaderboard less noisy (a bigger K only adds data). The query therefore shrinks with K.
- **0-shot**: an empty support (``adapt`` is still called, so a method can draw per-task randomness
  from ``Support.seed``); the query is every trajectory.
- **Folds**: per env, one fold per category the suite has (mass, joint, length, friction; HalfCheetah
  has no friction). A fold's held-out category is evaluated; methods that learn from other variants
  are pretrained on the other categories only. Every variant is evaluated exactly once per method and
  seed, in the fold of its own category. A suite's training-only variants
  (:attr:`fsbench.suite.Suite.training_variants`) join the training side of the folds of the other
  categories and are never evaluated: no task, no support, no query is ever drawn from them.

``fsbench/splits/<suite>.json`` commits the default splits (shots 0, 1, 10, 25, 50; seeds 0, 1, 2)
with a hash; ``tests/test_tasks.py`` regenerates and compares them.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from importlib import resources
from typing import Any

from fsbench.suite import Suite
from fsbench.variants import CATEGORIES, VariantSpec

DEFAULT_SHOTS: tuple[int, ...] = (0, 1, 10, 25, 50)
DEFAULT_SEEDS: tuple[int, ...] = (0, 1, 2)


@dataclass(frozen=True, order=True)
class TaskKey:
    """One few-shot task: ``shots`` support trajectories of ``variant`` (an ``Env/id`` key), for ``seed``."""

    suite: str
    variant: str
    shots: int
    seed: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TaskKey:
        return cls(d["suite"], d["variant"], int(d["shots"]), int(d["seed"]))


def _rank(suite: str, variant: str, seed: int, n: int) -> list[int]:
    def score(i: int) -> bytes:
        return hashlib.sha256(f"fsbench-support/{suite}/{variant}/{seed}/{i}".encode()).digest()

    return sorted(range(n), key=score)


def support_indices(task: TaskKey, n_trajectories: int) -> list[int]:
    """Indices of the task's support trajectories (nested across ``shots`` for one seed), sorted."""
    if not 0 <= task.shots < n_trajectories:
        raise ValueError(f"{task.shots}-shot needs at least {task.shots + 1} trajectories (one left for the query); "
                         f"{task.variant} has {n_trajectories}")
    return sorted(_rank(task.suite, task.variant, task.seed, n_trajectories)[: task.shots])


def query_indices(task: TaskKey, n_trajectories: int) -> list[int]:
    """Every trajectory not in the support."""
    support = set(support_indices(task, n_trajectories))
    return [i for i in range(n_trajectories) if i not in support]


def task_seed(task: TaskKey) -> int:
    """The seed handed to ``adapt`` (via ``Support.seed``)."""
    from fsbench.seeding import derive_seed

    return derive_seed("adapt", task.suite, task.variant, task.shots, task.seed)


@dataclass(frozen=True)
class Fold:
    """Held-out ``category`` of ``env``: evaluated on ``test`` variants, pretrained on ``train`` ones
    (the other categories' evaluation variants, then their training-only ones)."""

    env: str
    category: str
    test: tuple[VariantSpec, ...]
    train: tuple[VariantSpec, ...]


def folds(suite: Suite, env: str) -> list[Fold]:
    """Leave-one-category-out folds of ``env`` in ``suite`` (one per category present)."""
    variants = suite.variants_of(env)
    pool = variants + suite.training_variants_of(env)
    present = [c for c in CATEGORIES if any(v.category == c for v in variants)]
    return [Fold(env, c, tuple(v for v in variants if v.category == c), tuple(v for v in pool if v.category != c))
            for c in present]


def split_manifest(suite: Suite, shots: tuple[int, ...] = DEFAULT_SHOTS, seeds: tuple[int, ...] = DEFAULT_SEEDS) -> dict[str, Any]:
    """The folds and support indices of every variant, K and seed, with a hash of its content."""
    n = suite.rollouts.trajectories
    body: dict[str, Any] = {"suite": suite.name, "trajectories_per_variant": n, "shots": list(shots),
                            "seeds": list(seeds), "folds": {}, "supports": {}}
    for env in suite.envs:
        body["folds"][env] = {f.category: {"test": [v.key for v in f.test], "train": [v.key for v in f.train]}
                              for f in folds(suite, env)}
    if suite.training_variants:  # absent without them, so the manifests of suites without any keep their hash
        body["training_only"] = [v.key for v in suite.training_variants]
    for v in suite.variants:
        body["supports"][v.key] = {str(seed): {str(k): support_indices(TaskKey(suite.name, v.key, k, seed), n)
                                               for k in shots if k < n}
                                   for seed in seeds}
    digest = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    return {**body, "sha256": digest}


def committed_split_manifest(suite_name: str) -> dict[str, Any] | None:
    """The split manifest committed in ``fsbench/splits/<suite>.json`` (None if there is none)."""
    path = resources.files("fsbench.splits").joinpath(f"{suite_name}.json")
    if not path.is_file():
        return None
    return json.loads(path.read_text())


def write_split_manifests(suite_names: list[str] | None = None) -> None:
    """Regenerate ``fsbench/splits/<suite>.json`` (maintainers; a test checks they are current)."""
    from pathlib import Path

    from fsbench.suite import get_suite
    from fsbench.suite import suite_names as all_suites

    out = Path(__file__).parent / "splits"
    for name in suite_names or all_suites():
        m = split_manifest(get_suite(name))
        (out / f"{name}.json").write_text(json.dumps(m, sort_keys=True, separators=(",", ":")) + "\n")
