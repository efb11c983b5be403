"""Maps and classifications in words: a short description of a map, for ``mapquality info`` (as
text or as JSON), and a classification's summary as ``classify`` prints it (and the standalone
HTML pages of ``classify --html`` and the inspector show it)."""

from __future__ import annotations

from typing import Any

import numpy as np

from mapquality.io.maps import unit_undeclared
from mapquality.labels import LABEL_NAMES
from mapquality.pointmap import PointMap


def _code_counts(values: np.ndarray) -> dict[str, dict[str, Any]]:
    """Counts per DESIGN label code 0..3 (always listed) plus any other value found."""
    v = np.asarray(values)
    if v.dtype.kind == "f":
        v = v[np.isfinite(v)]
    v = v.astype(np.int64, copy=False)
    inside = (v >= 0) & (v <= 3)
    counts = np.bincount(v[inside], minlength=4)
    out: dict[str, dict[str, Any]] = {
        str(c): {"name": LABEL_NAMES[c], "count": int(counts[c])} for c in range(4)
    }
    if not inside.all():
        other, n_other = np.unique(v[~inside], return_counts=True)
        for code, cnt in zip(other.tolist(), n_other.tolist()):
            out[str(code)] = {"name": "not a label code", "count": int(cnt)}
    return out


def describe_map(pmap: PointMap) -> dict[str, Any]:
    """A JSON-serialisable summary of a map.

    Args:
        pmap: the map.

    Returns:
        ``{"source", "format", "n_points", "fields": {name: dtype}, "extent": {"min", "max",
        "size"} (world coordinates, file units), "coordinate_resolution_m" (None, or the step of
        coordinates stored in single precision far from their zero, when coarser than 1 cm), "origin", "time": None | {"field", "unit",
        "min_s", "max_s", "span_s", "resolution_s", "restarts"}, "time_note": None | why a file's times were not used,
        "labels": None | {code: {"name", "count"}}, "pred": same,
        "dropped_non_finite" (of them "dropped_stray_time": a time far outside the rest, and
        "dropped_at_origin": exactly (0, 0, 0), a driver's no-return placeholder), "flight_lines": None | {"count", "gap_s"}, "scans": the same for a
        ``scan`` field}``, and ``unit`` ({name, metres, converted}) when the file says its
        coordinate unit or the map was read in another unit than metres (``converted``: analysed
        in metres, written back in that unit). Time values are seconds; ``pred`` counts appear when the map carries the
        classifier's ``pred`` field.
    """
    local = pmap.file_local_xyz()
    lo = local.min(axis=0) + pmap.origin_xyz
    hi = local.max(axis=0) + pmap.origin_xyz
    unit: dict[str, Any] | None = None
    if pmap.unit_m != 1.0:
        unit = {"name": pmap.metadata.get("coordinate_unit", "unit"), "metres": pmap.unit_m, "converted": True}
    elif "linear_unit" in pmap.metadata:
        unit = {"name": pmap.metadata["linear_unit"], "metres": pmap.metadata.get("metres_per_unit"),
                "converted": False}
    elif pmap.metadata.get("unit_source") == "given":  # --units m
        unit = {"name": pmap.metadata.get("coordinate_unit", "metre"), "metres": 1.0, "converted": False}
    time: dict[str, Any] | None = None
    if pmap.times_s is not None:
        t0 = float(pmap.times_s.min())
        t1 = float(pmap.times_s.max())
        from mapquality.io.times import restarting_runs

        time = {"field": pmap.time_field, "unit": pmap.time_unit, "min_s": t0, "max_s": t1, "span_s": t1 - t0,
                "resolution_s": pmap.metadata.get("time_resolution_s"), "restarts": restarting_runs(pmap.times_s)}
    return {
        "source": pmap.source,
        "format": pmap.metadata.get("format"),
        "n_points": pmap.n_points,
        "fields": {name: str(np.asarray(a).dtype) for name, a in pmap.fields.items()},
        "extent": {"min": lo.tolist(), "max": hi.tolist(), "size": (hi - lo).tolist()},
        "coordinate_resolution_m": pmap.metadata.get("coordinate_resolution_m"),
        "origin": pmap.origin_xyz.tolist(),
        "unit": unit,
        "unit_undeclared": unit_undeclared(pmap),
        "time": time,
        "time_note": pmap.metadata.get("e57_time_note") or None,
        "labels": _code_counts(pmap.fields["label"]) if "label" in pmap.fields else None,
        "pred": _code_counts(pmap.fields["pred"]) if "pred" in pmap.fields else None,
        "dropped_non_finite": int(pmap.metadata.get("dropped_non_finite", 0)),
        "dropped_stray_time": int(pmap.metadata.get("dropped_stray_time", 0)),
        "dropped_at_origin": int(pmap.metadata.get("dropped_at_origin", 0)),
        "flight_lines": _sources(pmap, "point_source_id"),
        "scans": _sources(pmap, "scan"),
    }


def _sources(pmap: PointMap, field: str) -> dict[str, Any] | None:
    """A map's sources by a per-point field -- a LAS file's point sources (``point_source_id``:
    the flight lines of an airborne survey), the scans of an E57 survey or of ``mapquality
    assemble`` (``scan``): how many, and the median time between their starts, or None without
    that field."""
    ids = pmap.fields.get(field)
    if ids is None or np.asarray(ids).ndim != 1:
        return None
    ids = np.asarray(ids)
    uniq, inv = np.unique(ids, return_inverse=True)
    out: dict[str, Any] = {"count": int(uniq.size)}
    if pmap.times_s is not None and uniq.size <= 1000:
        inv = inv.reshape(-1)
        t0 = np.full(uniq.size, np.inf)
        np.minimum.at(t0, inv, pmap.times_s)
        starts = np.sort(t0)
        out["gap_s"] = None if uniq.size < 2 else float(np.median(np.diff(starts)))
    return out


def _fmt_duration(s: float) -> str:
    if s < 1.0:
        return f"{s * 1e3:.3g} ms"
    if s < 120.0:
        return f"{s:.3g} s"
    if s < 7200.0:
        return f"{s / 60:.3g} min"
    return f"{s / 3600:.3g} h"


def _fmt_counts(counts: dict[str, dict[str, Any]], n: int) -> str:
    parts = []
    for code, item in counts.items():
        share = 100.0 * item["count"] / n if n else 0.0
        parts.append(f"{code} {item['name']} {item['count']} ({share:.1f}%)")
    return "; ".join(parts)


def format_summary(d: dict[str, Any]) -> str:
    """Human-readable lines for a :func:`describe_map` summary."""
    n = int(d["n_points"])
    lines = [f"{d['source'] or 'map'}: {n:,} points" + (f" ({d['format']})" if d.get("format") else "")]
    fields = d["fields"]
    lines.append("fields: " + (", ".join(f"{k} {v}" for k, v in fields.items()) if fields else "none"))
    lo, hi, size = d["extent"]["min"], d["extent"]["max"], d["extent"]["size"]
    lines.append(
        "extent: " + " ".join(f"{a} {l:.3f}..{h:.3f}" for a, l, h in zip("xyz", lo, hi))
        + f"  (size {size[0]:.2f} x {size[1]:.2f} x {size[2]:.2f})"
    )
    if d.get("coordinate_resolution_m"):
        lines.append(f"coordinates: stored in single precision: at these values they resolve only "
                     f"{100 * d['coordinate_resolution_m']:.3g} cm, too coarse to judge the map by (store them as double)")
    if any(d["origin"]):
        lines.append("local origin: " + " ".join(f"{v:.0f}" for v in d["origin"]))
    if d.get("unit_undeclared"):
        lines.append("unit: none declared: read as metres (give --units ft if it is in feet)")
    if d.get("unit"):
        u = d["unit"]
        if u.get("converted"):
            lines.append(f"unit: {u['name']} ({u['metres']:.6g} m; analysed in metres, written back in "
                         f"{u['name']} units)")
        elif u["metres"] is not None and abs(float(u["metres"]) - 1.0) > 0.01:
            lines.append(f"unit: {u['name']} ({u['metres']:.6g} m), read as metres (--units m): "
                         "mapquality's distances are then in its unit")
        else:
            lines.append(f"unit: {u['name']}")
    t = d["time"]
    if t is None:
        lines.append(f"time: none ({d.get('time_note') or 'stage 2 needs per-point time'})")
    else:
        clock = "" if t["span_s"] > 0 else "; one value for every point: no clock, classified as a map without time"
        if t.get("restarts"):
            clock += (f"; starts again {t['restarts']} times in file order: offsets within each scan, no clock, "
                      "classified as a map without time")
        if t.get("resolution_s"):
            clock += f"; stored in single precision: resolves only {t['resolution_s']:.3g} s"
        lines.append(
            f"time: field '{t['field']}' in {t['unit']}, {t['min_s']:.6f} .. {t['max_s']:.6f} s "
            f"(span {_fmt_duration(t['span_s'])}{clock})"
        )
    fl = d.get("flight_lines")
    if fl:
        gap = f", starting {_fmt_duration(fl['gap_s'])} apart (median)" if fl.get("gap_s") is not None else ""
        lines.append(f"point sources (point_source_id; the flight lines of an airborne survey): "
                     f"{fl['count']}{gap}")
    sc = d.get("scans")
    if sc:
        gap = f", starting {_fmt_duration(sc['gap_s'])} apart (median)" if sc.get("gap_s") is not None else ""
        lines.append(f"scans (field 'scan'): {sc['count']}{gap}")
    if d.get("labels") is not None:
        lines.append("labels: " + _fmt_counts(d["labels"], n))
    if d.get("pred") is not None:
        lines.append("pred: " + _fmt_counts(d["pred"], n))
    if d.get("dropped_non_finite"):
        stray = d.get("dropped_stray_time", 0)
        zero = d.get("dropped_at_origin", 0)
        k = d["dropped_non_finite"]
        whys = [(k - stray - zero, "with a non-finite coordinate or time"), (stray, "with a stray time far outside the rest"),
                (zero, "at exactly (0, 0, 0): no-return placeholders")]
        whys = [(c, w) for c, w in whys if c]
        lines.append(f"dropped: {k} point{'s' if k != 1 else ''} " + (
            whys[0][1] if len(whys) == 1 else "(" + ", ".join(f"{c} {w}" for c, w in whys) + ")"))
    return "\n".join(lines)


#: Suspicious patches, time windows and scans a classification summary lists.
WORST_SHOWN = 5


def patch_line(r: dict[str, Any]) -> str:
    """One report row (:func:`mapquality.pipeline.report`) in words: where the patch is, what it
    is called, and the copy behind it."""
    from mapquality.labels import LABEL_SHORT_NAMES

    name = LABEL_SHORT_NAMES[int(r["pred"])]
    x, y, z = r["centroid"]
    # p(suspicious), what the list is ranked by; a flag can sit below 0.5 (the labels are decided
    # with balanced class weights and the neighbours' edges, the probability is calibrated to the
    # training maps' frequencies: README, "Confidence")
    cause = "" if r.get("p_loop") is None or int(r["pred"]) == 1 else f", p(loop closure) {r['p_loop']:.2f}"
    margin = ": flagged at the margin" if int(r["pred"]) != 1 and r["p_suspicious"] < 0.5 else ""
    text = (f"patch {r['patch']}: {name} (p(suspicious) {r['p_suspicious']:.2f}{margin}{cause}), {r['n_points']:,} points "
            f"at ({x:.1f}, {y:.1f}, {z:.1f})")
    if r.get("copy_offset_m") is not None:
        text += f"; a copy over {r['copy_share']:.0%} of it, {100 * r['copy_offset_m']:.0f} cm off"
        if r.get("copy_gap_s") is not None:
            text += f", built {r['copy_gap_s']:.3g} s apart"
    return text


def classification_lines(rep: dict[str, Any], flagged: list[dict[str, Any]], *, tiles: str = "") -> list[str]:
    """A classification in words, as ``classify`` prints it: the counts (``tiles`` after the
    patch count), where the flagged data is (its regions), the most suspicious patches
    (``flagged``: report rows, most suspicious points first), when the flagged data was built and
    which scans hold it."""
    from mapquality.per_scan import describe_scans
    from mapquality.regions import REGION_CELL_M
    from mapquality.regions import describe as describe_region
    from mapquality.timeline import describe

    c = {int(k): v for k, v in rep["patch_counts"].items()}
    sigma = rep.get("sigma_m")
    noise = (f" (noise sigma {100 * sigma:.2g} cm, {rep.get('sigma_source') or 'estimated'})"
             if isinstance(sigma, (int, float)) and sigma > 0 else "")
    lines = [f"{rep['n_patches']} patches{tiles}{noise}: {c[1]} plausible, {c[2]} local error, {c[3]} loop closure"]
    regions = rep.get("regions") or []
    if regions:
        more = f"; all {len(regions)} in --report" if len(regions) > WORST_SHOWN else ""
        lines.append(f"where the flagged data is (flagged points whose {REGION_CELL_M:g} m cells touch), most "
                     f"suspicious points first{more}:")
        lines += ["  " + describe_region(r) for r in regions[:WORST_SHOWN]]
    if flagged:
        more = f"; all {len(flagged)} in --report" if len(flagged) > WORST_SHOWN else ""
        given = ("; p(loop closure) is stage 2's, given suspicious"
                 if any(r.get("p_loop") is not None for r in flagged) else "")
        lines.append(f"suspicious patches, most suspicious points first (points x p(suspicious){given}){more}:")
        lines += ["  " + patch_line(r) for r in flagged[:WORST_SHOWN]]
    windows = rep.get("time_windows") or []
    if windows:
        # the windows with the most flagged points, in the order of the recording
        shown = sorted(sorted(windows, key=lambda w: -w["share"] * w["n_points"])[:WORST_SHOWN],
                       key=lambda w: w["start_s"])
        more = f"; all {len(windows)} in --report" if len(windows) > WORST_SHOWN else ""
        lines.append(f"when the flagged data was built (a local error: a failed scan match then; a loop "
                     f"closure: a revisit){more}:")
        lines += ["  " + describe(w) for w in shown]
    return lines + describe_scans(rep.get("scans"))
