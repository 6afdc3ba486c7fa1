"""Tests of the runner on the built ``tiny`` suite: what a method may see, isolation of failing plugins,
resuming a killed run, the pretraining cache, leaderboards from the store and determinism across
process layouts (local workers, Ray).

The methods under test are third-party plugins (``tests/plugins/``: sys.path directories with a
hand-written ``.dist-info``), found through their entry points like any installed distribution; the
``spy`` plugin records what the harness hands it into ``$FSBENCH_SPY_DIR``.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_helpers import cli, plugins_on_path
from fsbench_methods import FineTuning

from fsbench.errors import DataError
from fsbench.leaderboard import format_entry
from fsbench.results import CellKey, ResultsStore
from fsbench.runner import RunConfig, run
from fsbench.store import Store
from fsbench.suite import get_suite
from fsbench.tasks import TaskKey, folds, query_indices, support_indices, task_seed

PLUGINS = Path(__file__).parent / "plugins"
PLUGIN_DIRS = ("spy", "failing", "example")
PLUGIN_PACKAGES = ("fsbench_spy_plugin", "fsbench_failing_plugin", "fsbench_example_plugin")
SUITE = get_suite("tiny")
ALL_VARIANTS = tuple(v.id for v in SUITE.variants)
TWO_VARIANTS = ("massinc-200-torsogeom", "frictiondec-50-footgeom")
SHOTS = (0, 1, 2)
CLI = "from fsbench.cli import main; main()"


# ------------------------------------------------------------------------------------------ helpers


@pytest.fixture(scope="module", autouse=True)
def _plugins_on_path() -> Iterator[None]:
    with plugins_on_path(PLUGIN_DIRS, PLUGIN_PACKAGES):
        yield


def grid(methods: tuple[str, ...], variants: tuple[str, ...], shots: tuple[int, ...], seeds: int) -> set[CellKey]:
    cat = {v.id: v.category for v in SUITE.variants}
    return {CellKey(m, "tiny", "Hopper", cat[v], v, k, s) for m in methods for v in variants for k in shots
            for s in range(seeds)}


def config(root: Path, results: Path, methods: tuple[str, ...], variants: tuple[str, ...] = TWO_VARIANTS,
           shots: tuple[int, ...] = SHOTS, seeds: int = 1, **kw: Any) -> RunConfig:
    return RunConfig(methods=methods, suite="tiny", shots=shots, seeds=seeds, variants=variants, workers=1,
                     results=results, store_root=str(root), **kw)


def losses(results: Path) -> dict[CellKey, float]:
    with ResultsStore(results, create=False) as store:
        cells = store.cells()
    assert all(c.status == "ok" for c in cells), [c.error for c in cells if c.status != "ok"]
    return {c.key: c.query_loss for c in cells}  # type: ignore[misc]




def cli_subprocess(args: list[str], cwd: Path, env: dict[str, str] | None = None,
                   timeout: float = 240) -> subprocess.CompletedProcess[str]:
    """``fsbench ARGS`` in a fresh interpreter (``env`` on top of this process's environment)."""
    return subprocess.run([sys.executable, "-c", CLI, *args], cwd=cwd, env={**os.environ, **(env or {})},
                          capture_output=True, text=True, timeout=timeout, check=False)


def plugin_pythonpath(*dirs: Path | str) -> str:
    return os.pathsep.join([*(str(d) for d in dirs), *filter(None, [os.environ.get("PYTHONPATH")])])


def traj_hashes(obs: np.ndarray) -> list[str]:
    return [hashlib.sha256(np.ascontiguousarray(o).tobytes()).hexdigest() for o in obs]


def spy_records(spy_dir: Path, event: str) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted(spy_dir.glob(f"{event}-*.json"))]


def run_args(root: Path, results: Path, methods: str, variants: tuple[str, ...] = TWO_VARIANTS,
             shots: tuple[int, ...] = SHOTS, seeds: int = 1, *extra: str) -> list[str]:
    return ["run", "--method", methods, "--suite", "tiny", "--shots", ",".join(map(str, shots)), "--seeds", str(seeds),
            "--variants", ",".join(variants), "--workers", "1", "--results", str(results), "--root", str(root), *extra]


# ------------------------------------------------------------------------------------------ shared runs


@pytest.fixture(scope="module")
def reference(built_tiny: Any, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Fine-Tuning on two variants, shots 0-2, one seed, in this process (local, workers=1)."""
    results = tmp_path_factory.mktemp("reference") / "ref.sqlite"
    summary = run(config(built_tiny.root, results, ("finetune",)), progress=False)
    assert (summary["ok"], summary["error"], summary["skipped"]) == (6, 0, 0)
    return results


@dataclass
class SpyRun:
    home: Path
    spy_dir: Path
    results: Path
    summary: dict[str, Any]


@pytest.fixture(scope="module")
def spy_run(built_tiny: Any, tmp_path_factory: pytest.TempPathFactory) -> SpyRun:
    """The spy over the whole tiny suite (4 folds), shots 0-2, two seeds, with its own data home."""
    base = tmp_path_factory.mktemp("spy")
    home, spy_dir = base / "home", base / "records"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FSBENCH_HOME", str(home))
        mp.setenv("FSBENCH_SPY_DIR", str(spy_dir))
        summary = run(config(built_tiny.root, base / "spy.sqlite", ("spy",), ALL_VARIANTS, seeds=2), progress=False)
    return SpyRun(home, spy_dir, base / "spy.sqlite", summary)


# ------------------------------------------------------------------------------------------ what a method sees


def test_spy_run_completes(spy_run: SpyRun) -> None:
    assert (spy_run.summary["cells"], spy_run.summary["ok"], spy_run.summary["error"]) == (24, 24, 0)
    assert set(losses(spy_run.results)) == grid(("spy",), ALL_VARIANTS, SHOTS, 2)


def test_pretraining_never_sees_the_held_out_fold(spy_run: SpyRun, built_tiny: Any) -> None:
    store = Store(SUITE, built_tiny.root)
    hashes = {v.key: set(traj_hashes(store.load_trajectories(SUITE.unit(v.key)).obs)) for v in SUITE.variants}
    records = spy_records(spy_run.spy_dir, "pretrain")
    assert sorted((r["fold"], r["seed"]) for r in records) == sorted(
        (f.category, s) for f in folds(SUITE, "Hopper") for s in (0, 1))  # one pretraining per fold and seed
    by_fold = {f.category: f for f in folds(SUITE, "Hopper")}
    for r in records:
        fold = by_fold[r["fold"]]
        held_out = {v.key for v in fold.test}
        assert (r["suite"], r["env"], r["device"]) == ("tiny", "Hopper", "cpu")
        assert [t["key"] for t in r["training"]] == [v.key for v in fold.train]
        assert all(t["category"] != r["fold"] for t in r["training"])
        assert not held_out & {t["key"] for t in r["training"]}
        seen = {h for t in r["training"] for h in t["obs_sha"]}
        assert not seen & set().union(*(hashes[k] for k in held_out)), "pretraining saw held-out trajectories"
        for t in r["training"]:
            assert set(t["obs_sha"]) == hashes[t["key"]]  # the real data of the training variant
        words = ("variant", "query", "target", "path", "store", "test")
        leaky = [a for a in r["ctx_attrs"] if any(w in a for w in words)]
        assert not leaky, f"PretrainContext exposes {leaky}"


def _tasks_by_seed(variants: tuple[str, ...], shots: tuple[int, ...], seeds: int) -> dict[int, TaskKey]:
    tasks = {task_seed(t): t for v in variants for k in shots for s in range(seeds)
             for t in [TaskKey("tiny", f"Hopper/{v}", k, s)]}
    assert len(tasks) == len(variants) * len(shots) * seeds  # the seed identifies the task
    return tasks


def test_adapt_sees_its_support_and_never_a_query_trajectory(spy_run: SpyRun, built_tiny: Any) -> None:
    store = Store(SUITE, built_tiny.root)
    trajs = {v.key: store.load_trajectories(SUITE.unit(v.key)) for v in SUITE.variants}
    tasks = _tasks_by_seed(ALL_VARIANTS, SHOTS, 2)
    records = spy_records(spy_run.spy_dir, "adapt")
    assert Counter(r["seed"] for r in records) == Counter(list(tasks))  # each task (0-shot too) adapted exactly once
    for r in records:
        t = tasks[r["seed"]]
        traj = trajs[t.variant]
        support = traj_hashes(traj.obs[support_indices(t, len(traj))])
        query = set(traj_hashes(traj.obs[query_indices(t, len(traj))]))
        assert r["shots"] == t.shots and len(r["obs_sha"]) == t.shots
        assert r["obs_sha"] == support
        assert not set(r["obs_sha"]) & query, f"{t} support holds query trajectories"


def test_support_reveals_nothing_about_the_task(spy_run: SpyRun, built_tiny: Any) -> None:
    records = spy_records(spy_run.spy_dir, "adapt")
    forbidden = [v.id.encode() for v in SUITE.variants] + [
        b"Hopper", b"tiny", str(built_tiny.root).encode(), str(spy_run.home).encode(), b"npz", b"safetensors"]
    for r in records:
        assert r["fields"] == ["action_space", "observation_space", "seed", "trajectories"]
        assert set(r["attrs"]) <= {"trajectories", "observation_space", "action_space", "seed", "shots", "obs",
                                   "actions"}
        assert r["trajectory_fields"] == sorted(["obs", "actions", "rewards", "terminated", "truncated", "reset_seeds"])
        blob = (spy_run.spy_dir / r["pickle"]).read_bytes()
        found = [f for f in forbidden if f in blob]
        assert not found, f"the pickled Support contains {found}"
        support = pickle.loads(blob)
        assert support.obs.shape == (r["shots"] * SUITE.rollouts.steps, 11)


def test_every_adapt_starts_from_its_pretrained_state(spy_run: SpyRun) -> None:
    pretrains = {(r["fold"], r["seed"]): r["token"] for r in spy_records(spy_run.spy_dir, "pretrain")}
    tasks = _tasks_by_seed(ALL_VARIANTS, SHOTS, 2)
    fold_of = {v.key: v.category for v in SUITE.variants}
    for r in spy_records(spy_run.spy_dir, "adapt"):
        t = tasks[r["seed"]]
        assert (r["count"], r["history"]) == (0, 0), f"{t}: adapt saw state left by an earlier adapt"
        assert r["token"] == pretrains[(fold_of[t.variant], t.seed)], f"{t} adapted another fold's or seed's state"


def test_pretraining_cache_is_reused_by_a_new_results_file(spy_run: SpyRun, built_tiny: Any, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    cache = spy_run.home / "pretrained" / "tiny" / "spy"
    pickles = sorted(cache.glob("*.pkl"))
    assert len(pickles) == 8  # 4 folds x 2 seeds
    mtimes = {p: p.stat().st_mtime_ns for p in pickles}
    monkeypatch.setenv("FSBENCH_HOME", str(spy_run.home))
    monkeypatch.setenv("FSBENCH_SPY_DIR", str(tmp_path / "again"))
    summary = run(config(built_tiny.root, tmp_path / "new.sqlite", ("spy",), ("massinc-200-torsogeom",), seeds=2),
                  progress=False)
    assert (summary["ok"], summary["skipped"]) == (6, 0)
    assert spy_records(tmp_path / "again", "pretrain") == []  # no pretraining: the cache served it
    assert len(spy_records(tmp_path / "again", "adapt")) == 6  # every cell adapts, 0-shot included
    assert {p: p.stat().st_mtime_ns for p in cache.glob("*.pkl")} == mtimes
    # a new configuration is a new cache entry
    summary = run(config(built_tiny.root, tmp_path / "tagged.sqlite", ("spy",), ("massinc-200-torsogeom",), shots=(0,),
                         method_config={"spy": {"tag": "other"}}), progress=False)
    assert summary["ok"] == 1
    assert [(r["fold"], r["tag"]) for r in spy_records(tmp_path / "again", "pretrain")] == [("mass", "other")]
    assert len(list(cache.glob("*.pkl"))) == 9


# ------------------------------------------------------------------------------------------ plugins and isolation


def test_plugin_from_outside_the_repo_end_to_end(built_tiny: Any, tmp_path: Path) -> None:
    site = tmp_path / "site"
    shutil.copytree(PLUGINS / "example", site, ignore=shutil.ignore_patterns("__pycache__"))
    results = tmp_path / "out" / "ext.sqlite"
    env = {"PYTHONPATH": plugin_pythonpath(site), "FSBENCH_HOME": str(tmp_path / "home")}
    args = run_args(built_tiny.root, results, "example", ("jointdec-50-thighjoint",), (0, 1))
    proc = cli_subprocess(args, tmp_path, env)
    assert proc.returncode == 0, proc.stderr
    assert "2 cells ok, 0 failed, 0 already done" in proc.stdout
    assert "| example" in proc.stdout
    assert set(losses(results)) == grid(("example",), ("jointdec-50-thighjoint",), (0, 1), 1)
    with ResultsStore(results, create=False) as store:
        (record,) = store.runs()
    assert record.package_versions["plugin:example"] == "fsbench-example-plugin 0.3.0"
    assert record.command.startswith("fsbench run --method example")
    assert (tmp_path / "out" / "ext.md").is_file()


def test_failing_cells_are_isolated(built_tiny: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = tmp_path / "iso.sqlite"
    methods = ("example", "fail-adapt", "bad-shape", "nan-predict", "fail-pretrain")
    code, out, err = cli(capsys, *run_args(built_tiny.root, results, ",".join(methods), ("massinc-200-torsogeom",)))
    assert code == 1
    with ResultsStore(results, create=False) as store:
        cells = {(c.key.method, c.key.shots): c for c in store.cells()}
    assert set(cells) == {(m, k) for m in methods for k in SHOTS}
    expected_errors = {
        ("fail-adapt", 2): "RuntimeError: fail-adapt refuses 2-shot supports",
        **{("bad-shape", k): f"predict returned shape ({n}, 4), expected ({n}, 3)"
           for k, n in [(0, 3000), (1, 2950), (2, 2900)]},
        **{("nan-predict", k): "non-finite values" for k in SHOTS},  # adapted at 0 shots too
        **{("fail-pretrain", k): "pretrain failed: RuntimeError: fail-pretrain cannot pretrain" for k in SHOTS},
    }
    for key, cell in cells.items():
        if key in expected_errors:
            assert cell.status == "error" and cell.query_loss is None, key
            assert expected_errors[key] in (cell.error or ""), (key, cell.error)
        else:
            assert cell.status == "ok" and cell.error is None and np.isfinite(cell.query_loss), (key, cell.error)
    assert "5 cells ok, 10 failed, 0 already done" in out
    for method, shots in expected_errors:  # the message names every failed cell
        assert f"failed: {method} Hopper/massinc-200-torsogeom {shots}-shot seed 0:" in err
    assert "fail-adapt Hopper/massinc-200-torsogeom 1-shot" not in err
    assert "| example" in out and "10 cell(s) with status error are not included." in out


def test_rerun_retries_failed_cells_only(built_tiny: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = tmp_path / "retry.sqlite"
    args = run_args(built_tiny.root, results, "fail-adapt", ("massinc-200-torsogeom",))
    assert cli(capsys, *args)[0] == 1
    code, out, err = cli(capsys, *args)
    assert code == 1 and "0 cells ok, 1 failed, 2 already done" in out
    assert err.count("failed: fail-adapt") == 1
    # a later run reports its own failures, not the ones an earlier run left in the store
    code, out, err = cli(capsys, *run_args(built_tiny.root, results, "fail-adapt", ("jointdec-50-thighjoint",), (0, 1)))
    assert code == 0 and "failed:" not in err
    code, out, err = cli(capsys, *run_args(built_tiny.root, results, "fail-adapt", ("jointdec-50-thighjoint",)))
    assert code == 1 and "0 cells ok, 1 failed, 2 already done" in out
    assert "failed: fail-adapt Hopper/jointdec-50-thighjoint 2-shot" in err and "massinc" not in err


def test_rerun_with_reward_episodes_redoes_cells_finished_without_them(built_tiny: Any, tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    results = tmp_path / "reward.sqlite"
    args = run_args(built_tiny.root, results, "finetune", ("jointdec-50-thighjoint",), (0, 1))
    code, out, _ = cli(capsys, *args)
    assert code == 0 and "2 cells ok, 0 failed, 0 already done" in out
    with ResultsStore(results, create=False) as store:
        assert [c.reward for c in store.cells()] == [None, None]
    code, out, _ = cli(capsys, *args, "--episodes", "1")  # rewards asked for: both cells are redone
    assert code == 0 and "2 cells ok, 0 failed, 0 already done" in out
    with ResultsStore(results, create=False) as store:
        cells = store.cells()
        assert len(cells) == 2 and all(c.reward is not None and c.target_reward for c in cells)
    for extra in (("--episodes", "1"), ()):  # now done either way
        code, out, _ = cli(capsys, *args, *extra)
        assert code == 0 and "0 cells ok, 0 failed, 2 already done" in out


def test_many_failures_are_counted(built_tiny: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from fsbench.cli.run import MAX_FAILURES_SHOWN

    args = run_args(built_tiny.root, tmp_path / "bad.sqlite", "bad-shape", ALL_VARIANTS, SHOTS, 2)
    code, out, err = cli(capsys, *args)
    assert code == 1 and "0 cells ok, 24 failed, 0 already done" in out
    assert err.count("failed: bad-shape") == MAX_FAILURES_SHOWN < 24
    assert f"... and {24 - MAX_FAILURES_SHOWN} more failed cells (status 'error' in {tmp_path / 'bad.sqlite'})" in err


# ------------------------------------------------------------------------------------------ resume


def _ok_cells(results: Path) -> int:
    if not results.exists():
        return 0
    try:
        with sqlite3.connect(results, timeout=5) as conn:
            return int(conn.execute("SELECT count(*) FROM cells WHERE status = 'ok'").fetchone()[0])
    except sqlite3.Error:  # not created yet
        return 0


def test_a_stop_right_after_a_cell_is_written_still_counts_it(built_tiny: Any, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C that lands between a cell's committed write and the driver's tally: the stop's account
    ("Kept N cell(s) finished by this run") is what the store holds (a loaded machine once printed 11
    for 12 stored cells)."""
    from fsbench.runner import RunInterrupted

    written = []
    original = ResultsStore.record

    def record_then_stop(self: ResultsStore, result: Any) -> None:
        original(self, result)
        written.append(result.key)
        if len(written) == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(ResultsStore, "record", record_then_stop)
    results = tmp_path / "r.sqlite"
    with pytest.raises(RunInterrupted) as info:
        run(RunConfig(methods=("scratch",), suite="tiny", shots=(0, 1, 2), seeds=2, envs=("Hopper",),
                      variants=("massinc-200-torsogeom",), results=results, store_root=str(built_tiny.root),
                      batch=False), progress=False)
    with ResultsStore(results, create=False) as store:
        stored = store.cells()
    assert len(stored) == 3 and {c.key for c in stored} == set(written)
    assert (info.value.kept_ok, info.value.kept_error, info.value.cells, info.value.skipped) == (3, 0, 6, 0)


def test_killed_run_resumes_without_losing_or_duplicating_cells(built_tiny: Any, tmp_path: Path) -> None:
    results = tmp_path / "resume.sqlite"
    args = run_args(built_tiny.root, results, "spy", ALL_VARIANTS, SHOTS, 2)
    expected = grid(("spy",), ALL_VARIANTS, SHOTS, 2)
    env = {"PYTHONPATH": plugin_pythonpath(PLUGINS / "spy"), "FSBENCH_HOME": str(tmp_path / "home"),
           "FSBENCH_SPY_DIR": str(tmp_path / "spy")}
    log = tmp_path / "killed.log"  # a file, not a pipe: an unread pipe could fill and stall the run
    with log.open("w") as fh:
        proc = subprocess.Popen([sys.executable, "-c", CLI, *args], cwd=tmp_path,
                                env={**os.environ, **env, "FSBENCH_SPY_SLEEP": "0.5"}, stdout=fh, stderr=fh,
                                start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while _ok_cells(results) < 3:
            if proc.poll() is not None:
                pytest.fail(f"the run ended before it could be killed: {log.read_text()[-3000:]}")
            assert time.monotonic() < deadline, "no cell finished in time"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    with ResultsStore(results, create=False) as store:
        before = {c.key: c for c in store.cells()}
    assert 3 <= len(before) < len(expected), "the kill did not land mid-way"
    assert all(c.status == "ok" for c in before.values())

    again = cli_subprocess(args, tmp_path, env)
    assert again.returncode == 0, again.stderr
    assert f"{len(expected) - len(before)} cells ok, 0 failed, {len(before)} already done" in again.stdout
    with ResultsStore(results, create=False) as store:
        after = store.cells()
    assert len(after) == len(expected) and {c.key for c in after} == expected  # none lost, none twice
    assert all(c.status == "ok" for c in after)
    for c in after:
        if c.key in before:  # skipped cells are left as they were
            assert (c.run_id, c.finished_at, c.query_loss) == (before[c.key].run_id, before[c.key].finished_at,
                                                              before[c.key].query_loss)
    assert len(spy_records(tmp_path / "spy", "pretrain")) == 8  # the killed run's pretraining was reused

    time.sleep(1.1)  # finished_at has a resolution of one second
    forced = cli_subprocess([*args, "--force"], tmp_path, env)
    assert forced.returncode == 0, forced.stderr
    assert f"{len(expected)} cells ok, 0 failed, 0 already done" in forced.stdout
    with ResultsStore(results, create=False) as store:
        redone = {c.key: c for c in store.cells()}
        forced_run = store.runs()[-1].run_id
    assert set(redone) == expected
    previous = {c.key: c for c in after}
    for key, c in redone.items():
        assert c.run_id == forced_run != previous[key].run_id
        assert c.finished_at is not None and c.finished_at > previous[key].finished_at  # type: ignore[operator]
        assert c.query_loss == previous[key].query_loss


# ------------------------------------------------------------------------------------------ leaderboard


def test_leaderboard_renders_the_store(reference: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with ResultsStore(reference, create=False) as store:
        cells = store.cells()
    by_shots: dict[int, list[float]] = {}
    for c in cells:
        by_shots.setdefault(c.key.shots, []).append(c.query_loss)  # type: ignore[arg-type]
    code, out, _ = cli(capsys, "leaderboard", "--results", str(reference), "--format", "json")
    assert code == 0
    rows = [r for r in json.loads(out) if r["metric"] == "query_loss"]
    assert {(r["env"], r["shots"]) for r in rows} == {(e, k) for e in ("Hopper", "overall") for k in SHOTS}
    for r in rows:
        values = np.array(by_shots[r["shots"]])
        assert r["method"] == "finetune" and r["n"] == len(values) == 2
        assert r["mean"] == pytest.approx(values.mean(), rel=1e-12)
        assert r["std"] == pytest.approx(values.std(), rel=1e-9, abs=1e-15)
    code, md, _ = cli(capsys, "leaderboard", "--results", str(reference))
    assert code == 0 and "## Hopper" in md and "## Overall" in md
    for values in by_shots.values():
        assert format_entry(float(np.mean(values)), float(np.std(values)), len(values)) in md
    with ResultsStore(reference, create=False) as store:
        assert any(r.command in md for r in store.runs() if r.command)


# ------------------------------------------------------------------------------------------ determinism


def test_two_local_workers_give_the_same_losses(reference: Path, built_tiny: Any, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path / "home"))  # pretraining redone, in other processes
    results = tmp_path / "w2.sqlite"
    summary = run(replace(config(built_tiny.root, results, ("finetune",)), workers=2), progress=False)
    assert summary["ok"] == 6
    assert losses(results) == losses(reference)


def _stored(results: Path) -> dict[CellKey, tuple[Any, ...]]:
    """Every stored number of every cell (not the timings), by key."""
    with ResultsStore(results, create=False) as store:
        return {c.key: (c.status, c.query_loss, c.trajectory_losses, c.zero_action_loss, c.error) for c in store.cells()}


def test_batched_cells_store_the_one_task_numbers(reference: Path, built_tiny: Any, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """Batching is on by default (the ``reference`` run); ``batch=False`` adapts one cell at a time. Both
    store bitwise the same losses, per cell and per query trajectory, for Fine-Tuning and Scratch."""
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path / "home"))
    one = tmp_path / "one.sqlite"
    summary = run(config(built_tiny.root, one, ("finetune", "scratch"), batch=False), progress=False)
    assert (summary["ok"], summary["error"]) == (12, 0)
    batched = tmp_path / "batched.sqlite"
    summary = run(config(built_tiny.root, batched, ("scratch",), batch_bytes=1 << 20), progress=False)
    assert (summary["ok"], summary["error"]) == (6, 0)
    alone = _stored(one)
    together = {**_stored(reference), **_stored(batched)}
    assert set(together) == set(alone) and all(v[0] == "ok" for v in alone.values())
    assert together == alone


def test_pool_cells_puts_one_k_of_every_seed_in_a_task() -> None:
    """Without rewards a pooled task is one K across every pretrained state and variant (one stacked batch
    of 4 here, not 2); with rewards a (state, variant)'s cells stay together; budgets still split tasks."""
    from fsbench.cells import pool_cells, task_cost

    jobs = [(f"seed{s}", sorted(grid(("finetune",), TWO_VARIANTS, SHOTS, 2), key=str)) for s in range(2)]
    jobs = [(name, [k for k in keys if k.seed == s]) for s, (name, keys) in enumerate(jobs)]
    every = {(name, k) for name, keys in jobs for k in keys}
    nbytes = dict.fromkeys(SHOTS, 1)
    tasks = pool_cells(jobs, by_shots=True, cell_bytes=nbytes)
    assert len(tasks) == len(SHOTS)
    for task in tasks:
        keys = [k for _, ks in task for k in ks]
        assert len(keys) == 4 and len({k.shots for k in keys}) == 1 and {name for name, _ in task} == {"seed0", "seed1"}
        assert all(k.seed == int(name[-1]) for name, ks in task for k in ks)
    assert {(name, k) for task in tasks for name, ks in task for k in ks} == every
    assert [len(t) for t in pool_cells(jobs, by_shots=True, cell_bytes=nbytes, max_cells=3)] == [2, 1] * len(SHOTS)
    with_rewards = pool_cells(jobs, by_shots=False, cell_bytes=nbytes, max_cells=6)
    assert {(name, k) for task in with_rewards for name, ks in task for k in ks} == every
    for task in with_rewards:  # whole (state, variant) pieces: every K of a variant in the task that has it
        for name, ks in task:
            for v in {k.variant for k in ks}:
                assert sorted(k.shots for k in ks if k.variant == v) == list(SHOTS)
    assert task_cost(k for _, ks in tasks[-1] for k in ks) == 4 * (SHOTS[-1] + 1)


def test_pooled_seeds_store_the_one_task_numbers(built_tiny: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two seeds of Fine-Tuning are pooled into tasks of one K (both seeds' pretrained states in one
    batch); the stored numbers are bitwise those of the one-cell path, each cell with its own data hash."""
    from fsbench import runner

    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path / "home"))
    seen: list[Any] = []
    original = runner.pool_cells

    def spy(*args: Any, **kw: Any) -> Any:  # the driver's planning of the tasks (the tasks run in workers)
        seen.extend(original(*args, **kw))
        return seen[-len(SHOTS):]

    pooled = tmp_path / "pooled.sqlite"
    monkeypatch.setattr(runner, "pool_cells", spy)
    summary = run(config(built_tiny.root, pooled, ("finetune",), seeds=2), progress=False)
    monkeypatch.undo()
    with ResultsStore(pooled, create=False) as store:
        assert (summary["ok"], summary["error"]) == (12, 0), [c.error for c in store.cells()][:2]
    assert [len(task) for task in seen] == [2] * len(SHOTS)  # one task per K, both seeds in each
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path / "home"))
    one = tmp_path / "one.sqlite"
    summary = run(config(built_tiny.root, one, ("finetune",), seeds=2, batch=False), progress=False)
    assert (summary["ok"], summary["error"]) == (12, 0)
    assert _stored(pooled) == _stored(one)
    with ResultsStore(pooled, create=False) as a, ResultsStore(one, create=False) as b:
        assert {c.key: c.data_hash for c in a.cells()} == {c.key: c.data_hash for c in b.cells()}


class _Faulty(FineTuning):
    """Fine-Tuning whose batched path breaks: ``adapt_batch`` raises when a batch holds a 2-shot support,
    ``adapt`` refuses 2-shot supports too, and ``predict`` returns a wrong shape once adapted on 1 shot."""

    shots = -1

    def adapt(self, support: Any) -> None:
        if support.shots == 2:
            raise RuntimeError("faulty refuses 2-shot supports")
        super().adapt(support)
        self.shots = support.shots

    @classmethod
    def adapt_batch(cls, methods: Any, supports: Any) -> None:
        if any(s.shots == 2 for s in supports):
            raise RuntimeError("the whole batch fails")
        super().adapt_batch(methods, supports)
        for m, s in zip(methods, supports, strict=True):
            m.shots = s.shots

    def predict(self, obs: np.ndarray) -> np.ndarray:
        out = super().predict(obs)
        return out[:, :1] if self.shots == 1 else out

    @classmethod
    def predict_batch(cls, methods: Any, obs: Any) -> list[np.ndarray]:
        return [m.predict(o) for m, o in zip(methods, obs, strict=True)]


def test_a_failing_batch_fails_only_its_own_cells(built_tiny: Any, tmp_path: Path) -> None:
    """A batch that raises is redone one cell at a time on fresh copies: each error lands on its own
    cell, with the one-task path's message, and the other cells keep their one-task numbers."""
    import torch

    from fsbench import pretrain_cache
    from fsbench.batched import batch_adaptable
    from fsbench.method import method_config
    from fsbench.runner import evaluate_cells, fold_of, plan, pretrain_method

    assert batch_adaptable(_Faulty)
    method = _Faulty(method_config(_Faulty, {"adapt_epochs": "2"}))
    job = plan(SUITE, config(built_tiny.root, tmp_path / "x.sqlite", ("faulty",), TWO_VARIANTS),
               {"faulty": (_Faulty, "f" * 16)})[0]
    keys = [CellKey("faulty", "tiny", "Hopper", fold_of(SUITE, v), v.split("/", 1)[1], k, 0)
            for v in job.variants for k in SHOTS]
    threads = torch.get_num_threads()
    try:
        pretrain_method(method, job, Store(SUITE, built_tiny.root), "cpu", tmp_path / "d")
        entry = pretrain_cache.save(tmp_path / "entry.pkl", method, name="faulty", config_hash="f" * 16, device="cpu")
        got = {b: evaluate_cells(job, keys, str(entry), "tiny", str(built_tiny.root), run_id="r", batch=b)
               for b in (True, False)}
    finally:
        torch.set_num_threads(threads)
    for batched, alone in zip(got[True], got[False], strict=True):
        assert (batched.key, batched.status, batched.query_loss) == (alone.key, alone.status, alone.query_loss)
        assert batched.run_id == "r" and batched.config_hash == "f" * 16
        if batched.key.shots == 0:
            assert batched.status == "ok" and batched.query_loss is not None
        elif batched.key.shots == 1:
            assert batched.status == "error" and "predict returned shape" in (batched.error or "")
        else:
            assert batched.status == "error" and "faulty refuses 2-shot supports" in (batched.error or "")
            assert "the whole batch fails" not in (batched.error or "")


@pytest.mark.xdist_group("ray")
def test_ray_backend_gives_the_same_losses(reference: Path, built_tiny: Any, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    results = tmp_path / "ray.sqlite"
    args = run_args(built_tiny.root, results, "finetune")
    args[args.index("--workers") + 1] = "2"
    proc = cli_subprocess([*args, "--backend", "ray"], tmp_path, {"FSBENCH_HOME": str(tmp_path / "home")}, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert losses(results) == losses(reference)


# ------------------------------------------------------------------------------------------ user errors


@pytest.fixture
def empty_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path / "empty-home"))
    return tmp_path


@pytest.mark.parametrize(("option", "value", "suggestion"), [
    ("--method", "fintune", "Did you mean 'finetune'"),
    ("--envs", "Hoper", "Did you mean 'Hopper'"),
    ("--variants", "massinc-200-torsogem", "Did you mean 'Hopper/massinc-200-torsogeom'"),
    ("--suite", "tinyy", "Did you mean 'tiny'"),
])
def test_unknown_names_suggest_the_closest(empty_home: Path, capsys: pytest.CaptureFixture[str], option: str,
                                           value: str, suggestion: str) -> None:
    args = {"--method": "finetune", "--suite": "tiny", "--results": str(empty_home / "r.sqlite"), option: value}
    code, _, err = cli(capsys, "run", *[x for kv in args.items() for x in kv])
    assert code == 2
    assert err.startswith("Error: unknown") and suggestion in err and "Traceback" not in err
    assert not (empty_home / "r.sqlite").exists()


def test_missing_data_names_the_build_command(empty_home: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = empty_home / "r.sqlite"
    with pytest.raises(DataError) as info:
        run(RunConfig(methods=("finetune",), suite="tiny", shots=(0,), seeds=1, results=results), progress=False)
    assert info.value.rebuild == "fsbench data build --suite tiny"
    # the variants are named (a missing base policy fails only the methods that read it, in pretraining)
    assert "Hopper/massinc-200-torsogeom" in str(info.value) and "nor trajectories" in str(info.value)
    code, _, err = cli(capsys, "run", "--method", "finetune", "--suite", "tiny", "--results", str(results))
    assert code == 2 and "`fsbench data build --suite tiny`" in err
    assert not results.exists()  # nothing recorded for a run that could not start


def test_pretraining_progress_reports_are_shown_throttled_and_read_as_json_only(tmp_path: Path) -> None:
    """What ``fsbench run`` prints beside its pretraining bar: the latest report of each unfinished job
    that wrote one; reports are throttled to one a second (the last always lands) and a malformed file
    is ignored, never executed or raised."""
    from fsbench.method import PROGRESS_FILE, PretrainContext, read_progress, write_progress
    from fsbench.runner import PretrainJob, pretrain_progress

    dirs = [tmp_path / name for name in ("a", "b", "c")]
    for d in dirs:
        d.mkdir()
    ctx = PretrainContext(suite="mini", env="Hopper", base_env_id="x", fold="mass", seed=0, device="cpu",
                          cache_dir=dirs[0], observation_space=None, action_space=None,  # type: ignore[arg-type]
                          _base_policy=lambda: None, _training_tasks=list)
    ctx.report_progress(100, 8000, "val 0.0500")
    ctx.report_progress(200, 8000, "val 0.0400")  # within the second: dropped
    assert read_progress(dirs[0]) == (100, 8000, "val 0.0500")
    ctx.report_progress(8000, 8000, "val 0.0200")  # the last one always lands
    assert read_progress(dirs[0]) == (8000, 8000, "val 0.0200")
    (dirs[1] / PROGRESS_FILE).write_text('{"done": "__import__(\'os\')", "total": 1, "note": ""}')
    assert read_progress(dirs[1]) is None and read_progress(dirs[2]) is None
    jobs = [PretrainJob(method="maml", env="Hopper", fold=f, seed=s, config_hash="h", variants=(), train_variants=())
            for f, s in (("mass", 0), ("joint", 1), ("length", 2))]
    assert pretrain_progress(jobs, dirs, finished=set()) == "Hopper/mass s0 8000/8000 val 0.0200"
    assert pretrain_progress(jobs, dirs, finished={0}) == ""
    write_progress(dirs[2], 7, None, "epoch")
    assert pretrain_progress(jobs, dirs, finished=set()) == "Hopper/mass s0 8000/8000 val 0.0200; Hopper/length s2 7 epoch"


def test_the_cells_bar_fills_by_task_cost_and_counts_the_stored_cells() -> None:
    """The pooled tasks finish in uneven chunks (largest first), so the bar advances by each task's cost."""
    from fsbench.runner import _CellsBar

    bar = _CellsBar(True, [51 * 12, 2 * 12, 11 * 9], 33)
    bar.task_done(0, 12)
    assert bar.tqdm is not None and bar.tqdm.n == 612 and bar.tqdm.total == 612 + 24 + 99
    assert bar.tqdm.desc == "cells 12/33"
    bar.task_done(2, 9)
    assert bar.tqdm.n == 711 and bar.tqdm.desc == "cells 21/33"
    bar.close()
    quiet = _CellsBar(False, [3], 1)
    quiet.task_done(0, 1)
    quiet.close()
    assert quiet.tqdm is None and quiet.done == 1
