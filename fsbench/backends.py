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
    exc = getattr(exc, "cause", None) or exc  # a Ray task error wraps the task's own exception
    return "".join(traceback.format_exception_only(type(exc), exc)).strip()


class _Outcomes:
    """Results and errors by task index, reported to ``on_done`` as each task ends (both backends)."""

    def __init__(self, on_done: OnDone, poll: Poll):
        self.results: dict[int, Any] = {}
        self.failed: dict[int, str] = {}
        self.on_done, self.poll = on_done, poll

    def settle(self, i: int, get: Callable[[], Any]) -> None:
        try:
            self.results[i] = get()
        except Exception as exc:  # noqa: BLE001 - one failed task must not stop the others
            self.failed[i] = _describe(exc)
        if self.on_done:
            self.on_done(i, self.results.get(i), self.failed.get(i))

    def tick(self) -> None:
        if self.poll:
            self.poll(set(self.results) | set(self.failed))

    def ordered(self) -> tuple[list[Any], dict[int, str]]:
        return [self.results[i] for i in sorted(self.results)], self.failed


def run_local(fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], workers: int = 1,
              poll: Poll = None, on_done: OnDone = None) -> tuple[list[Any], dict[int, str]]:
    """Run ``fn(*task)`` for every task in a spawned process pool (in this process when
    ``workers == 1``: no start-up cost, easy debugging); returns (results, {index: error})."""
    import multiprocessing as mp

    out = _Outcomes(on_done, poll)
    if not tasks:
        return [], {}
    if workers <= 1:
        for i, t in enumerate(tasks):
            out.settle(i, lambda t=t: fn(*t))
            out.tick()
        return out.ordered()
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=mp.get_context("spawn")) as pool:
        futures: dict[Future[Any], int] = {pool.submit(fn, *t): i for i, t in enumerate(tasks)}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for f in done:
                out.settle(futures[f], f.result)
            out.tick()
    return out.ordered()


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
        out = _Outcomes(on_done, poll)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for ref in done:
                out.settle(refs[ref], lambda ref=ref: ray.get(ref))
            out.tick()
        return out.ordered()
    finally:
        if started:
            ray.shutdown()
