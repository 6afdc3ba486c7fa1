"""Which cells of the reference grid the committed pieces hold, and which are still missing.

The protocol-2 grid is run in pieces (``CONTRIBUTING.md``, "Protocol 2"), one ``cells.json`` per env and
method under ``leaderboards/mini/pieces/``. This prints, per (env, method), the finished cells against
the grid's (evaluation variants x shots x seeds of the suite's split manifest), and the evaluation
variants each method still lacks, so the next piece to run is plain::

    python tools/grid_pieces.py                   # leaderboards/mini/pieces/*.json against mini
    python tools/grid_pieces.py --pieces DIR --methods finetune,maml
    python tools/grid_pieces.py --commands        # also print the commands of the missing pieces
    python tools/grid_pieces.py --methods maml --commands --method-config meta_iterations=20000 \
        --timeout 14400 --tag v3                  # the Meta-Learning rerun's (CONTRIBUTING.md)
    python tools/grid_pieces.py --walls           # and each piece's wall time, summed over the grid
    python tools/grid_pieces.py --walls leaderboards/mini/cells.json   # the same for any cells.json

Exit status 0 when every cell is in, none is an error and each method's cells share one config hash
(pieces run with different ``--method-config`` are not one grid); 1 otherwise. Reads JSON only.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from datetime import datetime
from pathlib import Path

METHODS = ("finetune", "headft", "scratch", "mean", "linear", "multitask", "maml")
"""The reference grid's methods: the paper's five, the trivial ``mean`` floor and the ``linear`` one."""


def evaluation_folds(split: dict) -> dict[tuple[str, str], str]:
    """Each evaluation ``(env, variant)`` of the split manifest and the fold (category) it is tested in."""
    return {(env, key.split("/", 1)[1]): fold for env, folds in split["folds"].items()
            for fold, part in folds.items() for key in part["test"]}


def expected_cells(split: dict, methods: list[str]) -> set[tuple[str, str, str, int, int]]:
    """Every (method, env, variant, shots, seed) cell of the grid over the split's evaluation variants."""
    return {(method, env, variant, int(shots), int(seed)) for env, variant in evaluation_folds(split)
            for method in methods for shots in split["shots"] for seed in split["seeds"]}


MAML_PER_PIECE = 2
"""Evaluation variants (folds) per Meta-Learning piece: 2 x 3 seeds = 6 pretrainings of up to 20000
meta-steps (plateau-stopped at 7500-18,100 in the reference grid), three rounds on two workers, ~35-75 min,
short enough to finish and commit within a session."""

RUN = "fsbench run --shots 0,1,10,25,50 --seeds 3 --episodes 5 --workers 2"
"""The reference grid's settings (README, "Reference results")."""


def piece_commands(missing: dict[tuple[str, str], set[str]], fold_of: dict[tuple[str, str], str],
                   pieces: Path, method_config: list[str] | None = None, timeout: int = 7200,
                   tag: str = "v2") -> list[str]:
    """Shell commands that run and merge the pieces still missing, one ``ENV-METHOD[-FOLDS]`` each: a whole
    env where none of its variants is in, else its missing variants; Meta-Learning in pairs of folds,
    with a longer per-task limit (``timeout`` s) and its curves kept beside the cells (``tools/maml_curves.py
    --curves``). ``method_config`` (``KEY=VALUE`` items) goes to the run and the curves alike; ``tag``
    prefixes the results stores."""
    config = "".join(f" --method-config {item}" for item in method_config or [])
    lines = []
    for (env, method), variants in sorted(missing.items()):
        ordered = sorted(variants, key=lambda v: fold_of[(env, v)])
        whole = len(variants) == sum(1 for e, _ in fold_of if e == env)
        size = MAML_PER_PIECE if method == "maml" else len(ordered)
        for i in range(0, len(ordered), size):
            part = ordered[i:i + size]
            folds = [fold_of[(env, v)] for v in part]
            name = f"{env}-{method}" + ("" if whole and method != "maml" else "-" + "-".join(folds))
            select = "" if whole and method != "maml" else " --variants " + ",".join(f"{env}/{v}" for v in part)
            limit = f" --timeout {timeout}" if method == "maml" else ""
            lines.append(f"{RUN} --method {method} --envs {env}{select}{limit}{config} "
                         f"--results results/{tag}-{name}.sqlite")
            lines.append(f"fsbench merge results/{tag}-{name}.sqlite --into {pieces}/{name}.json")
            if method == "maml":
                lines.append(f"python tools/maml_curves.py --envs {env} --folds {','.join(folds)}{config} "
                             f"--curves {pieces}/curves/{name}.json")
    return lines


def run_spans(cells_json: dict) -> list[tuple[datetime, datetime]]:
    """The (start, end) of every run a ``cells.json`` records (its provenance's run records, each once):
    a run starts before its rollouts and pretrainings and ends after its last cell, so a span is the
    wall time ``fsbench run`` took, less its import and start-up (a few seconds)."""
    runs = {r["run_id"]: r for r in cells_json.get("provenance", {}).get("runs", [])}
    return sorted((datetime.fromisoformat(r["started_at"]), datetime.fromisoformat(r["finished_at"]))
                  for r in runs.values() if r.get("started_at") and r.get("finished_at"))


def covered_seconds(spans: list[tuple[datetime, datetime]]) -> float:
    """Seconds during which at least one of ``spans`` ran: runs side by side count once, so the sum over
    pieces run one after another is the grid's wall time, and one store of concurrent runs is not
    counted twice."""
    total, end = 0.0, None
    for a, b in sorted(spans):
        if end is not None and a < end:
            a = end
        if b > a:
            total += (b - a).total_seconds()
        end = b if end is None else max(end, b)
    return total


def walls(paths: list[Path]) -> list[str]:
    """A line per ``cells.json`` (its cells, runs and wall time from its run records) and the total: the
    grid's wall time as the README reports it (``fsbench run`` only; merges and commits between pieces
    are not counted). A run killed before it stamped its end (a session's end, Ctrl-C) is not counted, though
    the run that resumed it reused its cached work: then the total is a lower bound."""
    lines, every = [], []
    for path in paths:
        data = json.loads(path.read_text())
        spans = run_spans(data)
        every.extend(spans)
        lines.append(f"{path.name:44s} {len(data['cells']):4d} cells {len(spans):2d} runs "
                     f"{covered_seconds(spans):8.0f} s")
    total = covered_seconds(every)
    lines.append(f"{'all':44s} {'':16s}{len(every):2d} runs {total:8.0f} s = {total / 3600:.2f} h wall")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pieces", type=Path, default=Path("leaderboards/mini/pieces"))
    parser.add_argument("--split", type=Path, default=Path("fsbench/splits/mini.json"))
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--commands", action="store_true", help="print the commands of the missing pieces")
    parser.add_argument("--method-config", action="append", metavar="KEY=VALUE",
                        help="--commands: the pieces' --method-config (e.g. meta_iterations=20000)")
    parser.add_argument("--timeout", type=int, default=7200, help="--commands: Meta-Learning's per-task limit (s)")
    parser.add_argument("--tag", default="v2", help="--commands: the results stores' prefix")
    parser.add_argument("--walls", nargs="*", type=Path, metavar="CELLS_JSON",
                        help="print each piece's wall time and the total (of these files; default the pieces)")
    args = parser.parse_args(argv)
    if args.walls is not None:
        print("\n".join(walls(args.walls or sorted(args.pieces.glob("*.json")))))
        return 0
    split = json.loads(args.split.read_text())
    methods = [m for m in args.methods.split(",") if m]
    want = expected_cells(split, methods)
    have: dict[tuple[str, str, str, int, int], str] = {}
    hashes: dict[str, set[str]] = defaultdict(set)
    fold_of = evaluation_folds(split)
    for path in sorted(args.pieces.glob("*.json")):  # curves/ holds the MAML pieces' curves
        for c in json.loads(path.read_text())["cells"]:
            have[(c["method"], c["env"], c["variant"], int(c["shots"]), int(c["seed"]))] = c["status"]
            hashes[c["method"]].add(c["config_hash"])
    by_group: dict[tuple[str, str], dict[str, int]] = defaultdict(lambda: {"want": 0, "ok": 0, "error": 0})
    missing: dict[tuple[str, str], set[str]] = defaultdict(set)
    for cell in sorted(want):
        group = by_group[(cell[1], cell[0])]
        group["want"] += 1
        status = have.get(cell)
        if status in ("ok", "error"):
            group[status] += 1
        if status != "ok":
            missing[(cell[1], cell[0])].add(cell[2])
    print(f"{'env':12s} {'method':10s} {'ok':>4s} {'error':>5s} {'of':>4s}  evaluation variants not complete")
    for (env, method), g in sorted(by_group.items()):
        print(f"{env:12s} {method:10s} {g['ok']:4d} {g['error']:5d} {g['want']:4d}  "
              f"{', '.join(sorted(missing.get((env, method), ()))) or '-'}")
    mixed = {m: sorted(h) for m, h in hashes.items() if len(h) > 1}
    for method, found in mixed.items():  # one grid, one configuration per method
        print(f"{method}: cells of {len(found)} configurations ({', '.join(found)}): rerun the odd pieces")
    done = sum(g["ok"] for g in by_group.values())
    print(f"{done} of {len(want)} cells finished ok in {args.pieces}")
    if args.commands and missing:
        print("\n# the missing pieces (run from a clean checkout of one commit; commit each piece's files):")
        print("\n".join(piece_commands(missing, fold_of, args.pieces, args.method_config, args.timeout, args.tag)))
    return 0 if done == len(want) and not mixed else 1


if __name__ == "__main__":
    sys.exit(main())
