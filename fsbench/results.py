"""The results store: one SQLite file holding every evaluated cell and the run that produced it.

The runner writes each cell in its own transaction so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import csv
import json
import sqlite3
import uuid
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from datetime import UTC, datetime
from os import PathLike
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Self

from fsbench.errors import DataError
from fsbench.provenance import sha256_json, utc_now

SCHEMA_VERSION = 3
"""``PRAGMA user_version`` of the schema this module writes; bump it and add a migration on change.

Version 2 added, per cell, the zero-action loss, the random-policy return and the per-trajectory
query losses (:data:`DETAIL_FIELDS`); a version-1 store is upgraded in place when opened (its old
cells simply have none of them, and :mod:`fsbench.stats` falls back to cell-level statistics).
Version 3 added the cell's :attr:`CellResult.data_hash` (the data its pretraining and evaluation
read), so a resumed run recomputes a cell whose data changed instead of keeping it; cells of older
stores have none and count as done, as they did before."""

APPLICATION_ID = 0x46534248  # "FSBH"
"""``PRAGMA application_id`` marking a SQLite file as an fsbench results store."""

BUSY_TIMEOUT_MS = 30_000
"""How long a writer waits for another process's write lock before giving up."""

Status = Literal["ok", "error"]
STATUSES: tuple[str, ...] = ("ok", "error")

KEY_FIELDS: tuple[str, ...] = ("method", "suite", "env", "fold", "variant", "shots", "seed")
METRIC_FIELDS: tuple[str, ...] = ("query_loss", "adapt_time_s", "reward", "target_reward", "normalized_reward")
DETAIL_FIELDS: tuple[str, ...] = ("zero_action_loss", "random_reward", "trajectory_losses", "trajectory_zero_losses")
"""Schema-2 columns: what normalised scores and trajectory-level statistics need (see :class:`CellResult`)."""
LIST_FIELDS: tuple[str, ...] = ("trajectory_losses", "trajectory_zero_losses")
"""Detail fields holding one float per query trajectory, stored as a JSON array."""


def config_hash(config: Mapping[str, Any]) -> str:
    """A stable hash of a method configuration (canonical JSON, SHA-256, first 16 hex digits).

    Cells are unique per method *and* configuration, so two configurations of one method never
    overwrite each other; the hash must not depend on key order, hence the canonical JSON
    (:func:`fsbench.provenance.sha256_json`).
    """
    return sha256_json(dict(config))[:16]


def new_run_id() -> str:
    """A fresh run id (sortable by time: UTC timestamp then random suffix)."""
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ") + "-" + uuid.uuid4().hex[:8]


@dataclass(frozen=True, order=True)
class CellKey:
    """One point of the evaluation grid: which method is adapted to which variant with how many shots."""

    method: str
    suite: str
    env: str
    fold: str
    """The held-out variant category ("mass", "joint", "length", "friction")."""
    variant: str
    shots: int
    seed: int

    def to_dict(self) -> dict[str, Any]:
        """The key as a plain JSON-able dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CellKey:
        """Inverse of :meth:`to_dict`; extra keys (e.g. a whole result row) are ignored."""
        return cls(
            method=str(data["method"]),
            suite=str(data["suite"]),
            env=str(data["env"]),
            fold=str(data["fold"]),
            variant=str(data["variant"]),
            shots=int(data["shots"]),
            seed=int(data["seed"]),
        )


@dataclass(frozen=True)
class CellResult:
    """The outcome of one cell: its metrics when ``status == "ok"``, the error text otherwise.

    ``config_hash`` identifies the method configuration; left ``None`` it is taken from the run record
    named by ``run_id`` when the result is recorded, and the store always fills it in when reading.
    """

    key: CellKey
    status: Status
    run_id: str
    query_loss: float | None = None
    """MSE between the adapted policy's and the target's actions, over query steps and action dims."""
    adapt_time_s: float | None = None
    reward: float | None = None
    """Mean return of the adapted policy (``None`` when no evaluation episodes were run)."""
    target_reward: float | None = None
    """The target policy's return measured the same way as ``reward``."""
    normalized_reward: float | None = None
    """``reward / target_reward``."""
    error: str | None = None
    started_at: str | None = None
    finished_at: str | None = None
    config_hash: str | None = None
    zero_action_loss: float | None = None
    """MSE of the zero-action predictor on the same query: the floor :attr:`normalized_query_loss` divides by."""
    random_reward: float | None = None
    """Mean return of a uniform-random policy on the same reward blocks and reset seeds as ``reward``."""
    trajectory_losses: tuple[float, ...] | None = None
    """The query loss of each query trajectory (MSE over its steps and action dims), in ascending
    trajectory index order; ``query_loss`` is their mean. ``None`` for cells written before schema 2."""
    trajectory_zero_losses: tuple[float, ...] | None = None
    """The zero-action loss of each query trajectory, aligned with ``trajectory_losses``."""
    data_hash: str | None = None
    """:meth:`fsbench.store.Store.dataset_hash` of the units the cell's pretraining job read (the env's
    base, the evaluated variants, the training-fold variants): a run skips a finished cell only when
    this still matches, so e.g. a suite that gains training-only variants gets its fold methods'
    cells recomputed. ``None`` for cells recorded before schema 3 (kept as done, as before)."""

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, not {self.status!r}")
        for name in LIST_FIELDS:
            value = getattr(self, name)
            if value is not None and not isinstance(value, tuple):  # lists would make the frozen cell unhashable
                object.__setattr__(self, name, tuple(float(v) for v in value))

    @property
    def normalized_query_loss(self) -> float | None:
        """``query_loss / zero_action_loss``: 1 is the trivial zero-action predictor, 0 a perfect imitation."""
        if self.query_loss is None or not self.zero_action_loss:
            return None
        return self.query_loss / self.zero_action_loss

    @property
    def normalized_return(self) -> float | None:
        """D4RL's ``(reward - random_reward) / (target_reward - random_reward)``: 0 random, 1 the target."""
        if self.reward is None or self.target_reward is None or self.random_reward is None:
            return None
        span = self.target_reward - self.random_reward
        return (self.reward - self.random_reward) / span if span else None

    def to_dict(self) -> dict[str, Any]:
        """A flat dict: the key fields, then status, metrics, error, run id, timestamps and config hash."""
        data = self.key.to_dict()
        for f in fields(self):
            if f.name != "key":
                data[f.name] = getattr(self, f.name)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CellResult:
        """Inverse of :meth:`to_dict` (also accepts the rows of :meth:`ResultsStore.export_json`)."""

        def _float(name: str) -> float | None:
            value = data.get(name)
            return None if value is None or value == "" else float(value)

        def _str(name: str) -> str | None:
            value = data.get(name)
            return None if value is None or value == "" else str(value)

        def _floats(name: str) -> tuple[float, ...] | None:
            value = data.get(name)
            if value is None or value == "":
                return None
            return tuple(float(v) for v in (json.loads(value) if isinstance(value, str) else value))

        status = str(data["status"])
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, not {status!r}")
        return cls(
            key=CellKey.from_dict(data),
            status=status,  # type: ignore[arg-type]
            run_id=str(data["run_id"]),
            query_loss=_float("query_loss"),
            adapt_time_s=_float("adapt_time_s"),
            reward=_float("reward"),
            target_reward=_float("target_reward"),
            normalized_reward=_float("normalized_reward"),
            error=_str("error"),
            started_at=_str("started_at"),
            finished_at=_str("finished_at"),
            config_hash=_str("config_hash"),
            zero_action_loss=_float("zero_action_loss"),
            random_reward=_float("random_reward"),
            trajectory_losses=_floats("trajectory_losses"),
            trajectory_zero_losses=_floats("trajectory_zero_losses"),
            data_hash=_str("data_hash"),
        )


@dataclass(frozen=True)
class RunRecord:
    """Provenance of one ``fsbench run`` invocation: enough to reproduce and to audit its cells.

    ``run_id`` may be left empty: :meth:`ResultsStore.start_run` then assigns one.
    """

    run_id: str
    fsbench_version: str
    git_commit: str | None
    method: str
    method_config: dict[str, Any]
    config_hash: str
    suite: str
    manifest_hash: str
    """Hash of the dataset manifest the run read (identifies the policies and rollouts)."""
    package_versions: dict[str, str] = field(default_factory=dict)
    device: str = "cpu"
    command: str = ""
    """The exact command line, so a leaderboard can say how its numbers were produced."""
    started_at: str | None = None
    finished_at: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """The record as a plain JSON-able dict."""
        data = asdict(self)
        data["method_config"] = dict(self.method_config)
        data["package_versions"] = dict(self.package_versions)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RunRecord:
        """Inverse of :meth:`to_dict`; JSON strings are accepted for the two dict fields."""

        def _dict(value: Any) -> dict[str, Any]:
            if value is None or value == "":
                return {}
            return dict(json.loads(value)) if isinstance(value, str) else dict(value)

        return cls(
            run_id=str(data["run_id"]),
            fsbench_version=str(data["fsbench_version"]),
            git_commit=data.get("git_commit") or None,
            method=str(data["method"]),
            method_config=_dict(data.get("method_config")),
            config_hash=str(data["config_hash"]),
            suite=str(data["suite"]),
            manifest_hash=str(data["manifest_hash"]),
            package_versions=_dict(data.get("package_versions")),
            device=str(data.get("device") or ""),
            command=str(data.get("command") or ""),
            started_at=data.get("started_at") or None,
            finished_at=data.get("finished_at") or None,
        )


_SCHEMA = """
CREATE TABLE runs (
    run_id           TEXT PRIMARY KEY,
    fsbench_version  TEXT NOT NULL,
    git_commit       TEXT,
    method           TEXT NOT NULL,
    method_config    TEXT NOT NULL,
    config_hash      TEXT NOT NULL,
    suite            TEXT NOT NULL,
    manifest_hash    TEXT NOT NULL,
    package_versions TEXT NOT NULL,
    device           TEXT NOT NULL,
    command          TEXT NOT NULL,
    started_at       TEXT,
    finished_at      TEXT
);
CREATE TABLE cells (
    id                INTEGER PRIMARY KEY,
    method            TEXT NOT NULL,
    suite             TEXT NOT NULL,
    env               TEXT NOT NULL,
    fold              TEXT NOT NULL,
    variant           TEXT NOT NULL,
    shots             INTEGER NOT NULL,
    seed              INTEGER NOT NULL,
    config_hash       TEXT NOT NULL,
    status            TEXT NOT NULL CHECK (status IN ('ok', 'error')),
    query_loss        REAL,
    adapt_time_s      REAL,
    reward            REAL,
    target_reward     REAL,
    normalized_reward REAL,
    error             TEXT,
    run_id            TEXT NOT NULL REFERENCES runs(run_id),
    started_at        TEXT,
    finished_at       TEXT,
    zero_action_loss  REAL,
    random_reward     REAL,
    trajectory_losses TEXT,
    trajectory_zero_losses TEXT,
    data_hash         TEXT,
    UNIQUE (method, suite, env, fold, variant, shots, seed, config_hash)
);
CREATE INDEX cells_by_method ON cells (method, config_hash, status);
"""

_CELL_COLUMNS: tuple[str, ...] = (
    *KEY_FIELDS,
    "config_hash",
    "status",
    *METRIC_FIELDS,
    "error",
    "run_id",
    "started_at",
    "finished_at",
    *DETAIL_FIELDS,
    "data_hash",
)
_RUN_COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(RunRecord))
_EXPORT_RUN_COLUMNS: tuple[str, ...] = tuple(
    c for c in _RUN_COLUMNS if c not in ("run_id", "method", "config_hash", "suite")
)
"""Run columns joined into each exported cell row (the rest already are cell columns), prefixed ``run_``."""
_MIGRATIONS: dict[int, tuple[str, ...]] = {
    1: (
        "ALTER TABLE cells ADD COLUMN zero_action_loss REAL",
        "ALTER TABLE cells ADD COLUMN random_reward REAL",
        "ALTER TABLE cells ADD COLUMN trajectory_losses TEXT",
        "ALTER TABLE cells ADD COLUMN trajectory_zero_losses TEXT",
    ),
    2: ("ALTER TABLE cells ADD COLUMN data_hash TEXT",),
}
"""Statements that take a store from version ``v`` to ``v + 1`` (adding columns only: old rows stay as they are)."""


_ELSEWHERE = "pass another --results PATH"
_CORRUPT_FIX = ("restore it from a backup, or move it away and rerun (a new store recomputes the cells); "
                "`sqlite3 FILE .recover` may save what is left")


def sqlite_error(exc: sqlite3.Error, path: Path) -> DataError:
    """A one-line :class:`~fsbench.errors.DataError` for an SQLite failure on the store at ``path``:
    what is wrong with the file and how to fix it, told apart by SQLite's message."""
    text = " ".join(str(exc).split())
    low = text.lower()
    if "not a database" in low or "encrypted" in low:
        return DataError(f"not an fsbench results database ({text}); {_ELSEWHERE}, or move the file away", path)
    if "malformed" in low or "corrupt" in low:
        return DataError(f"the results database is corrupt ({text}); {_CORRUPT_FIX}", path)
    if "readonly" in low or "read-only" in low or "unable to open" in low or "permission" in low:
        return DataError(f"cannot write the results store ({text}): SQLite needs write access to the file and to its "
                         f"directory, also to read it (WAL mode keeps -wal and -shm files next to it); make them "
                         f"writable or {_ELSEWHERE}", path)
    if "locked" in low or "busy" in low:
        return DataError(f"the results store is locked by another process ({text}, waited {BUSY_TIMEOUT_MS // 1000} s); "
                         f"let it finish, or {_ELSEWHERE}", path)
    if "disk" in low or "full" in low:
        return DataError(f"could not write the results store ({text}); free disk space or {_ELSEWHERE}", path)
    return DataError(f"results database error ({text})", path)


@dataclass(frozen=True)
class MergeSummary:
    """What :meth:`ResultsStore.merge` did: cells added, error cells replaced by ok ones, identical
    cells skipped, runs added."""

    added: int
    replaced: int
    identical: int
    runs: int


class ResultsStore:
    """An fsbench results database (SQLite, WAL mode) that several processes may write at once.

    Every write is one ``BEGIN IMMEDIATE`` transaction: a process killed mid-write leaves either the
    whole row or nothing, and taking the write lock up front makes a busy writer wait ``busy_timeout``
    instead of failing on a read-to-write lock upgrade. ``synchronous=NORMAL`` in WAL mode survives a
    killed process (not a power cut for the very last commits), which is the failure a runner meets.
    """

    def __init__(self, path: str | PathLike[str], *, create: bool = True) -> None:
        """Open (or, with ``create``, create) the store at ``path``.

        Raises :class:`~fsbench.errors.DataError` naming the file when it is missing (``create=False``)
        or is not an fsbench results database, or was written by a newer fsbench.
        """
        self.path = Path(path)
        if not create and not self.path.is_file():
            raise DataError("results file not found", self.path)
        if self.path.is_dir():
            raise DataError(f"the results store is a directory; {_ELSEWHERE}", self.path)
        if self.path.parent and not self.path.parent.exists():
            if not create:
                raise DataError("results file not found", self.path)
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise DataError(f"cannot create the results directory {self.path.parent} ({exc.strerror or exc}); "
                                f"{_ELSEWHERE}", self.path) from exc
        try:
            self._conn = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_MS / 1000, isolation_level=None)
        except sqlite3.Error as exc:
            raise sqlite_error(exc, self.path) from exc
        self._conn.row_factory = sqlite3.Row
        try:
            self._setup(create)
        except sqlite3.DatabaseError as exc:
            self._conn.close()
            raise sqlite_error(exc, self.path) from exc
        except DataError:
            self._conn.close()
            raise

    # -- connection and schema ---------------------------------------------------------------

    def _setup(self, create: bool) -> None:
        """Check the file is ours (or empty), create the schema if needed and set the pragmas."""
        conn = self._conn
        conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        # Reading the header fails with "file is not a database" for any non-SQLite file.
        app_id, version = self._ids()
        if app_id == 0 and version == 0:
            if not create:
                what = "it is empty" if self._is_empty() else "it holds other tables"
                raise DataError(f"not an fsbench results database ({what})", self.path)
            with self._write():
                # Re-check under the write lock: another process may have created it meanwhile.
                app_id, version = self._ids()
                if app_id == 0 and version == 0:
                    if not self._is_empty():
                        raise DataError("not an fsbench results database (it holds other tables)", self.path)
                    # Statement by statement: executescript() would COMMIT the open transaction first.
                    for statement in _SCHEMA.split(";"):
                        if statement.strip():
                            conn.execute(statement)
                    conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
                    conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                    app_id, version = APPLICATION_ID, SCHEMA_VERSION
        if app_id != APPLICATION_ID:
            raise DataError("not an fsbench results database (wrong application id)", self.path)
        # A damaged page would otherwise surface as a traceback in the middle of a run or a leaderboard.
        problems = [str(r[0]) for r in conn.execute("PRAGMA quick_check").fetchall()]
        if problems != ["ok"]:
            raise DataError(f"the results database is corrupt ({' '.join(problems[0].split())}); {_CORRUPT_FIX}",
                            self.path)
        if version > SCHEMA_VERSION:
            raise DataError(
                f"results database has schema version {version}, this fsbench reads up to {SCHEMA_VERSION}; "
                "upgrade fsbench",
                self.path,
            )
        if version < SCHEMA_VERSION:
            self._migrate(version)
        if conn.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
            conn.execute("PRAGMA journal_mode = WAL")
        conn.execute("PRAGMA synchronous = NORMAL")
        conn.execute("PRAGMA foreign_keys = ON")

    def _migrate(self, version: int) -> None:
        """Upgrade an older store in place, in one transaction (another process may be doing the same)."""
        try:
            with self._write() as conn:
                version = self._ids()[1]
                while version < SCHEMA_VERSION:
                    for statement in _MIGRATIONS[version]:
                        conn.execute(statement)
                    version += 1
                conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except (sqlite3.OperationalError, DataError) as exc:  # _write turns SQLite's errors into DataError
            raise DataError(
                f"results database has schema version {version} and could not be upgraded to {SCHEMA_VERSION} "
                f"in place ({exc.__cause__ or exc}); copy it to a writable place and open the copy",
                self.path,
            ) from exc

    def _ids(self) -> tuple[int, int]:
        app_id = int(self._conn.execute("PRAGMA application_id").fetchone()[0])
        version = int(self._conn.execute("PRAGMA user_version").fetchone()[0])
        return app_id, version

    def _is_empty(self) -> bool:
        return self._conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0] == 0

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: committed whole on success, rolled back on any exception."""
        conn = self._conn
        try:
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
            except BaseException:
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")
        except sqlite3.IntegrityError:  # a constraint the caller turns into its own error
            raise
        except sqlite3.DatabaseError as exc:  # read-only, corrupt, locked, disk full: name the file and the fix
            raise sqlite_error(exc, self.path) from exc

    def close(self) -> None:
        """Close the connection (idempotent)."""
        if getattr(self, "_conn", None) is not None:
            self._conn.close()
            self._conn = None  # type: ignore[assignment]

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def schema_version(self) -> int:
        """The schema version of the open file (``PRAGMA user_version``)."""
        return int(self._conn.execute("PRAGMA user_version").fetchone()[0])

    # -- runs ----------------------------------------------------------------------------------

    def start_run(self, record: RunRecord) -> str:
        """Record a run's provenance and return its id (a fresh one when ``record.run_id`` is empty).

        ``started_at`` defaults to now. Starting a run id that exists is an error: ids are never reused.
        """
        if not record.run_id:
            record = replace(record, run_id=new_run_id())
        if record.started_at is None:
            record = replace(record, started_at=utc_now())
        try:
            with self._write() as conn:
                self._insert_run(conn, record)
        except sqlite3.IntegrityError as exc:
            raise ValueError(f"run id {record.run_id!r} already exists in {self.path}") from exc
        return record.run_id

    @staticmethod
    def _insert_run(conn: sqlite3.Connection, record: RunRecord) -> None:
        row = record.to_dict()
        row["method_config"] = json.dumps(row["method_config"], sort_keys=True, default=str)
        row["package_versions"] = json.dumps(row["package_versions"], sort_keys=True)
        conn.execute(f"INSERT INTO runs ({', '.join(_RUN_COLUMNS)}) VALUES ({', '.join(f':{c}' for c in _RUN_COLUMNS)})",
                     row)

    def finish_run(self, run_id: str, finished_at: str | None = None) -> None:
        """Stamp a run's end time (now by default)."""
        with self._write() as conn:
            cur = conn.execute("UPDATE runs SET finished_at = ? WHERE run_id = ?", (finished_at or utc_now(), run_id))
            if cur.rowcount == 0:
                raise KeyError(f"no run {run_id!r} in {self.path}")

    def runs(self) -> list[RunRecord]:
        """Every run record, oldest first."""
        rows = self._conn.execute("SELECT * FROM runs ORDER BY started_at, run_id").fetchall()
        return [RunRecord.from_dict(dict(r)) for r in rows]

    def run(self, run_id: str) -> RunRecord:
        """One run record by id (``KeyError`` when absent)."""
        row = self._conn.execute("SELECT * FROM runs WHERE run_id = ?", (run_id,)).fetchone()
        if row is None:
            raise KeyError(f"no run {run_id!r} in {self.path}")
        return RunRecord.from_dict(dict(row))

    # -- cells ---------------------------------------------------------------------------------

    def record(self, result: CellResult) -> None:
        """Write one cell in one transaction, replacing any row with the same key and config hash.

        Replacing is what lets a rerun retry failed cells and ``--force`` overwrite finished ones.
        The config hash comes from the run record when ``result.config_hash`` is ``None``.
        """
        with self._write() as conn:
            run = conn.execute("SELECT config_hash, method FROM runs WHERE run_id = ?", (result.run_id,)).fetchone()
            if run is None:
                raise KeyError(f"cell {result.key} names run {result.run_id!r}, which was never started")
            chash = result.config_hash if result.config_hash is not None else run["config_hash"]
            self._upsert(conn, result, chash)

    @staticmethod
    def _upsert(conn: sqlite3.Connection, result: CellResult, chash: str) -> None:
        """Insert ``result`` under config hash ``chash``, replacing a row with the same key and hash."""
        row = result.to_dict()
        row["config_hash"] = chash
        for name in LIST_FIELDS:
            if row[name] is not None:
                row[name] = json.dumps(list(row[name]))
        cols = ", ".join(_CELL_COLUMNS)
        marks = ", ".join(f":{c}" for c in _CELL_COLUMNS)
        updates = ", ".join(f"{c} = excluded.{c}" for c in _CELL_COLUMNS if c not in KEY_FIELDS)
        conn.execute(
            f"INSERT INTO cells ({cols}) VALUES ({marks}) "
            f"ON CONFLICT ({', '.join(KEY_FIELDS)}, config_hash) DO UPDATE SET {updates}",
            row,
        )

    def done_keys(self, method: str, config_hash: str, *, with_reward: bool = False) -> set[CellKey]:
        """Keys of the cells this method configuration finished with status ok (errors are retried).

        ``with_reward`` also requires a measured reward: a run that asks for reward episodes redoes the
        cells an earlier run finished without them (``--episodes 0``), instead of skipping them and
        leaving their reward empty.
        """
        return set(self.done_data(method, config_hash, with_reward=with_reward))

    def done_data(self, method: str, config_hash: str, *, with_reward: bool = False) -> dict[CellKey, str | None]:
        """:meth:`done_keys` with each cell's :attr:`CellResult.data_hash` (``None`` before schema 3)."""
        reward = " AND reward IS NOT NULL" if with_reward else ""
        rows = self._conn.execute(
            f"SELECT {', '.join(KEY_FIELDS)}, data_hash FROM cells WHERE method = ? AND config_hash = ? "
            f"AND status = 'ok'{reward}",
            (method, config_hash),
        ).fetchall()
        return {CellKey.from_dict(dict(r)): r["data_hash"] for r in rows}

    def cells(
        self,
        *,
        method: str | None = None,
        suite: str | None = None,
        env: str | None = None,
        status: str | None = None,
        config_hash: str | None = None,
        run_id: str | None = None,
    ) -> list[CellResult]:
        """Cells matching every given filter (all cells when none), in key order."""
        where, params = self._where(
            method=method, suite=suite, env=env, status=status, config_hash=config_hash, run_id=run_id
        )
        order = ", ".join(KEY_FIELDS) + ", config_hash"
        rows = self._conn.execute(
            f"SELECT {', '.join(_CELL_COLUMNS)} FROM cells{where} ORDER BY {order}", params
        ).fetchall()
        return [CellResult.from_dict(dict(r)) for r in rows]

    def count(self, *, status: str | None = None) -> int:
        """Number of cells (with the given status)."""
        where, params = self._where(status=status)
        return int(self._conn.execute(f"SELECT count(*) FROM cells{where}", params).fetchone()[0])

    @staticmethod
    def _where(**filters: str | None) -> tuple[str, list[Any]]:
        given = {k: v for k, v in filters.items() if v is not None}
        if not given:
            return "", []
        return " WHERE " + " AND ".join(f"{k} = ?" for k in given), list(given.values())

    def merge(self, cells: Sequence[CellResult], runs: Sequence[RunRecord]) -> MergeSummary:
        """Add another store's (or a ``cells.json``'s) cells and the runs they name, in one transaction.

        This is how a grid run in pieces (several machines, or sittings on machines that keep no disk
        between them) becomes one store: each piece is committed or copied as a store or a
        ``cells.json``, and ``fsbench merge`` folds them together. Nothing is silently overwritten:

        - a run id already here must carry the same record (else :class:`DataError`: two different
          runs under one id);
        - a cell whose key and config hash are already here is skipped when it is identical; an
          ``error`` cell here is replaced by the incoming ``ok`` one (a retried cell); any other
          difference is a conflict, refused with the cell named, and nothing is written.
        """
        used = {c.run_id for c in cells}
        by_id = {r.run_id: r for r in runs}
        missing = sorted(used - set(by_id))
        if missing:
            raise DataError(f"cells name run {missing[0]!r}, which the source does not record", self.path)
        existing_runs = {r.run_id: r for r in self.runs()}
        for rid in sorted(used):
            old = existing_runs.get(rid)
            if old is not None and old.to_dict() != by_id[rid].to_dict():
                raise DataError(f"run id {rid!r} is already in the store with another record; "
                                "refusing to merge two different runs under one id", self.path)
        existing = {(c.key, c.config_hash): c for c in self.cells()}
        added, identical, replaced = [], 0, 0
        for cell in cells:
            chash = cell.config_hash if cell.config_hash is not None else by_id[cell.run_id].config_hash
            cell = replace(cell, config_hash=chash)
            old = existing.get((cell.key, chash))
            if old is None:
                added.append(cell)
            elif old == cell:
                identical += 1
            elif old.status == "error" and cell.status == "ok":
                added.append(cell)
                replaced += 1
            else:
                raise DataError(f"cell {cell.key} (config {chash[:12]}) is already in the store with other "
                                f"results ({old.status}, query loss {old.query_loss}; incoming {cell.status}, "
                                f"{cell.query_loss}); refusing to merge conflicting results", self.path)
        new_runs = [by_id[rid] for rid in sorted(used) if rid not in existing_runs]
        with self._write() as conn:
            for record in new_runs:
                self._insert_run(conn, record)
            for cell in added:
                self._upsert(conn, cell, cell.config_hash or "")
        return MergeSummary(added=len(added) - replaced, replaced=replaced, identical=identical, runs=len(new_runs))

    # -- export --------------------------------------------------------------------------------

    def export_rows(self) -> list[dict[str, Any]]:
        """One flat dict per cell: the cell's columns then its run's provenance as ``run_*`` columns."""
        run_cols = ", ".join(f"r.{c} AS run_{c}" for c in _EXPORT_RUN_COLUMNS)
        cell_cols = ", ".join(f"c.{c}" for c in _CELL_COLUMNS)
        order = ", ".join(f"c.{c}" for c in (*KEY_FIELDS, "config_hash"))
        rows = self._conn.execute(
            f"SELECT {cell_cols}, {run_cols} FROM cells c JOIN runs r ON r.run_id = c.run_id ORDER BY {order}"
        ).fetchall()
        out = [dict(r) for r in rows]
        for row in out:  # JSON arrays, not JSON text inside JSON
            for name in LIST_FIELDS:
                if row[name] is not None:
                    row[name] = json.loads(row[name])
        return out

    def export_json(self, path: str | PathLike[str]) -> Path:
        """Write ``{"schema_version", "runs": [...], "cells": [export rows]}`` as JSON; returns the path."""
        out = Path(path)
        payload = {
            "schema_version": self.schema_version,
            "runs": [r.to_dict() for r in self.runs()],
            "cells": self.export_rows(),
        }
        out.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n")
        return out

    def export_csv(self, path: str | PathLike[str]) -> Path:
        """Write one CSV row per cell (export rows; empty field for ``None``); returns the path."""
        out = Path(path)
        header = [*_CELL_COLUMNS, *(f"run_{c}" for c in _EXPORT_RUN_COLUMNS)]
        with out.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=header)
            writer.writeheader()
            for row in self.export_rows():
                writer.writerow({k: json.dumps(v) if k in LIST_FIELDS and v is not None else v for k, v in row.items()})
        return out
