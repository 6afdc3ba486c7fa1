"""Tests of ``fsbench run``'s command line: option parsing, user errors, the printed and written leaderboard."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click
import pytest
from cli_helpers import cli

from fsbench.cli.run import _method_config, _shots, leaderboard_path
from fsbench.leaderboard import format_entry
from fsbench.results import ResultsStore

VARIANT = "massinc-200-torsogeom"


def test_help_lists_every_command_without_importing_torch() -> None:
    """``fsbench --help`` imports every command's module for its one-line help; none may import the
    runner (and torch with it) at module level: that took ~3 s per ``--help`` on the 2-core machine."""
    import subprocess
    import sys

    code = ("import sys; from fsbench.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO TORCH')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True).stdout
    assert "run " in out and "gate " in out and "data " in out, out
    assert out.strip().endswith("NO TORCH"), out


def test_the_run_driver_never_imports_torch(built_tiny: Any, tmp_path: Path) -> None:
    """``fsbench run`` (pretraining, adaptation, reward episodes) imports torch only in its workers: the
    driver plans, stores and renders (``import torch`` alone is ~2 s on the 2-core machine, and the
    workers' fork server has imported it already)."""
    import subprocess
    import sys

    args = ["run", "--method", "finetune", "--suite", "tiny", "--variants", "massinc-200-torsogeom", "--shots", "0,1",
            "--seeds", "1", "--episodes", "1", "--root", str(built_tiny.root), "--results", str(tmp_path / "r.sqlite")]
    code = (f"import sys; from fsbench.cli import main\nmain({args!r})\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO TORCH')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path,
                          check=False)
    assert proc.returncode == 0 and "2 cells ok, 0 failed" in proc.stdout, proc.stderr[-3000:]
    assert proc.stdout.strip().endswith("NO TORCH"), proc.stdout[-2000:]


# ------------------------------------------------------------------------------------------ parsing


@pytest.mark.parametrize(("text", "shots"), [
    ("1,10", (1, 10)), ("10,1", (1, 10)), ("0", (0,)), (" 0, 1 ,1,25,", (0, 1, 25)),
    ("0,1,10,25,50", (0, 1, 10, 25, 50)),
])
def test_shots_parsed_sorted_and_deduplicated(text: str, shots: tuple[int, ...]) -> None:
    assert _shots(text) == shots


@pytest.mark.parametrize(("text", "message"), [
    ("1,x", "expected comma-separated integers"), ("1.5", "expected comma-separated integers"),
    (",", "at least one"), ("", "at least one"), ("-1,2", "0 or more"),
])
def test_bad_shots_rejected(text: str, message: str) -> None:
    with pytest.raises(click.BadParameter, match=message):
        _shots(text)


def test_method_config_applies_to_every_method_or_one() -> None:
    methods = ("finetune", "scratch")
    assert _method_config(("adapt_epochs=3",), methods) == {"finetune": {"adapt_epochs": "3"},
                                                           "scratch": {"adapt_epochs": "3"}}
    assert _method_config(("scratch.adapt_lr=0.01",), methods) == {"scratch": {"adapt_lr": "0.01"}}
    assert _method_config(("adapt_epochs=3", "finetune.adapt_epochs=5", "adapt_milestones=0.5,0.9"), methods) == {
        "finetune": {"adapt_epochs": "5", "adapt_milestones": "0.5,0.9"},
        "scratch": {"adapt_epochs": "3", "adapt_milestones": "0.5,0.9"}}
    assert _method_config(("tag=a=b",), ("spy",)) == {"spy": {"tag": "a=b"}}  # the first '=' splits
    assert _method_config((" adapt_lr =1e-4",), ("finetune",)) == {"finetune": {"adapt_lr": "1e-4"}}
    assert _method_config((), methods) == {}


@pytest.mark.parametrize(("item", "message"), [
    ("adapt_epochs", "expected KEY=VALUE or METHOD.KEY=VALUE"), ("=3", "expected KEY=VALUE"),
    ("finetune.=3", "expected KEY=VALUE"), (".adapt_lr=3", "expected KEY=VALUE"),
    ("headft.adapt_lr=0.1", "names method 'headft', which is not in --method"),
])
def test_bad_method_config_rejected(item: str, message: str) -> None:
    with pytest.raises(click.BadParameter, match=message):
        _method_config((item,), ("finetune", "scratch"))


def test_leaderboard_path_is_next_to_the_results() -> None:
    assert leaderboard_path(Path("results/mini.sqlite")) == Path("results/mini.md")
    assert leaderboard_path(Path("out/db")) == Path("out/db.md")
    assert leaderboard_path(Path("out/table.md")) == Path("out/table.md.md")  # never the results file itself


# ------------------------------------------------------------------------------------------ user errors


@pytest.fixture
def empty_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path / "empty-home"))
    return tmp_path


@pytest.mark.parametrize(("extra", "message"), [
    (["--shots", "1,x"], "expected comma-separated integers, got '1,x'"),
    (["--shots=-1,2"], "numbers of shots must be 0 or more"),
    (["--shots", "0,60"], "shots [60] impossible: suite tiny has 60 trajectories per variant"),
    (["--seeds", "0"], "--seeds"),
    (["--method-config", "adapt_epochs"], "expected KEY=VALUE or METHOD.KEY=VALUE, got 'adapt_epochs'"),
    (["--method-config", "scratch.adapt_lr=1"], "names method 'scratch', which is not in --method"),
    (["--method-config", "adapt_epochs=many"],
     "invalid value 'many' for config key 'adapt_epochs' of method 'finetune'"),
    (["--method-config", "adapt_epoch=3"], "Did you mean 'adapt_epochs'"),
    (["--backend", "spark"], "'spark' is not one of 'local', 'ray'"),
])
def test_bad_options_fail_before_any_work(empty_home: Path, capsys: pytest.CaptureFixture[str], extra: list[str],
                                          message: str) -> None:
    results = empty_home / "r.sqlite"
    code, _, err = cli(capsys, "run", "--method", "finetune", "--suite", "tiny", "--results", str(results), *extra)
    assert code == 2
    assert message in err and "Traceback" not in err
    assert not results.exists()


def test_cuda_without_a_gpu_is_an_error(empty_home: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    code, _, err = cli(capsys, "run", "--method", "finetune", "--suite", "tiny", "--device", "cuda",
                       "--results", str(empty_home / "r.sqlite"))
    assert code == 2 and "torch sees no CUDA device" in err


# ------------------------------------------------------------------------------------------ a real run


def _run(capsys: pytest.CaptureFixture[str], root: Path, results: Path, methods: str,
         *extra: str) -> tuple[int, str, str]:
    return cli(capsys, "run", "--method", methods, "--suite", "tiny", "--shots", "1,0", "--seeds", "1", "--variants",
               VARIANT, "--workers", "1", "--results", str(results), "--root", str(root), *extra)


def test_run_prints_and_writes_the_leaderboard(built_tiny: Any, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    results = tmp_path / "out" / "lb.sqlite"
    code, out, err = _run(capsys, built_tiny.root, results, "finetune,scratch", "--method-config", "adapt_epochs=2",
                          "--method-config", "scratch.adapt_lr=0.01")
    assert code == 0, err
    md = tmp_path / "out" / "lb.md"
    table = md.read_text()
    assert out.startswith(table)  # the printed leaderboard is the written one
    assert "4 cells ok, 0 failed, 0 already done" in out and f"leaderboard: {md}" in out
    assert "# fsbench tiny: query loss" in table and "## Hopper" in table and "## Overall (all envs pooled)" in table
    header = next(line for line in table.splitlines() if line.startswith("| method"))
    assert [c.strip() for c in header.strip("|").split("|")] == ["method", "0 shots", "1 shot"]
    rows = [line for line in table.splitlines() if line.startswith(("| finetune", "| scratch"))]
    assert len(rows) == 4  # per env and overall
    with ResultsStore(results, create=False) as store:
        cells = store.cells()
        runs = {r.method: r for r in store.runs()}
    assert {(c.key.method, c.key.shots) for c in cells} == {(m, k) for m in ("finetune", "scratch") for k in (0, 1)}
    for c in cells:  # one cell per entry: std 0, n 1
        assert c.query_loss is not None
        entry = format_entry(c.query_loss, 0.0, 1)
        assert any(line.startswith(f"| {c.key.method} ") and entry in line for line in rows), (c.key, entry)
    # the overrides reached the methods and their config hashes
    assert runs["finetune"].method_config["adapt_epochs"] == 2 and runs["finetune"].method_config["adapt_lr"] == 1e-3
    assert runs["scratch"].method_config["adapt_epochs"] == 2 and runs["scratch"].method_config["adapt_lr"] == 0.01

    # a rerun of one method skips its cells and shows only that method
    code, out, _ = _run(capsys, built_tiny.root, results, "finetune", "--method-config", "adapt_epochs=2")
    assert code == 0 and "0 cells ok, 0 failed, 2 already done" in out
    assert "| finetune" in out and "| scratch" not in out
    # other hyperparameters are other cells
    code, out, _ = _run(capsys, built_tiny.root, results, "finetune", "--method-config", "adapt_epochs=1")
    assert code == 0 and "2 cells ok, 0 failed, 0 already done" in out
    assert "| finetune@" in out  # two configurations of one method are labelled by config hash


def test_results_file_named_md_is_not_overwritten(built_tiny: Any, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    results = tmp_path / "table.md"
    code, _, err = _run(capsys, built_tiny.root, results, "finetune", "--shots", "0")
    assert code == 0, err
    with ResultsStore(results, create=False) as store:  # still the results database
        assert [c.key.shots for c in store.cells()] == [0]
    assert (tmp_path / "table.md.md").read_text().startswith("# fsbench tiny")
