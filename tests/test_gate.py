"""The regression gate: profiles, the tolerance rule, and that it catches real regressions.

The end-to-end tests record a reference of a reduced CI profile (2 tiny variants, shots 0 and 1,
seeds 0 and 1) in a temp dir, then check (a) an honest rerun passes, (b) Fine-Tuning with a random
Glorot initialisation and (c) Fine-Tuning adapted with two gradient steps fail it, naming the cells,
and (d) a run on different data fails the dataset check. The broken methods are a third-party
plugin (``tests/plugins/gate``) compared against ``finetune``'s reference through ``method_map``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from click.testing import CliRunner

from fsbench import gate, registry
from fsbench.cli import cli
from fsbench.errors import FsbenchError, UnknownNameError
from fsbench.gate import (
    CellCheck,
    Profile,
    Reference,
    compare,
    data_fingerprint,
    load_profile,
    load_reference,
    record_reference,
    run_profile,
)
from fsbench.results import CellKey, CellResult

REPO = Path(__file__).resolve().parents[1]
GATE_PLUGIN = Path(__file__).parent / "plugins" / "gate"
SMALL_VARIANTS = ("Hopper/massinc-200-torsogeom", "Hopper/lengthdec-50-footgeom")


# ------------------------------------------------------------------------------------------ unit tests


def _cell(method: str, shots: int, seed: int, loss: float | None, variant: str = "v1", status: str = "ok",
          env: str = "Hopper", error: str | None = None) -> CellResult:
    return CellResult(key=CellKey(method, "tiny", env, "mass", variant, shots, seed), status=status,  # type: ignore[arg-type]
                      run_id="r", query_loss=loss, error=error, config_hash="h")


def _ref(**entries: tuple[float, ...]) -> Reference:
    """A reference from per-seed means: ``_ref(**{"m/Hopper/1": (1.0, 1.2)})``."""
    import numpy as np

    scores = {}
    for key, means in entries.items():
        arr = np.asarray(means)
        scores[key] = {"mean": float(arr.mean()), "std": float(arr.std()), "n_seeds": len(means),
                       "n_cells": len(means), "seeds": list(range(len(means))), "seed_means": list(means)}
    return Reference(scores=scores)


def test_tolerance_formula_uses_seed_std_and_relative_floor() -> None:
    assert gate.allowed_increase(1.0, 0.1, 3.0) == pytest.approx(0.3)          # spread dominates
    assert gate.allowed_increase(1.0, 0.0, 3.0) == pytest.approx(3 * 0.02)     # zero spread: the floor
    assert gate.allowed_increase(1.0, 0.001, 2.0, floor=0.0) == pytest.approx(0.002)
    ref = _ref(**{"m/Hopper/1": (1.0, 1.0)})                                    # std 0 -> allowed 0.06
    ok = compare([_cell("m", 1, 0, 1.05), _cell("m", 1, 1, 1.05)], ref)
    assert ok.passed and ok.checks[0].status == "pass"
    bad = compare([_cell("m", 1, 0, 1.07), _cell("m", 1, 1, 1.07)], ref)
    assert not bad.passed
    (c,) = bad.failures
    assert c.status == "regressed" and c.delta == pytest.approx(0.07) and c.relative == pytest.approx(0.07)
    text = bad.render()
    assert "FAIL m Hopper 1-shot: query loss 1.07 vs reference 1 (+0.07, +7.0%); allowed up to 1.06" in text
    assert text.splitlines()[-1].startswith("GATE FAIL: 1 of 1 reference cell(s) regressed: m Hopper 1-shot")
    # a larger k lets it through; better-than-band is reported, not failed
    assert compare([_cell("m", 1, 0, 1.07), _cell("m", 1, 1, 1.07)], ref, tolerance=4).passed
    better = compare([_cell("m", 1, 0, 0.5), _cell("m", 1, 1, 0.5)], ref)
    assert better.passed and better.checks[0].status == "improved" and "re-recording" in better.render()


def test_missing_incomplete_and_errored_cells_fail() -> None:
    ref = _ref(**{"m/Hopper/0": (1.0, 1.0), "m/Hopper/1": (0.5, 0.5), "m/overall/1": (0.5, 0.5)})
    only_one_seed = [_cell("m", 1, 0, 0.5)]
    report = compare(only_one_seed, ref)
    status = {(c.method, c.shots): c.status for c in report.checks}
    assert status == {("m", 0): "missing", ("m", 1): "incomplete"}            # overall entries are not gated
    assert "over seeds [0], the reference has 2 over seeds [0, 1]" in report.render()
    errored = [_cell("m", 1, 0, 0.5), _cell("m", 1, 1, None, status="error", error="Traceback\nValueError: boom")]
    text = compare(errored, ref).render()
    assert "1 cell(s) failed with an error, e.g. v1 seed 1: ValueError: boom" in text
    skipped = compare(only_one_seed, ref, missing="skip")
    assert [c.status for c in skipped.checks] == ["incomplete"] and skipped.skipped == ["m Hopper 0-shot"]
    assert not compare([], ref, missing="skip").passed                       # nothing compared never passes


def test_method_map_compares_a_run_against_another_methods_reference() -> None:
    ref = _ref(**{"finetune/Hopper/1": (1.0, 1.0)})
    cells = [_cell("mine", 1, 0, 2.0), _cell("mine", 1, 1, 2.0)]
    report = compare(cells, ref, method_map={"mine": "finetune"})
    assert [c.label for c in report.failures] == ["mine (vs finetune) Hopper 1-shot"]
    with pytest.raises(ValueError, match="maps onto"):
        compare([*cells, _cell("finetune", 1, 0, 1.0)], ref, method_map={"mine": "finetune"})


def test_profiles_parse_and_the_ci_profile_is_the_documented_grid() -> None:
    ci, tiny = load_profile("ci"), load_profile("tiny")
    assert {"ci", "tiny"} <= set(gate.available_profiles())
    assert (ci.suite, ci.methods, ci.shots, ci.seeds, ci.episodes) == ("mini", ("finetune", "scratch"), (0, 1, 3), 3, 0)
    assert (tiny.suite, tiny.methods, tiny.shots, tiny.seeds, tiny.episodes) == ("tiny", ("finetune", "scratch"), (0, 1, 10), 3, 0)
    from fsbench.suite import get_suite

    mini = {v.key: v for v in get_suite("mini").variants}
    assert set(ci.variants or ()) <= set(mini) and ci.envs == ("Hopper",)  # a subset of the mini grid
    assert {mini[k].category for k in ci.variants or ()} == {"mass", "joint", "friction"}
    assert set(tiny.variants or ()) == {v.key for v in get_suite("tiny").variants}  # all 4 tiny variants
    assert Profile.from_dict(ci.to_dict()) == ci and Profile.from_dict(tiny.to_dict()) == tiny
    assert Profile.from_dict({"suite": "tiny", "methods": ["scratch"], "shots": [1], "seeds": [0, 1]}, "x").seeds == 2
    with pytest.raises(FsbenchError, match="unknown key"):
        Profile.from_dict({"suite": "tiny", "methods": ["scratch"], "shots": [1], "seeds": 1, "seed": 3}, "x")
    with pytest.raises(FsbenchError, match="0..N-1"):
        Profile.from_dict({"suite": "tiny", "methods": ["scratch"], "shots": [1], "seeds": [1, 2]}, "x")
    with pytest.raises(FsbenchError, match="not in methods"):
        Profile.from_dict({"suite": "tiny", "methods": ["scratch"], "shots": [1], "seeds": 1,
                           "method_config": {"finetune": {"adapt_epochs": 2}}}, "x")
    with pytest.raises(UnknownNameError, match="Did you mean 'ci'"):
        load_profile("cj")


def test_committed_ci_reference_matches_the_ci_profile() -> None:
    """``leaderboards/ci/reference.json`` must be re-recorded whenever the ci profile changes."""
    ref = load_reference(REPO / "leaderboards" / "ci" / "reference.json")
    ci = load_profile("ci")
    assert ref.profile == ci.to_dict(), "re-record: fsbench gate record --profile ci --out leaderboards/ci/reference.json"
    expected = {f"{m}/{e}/{k}" for m in ci.methods for e in (ci.envs or ("Hopper",)) for k in ci.shots}
    assert expected <= set(ref.scores)
    assert ref.content_hash and ref.manifest_hash and ref.command.startswith("fsbench gate record --profile ci")
    assert all(ref.scores[k]["seeds"] == list(range(ci.seeds)) for k in expected)
    md = (REPO / "leaderboards" / "ci" / "reference.md").read_text()
    assert ref.content_hash in md and ref.manifest_hash in md and ref.command in md and str(ref.date) in md


def test_ci_reference_is_the_leaderboards_numbers() -> None:
    """The gate's reference entries whose shots the mini reference grid also ran (0 and 1) are the
    committed leaderboard's own cells: the same means over the same variants and seeds, to float
    rounding (both runs are deterministic on one machine and batching does not change a cell's bits).
    So the gate guards the published numbers, not a second set. A reference re-recorded on another
    machine fails here on purpose: record it where the grid was run, or rerun the grid."""
    import csv

    ref, ci = load_reference(REPO / "leaderboards" / "ci" / "reference.json"), load_profile("ci")
    with open(REPO / "leaderboards" / "mini" / "cells.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["status"] == "ok"]
    grid_shots = {int(r["shots"]) for r in rows}
    shared = [k for k in ci.shots if k in grid_shots]
    assert shared == [0, 1], shared
    variants = {v.split("/", 1)[1] for v in ci.variants or ()}
    for method in ci.methods:
        for k in shared:
            cells = {(r["variant"], int(r["seed"])): float(r["query_loss"]) for r in rows
                     if r["method"] == method and r["env"] == "Hopper" and int(r["shots"]) == k
                     and r["variant"] in variants and int(r["seed"]) < ci.seeds}
            assert len(cells) == len(variants) * ci.seeds, (method, k, sorted(cells))
            entry = ref.scores[f"{method}/Hopper/{k}"]
            assert entry["mean"] == pytest.approx(sum(cells.values()) / len(cells), rel=1e-9), (method, k)


def test_plain_scores_json_is_a_reference_without_data_check(tmp_path: Path) -> None:
    from fsbench.leaderboard import write_leaderboards

    cells = [_cell("m", 1, 0, 1.0), _cell("m", 1, 1, 1.2)]
    write_leaderboards(cells, tmp_path)
    report = compare(cells, tmp_path / "scores.json")
    assert report.passed and "not checked" in report.data_note


# ------------------------------------------------------------------------------------------ end to end


@pytest.fixture(scope="module")
def small_profile() -> Profile:
    """The tiny profile cut down for the tests (16 cells): 2 variants, shots 0 and 1, seeds 0 and 1."""
    return dataclasses.replace(load_profile("tiny"), name="tiny-small", variants=SMALL_VARIANTS, shots=(0, 1), seeds=2)


@pytest.fixture(scope="module")
def gate_plugin() -> Iterator[None]:
    """The broken Fine-Tuning plugins on ``sys.path`` (module-wide), then undone."""
    with pytest.MonkeyPatch.context() as mp:
        mp.syspath_prepend(str(GATE_PLUGIN))
        registry.refresh()
        yield
    for mod in [m for m in sys.modules if m.split(".")[0] == "fsbench_gate_broken_plugin"]:
        del sys.modules[mod]
    registry.refresh()


@pytest.fixture(scope="module")
def recorded(small_profile: Profile, built_tiny, tmp_path_factory: pytest.TempPathFactory) -> Reference:
    out = tmp_path_factory.mktemp("gate-ref") / "reference.json"
    return record_reference(small_profile, out, store_root=str(built_tiny.root), command="test record")


def _run(profile: Profile, root: Path, tmp_path: Path, *methods: str) -> list[CellResult]:
    prof = dataclasses.replace(profile, methods=methods) if methods else profile
    return run_profile(prof, tmp_path / "results.sqlite", store_root=str(root))


BROKEN = ("finetune-glorot", "finetune-fewsteps")


@pytest.fixture(scope="module")
def broken_cells(small_profile: Profile, built_tiny, gate_plugin,
                 tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[CellResult]]:
    """One run of both broken Fine-Tunings and Scratch (one pool start-up, Scratch's cells once); per broken
    method, its cells and Scratch's, as a run of that method and Scratch alone would store them."""
    cells = _run(small_profile, built_tiny.root, tmp_path_factory.mktemp("gate-broken"), *BROKEN, "scratch")
    return {m: [c for c in cells if c.key.method in (m, "scratch")] for m in BROKEN}


def test_a_honest_rerun_passes(recorded: Reference, small_profile: Profile, built_tiny, tmp_path: Path) -> None:
    assert recorded.path is not None and recorded.path.is_file() and recorded.path.with_suffix(".md").is_file()
    cells = _run(small_profile, built_tiny.root, tmp_path)
    assert len(cells) == 16 and all(c.status == "ok" for c in cells)
    report = compare(cells, load_reference(recorded.path), fingerprint=data_fingerprint(small_profile, str(built_tiny.root)))
    assert report.passed, report.render()
    assert len(report.checks) == 4                                 # finetune, scratch x shots 0, 1 (Hopper)
    # runs are deterministic: an honest rerun on this machine reproduces the reference exactly
    assert all(c.current_mean == c.reference_mean for c in report.checks)
    assert "content hash" in report.data_note and "matches" in report.data_note
    assert report.render().splitlines()[-1].startswith("GATE PASS: 4 reference cell(s)")


def test_b_glorot_initialised_finetune_fails(recorded: Reference, small_profile: Profile, built_tiny,
                                             broken_cells: dict[str, list[CellResult]]) -> None:
    report = compare(broken_cells["finetune-glorot"], recorded, method_map={"finetune-glorot": "finetune"},
                     fingerprint=data_fingerprint(small_profile, str(built_tiny.root)))
    assert not report.passed
    failed = {(c.method, c.shots): c for c in report.failures}
    assert set(failed) == {("finetune", 0), ("finetune", 1)}       # scratch is untouched and passes
    assert all(c.status == "regressed" and c.relative is not None and c.relative > 0.5 for c in failed.values())
    text = report.render()
    assert "FAIL finetune-glorot (vs finetune) Hopper 0-shot" in text
    assert "FAIL finetune-glorot (vs finetune) Hopper 1-shot" in text
    assert "GATE FAIL: 2 of 4 reference cell(s) regressed" in text


def test_c_two_gradient_steps_of_adaptation_fail(recorded: Reference, small_profile: Profile, built_tiny,
                                                 broken_cells: dict[str, list[CellResult]]) -> None:
    report = compare(broken_cells["finetune-fewsteps"], recorded, method_map={"finetune-fewsteps": "finetune"},
                     fingerprint=data_fingerprint(small_profile, str(built_tiny.root)))
    by_shots = {c.shots: c for c in report.checks if c.method == "finetune"}
    assert by_shots[0].status == "pass"                           # 0-shot never adapts: identical
    assert by_shots[1].status == "regressed" and by_shots[1].relative is not None and by_shots[1].relative > 1
    assert [c.label for c in report.failures] == ["finetune-fewsteps (vs finetune) Hopper 1-shot"]
    assert "FAIL finetune-fewsteps (vs finetune) Hopper 1-shot: query loss" in report.render()


def test_d_different_data_fails_the_dataset_check(recorded: Reference, small_profile: Profile, built_tiny,
                                                  tmp_path: Path) -> None:
    """A store whose trajectories of one variant differ (as from a SAC build that is not bit-identical)."""
    from fsbench.store import TRAJECTORIES, Store
    from fsbench.suite import get_suite

    root = built_tiny.copy(tmp_path / "other")
    store = Store(get_suite("tiny"), root)
    unit = store.suite.unit(SMALL_VARIANTS[0])
    traj = store.load_trajectories(unit)
    changed = dataclasses.replace(traj, actions=(traj.actions * 0.9).astype(traj.actions.dtype))
    manifest = store.manifest(unit)
    assert manifest is not None
    store.put_file(unit, TRAJECTORIES, changed.to_bytes(), manifest)
    store.write_manifest(unit, manifest)

    cells = _run(small_profile, root, tmp_path)
    fingerprint = data_fingerprint(small_profile, str(root))
    report = compare(cells, recorded, fingerprint=fingerprint)
    assert not report.passed
    (problem,) = report.data_problems
    assert "content hash of this run's data" in problem and "differs from the one recorded in the reference" in problem
    assert f"{SMALL_VARIANTS[0]}/trajectories.npz" in problem and "Hopper/base" not in problem
    assert "FAIL dataset:" in report.render() and "the dataset differs" in report.summary()
    # the manifest mode sees it too; "off" compares the losses only
    assert not compare(cells, recorded, fingerprint=fingerprint, hash_check="manifest").passed
    off = compare(cells, recorded, fingerprint=fingerprint, hash_check="off")
    assert off.data_problems == [] and "hash check off" in off.data_note


def test_manifest_hash_mismatch_alone_fails_in_manifest_mode(recorded: Reference, small_profile: Profile,
                                                             built_tiny) -> None:
    fingerprint = data_fingerprint(small_profile, str(built_tiny.root))
    other = dataclasses.replace(recorded, manifest_hash="0" * 64)
    cells = [  # the reference's own numbers: only the data check can fail
        _cell(m, k, s, recorded.scores[f"{m}/Hopper/{k}"]["seed_means"][s], variant=v) for m in small_profile.methods
        for k in small_profile.shots for s in range(small_profile.seeds) for v in SMALL_VARIANTS
    ]
    assert compare(cells, other, fingerprint=fingerprint, hash_check="content").passed
    report = compare(cells, other, fingerprint=fingerprint, hash_check="manifest")
    assert not report.passed and "manifest hash of this run's data" in report.data_problems[0]
    assert "every file of the units this profile reads" in report.data_problems[0]
    assert isinstance(report.checks[0], CellCheck) and not report.failures


def _toml(profile: Profile) -> str:
    """A profile TOML file (the few keys the tests need; json.dumps writes TOML-compatible strings and lists)."""
    lines = [f"{k} = {json.dumps(v)}" for k, v in profile.to_dict().items()
             if k not in ("name", "method_config") and v is not None]
    return "\n".join(lines) + "\n"


def test_cli_record_and_run(small_profile: Profile, built_tiny, tmp_path: Path) -> None:
    """``fsbench gate record`` then ``fsbench gate run`` (exit 0), and run against a tampered reference (exit 1)."""
    prof = dataclasses.replace(small_profile, methods=("finetune",), shots=(1,))
    toml = tmp_path / "small.toml"
    toml.write_text(_toml(prof))
    ref = tmp_path / "ref" / "reference.json"
    runner = CliRunner()
    root = str(built_tiny.root)
    rec = runner.invoke(cli, ["gate", "record", "--profile", str(toml), "--out", str(ref), "--root", root])
    assert rec.exit_code == 0, rec.output
    data = json.loads(ref.read_text())
    assert data["profile"]["name"] == "small" and data["scores"]["finetune/Hopper/1"]["seeds"] == [0, 1]
    md = ref.with_suffix(".md").read_text()
    for needle in ("Recorded by: `", "fsbench commit: `", data["manifest_hash"], data["content_hash"], data["date"],
                   "## Gate thresholds"):
        assert needle in md
    ok = runner.invoke(cli, ["gate", "run", "--profile", str(toml), "--reference", str(ref), "--root", root])
    assert ok.exit_code == 0, ok.output
    assert "GATE PASS: 1 reference cell(s)" in ok.output
    data["scores"]["finetune/Hopper/1"].update(mean=data["scores"]["finetune/Hopper/1"]["mean"] / 2, std=0.0)
    ref.write_text(json.dumps(data))
    bad = runner.invoke(cli, ["gate", "run", "--profile", str(toml), "--reference", str(ref), "--root", root,
                              "--tolerance", "1"])
    assert bad.exit_code == 1, bad.output
    assert "FAIL finetune Hopper 1-shot" in bad.output and "+100.0%" in bad.output and "GATE FAIL" in bad.output
