"""Carry a grid piece's finished pretrainings from one session's machine to the next.

The pretrained-method cache lives in the data home, which a session's machine does not keep, and one
Meta-Learning pretraining of the reference grid costs 14-45 CPU-minutes by machine, so a piece cut by
a session's end would lose them all. This copies the finished entries of a piece, and the checkpoints of
its unfinished pretrainings (:mod:`fsbench.checkpoint`: what a stopped ``fsbench run`` leaves in each
job's directory), into the repository (``leaderboards/mini/pieces/pretrained/<method>/``, deleted with
the pieces when the grid is assembled) and back into the next session's data home, where ``fsbench run``
uses the entries and resumes the checkpointed pretrainings where they stopped::

    python tools/grid_cache.py save --method maml --envs Walker2d --folds friction,joint
    python tools/grid_cache.py restore --method maml        # before rerunning the piece's command

Only safetensors entries are carried: reading one rebuilds the registered method from its name and
config and loads tensors, so nothing in the files runs code. ``restore`` refuses any other payload (a
pickle would run code when loaded), checks each entry against its sidecar (sha256, size, method, config
hash of the method as installed now) in the data home before keeping it, and removes what fails;
checkpoints are tensors and JSON, checked against their sidecar's sha256 the same way. An
entry's name hashes its job and the sha256 of the data it reads, so it is found again only where the
same rollouts were regenerated (checked against the shipped manifest, on any machine).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from fsbench import checkpoint, pretrain_cache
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


def carry_out_checkpoints(job_dirs: list[Path], dest: Path) -> list[str]:
    """Copy the intact checkpoint of each job directory (``<key>.d``) in ``job_dirs`` into ``dest/<key>.d``;
    returns the keys copied (a directory without a checkpoint, or with a damaged one, is skipped)."""
    copied = []
    for job_dir in job_dirs:
        try:
            tensors, meta = checkpoint.read(job_dir)
        except (FileNotFoundError, checkpoint.CheckpointError):
            continue
        checkpoint.save(dest / job_dir.name, tensors, meta)  # replaces an older carried one
        print(f"checkpoint carried: {job_dir.name} at step {meta.get('step')}")
        copied.append(job_dir.name[:-2])
    return copied


def carry_in_checkpoints(src: Path, cache_root: Path) -> tuple[list[str], list[str]]:
    """Copy each carried checkpoint ``src/<key>.d`` into ``cache_root/<key>.d`` (read, checked and written
    again, never copied blind). Returns (keys restored, lines on what was refused)."""
    restored, refused = [], []
    for job_dir in sorted(src.glob("*.d")):
        try:
            tensors, meta = checkpoint.read(job_dir)
        except (FileNotFoundError, checkpoint.CheckpointError) as exc:
            refused.append(f"{job_dir}: {exc}")
            continue
        target = cache_root / job_dir.name
        target.mkdir(parents=True, exist_ok=True)
        checkpoint.save(target, tensors, meta)
        restored.append(job_dir.name[:-2])
    return restored, refused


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
    parser.add_argument("--method-config", action="append", metavar="KEY=VALUE",
                        help="the piece's --method-config (its pretrainings are cached under that config's hash)")
    args = parser.parse_args(argv)
    from maml_curves import overrides

    from fsbench.runner import describe_method

    config = overrides(args.method_config, args.method)
    desc = describe_method(args.method, config, None)
    if desc.error:
        raise SystemExit(desc.error)
    carried = args.carry / args.method
    if args.action == "save":
        from maml_curves import cache_entries, entry_path  # the grid's cache lookup (tools/maml_curves.py)

        from fsbench.store import Store
        from fsbench.suite import get_suite

        entries = cache_entries(args.method, args.suite, args.seeds, config, envs=set(filter(None, args.envs.split(","))),
                                folds=set(filter(None, args.folds.split(","))))
        keys = carry_out([p for _, p in entries if p is not None], carried)
        suite = get_suite(args.suite)
        root, store = data_home() / "pretrained" / suite.name / args.method, Store(suite)
        unfinished = [entry_path(root, suite, store, job).with_suffix(".d") for job, p in entries if p is None]
        partial = carry_out_checkpoints(unfinished, carried)
        print(f"{len(keys)} of {len(entries)} pretrainings carried into {carried}, "
              f"{len(partial)} unfinished ones' checkpoints")
        return 0
    root = data_home() / "pretrained" / args.suite / args.method
    restored, refused = carry_in(carried, root, method=args.method, config_hash=desc.config_hash)
    resumed, bad = carry_in_checkpoints(carried, root)
    summary = f"{len(restored)} entries and {len(resumed)} checkpoints restored into the data home from {carried}"
    print("\n".join([*refused, *bad, summary]))
    return 1 if refused or bad else 0


if __name__ == "__main__":
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    sys.exit(main())
