"""fsbench: a benchmark harness for few-shot policy imitation on the iMuJoCo variants.

Importing fsbench registers the ``fsbench/<Env>-<variant>-v0`` Gymnasium envs. The data flow, one
module per concept: ``variants`` -> ``suites``/``builder``/``store`` (policies and rollouts) ->
``tasks`` (supports, queries, folds) -> ``method`` (the protocol plugins implement) -> ``runner`` ->
``results`` -> ``leaderboard``.
"""

from __future__ import annotations

__version__ = "0.1.0"

from fsbench.envs import register_all as _register_all

_register_all()
