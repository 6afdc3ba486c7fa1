"""Tests of leaderboard aggregation (numbers worked out by hand), rendering and the CLI command.

The synthetic cells are small enough that every mean and std below can be checked with pencil and paper.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import replace
from pathlib import Path

import pytest
from click.testing import CliRunner

from fsbench.cli import cli, main
from fsbench.errors import DataError
from fsbench.leaderboard import (
    OVERALL,
    aggregate,
    format_entry,
    load_reference_scores,
    reference_scores,
    render_csv,
    render_json,
    render_markdown,
    write_leaderboards,
)
from fsbench.results import CellKey, CellResult, ResultsStore, RunRecord


def cell(
    method: str,
    env: str,
    shots: int,
    seed: int,
    variant: str,
    loss: float,
    nreward: float | None = None,
    status: str = "ok",
    chash: str = "h1",
    run_id: str = "r1",
) -> CellResult:
    key = CellKey(method, "tiny", env, "mass", variant, shots, seed)
    if status == "error":
        return CellResult(key, "error", run_id, error="boom", config_hash=chash)
    return CellResult(
        key,
        "ok",
        run_id,
        query_loss=loss,
        adapt_time_s=0.1,
        reward=None if nreward is None else nreward * 100,
        target_reward=None if nreward is None else 100.0,
        normalized_reward=nreward,
        config_hash=chash,
    )


# Hopper/A/1 shot: seed 0 -> 1, 3; seed 1 -> 2, 6.   mean 3, pop std sqrt(14/4) = 1.8708
# Walker2d/A/1 shot: seed 0 -> 5.                      mean 5, std 0
# overall/A/1 shot: 1, 3, 2, 6, 5                      mean 3.4, pop std sqrt(17.2/5) = 1.8547
# per-seed means: Hopper 2, 4 (mean 3, std 1); overall seed 0 (1+3+5)/3 = 3, seed 1 = 4 (mean 3.5, std 0.5)
# B/Hopper/10 shots: 0.5, 0.7 with normalized rewards 0.8, 0.6
CELLS = [
    cell("A", "Hopper", 1, 0, "v1", 1.0),
    cell("A", "Hopper", 1, 0, "v2", 3.0),
    cell("A", "Hopper", 1, 1, "v1", 2.0),
    cell("A", "Hopper", 1, 1, "v2", 6.0),
    cell("A", "Walker2d", 1, 0, "w1", 5.0),
    cell("B", "Hopper", 10, 0, "v1", 0.5, nreward=0.8),
    cell("B", "Hopper", 10, 1, "v1", 0.7, nreward=0.6),
    cell("B", "Hopper", 10, 2, "v1", 99.0, status="error"),
]


def row(rows: list[dict], method: str, env: str, shots: int, metric: str = "query_loss") -> dict:
    [r] = [r for r in rows if (r["method"], r["env"], r["shots"], r["metric"]) == (method, env, shots, metric)]
    return r


def test_aggregate_numbers_by_hand() -> None:
    rows = aggregate(CELLS)
    hop = row(rows, "A", "Hopper", 1)
    assert hop["mean"] == pytest.approx(3.0) and hop["std"] == pytest.approx(math.sqrt(3.5)) and hop["n"] == 4
    assert hop["seeds"] == [0, 1] and hop["seed_means"] == pytest.approx([2.0, 4.0])
    walker = row(rows, "A", "Walker2d", 1)
    assert (walker["mean"], walker["std"], walker["n"]) == (5.0, 0.0, 1)
    overall = row(rows, "A", OVERALL, 1)
    assert overall["mean"] == pytest.approx(3.4) and overall["std"] == pytest.approx(math.sqrt(3.44))
    assert overall["n"] == 5 and overall["seed_means"] == pytest.approx([3.0, 4.0])
    b = row(rows, "B", "Hopper", 10)  # the error cell (loss 99) is left out
    assert b["mean"] == pytest.approx(0.6) and b["std"] == pytest.approx(0.1) and b["n"] == 2
    br = row(rows, "B", "Hopper", 10, "normalized_reward")
    assert br["mean"] == pytest.approx(0.7) and br["std"] == pytest.approx(0.1) and br["n"] == 2
    assert not [r for r in rows if r["method"] == "A" and r["metric"] == "normalized_reward"]
    assert len(rows) == 5 + 2  # A: Hopper, Walker2d, overall; B: Hopper, overall; B rewards: Hopper, overall


def test_reference_scores_spread_over_seeds() -> None:
    scores = reference_scores(CELLS)
    hop = scores["A/Hopper/1"]
    assert hop["mean"] == pytest.approx(3.0) and hop["std"] == pytest.approx(1.0)
    assert hop["n_seeds"] == 2 and hop["n_cells"] == 4 and "normalized_reward" not in hop
    overall = scores["A/overall/1"]
    assert overall["mean"] == pytest.approx(3.5) and overall["std"] == pytest.approx(0.5) and overall["n_seeds"] == 2
    b = scores["B/Hopper/10"]
    assert b["mean"] == pytest.approx(0.6) and b["std"] == pytest.approx(0.1) and b["n_seeds"] == 2
    assert b["normalized_reward"]["mean"] == pytest.approx(0.7) and b["normalized_reward"]["n_seeds"] == 2
    assert set(scores) == {"A/Hopper/1", "A/Walker2d/1", "A/overall/1", "B/Hopper/10", "B/overall/10"}


@pytest.mark.parametrize(
    ("mean", "std", "n", "text"),
    [
        (0.012341, 0.000562, 36, "0.01234 ± 0.00056 (36)"),
        (3.0, math.sqrt(3.5), 4, "3.000 ± 1.871 (4)"),
        (1234.56, 12.3, 3, "1235 ± 12 (3)"),
        (123456.0, 7.0, 2, "123456 ± 7 (2)"),
        (0.0, 0.0, 1, "0.000 ± 0.000 (1)"),
        (-0.5, 0.25, 2, "-0.5000 ± 0.2500 (2)"),
    ],
)
def test_format_entry(mean: float, std: float, n: int, text: str) -> None:
    assert format_entry(mean, std, n) == text


def test_markdown_contents() -> None:
    md = render_markdown(CELLS, title="My board", header_lines=["Command: `fsbench run x`", "Commit: abc"])
    assert md.startswith("# My board\n")
    assert "- Command: `fsbench run x`" in md and "- Commit: abc" in md
    assert "do not edit by hand" in md and "1 cell(s) with status error are not included." in md
    assert md.index("## Hopper") < md.index("## Walker2d") < md.index("## Overall")
    hopper = md[md.index("## Hopper") : md.index("## Walker2d")]
    assert "| method" in hopper and "1 shot" in hopper and "10 shots" in hopper
    assert "3.000 ± 1.871 (4)" in hopper and "0.6000 ± 0.1000 (2)" in hopper
    assert "Normalized reward" in hopper and "0.7000 ± 0.1000 (2)" in hopper
    walker = md[md.index("## Walker2d") : md.index("## Overall")]
    assert "5.000 ± 0.000 (1)" in walker and "Normalized reward" not in walker
    overall = md[md.index("## Overall") :]
    assert "3.400 ± 1.855 (5)" in overall
    # B has no 1-shot cells: the table shows a dash there
    b_line = next(line for line in hopper.splitlines() if line.startswith("| B"))
    assert "—" in b_line


def test_csv_and_json() -> None:
    rows = list(csv.DictReader(io.StringIO(render_csv(CELLS))))
    assert len(rows) == 7
    r = next(r for r in rows if (r["method"], r["env"], r["shots"], r["metric"]) == ("A", "Hopper", "1", "query_loss"))
    assert float(r["mean"]) == pytest.approx(3.0) and r["n"] == "4" and r["seeds"] == "0;1"
    data = json.loads(render_json(CELLS))
    assert data == json.loads(json.dumps(aggregate(CELLS)))


def test_two_configs_of_one_method_are_labelled() -> None:
    cells = [
        cell("A", "Hopper", 1, 0, "v1", 1.0, chash="aaaaaaaaaaaa"),
        cell("A", "Hopper", 1, 0, "v1", 2.0, chash="bbbbbbbbbbbb"),
    ]
    labels = {r["method"] for r in aggregate(cells)}
    assert labels == {"A@aaaaaaaa", "A@bbbbbbbb"}


def test_write_leaderboards(tmp_path: Path) -> None:
    paths = write_leaderboards(CELLS, tmp_path / "lb", ["Command: `fsbench run x`"])
    names = sorted(p.name for p in paths)
    assert names == ["Hopper.md", "README.md", "Walker2d.md", "overall.md", "scores.json"]
    hopper = (tmp_path / "lb" / "Hopper.md").read_text()
    assert hopper.startswith("# fsbench leaderboard: Hopper") and "- Command: `fsbench run x`" in hopper
    assert "3.000 ± 1.871 (4)" in hopper and "## Walker2d" not in hopper
    assert "3.400 ± 1.855 (5)" in (tmp_path / "lb" / "overall.md").read_text()
    assert load_reference_scores(tmp_path / "lb" / "scores.json") == json.loads(json.dumps(reference_scores(CELLS)))
    header = json.loads((tmp_path / "lb" / "scores.json").read_text())["header"]
    assert header == ["Command: `fsbench run x`"]


def test_load_reference_scores_errors(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not found"):
        load_reference_scores(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("[1, 2]")
    with pytest.raises(DataError, match="not an fsbench scores file"):
        load_reference_scores(tmp_path / "bad.json")


# -- CLI ---------------------------------------------------------------------------------------


@pytest.fixture
def results_db(tmp_path: Path) -> Path:
    path = tmp_path / "results.sqlite"
    with ResultsStore(path) as store:
        for method in ("A", "B"):
            store.start_run(
                RunRecord(
                    run_id=f"r-{method}",
                    fsbench_version="0.1.0",
                    git_commit="deadbeef",
                    method=method,
                    method_config={},
                    config_hash="h1",
                    suite="tiny",
                    manifest_hash="manifest123",
                    command=f"fsbench run --method {method} --suite tiny",
                    started_at="2024-05-01T10:00:00+00:00",
                )
            )
        for c in CELLS:
            store.record(replace(c, run_id=f"r-{c.key.method}"))
    return path


def test_cli_markdown(results_db: Path) -> None:
    res = CliRunner().invoke(cli, ["leaderboard", "--results", str(results_db)])
    assert res.exit_code == 0, res.output
    assert "3.000 ± 1.871 (4)" in res.output and "3.400 ± 1.855 (5)" in res.output
    assert (
        "`fsbench run --method A --suite tiny`" in res.output and "`fsbench run --method B --suite tiny`" in res.output
    )
    assert "deadbeef" in res.output and "manifest123" in res.output


def test_cli_method_filter_and_formats(results_db: Path) -> None:
    res = CliRunner().invoke(cli, ["leaderboard", "--results", str(results_db), "--method", "A", "--format", "json"])
    assert res.exit_code == 0, res.output
    assert {r["method"] for r in json.loads(res.output)} == {"A"}
    res = CliRunner().invoke(cli, ["leaderboard", "--results", str(results_db), "--format", "csv"])
    assert res.exit_code == 0 and res.output.startswith("method,env,shots,metric,mean,std,n")
    res = CliRunner().invoke(cli, ["leaderboard", "--results", str(results_db), "--method", "A"])
    assert "--method B" not in res.output  # only the runs behind the shown cells are cited


def test_cli_write(results_db: Path, tmp_path: Path) -> None:
    out = tmp_path / "boards"
    res = CliRunner().invoke(cli, ["leaderboard", "--results", str(results_db), "--write", str(out)])
    assert res.exit_code == 0, res.output
    hopper = (out / "Hopper.md").read_text()
    assert "Results produced by: `fsbench run --method A --suite tiny`" in hopper
    assert "fsbench commit: `deadbeef`" in hopper and "Dataset manifest hash: `manifest123`" in hopper
    assert "Rendered: " in hopper and (out / "scores.json").is_file() and (out / "overall.md").is_file()
    assert f"by `fsbench leaderboard --results {results_db} --write {out}`" in hopper  # the exact command


def test_cli_write_cites_per_env_runs(results_db: Path, tmp_path: Path) -> None:
    """An env's file cites only the runs that produced that env's cells; overall cites them all."""
    store = ResultsStore(results_db)
    with store:
        by_env = {(c.key.env, c.run_id) for c in store.cells()}
        runs = {r.run_id: r.command for r in store.runs()}
    out = tmp_path / "boards"
    assert CliRunner().invoke(cli, ["leaderboard", "--results", str(results_db), "--write", str(out)]).exit_code == 0
    overall = (out / "overall.md").read_text()
    for env in {e for e, _ in by_env}:
        text = (out / f"{env}.md").read_text()
        for run_id, command in runs.items():
            cited = f"Results produced by: `{command}`" in text
            assert cited == ((env, run_id) in by_env), (env, command)
            assert f"`{command}`" in overall


def test_cli_missing_results(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "missing.sqlite"
    res = CliRunner().invoke(cli, ["leaderboard", "--results", str(missing)])
    assert isinstance(res.exception, DataError) and "missing.sqlite" in str(res.exception)
    assert not missing.exists()
    with pytest.raises(SystemExit) as info:
        main(["leaderboard", "--results", str(missing)])
    assert info.value.code == 2
    assert "results file not found" in capsys.readouterr().err


def test_cli_unknown_method(results_db: Path) -> None:
    res = CliRunner().invoke(cli, ["leaderboard", "--results", str(results_db), "--method", "Z"])
    assert res.exception is not None and "unknown method" in str(res.exception)


def test_cli_corrupt_results(tmp_path: Path) -> None:
    bad = tmp_path / "bad.sqlite"
    bad.write_text("hello\n" * 200)
    res = CliRunner().invoke(cli, ["leaderboard", "--results", str(bad)])
    assert isinstance(res.exception, DataError) and "not an fsbench results database" in str(res.exception)
