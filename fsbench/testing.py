"""A conformance checker for method plugins, in the spirit of Gymnasium's ``check_env``.

A method that crashes, returns the wrong shape or leaks state between tasks wastes a day of benchmark
compute before anyone notices, and a leak (state carried from one task's support into the next) does
not crash at all: it silently inflates the scores. :func:`check_method` catches these in seconds,
before a run, on real env data generated on the fly (no built dataset needed)::

    from fsbench.testing import check_method
    check_method(MyMethod)                      # or a zero-arg factory, or a registered name

Each check is also a public function a plugin author can call alone in their own tests
(:func:`check_protocol`, :func:`check_config_ranges`, :func:`check_deepcopy`, :func:`check_pickle`,
:func:`check_predict_shapes`, :func:`check_finite`, :func:`check_action_range`, :func:`check_input_unmodified`,
:func:`check_state_dict`, :func:`check_zero_shot`, :func:`check_no_carry_over`, :func:`check_determinism`,
:func:`check_batch_independence`...). A
failure raises :class:`MethodCheckError` (an ``AssertionError``, so pytest shows it as a test failure)
naming the check.

The checks mirror what the runner does: it pretrains once, then for every task ``copy.deepcopy``-s
the pretrained method, calls ``adapt(support)`` and ``predict(query_obs)``. Hence "no carry-over"
means: adapting a copy on support A and then a fresh copy on support B predicts exactly what a copy
adapted on B alone predicts, and adapting copies never changes the pretrained method.

Unseeded randomness (the global ``random``/NumPy/torch generators) and state leaking between tasks
both make two runs differ, so they are told apart by controlling the global generators: the carry-over
check runs every adaptation from the *same* global RNG state (a method that only draws from it still
passes there), the determinism check from *different* states (so reliance on it is caught for certain,
not by luck). Global RNG states are restored afterwards.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import random
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np

from fsbench.method import (
    ACTION_ATOL,
    RANGE,
    ConfigRangeError,
    PretrainContext,
    Support,
    TrainingTask,
    action_range_problem,
    has_state_dict,
    method_config,
)
from fsbench.trajectories import Trajectories

ATOL = 1e-6
"""Tolerance for "identical" predictions (determinism, carry-over): float noise, not learning."""

BATCH_ATOL = 1e-5
"""Tolerance between a row predicted alone and in a batch (batched matmuls round differently)."""

LARGE_BATCH = 513
"""A query batch larger than any power-of-two minibatch, to catch fixed-size buffers."""

T = TypeVar("T")


class MethodCheckError(AssertionError):
    """A method failed a conformance check; ``check`` names it (``"no_carry_over"``...)."""

    def __init__(self, check: str, message: str):
        self.check = check
        self.message = message
        super().__init__(f"[{check}] {message}")


@dataclass
class CheckReport:
    """What :func:`check_method` verified: the checks passed (in order), skipped, and their timings."""

    method: str
    passed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    """Time spent in each check (a check run on several inputs is summed)."""
    data_seconds: float = 0.0
    """Time spent generating the check data (0 when ``ctx`` and ``supports`` were given, or cached)."""

    @property
    def total_seconds(self) -> float:
        return self.data_seconds + sum(self.seconds.values())

    def __str__(self) -> str:
        text = (f"{self.method}: {len(self.passed)} checks passed in {self.total_seconds:.1f} s "
                f"({', '.join(self.passed)})")
        if self.skipped:
            text += f"; skipped: {', '.join(self.skipped)}"
        return text


# --------------------------------------------------------------------------------------------------
# Data: a PretrainContext, supports and query observations from real envs, generated in about a second.
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CheckData:
    """The inputs the checks feed a method.

    ``supports`` holds at least two supports of *different* tasks (different variants and target
    policies), so a state leak from one into the other changes predictions; the first has
    ``shots >= 2`` so a 1-shot support can be cut from it. ``query_obs`` has ``LARGE_BATCH`` rows.
    """

    ctx: PretrainContext
    supports: tuple[Support, ...]
    query_obs: np.ndarray


def _random_policy(obs_dim: int, act_dim: int, seed: int) -> Any:
    """A Glorot-initialised :class:`~fsbench.policy.PolicyNetwork` from its own generator (no global RNG)."""
    import torch

    from fsbench.policy import PolicyNetwork

    net = PolicyNetwork(obs_dim, act_dim)
    net.reset_glorot(torch.Generator().manual_seed(seed))
    # Glorot biases are zero, so the net would map obs 0 to action 0 for every task; random biases
    # make the tasks' targets differ everywhere, which the carry-over check relies on.
    with torch.no_grad():
        gen = torch.Generator().manual_seed(seed + 1)
        for layer in net.linear_layers():
            layer.bias.copy_(torch.rand(layer.bias.shape, generator=gen) * 0.6 - 0.3)
    return net.eval()


@functools.lru_cache(maxsize=8)
def _generate(env: str, seed: int, shots: int, steps: int) -> tuple[Any, ...]:
    """Rollouts of random target policies: (base net, training tasks, support trajectories, query obs, fold).

    Cached because every check run needs the same data; callers get copies (see :func:`make_check_data`).
    """
    import fsbench  # noqa: F401  (registers the fsbench/* envs)
    from fsbench.envs import base_gym_id
    from fsbench.policy import reproducible_actor
    from fsbench.rollouts import rollout
    from fsbench.seeding import derive_seed
    from fsbench.variants import categories, list_variants

    base_id = base_gym_id(env)
    probe = gym.make(base_id)
    obs_dim, act_dim = int(probe.observation_space.shape[0]), int(probe.action_space.shape[0])  # type: ignore[index]
    probe.close()
    base_net = _random_policy(obs_dim, act_dim, derive_seed("check_method", env, "base", seed))
    cats = categories(env)
    fold = "length" if "length" in cats else cats[-1]
    train_variants = [list_variants(env, c)[0] for c in cats if c != fold][:2]
    held_out = list_variants(env, fold)[:2]

    def trajectories(variant: Any, n: int, t: int, purpose: str) -> Trajectories:
        target = _random_policy(obs_dim, act_dim, derive_seed("check_method", variant.key, "target", seed))
        traj, _ = rollout(lambda: gym.make(variant.gym_id), reproducible_actor(target), n, t,
                          seed=("check_method", variant.key, purpose, seed))
        assert traj is not None
        return traj

    tasks = [(v.key, v.category, trajectories(v, shots, steps, "train")) for v in train_variants]
    support_trajs = [trajectories(v, shots, steps, "support") for v in held_out]
    per_block = -(-LARGE_BATCH // 3)
    query = trajectories(held_out[0], 3, per_block, "query").obs.reshape(-1, obs_dim)[:LARGE_BATCH]
    return base_net, tasks, support_trajs, query, fold, base_id


def _copy_traj(t: Trajectories) -> Trajectories:
    return Trajectories(**{f.name: getattr(t, f.name).copy() for f in dataclasses.fields(Trajectories)})


def make_check_data(env: str = "Hopper", *, seed: int = 0, shots: int = 3, steps: int = 50,
                    uses_folds: bool = True, cache_dir: Path | None = None) -> CheckData:
    """Build :class:`CheckData` from real envs: no dataset, no trained policy, about a second.

    The "base policy" is a seeded random :class:`~fsbench.policy.PolicyNetwork`; two training tasks
    (variants of two categories) and two held-out supports (two variants of the held-out category,
    ``shots`` trajectories of ``steps`` steps) are rollouts of per-variant random target policies in
    the real variant envs. Arrays are fresh copies on every call, so a method that corrupts them in
    place cannot affect later checks.
    """
    base_net, tasks, support_trajs, query, fold, base_id = _generate(env, seed, shots, steps)
    space_env = gym.make(base_id)
    obs_space, act_space = space_env.observation_space, space_env.action_space
    space_env.close()
    task_copies = [TrainingTask(key, cat, _copy_traj(tr)) for key, cat, tr in tasks]
    ctx = PretrainContext(
        suite="check_method", env=env, base_env_id=base_id, fold=fold if uses_folds else None, seed=seed,
        device="cpu", cache_dir=cache_dir or Path(tempfile.gettempdir()) / "fsbench-check-method",
        observation_space=obs_space, action_space=act_space,  # type: ignore[arg-type]
        _base_policy=lambda: copy.deepcopy(base_net),
        _training_tasks=lambda: list(task_copies),
    )
    supports = tuple(
        Support(_copy_traj(tr), obs_space, act_space, seed=1000 + i)  # type: ignore[arg-type]
        for i, tr in enumerate(support_trajs)
    )
    return CheckData(ctx, supports, query.copy())


# --------------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------------


def _call(check: str, what: str, fn: Callable[..., T], *args: Any) -> T:
    """Run method code, turning its exceptions into a :class:`MethodCheckError` of ``check``."""
    try:
        return fn(*args)
    except MethodCheckError:
        raise
    except Exception as exc:
        raise MethodCheckError(check, f"{what} raised {type(exc).__name__}: {exc}") from exc


@contextlib.contextmanager
def global_rng(seed: int) -> Iterator[None]:
    """Seed Python's, NumPy's and torch's *global* generators with ``seed``; restore them afterwards."""
    import torch

    py_state, np_state, torch_state = random.getstate(), np.random.get_state(), torch.random.get_rng_state()
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    try:
        yield
    finally:
        random.setstate(py_state)
        np.random.set_state(np_state)
        torch.random.set_rng_state(torch_state)


def _predict(check: str, method: Any, obs: np.ndarray) -> np.ndarray:
    out = _call(check, "predict", method.predict, obs.copy())
    if not isinstance(out, np.ndarray):
        raise MethodCheckError(check, f"predict must return a numpy.ndarray, got {type(out).__module__}."
                                      f"{type(out).__qualname__} (convert tensors with .cpu().numpy())")
    return out


def _adapted(check: str, pretrained: Any, support: Support) -> Any:
    method = _call(check, "copy.deepcopy(pretrained method)", copy.deepcopy, pretrained)
    _call(check, f"adapt (K={support.shots})", method.adapt, support)
    return method


def _max_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)))) if a.size else 0.0


def _same(a: np.ndarray, b: np.ndarray, atol: float = ATOL) -> bool:
    return a.shape == b.shape and bool(np.allclose(a, b, atol=atol, rtol=0.0, equal_nan=True))


def _snapshot(trajs: Sequence[Trajectories]) -> list[dict[str, np.ndarray]]:
    return [{f.name: getattr(t, f.name).copy() for f in dataclasses.fields(Trajectories)} for t in trajs]


def _changed(trajs: Sequence[Trajectories], snap: list[dict[str, np.ndarray]]) -> list[str]:
    return [f"{name}" for t, s in zip(trajs, snap, strict=True) for name, a in s.items()
            if not np.array_equal(getattr(t, name), a, equal_nan=True)]


def _act_dim(space: gym.spaces.Box) -> int:
    return int(space.shape[0])  # type: ignore[index]


# --------------------------------------------------------------------------------------------------
# The checks
# --------------------------------------------------------------------------------------------------


def check_protocol(cls: type) -> None:
    """The class has a ``Config`` dataclass (constructible with defaults), a bool ``uses_folds`` and
    callable ``pretrain``, ``adapt``, ``predict`` (the :class:`~fsbench.method.Method` protocol)."""
    from fsbench.registry import protocol_problems

    problems = protocol_problems(cls)
    if problems:
        name = getattr(cls, "__qualname__", repr(cls))
        raise MethodCheckError("protocol", f"{name} does not implement the fsbench Method protocol: "
                                           + "; ".join(problems))


def check_config_ranges(cls: type) -> None:
    """The Config's defaults lie in their declared ranges (:func:`fsbench.method.ranged`), and building
    the Config with an out-of-range value (NaN, or a non-choice) raises, i.e. its ``__post_init__``
    calls :func:`fsbench.method.check_config`. A Config that declares no ranges passes."""
    config_cls = cls.Config  # type: ignore[attr-defined]
    try:
        default = config_cls()
    except ConfigRangeError as exc:
        raise MethodCheckError("config_ranges", f"a default is outside its declared range: {exc}") from exc
    for f in dataclasses.fields(default):
        bounds = f.metadata.get(RANGE)
        if bounds is None:
            continue
        bad: Any = "<not one of the choices>" if bounds.choices is not None else float("nan")
        if isinstance(getattr(default, f.name), tuple):
            bad = (bad,)
        try:
            dataclasses.replace(default, **{f.name: bad})
        except ConfigRangeError:
            continue
        raise MethodCheckError("config_ranges", f"{config_cls.__qualname__}.{f.name} declares a range but "
                                                f"{f.name}={bad!r} was accepted: add `def __post_init__(self): "
                                                "fsbench.method.check_config(self)` to the Config")


def check_state_dict(factory: Callable[[], Any], pretrained: Any, support: Support, obs: np.ndarray,
                     device: str = "cpu", zero_shot: bool = True) -> None:
    """For a method with ``state_dict``/``load_state_dict`` (cached as safetensors, see
    :mod:`fsbench.pretrain_cache`): a fresh instance restored from the pretrained state through the
    cache's own encoding predicts *exactly* what the pretrained method does, before (with
    ``zero_shot``) and after adapting on ``support``. Methods without them are cached as a pickle
    (:func:`check_pickle` covers them)."""
    from fsbench.pretrain_cache import encode_state, restore_state

    name = "state_dict"
    data = _call(name, "state_dict (encoded as safetensors)", encode_state, pretrained)
    restored = _call(name, "constructing the method", factory)
    _call(name, "load_state_dict", restore_state, restored, data, device)
    pairs = [(pretrained, restored, "the restored method")] if zero_shot else []
    with global_rng(2):
        original_adapted = _adapted(name, pretrained, support)
    with global_rng(2):
        restored_adapted = _adapted(name, restored, support)
    pairs.append((original_adapted, restored_adapted, "the restored method, once adapted,"))
    for a, b, what in pairs:
        with global_rng(0):
            pa = _predict(name, a, obs)
        with global_rng(0):
            pb = _predict(name, b, obs)
        if pa.shape != pb.shape or not np.array_equal(pa, pb, equal_nan=True):
            raise MethodCheckError(name, f"{what} predicts differently from the pretrained method (max |diff| "
                                         f"{_max_diff(pa, pb) if pa.shape == pb.shape else float('nan'):.3g}): "
                                         "state_dict must hold every tensor adapt and predict use, and "
                                         "load_state_dict must restore what a state dict does not carry "
                                         "(requires_grad, eval mode, derived attributes)")


def check_pretrain(method: Any, ctx: PretrainContext) -> None:
    """``pretrain(ctx)`` runs and leaves the context's training trajectories unchanged (they are shared)."""
    tasks = _call("pretrain", "ctx.training_tasks()", ctx.training_tasks)
    trajs = [t.trajectories for t in tasks]
    snap = _snapshot(trajs)
    _call("pretrain", "pretrain", method.pretrain, ctx)
    changed = _changed(trajs, snap)
    if changed:
        raise MethodCheckError("pretrain", "pretrain modified the training tasks' arrays in place "
                                           f"({', '.join(sorted(set(changed)))}); copy them before normalising")


def check_deepcopy(pretrained: Any, obs: np.ndarray | None = None) -> Any:
    """The pretrained method survives ``copy.deepcopy`` (the runner copies it for every task), and the
    copy predicts what the original does when ``obs`` is given. Returns the copy."""
    clone = _call("deepcopy", "copy.deepcopy(pretrained method)", copy.deepcopy, pretrained)
    if clone is pretrained or type(clone) is not type(pretrained):
        raise MethodCheckError("deepcopy", f"copy.deepcopy returned {clone!r}, not a new {type(pretrained).__name__}")
    if obs is not None:
        _check_clone_predicts("deepcopy", pretrained, clone, obs, "the copy", "a deep copy of the pretrained method",
                              "__deepcopy__/__getstate__")
    return clone


def _check_clone_predicts(check: str, original: Any, clone: Any, obs: np.ndarray, clone_name: str, what: str,
                          hooks: str) -> None:
    """``clone`` predicts exactly what ``original`` does on ``obs`` (same global RNG state for both)."""
    # Loose conversion: the output's type and shape are check_predict_shapes' business.
    with global_rng(0):
        a = np.asarray(_call(check, "predict", original.predict, obs.copy()))
    with global_rng(0):
        b = np.asarray(_call(check, f"predict (on {clone_name})", clone.predict, obs.copy()))
    if not _same(a, b):
        raise MethodCheckError(check, f"{what} predicts differently from the original "
                                      f"(max |diff| {_max_diff(a, b):.3g}): state lost in {hooks}?")


def check_pickle(pretrained: Any, obs: np.ndarray | None = None) -> None:
    """The pretrained method survives ``pickle`` (the runner caches a method without ``state_dict`` as a
    checksummed pickle, and the pytest plugin pickles unregistered classes), and the unpickled copy
    predicts the same when ``obs`` is given."""
    import pickle

    data = _call("pickle", "pickle.dumps(pretrained method)", pickle.dumps, pretrained)
    clone = _call("pickle", "pickle.loads", pickle.loads, data)
    if obs is not None:
        _check_clone_predicts("pickle", pretrained, clone, obs, "the unpickled copy",
                              "the unpickled pretrained method", "__getstate__")


def check_adapt(pretrained: Any, support: Support) -> Any:
    """A deep copy of ``pretrained`` adapts on ``support`` without error and without writing into the
    support's arrays. Returns the adapted copy."""
    trajs = [support.trajectories]
    snap = _snapshot(trajs)
    method = _adapted("adapt", pretrained, support)
    changed = _changed(trajs, snap)
    if changed:
        raise MethodCheckError("adapt", f"adapt (K={support.shots}) modified the support's arrays in place "
                                        f"({', '.join(sorted(set(changed)))}); copy them before normalising")
    return method


def check_predict_shapes(method: Any, obs: np.ndarray, act_dim: int) -> None:
    """``predict`` returns a floating ``numpy.ndarray`` of shape ``(N, act_dim)`` for N=1 and N=len(obs)."""
    for n in sorted({1, len(obs)}):
        out = _predict("predict_shapes", method, obs[:n])
        if out.shape != (n, act_dim):
            raise MethodCheckError("predict_shapes", f"predict on obs of shape {obs[:n].shape} returned shape "
                                                     f"{out.shape}, expected {(n, act_dim)}")
        if not np.issubdtype(out.dtype, np.floating):
            raise MethodCheckError("predict_shapes", f"predict returned dtype {out.dtype}; actions must be floats "
                                                     "(float32 preferred)")


def check_finite(method: Any, obs: np.ndarray) -> None:
    """Every predicted action is finite (no NaN or inf)."""
    out = _predict("finite", method, obs)
    bad = ~np.isfinite(out)
    if bad.any():
        rows = np.flatnonzero(bad.any(axis=tuple(range(1, out.ndim))))
        raise MethodCheckError("finite", f"predict returned {int(bad.sum())} non-finite values "
                                         f"(in {len(rows)} of {len(out)} rows, first row {int(rows[0])})")


def check_action_range(method: Any, obs: np.ndarray, action_space: gym.spaces.Box) -> None:
    """Every predicted action lies in the env's action range (``[-1, 1]``): the env would clip the rest,
    so out-of-range actions score a query loss the policy does not really have."""
    problem = action_range_problem(_predict("action_range", method, obs), action_space)
    if problem is not None:  # the very check the runner fails a cell on
        raise MethodCheckError("action_range", problem)


def check_input_unmodified(method: Any, obs: np.ndarray) -> None:
    """``predict`` does not write into the observations it is given (the harness reuses them)."""
    given = obs.copy()
    _call("input_unmodified", "predict", method.predict, given)
    if not np.array_equal(given, obs, equal_nan=True):
        raise MethodCheckError("input_unmodified", "predict modified its input observations in place "
                                                   f"(max |change| {_max_diff(given, obs):.3g}); copy before normalising")


def check_zero_shot(pretrained: Any, obs: np.ndarray, action_space: gym.spaces.Box) -> None:
    """The pretrained method predicts valid actions before any ``adapt`` (the zero-shot baseline, and
    what :func:`check_no_carry_over` compares against)."""
    try:
        out = _predict("zero_shot", pretrained, obs)
    except MethodCheckError as exc:
        raise MethodCheckError("zero_shot", f"{exc.message} (before any adapt; if the method cannot act before "
                                            "adapt, check it with zero_shot=False)") from exc.__cause__
    act_dim = _act_dim(action_space)
    if out.shape != (len(obs), act_dim):
        raise MethodCheckError("zero_shot", f"before adapt, predict returned shape {out.shape}, "
                                            f"expected {(len(obs), act_dim)}")
    if not np.isfinite(out).all():
        raise MethodCheckError("zero_shot", "before adapt, predict returned non-finite actions")
    if (out < action_space.low - ACTION_ATOL).any() or (out > action_space.high + ACTION_ATOL).any():
        raise MethodCheckError("zero_shot", "before adapt, predict returned actions outside the action space")


def check_no_carry_over(pretrained: Any, support_a: Support, support_b: Support, obs: np.ndarray,
                        zero_shot: bool = True) -> None:
    """Tasks are independent, as the runner assumes when it deep-copies the pretrained method per task.

    1. A copy adapted on B predicts ``ref``; (with ``zero_shot``) the pretrained method's own
       predictions are unchanged by that adaptation (catches state shared between copies: a class
       attribute, a module global, a ``__deepcopy__`` that shares tensors).
    2. A copy adapted on A, then a fresh copy adapted on B, predicts ``ref`` again (catches anything
       of A reaching B).

    Every adaptation starts from the same global RNG state, so methods that draw from the global
    generators are not mistaken for leaky ones (:func:`check_determinism` flags those).
    """
    name = "no_carry_over"
    with global_rng(0):
        before = _predict(name, pretrained, obs) if zero_shot else None
    with global_rng(1):
        ref = _predict(name, _adapted(name, pretrained, support_b), obs)
    if before is not None:
        with global_rng(0):
            after = _predict(name, pretrained, obs)
        if not _same(before, after):
            raise MethodCheckError(name, "adapting a deep copy changed the *pretrained* method's predictions "
                                         f"(max |diff| {_max_diff(before, after):.3g}): the copies share mutable "
                                         "state (a class attribute, a module global, or a __deepcopy__/"
                                         "__getstate__ that shares tensors), so every task would start from "
                                         "the previous task's weights")
    with global_rng(1):
        _predict(name, _adapted(name, pretrained, support_a), obs)
    with global_rng(1):
        again = _predict(name, _adapted(name, pretrained, support_b), obs)
    if not _same(ref, again):
        raise MethodCheckError(name, "a copy adapted on support B predicts differently after another copy was "
                                     f"adapted on support A (max |diff| {_max_diff(ref, again):.3g}): state "
                                     "from one task reaches the next (a class-level or module-level cache, "
                                     "a buffer kept outside the instance), or adapt depends on something "
                                     "other than the pretrained state, the support and support.seed "
                                     "(time, os.urandom, threads)")


def check_determinism(factory: Callable[[], Any], ctx: PretrainContext, support: Support,
                      obs: np.ndarray) -> None:
    """Two independent instances (same config), pretrained on ``ctx`` and adapted on ``support``,
    predict the same actions, and ``predict`` twice on the same input gives the same answer.

    Each run starts from a *different* global RNG state: randomness must come from ``ctx.seed`` and
    ``support.seed`` (e.g. ``torch.Generator().manual_seed(support.seed)``), so every machine
    reproduces a result. Each pretraining gets its own empty ``cache_dir``, so a cache cannot hide
    a nondeterministic pretraining.
    """
    name = "determinism"
    preds: list[np.ndarray] = []
    with tempfile.TemporaryDirectory(prefix="fsbench-check-") as tmp:
        for run in range(2):
            with global_rng(1234 + 7919 * run):
                method = _call(name, "constructing the method", factory)
                run_ctx = dataclasses.replace(ctx, cache_dir=Path(tmp) / f"run{run}")
                run_ctx.cache_dir.mkdir()
                _call(name, "pretrain", method.pretrain, run_ctx)
                method = _adapted(name, method, support)
                preds.append(_predict(name, method, obs))
                if run == 0:
                    again = _predict(name, method, obs)
                    if not _same(preds[0], again):
                        raise MethodCheckError(name, "predict is not deterministic: the same method on the same "
                                                     f"observations gave different actions (max |diff| "
                                                     f"{_max_diff(preds[0], again):.3g}); predict must return "
                                                     "the deterministic (mean) action")
    if not _same(preds[0], preds[1]):
        raise MethodCheckError(name, "two instances with the same config, pretrained on the same context and "
                                     f"adapted on the same support, predict differently (max |diff| "
                                     f"{_max_diff(preds[0], preds[1]):.3g}): the method uses unseeded randomness "
                                     "(the global random/numpy/torch generators); seed everything from ctx.seed "
                                     "and support.seed")


def check_batch_independence(method: Any, obs: np.ndarray) -> None:
    """Each row's action depends only on that row: predicting one observation alone gives the action it
    gets in a batch (catches batch statistics, e.g. BatchNorm left in training mode)."""
    batch = _predict("batch_independence", method, obs)
    idx = sorted({0, len(obs) // 2, len(obs) - 1})
    for i in idx:
        alone = _predict("batch_independence", method, obs[i:i + 1])
        if not _same(alone[0], batch[i], BATCH_ATOL):
            raise MethodCheckError("batch_independence", f"observation {i} predicted alone differs from the same "
                                                         f"observation in a batch of {len(obs)} (max |diff| "
                                                         f"{_max_diff(alone[0], batch[i]):.3g}): predict must act "
                                                         "on each row independently (BatchNorm in eval mode, no "
                                                         "batch statistics)")


# --------------------------------------------------------------------------------------------------
# Everything at once
# --------------------------------------------------------------------------------------------------


def _resolve(method: Any) -> tuple[type | None, Callable[[], Any] | None, str]:
    """(class, factory, display name) for a method class, a registered name or a zero-arg factory."""
    if isinstance(method, str):
        from fsbench.registry import get_method

        return get_method(method).load(), None, method
    if isinstance(method, type):
        return method, None, method.__qualname__
    if callable(method):
        return None, method, getattr(method, "__qualname__", repr(method))
    raise TypeError(f"check_method expects a method class, a registered name or a factory, got {method!r}")


def check_method(method: type | str | Callable[[], Any], *, config: Any = None,
                 overrides: Mapping[str, str] | None = None, env: str = "Hopper", seed: int = 0,
                 ctx: PretrainContext | None = None, supports: Sequence[Support] | None = None,
                 query_obs: np.ndarray | None = None, zero_shot: bool = True) -> CheckReport:
    """Run every conformance check on a method; raise :class:`MethodCheckError` at the first failure.

    ``method`` is a method class (built as ``cls(config)``, ``config`` defaulting to
    ``cls.Config`` with ``overrides``), a registered method name, or a zero-arg factory returning a
    fresh instance. By default the data comes from :func:`make_check_data` (real ``env`` rollouts,
    no dataset). Pass ``ctx`` and ``supports`` (at least two, from different tasks, the first with
    2+ shots) to check on real suite data instead; ``query_obs`` defaults to the supports'
    observations. ``zero_shot=False`` is for methods that cannot predict before ``adapt`` (the
    runner never asks them to); it skips the zero-shot check and the pretrained-state comparison.

    Runs in a few seconds for a cheap method: it pretrains three times and adapts eight times, on
    supports of 0 (the 0-shot task's empty support), 1 and 3 trajectories of 50 steps; data generation adds about a second, once per process.
    """
    cls, factory, label = _resolve(method)
    if factory is not None and (config is not None or overrides):
        raise TypeError("config/overrides apply to a method class or name, not to a factory")
    report = CheckReport(label)

    def step(name: str, fn: Callable[..., T], *args: Any) -> T:
        start = time.perf_counter()
        out = fn(*args)
        report.seconds[name] = report.seconds.get(name, 0.0) + time.perf_counter() - start
        if name not in report.passed:
            report.passed.append(name)
        return out

    if cls is not None:
        step("protocol", check_protocol, cls)
        step("config_ranges", check_config_ranges, cls)
        cfg = config if config is not None else method_config(cls, overrides)
        factory = functools.partial(cls, cfg)
    assert factory is not None
    with tempfile.TemporaryDirectory(prefix="fsbench-check-") as tmp:
        first = step("construct", lambda: _call("construct", "constructing the method", factory))
        if cls is None:
            step("protocol", check_protocol, type(first))
            step("config_ranges", check_config_ranges, type(first))
        uses_folds = bool(type(first).uses_folds)
        if ctx is None or supports is None:
            start = time.perf_counter()
            data = make_check_data(ctx.env if ctx is not None else env, seed=seed, uses_folds=uses_folds,
                                   cache_dir=Path(tmp) / "data")
            report.data_seconds = time.perf_counter() - start
            ctx = data.ctx if ctx is None else ctx
            supports = data.supports if supports is None else supports
            query = query_obs if query_obs is not None else data.query_obs
        else:
            query = query_obs if query_obs is not None else np.concatenate([s.obs for s in supports])[:LARGE_BATCH]
        if len(supports) < 2 or supports[0].shots < 2:
            raise ValueError("check_method needs two supports of different tasks, the first with at least 2 shots")
        query = np.ascontiguousarray(query, dtype=np.float32)
        act_dim = _act_dim(ctx.action_space)
        ctx = dataclasses.replace(ctx, cache_dir=Path(tmp) / "pretrain")
        ctx.cache_dir.mkdir()
        support_a, support_b = supports[0], supports[1]
        one_shot = Support(support_a.trajectories[0], support_a.observation_space, support_a.action_space,
                           support_a.seed + 1)

        step("pretrain", check_pretrain, first, ctx)
        pretrained = first
        step("deepcopy", check_deepcopy, pretrained)
        step("pickle", check_pickle, pretrained)
        # The runner calls adapt for 0-shot tasks too, with an empty support (fsbench.method.Method.adapt).
        empty = Support(support_a.trajectories[[]], support_a.observation_space, support_a.action_space,
                        support_a.seed + 2)
        adapted = [step("adapt", check_adapt, pretrained, s) for s in (empty, one_shot, support_a)]
        for m in adapted:
            step("predict_shapes", check_predict_shapes, m, query, act_dim)
        for m in adapted:
            step("finite", check_finite, m, query)
        for m in adapted:
            step("action_range", check_action_range, m, query, ctx.action_space)
        step("input_unmodified", check_input_unmodified, adapted[-1], query)
        if has_state_dict(pretrained):
            step("state_dict", check_state_dict, factory, pretrained, one_shot, query, ctx.device, zero_shot)
        else:
            report.skipped.append("state_dict")
        if zero_shot:
            step("zero_shot", check_zero_shot, pretrained, query, ctx.action_space)
            step("deepcopy", check_deepcopy, pretrained, query[:64])
            step("pickle", check_pickle, pretrained, query[:64])
        else:
            report.skipped.append("zero_shot")
        step("no_carry_over", check_no_carry_over, pretrained, support_a, support_b, query, zero_shot)
        step("determinism", check_determinism, factory, ctx, support_a, query)
        step("batch_independence", check_batch_independence, adapted[-1], query)
    return report


__all__ = [
    "ATOL",
    "CheckData",
    "CheckReport",
    "MethodCheckError",
    "check_action_range",
    "check_adapt",
    "check_batch_independence",
    "check_config_ranges",
    "check_deepcopy",
    "check_determinism",
    "check_finite",
    "check_input_unmodified",
    "check_method",
    "check_no_carry_over",
    "check_pickle",
    "check_predict_shapes",
    "check_pretrain",
    "check_protocol",
    "check_state_dict",
    "check_zero_shot",
    "global_rng",
    "make_check_data",
]
