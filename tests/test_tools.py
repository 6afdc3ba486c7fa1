"""The maintainers' tools: ``tools/grid_pieces.py`` (what the committed grid pieces hold against the
split's grid), ``tools/maml_curves.py`` (Meta-Learning curves kept per piece, drawn at the end),
``tools/gait.py`` (HalfCheetah's back-running gait in pools and 0-shot policies), ``tools/grid_cache.py``
(carrying pretrainings across sessions), ``tools/grid_compare.py`` (old vs new tables),
``tools/assemble_grid.py`` (the pieces into the reference leaderboard) and ``tools/maml_cap_check.py``
(a longer-capped Meta-Learning rerun against the grid)."""

from __future__ import annotations

import importlib.util
import json
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def tool():
    return _load("grid_pieces")


@pytest.fixture(scope="module")
def curves_tool():
    return _load("maml_curves")


def _cell(shots: int, status: str = "ok", config_hash: str = "aaaa") -> dict:
    return {"method": "finetune", "env": "Hopper", "variant": "massinc-200-torsogeom", "shots": shots, "seed": 0,
            "status": status, "config_hash": config_hash}


def _write(tmp_path: Path, cells: list[dict]) -> tuple[Path, Path]:
    split = {"folds": {"Hopper": {"mass": {"test": ["Hopper/massinc-200-torsogeom"], "train": []}}},
             "shots": [0, 1], "seeds": [0]}
    (tmp_path / "split.json").write_text(json.dumps(split))
    pieces = tmp_path / "pieces"
    pieces.mkdir(exist_ok=True)
    (pieces / "Hopper-finetune.json").write_text(json.dumps({"cells": cells}))
    return tmp_path / "split.json", pieces


def _run(tool, split: Path, pieces: Path) -> int:
    return tool.main(["--split", str(split), "--pieces", str(pieces), "--methods", "finetune"])


def test_a_grid_is_complete_only_when_every_cell_is_ok(tool, tmp_path, capsys):
    split, pieces = _write(tmp_path, [_cell(0)])
    assert _run(tool, split, pieces) == 1
    assert "massinc-200-torsogeom" in capsys.readouterr().out.splitlines()[1]  # still missing its 1-shot cell
    _write(tmp_path, [_cell(0), _cell(1, status="error")])
    assert _run(tool, split, pieces) == 1  # an error cell is not finished
    _write(tmp_path, [_cell(0), _cell(1)])
    assert _run(tool, split, pieces) == 0
    assert "2 of 2 cells finished ok" in capsys.readouterr().out


def test_cells_of_two_configurations_are_not_one_grid(tool, tmp_path, capsys):
    split, pieces = _write(tmp_path, [_cell(0), _cell(1, config_hash="bbbb")])
    assert _run(tool, split, pieces) == 1
    assert "2 configurations (aaaa, bbbb)" in capsys.readouterr().out


def _curve(fold: str, seed: int, steps: int, scale: float = 1.0) -> dict:
    val_steps = list(range(0, steps + 1, 100))
    return {"env": "Hopper", "fold": fold, "seed": seed, "train_variants": [], "steps": steps, "best_step": steps,
            "val_shots": [1, 10], "val_steps": val_steps,
            "val_losses": [[scale / (1 + s), 2 * scale / (1 + s)] for s in val_steps], "train_losses": []}


def test_piece_curve_files_join_in_grid_order_and_refuse_two_different_runs(curves_tool, tmp_path):
    a, b = tmp_path / "a.curves.json", tmp_path / "b.curves.json"
    a.write_text(json.dumps([_curve("mass", 1, 300), _curve("mass", 0, 300)]))
    b.write_text(json.dumps([_curve("joint", 0, 300), _curve("mass", 0, 300)]))  # one curve in both files
    rows = curves_tool.from_files([a, b])
    assert [(c["fold"], c["seed"]) for c in rows] == [("joint", 0), ("mass", 0), ("mass", 1)]
    b.write_text(json.dumps([_curve("mass", 0, 300, scale=2.0)]))
    with pytest.raises(SystemExit, match="differs"):
        curves_tool.from_files([a, b])


def test_the_curve_table_follows_runs_past_protocol_1s_2000_steps(curves_tool):
    short = curves_tool.table([_curve("mass", 0, 2000)])
    assert "val @ 2000 | change" in short and "val @ 4000" not in short
    long = curves_tool.table([_curve("mass", 0, 8000)])
    assert "val @ 8000 | change" in long
    row = long.splitlines()[-1].split(" | ")
    assert row[3:5] == ["8000", "8000"]
    assert row[-1].strip(" |") == f"{(1 / 8001) / (1 / 7501) - 1:+.1%}"  # the last 500 steps' change


def test_missing_pieces_become_commands_whole_envs_or_their_missing_folds_maml_in_pairs(tool):
    fold_of = {("Hopper", "massinc-200-torsogeom"): "mass", ("Hopper", "jointdec-50-thighjoint"): "joint",
               ("Hopper", "lengthdec-50-footgeom"): "length"}
    pieces = Path("leaderboards/mini/pieces")
    lines = tool.piece_commands({("Hopper", "scratch"): {v for _, v in fold_of},
                                 ("Hopper", "headft"): {"lengthdec-50-footgeom"},
                                 ("Hopper", "maml"): {v for _, v in fold_of}}, fold_of, pieces)
    runs = [line for line in lines if line.startswith("fsbench run")]
    assert [r.split("--results ")[1] for r in runs] == [
        "results/v2-Hopper-headft-length.sqlite", "results/v2-Hopper-maml-joint-length.sqlite",
        "results/v2-Hopper-maml-mass.sqlite", "results/v2-Hopper-scratch.sqlite"]
    assert "--variants Hopper/lengthdec-50-footgeom --results" in runs[0]
    assert "--variants Hopper/jointdec-50-thighjoint,Hopper/lengthdec-50-footgeom --timeout 7200" in runs[1]
    assert "--variants" not in runs[3] and "--timeout" not in runs[3]
    assert f"--folds joint,length --curves {pieces}/curves/Hopper-maml-joint-length.json" in "\n".join(lines)
    assert sum(line.startswith("fsbench merge") for line in lines) == 4
    rerun = tool.piece_commands({("Hopper", "maml"): {"massinc-200-torsogeom"}}, fold_of, pieces,
                                ["meta_iterations=20000"], 14400, "v3")
    assert rerun[0].endswith("--variants Hopper/massinc-200-torsogeom --timeout 14400 --method-config "
                             "meta_iterations=20000 --results results/v3-Hopper-maml-mass.sqlite")
    assert rerun[2].endswith("--folds mass --method-config meta_iterations=20000 "
                             f"--curves {pieces}/curves/Hopper-maml-mass.json")


def test_cache_entries_walk_the_grids_pretrainings_and_report_missing_ones(curves_tool, tmp_path, monkeypatch, capsys):
    """The lookup both tools share: one entry per (env, fold, seed) of a fold method, None without a cache."""
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path))
    entries = curves_tool.cache_entries("multitask", "mini", 2, {}, envs={"HalfCheetah"})
    assert sorted((j.fold, j.seed) for j, _ in entries) == [(f, s) for f in ("joint", "length", "mass") for s in (0, 1)]
    assert all(path is None for _, path in entries)
    assert all(set(j.variants).isdisjoint(j.train_variants) for j, _ in entries)
    assert capsys.readouterr().out.count("missing: multitask HalfCheetah") == 6


def test_on_back_counts_steps_whose_root_pitch_is_past_a_right_angle():
    gait = _load("gait")
    obs = np.zeros((2, 4, 17))
    obs[0, :, 1] = [0.0, 1.6, -1.6, 3.0]  # 3 of 4 past pi/2, either way round
    obs[1, :, 1] = [1.5, -1.5, 0.1, 0.2]
    assert gait.on_back(obs) == 3 / 8
    assert gait.on_back(obs[0]) == 0.75


def test_walls_count_side_by_side_runs_once_and_sum_pieces_run_one_after_another(tool, tmp_path):
    def piece(name: str, runs: list[tuple[str, str]]) -> Path:
        path = tmp_path / name
        records = [{"run_id": f"{name}{i}", "started_at": f"2026-12-22T{a}+00:00",
                    "finished_at": f"2026-12-22T{b}+00:00"} for i, (a, b) in enumerate(runs)]
        unfinished = {"run_id": "killed", "started_at": "2026-12-22T09:00:00+00:00", "finished_at": None}
        path.write_text(json.dumps({"cells": [_cell(0)], "provenance": {"runs": records + records[:1] + [unfinished]}}))
        return path
    a = piece("a.json", [("10:00:00", "10:30:00"), ("10:10:00", "10:20:00"), ("10:25:00", "10:40:00")])
    b = piece("b.json", [("11:00:00", "11:05:00")])
    assert tool.covered_seconds(tool.run_spans(json.loads(a.read_text()))) == 40 * 60
    lines = tool.walls([a, b])
    assert lines[0].split()[-2:] == ["2400", "s"] and lines[1].split()[-2:] == ["300", "s"]
    assert lines[-1].endswith("2700 s = 0.75 h wall")


def test_carried_pretrainings_come_back_checked_and_never_as_pickles(tmp_path):
    """tools/grid_cache.py: a piece's finished entries go into the repository and back into a data home,
    verified there; a pickle, a flipped bit or another config's entry is refused and not kept."""
    import pickle

    from fsbench_methods import Scratch

    from fsbench import pretrain_cache
    from fsbench.runner import describe_method
    from fsbench.testing import make_check_data

    carry = _load("grid_cache")
    method = Scratch(Scratch.Config())
    method.pretrain(make_check_data().ctx)
    ours = describe_method("scratch", {}, None).config_hash
    home = tmp_path / "old-home"
    home.mkdir()
    for key, chash in (("a1", ours), ("b2", "b" * 16)):
        pretrain_cache.save(home / f"{key}.pkl", method, name="scratch", config_hash=chash, device="cpu", overrides={})
    pretrain_cache.save(home / "p3.pkl", method, name="scratch", config_hash=ours, device="cpu")  # pickled
    assert carry.carry_out([home / "a1.pkl", home / "b2.pkl", home / "p3.pkl"], tmp_path / "repo") == ["a1", "b2"]
    assert not (tmp_path / "repo" / "p3.pkl").exists()
    (tmp_path / "repo" / "x4.pkl").write_bytes(pickle.dumps(1))  # smuggled in: a pickle with a matching sidecar
    (tmp_path / "repo" / "x4.json").write_text(json.dumps({**json.loads((home / "a1.json").read_text()),
                                                            "kind": "pickle", "payload": "x4.pkl"}))
    new = tmp_path / "new-home"
    restored, refused = carry.carry_in(tmp_path / "repo", new, method="scratch", config_hash=ours)
    assert restored == ["a1"] and len(refused) == 2
    assert "b2.json: config bbbbbbbbbbbbbbbb" in refused[0] and "x4.json: not a safetensors entry" in refused[1]
    assert sorted(p.name for p in new.iterdir()) == ["a1.json", "a1.safetensors"]
    assert pretrain_cache.load(new / "a1.pkl", name="scratch", config_hash=ours) is not None
    (new / "a1.safetensors").unlink()
    payload = tmp_path / "repo" / "a1.safetensors"
    whole = payload.read_bytes()
    payload.write_bytes(whole[:-1] + bytes([whole[-1] ^ 1]))  # damaged in the repository
    restored, refused = carry.carry_in(tmp_path / "repo", new, method="scratch", config_hash=ours)
    assert restored == [] and any("sha256" in line for line in refused)
    assert not (new / "a1.safetensors").exists() and not (new / "a1.json").exists()


def test_carried_checkpoints_are_checked_and_rewritten_not_copied_blind(tmp_path):
    """An unfinished pretraining's checkpoint travels too; a damaged one is refused on the way back."""
    import torch

    from fsbench import checkpoint

    carry = _load("grid_cache")
    home = tmp_path / "home"
    checkpoint.save(home / "k1.d", {"w": torch.arange(3.0)}, {"step": 300})
    (home / "k2.d").mkdir()  # no checkpoint: nothing to carry
    assert carry.carry_out_checkpoints([home / "k1.d", home / "k2.d"], tmp_path / "repo") == ["k1"]
    new = tmp_path / "new"
    assert carry.carry_in_checkpoints(tmp_path / "repo", new) == (["k1"], [])
    tensors, meta = checkpoint.read(new / "k1.d")
    assert meta == {"step": 300} and torch.equal(tensors["w"], torch.arange(3.0))
    payload = next((tmp_path / "repo" / "k1.d").glob("checkpoint-*.safetensors"))
    payload.write_bytes(payload.read_bytes()[:-1])
    restored, refused = carry.carry_in_checkpoints(tmp_path / "repo", tmp_path / "other")
    assert restored == [] and "truncated" in refused[0] and not (tmp_path / "other").exists()


def _result(method: str, env: str, variant: str, shots: int, seed: int, loss: float, reward: float | None = None):
    from fsbench.results import CellKey, CellResult

    gen = np.random.default_rng([zlib.crc32(variant.encode()), shots, seed])
    traj = tuple(float(x) for x in loss * gen.lognormal(0, 0.2, 8))
    return CellResult(CellKey(method, "tiny", env, "mass", variant, shots, seed), "ok", "r",
                      query_loss=float(np.mean(traj)), zero_action_loss=1.0, trajectory_losses=traj,
                      trajectory_zero_losses=(1.0,) * len(traj), normalized_reward=reward, config_hash="h")


def test_grid_compare_pairs_only_common_cells_and_marks_changes_beyond_their_interval():
    compare = _load("grid_compare")
    grid = [("Hopper", "v0"), ("Hopper", "v1"), ("Walker2d", "w0")]
    old = [_result("maml", env, v, k, s, 0.1 if k else 0.5, reward=0.8) for env, v in grid for k in (0, 1)
           for s in range(3)]
    old += [_result("scratch", "Hopper", "v0", 1, s, 0.2) for s in range(3)]  # a method only the old grid has
    # new: Hopper's 1-shot loss halves, its 0-shot is unchanged; Walker2d is absent (a partial grid)
    new = [_result("maml", "Hopper", v, k, s, 0.05 if k else 0.5, reward=0.9) for v in ("v0", "v1") for k in (0, 1)
           for s in range(3)]
    text = compare.tables(old, new, reps=300)
    assert "### maml" in text and "scratch" not in text and "Walker2d" not in text
    rows = {line.split(" | ")[0]: line for line in text.splitlines() if line.startswith("| ")}
    hopper = rows["| Hopper"].split(" | ")
    old_0, new_0 = hopper[1].split(" -> ")
    assert old_0 == new_0 and "*" not in new_0  # identical cells: never marked
    assert " -> **" in hopper[2] and float(hopper[2].split("**")[1]) < 0.6 * float(hopper[2].split(" ->")[0])
    assert rows["| normalised return"].split(" | ")[1:] == ["0.8000 -> 0.9000", "0.8000 -> 0.9000 |"]
    worse = compare.tables(new, old, reps=300)
    assert " -> *" in worse.splitlines()[4] and "**" not in worse.splitlines()[4]  # doubled: italics


def test_grid_compare_gives_a_method_kept_cell_for_cell_one_line_and_tables_a_changed_one():
    compare = _load("grid_compare")
    kept = [_result("scratch", "Hopper", v, k, s, 0.2) for v in ("v0", "v1") for k in (0, 1) for s in range(3)]
    old = kept + [_result("maml", "Hopper", v, k, s, 0.1) for v in ("v0", "v1") for k in (0, 1) for s in range(3)]
    new = kept + [_result("maml", "Hopper", v, k, s, 0.05) for v in ("v0", "v1") for k in (0, 1) for s in range(3)]
    text = compare.tables(old, new, reps=300)
    assert text.startswith("Unchanged, cell for cell (12 cells") and "): scratch." in text.splitlines()[0]
    assert "### maml" in text and "### scratch" not in text
    # one query loss that differs in its last bits is a change: the method gets its table
    nudged = [replace(c, query_loss=c.query_loss * (1 + 1e-12)) if c.key.seed == 0 and c.key.method == "scratch"
              else c for c in new]
    text = compare.tables(old, nudged, reps=300)
    assert "### scratch" in text and "Unchanged" not in text


def test_assemble_refuses_an_incomplete_grid_and_never_previews_into_the_reference(tmp_path, monkeypatch, capsys):
    assemble = _load("assemble_grid")
    split, pieces = _write(tmp_path, [_cell(0)])  # one of the grid's two cells
    with pytest.raises(SystemExit, match="not complete"):
        assemble.main(["--pieces", str(pieces), "--split", str(split), "--out", str(tmp_path / "out")])
    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    with pytest.raises(SystemExit, match="never writes into"):
        assemble.main(["--pieces", str(pieces), "--split", str(split), "--partial"])
    assert not (tmp_path / "out").exists()


def test_the_committed_cap_check_is_internally_consistent_and_shares_the_grids_curves():
    """``leaderboards/mini/maml_cap16000.json`` (README, "What the 8000 cap cost", history): the eight
    cap-16000 checks against protocol 2's first grid (cap 8000). Its ``grid_loss`` entries are that
    superseded grid's cells (``git show d24df40:leaderboards/mini/cells.csv``), so here each record is
    checked on its own: plateau-stopped between the old cap and its own, ratio = loss / grid_loss, and
    its validation curve equal to the committed grid's curve of the same pretraining (the cap-20000
    rerun's, the same bits) over its whole length, so the runs differ by the cap only."""
    check = _load("maml_cap_check")
    grid_dir = TOOLS.parent / "leaderboards" / "mini"
    runs = json.loads((grid_dir / "maml_cap16000.json").read_text())
    committed = {(c["env"], c["fold"], c["seed"]): c for c in json.loads((grid_dir / "maml_curves.json").read_text())}
    assert {(r["env"], r["fold"]) for r in runs} == {("Hopper", "mass"), ("HalfCheetah", "joint"), ("Walker2d", "mass")}
    for run in runs:
        assert run["grid_steps"] < run["steps"] < run["cap"] and run["best_step"] <= run["steps"]  # plateaued
        assert [c["shots"] for c in run["cells"]] == [0, 1, 10, 25, 50]
        for c in run["cells"]:
            assert c["ratio"] == pytest.approx(c["loss"] / c["grid_loss"])
        old = committed[(run["env"], run["fold"], run["seed"])]
        for step in range(0, run["steps"] + 1, 1000):
            assert check.mean_val(run, step) == pytest.approx(check.mean_val(old, step), rel=1e-4), step


def test_the_tools_method_config_names_the_runs_config_hash(curves_tool):
    """``--method-config`` of tools/maml_curves.py and tools/grid_cache.py finds a piece run with
    ``fsbench run --method-config``: the same overrides, the same config hash (so its cache entries)."""
    from fsbench.registry import instantiate
    from fsbench.runner import describe_method

    ours = curves_tool.overrides(["maml.meta_iterations=20000", "meta_patience=7"])
    assert ours == {"meta_iterations": "20000", "meta_patience": "7"}
    chash = describe_method("maml", ours, None).config_hash
    assert chash == instantiate("maml", {"meta_iterations": "20000", "meta_patience": "7"})[2]
    assert chash != describe_method("maml", curves_tool.overrides(None), None).config_hash
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        curves_tool.overrides(["meta_iterations"])


def test_a_rerun_of_one_method_keeps_the_other_methods_cells_bit_for_bit(tmp_path):
    """``assemble_grid.py --keep``: the previous grid's cells of the kept methods become one piece, with
    exactly the run records they name, and read back as the same cells."""
    from fsbench.report import load_results

    assemble = _load("assemble_grid")
    previous = Path(__file__).resolve().parents[1] / "leaderboards" / "mini" / "cells.json"
    piece = tmp_path / "kept.json"
    assert assemble.kept_piece(previous, {"finetune", "mean"}, piece) == 2 * 165
    cells, runs, kind = load_results(piece)
    before = [c for c in load_results(previous)[0] if c.key.method in ("finetune", "mean")]
    assert kind == "cells" and cells == before
    assert {r.run_id for r in runs} == {c.run_id for c in cells} and {r.method for r in runs} == {"finetune", "mean"}
    with pytest.raises(SystemExit, match="no cells of nosuch"):
        assemble.kept_piece(previous, {"finetune", "nosuch"}, piece)


def test_the_cap_check_reruns_are_the_plateau_reruns_cells_bit_for_bit():
    """The eight cap-16000 pretrainings (``maml_cap16000.json``) and the same (env, fold, seed) of the
    Meta-Learning rerun with cap 20000 (the committed grid's cells and curves) both stopped
    on the plateau rule, so the cap is the only difference between the runs and must not matter: same
    stopping step, same kept step, every cell's query loss equal to the last bit (different sessions,
    commits ``db175d2`` and ``467e2b6``)."""
    grid_dir = TOOLS.parent / "leaderboards" / "mini"
    loss = {(c["env"], c["variant"], c["seed"], c["shots"]): c["query_loss"]
            for c in json.loads((grid_dir / "cells.json").read_text())["cells"] if c["method"] == "maml"}
    curves = {(c["env"], c["fold"], c["seed"]): c for c in json.loads((grid_dir / "maml_curves.json").read_text())}
    runs = json.loads((grid_dir / "maml_cap16000.json").read_text())
    compared = 0
    for run in runs:
        rerun = curves[(run["env"], run["fold"], run["seed"])]
        assert (rerun["steps"], rerun["best_step"]) == (run["steps"], run["best_step"])
        for c in run["cells"]:
            assert loss[(run["env"], c["variant"], c["seed"], c["shots"])] == c["loss"], (run["env"], c)
            compared += 1
    assert compared == 5 * len(runs) == 40
