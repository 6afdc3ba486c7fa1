"""Which cells of the reference grid the committed pieces hold, and which are still missing.

The protocol-2 grid is run in pieces (``CONTRIBUTING.md``, "Protocol 2"), one ``cells.json`` per env and
method under ``leaderboards/mini/pieces/``. This prints, per (env, method), the finished cells against
the grid's (evaluation variants x shots x seeds of the suite's split manifest), and the evaluation
variants each method still lacks, so the next piece to run is plain::

    python tools/grid_pieces.py                   # leaderboards/mini/pieces/*.json against mini
    python tools/grid_pieces.py --pieces DIR --methods finetune,maml

Exit status 0 when every cell is in, none is an error and each method's cells share one config hash
(pieces run with different ``--method-config`` are not one grid); 1 otherwise. Reads JSON only.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

METHODS = ("finetune", "headft", "scratch", "mean", "multitask", "maml")
"""The reference grid's methods: the paper's five and the trivial ``mean`` floor."""


def expected_cells(split: dict, methods: list[str]) -> set[tuple[str, str, str, int, int]]:
    """Every (method, env, variant, shots, seed) cell of the grid over the split's evaluation variants."""
    cells = set()
    for env, folds in split["folds"].items():
        for fold in folds.values():
            for key in fold["test"]:
                variant = key.split("/", 1)[1]
                for method in methods:
                    for shots in split["shots"]:
                        for seed in split["seeds"]:
                            cells.add((method, env, variant, int(shots), seed))
    return cells


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pieces", type=Path, default=Path("leaderboards/mini/pieces"))
    parser.add_argument("--split", type=Path, default=Path("fsbench/splits/mini.json"))
    parser.add_argument("--methods", default=",".join(METHODS))
    args = parser.parse_args(argv)
    split = json.loads(args.split.read_text())
    methods = [m for m in args.methods.split(",") if m]
    want = expected_cells(split, methods)
    have: dict[tuple[str, str, str, int, int], str] = {}
    hashes: dict[str, set[str]] = defaultdict(set)
    for path in sorted(args.pieces.glob("*.json")):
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
    return 0 if done == len(want) and not mixed else 1


if __name__ == "__main__":
    sys.exit(main())
