"""A classified map as one standalone HTML page: the points drawn on a canvas in their colours
(no network, no three.js), with a summary panel; ``classify --html`` and the inspector's
*Export scene* write it."""

from __future__ import annotations

import base64
import html
import json
import re
from importlib import resources

import numpy as np

from mapquality.labels import LABEL_COLORS, LABEL_SHORT_NAMES


def export_html(points_xyz: np.ndarray, colors: np.ndarray, *, title: str, budget: int = 300_000, seed: int = 0,
                summary: list[str] | None = None) -> str:
    """A standalone HTML page drawing the coloured points on a canvas (no network, no three.js).

    Args:
        points_xyz: (N, 3) float, metres, local frame.
        colors: (N, 3) uint8.
        title: page title.
        budget: at most this many points are embedded (uniform random subsample).
        seed: subsampling seed.
        summary: lines of text shown in a panel beside the scene (``classify --html``: its summary).

    Returns:
        The HTML text.
    """
    pts = np.asarray(points_xyz, dtype=np.float64)
    col = np.asarray(colors, dtype=np.uint8)
    if pts.shape[0] > budget:
        idx = np.sort(np.random.default_rng(seed).choice(pts.shape[0], budget, replace=False))
        pts, col = pts[idx], col[idx]
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2 if pts.size else np.zeros(3)
    local = (pts - centre).astype(np.float32)
    template = resources.files("mapquality").joinpath("export_template.html").read_text(encoding="utf-8")
    data = {
        "n": int(local.shape[0]),
        "xyz": base64.b64encode(np.ascontiguousarray(local).tobytes()).decode("ascii"),
        "rgb": base64.b64encode(np.ascontiguousarray(col).tobytes()).decode("ascii"),
        "legend": [
            {"name": LABEL_SHORT_NAMES[c], "rgb": [int(v) for v in LABEL_COLORS[c]]} for c in (1, 2, 3, 0)
        ],
    }
    text = html.escape("\n".join(summary or []))
    # one pass over the template: a title or summary that itself says __DATA__ (a file's name)
    # is text, not another place to fill
    fill = {"__TITLE__": html.escape(title), "__SUMMARY__": text, "__DATA__": json.dumps(data)}
    return re.sub("__TITLE__|__SUMMARY__|__DATA__", lambda m: fill[m.group(0)], template)
