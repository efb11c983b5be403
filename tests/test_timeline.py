"""The recording times of flagged data (mapquality.timeline): exact answers on hand-made labels."""

from __future__ import annotations

import numpy as np
import pytest

from mapquality.timeline import TimeWindow, error_windows


def recording(seconds: int = 12, per_second: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Times spread evenly over ``seconds`` 1 s slots from 0 s (slots are counted from the first
    point's time), every point plausible and in a patch."""
    t = np.arange(seconds * per_second) / per_second
    return t, np.ones(t.size, dtype=np.int64)


def mark(t: np.ndarray, pred: np.ndarray, second: int, share: float, label: int) -> None:
    """Label the first ``share`` of the points of ``second`` with ``label``."""
    idx = np.flatnonzero(np.floor(t) == second)
    pred[idx[: round(share * idx.size)]] = label


def test_a_failed_match_of_two_seconds_is_one_window_with_its_exact_times():
    t, pred = recording()
    mark(t, pred, 3, 0.3, 2)
    mark(t, pred, 4, 0.5, 2)
    mark(t, pred, 8, 0.2, 2)  # below the 0.3 share (MIN_SHARE): no window
    (w,) = error_windows(t, pred)
    assert w == TimeWindow(label=2, start_s=3.0, end_s=4.49, n_points=200, share=0.4)
    d = w.to_dict(t0_s=float(t.min()))
    assert d["name"] == "local error" and d["from_start_s"] == [3.0, 4.49]


def test_gaps_of_up_to_two_seconds_are_bridged_and_longer_ones_are_not():
    t, pred = recording(20)
    for s in (2, 5, 9):  # 2 and 5: two empty seconds between (bridged); 5 and 9: three (not)
        mark(t, pred, s, 0.5, 2)
    wins = error_windows(t, pred)
    assert [(round(w.start_s, 3), round(w.end_s, 3), w.n_points) for w in wins] == [
        (2.0, 5.49, 400), (9.0, 9.49, 100)]
    assert wins[0].share == pytest.approx(100 / 400)


def test_loop_closure_and_local_windows_are_found_apart_and_sorted_by_start():
    t, pred = recording()
    mark(t, pred, 6, 0.35, 3)
    mark(t, pred, 1, 0.35, 2)
    idx = np.flatnonzero(np.floor(t) == 6)
    pred[idx[50:80]] = 2  # the same second is also 30% local error
    wins = error_windows(t, pred)
    assert [(w.label, round(w.start_s, 3)) for w in wins] == [(2, 1.0), (3, 6.0), (2, 6.5)]


def test_points_in_no_patch_and_thin_seconds_are_not_judged():
    t, pred = recording()
    idx = np.flatnonzero(np.floor(t) == 5)
    pred[idx[:60]] = 0  # in no patch: 40 points of that second are left, below MIN_SLOT_POINTS
    pred[idx[60:]] = 2
    assert error_windows(t, pred) == []
    assert error_windows(t, pred, min_slot_points=40)[0].share == 1.0
    assert error_windows(t, np.zeros_like(pred)) == []


def test_a_recording_longer_than_the_slot_budget_gets_longer_slots(monkeypatch):
    import mapquality.timeline as tl

    monkeypatch.setattr(tl, "MAX_SLOTS", 4)  # 12 s over at most 4 slots: 3 s each
    t, pred = recording()
    mark(t, pred, 4, 0.9, 2)  # 90 of the 300 points of slot 3-6 s
    (w,) = tl.error_windows(t, pred)
    assert w.n_points == 300 and w.share == pytest.approx(0.3)


def test_bad_arguments_say_what_was_expected():
    t, pred = recording()
    with pytest.raises(ValueError, match="1200 times for 3 labels"):
        error_windows(t, pred[:3])
    with pytest.raises(ValueError, match="slot_s must be a number of seconds > 0"):
        error_windows(t, pred, slot_s=0.0)


def test_odd_share_is_the_share_of_a_windows_flagged_points_that_are_the_odd_one_out():
    """Seconds 2 and 8 are flagged; 30 of second 2's 100 points are in patches that are the odd
    one out where they are doubled, none of second 8's."""
    t, pred = recording()
    odd = np.zeros(t.size, dtype=bool)
    s2, s8 = np.flatnonzero(np.floor(t) == 2), np.floor(t) == 8
    pred[s2] = 2
    pred[s8] = 2
    odd[s2[:30]] = True
    odd[np.flatnonzero(np.floor(t) == 5)] = True  # odd but not flagged: not counted
    first, second = error_windows(t, pred, odd_points=odd)
    assert (first.start_s, first.odd_share) == (2.0, 0.3)
    assert (second.start_s, second.odd_share) == (8.0, 0.0)
    assert error_windows(t, pred)[0].odd_share is None  # without the flags: unknown
    d = first.to_dict(0.0)
    assert d["odd_share"] == 0.3
    from mapquality.timeline import describe

    assert describe(d) == ("local error: 2.0-3.0 s from the start, 100% of the 100 points built then; "
                                "30% of them the odd one out (built in less of the recording than what they disagree with)")
    with pytest.raises(ValueError, match="3 odd-one-out flags for 1200 times"):
        error_windows(t, pred, odd_points=odd[:3])


def test_a_loop_closure_window_names_the_other_end_of_its_loop():
    """Seconds 60-61 revisit data built at 5-10 s: their loop-flagged points' patches carry the
    copy times 6, 7 and 9 s (NaN: no copy from another pass); the window names the median, 7 s.
    A local-error window names none, nor does a window whose copies were built inside it."""
    t, pred = recording(70)
    rv = np.full(t.size, np.nan)
    loop = np.flatnonzero((t >= 60) & (t < 62))
    pred[loop] = 3
    rv[loop[:50]], rv[loop[50:120]], rv[loop[120:150]] = 6.0, 7.0, 9.0
    local = np.flatnonzero((t >= 30) & (t < 31))
    pred[local] = 2
    rv[local] = 8.0  # a local error's copies: not reported
    inside = np.flatnonzero((t >= 40) & (t < 42))
    pred[inside] = 3
    rv[inside] = 41.0  # the other end inside the window itself: not reported
    local_w, inside_w, loop_w = error_windows(t, pred, revisited_times=rv)
    assert (local_w.label, local_w.revisited_s) == (2, None)
    assert (inside_w.start_s, inside_w.revisited_s) == (40.0, None)
    assert (loop_w.start_s, loop_w.revisited_s) == (60.0, 7.0)
    assert error_windows(t, pred)[2].revisited_s is None  # without the copy times: unknown
    d = loop_w.to_dict(t0_s=-100.0)
    assert (d["revisited_s"], d["revisited_from_start_s"]) == (7.0, 107.0)
    from mapquality.timeline import describe

    # a recording that does not start near 0 on its clock (a ROS or GPS time) gets that clock too
    assert describe(d).startswith("loop closure: 160.0-162.0 s from the start (the map's clock: 60.000-61.990), ")

    assert describe(loop_w.to_dict(0.0)) == (
        "loop closure: 60.0-62.0 s from the start, 100% of the 200 points built then; it disagrees with "
        "data built around 7.0 s (the other end of the loop)")
    with pytest.raises(ValueError, match="3 revisit times for 7000 times"):
        error_windows(t, pred, revisited_times=rv[:3])
