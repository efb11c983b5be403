"""When the map went wrong: the stretches of the recording whose data the classifier flags.

A failed scan match moves everything the sensor saw while it lasted, so the points built in those
seconds land in patches flagged as local mapping errors; a revisit after a missed loop closure
builds, for as long as it lasts, patches flagged as loop closures. So per slot of the recording
(``slot_s``, 1 s; :func:`mapquality.pipeline.time_windows` takes a tenth of a recording shorter
than 10 s, :func:`mapquality.layers.count_slot_s`) this takes the points built then that are in a
patch and the share of them that carry each suspicious label; slots where a label's share reaches
``min_share`` join into windows (gaps of up to ``merge_gap_s`` bridged). A SLAM engineer can then
look at the log, the poses or the scan matcher at those times, where a map alone shows only
*where*. A loop-closure window also names the other end of its loop (``revisited_s``): when the
copies from another pass over its patches were built, the data it should have been matched with.

A disagreement has two sides, and both are flagged (the copy and the surface it lies on), so the
windows say when the data that disagrees was built, not which side of it is wrong: a flight line
raised in a real survey gives a window at its own time and at the times of the lines under it
(``bench/realdata.py``'s last column). What tells them apart is which side more of the recording
agrees on: a window's ``odd_share`` is the share of its flagged points in patches that are the
odd one out where they are doubled -- their own layer built in fewer seconds of the recording
than the copy over it (:class:`mapquality.layers.LayerStats`' ``odd_share`` above its
``confirmed_share``). A flight line raised over two that agree, a failed scan match of two seconds
over the surface the drive saw for ten, are the odd ones out; the data they disagree with is
not. It is a likelihood, not a proof: data seen briefly (a revisit's glance) can be right.

The times are the map's own clock (seconds; a ROS or GPS time stays one), so a window can be
found in the recording it came from. ``bench/timeline.py`` measures how many of the synthetic
maps' failed scan matches the windows find, and how many windows find none.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mapquality.labels import LABEL_SHORT_NAMES

#: slot of the recording, seconds: a few sweeps of a spinning lidar (10-20 Hz)
SLOT_S = 1.0
#: a label's share of a slot's points (those in a patch) that makes the slot part of a window.
#: Chosen on the training seeds of ``bench/timeline.py`` (1-3), measured on others.
MIN_SHARE = 0.3
#: slots with fewer points in patches are not judged (a few stray points make no share)
MIN_SLOT_POINTS = 50
#: windows of one label this close (seconds between them) are one window
MERGE_GAP_S = 2.0
#: the same gap in slots, for slots other than 1 s (a recording of a few seconds,
#: :func:`mapquality.layers.count_slot_s`)
MERGE_GAP_SLOTS = MERGE_GAP_S / SLOT_S
#: a recording of weeks (or a time field that is no clock) would need too many slots
MAX_SLOTS = 1_000_000


@dataclass(frozen=True)
class TimeWindow:
    """A stretch of the recording whose data is flagged.

    Attributes:
        label: 2 (local mapping error) or 3 (missed loop closure).
        start_s, end_s: the first and last time of a point with that label in it (the map's
            clock, seconds).
        n_points: points built in the window's slots that are in a patch.
        share: of them, the share labelled ``label``.
        odd_share: of those labelled ``label``, the share in patches that are the odd one out
            where they are doubled (module docstring); None when that was not given.
        revisited_s: for a loop-closure window, when the data it disagrees with was built (the
            map's clock, seconds): the median over its loop-flagged points of their patch's
            :class:`mapquality.layers.LayerStats` ``revisited_time_s`` -- the other end of the
            loop that should have closed (``bench/timeline.py --other-end`` measures it
            against the truth). None for local-error windows, when not given, when no such
            copy was found, or when that time falls inside the window itself.
    """

    label: int
    start_s: float
    end_s: float
    n_points: int
    share: float
    odd_share: float | None = None
    revisited_s: float | None = None

    def to_dict(self, t0_s: float) -> dict[str, Any]:
        """JSON-ready, with the start and end also as seconds from ``t0_s`` (the recording's start)."""
        return {
            "label": self.label,
            "name": LABEL_SHORT_NAMES[self.label],
            "start_s": self.start_s,
            "end_s": self.end_s,
            "from_start_s": [round(self.start_s - t0_s, 3), round(self.end_s - t0_s, 3)],
            "n_points": self.n_points,
            "share": round(self.share, 4),
            "odd_share": None if self.odd_share is None else round(self.odd_share, 4),
            "revisited_s": self.revisited_s,
            "revisited_from_start_s": None if self.revisited_s is None else round(self.revisited_s - t0_s, 3),
        }


def describe(window: dict[str, Any]) -> str:
    """One :meth:`TimeWindow.to_dict` row in words, e.g. ``local error: 27.6-33.1 s from the
    start, 61% of the 8,120 points built then`` (with the map's clock when it does not start
    near 0: a ROS or GPS time to look up in the recording)."""
    a, b = window["from_start_s"]
    t0_s = window["start_s"] - a  # the recording's start on the map's clock
    clock = "" if abs(t0_s) < 1.0 else f" (the map's clock: {window['start_s']:.3f}-{window['end_s']:.3f})"
    odd = "" if window.get("odd_share") is None else \
        (f"; {window['odd_share']:.0%} of them the odd one out (built in less of the recording than what "
         "they disagree with)")
    other = "" if window.get("revisited_from_start_s") is None else \
        f"; it disagrees with data built around {window['revisited_from_start_s']:.1f} s (the other end of the loop)"
    return (f"{window['name']}: {a:.1f}-{b:.1f} s from the start{clock}, {window['share']:.0%} of the "
            f"{window['n_points']:,} points built then{odd}{other}")


def error_windows(
    times_s: np.ndarray,
    point_pred: np.ndarray,
    *,
    slot_s: float = SLOT_S,
    min_share: float = MIN_SHARE,
    min_slot_points: int = MIN_SLOT_POINTS,
    merge_gap_s: float = MERGE_GAP_S,
    odd_points: np.ndarray | None = None,
    revisited_times: np.ndarray | None = None,
) -> list[TimeWindow]:
    """The windows of the module docstring, by start time (local-error and loop-closure windows
    are found separately and may overlap).

    Args:
        times_s: (N,) float64 seconds per point.
        point_pred: (N,) integer label per point, 0 = in no patch (not counted), 1 plausible,
            2 local mapping error, 3 missed loop closure.
        slot_s: slot length, seconds (> 0; raised so that the recording has at most
            :data:`MAX_SLOTS` slots).
        min_share: a label's share of a slot's points in patches that puts the slot in a window.
        min_slot_points: slots with fewer points in patches are left out.
        merge_gap_s: windows of one label at most this far apart (seconds) are merged.
        odd_points: (N,) bool, the point's patch is the odd one out where it is doubled: gives
            each window's ``odd_share``.
        revisited_times: (N,) float64 seconds, when the copy from another pass over the point's
            patch was built (NaN where there is none): gives loop-closure windows their
            ``revisited_s``.

    Raises:
        ValueError: arrays of different lengths or a non-positive ``slot_s``.
    """
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    pred = np.asarray(point_pred).reshape(-1)
    if t.shape != pred.shape:
        raise ValueError(f"{t.shape[0]} times for {pred.shape[0]} labels")
    odd = None if odd_points is None else np.asarray(odd_points, dtype=bool).reshape(-1)
    if odd is not None and odd.shape != t.shape:
        raise ValueError(f"{odd.shape[0]} odd-one-out flags for {t.shape[0]} times")
    rv = None if revisited_times is None else np.asarray(revisited_times, dtype=np.float64).reshape(-1)
    if rv is not None and rv.shape != t.shape:
        raise ValueError(f"{rv.shape[0]} revisit times for {t.shape[0]} times")
    if not (np.isfinite(slot_s) and slot_s > 0):
        raise ValueError(f"slot_s must be a number of seconds > 0, found {slot_s!r}")
    inside = pred > 0
    if not inside.any():
        return []
    t, pred = t[inside], pred[inside]
    if odd is not None:
        odd = odd[inside]
    if rv is not None:
        rv = rv[inside]
    t0 = float(t.min())
    slot_s = max(float(slot_s), float(t.max() - t0) / MAX_SLOTS)
    slot = np.floor((t - t0) / slot_s).astype(np.int64)
    n = np.bincount(slot)
    gap_slots = int(np.floor(merge_gap_s / slot_s + 1e-9))
    out: list[TimeWindow] = []
    for label in (2, 3):
        mine = pred == label
        k = np.bincount(slot[mine], minlength=n.size)
        hot = np.flatnonzero((n >= min_slot_points) & (k >= min_share * np.maximum(n, 1)) & (k > 0))
        if hot.size == 0:
            continue
        # runs of hot slots, joined across gaps of up to gap_slots slots
        breaks = np.flatnonzero(np.diff(hot) > gap_slots + 1)
        starts = np.concatenate([[0], breaks + 1])
        ends = np.concatenate([breaks, [hot.size - 1]])
        first_t = np.full(n.size, np.inf)
        last_t = np.full(n.size, -np.inf)
        np.minimum.at(first_t, slot[mine], t[mine])
        np.maximum.at(last_t, slot[mine], t[mine])
        k_odd = None if odd is None else np.bincount(slot[mine & odd], minlength=n.size)
        if rv is not None and label == 3:
            # the revisit times of the loop-flagged points, in slot order: a window's are a slice
            with_rv = np.flatnonzero(mine & np.isfinite(rv))
            by_slot = with_rv[np.argsort(slot[with_rv], kind="stable")]
            rv_slot, rv_sorted = slot[by_slot], rv[by_slot]
        for a, b in zip(hot[starts], hot[ends]):
            span = slice(int(a), int(b) + 1)
            pts, lab = int(n[span].sum()), int(k[span].sum())
            t_a, t_b = float(first_t[span].min()), float(last_t[span].max())
            share_odd = None if k_odd is None else int(k_odd[span].sum()) / lab
            other = None
            if rv is not None and label == 3:
                r = rv_sorted[np.searchsorted(rv_slot, a, "left"):np.searchsorted(rv_slot, b, "right")]
                other = float(np.median(r)) if r.size else None
                if other is not None and t_a <= other <= t_b:
                    other = None  # the loop's other end cannot lie in the stretch that revisits it
            out.append(TimeWindow(label, t_a, t_b, pts, lab / pts, share_odd, other))
    out.sort(key=lambda w: (w.start_s, w.label))
    return out
