"""The data without the harness: a variant's trajectories, a fold's train/test variants, a task's split.

For people who only want iMuJoCo data (their own training loop, offline RL, plots)::

    import fsbench
    traj = fsbench.load_trajectories("mini", "Hopper/massinc-200-torsogeom")    # Trajectories, 100 x 1000 steps
    fold = fsbench.load_fold("mini", "Hopper", "mass")     # train: the other categories, test: the mass variants
    support, query = fsbench.load_task("mini", "Hopper/massinc-200-torsogeom", shots=10, seed=0)
    next_obs = fsbench.loading.load_next_observations("mini", "Hopper/massinc-200-torsogeom")  # (N, T, obs_dim)

Every read goes through the suite's store exactly as ``fsbench run`` does: the suite is resolved by
:func:`fsbench.suite.get_suite` (shipped, imported with ``fsbench data import-imujoco``, or a user's
``suite.toml``), every file is checked against the sha256 in its manifest, and the trajectories of a
shipped policy that were never generated on this machine are regenerated from it first (about 30 s
per ``mini`` variant, once; cached in the data home and checked against the shipped sha256). Errors
are the CLI's: a :class:`~fsbench.errors.DataError` naming the file and the command that rebuilds it,
an :class:`~fsbench.errors.UnknownNameError` listing the valid names.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fsbench.errors import DataError, UnknownNameError
from fsbench.store import FINAL_OBS, POLICY, TRAJECTORIES, Store
from fsbench.suite import Suite, Unit, get_suite
from fsbench.tasks import Fold, TaskKey, folds, query_indices, support_indices
from fsbench.trajectories import FinalObservations, Trajectories


def open_suite(suite: str | Suite, root: str | Path | None = None) -> tuple[Suite, Store]:
    """The suite (by name, see :func:`fsbench.suite.get_suite`) and its store (``root``: its store root)."""
    from fsbench.imujoco_format import open_store

    s = get_suite(suite, root) if isinstance(suite, str) else suite
    return s, open_store(s, root)


def _ensure_trajectories(store: Store, unit: Unit, progress: bool) -> None:
    """Regenerate the unit's trajectories from its policy when they were never generated here (shipped
    policies); the same build the runner starts, checked against the manifest's sha256."""
    if store.has(unit, TRAJECTORIES):
        return
    name = store.suite.name
    if not store.has(unit, POLICY):
        raise DataError(f"{unit.key} of suite {name} has neither trajectories nor a policy to generate them from", None,
                        store.rebuild_command(unit))
    from fsbench.builder import build

    report = build(store.suite, units=[unit], root=store.root, workers=1, progress=progress)
    if report.failed:
        key, err = next(iter(report.failed.items()))
        raise DataError(f"could not generate the rollouts of {key}: {err}", store.root,
                        f"fsbench data build --suite {name} --only {key}")


def load_trajectories(suite: str | Suite, variant: str, root: str | Path | None = None,
                      progress: bool = False) -> Trajectories:
    """The trajectories of one unit of a suite.

    ``variant`` is a unit key, ``Env/<variant-id>`` (``"Hopper/massinc-200-torsogeom"``) or ``Env/base``
    for the base policy's rollouts. ``root`` is the suite's store root when it is not the data home's.
    Verified against the manifest's sha256; regenerated from the shipped policy first if missing
    (``progress``: draw the rollout's progress bar) in a worker process, so a script that calls it
    keeps its top-level code under ``if __name__ == "__main__":``. Returns :class:`~fsbench.trajectories.Trajectories`
    (``obs (N, T, obs_dim)``, ``actions (N, T, act_dim)``, rewards, episode flags, reset seeds).
    """
    s, store = open_suite(suite, root)
    unit = s.unit(variant)
    _ensure_trajectories(store, unit, progress)
    return store.load_trajectories(unit)


def _final_obs_current(store: Store, unit: Unit) -> bool:
    """Whether the unit's manifest records final observations recorded with its current trajectories."""
    m = store.manifest(unit) or {}
    files = m.get("files", {})
    return (FINAL_OBS in files and TRAJECTORIES in files and store.file_path(unit, FINAL_OBS) is not None
            and (m.get("final_obs") or {}).get("trajectories_sha256") == files[TRAJECTORIES]["sha256"])


def ensure_final_obs(store: Store, unit: Unit, progress: bool = False) -> None:
    """Record ``final_obs.npz`` of a unit whose store was built before fsbench kept final observations.

    Reruns the unit's rollout from its policy (the builder's seeds and stepping, so the same bits) and
    keeps the final observations only if the trajectories it gives are byte for byte the stored ones:
    otherwise they would belong to other trajectories, and the stored ones (which results are tied to)
    are never replaced here. Says so on stderr first (it takes one rollout: ~30 s per ``mini`` variant).
    """
    _ensure_trajectories(store, unit, progress)
    if _final_obs_current(store, unit):
        return
    import hashlib
    import sys

    from fsbench.builder import policy_actor, rollout_seed, unit_env_factory
    from fsbench.imujoco_format import ImportedStore
    from fsbench.rollouts import rollout_with_final

    suite, cmd = store.suite, store.rebuild_command(unit)
    if isinstance(store, ImportedStore):
        raise DataError(f"{unit.key} of suite {suite.name} was imported from an iMuJoCo release, which does not record "
                        f"the observation after each episode's last step ({FINAL_OBS})", store.unit_dir(unit))
    if not store.has(unit, POLICY):
        raise DataError(f"{FINAL_OBS} of {unit.key} (suite {suite.name}) is missing and there is no policy to regenerate "
                        "it from", store.unit_dir(unit) / FINAL_OBS, cmd)
    manifest = store.manifest(unit) or {}
    stored = manifest["files"][TRAJECTORIES]["sha256"]
    print(f"fsbench: {unit.key} of suite {suite.name} has no {FINAL_OBS} (built before fsbench kept the final "
          f"observation of each episode): regenerating it from {POLICY} with one rollout of "
          f"{suite.rollouts.trajectories} x {suite.rollouts.steps} steps", file=sys.stderr, flush=True)
    traj, final, _ = rollout_with_final(unit_env_factory(unit), policy_actor(store, unit, suite),
                                        suite.rollouts.trajectories, suite.rollouts.steps, rollout_seed(suite, unit))
    got = hashlib.sha256(traj.to_bytes()).hexdigest()
    if got != stored:
        raise DataError(f"cannot recover {FINAL_OBS} of {unit.key}: the rollout regenerated here gives trajectories "
                        f"with sha256 {got[:12]}..., not the stored {stored[:12]}... (another machine or fsbench built "
                        f"them); rebuilding them (`{cmd}` after deleting {TRAJECTORIES}) records both, under a new "
                        "dataset hash", store.unit_dir(unit) / FINAL_OBS)
    store.put_final_obs(unit, final.to_bytes(), manifest)
    store.write_manifest(unit, manifest)


def load_final_observations(suite: str | Suite, variant: str, root: str | Path | None = None,
                            progress: bool = False) -> FinalObservations:
    """The final observation of every episode of a unit's trajectories (:class:`~fsbench.trajectories.FinalObservations`:
    after each step that ended an episode and after each block's last step), verified against the manifest's
    sha256 and checked against the trajectories; regenerated first where missing (:func:`ensure_final_obs`)."""
    s, store = open_suite(suite, root)
    unit = s.unit(variant)
    ensure_final_obs(store, unit, progress)
    final = store.load_final_obs(unit)
    try:
        final.check(store.load_trajectories(unit))
    except ValueError as exc:
        raise DataError(f"{FINAL_OBS} of {unit.key} does not fit its trajectories: {exc}",
                        store.file_path(unit, FINAL_OBS), store.rebuild_command(unit)) from exc
    return final


def load_next_observations(suite: str | Suite, variant: str, root: str | Path | None = None,
                           progress: bool = False) -> np.ndarray:
    """``next_obs (N, T, obs_dim)`` aligned with :func:`load_trajectories`: the observation after each step
    (``obs[n, t + 1]`` within an episode, the recorded final observation where an episode or block ended),
    the ``s'`` of offline RL's ``(s, a, r, s')``. Index it like the trajectories (``next_obs[support_idx]``)."""
    s, store = open_suite(suite, root)
    final = load_final_observations(s, variant, root, progress)
    return final.next_observations(store.load_trajectories(s.unit(variant)))


@dataclass(frozen=True)
class FoldData:
    """A fold's variants and their trajectories: ``test`` is the held-out category, ``train`` the others
    (what Meta-Learning and Multi-Task pretrain on), each ``{variant key: Trajectories}`` in suite order."""

    fold: Fold
    train: dict[str, Trajectories]
    test: dict[str, Trajectories]


def load_fold(suite: str | Suite, env: str, category: str, root: str | Path | None = None,
              progress: bool = False) -> FoldData:
    """The train and test trajectories of the fold of ``env`` that holds out ``category``
    (``mass``, ``joint``, ``length`` or ``friction``), as the runner splits it (:func:`fsbench.tasks.folds`)."""
    s, _ = open_suite(suite, root)
    if env not in s.envs:
        raise UnknownNameError(f"env of suite {s.name}", env, s.envs)
    by_category = {f.category: f for f in folds(s, env)}
    if category not in by_category:
        raise UnknownNameError(f"fold (held-out category) of {env} in suite {s.name}", category, by_category)
    fold = by_category[category]
    return FoldData(fold, {v.key: load_trajectories(s, v.key, root, progress) for v in fold.train},
                    {v.key: load_trajectories(s, v.key, root, progress) for v in fold.test})


def load_task(suite: str | Suite, variant: str, shots: int, seed: int = 0, root: str | Path | None = None,
              progress: bool = False) -> tuple[Trajectories, Trajectories]:
    """``(support, query)`` of the task (suite, variant, ``shots``, ``seed``): the very split ``fsbench
    run`` scores (nested supports chosen by SHA-256 ranking; the query is every other trajectory)."""
    s, _ = open_suite(suite, root)
    traj = load_trajectories(s, variant, root, progress)
    task = TaskKey(s.name, s.unit(variant).key, shots, seed)
    return traj[support_indices(task, len(traj))], traj[query_indices(task, len(traj))]


__all__ = ["FoldData", "ensure_final_obs", "load_final_observations", "load_fold", "load_next_observations", "load_task",
           "load_trajectories", "open_suite"]
