"""``tools/grid_pieces.py``: what the committed grid pieces hold against the split's grid."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "grid_pieces.py"


@pytest.fixture(scope="module")
def tool():
    spec = importlib.util.spec_from_file_location("grid_pieces", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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
