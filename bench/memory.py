"""The memory `prepare` adds to a loaded map, per point, with its steps overlapped and one after
the other: where `mapquality.memory.OVERLAPPED_BYTES_PER_POINT` / `SERIAL_BYTES_PER_POINT`
come from.

    .venv/bin/python bench/memory.py [--presets paper large]

Each preset's test map (seed 22, as bench/pipeline.py) runs in a fresh process per mode (the
resident set sampled every 5 ms from /proc/self/statm, read and prepare separately), so one
mode's freed pages do not hide the other's peak. Printed: the peak after reading, the peak of
prepare, and the difference per point beside the constants the pipeline uses.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CACHE, synth_map, table  # noqa: E402

PROBE = r"""
import json, os, sys, threading, time
page = os.sysconf("SC_PAGE_SIZE")
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * page
peak = [0]
done = [False]
def sample():
    while not done[0]:
        peak[0] = max(peak[0], rss()); time.sleep(0.005)
threading.Thread(target=sample, daemon=True).start()
from mapquality.io import read_map
from mapquality.pipeline import MapQualityModel, default_model_path, prepare
model = MapQualityModel.load(default_model_path())
m = read_map(sys.argv[1])
time.sleep(0.02)
after_read = max(peak[0], rss())
peak[0] = rss()
prepare(m, model.config)
time.sleep(0.02)
done[0] = True
print(json.dumps({"n": m.n_points, "read": after_read, "prepare": peak[0]}))
"""


def probe(path: Path, serial: bool) -> dict:
    env = dict(os.environ, MAPQUALITY_SERIAL="1" if serial else "0")
    out = subprocess.run([sys.executable, "-c", PROBE, str(path)], env=env, capture_output=True, text=True,
                         check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    from mapquality.memory import OVERLAPPED_BYTES_PER_POINT, SERIAL_BYTES_PER_POINT

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["paper", "large"])
    args = ap.parse_args()
    rows = []
    for preset in args.presets:
        synth_map(preset, 22)  # cached as NPZ
        path = CACHE / f"{preset}_22_default.npz"
        for serial, const in ((False, OVERLAPPED_BYTES_PER_POINT), (True, SERIAL_BYTES_PER_POINT)):
            r = probe(path, serial)
            mb = 1024.0**2
            rows.append([preset, f"{r['n']:,}", "one after the other" if serial else "overlapped",
                         f"{r['read'] / mb:.0f}", f"{r['prepare'] / mb:.0f}",
                         f"{(r['prepare'] - r['read']) / r['n']:.0f}", str(const)])
    print(table(rows, ["preset", "points", "steps", "peak after read MB", "peak of prepare MB",
                       "added bytes / point", "pipeline's constant"]))


if __name__ == "__main__":
    main()
