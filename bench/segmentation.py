"""Benchmark: plane-patch segmentation vs Open3D ``detect_planar_patches``.

For synthetic maps of about 0.3M, 1M and 3M points (``mapquality.synth.synthesize`` when available,
otherwise a built-in town of boxes, see :func:`fallback_scene`), runs in separate subprocesses (so
each peak RSS is its own):

* ``ours``: :func:`mapquality.segmentation.segment` (region growing + PatchSet statistics);
* ``ours-assign``: :func:`mapquality.segmentation.segment_assignment` alone (no statistics);
* ``open3d``: ``estimate_normals`` (KNN 30) + ``detect_planar_patches`` with the parameters of
  Open3D's planar-patch tutorial (normal variance 60 deg, coplanarity 75 deg, outlier ratio 0.75,
  KNN 30), both counted in;
* ``open3d-default``: ``estimate_normals()`` and ``detect_planar_patches()`` with all defaults; each point then goes to the first patch
  whose oriented box contains it (``get_point_indices_within_bounding_box``);
* ``cli`` (when the console script and a map reader exist): the whole
  ``mapquality segment MAP -o OUT.ply`` process, wall time and peak RSS.

Quality against the true ``surface``: spc and mIoU from
:func:`mapquality.segmentation.segmentation_scores`.

The synthetic maps are built with pose errors (drift, failed scan matches, missed loop closures:
about a third of the points are displaced), so a true surface is not one plane in the map. Rows
``ours@true`` and ``open3d@true`` (synthetic scenes up to ``--open3d-max`` points) segment the
same points placed with the true poses: the difference to ``ours`` / ``open3d`` is what the
map's own errors cost. ``ours-sensor`` runs the assignment with ``sigma`` given as the simulated
sensor's range noise (2 cm; ``--sigma`` on the command line) instead of estimated.

Run: ``.venv/bin/python bench/segmentation.py [--sizes 300000 1000000 3000000] [--no-open3d]
[--paired K]``; ``--paired K`` then times Open3D and the ``segment`` process K more times each,
alternating, and prints each pair's ratio and their median (one run of each is at the mercy of the
machine's drift: Open3D's time has ranged 12.7-25 s on the 1.3M map here).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
CACHE = Path(os.environ.get("MAPQUALITY_BENCH_CACHE", HERE / ".cache"))


# ----------------------------------------------------------------------------- scenes


def _plane(rng: np.random.Generator, o, e1, e2, n: int, sigma: float) -> np.ndarray:
    o, e1, e2 = (np.asarray(x, dtype=np.float64) for x in (o, e1, e2))
    nrm = np.cross(e1, e2)
    nrm /= np.linalg.norm(nrm)
    uv = rng.random((n, 2))
    return o + uv[:, :1] * e1 + uv[:, 1:] * e2 + rng.normal(0.0, sigma, (n, 1)) * nrm


def fallback_scene(
    n_points: int, seed: int = 0, sigma: float = 0.02
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A town of box buildings on a ground plane, with recessed windows, doubled facades and clutter.

    Returns points (N, 3), times (N,), surface (N,) int32 (-1 = clutter).
    """
    rng = np.random.default_rng(seed)
    rects: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    side = 40.0 * np.sqrt(n_points / 1.0e6)  # keep density ~constant across sizes
    # ground: road and raised pavement blocks
    rects.append(
        (np.array([0.0, 0.0, 0.0]), np.array([2 * side, 0, 0]), np.array([0, 2 * side, 0]))
    )
    nb = max(2, int(side / 10))
    for i in range(nb):
        for j in range(nb):
            x0, y0 = i * 2 * side / nb + 3.0, j * 2 * side / nb + 3.0
            w, d = 2 * side / nb - 6.0, 2 * side / nb - 6.0
            h = rng.uniform(5.0, 14.0)
            rects.append(
                (np.array([x0 - 1, y0 - 1, 0.15]), np.array([w + 2, 0, 0]), np.array([0, d + 2, 0]))
            )
            # four facades, each split into bays with recessed windows (separate planes)
            for o, a in (
                ((x0, y0, 0.15), (w, 0, 0)),
                ((x0 + w, y0, 0.15), (0, d, 0)),
                ((x0 + w, y0 + d, 0.15), (-w, 0, 0)),
                ((x0, y0 + d, 0.15), (0, -d, 0)),
            ):
                o, a = np.array(o), np.array(a)
                L = np.linalg.norm(a)
                u = a / L
                out = np.cross(u, [0, 0, 1.0])
                rects.append((o, a, np.array([0, 0, h])))
                for k in range(int(L // 4)):
                    c = o + u * (4 * k + 1.2)
                    rects.append((c - out * 0.15 + [0, 0, 1.5], u * 1.6, np.array([0, 0, 1.4])))
            rects.append((np.array([x0, y0, h + 0.15]), np.array([w, 0, 0]), np.array([0, d, 0])))
    areas = np.array([np.linalg.norm(np.cross(e1, e2)) for _, e1, e2 in rects])
    n_clutter = int(0.05 * n_points)
    counts = rng.multinomial(n_points - n_clutter, areas / areas.sum())
    parts = [_plane(rng, o, e1, e2, int(c), sigma) for (o, e1, e2), c in zip(rects, counts)]
    surf = np.repeat(np.arange(len(rects), dtype=np.int32), counts)
    pts = np.concatenate(parts)
    # doubled facades: a quarter of the buildings' first facade mapped again 0.25 m out
    dbl = []
    dsurf = []
    for r in range(1, len(rects)):
        o, e1, e2 = rects[r]
        if e2[2] > 4 and rng.random() < 0.25:
            m = surf == r
            nrm = np.cross(e1, e2)
            nrm /= np.linalg.norm(nrm)
            q = pts[m][: int(m.sum()) // 3] + nrm * 0.25
            dbl.append(q)
            dsurf.append(np.full(len(q), r, dtype=np.int32))
    # clutter blobs (foliage): Gaussian balls of 0.6 m
    centres = rng.random((max(1, n_clutter // 400), 3)) * [2 * side, 2 * side, 4.0]
    cl = centres[rng.integers(0, len(centres), n_clutter)] + rng.normal(0, 0.6, (n_clutter, 3))
    pts = np.concatenate([pts, *dbl, cl])
    surf = np.concatenate([surf, *dsurf, np.full(n_clutter, -1, dtype=np.int32)])
    perm = rng.permutation(len(pts))
    pts, surf = pts[perm], surf[perm]
    times = np.sort(rng.random(len(pts))) * 600.0
    return pts, times, surf


def load_scene(n_points: int, seed: int) -> tuple[Path, str]:
    """Write (once) the scene as NPZ under the cache; returns its path and the generator's name."""
    CACHE.mkdir(parents=True, exist_ok=True)
    try:
        import mapquality.synth  # noqa: F401  (is the generator there?)

        gen = "synth"
    except ImportError:
        gen = "fallback"
    path = CACHE / f"seg_{gen}2_{n_points}_{seed}.npz"
    if not path.exists():
        if gen == "synth":
            from mapquality.synth import preset_config, simulate

            preset = "paper" if n_points <= 2_000_000 else "large"
            # simulate() is what synthesize() runs: the same map, plus the true-frame returns
            run = simulate(preset_config(preset, n_points=n_points), seed)
            pts, times, surf = run.map_xyz, run.returns.times_s, run.returns.surface
            true_xyz = run.returns.xyz
            noise = run.config.noise_sigma_m
        else:
            pts, times, surf = fallback_scene(n_points, seed)
            true_xyz = pts
            noise = 0.02
        np.savez(path, xyz=pts, time=times, surface=np.asarray(surf, dtype=np.int32),
                 true_xyz=true_xyz, noise_sigma_m=noise)
    return path, gen


# ----------------------------------------------------------------------------- workers


def _peak_mb() -> float:
    """Peak RSS of this process (VmHWM; ru_maxrss would include the parent's pre-exec peak)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _worker(method: str, path: str) -> dict:
    d = np.load(path)
    method, _, frame = method.partition("@")
    pts = d["true_xyz"] if frame == "true" else d["xyz"]
    times, surf = d["time"], d["surface"]
    from mapquality.segmentation import segment, segment_assignment, segmentation_scores

    t0 = time.perf_counter()
    c0 = time.process_time()
    extra: dict = {}
    if method == "ours":
        ps = segment(pts, times)
        assignment = ps.assignment
        extra = {"sigma_m": ps.sigma_m, "voxel": ps.info.get("voxel_size_m")}
    elif method == "ours-assign":
        assignment, sigma, _, _ = segment_assignment(pts)
        extra = {"sigma_m": sigma}
    elif method == "ours-sensor":  # sigma = the sensor's range noise, as a user may give it
        from mapquality.segmentation import SegmentationConfig

        sigma = float(d["noise_sigma_m"]) if "noise_sigma_m" in d.files else 0.02
        assignment = segment_assignment(pts, SegmentationConfig(sigma_m=sigma))[0]
        extra = {"sigma_m": sigma}
    elif method == "ours-notile":
        from mapquality.segmentation import SegmentationConfig

        assignment = segment_assignment(pts, SegmentationConfig(tile_size_m=None))[0]
    elif method == "open3d-default":
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pc.estimate_normals()
        boxes = pc.detect_planar_patches()
        assignment = np.full(len(pts), -1, dtype=np.int64)
        for k, box in enumerate(boxes):
            idx = np.asarray(box.get_point_indices_within_bounding_box(pc.points), dtype=np.int64)
            idx = idx[assignment[idx] < 0]
            assignment[idx] = k
    elif method == "open3d":
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        knn = o3d.geometry.KDTreeSearchParamKNN(knn=30)
        pc.estimate_normals(knn)
        # the parameters of Open3D's own planar-patch tutorial
        boxes = pc.detect_planar_patches(
            normal_variance_threshold_deg=60,
            coplanarity_deg=75,
            outlier_ratio=0.75,
            min_plane_edge_length=0,
            min_num_points=0,
            search_param=knn,
        )
        assignment = np.full(len(pts), -1, dtype=np.int64)
        for k, box in enumerate(boxes):
            idx = np.asarray(box.get_point_indices_within_bounding_box(pc.points), dtype=np.int64)
            idx = idx[assignment[idx] < 0]
            assignment[idx] = k
    else:
        raise SystemExit(f"unknown method {method}")
    seconds = time.perf_counter() - t0
    cpu = time.process_time() - c0  # all threads of this process (Open3D uses several)
    sc = segmentation_scores(assignment, surf)
    rss = _peak_mb()
    if frame:
        method = f"{method}@{frame}"
    return {"method": method, "seconds": seconds, "cpu_s": cpu, "peak_mb": rss, **sc, **extra}


def _run_sub(method: str, path: Path) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--worker", method, str(path)],
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        return {"method": method, "error": out.stderr.strip().splitlines()[-1:]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def _run_cli(path: Path, n: int) -> dict | None:
    exe = Path(sys.executable).parent / "mapquality"
    if not exe.exists():
        return None
    tmp = Path(tempfile.mkdtemp(prefix="segbench_"))
    try:
        d = np.load(path)
        src = tmp / "map.ply"
        try:
            from mapquality.io import write_map
            from mapquality.pointmap import PointMap

            write_map(src, PointMap(d["xyz"], d["time"], fields={"surface": d["surface"]}))
        except Exception as exc:  # noqa: BLE001  (report any writer failure, keep benchmarking)
            return {"method": "cli", "error": f"cannot write PLY: {exc}"}
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [str(exe), "segment", str(src), "-o", str(tmp / "out.ply")],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        _, status, ru = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - t0
        cpu = ru.ru_utime + ru.ru_stime
        err = proc.stderr.read().decode() if proc.stderr else ""
        if os.waitstatus_to_exitcode(status) != 0:
            return {"method": "cli", "error": err.strip()[-200:]}
        # ru_maxrss of an exec'd child can include this process's peak at fork time
        return {"method": "cli", "seconds": seconds, "cpu_s": cpu, "peak_mb": ru.ru_maxrss / 1024.0}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _paired_runs(path: Path, n: int, k: int) -> list[tuple[float, float]]:
    """``k`` (Open3D seconds, ``mapquality segment`` process seconds) pairs, run one after the
    other, so that both of a pair see the machine in about the same state."""
    pairs = []
    for _ in range(k):
        o3 = _run_sub("open3d", path)
        c = _run_cli(path, n)
        if "seconds" in o3 and c is not None and "seconds" in c:
            pairs.append((float(o3["seconds"]), float(c["seconds"])))
    return pairs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[300_000, 1_300_000, 3_000_000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-open3d", action="store_true")
    ap.add_argument(
        "--open3d-max", type=int, default=1_500_000, help="skip Open3D above this many points"
    )
    ap.add_argument(
        "--paired", type=int, default=0, metavar="K",
        help="then run Open3D and the `mapquality segment` process K more times each, alternating, "
             "and print every pair's ratio and the median (this machine's timings drift)",
    )
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(_worker(*args.worker)))
        return
    rows = []
    paired: list[tuple[int, list[tuple[float, float]]]] = []
    for n in args.sizes:
        path, gen = load_scene(n, args.seed)
        methods = ["ours", "ours-assign", "ours-notile"]
        if not args.no_open3d and n <= args.open3d_max:
            methods += ["open3d", "open3d-default"]
        if gen == "synth" and n <= args.open3d_max:
            # the same points placed with the TRUE poses: what the map's own errors cost
            methods += ["ours@true", "ours-sensor", "ours-sensor@true"]
            methods += [] if args.no_open3d else ["open3d@true"]
        for m in methods:
            r = _run_sub(m, path)
            r["n"] = n
            r["gen"] = gen
            rows.append(r)
            print(json.dumps(r), file=sys.stderr, flush=True)
        c = _run_cli(path, n)
        if c is not None:
            c["n"] = n
            rows.append(c)
        if args.paired and c is not None and "open3d" in methods:
            paired.append((n, _paired_runs(path, n, args.paired)))
    hdr = [
        "n",
        "method",
        "seconds",
        "cpu_s",
        "peak_mb",
        "spc",
        "miou",
        "purity",
        "n_patches",
        "coverage",
        "sigma_m",
    ]
    print("  ".join(f"{h:>11}" for h in hdr))
    for r in rows:
        if "error" in r:
            print(f"{r['n']:>11}  {r['method']:>11}  error: {r['error']}")
            continue
        print(
            "  ".join(
                f"{r.get(h, ''):>11.4g}" if isinstance(r.get(h), float) else f"{r.get(h, '')!s:>11}"
                for h in hdr
            )
        )
    by_n: dict[int, dict[str, dict]] = {}
    for r in rows:
        by_n.setdefault(r["n"], {})[r["method"]] = r
    for n, d in by_n.items():
        for base in ("open3d", "open3d-default"):
            o3 = d.get(base, {})
            for name in ("ours", "ours-assign", "cli"):
                r = d.get(name, {})
                if "seconds" in o3 and "seconds" in r:
                    print(
                        f"n={n}: {base} / {name}: wall {o3['seconds'] / r['seconds']:.1f}x, "
                        f"cpu {o3['cpu_s'] / r['cpu_s']:.1f}x"
                    )
    for n, pairs in paired:
        if not pairs:
            print(f"n={n}: paired runs failed")
            continue
        o3, cl = np.array(pairs).T
        ratio = o3 / cl
        print(f"n={n}: {len(pairs)} paired runs, open3d / cli: "
              + " ".join(f"{v:.1f}x" for v in ratio)
              + f"; median {np.median(ratio):.1f}x (open3d {o3.min():.1f}-{o3.max():.1f} s, "
              f"cli {cl.min():.2f}-{cl.max():.2f} s)")
    ours = [
        (r["n"], r["seconds"], r["cpu_s"]) for r in rows if r["method"] == "ours" and "seconds" in r
    ]
    if len(ours) >= 2:
        (n0, t0, c0), (n1, t1, c1) = ours[0], ours[-1]
        print(f"scaling ours: {n1 / n0:.1f}x points -> wall {t1 / t0:.1f}x, cpu {c1 / c0:.1f}x")


if __name__ == "__main__":
    main()
