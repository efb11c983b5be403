"""Sparse and voxel-filtered maps: what the noise estimate and the scores do as a map thins.

    .venv/bin/python bench/sparse.py [--data ../shared/data] [--voxels 0 0.1 0.2 0.4]

SLAM systems often save their map voxel-filtered (FAST-LIO's ikd-tree keeps a point per voxel,
LIO-SAM's GlobalMap a voxel grid). The noise sigma every threshold scales with is estimated on
cells that must hold enough points, so on a thin map the cells grow and hold edges and doubled
surfaces as well as noise, and the estimate runs high (``classify`` then says so, and to give
``--sigma``). Printed, one point kept per voxel (the point of least coordinate hash, with its
time and label: as an ikd-tree keeps one):

* **synthetic**: the ``small`` scene at 600,000 points (seed 1, 2 cm range noise; truth from the
  generator), then the same points voxel-filtered; patch accuracy / balanced accuracy with the
  sigma estimated and with ``--sigma 0.02`` (the simulated scanner's), and whether the sparse-map
  notice was given; and the default 150,000-point scene, unfiltered;
* **real**: the three Ouster frames with their poses (per-point time), as posed and with the
  middle frame moved 10 cm along y (a failed scan match, as ``bench/realdata.py``), filtered
  alike; the share of the moved frame's points flagged and of the others' (no truth here), with
  the sigma estimated and with the one estimated on the unfiltered frames;
* **stored**: the fast_gicp Velodyne pair as registered (no time, ``bench/realdata.py``'s "as
  registered"), then at UTM-like coordinates in a float32 file, voxel-filtered at 0.1 m, and
  that with every point written twice; the patches and points flagged, and which note was given.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import synth_map, table

from mapquality.pipeline import MapQualityModel, evaluate_map, prepare
from mapquality.pointmap import PointMap
from mapquality.voxels import coordinate_hash

OUSTER = ("mobile/OS-1-128_v2.3.0_1024x10_lb_n3_points_sensorframe.npz",
          "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt")


def one_per_voxel(xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """Sorted indices of one point per voxel of side ``voxel_m`` (all points for 0)."""
    if voxel_m <= 0:
        return np.arange(xyz.shape[0])
    key = np.floor((xyz - xyz.min(axis=0)) / voxel_m).astype(np.int64)
    span = key.max(axis=0) + 1
    lin = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    order = np.lexsort((coordinate_hash(xyz), lin))
    first = np.r_[True, lin[order][1:] != lin[order][:-1]]
    return np.sort(order[first])


def with_sigma(model: MapQualityModel, sigma_m: float | None) -> MapQualityModel:
    """A copy of ``model`` with ``--sigma`` (None: estimated), as the command line sets it."""
    import copy

    m = copy.copy(model)
    m.config = model.config.with_sigma(sigma_m)
    return m


def synthetic_rows(model: MapQualityModel, voxels: list[float]) -> list[list]:
    rows = []
    cases = [("small, 150k points", synth_map("small", 1), 0.0)]
    dense = synth_map("small", 1, 600_000)
    cases += [(f"small, 600k points, voxel {v:g} m" if v else "small, 600k points", dense, v) for v in voxels]
    for name, pmap, v in cases:
        m = pmap.subset(one_per_voxel(pmap.points_xyz, v))
        t0 = time.perf_counter()
        est = evaluate_map(m, model)
        given = evaluate_map(m, with_sigma(model, 0.02))
        told = any(n.startswith("the map is sparse for estimating its noise") for n in est["notices"])
        rows.append([name, f"{m.n_points:,}", f"{100 * est['sigma_m']:.2f}", "yes" if told else "no",
                     f"{est['accuracy']:.3f} / {est['balanced_accuracy']:.3f}",
                     f"{given['accuracy']:.3f} / {given['balanced_accuracy']:.3f}",
                     f"{time.perf_counter() - t0:.0f}"])
    return rows


def ouster_rows(data: Path, model: MapQualityModel, voxels: list[float]) -> list[list]:
    d = np.load(data / OUSTER[0])
    x = d["xyz"].astype(np.float64)
    t = (d["t_ns"] - d["t_ns"].min()) / 1e9
    K = np.loadtxt(data / OUSTER[1]).reshape(-1, 3, 4)
    frame = np.minimum((t / 0.1).astype(int), K.shape[0] - 1)  # 10 Hz: 0.1 s per frame
    moved_K = K.copy()
    moved_K[1, 1, 3] += 0.10
    def place(P: np.ndarray) -> np.ndarray:
        return np.einsum("nij,nj->ni", P[frame, :, :3], x) + P[frame, :, 3]

    sigma0 = float(prepare(PointMap(place(K), t), model.config).patches.sigma_m)  # the unfiltered map's
    rows = []
    for v in voxels:
        for name, P in (("as posed", K), ("middle frame 10 cm off", moved_K)):
            xyz = place(P)
            idx = one_per_voxel(xyz, v)
            pmap = PointMap(xyz[idx], t[idx])
            moved = frame[idx] == 1
            cells = []
            for sigma in (None, sigma0):  # estimated; the unfiltered map's
                m = with_sigma(model, sigma)
                pm = prepare(pmap, m.config)
                pred = m.predict(pm)
                flagged = pred.point_pred > 1
                cells.append(f"{100 * pm.patches.sigma_m:.2f}: {flagged[moved].mean():.3f} / {flagged[~moved].mean():.3f}")
            rows.append([f"Ouster, {name}", f"{v:g}" if v else "none", f"{pmap.n_points:,}", *cells])
    return rows


FAST_GICP = ("mobile/fast_gicp_251370668.pcd", "mobile/fast_gicp_251371071.pcd", "mobile/fast_gicp_relative.txt")
UTM_OFFSET = np.array([512345.0, 5403210.0, 123.0])


def write_float32_ply(path: Path, xyz: np.ndarray) -> None:
    """x y z as float32, as a tool that stores every coordinate in single precision writes them."""
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {xyz.shape[0]}\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n")
    path.write_bytes(head.encode() + np.ascontiguousarray(xyz, dtype="<f4").tobytes())


def storage_rows(data: Path, model: MapQualityModel, tmp: Path) -> list[list]:
    """The fast_gicp pair as registered (no time), stored as some SLAM tools store maps."""
    from mapquality.io import read_map, reading_notices
    from mapquality.pipeline import duplicate_notice

    a = read_map(data / FAST_GICP[0]).world_xyz()
    b = read_map(data / FAST_GICP[1]).world_xyz()
    T = np.loadtxt(data / FAST_GICP[2])
    xyz = np.vstack([a, b @ T[:3, :3].T + T[:3, 3]])
    write_float32_ply(tmp / "utm32.ply", xyz + UTM_OFFSET)
    v = xyz[one_per_voxel(xyz, 0.1)]
    cases = [("as given (double)", PointMap(xyz)),
             ("at UTM coordinates, stored float32", read_map(tmp / "utm32.ply")),
             ("voxel 0.1 m", PointMap(v)),
             ("voxel 0.1 m, every point written twice", PointMap(np.vstack([v, v])))]
    rows = []
    for name, pmap in cases:
        pm = prepare(pmap, model.config)
        pred = model.predict(pm)
        notes = [n for n in (*reading_notices(pmap), duplicate_notice(pmap)) if n]
        said = "; ".join("float32" if "single precision" in n else "repeats" for n in notes) or "-"
        rows.append([f"fast_gicp, {name}", f"{pmap.n_points:,}", f"{int((pred.patch_pred > 1).sum())} / {pm.n_patches}",
                     f"{(pred.point_pred > 1).mean():.3f}", f"{100 * pm.patches.sigma_m:.2f}", said])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.4])
    ap.add_argument("--model", default=None, help="a model file or bundled name (default: the bundled model)")
    args = ap.parse_args()
    from mapquality.pipeline import model_path

    model = MapQualityModel.load(model_path(args.model))
    voxels = sorted(set(args.voxels) | {0.0})
    print(table(synthetic_rows(model, voxels),
                ["map", "points", "sigma est. cm", "sparse notice", "acc / bal. (estimated)",
                 "acc / bal. (--sigma 0.02)", "s"]))
    if (args.data / OUSTER[0]).exists():
        print()
        print("Ouster: sigma cm used: share of the middle frame's points flagged / of the other frames'")
        print(table(ouster_rows(args.data, model, voxels),
                    ["map", "voxel m", "points", "sigma estimated", "sigma of the unfiltered map"]))
        print()
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            print(table(storage_rows(args.data, model, Path(tmp)),
                        ["map", "points", "flagged patches", "points flagged", "sigma cm", "note"]))
    else:
        print(f"\n(no {args.data / OUSTER[0]}: the real rows need ../shared/data)")


if __name__ == "__main__":
    main()
