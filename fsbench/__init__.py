"""fsbench: a benchmark harness for few-shot policy imitation on the iMuJoCo variants.

Importing fsbench registers the ``fsbench/<Env>-<variant>-v0`` Gymnasium envs. The data flow, one
module per concept: ``variants`` -> ``suites``/``builder``/``store`` (policies and rollouts) ->
``tasks`` (supports, queries, folds) -> ``method`` (the protocol plugins implement) -> ``runner`` ->
``results`` -> ``leaderboard``. For the data alone: :func:`load_trajectories`, :func:`load_fold`,
:func:`load_task` (:mod:`fsbench.loading`) and :func:`get_suite`.
"""

from __future__ import annotations

import os as _os

# MKL's conditional numerical reproducibility, strict mode, before torch runs its first matrix product
# (MKL reads it once, at its first call; the runner's workers inherit it). Without it MKL picks
# small-matrix kernels by the operands' memory alignment, so a minibatch gathered into a fresh tensor and
# the same rows viewed inside a stacked batch can round differently (measured: the batched cell engine
# drifted from the one-task path by 1e-6 relative in one tiny-suite cell at minibatch 8, on partial
# minibatches of 2 rows). A value the user set is kept. See README "One cell engine".
_os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

__version__ = "0.1.0"

from typing import Any

from fsbench.envs import register_all as _register_all

_register_all()

_LAZY = {"FoldData": "fsbench.loading", "load_fold": "fsbench.loading", "load_task": "fsbench.loading",
         "load_trajectories": "fsbench.loading", "get_suite": "fsbench.suite"}


def __getattr__(name: str) -> Any:
    """The loading API, imported on first use: ``import fsbench`` (which every plugin and pytest
    session with fsbench installed pays) stays light."""
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'fsbench' has no attribute {name!r}")

__all__ = ["FoldData", "__version__", "get_suite", "load_fold", "load_task", "load_trajectories"]
