"""Benchmark: ``synthesize`` per preset — points, label shares, seconds per step, against the target.

Run: ``.venv/bin/python bench/synth.py [--presets small paper] [--seed 1] [--segment]``

For each preset, prints the number of points, the share of each truth label (1 plausible, 2 local
mapping error, 3 missed loop closure), the wall-clock seconds of each step (scene, ray casting,
voxel filter, truth) and in total, side by side with the target (small: a few seconds; paper: under 60 s; large:
no target). With ``--segment`` it also runs :func:`mapquality.segmentation.segment` on the result and
prints the number of plane patches (the paper's map has ~1,400) and the patch-level label shares
(majority label per patch). No figure gates anything (STYLE.md, Tests).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mapquality.synth import synthesize

TARGET_S = {"small": 10.0, "paper": 60.0, "large": None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["small", "paper"], choices=list(TARGET_S))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--segment", action="store_true", help="also segment and count patches")
    args = ap.parse_args()
    print(f"{'preset':8} {'points':>9} {'plaus.':>7} {'local':>7} {'loop':>7} "
          f"{'scene s':>8} {'cast s':>7} {'voxel s':>8} {'truth s':>8} {'total s':>8} {'target s':>9}")
    for preset in args.presets:
        t0 = time.perf_counter()
        m = synthesize(preset=preset, seed=args.seed)  # type: ignore[arg-type]
        total = time.perf_counter() - t0
        sh = np.bincount(m.fields["label"], minlength=4)[1:] / m.n_points
        sec = m.metadata["seconds"]
        tgt = TARGET_S[preset]
        print(f"{preset:8} {m.n_points:9d} {sh[0]:7.3f} {sh[1]:7.3f} {sh[2]:7.3f} "
              f"{sec['scene']:8.2f} {sec['raycast']:7.2f} {sec['voxel']:8.2f} {sec['truth']:8.2f} {total:8.2f} "
              f"{'-' if tgt is None else f'< {tgt:.0f}':>9}")
        if args.segment:
            from mapquality.segmentation import segment

            t1 = time.perf_counter()
            ps = segment(m.points_xyz, m.times_s)
            a, lab = ps.assignment, m.fields["label"]
            cnt = np.stack([np.bincount(a[a >= 0], weights=(lab[a >= 0] == c), minlength=ps.n_patches)
                            for c in (1, 2, 3)], axis=1)
            maj = np.bincount(cnt.argmax(axis=1), minlength=3) / max(ps.n_patches, 1)
            print(f"{'':8} segment: {ps.n_patches} patches (paper: ~1,400), "
                  f"{np.mean(a >= 0):.2f} of points in patches, patch shares "
                  f"{maj[0]:.3f} / {maj[1]:.3f} / {maj[2]:.3f}, {time.perf_counter() - t1:.1f} s")


if __name__ == "__main__":
    main()
