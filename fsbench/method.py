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

import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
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


PROGRESS_FILE = "progress.json"
"""The file in a pretraining's ``cache_dir`` that :meth:`PretrainContext.report_progress` writes."""


def write_progress(cache_dir: Path, done: int, total: int | None, note: str = "") -> None:
    """Write ``cache_dir / PROGRESS_FILE`` atomically (plain JSON); errors are swallowed (progress is advisory)."""
    try:
        tmp = cache_dir / f".{PROGRESS_FILE}.{os.getpid()}"
        tmp.write_text(json.dumps({"done": int(done), "total": None if total is None else int(total), "note": str(note)[:80]}))
        os.replace(tmp, cache_dir / PROGRESS_FILE)
    except (OSError, TypeError, ValueError):
        pass


def read_progress(cache_dir: Path) -> tuple[int, int | None, str] | None:
    """The last :meth:`PretrainContext.report_progress` of a pretraining as ``(done, total, note)``, or None
    when there is none or it is not a well-formed report (it is read as JSON, never executed)."""
    try:
        data = json.loads((Path(cache_dir) / PROGRESS_FILE).read_text())
        done, total, note = data["done"], data["total"], data["note"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not isinstance(done, int) or not (total is None or isinstance(total, int)) or not isinstance(note, str):
        return None
    return done, total, note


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
    _progress_written: list[float] = field(default_factory=lambda: [-math.inf], repr=False, compare=False)
    """When the last progress report was written (a one-element cell: the context is frozen)."""
    checkpoint_dir: Path | None = None
    """Where :meth:`save_checkpoint` keeps this pretraining's checkpoint: set by the runner to the job's own
    directory (named after the method, its config hash, the data and the seed, like the pretrained
    cache entry), so a checkpoint is only ever resumed by the same pretraining. None (contexts built by
    hand, :func:`fsbench.testing.make_check_data`): checkpoints are neither written nor read."""

    def make_env(self, **kwargs: Any) -> gym.Env:
        """A new instance of the base env."""
        return gym.make(self.base_env_id, **kwargs)

    def base_policy(self) -> Any:
        """A fresh copy of the suite's base SAC actor as a :class:`~fsbench.policy.PolicyNetwork` (on ``device``)."""
        return self._base_policy().to(self.device)

    def training_tasks(self) -> list[TrainingTask]:
        """The training-fold variants' trajectories (all variants of the env outside ``fold``)."""
        return self._training_tasks()

    def report_progress(self, done: int, total: int | None = None, note: str = "") -> None:
        """Say how far pretraining got (``done`` of ``total`` units of the method's choosing, e.g. meta-steps,
        and a short ``note``): ``fsbench run`` shows the running pretrainings' latest report beside its
        pretraining bar, so a long pretraining is visibly alive. Optional and cheap: it writes a small
        JSON file (:data:`PROGRESS_FILE`) into ``cache_dir`` at most once a second (always when ``done ==
        total``); a report that cannot be written is dropped, never raised."""
        if self.cache_dir is None:  # a context built by hand, outside the runner
            return
        now = time.monotonic()
        if now - self._progress_written[0] < 1.0 and done != total:
            return
        self._progress_written[0] = now
        write_progress(self.cache_dir, done, total, note)

    def save_checkpoint(self, tensors: Mapping[str, Any], meta: Mapping[str, Any]) -> None:
        """Keep how far pretraining got, so that a run cut short resumes here (:mod:`fsbench.checkpoint`):
        named ``torch`` tensors (parameters, optimiser moments) and a JSON-serialisable ``meta`` (step,
        RNG states, curves; Python floats round-trip exactly). Each call replaces the last checkpoint
        atomically; the runner removes it once the pretrained state is cached. A checkpoint that cannot be
        written is reported on stderr and skipped (it only costs time if the run is then interrupted).
        A no-op without :attr:`checkpoint_dir`."""
        if self.checkpoint_dir is None:
            return
        from fsbench import checkpoint

        try:
            checkpoint.save(self.checkpoint_dir, tensors, meta)
        except OSError as exc:
            print(f"warning: pretraining checkpoint not written: {exc}", file=sys.stderr)

    def load_checkpoint(self) -> tuple[dict[str, Any], dict[str, Any]] | None:
        """The last :meth:`save_checkpoint` of this pretraining (same method, config, data and seed) as
        ``(tensors, meta)``, or None to start from scratch (none, or one that failed its checksum: that
        one is reported and removed; always None without :attr:`checkpoint_dir`). Read without
        unpickling. Call it once, before training."""
        from fsbench import checkpoint

        return checkpoint.load(self.checkpoint_dir)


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
        """Adapt to one task's support (called on a fresh copy of the pretrained method).

        Called for every task, 0-shot included: a 0-shot support has no trajectories
        (``support.shots == 0``, ``support.obs`` of shape ``(0, obs_dim)``) but its ``seed`` still
        identifies the task, so a method that draws per-task randomness (Scratch's fresh network)
        draws it here for 0-shot tasks too. Most methods have nothing to fit and simply return.
        """

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """Batched deterministic actions: ``(N, obs_dim)`` float32 -> ``(N, act_dim)`` in ``[-1, 1]``."""
        ...


@runtime_checkable
class StatefulMethod(Method, Protocol):
    """Optional extension of :class:`Method`: a pretrained state made of tensors only.

    A method with both methods is cached after pretraining as safetensors (no unpickling when it is
    read back, see :mod:`fsbench.pretrain_cache`): the runner builds a fresh instance of the
    *registered* method with the same config (``cls(config)``), then calls ``load_state_dict`` with
    the tensors ``state_dict`` returned, on the device pretraining ran on. The restored method must
    adapt and predict exactly like the pretrained one (``fsbench.testing.check_state_dict`` checks it).
    Methods without them are cached as a checksummed pickle.
    """

    def state_dict(self) -> dict[str, Any]:
        """The pretrained state as ``{name: torch.Tensor}`` (what ``adapt`` and ``predict`` need)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the state ``state_dict`` returned, on a fresh instance built with the same config."""


def has_state_dict(method: Any) -> bool:
    """Whether ``method`` implements :class:`StatefulMethod` (both ``state_dict`` and ``load_state_dict``)."""
    return callable(getattr(method, "state_dict", None)) and callable(getattr(method, "load_state_dict", None))


@runtime_checkable
class BatchAdaptable(Method, Protocol):
    """Optional extension of :class:`Method`: adapt and predict many tasks at once.

    A grid adapts the same pretrained method on thousands of supports with the same shapes; done
    together (stacked parameters, one kernel per layer for all tasks) that runs several times faster.
    Both are classmethods over a batch of *instances*: the caller deep-copies the pretrained method
    once per task, exactly as for ``adapt``, and hands the copies over, so no state can pass from
    one task to another and ``adapt`` stays the reference. The contract:

    - ``cls.adapt_batch(methods, supports)`` leaves every ``methods[i]`` as ``methods[i].adapt(supports[i])``
      would (same parameters; bitwise, or to float rounding where the batched kernels round
      differently), for supports of any sizes (one batch may mix K = 1 and K = 50).
    - ``cls.predict_batch(methods, obs)`` returns ``[methods[i].predict(obs[i]) ...]`` (queries of any lengths).
    - Every method in a batch is a copy of a pretrained method of this class with one config, not
      necessarily of the same pretrained state: the runner pools the cells of a method's seeds and
      folds of one env (:func:`fsbench.cells.pool_cells`), so ``methods[i]`` must be adapted from its
      own state. A method that cannot batch a given set raises ``ValueError`` and the caller adapts one
      task at a time.

    :func:`fsbench.batched.adapt_many` / :func:`fsbench.batched.predict_many` dispatch to these when
    a class has both, and to ``adapt`` / ``predict`` otherwise.
    """

    @classmethod
    def adapt_batch(cls, methods: Sequence[Any], supports: Sequence[Support]) -> None:
        """Adapt ``methods[i]`` (a fresh copy of the pretrained method) on ``supports[i]``, in place."""

    @classmethod
    def predict_batch(cls, methods: Sequence[Any], obs: Sequence[np.ndarray]) -> list[np.ndarray]:
        """``methods[i].predict(obs[i])`` for every ``i``."""
        ...


# ------------------------------------------------------------------------------------------ config ranges

RANGE = "range"
"""The ``dataclasses.field`` metadata key holding a field's :class:`Range` (see :func:`ranged`)."""


@dataclass(frozen=True)
class Range:
    """The values a hyperparameter may take: bounds (each inclusive or exclusive) and/or a set of choices.

    A numeric value with bounds must also be finite (a NaN compares false with everything, and an
    infinite learning rate is no setting). Tuple-valued fields (lr milestones) have every element checked.
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple[Any, ...] | None = None

    def allows(self, value: Any) -> bool:
        """Whether ``value`` (every element, for a tuple or list) lies in the range."""
        if isinstance(value, tuple | list):
            return all(self._allows(v) for v in value)
        return self._allows(value)

    def _allows(self, v: Any) -> bool:
        if self.choices is not None:
            return v in self.choices
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            return False
        return ((self.ge is None or v >= self.ge) and (self.gt is None or v > self.gt)
                and (self.le is None or v <= self.le) and (self.lt is None or v < self.lt))

    def describe(self) -> str:
        """The allowed values in words: ``>= 1, finite``, ``> 0, finite``, ``in [0, 1]``, ``one of 'glorot', 'base'``."""
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        low = (f"{self.ge:g}", "[") if self.ge is not None else (f"{self.gt:g}", "(") if self.gt is not None else None
        high = (f"{self.le:g}", "]") if self.le is not None else (f"{self.lt:g}", ")") if self.lt is not None else None
        if low and high:
            return f"in {low[1]}{low[0]}, {high[0]}{high[1]}"
        if low:
            return f"{'>=' if low[1] == '[' else '>'} {low[0]}, finite"
        if high:
            return f"{'<=' if high[1] == ']' else '<'} {high[0]}, finite"
        return "a finite number"


def ranged(default: Any, *, ge: float | None = None, gt: float | None = None, le: float | None = None,
           lt: float | None = None, choices: Sequence[Any] | None = None) -> Any:
    """A Config field with a declared range for :func:`check_config`, e.g. ``epochs: int = ranged(20, ge=0)``.

    The same as ``dataclasses.field(default=default, metadata={"range": Range(...)})``; a field's
    attribute docstring still goes on the line after it.
    """
    return field(default=default, metadata={RANGE: Range(ge, gt, le, lt, None if choices is None else tuple(choices))})


class ConfigRangeError(ValueError):
    """A hyperparameter outside the range its Config declares; names the key, value and allowed range."""

    def __init__(self, config: str, key: str, value: Any, allowed: str):
        self.config, self.key, self.value, self.allowed = config, key, value, allowed
        each = "each element " if isinstance(value, tuple | list) else ""
        super().__init__(f"{config}.{key}={value!r} is out of range (allowed: {each}{allowed})")


def check_config(config: Any) -> None:
    """Check every field of a Config dataclass instance against its declared :class:`Range`.

    Call it from the Config's ``__post_init__`` (``def __post_init__(self): check_config(self)``) so
    a bad value is refused when the config is built, before any cell runs; the harness also calls it
    on every config it builds (:func:`method_config`). Raises :class:`ConfigRangeError`.
    """
    import dataclasses

    for f in dataclasses.fields(config):
        bounds = f.metadata.get(RANGE)
        if bounds is not None and not bounds.allows(getattr(config, f.name)):
            raise ConfigRangeError(type(config).__qualname__, f.name, getattr(config, f.name), bounds.describe())


# ------------------------------------------------------------------------------------------ actions

ACTION_ATOL = 1e-6
"""Tolerance on the action-space bounds: float32 rounding of a squashed action, nothing more."""


def action_range_problem(actions: np.ndarray, action_space: gym.spaces.Box) -> str | None:
    """Why ``actions`` are not valid actions of ``action_space`` (non-finite, or outside its bounds by
    more than :data:`ACTION_ATOL`), or ``None``. The runner fails a cell on it; an env would clip
    out-of-range actions, so scoring them would report a loss the policy does not have."""
    a = np.asarray(actions, np.float64)
    bad = ~np.isfinite(a)
    if bad.any():
        return f"predict returned {int(bad.sum())} non-finite values"
    low, high = np.asarray(action_space.low, np.float64), np.asarray(action_space.high, np.float64)
    outside = (a < low - ACTION_ATOL) | (a > high + ACTION_ATOL)
    if outside.any():
        return (f"predict returned {int(outside.sum())} of {a.size} action values outside the action space "
                f"[{low.min():g}, {high.max():g}] (range [{a.min():.4g}, {a.max():.4g}]); squash with tanh or clip")
    return None


def method_config(cls: type, overrides: Mapping[str, Any] | None = None) -> Any:
    """Build ``cls.Config`` with ``overrides`` (strings are converted to the field's type).

    The result is checked with :func:`check_config` even when the Config has no ``__post_init__`` that
    does it, so a declared range is enforced for every config the harness builds.
    """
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
    config = config_cls(**values)
    check_config(config)
    return config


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
