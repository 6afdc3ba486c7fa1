"""fsbench's pytest plugin (registered through the ``pytest11`` entry point): fixtures for method authors.

Test a method on real benchmark tasks, through exactly the code ``fsbench run`` uses::

    import pytest
    from fsbench.pytest_plugin import task_params

    @pytest.mark.parametrize("variant,shots,seed", task_params("tiny", shots=(1, 10)))
    def test_my_method_beats_zero_shot(fsbench_task, variant, shots, seed):
        cell = fsbench_task("my-method", variant, shots, seed)          # a registered name ...
        base = fsbench_task(MyMethod, variant, 0, seed, overrides={"lr": "1e-3"})  # ... or a class
        assert cell.query_loss < base.query_loss

Fixtures
    ``fsbench_suite``
        The :class:`~fsbench.suite.Suite` of ``--fsbench-suite`` (default ``tiny``).
    ``fsbench_task``
        ``fsbench_task(method, variant=None, shots=1, seed=0, *, overrides=None, config=None, name=None,
        episodes=0, device="cpu", check=True) -> CellResult``. ``method`` is a registered method name
        or a method class (built as ``cls(config)``; ``config`` defaults to ``cls.Config`` with
        ``overrides``); ``variant`` a variant id or ``Env/id`` key of the suite (default: its first).
        The task is planned by :func:`fsbench.runner.plan`, pretrained by
        :func:`fsbench.runner.pretrain_task` (a registered name, or an instance of the class) and
        adapted, predicted and scored by :func:`fsbench.runner.evaluate_cells`, so the number is the
        one ``fsbench run`` would record. The pretrained method is cached for the session (per method,
        config, env, fold, seed). The result is a :class:`~fsbench.results.CellResult` (``query_loss``,
        ``adapt_time_s``, rewards when ``episodes > 0``); a cell whose method failed fails the test with
        the method's traceback (``check=False`` returns it with ``status == "error"`` instead).

``task_params(suite="tiny", shots=(1,), seeds=(0,), variants=None)`` gives the ``(variant, shots,
seed)`` parameter sets of a suite's grid for ``@pytest.mark.parametrize("variant,shots,seed", ...)``.
Tests using ``fsbench_task`` get the ``fsbench`` marker (``-m "not fsbench"`` skips them).

Options (group ``fsbench``): ``--fsbench-suite``, ``--fsbench-root`` (data root of the suite),
``--fsbench-build`` (build the suite's missing data first; ``tiny`` takes about a minute on 2 cores),
``--fsbench-results PATH`` (also write every cell to that results store), ``--fsbench-reference PATH``
(at the end, compare the session's cells with a gate reference, :func:`fsbench.gate.compare` with
reference entries the session did not run skipped; a regression fails the session),
``--fsbench-tolerance K`` (the gate's ``k``, default 3) and ``--fsbench-hash-check``.

At the end of a session that ran cells, the terminal summary prints their leaderboard
(:func:`fsbench.leaderboard.render_markdown`) and the gate report. A session that uses none of this
pays only for registering the options and the marker: fsbench's modules (and torch) are imported
when a fixture or ``task_params`` is first used.
"""

from __future__ import annotations

import dataclasses
import os
import shlex
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from fsbench.gate import GateReport
    from fsbench.results import CellKey, CellResult
    from fsbench.suite import Suite

TASK_ARGNAMES = "variant,shots,seed"
"""The argument names :func:`task_params` fills: ``@pytest.mark.parametrize(TASK_ARGNAMES, task_params())``."""
_HASH_CHECKS = ("content", "manifest", "off")  # fsbench.gate.HASH_CHECKS, without importing it at startup
_DEFAULT_TOLERANCE = 3.0  # fsbench.gate.DEFAULT_TOLERANCE


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("fsbench", "fsbench fixtures (fsbench_suite, fsbench_task) and regression gate")
    group.addoption("--fsbench-suite", default="tiny", metavar="NAME",
                    help="Suite the fsbench fixtures run tasks of (default: tiny).")
    group.addoption("--fsbench-root", default=None, metavar="DIR",
                    help="Data root of the suite (default: the data home, then the shipped data).")
    group.addoption("--fsbench-build", action="store_true", default=False,
                    help="Build the suite's missing policies and rollouts before the first task.")
    group.addoption("--fsbench-results", default=None, metavar="PATH",
                    help="Also write every cell the fixtures run to this results store (SQLite).")
    group.addoption("--fsbench-reference", default=None, metavar="PATH",
                    help="Gate reference (fsbench gate record) to compare this session's cells with; "
                         "a regression fails the session.")
    group.addoption("--fsbench-tolerance", default=_DEFAULT_TOLERANCE, type=float, metavar="K",
                    help="Gate tolerance k: fail when mean > reference + k * max(seed std, 0.02 * reference) "
                         f"(default {_DEFAULT_TOLERANCE:g}).")
    group.addoption("--fsbench-hash-check", default="content", choices=_HASH_CHECKS,
                    help="What data must match the gate reference's (default: content).")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "fsbench: runs fsbench tasks through the fsbench_task fixture "
                                       "(deselect with -m 'not fsbench')")
    reference = config.getoption("fsbench_reference", None)
    if reference and not Path(reference).is_file():  # fail before any test runs, not after all of them
        raise pytest.UsageError(f"--fsbench-reference: gate reference not found: {reference} "
                                "(record one with `fsbench gate record --profile PROFILE --out PATH`)")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if "fsbench_task" in getattr(item, "fixturenames", ()):
            item.add_marker("fsbench")


# ------------------------------------------------------------------------------------------ parametrization


def task_params(suite: str = "tiny", shots: Sequence[int] | int = (1,), seeds: Sequence[int] | int = (0,),
                variants: Iterable[str] | None = None) -> list[Any]:
    """``pytest.param(variant_key, shots, seed)`` for every variant x shots x seed of ``suite``.

    ``variants`` (ids or ``Env/id`` keys) narrows the suite's variants; ``shots`` and ``seeds`` are the
    values themselves (an int is one value). Use with ``@pytest.mark.parametrize("variant,shots,seed", ...)``;
    ids read ``massinc-200-torsogeom-1shot-seed0``.
    """
    from fsbench.suite import get_suite

    s = get_suite(suite)
    keys = [v.key for v in s.variants] if variants is None else [_variant_key(s, v) for v in variants]
    shots_t = (shots,) if isinstance(shots, int) else tuple(shots)
    seeds_t = (seeds,) if isinstance(seeds, int) else tuple(seeds)
    return [pytest.param(key, k, seed, id=f"{key.split('/', 1)[1]}-{k}shot-seed{seed}")
            for key in keys for k in shots_t for seed in seeds_t]


def _variant_key(suite: Suite, variant: str) -> str:
    from fsbench.errors import UnknownNameError

    keys = [v.key for v in suite.variants]
    if variant in keys:
        return variant
    matches = [k for k in keys if k.split("/", 1)[1] == variant]
    if len(matches) == 1:
        return matches[0]
    raise UnknownNameError(f"variant of suite {suite.name}" + (" (ambiguous: give Env/id)" if matches else ""),
                           variant, keys, f"fsbench data status --suite {suite.name}")


# ------------------------------------------------------------------------------------------ session state


@dataclasses.dataclass
class _Resolved:
    label: str
    cls: type
    config: Any
    config_hash: str
    registered: bool
    overrides: dict[str, str]
    plugin: str


class FsbenchSession:
    """What the fixtures share in one pytest session: the suite's store, the pretrained methods, the cells."""

    def __init__(self, config: pytest.Config) -> None:
        self.config = config
        self.suite_name: str = config.getoption("fsbench_suite")
        self.root: str | None = config.getoption("fsbench_root")
        self.build: bool = config.getoption("fsbench_build")
        results = config.getoption("fsbench_results")
        self.results_path: Path | None = Path(results) if results else None
        self.cells: dict[tuple[CellKey, str | None], CellResult] = {}
        self.cache_dir: Path | None = None
        self.gate_report: GateReport | None = None
        self.gate_note: str | None = None
        self._suite: Suite | None = None
        self._store: Any = None
        self._results: Any = None
        self._run_ids: dict[tuple[str, str], str] = {}
        self._ready: set[str] = set()
        self._built = False

    # -- data ----------------------------------------------------------------------------------

    @property
    def suite(self) -> Suite:
        if self._suite is None:
            from fsbench.suite import get_suite

            self._suite = get_suite(self.suite_name, self.root)
        return self._suite

    @property
    def store(self) -> Any:
        if self._store is None:
            from fsbench.store import Store

            self._store = Store(self.suite, self.root)
        return self._store

    def _ensure(self, units: list[Any]) -> None:
        from fsbench.errors import DataError
        from fsbench.runner import ensure_data

        todo = [u for u in units if u.key not in self._ready]
        if not todo:
            return
        try:
            ensure_data(self.store, todo, 1, False)
        except DataError as exc:
            if not self.build or self._built:
                pytest.fail(f"fsbench: {exc} (or run pytest with --fsbench-build to build it first)", pytrace=False)
            from fsbench.builder import build

            self._built = True
            report = build(self.suite, workers=max(1, os.cpu_count() or 1), root=self.store.root, progress=False)
            if report.failed:
                pytest.fail(f"fsbench: building suite {self.suite_name} failed: {report.failed}", pytrace=False)
            ensure_data(self.store, todo, 1, False)
        self._ready |= {u.key for u in todo}

    # -- methods -------------------------------------------------------------------------------

    def _resolve(self, method: Any, overrides: Mapping[str, Any] | None, config: Any, name: str | None) -> _Resolved:
        from fsbench.registry import instantiate, protocol_problems

        ov = {str(k): str(v) for k, v in (overrides or {}).items()}
        if isinstance(method, str):
            if config is not None:
                raise TypeError("fsbench_task: config= applies to a method class; pass overrides= with a name")
            inst, cfg, chash = instantiate(method, ov)
            from fsbench.registry import get_method

            entry = get_method(method)
            return _Resolved(method, type(inst), cfg, chash, True, ov, f"{entry.distribution} {entry.version}")
        if not isinstance(method, type):
            raise TypeError(f"fsbench_task expects a registered method name or a method class, got {method!r}")
        problems = protocol_problems(method)
        if problems:
            pytest.fail(f"fsbench: {method.__qualname__} does not implement the fsbench Method protocol: "
                        + "; ".join(problems), pytrace=False)
        from fsbench.method import method_config
        from fsbench.results import config_hash

        cfg = config if config is not None else method_config(method, ov)
        values = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type) else repr(cfg)
        qual = f"{method.__module__}.{method.__qualname__}"
        chash = config_hash({"class": qual, "config": values})
        return _Resolved(name or method.__name__, method, cfg, chash, False, ov, f"class {qual}")

    def _run_id(self, r: _Resolved, manifest_hash: str, device: str) -> str:
        if self.results_path is None:
            return "pytest"
        key = (r.label, r.config_hash)
        if key not in self._run_ids:
            from fsbench.method import config_dict
            from fsbench.results import ResultsStore
            from fsbench.runner import run_record

            if self._results is None:
                self._results = ResultsStore(self.results_path)
            command = "pytest " + " ".join(shlex.quote(a) for a in self.config.invocation_params.args)
            self._run_ids[key] = self._results.start_run(run_record(
                r.label, config_dict(r.config), r.config_hash, self.suite_name, manifest_hash, r.plugin, device, command))
        return self._run_ids[key]

    # -- the task ------------------------------------------------------------------------------

    def run_task(self, method: Any, variant: str | None = None, shots: int = 1, seed: int = 0, *,
                 overrides: Mapping[str, Any] | None = None, config: Any = None, name: str | None = None,
                 episodes: int = 0, device: str = "cpu", check: bool = True) -> CellResult:
        """See ``fsbench_task`` in the module docstring."""
        import torch

        from fsbench import pretrain_cache
        from fsbench.cells import dataset_identity, units_of
        from fsbench.results import CellKey
        from fsbench.runner import RunConfig, evaluate_cells, fold_of, plan, pretrain_task

        suite = self.suite
        if not 0 <= shots < suite.rollouts.trajectories:
            raise ValueError(f"shots={shots} impossible: suite {suite.name} has {suite.rollouts.trajectories} "
                             "trajectories per variant and at least one must remain for the query")
        r = self._resolve(method, overrides, config, name)
        key = _variant_key(suite, variant) if variant is not None else suite.variants[0].key
        env = suite.unit(key).env
        plan_config = RunConfig(methods=(r.label,), suite=suite.name, shots=(shots,), seeds=seed + 1, envs=(env,),
                                variants=(key,), device=device)
        job = next(j for j in plan(suite, plan_config, {r.label: (r.cls, r.config_hash)}) if j.seed == seed)
        units = units_of(suite, [job])
        self._ensure(units)
        dataset = dataset_identity(self.store, units)  # as the runner identifies a run's data
        assert self.cache_dir is not None
        cache = self.cache_dir / r.label / f"{job.cache_name(dataset.manifest_hash, device)}.pkl"
        cell_key = CellKey(r.label, suite.name, env, fold_of(suite, key), key.split("/", 1)[1], shots, seed)
        run_id = self._run_id(r, dataset.manifest_hash, device)
        threads = torch.get_num_threads()  # the runner's tasks pin torch to one thread; give the rest back
        try:
            if not pretrain_cache.usable(cache, name=job.method, config_hash=job.config_hash):
                cache.parent.mkdir(parents=True, exist_ok=True)
                pretrain_task(job, suite.name, self.root, r.overrides, device, str(cache),
                              None if r.registered else r.cls(r.config))
            (cell,) = evaluate_cells(job, [cell_key], str(cache), suite.name, self.root, episodes, run_id)
        finally:
            torch.set_num_threads(threads)
        cell = dataclasses.replace(cell, data_hash=dataset.manifest_hash)  # the job's data, as the runner records it
        if self._results is not None:
            self._results.record(cell)
        self.cells[(cell.key, cell.config_hash)] = cell
        if check and cell.status != "ok":
            pytest.fail(f"fsbench task {r.label} {key} {shots}-shot seed {seed} failed:\n{cell.error}", pytrace=False)
        return cell

    # -- the end -------------------------------------------------------------------------------

    def finish(self) -> None:
        if self._results is not None:
            for rid in self._run_ids.values():
                self._results.finish_run(rid)
            self._results.close()
            self._results = None
        reference = self.config.getoption("fsbench_reference")
        if not reference:
            return
        if not self.cells:
            self.gate_note = "no fsbench cells ran in this session; the gate reference was not checked"
            return
        from fsbench.gate import Profile, compare, data_fingerprint, load_reference

        ref = load_reference(reference)
        fingerprint = None
        if ref.profile:
            fingerprint = data_fingerprint(Profile.from_dict(ref.profile), self.root)
        self.gate_report = compare(list(self.cells.values()), ref, self.config.getoption("fsbench_tolerance"),
                                   fingerprint=fingerprint, hash_check=self.config.getoption("fsbench_hash_check"),
                                   missing="skip")


_STATE = pytest.StashKey[FsbenchSession]()


def _session(config: pytest.Config) -> FsbenchSession:
    if _STATE not in config.stash:
        config.stash[_STATE] = FsbenchSession(config)
    return config.stash[_STATE]


@pytest.fixture(scope="session")
def fsbench_suite(request: pytest.FixtureRequest) -> Suite:
    """The :class:`~fsbench.suite.Suite` of ``--fsbench-suite`` (default ``tiny``)."""
    return _session(request.config).suite


@pytest.fixture(scope="session")
def _fsbench_session(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> FsbenchSession:
    sess = _session(request.config)
    if sess.cache_dir is None:
        sess.cache_dir = tmp_path_factory.mktemp("fsbench-pretrained")
    return sess


@pytest.fixture
def fsbench_task(_fsbench_session: FsbenchSession) -> Any:
    """Run one fsbench task through the runner's code and return its ``CellResult`` (see the module docstring)."""
    return _fsbench_session.run_task


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    sess = session.config.stash.get(_STATE, None)
    if sess is None:
        return
    from fsbench.errors import FsbenchError

    failed = False
    try:
        sess.finish()
    except FsbenchError as exc:  # e.g. the reference file is missing: say so, fail the session
        sess.gate_note = f"fsbench gate could not run: {exc}"
        failed = True
    failed = failed or (sess.gate_report is not None and not sess.gate_report.passed)
    if failed and session.exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    sess = config.stash.get(_STATE, None)
    if sess is None or not (sess.cells or sess.gate_note):
        return
    tr = terminalreporter
    if sess.cells:
        from fsbench.leaderboard import GENERATED_NOTE, render_markdown

        cells = list(sess.cells.values())
        header = [f"Suite: {sess.suite_name}" + (f" (root {sess.root})" if sess.root else "")]
        if sess.results_path is not None:
            header.append(f"Results store: {sess.results_path}")
        tr.write_sep("=", f"fsbench: {len(cells)} cell(s) run by the fixtures")
        text = render_markdown(cells, title="fsbench: cells run in this pytest session", header_lines=header)
        tr.write_line(text.replace(GENERATED_NOTE + "\n\n", ""))
    if sess.gate_report is not None:
        tr.write_sep("=", "fsbench gate: " + ("PASS" if sess.gate_report.passed else "FAIL"))
        tr.write_line(sess.gate_report.render())
    elif sess.gate_note:
        tr.write_sep("=", "fsbench gate")
        tr.write_line(sess.gate_note)


__all__ = ["TASK_ARGNAMES", "FsbenchSession", "task_params"]
