"""A plugin whose ``example`` name collides with fsbench-example-plugin's."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


class Rival:
    """Predicts zeros (a plugin that is fine on its own)."""

    @dataclass(frozen=True)
    class Config:
        pass

    uses_folds = False

    def __init__(self, config: Any) -> None:
        self.act_dim = 0

    def pretrain(self, ctx: Any) -> None:
        self.act_dim = int(ctx.action_space.shape[0])

    def adapt(self, support: Any) -> None:
        pass

    def predict(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((len(obs), self.act_dim), np.float32)
