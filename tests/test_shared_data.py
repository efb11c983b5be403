"""Every real third-party file in ../shared/data loads with its documented point count and times."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from mapquality.io import read_map, read_trajectory, write_map
from mapquality.summary import describe_map, format_summary


def _shared_data() -> Path:
    env = os.environ.get("MAPQUALITY_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


DATA = _shared_data()
pytestmark = pytest.mark.skipif(
    not DATA.is_dir(), reason=f"shared test data not found at {DATA} (set MAPQUALITY_SHARED_DATA)"
)

# file -> (points, time span in seconds (approximately) or None for no time, origin shifted)
EXPECTED: dict[str, tuple[int, float | None, bool]] = {
    "aerial/sample_c.las": (14_408, 287.7, True),
    "aerial/autzen-thin.las": (10_653, 74 * 60, True),
    "aerial/autzen_trim.laz": (110_000, 6.5, True),
    "aerial/warsaw_small.las": (3_000, 23.8 * 3600, True),
    "aerial/las_with_several_extra_byte_bloc.laz": (697_721, 6.06, True),
    "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_map-000.ply": (155_000, None, False),
    "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_points_sensorframe.npz": (322_536, 0.3, False),
    "mobile/fast_gicp_251370668.pcd": (69_088, None, False),
    "mobile/fast_gicp_251371071.pcd": (69_792, None, False),
    "mobile/vegetation_1_3.las": (10_683, 1.53, True),
}


def test_every_map_file_is_listed() -> None:
    found = sorted(
        str(p.relative_to(DATA)) for p in DATA.rglob("*") if p.suffix.lower() in (".las", ".laz", ".pcd", ".ply", ".npz")
    )
    assert found == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_shared_map_loads(name: str) -> None:
    n, span, shifted = EXPECTED[name]
    m = read_map(DATA / name)
    assert m.n_points + (0 if m.dropped is None else m.dropped.index.size) == n
    # the fast_gicp scans' beams without a return are (0, 0, 0) rows, left out; no other file has any
    assert m.metadata.get("dropped_at_origin", 0) == {"mobile/fast_gicp_251370668.pcd": 5_032,
                                                       "mobile/fast_gicp_251371071.pcd": 5_107}.get(name, 0)
    assert np.isfinite(m.points_xyz).all()
    assert bool(m.origin_xyz.any()) == shifted
    assert np.abs(m.points_xyz).max() < 1e4  # local coordinates
    if span is None:
        assert m.times_s is None
    else:
        assert m.times_s is not None and m.time_unit in ("s", "ns")
        assert np.ptp(m.times_s) == pytest.approx(span, rel=0.02)
    text = format_summary(describe_map(m))
    assert f"{m.n_points:,} points" in text
    if m.times_s is not None:  # a clock, not per-scan offsets
        from mapquality.io.times import restarting_runs

        assert restarting_runs(m.times_s) is None


def test_large_coordinate_laz_gets_a_whole_metre_origin() -> None:
    m = read_map(DATA / "aerial/las_with_several_extra_byte_bloc.laz")
    assert m.origin_xyz[0] == pytest.approx(6e5, rel=0.3) and m.origin_xyz[1] == pytest.approx(6.8e6, rel=0.05)
    assert (m.origin_xyz == np.round(m.origin_xyz)).all()
    world = m.world_xyz()
    # LAS stores integers times 0.01 m: local + origin reproduces the centimetre grid
    np.testing.assert_allclose(world[:, :2] * 100, np.round(world[:, :2] * 100), rtol=0, atol=1e-6)
    assert {"gps_time"} & set(m.fields) == set() and {"red", "nir", "Deviation"} <= set(m.fields)


def test_las_units_from_the_geokeys_and_the_wkt() -> None:
    # autzen_trim: ProjLinearUnitsGeoKey 9002 (foot); the Lambert-93 file: a WKT2 in metres
    assert read_map(DATA / "aerial/autzen_trim.laz").metadata["linear_unit"] == "foot"
    assert read_map(DATA / "aerial/las_with_several_extra_byte_bloc.laz").metadata["metres_per_unit"] == 1.0
    assert "linear_unit" not in read_map(DATA / "aerial/sample_c.las").metadata


def test_ouster_npz_time_in_nanoseconds() -> None:
    m = read_map(DATA / "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_points_sensorframe.npz")
    assert (m.time_field, m.time_unit) == ("t_ns", "ns")
    assert 0.29 < np.ptp(m.times_s) < 0.31
    assert m.times_s.min() == pytest.approx(991.587364520, abs=1e-9)


def test_kitti_poses_parse() -> None:
    tr = read_trajectory(DATA / "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt", period_s=0.1)
    assert tr.positions_xyz.shape == (3, 3)
    np.testing.assert_array_equal(tr.positions_xyz[0], [0, 0, 0])
    assert tr.positions_xyz[2, 0] == pytest.approx(0.4978255321866780)
    np.testing.assert_allclose(np.linalg.norm(tr.quats_xyzw, axis=1), 1.0)
    assert tr.t_min_s == pytest.approx(0.1)


def _ouster_frames(middle_shift_m: float) -> object:
    """The three real Ouster frames placed with their poses, the middle one shifted along y."""
    from mapquality.pointmap import PointMap

    d = np.load(DATA / "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_points_sensorframe.npz")
    x = d["xyz"].astype(np.float64)
    t = (d["t_ns"] - d["t_ns"].min()) / 1e9
    poses = np.loadtxt(DATA / "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt").reshape(-1, 3, 4)
    poses[1, 1, 3] += middle_shift_m
    frame = np.minimum((t / 0.1).astype(int), 2)
    xyz = np.einsum("nij,nj->ni", poses[frame, :, :3], x) + poses[frame, :, 3]
    return PointMap(xyz, t)


@pytest.mark.slow
def test_a_misplaced_real_frame_is_flagged_and_the_posed_frames_are_not() -> None:
    """Real sensor data, 0.3 s long: a failed registration of one frame (10 cm) must stand out
    against the frames as posed (a same-pose window of a few scans once made such maps blind).
    So short a recording is judged by geometry alone in stage 1 (``SHORT_RECORDING_SHARE``),
    which flags some parallel structure of the posed frames too (6% of the points); the
    misregistered frame flags five times as much."""
    from mapquality.pipeline import MapQualityModel, default_model_path, prepare

    model = MapQualityModel.load(default_model_path())
    flagged = []
    for shift in (0.0, 0.1):
        pm = prepare(_ouster_frames(shift), model.config)
        pred = np.asarray(model.predict(pm).patch_pred)
        a = pm.patches.assignment
        flagged.append(float((np.where(a >= 0, pred[np.maximum(a, 0)], 1) > 1).mean()))
    assert flagged[0] < 0.1
    assert flagged[1] > 4 * max(flagged[0], 0.005)


@pytest.mark.slow
def test_the_misplaced_frame_of_real_scans_is_the_scan_named_odd() -> None:
    """The three real Ouster frames as scans with their KITTI poses (``assemble_scans``, as
    ``mapquality assemble`` reads them): placed exactly as the poses say; with the middle frame
    10 cm off, both sides of the disagreement are flagged alike, but the per-scan summary marks
    the moved frame the odd one out several times as often as the other two; as posed it
    singles out none."""
    from mapquality.io import assemble_scans, read_trajectory
    from mapquality.pipeline import MapQualityModel, classify_map, default_model_path, scan_summary
    from mapquality.pointmap import PointMap

    d = np.load(DATA / "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_points_sensorframe.npz")
    x = d["xyz"].astype(np.float64)
    t = (d["t_ns"] - d["t_ns"].min()) / 1e9
    frame = np.minimum((t / 0.1).astype(int), 2)
    scans = [PointMap(x[frame == i], t[frame == i]) for i in range(3)]
    traj = read_trajectory(DATA / "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt", period_s=0.1)
    posed = assemble_scans(scans, traj)
    order = np.argsort(frame, kind="stable")
    np.testing.assert_allclose(posed.points_xyz, _ouster_frames(0.0).points_xyz[order], atol=1e-9)
    model = MapQualityModel.load(default_model_path())
    odd = []
    for shift in (0.0, 0.1):
        traj.positions_xyz[1, 1] += shift
        _, pred, pm = classify_map(assemble_scans(scans, traj), model)
        rows = scan_summary(pm, pred)["scans"]
        assert [r["scan"] for r in rows] == [0, 1, 2]
        odd.append([r["odd_share"] for r in rows])
    assert max(odd[0]) - min(odd[0]) < 0.1
    assert odd[1][1] > 3 * max(odd[1][0], odd[1][2])


def test_the_assemble_command_deskews_a_real_recording_saved_as_one_file(tmp_path: Path) -> None:
    """`mapquality assemble` on the Ouster recording (one file, three 0.1 s frames, per-point
    nanosecond times) with its KITTI poses a period apart: refused with one pose per file, and
    with --deskew every point placed with the pose at its own time -- the same map as the three
    frames deskewed as separate scans, its `scan` field the frames -- 322,536 points over 0.3 s."""
    import subprocess
    import sys

    from mapquality.io import assemble_scans, read_trajectory
    from mapquality.pointmap import PointMap

    rec = DATA / "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_points_sensorframe.npz"
    kitti = DATA / "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt"
    cmd = [sys.executable, "-m", "mapquality.cli", "assemble", str(rec), "--trajectory", str(kitti), "--period", "0.1"]
    res = subprocess.run([*cmd, "-o", str(tmp_path / "rigid.ply")], capture_output=True, text=True, timeout=300,
                         check=False)
    assert res.returncode == 1 and "scan 0 spans 0.300 s, 3 poses of the trajectory" in res.stderr
    res = subprocess.run([*cmd, "--deskew", "-o", str(tmp_path / "deskewed.ply")], capture_output=True, text=True,
                         timeout=300, check=False)
    assert res.returncode == 0, res.stderr
    assert "322,536 points from 1 file, 3 scans by the poses' intervals (poses at the scans' own times" in res.stdout
    out = read_map(tmp_path / "deskewed.ply")
    d = np.load(rec)
    t = (d["t_ns"] - d["t_ns"].min()) / 1e9
    frame = np.minimum((t / 0.1).astype(int), 2)
    scans = [PointMap(d["xyz"][frame == i].astype(np.float64), t[frame == i]) for i in range(3)]
    split = assemble_scans(scans, read_trajectory(kitti, period_s=0.1), deskew=True)
    order = np.argsort(frame, kind="stable")
    np.testing.assert_allclose(out.world_xyz()[order], split.world_xyz(), atol=1e-4)
    # its scans are the poses' intervals: the three frames
    assert (out.fields["scan"][order] == frame[order]).mean() > 0.999


@pytest.mark.slow
def test_a_raised_airborne_flight_line_is_flagged_and_the_survey_as_given_is_not() -> None:
    """Real airborne data (sample_c: four flight lines minutes apart, a point or so per square
    metre of each): its largest line raised 0.3 ft (9 cm) leaves a sparse copy over the roofs,
    which only the patch-wide layer rule sees; the survey as given must stay unflagged."""
    from mapquality.pipeline import MapQualityModel, default_model_path, prepare
    from mapquality.pointmap import PointMap

    model = MapQualityModel.load(default_model_path())
    m = read_map(DATA / "aerial/sample_c.las")
    line = np.asarray(m.fields["point_source_id"])
    ids, counts = np.unique(line, return_counts=True)
    flagged = []
    for dz in (0.0, 0.3):
        xyz = m.points_xyz.copy()
        xyz[line == ids[np.argmax(counts)], 2] += dz
        pm = prepare(PointMap(xyz, m.times_s, fields={"point_source_id": line}), model.config)
        prediction = model.predict(pm)
        pred = np.asarray(prediction.patch_pred)
        a = pm.patches.assignment
        flagged.append(float((np.where(a >= 0, pred[np.maximum(a, 0)], 1) > 1).mean()))
    assert flagged[0] < 0.01
    assert flagged[1] > 0.1
    # classify names the raised line first: the lines under it are flagged as much, but its
    # flags are the odd one out
    from mapquality.per_scan import likeliest_wrong_first
    from mapquality.pipeline import scan_summary

    rows = likeliest_wrong_first(scan_summary(pm, prediction)["scans"])
    assert rows[0]["scan"] == ids[np.argmax(counts)]
    assert rows[0]["odd_share"] > 3 * max(r["odd_share"] for r in rows[1:])


@pytest.mark.slow
def test_the_airborne_model_finds_a_raised_line_in_feet_and_flags_no_published_survey() -> None:
    """``--model aerial --units ft`` on sample_c: its largest line raised 0.3 ft is flagged on
    most of its points, as loop closures (lines minutes apart); the surveys as published, of
    one to nine lines, get no flag at all."""
    from mapquality.io import in_metres
    from mapquality.pipeline import MapQualityModel, model_path, prepare
    from mapquality.pointmap import PointMap

    model = MapQualityModel.load(model_path("aerial"))
    m = read_map(DATA / "aerial/sample_c.las")
    line = np.asarray(m.fields["point_source_id"])
    ids, counts = np.unique(line, return_counts=True)
    big = line == ids[np.argmax(counts)]
    xyz = m.points_xyz.copy()
    xyz[big, 2] += 0.3
    pm = prepare(in_metres(PointMap(xyz, m.times_s), "ft"), model.config)
    pred = np.asarray(model.predict(pm).patch_pred)
    a = pm.patches.assignment
    point = np.where(a >= 0, pred[np.maximum(a, 0)], 0)
    assert (point[big] > 1).mean() > 0.5 and set(np.unique(pred[pred > 1])) == {3}
    for name in ("aerial/sample_c.las", "aerial/autzen_trim.laz", "aerial/autzen-thin.las",
                 "aerial/warsaw_small.las", "aerial/las_with_several_extra_byte_bloc.laz"):
        pred = model.predict(prepare(read_map(DATA / name), model.config)).patch_pred
        assert int((np.asarray(pred) > 1).sum()) == 0, name


@pytest.mark.slow
def test_the_airborne_model_does_not_flood_a_survey_without_gps_time() -> None:
    """A LAS file without GPS time (point formats 0, 2) gets stage 1 by geometry alone: with the
    airborne model that is the street model's spatial stage (the one learnt from the synthetic
    surveys without time flagged 40% of autzen_trim's patches and all of sample_c raised 1 ft).
    The surveys as published get no flag, sample_c in feet included; with its largest line
    raised 1 ft, most of that line's points are flagged."""
    from mapquality.io import in_metres
    from mapquality.pipeline import MapQualityModel, model_path, prepare
    from mapquality.pointmap import PointMap

    model = MapQualityModel.load(model_path("aerial"))
    for name in ("aerial/autzen_trim.laz", "aerial/las_with_several_extra_byte_bloc.laz"):
        m = read_map(DATA / name)
        pred = model.predict(prepare(PointMap(m.points_xyz), model.config)).patch_pred
        assert int((np.asarray(pred) > 1).sum()) == 0, name
    m = read_map(DATA / "aerial/sample_c.las")
    pred = model.predict(prepare(in_metres(PointMap(m.points_xyz), "ft"), model.config)).patch_pred
    assert int((np.asarray(pred) > 1).sum()) == 0
    line = np.asarray(m.fields["point_source_id"])
    ids, counts = np.unique(line, return_counts=True)
    big = line == ids[np.argmax(counts)]
    xyz = m.points_xyz.copy()
    xyz[big, 2] += 1.0
    pm = prepare(in_metres(PointMap(xyz), "ft"), model.config)
    pred = np.asarray(model.predict(pm).patch_pred)
    a = pm.patches.assignment
    flagged = np.where(a >= 0, pred[np.maximum(a, 0)], 0) > 1
    assert flagged[big].mean() > 0.5


@pytest.mark.parametrize("name", sorted(n for n in EXPECTED if n.endswith((".las", ".laz"))))
def test_a_real_las_file_written_back_keeps_every_dimension(name: str, tmp_path: Path) -> None:
    """Every real LAS / LAZ file (LAS 1.2-1.4, point formats 1, 3 and 8, extra-byte blocks, RGB
    and NIR, UTM-sized coordinates), read and written as LAZ with the tool's fields: its point
    format, VLRs and every dimension come back exactly, the tool's fields beside them."""
    import laspy

    m = read_map(DATA / name)
    n = m.n_points
    write_map(tmp_path / "out.laz", m.with_fields(pred=np.full(n, 1, np.uint8), patch=np.zeros(n, np.int32)))
    a, b = laspy.read(str(DATA / name)), laspy.read(str(tmp_path / "out.laz"))
    assert b.header.point_format.id == a.header.point_format.id
    ids = [(v.user_id, v.record_id) for v in a.header.vlrs]  # the extra dimensions' VLR is added
    assert set(ids) <= {(v.user_id, v.record_id) for v in b.header.vlrs}
    for dim in a.point_format.dimension_names:
        np.testing.assert_array_equal(np.asarray(b[dim]), np.asarray(a[dim]), err_msg=dim)
    np.testing.assert_array_equal(np.asarray(b["pred"]), 1)


def test_a_real_pcd_scan_written_back_as_pcd_is_the_same_scan(tmp_path: Path) -> None:
    """A real Velodyne scan (binary PCD, float32 x y z intensity), read and written as PCD with
    the tool's fields: float32 coordinates again (PCL's types), every value as it was."""
    m = read_map(DATA / "mobile/fast_gicp_251370668.pcd")
    write_map(tmp_path / "out.pcd", m.with_fields(pred=np.ones(m.n_points, np.uint8)))
    assert b"SIZE 4 4 4 4 1" in (tmp_path / "out.pcd").read_bytes()[:300]
    back = read_map(tmp_path / "out.pcd")
    np.testing.assert_array_equal(back.points_xyz + back.origin_xyz, m.points_xyz + m.origin_xyz)
    np.testing.assert_array_equal(back.fields["intensity"], m.fields["intensity"])
