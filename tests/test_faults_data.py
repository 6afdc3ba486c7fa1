"""Fault injection on the data side (issue 17): hostile or careless input never runs code, hangs, or passes.

Each test is one probe of the issue: a release zip carrying a pickle payload, swapped or symlinked
unit directories, an edited manifest, FIFOs and devices in place of data files, complex or misshapen
arrays, a zip bomb, MJCF with ``<include>``, a suite name that climbs out of the data home, stored
file modes, and a killed build. Real SB3 zips, real MuJoCo, the session's built ``tiny`` store.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import socket
import stat
import struct
import subprocess
import threading
import time
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from fsbench.errors import DataError, FsbenchError
from fsbench.imujoco_format import ImportedStore, export_imujoco, import_imujoco, load_imported_suite
from fsbench.store import MANIFEST, POLICY, POLICY_SB3, TRAJECTORIES, Store, atomic_write, write_manifest_file
from fsbench.suite import Unit, get_suite

BASE = Unit("Hopper", None)
TARGET_KEY, OTHER_KEY = "Hopper/massinc-200-torsogeom", "Hopper/jointdec-50-thighjoint"
STEPS = 10


def _cli(*args: str) -> Any:
    from fsbench.cli import cli

    return CliRunner().invoke(cli, list(args))


def _within(seconds: float, fn: Callable[[], Any]) -> Any:
    """``fn()``'s result, or a test failure if it does not return within ``seconds`` (a hang, e.g. on a FIFO)."""
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread, which re-raises it
            box["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"still running after {seconds} s (hangs)"
    if "error" in box:
        raise box["error"]
    return box["value"]


# ------------------------------------------------------------------------------------------ release dirs


def release(root: Path, zip_bytes: bytes | None = None, data: np.ndarray | None = None) -> Path:
    """A release directory holding one Hopper base unit (2 trajectories of STEPS steps) and its zip."""
    (root / "dataset").mkdir(parents=True)
    rows = data if data is not None else np.random.default_rng(0).normal(size=(2 * STEPS, 15))
    np.savez(root / "dataset" / "sac-hopper-base.npz", data=rows)
    if zip_bytes is not None:
        (root / "policies").mkdir()
        (root / "policies" / "sac-hopper-base.zip").write_bytes(zip_bytes)
    return root


class Payload:
    """Unpickling this runs ``exec``: it creates ``marker``. What a hostile release would hide in a zip."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self) -> tuple[Any, ...]:
        return (exec, (f"open({self.marker!r}, 'w').close()",))


def serialized(marker: Path) -> dict[str, str]:
    """A ``data`` entry exactly as SB3 writes a non-JSON value: cloudpickle, base64, under ``:serialized:``."""
    import cloudpickle

    return {":type:": "<class 'function'>", ":serialized:": base64.b64encode(cloudpickle.dumps(Payload(marker))).decode()}


def with_data(zip_bytes: bytes, **entries: Any) -> bytes:
    """``zip_bytes`` with entries of its ``data`` JSON replaced."""
    src = zipfile.ZipFile(io.BytesIO(zip_bytes))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            content = src.read(info.filename)
            if info.filename == "data":
                content = json.dumps({**json.loads(content), **entries}).encode()
            dst.writestr(info, content)
    return out.getvalue()


# ------------------------------------------------------------------------------------------ 1. no unpickling


def test_the_payload_is_real(tmp_path: Path, sac_zip: bytes) -> None:
    """Control: SB3's own loader runs the payload (so the tests below would see it if fsbench did)."""
    from stable_baselines3.common.save_util import json_to_data

    marker = tmp_path / "control-marker"
    json_to_data(json.dumps({"lr_schedule": serialized(marker)}))
    assert marker.exists()


def test_malicious_zip_is_imported_without_running_and_never_stored(tmp_path: Path, sac_zip: bytes) -> None:
    from stable_baselines3 import SAC

    from fsbench.sb3_zip import pickle_problems

    marker = tmp_path / "marker"
    entry = serialized(marker)
    hostile = with_data(sac_zip, lr_schedule=entry, observation_space={**entry})
    assert pickle_problems(hostile)  # the scan sees it: builtins.exec
    src = release(tmp_path / "rel", hostile)
    report = import_imujoco(src, "hostile", tmp_path / "store", steps=STEPS)
    assert report.policies == [BASE.key] and not marker.exists()

    suite = load_imported_suite("hostile", tmp_path / "store")
    assert suite is not None
    store = ImportedStore(suite, tmp_path / "store")
    stored = store.verified_path(BASE, POLICY_SB3).read_bytes()
    assert entry[":serialized:"] not in stored.decode("latin-1") and pickle_problems(stored) == []
    m = store.manifest(BASE)
    assert m is not None and "rebuilt" in m["import"]["policy_sb3"]
    res = _cli("data", "verify", "--suite", "hostile", "--root", str(tmp_path / "store"))
    assert res.exit_code == 0, res.output

    # export passes on the rebuilt zip, which SB3 loads to the very actor fsbench stored
    export_imujoco(store, tmp_path / "out")
    shipped = tmp_path / "out" / "policies" / "sac-hopper-base.zip"
    assert shipped.read_bytes() == stored
    obs = np.random.default_rng(1).normal(size=(4, 11)).astype(np.float32)
    np.testing.assert_allclose(SAC.load(shipped, device="cpu").predict(obs, deterministic=True)[0],
                               store.load_policy(BASE).act(obs), atol=1e-6)
    assert not marker.exists()


def test_pickled_policy_kwargs_are_refused(tmp_path: Path, sac_zip: bytes) -> None:
    """The one pickled entry whose content would matter (it can change the network) is refused, not read."""
    marker = tmp_path / "marker"
    src = release(tmp_path / "rel", with_data(sac_zip, policy_kwargs=serialized(marker)))
    bad = src / "policies" / "sac-hopper-base.zip"
    with pytest.raises(DataError, match="policy_kwargs are a pickled object") as info:
        import_imujoco(src, "hostile", tmp_path / "store", steps=STEPS)
    assert Path(info.value.path) == bad and "--skip-bad-policies" in str(info.value)
    assert not marker.exists() and not (tmp_path / "store").exists()


def test_verify_and_export_refuse_a_stored_zip_that_would_run_code(tmp_path: Path, sac_zip: bytes) -> None:
    """A store that already holds a payload (e.g. imported verbatim by an older fsbench) fails verify and
    export, even with a manifest whose checksums match it."""
    marker = tmp_path / "marker"
    src = release(tmp_path / "rel", sac_zip)
    import_imujoco(src, "old", tmp_path / "store", steps=STEPS)
    suite = load_imported_suite("old", tmp_path / "store")
    assert suite is not None
    store = ImportedStore(suite, tmp_path / "store")
    m = store.manifest(BASE)
    assert m is not None
    store.put_file(BASE, POLICY_SB3, with_data(sac_zip, lr_schedule=serialized(marker)), m)
    store.write_manifest(BASE, m)

    res = _cli("data", "verify", "--suite", "old", "--root", str(tmp_path / "store"))
    assert res.exit_code == 1 and "policy_sb3.zip" in res.output and "builtins.exec" in res.output, res.output
    with pytest.raises(DataError, match="pickled code fsbench does not trust"):
        export_imujoco(store, tmp_path / "out")
    assert not (tmp_path / "out" / "policies").exists() and not marker.exists()


# ------------------------------------------------------------------------------------------ 2. data that is what it claims


def test_swapped_unit_files_are_refused(built_tiny: Any, tmp_path: Path) -> None:
    root = built_tiny.copy(tmp_path / "tiny")
    store = Store(get_suite("tiny"), root)
    a, b = root / TARGET_KEY, root / OTHER_KEY
    shutil.rmtree(a)
    shutil.copytree(b, a)  # A's directory now holds B's files and manifest
    target = store.suite.unit(TARGET_KEY)
    with pytest.raises(DataError, match=f"belongs to '{OTHER_KEY}'") as info:
        store.load_trajectories(target)
    assert f"fsbench data build --suite tiny --only {TARGET_KEY}" in str(info.value)
    assert [(p.unit, p.file) for p in store.verify()] == [(TARGET_KEY, MANIFEST)]

    res = _cli("data", "verify", "--suite", "tiny", "--root", str(root))
    assert res.exit_code == 1 and TARGET_KEY in res.output and "swapped" in res.output

    shutil.rmtree(a)
    a.symlink_to(b, target_is_directory=True)  # or a link to the other unit's directory
    with pytest.raises(DataError, match=f"is a link to .*{OTHER_KEY}.*remove the link") as info:
        store.load_policy(target)
    assert f"fsbench data build --suite tiny --only {TARGET_KEY}" in str(info.value)
    res = _cli("data", "verify", "--suite", "tiny", "--root", str(root))
    assert res.exit_code == 1 and TARGET_KEY in res.output and "remove the link" in res.output


def test_rebuild_replaces_a_fifo_instead_of_failing(built_tiny: Any, tmp_path: Path) -> None:
    """The rebuild command a FIFO's error names repairs the unit (the FIFO is replaced, never read)."""
    from fsbench.builder import unit_complete

    root = built_tiny.copy(tmp_path / "tiny")
    store = Store(get_suite("tiny"), root)
    unit = store.suite.unit(TARGET_KEY)
    before = store.manifest(unit)["files"][TRAJECTORIES]["sha256"]
    path = root / TARGET_KEY / TRAJECTORIES
    path.unlink()
    os.mkfifo(path)
    assert not _within(20, lambda: unit_complete(store, unit))
    res = _cli("data", "build", "--suite", "tiny", "--root", str(root), "--only", TARGET_KEY, "--no-progress")
    assert res.exit_code == 0, res.output
    assert stat.S_ISREG(path.stat().st_mode) and store.manifest(unit)["files"][TRAJECTORIES]["sha256"] == before
    assert store.verify([unit]) == []


def test_edited_manifest_is_caught_by_its_checksum(built_tiny: Any, tmp_path: Path) -> None:
    root = built_tiny.copy(tmp_path / "tiny")
    path = root / TARGET_KEY / MANIFEST
    m = json.loads(path.read_text())
    assert "manifest_sha256" in m
    m["evaluation"]["mean_return"] = 9999.0
    path.write_text(json.dumps(m, indent=2, sort_keys=True))
    store = Store(get_suite("tiny"), root)
    with pytest.raises(DataError, match="was modified after fsbench wrote it"):
        store.manifest(store.suite.unit(TARGET_KEY))
    res = _cli("data", "verify", "--suite", "tiny", "--root", str(root))
    assert res.exit_code == 1 and "modified" in res.output
    res = _cli("data", "status", "--suite", "tiny", "--root", str(root))  # status shows it, does not crash
    assert res.exit_code == 0 and "corrupt" in res.output


def test_manifest_for_another_configuration_is_refused_on_read(built_tiny: Any, tmp_path: Path) -> None:
    root = built_tiny.copy(tmp_path / "tiny")
    store = Store(get_suite("tiny"), root)
    unit = store.suite.unit(TARGET_KEY)
    m = store.manifest(unit)
    assert m is not None
    write_manifest_file(root / TARGET_KEY / MANIFEST, {**m, "unit_config_hash": "f" * 64})
    with pytest.raises(DataError, match="built for another configuration of suite tiny"):
        store.load_trajectories(unit)


@pytest.mark.parametrize("kind", ["dev-zero-link", "fifo", "fifo-manifest", "sparse-10GB"])
def test_only_regular_files_inside_the_store_are_read(built_tiny: Any, tmp_path: Path, kind: str) -> None:
    root = built_tiny.copy(tmp_path / "tiny")
    store = Store(get_suite("tiny"), root)
    unit = store.suite.unit(TARGET_KEY)
    path = root / TARGET_KEY / (MANIFEST if kind == "fifo-manifest" else TRAJECTORIES)
    path.unlink()
    if kind == "dev-zero-link":
        path.symlink_to("/dev/zero")
        expected = "outside the store"
    elif kind.startswith("fifo"):
        os.mkfifo(path)
        expected = "is a FIFO"
    else:
        with open(path, "wb") as fh:  # sparse: hashing it would read 10 GB
            fh.truncate(10 << 30)
        expected = "bytes, the manifest records"
    with pytest.raises(DataError, match=expected):
        _within(20, lambda: store.load_trajectories(unit))
    problems = _within(20, store.verify)
    assert any(p.unit == TARGET_KEY and expected in p.message for p in problems), problems
    res = _within(30, lambda: _cli("data", "verify", "--suite", "tiny", "--root", str(root)))
    assert res.exit_code == 1 and expected in res.output
    res = _within(30, lambda: _cli("data", "status", "--suite", "tiny", "--root", str(root)))
    assert res.exit_code == 0


# ------------------------------------------------------------------------------------------ 3. import validation


def _zip_bomb(path: Path, header: bytes, zeros: int) -> None:
    """An .npz whose data.npy is ``header`` + ``zeros`` zero bytes, deflated (about 1 MB for 3 GB).

    After a full flush a deflate stream restarts byte-aligned with no reference to earlier input, so the
    compressed form of one 64 MiB block of zeros is simply repeated; the CRC is the real one.
    """
    chunk = 64 << 20
    assert zeros % chunk == 0
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = c.compress(header) + c.flush(zlib.Z_FULL_FLUSH)
    block = c.compress(bytes(chunk)) + c.flush(zlib.Z_FULL_FLUSH)
    tail = c.flush(zlib.Z_FINISH)
    body = head + block * (zeros // chunk) + tail
    crc = zlib.crc32(header)
    zero_block = bytes(chunk)
    for _ in range(zeros // chunk):
        crc = zlib.crc32(zero_block, crc)
    size = len(header) + zeros
    name = b"data.npy"
    local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0x21, crc, len(body), size, len(name), 0) + name
    central = struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0x21, crc, len(body), size, len(name),
                          0, 0, 0, 0, 0, 0) + name
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 1, 1, len(central), len(local) + len(body), 0)
    path.write_bytes(local + body + central + end)


def test_zip_bomb_is_refused_before_decompressing(tmp_path: Path) -> None:
    import resource

    src = release(tmp_path / "rel")
    bomb = src / "dataset" / "sac-hopper-base.npz"
    rows = (3 << 30) // (15 * 8)
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (rows, 15)})
    _zip_bomb(bomb, buf.getvalue(), (3 << 30) - (3 << 30) % (64 << 20))
    assert bomb.stat().st_size < 4 << 20
    with zipfile.ZipFile(bomb) as z:  # a real bomb: 3 GB declared, and it inflates as declared
        assert z.getinfo("data.npy").file_size > 3e9
        with z.open("data.npy") as fh:
            assert fh.read(1 << 20)[len(buf.getvalue()):] == bytes((1 << 20) - len(buf.getvalue()))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.time()
    with pytest.raises(DataError, match="declares .* bytes uncompressed") as info:
        import_imujoco(src, "bomb", tmp_path / "store", steps=STEPS)
    assert Path(info.value.path) == bomb and time.time() - t0 < 10
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak < 200_000  # KB: nothing near 3 GB allocated


@pytest.mark.parametrize("what, match", [
    ("complex", "complex128 .complex numbers."),
    ("bool", "bool .not numbers."),
    ("walker-width", "14 or 15 or 16 columns"),
    ("too-wide", "14 or 15 or 16 columns"),
])
def test_import_refuses_non_real_or_misshapen_data(tmp_path: Path, what: str, match: str) -> None:
    r = np.random.default_rng(0)
    data = {"complex": r.normal(size=(2 * STEPS, 15)) + 1j, "bool": np.ones((2 * STEPS, 15), bool),
            "walker-width": r.normal(size=(2 * STEPS, 23)), "too-wide": r.normal(size=(2 * STEPS, 20))}[what]
    src = release(tmp_path / "rel", data=data)
    with pytest.raises(DataError, match=match) as info:
        import_imujoco(src, "bad", tmp_path / "store", steps=STEPS)
    assert Path(info.value.path).name == "sac-hopper-base.npz"
    assert not (tmp_path / "store").exists()


@pytest.mark.parametrize("width", [14, 15, 16])
def test_import_accepts_obs_action_and_up_to_two_extra_columns(tmp_path: Path, width: int) -> None:
    data = np.random.default_rng(0).normal(size=(2 * STEPS, width))
    report = import_imujoco(release(tmp_path / "rel", data=data), "ok", tmp_path / "store", steps=STEPS)
    assert report.units == [BASE.key]


@pytest.mark.parametrize("xml, match", [
    ('<mujoco><include file="/etc/hostname"/><worldbody/></mujoco>', "includes '/etc/hostname'"),
    ('<mujoco><asset><mesh name="m" file="/etc/hostname"/></asset><worldbody/></mujoco>', "reads a file of this machine"),
    ('<mujoco><worldbody><body><joint type="hinge"/></body></worldbody></mujoco>', "does not compile with MuJoCo"),
    ('<mujoco><worldbody><geom type="sphere" size="1"/></worldbody></mujoco>', "0 actuators; Hopper has 3"),
])
def test_import_refuses_mjcf_that_is_not_self_contained(tmp_path: Path, xml: str, match: str) -> None:
    from fsbench.variants import get_variant, variant_xml

    src = tmp_path / "rel"
    (src / "dataset").mkdir(parents=True)
    (src / "xml").mkdir()
    np.savez(src / "dataset" / "sac-hopper-massdec_25_leggeom.npz", data=np.zeros((2 * STEPS, 14)))
    good = src / "xml" / "hopper-massdec_25_leggeom.xml"
    good.write_text(variant_xml(get_variant("Hopper", "massdec-25-leggeom")))
    assert import_imujoco(src, "ok", tmp_path / "ok", steps=STEPS).units  # the real variant XML imports
    good.write_text(xml)
    with pytest.raises(DataError, match=match) as info:
        import_imujoco(src, "bad", tmp_path / "store", steps=STEPS)
    assert Path(info.value.path) == good


# ------------------------------------------------------------------------------------------ 4. suite names


@pytest.mark.parametrize("name", ["../../x", "..", ".hidden", "a/b", "", "x" * 65])
def test_suite_names_that_are_paths_are_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    home = tmp_path / "a" / "b" / "home"
    monkeypatch.setenv("FSBENCH_HOME", str(home))
    src = release(tmp_path / "rel")
    res = _cli("data", "import-imujoco", str(src), "--suite", name, "--steps", str(STEPS))
    assert isinstance(res.exception, FsbenchError) and "invalid suite name" in str(res.exception), res.output
    with pytest.raises(FsbenchError, match="invalid suite name"):
        import_imujoco(src, name, steps=STEPS)
    res = _cli("data", "status", "--suite", name)
    assert isinstance(res.exception, FsbenchError) and "invalid suite name" in str(res.exception)
    assert [p for p in tmp_path.rglob("*") if p.is_file() and not p.is_relative_to(src)] == []  # nothing written


# ------------------------------------------------------------------------------------------ 5. umask


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_stored_files_follow_the_umask(tmp_path: Path, umask: int, mode: int) -> None:
    old = os.umask(umask)
    try:
        atomic_write(tmp_path / "d" / "f.bin", b"x")
        store = Store(get_suite("tiny"), tmp_path / "store")
        m: dict[str, Any] = {}
        store.put_file(BASE, POLICY, b"weights", m)
        store.write_manifest(BASE, m)
    finally:
        os.umask(old)
    for path in (tmp_path / "d" / "f.bin", store.unit_dir(BASE) / POLICY, store.unit_dir(BASE) / MANIFEST):
        assert stat.S_IMODE(path.stat().st_mode) == mode, path


# ------------------------------------------------------------------------------------------ 6. dead builds


def test_status_tells_a_dead_build_at_once(built_tiny: Any, tmp_path: Path) -> None:
    from fsbench.builder import _pid_start

    root = built_tiny.copy(tmp_path / "tiny")
    store = Store(get_suite("tiny"), root)
    dead = subprocess.Popen(["sleep", "0"])
    dead.wait()  # a real pid of this host, now gone
    me, host = os.getpid(), socket.gethostname()
    cases = {"Hopper/base": (dead.pid, _pid_start(me)), TARGET_KEY: (me, _pid_start(me)),
             OTHER_KEY: (me, (_pid_start(me) or 0) + 12345)}  # our pid, but another process's start time: reused
    for key, (pid, start) in cases.items():
        unit = store.suite.unit(key)
        shutil.rmtree(store.unit_dir(unit))
        work = store.work_dir(unit)
        work.mkdir(parents=True)
        (work / "progress.json").write_text(json.dumps({"stage": "sac", "done": 250, "total": 400, "time": time.time(),
                                                        "pid": pid, "pid_start": start, "host": host}))
    res = _cli("data", "status", "--suite", "tiny", "--root", str(root))
    assert res.exit_code == 0, res.output
    rows = {line.split()[0]: line for line in res.output.splitlines() if line.startswith("Hopper/")}
    assert "interrupted" in rows["Hopper/base"] and f"pid {dead.pid} on {host} is gone" in rows["Hopper/base"]
    assert "in progress" in rows[TARGET_KEY]
    if _pid_start(me) is not None:  # /proc tells start times (Linux)
        assert "interrupted" in rows[OTHER_KEY]
    assert f"Resume with `fsbench data build --suite tiny --root {root}`" in res.output


def test_progress_records_the_owner(tmp_path: Path) -> None:
    from fsbench.builder import _write_progress, progress_owner_alive, read_progress

    store = Store(get_suite("tiny"), tmp_path / "store")
    _write_progress(store, BASE, "sac", 1, 2)
    p = read_progress(store, BASE)
    assert p is not None and p["pid"] == os.getpid() and p["host"] == socket.gethostname()
    assert progress_owner_alive(p) is True
    assert progress_owner_alive({**p, "host": "another-host"}) is None  # a Ray worker elsewhere: can't tell here


# ------------------------------------------------------------------------------------------ SB3 checkpoints


def test_sb3_checkpoint_is_checked_before_sac_load_unpickles_it(tmp_path: Path, sac_zip: bytes) -> None:
    """A resumed SB3 build loads ``_work/ckpt-*/`` with SB3, which unpickles: a truncated file or a planted
    payload makes the builder start over with a warning instead of loading it (and the payload never runs)."""
    import hashlib

    import torch
    from stable_baselines3 import SAC

    from fsbench.builder import _checkpoint_problem
    from fsbench.envs import make_env
    from fsbench.sac.sb3 import quiet_logger

    torch.set_num_threads(1)
    ckpt = tmp_path / "ckpt-10"
    ckpt.mkdir()
    model = quiet_logger(SAC("MlpPolicy", make_env("Hopper"), seed=0, device="cpu", buffer_size=20, learning_starts=5))
    model.learn(10)
    model.save(ckpt / "model.zip")
    model.save_replay_buffer(ckpt / "replay_buffer.pkl")
    state = {"dir": ckpt.name, "sha256": {n: hashlib.sha256((ckpt / n).read_bytes()).hexdigest()
                                          for n in ("model.zip", "replay_buffer.pkl")}}
    assert _checkpoint_problem(ckpt, state) is None
    assert _checkpoint_problem(ckpt, {"dir": ckpt.name}) is None  # an older fsbench's checkpoint: scanned only

    buffer = (ckpt / "replay_buffer.pkl").read_bytes()
    (ckpt / "replay_buffer.pkl").write_bytes(buffer[: len(buffer) // 2])
    assert "does not match the sha256" in str(_checkpoint_problem(ckpt, state))
    (ckpt / "replay_buffer.pkl").write_bytes(buffer)

    marker = tmp_path / "marker"
    (ckpt / "model.zip").write_bytes(with_data((ckpt / "model.zip").read_bytes(), observation_space=serialized(marker)))
    problem = _checkpoint_problem(ckpt, {"dir": ckpt.name})
    assert problem is not None and "builtins.exec" in problem
    assert not marker.exists()
