"""Tests of the SQLite results store: schema, uniqueness, resume keys, exports and crash safety.

The kill test writes from a subprocess killed with SIGKILL mid-loop, the failure a runner really meets.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from fsbench.errors import DataError
from fsbench.results import (
    APPLICATION_ID,
    SCHEMA_VERSION,
    CellKey,
    CellResult,
    ResultsStore,
    RunRecord,
    config_hash,
)


def make_run(run_id: str = "", method: str = "finetune", config: dict | None = None) -> RunRecord:
    config = {"lr": 1e-3, "steps": 10} if config is None else config
    return RunRecord(
        run_id=run_id,
        fsbench_version="0.1.0",
        git_commit="abc123",
        method=method,
        method_config=config,
        config_hash=config_hash(config),
        suite="tiny",
        manifest_hash="m" * 16,
        package_versions={"torch": "2.3.0", "numpy": "1.26"},
        device="cpu",
        command="fsbench run --method finetune --suite tiny",
    )


def make_key(i: int = 0, method: str = "finetune", shots: int = 10, seed: int = 0) -> CellKey:
    return CellKey(method, "tiny", "Hopper", "mass", f"massinc-{100 + i}-torsogeom", shots, seed)


def make_cell(key: CellKey, run_id: str, loss: float = 0.5, status: str = "ok") -> CellResult:
    if status == "error":
        return CellResult(key, "error", run_id, error="RuntimeError: boom", started_at="t0", finished_at="t1")
    return CellResult(
        key,
        "ok",
        run_id,
        query_loss=loss,
        adapt_time_s=1.5,
        reward=100.0,
        target_reward=200.0,
        normalized_reward=0.5,
        started_at="2024-01-01T00:00:00+00:00",
        finished_at="2024-01-01T00:00:01+00:00",
    )


@pytest.fixture
def store(tmp_path: Path):
    with ResultsStore(tmp_path / "results.sqlite") as s:
        yield s


def test_schema_pragmas(store: ResultsStore) -> None:
    conn = sqlite3.connect(store.path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    assert conn.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"runs", "cells"} <= tables
    conn.close()


def test_run_and_cell_roundtrip(store: ResultsStore) -> None:
    run = make_run()
    run_id = store.start_run(run)
    assert run_id
    got = store.run(run_id)
    assert got.method_config == run.method_config and got.package_versions == run.package_versions
    assert got.started_at is not None and got.finished_at is None
    assert replace(got, started_at=None) == replace(run, run_id=run_id)
    store.finish_run(run_id)
    assert store.runs()[0].finished_at is not None

    cell = make_cell(make_key(), run_id, loss=0.125)
    store.record(cell)
    [back] = store.cells()
    assert back == replace(cell, config_hash=run.config_hash)
    assert CellResult.from_dict(back.to_dict()) == back
    assert CellKey.from_dict(back.key.to_dict()) == back.key
    assert RunRecord.from_dict(got.to_dict()) == got

    err = make_cell(make_key(1), run_id, status="error")
    store.record(err)
    [back_err] = store.cells(status="error")
    assert back_err.error == "RuntimeError: boom" and back_err.query_loss is None and back_err.reward is None


def test_reopen_keeps_data(tmp_path: Path) -> None:
    path = tmp_path / "r.sqlite"
    with ResultsStore(path) as s:
        rid = s.start_run(make_run("run-1"))
        s.record(make_cell(make_key(), rid))
    with ResultsStore(path, create=False) as s:
        assert len(s.cells()) == 1 and s.runs()[0].run_id == "run-1"


def test_duplicate_run_id_rejected(store: ResultsStore) -> None:
    store.start_run(make_run("run-1"))
    with pytest.raises(ValueError, match="already exists"):
        store.start_run(make_run("run-1"))


def test_cell_for_unknown_run_rejected(store: ResultsStore) -> None:
    with pytest.raises(KeyError, match="never started"):
        store.record(make_cell(make_key(), "nope"))


def test_unique_key_replaces(store: ResultsStore) -> None:
    r1 = store.start_run(make_run("r1"))
    r2 = store.start_run(make_run("r2"))
    key = make_key()
    store.record(make_cell(key, r1, status="error"))
    store.record(make_cell(key, r2, loss=0.25))  # the retry of a failed cell
    [cell] = store.cells()
    assert cell.status == "ok" and cell.query_loss == 0.25 and cell.run_id == "r2" and cell.error is None
    store.record(make_cell(key, r2, loss=0.75))  # --force
    assert [c.query_loss for c in store.cells()] == [0.75]


def test_other_config_is_other_cell(store: ResultsStore) -> None:
    r1 = store.start_run(make_run("r1", config={"lr": 1e-3}))
    r2 = store.start_run(make_run("r2", config={"lr": 1e-2}))
    key = make_key()
    store.record(make_cell(key, r1, loss=0.1))
    store.record(make_cell(key, r2, loss=0.2))
    cells = store.cells()
    assert len(cells) == 2
    assert {c.config_hash for c in cells} == {config_hash({"lr": 1e-3}), config_hash({"lr": 1e-2})}


def test_config_hash_is_order_independent() -> None:
    assert config_hash({"a": 1, "b": [1, 2]}) == config_hash({"b": [1, 2], "a": 1})
    assert config_hash({"a": 1}) != config_hash({"a": 2})


def test_done_keys_excludes_errors_and_other_configs(store: ResultsStore) -> None:
    run = make_run("r1")
    other = make_run("r2", config={"lr": 0.5})
    store.start_run(run)
    store.start_run(other)
    ok_keys = {make_key(i) for i in range(3)}
    for k in ok_keys:
        store.record(make_cell(k, "r1"))
    store.record(make_cell(make_key(9), "r1", status="error"))
    store.record(make_cell(make_key(7), "r2"))
    store.record(make_cell(make_key(5, method="other"), "r1"))
    assert store.done_keys("finetune", run.config_hash) == ok_keys
    assert store.done_keys("finetune", other.config_hash) == {make_key(7)}
    assert store.done_keys("finetune", "no-such-hash") == set()


def test_cells_filters(store: ResultsStore) -> None:
    store.start_run(make_run("r1"))
    store.record(make_cell(make_key(0), "r1"))
    store.record(make_cell(replace(make_key(1), env="Walker2d", suite="mini"), "r1"))
    store.record(make_cell(make_key(2, method="zero"), "r1", status="error"))
    assert len(store.cells()) == 3
    assert [c.key.env for c in store.cells(env="Walker2d")] == ["Walker2d"]
    assert len(store.cells(suite="tiny")) == 2
    assert [c.key.method for c in store.cells(status="error")] == ["zero"]
    assert len(store.cells(method="finetune", status="ok")) == 2
    assert store.count() == 3 and store.count(status="ok") == 2


def test_concurrent_writers(tmp_path: Path) -> None:
    """Several connections (as several processes would) write at once; nothing is lost or locked out."""
    path = tmp_path / "r.sqlite"
    with ResultsStore(path) as s:
        s.start_run(make_run("r1"))
    errors: list[BaseException] = []

    def writer(w: int) -> None:
        try:
            with ResultsStore(path) as s:
                for i in range(40):
                    s.record(make_cell(make_key(i, seed=w), "r1", loss=float(i)))
                    if i % 10 == 0:
                        s.cells()  # interleave reads
        except BaseException as exc:  # noqa: BLE001 - surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(w,)) for w in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    with ResultsStore(path) as s:
        assert s.count() == 160
        assert {c.key.seed for c in s.cells()} == {0, 1, 2, 3}


_KILLED_WRITER = textwrap.dedent(
    """
    import sys
    from fsbench.results import CellKey, CellResult, ResultsStore, RunRecord
    store = ResultsStore(sys.argv[1])
    store.start_run(RunRecord("r1", "0.1.0", None, "finetune", {}, "h", "tiny", "m", {}, "cpu", "cmd"))
    for i in range(100_000):
        key = CellKey("finetune", "tiny", "Hopper", "mass", f"v{i}", 10, i)
        store.record(CellResult(key, "ok", "r1", query_loss=i / 7, adapt_time_s=float(i), reward=float(2 * i),
                                target_reward=1.0, normalized_reward=float(2 * i), error="x" * 2000,
                                started_at=str(i), finished_at=str(i + 1)))
        if i == 20:
            print("started", flush=True)
    print("finished", flush=True)
    """
)


def test_sigkill_mid_write_leaves_consistent_db(tmp_path: Path) -> None:
    """A writer killed with SIGKILL leaves a DB that opens, with only whole rows, numbered 0..n-1."""
    path = tmp_path / "r.sqlite"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "started"
        time.sleep(0.15)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL

    with ResultsStore(path, create=False) as s:
        assert sqlite3.connect(path).execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        cells = s.cells()
        n = len(cells)
        assert 20 < n < 100_000
        assert sorted(c.key.seed for c in cells) == list(range(n))  # no gaps: transactions commit in order
        for c in cells:
            i = c.key.seed
            assert c.key.variant == f"v{i}" and c.status == "ok" and c.config_hash == "h"
            assert c.query_loss == pytest.approx(i / 7) and c.adapt_time_s == i and c.reward == 2 * i
            assert c.target_reward == 1.0 and c.normalized_reward == 2 * i
            assert c.error == "x" * 2000 and c.started_at == str(i) and c.finished_at == str(i + 1)
        # still writable after the crash
        s.record(make_cell(make_key(), "r1"))
        assert s.count() == n + 1


@pytest.mark.parametrize(
    "content",
    [b"this is a text file, not a database\n" * 20, bytes(range(256)) * 16],
    ids=["text", "random-bytes"],
)
def test_not_a_database_raises_data_error(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "bogus.sqlite"
    path.write_bytes(content)
    for create in (True, False):
        with pytest.raises(DataError, match="not an fsbench results database") as info:
            ResultsStore(path, create=create)
        assert str(path) in str(info.value)
    assert path.read_bytes() == content  # left untouched


def test_foreign_sqlite_raises_data_error(tmp_path: Path) -> None:
    path = tmp_path / "other.sqlite"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE t (x)")
    conn.commit()
    conn.close()
    with pytest.raises(DataError, match="other tables") as info:
        ResultsStore(path)
    assert str(path) in str(info.value)


def test_newer_schema_raises_data_error(tmp_path: Path) -> None:
    path = tmp_path / "r.sqlite"
    ResultsStore(path).close()
    conn = sqlite3.connect(path)
    conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    conn.close()
    with pytest.raises(DataError, match="upgrade fsbench"):
        ResultsStore(path)


def test_missing_file_without_create(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not found") as info:
        ResultsStore(tmp_path / "missing.sqlite", create=False)
    assert "missing.sqlite" in str(info.value)
    assert not (tmp_path / "missing.sqlite").exists()


def test_exports_complete(store: ResultsStore, tmp_path: Path) -> None:
    run = make_run("r1")
    store.start_run(run)
    store.record(make_cell(make_key(0), "r1", loss=0.25))
    store.record(make_cell(make_key(1), "r1", status="error"))

    data = json.loads(store.export_json(tmp_path / "out.json").read_text())
    assert data["schema_version"] == SCHEMA_VERSION
    assert [r["run_id"] for r in data["runs"]] == ["r1"]
    assert data["runs"][0]["method_config"] == run.method_config
    assert len(data["cells"]) == 2
    row = data["cells"][0]
    assert row["query_loss"] == 0.25 and row["variant"] == "massinc-100-torsogeom" and row["shots"] == 10
    assert row["run_command"] == run.command and row["run_git_commit"] == "abc123"
    assert row["run_manifest_hash"] == run.manifest_hash and row["config_hash"] == run.config_hash
    assert json.loads(row["run_package_versions"]) == run.package_versions
    assert [CellResult.from_dict(r) for r in data["cells"]] == store.cells()

    with store.export_csv(tmp_path / "out.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2
    assert rows[0]["query_loss"] == "0.25" and rows[0]["run_device"] == "cpu"
    assert rows[1]["status"] == "error" and rows[1]["query_loss"] == "" and rows[1]["error"] == "RuntimeError: boom"
    assert [CellResult.from_dict(r) for r in rows] == store.cells()


_SCHEMA_V1_CELLS = """
CREATE TABLE runs (run_id TEXT PRIMARY KEY, fsbench_version TEXT NOT NULL, git_commit TEXT, method TEXT NOT NULL,
    method_config TEXT NOT NULL, config_hash TEXT NOT NULL, suite TEXT NOT NULL, manifest_hash TEXT NOT NULL,
    package_versions TEXT NOT NULL, device TEXT NOT NULL, command TEXT NOT NULL, started_at TEXT, finished_at TEXT);
CREATE TABLE cells (id INTEGER PRIMARY KEY, method TEXT NOT NULL, suite TEXT NOT NULL, env TEXT NOT NULL,
    fold TEXT NOT NULL, variant TEXT NOT NULL, shots INTEGER NOT NULL, seed INTEGER NOT NULL,
    config_hash TEXT NOT NULL, status TEXT NOT NULL CHECK (status IN ('ok', 'error')), query_loss REAL,
    adapt_time_s REAL, reward REAL, target_reward REAL, normalized_reward REAL, error TEXT,
    run_id TEXT NOT NULL REFERENCES runs(run_id), started_at TEXT, finished_at TEXT,
    UNIQUE (method, suite, env, fold, variant, shots, seed, config_hash));
INSERT INTO runs VALUES ('r1', '0.1.0', 'abc', 'finetune', '{}', 'h', 'tiny', 'm', '{}', 'cpu', 'cmd', NULL, NULL);
INSERT INTO cells (method, suite, env, fold, variant, shots, seed, config_hash, status, query_loss, run_id)
    VALUES ('finetune', 'tiny', 'Hopper', 'mass', 'v0', 10, 0, 'h', 'ok', 0.25, 'r1');
"""


def test_schema_1_store_is_migrated_in_place(tmp_path: Path) -> None:
    """A store written by schema 1 opens, is upgraded (through 2 to 3), keeps its cells (without per-trajectory
    losses or data hash: they count as done, as before)."""
    path = tmp_path / "old.sqlite"
    conn = sqlite3.connect(path)
    conn.executescript(_SCHEMA_V1_CELLS)
    conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
    conn.execute("PRAGMA user_version = 1")
    conn.commit()
    conn.close()
    with ResultsStore(path, create=False) as s:
        assert s.schema_version == SCHEMA_VERSION == 3
        [old] = s.cells()
        assert old.query_loss == 0.25 and old.trajectory_losses is None and old.zero_action_loss is None
        assert old.data_hash is None and s.done_data("finetune", "h") == {old.key: None}
        assert old.normalized_query_loss is None
        new = replace(old, key=replace(old.key, seed=1), zero_action_loss=0.5, random_reward=-3.0, reward=50.0,
                      target_reward=100.0, trajectory_losses=(0.2, 0.3), trajectory_zero_losses=(0.4, 0.6),
                      data_hash="d" * 64)
        s.record(new)
    with ResultsStore(path, create=False) as s:  # reopening does not migrate twice
        cells = s.cells()
        assert cells[1] == new and cells[1].normalized_query_loss == 0.5 and cells[1].data_hash == "d" * 64
        assert cells[1].normalized_return == pytest.approx((50 + 3) / (100 + 3))
        [_, row] = s.export_rows()
        assert row["trajectory_losses"] == [0.2, 0.3]  # a JSON array in exports, not JSON text


def test_trajectory_losses_roundtrip_exports(store: ResultsStore, tmp_path: Path) -> None:
    store.start_run(make_run("r1"))
    cell = replace(make_cell(make_key(), "r1"), trajectory_losses=[0.1, 1 / 3], trajectory_zero_losses=(0.5, 0.25),
                   zero_action_loss=0.375)
    assert cell.trajectory_losses == (0.1, 1 / 3)  # lists become tuples: cells stay hashable
    store.record(cell)
    [back] = store.cells()
    assert back.trajectory_losses == (0.1, 1 / 3) and back.trajectory_zero_losses == (0.5, 0.25)
    data = json.loads(store.export_json(tmp_path / "out.json").read_text())
    assert data["cells"][0]["trajectory_losses"] == [0.1, 1 / 3]
    assert [CellResult.from_dict(r) for r in data["cells"]] == store.cells()
    with store.export_csv(tmp_path / "out.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [CellResult.from_dict(r) for r in rows] == store.cells()


def _piece(path: Path, losses: dict[int, float], errors: tuple[int, ...] = (), run_id: str = "") -> str:
    """A results store at ``path`` with one run and cells ``i -> loss`` (``errors``: error cells)."""
    with ResultsStore(path) as s:
        rid = s.start_run(make_run(run_id))
        for i, loss in losses.items():
            s.record(make_cell(make_key(i), rid, loss, "error" if i in errors else "ok"))
        s.finish_run(rid)
    return rid


def test_merge_folds_pieces_into_one_store_through_cells_json(tmp_path: Path) -> None:
    """Two pieces of a grid, one shipped as a cells.json (written by ``fsbench merge``), merge into one
    store whose cells equal the pieces' own, with their runs; merging again adds nothing."""
    from fsbench.cli import cli

    a, b, js, dest = tmp_path / "a.sqlite", tmp_path / "b.sqlite", tmp_path / "b.json", tmp_path / "all.sqlite"
    _piece(a, {0: 0.1, 1: 0.2})
    _piece(b, {2: 0.3, 3: 0.4})
    cli.main(args=["merge", str(b), "--into", str(js)], standalone_mode=False)
    assert json.loads(js.read_text())["format"] and len(json.loads(js.read_text())["cells"]) == 2
    cli.main(args=["merge", str(a), str(js), "--into", str(dest)], standalone_mode=False)
    with ResultsStore(a) as sa, ResultsStore(b) as sb, ResultsStore(dest) as sd:
        assert sd.cells() == sorted(sa.cells() + sb.cells(), key=lambda c: c.key.variant)
        assert {r.run_id for r in sd.runs()} == {r.run_id for r in sa.runs() + sb.runs()}
        again = sd.merge(sb.cells(), sb.runs())
    assert (again.added, again.identical, again.runs) == (0, 2, 0)


def test_merge_replaces_error_cells_and_refuses_conflicts(tmp_path: Path) -> None:
    """An error cell is replaced by the same cell finished elsewhere; two different finished results for
    one cell, or two records under one run id, are refused and nothing is written."""
    dest, retry, other = tmp_path / "dest.sqlite", tmp_path / "retry.sqlite", tmp_path / "other.sqlite"
    _piece(dest, {0: 0.1, 1: 0.2}, errors=(1,))
    _piece(retry, {1: 0.25})
    _piece(other, {0: 0.9, 5: 0.5})
    with ResultsStore(dest) as sd, ResultsStore(retry) as sr, ResultsStore(other) as so:
        done = sd.merge(sr.cells(), sr.runs())
        assert (done.added, done.replaced) == (0, 1)
        assert {c.key.variant: (c.status, c.query_loss) for c in sd.cells()} == \
            {"massinc-100-torsogeom": ("ok", 0.1), "massinc-101-torsogeom": ("ok", 0.25)}
        before = sd.cells()
        with pytest.raises(DataError, match="conflicting results"):
            sd.merge(so.cells(), so.runs())
        assert sd.cells() == before  # the new cell 5 of the refused piece is not written either
        run = sr.runs()[0]
        with pytest.raises(DataError, match="another record"):
            sd.merge(sr.cells(), [replace(run, command="something else")])
