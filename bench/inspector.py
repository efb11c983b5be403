"""Inspector speed on the real pipeline: start -> first coloured map, one click, one relabel, one retrain.

Run: ``.venv/bin/python bench/inspector.py [--presets small paper] [--no-browser]``.

For each preset a synthetic map (``mapquality.synth.synthesize(preset=..., seed=1)``) is written to a
temporary PLY, then a fresh Python process starts the inspector on it, so "first coloured map" counts
everything a user waits for after ``mapquality serve MAP``: interpreter start, imports, viser, reading,
segmentation, graph, features, both CRF stages, the label store. With Debian's chromium and playwright
a headless page is connected, so a relabel's time includes computing and sending the colours to a
real client (without a client there is nothing to send and the figure would flatter us). The retrain
(paper map only) learns from the map's ground-truth labels as hand labels (every patch: more
than the bundled synthetic maps hold, so the Train tab's default leaves those out; they are made
in the background after loading all the same, and waited for first: ``prior wait``): the final
fit, its prediction (when the new colours are applied), then 3 spatial-block validation folds.

Prints one row per preset with the issue-5 targets beside the figures. Not a test: it never gates CI.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

TARGETS = {"first_coloured_s": 15.0, "relabel_ms": 100.0, "retrain_s": 10.0}
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def child(path: Path, t_launch: float, *, retrain: bool, browser: bool) -> dict[str, Any]:
    """Runs in the fresh process: start the server on ``path`` and time it."""
    import numpy as np

    from app.server import run_server

    srv = run_server(path, None, port=_port(), block=False, work_dir=path.parent / "work")
    out: dict[str, Any] = {}
    try:
        if not srv.wait_ready(600):
            raise SystemExit(f"not ready after 600 s: {srv.status_text}")
        out["first_coloured_s"] = time.time() - t_launch
        s = srv.session
        out.update(points=s.prepared.pmap.n_points, patches=s.n_patches,
                   timings={k: round(v, 2) for k, v in {**s.prepared.timings_s, **s.prediction.timings_s}.items()})
        pw = None
        if browser and Path(CHROMIUM).exists():
            try:
                from playwright.sync_api import sync_playwright

                pw = sync_playwright().start()
            except ImportError:
                pw = None
        clients = 0
        if pw is not None:
            b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = b.new_page(viewport={"width": 1280, "height": 800})
            t0 = time.time()
            page.goto(f"http://127.0.0.1:{srv.port}/")
            page.get_by_text("points ·").first.wait_for(timeout=120_000)
            deadline = time.time() + 60
            while time.time() < deadline and not any(u.cloud is not None for u in srv._uis.values()):
                time.sleep(0.05)
            out["page_shows_map_s"] = time.time() - t0
            clients = len(srv._uis)
        out["clients"] = clients
        order = np.argsort(-s.prepared.patches.n_points)
        times = [srv.relabel([int(order[k % 10])], 1 + k % 3, client="bench") for k in range(10)]
        out["relabel_ms"] = 1000 * statistics.median(times)
        out["relabel_ms_max"] = 1000 * max(times)
        if clients:
            ui = next(iter(srv._uis.values()))
            cam = srv.camera_state(ui.client)
            centre = s.prepared.patches.centroids[int(order[0])]
            d = centre - cam.position
            ct = []
            for _ in range(5):
                t0 = time.perf_counter()
                p = srv.pick(ui.client, cam.position, d / np.linalg.norm(d))
                srv._select(ui.client, [p] if p >= 0 else [], "replace")
                ct.append(time.perf_counter() - t0)
            out["click_ms"] = 1000 * statistics.median(ct)
        if retrain:
            truth = s.prepared.pmap.labels
            if truth is None:
                raise SystemExit("the synthetic map has no ground-truth labels to train on")
            for code in (1, 2, 3):
                s.store.set_labels(np.flatnonzero(truth == code), code, client="bench")
            # the synthetic prior maps are made in the background after loading, while a user
            # labels; wait for them (their time is printed), then time the retrain itself
            t0 = time.perf_counter()
            srv.prior_training()
            out["prior_wait_s"] = time.perf_counter() - t0
            r = srv.retrain_now()
            if r is not None:
                out.update(retrain_s=r.seconds, retrain_applied_s=r.fit_seconds,
                           retrain_balanced_acc=float(r.evaluation.get("balanced_accuracy", float("nan"))),
                           retrain_changed=r.n_changed)
        if pw is not None:
            pw.stop()
    finally:
        srv.stop()
    return out


def bench(preset: str, *, retrain: bool, browser: bool) -> dict[str, Any]:
    from mapquality.io import write_ply
    from mapquality.synth import synthesize

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"{preset}.ply"
        write_ply(path, synthesize(preset=preset, seed=1))
        cmd = [sys.executable, __file__, "--child", str(path), "--t-launch", repr(time.time())]
        cmd += ["--retrain"] if retrain else []
        cmd += [] if browser else ["--no-browser"]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False, env={**os.environ, "MAPQUALITY_HOME": d})
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
        if proc.returncode != 0 or not lines:
            raise SystemExit(f"{preset}: child failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
        return json.loads(lines[-1])


def _f(d: dict[str, Any], k: str, fmt: str) -> str:
    v = d.get(k)
    return "–" if v is None else format(v, fmt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["small", "paper"])
    ap.add_argument("--no-browser", action="store_true", help="do not connect a headless chromium page")
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--t-launch", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--retrain", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        print(json.dumps(child(args.child, args.t_launch, retrain=args.retrain, browser=not args.no_browser)))
        return
    rows = []
    for preset in args.presets:
        rows.append((preset, bench(preset, retrain=preset == "paper", browser=not args.no_browser)))
    hdr = (f"{'preset':7} {'points':>9} {'patches':>7} | {'first map s':>11} {'page s':>6} | {'click ms':>8} "
           f"{'relabel ms':>10} | {'retrain s':>9} {'applied s':>9} {'bal.acc':>7} | clients")
    print(hdr)
    print("-" * len(hdr))
    for preset, r in rows:
        print(f"{preset:7} {r['points']:9d} {r['patches']:7d} | {r['first_coloured_s']:11.2f} "
              f"{_f(r, 'page_shows_map_s', '6.2f'):>6} | {_f(r, 'click_ms', '8.1f'):>8} {r['relabel_ms']:10.1f} | "
              f"{_f(r, 'retrain_s', '9.2f'):>9} {_f(r, 'retrain_applied_s', '9.2f'):>9} "
              f"{_f(r, 'retrain_balanced_acc', '7.2f'):>7} | {r['clients']}")
    print(f"{'target':7} {'':9} {'':7} | {TARGETS['first_coloured_s']:11.0f} {'':6} | {'':8} "
          f"{TARGETS['relabel_ms']:10.0f} | {TARGETS['retrain_s']:9.0f}")
    for preset, r in rows:
        print(f"{preset} stage seconds: {r['timings']}")
        if "prior_wait_s" in r:
            print(f"{preset}: waited {r['prior_wait_s']:.1f} s for the synthetic prior maps before retraining")


if __name__ == "__main__":
    main()
