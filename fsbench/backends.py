"""Execution backends shared by the dataset builder and the benchmark runner.

Both map a picklable, module-level function over a list of argument tuples: ``local`` uses a process
pool (spawned workers, one task each at a time), ``ray`` uses Ray tasks (``pip install fsbench[ray]``;
``address`` joins an existing cluster, otherwise a local Ray starts with ``workers`` CPUs). A task that
raises is reported by index and does not stop the others. ``poll`` is called about once a second with
the set of finished indices (for progress bars).
"""

from __future__ import annotations

import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

from fsbench.errors import FsbenchError

Poll = Callable[[set[int]], None] | None
OnDone = Callable[[int, Any, str | None], None] | None
"""Called in the driver as each task ends: ``(index, result or None, error text or None)``."""


def _describe(exc: BaseException) -> str:
    return "".join(traceback.format_exception_only(type(exc), exc)).strip()


def run_local(fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], workers: int = 1,
              poll: Poll = None, on_done: OnDone = None) -> tuple[list[Any], dict[int, str]]:
    """Run ``fn(*task)`` for every task in a spawned process pool (in this process when
    ``workers == 1``: no start-up cost, easy debugging); returns (results, {index: error})."""
    import multiprocessing as mp

    results: dict[int, Any] = {}
    failed: dict[int, str] = {}
    if not tasks:
        return [], {}
    if workers <= 1:
        for i, t in enumerate(tasks):
            try:
                results[i] = fn(*t)
            except Exception as exc:  # noqa: BLE001 - one failed task must not stop the others
                failed[i] = _describe(exc)
            if on_done:
                on_done(i, results.get(i), failed.get(i))
            if poll:
                poll(set(results) | set(failed))
        return [results[i] for i in sorted(results)], failed
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=mp.get_context("spawn")) as pool:
        futures: dict[Future[Any], int] = {pool.submit(fn, *t): i for i, t in enumerate(tasks)}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for f in done:
                i = futures[f]
                try:
                    results[i] = f.result()
                except Exception as exc:  # noqa: BLE001 - one failed task must not stop the others
                    failed[i] = _describe(exc)
                if on_done:
                    on_done(i, results.get(i), failed.get(i))
            if poll:
                poll(set(results) | set(failed))
    return [results[i] for i in sorted(results)], failed


def run_ray(fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], workers: int = 1, address: str | None = None,
            poll: Poll = None, on_done: OnDone = None) -> tuple[list[Any], dict[int, str]]:
    """Run ``fn(*task)`` as Ray tasks (one CPU each); same contract as :func:`run_local`."""
    try:
        import ray
    except ImportError as exc:
        raise FsbenchError("the ray backend needs Ray: pip install 'fsbench[ray]'") from exc
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(fn)
        refs = {remote.remote(*t): i for i, t in enumerate(tasks)}
        results: dict[int, Any] = {}
        failed: dict[int, str] = {}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for ref in done:
                i = refs[ref]
                try:
                    results[i] = ray.get(ref)
                except Exception as exc:  # noqa: BLE001
                    cause = getattr(exc, "cause", None) or exc
                    failed[i] = _describe(cause)
                if on_done:
                    on_done(i, results.get(i), failed.get(i))
            if poll:
                poll(set(results) | set(failed))
        return [results[i] for i in sorted(results)], failed
    finally:
        if started:
            ray.shutdown()
