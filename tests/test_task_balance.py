"""fsbench.cells.balance_tasks: enough worker tasks for the workers to end together, each K's variants kept
stacked, every cell kept exactly once, largest first."""

from __future__ import annotations

from fsbench.cells import balance_tasks, task_cost
from fsbench.results import CellKey


def cells(env: str, seed: int, variants: int, shots: tuple[int, ...]) -> tuple[CellKey, ...]:
    return tuple(CellKey("finetune", "mini", env, f"fold{v}", f"v{v}", k, seed)
                 for v in range(variants) for k in shots)


def test_the_main_jobs_nine_tasks_are_split_by_shots_and_ordered_largest_first():
    tasks = [cells(env, seed, n, (1, 10, 25, 50)) for env, n in (("Hopper", 4), ("HalfCheetah", 3), ("Walker2d", 4))
             for seed in range(3)]
    out = balance_tasks(tasks, workers=2)
    assert len(out) >= 6
    assert sorted(k for t in out for k in t) == sorted(k for t in tasks for k in t)  # every cell once
    costs = [task_cost(t) for t in out]
    assert costs == sorted(costs, reverse=True)
    for t in out:  # a part holds whole K groups: every variant of its job at each of its shot counts
        jobs = {(k.env, k.seed) for k in t}
        assert len(jobs) == 1
        (env, _seed), = jobs
        n = 3 if env == "HalfCheetah" else 4
        assert len(t) == n * len({k.shots for k in t})
    # split tasks: the 50-shot group alone (the heaviest K), the rest together
    assert any({k.shots for k in t} == {50} for t in out)
    # greedy scheduling of the result on 2 workers ends within the cost of the smallest task of each other
    ends = [0, 0]
    for t in out:
        ends[ends.index(min(ends))] += task_cost(t)
    assert max(ends) - min(ends) <= min(costs)


def test_small_or_single_shot_tasks_and_one_worker_are_left_whole():
    many = [cells("Hopper", s, 4, (1, 10)) for s in range(16)]  # each 1/8 of a worker's share: small enough
    assert sorted(balance_tasks(many, workers=2)) == sorted(many)
    few = [cells("Hopper", s, 4, (1, 10, 25, 50)) for s in range(3)]
    assert balance_tasks(few, workers=1) == sorted(few, key=task_cost, reverse=True)
    single = [cells("Hopper", 0, 4, (50,))]
    assert balance_tasks(single, workers=2) == single
    assert balance_tasks([], workers=2) == []


def test_tasks_that_may_not_be_split_are_only_reordered():
    tasks = [cells("Hopper", s, 1, (1, 10, 25, 50)) for s in range(3)] + [cells("Walker2d", 0, 4, (1, 50))]
    out = balance_tasks(tasks, workers=2, can_split=lambda t: t[0].env == "Walker2d")
    assert [t for t in out if t[0].env == "Hopper"] == [t for t in tasks if t[0].env == "Hopper"]
    assert sorted(len(t) for t in out if t[0].env == "Walker2d") == [4, 4]  # split by K, 4 variants each
