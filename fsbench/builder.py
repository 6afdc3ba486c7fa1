"""The dataset builder: SB3 SAC base and target policies, their evaluation, and their offline rollouts.

One *unit* (a base policy or a variant's target policy) is built by :func:`build_unit`, in three
resumable stages, each skipped when its artifact is already in the store:

1. **policy**: SB3 SAC on the unit's env, checkpointed every ``sac.checkpoint_every`` steps (model and
   replay buffer, in ``_work/ckpt-<steps>/`` behind an atomically replaced pointer). A killed build
   resumes from the last checkpoint; the episode in progress at the kill is restarted, so a resumed
   policy is not bit-identical to an uninterrupted one (its manifest records every resume).
2. **evaluation**: mean return and forward distance per 1000-step block (the official protocol).
3. **rollouts**: ``rollouts.trajectories`` blocks of ``rollouts.steps`` steps of the policy.

Seeds derive from (suite seed, unit key, purpose), so every machine and backend builds the same
thing. ``replay buffer size = min(1e6, total steps)`` changes nothing (SB3's default buffer never
wraps within fewer than 1e6 steps) but keeps checkpoints small. Backends: a local process pool, or
Ray (``pip install fsbench[ray]``); both run the same :func:`build_unit`, which returns the final
files so the driver can store them even when the worker's disk is not the driver's. The driver
stores each unit as it finishes; a stopped build (Ctrl-C, SIGTERM: :class:`BuildInterrupted`) kills
its workers at once, never starts the queued units, and the units in progress keep their last
checkpoint, so the same command resumes them.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fsbench.backends import Interrupted
from fsbench.errors import DataError, FsbenchError
from fsbench.provenance import VERSIONED_PACKAGES, package_versions, sha256_json  # noqa: F401 (re-exported)
from fsbench.seeding import derive_seed
from fsbench.store import (
    MANIFEST,
    POLICY,
    POLICY_SB3,
    TRAJECTORIES,
    VARIANT_XML,
    Store,
    atomic_write,
    atomic_write_json,
    sha256_file,
)
from fsbench.suite import Suite, Unit, get_suite


def sac_seed(suite: Suite, unit: Unit) -> int:
    return derive_seed(suite.name, suite.seed, unit.key, "sac")


def rollout_seed(suite: Suite, unit: Unit) -> str:
    """The name rollout reset seeds derive from (see :func:`fsbench.rollouts.rollout`)."""
    return f"{suite.name}/{suite.seed}/{unit.key}/rollouts"


def eval_seed(suite: Suite, unit: Unit) -> str:
    return f"{suite.name}/{suite.seed}/{unit.key}/eval"


def unit_env_factory(unit: Unit) -> Callable[[], Any]:
    """A zero-argument factory of the unit's Gymnasium env (picklable by name)."""
    from fsbench.envs import make_env

    def make() -> Any:
        return make_env(unit.env, unit.variant, getattr(unit, "models", "v5"))

    return make


# ------------------------------------------------------------------------------------------ progress


def _pid_start(pid: int) -> int | None:
    """When process ``pid`` started (clock ticks since boot, ``/proc/<pid>/stat``), None where unknown.

    Recorded with the pid so that a later process reusing a dead builder's pid is not taken for it.
    """
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
        return int(text[text.rindex(")") + 2:].split()[19])  # field 22, counted after "pid (comm)"
    except (OSError, ValueError, IndexError):
        return None


_PROGRESS_SINCE: dict[str, tuple[str, dict[str, float | int]]] = {}
"""Per unit work dir, the stage this process last reported and its first report of that stage (``since``)."""


def _write_progress(store: Store, unit: Unit, stage: str, done: int, total: int) -> None:
    """Record the build's stage and who runs it (pid, its start time and host: how status tells a dead build).

    ``since`` keeps the time and count of this process's first report of the stage, so a reader can
    tell the rate (:func:`progress_rate`) without a second look. It is kept in memory, not read back
    from the file, so a record another process left behind never seeds this one's rate."""
    import socket

    pid, now = os.getpid(), time.time()
    work = store.work_dir(unit)
    last = _PROGRESS_SINCE.get(str(work))
    since = last[1] if last is not None and last[0] == stage else {"time": now, "done": int(done)}
    _PROGRESS_SINCE[str(work)] = (stage, since)
    atomic_write_json(work / "progress.json",
                      {"stage": stage, "done": int(done), "total": int(total), "time": now, "pid": pid,
                       "pid_start": _pid_start(pid), "host": socket.gethostname(), "since": dict(since)})


def progress_rate(progress: dict[str, Any], min_seconds: float = 60.0) -> float | None:
    """Steps per second of ``progress``'s stage since its process first reported it (None until
    ``min_seconds`` have passed, or for a record without ``since``)."""
    since = progress.get("since")
    try:
        seconds = float(progress["time"]) - float(since["time"])  # type: ignore[index]
        steps = int(progress["done"]) - int(since["done"])  # type: ignore[index]
    except (KeyError, TypeError, ValueError):
        return None
    return steps / seconds if seconds >= min_seconds and steps > 0 else None


def read_progress(store: Store, unit: Unit) -> dict[str, Any] | None:
    """The last progress a worker reported for ``unit`` (None if no build ever started, or unreadable)."""
    from fsbench.store import read_regular

    try:
        data = json.loads(read_regular(store.work_dir(unit) / "progress.json", 1 << 20))
    except (OSError, DataError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def progress_owner_alive(progress: dict[str, Any]) -> bool | None:
    """Whether the process that wrote ``progress`` still runs: True or False when it ran on this host
    (its pid is alive and, where recorded, started when it did), None when that cannot be told here
    (another host, e.g. a Ray worker, or a record without host from an older fsbench)."""
    import socket

    pid = progress.get("pid")
    if progress.get("host") != socket.gethostname() or not isinstance(pid, int) or pid <= 0:
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        return True
    recorded = progress.get("pid_start")
    return recorded is None or _pid_start(pid) in (None, recorded)


def checkpoint_steps(store: Store, unit: Unit) -> int:
    """SAC steps saved in the unit's last checkpoint (0 if none)."""
    from fsbench.store import read_regular

    ptr = store.work_dir(unit) / "checkpoint.json"
    try:
        return int(json.loads(read_regular(ptr, 1 << 20))["steps"])
    except (OSError, DataError, ValueError, KeyError, TypeError):
        return 0


# ------------------------------------------------------------------------------------------ stages


BATCHED_FINAL = "ckpt-batched-final"
"""A unit's trained batched agent in its work dir (``agent.safetensors`` + ``agent.json``) until its
policy files are stored; ``ckpt-`` so :func:`build_unit`'s end-of-build cleanup removes it."""


def _train_sac(suite: Suite, unit: Unit, store: Store, manifest: dict[str, Any], device: str = "cpu") -> Any:
    """The unit's trained SAC as a real SB3 ``SAC`` object, from the trainer the suite names for it
    (:meth:`fsbench.suite.SACConfig.trainer_for`)."""
    if suite.sac.trainer_for(unit) == "batched":
        return _batched_model(suite, unit, store, manifest, device)
    return _train_sb3(suite, unit, store, manifest)


def _sac_hyper(suite: Suite, unit: Unit) -> Any:
    from fsbench.sac import Hyper

    return Hyper.from_sb3_kwargs({"buffer_size": min(1_000_000, suite.sac.steps_for(unit.env)), **suite.sac.kwargs},
                                 f"suite {suite.name} [sac] kwargs")


def train_batched(suite_name: str, unit_keys: list[str], root: str | None = None, shipped_root: str | None = None,
                  device: str = "cpu") -> dict[str, dict[str, bytes]]:
    """Train the SAC policies of ``unit_keys`` (one env) together, as the agents of one
    :class:`fsbench.sac.BatchedTrainer`; returns ``{unit: {file name: bytes}}`` of each trained agent
    (:data:`BATCHED_FINAL`'s files), which the driver writes into the unit's work dir (:func:`adopt_batched`).

    Runs in a worker. Checkpoints (the complete trainer state, every ``sac.checkpoint_every`` steps) live in
    the first unit's work dir under a name fixed by the group, so a killed group resumes bit for bit.
    """

    import torch

    from fsbench.sac import BatchedTrainer

    torch.set_num_threads(1)
    suite = get_suite(suite_name, root)  # a user's suite.toml at --root resolves in the worker too
    store = Store(suite, root, shipped_root)
    units = [suite.unit(k) for k in unit_keys]
    total = suite.sac.steps_for(units[0].env)
    hyper = _sac_hyper(suite, units[0])
    seeds = [sac_seed(suite, u) for u in units]
    group = sha256_json(unit_keys, compact=False)[:12]
    work = store.work_dir(units[0]) / f"ckpt-batched-group-{group}"
    work.mkdir(parents=True, exist_ok=True)
    ptr = work / "checkpoint.json"
    trainer = BatchedTrainer([unit_env_factory(u) for u in units], seeds, hyper, device)
    train: dict[str, Any] = {"wall_time_s": 0.0, "resumed_from": []}
    if ptr.exists():
        state = json.loads(ptr.read_text())
        trainer.load(work / state["dir"])
        train = {"wall_time_s": float(state["wall_time_s"]), "resumed_from": [*state["resumed_from"], state["steps"]]}

    def progress(t: BatchedTrainer) -> None:
        for u in units:
            _write_progress(store, u, "sac", t.num_timesteps, total)

    while trainer.num_timesteps < total:
        every = suite.sac.checkpoint_every
        t0 = time.time()
        trainer.learn(min(every - trainer.num_timesteps % every, total - trainer.num_timesteps), progress)
        train["wall_time_s"] += time.time() - t0
        steps = trainer.num_timesteps
        tmp, ckpt = work / f".state-{steps}.tmp", work / f"state-{steps}"
        shutil.rmtree(tmp, ignore_errors=True)
        trainer.save(tmp)
        shutil.rmtree(ckpt, ignore_errors=True)
        os.replace(tmp, ckpt)
        atomic_write_json(ptr, {"steps": steps, "dir": ckpt.name, "keys": unit_keys, **train})
        for old in work.glob("state-*"):
            if old != ckpt:
                shutil.rmtree(old, ignore_errors=True)
        for u in units:  # what `fsbench data status` reports as the checkpointed steps
            atomic_write_json(store.work_dir(u) / "checkpoint.json", {"steps": steps, "trainer": "batched"})
        progress(trainer)
    out: dict[str, dict[str, bytes]] = {}
    for i, (u, seed) in enumerate(zip(units, seeds, strict=True)):
        from safetensors.torch import save

        info = {"trainer": "batched", "seed": seed, "total_timesteps": trainer.num_timesteps,
                "n_updates": trainer.agents.n_updates, "batch": unit_keys, "hyper": hyper.to_dict(), **train,
                "steps_per_s": trainer.num_timesteps / max(train["wall_time_s"], 1e-9), "device": device}
        out[u.key] = {"agent.safetensors": save(trainer.agents.get_agent(i)), "agent.json": json.dumps(info).encode()}
        adopt_batched(store, u, out[u.key])
    shutil.rmtree(work, ignore_errors=True)
    return out


def adopt_batched(store: Store, unit: Unit, files: dict[str, bytes]) -> None:
    """Write a trained batched agent's files (:func:`train_batched`) into ``unit``'s work dir."""
    d = store.work_dir(unit) / BATCHED_FINAL
    d.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        atomic_write(d / name, data)


def _batched_model(suite: Suite, unit: Unit, store: Store, manifest: dict[str, Any], device: str) -> Any:
    """The unit's batched agent written into a real SB3 ``SAC`` (trained here, alone, if no batch trained it)."""
    from safetensors.torch import load_file

    from fsbench.sac.sb3 import to_sb3

    final = store.work_dir(unit) / BATCHED_FINAL
    if not (final / "agent.json").exists():
        train_batched(suite.name, [unit.key], str(store.root), None, device)
    info = json.loads((final / "agent.json").read_text())
    manifest["training"] = {k: info[k] for k in ("wall_time_s", "resumed_from", "total_timesteps", "seed",
                                                  "steps_per_s", "batch", "n_updates", "device")}
    return to_sb3(unit_env_factory(unit)(), info["seed"], _sac_hyper(suite, unit),
                  load_file(str(final / "agent.safetensors")), info["n_updates"], info["total_timesteps"])


def _batched_groups(store: Store, todo: list[Unit], workers: int = 1) -> list[list[Unit]]:
    """The units whose policy is missing, in groups that are each one batched training task, the
    costliest (agents x steps) first.

    One group per env, except that (1) a group with a checkpoint keeps its members, since its
    checkpoint is named by them (a rerun with another ``workers`` resumes it instead of starting over),
    and (2) while there are fewer groups than ``workers``, the costliest new group of two or more
    agents is halved, so that one env's agents fill every worker (e.g. mini's 9 HalfCheetah
    training-only targets on 2 cores: 5 + 4 agents). An agent's result does not depend on its group:
    each has its own seed, networks, buffer and RNG streams (``tests/test_sac_batched.py``)."""
    missing: list[Unit] = []
    for u in todo:
        try:
            m = store.manifest(u)
        except DataError:
            m = None
        if (store.work_dir(u) / BATCHED_FINAL / "agent.json").exists():
            continue
        if m and policy_intact(store, u, m):
            continue
        missing.append(u)
    by_key = {u.key: u for u in missing}
    resumed: list[list[Unit]] = []
    for u in missing:  # a group's checkpoint lives in its first unit's work dir
        for ptr in sorted(store.work_dir(u).glob("ckpt-batched-group-*/checkpoint.json")):
            try:
                keys = json.loads(ptr.read_text()).get("keys", [])
            except (OSError, ValueError):
                continue
            if keys and keys[0] == u.key and all(k in by_key for k in keys):
                resumed.append([by_key.pop(k) for k in keys])
                break
    fresh: dict[str, list[Unit]] = {}
    for u in missing:
        if u.key in by_key:
            fresh.setdefault(u.env, []).append(u)

    def cost(g: list[Unit]) -> int:
        return len(g) * store.suite.sac.steps_for(g[0].env)

    new = list(fresh.values())
    while len(resumed) + len(new) < workers and any(len(g) > 1 for g in new):
        g = max((g for g in new if len(g) > 1), key=cost)
        half = (len(g) + 1) // 2
        new[new.index(g):new.index(g) + 1] = [g[:half], g[half:]]
    # the longest group first, so the others fill the remaining workers around it
    return sorted(resumed + new, key=lambda g: -cost(g))


def _train_batched_groups(store: Store, todo: list[Unit], map_units: Callable[..., Any], root_arg: str,
                          shipped_arg: str | None, device: str, progress: bool, workers: int = 1) -> dict[str, str]:
    """Run :func:`train_batched` for every env's group of ``todo``; returns ``{unit: error}`` of failed groups
    (their units are trained alone by :func:`build_unit`, whose error the build then reports)."""
    from fsbench.backends import Interrupted

    groups = _batched_groups(store, todo, workers)
    failed: dict[str, str] = {}

    def on_done(i: int, result: dict[str, dict[str, bytes]] | None, error: str | None) -> None:
        for u in groups[i]:
            if result is None:
                failed[u.key] = error or "the batched SAC task ended without a result"
            else:
                adopt_batched(store, u, result[u.key])

    tasks = [(store.suite.name, [u.key for u in g], root_arg, shipped_arg, device) for g in groups]
    flat = [u for g in groups for u in g]
    poll = _poller(store, flat, progress)

    def poll_groups(finished: set[int]) -> None:
        if poll is not None:
            poll({flat.index(u) for i in finished for u in groups[i]})

    try:
        map_units(train_batched, tasks, poll_groups, on_done)
    except Interrupted as exc:  # report units, not groups, to BuildInterrupted
        raise Interrupted(exc.signal, [todo.index(u) for i in exc.running for u in groups[i]],
                          [todo.index(u) for i in exc.queued for u in groups[i]]) from exc
    return failed


SB3_CHECKPOINT_FILES = ("model.zip", "replay_buffer.pkl")
"""What an SB3 SAC checkpoint holds; their sha256 go into ``checkpoint.json``."""


def _checkpoint_problem(ckpt: Path, state: dict[str, Any]) -> str | None:
    """Why an SB3 checkpoint must not be loaded (None: it may). SB3 unpickles both files, so they are read
    only when they are regular files inside the unit's work directory, match the sha256 that
    ``checkpoint.json`` recorded when this builder wrote them (a checkpoint of an older fsbench has none),
    and their pickles import nothing beyond what SB3 itself writes (:func:`fsbench.sb3_zip.pickle_globals`,
    nothing executed). This catches truncated and swapped files, and a planted payload; someone who can
    rewrite both the files and ``checkpoint.json`` can still make them consistent, but not make them run code."""
    from fsbench.sb3_zip import TRUSTED_GLOBALS, pickle_globals, pickle_problems

    recorded = state.get("sha256") or {}
    blobs = {}
    for name in SB3_CHECKPOINT_FILES:
        path = ckpt / name
        if path.is_symlink() or not path.is_file() or ckpt.parent.resolve() != path.resolve().parent.parent:
            return f"{path} is missing or not a regular file of the work directory"
        blobs[name] = path.read_bytes()
        if name in recorded and hashlib.sha256(blobs[name]).hexdigest() != recorded[name]:
            return f"{path} does not match the sha256 checkpoint.json recorded (truncated or modified)"
    problems = pickle_problems(blobs["model.zip"])
    untrusted = sorted({g for g in pickle_globals(blobs["replay_buffer.pkl"])
                        if g not in TRUSTED_GLOBALS | {"torch.device"}})
    if untrusted:
        problems.append(f"replay_buffer.pkl would import {', '.join(untrusted)}")
    return "; ".join(problems) or None


def _train_sb3(suite: Suite, unit: Unit, store: Store, manifest: dict[str, Any]) -> Any:
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    from fsbench.sac.sb3 import quiet_logger

    total = suite.sac.steps_for(unit.env)
    work = store.work_dir(unit)
    work.mkdir(parents=True, exist_ok=True)
    env = unit_env_factory(unit)()
    seed = sac_seed(suite, unit)
    ptr = work / "checkpoint.json"
    state = json.loads(ptr.read_text()) if ptr.exists() else None
    if state is None:  # a fresh start (also after a corrupt policy): no wall time or resumes of an old run
        manifest["training"] = {"wall_time_s": 0.0, "resumed_from": []}
    train = manifest.setdefault("training", {"wall_time_s": 0.0, "resumed_from": []})
    device = "cpu"
    if state is not None and (problem := _checkpoint_problem(work / str(state.get("dir")), state)):
        print(f"warning: the SAC checkpoint of {unit.key} is unusable, training from step 0: {problem}", file=sys.stderr)
        state = None
        manifest["training"] = {"wall_time_s": 0.0, "resumed_from": []}
        train = manifest["training"]
    if state is not None:
        ckpt = work / state["dir"]
        model = SAC.load(ckpt / "model.zip", env=env, device=device)
        model.load_replay_buffer(ckpt / "replay_buffer.pkl")
        train["wall_time_s"] = float(state.get("wall_time_s", 0.0))
        train["resumed_from"] = list(state.get("resumed_from", [])) + [int(model.num_timesteps)]
    else:
        kwargs = {"buffer_size": min(1_000_000, total), **suite.sac.kwargs}
        model = SAC("MlpPolicy", env, seed=seed, device=device, verbose=0, **kwargs)
    quiet_logger(model)  # else every learn() below leaves an empty SB3-<time> dir in the temp dir
    torch.set_num_threads(1)

    class Progress(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % 250 == 0:
                _write_progress(store, unit, "sac", self.num_timesteps, total)
            return True

    while model.num_timesteps < total:
        every = suite.sac.checkpoint_every
        chunk = min(every - model.num_timesteps % every, total - model.num_timesteps)
        t0 = time.time()
        model.learn(chunk, reset_num_timesteps=False, callback=Progress(), progress_bar=False)
        train["wall_time_s"] += time.time() - t0
        steps = int(model.num_timesteps)
        ckpt = work / f"ckpt-{steps}"
        tmp = work / f".ckpt-{steps}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        model.save(tmp / "model.zip")
        model.save_replay_buffer(tmp / "replay_buffer.pkl")
        shutil.rmtree(ckpt, ignore_errors=True)
        os.replace(tmp, ckpt)
        atomic_write_json(ptr, {"steps": steps, "dir": ckpt.name, "wall_time_s": train["wall_time_s"],
                                "resumed_from": train["resumed_from"],
                                "sha256": {name: sha256_file(ckpt / name) for name in SB3_CHECKPOINT_FILES}})
        for old in work.glob("ckpt-*"):
            if old != ckpt:
                shutil.rmtree(old, ignore_errors=True)
        _write_progress(store, unit, "sac", steps, total)
    train.update({"total_timesteps": int(model.num_timesteps), "seed": seed,
                  "steps_per_s": total / max(train["wall_time_s"], 1e-9)})
    return model


def canonical_safetensors(data: bytes) -> bytes:
    """``data`` (a safetensors file) with its JSON header's keys sorted, so equal weights give equal bytes.

    safetensors keeps ``__metadata__`` in a Rust ``HashMap``, whose iteration order is randomised per
    process: the same network saved by two processes differs in its header, hence in its sha256, which
    made policy files of the same seed differ across workers and backends. Sorting the keys (the header
    is re-padded with spaces to 8 bytes, as safetensors does) changes nothing a reader sees.
    """
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    text = json.dumps(header, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + data[8 + n:]


def build_unit(suite_name: str, unit_key: str, root: str | None = None, shipped_root: str | None = None) -> dict[str, Any]:
    """Build (or finish building) one unit; returns ``{"manifest": ..., "files": {name: bytes}}``.

    Runs in a worker process (local pool or Ray). Each stage whose artifact exists and matches its
    recorded sha256 is skipped; a corrupt or missing artifact is redone (that is what the rebuild
    command in a :class:`~fsbench.errors.DataError` promises), and so is everything of a unit whose
    manifest is unreadable.
    """
    import torch

    torch.set_num_threads(1)
    suite = get_suite(suite_name, root)  # a user's suite.toml at --root resolves in the worker too
    unit = suite.unit(unit_key)
    store = Store(suite, root, shipped_root)
    try:
        manifest = store.manifest(unit) or {}
    except DataError:  # unreadable manifest: its checksums are lost, so nothing on disk can be trusted
        manifest = {}
    if manifest.get("unit_config_hash") not in (None, suite.unit_config_hash(unit)):
        raise FsbenchError(f"{unit.key} was built with a different {suite.name} configuration; "
                           f"delete {store.unit_dir(unit)} to rebuild it")
    manifest.update({"suite": suite.name, "unit": unit.key, "env": unit.env,
                     "variant": None if unit.variant is None else unit.variant.to_dict(),
                     "unit_config_hash": suite.unit_config_hash(unit), "unit_config": suite.unit_config(unit), "sac_config": {
                         "algorithm": "stable_baselines3.SAC", "policy": "MlpPolicy",
                         "total_timesteps": suite.sac.steps_for(unit.env), "kwargs": suite.sac.kwargs,
                         "trainer": suite.sac.trainer_for(unit)}})
    manifest.setdefault("versions", package_versions())

    if unit.variant is not None and not _intact(store, unit, manifest, VARIANT_XML):
        from fsbench.variants import variant_xml

        store.put_file(unit, VARIANT_XML, variant_xml(unit.variant).encode(), manifest)
        store.write_manifest(unit, manifest)

    model = None
    if not policy_intact(store, unit, manifest):
        from fsbench.policy import from_sb3_actor, save_weights

        model = _train_sac(suite, unit, store, manifest)
        tmp = store.work_dir(unit) / "final_model.zip"
        model.save(tmp)
        store.put_file(unit, POLICY_SB3, tmp.read_bytes(), manifest)
        tmp.unlink()
        net = from_sb3_actor(model.policy.actor)
        tmpw = store.work_dir(unit) / "final_policy.safetensors"
        save_weights(net, tmpw, {"unit": unit.key, "suite": suite.name})
        store.put_file(unit, POLICY, canonical_safetensors(tmpw.read_bytes()), manifest)
        tmpw.unlink()
        manifest.pop("evaluation", None)
        store.write_manifest(unit, manifest)

    if "evaluation" not in manifest or not _intact(store, unit, manifest, TRAJECTORIES):
        from fsbench.rollouts import rollout

        act = policy_actor(store, unit, suite, model)
        make = unit_env_factory(unit)
        if "evaluation" not in manifest:
            _write_progress(store, unit, "evaluation", 0, suite.evaluation.runs)
            _, stats = rollout(make, act, suite.evaluation.runs, suite.evaluation.steps, eval_seed(suite, unit), record=False)
            manifest["evaluation"] = {**stats.to_dict(), "steps_per_block": suite.evaluation.steps,
                                      "protocol": "blocks of steps, reset when an episode ends, deterministic actions"}
            store.write_manifest(unit, manifest)
        if not _intact(store, unit, manifest, TRAJECTORIES):
            n, steps = suite.rollouts.trajectories, suite.rollouts.steps
            _write_progress(store, unit, "rollouts", 0, n * steps)
            from fsbench.rollouts import rollout_with_final

            traj, final, stats = rollout_with_final(make, act, n, steps, rollout_seed(suite, unit),
                                                    progress=lambda t: _write_progress(store, unit, "rollouts", t * n, n * steps))
            reference = manifest.get("files", {}).get(TRAJECTORIES, {}).get("sha256")
            store.put_file(unit, TRAJECTORIES, traj.to_bytes(), manifest)
            store.put_final_obs(unit, final.to_bytes(), manifest)  # beside the trajectories, same rollout
            manifest["rollouts"] = {**stats.to_dict(), "trajectories": suite.rollouts.trajectories,
                                    "steps": suite.rollouts.steps, "deterministic": suite.rollouts.deterministic,
                                    "seed": rollout_seed(suite, unit)}
            if reference is not None:
                # Regenerating the rollouts of a shipped policy: say whether this machine reproduced the
                # maintainers' bytes (floating point can differ across CPUs; the data stays valid).
                same = reference == manifest["files"][TRAJECTORIES]["sha256"]
                manifest["rollouts"]["regenerated"] = {"reference_sha256": reference, "matches_reference": same}
                if not same:
                    import warnings

                    warnings.warn(f"regenerated trajectories of {unit.key} differ bitwise from the reference build "
                                  "(floating point differs across machines); results record this dataset's hash",
                                  stacklevel=1)
            store.write_manifest(unit, manifest)
    _write_progress(store, unit, "done", 1, 1)
    for ckpt in store.work_dir(unit).glob("ckpt-*"):  # the policy is final: checkpoints are dead weight
        shutil.rmtree(ckpt, ignore_errors=True)
    (store.work_dir(unit) / "checkpoint.json").unlink(missing_ok=True)
    files = {name: (store.file_path(unit, name) or Path("/nonexistent")).read_bytes()
             for name in manifest.get("files", {})}
    return {"unit": unit.key, "manifest": manifest, "files": files}


def _intact(store: Store, unit: Unit, manifest: dict[str, Any], name: str) -> bool:
    """Whether ``name`` is recorded in ``manifest``, readable, and matches the recorded sha256."""
    entry = manifest.get("files", {}).get(name)
    path = store.file_path(unit, name)
    try:
        return entry is not None and path is not None and sha256_file(path) == entry["sha256"]
    except DataError:  # a FIFO, device or unreadable file in its place: not intact, so the build replaces it
        return False


def sb3_zip_optional(suite: Suite, unit: Unit, manifest: dict[str, Any]) -> bool:
    """Whether ``unit`` is complete without its SB3 zip: a training-only target whose manifest records
    none (the shipped copy, :data:`fsbench.ship.SHIPPED_FILES_TRAINING`) in a suite with deterministic
    rollouts, which are regenerated from the safetensors actor alone."""
    return unit.role == "training" and suite.rollouts.deterministic and POLICY_SB3 not in manifest.get("files", {})


def policy_intact(store: Store, unit: Unit, manifest: dict[str, Any]) -> bool:
    """Whether the unit's trained policy is stored and intact (actor and SB3 zip; see :func:`sb3_zip_optional`),
    so SAC is not run again."""
    if not _intact(store, unit, manifest, POLICY):
        return False
    return sb3_zip_optional(store.suite, unit, manifest) or _intact(store, unit, manifest, POLICY_SB3)


def policy_actor(store: Store, unit: Unit, suite: Suite, model: Any = None) -> Callable[[Any], Any]:
    """The actor a unit's data are generated with: the target's deterministic actions through
    :func:`fsbench.policy.reproducible_actor` (the same bits on every CPU, so regenerated shipped
    rollouts match the shipped sha256), or SB3's stochastic actions for suites with
    ``deterministic = false``."""
    if suite.rollouts.deterministic:
        from fsbench.policy import reproducible_actor

        return reproducible_actor(store.load_policy(unit))
    if model is None:
        from stable_baselines3 import SAC

        model = SAC.load(store.verified_path(unit, POLICY_SB3), device="cpu")
    return lambda obs: model.predict(obs, deterministic=False)[0]


def adopt(store: Store, result: dict[str, Any]) -> None:
    """Store a worker's returned files where the driver sees them (no-op when they are already there)."""
    unit = store.suite.unit(result["unit"])
    manifest = result["manifest"]
    for name, data in result["files"].items():
        entry = manifest["files"][name]
        seen = store.file_path(unit, name)  # may be the shipped copy: nothing to write then
        if seen is None or sha256_file(seen) != entry["sha256"]:  # a same-size corrupt file too
            atomic_write(store.unit_dir(unit) / name, data)
    try:
        current = store.manifest(unit)
    except DataError:
        current = None
    if current != manifest:
        store.write_manifest(unit, manifest)
    (store.unit_dir(unit) / MANIFEST).touch()


# ------------------------------------------------------------------------------------------ driver


@dataclass
class BuildReport:
    built: list[str]
    skipped: list[str]
    failed: dict[str, str]
    wall_time_s: float


class BuildInterrupted(Interrupted):
    """A build stopped by SIGINT, SIGTERM or SIGHUP: its workers are stopped; ``built`` units are stored,
    ``in_progress`` ones (``{unit: SAC steps in its last checkpoint}``) resume from their checkpoint,
    ``queued_units`` were never started."""

    def __init__(self, stopped: Interrupted, store: Store, todo: list[Unit], built: list[str], skipped: list[str]):
        super().__init__(stopped.signal, stopped.running, stopped.queued)
        self.built, self.skipped = built, skipped
        self.in_progress = {todo[i].key: checkpoint_steps(store, todo[i]) for i in stopped.running if todo[i].key not in built}
        self.queued_units = [todo[i].key for i in stopped.queued]


def unit_complete(store: Store, unit: Unit, verify: bool = True, skip: tuple[str, ...] = ()) -> bool:
    """Whether every artifact of ``unit`` is recorded, present and (``verify``) matches its sha256.

    :func:`build` skips complete units, so a corrupt file or an unreadable manifest must make a unit
    incomplete, or the rebuild command a DataError names would do nothing. ``verify=False`` skips the
    hashing (for a quick status); ``skip`` leaves artifacts out of the check (status uses it for a
    shipped unit whose rollouts are regenerated on first use).
    """
    try:
        m = store.manifest(unit)
    except DataError:
        return False
    if not (m and "evaluation" in m):
        return False
    zip_ = [] if sb3_zip_optional(store.suite, unit, m) else [POLICY_SB3]
    names = [n for n in [POLICY, *zip_, TRAJECTORIES] + ([] if unit.is_base else [VARIANT_XML]) if n not in skip]
    if verify:
        return all(_intact(store, unit, m, n) for n in names)
    return all(n in m.get("files", {}) and store.file_path(unit, n) is not None for n in names)


def build(suite: Suite, *, backend: str = "local", workers: int = 1, only: str | None = None,
          root: str | Path | None = None, address: str | None = None, progress: bool = True,
          units: list[Unit] | None = None, shipped_root: str | Path | None = None, device: str = "cpu") -> BuildReport:
    """Build every missing artifact of ``suite`` (or of ``--only`` / ``units``); finished ones are reused.

    The missing policies the batched trainer builds (``[sac] trainer`` or ``training_trainer =
    "batched"``) are first trained together, one task per env (on ``device``), then every unit's
    remaining stages run as usual."""
    store = Store(suite, root, shipped_root)
    units = units if units is not None else suite.select(only)
    todo = [u for u in units if not unit_complete(store, u)]
    skipped = [u.key for u in units if u not in todo]
    t0 = time.time()
    root_arg = str(store.root)
    shipped_arg = None if shipped_root is None else str(shipped_root)
    if backend not in ("local", "ray"):
        raise FsbenchError(f"unknown backend {backend!r}: choose local or ray")
    built: dict[int, str] = {}
    failed: dict[int, str] = {}

    def on_done(i: int, result: dict[str, Any] | None, error: str | None) -> None:
        if result is None:
            failed[i] = error or "the build task ended without a result"
        else:  # stored as each unit finishes, so a stopped build keeps it
            adopt(store, result)
            built[i] = result["unit"]

    if todo:
        from fsbench.backends import executor

        try:
            with executor(backend, min(workers, len(todo)), address) as map_units:
                batched = [u for u in todo if suite.sac.trainer_for(u) == "batched"]
                if batched:  # a failed group's units retrain alone below and report
                    _train_batched_groups(store, batched, map_units, root_arg, shipped_arg, device, progress,
                                          min(workers, len(todo)))
                map_units(build_unit, [(suite.name, u.key, root_arg, shipped_arg) for u in todo],
                          _poller(store, todo, progress), on_done)
        except KeyboardInterrupt as exc:
            stopped = exc if isinstance(exc, Interrupted) else Interrupted("SIGINT")
            # A signal can land between a unit's adoption and its entry in ``built``: the store decides.
            built.update({i: u.key for i, u in enumerate(todo) if i not in built and unit_complete(store, u, verify=False)})
            raise BuildInterrupted(stopped, store, todo, [built[i] for i in sorted(built)], skipped) from exc
    return BuildReport([built[i] for i in sorted(built)], skipped, {todo[i].key: failed[i] for i in sorted(failed)},
                       time.time() - t0)


def _poller(store: Store, units: list[Unit], enabled: bool) -> Callable[[set[int]], None] | None:
    """A callback the backends call about once a second: draws per-unit and overall progress bars."""
    if not enabled or not units:
        return None
    from tqdm import tqdm

    overall = tqdm(total=len(units), desc=f"{store.suite.name}: units", position=0, unit="unit")
    bars: dict[int, Any] = {}

    def poll(finished: set[int]) -> None:
        overall.n = len(finished)
        overall.refresh()
        for i, unit in enumerate(units):
            p = read_progress(store, unit)
            if p is None or (i in finished and i not in bars):
                continue
            desc = f"{unit.key} [{p['stage']}]"
            if i not in bars:
                bars[i] = tqdm(total=p["total"], desc=desc, position=len(bars) + 1, leave=False, unit="step")
            bar = bars[i]
            bar.total, bar.n = p["total"], p["done"]
            bar.set_description(desc, refresh=False)
            bar.refresh()
        if len(finished) == len(units):
            for bar in bars.values():
                bar.close()
            overall.close()

    return poll
