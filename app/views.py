"""What the inspector shows: point colours per mode, the legend, the patch panel, the HTML export.

Pure functions of numpy arrays (no viser), so they are cheap to test and to reuse.
"""

from __future__ import annotations

import html
import math
from typing import Any, Literal

import numpy as np

from mapquality.labels import LABEL_COLORS, LABEL_SHORT_NAMES
from mapquality.layers import MAX_OFFSET_M, NEAR_OFFSET_M

ColorMode = Literal["predicted", "hand label", "time", "patch id", "confidence", "scan"]
COLOR_MODES: tuple[str, ...] = ("predicted", "hand label", "time", "patch id", "confidence", "scan")

SELECTION_COLOR = (255, 200, 0)
#: The second layer of the selected patches (the copy their evidence counts): magenta, no class's
#: colour nor the selection's.
COPY_COLOR = (230, 40, 230)


def _ramp(x: np.ndarray) -> np.ndarray:
    """(N,) values in [0, 1] -> (N, 3) uint8 on a perceptually even blue-green-yellow ramp (viridis-like).

    nan maps to the unlabelled grey.
    """
    stops = np.array(
        [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64
    )
    v = np.asarray(x, dtype=np.float64)
    bad = ~np.isfinite(v)
    t = np.clip(np.where(bad, 0.0, v), 0.0, 1.0) * (len(stops) - 1)
    i = np.minimum(t.astype(np.int64), len(stops) - 2)
    f = (t - i)[:, None]
    out = stops[i] * (1 - f) + stops[i + 1] * f
    out[bad] = LABEL_COLORS[0]
    return out.astype(np.uint8)


def patch_id_colors(patch: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 a stable pseudo-random colour per patch id (golden-ratio hue walk); -1 is grey."""
    p = np.asarray(patch, dtype=np.int64)
    h = (p * 0.618033988749895) % 1.0
    # HSV -> RGB with s = 0.65, v = 0.95
    s, v = 0.65, 0.95
    k = (np.array([5.0, 3.0, 1.0])[None, :] + h[:, None] * 6.0) % 6.0
    rgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    out = (rgb * 255).astype(np.uint8)
    out[p < 0] = LABEL_COLORS[0]
    return out


def point_colors(
    mode: str,
    *,
    pred: np.ndarray,
    hand: np.ndarray,
    patch: np.ndarray,
    confidence: np.ndarray,
    times_s: np.ndarray | None,
    scan: np.ndarray | None = None,
) -> np.ndarray:
    """Colours of the displayed points in one colour mode.

    Args:
        mode: one of :data:`COLOR_MODES`.
        pred: (N,) uint8 predicted label 0..3.
        hand: (N,) uint8 hand label 0..3.
        patch: (N,) int patch id, -1 = none.
        confidence: (N,) float confidence of the prediction in [0, 1].
        times_s: (N,) float64 seconds, or None.
        scan: (N,) int the scan (flight line) each point came from
            (:data:`mapquality.per_scan.SCAN_FIELDS`), or None.

    Returns:
        (N, 3) uint8, in the label colours of DESIGN ("one encoding everywhere") in the
        ``"predicted"`` and ``"hand label"`` modes: in ``"predicted"`` a hand-labelled point shows
        its hand label (what a person said wins over the model's guess), every other point its
        prediction; in ``"hand label"`` an unlabelled point is the unlabelled grey.
    """
    if mode == "predicted":
        out = LABEL_COLORS[np.minimum(pred, 3)].copy()
        lab = hand > 0
        out[lab] = LABEL_COLORS[hand[lab]]
        return out
    if mode == "hand label":
        return LABEL_COLORS[np.minimum(hand, 3)].copy()
    if mode == "time":
        if times_s is None:
            return np.broadcast_to(LABEL_COLORS[0], (pred.shape[0], 3)).copy()
        t = np.asarray(times_s, dtype=np.float64)
        lo, hi = float(np.min(t)), float(np.max(t))
        return _ramp((t - lo) / (hi - lo) if hi > lo else np.zeros_like(t))
    if mode == "patch id":
        return patch_id_colors(patch)
    if mode == "confidence":
        c = np.where(np.asarray(patch) >= 0, confidence, np.nan)
        return _ramp(c)
    if mode == "scan":  # one colour per scan or flight line; grey without a scan field
        if scan is None:
            return np.broadcast_to(LABEL_COLORS[0], (pred.shape[0], 3)).copy()
        return patch_id_colors(np.asarray(scan, dtype=np.int64))
    raise ValueError(f"colour mode must be one of {', '.join(COLOR_MODES)}, found {mode!r}")


def legend_markdown(
    patch_pred: np.ndarray | None, patch_hand: np.ndarray, mode: str, *, n_points: int, n_patches: int,
    time_span_s: float | None = None, n_shown: int | None = None, has_time: bool = True,
) -> str:
    """The legend: a colour swatch, name and patch counts (predicted / hand-labelled) per class;
    in the time mode the seconds the colours span (``time_span_s``: the map's last point time
    minus its first; ``has_time``: False for a map without per-point time); ``n_shown``: how
    many of the points are drawn, when not all."""
    rows = ["| | class | predicted | hand |", "|---|---|---:|---:|"]
    for code in (1, 2, 3, 0):
        r, g, b = (int(x) for x in LABEL_COLORS[code])
        sw = f'<span style="display:inline-block;width:12px;height:12px;border-radius:3px;background:rgb({r},{g},{b})"></span>'
        npred = "–" if patch_pred is None or code == 0 else str(int((patch_pred == code).sum()))
        nhand = str(int((patch_hand == code).sum()))
        rows.append(f"| {sw} | {LABEL_SHORT_NAMES[code]} | {npred} | {nhand} |")
    note = {
        "predicted": ("A hand-labelled patch in its hand label's colour, every other its prediction's; grey: "
                      "points in no patch (not classified)."),
        "hand label": "Grey: no hand label.",
        "time": ("Purple → yellow: early → late point time" + (
            f" (0 → {_fmt(time_span_s)} s from the map's first point)." if time_span_s is not None else
            ".") if has_time else "Grey: the map has no per-point time."),
        "patch id": "One colour per patch.",
        "confidence": "Purple → yellow: low (0) → high (1) confidence of the predicted label.",
        "scan": "One colour per scan or flight line (grey: the map has none).",
    }.get(mode, "")
    shown = (f" (a uniform sample of {n_shown:,} drawn; every point is classified and labelled)"
             if n_shown is not None and n_shown < n_points else "")
    return "\n".join(rows) + f"\n\n{n_points:,} points{shown} · {n_patches:,} patches · {note}"


def _fmt(x: Any) -> str:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    if not np.isfinite(v):
        return "–"
    return f"{v:.4g}"


def _fmt_p(x: Any) -> str:
    """A probability to two decimals ("<0.01" / ">0.99" at the ends, "–" when there is none)."""
    v = float(x)
    if not math.isfinite(v):
        return "–"
    return "<0.01" if v < 0.005 else ">0.99" if v > 0.995 else f"{v:.2f}"


def evidence_sentence(ev: dict[str, float]) -> str:
    """The second-layer evidence of a patch in words (``InspectorState.patch_info()["evidence"]``):
    how much of it has a copy, how far away and how long after, or that it has none."""
    share, near, loose = ev["doubled_share"], ev["near_share"], ev["loose_share"]
    if share > 0:
        text = (f"copy: {share:.0%} of its points have a second layer of points "
                f"{ev['offset_m'] * 100:.0f} cm in front of or behind them (median)")
        if near < share:
            text += f", {near:.0%} within {NEAR_OFFSET_M:g} m"
        if math.isfinite(ev["gap_s"]):
            text += f", built {_fmt(ev['gap_s'])} s apart (median)"
        odd, conf = ev.get("odd_share", math.nan), ev.get("confirmed_share", math.nan)
        if math.isfinite(odd) and math.isfinite(conf) and (odd > 0 or conf > 0):
            # which side more of the recording agrees on (mapquality.layers.distinct_slots)
            text += (f"; the odd one out over {odd:.0%} of its points (built in less of the recording than "
                     f"the copy), confirmed over {conf:.0%}")
        return text
    if loose > 0:
        return f"no copy; {loose:.0%} of its points have stray points off the surface within {MAX_OFFSET_M:g} m"
    return f"no copy: nothing off the surface within {MAX_OFFSET_M:g} m"


def _margin_note(pred: Any, p_suspicious: Any) -> str:
    """Why a patch's label and its p(suspicious) seem to disagree (flagged below 0.5, or called
    plausible above it), or "" when they do not."""
    try:
        p = float(p_suspicious)
        code = int(pred)
    except (TypeError, ValueError):
        return ""
    if code in (2, 3) and p < 0.5:
        return ("_Flagged though p(suspicious) is under 0.5: the decision counts a missed error as much as a "
                "false alarm (errors are the rarer kind) and weighs its neighbours' labels; the probability is "
                "how often patches like it are truly suspicious._")
    if code == 1 and p >= 0.5:
        return ("_Called plausible though p(suspicious) is 0.5 or more: its neighbours' labels outweighed its "
                "own evidence._")
    return ""


def selection_markdown(n_points: int, pred: np.ndarray | None, hand: np.ndarray) -> str:
    """The line over the patch panel: how many patches are selected, their points, and for more
    than one what they are predicted and hand-labelled (``pred`` / ``hand``: (n,) codes of the
    selected patches), so a box of patches is not labelled blind."""
    n = int(hand.shape[0])
    if n == 0:
        return "_Nothing selected: click a patch._"
    text = f"**{n} patch{'es' if n > 1 else ''} selected** ({n_points:,} points)"
    if n > 1:
        def counts(codes: np.ndarray, skip_zero: bool) -> str:
            parts = [f"{int((codes == c).sum())} {LABEL_SHORT_NAMES[c]}" for c in (1, 2, 3, 0)
                     if (codes == c).any() and not (skip_zero and c == 0)]
            return ", ".join(parts) or "none"
        if pred is not None:
            text += f" · predicted: {counts(pred, False)}"
        text += f" · hand: {counts(hand, True)}"
    return text


def patch_panel_markdown(info: dict[str, Any]) -> str:
    """Markdown for the patch panel from :meth:`app.state.InspectorState.patch_info`."""
    if not info:
        return "_Click a patch (shift+click adds, ctrl+click removes, shift+drag selects a box)._"
    head = [
        f"**Patch {info['id']}** · {info['n_points']:,} points",
        f"predicted **{info['pred_name']}** (confidence {_fmt_p(info['confidence'])}) · hand: **{info['hand_name']}**",
        f"p(suspicious) {_fmt_p(info['p_suspicious'])} · p(loop | susp.) {_fmt_p(info['p_loop'])}",
    ]
    why = _margin_note(info.get("pred"), info.get("p_suspicious"))
    if why:
        head.append(why)
    if info.get("evidence") is not None:
        text = evidence_sentence(info["evidence"])
        if info.get("copy_shown"):
            text += f" — the copy's {info['copy_shown']:,} points drawn in magenta"
        head.append(text)
    if info.get("time_span") is not None:
        t0, t1 = info["time_span"]
        head.append(f"time {_fmt(t0)} – {_fmt(t1)} s (span {_fmt(t1 - t0)} s)")
    head.append(f"neighbours: {', '.join(str(n) for n in info['neighbours']) or 'none'}")
    if info.get("n_selected", 1) > 1:
        head.insert(0, f"_{info['n_selected']} patches selected; showing the last one selected._")
    table = ["| feature | raw | transformed |", "|---|---:|---:|"]
    for name, raw, tr in info["features"]:
        table.append(f"| {html.escape(name)} | {_fmt(raw)} | {_fmt(tr)} |")
    for name, tr in info.get("stage2_features", []):
        table.append(f"| {html.escape(name)} (stage 2) | – | {_fmt(tr)} |")
    return "\n\n".join(head) + "\n\n" + "\n".join(table)


