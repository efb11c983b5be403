"""Real scans, registered right and wrong: does the bundled model flag what a bad registration doubles?

    .venv/bin/python bench/realdata.py [--data ../shared/data]

There is no error truth for the real maps in ../shared/data, but two of them come with the
registration that puts their scans together, so an error can be made on purpose, on real sensor
data, and compared with the registration as given:

* **fast_gicp**: two real Velodyne scans near a building (no time) and the 4x4 transform between
  them. The second scan is placed with that transform, then with it spoilt by a shift along x
  (5, 10, 30 cm) or a turn about the scan's origin (1, 2 degrees), then with none (identity). Each
  map is classified without time, then with one time stamp per scan (1 s apart).
* **Ouster**: three real OS-1-128 frames (per-point time, 0.3 s in all) in the sensor frame and
  their three poses. The frames are placed with their poses, then with the middle frame's pose
  spoilt (a failed scan match of one frame: 10 cm along y, or 1 degree of yaw), then all in the
  sensor frame (no poses: the sensor moved 25 cm per frame); and as posed but deskewed, every
  point placed with the pose at its own time (:func:`mapquality.io.assemble_scans`), with each
  pose taken as of its frame's start, middle or end (the files do not say).
* **sample_c** (airborne, 4 flight lines over 287 s, per-point GPS time): as given, then with its
  largest line raised by 0.3 and 1 ft (a strip misaligned in height); read as metres (what the
  file says nothing against) and in feet (``--units ft``: analysed in metres); and again with the
  bundled airborne model (``--model aerial``, :mod:`mapquality.synth.aerial`); and in feet
  without its GPS time (time "none": what a LAS file of point format 0 or 2 gives), by both.
* **the other surveys** (autzen_trim, one line, in feet by its file; autzen-thin, 9 lines
  thinned to 10k points, no unit declared; warsaw_small, 2 lines; a Lambert-93 tile, one line):
  as published, by both models, with and without their time; no error is known in them, so a
  flag is a false alarm or an error nobody has pointed out.

What a wrong registration *visibly* doubles (the truth each map is scored against): a point whose
displacement from its right place differs, **along its surface normal**, by at least
``--visible-m`` (3 cm) from that of a point of another scan within ``--near-m`` (15 cm) of it
(both placed right). That is the synthetic maps' truth rule restricted to what geometry can show:
a wall slid along itself, or ground shifted horizontally, is not visible as a second layer and is
not counted. Normals from the 16 nearest points of the rightly placed map.

Printed per map: patches flagged suspicious / all; **recall**, the share of visibly doubled points
whose patch is flagged (points in no patch count as missed); **false alarms**, the share of the
other points whose patch is flagged (**of them far**: those whose patch's copy was found 20 cm
or more away); and how the flagged patches split between local error (2) and
missed loop closure (3); and the median offset of the copy the second-layer evidence found in the
flagged patches (``LayerStats.doubled_offset_m``): the registrations as given are not perfect
either, and a flag there over a copy several centimetres away is not noise; the noise sigma used
and the one estimated (they differ where the estimate is below ``sigma_floor_m``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import table  # noqa: E402

from mapquality.io import assemble_scans, in_metres, read_map, rotation_to_quat_xyzw  # noqa: E402
from mapquality.pipeline import (  # noqa: E402
    MapQualityModel,
    error_regions_of,
    model_path,
    odd_points,
    prepare,
    scan_summary,
    time_windows,
)
from mapquality.pointmap import PointMap, Trajectory  # noqa: E402
from mapquality.per_scan import describe_scans  # noqa: E402

FAST_GICP = ("mobile/fast_gicp_251370668.pcd", "mobile/fast_gicp_251371071.pcd", "mobile/fast_gicp_relative.txt")
AERIAL = "aerial/sample_c.las"
FOOT_M = 0.3048
OUSTER = ("mobile/OS-1-128_v2.3.0_1024x10_lb_n3_points_sensorframe.npz",
          "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt")


def normals(xyz: np.ndarray, k: int = 64) -> np.ndarray:
    """(N, 3) unit normal of each point: smallest PCA axis of its k nearest points."""
    _, nn = cKDTree(xyz).query(xyz, k=k)
    nb = xyz[nn] - xyz[nn].mean(axis=1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return vec[:, :, 0]


def visibly_doubled(right: np.ndarray, placed: np.ndarray, scan: np.ndarray, nrm: np.ndarray,
                    near_m: float, visible_m: float, k: int = 8) -> np.ndarray:
    """(N,) bool, the truth of the module docstring: some point of another scan within ``near_m``
    (right placements) whose displacement differs from this point's by >= ``visible_m`` along
    this point's normal."""
    disp = placed - right
    out = np.zeros(right.shape[0], dtype=bool)
    for s in np.unique(scan):
        mine, other = np.flatnonzero(scan == s), np.flatnonzero(scan != s)
        if other.size == 0:
            continue
        d, j = cKDTree(right[other]).query(right[mine], k=min(k, other.size), distance_upper_bound=near_m)
        d, j = d.reshape(mine.size, -1), j.reshape(mine.size, -1)
        ok = np.isfinite(d)
        q = other[np.where(ok, j, 0)]
        dn = np.einsum("nkj,nj->nk", disp[q] - disp[mine][:, None, :], nrm[mine])
        out[mine] = (ok & (np.abs(dn) >= visible_m)).any(axis=1)
    return out


#: classify's per-scan lines (``mapquality.per_scan.describe_scans``) of the maps scored with their scans
SCAN_LINES: list[str] = []


def score(model: MapQualityModel, xyz: np.ndarray, times: np.ndarray | None, doubled: np.ndarray,
          unit_m: float = 1.0, units: str | None = None, moved: np.ndarray | None = None,
          scan: np.ndarray | None = None, name: str = "", scan_field: str = "scan") -> dict:
    """The printed row; ``unit_m`` is the map's length unit in metres (lengths printed in cm);
    ``units`` (``"ft"``) reads the map in that unit as ``--units`` does (analysed in metres);
    ``moved`` (N,) bool marks the scan, frame or line the case moves: the false alarms are also
    split into those on its points and those on the others', and so are the odd-one-out marks
    of the flagged points (``pipeline.odd_points``)."""
    t0 = time.perf_counter()
    pmap = PointMap(xyz, times, fields={} if scan is None else {scan_field: scan.astype(np.int32)})
    if units is not None:
        pmap = in_metres(pmap, units)
        unit_m = 1.0  # every length of the analysis is in metres then
    pm = prepare(pmap, model.config)
    prediction = model.predict(pm)
    pred = np.asarray(prediction.patch_pred)
    # when the flagged data was built (classify's time windows), seconds from the start
    windows = time_windows(pm, prediction) or []
    # and, for a loop-closure window, the other end of its loop ("with N s")
    when = "; ".join(f"{'local' if w['label'] == 2 else 'loop'} {w['from_start_s'][0]:.0f}-"
                     f"{w['from_start_s'][1]:.0f} s {w['share']:.0%} (odd {w['odd_share']:.2f}"
                     + ("" if w.get("revisited_from_start_s") is None else f", with {w['revisited_from_start_s']:.0f} s")
                     + ")" for w in windows) or "-"
    if scan is not None:
        SCAN_LINES.extend([f"{name}:", *(describe_scans(scan_summary(pm, prediction)) or ["  (no flag)"])])
    a = pm.patches.assignment
    point = np.where(a >= 0, pred[np.maximum(a, 0)], 0)
    flagged = point > 1
    odd = odd_points(pm)
    # a flag whose copy lies 20 cm or more away: more likely structure at a distance (a wall
    # behind a fence, a room seen through a window) than a registration residual
    far_patch = (pred > 1) & (pm.layers.doubled_offset_m * unit_m >= 0.2)
    far = np.where(a >= 0, far_patch[np.maximum(a, 0)], False)
    # where (mapquality.regions): how many places, the first one's size, and the share of its
    # points from the moved data
    places, region = error_regions_of(pm, prediction)
    if places:
        r0 = places[0]
        where = f"{len(places)}: {r0['n_points']:,} pts {r0['extent_m'][0]:.0f}x{r0['extent_m'][1]:.0f} m" + (
            "" if moved is None else f", moved {moved[region == 0].mean():.2f}")
    else:
        where = "-"
    return {
        "flagged": f"{int((pred > 1).sum())} / {pm.n_patches}",
        "local / loop": f"{int((pred == 2).sum())} / {int((pred == 3).sum())}",
        "doubled pts": f"{doubled.mean():.3f}",
        "recall": float(flagged[doubled].mean()) if doubled.any() else float("nan"),
        "false alarms": float(flagged[~doubled].mean()),
        "of them far": float(far[~doubled].mean()),
        # false alarms on the moved data's points / on the rest (a flag on the moved scan's
        # points where no other scan doubles them is flagging the right data)
        "FA moved / rest": "-" if moved is None or not (pred > 1).any() else
        f"{flagged[~doubled & moved].mean():.3f} / {flagged[~doubled & ~moved].mean():.3f}",
        # which side is the odd one out (pipeline.odd_points): of the flagged points of the moved
        # data / of the rest, the share whose patch is (the moved side should be)
        "odd moved / rest": "-" if moved is None or odd is None or not (flagged & moved).any()
        or not (flagged & ~moved).any() else
        f"{odd[flagged & moved].mean():.2f} / {odd[flagged & ~moved].mean():.2f}",
        "copy offset cm": 100.0 * unit_m * float(np.median(pm.layers.doubled_offset_m[pred > 1])) if (pred > 1).any() else float("nan"),
        "sigma cm": 100.0 * unit_m * float(pm.patches.sigma_m or float("nan")),
        "estimate cm": 100.0 * unit_m * float(pm.patches.info.get("sigma_estimate_m", float("nan"))),
        "when": when,
        "places": where,
        "s": time.perf_counter() - t0,
    }


def turn_about(T: np.ndarray, yaw_deg: float, shift: tuple[float, float, float]) -> np.ndarray:
    """``T`` followed by a turn about the z axis through T's origin and a shift (both world)."""
    E = np.eye(4)
    E[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    c = T[:3, 3]
    E[:3, 3] = c - E[:3, :3] @ c + np.asarray(shift)
    return E @ T


def fast_gicp_rows(data: Path, model: MapQualityModel, near_m: float, visible_m: float) -> list[list]:
    a = read_map(data / FAST_GICP[0]).world_xyz()
    b = read_map(data / FAST_GICP[1]).world_xyz()
    T = np.loadtxt(data / FAST_GICP[2])
    scan = np.r_[np.zeros(len(a), int), np.ones(len(b), int)]

    def place(M: np.ndarray) -> np.ndarray:
        return np.vstack([a, b @ M[:3, :3].T + M[:3, 3]])

    right = place(T)
    nrm = normals(right)
    cases = [("as registered", T)]
    cases += [(f"shift {d * 100:.0f} cm", turn_about(T, 0.0, (d, 0.0, 0.0))) for d in (0.05, 0.1, 0.3)]
    cases += [(f"turn {y:g} deg", turn_about(T, y, (0.0, 0.0, 0.0))) for y in (1.0, 2.0)]
    cases += [("unregistered (identity)", np.eye(4))]
    rows = []
    for name, M in cases:
        placed = place(M)
        doubled = visibly_doubled(right, placed, scan, nrm, near_m, visible_m)
        for times, tname in ((None, "none"), (scan.astype(float), "1 s per scan")):
            r = score(model, placed, times, doubled, moved=None if name == "as registered" else scan == 1)
            rows.append(["fast_gicp", name, tname, *r.values()])
    return rows


def ouster_rows(data: Path, model: MapQualityModel, near_m: float, visible_m: float) -> list[list]:
    d = np.load(data / OUSTER[0])
    x = d["xyz"].astype(np.float64)
    t = (d["t_ns"] - d["t_ns"].min()) / 1e9
    K = np.loadtxt(data / OUSTER[1]).reshape(-1, 3, 4)
    frame = np.minimum((t / 0.1).astype(int), K.shape[0] - 1)  # 10 Hz: 0.1 s per frame

    def place(poses: np.ndarray) -> np.ndarray:
        return np.einsum("nij,nj->ni", poses[frame, :, :3], x) + poses[frame, :, 3]

    right = place(K)
    nrm = normals(right)

    def spoil(yaw_deg: float, shift: tuple[float, float, float]) -> np.ndarray:
        P = K.copy()
        M = np.eye(4)
        M[:3, :] = K[1]
        P[1] = turn_about(M, yaw_deg, shift)[:3, :]
        return P

    none = np.tile(np.c_[np.eye(3), np.zeros(3)], (K.shape[0], 1, 1))
    cases = [("with its poses", K), ("middle frame 10 cm off", spoil(0.0, (0.0, 0.1, 0.0))),
             ("middle frame 1 deg off", spoil(1.0, (0.0, 0.0, 0.0))), ("no poses (sensor frame)", none)]
    rows = []
    for name, P in cases:
        placed = place(P)
        doubled = visibly_doubled(right, placed, frame, nrm, near_m, visible_m)
        # the spoilt cases move the middle frame; without poses every frame is off
        r = score(model, placed, t, doubled, moved=frame == 1 if name.startswith("middle") else None,
                  scan=frame, name=f"Ouster, {name}")
        rows.append(["Ouster", name, "per point", *r.values()])
    # as posed, deskewed (`mapquality assemble --deskew`): each point with the pose at its own
    # time; the files do not say which instant of its frame a pose is of, so all three
    scans = [PointMap(x[frame == i], t[frame == i]) for i in range(K.shape[0])]  # times on the poses' clock
    for stamp, at in (("start", 0.0), ("middle", 0.05), ("end", 0.1)):
        traj = Trajectory(0.1 * np.arange(K.shape[0]) + at, K[:, :, 3], rotation_to_quat_xyzw(K[:, :, :3]))
        m = assemble_scans(scans, traj, deskew=True)
        assert m.metadata["scan_times"] == "own"
        r = score(model, m.world_xyz(), m.times_s, np.zeros(m.n_points, dtype=bool))
        rows.append(["Ouster", f"with its poses, deskewed (pose at frame {stamp})", "per point", *r.values()])
    return rows


def aerial_rows(data: Path, model: MapQualityModel, near_m: float, visible_m: float,
                tag: str = "", units_list: tuple[str | None, ...] = (None, "ft"), timed: bool = True) -> list[list]:
    """An airborne survey's flight lines (``point_source_id``), as given and with its largest
    line raised (a strip misaligned in height, the typical airborne error). sample_c's units are
    probably feet (the file does not say; the reader keeps them), so the raises are in feet (0.3 ft
    = 9 cm, 1 ft = 30 cm)."""
    m = read_map(data / AERIAL)
    line = np.asarray(m.fields["point_source_id"]).astype(np.int64)
    ids, counts = np.unique(line, return_counts=True)
    big = line == ids[np.argmax(counts)]
    right = m.points_xyz
    nrm = normals(right)
    # the flight lines interleave at the point spacing, far wider than a mobile scan's: "near"
    # is two median spacings here; the visible offset is visible_m in feet
    spacing = float(np.median(cKDTree(right).query(right, k=2)[0][:, 1]))
    near, visible = max(near_m / FOOT_M, 2.0 * spacing), visible_m / FOOT_M
    rows = []
    for units in units_list:
        for dz in (0.0, 0.3, 1.0):
            placed = right.copy()
            placed[big, 2] += dz
            doubled = visibly_doubled(right, placed, line, nrm, near, visible)
            what = "as given" if dz == 0 else f"largest line raised {dz:g} ft"
            # which flight line classify names (in feet, where the analysis is in metres)
            r = score(model, placed, m.times_s if timed else None, doubled, unit_m=FOOT_M, units=units,
                      moved=big if dz else None, scan=line if units == "ft" else None,
                      name=f"sample_c --units ft{tag}, {what}, time {'per point' if timed else 'none'}"
                           f" (largest line: {int(ids[np.argmax(counts)])})", scan_field="point_source_id")
            rows.append([("sample_c" if units is None else "sample_c --units ft") + tag, what,
                         "per point" if timed else "none", *r.values()])
    return rows


#: The other real airborne surveys, as published (no error known in them): flags on them are
#: false alarms, or errors nobody has pointed out.
SURVEYS = ("aerial/autzen_trim.laz", "aerial/autzen-thin.las", "aerial/warsaw_small.las",
           "aerial/las_with_several_extra_byte_bloc.laz")


def survey_rows(data: Path, models: dict[str, MapQualityModel]) -> list[list]:
    """Each survey as given (read in the unit its file declares), by each model."""
    rows = []
    for name in SURVEYS:
        m = read_map(data / name)
        ps = m.fields.get("point_source_id")
        n_lines = 1 if ps is None else int(np.unique(ps).size)
        for tag, model in models.items():
            for times in (m.times_s, None):  # and as a file without GPS time (point formats 0, 2)
                r = score(model, m.points_xyz, times, np.zeros(m.n_points, dtype=bool))
                rows.append([Path(name).name + tag, f"as given ({n_lines} line{'s' if n_lines > 1 else ''})",
                             "per point" if times is not None else "none", *r.values()])
    return rows


def icp_check(data: Path) -> None:
    """How far a point-to-plane ICP (open3d) moves the fast_gicp transform as given."""
    import open3d as o3d

    a = read_map(data / FAST_GICP[0]).world_xyz()
    b = read_map(data / FAST_GICP[1]).world_xyz()
    T = np.loadtxt(data / FAST_GICP[2])
    A = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
    B = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))
    A.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.5, max_nn=30))
    reg = o3d.pipelines.registration
    for reach in (0.2, 0.1, 0.05):
        res = reg.registration_icp(B, A, reach, T, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(max_iteration=100))
        D = np.linalg.inv(T) @ res.transformation
        turn = np.degrees(np.linalg.norm(Rotation.from_matrix(D[:3, :3]).as_rotvec()))
        print(f"ICP (reach {reach * 100:.0f} cm) moves the given fast_gicp transform by "
              f"{np.linalg.norm(D[:3, 3]) * 100:.1f} cm and {turn:.2f} deg (inlier rmse "
              f"{res.inlier_rmse * 100:.1f} cm)")
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--model", default=None,
                    help="model JSON or bundled model name (default: the default model; the airborne "
                         "survey is also run with the aerial model)")
    ap.add_argument("--near-m", type=float, default=0.15)
    ap.add_argument("--visible-m", type=float, default=0.03)
    ap.add_argument("--sigma-floor-m", type=float, default=None,
                    help="override the model's sigma_floor_m (ablation of the 1 cm floor)")
    ap.add_argument("--same-pose-s", type=float, default=None,
                    help="override the model's layers.same_pose_s (ablation of 0.05 s)")
    ap.add_argument("--timed-stage1", action="store_true",
                    help="give the short recordings (fast_gicp per scan, Ouster) the timed stage 1 too, as "
                         "before pipeline.SHORT_RECORDING_SHARE (an ablation)")
    ap.add_argument("--icp", action="store_true",
                    help="also refine the fast_gicp transform by point-to-plane ICP (open3d) and print the change")
    args = ap.parse_args()
    if not (args.data / FAST_GICP[0]).exists():
        sys.exit(f"error: the shared real data was not found under {args.data} (give --data)")
    model = MapQualityModel.load(model_path(args.model))
    if args.sigma_floor_m is not None:
        seg = dataclasses.replace(model.config.segmentation, sigma_floor_m=args.sigma_floor_m)
        model.config = dataclasses.replace(model.config, segmentation=seg)
    if args.same_pose_s is not None:
        layers = dataclasses.replace(model.config.layers, same_pose_s=args.same_pose_s)
        model.config = dataclasses.replace(model.config, layers=layers)
    if args.timed_stage1:
        model.training_recording_s_ = None  # the model then does not know its recordings were long
    if args.icp:
        icp_check(args.data)
    rows = fast_gicp_rows(args.data, model, args.near_m, args.visible_m)
    rows += ouster_rows(args.data, model, args.near_m, args.visible_m)
    rows += aerial_rows(args.data, model, args.near_m, args.visible_m)
    models = {"": model}
    if model_path(args.model) != model_path("aerial"):
        # the bundled airborne model beside it, on the airborne surveys
        models[", aerial model"] = MapQualityModel.load(model_path("aerial"))
        rows += aerial_rows(args.data, models[", aerial model"], args.near_m, args.visible_m, tag=", aerial model")
        # a survey without GPS time: stage 1 by geometry alone
        for tag, mdl in models.items():
            rows += aerial_rows(args.data, mdl, args.near_m, args.visible_m, tag=tag, units_list=("ft",), timed=False)
    rows += survey_rows(args.data, models)
    print(f"model: {model_path(args.model)}; visibly doubled = normal offset >= "
          f"{args.visible_m * 100:g} cm to another scan's point within {args.near_m * 100:g} cm\n")
    print(table(rows, ["data", "registration", "time", "flagged patches", "local / loop", "doubled pts",
                       "recall", "false alarms", "of them far", "FA moved / rest", "odd moved / rest", "copy offset cm", "sigma cm", "estimate cm", "when (from the start)",
                       "places: first (moved share)", "s"]))
    # which frame to re-check, as `mapquality classify` says it for a map with a scan field
    print("\nper scan (classify's lines; the Ouster frames as scans, sample_c's flight lines):")
    print("\n".join(SCAN_LINES))


if __name__ == "__main__":
    main()
