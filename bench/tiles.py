"""Classifying in tiles (``mapquality classify --tile M``) against the whole map at once.

    .venv/bin/python bench/tiles.py [--seeds 11 12] [--configs 50:10 50:20 100:20]

On unseen synthetic ``paper`` maps (1.3M points, about 140 x 150 m), with the bundled model:
each configuration ``TILE:MARGIN`` (metres) runs in its own process (wall time, peak RSS by
os.wait4), beside the whole map at once; printed per map: point accuracy against the truth
(three classes, and plausible / suspicious), patch accuracy (a patch's truth the majority of its
points; a tiled patch is its tile's), and the share of points (in a patch either way) whose label
is the whole map's. The margin is what each tile's run sees around it (``mapquality.tiles``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CACHE, synth_map, table  # noqa: E402

RUN = r"""
import sys, numpy as np
from mapquality.io import read_map
from mapquality.pipeline import MapQualityModel, classify_map, default_model_path
from mapquality.tiles import classify_tiled
m = read_map(sys.argv[1])
model = MapQualityModel.load(default_model_path())
tile, margin = float(sys.argv[3]), float(sys.argv[4])
if tile > 0:
    out, rep = classify_tiled(m, model, tile, margin_m=margin)
    n_tiles = rep["tiles"]["count"]
else:
    out, _, _ = classify_map(m, model)
    n_tiles = 1
np.savez(sys.argv[2], pred=out.fields["pred"], patch=out.fields["patch"], n_tiles=n_tiles)
"""


def run(path: Path, tile: float, margin: float, dest: Path) -> tuple[float, float, dict[str, np.ndarray]]:
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-c", RUN, str(path), str(dest), str(tile), str(margin)])
    _, status, usage = os.wait4(p.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"run failed: tile {tile} margin {margin}")
    secs = time.perf_counter() - t0
    with np.load(dest) as d:
        return secs, usage.ru_maxrss / 1024.0, {k: d[k] for k in d.files}


def scores(pred: np.ndarray, patch: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    from mapquality.evaluation import majority_labels

    s = pred > 0
    def two(a: np.ndarray) -> np.ndarray:
        return np.where(a >= 2, 2, 1)

    ids, inv = np.unique(patch[s], return_inverse=True)
    maj = majority_labels(inv.reshape(-1), truth[s], ids.size)
    first = np.zeros(ids.size, dtype=np.int64)
    first[inv.reshape(-1)[::-1]] = np.flatnonzero(s)[::-1]  # a point of each patch: its label
    return (float((pred[s] == truth[s]).mean()), float((two(pred[s]) == two(truth[s])).mean()),
            float((pred[first] == maj).mean()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 12])
    ap.add_argument("--configs", nargs="+", default=["50:10", "50:20", "100:20"])
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            m = synth_map("paper", seed)
            truth = m.labels
            path = CACHE / f"paper_{seed}_default.npz"
            secs, mb, whole = run(path, 0.0, 0.0, Path(tmp) / "whole.npz")
            a3, a2, ap_ = scores(whole["pred"], whole["patch"], truth)
            rows.append([seed, "whole map", 1, f"{a3:.4f}", f"{a2:.4f}", f"{ap_:.4f}", "1", f"{secs:.1f}", f"{mb:.0f}"])
            for cfg in args.configs:
                tile, margin = (float(v) for v in cfg.split(":"))
                secs, mb, res = run(path, tile, margin, Path(tmp) / "tiled.npz")
                a3, a2, ap_ = scores(res["pred"], res["patch"], truth)
                both = (res["pred"] > 0) & (whole["pred"] > 0)
                agree = float((res["pred"][both] == whole["pred"][both]).mean())
                rows.append([seed, f"tiles {tile:g} m, margin {margin:g} m", int(res["n_tiles"]), f"{a3:.4f}",
                             f"{a2:.4f}", f"{ap_:.4f}", f"{agree:.3f}", f"{secs:.1f}", f"{mb:.0f}"])
    print(table(rows, ["seed", "run", "tiles", "point acc.", "point acc. (2 classes)", "patch acc.",
                       "same label as whole", "s", "peak MB"]))
    print(json.dumps({"note": "point accuracies over points in a patch; peak MB includes the map"}))


if __name__ == "__main__":
    main()
