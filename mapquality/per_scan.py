"""Which scans hold the flagged data: the unit a registration is done in, so the unit a user
re-checks.

A map put together from scans -- an E57 survey, ``mapquality assemble``'s keyframes -- says
which scan each point came from (a ``scan`` field), an airborne LAS survey which flight line
(``point_source_id``). Both sides of a disagreement are flagged, the scan that is wrong and the
ones it disagrees with, so the flagged share alone does not tell them apart; the odd-one-out
evidence (:func:`mapquality.pipeline.odd_points`: the patch's layer built in less of the
recording than the copy over it) marks the likelier wrong side, and the scan whose flags are
mostly the odd one out is the one to re-check (``bench/realdata.py``, "per scan").
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

#: Per-point fields that name the scan (or flight line) a point came from, in order of preference:
#: ``scan`` (E57 surveys, ``mapquality assemble``), ``point_source_id`` (LAS: the flight line).
SCAN_FIELDS = ("scan", "point_source_id")

#: Scans :func:`describe_scans` lists.
SCANS_SHOWN = 5


def scan_field(fields: Mapping[str, np.ndarray]) -> str | None:
    """The first of :data:`SCAN_FIELDS` among ``fields`` that holds integers, or None."""
    for name in SCAN_FIELDS:
        a = fields.get(name)
        if a is not None and np.asarray(a).ndim == 1 and np.asarray(a).dtype.kind in "iu":
            return name
    return None


def scan_word(field: str) -> str:
    """What one value of the scan field is called: a flight line (LAS), else a scan."""
    return "flight line" if field == "point_source_id" else "scan"


def summarize_scans(
    field: str, scan_ids: np.ndarray, point_pred: np.ndarray, odd: np.ndarray | None,
    times_s: np.ndarray | None = None,
) -> dict[str, Any] | None:
    """Per scan, how much of it is flagged, by which cause, and how much of that is the odd one out.

    Args:
        field: the name of the scan field (reported back).
        scan_ids: (N,) integer scan of each point.
        point_pred: (N,) uint8 each point's predicted label (0..3).
        odd: (N,) bool each point's patch is mostly the odd one out where doubled, or None
            (no time).
        times_s: (N,) seconds per point, or None: gives each row when its scan was built.

    Returns:
        None for fewer than two scans; else ``{"field": field, "scans": rows}``, a row per scan by
        id: ``scan``, ``n_points``, ``flagged_share`` (of its points, flagged suspicious),
        ``local_share`` / ``loop_share`` (the same by cause), ``odd_share`` (of its flagged
        points, the odd one out; None without time or without a flag) and, with times,
        ``from_start_s``: its first and last point's time, seconds from the map's first point
        (where to look in the recording or the log).
    """
    ids = np.asarray(scan_ids)
    uniq, inv = np.unique(ids, return_inverse=True)
    if uniq.size < 2:
        return None
    inv = inv.reshape(-1)
    k = uniq.size
    pp = np.asarray(point_pred)
    n = np.bincount(inv, minlength=k)
    local = np.bincount(inv, weights=pp == 2, minlength=k)
    loop = np.bincount(inv, weights=pp == 3, minlength=k)
    flagged = local + loop
    odd_n = None if odd is None else np.bincount(inv, weights=np.asarray(odd) & (pp > 1), minlength=k)
    rows: list[dict[str, Any]] = [{
        "scan": int(uniq[j]),
        "n_points": int(n[j]),
        "flagged_share": round(float(flagged[j] / n[j]), 4),
        "local_share": round(float(local[j] / n[j]), 4),
        "loop_share": round(float(loop[j] / n[j]), 4),
        "odd_share": None if odd_n is None or flagged[j] == 0 else round(float(odd_n[j] / flagged[j]), 4),
    } for j in range(k)]
    if times_s is not None:
        t = np.asarray(times_s, dtype=np.float64)
        first = np.full(k, np.inf)
        last = np.full(k, -np.inf)
        np.minimum.at(first, inv, t)
        np.maximum.at(last, inv, t)
        t0 = float(t.min())
        for j, r in enumerate(rows):
            r["from_start_s"] = [round(float(first[j] - t0), 3), round(float(last[j] - t0), 3)]
    return {"field": field, "scans": rows}


def likeliest_wrong_first(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows of :func:`summarize_scans` with a flag, likeliest wrong first: by the flagged share
    times the share of it that is the odd one out (both sides of a disagreement are flagged; the
    odd one out is the likelier wrong side), then by the flagged share (alone where a row has no
    odd-one-out share: no time), then by scan id."""
    flagged = [r for r in rows if r["flagged_share"] > 0]
    timed = all(r.get("odd_share") is not None for r in flagged)

    def weight(r: dict[str, Any]) -> float:
        return float(r["flagged_share"]) * float(r["odd_share"]) if timed else 0.0

    return sorted(flagged, key=lambda r: (-weight(r), -float(r["flagged_share"]), r["scan"]))


def describe_scans(summary: dict[str, Any] | None) -> list[str]:
    """The scans (flight lines) with flagged points in words, likeliest wrong first: by their
    flagged share times the share of it that is the odd one out, by the flagged share alone
    without time; at most :data:`SCANS_SHOWN`, after a header line. Empty when none is flagged."""
    if summary is None:
        return []
    rows = likeliest_wrong_first(summary["scans"])
    if not rows:
        return []
    what = scan_word(summary["field"])
    timed = all(r.get("odd_share") is not None for r in rows)
    shown = rows[:SCANS_SHOWN]
    more = f"; all {len(summary['scans'])} in --report" if len(rows) > SCANS_SHOWN else ""
    order = "likeliest wrong first (flagged share x odd-one-out share)" if timed else "most flagged first"
    lines = [f"{what}s with flagged points (field '{summary['field']}'), {order}{more}:"]
    for r in shown:
        when = ""
        if r.get("from_start_s") is not None:
            a, b = r["from_start_s"]
            when = f" ({a:.2f}-{b:.2f} s from the start)"
        text = (f"  {what} {r['scan']}{when}: {pct(r['flagged_share'])} of its {r['n_points']:,} points flagged "
                f"(local error {pct(r['local_share'])}, loop closure {pct(r['loop_share'])})")
        if r.get("odd_share") is not None:
            text += f"; {pct(r['odd_share'])} of them the odd one out"
        lines.append(text)
    return lines


def pct(share: float) -> str:
    """A share as a whole percentage, "<1%" for a share above 0 that would print as 0%."""
    return "<1%" if 0 < share < 0.005 else f"{share:.0%}"
