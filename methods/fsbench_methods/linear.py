"""Linear policy: least squares from observation to action on the support (an interpretation baseline).

It sits between ``mean`` (which ignores the state) and the networks: the best affine map from
observation to action that the K support trajectories determine, clipped to the action space. A method
that does not beat it imitates the target no better than a linear controller fitted to the same shots,
so the gap between the two is what the networks' nonlinearity buys. At 0 shots there is no support and
it predicts zeros, as ``mean`` does (and as the 0-shot floor of every table).

Ordinary least squares with an intercept, in float64, solved by :func:`numpy.linalg.lstsq` (the
minimum-norm solution, so an observation coordinate that is constant over the support, or a support with
fewer samples than features, is fine). It has no hyperparameter, so nothing about it was chosen on any
data (a ridge penalty would be one, to be chosen on training folds; it is not offered). It is not one of
the paper's methods, so the paper's claims never involve it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from fsbench.method import PretrainContext, Support


class LinearPolicy:
    """Predicts ``clip(obs @ W + b)``, with ``W, b`` the least-squares fit to the support (zeros at 0 shots)."""

    @dataclass(frozen=True)
    class Config:
        """The linear baseline has no hyperparameters (ordinary least squares)."""

    uses_folds = False

    def __init__(self, config: Config | None = None) -> None:
        self.config = config if config is not None else self.Config()
        self.obs_dim = self.act_dim = 0
        self.low = self.high = np.zeros(0)
        self.coef = np.zeros((1, 0))  # (obs_dim + 1, act_dim): the weights, then the intercept row

    def pretrain(self, ctx: PretrainContext) -> None:
        """Nothing to learn: record the spaces (and the action bounds it clips to); predict zeros until a support."""
        self.obs_dim = int(ctx.observation_space.shape[0])
        self.act_dim = int(ctx.action_space.shape[0])
        self.low = np.asarray(ctx.action_space.low, dtype=np.float64).reshape(self.act_dim)
        self.high = np.asarray(ctx.action_space.high, dtype=np.float64).reshape(self.act_dim)
        self.coef = np.zeros((self.obs_dim + 1, self.act_dim))

    def adapt(self, support: Support) -> None:
        """Least squares of the support's actions on its observations and a constant; zeros for an empty support."""
        actions = support.actions
        if not len(actions):
            self.coef = np.zeros((self.obs_dim + 1, self.act_dim))
            return
        x = _with_intercept(support.obs)
        self.coef = np.linalg.lstsq(x, actions.astype(np.float64), rcond=None)[0]

    def predict(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs)
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"LinearPolicy.predict expects obs of shape (N, {self.obs_dim}), got {x.shape}")
        return np.clip(_with_intercept(x) @ self.coef, self.low, self.high).astype(np.float32)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The pretrained state: the spaces' sizes, the action bounds and the current fit (tensors only, for the cache)."""
        return {"dims": torch.tensor([self.obs_dim, self.act_dim], dtype=torch.int64),
                "bounds": torch.from_numpy(np.stack([self.low, self.high])),
                "coef": torch.from_numpy(self.coef.copy())}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.obs_dim, self.act_dim = (int(v) for v in state["dims"].tolist())
        bounds = state["bounds"].cpu().numpy().astype(np.float64)
        self.low, self.high = bounds[0].copy(), bounds[1].copy()
        self.coef = state["coef"].cpu().numpy().astype(np.float64).copy()


def _with_intercept(obs: np.ndarray) -> np.ndarray:
    """``obs`` as float64 with a column of ones appended (the intercept's regressor)."""
    x = np.asarray(obs, dtype=np.float64)
    return np.hstack([x, np.ones((len(x), 1))])
