"""Fault injection, validation part: bad input is refused up front with one line, bad predictions fail
their cell, and the pretrain cache never runs code from a file that fails its checksum.

Each test is a probe of issue 17 that the code before it got wrong: out-of-range method configs
accepted, predictions of 1e6 stored "ok", ``--method ""`` exiting 0, tracebacks for unwritable or
corrupt results stores and leaderboard paths, and a pretrain cache unpickled without a checksum.
Everything runs for real on the built ``tiny`` suite (``tests/conftest.py``); the misbehaving methods
are plugins under ``tests/plugins/`` (``example`` with ``scale=1e6, clip=false`` predicts 1e6).
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from cli_helpers import cli, plugins_on_path

from fsbench import pretrain_cache, registry
from fsbench.method import ConfigRangeError, check_config, method_config, ranged
from fsbench.results import CellKey, CellResult, ResultsStore, RunRecord
from fsbench.testing import MethodCheckError, check_config_ranges, check_state_dict, make_check_data

PLUGINS = Path(__file__).parent / "plugins"
PLUGIN_DIRS = ("validation", "example")
PLUGIN_PACKAGES = ("fsbench_validation_plugin", "fsbench_example_plugin")
VARIANT = "massinc-200-torsogeom"


@pytest.fixture(scope="module", autouse=True)
def _plugins_on_path() -> Iterator[None]:
    with plugins_on_path(PLUGIN_DIRS, PLUGIN_PACKAGES):
        yield


@pytest.fixture
def home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private data home (the pretrain cache lives in it)."""
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path / "home"))
    return tmp_path / "home"


def run_args(root: Path, results: Path, methods: str, shots: str = "0,1", *extra: str) -> list[str]:
    return ["run", "--method", methods, "--suite", "tiny", "--shots", shots, "--seeds", "1", "--variants", VARIANT,
            "--workers", "1", "--results", str(results), "--root", str(root), *extra]


def cells(results: Path) -> dict[tuple[str, int], CellResult]:
    with ResultsStore(results, create=False) as store:
        return {(c.key.method, c.key.shots): c for c in store.cells()}


def one_line_error(code: int, err: str, *needles: str) -> str:
    """The CLI failed with exit 2 and exactly one line, an ``Error:`` holding every needle."""
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


# ------------------------------------------------------------------------------------------ 1. config ranges


@pytest.mark.parametrize(("method", "item", "needle"), [
    ("finetune", "adapt_epochs=-5", ("invalid value '-5' for config key 'adapt_epochs' of method 'finetune': "
                                    "out of range, allowed >= 0, finite")),
    ("finetune", "adapt_lr=nan", ("invalid value 'nan' for config key 'adapt_lr' of method 'finetune': "
                                 "out of range, allowed > 0, finite")),
    ("scratch", "adapt_batch_size=0", ("invalid value '0' for config key 'adapt_batch_size' of method 'scratch': "
                                      "out of range, allowed >= 1, finite")),
    ("multitask", "pretrain_milestones=0.5,1.5", ("'pretrain_milestones' of method 'multitask': out of range, "
                                                 "allowed in [0, 1]")),
    ("maml", "init=sac", ("invalid value 'sac' for config key 'init' of method 'maml': out of range, allowed one "
                         "of 'glorot', 'base'")),
    ("ranged-config", "gain=11", "'gain' of method 'ranged-config': out of range, allowed in (0, 10]"),
])
def test_out_of_range_method_config_is_refused_before_anything_runs(tmp_path: Path, home: Path,
                                                                    capsys: pytest.CaptureFixture[str], method: str,
                                                                    item: str, needle: str) -> None:
    results = tmp_path / "r.sqlite"
    # An empty data home: a refusal that came after the data check would say "no policy" instead.
    code, _, err = cli(capsys, "run", "--method", method, "--suite", "tiny", "--results", str(results),
                       "--method-config", item)
    one_line_error(code, err, needle, "fsbench methods show")
    assert not results.exists() and not home.exists()


def test_config_helper_for_third_parties() -> None:
    from fsbench_methods import MAML
    from fsbench_validation_plugin.ranged import RangedConfig

    with pytest.raises(ConfigRangeError, match=r"MAML.Config.adapt_epochs=-1 is out of range \(allowed: >= 0"):
        MAML.Config(adapt_epochs=-1)  # refused where it is built, not only by the CLI
    assert MAML.Config(adapt_epochs=0).adapt_epochs == 0  # 0 epochs: a documented ablation
    check_config_ranges(MAML)
    check_config_ranges(RangedConfig)

    class Unchecked(RangedConfig):
        @dataclass(frozen=True)
        class Config:
            gain: float = ranged(1.0, gt=0)

    with pytest.raises(MethodCheckError, match=r"\[config_ranges\].*gain=nan was accepted.*__post_init__"):
        check_config_ranges(Unchecked)
    with pytest.raises(ConfigRangeError):  # the harness checks what it builds even without __post_init__
        method_config(Unchecked, {"gain": "-1"})
    with pytest.raises(ConfigRangeError, match=r"gain=-1.0 is out of range \(allowed: > 0, finite\)"):
        check_config(Unchecked.Config(gain=-1.0))


# ------------------------------------------------------------------------------------------ 2. action range


def test_predictions_outside_the_action_space_fail_the_cell(built_tiny: Any, tmp_path: Path, home: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    results = tmp_path / "big.sqlite"
    code, out, err = cli(capsys, *run_args(built_tiny.root, results, "example", "0,1",
                                           "--method-config", "scale=1e6", "--method-config", "clip=false"))
    assert code == 1, err
    got = cells(results)
    assert got[("example", 0)].status == "ok"  # zeros before any support: inside [-1, 1]
    bad = got[("example", 1)]
    assert bad.status == "error" and bad.query_loss is None
    assert "outside the action space [-1, 1]" in (bad.error or "") and "squash with tanh or clip" in (bad.error or "")
    assert not any(c.status == "ok" and (c.query_loss or 0) > 10 for c in got.values())
    line = next(line for line in err.splitlines() if "failed: example" in line)
    assert line.startswith(f"  failed: example Hopper/{VARIANT} 1-shot seed 0: ValueError: predict returned ")
    assert "1 cells ok, 1 failed" in out


def test_reward_episodes_check_actions_too(built_tiny: Any, tmp_path: Path, home: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    results = tmp_path / "step.sqlite"
    code, _, err = cli(capsys, *run_args(built_tiny.root, results, "out-of-range-step", "0", "--episodes", "1"))
    assert code == 1, err
    cell = cells(results)[("out-of-range-step", 0)]
    assert cell.status == "error" and cell.reward is None
    assert "outside the action space [-1, 1]" in (cell.error or "")


# ------------------------------------------------------------------------------------------ 3. empty method list


@pytest.mark.parametrize("given", ["", ",", " , "])
def test_empty_method_list_is_a_one_line_error(tmp_path: Path, home: Path, capsys: pytest.CaptureFixture[str],
                                               given: str) -> None:
    results = tmp_path / "none.sqlite"
    code, _, err = cli(capsys, "run", "--method", given, "--suite", "tiny", "--results", str(results))
    one_line_error(code, err, f"no method to run (got {given!r})", "available methods: ", "finetune", "maml",
                   "`fsbench methods list`")
    assert not results.exists()


# ------------------------------------------------------------------------------------------ 4. stores and paths


@contextmanager
def read_only_dir(path: Path) -> Iterator[Path]:
    """``path`` made unwritable: mode 0555, or, for root (which ignores modes), the immutable attribute."""
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o555)
    immutable = False
    try:
        (path / ".probe").touch()
        (path / ".probe").unlink()
        writable = True
    except OSError:
        writable = False
    if writable:
        chattr = shutil.which("chattr")
        immutable = chattr is not None and subprocess.run([chattr, "+i", str(path)], check=False, capture_output=True).returncode == 0
        if not immutable:
            os.chmod(path, 0o755)
            pytest.skip("cannot make a read-only directory on this machine")
    try:
        yield path
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(path)], check=True)
        os.chmod(path, 0o755)


def small_store(path: Path, runs: int = 1) -> Path:
    """A real results store with ``runs`` run records and one ok cell each (bulky configs: several pages)."""
    with ResultsStore(path) as store:
        for i in range(runs):
            rid = store.start_run(RunRecord(run_id="", fsbench_version="t", git_commit=None, method="finetune",
                                            method_config={"pad": "x" * 400, "i": i}, config_hash=f"{i:016x}",
                                            suite="tiny", manifest_hash="m"))
            store.record(CellResult(CellKey("finetune", "tiny", "Hopper", "mass", VARIANT, 1, i), "ok", rid,
                                    query_loss=0.5, config_hash=f"{i:016x}"))
    return path


def test_read_only_results_location_is_a_one_line_error(built_tiny: Any, tmp_path: Path, home: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    existing = small_store(tmp_path / "ro" / "old.sqlite")
    with read_only_dir(tmp_path / "ro") as ro:
        for results, needle in [(ro / "r.sqlite", "cannot write the results store"),
                                (ro / "sub" / "r.sqlite", "cannot create the results directory"),
                                (existing, "cannot write the results store")]:
            code, _, err = cli(capsys, *run_args(built_tiny.root, results, "example", "0"))
            one_line_error(code, err, needle, str(results), "pass another --results PATH")
        code, _, err = cli(capsys, "leaderboard", "--results", str(existing))
        one_line_error(code, err, "cannot write the results store", str(existing))


def test_corrupt_results_database_is_a_one_line_error(built_tiny: Any, tmp_path: Path, home: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    path = small_store(tmp_path / "bad.sqlite", runs=200)
    data = bytearray(path.read_bytes())
    page = 4096
    assert len(data) > 8 * page
    data[5 * page:5 * page + 2000] = np.random.default_rng(0).bytes(2000)  # one b-tree page overwritten
    path.write_bytes(bytes(data))
    for args in (run_args(built_tiny.root, path, "example", "0"), ["leaderboard", "--results", str(path)]):
        code, _, err = cli(capsys, *args)
        one_line_error(code, err, "the results database is corrupt", str(path), "move it away")
    assert path.read_bytes() == bytes(data)  # left as it was
    notdb = tmp_path / "notdb.sqlite"
    notdb.write_bytes(b"not sqlite\n" * 100)
    code, _, err = cli(capsys, *run_args(built_tiny.root, notdb, "example", "0"))
    one_line_error(code, err, "not an fsbench results database", str(notdb))


def test_leaderboard_path_that_is_a_directory_is_refused_before_any_cell(built_tiny: Any, tmp_path: Path, home: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    results = tmp_path / "lb.sqlite"
    (tmp_path / "lb.md").mkdir()
    code, _, err = cli(capsys, *run_args(built_tiny.root, results, "example", "0"))
    one_line_error(code, err, f"the leaderboard path {tmp_path / 'lb.md'} is a directory")
    assert not results.exists() and not (home / "pretrained").exists()  # nothing ran, nothing wasted


def test_unwritable_leaderboard_write_dir_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = small_store(tmp_path / "r.sqlite")
    with read_only_dir(tmp_path / "ro") as ro:
        code, _, err = cli(capsys, "leaderboard", "--results", str(results), "--write", str(ro / "lb"))
        one_line_error(code, err, f"cannot write the leaderboard to {ro / 'lb'}", "pass another --write DIR")
    blocked = tmp_path / "blocked"
    (blocked / "overall.md").mkdir(parents=True)  # a directory where a file must go
    code, _, err = cli(capsys, "leaderboard", "--results", str(results), "--write", str(blocked))
    one_line_error(code, err, "cannot write the leaderboard", "overall.md")


# ------------------------------------------------------------------------------------------ 5. pretrain cache


def cache_files(home: Path, method: str, pattern: str) -> list[Path]:
    return sorted((home / "pretrained" / "tiny" / method).glob(pattern))


def test_reference_methods_cache_as_safetensors_and_a_truncated_entry_is_recomputed(
        built_tiny: Any, tmp_path: Path, home: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = tmp_path / "st.sqlite"
    code, _, err = cli(capsys, *run_args(built_tiny.root, results, "finetune,scratch", "0,1"))
    assert code == 0, err
    first = {k: c.query_loss for k, c in cells(results).items()}
    for method in ("finetune", "scratch"):
        (entry,) = cache_files(home, method, "*.safetensors")
        assert cache_files(home, method, "*.pkl") == []
        meta = json.loads(entry.with_suffix(".json").read_text())
        assert (meta["kind"], meta["method"], meta["size"]) == ("safetensors", method, entry.stat().st_size)
    (entry,) = cache_files(home, "finetune", "*.safetensors")
    whole = entry.read_bytes()
    entry.write_bytes(whole[: len(whole) // 2])  # truncated, as by a full disk or a killed copy
    code, _, err = cli(capsys, *run_args(built_tiny.root, results, "finetune,scratch", "0,1", "--force"))
    assert code == 0, err
    warnings = [line for line in err.splitlines() if line.startswith("warning: pretrain cache entry")]
    assert len(warnings) == 1 and str(entry) in warnings[0] and "pretraining it again" in warnings[0], err
    again = cells(results)
    assert all(c.status == "ok" for c in again.values())
    assert {k: c.query_loss for k, c in again.items()} == first  # bit-identical to the first run
    assert entry.read_bytes() == whole  # recomputed, deterministically


SMALL = {"maml": {"meta_iterations": "3", "meta_batch_size": "8", "meta_shots": "1", "support_samples": "16",
                  "query_samples": "16"},
         "multitask": {"pretrain_epochs": "2", "pretrain_batch_size": "1024"}}


@pytest.mark.parametrize("name", ["finetune", "headft", "scratch", "maml", "multitask"])
def test_safetensors_entry_scores_exactly_like_the_pickled_method(built_tiny: Any, tmp_path: Path, name: str) -> None:
    from fsbench.results import CellKey
    from fsbench.runner import RunConfig, evaluate_cells, fold_of, plan, pretrain_method, worker_torch_settings
    from fsbench.store import Store
    from fsbench.suite import get_suite

    suite = get_suite("tiny")
    overrides = SMALL.get(name, {})
    method, _, chash = registry.instantiate(name, overrides)
    job = plan(suite, RunConfig(methods=(name,), suite="tiny", shots=(0, 1, 2), seeds=1, variants=(VARIANT,)),
               {name: (type(method), chash)})[0]
    threads = torch.get_num_threads()
    try:
        worker_torch_settings()
        pretrain_method(method, job, Store(suite, built_tiny.root), "cpu", tmp_path / "d")
        rows = {}
        for kind, ov in (("pickle", None), ("safetensors", overrides)):
            path = tmp_path / kind / "entry.pkl"
            written = pretrain_cache.save(path, method, name=name, config_hash=chash, device="cpu", overrides=ov)
            assert written.suffix == {"pickle": ".pkl", "safetensors": ".safetensors"}[kind]
            keys = [CellKey(name, "tiny", job.env, fold_of(suite, job.variants[0]), job.variants[0].split("/", 1)[1], k, 0)
                    for k in (0, 1, 2)]
            rows[kind] = evaluate_cells(job, keys, str(path), "tiny", str(built_tiny.root))
    finally:
        torch.set_num_threads(threads)
    assert all(r.status == "ok" for r in rows["pickle"] + rows["safetensors"]), rows
    assert [r.query_loss for r in rows["safetensors"]] == [r.query_loss for r in rows["pickle"]]


class _Touch:
    """Unpickling this object creates ``marker``: a stand-in for any code a pickle can run."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.touch, (self.marker,))


def test_pickle_entry_with_a_wrong_checksum_is_never_unpickled(built_tiny: Any, tmp_path: Path, home: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    live = tmp_path / "live-marker"
    pickle.loads(pickle.dumps(_Touch(live)))
    assert live.exists()  # the payload really runs code when unpickled
    marker = tmp_path / "marker"
    payload = pickle.dumps(_Touch(marker))
    results = tmp_path / "pk.sqlite"
    code, _, err = cli(capsys, *run_args(built_tiny.root, results, "example", "0,1"))
    assert code == 0, err
    (entry,) = cache_files(home, "example", "*.pkl")  # no state_dict: the checksummed pickle fallback
    assert json.loads(entry.with_suffix(".json").read_text())["kind"] == "pickle"
    entry.write_bytes(payload)  # the sidecar's sha256 no longer matches
    code, _, err = cli(capsys, *run_args(built_tiny.root, results, "example", "0,1", "--force"))
    assert code == 0, err
    warnings = [line for line in err.splitlines() if line.startswith("warning: pretrain cache entry")]
    assert len(warnings) == 1 and str(entry) in warnings[0] and "checksum file" in warnings[0], err
    assert not marker.exists()
    assert all(c.status == "ok" for c in cells(results).values())
    assert entry.read_bytes() != payload  # recomputed
    # an entry without a checksum file (an older fsbench's, or an interrupted write) is not read either
    entry.write_bytes(payload)
    entry.with_suffix(".json").unlink()
    chash = str(cells(results)[("example", 0)].config_hash)
    with pytest.raises(pretrain_cache.CacheEntryError, match="no checksum file"):
        pretrain_cache.load(entry, name="example", config_hash=chash)
    lines: list[str] = []
    assert not pretrain_cache.usable(entry, name="example", config_hash=chash, warn=lines.append)
    assert len(lines) == 1 and str(entry) in lines[0] and not entry.exists()
    assert not marker.exists()


def test_state_dict_check_catches_a_state_that_does_not_round_trip() -> None:
    from fsbench_methods import FineTuning

    class DropsHeadBias(FineTuning):
        def state_dict(self) -> dict[str, torch.Tensor]:
            state = super().state_dict()
            state["net.head.bias"] = torch.zeros_like(state["net.head.bias"])
            return state

    data = make_check_data()
    for cls, ok in ((FineTuning, True), (DropsHeadBias, False)):
        method = cls(cls.Config())
        method.pretrain(data.ctx)
        if ok:
            check_state_dict(lambda c=cls: c(c.Config()), method, data.supports[0], data.query_obs)
            continue
        with pytest.raises(MethodCheckError, match=r"\[state_dict\] the restored method predicts differently"):
            check_state_dict(lambda c=cls: c(c.Config()), method, data.supports[0], data.query_obs)


def test_cache_entry_of_another_config_is_not_used(tmp_path: Path) -> None:
    from fsbench_methods import Scratch

    data = make_check_data()
    method = Scratch(Scratch.Config())
    method.pretrain(data.ctx)
    path = tmp_path / "e.pkl"
    pretrain_cache.save(path, method, name="scratch", config_hash="a" * 16, device="cpu", overrides={})
    assert pretrain_cache.usable(path, name="scratch", config_hash="a" * 16)
    payload = path.with_suffix(".safetensors")
    whole = payload.read_bytes()
    payload.write_bytes(whole[:-1] + bytes([whole[-1] ^ 1]))  # one flipped bit, same size
    flipped: list[str] = []
    assert not pretrain_cache.usable(path, name="scratch", config_hash="a" * 16, warn=flipped.append)
    assert len(flipped) == 1 and "sha256" in flipped[0] and str(payload) in flipped[0]
    pretrain_cache.save(path, method, name="scratch", config_hash="a" * 16, device="cpu", overrides={})
    lines: list[str] = []
    assert not pretrain_cache.usable(path, name="scratch", config_hash="b" * 16, warn=lines.append)
    assert len(lines) == 1 and "belongs to method 'scratch' config 'aaaaaaaaaaaaaaaa'" in lines[0]
    assert not path.with_suffix(".safetensors").exists() and not path.with_suffix(".json").exists()
    with pytest.raises(pretrain_cache.CacheEntryError, match="no checksum file"):
        pretrain_cache.load(path, name="scratch", config_hash="a" * 16)


def test_the_runner_resumes_an_interrupted_pretraining_and_clears_its_checkpoint(built_tiny: Any, tmp_path: Path) -> None:
    """``pretrain_task`` hands the method a checkpoint directory of the job's own; a checkpoint left there
    by an interrupted pretraining is resumed (here: one written at the cap, so nothing is left to train),
    and once the entry is cached the checkpoint is gone."""
    from fsbench import checkpoint
    from fsbench.runner import RunConfig, plan, pretrain_context, pretrain_task, worker_torch_settings
    from fsbench.store import Store
    from fsbench.suite import get_suite

    suite = get_suite("tiny")
    overrides = {**SMALL["maml"], "meta_eval_interval": 1}
    method, _, chash = registry.instantiate("maml", overrides)
    job = plan(suite, RunConfig(methods=("maml",), suite="tiny", shots=(0, 1), seeds=1, variants=(VARIANT,)),
               {"maml": (type(method), chash)})[0]
    entry = tmp_path / "cache" / "entry.pkl"
    assert pretrain_context(Store(suite, built_tiny.root), job, "cpu", tmp_path / "x").checkpoint_dir is None
    threads = torch.get_num_threads()
    try:
        worker_torch_settings()
        pretrain_task(job, "tiny", str(built_tiny.root), overrides, "cpu", str(entry))
        assert not list(entry.with_suffix(".d").glob("checkpoint*"))  # saved every step, cleared at the end
        whole = pretrain_cache.load(entry, name="maml", config_hash=chash)
        tensors = {f"net.{k}": v for k, v in whole.net.state_dict().items()}
        checkpoint.save(entry.with_suffix(".d"), tensors, {  # "interrupted" with every step done, other losses
            "step": whole.meta_curve.steps, "generator": np.random.default_rng(0).bit_generator.state,
            "has_best": False, "plateau": [1.0, 0, 0],
            "train_losses": [9.0] * whole.meta_curve.steps, "val_steps": [], "val_losses": []})
        pretrain_cache.remove(entry)
        pretrain_task(job, "tiny", str(built_tiny.root), overrides, "cpu", str(entry))
    finally:
        torch.set_num_threads(threads)
    resumed = pretrain_cache.load(entry, name="maml", config_hash=chash)
    assert resumed.meta_curve.train_losses == [9.0] * whole.meta_curve.steps  # it went on from the checkpoint
    assert not list(entry.with_suffix(".d").glob("checkpoint*"))
