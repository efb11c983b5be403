"""Which scans hold the flagged data (mapquality.per_scan): exact on hand-made rows and arrays."""

from __future__ import annotations

import numpy as np

from mapquality.per_scan import describe_scans, scan_field, summarize_scans


def test_the_scans_with_flagged_points_are_listed_likeliest_wrong_first():
    """classify's per-scan lines: scans without a flag are left out; with time the order is by
    flagged share x odd-one-out share (the moved scan first, though the others are flagged as
    much), without time by the flagged share; LAS flight lines are called so."""
    def row(i, flagged, odd):
        return {"scan": i, "n_points": 1000 * (i + 1), "flagged_share": flagged, "local_share": flagged,
                "loop_share": 0.0, "odd_share": odd}

    rows = [row(0, 0.33, 0.15), row(1, 0.33, 0.63), row(2, 0.32, 0.14), row(3, 0.0, None)]
    assert describe_scans({"field": "scan", "scans": rows}) == [
        "scans with flagged points (field 'scan'), likeliest wrong first (flagged share x odd-one-out share):",
        "  scan 1: 33% of its 2,000 points flagged (local error 33%, loop closure 0%); 63% of them the odd one out",
        "  scan 0: 33% of its 1,000 points flagged (local error 33%, loop closure 0%); 15% of them the odd one out",
        "  scan 2: 32% of its 3,000 points flagged (local error 32%, loop closure 0%); 14% of them the odd one out"]
    untimed = [row(0, 0.1, None), row(1, 0.3, None)]
    assert describe_scans({"field": "point_source_id", "scans": untimed}) == [
        "flight lines with flagged points (field 'point_source_id'), most flagged first:",
        "  flight line 1: 30% of its 2,000 points flagged (local error 30%, loop closure 0%)",
        "  flight line 0: 10% of its 1,000 points flagged (local error 10%, loop closure 0%)"]
    assert describe_scans(None) == [] and describe_scans({"field": "scan", "scans": [row(0, 0.0, None)]}) == []


def test_the_summary_counts_each_scans_flags_and_odd_ones_exactly():
    ids = np.array([5, 5, 5, 5, 7, 7, 9, 9])
    pred = np.array([2, 2, 1, 0, 3, 1, 1, 1], dtype=np.uint8)
    odd = np.array([True, False, True, False, True, False, False, False])
    s = summarize_scans("scan", ids, pred, odd)
    assert s == {"field": "scan", "scans": [
        {"scan": 5, "n_points": 4, "flagged_share": 0.5, "local_share": 0.5, "loop_share": 0.0, "odd_share": 0.5},
        {"scan": 7, "n_points": 2, "flagged_share": 0.5, "local_share": 0.0, "loop_share": 0.5, "odd_share": 1.0},
        {"scan": 9, "n_points": 2, "flagged_share": 0.0, "local_share": 0.0, "loop_share": 0.0, "odd_share": None}]}
    assert summarize_scans("scan", ids, pred, None)["scans"][0]["odd_share"] is None
    # with times, when each scan was built (from the map's first point): where to look in the log
    t = 1.7e9 + np.array([0.5, 0.6, 0.7, 0.8, 1.0, 1.25, 2.0, 2.5])
    timed = summarize_scans("scan", ids, pred, odd, t)["scans"]
    assert [r["from_start_s"] for r in timed] == [[0.0, 0.3], [0.5, 0.75], [1.5, 2.0]]
    assert describe_scans({"field": "scan", "scans": timed})[1] == (
        "  scan 7 (0.50-0.75 s from the start): 50% of its 2 points flagged (local error 0%, loop closure 50%); "
        "100% of them the odd one out")
    assert summarize_scans("scan", np.zeros(8, int), pred, odd) is None  # one scan: nothing to compare
    assert scan_field({"point_source_id": np.array([1, 2]), "scan": np.array([0, 1])}) == "scan"
    assert scan_field({"point_source_id": np.array([1, 2], np.uint16)}) == "point_source_id"
    assert scan_field({"scan": np.array([0.5, 1.0])}) is None and scan_field({}) is None


def test_a_share_above_zero_is_never_printed_as_none():
    rows = [{"scan": 3, "n_points": 400, "flagged_share": 0.004, "local_share": 0.0, "loop_share": 0.004,
             "odd_share": 0.0}]
    assert describe_scans({"field": "scan", "scans": rows})[1] == (
        "  scan 3: <1% of its 400 points flagged (local error 0%, loop closure <1%); 0% of them the odd one out")
