"""Benchmark: ``mapquality info`` on a 1M-point binary PLY, side by side with open3d's reader.

Run: ``.venv/bin/python bench/info.py [--points 1000000] [--repeat 3]``

A child process writes a binary PLY (x, y, z double at UTM-like coordinates, time double, label
uint8, intensity float32) to a temporary folder and times ``describe_map(read_map(...))`` in-process
(best of ``--repeat``). Then, each in a fresh process:

* ``read_map + describe_map`` (wall time includes interpreter start and imports);
* ``mapquality info FILE``, the whole command, when the console script exists;
* the baseline, open3d's ``o3d.io.read_point_cloud`` (wall time includes its import; the read alone
  is reported too).

Peak memory is each child's peak RSS (``os.wait4``'s ``ru_maxrss``; Linux carries a parent's value
into its children, so this parent stays small and does no heavy work itself). No figure gates
anything (STYLE.md, Tests).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_MAKE = """
import json, sys, time
import numpy as np
from mapquality.io import read_map, write_ply
from mapquality.pointmap import PointMap
from mapquality.summary import describe_map
path, n, repeat = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
rng = np.random.default_rng(0)
pmap = PointMap(
    rng.uniform(-200.0, 200.0, (n, 3)) + [6.0e5, 6.8e6, 50.0],
    times_s=np.sort(rng.uniform(0.0, 600.0, n)),
    fields={"label": rng.integers(0, 4, n).astype(np.uint8), "intensity": rng.random(n).astype(np.float32)},
)
t0 = time.perf_counter()
write_ply(path, pmap)
write_s = time.perf_counter() - t0
del pmap
best = float("inf")
for _ in range(repeat):
    t0 = time.perf_counter()
    d = describe_map(read_map(path))
    best = min(best, time.perf_counter() - t0)
assert d["n_points"] == n
print(json.dumps({"write_s": write_s, "best_s": best}))
"""

_OURS = """
import sys, time
t0 = time.perf_counter()
from mapquality.io import read_map
from mapquality.summary import describe_map
t1 = time.perf_counter()
d = describe_map(read_map(sys.argv[1]))
print(time.perf_counter() - t1, d["n_points"])
"""

_O3D = """
import sys, time
import open3d as o3d
t1 = time.perf_counter()
pc = o3d.io.read_point_cloud(sys.argv[1])
print(time.perf_counter() - t1, len(pc.points))
"""


def _run(cmd: list[str]) -> tuple[float, str, float]:
    """(wall s, stdout, peak RSS MiB) of one child process; raises RuntimeError when it fails."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None
    out, err = proc.stdout.read(), proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        last = err.strip().splitlines()[-1] if err.strip() else ""
        raise RuntimeError(f"exit {proc.returncode}: {last[-70:]}")
    return wall, out, usage.ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description="mapquality info on a large PLY vs open3d's reader")
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    py = sys.executable
    rows: list[tuple[str, str, str, str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "bench.ply")
        _, out, _ = _run([py, "-c", _MAKE, path, str(args.points), str(args.repeat)])
        made = json.loads(out.strip().splitlines()[-1])
        size_mb = Path(path).stat().st_size / 2**20
        rows.append(("read_map + describe_map, in-process (best)", f"{made['best_s']:.3f}", f"{made['best_s']:.3f}", "-"))

        wall, out, rss = _run([py, "-c", _OURS, path])
        rows.append(("read_map + describe_map, fresh process", f"{wall:.3f}", f"{float(out.split()[0]):.3f}", f"{rss:.0f}"))

        exe = shutil.which("mapquality") or str(Path(py).with_name("mapquality"))
        if Path(exe).exists():
            try:
                wall, _, rss = _run([exe, "info", path])
                rows.append(("mapquality info FILE (whole command)", f"{wall:.3f}", "-", f"{rss:.0f}"))
            except RuntimeError as exc:
                rows.append(("mapquality info FILE", f"failed ({exc})", "-", "-"))
        else:
            rows.append(("mapquality info FILE", "n/a (no console script)", "-", "-"))

        try:
            wall, out, rss = _run([py, "-c", _O3D, path])
            rows.append(("baseline: open3d read_point_cloud, fresh process", f"{wall:.3f}",
                         f"{float(out.split()[0]):.3f}", f"{rss:.0f}"))  # fmt: skip
        except RuntimeError as exc:
            rows.append(("baseline: open3d read_point_cloud", f"failed ({exc})", "-", "-"))

    print(f"{args.points:,} points, binary PLY {size_mb:.1f} MiB (x y z time double, label uint8, "
          f"intensity float32); write_ply {made['write_s']:.3f} s")  # fmt: skip
    head = ("what", "wall s", "read s", "peak RSS MiB")
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(4)]
    for r in [head, tuple("-" * w for w in widths), *rows]:
        print("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))))


if __name__ == "__main__":
    main()
