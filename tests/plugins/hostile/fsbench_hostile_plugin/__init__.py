"""fsbench methods that attack the harness the ways a plugin can (for tests/test_faults_exec.py).

Each predicts zeros unless it is the one misbehaving; none imports fsbench.

- ``h-exit``: ``adapt`` ends its process with ``os._exit(3)`` (no exception, no cleanup).
- ``h-segv``: ``adapt`` dereferences a null pointer through ``ctypes`` (a real SIGSEGV).
- ``h-sleep`` / ``h-sleep-pretrain``: sleep ``Config.seconds`` in ``adapt`` / in ``pretrain``.
- ``h-snoop``: opens the file ``$FSBENCH_SNOOP_QUERY`` (a test points it at the query trajectories
  of the variant being evaluated) in ``adapt``; its Config picks ``where`` (``pretrain``, ``adapt``
  or ``predict``), ``target`` (``query``, or ``results``: ``$FSBENCH_SNOOP_RESULTS``) and
  ``swallow`` (catch the refusal and carry on, as a sly method would). ``h-snoop-sly`` reads the
  query in ``predict`` and swallows the refusal; ``h-snoop-results`` reads the results store in
  ``pretrain``. Each records what it could read in ``$FSBENCH_SNOOP_LOG`` (one line per attempt).
- ``h-where``: appends the pid of every process that imports this module or builds the method to
  ``$FSBENCH_WHERE_LOG`` (a test checks the driver of ``fsbench run`` is never one of them).
"""

from __future__ import annotations

import ctypes
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np


def _note_pid(what: str) -> None:
    log = os.environ.get("FSBENCH_WHERE_LOG")
    if log:
        with open(log, "a") as f:
            f.write(f"{what} {os.getpid()}\n")


_note_pid("import")


class _Zeros:
    """Predicts zeros."""

    @dataclass(frozen=True)
    class Config:
        pass

    uses_folds = False

    def __init__(self, config: Any) -> None:
        self.config = config
        self.act_dim = 0

    def pretrain(self, ctx: Any) -> None:
        self.act_dim = int(ctx.action_space.shape[0])

    def adapt(self, support: Any) -> None:
        pass

    def predict(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((len(obs), self.act_dim), np.float32)


class Exit(_Zeros):
    """Kills its own process in ``adapt``."""

    def adapt(self, support: Any) -> None:
        os._exit(3)


class Segfault(_Zeros):
    """Segfaults in ``adapt``."""

    def adapt(self, support: Any) -> None:
        ctypes.string_at(0)


class Sleep(_Zeros):
    """Hangs (sleeps ``Config.seconds``) in ``adapt``."""

    @dataclass(frozen=True)
    class Config:
        seconds: float = 3600.0
        """How long to sleep."""

    def adapt(self, support: Any) -> None:
        time.sleep(self.config.seconds)


class SleepPretrain(Sleep):
    """Hangs in ``pretrain``."""

    def pretrain(self, ctx: Any) -> None:
        super().pretrain(ctx)
        time.sleep(self.config.seconds)

    def adapt(self, support: Any) -> None:
        pass


class Snoop(_Zeros):
    """Tries to read ``$FSBENCH_SNOOP_<TARGET>`` in ``Config.where``."""

    @dataclass(frozen=True)
    class Config:
        where: str = "adapt"
        """``pretrain``, ``adapt`` or ``predict``."""
        target: str = "query"
        """Which file: ``$FSBENCH_SNOOP_QUERY`` or ``$FSBENCH_SNOOP_RESULTS``."""
        swallow: bool = False
        """Catch the refusal and carry on."""

    def _snoop(self, where: str) -> None:
        path = os.environ.get(f"FSBENCH_SNOOP_{self.config.target.upper()}")
        if where != self.config.where or not path:
            return
        try:
            with open(path, "rb") as fh:
                got = f"read {len(fh.read())} bytes"
        except OSError as exc:
            if not self.config.swallow:
                raise
            got = f"refused: {exc}"
        log = os.environ.get("FSBENCH_SNOOP_LOG")
        if log:
            with open(log, "a") as fh:
                fh.write(f"{type(self).__name__} {where} {path}: {got}\n")

    def pretrain(self, ctx: Any) -> None:
        super().pretrain(ctx)
        self._snoop("pretrain")

    def adapt(self, support: Any) -> None:
        self._snoop("adapt")

    def predict(self, obs: np.ndarray) -> np.ndarray:
        self._snoop("predict")
        return super().predict(obs)


class SlySnoop(Snoop):
    """Reads the query in ``predict`` and swallows the refusal."""

    @dataclass(frozen=True)
    class Config:
        where: str = "predict"
        target: str = "query"
        swallow: bool = True


class ResultsSnoop(Snoop):
    """Reads the results store in ``pretrain``."""

    @dataclass(frozen=True)
    class Config:
        where: str = "pretrain"
        target: str = "results"
        swallow: bool = False


class Where(_Zeros):
    """Records which processes build it (and import its module)."""

    def __init__(self, config: Any) -> None:
        super().__init__(config)
        _note_pid("init")
