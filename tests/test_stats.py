"""Tests of fsbench.stats with known answers: interval coverage on synthetic data whose mean is known,
the IQM and P(improvement) of hand-made samples, paired differences worked out by hand, claims as data.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fsbench.results import CellKey, CellResult
from fsbench.stats import (
    LEVEL_CELLS,
    LEVEL_TRAJECTORIES,
    Bootstrap,
    ClaimSpec,
    Contrast,
    combine,
    compare_sources,
    decide_claim,
    iqm,
    iqm_weights,
    probability_of_improvement,
    regressed,
    relation_verdict,
    stratified_bootstrap,
)


def cell(method: str, variant: str, seed: int, loss: float, shots: int = 10, env: str = "Hopper",
         traj: list[float] | None = None, zero: float | None = None, category: str = "mass") -> CellResult:
    return CellResult(CellKey(method, "tiny", env, category, variant, shots, seed), "ok", "r", query_loss=loss,
                      zero_action_loss=zero, trajectory_losses=None if traj is None else tuple(traj),
                      trajectory_zero_losses=None if traj is None or zero is None else (zero,) * len(traj),
                      config_hash="h")


# ------------------------------------------------------------------------------------------ definitions


def test_iqm_of_hand_made_samples() -> None:
    # n = 6: sorted scores cover sixths of [0, 1]; [0.25, 0.75] takes half of 2 and 10, all of 3 and 4
    assert iqm([100, 1, 3, 2, 10, 4]) == pytest.approx((0.5 * 2 + 3 + 4 + 0.5 * 10) / 3)
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)  # a multiple of 4: the plain middle half
    assert iqm([7.0]) == 7.0
    assert iqm([1, 2, 3, 4, 100]) == pytest.approx(3.0)  # 0.3*2 + 0.4*3 + 0.3*4
    for n in range(1, 30):
        w = iqm_weights(n)
        assert w.sum() == pytest.approx(1.0) and (w >= 0).all() and np.allclose(w, w[::-1])
    batch = np.array([[100, 1, 3, 2, 10, 4], [1, 1, 1, 1, 1, 1]], dtype=float)
    assert np.allclose(iqm(batch, axis=1), [13 / 3, 1.0])


def test_probability_of_improvement_by_hand() -> None:
    # A = (1, 2), B = (2, 3): pairs 1<2, 1<3, 2=2 (1/2), 2<3 -> 3.5 / 4
    assert probability_of_improvement([[1, 2]], [[2, 3]]) == pytest.approx(0.875)
    # two strata: 0.875 and (5 vs 4: 0) -> mean 0.4375
    assert probability_of_improvement([[1, 2], [5]], [[2, 3], [4]]) == pytest.approx(0.4375)
    assert probability_of_improvement([[1, 1]], [[1, 1]]) == 0.5


def test_relation_verdicts() -> None:
    assert relation_verdict("less", 0.8, 0.95) == "holds"
    assert relation_verdict("less", 1.01, 1.2) == "does not hold"
    assert relation_verdict("less", 0.9, 1.1) == "undecided"
    assert relation_verdict("greater", 1.01, 1.2) == "holds"
    assert relation_verdict("similar", 0.95, 1.05) == "holds"
    assert relation_verdict("similar", 1.2, 1.3) == "does not hold"
    assert relation_verdict("similar", 1.0, 1.3) == "undecided"
    assert relation_verdict("not_less", 0.95, 1.5) == "holds"
    assert relation_verdict("not_less", 0.5, 0.8) == "does not hold"
    assert combine(["holds", "holds"]) == "holds"
    assert combine(["holds", "undecided"]) == "undecided"
    assert combine(["undecided", "does not hold"]) == "does not hold"
    assert combine(["holds", "not measured"]) == "not measured"


# ------------------------------------------------------------------------------------------ coverage


def test_stratified_bootstrap_covers_the_true_mean() -> None:
    """95 % intervals of the mean of 3 strata x 30 normal draws cover the true mean about 95 % of the time."""
    gen = np.random.default_rng(12345)
    means, sds = np.array([1.0, 2.0, 4.0]), np.array([0.5, 1.0, 2.0])
    truth = float(means.mean())
    hits = 0
    for seed in range(200):
        strata = [gen.normal(m, s, 30) for m, s in zip(means, sds, strict=True)]
        _, lo, hi = stratified_bootstrap(strata, reps=500, seed=seed)
        hits += lo <= truth <= hi
    assert 0.89 <= hits / 200 <= 0.99, hits


def test_two_stage_bootstrap_covers_the_true_mean() -> None:
    """The results bootstrap (variants fixed, seeds then trajectories resampled) on a hierarchical model:
    cell = variant mean + seed effect, trajectory = cell + noise. Its intervals must not under-cover."""
    gen = np.random.default_rng(7)
    variant_means = np.array([0.2, 0.5, 1.0, 0.3, 0.8, 0.6])
    truth = float(variant_means.mean())
    hits, n = 0, 100
    for rep in range(n):
        cells = []
        for v, mu in enumerate(variant_means):
            for s in range(8):
                cell_mean = mu + gen.normal(0, 0.1)
                traj = cell_mean + gen.normal(0, 0.3, 20)
                cells.append(cell("A", f"v{v}", s, float(traj.mean()), traj=list(traj)))
        e = Bootstrap(cells, reps=500, seed=rep).estimate("A", 10, "query_loss", "mean", "Hopper")
        assert e is not None and e.level == LEVEL_TRAJECTORIES
        hits += e.low <= truth <= e.high
    assert 0.90 <= hits / n <= 1.0, hits


# ------------------------------------------------------------------------------------------ results bootstrap


def test_estimates_are_reproducible_and_seeded() -> None:
    gen = np.random.default_rng(0)
    cells = [cell("A", f"v{v}", s, float(x.mean()), traj=list(x)) for v in range(3) for s in range(3)
             for x in [gen.lognormal(0, 0.5, 10)]]
    a = Bootstrap(cells, reps=400, seed=0).estimates(metrics=("query_loss",))
    b = Bootstrap(list(reversed(cells)), reps=400, seed=0).estimates(metrics=("query_loss",))
    c = Bootstrap(cells, reps=400, seed=1).estimates(metrics=("query_loss",))
    assert a == b and a != c
    mean_e = next(e for e in a if e.statistic == "mean")
    assert mean_e.value == pytest.approx(np.mean([c.query_loss for c in cells]))
    assert mean_e.low < mean_e.value < mean_e.high and mean_e.n_cells == 9 and mean_e.n_variants == 3


def test_cell_level_fallback_is_said() -> None:
    cells = [cell("A", "v0", s, 0.1 * (s + 1)) for s in range(3)]  # schema-1 cells: no trajectory losses
    e = Bootstrap(cells, reps=300).estimate("A", 10, "query_loss", "mean", "Hopper")
    assert e is not None and e.level == LEVEL_CELLS and e.value == pytest.approx(0.2)
    assert 0.1 - 1e-12 <= e.low <= e.high <= 0.3 + 1e-12
    assert Bootstrap(cells).estimate("A", 10, "normalized_query_loss", "mean") is None  # no zero-action losses


def test_normalised_loss_pools_envs_and_raw_loss_does_not() -> None:
    cells = [cell("A", "h", 0, 0.02, env="Hopper", zero=0.5, traj=[0.01, 0.03]),
             cell("A", "w", 0, 0.2, env="Walker2d", zero=0.4, traj=[0.1, 0.3])]
    boot = Bootstrap(cells, reps=200)
    e = boot.estimate("A", 10, "normalized_query_loss", "mean")
    assert e is not None and e.value == pytest.approx((0.02 / 0.5 + 0.2 / 0.4) / 2)
    with pytest.raises(ValueError, match="not comparable across envs"):
        boot.estimate("A", 10, "query_loss", "mean")


def test_paired_difference_by_hand() -> None:
    """A and B on 2 variants x 2 seeds (cell level): every number below is worked out by hand."""
    a = {("v0", 0): 1.0, ("v0", 1): 2.0, ("v1", 0): 4.0, ("v1", 1): 4.0}
    b = {("v0", 0): 2.0, ("v0", 1): 2.0, ("v1", 0): 2.0, ("v1", 1): 8.0}
    cells = [cell("A", v, s, x) for (v, s), x in a.items()] + [cell("B", v, s, x) for (v, s), x in b.items()]
    c = Bootstrap(cells, reps=500).paired("A", "B", 10)
    assert c is not None and c.n_pairs == 4 and c.level == LEVEL_CELLS
    assert c.mean_a == pytest.approx(2.75) and c.mean_b == pytest.approx(3.5)
    assert c.diff[0] == pytest.approx(((1 - 2) + 0 + (4 - 2) + (4 - 8)) / 4)
    assert c.ratio[0] == pytest.approx(math.exp((math.log(0.5) + 0 + math.log(2) + math.log(0.5)) / 4))
    # P(A < B): v0: A (1, 2) vs B (2, 2) -> (1 + 1 + .5 + .5) / 4 = .75; v1: (4, 4) vs (2, 8) -> 2 / 4 = .5
    assert c.p_improvement[0] == pytest.approx((0.75 + 0.5) / 2)
    assert c.diff[1] <= c.diff[0] <= c.diff[2] and c.ratio[1] <= c.ratio[0] <= c.ratio[2]


def test_identical_methods_have_zero_width_difference() -> None:
    gen = np.random.default_rng(3)
    base = [cell("A", f"v{v}", s, float(x.mean()), traj=list(x)) for v in range(3) for s in range(3)
            for x in [gen.lognormal(0, 0.5, 15)]]
    [c] = [c for c in compare_sources(base, base, reps=300) if c.env == "Hopper"]
    assert c.diff == (0.0, 0.0, 0.0) and c.ratio == (1.0, 1.0, 1.0) and c.p_improvement == (0.5, 0.5, 0.5)
    assert c.level == LEVEL_TRAJECTORIES and not regressed(c)
    worse = [CellResult(x.key, "ok", "r", query_loss=x.query_loss * 1.2, config_hash="h",
                        trajectory_losses=tuple(v * 1.2 for v in x.trajectory_losses or ())) for x in base]
    [w] = [c for c in compare_sources(base, worse, reps=300) if c.env == "Hopper"]
    assert w.ratio[0] == pytest.approx(1.2) and regressed(w) and w.p_improvement[0] < 0.5
    assert not regressed(w, tolerance=0.25)


def test_paired_across_shots_pairs_seeds() -> None:
    cells = [cell("A", "v0", s, 1.0 / (k + 1) + 0.01 * s, shots=k) for k in (1, 10) for s in range(3)]
    c = Bootstrap(cells, reps=200).paired("A", "A", 10, b_shots=1)
    assert c is not None and c.n_pairs == 3 and c.ratio[2] < 1.0 and c.level == LEVEL_CELLS


def test_claims_are_decided_from_data() -> None:
    gen = np.random.default_rng(5)
    cells = []
    for v in range(4):
        for s in range(3):
            base = gen.lognormal(-3, 0.3)
            for method, factor in (("finetune", 1.0), ("scratch", 2.0), ("twin", 1.0)):
                traj = base * factor * gen.lognormal(0, 0.1, 10) if method != "twin" else None
                cells.append(cell(method, f"v{v}", s, float(np.mean(traj)) if traj is not None else base,
                                  traj=None if traj is None else list(traj)))
    boot = Bootstrap([c if c.key.method != "twin" else CellResult(
        c.key, "ok", "r", query_loss=next(x.query_loss for x in cells if x.key.method == "finetune" and
                                           (x.key.variant, x.key.seed) == (c.key.variant, c.key.seed)),
        config_hash="h") for c in cells], reps=400)
    better = ClaimSpec("ft_better", "FT beats Scratch", "test", (Contrast("finetune", "scratch", 10),), "less")
    worse = ClaimSpec("ft_worse", "FT loses", "test", (Contrast("finetune", "scratch", 10),), "greater")
    same = ClaimSpec("twin_same", "twin ties", "test", (Contrast("twin", "finetune", 10),), "similar")
    absent = ClaimSpec("absent", "no maml", "test", (Contrast("maml", "finetune", 10),), "less")
    assert decide_claim(boot, better).verdict == "holds"
    assert decide_claim(boot, worse).verdict == "does not hold"
    r = decide_claim(boot, same)
    assert r.verdict == "holds" and r.contrasts[0].ratio == (1.0, 1.0, 1.0)
    assert decide_claim(boot, absent).verdict == "not measured"
    per_env = ClaimSpec("ft_better_each", "", "test", (Contrast("finetune", "scratch", 10),), "less", each_env=True)
    assert [r.env for r in decide_claim(boot, per_env).contrasts] == ["Hopper"]


def test_interval_formatting_and_ci_tables() -> None:
    from fsbench.leaderboard import ci_sections, format_interval

    assert format_interval(0.012341, 0.011, 0.014) == "0.01234 [0.01100, 0.01400]"
    assert format_interval(1.5, 1.25, 1.75, digits=3) == "1.50 [1.25, 1.75]"
    cells = [cell(m, f"v{v}", s, x, zero=0.5, traj=[x, x]) for m, f in (("A", 1.0), ("B", 2.0)) for v in range(2)
             for s in range(2) for x in [f * (0.1 + 0.01 * v + 0.001 * s)]]
    sections = ci_sections(cells, reps=200)
    assert set(sections) == {"Hopper", "overall"}
    assert "Query loss, Mean [95 % bootstrap CI]" in sections["Hopper"] and "IQM" in sections["Hopper"]
    assert "Normalised query loss" in sections["overall"] and "Query loss," not in sections["overall"]
    without_zero = [CellResult(c.key, "ok", "r", query_loss=c.query_loss, config_hash="h") for c in cells]
    assert "not available" in ci_sections(without_zero, reps=200)["overall"]
