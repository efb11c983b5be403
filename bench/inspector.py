"""Inspector speed: start -> first coloured map, one relabel, one retrain (issue 5 targets).

Run: ``.venv/bin/python bench/inspector.py [--presets small paper]``. Prints one row per preset,
side by side with the targets (15 s, 100 ms, 10 s). Not a test: it never gates CI.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

TARGETS = {"first_coloured_s": 15.0, "relabel_ms": 100.0, "retrain_s": 10.0}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def bench(preset: str, *, retrain: bool) -> dict[str, float]:
    from app.server import run_server
    from mapquality.io import write_ply
    from mapquality.synth import synthesize

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"{preset}.ply"
        pmap = synthesize(preset=preset, seed=1)
        write_ply(path, pmap)
        t0 = time.perf_counter()
        srv = run_server(path, None, port=_port(), block=False, work_dir=Path(d) / "work")
        try:
            if not srv.wait_ready(300):
                raise SystemExit(f"{preset}: not ready after 300 s: {srv.status_text}")
            out = {"points": float(srv.session.prepared.pmap.n_points), "patches": float(srv.session.n_patches),
                   "first_coloured_s": time.perf_counter() - t0}
            s = srv.session
            order = np.argsort(-s.prepared.patches.n_points)
            times = [srv.relabel([int(order[k % 10])], 1 + k % 3, client="bench") for k in range(10)]
            out["relabel_ms"] = 1000 * statistics.median(times)
            if retrain:
                truth = s.prepared.pmap.labels
                if truth is None:
                    raise SystemExit(f"{preset}: synthetic map has no ground-truth labels to train on")
                for code in (1, 2, 3):
                    s.store.set_labels(np.flatnonzero(truth == code), code, client="bench")
                r = srv.retrain_now()
                out["retrain_s"] = float("nan") if r is None else r.seconds
                out["retrain_balanced_acc"] = float("nan") if r is None else float(r.evaluation.get("balanced_accuracy", np.nan))
        finally:
            srv.stop()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--presets", nargs="+", default=["small", "paper"])
    args = ap.parse_args()
    print(f"{'preset':8} {'points':>9} {'patches':>8} {'first map s':>12} {'relabel ms':>11} {'retrain s':>10}   targets: "
          f"{TARGETS['first_coloured_s']:.0f} s / {TARGETS['relabel_ms']:.0f} ms / {TARGETS['retrain_s']:.0f} s")
    for preset in args.presets:
        r = bench(preset, retrain=preset == "paper")
        print(f"{preset:8} {r['points']:9.0f} {r['patches']:8.0f} {r['first_coloured_s']:12.2f} {r['relabel_ms']:11.1f} "
              f"{r.get('retrain_s', float('nan')):10.2f}   (validation balanced accuracy {r.get('retrain_balanced_acc', float('nan')):.2f})")


if __name__ == "__main__":
    main()
