"""tools/bench_interfaces.py: both interfaces' codecs timed on the same predictions."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))


def test_the_interfaces_are_timed_side_by_side_on_the_same_objects():
    from bench_interfaces import bench

    results = bench([8], rounds=3)
    rows = results[8]
    assert set(rows) == {"edge_pred", "autoware"}
    for row in rows.values():
        assert row["objects"] == 8
        assert row["decode"]["p50"] > 0 and row["encode"]["p50"] > 0
        assert row["total"]["p50"] >= row["decode"]["p50"]
    assert rows["autoware"]["input_bytes"] > rows["edge_pred"]["input_bytes"]  # CDR carries covariances
    assert rows["autoware"]["model_objects"] == rows["edge_pred"]["model_objects"]
