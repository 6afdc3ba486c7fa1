"""Carry a grid piece's finished pretrainings from one session's machine to the next.

The pretrained-method cache lives in the data home, which a session's machine does not keep, and one
Meta-Learning pretraining of the reference grid costs 14-45 CPU-minutes by machine, so a piece cut by
a session's end would lose them all. This copies the finished entries of a piece into the repository
(``leaderboards/mini/pieces/pretrained/<method>/``, deleted with the pieces when the grid is
assembled) and back into the next session's data home, where ``fsbench run`` finds them and pretrains
only the rest::

    python tools/grid_cache.py save --method maml --envs Walker2d --folds friction,joint
    python tools/grid_cache.py restore --method maml        # before rerunning the piece's command

Only safetensors entries are carried: reading one rebuilds the registered method from its name and
config and loads tensors, so nothing in the files runs code. ``restore`` refuses any other payload (a
pickle would run code when loaded), checks each entry against its sidecar (sha256, size, method, config
hash of the method as installed now) in the data home before keeping it, and removes what fails. An
entry's name hashes its job and the sha256 of the data it reads, so it is found again only where the
same rollouts were regenerated (checked against the shipped manifest, on any machine).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from fsbench import pretrain_cache
from fsbench.paths import data_home

CARRY = Path("leaderboards/mini/pieces/pretrained")
"""Where the carried entries live in the repository, one folder per method."""


def carry_out(entries: list[Path], dest: Path) -> list[str]:
    """Copy each usable safetensors entry of ``entries`` (cache entry names, ``<key>.pkl``) with its sidecar
    into ``dest``; returns the keys copied. Pickle entries are left behind, with a line saying so."""
    dest.mkdir(parents=True, exist_ok=True)
    copied = []
    for path in entries:
        meta = json.loads(pretrain_cache.sidecar_path(path).read_text())
        if meta.get("kind") != pretrain_cache.SAFETENSORS:
            print(f"not carried (a {meta.get('kind')} entry would run code when loaded): {path.name}")
            continue
        for src in (pretrain_cache.payload_path(path, pretrain_cache.SAFETENSORS), pretrain_cache.sidecar_path(path)):
            shutil.copyfile(src, dest / src.name)
        copied.append(path.stem)
    return copied


def carry_in(src: Path, cache_root: Path, *, method: str, config_hash: str) -> tuple[list[str], list[str]]:
    """Copy the carried entries in ``src`` into the method's cache folder ``cache_root`` and verify each
    there (:func:`fsbench.pretrain_cache.verify`). Returns (keys restored, lines on what was refused)."""
    restored, refused = [], []
    cache_root.mkdir(parents=True, exist_ok=True)
    for sidecar in sorted(src.glob("*.json")):
        key = sidecar.stem
        try:
            meta = json.loads(sidecar.read_text())
        except (OSError, ValueError) as exc:
            refused.append(f"{sidecar}: unreadable sidecar ({exc})")
            continue
        if not isinstance(meta, dict) or meta.get("kind") != pretrain_cache.SAFETENSORS or \
                meta.get("payload") != f"{key}.safetensors" or any(src.glob(f"{key}.pkl")):
            refused.append(f"{sidecar}: not a safetensors entry (only those are carried: nothing in them runs code)")
            continue
        if meta.get("config_hash") != config_hash:
            refused.append(f"{sidecar}: config {meta.get('config_hash')}, not {method}'s {config_hash} as installed")
            continue
        name = cache_root / f"{key}.pkl"  # the runner's entry name; the payload is <key>.safetensors
        if pretrain_cache.usable(name, name=method, config_hash=config_hash, warn=lambda _: None):
            restored.append(key)  # already there and intact (a damaged one is removed and replaced)
            continue
        payload = src / f"{key}.safetensors"
        if not payload.is_file() or payload.is_symlink():
            refused.append(f"{payload}: missing")
            continue
        shutil.copyfile(payload, cache_root / payload.name)
        shutil.copyfile(sidecar, cache_root / sidecar.name)
        if pretrain_cache.usable(name, name=method, config_hash=config_hash, warn=refused.append):
            restored.append(key)
    return restored, refused


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("action", choices=("save", "restore"))
    parser.add_argument("--method", default="maml")
    parser.add_argument("--suite", default="mini")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--envs", default="", help="save: only these envs (comma-separated)")
    parser.add_argument("--folds", default="", help="save: only these folds (comma-separated)")
    parser.add_argument("--carry", type=Path, default=CARRY)
    args = parser.parse_args(argv)
    from fsbench.runner import describe_method

    desc = describe_method(args.method, {}, None)
    if desc.error:
        raise SystemExit(desc.error)
    carried = args.carry / args.method
    if args.action == "save":
        from maml_curves import cache_entries  # the grid's cache lookup (tools/maml_curves.py)

        entries = cache_entries(args.method, args.suite, args.seeds, {}, envs=set(filter(None, args.envs.split(","))),
                                folds=set(filter(None, args.folds.split(","))))
        keys = carry_out([p for _, p in entries if p is not None], carried)
        print(f"{len(keys)} of {len(entries)} pretrainings carried into {carried}")
        return 0
    restored, refused = carry_in(carried, data_home() / "pretrained" / args.suite / args.method,
                                 method=args.method, config_hash=desc.config_hash)
    print("\n".join(refused + [f"{len(restored)} entries restored into the data home from {carried}"]))
    return 1 if refused else 0


if __name__ == "__main__":
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    sys.exit(main())
