"""fsbench methods that break the validation rules (for ``tests/test_faults_validation.py``).

- ``out-of-range-step``: predicts zeros for a batch but 2.0 (outside the [-1, 1] action space) for a
  single observation, i.e. only while a reward episode steps the env.
- ``ranged-config`` (``ranged.py``, the only module importing fsbench): zeros, with a ``gain``
  hyperparameter declared in ``(0, 10]`` through fsbench's public helper, as a third party would.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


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


class OutOfRangeStep(_Zeros):
    """Fine on query batches, out of the action space one step at a time."""

    def predict(self, obs: np.ndarray) -> np.ndarray:
        out = super().predict(obs)
        return out + 2.0 if len(obs) == 1 else out
