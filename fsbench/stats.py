"""Interval estimates for fsbench results: bootstrap CIs of the mean and the IQM, paired comparisons,
probability of improvement and normalised scores, so a reader can tell a real difference from noise.

**What is resampled.** A cell is one (method, variant, shots, seed); its query holds ``N`` trajectories
(50 in ``mini`` at 50 shots) with one loss each (``CellResult.trajectory_losses``). The bootstrap is
*stratified by variant*: the variants of the suite are the benchmark, so they are kept fixed (as
rliable keeps its tasks fixed), which also makes every env and category stratum keep its share.
Inside each variant it is two-stage: the seeds are resampled with replacement, then the query
trajectories inside each drawn cell. Seeds carry the run-to-run noise (support choice, init,
training); trajectories carry the finite-query noise, and let a store with a single seed still get
an interval. Two-stage resampling counts the within-cell part about twice, so the intervals err on
the wide side there; with 3 seeds the seed part is under-counted by ``(S-1)/S`` (every bootstrap of
a small sample is), so neither the trajectory nor the seed level alone would be right. Cells written
before schema 2 have no trajectory losses: their stratum falls back to resampling seeds only, and
every estimate says which ``level`` it used.

**Paired.** The draws are keyed by (env, variant, shots, seeds, N) and shared by every method
(common random numbers): a bootstrap replicate picks the same seeds and the same query trajectories
for method A and method B, so differences, ratios and P(improvement) are paired per (variant, seed)
and per trajectory, as the data are (same support, same query).

**Scores.** Raw query MSE differs by an order of magnitude between envs, so ``overall`` never pools
it. The *normalised query loss* of a cell is its MSE divided by the MSE of the zero-action predictor
on the same query steps (``zero_action_loss``; a ratio of means, so resampled trajectories keep
numerator and denominator together): 1 is the trivial floor, 0 a perfect imitation. Rewards use
D4RL's normalised return ``(R - R_random) / (R_target - R_random)`` (``CellResult.normalized_return``),
with the uniform-random policy run on the same reward blocks and reset seeds. ``normalized_reward``
(``R / R_target``) keeps its old meaning. Claims compare methods by the geometric-mean ratio of their
losses over paired cells, which is scale free across envs and shots (and needs no zero-action loss).

**Definitions** (rliable's, Agarwal et al. 2021, not its code): the IQM is the mean of the middle
50 % of the scores with *fractional* trimming: sorted score ``i`` of ``n`` covers the quantile range
``[i/n, (i+1)/n]`` and weighs by its overlap with ``[0.25, 0.75]`` (equal to
``scipy.stats.trim_mean(x, 0.25)`` when ``n`` is a multiple of 4). The probability of improvement
``P(A < B)`` (lower loss is better) averages, over variants, the Mann-Whitney count of seed pairs
where A's cell beats B's, ties counting 1/2. Intervals are 95 % percentile intervals of
:data:`DEFAULT_REPS` replicates with a fixed seed, so a rerun prints identical intervals.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

import numpy as np

from fsbench.results import CellResult
from fsbench.seeding import rng

DEFAULT_REPS = 2000
"""Bootstrap replicates (rliable uses 2000 for its stratified CIs)."""
DEFAULT_SEED = 0
CONFIDENCE = 0.95
OVERALL = "overall"
"""The ``env`` of estimates that pool every env (the same name as :data:`fsbench.leaderboard.OVERALL`)."""

Metric = Literal["query_loss", "normalized_query_loss", "normalized_return", "normalized_reward"]
METRICS: tuple[str, ...] = ("query_loss", "normalized_query_loss", "normalized_return", "normalized_reward")
TRAJECTORY_METRICS: tuple[str, ...] = ("query_loss", "normalized_query_loss")
"""The metrics with one value per query trajectory (:func:`_channels`); returns are one mean per cell."""
LOWER_IS_BETTER: dict[str, bool] = {
    "query_loss": True, "normalized_query_loss": True, "zero_action_loss": True, "adapt_time_s": True,
    "reward": False, "target_reward": False, "random_reward": False, "normalized_reward": False,
    "normalized_return": False,
}
"""Which direction is better for every number a cell carries (shipped in the per-cell JSON)."""
POOLABLE: frozenset[str] = frozenset({"normalized_query_loss", "normalized_return", "normalized_reward"})
"""Metrics on a common scale across envs: only these get an ``overall`` estimate."""
LEVEL_TRAJECTORIES = "seeds+trajectories"
LEVEL_CELLS = "seeds"
"""What an estimate resampled: seeds and query trajectories, or (cells without trajectory losses) seeds only."""


# ------------------------------------------------------------------------------------------ statistics


def iqm_weights(n: int) -> np.ndarray:
    """Weights of the sorted scores in the fractional interquartile mean of ``n`` scores (sum 1)."""
    if n < 1:
        raise ValueError("the IQM needs at least one score")
    edges = np.arange(n + 1) / n
    overlap = np.clip(np.minimum(edges[1:], 0.75) - np.maximum(edges[:-1], 0.25), 0.0, None)
    return overlap / 0.5


def iqm(values: Sequence[float] | np.ndarray, axis: int = -1) -> np.ndarray | float:
    """The interquartile mean along ``axis`` (fractional trimming; see the module docstring)."""
    arr = np.sort(np.asarray(values, dtype=float), axis=axis)
    out = np.tensordot(np.moveaxis(arr, axis, -1), iqm_weights(arr.shape[axis]), axes=([-1], [0]))
    return float(out) if np.ndim(out) == 0 else out


def mean(values: Sequence[float] | np.ndarray, axis: int = -1) -> np.ndarray | float:
    """The arithmetic mean along ``axis`` (the other statistic every table reports)."""
    out = np.mean(np.asarray(values, dtype=float), axis=axis)
    return float(out) if np.ndim(out) == 0 else out


STATISTICS: dict[str, Callable[..., Any]] = {"mean": mean, "iqm": iqm}


def probability_of_improvement(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> float:
    """rliable's P(A better than B) for *lower-is-better* scores: per stratum, the fraction of pairs
    ``(a_i, b_j)`` with ``a_i < b_j`` (ties 1/2), averaged over strata. ``a[m]`` and ``b[m]`` are the
    scores of stratum ``m`` (e.g. the seeds of one variant); a stratum may hold different counts."""
    if len(a) != len(b) or not a:
        raise ValueError("probability_of_improvement needs the same, non-zero number of strata for A and B")
    per = []
    for x, y in zip(a, b, strict=True):
        xa, ya = np.asarray(x, dtype=float)[:, None], np.asarray(y, dtype=float)[None, :]
        per.append(float(np.mean((xa < ya) + 0.5 * (xa == ya))))
    return float(np.mean(per))


def percentile_interval(replicates: np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The percentile bootstrap interval of 1-D ``replicates``."""
    alpha = (1.0 - confidence) / 2
    lo, hi = np.quantile(replicates, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def stratified_bootstrap(strata: Sequence[np.ndarray], statistic: Callable[..., Any] = mean, reps: int = DEFAULT_REPS,
                         seed: int = DEFAULT_SEED, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """(estimate, low, high) of ``statistic`` over the pooled values of ``strata`` (1-D arrays), resampling
    each stratum's values with replacement, independently, ``reps`` times. The plain building block
    (tested for coverage); :class:`Bootstrap` is the two-stage, paired version for results."""
    gen = np.random.default_rng(seed)
    arrays = [np.asarray(s, dtype=float) for s in strata]
    draws = np.concatenate([a[gen.integers(0, len(a), size=(reps, len(a)))] for a in arrays], axis=1)
    lo, hi = percentile_interval(np.asarray(statistic(draws, axis=-1)), confidence)
    return float(statistic(np.concatenate(arrays))), lo, hi


# ------------------------------------------------------------------------------------------ results data


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its bootstrap interval, for one (method, env, shots, metric, statistic)."""

    method: str
    env: str
    shots: int
    metric: str
    statistic: str
    value: float
    low: float
    high: float
    n_cells: int
    n_variants: int
    level: str
    """What was resampled: :data:`LEVEL_TRAJECTORIES`, or :data:`LEVEL_CELLS` where cells lack trajectory losses."""

    def to_dict(self) -> dict[str, Any]:
        """A flat JSON-able dict (with ``lower_is_better``)."""
        return {**asdict(self), "lower_is_better": LOWER_IS_BETTER[self.metric]}


def labelled(cells: Iterable[CellResult]) -> list[tuple[str, CellResult]]:
    """The ok cells with their display labels (``method``, or ``method@hash`` for several configs)."""
    from fsbench.leaderboard import method_labels

    ok = [c for c in cells if c.status == "ok" and c.query_loss is not None]
    labels = method_labels(ok)
    return [(labels[(c.key.method, c.config_hash)], c) for c in ok]


def _channels(cell: CellResult, metric: str, trajectories: bool) -> list[Sequence[float]] | None:
    """The aligned per-trajectory arrays a metric needs (length-1 arrays at cell level), or None if absent."""
    if metric == "query_loss":
        if trajectories and cell.trajectory_losses:
            return [cell.trajectory_losses]
        return [[cell.query_loss]]  # type: ignore[list-item]
    if metric == "normalized_query_loss":
        if trajectories and cell.trajectory_losses and cell.trajectory_zero_losses:
            return [cell.trajectory_losses, cell.trajectory_zero_losses]
        if cell.zero_action_loss:
            return [[cell.query_loss], [cell.zero_action_loss]]  # type: ignore[list-item]
        return None
    value = getattr(cell, metric)
    return None if value is None else [[value]]


def cell_value(cell: CellResult, metric: str) -> float | None:
    """The cell's score for ``metric`` (what tables average): the stored scalars, never a re-derived mean."""
    value = getattr(cell, metric)
    return None if value is None else float(value)


_CELL_FN: dict[str, Callable[..., np.ndarray]] = {
    "query_loss": lambda loss: loss,
    "normalized_query_loss": lambda loss, zero: loss / zero,
    "normalized_return": lambda value: value,
    "normalized_reward": lambda value: value,
}
"""Cell score from the (resampled) means of its channels."""


@dataclass(frozen=True)
class _Stratum:
    env: str
    category: str
    variant: str
    seeds: tuple[int, ...]


class Bootstrap:
    """Two-stage, variant-stratified, paired bootstrap replicates of the cells of a results set.

    ``replicates(label, shots, metric, ...)`` returns the point score of every selected cell and a
    ``(reps, n_cells)`` matrix of their bootstrap replicates; columns line up across methods (same
    variant and seed), and every method sees the same seed and trajectory draws, so a difference of two
    methods' matrices is a paired bootstrap. Replicates are cached, so tables, figures, comparisons and
    claims computed from one ``Bootstrap`` agree with each other and cost one resampling.
    """

    def __init__(self, cells: Iterable[CellResult] | Iterable[tuple[str, CellResult]], reps: int = DEFAULT_REPS,
                 seed: int = DEFAULT_SEED, confidence: float = CONFIDENCE) -> None:
        items = list(cells)
        pairs: list[tuple[str, CellResult]] = (
            items if items and isinstance(items[0], tuple) else labelled(items))  # type: ignore[assignment,arg-type]
        self.reps, self.seed, self.confidence = reps, seed, confidence
        self._cells: dict[tuple[str, int, str, str], dict[int, CellResult]] = defaultdict(dict)
        for label, c in pairs:
            self._cells[(label, c.key.shots, c.key.env, c.key.variant)][c.key.seed] = c
        self._category = {(c.key.env, c.key.variant): c.key.fold for _, c in pairs}
        self.labels = sorted({k[0] for k in self._cells})
        self.shots = sorted({k[1] for k in self._cells})
        self.envs = sorted({k[2] for k in self._cells})
        self._index: dict[tuple[str, int], list[tuple[str, str]]] = defaultdict(list)
        for lab, k, env, variant in sorted(self._cells):
            self._index[(lab, k)].append((env, variant))
        self._draws: dict[tuple[Any, ...], tuple[np.ndarray, np.ndarray]] = {}
        self._cache: dict[tuple[Any, ...], np.ndarray] = {}

    # -- selection -----------------------------------------------------------------------------

    def strata(self, label: str, shots: int, envs: Sequence[str] | None = None,
               categories: Sequence[str] | None = None) -> list[_Stratum]:
        """The variants ``label`` has cells for at ``shots`` (in env, variant order), optionally filtered."""
        out = []
        for env, variant in self._index.get((label, shots), ()):
            if envs is not None and env not in envs:
                continue
            category = self._category[(env, variant)]
            if categories is not None and category not in categories:
                continue
            out.append(_Stratum(env, category, variant, tuple(sorted(self._cells[(label, shots, env, variant)]))))
        return out

    def cells(self, label: str, shots: int, stratum: _Stratum) -> list[CellResult]:
        by_seed = self._cells[(label, shots, stratum.env, stratum.variant)]
        return [by_seed[s] for s in stratum.seeds]

    # -- resampling ----------------------------------------------------------------------------

    def _draw(self, shots: int, stratum: _Stratum, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Seed slots ``(reps, S)`` and trajectory indices ``(reps, S, n)`` of one stratum, shared by all methods."""
        key = (shots, stratum, n)
        if key not in self._draws:
            gen = rng("fsbench.stats", self.seed, self.reps, stratum.env, stratum.variant, shots, stratum.seeds, n)
            s = len(stratum.seeds)
            self._draws[key] = (gen.integers(0, s, size=(self.reps, s)), gen.integers(0, n, size=(self.reps, s, n)))
        return self._draws[key]

    def _stratum(self, label: str, shots: int, metric: str, stratum: _Stratum,
                 level: str | None) -> tuple[np.ndarray, np.ndarray, str] | None:
        """Point scores ``(S,)``, replicates ``(reps, S)`` and level of one stratum (None: metric absent)."""
        cells = self.cells(label, shots, stratum)
        points = [cell_value(c, metric) for c in cells]
        if any(p is None for p in points):
            return None
        chans = [_channels(c, metric, level != LEVEL_CELLS) for c in cells]
        if any(ch is None for ch in chans):
            return None
        lengths = {len(a) for ch in chans for a in ch}  # type: ignore[union-attr]
        use_level = LEVEL_TRAJECTORIES if len(lengths) == 1 and lengths != {1} else LEVEL_CELLS
        if level is not None and use_level != level:  # paired partner resampled otherwise: follow it
            use_level = LEVEL_CELLS
        if use_level == LEVEL_CELLS:
            chans = [_channels(c, metric, False) for c in cells]
        key = (label, shots, metric, stratum, use_level)
        if key not in self._cache:
            arr = np.asarray(chans, dtype=float)  # (S, k, n)
            seeds, traj = self._draw(shots, stratum, arr.shape[2])
            picked = arr[seeds[..., None], :, traj]  # (reps, S, n, k)
            means = picked.mean(axis=2)  # (reps, S, k)
            self._cache[key] = _CELL_FN[metric](*np.moveaxis(means, -1, 0))
        return np.asarray(points, dtype=float), self._cache[key], use_level

    def level(self, label: str, shots: int, stratum: _Stratum) -> str:
        """The level a stratum can be resampled at (trajectories when every cell has equal-length losses)."""
        cells = self.cells(label, shots, stratum)
        lengths = {len(c.trajectory_losses) if c.trajectory_losses else 0 for c in cells}
        return LEVEL_TRAJECTORIES if len(lengths) == 1 and 0 not in lengths else LEVEL_CELLS

    def replicates(self, label: str, shots: int, metric: str, envs: Sequence[str] | None = None,
                   categories: Sequence[str] | None = None, strata: Sequence[_Stratum] | None = None,
                   level: dict[_Stratum, str] | None = None) -> tuple[np.ndarray, np.ndarray, list[_Stratum], str] | None:
        """(points ``(n,)``, replicates ``(reps, n)``, strata, level) of ``label``'s cells; None if absent.

        ``strata`` (with seeds) overrides the selection: pass the common strata of two methods to pair them.
        """
        chosen = list(strata) if strata is not None else self.strata(label, shots, envs, categories)
        if not chosen:
            return None
        points, reps, levels = [], [], set()
        for st in chosen:
            got = self._stratum(label, shots, metric, st, None if level is None else level.get(st))
            if got is None:
                return None
            points.append(got[0])
            reps.append(got[1])
            levels.add(got[2])
        level_name = LEVEL_TRAJECTORIES if levels == {LEVEL_TRAJECTORIES} else LEVEL_CELLS
        return np.concatenate(points), np.concatenate(reps, axis=1), chosen, level_name

    # -- estimates -----------------------------------------------------------------------------

    def estimate(self, label: str, shots: int, metric: str, statistic: str = "mean", env: str = OVERALL,
                 categories: Sequence[str] | None = None) -> Estimate | None:
        """The ``statistic`` of ``label``'s scores at ``shots`` in ``env`` (or pooled) with its interval."""
        if env == OVERALL and metric not in POOLABLE:
            raise ValueError(f"{metric} is not comparable across envs; pool {sorted(POOLABLE)} instead")
        got = self.replicates(label, shots, metric, None if env == OVERALL else [env], categories)
        if got is None:
            return None
        points, reps, strata, level = got
        fn = STATISTICS[statistic]
        lo, hi = percentile_interval(np.asarray(fn(reps, axis=-1)), self.confidence)
        return Estimate(label, env, shots, metric, statistic, float(fn(points)), lo, hi, len(points),
                        len({(s.env, s.variant) for s in strata}), level)

    def estimates(self, metrics: Sequence[str] = METRICS, statistics: Sequence[str] = ("mean", "iqm")) -> list[Estimate]:
        """Every (label, env incl. ``overall`` for poolable metrics, shots, metric, statistic) estimate."""
        out = []
        for metric in metrics:
            envs = [*self.envs, *([OVERALL] if metric in POOLABLE else [])]
            for env in envs:
                for label in self.labels:
                    for shots in self.shots:
                        for statistic in statistics:
                            e = self.estimate(label, shots, metric, statistic, env)
                            if e is not None:
                                out.append(e)
        return out

    def paired(self, a: str, b: str, shots: int, metric: str = "query_loss", envs: Sequence[str] | None = None,
               b_shots: int | None = None, b_label: str | None = None) -> Comparison | None:
        """Paired comparison of ``a`` with ``b`` over their common (variant, seed) cells (see :class:`Comparison`).

        ``b_shots`` compares ``a`` at ``shots`` with ``b`` at other shots (same method: does loss fall
        with shots?); the pairing then is by (variant, seed), and the draws are ``a``'s.
        """
        b_shots = shots if b_shots is None else b_shots
        sa = {(s.env, s.variant): s for s in self.strata(a, shots, envs)}
        sb = {(s.env, s.variant): s for s in self.strata(b, b_shots, envs)}
        common = []
        for key in sorted(set(sa) & set(sb)):
            seeds = tuple(sorted(set(sa[key].seeds) & set(sb[key].seeds)))
            if seeds:
                common.append(replace(sa[key], seeds=seeds))
        if not common:
            return None
        levels = {st: LEVEL_CELLS if LEVEL_CELLS in (self.level(a, shots, st), self.level(b, b_shots, st))
                  else LEVEL_TRAJECTORIES for st in common}
        if b_shots != shots:  # different queries: only the seeds pair up
            levels = dict.fromkeys(common, LEVEL_CELLS)
        ga = self.replicates(a, shots, metric, strata=common, level=levels)
        if b_shots == shots:
            gb = self.replicates(b, shots, metric, strata=common, level=levels)
        else:  # resample b's cells with a's seed slots: build b's replicates on a's draws
            gb = self._replicates_on(b, b_shots, a_shots=shots, metric=metric, strata=common)
        if ga is None or gb is None:
            return None
        (pa, ra, _, level), (pb, rb, _, _) = ga, gb
        return _comparison(a, b, shots, b_shots, metric, envs, pa, ra, pb, rb, common, level, self.confidence)

    def _replicates_on(self, label: str, shots: int, a_shots: int, metric: str,
                       strata: Sequence[_Stratum]) -> tuple[np.ndarray, np.ndarray, list[_Stratum], str] | None:
        """Cell-level replicates of ``label`` at ``shots`` using the seed draws of ``a_shots`` (pairs across shots)."""
        points, reps = [], []
        for st in strata:
            cells = self.cells(label, shots, st)
            values = [cell_value(c, metric) for c in cells]
            if any(v is None for v in values):
                return None
            arr = np.asarray(values, dtype=float)
            seeds, _ = self._draw(a_shots, st, 1)
            points.append(arr)
            reps.append(arr[seeds])
        return np.concatenate(points), np.concatenate(reps, axis=1), list(strata), LEVEL_CELLS


# ------------------------------------------------------------------------------------------ comparisons


@dataclass(frozen=True)
class Comparison:
    """A paired comparison of A with B (lower is better for losses) over their common (variant, seed) cells.

    ``diff`` is mean(A) - mean(B) with its interval; ``ratio`` the geometric mean of A/B over the pairs
    (scale free: 0.8 means A's loss is 20 % lower); ``p_improvement`` rliable's P(A < B), per variant
    over seed pairs, averaged over variants.
    """

    a: str
    b: str
    shots: int
    b_shots: int
    metric: str
    env: str
    mean_a: float
    mean_b: float
    diff: tuple[float, float, float]
    ratio: tuple[float, float, float]
    p_improvement: tuple[float, float, float]
    n_pairs: int
    level: str

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "lower_is_better": LOWER_IS_BETTER[self.metric]}


def _p_improvement(points_a: np.ndarray, points_b: np.ndarray, strata: Sequence[_Stratum]) -> np.ndarray:
    """P(A < B) per replicate row: ``points_*`` are ``(..., n)`` with columns grouped by stratum."""
    out, start = [], 0
    for st in strata:
        s = len(st.seeds)
        xa = points_a[..., start:start + s, None]
        yb = points_b[..., None, start:start + s]
        out.append(np.mean((xa < yb) + 0.5 * (xa == yb), axis=(-2, -1)))
        start += s
    return np.mean(out, axis=0)


def _comparison(a: str, b: str, shots: int, b_shots: int, metric: str, envs: Sequence[str] | None,
                pa: np.ndarray, ra: np.ndarray, pb: np.ndarray, rb: np.ndarray, strata: Sequence[_Stratum],
                level: str, confidence: float) -> Comparison:
    def interval(point: float, reps: np.ndarray) -> tuple[float, float, float]:
        return (float(point), *percentile_interval(reps, confidence))

    with np.errstate(divide="ignore", invalid="ignore"):
        log_point = np.log(pa / pb)
        log_reps = np.log(ra / rb)
    env = OVERALL if envs is None else ",".join(envs)
    diff = interval(float(np.mean(pa - pb)), np.mean(ra - rb, axis=1))
    lr = interval(float(np.mean(log_point)), np.mean(log_reps, axis=1))
    ratio = (math.exp(lr[0]), math.exp(lr[1]), math.exp(lr[2])) if all(np.isfinite(lr)) else (math.nan,) * 3
    p = interval(float(_p_improvement(pa, pb, strata)), _p_improvement(ra, rb, strata))
    return Comparison(a, b, shots, b_shots, metric, env, float(np.mean(pa)), float(np.mean(pb)), diff, ratio, p,
                      len(pa), level)


def compare_sources(base: Iterable[CellResult], new: Iterable[CellResult], methods: Sequence[str] | None = None,
                    reps: int = DEFAULT_REPS, seed: int = DEFAULT_SEED) -> list[Comparison]:
    """NEW vs BASE for every method label, env (and overall) and shots both hold: A = new, B = base.

    Per env the raw query loss is compared; overall the normalised query loss when both sides have
    zero-action losses, else the query loss (the ratio, not the difference, is then the scale-free number).
    """
    tagged = [(f"base:{label}", c) for label, c in labelled(base)] + [(f"new:{label}", c) for label, c in labelled(new)]
    boot = Bootstrap(tagged, reps=reps, seed=seed)
    names = sorted({lab.split(":", 1)[1] for lab in boot.labels if lab.startswith("new:")}
                   & {lab.split(":", 1)[1] for lab in boot.labels if lab.startswith("base:")})
    if methods:
        names = [n for n in names if n in methods]
    out = []
    for name in names:
        for shots in boot.shots:
            for env in boot.envs:
                c = boot.paired(f"new:{name}", f"base:{name}", shots, "query_loss", [env])
                if c is not None:
                    out.append(c)
            c = (boot.paired(f"new:{name}", f"base:{name}", shots, "normalized_query_loss")
                 or boot.paired(f"new:{name}", f"base:{name}", shots, "query_loss"))
            if c is not None and len(boot.envs) > 1:
                out.append(c)
    return [replace(c, a=c.a.split(":", 1)[1], b=c.b.split(":", 1)[1]) for c in out]


def regressed(c: Comparison, tolerance: float = 0.01) -> bool:
    """Whether A (new) is worse than B (base) beyond its interval: the whole ratio CI above ``1 + tolerance``.

    ``tolerance`` (relative) absorbs last-bit differences between machines; an identical rerun has ratio 1.
    """
    low = c.ratio[1]
    return bool(np.isfinite(low) and low > 1.0 + tolerance) if LOWER_IS_BETTER[c.metric] else bool(
        np.isfinite(c.ratio[2]) and c.ratio[2] < 1.0 - tolerance)


# ------------------------------------------------------------------------------------------ claims


Relation = Literal["less", "greater", "similar", "not_less"]
Verdict = Literal["holds", "does not hold", "undecided", "not measured"]


@dataclass(frozen=True)
class Contrast:
    """Method ``a`` at ``shots`` against method ``b`` at ``b_shots`` (default: the same shots)."""

    a: str
    b: str
    shots: int
    b_shots: int | None = None

    def describe(self) -> str:
        if self.b_shots is not None and self.b_shots != self.shots:
            return f"{self.a}@{self.shots} vs {self.b}@{self.b_shots}"
        return f"{self.a} vs {self.b} @{self.shots}"


@dataclass(frozen=True)
class ClaimSpec:
    """One qualitative claim of the paper, as data: every contrast must satisfy ``relation``.

    ``relation`` is about A's loss relative to B's, decided by the paired ratio interval:
    ``less`` (A better: the whole CI below 1), ``greater`` (A worse), ``similar`` (CI inside
    ``[1/(1+margin), 1+margin]``) or ``not_less`` (A not better by more than the margin). ``each_env``
    decides every env separately (the paper's "in all three environments"); otherwise envs are pooled.
    """

    id: str
    quote: str
    """The paper's sentence, briefly."""
    where: str
    """Where in the paper (section)."""
    contrasts: tuple[Contrast, ...]
    relation: Relation
    each_env: bool = False
    margin: float = 0.10
    """Equivalence margin of ``similar`` and ``not_less`` (relative, on the ratio)."""


@dataclass(frozen=True)
class ContrastResult:
    contrast: Contrast
    env: str
    ratio: tuple[float, float, float] | None
    verdict: Verdict
    level: str | None


@dataclass(frozen=True)
class ClaimResult:
    claim: ClaimSpec
    verdict: Verdict
    contrasts: tuple[ContrastResult, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.claim.id, "quote": self.claim.quote, "where": self.claim.where,
            "relation": self.claim.relation, "margin": self.claim.margin, "verdict": self.verdict,
            "contrasts": [{"a": r.contrast.a, "b": r.contrast.b, "shots": r.contrast.shots,
                           "b_shots": r.contrast.b_shots if r.contrast.b_shots is not None else r.contrast.shots,
                           "env": r.env, "ratio": r.ratio, "verdict": r.verdict, "level": r.level}
                          for r in self.contrasts],
        }


def relation_verdict(relation: Relation, low: float, high: float, margin: float = 0.10) -> Verdict:
    """Decide one relation from the ratio interval ``[low, high]`` of A/B (see :class:`ClaimSpec`)."""
    upper, lower = 1.0 + margin, 1.0 / (1.0 + margin)
    if relation == "less":
        return "holds" if high < 1.0 else "does not hold" if low > 1.0 else "undecided"
    if relation == "greater":
        return "holds" if low > 1.0 else "does not hold" if high < 1.0 else "undecided"
    if relation == "similar":
        if lower <= low and high <= upper:
            return "holds"
        return "does not hold" if low > upper or high < lower else "undecided"
    if relation == "not_less":
        return "holds" if low >= lower else "does not hold" if high < lower else "undecided"
    raise ValueError(f"unknown relation {relation!r}")


def combine(verdicts: Sequence[Verdict]) -> Verdict:
    """All-of: any contrast that does not hold breaks the claim; it holds only when every contrast does."""
    measured = [v for v in verdicts if v != "not measured"]
    if not measured or len(measured) < len(verdicts):
        return "does not hold" if "does not hold" in measured else "not measured"
    if "does not hold" in measured:
        return "does not hold"
    return "holds" if all(v == "holds" for v in measured) else "undecided"


def decide_claim(boot: Bootstrap, claim: ClaimSpec) -> ClaimResult:
    """Evaluate every contrast of ``claim`` (per env when ``each_env``) and combine the verdicts."""
    results = []
    env_sets: list[list[str] | None] = [[e] for e in boot.envs] if claim.each_env else [None]
    for contrast in claim.contrasts:
        for envs in env_sets:
            env = OVERALL if envs is None else envs[0]
            c = boot.paired(contrast.a, contrast.b, contrast.shots, "query_loss", envs, b_shots=contrast.b_shots)
            if c is None or not all(np.isfinite(c.ratio)):
                results.append(ContrastResult(contrast, env, None, "not measured", None))
                continue
            verdict = relation_verdict(claim.relation, c.ratio[1], c.ratio[2], claim.margin)
            results.append(ContrastResult(contrast, env, c.ratio, verdict, c.level))
    return ClaimResult(claim, combine([r.verdict for r in results]), tuple(results))


def _each(a: str, others: Sequence[str], shots: Sequence[int]) -> tuple[Contrast, ...]:
    return tuple(Contrast(a, b, k) for k in shots for b in others)


_ADAPTED = (1, 10, 25, 50)
_METHODS = ("scratch", "finetune", "headft", "maml", "multitask")

PAPER_CLAIMS: tuple[ClaimSpec, ...] = (
    ClaimSpec("loss_falls_with_shots",
              "The general trend show that for all methods the loss decreases as the number of shots increases.",
              "Fig. loss vs shots", tuple(Contrast(m, m, hi, lo) for m in _METHODS
                                          for lo, hi in ((0, 1), (1, 10), (10, 25), (25, 50))), "less"),
    ClaimSpec("ft_beats_scratch_high_shots",
              "Comparing Fine-Tuning with Scratch we see that the former does better in all conditions; "
              "e.g. in the 50-shot condition ... 0.004 vs 0.009 on Hopper",
              "Analysis of the high-shot setting", _each("finetune", ["scratch"], (25, 50)), "less", each_env=True),
    ClaimSpec("ft_beats_scratch_10_shots",
              "At 10-shot Fine-Tuning outperforms both Scratch and Head Fine-Tuning by a substantial margin.",
              "Analysis of the low-shot setting", _each("finetune", ["scratch", "headft"], (10,)), "less"),
    ClaimSpec("ft_scratch_similar_1_shot",
              "in the one-shot condition the two methods perform similarly",
              "Comparing individual results (Fine-Tuning vs. Scratch)", (Contrast("finetune", "scratch", 1),),
              "similar"),
    ClaimSpec("headft_worst",
              "fine-tuning the linear head significantly degrades the performance in all conditions",
              "Comparing individual results (Fine-Tuning vs. Head Fine-Tuning)",
              _each("headft", ["scratch", "finetune", "maml", "multitask"], _ADAPTED), "greater", each_env=True),
    ClaimSpec("headft_worse_than_scratch", "Head Fine-Tuning is less effective than Scratch.",
              "Comparing individual results (Fine-Tuning vs. Head Fine-Tuning)",
              _each("headft", ["scratch"], _ADAPTED), "greater"),
    ClaimSpec("maml_beats_ft_1_shot",
              "In 1-shot we observe the largest gap between Fine-Tuning and Meta-Learning, with an average loss of "
              "0.07 vs. 0.04 on Hopper, 0.12 vs. 0.01 on Halfcheetah, and 0.09 vs. 0.05 on Walker2d.",
              "Analysis of the low-shot setting", (Contrast("maml", "finetune", 1),), "less", each_env=True),
    ClaimSpec("multitask_beats_ft_1_shot",
              "Overall, Meta-learning and Multi-Task are more effective than Fine-Tuning in this scenario",
              "Analysis of the low-shot setting", (Contrast("multitask", "finetune", 1),), "less"),
    ClaimSpec("maml_ft_similar_high_shots",
              "At 25-shot and 50-shot there is no significant difference between Fine-Tuning and Meta-Learning",
              "Analysis of the high-shot setting", _each("maml", ["finetune"], (25, 50)), "similar"),
    ClaimSpec("multitask_best_high_shots", "we observe that Multi-Task is the best performing method at higher shots.",
              "Analysis of the high-shot setting", _each("multitask", ["scratch", "finetune", "headft", "maml"], (25, 50)),
              "less"),
    ClaimSpec("multitask_beats_maml",
              "there is a performance advantage of Multi-Task over Meta-Learning, even though both methods have access "
              "to the same type of data.", "Comparing individual results (Fine-Tuning vs. Multi-Task)",
              _each("multitask", ["maml"], _ADAPTED), "less"),
    ClaimSpec("headft_equals_ft_0_shot",
              "The performance of Head Fine-Tuning is identical to Fine-Tuning in this condition",
              "Analysis of the 0-shot setting", (Contrast("headft", "finetune", 0),), "similar", margin=0.001),
    ClaimSpec("ft_not_better_than_scratch_0_shot",
              "Fine-Tuning performs similarly to or worse than Scratch, with an average loss of 0.61 vs. 0.35 in favor "
              "of Scratch for the Hopper environment", "Analysis of the 0-shot setting",
              (Contrast("finetune", "scratch", 0),), "not_less", each_env=True),
    ClaimSpec("maml_beats_ft_0_shot",
              "The situation is different for Meta-Learning, that does better at 0-shot in all three environments.",
              "Analysis of the 0-shot setting", (Contrast("maml", "finetune", 0),), "less", each_env=True),
    ClaimSpec("multitask_beats_ft_0_shot",
              "Similar results are also observed when comparing Fine-Tuning and Multi-Task.",
              "Analysis of the 0-shot setting", (Contrast("multitask", "finetune", 0),), "less", each_env=True),
)
"""The paper's qualitative claims about query loss that this grid can decide (quotes from its text)."""


def decide_claims(boot: Bootstrap, claims: Sequence[ClaimSpec] = PAPER_CLAIMS) -> list[ClaimResult]:
    """Every claim decided on ``boot``'s cells (``not measured`` where a method or shot count is missing)."""
    return [decide_claim(boot, c) for c in claims]


__all__ = [
    "CONFIDENCE", "DEFAULT_REPS", "DEFAULT_SEED", "LOWER_IS_BETTER", "OVERALL", "PAPER_CLAIMS", "TRAJECTORY_METRICS",
    "Bootstrap",
    "ClaimResult", "ClaimSpec", "Comparison", "Contrast", "Estimate", "compare_sources", "decide_claim",
    "decide_claims", "iqm", "iqm_weights", "labelled", "mean", "percentile_interval", "probability_of_improvement",
    "regressed", "relation_verdict", "stratified_bootstrap",
]
