"""Learning parity of SAC trainers: evaluation return over training, per trainer, unit and seed.

Each run trains one SAC agent on a unit's env (``Hopper/base``, ``Walker2d/massinc-200-thighgeom``,
...) for ``--steps`` env steps and, every ``--eval-every`` steps, measures the deterministic policy
with the builder's protocol (:func:`fsbench.rollouts.rollout`: ``--eval-blocks`` blocks of 1000
steps, reset when an episode ends; the same reset seeds for every trainer and checkpoint). One JSON
file per (trainer, unit, seed) lands in ``--out``; a finished file is skipped, so the script resumes.

    python benchmarks/sac_parity.py --trainer sb3 --unit Hopper/base --seeds 0,1,2
    python benchmarks/sac_parity.py --trainer batched --unit Hopper/base --seeds 0,1,2   # 3 agents at once
    python benchmarks/sac_parity.py --table        # the committed table, from the JSON files

The seeds are SAC seeds (``SAC(seed=...)``), not suite seeds: parity is about the trainer, so both
trainers are run on the same seeds and compared against the spread over seeds. ``--trainer batched``
trains all the seeds of a unit together, as the N agents of one :class:`fsbench.sac.BatchedTrainer`
(each starts from the weights and RNG streams of ``SAC(seed=...)``), checkpointing under
``--out/_work/`` after every evaluation so a killed run resumes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

OUT = Path(__file__).parent / "parity"


def _unit(key: str) -> Any:
    from fsbench.suite import Unit
    from fsbench.variants import parse_variant

    env, _, vid = key.partition("/")
    return Unit(env, None if vid == "base" else parse_variant(key))


FLIPPED = 0.5
"""A HalfCheetah run counts as flipped when more than this share of its evaluation steps is upside down."""


def evaluate(unit: Any, act: Any, blocks: int) -> dict[str, float]:
    """Mean return and forward distance of ``act`` over ``blocks`` 1000-step blocks (fixed seeds); for
    HalfCheetah also ``upside_down``, the share of steps whose torso pitch (observation 1, the root's
    ``rooty`` angle) is past +-pi/2: SAC's running-on-its-back local optimum (README, "Training-only
    variants")."""
    import numpy as np

    from fsbench.builder import unit_env_factory
    from fsbench.rollouts import rollout

    flips = unit.env == "HalfCheetah"
    traj, stats = rollout(unit_env_factory(unit), act, blocks, 1000, f"parity/{unit.key}/eval", record=flips)
    out = {"return": stats.mean_return, "distance": stats.mean_distance}
    if traj is not None:
        out["upside_down"] = float((np.abs(traj.obs[..., 1]) > np.pi / 2).mean())
    return out


def run_sb3(unit: Any, seed: int, steps: int, every: int, blocks: int) -> list[dict[str, float]]:
    import numpy as np
    import torch
    from stable_baselines3 import SAC

    from fsbench.builder import unit_env_factory
    from fsbench.sac.sb3 import quiet_logger

    torch.set_num_threads(1)
    model = quiet_logger(SAC("MlpPolicy", unit_env_factory(unit)(), seed=seed, device="cpu", verbose=0,
                             buffer_size=min(1_000_000, steps)))
    curve = []
    t0 = time.time()
    while model.num_timesteps < steps:
        model.learn(every, reset_num_timesteps=False, progress_bar=False)
        train_s = time.time() - t0

        def act(obs: np.ndarray) -> np.ndarray:
            return model.predict(obs, deterministic=True)[0]

        curve.append({"steps": int(model.num_timesteps), **evaluate(unit, act, blocks), "train_wall_s": train_s})
        print(f"sb3 {unit.key} seed {seed}: {curve[-1]}", file=sys.stderr, flush=True)
        t0 = time.time() - train_s
    return curve


def run_batched(unit: Any, seeds: list[int], steps: int, every: int, blocks: int, work: Path) -> list[list[dict[str, float]]]:
    """All ``seeds`` as one :class:`fsbench.sac.BatchedTrainer` (N = len(seeds) agents); resumable from ``work``.

    After every evaluation the trainer state and the curves so far are checkpointed in ``work``, so a
    killed run restarts from its last evaluation point (bit-identical continuation).
    """
    import torch

    from fsbench.builder import unit_env_factory
    from fsbench.sac import BatchedTrainer, Hyper

    torch.set_num_threads(1)
    trainer = BatchedTrainer([unit_env_factory(unit)] * len(seeds), seeds, Hyper(buffer_size=min(1_000_000, steps)))
    curves: list[list[dict[str, float]]] = [[] for _ in seeds]
    train_s = 0.0
    if (work / "curves.json").exists():
        trainer.load(work / "state")
        saved = json.loads((work / "curves.json").read_text())
        curves, train_s = saved["curves"], saved["train_wall_s"]
    while trainer.num_timesteps < steps:
        t0 = time.time()
        trainer.learn(min(every, steps - trainer.num_timesteps))
        train_s += time.time() - t0
        for i, seed in enumerate(seeds):
            curves[i].append({"steps": trainer.num_timesteps, **evaluate(unit, trainer.policy_act(i), blocks),
                              "train_wall_s": train_s})
            print(f"batched {unit.key} seed {seed}: {curves[i][-1]}", file=sys.stderr, flush=True)
        trainer.save(work / "state")
        tmp = work / "curves.tmp"
        tmp.write_text(json.dumps({"curves": curves, "train_wall_s": train_s}))
        os.replace(tmp, work / "curves.json")
    return curves


TRAINERS = ("sb3", "batched")


def table(out: Path) -> str:
    """A markdown table per unit: mean ± std (ddof 1) over seeds of the evaluation return, per trainer
    and step, and of each seed's mean over all its checkpoints (one number per run, less noisy than any
    single checkpoint); then the gap between the trainers in pooled seed standard deviations
    (:func:`spread_gap`)."""
    runs: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for f in sorted(out.glob("*.json")):
        r = json.loads(f.read_text())
        runs.setdefault(r["unit"], {}).setdefault(r["trainer"], []).append(r)
    return "\n".join(_unit_table(unit, runs[unit]) for unit in sorted(runs))


def _unit_table(unit: str, by_trainer: dict[str, list[dict[str, Any]]]) -> str:
    import numpy as np

    steps = sorted({p["steps"] for rs in by_trainer.values() for r in rs for p in r["curve"]})

    def column(r: dict[str, Any], step: int | None) -> float | None:
        """The return at ``step``, or (``None``) the mean over checkpoints of a finished run."""
        returns = {p["steps"]: p["return"] for p in r["curve"]}
        if step is None:
            return float(np.mean(list(returns.values()))) if len(returns) == len(steps) else None
        return returns.get(step)

    columns: list[int | None] = [*steps, None]

    def values(trainer: str, step: int | None) -> list[float]:
        return [v for r in by_trainer.get(trainer, []) if (v := column(r, step)) is not None]

    lines = [f"\n### {unit}\n", "| trainer | seeds | " + " | ".join(f"{s // 1000}k" for s in steps)
             + " | mean over checkpoints |", "|---|---|" + "---|" * len(columns)]
    for trainer in sorted(by_trainer):
        cells = [f"{np.mean(v):.0f} ± {np.std(v, ddof=1) if len(v) > 1 else 0:.0f}" if (v := values(trainer, c)) else ""
                 for c in columns]
        lines.append(f"| {trainer} | {','.join(str(r['seed']) for r in by_trainer[trainer])} | " + " | ".join(cells) + " |")
    gaps = [spread_gap(values("sb3", c), values("batched", c)) for c in columns]
    if any(g is not None for g in gaps):
        lines.append("| gap (batched - sb3) / pooled std | | " + " | ".join("" if g is None else f"{g:+.2f}" for g in gaps) + " |")
    flipped = {t: [r for r in rs if r["curve"] and "upside_down" in r["curve"][-1]] for t, rs in by_trainer.items()}
    if any(flipped.values()):
        lines.append("\nRuns upside down at their last checkpoint (more than "
                     f"{FLIPPED:.0%} of evaluation steps with the torso pitched past +-pi/2): "
                     + "; ".join(f"{t} {sum(r['curve'][-1]['upside_down'] > FLIPPED for r in rs)} of {len(rs)}"
                                 for t, rs in sorted(flipped.items()) if rs))
    return "\n".join(lines)


def spread_gap(a: list[float], b: list[float]) -> float | None:
    """``(mean(b) - mean(a)) / s`` with ``s`` the pooled seed standard deviation (ddof 1), or None when
    either side has fewer than 2 seeds. Parity (issue #13: "agree within the seed spread") is read as
    ``|gap| < 2`` at every checkpoint: the trainers' means differ by less than two seed standard deviations."""
    import numpy as np

    if len(a) < 2 or len(b) < 2:
        return None
    pooled = np.sqrt(((len(a) - 1) * np.var(a, ddof=1) + (len(b) - 1) * np.var(b, ddof=1)) / (len(a) + len(b) - 2))
    return float((np.mean(b) - np.mean(a)) / pooled) if pooled > 0 else float("inf")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trainer", choices=sorted(TRAINERS), default="sb3")
    ap.add_argument("--unit", default="Hopper/base")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--eval-every", type=int, default=20_000)
    ap.add_argument("--eval-blocks", type=int, default=5)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--table", action="store_true", help="print the table of the JSON files in --out and exit")
    a = ap.parse_args()
    if a.table:
        print(table(a.out))
        return
    a.out.mkdir(parents=True, exist_ok=True)
    unit = _unit(a.unit)
    seeds = [int(s) for s in a.seeds.split(",")]

    def path(seed: int) -> Path:
        return a.out / f"{a.trainer}-{a.unit.replace('/', '_')}-seed{seed}.json"

    def write(seed: int, curve: list[dict[str, float]], wall_s: float) -> None:
        tmp = path(seed).with_suffix(".tmp")
        tmp.write_text(json.dumps({"trainer": a.trainer, "unit": a.unit, "seed": seed, "steps": a.steps,
                                   "eval_every": a.eval_every, "eval_blocks": a.eval_blocks, "curve": curve,
                                   "wall_s": wall_s, "pid": os.getpid()}, indent=1))
        os.replace(tmp, path(seed))

    if a.trainer == "batched":  # the seeds train together, as N agents of one process
        todo = [s for s in seeds if not path(s).exists()]
        if todo:
            t0 = time.time()
            work = a.out / "_work" / f"batched-{a.unit.replace('/', '_')}-seeds{'_'.join(map(str, todo))}"
            work.mkdir(parents=True, exist_ok=True)
            curves = run_batched(unit, todo, a.steps, a.eval_every, a.eval_blocks, work)
            for seed, curve in zip(todo, curves, strict=True):
                write(seed, curve, time.time() - t0)
            shutil.rmtree(work)  # the curves are written: the checkpoint is dead weight
        return
    for seed in seeds:
        if path(seed).exists():
            continue
        t0 = time.time()
        write(seed, run_sb3(unit, seed, a.steps, a.eval_every, a.eval_blocks), time.time() - t0)


if __name__ == "__main__":
    main()
