"""Tests of ``fsbench report``, ``fsbench compare`` and the per-cell files on a real store: the tiny suite
run by ``fsbench run`` with three reference methods (real MuJoCo, real adaptation, real SQLite).

The figures are checked for what they are (PNG magic bytes, parseable SVG) and for what they show:
the numbers read back from their Axes must equal the report's tables.
"""

from __future__ import annotations

import csv
import json
import shutil
import sqlite3
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_helpers import cli

from fsbench.cli import main
from fsbench.leaderboard import format_interval
from fsbench.report import load_results
from fsbench.results import SCHEMA_VERSION, ResultsStore
from fsbench.runner import random_policy_return, reward_seed
from fsbench.stats import Bootstrap
from fsbench.store import Store
from fsbench.suite import get_suite
from fsbench.tasks import TaskKey, query_indices

METHODS = "scratch,finetune,headft"
SHOTS = (0, 1, 5)
REPS = "300"
VARIANTS = ("massinc-200-torsogeom", "frictiondec-50-footgeom")


@pytest.fixture(scope="module")
def store_path(built_tiny: Any, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``fsbench run`` on all tiny variants, 3 methods x shots 0/1/5 x 2 seeds, one reward block per cell."""
    path = tmp_path_factory.mktemp("report") / "tiny.sqlite"
    code = _main("run", "--method", METHODS, "--suite", "tiny", "--shots", ",".join(map(str, SHOTS)),
                         "--seeds", "2", "--episodes", "1", "--workers", "2", "--results", str(path),
                         "--variants", ",".join(VARIANTS),
                         "--root", str(built_tiny.root), "--method-config", "adapt_epochs=3")
    assert code == 0
    return path


def _main(*args: str) -> int:
    """``fsbench ARGS`` in this process, for module fixtures (no capsys there): the exit code."""
    try:
        main(list(args))
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 1
    return 0


def test_cells_carry_trajectory_losses(store_path: Path, built_tiny: Any) -> None:
    suite = get_suite("tiny")
    data = Store(suite, str(built_tiny.root))
    with ResultsStore(store_path, create=False) as store:
        cells = store.cells(status="ok")
    assert len(cells) == 3 * len(VARIANTS) * len(SHOTS) * 2
    for c in cells:
        unit = suite.unit(f"{c.key.env}/{c.key.variant}")
        traj = data.load_trajectories(unit)
        query = traj[query_indices(TaskKey("tiny", unit.key, c.key.shots, c.key.seed), len(traj))]
        _, q_act = query.flat()
        assert c.trajectory_losses is not None and len(c.trajectory_losses) == len(traj) - c.key.shots
        assert c.query_loss == pytest.approx(float(np.mean(c.trajectory_losses)), rel=1e-12)
        # the zero-action floor is computable from the query actions alone: exactly the stored value
        assert c.zero_action_loss == float(np.mean(q_act.astype(np.float64) ** 2))
        assert np.allclose(c.trajectory_zero_losses, (q_act.astype(np.float64) ** 2).reshape(len(query), -1).mean(1))
        assert c.random_reward is not None and c.normalized_return is not None
    # the random-policy floor is one number per (variant, seed), identical for every method, and reproducible
    floors = {(c.key.variant, c.key.seed): c.random_reward for c in cells}
    assert len({(c.key.variant, c.key.seed, c.random_reward) for c in cells}) == len(floors)
    c = cells[0]
    unit = suite.unit(f"{c.key.env}/{c.key.variant}")
    from fsbench.builder import unit_env_factory

    make = unit_env_factory(unit)
    env = make()
    again = random_policy_return(make, env.action_space, 1, suite.evaluation.steps,
                                 reward_seed("tiny", unit.key, c.key.seed))
    env.close()
    assert again == c.random_reward


def test_run_leaderboard_has_provenance_header(store_path: Path) -> None:
    text = store_path.with_suffix(".md").read_text()
    assert "- Results produced by: `" in text and "- fsbench commit: " in text
    assert "- Dataset manifest hash: `" in text and "Rendered: " in text


@pytest.fixture(scope="module")
def report_dir(store_path: Path) -> Path:
    out = store_path.parent / "report"
    assert _main("report", str(store_path), "--out", str(out), "--reps", REPS) == 0
    return out


def test_report_files(report_dir: Path, store_path: Path) -> None:
    for name in ("loss_vs_shots", "per_category", "scatter_vs_finetune"):
        assert (report_dir / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        root = ET.parse(report_dir / f"{name}.svg").getroot()
        assert root.tag.endswith("svg")
    md = (report_dir / "report.md").read_text()
    assert "![loss_vs_shots](loss_vs_shots.png)" in md and "## The paper's findings, measured" in md
    assert "`ft_beats_scratch_high_shots`" in md and "`fsbench report " in md
    # every cell has per-trajectory losses, so no caveat; returns (one per cell) are seed-level by design
    assert "no per-trajectory losses" not in md and "resampled at the seed level" in md
    cells = json.loads((report_dir / "cells.json").read_text())
    assert cells["schema_version"] == SCHEMA_VERSION and cells["lower_is_better"]["query_loss"] is True
    assert cells["lower_is_better"]["normalized_return"] is False
    run = cells["provenance"]["runs"][0]
    assert run["command"] and run["git_commit"] is not None and run["manifest_hash"] and run["package_versions"]
    with ResultsStore(store_path, create=False) as store:
        n = store.count()
    assert len(cells["cells"]) == n and len(cells["cells"][0]["trajectory_losses"]) > 1
    with (report_dir / "cells.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == n and json.loads(rows[0]["trajectory_losses"]) == cells["cells"][0]["trajectory_losses"]
    assert float(rows[0]["normalized_query_loss"]) == pytest.approx(
        float(rows[0]["query_loss"]) / float(rows[0]["zero_action_loss"]))


def test_plotted_values_equal_the_tables(report_dir: Path) -> None:
    stats = json.loads((report_dir / "stats.json").read_text())
    table = {(e["method"], e["env"], e["shots"], e["metric"]): e for e in stats["estimates"] if e["statistic"] == "mean"}
    figures = json.loads((report_dir / "figures.json").read_text())
    md = (report_dir / "report.md").read_text()
    [hopper, overall] = figures["loss_vs_shots"]["axes"]
    assert hopper["yscale"] == "log" and hopper["xticklabels"] == [str(k) for k in SHOTS]
    for panel, env, metric in ((hopper, "Hopper", "query_loss"), (overall, "overall", "normalized_query_loss")):
        assert {ln["label"] for ln in panel["lines"]} == set(METHODS.split(","))
        for line in panel["lines"]:
            expected = [table[(line["label"], env, k, metric)] for k in SHOTS]
            assert line["y"] == [e["value"] for e in expected]  # exactly what the table shows
            band = figures["loss_vs_shots"]["bands"][f"{env}/{metric}"][line["label"]]
            assert band["low"] == [e["low"] for e in expected] and band["high"] == [e["high"] for e in expected]
            for e in expected:
                assert format_interval(e["value"], e["low"], e["high"]) in md
    dots = figures["scatter_vs_finetune"]["dots"]["scratch"]
    cells, _, _ = load_results(report_dir / "cells.json")
    by = {(c.key.method, c.key.variant, c.key.shots, c.key.seed): c.query_loss for c in cells}
    for d in dots:
        assert d["x"] == pytest.approx(np.mean([by[("finetune", d["variant"], d["shots"], s)] for s in (0, 1)]))
        assert d["y"] == pytest.approx(np.mean([by[("scratch", d["variant"], d["shots"], s)] for s in (0, 1)]))


def test_report_is_reproducible_and_reads_cells_json(report_dir: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """The cells.json alone reproduces every statistic: same intervals, same claims."""
    code, _, err = cli(capsys, "report", str(report_dir / "cells.json"), "--out", str(tmp_path), "--reps", REPS,
                       "--no-figures")
    assert code == 0, err
    a = json.loads((report_dir / "stats.json").read_text())
    b = json.loads((tmp_path / "stats.json").read_text())
    assert a == b
    assert not (tmp_path / "loss_vs_shots.png").exists()


def test_headft_equals_finetune_at_0_shots(report_dir: Path) -> None:
    """A claim decided on real cells: Head-FT and FT share the pretrained network, so at 0 shots they tie."""
    claims = {c["id"]: c for c in json.loads((report_dir / "stats.json").read_text())["claims"]}
    assert claims["headft_equals_ft_0_shot"]["verdict"] == "holds"
    assert claims["maml_beats_ft_1_shot"]["verdict"] == "not measured"  # no maml in this store


def test_leaderboard_write_has_cell_files(store_path: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = cli(capsys, "leaderboard", "--results", str(store_path), "--write", str(tmp_path))
    assert code == 0, err
    data = json.loads((tmp_path / "cells.json").read_text())
    assert data["schema_version"] == SCHEMA_VERSION and data["provenance"]["header"][0].startswith("Results produced")
    assert (tmp_path / "cells.csv").is_file()
    readme = (tmp_path / "README.md").read_text()
    assert "Normalised query loss" in readme and "IQM [95 % bootstrap CI]" in readme
    # a report into the same directory appends the findings to the leaderboard README, once
    for _ in range(2):
        assert cli(capsys, "report", str(store_path), "--out", str(tmp_path), "--reps", REPS, "--no-figures")[0] == 0
    readme = (tmp_path / "README.md").read_text()
    assert readme.count("## The paper's findings, measured") == 1 and "`headft_equals_ft_0_shot`" in readme
    assert readme.index("IQM [95 % bootstrap CI]") < readme.index("## The paper's findings")


# ------------------------------------------------------------------------------------------ compare


def _worsen(path: Path, method: str, factor: float) -> None:
    """Scale one method's losses (cell and per-trajectory) in place: a store where that method got worse."""
    conn = sqlite3.connect(path)
    rows = conn.execute("SELECT id, query_loss, trajectory_losses FROM cells WHERE method = ? AND status = 'ok'",
                        (method,)).fetchall()
    for cid, loss, traj in rows:
        scaled = json.dumps([v * factor for v in json.loads(traj)])
        conn.execute("UPDATE cells SET query_loss = ?, trajectory_losses = ? WHERE id = ?", (loss * factor, scaled, cid))
    conn.commit()
    conn.close()


def test_compare_identical_copy_passes(store_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    copy = tmp_path / "copy.sqlite"
    shutil.copy(store_path, copy)
    code, out, err = cli(capsys, "compare", str(store_path), str(copy), "--method", "finetune", "--reps", REPS)
    assert code == 0, err
    assert "0 worse beyond their interval" in out and "| finetune" in out
    assert "1.00 [1.00, 1.00]" in out  # the ratio of identical cells


def test_compare_worse_method_fails(store_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    worse = tmp_path / "worse.sqlite"
    shutil.copy(store_path, worse)
    _worsen(worse, "scratch", 1.3)
    code, out, err = cli(capsys, "compare", str(store_path), str(worse), "--method", "scratch", "--reps", REPS)
    assert code == 1
    assert "worse: scratch Hopper" in err and "WORSE" in out
    # a method that did not change passes even though another one got worse
    code, out, _ = cli(capsys, "compare", str(store_path), str(worse), "--method", "finetune", "--reps", REPS)
    assert code == 0
    # the JSON form says the same per comparison
    code, out, _ = cli(capsys, "compare", str(store_path), str(worse), "--method", "scratch", "--reps", REPS,
                       "--format", "json")
    data = json.loads(out)
    assert code == 1 and all(c["worse"] for c in data["comparisons"] if c["shots"] > 0)


def test_compare_scores_json(store_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    worse = tmp_path / "worse.sqlite"
    shutil.copy(store_path, worse)
    _worsen(worse, "finetune", 2.0)
    for src, out_dir in ((store_path, tmp_path / "a"), (worse, tmp_path / "b")):
        assert cli(capsys, "leaderboard", "--results", str(src), "--write", str(out_dir))[0] == 0
    code, out, _ = cli(capsys, "compare", str(tmp_path / "a" / "scores.json"), str(tmp_path / "a" / "scores.json"))
    assert code == 0 and "resampled: seeds" in out
    code, out, _ = cli(capsys, "compare", str(tmp_path / "a" / "scores.json"), str(tmp_path / "b" / "scores.json"),
                       "--method", "finetune")
    assert code == 1
    code, _, err = cli(capsys, "compare", str(store_path), str(tmp_path / "a" / "scores.json"))
    assert code == 2 and "cannot pair" in err


def test_compare_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str], store_path: Path) -> None:
    bogus = tmp_path / "bogus.json"
    bogus.write_text("[1, 2]")
    code, _, err = cli(capsys, "compare", str(store_path), str(bogus))
    assert code == 2 and "bogus.json" in err and "cells/scores JSON" in err
    code, _, err = cli(capsys, "compare", str(store_path), str(tmp_path / "missing.sqlite"))
    assert code == 2 and "missing.sqlite" in err
    code, _, err = cli(capsys, "compare", str(store_path), str(store_path), "--method", "nope")
    assert code == 2 and "'nope' is not in both" in err


def test_bootstrap_on_real_cells_is_trajectory_level(store_path: Path) -> None:
    with ResultsStore(store_path, create=False) as store:
        boot = Bootstrap(store.cells(), reps=200)
    e = boot.estimate("finetune", 5, "query_loss", "mean", "Hopper")
    assert e is not None and e.level == "seeds+trajectories" and e.n_cells == 2 * len(VARIANTS) and e.low <= e.value <= e.high
