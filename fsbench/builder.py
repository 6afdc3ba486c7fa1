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
files so the driver can store them even when the worker's disk is not the driver's.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from fsbench.errors import DataError, FsbenchError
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

VERSIONED_PACKAGES = ("fsbench", "mujoco", "gymnasium", "stable-baselines3", "torch", "numpy")


def package_versions() -> dict[str, str]:
    """Versions of the packages a built artifact depends on (recorded in every manifest)."""
    out = {}
    for name in VERSIONED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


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
        return make_env(unit.env, unit.variant)

    return make


# ------------------------------------------------------------------------------------------ progress


def _write_progress(store: Store, unit: Unit, stage: str, done: int, total: int) -> None:
    atomic_write_json(store.work_dir(unit) / "progress.json",
                      {"stage": stage, "done": int(done), "total": int(total), "time": time.time(), "pid": os.getpid()})


def read_progress(store: Store, unit: Unit) -> dict[str, Any] | None:
    """The last progress a worker reported for ``unit`` (None if no build ever started)."""
    p = store.work_dir(unit) / "progress.json"
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def checkpoint_steps(store: Store, unit: Unit) -> int:
    """SAC steps saved in the unit's last checkpoint (0 if none)."""
    ptr = store.work_dir(unit) / "checkpoint.json"
    try:
        return int(json.loads(ptr.read_text())["steps"])
    except (OSError, json.JSONDecodeError, KeyError):
        return 0


# ------------------------------------------------------------------------------------------ stages


def _train_sac(suite: Suite, unit: Unit, store: Store, manifest: dict[str, Any]) -> Any:
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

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
    if state is not None:
        ckpt = work / state["dir"]
        model = SAC.load(ckpt / "model.zip", env=env, device=device)
        model.load_replay_buffer(ckpt / "replay_buffer.pkl")
        train["wall_time_s"] = float(state.get("wall_time_s", 0.0))
        train["resumed_from"] = list(state.get("resumed_from", [])) + [int(model.num_timesteps)]
    else:
        kwargs = {"buffer_size": min(1_000_000, total), **suite.sac.kwargs}
        model = SAC("MlpPolicy", env, seed=seed, device=device, verbose=0, **kwargs)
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
                                "resumed_from": train["resumed_from"]})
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
    suite = get_suite(suite_name)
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
                         "total_timesteps": suite.sac.steps_for(unit.env), "kwargs": suite.sac.kwargs}})
    manifest.setdefault("versions", package_versions())

    if unit.variant is not None and not _intact(store, unit, manifest, VARIANT_XML):
        from fsbench.variants import variant_xml

        store.put_file(unit, VARIANT_XML, variant_xml(unit.variant).encode(), manifest)
        store.write_manifest(unit, manifest)

    model = None
    if not (_intact(store, unit, manifest, POLICY) and _intact(store, unit, manifest, POLICY_SB3)):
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

        act = _policy_act(store, unit, suite, model)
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
            traj, stats = rollout(make, act, n, steps, rollout_seed(suite, unit),
                                  progress=lambda t: _write_progress(store, unit, "rollouts", t * n, n * steps))
            reference = manifest.get("files", {}).get(TRAJECTORIES, {}).get("sha256")
            store.put_file(unit, TRAJECTORIES, traj.to_bytes(), manifest)  # type: ignore[union-attr]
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
    return entry is not None and path is not None and sha256_file(path) == entry["sha256"]


def _policy_act(store: Store, unit: Unit, suite: Suite, model: Any) -> Callable[[Any], Any]:
    if suite.rollouts.deterministic:
        net = store.load_policy(unit)
        return net.act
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
    names = [n for n in [POLICY, POLICY_SB3, TRAJECTORIES] + ([] if unit.is_base else [VARIANT_XML]) if n not in skip]
    if not (m and "evaluation" in m):
        return False
    if verify:
        return all(_intact(store, unit, m, n) for n in names)
    return all(n in m.get("files", {}) and store.file_path(unit, n) is not None for n in names)


def build(suite: Suite, *, backend: str = "local", workers: int = 1, only: str | None = None,
          root: str | Path | None = None, address: str | None = None, progress: bool = True,
          units: list[Unit] | None = None, shipped_root: str | Path | None = None) -> BuildReport:
    """Build every missing artifact of ``suite`` (or of ``--only`` / ``units``); finished ones are reused."""
    store = Store(suite, root, shipped_root)
    units = units if units is not None else suite.select(only)
    todo = [u for u in units if not unit_complete(store, u)]
    skipped = [u.key for u in units if u not in todo]
    t0 = time.time()
    root_arg = str(store.root)
    shipped_arg = None if shipped_root is None else str(shipped_root)
    if backend == "local":
        from fsbench.backends import run_local

        results, failed = run_local(build_unit, [(suite.name, u.key, root_arg, shipped_arg) for u in todo], workers,
                                    _poller(store, todo, progress))
    elif backend == "ray":
        from fsbench.backends import run_ray

        results, failed = run_ray(build_unit, [(suite.name, u.key, root_arg, shipped_arg) for u in todo], workers, address,
                                  _poller(store, todo, progress))
    else:
        raise FsbenchError(f"unknown backend {backend!r}: choose local or ray")
    for res in results:
        adopt(store, res)
    return BuildReport([r["unit"] for r in results], skipped, {todo[i].key: e for i, e in failed.items()}, time.time() - t0)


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
