"""Test isolation: a private data home, and no MUJOCO_LOG.TXT in the working directory."""

from __future__ import annotations

import sys

import pytest


@pytest.fixture(autouse=True, scope="session")
def _fsbench_home(tmp_path_factory: pytest.TempPathFactory):
    """Point ``FSBENCH_HOME`` at a per-session temp dir, so tests never write to the user's cache."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FSBENCH_HOME", str(tmp_path_factory.mktemp("fsbench_home")))
        yield


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """Tests run torch on one thread, as every runner task does (:func:`fsbench.runner.worker_torch_settings`):
    these small networks gain nothing from more, and on a loaded 2-core machine torch's worker threads
    spin-wait for preempted peers (a batched-SAC test took 10x longer with 2 threads)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(autouse=True, scope="session")
def _mujoco_warnings_to_stderr():
    """MuJoCo writes its warnings (e.g. HalfCheetah-v5's deprecated ``settotalmass``) to MUJOCO_LOG.TXT in
    the working directory unless a handler is set; send them to (captured) stderr instead."""
    import mujoco

    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda msg: sys.stderr.write(f"MuJoCo warning: {msg}\n"))
    yield
    mujoco.set_mju_user_warning(previous)


# ------------------------------------------------------------------------------------------ built tiny suite


class BuiltTiny:
    """The ``tiny`` suite built once per session (local backend, 2 workers) into a private store root.

    Tests that only read it use ``root`` directly; tests that corrupt or rebuild files copy it first
    (:meth:`copy`), so one ~20 s build serves the whole session.
    """

    def __init__(self, root, report):
        self.root = root
        self.report = report

    def copy(self, dest):
        """A private copy of the built store under ``dest`` (returns its root)."""
        import shutil

        shutil.copytree(self.root, dest)
        return dest


@pytest.fixture(scope="session")
def built_tiny(tmp_path_factory: pytest.TempPathFactory, _fsbench_home) -> BuiltTiny:
    """Build ``tiny`` with the local backend (workers=2) into a session temp dir (FSBENCH_HOME is private).

    Under ``pytest -n N`` (pytest-xdist) the N worker processes share one build: the first to take the
    lock in the run's common temp dir builds and writes its report beside the store, the others wait
    for it and read it, so the ~20-50 s build is paid once per run, not once per process. Nothing
    writes to ``root`` afterwards (tests that alter files work on a :meth:`BuiltTiny.copy`).
    """
    import dataclasses
    import fcntl
    import json
    import os

    from fsbench.builder import BuildReport, build
    from fsbench.suite import get_suite

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base  # xdist: .../pytest-N/popen-gwK
    root, done = shared / "built-tiny" / "tiny", shared / "built-tiny" / "report.json"
    root.parent.mkdir(exist_ok=True)
    with open(shared / "built-tiny.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if the build fails
        if done.exists():
            report = BuildReport(**json.loads(done.read_text()))
        else:
            report = build(get_suite("tiny"), backend="local", workers=2, root=root, progress=False)
            assert not report.failed, report.failed
            done.write_text(json.dumps(dataclasses.asdict(report)))
    return BuiltTiny(root, report)


@pytest.fixture(scope="module")
def sac_zip(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """An untrained SB3 SAC of Hopper, saved by SB3 (its data JSON has the usual :serialized: entries), for
    the tests of reading release zips (tests/test_imujoco_format.py, tests/test_faults_data.py)."""
    import torch
    from stable_baselines3 import SAC

    from fsbench.envs import make_env

    torch.set_num_threads(1)
    model = SAC("MlpPolicy", make_env("Hopper"), seed=0, device="cpu", buffer_size=100, learning_starts=0)
    path = tmp_path_factory.mktemp("sac") / "model.zip"
    model.save(path)
    return path.read_bytes()
