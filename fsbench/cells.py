"""Cells from planning to storage: the data a run reads, error cells, and how cells are batched into tasks.

The unit of work and of storage is the cell (:class:`fsbench.results.CellKey`: method, suite, env,
fold, variant, shots, seed). The runner plans cells, groups them into worker tasks (:func:`batch_cells`;
:func:`pool_cells` across the pretrained states of one batch-adaptable method),
evaluates them (:func:`fsbench.runner.evaluate_cells`, the one place a cell is evaluated) and
stores each :class:`fsbench.results.CellResult` as its task ends; the pytest plugin and the gate go
through the same functions. A cell that cannot be evaluated (its pretraining failed, its worker
died) is stored as :func:`error_cell`, spelled once.

:func:`dataset_identity` is the one description of the data a run read, used by the runner (the
manifest hash of every run record) and the gate (its dataset check): the units come from the plan
(:func:`units_of`), never from a second planner.
"""

from __future__ import annotations

import hashlib
import time
import traceback
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from fsbench.provenance import utc_iso
from fsbench.results import CellKey, CellResult

if TYPE_CHECKING:
    from fsbench.store import Store
    from fsbench.suite import Suite, Unit

CONTENT_FILES: tuple[str, ...] = ("policy.safetensors", "trajectories.npz", "variant.xml")
"""The files of a unit the content hash covers: what methods and the evaluation read."""

DEFAULT_BATCH_BYTES = 1 << 30
"""Memory budget of one batched evaluation task (:func:`adapt_batch_bytes` of its cells):
1 GiB, so two CPU workers stay far below a small machine's memory; ``--batch-memory`` changes it."""

MAX_BATCH_CELLS = 64
"""Most cells in one task: beyond that stacking gains little, and a killed run loses at most one task."""


# ------------------------------------------------------------------------------------------ the data


@dataclass(frozen=True)
class DatasetIdentity:
    """What data a run used (see "The dataset check" in :mod:`fsbench.gate`)."""

    suite: str
    manifest_hash: str
    """:meth:`fsbench.store.Store.dataset_hash` of the units the run reads (what every run record stores)."""
    content_hash: str
    """SHA-256 over the suite name and :data:`CONTENT_FILES`' recorded sha256 of the same units."""
    files: dict[str, dict[str, str]]
    """``{unit key: {file name: sha256 or "missing"}}`` behind ``content_hash``."""


def content_hash(suite: str, files: Mapping[str, Mapping[str, str]]) -> str:
    """The content hash of ``files`` (``{unit key: {file name: sha256}}``), independent of their order."""
    h = hashlib.sha256(f"fsbench-gate-content/{suite}".encode())
    for unit in sorted(files):
        for name in sorted(files[unit]):
            h.update(f"\n{unit}/{name}:{files[unit][name]}".encode())
    return h.hexdigest()


def dataset_identity(store: Store, units: Sequence[Unit]) -> DatasetIdentity:
    """The identity of ``units`` in ``store``, from their manifests (no file is hashed again: the
    runner verifies the trajectories' sha256 before it uses them)."""
    files: dict[str, dict[str, str]] = {}
    for unit in units:
        recorded = (store.manifest(unit) or {}).get("files", {})
        names = [n for n in CONTENT_FILES if not (unit.is_base and n == "variant.xml")]
        files[unit.key] = {n: str(recorded[n]["sha256"]) if n in recorded else "missing" for n in names}
    name = store.suite.name
    return DatasetIdentity(name, store.dataset_hash(list(units)), content_hash(name, files), files)


def units_of(suite: Suite, jobs: Iterable[Any]) -> list[Unit]:
    """The units a run of ``jobs`` (:class:`fsbench.runner.PretrainJob`) reads, sorted by key: each env's
    base (its policy), the evaluated variants and the training folds of methods that use them."""
    jobs = list(jobs)
    needed = {suite.unit(f"{j.env}/base") for j in jobs}
    needed |= {suite.unit(k) for j in jobs for k in (*j.variants, *j.train_variants)}
    return sorted(needed, key=lambda u: u.key)


# ------------------------------------------------------------------------------------------ error cells


def error_text(exc: BaseException, limit: int | None = -4) -> str:
    """A failed cell's error: the exception with the last ``limit`` frames (``None``: only its line)."""
    if limit is None:
        return "".join(traceback.format_exception_only(type(exc), exc)).strip()
    return "".join(traceback.format_exception(type(exc), exc, exc.__traceback__, limit=limit)).strip()


def error_cell(key: CellKey, error: str, run_id: str, config_hash: str | None, started: float | None = None,
               finished: float | None = None) -> CellResult:
    """The stored form of a cell that failed with ``error`` (``started``/``finished``: ``time.time()``, now by default)."""
    now = time.time()
    return CellResult(key=key, status="error", run_id=run_id, error=error, config_hash=config_hash,
                      started_at=utc_iso(started if started is not None else now),
                      finished_at=utc_iso(finished if finished is not None else now))


# ------------------------------------------------------------------------------------------ batching


def adapt_batch_bytes(obs_dim: int, act_dim: int, samples: int, tasks: int, batch_size: int = 256,
                      hidden: Sequence[int] = (256, 256)) -> int:
    """Rough peak memory of :func:`fsbench.batched.fit_batch` for ``tasks`` supports of ``samples`` samples
    each (float32): the data twice (as given and permuted), six copies of the parameters (values,
    gradients, Adam's two moments and its two buffers, :class:`fsbench.batched.FlatAdam`) and the
    workspace of two minibatch sizes. For sizing batches within a memory budget; arithmetic only, so
    the driver plans without importing torch."""
    dims = [obs_dim, *hidden, act_dim]
    params = sum(dims[i] * dims[i + 1] + dims[i + 1] for i in range(len(dims) - 1))
    per_task = 2 * samples * (obs_dim + act_dim) + 6 * params + 2 * batch_size * 3 * sum(dims[1:])
    return 4 * tasks * per_task


def batch_cells(cells: Sequence[CellKey], *, batchable: bool, cell_bytes: Mapping[int, int],
                budget_bytes: int = DEFAULT_BATCH_BYTES, max_cells: int = MAX_BATCH_CELLS) -> list[tuple[CellKey, ...]]:
    """Split the cells of one pretrained state into worker tasks.

    A variant's cells stay in one task (its data and target return are loaded once). A method
    without :class:`fsbench.method.BatchAdaptable` gets one task per variant, as one-task evaluation
    gains nothing from more. A batch-adaptable one gets as many variants per task as fit within
    ``budget_bytes`` (the sum of ``cell_bytes[shots]`` of the cells) and ``max_cells``; a variant larger
    than the budget alone is a task of its own.
    """
    by_variant: dict[str, list[CellKey]] = {}
    for key in cells:
        by_variant.setdefault(f"{key.env}/{key.variant}", []).append(key)
    groups = list(by_variant.values())
    if not batchable:
        return [tuple(g) for g in groups]
    tasks: list[tuple[CellKey, ...]] = []
    current: list[CellKey] = []
    used = 0
    for group in groups:
        need = sum(cell_bytes[k.shots] for k in group)
        if current and (used + need > budget_bytes or len(current) + len(group) > max_cells):
            tasks.append(tuple(current))
            current, used = [], 0
        current.extend(group)
        used += need
    if current:
        tasks.append(tuple(current))
    return tasks


def pool_cells(jobs: Iterable[tuple[Any, Sequence[CellKey]]], *, by_shots: bool, cell_bytes: Mapping[int, int],
               budget_bytes: int = DEFAULT_BATCH_BYTES, max_cells: int = MAX_BATCH_CELLS,
               ) -> list[tuple[tuple[Any, tuple[CellKey, ...]], ...]]:
    """Split the cells of *several* pretrained states of one batch-adaptable method (one env, one config:
    e.g. its seeds and folds) into worker tasks that adapt them together.

    Why: a batch is the cells of one sample count (:func:`fsbench.batched.fit_batch` stacks tasks of
    equal size), and one pretrained state has only its variants' cells at each K: 3-4 in mini. At protocol
    2's minibatch 8 a batched step costs ~200 us per task at 4 tasks and ~150-170 at 8-12 on the CPUs
    measured (``python benchmarks/bench_minibatch.py``), so pooling the seeds' cells gives the stacked
    kernels 9-12 tasks. The stored numbers do not change: each task's arithmetic is its own (the
    batched path is bitwise the one-cell path whatever the batch holds, ``tests/test_runner.py``).

    ``jobs`` pairs each pretrained state (any hashable, the runner's ``PretrainJob``) with its cells.
    With ``by_shots`` a task is the cells of one K across all states and variants, so a task's cells form
    one stacked batch (used when the cells measure no rewards: a variant's data are then cheap to load
    in several tasks); otherwise the cells of one (state, variant) stay in one task, as in
    :func:`batch_cells` (its target's reward blocks are computed once). Either way within ``budget_bytes``
    and ``max_cells``. Each task is ``((state, cells of that state), ...)``; the runner orders tasks
    largest first (:func:`task_cost`) so that the workers end together.
    """
    pieces: dict[Any, list[tuple[Any, CellKey]]] = {}
    for job, keys in jobs:
        for key in keys:
            piece = key.shots if by_shots else (job, key.env, key.variant)
            pieces.setdefault(piece, []).append((job, key))
    order = sorted(pieces) if by_shots else list(pieces)
    chunks: list[list[tuple[Any, CellKey]]] = []
    current: list[tuple[Any, CellKey]] = []
    used = 0
    for piece in order:
        cells = pieces[piece]
        units = [[c] for c in cells] if by_shots else [cells]  # what may be split across tasks
        if by_shots and current:  # one K per task
            chunks.append(current)
            current, used = [], 0
        for unit in units:
            need = sum(cell_bytes[k.shots] for _, k in unit)
            if current and (used + need > budget_bytes or len(current) + len(unit) > max_cells):
                chunks.append(current)
                current, used = [], 0
            current.extend(unit)
            used += need
    if current:
        chunks.append(current)
    tasks = []
    for chunk in chunks:
        by_job: dict[Any, list[CellKey]] = {}
        for job, key in chunk:
            by_job.setdefault(job, []).append(key)
        tasks.append(tuple((job, tuple(keys)) for job, keys in by_job.items()))
    return tasks


def task_cost(keys: Iterable[CellKey]) -> int:
    """A task's rough cost in support trajectories: a cell's adaptation grows with its K, and predicting
    its query costs about one trajectory's worth. For ordering tasks largest first."""
    return sum(k.shots + 1 for k in keys)


__all__ = [
    "CONTENT_FILES", "DEFAULT_BATCH_BYTES", "MAX_BATCH_CELLS", "DatasetIdentity", "adapt_batch_bytes", "batch_cells",
    "content_hash",
    "dataset_identity", "error_cell", "error_text", "pool_cells", "task_cost", "units_of",
]
