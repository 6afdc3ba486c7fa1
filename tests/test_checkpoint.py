"""fsbench.checkpoint: a pretraining's resumable checkpoint is tensors and JSON, read without unpickling,
replaced atomically, and ignored (never trusted) when it fails a check."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from fsbench import checkpoint


def test_a_checkpoint_round_trips_exactly_and_replaces_the_last(tmp_path: Path) -> None:
    meta = {"step": 20, "losses": [0.1, 1 / 3, 2.5e-310], "rng": {"state": 2**127 + 5}}
    checkpoint.save(tmp_path, {"w": torch.arange(6.0).reshape(2, 3), "step": torch.tensor([7.0])}, meta)
    first = {p.name for p in tmp_path.iterdir()}
    checkpoint.save(tmp_path, {"w": torch.ones(2, 3), "step": torch.tensor([8.0])}, {**meta, "step": 30})
    tensors, back = checkpoint.read(tmp_path)
    assert back == {**meta, "step": 30} and torch.equal(tensors["w"], torch.ones(2, 3))
    names = {p.name for p in tmp_path.iterdir()}
    assert len(names) == 2 and not (first - {checkpoint.SIDECAR}) & names  # the old tensors are gone
    checkpoint.clear(tmp_path)
    assert not list(tmp_path.iterdir()) and checkpoint.load(tmp_path) is None and checkpoint.load(None) is None


def test_a_damaged_or_foreign_checkpoint_is_reported_removed_and_ignored(tmp_path: Path, capsys) -> None:
    checkpoint.save(tmp_path, {"w": torch.zeros(4)}, {"step": 1})
    payload = next(tmp_path.glob("checkpoint-*.safetensors"))
    data = payload.read_bytes()
    payload.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(checkpoint.CheckpointError, match="sha256"):
        checkpoint.read(tmp_path)
    assert checkpoint.load(tmp_path) is None
    assert "starting over" in capsys.readouterr().err and not list(tmp_path.iterdir())
    checkpoint.save(tmp_path, {"w": torch.zeros(4)}, {"step": 1})
    sidecar = tmp_path / checkpoint.SIDECAR
    doc = json.loads(sidecar.read_text())
    for bad in ({**doc, "tensors": "../elsewhere.safetensors"}, {**doc, "format": "pickle"}, {**doc, "size": 1}):
        sidecar.write_text(json.dumps(bad))
        with pytest.raises(checkpoint.CheckpointError):
            checkpoint.read(tmp_path)
    with pytest.raises(TypeError):  # meta must be JSON: nothing is written for an object JSON cannot hold
        checkpoint.save(tmp_path / "new", {"w": torch.zeros(1)}, {"x": object()})
    assert not (tmp_path / "new").exists()
