"""The Method protocol: what a few-shot imitation method is, and exactly what it may see.

A method is pretrained once per (env, fold, seed) with a :class:`PretrainContext`, then, for every
task, a fresh copy of the pretrained method is adapted on a :class:`Support` and asked to ``predict``
actions for the query observations. The harness (never the method) computes the query loss.

What a method may see is the benchmark's contract:

- ``PretrainContext``: the base env (to learn online), the suite's base SAC policy, the trajectories
  of the *training-fold* variants (never the held-out category), a seed, a device and a cache dir.
- ``Support``: the K support trajectories (obs, actions, rewards, episode flags) and the spaces;
  never the variant id, the target policy, the query or any data path.

Every ``adapt`` starts from the pretrained state: the runner deep-copies the pretrained method for
each task, so state left over by one task cannot reach the next. Methods are found through the
``fsbench.methods`` entry-point group (see :mod:`fsbench.registry`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from fsbench.trajectories import Trajectories


@dataclass(frozen=True)
class TrainingTask:
    """The trajectories of one training-fold variant (for methods that learn from other variants)."""

    key: str
    """``Env/variant-id`` of the training variant (training data only: never a held-out variant)."""
    category: str
    trajectories: Trajectories


@dataclass(frozen=True)
class PretrainContext:
    """Everything a method may use before it sees any support (see the module docstring)."""

    suite: str
    env: str
    """``Hopper``, ``HalfCheetah`` or ``Walker2d``."""
    base_env_id: str
    """The Gymnasium id of the unmodified env (``fsbench/Hopper-base-v0``), for online learning."""
    fold: str | None
    """The held-out category this pretraining is evaluated on (``None`` when the method ignores folds)."""
    seed: int
    device: str
    cache_dir: Path
    """A directory the method may use for its own caches (per method, env, fold and seed)."""
    observation_space: gym.spaces.Box
    action_space: gym.spaces.Box
    _base_policy: Callable[[], Any] = field(repr=False)
    _training_tasks: Callable[[], list[TrainingTask]] = field(repr=False)

    def make_env(self, **kwargs: Any) -> gym.Env:
        """A new instance of the base env."""
        return gym.make(self.base_env_id, **kwargs)

    def base_policy(self) -> Any:
        """A fresh copy of the suite's base SAC actor as a :class:`~fsbench.policy.PolicyNetwork` (on ``device``)."""
        return self._base_policy().to(self.device)

    def training_tasks(self) -> list[TrainingTask]:
        """The training-fold variants' trajectories (all variants of the env outside ``fold``)."""
        return self._training_tasks()


@dataclass(frozen=True)
class Support:
    """The K support trajectories of one task, and nothing that identifies the task."""

    trajectories: Trajectories
    observation_space: gym.spaces.Box
    action_space: gym.spaces.Box
    seed: int
    """Seed for any randomness in ``adapt`` (derived from the task, identical on every machine)."""

    @property
    def shots(self) -> int:
        return len(self.trajectories)

    @property
    def obs(self) -> np.ndarray:
        """All support observations, ``(K * T, obs_dim)`` float32."""
        return self.trajectories.flat()[0]

    @property
    def actions(self) -> np.ndarray:
        """All support actions, ``(K * T, act_dim)`` float32."""
        return self.trajectories.flat()[1]


@runtime_checkable
class Method(Protocol):
    """A few-shot imitation method. Implement this (no base class needed) and register it under the
    ``fsbench.methods`` entry-point group; see CONTRIBUTING.md.

    The class is constructed as ``cls(config)`` where ``config`` is an instance of ``cls.Config`` (a
    dataclass whose fields are the method's hyperparameters; ``--method-config KEY=VALUE`` overrides
    them and their values are part of the config hash stored with every result).
    """

    Config: ClassVar[type]
    """A dataclass of hyperparameters, each field documented."""
    uses_folds: ClassVar[bool]
    """True if pretraining learns from other variants (pretrained per held-out fold)."""

    def __init__(self, config: Any) -> None: ...

    def pretrain(self, ctx: PretrainContext) -> None:
        """Prepare the pretrained state (called once per env, fold if ``uses_folds``, and seed)."""

    def adapt(self, support: Support) -> None:
        """Adapt to one task's support (called on a fresh copy of the pretrained method)."""

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """Batched deterministic actions: ``(N, obs_dim)`` float32 -> ``(N, act_dim)`` in ``[-1, 1]``."""
        ...


def method_config(cls: type, overrides: Mapping[str, Any] | None = None) -> Any:
    """Build ``cls.Config`` with ``overrides`` (strings are converted to the field's type)."""
    import dataclasses

    from fsbench.errors import UnknownNameError

    config_cls = getattr(cls, "Config", None)
    if config_cls is None or not dataclasses.is_dataclass(config_cls):
        raise TypeError(f"{cls.__name__}.Config must be a dataclass")
    fields = {f.name: f for f in dataclasses.fields(config_cls)}
    values: dict[str, Any] = {}
    for key, raw in (overrides or {}).items():
        if key not in fields:
            raise UnknownNameError(f"{cls.__name__} config key", key, fields)
        values[key] = _convert(raw, fields[key], config_cls)
    return config_cls(**values)


def _convert(raw: Any, f: Any, config_cls: type) -> Any:
    if not isinstance(raw, str):
        return raw
    default = getattr(config_cls(), f.name)
    if isinstance(default, bool):
        if raw.lower() in ("1", "true", "yes", "on"):
            return True
        if raw.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{f.name}: expected a boolean, got {raw!r}")
    if isinstance(default, int):
        return int(raw)
    if isinstance(default, float):
        return float(raw)
    if isinstance(default, tuple):
        return tuple(type(default[0])(x) for x in raw.split(",")) if default else tuple(raw.split(","))
    return raw


def config_dict(config: Any) -> dict[str, Any]:
    import dataclasses

    return dataclasses.asdict(config)
