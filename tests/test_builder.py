"""The dataset builder on ``tiny``: both backends build complete, identical units; manifests record the
provenance; the SB3 zip and the safetensors actor agree; a SIGKILLed build resumes from its checkpoint;
a finished build is not redone; and the ``fsbench data build/status`` commands report all of it.

``tiny`` is built once per session with the local backend (``built_tiny`` in conftest.py). The kill
test uses a throwaway one-unit suite with more SAC steps, so the kill lands between checkpoints.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from click.testing import CliRunner

from fsbench import builder
from fsbench.builder import build, build_unit, checkpoint_steps, read_progress, rollout_seed, unit_complete
from fsbench.policy import reproducible_actor
from fsbench.store import (
    FINAL_OBS,
    MANIFEST,
    POLICY,
    POLICY_SB3,
    TRAJECTORIES,
    VARIANT_XML,
    Store,
    sha256_file,
    write_manifest_file,
)
from fsbench.suite import Suite, get_suite

TINY_KEYS = ["Hopper/base", "Hopper/massinc-200-torsogeom", "Hopper/jointdec-50-thighjoint",
             "Hopper/lengthdec-50-footgeom", "Hopper/frictiondec-50-footgeom"]

# A one-unit suite that trains long enough to be killed between checkpoints. It is not a shipped suite,
# so both the killed subprocess and the resuming test point ``builder.get_suite`` at it.
KILL_SUITE_CODE = """
from fsbench.suite import EvalConfig, RolloutConfig, SACConfig, Suite
KILL_SUITE = Suite(name="killtest", description="kill and resume", envs=("Hopper",), variants=(), seed=0,
                   sac=SACConfig(total_timesteps=1000, checkpoint_every=200,
                                 kwargs={"learning_starts": 100, "batch_size": 64}),
                   rollouts=RolloutConfig(trajectories=4, steps=20), evaluation=EvalConfig(runs=2, steps=20))
"""


def kill_suite() -> Suite:
    ns: dict = {}
    exec(KILL_SUITE_CODE, ns)  # noqa: S102 - our own constant, shared verbatim with the killed subprocess
    return ns["KILL_SUITE"]


def _cli(*args: str):
    from fsbench.cli import cli

    return CliRunner().invoke(cli, list(args))


def _mtimes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


# ------------------------------------------------------------------------------------------ local build


def test_local_build_is_complete(built_tiny) -> None:
    assert sorted(built_tiny.report.built) == sorted(TINY_KEYS) and built_tiny.report.failed == {}
    store = Store(get_suite("tiny"), built_tiny.root)
    for unit in store.suite.units():
        assert unit_complete(store, unit)
        assert not list(store.work_dir(unit).glob("ckpt-*")), "checkpoints are removed once the policy is final"
        assert read_progress(store, unit)["stage"] == "done"
    assert not store.has(store.suite.unit("Hopper/base"), VARIANT_XML)


def test_manifest_records_provenance(built_tiny) -> None:
    suite = get_suite("tiny")
    store = Store(suite, built_tiny.root)
    for unit in suite.units():
        m = store.manifest(unit)
        assert m is not None
        assert m["unit_config"] == suite.unit_config(unit) and m["unit_config_hash"] == suite.unit_config_hash(unit)
        assert m["sac_config"]["kwargs"] == {"learning_starts": 100, "batch_size": 64}
        assert m["training"]["seed"] == builder.sac_seed(suite, unit)
        assert m["training"]["total_timesteps"] == 400 and m["training"]["resumed_from"] == []
        assert m["training"]["wall_time_s"] > 0 and m["training"]["steps_per_s"] > 0
        assert m["rollouts"]["seed"] == rollout_seed(suite, unit)
        assert {"fsbench", "mujoco", "gymnasium", "stable-baselines3", "torch", "numpy"} <= set(m["versions"])
        expected = {POLICY, POLICY_SB3, TRAJECTORIES, FINAL_OBS} | (set() if unit.is_base else {VARIANT_XML})
        assert set(m["files"]) == expected
        for name, entry in m["files"].items():
            assert entry["sha256"] == sha256_file(store.unit_dir(unit) / name)
        for key in ("mean_return", "std_return", "mean_forward_distance", "mean_episodes"):
            assert np.isfinite(m["evaluation"][key]) and np.isfinite(m["rollouts"][key])
        assert m["evaluation"]["blocks"] == 2 and m["rollouts"]["trajectories"] == 60
        traj = store.load_trajectories(unit)
        assert (len(traj), traj.steps, traj.obs_dim, traj.act_dim) == (60, 50, 11, 3)
        assert m["rollouts"]["mean_return"] == pytest.approx(float(traj.episode_returns().mean()), rel=1e-5)


def test_sb3_zip_and_safetensors_policy_agree(built_tiny) -> None:
    from stable_baselines3 import SAC

    store = Store(get_suite("tiny"), built_tiny.root)
    for unit in store.suite.units():
        model = SAC.load(store.verified_path(unit, POLICY_SB3), device="cpu")
        net = store.load_policy(unit)
        obs = store.load_trajectories(unit).obs[:4].reshape(-1, 11)
        sb3, _ = model.predict(obs, deterministic=True)
        np.testing.assert_allclose(sb3, net.act(obs), atol=1e-6, rtol=0)


def test_trajectories_regenerate_identically_from_the_policy_file(built_tiny) -> None:
    """Same policy file + same seed names -> the very same trajectories, in another process and run."""
    from fsbench.rollouts import rollout

    suite = get_suite("tiny")
    store = Store(suite, built_tiny.root)
    unit = suite.unit("Hopper/jointdec-50-thighjoint")
    stored = store.load_trajectories(unit)
    act = reproducible_actor(store.load_policy(unit))  # the data-generating actor (builder.policy_actor)
    again, _ = rollout(builder.unit_env_factory(unit), act, suite.rollouts.trajectories, suite.rollouts.steps,
                       rollout_seed(suite, unit))
    assert again is not None and again.to_bytes() == stored.to_bytes()


# ------------------------------------------------------------------------------------------ ray backend


@pytest.mark.xdist_group("ray")
def test_ray_backend_builds_the_same_units(built_tiny, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    suite = get_suite("tiny")
    root = tmp_path / "ray"
    # Two of the five units (the base and a variant, one per Ray worker): every unit trains the same
    # code, and the local build of all five is built_tiny's (test_ray_cluster builds on a real cluster).
    keys = ["Hopper/base", "Hopper/massinc-200-torsogeom"]
    report = build(suite, units=[suite.unit(k) for k in keys], backend="ray", workers=2, root=root, progress=False)
    assert report.failed == {} and sorted(report.built) == sorted(keys)
    ray_store, local_store = Store(suite, root), Store(suite, built_tiny.root)
    assert ray_store.verify([suite.unit(k) for k in keys]) == []
    for unit in map(suite.unit, keys):
        assert unit_complete(ray_store, unit)
        a, b = ray_store.manifest(unit), local_store.manifest(unit)
        # SAC on CPU, one thread, same seed: the trained actor is bit-identical across backends, and so
        # are the trajectories and the evaluation. (policy_sb3.zip is not: SB3 stores the wall-clock
        # ``start_time`` and zip entry timestamps in it; its weights are compared below.)
        for name in (POLICY, TRAJECTORIES) + (() if unit.is_base else (VARIANT_XML,)):
            assert a["files"][name]["sha256"] == b["files"][name]["sha256"], f"{unit.key}/{name} differs"
        assert a["evaluation"] == b["evaluation"] and a["rollouts"] == b["rollouts"]
    from stable_baselines3 import SAC

    unit = suite.unit("Hopper/base")
    pa = SAC.load(ray_store.verified_path(unit, POLICY_SB3), device="cpu").policy.state_dict()
    pb = SAC.load(local_store.verified_path(unit, POLICY_SB3), device="cpu").policy.state_dict()
    assert pa.keys() == pb.keys() and all(bool((pa[k] == pb[k]).all()) for k in pa)


# ------------------------------------------------------------------------------------------ resume, restart


def test_killed_build_resumes_from_its_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    suite = kill_suite()
    unit = suite.unit("Hopper/base")
    root = tmp_path / "killtest"
    store = Store(suite, root)
    code = (KILL_SUITE_CODE + "\nimport sys\nimport fsbench.builder as b\nb.get_suite = lambda name, root=None: KILL_SUITE\n"
            "b.build_unit('killtest', 'Hopper/base', sys.argv[1])\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(root)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.time() + 300
        while checkpoint_steps(store, unit) == 0:
            assert proc.poll() is None, f"build ended before its first checkpoint: {proc.stdout.read().decode()[-2000:]}"
            assert time.time() < deadline, "no checkpoint within 300 s"
            time.sleep(0.05)
        proc.kill()  # SIGKILL: no cleanup handlers run
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -9
    ckpt = checkpoint_steps(store, unit)
    assert 200 <= ckpt < 1000 and ckpt % 200 == 0
    assert store.manifest(unit) is None and not unit_complete(store, unit)
    progress = read_progress(store, unit)  # None if the kill landed between the checkpoint and its report
    assert progress is None or progress["stage"] == "sac"

    monkeypatch.setattr(builder, "get_suite", lambda name, root=None: suite)
    temp = tmp_path / "temp"  # SB3's default logger would leave an SB3-<time> dir here per learn() chunk
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    result = build_unit("killtest", "Hopper/base", str(root))
    assert not list(temp.glob("SB3-*")), "the SB3 build left its logger dirs in the temp dir"
    m = store.manifest(unit)
    assert m == result["manifest"]
    assert m["training"]["resumed_from"] == [ckpt] and m["training"]["total_timesteps"] == 1000
    assert unit_complete(store, unit) and store.verify() == []
    assert checkpoint_steps(store, unit) == 0 and not list(store.work_dir(unit).glob("ckpt-*"))


def test_finished_build_redoes_nothing(built_tiny, tmp_path: Path) -> None:
    root = built_tiny.copy(tmp_path / "tiny")
    before = _mtimes(root)
    report = build(get_suite("tiny"), workers=2, root=root, progress=False)
    assert report.built == [] and report.failed == {} and sorted(report.skipped) == sorted(TINY_KEYS)
    assert _mtimes(root) == before
    res = _cli("data", "build", "--suite", "tiny", "--root", str(root), "--workers", "2")
    assert res.exit_code == 0, res.output
    assert "0 built, 5 skipped (already complete), 0 failed" in res.output
    assert _mtimes(root) == before


def test_rebuild_repairs_corrupt_units(built_tiny, tmp_path: Path) -> None:
    """The command a DataError names really repairs the unit: corrupt files and manifests are redone.

    A retrained policy (same seed, CPU, one thread) is bit-identical to the original, so the repaired
    store holds the very same policy and trajectory files.
    """
    suite = get_suite("tiny")
    root = built_tiny.copy(tmp_path / "tiny")
    store = Store(suite, root)
    before = {u.key: store.manifest(u)["files"] for u in suite.units()}
    damaged = {"Hopper/base": POLICY, "Hopper/jointdec-50-thighjoint": TRAJECTORIES,
               "Hopper/frictiondec-50-footgeom": MANIFEST}
    for key, name in damaged.items():
        path = store.unit_dir(suite.unit(key)) / name
        data = bytearray(path.read_bytes())
        if name == MANIFEST:
            data = data[:-40]  # a flipped byte may leave valid JSON; a truncated manifest never is
        else:
            data[len(data) // 2] ^= 0x01
        path.write_bytes(bytes(data))
        assert not unit_complete(store, suite.unit(key))
    report = build(suite, workers=2, root=root, progress=False)
    assert report.failed == {} and sorted(report.built) == sorted(damaged)
    assert store.verify() == []
    for unit in suite.units():
        after = store.manifest(unit)["files"]
        for name in (POLICY, TRAJECTORIES):
            assert after[name]["sha256"] == before[unit.key][name]["sha256"], f"{unit.key}/{name}"
    m = store.manifest(suite.unit("Hopper/base"))
    assert m["training"]["resumed_from"] == [] and m["training"]["total_timesteps"] == 400


def test_a_stop_right_after_a_unit_is_stored_lists_it_as_built(built_tiny, tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C between a unit's adoption into the store and the driver's note of it: the stop reports
    the unit as built (not as in progress), as the store holds it and a rerun skips it."""
    from fsbench.builder import BuildInterrupted

    suite = get_suite("tiny")
    root = built_tiny.copy(tmp_path / "tiny")
    store = Store(suite, root)
    damaged = ["Hopper/jointdec-50-thighjoint", "Hopper/frictiondec-50-footgeom"]
    for key in damaged:
        (store.unit_dir(suite.unit(key)) / TRAJECTORIES).unlink()
    adopted = []
    original = builder.adopt

    def adopt_then_stop(*args):
        original(*args)
        adopted.append(args[1]["unit"])
        raise KeyboardInterrupt

    monkeypatch.setattr(builder, "adopt", adopt_then_stop)
    with pytest.raises(BuildInterrupted) as info:
        build(suite, workers=1, root=root, progress=False)
    assert len(adopted) == 1 and info.value.built == adopted and adopted[0] not in info.value.in_progress
    assert unit_complete(store, suite.unit(adopted[0]))
    monkeypatch.setattr(builder, "adopt", original)
    report = build(suite, workers=1, root=root, progress=False)
    assert report.failed == {} and report.built == [k for k in damaged if k not in adopted]


def test_canonical_safetensors_is_stable(tmp_path: Path) -> None:
    from safetensors.torch import load

    from fsbench.builder import canonical_safetensors
    from fsbench.policy import PolicyNetwork, save_weights

    path = tmp_path / "p.safetensors"
    save_weights(PolicyNetwork(11, 3, (8,)), path, {f"k{i}": i for i in range(20)})
    raw = path.read_bytes()
    once = canonical_safetensors(raw)
    assert canonical_safetensors(once) == once and int.from_bytes(once[:8], "little") % 8 == 0
    a, b = load(raw), load(once)
    assert a.keys() == b.keys() and all(bool((a[k] == b[k]).all()) for k in a)


def test_cli_build_failure_exits_1(built_tiny, tmp_path: Path) -> None:
    """A unit whose stored configuration differs is refused by its worker; the command reports it."""
    root = built_tiny.copy(tmp_path / "tiny")
    unit_dir = root / "Hopper" / "lengthdec-50-footgeom"
    m = json.loads((unit_dir / MANIFEST).read_text())
    m["unit_config_hash"] = "f" * 64
    del m["evaluation"]  # incomplete, so the builder has to look at it
    write_manifest_file(unit_dir / MANIFEST, {k: v for k, v in m.items() if k != "manifest_sha256"})  # as fsbench writes it
    res = _cli("data", "build", "--suite", "tiny", "--root", str(root), "--only", "Hopper/lengthdec-50-footgeom",
               "--no-progress")
    assert res.exit_code == 1, res.output
    assert "1 failed" in res.output and "FAILED   Hopper/lengthdec-50-footgeom" in res.output
    assert "different tiny configuration" in res.output


# ------------------------------------------------------------------------------------------ status


def test_cli_status_of_a_built_suite(built_tiny) -> None:
    res = _cli("data", "status", "--suite", "tiny", "--root", str(built_tiny.root))
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert lines[0].split()[:8] == ["unit", "state", "progress", "return/1k", "dist/1k", "traj", "return", "train"]
    for key in TINY_KEYS:
        row = next(line for line in lines if line.startswith(key + " "))
        assert " built " in row and row.rstrip().endswith("home")
    assert lines[-1].startswith(f"tiny: 5 units: 5 built (home: {built_tiny.root}")


def test_cli_status_in_progress_interrupted_missing(built_tiny, tmp_path: Path) -> None:
    import shutil

    root = built_tiny.copy(tmp_path / "tiny")
    store = Store(get_suite("tiny"), root)
    running, killed, gone = (store.suite.unit(k) for k in TINY_KEYS[1:4])
    now = time.time()
    for unit, pid, age in ((running, os.getpid(), 0.0), (killed, 2**22 + 12345, 3600.0)):
        shutil.rmtree(store.unit_dir(unit))
        work = store.work_dir(unit)
        work.mkdir(parents=True)
        (work / "progress.json").write_text(json.dumps(
            {"stage": "sac", "done": 250, "total": 400, "time": now - age, "pid": pid,
             "since": {"time": now - age - 600.0, "done": 50}}))  # 200 steps in 10 min
        (work / "checkpoint.json").write_text(json.dumps({"steps": 200, "dir": "ckpt-200"}))
    shutil.rmtree(store.unit_dir(gone))
    res = _cli("data", "status", "--suite", "tiny", "--root", str(root))
    assert res.exit_code == 0, res.output
    rows = {line.split()[0]: line for line in res.output.splitlines() if line.startswith("Hopper/")}
    assert "in progress" in rows[running.key] and "sac 250/400 steps, 20/min, ~7.5m left, checkpoint at 200" in rows[running.key]
    assert "interrupted" in rows[killed.key] and "checkpoint at 200" in rows[killed.key] and "/min" not in rows[killed.key]
    assert "missing" in rows[gone.key]
    assert "tiny: 5 units: 2 built, 1 in progress, 1 interrupted, 1 missing" in res.output


def test_progress_keeps_its_process_start_for_the_rate(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The rate `data status` shows counts from this process's first report of a stage: later reports
    keep it, a new stage or another process starts it again."""
    from fsbench.builder import _write_progress, progress_rate, read_progress

    store = Store(get_suite("tiny"), tmp_path / "tiny")
    unit = store.suite.unit(TINY_KEYS[0])
    store.work_dir(unit).mkdir(parents=True)
    clock = iter([1000.0, 1030.0, 1120.0, 1200.0])
    monkeypatch.setattr(builder, "time", SimpleNamespace(time=lambda: next(clock)))  # the builder's clock only
    # A record an earlier process left (even one whose pid this process reuses) never seeds the rate.
    (store.work_dir(unit) / "progress.json").write_text(json.dumps(
        {"stage": "sac", "done": 50, "total": 1000, "time": 900.0, "pid": os.getpid(),
         "since": {"time": 1.0, "done": 0}}))
    _write_progress(store, unit, "sac", 100, 1000)
    _write_progress(store, unit, "sac", 130, 1000)
    p = read_progress(store, unit)
    assert p["since"] == {"time": 1000.0, "done": 100} and progress_rate(p) is None  # 30 s: too soon to tell
    _write_progress(store, unit, "sac", 220, 1000)
    assert progress_rate(read_progress(store, unit)) == pytest.approx(1.0)  # 120 steps in 120 s
    _write_progress(store, unit, "rollouts", 0, 100)
    assert read_progress(store, unit)["since"] == {"time": 1200.0, "done": 0}


def test_cli_unknown_suite() -> None:
    from fsbench.errors import UnknownNameError

    res = _cli("data", "status", "--suite", "tinyy")
    assert isinstance(res.exception, UnknownNameError) and "'tiny'" in str(res.exception)
