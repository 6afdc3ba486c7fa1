"""The CI regression gate itself: a fresh run of the ``ci`` profile against the committed reference.

This is what keeps a change from silently making a reference method worse: ``pytest`` (and so
``.ci/run``) fails here, printing the regressed cells, when Fine-Tuning or Scratch lose accuracy on
the tiny suite built from scratch in this session.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fsbench.gate import check_profile, load_profile, load_reference

REFERENCE = Path(__file__).resolve().parents[1] / "leaderboards" / "ci" / "reference.json"


def test_ci_profile_passes_the_committed_reference(built_tiny: Any, tmp_path: Path) -> None:
    report = check_profile(load_profile("ci"), load_reference(REFERENCE), results_path=tmp_path / "gate.sqlite",
                           store_root=str(built_tiny.root))
    print(report.render())
    assert report.passed, report.render()
