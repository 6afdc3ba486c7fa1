"""A third-party fsbench method that records everything the harness hands it (for tests/test_runner.py).

It imports nothing from fsbench. When ``FSBENCH_SPY_DIR`` is set, every ``pretrain`` and ``adapt`` call
writes one JSON file there (one file per event, so concurrent workers never share a file), and every
``adapt`` also pickles the :class:`~fsbench.method.Support` it got, so a test can search it for
anything that identifies the task. ``FSBENCH_SPY_SLEEP`` (seconds) slows ``adapt`` down, for tests
that interrupt a run; with ``FSBENCH_SPY_LOCK`` (a file path) too, the slow adapts of all workers take
turns (an exclusive ``flock`` around the sleep), so no two tasks finish at the same moment and a test
can stop a run between two of them. None of these variables is part of the config, so they do not
change the config hash.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import pickle
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


def trajectory_hashes(obs: np.ndarray) -> list[str]:
    """SHA-256 of each trajectory's observations (``obs`` is ``(N, T, obs_dim)``)."""
    return [hashlib.sha256(np.ascontiguousarray(o).tobytes()).hexdigest() for o in obs]


def _public(obj: Any) -> list[str]:
    return sorted(n for n in dir(obj) if not n.startswith("_"))


def _write(kind: str, record: dict[str, Any], extra: bytes | None = None) -> None:
    out = os.environ.get("FSBENCH_SPY_DIR")
    if not out:
        return
    name = f"{kind}-{uuid.uuid4().hex}"
    path = Path(out)
    path.mkdir(parents=True, exist_ok=True)
    if extra is not None:
        (path / f"{name}.pkl").write_bytes(extra)
        record["pickle"] = f"{name}.pkl"
    (path / f".{name}.tmp").write_text(json.dumps(record))
    os.replace(path / f".{name}.tmp", path / f"{name}.json")


def _sleep(seconds: float, lock: str | None) -> None:
    """Sleep, holding the exclusive lock on the file ``lock`` if one is given (released on exit, and by
    the kernel if the process is killed)."""
    if not lock:
        time.sleep(seconds)
        return
    with open(lock, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            time.sleep(seconds)
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


class Spy:
    """Predicts zeros; records its pretraining context and every support (see the module docstring)."""

    @dataclass(frozen=True)
    class Config:
        tag: str = ""
        """Free text; a new tag is a new config hash (a fresh pretraining cache)."""

    uses_folds = True

    def __init__(self, config: Any) -> None:
        self.config = config
        self.act_dim = 0
        self.token = ""
        self.adapt_count = 0
        self.history: list[int] = []

    def pretrain(self, ctx: Any) -> None:
        self.act_dim = int(ctx.action_space.shape[0])
        self.token = uuid.uuid4().hex
        self.adapt_count = 0
        self.history = []
        training = [{"key": t.key, "category": t.category, "n": len(t.trajectories),
                     "obs_sha": trajectory_hashes(t.trajectories.obs)} for t in ctx.training_tasks()]
        _write("pretrain", {"event": "pretrain", "token": self.token, "suite": ctx.suite, "env": ctx.env,
                            "fold": ctx.fold, "seed": ctx.seed, "device": ctx.device, "pid": os.getpid(),
                            "ctx_attrs": _public(ctx), "training": training, "tag": self.config.tag})

    def adapt(self, support: Any) -> None:
        record = {"event": "adapt", "token": self.token, "count": self.adapt_count, "history": len(self.history),
                  "seed": support.seed, "shots": support.shots, "obs_sha": trajectory_hashes(support.trajectories.obs),
                  "attrs": _public(support), "fields": sorted(vars(support)),
                  "trajectory_fields": sorted(vars(support.trajectories)), "pid": os.getpid(), "tag": self.config.tag}
        # State a runner that reused one instance across tasks would leak into the next adapt.
        self.adapt_count += 1
        self.history.append(support.shots)
        delay = float(os.environ.get("FSBENCH_SPY_SLEEP") or 0)
        if delay:
            _sleep(delay, os.environ.get("FSBENCH_SPY_LOCK"))
        _write("adapt", record, pickle.dumps(support))

    def predict(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((len(obs), self.act_dim), np.float32)
