"""Whole-process time and peak memory of `mapquality train` / `classify` / `evaluate`.

    .venv/bin/python bench/pipeline.py [--presets small paper large] [--skip-open3d]

Each command runs as its own process (what a user runs); time is wall clock, memory is the
process's peak RSS (os.wait4). Side by side: Open3D's ``detect_planar_patches`` on the same map
(normals estimated first, as its docs ask) — plane detection only, the step a user of Open3D
would start from, with no classification at all.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CACHE, synth_map, table  # noqa: E402

from mapquality.io import write_ply  # noqa: E402

BIN = Path(sys.executable).parent
OPEN3D = """
import sys, numpy as np, open3d as o3d
from mapquality.io import read_map
m = read_map(sys.argv[1])
pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(m.points_xyz))
pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
boxes = pc.detect_planar_patches()
print(len(boxes))
"""


def run(cmd: list[str]) -> tuple[float, float, str]:
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = p.stdout.read() if p.stdout else ""
    _, status, usage = os.wait4(p.pid, 0)
    secs = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"command failed: {' '.join(cmd)}\n{out}")
    return secs, usage.ru_maxrss / 1024.0, out.strip().splitlines()[-1] if out.strip() else ""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["small", "paper", "large"])
    ap.add_argument("--skip-open3d", action="store_true")
    ap.add_argument("--write", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.write:
        preset, train_ply, test_ply = args.write
        write_ply(train_ply, synth_map(preset, 21))
        test = synth_map(preset, 22)
        write_ply(test_ply, test)
        (Path(test_ply).parent / "n_points").write_text(str(test.n_points))
        return
    mq = str(BIN / "mapquality")
    rows, ratios = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmpd = Path(tmp)
        for preset in args.presets:
            train_ply, test_ply = tmpd / f"{preset}_train.ply", tmpd / f"{preset}_test.ply"
            # maps are made in a child process: Linux children inherit the parent's peak RSS,
            # so this parent must stay small for the children's figures to be their own
            subprocess.run([sys.executable, __file__, "--write", preset, str(train_ply), str(test_ply)], check=True)
            n_test = int((tmpd / "n_points").read_text())
            model = tmpd / f"{preset}_model.json"
            t, m, _ = run([mq, "train", str(train_ply), "-o", str(model)])
            rows.append([preset, n_test, "mapquality train", t, m])
            t, m, out = run([mq, "classify", str(test_ply), "--model", str(model), "-o", str(tmpd / "out.ply")])
            rows.append([preset, n_test, "mapquality classify", t, m])
            t_classify = t
            t, m, _ = run([mq, "info", str(test_ply)])
            rows.append([preset, n_test, "mapquality info", t, m])
            if not args.skip_open3d:
                t, m, out = run([sys.executable, "-c", OPEN3D, str(test_ply)])
                rows.append([preset, n_test, f"open3d detect_planar_patches ({out} planes)", t, m])
                # the machine's speed drifts; the ratio to Open3D run alongside is steadier
                ratios.append(f"{preset} {t_classify / t:.2f}")
    print(table(rows, ["preset", "points", "process", "wall_s", "peak_MB"]))
    if ratios:
        print("classify / Open3D plane detection (wall time): " + ", ".join(ratios))
    print(f"(synthetic maps cached in {CACHE})")


if __name__ == "__main__":
    main()
