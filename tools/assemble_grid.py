"""Assemble the committed grid pieces into the reference leaderboard, in one command.

The protocol-2 grid is run in pieces (``CONTRIBUTING.md``, "Protocol 2"). Once every piece is in, this
does the assembly steps CONTRIBUTING lists, in order, so none is forgotten::

    python tools/assemble_grid.py                       # leaderboards/mini/pieces -> leaderboards/mini
    python tools/assemble_grid.py --partial --out /tmp/preview   # what the pieces so far would give

1. ``tools/grid_pieces.py``: every cell of the grid in, none an error, one config per method (else it
   stops, unless ``--partial``, which may not write into ``leaderboards/mini``);
2. ``fsbench merge`` of every piece into a fresh results store (``--results``; it refuses two different
   finished results for one cell);
3. ``fsbench leaderboard --write`` and ``fsbench report`` into ``--out``;
4. ``tools/maml_curves.py --from`` the pieces' curves into ``--out``;
5. ``tools/grid_compare.py``: the previous grid (``--previous``, default ``--out/cells.json``, read before step 3 replaces it) against
   the new one, written to ``--out/changes.md`` (old -> new per method, env and shots, with paired CIs):
   the README's comparison tables and the closing note's;
6. ``tools/grid_pieces.py --walls``: the grid's wall time.

A rerun of some methods only (Meta-Learning to its plateau, say) keeps the others' cells from the grid it
replaces: ``--keep finetune,headft,scratch,mean,linear,multitask`` adds the previous ``--out/cells.json``'s
cells of those methods (and their run records; ``--previous`` names another grid) as one more piece, so steps 1-5 see a whole grid and the
kept cells stay bit for bit; the walls of step 6 are then the rerun pieces' only.

What stays by hand: the README's numbers and prose, and ``git rm -r leaderboards/mini/pieces``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS))

import grid_compare  # tools/ is on sys.path (not a package)
import grid_pieces

from fsbench.report import load_results

REFERENCE = Path("leaderboards/mini")


def fsbench_cli() -> list[str]:
    """The ``fsbench`` of this interpreter's environment (not whichever is first on PATH)."""
    beside = Path(sys.executable).with_name("fsbench")
    return [str(beside)] if beside.exists() else ["fsbench"]


def step(title: str, argv: list[str]) -> None:
    """Run one assembly step, echoing it; stop the assembly if it fails."""
    print(f"\n== {title}: {' '.join(argv)}", flush=True)
    done = subprocess.run(argv, check=False)
    if done.returncode != 0:
        raise SystemExit(f"{title} failed (exit {done.returncode}); nothing after it ran")


def kept_piece(previous: Path, methods: set[str], dest: Path) -> int:
    """Write ``previous``'s (a ``cells.json``) cells of ``methods``, with the run records they name, to
    ``dest`` as one grid piece; returns the number of cells. Refuses a method ``previous`` has no cell of."""
    data = json.loads(previous.read_text())
    cells = [c for c in data["cells"] if c["method"] in methods]
    missing = sorted(methods - {c["method"] for c in cells})
    if missing:
        raise SystemExit(f"--keep: {previous} has no cells of {', '.join(missing)}")
    ids = {c["run_id"] for c in cells}
    provenance = {**data["provenance"], "runs": [r for r in data["provenance"]["runs"] if r["run_id"] in ids]}
    provenance.pop("header", None)  # rendered from the runs
    dest.write_text(json.dumps({**data, "provenance": provenance, "cells": cells}) + "\n")
    return len(cells)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pieces", type=Path, default=REFERENCE / "pieces")
    parser.add_argument("--out", type=Path, default=REFERENCE)
    parser.add_argument("--results", type=Path, default=Path("results/mini-grid.sqlite"),
                        help="the results store the pieces are merged into (replaced)")
    parser.add_argument("--split", type=Path, default=Path("fsbench/splits/mini.json"))
    parser.add_argument("--partial", action="store_true", help="assemble an incomplete grid (a preview)")
    parser.add_argument("--keep", default="", help="methods whose cells the previous grid keeps "
                        "(comma-separated; a rerun of the other methods only)")
    parser.add_argument("--previous", type=Path, help="the previous grid's cells.json (default: --out/cells.json): "
                        "the cells --keep keeps and step 5 compares against")
    args = parser.parse_args(argv)
    rerun = sorted(args.pieces.glob("*.json"))
    if not rerun:
        raise SystemExit(f"no pieces in {args.pieces}")
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(tmp) / "old-cells.json"
        previous = args.previous or args.out / "cells.json"
        if args.previous is not None and not previous.is_file():
            raise SystemExit(f"--previous {previous}: no such file")
        if previous.is_file():
            shutil.copyfile(previous, old)
        pieces, keep = rerun, set(filter(None, args.keep.split(",")))
        if keep:
            if not old.is_file():
                raise SystemExit(f"--keep needs the grid it keeps cells of: no {previous}")
            whole = Path(tmp) / "pieces"
            whole.mkdir()
            for piece in rerun:
                shutil.copyfile(piece, whole / piece.name)
            n = kept_piece(old, keep, whole / "kept-from-previous-grid.json")
            print(f"== kept: {n} cells of {', '.join(sorted(keep))} from {previous}", flush=True)
            pieces = sorted(whole.glob("*.json"))
        where = pieces[0].parent
        print(f"== completeness: tools/grid_pieces.py --pieces {where}", flush=True)
        complete = grid_pieces.main(["--pieces", str(where), "--split", str(args.split)]) == 0
        if not complete and not args.partial:
            raise SystemExit("the grid is not complete (above); run the missing pieces, or preview with --partial --out DIR")
        if not complete and args.out.resolve() == REFERENCE.resolve():
            raise SystemExit(f"--partial never writes into {REFERENCE}: pass another --out")
        args.out.mkdir(parents=True, exist_ok=True)
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.unlink(missing_ok=True)
        cli = fsbench_cli()
        step("merge", [*cli, "merge", *map(str, pieces), "--into", str(args.results)])
        step("leaderboard", [*cli, "leaderboard", "--results", str(args.results), "--write", str(args.out)])
        step("report", [*cli, "report", str(args.results), "--out", str(args.out)])
        curves = sorted((args.pieces / "curves").glob("*.json"))
        if curves:
            step("curves", [sys.executable, str(TOOLS / "maml_curves.py"), "--from", *map(str, curves),
                            "--out", str(args.out)])
        if old.is_file():
            print(f"\n== changes: tools/grid_compare.py {previous} (before) {args.out / 'cells.json'} (after)", flush=True)
            text = grid_compare.tables(load_results(old)[0], load_results(args.out / "cells.json")[0], ratios=True)
            title = ("# Changes against the previous reference grid\n\n<!-- Generated by tools/assemble_grid.py; "
                     "do not edit by hand. -->\n\nThe previous grid is the `cells.json` this directory held "
                     "before (see its commit in `git log -- cells.json`). " + grid_compare.LEGEND + "\n\n")
            (args.out / "changes.md").write_text(title + text + "\n")
            print(f"wrote {args.out / 'changes.md'}")
    print(f"\n== walls: tools/grid_pieces.py --walls {args.pieces}/*.json", flush=True)
    grid_pieces.main(["--walls", *map(str, rerun)])
    if not complete:
        print("\nPARTIAL: the grid is not complete; this is a preview")
    return 0 if complete else 1


if __name__ == "__main__":
    raise SystemExit(main())
