"""The runner: turns methods into comparable numbers over variants x shots x seeds.

The grid is methods x envs x folds x variants x shots x seeds. Work happens in two kinds of tasks,
both run by the same backends as the dataset builder (:mod:`fsbench.backends`):

1. **pretrain** once per (method, env, seed), and per fold for methods with ``uses_folds``: the method
   gets a :class:`~fsbench.method.PretrainContext` and the pretrained object is cached on disk
   (keyed by method, config hash, dataset hash, env, fold, seed, device; checksummed safetensors or
   pickle, see :mod:`fsbench.pretrain_cache`), so reruns skip it.
2. **evaluate** a batch of cells of one pretrained method (:func:`evaluate_cells` for one pretrained
   state, :func:`evaluate_pooled` for several of one method: the one place a
   cell is evaluated; the pytest plugin and the gate use it too): for each cell, a deep copy of the
   pretrained method is adapted on the cell's K-shot support (empty at K = 0) and predicts the query
   actions. The harness computes the query loss (MSE over all query steps and action dims), the
   adapt wall time and, when ``episodes > 0``, the adapted policy's mean return over ``episodes``
   1000-step blocks (reset when an episode ends, deterministic actions) next to the target policy's
   return on the same seeds. A method implementing :class:`fsbench.method.BatchAdaptable` gets
   its cells pooled across its seeds and folds of one env, one K per task when no rewards are measured
   (within :attr:`RunConfig.batch_bytes`, see :func:`fsbench.cells.pool_cells`), tasks ordered largest
   first, adapted and predicted together through
   :func:`fsbench.batched.adapt_many` / :func:`fsbench.batched.predict_many`: on the CPU the stored
   numbers are bitwise the one-cell path's (``tests/test_runner.py``), and a batch that raises is
   redone one cell at a time on fresh copies, so each error lands on its own cell. Other methods get
   one task per variant, its cells one at a time. ``RunConfig(batch=False)`` (``--no-batch-cells``)
   turns batching off.

:func:`run` is three steps under one results store: :func:`plan_run` (the methods described in a
worker, the pretraining jobs, the data checked; its :class:`~fsbench.cells.DatasetIdentity` is the
one the gate checks), pretraining, and evaluation, each task's cells stored as the task ends.

Both tasks run with :func:`worker_torch_settings`: one torch thread per worker and denormal floats
flushed to zero. The second matters: weight decay drives the weights of dead ReLU units towards 0,
into the denormal range, and MKL's sgemm slows down several-fold on denormal operands
(``python benchmarks/bench_denormals.py --samples 100000 --steps 5000``, Multi-Task's lr 0.01 and
batch 1024 on mini Hopper data: 97k samples/s over the first 1000 Adam steps, 14k by step 5000 with
~10k denormal weights; 97-106k throughout with flushing, same losses). Flushing changes values below
~1.2e-38 to 0, which no loss here can see.

A cell whose method raises, or returns wrong shapes, non-finite actions or actions outside the env's
action space (``[-1, 1]``), is recorded as an error and the run goes on. Every finished cell is
written to the results store in its own transaction as soon as its task ends; rerunning the same command skips finished
cells (``force`` redoes them).

Tasks run in worker processes, never in the driver (also with one worker; see
:mod:`fsbench.backends`): a worker that dies (``os._exit``, a segfault) or runs past
:attr:`RunConfig.timeout` fails only its task's cells, with the cause, and is replaced. While a
method's code runs, :mod:`fsbench.sandbox` refuses its opens of the data it must not see
(:func:`integrity_policy`); the cell records an integrity error. A stopped run
(:class:`RunInterrupted`) keeps every finished cell.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from fsbench import __version__, pretrain_cache
from fsbench.backends import DEFAULT_TASK_TIMEOUT_S, Interrupted
from fsbench.cells import (
    DEFAULT_BATCH_BYTES,
    MAX_BATCH_CELLS,
    DatasetIdentity,
    adapt_batch_bytes,
    batch_cells,
    dataset_identity,
    error_cell,
    error_text,
    pool_cells,
    task_cost,
    units_of,
)
from fsbench.errors import DataError, FsbenchError, UnknownNameError
from fsbench.paths import data_home
from fsbench.provenance import git_commit, run_versions, sha256_json, utc_iso
from fsbench.results import CellKey, CellResult, ResultsStore, RunRecord
from fsbench.sandbox import Policy, enforcing, harness_code, plugin_code, policy_for
from fsbench.store import POLICY, TRAJECTORIES, Store
from fsbench.suite import Suite, Unit, get_suite
from fsbench.tasks import DEFAULT_SHOTS, TaskKey, folds, query_indices, support_indices, task_seed

PREDICT_CHUNK = 16384
"""Query observations per ``predict`` call (bounded memory for 50-shot queries of 50k steps)."""


@dataclass(frozen=True)
class RunConfig:
    """What ``fsbench run`` evaluates; see ``fsbench run --help``."""

    methods: tuple[str, ...]
    suite: str = "mini"
    shots: tuple[int, ...] = DEFAULT_SHOTS
    seeds: int = 3
    envs: tuple[str, ...] | None = None
    variants: tuple[str, ...] | None = None
    episodes: int = 0
    workers: int = 1
    backend: str = "local"
    address: str | None = None
    timeout: float | None = None
    """Seconds one task may run (a pretraining, or one batch of cells: one variant's shots, or one K of
    several seeds and variants for a batch-adaptable method; see :func:`fsbench.cells.pool_cells`) before its
    worker is killed and its cells are recorded as errors; None or 0: no limit. ``fsbench run --timeout``
    defaults to :data:`DEFAULT_TASK_TIMEOUT_S`."""
    device: str = "cpu"
    results: Path = Path("results/mini.sqlite")
    force: bool = False
    method_config: dict[str, dict[str, str]] = field(default_factory=dict)
    """Per-method overrides ``{method: {key: value}}`` (``--method-config [METHOD.]KEY=VALUE``)."""
    store_root: str | None = None
    command: str = ""
    pretrain_cache: Path | None = None
    """Directory of the pretrained-method cache (default ``<data home>/pretrained/<suite>``). The cache key
    names the method, its config hash and the data, not the method's code: the regression gate
    (:mod:`fsbench.gate`) passes a fresh directory so an edited ``pretrain`` is never masked by a cache."""
    batch: bool = True
    """Adapt cells together when the method implements :class:`fsbench.method.BatchAdaptable`, pooled
    across its seeds and folds of one env (``--no-batch-cells``: one cell at a time). The stored numbers
    are the same either way (bitwise on the CPU); only the wall time differs."""
    batch_bytes: int | None = None
    """Memory budget of one batched task (default :data:`fsbench.cells.DEFAULT_BATCH_BYTES`)."""


# ------------------------------------------------------------------------------------------ planning


@dataclass(frozen=True)
class PretrainJob:
    method: str
    config_hash: str
    env: str
    fold: str | None
    seed: int
    variants: tuple[str, ...]
    """Variant keys evaluated with this pretrained state."""
    train_variants: tuple[str, ...]
    """Training-fold variant keys the method may learn from (empty without ``uses_folds``)."""

    def cache_name(self, dataset_hash: str, device: str) -> str:
        return sha256_json([self.method, self.config_hash, dataset_hash, self.env, self.fold, self.seed, device],
                           compact=False)[:24]


def _select_variants(suite: Suite, env: str, wanted: Sequence[str] | None) -> set[str]:
    keys = {v.key for v in suite.variants_of(env)}
    if not wanted:
        return keys
    out = set()
    every = {v.key for v in suite.variants} | {v.id for v in suite.variants}
    training = {v.key for v in suite.training_variants} | {v.id for v in suite.training_variants}
    for w in wanted:
        if w in training and w not in every:
            raise FsbenchError(f"{w} is a training-only variant of suite {suite.name}: it is never evaluated (methods "
                               "that use folds train on it in the folds of the other categories)")
        if w not in every:
            raise UnknownNameError(f"variant of suite {suite.name}", w, [v.key for v in suite.variants],
                                   f"fsbench data status --suite {suite.name}")
        out |= {k for k in keys if k == w or k.split("/", 1)[1] == w}
    return out


def plan(suite: Suite, config: RunConfig, methods: dict[str, tuple[type | bool, str]]) -> list[PretrainJob]:
    """The pretraining jobs of the grid, each with the variants evaluated from it. ``methods`` maps a name
    to ``(its class, or just its uses_folds flag, config hash)``: the runner's driver passes the flag
    (:func:`describe_method` computes it in a worker), so it never imports plugin code itself."""
    envs = config.envs or suite.envs
    for env in envs:
        if env not in suite.envs:
            raise UnknownNameError(f"env of suite {suite.name}", env, suite.envs)
    jobs: list[PretrainJob] = []
    for name, (cls, config_hash) in methods.items():
        uses_folds = cls if isinstance(cls, bool) else bool(getattr(cls, "uses_folds", False))
        for env in envs:
            selected = _select_variants(suite, env, config.variants)
            for seed in range(config.seeds):
                if uses_folds:
                    for fold in folds(suite, env):
                        test = tuple(v.key for v in fold.test if v.key in selected)
                        if test:
                            jobs.append(PretrainJob(name, config_hash, env, fold.category, seed, test,
                                                    tuple(v.key for v in fold.train)))
                else:
                    test = tuple(v.key for v in suite.variants_of(env) if v.key in selected)
                    if test:
                        jobs.append(PretrainJob(name, config_hash, env, None, seed, test, ()))
    return jobs


def fold_of(suite: Suite, variant_key: str) -> str:
    """The fold a variant is evaluated in: its own category."""
    return suite.unit(variant_key).variant.category  # type: ignore[union-attr]


# ------------------------------------------------------------------------------------------ worker side


def pretrain_context(store: Store, job: PretrainJob, device: str, cache_dir: Path,
                     checkpoints: bool = False) -> Any:
    """The :class:`fsbench.method.PretrainContext` the runner hands ``method.pretrain`` for ``job``: the
    env's spaces, the base policy and the training-fold variants' trajectories (loaded lazily, on
    request). Public so a method's author can pretrain exactly as the runner does outside a run (e.g. a
    validation sweep on a training fold: ``benchmarks/bench_maml.py sweep``); build ``job`` with
    :func:`plan` or by hand from :func:`fsbench.tasks.folds`. ``checkpoints``: let the method keep a
    resumable checkpoint in ``cache_dir`` (:attr:`~fsbench.method.PretrainContext.checkpoint_dir`); only
    where ``cache_dir`` belongs to this job alone, as the runner's per-entry directory does.
    """
    import gymnasium as gym

    from fsbench.envs import base_gym_id
    from fsbench.method import PretrainContext, TrainingTask

    suite = store.suite
    base = suite.unit(f"{job.env}/base")
    train_units = [suite.unit(k) for k in job.train_variants]

    def training_tasks() -> list[TrainingTask]:
        with harness_code():  # the harness reads what the method is given, past the integrity policy
            return [TrainingTask(u.key, u.variant.category, store.load_trajectories(u)) for u in train_units]  # type: ignore[union-attr]

    def base_policy() -> Any:
        with harness_code():
            return store.load_policy(base)

    env = gym.make(base_gym_id(job.env))
    try:
        obs_space, act_space = env.observation_space, env.action_space
    finally:
        env.close()
    return PretrainContext(
        suite=suite.name, env=job.env, base_env_id=base_gym_id(job.env), fold=job.fold, seed=job.seed,
        device=device, cache_dir=cache_dir, observation_space=obs_space, action_space=act_space,  # type: ignore[arg-type]
        _base_policy=base_policy, _training_tasks=training_tasks, checkpoint_dir=cache_dir if checkpoints else None,
    )


def worker_torch_settings() -> None:
    """Configure torch as every runner task does: one intra-op thread (tasks run in parallel, and these
    small networks gain nothing from more), denormals flushed to zero (see the module docstring).
    Process-wide; third-party methods get the same settings."""
    import torch

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)


def pretrain_task(job: PretrainJob, suite_name: str, store_root: str | None, overrides: dict[str, str],
                  device: str, cache_path: str, method: Any = None) -> str:
    """Pretrain ``job``'s method and cache it as the entry ``cache_path`` (a worker task; see
    :mod:`fsbench.pretrain_cache`). Returns the path.

    ``method``: an instance to pretrain instead of building the registered ``job.method`` with
    ``overrides`` (the pytest plugin's method classes). Not in the registry, it cannot be rebuilt
    from a state dict, so its entry is a checksummed pickle."""
    from fsbench.registry import instantiate

    worker_torch_settings()
    store = Store(get_suite(suite_name, store_root), store_root)
    saved_overrides: dict[str, str] | None = overrides
    if method is None:
        with plugin_code():  # importing the plugin's module and constructing the method run its code
            method, _, _ = instantiate(job.method, overrides)
    else:
        saved_overrides = None
    cache_dir = Path(cache_path).with_suffix(".d")
    cache_dir.mkdir(parents=True, exist_ok=True)
    pretrain_method(method, job, store, device, cache_dir, checkpoints=True)
    pretrain_cache.save(Path(cache_path), method, name=job.method, config_hash=job.config_hash, device=device,
                        overrides=saved_overrides)
    from fsbench import checkpoint

    checkpoint.clear(cache_dir)  # the entry holds the finished state; a checkpoint is for interrupted runs only
    return cache_path


def pretrain_method(method: Any, job: PretrainJob, store: Store, device: str, cache_dir: Path,
                    checkpoints: bool = False) -> Any:
    """Pretrain a method *instance* for ``job`` exactly as the runner does (the context it gets, the
    data it may see); returns ``method``. :func:`pretrain_task` is this for a registered method name
    (with ``checkpoints``: its ``cache_dir`` is the job's own, so an interrupted pretraining resumes);
    the pytest plugin calls it for method classes that are not registered."""
    ctx = pretrain_context(store, job, device, cache_dir, checkpoints)
    with plugin_code():
        method.pretrain(ctx)
    return method


def _check_actions(a: Any, n: int, act_space: Any) -> np.ndarray:
    """``a`` as float32 if it is ``n`` finite actions inside ``act_space`` (the env's Box; every env here
    has [-1, 1]); raises otherwise, failing the cell: an out-of-range action would be clipped by the
    env, so its query loss would describe a policy that does not exist."""
    from fsbench.method import action_range_problem

    act_dim = int(act_space.shape[0])
    if not isinstance(a, np.ndarray):
        raise TypeError(f"predict returned {type(a).__name__}, expected a numpy array")
    if a.shape != (n, act_dim):
        raise ValueError(f"predict returned shape {a.shape}, expected {(n, act_dim)}")
    problem = action_range_problem(a, act_space)
    if problem is not None:
        raise ValueError(problem)
    return a.astype(np.float32, copy=False)


def _predict_all(method: Any, obs: np.ndarray, act_space: Any) -> np.ndarray:
    out = []
    for start in range(0, len(obs), PREDICT_CHUNK):
        chunk = obs[start:start + PREDICT_CHUNK].copy()
        with plugin_code():
            actions = method.predict(chunk)
        out.append(_check_actions(actions, len(chunk), act_space))
    return np.concatenate(out) if out else np.zeros((0, int(act_space.shape[0])), np.float32)


def reward_seed(suite: str, variant: str, seed: int) -> str:
    """The name the reward episodes' reset seeds derive from (identical for target and adapted policy)."""
    return f"{suite}/{variant}/reward/{seed}"


def trajectory_scores(sq_err: np.ndarray, q_act: np.ndarray, n_trajectories: int) -> dict[str, Any]:
    """Per-trajectory query losses and the zero-action predictor's losses of one cell's query.

    ``sq_err`` and ``q_act`` are the flat ``(N * T, act_dim)`` squared errors and target actions of
    ``N`` equal-length trajectories; each trajectory's loss is the MSE over its steps and action dims,
    so their mean is the cell's ``query_loss`` (up to rounding). The zero-action loss (the mean squared
    target action) is the floor the normalised query loss divides by (:mod:`fsbench.stats`).
    """
    zero = q_act.astype(np.float64) ** 2
    return {"trajectory_losses": sq_err.reshape(n_trajectories, -1).mean(axis=1).tolist(),
            "trajectory_zero_losses": zero.reshape(n_trajectories, -1).mean(axis=1).tolist(),
            "zero_action_loss": float(np.mean(zero))}


def random_policy_return(make: Any, act_space: Any, episodes: int, steps: int, seed: str) -> float:
    """Mean return of a uniform-random policy over the reward blocks named ``seed`` (D4RL's floor).

    The same blocks and reset seeds as the target's and the adapted policy's returns; the actions come
    from their own generator, seeded by name, so the floor is reproducible on any machine.
    """
    from fsbench.rollouts import rollout
    from fsbench.seeding import rng

    gen = rng(seed, "random-policy")
    low, high = act_space.low.astype(np.float64), act_space.high.astype(np.float64)

    def act(o: np.ndarray) -> np.ndarray:
        return gen.uniform(low, high, size=(len(o), len(low))).astype(np.float32)

    _, stats = rollout(make, act, episodes, steps, seed, record=False)
    return stats.mean_return

@dataclass
class _Variant:
    """One evaluated variant's data in a worker: its trajectories, env factory and spaces, the target's
    and the random policy's returns (when the cells measure rewards)."""

    key: str
    traj: Any
    make: Any
    obs_space: Any
    act_space: Any
    target_reward: float | None = None
    random_reward: float | None = None


@dataclass
class _Cell:
    """One cell being evaluated: its key, its variant and its task's support and query."""

    key: CellKey
    variant: _Variant
    support: Any
    q_obs: np.ndarray
    q_act: np.ndarray
    n_query: int


def _load_variant(store: Store, unit: Unit, job: PretrainJob, episodes: int) -> _Variant:
    from fsbench.envs import make_env
    from fsbench.rollouts import rollout

    suite = store.suite
    make = functools.partial(make_env, unit.env, unit.variant, getattr(unit, "models", "v5"))  # v3 bases, imported XMLs
    probe = make()
    try:
        obs_space, act_space = probe.observation_space, probe.action_space
    finally:
        probe.close()
    v = _Variant(unit.key, store.load_trajectories(unit), make, obs_space, act_space)
    if episodes > 0:
        seed = reward_seed(suite.name, unit.key, job.seed)
        from fsbench.policy import reproducible_actor

        target = reproducible_actor(store.load_policy(unit))  # as the data were generated: the same bits on every CPU
        _, stats = rollout(make, target, episodes, suite.evaluation.steps, seed, record=False)
        v.target_reward = stats.mean_return
        v.random_reward = random_policy_return(make, act_space, episodes, suite.evaluation.steps, seed)
    return v


def _cell(suite: Suite, key: CellKey, v: _Variant) -> _Cell:
    from fsbench.method import Support

    task = TaskKey(suite.name, v.key, key.shots, key.seed)
    # Every task is adapt + predict, 0-shot included: its support is empty, and its seed lets a
    # method draw per-task randomness (Scratch's fresh network per task, paper App. "Scratch").
    support = Support(v.traj[support_indices(task, len(v.traj))], v.obs_space, v.act_space, task_seed(task))
    query = v.traj[query_indices(task, len(v.traj))]
    q_obs, q_act = query.flat()
    return _Cell(key, v, support, q_obs, q_act, len(query))


def _scored(cell: _Cell, method: Any, pred: np.ndarray, adapt_time: float, episodes: int, steps: int,
            suite: str, run_id: str, config_hash: str, started: float) -> CellResult:
    """The ok result of ``cell`` from its checked predictions (and, with ``episodes``, ``method``'s return)."""
    from fsbench.rollouts import rollout

    v = cell.variant
    sq_err = (pred.astype(np.float64) - cell.q_act) ** 2
    scores = trajectory_scores(sq_err, cell.q_act, cell.n_query)
    reward = normalized = None
    if episodes > 0:
        def act(o: np.ndarray) -> np.ndarray:
            with plugin_code():
                actions = method.predict(o.copy())
            return _check_actions(actions, len(o), v.act_space)

        _, stats = rollout(v.make, act, episodes, steps, reward_seed(suite, v.key, cell.key.seed), record=False)
        reward = stats.mean_return
        normalized = reward / v.target_reward if v.target_reward else None
    return CellResult(
        key=cell.key, status="ok", run_id=run_id, config_hash=config_hash, query_loss=float(np.mean(sq_err)),
        adapt_time_s=adapt_time, reward=reward, target_reward=v.target_reward, normalized_reward=normalized,
        random_reward=v.random_reward, started_at=utc_iso(started), finished_at=utc_iso(time.time()), **scores)


def _evaluate_one(pretrained: Any, cell: _Cell, episodes: int, steps: int, suite: str, run_id: str,
                  config_hash: str) -> CellResult:
    """The one-task path, and the reference: a fresh deep copy adapted on the support, then predicting."""
    started = time.time()
    try:
        with plugin_code():  # deepcopy may run the method's __deepcopy__ / __reduce_ex__
            method = copy.deepcopy(pretrained)
        t0 = time.perf_counter()
        with plugin_code():
            method.adapt(cell.support)
        adapt_time = time.perf_counter() - t0
        pred = _predict_all(method, cell.q_obs, cell.variant.act_space)
        return _scored(cell, method, pred, adapt_time, episodes, steps, suite, run_id, config_hash, started)
    except Exception as exc:  # noqa: BLE001 - a failing plugin fails its cell, not the run
        return error_cell(cell.key, error_text(exc), run_id, config_hash, started)


def _evaluate_batch(todo: list[tuple[Any, str, _Cell]], episodes: int, steps: int, suite: str,
                    run_id: str) -> dict[CellKey, CellResult]:
    """The batched path over ``(pretrained state, config hash, cell)`` entries (one method; one or several
    of its pretrained states): one deep copy per cell, adapted together
    (:func:`fsbench.batched.adapt_many`) and predicting together. Returns the cells that came out right; a
    batch that raises returns none, and a cell whose predictions fail the checks is left out, so the
    caller redoes them one at a time and their errors are the one-task path's, attributed to their own
    cells. ``adapt_time_s`` is each cell's share of the batch's adaptation time."""
    from fsbench.batched import adapt_many, predict_many

    started = time.time()
    cells = [cell for _, _, cell in todo]
    try:
        with plugin_code():
            methods = [copy.deepcopy(pretrained) for pretrained, _, _ in todo]
        t0 = time.perf_counter()
        with plugin_code():
            adapt_many(methods, [c.support for c in cells])
        adapt_time = (time.perf_counter() - t0) / len(cells)
        with plugin_code():
            preds = predict_many(methods, [c.q_obs.copy() for c in cells])
        if len(preds) != len(cells):
            return {}
    except Exception:  # noqa: BLE001 - redone one cell at a time, which attributes the error
        return {}
    out = {}
    for (_, config_hash, cell), method, pred in zip(todo, methods, preds, strict=True):
        try:
            checked = _check_actions(pred, len(cell.q_obs), cell.variant.act_space)
            out[cell.key] = _scored(cell, method, checked, adapt_time, episodes, steps, suite, run_id, config_hash,
                                    started)
        except Exception:  # noqa: BLE001, S112 - redone alone
            continue
    return out


def evaluate_cells(job: PretrainJob, cells: Sequence[CellKey], cache_path: str, suite_name: str,
                   store_root: str | None = None, episodes: int = 0, run_id: str = "", batch: bool = True) -> list[CellResult]:
    """Adapt, predict and score ``cells`` (all of ``job``'s pretrained state) from the cache entry
    ``cache_path``: the one place a cell is evaluated (a worker task of :func:`run`; the pytest plugin
    calls it too). Returns one :class:`~fsbench.results.CellResult` per cell, in order, carrying
    ``run_id`` and ``job.config_hash``.

    Each cell's method is a fresh deep copy of the pretrained state, adapted on the cell's support
    (empty at 0 shots) and predicting its query; the harness computes the query loss and, when
    ``episodes > 0``, the adapted policy's return next to the target's and a random policy's. With
    ``batch`` and a method implementing :class:`fsbench.method.BatchAdaptable`, the cells are adapted
    and predicted together (:mod:`fsbench.batched`; on the CPU bitwise the one-task numbers); a batch
    that raises, or a cell whose actions fail the checks, is redone one cell at a time on fresh copies.
    A cell whose method raises or returns bad actions is an error cell; the run goes on.
    """
    return evaluate_pooled([(job, tuple(cells), cache_path)], suite_name, store_root, episodes, run_id, batch)


def evaluate_pooled(parts: Sequence[tuple[PretrainJob, Sequence[CellKey], str]], suite_name: str,
                    store_root: str | None = None, episodes: int = 0, run_id: str = "",
                    batch: bool = True) -> list[CellResult]:
    """:func:`evaluate_cells` for the cells of several pretrained states of one method at once: ``parts``
    are ``(job, its cells, its cache entry)``; the cells of all parts are adapted and predicted as one
    batch (for a batch-adaptable method), each on a copy of its own job's pretrained state, and
    returned in order, each with its job's config hash. The runner's worker task when it pools a
    method's seeds and folds (:func:`fsbench.cells.pool_cells`); one part is :func:`evaluate_cells`."""
    from fsbench.batched import batch_adaptable

    worker_torch_settings()
    suite = get_suite(suite_name, store_root)
    store = Store(suite, store_root)
    todo: list[tuple[Any, str, _Cell]] = []
    variants: dict[tuple[str, int | None], _Variant] = {}  # a variant's data once per task; its reward blocks per seed
    for job, cells, cache_path in parts:
        pretrained = pretrain_cache.load(Path(cache_path), name=job.method, config_hash=job.config_hash)
        for key in cells:
            vkey = (f"{key.env}/{key.variant}", job.seed if episodes > 0 else None)
            if vkey not in variants:
                variants[vkey] = _load_variant(store, suite.unit(vkey[0]), job, episodes)
            todo.append((pretrained, job.config_hash, _cell(suite, key, variants[vkey])))
    args = (episodes, suite.evaluation.steps, suite.name, run_id)
    done: dict[CellKey, CellResult] = {}
    with plugin_code():
        batchable = bool(todo) and batch_adaptable(type(todo[0][0]))  # one method: adapt_many refuses mixed classes
    if batch and len(todo) > 1 and batchable:
        done = _evaluate_batch(todo, *args)
    return [done[c.key] if c.key in done else _evaluate_one(pretrained, c, *args, config_hash)
            for pretrained, config_hash, c in todo]


# ------------------------------------------------------------------------------------------ driver


def ensure_data(store: Store, units: list[Unit], workers: int, progress: bool, episodes: int = 0) -> None:
    """Make sure every variant's trajectories exist, regenerating missing rollouts of shipped policies
    (deterministically, cached in the data home). A variant with neither trajectories nor a policy is
    an error (training SAC is ``fsbench data build``'s job, not the runner's), and so is a missing
    target policy when ``episodes > 0`` (the target's reward blocks need it).

    Base units are not required: only a method that calls ``ctx.base_policy()`` (Fine-Tuning, Head
    Fine-Tuning, ``init=base``) reads the base policy, and without one its pretraining fails with the
    data error naming the file, which fails that method's cells and no other's. An imported official
    release ships no base policy, so Scratch, Meta-Learning and Multi-Task run on it as they are."""
    from fsbench.builder import build

    variants = [u for u in units if not u.is_base]
    missing = [u for u in variants if not store.has(u, POLICY) and (episodes > 0 or not store.has(u, TRAJECTORIES))]
    if missing:
        keys = ", ".join(u.key for u in missing)
        name = store.suite.name
        why = "the target reward blocks (--episodes) need it" if episodes > 0 else "nor trajectories"
        raise DataError(f"suite {name} has no policy for {keys} ({why}; {len(missing)} of the {len(variants)} variants "
                        f"this run needs; `fsbench data status --suite {name}` shows what is built, and --envs/--variants "
                        "restrict a run to it)", None,
                        f"fsbench data build --suite {name}" + (f" --only {missing[0].key}" if len(missing) == 1 else ""))
    units = [u for u in units if not u.is_base]  # base units: only the policy is used
    todo = [u for u in units if not store.has(u, TRAJECTORIES)]
    if todo:
        if progress:
            print(f"generating the rollouts of {len(todo)} variants from their policies (once; cached in {store.root})",
                  file=sys.stderr)
        report = build(store.suite, units=todo, root=store.root, workers=workers, progress=progress)
        if report.failed:
            key, err = next(iter(report.failed.items()))
            raise DataError(f"could not generate the rollouts of {key}: {err}", store.root,
                            f"fsbench data build --suite {store.suite.name} --only {key}")
    for u in units:
        store.verified_path(u, TRAJECTORIES)


class RunInterrupted(Interrupted):
    """A run stopped by SIGINT, SIGTERM or SIGHUP: its workers are stopped, every cell that finished
    before is in the results store (``kept_ok`` + ``kept_error`` of this run, ``skipped`` from earlier
    ones, out of ``cells`` left to do), and rerunning ``command`` completes the rest."""

    def __init__(self, stopped: Interrupted, state: _RunState):
        super().__init__(stopped.signal, stopped.running, stopped.queued)
        self.kept_ok, self.kept_error = state.kept()
        self.cells, self.skipped = state.cells, state.skipped
        self.results, self.command = state.config.results, state.config.command


class _RunState:
    """What a run has done so far (for :class:`RunInterrupted`) and the workers it runs tasks on: one
    pool (or Ray session) for pretraining and evaluation, opened on first use, closed by :func:`run`."""

    def __init__(self, config: RunConfig):
        self.config = config
        self.counts = {"ok": 0, "error": 0}
        self.cells = self.skipped = 0
        self.run_ids: list[str] = []
        self._stack = contextlib.ExitStack()
        self._map: Any = None

    def kept(self) -> tuple[int, int]:
        """(ok, error) cells this run recorded, counted in the results store by its run ids.

        Not from :attr:`counts`: a signal can land between a cell's committed write and its count (a
        stopped run once said "Kept 11" of the 12 cells it had stored), and the store is what a rerun
        reads. :attr:`counts` only if the store cannot be read."""
        if not self.run_ids:
            return self.counts["ok"], self.counts["error"]
        try:
            with ResultsStore(self.config.results, create=False) as store:
                cells = [c for rid in self.run_ids for c in store.cells(run_id=rid)]
        except Exception:  # noqa: BLE001 - the message falls back to the driver's own tally
            return self.counts["ok"], self.counts["error"]
        ok = sum(c.status == "ok" for c in cells)
        return ok, len(cells) - ok

    def map(self, fn: Any, tasks: list[tuple[Any, ...]], poll: Any = None, on_done: Any = None) -> tuple[list[Any], dict[int, str]]:
        if self._map is None:
            from fsbench.backends import executor

            self._map = self._stack.enter_context(executor(self.config.backend, self.config.workers, self.config.address,
                                                           self.config.timeout))
        return self._map(fn, tasks, poll, on_done)  # type: ignore[no-any-return]

    def close(self) -> None:
        self._stack.close()


@dataclass(frozen=True)
class MethodDescription:
    """What the driver needs of a method, computed in a worker by :func:`describe_method`."""

    name: str
    config: dict[str, Any]
    """The resolved config (defaults plus overrides), as :func:`fsbench.method.config_dict` writes it."""
    config_hash: str
    uses_folds: bool
    error: str | None = None
    """The one-line error (unknown config key, value out of range, plugin that fails to import), if any."""
    batchable: bool = False
    """Whether the class implements :class:`fsbench.method.BatchAdaptable` (its cells may share a task)."""


def describe_method(name: str, overrides: dict[str, str], policy: Policy | None) -> MethodDescription:
    """Build method ``name`` with ``overrides`` in a worker and describe it (a worker task).

    The driver of :func:`run` needs a method's config, config hash and ``uses_folds`` before it plans;
    getting them means importing the plugin's module and calling its constructor, i.e. running plugin
    code, so that happens here, under the integrity ``policy``, and the driver only reads entry-point
    metadata. Bad input comes back as ``error`` so the driver raises it as the same one-line error.
    """
    from fsbench.batched import batch_adaptable
    from fsbench.method import config_dict
    from fsbench.registry import instantiate

    worker_torch_settings()
    try:
        with enforcing(policy), plugin_code():
            inst, cfg, chash = instantiate(name, overrides)
            uses_folds, batchable = bool(getattr(type(inst), "uses_folds", False)), batch_adaptable(type(inst))
    except FsbenchError as exc:
        return MethodDescription(name, {}, "", False, str(exc))
    return MethodDescription(name, config_dict(cfg), chash, uses_folds, batchable=batchable)


def in_worker(fn: Any, policy: Policy | None, *args: Any) -> Any:
    """Run the task ``fn(*args)`` (:func:`pretrain_task`, whose first argument is the job, or
    :func:`evaluate_pooled`, whose first is ``(job, cells, cache entry)`` parts) as the runner's workers
    do: :func:`worker_torch_settings`, and the integrity ``policy`` (:mod:`fsbench.sandbox`) applied to
    the method's code, including its module's import."""
    from fsbench.registry import load_method

    worker_torch_settings()
    job = args[0] if isinstance(args[0], PretrainJob) else args[0][0][0]
    with enforcing(policy):
        with plugin_code():
            load_method(job.method)
        return fn(*args)


def integrity_policy(store: Store, results: Path, cache_root: Path, *cache_dirs: Path) -> Policy:
    """What a method may not open while its code runs: the data home's suites and pretraining caches, this
    suite's store roots (every variant's files, its query trajectories included), the pretraining cache
    (other jobs' pretrained states) and the results store; its own ``cache_dirs`` excepted (one per job
    of the task: a pooled task, :func:`evaluate_pooled`, holds one method's seeds and folds). What it is
    given, the harness reads for it. (The rest of the data home, e.g. the generated variant XMLs that
    ``gym.make`` of an fsbench env reads, stays open.)"""
    home = data_home()
    return policy_for(deny=[home / "suites", home / "pretrained", *store.read_roots, cache_root], deny_files=[results],
                      allow=list(cache_dirs))

def run(config: RunConfig, progress: bool = True) -> dict[str, Any]:
    """Run the grid of ``config``; returns a summary (cells done/skipped/failed, wall time, run ids, the
    :class:`~fsbench.cells.DatasetIdentity` as ``dataset``).

    Three steps under one results store: :func:`plan_run` (methods described in a worker, the data
    checked and the cells left to do), pretraining (cached), evaluation (cells batched into worker
    tasks, each task's cells stored as it ends).

    Raises :class:`RunInterrupted` when stopped (Ctrl-C; SIGTERM under
    :func:`fsbench.backends.stop_on_signals`), after stopping the workers; finished cells are kept.
    """
    state = _RunState(config)
    try:
        return _run(config, progress, state)
    except Interrupted as exc:
        raise RunInterrupted(exc, state) from exc
    except KeyboardInterrupt as exc:
        raise RunInterrupted(Interrupted("SIGINT"), state) from exc
    finally:
        state.close()


@dataclass(frozen=True)
class RunPlan:
    """What a run will do, before any result is read: its methods, pretraining jobs and data."""

    suite: Suite
    store: Store
    methods: dict[str, MethodDescription]
    plugins: dict[str, str]
    """Per method, ``"<distribution> <version>"`` of the plugin providing it."""
    jobs: list[PretrainJob]
    units: list[Unit]
    dataset: DatasetIdentity
    job_data: dict[PretrainJob, str]
    """Per job, :meth:`fsbench.store.Store.dataset_hash` of the units it reads (:func:`fsbench.cells.units_of`
    of the job alone): its pretraining cache key and the :attr:`CellResult.data_hash` of its cells. Per job,
    not per run, so a grid run in pieces (``--envs``, ``--method``) names and resumes the same way as
    one run of everything."""

    def cells(self, config: RunConfig) -> list[tuple[PretrainJob, CellKey]]:
        """Every cell of the grid with the job whose pretrained state it adapts, in plan order."""
        return [(job, CellKey(job.method, self.suite.name, job.env, fold_of(self.suite, vkey), vkey.split("/", 1)[1], k,
                              job.seed))
                for job in self.jobs for vkey in job.variants for k in config.shots]


def plan_run(config: RunConfig, state: _RunState | None = None, progress: bool = False) -> RunPlan:
    """Step 1 of :func:`run`: check the config, describe its methods in a worker (plugin code never runs in
    the driver: entry points are read from metadata, so an unknown name fails here), plan the pretraining
    jobs and make sure their data exists (regenerating missing rollouts)."""
    from fsbench.registry import MethodConfigError, get_method

    suite = get_suite(config.suite, config.store_root)
    store = Store(suite, config.store_root)
    bad_shots = [k for k in config.shots if k < 0 or k >= suite.rollouts.trajectories]
    if bad_shots:
        raise FsbenchError(f"shots {bad_shots} impossible: suite {suite.name} has {suite.rollouts.trajectories} "
                           "trajectories per variant and at least one must remain for the query")
    if not config.methods:
        raise FsbenchError(no_methods_message())
    entries = {name: get_method(name) for name in config.methods}
    own = state if state is not None else _RunState(config)
    try:
        home = data_home()
        describe_policy = policy_for(deny=[home / "suites", home / "pretrained", *store.read_roots],
                                     deny_files=[config.results])
        described, failed = own.map(describe_method, [(name, dict(config.method_config.get(name) or {}), describe_policy)
                                                      for name in config.methods])
    finally:
        if state is None:
            own.close()
    if failed:
        i, error = next(iter(failed.items()))
        raise FsbenchError(f"method {config.methods[i]!r} could not be built in a worker: {error}")
    for d in described:
        if d.error is not None:
            raise MethodConfigError(d.error)
    methods = {d.name: d for d in described}
    jobs = plan(suite, config, {d.name: (d.uses_folds, d.config_hash) for d in described})
    units = units_of(suite, jobs)
    ensure_data(store, units, config.workers, progress, config.episodes)
    # The data this run reads (not the whole suite): a suite that grows, or a run restricted with
    # --envs/--variants, keeps the hash (and the pretraining cache) of the units it actually uses.
    return RunPlan(suite, store, methods, {n: f"{e.distribution} {e.version}" for n, e in entries.items()}, jobs, units,
                   dataset_identity(store, units), _job_data(store, jobs))


def _job_data(store: Store, jobs: list[PretrainJob]) -> dict[PretrainJob, str]:
    """:attr:`RunPlan.job_data`: each job's data hash, computed once per distinct set of units (the jobs
    of one env and fold share it across methods and seeds), so each manifest is read a few times, not
    once per job."""
    by_units: dict[tuple[str, ...], str] = {}
    out = {}
    for job in jobs:
        units = units_of(store.suite, [job])
        key = tuple(u.key for u in units)
        if key not in by_units:
            by_units[key] = store.dataset_hash(units)
        out[job] = by_units[key]
    return out


def run_record(name: str, config: dict[str, Any], config_hash: str, suite: str, manifest_hash: str, plugin: str,
               device: str, command: str) -> RunRecord:
    """The provenance record of one method's run (the runner's and the pytest plugin's)."""
    return RunRecord(run_id="", fsbench_version=__version__, git_commit=git_commit(), method=name, method_config=config,
                     config_hash=config_hash, suite=suite, manifest_hash=manifest_hash,
                     package_versions=run_versions(name, plugin), device=device, command=command)


def _run(config: RunConfig, progress: bool, state: _RunState) -> dict[str, Any]:
    t_start = time.time()
    p = plan_run(config, state, progress)
    with ResultsStore(config.results) as results:
        run_ids = {name: results.start_run(run_record(name, d.config, d.config_hash, p.suite.name,
                                                      p.dataset.manifest_hash, p.plugins[name], config.device,
                                                      config.command or " ".join(sys.argv)))
                   for name, d in p.methods.items()}
        state.run_ids = list(run_ids.values())
        # A cell counts as done when it finished ok on the data its job reads now (cells from before
        # schema 3 have no data hash and count as done, as before), and, if this run measures rewards, has one.
        done = ({name: results.done_data(name, d.config_hash, with_reward=config.episodes > 0) for name, d in p.methods.items()}
                if not config.force else {name: {} for name in p.methods})
        todo: dict[PretrainJob, list[CellKey]] = {}
        skipped = 0
        for job, key in p.cells(config):
            if key in done[job.method] and done[job.method][key] in (None, p.job_data[job]):
                skipped += 1
            else:
                todo.setdefault(job, []).append(key)
        state.cells, state.skipped = sum(len(v) for v in todo.values()), skipped

        def store(cells: list[CellResult], job: PretrainJob) -> None:
            for cell in cells:
                results.record(replace(cell, data_hash=p.job_data[job]))
                state.counts[cell.status] += 1

        cache_of, pretrain_errors = _pretrain(config, p, state, list(todo), progress)
        for job, error in pretrain_errors.items():
            store([error_cell(k, "pretrain failed: " + error, run_ids[job.method], job.config_hash) for k in todo.pop(job)], job)
        _evaluate(config, p, state, todo, cache_of, run_ids, store, progress)
        for rid in run_ids.values():
            results.finish_run(rid)
    return {"cells": state.cells, "ok": state.counts["ok"], "error": state.counts["error"], "skipped": skipped,
            "wall_time_s": time.time() - t_start, "run_ids": run_ids, "results": str(config.results),
            "dataset_hash": p.dataset.manifest_hash, "dataset": p.dataset}


def _execute(config: RunConfig, p: RunPlan, state: _RunState, cache_root: Path, cache_of: dict[PretrainJob, str],
             fn: Any, tasks: list[tuple[Any, ...]], poll: Any = None, on_done: Any = None,
             jobs_of: Any = None) -> tuple[list[Any], dict[int, str]]:
    """Every task runs in a worker (never here), under the integrity policy of its jobs (``jobs_of(task)``,
    default ``[task[0]]``): each job's own cache directory open, the rest of the cache closed."""
    jobs_of = jobs_of or (lambda task: [task[0]])
    task_jobs = [tuple(jobs_of(t)) for t in tasks]
    policies = {jobs: integrity_policy(p.store, config.results, cache_root,
                                       *[Path(cache_of[job]).with_suffix(".d") for job in jobs])
                for jobs in set(task_jobs)}
    return state.map(in_worker, [(fn, policies[jobs], *t) for jobs, t in zip(task_jobs, tasks, strict=True)],
                     poll, on_done)


def _cache_root(config: RunConfig, suite: Suite) -> Path:
    return Path(config.pretrain_cache) if config.pretrain_cache is not None else data_home() / "pretrained" / suite.name


def _pretrain(config: RunConfig, p: RunPlan, state: _RunState, jobs: list[PretrainJob],
              progress: bool) -> tuple[dict[PretrainJob, str], dict[PretrainJob, str]]:
    """Step 2 of :func:`run`: the cache entry of every job with cells left, pretraining the missing ones
    (a damaged or incomplete entry is reported, removed and pretrained again). Returns the entries and
    the error of each job whose pretraining failed."""
    cache_root = _cache_root(config, p.suite)
    pending = sorted(jobs, key=lambda j: (j.method, j.env, str(j.fold), j.seed))
    cache_of = {j: str(cache_root / j.method / f"{j.cache_name(p.job_data[j], config.device)}.pkl")
                for j in pending}
    to_pretrain = [j for j in pending if not pretrain_cache.usable(Path(cache_of[j]), name=j.method, config_hash=j.config_hash)]
    if not to_pretrain:
        return cache_of, {}
    from fsbench.method import PROGRESS_FILE

    bar = _bar(progress, len(to_pretrain), "pretraining")
    dirs = [Path(cache_of[j]).with_suffix(".d") for j in to_pretrain]
    for d in dirs:  # a report left by an earlier, interrupted run is not this run's progress
        (d / PROGRESS_FILE).unlink(missing_ok=True)

    def poll(finished: set[int]) -> None:
        _update(bar, len(finished))
        bar.set_postfix_str(pretrain_progress(to_pretrain, dirs, finished), refresh=False)

    _, failed = _execute(config, p, state, cache_root, cache_of, pretrain_task,
                         [(j, p.suite.name, config.store_root, config.method_config.get(j.method, {}), config.device,
                           cache_of[j]) for j in to_pretrain],
                         poll if bar else None)
    if bar:
        bar.close()
    return cache_of, {to_pretrain[i]: e for i, e in failed.items()}


def pretrain_progress(jobs: Sequence[PretrainJob], dirs: Sequence[Path], finished: set[int], limit: int = 2) -> str:
    """The latest :meth:`fsbench.method.PretrainContext.report_progress` of up to ``limit`` unfinished
    pretrainings (``jobs[i]`` writing into ``dirs[i]``), e.g. ``Hopper/friction s0 3200/8000 val 0.0243``:
    what ``fsbench run`` shows beside its pretraining bar. Jobs that reported nothing (not started, or a
    method that does not report; a Ray worker on another machine) are left out."""
    from fsbench.method import read_progress

    parts = []
    for i, (job, d) in enumerate(zip(jobs, dirs, strict=True)):
        if i in finished or len(parts) >= limit:
            continue
        report = read_progress(d)
        if report is None:
            continue
        done, total, note = report
        where = f"{job.env}/{job.fold}" if job.fold else job.env
        parts.append(" ".join(x for x in (f"{where} s{job.seed}", f"{done}/{total}" if total else str(done), note) if x))
    return "; ".join(parts)


def _evaluate(config: RunConfig, p: RunPlan, state: _RunState, todo: dict[PretrainJob, list[CellKey]],
              cache_of: dict[PretrainJob, str], run_ids: dict[str, str], store: Any, progress: bool) -> None:
    """Step 3 of :func:`run`: the cells left, batched into worker tasks (:func:`fsbench.cells.batch_cells`),
    each task's cells stored as soon as it ends (so a killed run keeps every finished task)."""
    total = sum(len(v) for v in todo.values())
    # Enough tasks to keep every worker busy, each within the memory budget.
    max_cells = max(1, min(MAX_BATCH_CELLS, math.ceil(total / max(1, config.workers))))
    dims = _env_dims({job.env for job in todo})
    budget = config.batch_bytes or DEFAULT_BATCH_BYTES
    pieces: list[tuple[tuple[PretrainJob, tuple[CellKey, ...]], ...]] = []
    pools: dict[tuple[str, str, str], list[tuple[PretrainJob, list[CellKey]]]] = {}
    for job, keys in todo.items():
        if config.batch and p.methods[job.method].batchable:  # pooled below, across seeds and folds
            pools.setdefault((job.method, job.env, job.config_hash), []).append((job, keys))
            continue
        for batch in batch_cells(keys, batchable=False, cell_bytes={}):
            pieces.append(((job, batch),))
    for (_, env, _), jobs in pools.items():
        obs_dim, act_dim = dims[env]
        cell_bytes = {k: adapt_batch_bytes(obs_dim, act_dim, k * p.suite.rollouts.steps, 1) for k in config.shots}
        pieces += pool_cells(jobs, by_shots=config.episodes == 0, cell_bytes=cell_bytes, budget_bytes=budget,
                             max_cells=max_cells)
    costs = [task_cost(k for _, keys in task for k in keys) for task in pieces]
    order = sorted(range(len(pieces)), key=lambda i: -costs[i])  # largest first: workers end together
    pieces, costs = [pieces[i] for i in order], [costs[i] for i in order]
    tasks = [(tuple((job, keys, cache_of[job]) for job, keys in task), p.suite.name, config.store_root, config.episodes,
              run_ids[task[0][0].method], config.batch) for task in pieces]
    bar = _CellsBar(progress, costs, total)

    def on_done(i: int, cells: list[CellResult] | None, error: str | None) -> None:
        parts = tasks[i][0]
        if cells is None:  # the task itself died (its worker crashed or timed out, an unpicklable pretrained state)
            cells = [error_cell(k, _task_failure(error), run_ids[job.method], job.config_hash)
                     for job, keys, _ in parts for k in keys]
        at = 0
        for job, keys, _ in parts:  # each job's cells carry its data hash
            store(cells[at:at + len(keys)], job)
            at += len(keys)
        bar.task_done(i, len(cells))

    _execute(config, p, state, _cache_root(config, p.suite), cache_of, evaluate_pooled, tasks, on_done=on_done,
             jobs_of=lambda task: [job for job, _, _ in task[0]])
    bar.close()


class _CellsBar:
    """The evaluation progress bar, advanced by each finished task's cost, not by its cell count.

    The runner pools a K's cells into one task and runs the largest first (:func:`fsbench.cells.task_cost`:
    ~K + 1 support trajectories' worth per cell), so cells finish in uneven chunks: on the main job the first
    12 of 132 cells (one K = 50 task) are ~20 % of the work, and a bar counting cells started by showing
    several times the real time left. This one fills by cost, so its time left is the work left; the cells
    stored so far are shown beside it.
    """

    def __init__(self, enabled: bool, costs: list[int], cells: int) -> None:
        self.costs, self.cells, self.done = costs, cells, 0
        self.tqdm = None
        if enabled and cells:
            from tqdm import tqdm

            self.tqdm = tqdm(total=sum(costs), desc=f"cells 0/{cells}",
                             bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]")

    def task_done(self, i: int, cells: int) -> None:
        self.done += cells
        if self.tqdm is not None:
            self.tqdm.set_description_str(f"cells {self.done}/{self.cells}", refresh=False)
            self.tqdm.update(self.costs[i])

    def close(self) -> None:
        if self.tqdm is not None:
            self.tqdm.close()


def _env_dims(envs: set[str]) -> dict[str, tuple[int, int]]:
    """``{env: (obs_dim, act_dim)}`` from the base envs' spaces (harness code: no method runs here)."""
    import gymnasium as gym

    from fsbench.envs import base_gym_id

    out = {}
    for env in envs:
        e = gym.make(base_gym_id(env))
        try:
            out[env] = (int(e.observation_space.shape[0]), int(e.action_space.shape[0]))
        finally:
            e.close()
    return out


def no_methods_message(given: str | None = None) -> str:
    """The error for an empty method list (``--method ""``): a run of nothing would store nothing."""
    from fsbench.registry import LIST_COMMAND, available_methods

    names = ", ".join(available_methods()) or "none installed"
    got = f" (got {given!r})" if given is not None else ""
    return f"no method to run{got}: give --method NAME[,NAME...]; available methods: {names} (`{LIST_COMMAND}`)"


def _task_failure(error: str | None) -> str:
    """The cell error of a task that ended without cells (its worker died, timed out, or it raised)."""
    error = error or "the task ended without a result"
    if error.startswith("timed out"):
        error += "; `fsbench run --timeout SECONDS` gives tasks longer (0: no limit)"
    return error


def _bar(enabled: bool, total: int, desc: str) -> Any:
    if not enabled or total == 0:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="job")  # the pretraining bar; cells have their own (_CellsBar)


def _update(bar: Any, n: int) -> None:
    if bar is not None:
        bar.n = n
        bar.refresh()


__all__ = [
    "DEFAULT_TASK_TIMEOUT_S",
    "PretrainJob",
    "RunConfig",
    "RunInterrupted",
    "RunPlan",
    "ensure_data",
    "evaluate_cells",
    "evaluate_pooled",
    "in_worker",
    "integrity_policy",
    "plan",
    "plan_run",
    "pretrain_context",
    "pretrain_method",
    "pretrain_progress",
    "pretrain_task",
    "run",
    "run_record",
]
