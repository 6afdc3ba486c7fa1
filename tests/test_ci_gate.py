"""The CI regression gate itself: a fresh run of the ``ci`` profile against the committed reference.

This is what keeps a change from silently making a reference method worse: ``pytest`` (and so
``.ci/run``) fails here, printing the regressed cells, when Fine-Tuning or Scratch lose accuracy on
the shipped ``mini`` suite's Hopper variants. The run reads the shipped policies and regenerates
their rollouts into this session's data home (checked against the shipped sha256), so it also fails
when the shipped data, or the code that loads and rolls it out, changes.
"""

from __future__ import annotations

from pathlib import Path

from fsbench.gate import check_profile, load_profile, load_reference

REFERENCE = Path(__file__).resolve().parents[1] / "leaderboards" / "ci" / "reference.json"


def test_ci_profile_passes_the_committed_reference(tmp_path: Path) -> None:
    report = check_profile(load_profile("ci"), load_reference(REFERENCE), results_path=tmp_path / "gate.sqlite")
    print(report.render())
    assert report.passed, report.render()
    assert len(report.checks) == 6 and "matches" in report.data_note  # finetune, scratch x shots 0, 1, 3
