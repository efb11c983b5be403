"""How the synthetic truth is laid out over the patches: the structure that bounds patch accuracy.

    .venv/bin/python bench/truth.py [--preset paper] [--seeds 11 12]

A patch's truth is the majority label of its points (DESIGN), so a patch whose points are half
suspicious is decided by a few points that no patch-level evidence can see. For each map this
prints, from the map's own ``label`` field and the default segmentation:

* the share of points per truth class;
* the share of patches that are *mixed* (between 20% and 80% of their points suspicious) and the
  share of points in them;
* the same for squares of 3 m, 1 m and 0.5 m cut from each patch in its own plane (squares with
  at least 10 points): if the truth came in coherent regions, small squares would be pure;
* ``agree``: the share of points whose label (plausible vs suspicious) equals the majority of
  their patch (or square) -- the point-level accuracy of a perfect patch-level classifier.

Not a test and not a score of ours: it describes the truth the accuracy benchmark measures against.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import synth_map, table  # noqa: E402

from mapquality.segmentation import segment  # noqa: E402
from mapquality.voxels import unique_sorted  # noqa: E402


def square_stats(patches, points_xyz: np.ndarray, suspicious: np.ndarray, side_m: float | None) -> tuple[float, float, float]:
    """(mixed share of groups, share of points in mixed groups, point agreement with the group
    majority) over the patches (``side_m`` None) or over in-plane squares of ``side_m``."""
    counts = patches.n_points
    pid = np.repeat(np.arange(patches.n_patches), counts)
    own = patches.order
    if side_m is None:
        group = pid
    else:
        x = points_xyz[own] - patches.centroids[pid]
        cu = np.floor(np.einsum("ij,ij->i", x, patches.basis_uv[pid, 0]) / side_m).astype(np.int64)
        cv = np.floor(np.einsum("ij,ij->i", x, patches.basis_uv[pid, 1]) / side_m).astype(np.int64)
        cu -= cu.min()
        cv -= cv.min()
        key = (pid * (int(cu.max()) + 1) + cu) * (int(cv.max()) + 1) + cv
        group = np.searchsorted(unique_sorted(key), key)
    n = np.bincount(group).astype(np.float64)
    share = np.bincount(group, weights=suspicious[own].astype(np.float64)) / np.maximum(n, 1)
    big = n >= 10
    mixed = big & (share > 0.2) & (share < 0.8)
    agree = np.where(share >= 0.5, share, 1.0 - share)
    return (float(mixed.sum() / max(big.sum(), 1)), float(n[mixed].sum() / max(n[big].sum(), 1)),
            float((agree * n)[big].sum() / max(n[big].sum(), 1)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 12])
    args = ap.parse_args()
    rows = []
    for seed in args.seeds:
        m = synth_map(args.preset, seed)
        lab = m.labels
        share = np.bincount(lab, minlength=4)[1:] / lab.size
        patches = segment(m.points_xyz, m.times_s, hulls=False)
        susp = lab >= 2
        for side in (None, 3.0, 1.0, 0.5):
            mixed, mixed_pts, agree = square_stats(patches, m.points_xyz, susp, side)
            rows.append([seed, "patch" if side is None else f"{side:g} m square", f"{share[0]:.3f}/{share[1]:.3f}/{share[2]:.3f}",
                         round(mixed, 3), round(mixed_pts, 3), round(agree, 3)])
    print(f"synthetic {args.preset}: truth layout over the default segmentation (groups with >= 10 points)\n")
    print(table(rows, ["seed", "group", "points 1/2/3", "mixed", "points_in_mixed", "agree"]))


if __name__ == "__main__":
    main()
