"""mapquality.io: round trips of every format, the bad-input corpus, time units, origins, trajectories."""

from __future__ import annotations

import json
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

from mapquality.errors import EmptyMapError, MapFormatError
from mapquality.io import (
    DroppedPointsWarning,
    choose_origin,
    detect_time_unit,
    dropped_notice,
    lzf_decompress,
    read_map,
    read_trajectory,
    rotation_to_quat_xyzw,
    write_map,
    write_ply,
    write_trajectory,
)
from mapquality.pointmap import PointMap, Trajectory
from mapquality.summary import describe_map, format_summary


# ----------------------------------------------------------------------------- test-side writers
def lzf_compress(data: bytes) -> bytes:
    """A small greedy LZF compressor (liblzf's format), enough to produce back-references."""
    out = bytearray()
    lit = bytearray()
    table: dict[bytes, int] = {}
    i, n = 0, len(data)

    def flush() -> None:
        while lit:
            chunk = lit[:32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
            del lit[:32]

    while i < n:
        if i + 2 < n:
            key = data[i : i + 3]
            ref = table.get(key)
            table[key] = i
            if ref is not None and i - ref - 1 < 8192:
                ln, max_ln = 3, min(264, n - i)
                while ln < max_ln and data[ref + ln] == data[i + ln]:
                    ln += 1
                flush()
                off, code = i - ref - 1, ln - 2
                if code < 7:
                    out.append((code << 5) | (off >> 8))
                else:
                    out += bytes([(7 << 5) | (off >> 8), code - 7])
                out.append(off & 0xFF)
                i += ln
                continue
        lit.append(data[i])
        i += 1
    flush()
    return bytes(out)


def write_pcd(path: Path, cols: list[tuple[str, np.ndarray]], data: str, points: int | None = None) -> None:
    """Write a PCD file; a column of shape (N, k) is one field with COUNT k."""
    n = cols[0][1].shape[0]
    codes = {"i": "I", "u": "U", "f": "F"}
    head = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS " + " ".join(c for c, _ in cols),
        "SIZE " + " ".join(str(a.dtype.itemsize) for _, a in cols),
        "TYPE " + " ".join(codes[a.dtype.kind] for _, a in cols),
        "COUNT " + " ".join(str(1 if a.ndim == 1 else a.shape[1]) for _, a in cols),
        f"WIDTH {n}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {n if points is None else points}",
        f"DATA {data}",
    ]
    body = b""
    dt = np.dtype([(c, a.dtype.newbyteorder("<"), a.shape[1:]) for c, a in cols])
    rec = np.empty(n, dt)
    for c, a in cols:
        rec[c] = a
    if data == "ascii":
        rows = []
        for i in range(n):
            rows.append(" ".join(repr(v) for c, _ in cols for v in np.atleast_1d(rec[c][i]).tolist()))
        body = ("\n".join(rows) + "\n").encode()
    elif data == "binary":
        body = rec.tobytes()
    else:
        raw = b"".join(np.ascontiguousarray(rec[c]).tobytes() for c, _ in cols)
        comp = lzf_compress(raw)
        assert lzf_decompress(comp, len(raw)) == raw
        body = struct.pack("<II", len(comp), len(raw)) + comp
    path.write_bytes(("\n".join(head) + "\n").encode() + body)


def ply_bytes(fmt: str, props: list[tuple[str, str]], rows: list[tuple], extra_head: str = "", pre: bytes = b"",
              post: bytes = b"", count: int | None = None) -> bytes:
    """A PLY file with one vertex element (binary rows packed with struct)."""
    types = {"char": "b", "int8": "b", "uchar": "B", "uint8": "B", "short": "h", "int16": "h",
             "ushort": "H", "uint16": "H", "int": "i", "int32": "i", "uint": "I", "uint32": "I",
             "float": "f", "float32": "f", "double": "d", "float64": "d", "uint64": "Q", "int64": "q"}  # fmt: skip
    head = f"ply\nformat {fmt} 1.0\ncomment test\n{extra_head}element vertex {len(rows) if count is None else count}\n"
    head += "".join(f"property {t} {n}\n" for n, t in props)
    head_tail = "end_header\n"
    if fmt == "ascii":
        body = "".join(" ".join(repr(v) for v in r) + "\n" for r in rows).encode()
    else:
        e = "<" if fmt == "binary_little_endian" else ">"
        body = b"".join(struct.pack(e + "".join(types[t] for _, t in props), *r) for r in rows)
    return head.encode() + head_tail.encode() + pre + body + post


def small_map(n: int = 50, seed: int = 0) -> PointMap:
    rng = np.random.default_rng(seed)
    fields = {
        "label": rng.integers(0, 4, n).astype(np.uint8),
        "pred": rng.integers(0, 4, n).astype(np.uint8),
        "patch": rng.integers(-1, 10, n).astype(np.int32),
        "confidence": rng.random(n).astype(np.float32),
        "surface": rng.integers(0, 5, n).astype(np.int32),
        "f_int8": rng.integers(-128, 128, n).astype(np.int8),
        "f_int16": rng.integers(-30000, 30000, n).astype(np.int16),
        "f_uint16": rng.integers(0, 65535, n).astype(np.uint16),
        "f_uint32": rng.integers(0, 2**32 - 1, n, dtype=np.uint64).astype(np.uint32),
        "f_float64": rng.normal(size=n),
        "f_bool": rng.random(n) > 0.5,
    }
    return PointMap(rng.normal(size=(n, 3)) * 20, times_s=np.sort(rng.uniform(0, 60, n)), fields=fields)


def assert_same_map(a: PointMap, b: PointMap) -> None:
    np.testing.assert_array_equal(a.world_xyz(), b.world_xyz())
    np.testing.assert_array_equal(a.times_s, b.times_s)
    assert list(a.fields) == list(b.fields)
    for k in a.fields:
        want = a.fields[k].astype(np.uint8) if a.fields[k].dtype == bool else a.fields[k]
        assert b.fields[k].dtype == want.dtype, k
        np.testing.assert_array_equal(b.fields[k], want, err_msg=k)


# ----------------------------------------------------------------------------- PLY
@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip_all_dtypes(tmp_path: Path, binary: bool) -> None:
    pm = small_map()
    path = tmp_path / "m.ply"
    write_ply(path, pm, binary=binary)
    back = read_map(path)
    assert back.time_field == "time" and back.time_unit == "s"
    assert_same_map(pm, back)
    assert [p.name for p in tmp_path.iterdir()] == ["m.ply"]  # no temp file left behind


def test_ply_header_written_with_design_dtypes(tmp_path: Path) -> None:
    pm = small_map(5).with_fields(label=np.arange(5, dtype=np.int64) % 4)
    write_ply(tmp_path / "m.ply", pm)
    head = (tmp_path / "m.ply").read_bytes().split(b"end_header")[0].decode()
    assert "property double x\nproperty double y\nproperty double z\nproperty double time\n" in head
    for line in ("uchar label", "uchar pred", "int patch", "float confidence", "int surface", "uchar f_bool"):
        assert f"property {line}\n" in head


def test_a_maps_time_field_is_written_back_as_the_file_had_it(tmp_path: Path) -> None:
    """The time field keeps its name, unit and type through segment / classify: uint64 ns of an
    epoch clock (kept exactly where the format has the type: NPZ; PLY has no 64-bit integer,
    so double ns there), float32 seconds bit for bit, uint32 ns offsets; a row dropped for a
    non-finite coordinate keeps its time; a map made in memory writes ``time`` in seconds."""
    n = 6
    t_ns = np.uint64(1_700_000_000_123_456_789) + np.arange(n, dtype=np.uint64) * np.uint64(1_000_001)
    x = np.arange(n, dtype=np.float32)
    x[2] = np.nan
    props = [("x", "float"), ("y", "float"), ("z", "float"), ("timestamp", "uint64"), ("t_off", "uint")]
    rows = [(x[i], 1.0, 2.0, int(t_ns[i]), 1000 * i) for i in range(n)]
    src = tmp_path / "ns.ply"
    src.write_bytes(ply_bytes("binary_little_endian", props, rows))
    with pytest.warns(DroppedPointsWarning):
        m = read_map(src)
    assert m.time_field == "timestamp" and m.time_unit == "ns" and m.time_raw is not None
    write_map(tmp_path / "back.npz", m)
    with np.load(tmp_path / "back.npz") as z:
        assert "time" not in z.files and z["timestamp"].dtype == np.uint64
        np.testing.assert_array_equal(z["timestamp"], t_ns)  # every row, the dropped one too, exactly
        np.testing.assert_array_equal(z["t_off"], np.arange(n) * 1000)
    write_map(tmp_path / "back.ply", m)
    head = (tmp_path / "back.ply").read_bytes().split(b"end_header")[0].decode()
    assert "property double timestamp\n" in head and "property double time\n" not in head
    with pytest.warns(DroppedPointsWarning):
        again = read_map(tmp_path / "back.ply")
    assert again.time_field == "timestamp" and again.time_unit == "ns"
    np.testing.assert_allclose(again.times_s, m.times_s, rtol=0, atol=3e-7)  # double ns: 256 ns steps
    # float32 seconds come back bit for bit; a map made in memory writes `time` in seconds
    f32 = np.array([0.25, 0.5, 1e-7], dtype=np.float32)
    (tmp_path / "f.ply").write_bytes(ply_bytes("binary_little_endian", [("x", "float"), ("y", "float"), ("z", "float"),
                                                                       ("t", "float")], [(0, 0, 0, float(v)) for v in f32]))
    write_map(tmp_path / "f_out.pcd", read_map(tmp_path / "f.ply"))
    back32 = read_map(tmp_path / "f_out.pcd")
    assert back32.time_field == "t" and back32.metadata["time_dtype"] == "<f4"
    np.testing.assert_array_equal(back32.times_s.astype(np.float32), f32)
    write_map(tmp_path / "mem.npz", PointMap(np.zeros((2, 3)), np.array([1.5, 2.5])))
    with np.load(tmp_path / "mem.npz") as z:
        np.testing.assert_array_equal(z["time"], [1.5, 2.5])


def test_time_that_is_no_clock_is_kept_under_its_own_name(tmp_path: Path) -> None:
    """Per-scan offsets (a uint32 ns field restarting scan after scan) are no clock: the map is
    classified without time, and the output still has the field as the file had it."""
    from mapquality.pipeline import _without_restarting_time

    n_scan, per = 12, 40
    off = np.tile(np.arange(per, dtype=np.uint32) * 2_500_000, n_scan)
    np.savez(tmp_path / "off.npz", xyz=np.random.default_rng(3).normal(size=(n_scan * per, 3)), t=off)
    pm = read_map(tmp_path / "off.npz")
    assert pm.time_field == "t"
    untimed, notes = _without_restarting_time(pm)
    assert untimed.times_s is None and "kept as the field 't'" in notes[0]
    assert untimed.fields["t"].dtype == np.uint32
    np.testing.assert_array_equal(untimed.fields["t"], off)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian", "ascii"])
def test_ply_every_scalar_type_name(tmp_path: Path, fmt: str) -> None:
    names = ["char", "uchar", "short", "ushort", "int", "uint", "int8", "uint8", "int16", "uint16",
             "int32", "uint32", "float32", "float64"]  # fmt: skip
    props = [("x", "float"), ("y", "double"), ("z", "float")] + [(f"p_{t}", t) for t in names]
    rows = [(1.5, -2.25, 3.0, -5, 200, -300, 60000, -70000, 4000000000, -1, 255, -2, 65535, 7, 9, 0.5, -0.125),
            (0.0, 1e-3, -8.5, 127, 0, 32767, 0, 2**31 - 1, 0, 127, 0, -32768, 0, -(2**31), 2**32 - 1, 2.0, 1e300)]
    path = tmp_path / "t.PLY"
    path.write_bytes(ply_bytes(fmt, props, rows))
    m = read_map(path)
    want = {"int8", "uint8", "int16", "uint16", "int32", "uint32", "float32", "float64"}
    assert {str(m.fields[f"p_{t}"].dtype) for t in names} == want
    np.testing.assert_array_equal(m.points_xyz, [[1.5, -2.25, 3.0], [0.0, 1e-3, -8.5]])
    for j, (name, _) in enumerate(props[3:], start=3):
        np.testing.assert_array_equal(m.fields[name], np.array([rows[0][j], rows[1][j]], dtype=m.fields[name].dtype))
    assert m.fields["p_uint"][0] == 4000000000 and m.fields["p_float64"][1] == 1e300
    assert m.times_s is None and m.fields["p_int"].dtype.isnative


def test_ply_faces_before_and_after_vertices_are_skipped(tmp_path: Path) -> None:
    props = [("x", "float"), ("y", "float"), ("z", "float"), ("intensity", "ushort")]
    rows = [(1.0, 2.0, 3.0, 10), (4.0, 5.0, 6.0, 20), (7.0, 8.0, 9.0, 30)]
    faces = struct.pack("<BiiiBiii", 3, 0, 1, 2, 3, 2, 1, 0)
    # element before the vertices: two triangles with a per-face float
    pre_head = "element face 2\nproperty list uchar int vertex_indices\nproperty float q\n"
    pre = struct.pack("<Biiif", 3, 0, 1, 2, 0.5) + struct.pack("<Biiif", 3, 2, 1, 0, 0.25)
    data = ply_bytes("binary_little_endian", props, rows, extra_head=pre_head, pre=pre)
    (tmp_path / "pre.ply").write_bytes(data)
    m = read_map(tmp_path / "pre.ply")
    np.testing.assert_array_equal(m.points_xyz[:, 0], [1, 4, 7])
    np.testing.assert_array_equal(m.fields["intensity"], [10, 20, 30])
    assert m.metadata["skipped_elements"] == ["face"]
    # element after the vertices
    head = ply_bytes("binary_little_endian", props, rows).replace(
        b"end_header", b"element face 2\nproperty list uchar int vertex_indices\nend_header"
    )
    (tmp_path / "post.ply").write_bytes(head + faces)
    m = read_map(tmp_path / "post.ply")
    np.testing.assert_array_equal(m.points_xyz[:, 2], [3, 6, 9])
    # ascii, faces before the vertices
    txt = b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\n" \
          b"element vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n" \
          b"4 0 1 2 3\n1 2 3\n4 5 6\n"  # fmt: skip
    (tmp_path / "a.ply").write_bytes(txt)
    np.testing.assert_array_equal(read_map(tmp_path / "a.ply").points_xyz, [[1, 2, 3], [4, 5, 6]])


def test_ply_list_property_on_vertex_is_refused(tmp_path: Path) -> None:
    txt = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n" \
          b"property list uchar float extra\nend_header\n1 2 3 2 4 5\n"  # fmt: skip
    (tmp_path / "l.ply").write_bytes(txt)
    with pytest.raises(MapFormatError, match="vertex element has list properties \\(extra\\)"):
        read_map(tmp_path / "l.ply")


def test_ply_without_xyz_names_what_it_found(tmp_path: Path) -> None:
    (tmp_path / "n.ply").write_bytes(ply_bytes("ascii", [("a", "float"), ("b", "float")], [(1.0, 2.0)]))
    with pytest.raises(MapFormatError, match=r"no x, y, z vertex properties \(found: a, b\)"):
        read_map(tmp_path / "n.ply")


# ----------------------------------------------------------------------------- PCD
def test_lzf_known_stream_with_overlapping_back_reference() -> None:
    # literal "ab", then a back-reference of length 6 at distance 2 (overlapping), then literal "c"
    stream = bytes([1]) + b"ab" + bytes([(4 << 5) | 0, 1]) + bytes([0]) + b"c"
    assert lzf_decompress(stream, 9) == b"abababab" + b"c"
    with pytest.raises(MapFormatError, match="decodes to 9 bytes; expected 10"):
        lzf_decompress(stream, 10)
    with pytest.raises(MapFormatError, match="truncated"):
        lzf_decompress(stream[:4], 9)
    with pytest.raises(MapFormatError, match="outside the output"):
        lzf_decompress(bytes([(1 << 5) | 0, 5]), 3)


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip_formats(tmp_path: Path, data: str) -> None:
    rng = np.random.default_rng(3)
    n = 300
    xyz = np.round(rng.normal(size=(n, 3)) * 10, 3).astype(np.float32)
    t = np.sort(rng.uniform(0, 0.1, n))
    ring = rng.integers(0, 128, n).astype(np.uint16)
    normal = rng.normal(size=(n, 3)).astype(np.float32)
    lab = np.repeat(np.uint8(2), n)  # long runs compress to back-references
    rgb = (np.array([10, 20, 30], np.uint32) @ [1 << 16, 1 << 8, 1]).astype(np.uint32)
    cols = [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2]), ("timestamp", t), ("ring", ring),
            ("normal", normal), ("label", lab), ("rgb", np.repeat(rgb, n).view(np.float32))]  # fmt: skip
    write_pcd(tmp_path / "m.pcd", cols, data)
    m = read_map(tmp_path / "m.pcd")
    assert m.metadata["format"] == f"pcd/{data}"
    np.testing.assert_array_equal(m.points_xyz, xyz.astype(np.float64))
    np.testing.assert_array_equal(m.times_s, t)
    assert m.time_field == "timestamp" and m.time_unit == "s"
    assert list(m.fields) == ["ring", "normal_0", "normal_1", "normal_2", "label", "red", "green", "blue"]
    np.testing.assert_array_equal(m.fields["ring"], ring)
    np.testing.assert_array_equal(m.fields["normal_1"], normal[:, 1])
    assert m.fields["ring"].dtype == np.uint16 and m.fields["label"].dtype == np.uint8
    assert (m.fields["red"] == 10).all() and (m.fields["green"] == 20).all() and (m.fields["blue"] == 30).all()


def test_pcd_points_that_disagree_with_width_or_data(tmp_path: Path) -> None:
    cols = [("x", np.zeros(4, np.float32)), ("y", np.zeros(4, np.float32)), ("z", np.ones(4, np.float32))]
    write_pcd(tmp_path / "w.pcd", cols, "binary", points=5)
    with pytest.raises(MapFormatError, match=r"POINTS 5 does not match WIDTH\*HEIGHT = 4\*1"):
        read_map(tmp_path / "w.pcd")
    write_pcd(tmp_path / "d.pcd", cols, "binary")
    raw = (tmp_path / "d.pcd").read_bytes().replace(b"WIDTH 4", b"WIDTH 6").replace(b"POINTS 4", b"POINTS 6")
    (tmp_path / "d.pcd").write_bytes(raw)
    with pytest.raises(MapFormatError, match=r"declares 6 points \(72 bytes\); found 48 bytes"):
        read_map(tmp_path / "d.pcd")
    write_pcd(tmp_path / "a.pcd", cols, "ascii")
    raw = (tmp_path / "a.pcd").read_bytes().replace(b"WIDTH 4", b"WIDTH 5").replace(b"POINTS 4", b"POINTS 5")
    (tmp_path / "a.pcd").write_bytes(raw)
    with pytest.raises(MapFormatError, match="declares 5 points of 3 numbers; found 12 numbers"):
        read_map(tmp_path / "a.pcd")
    write_pcd(tmp_path / "c.pcd", cols, "binary_compressed")
    raw = (tmp_path / "c.pcd").read_bytes().replace(b"WIDTH 4", b"WIDTH 5").replace(b"POINTS 4", b"POINTS 5")
    (tmp_path / "c.pcd").write_bytes(raw)
    with pytest.raises(MapFormatError, match=r"declares 5 points \(60 bytes\) but its data decompresses to 48"):
        read_map(tmp_path / "c.pcd")


def test_pcd_binary_compressed_written_by_open3d(tmp_path: Path) -> None:
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(5)
    xyz = rng.normal(size=(2000, 3)) * 5
    xyz[:500] = xyz[0]  # repeated values: back-references in the LZF stream
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pc.colors = o3d.utility.Vector3dVector(np.tile([1.0, 0.5, 0.0], (2000, 1)))
    assert o3d.io.write_point_cloud(str(tmp_path / "o.pcd"), pc, write_ascii=False, compressed=True)
    assert b"DATA binary_compressed" in (tmp_path / "o.pcd").read_bytes()[:400]
    m = read_map(tmp_path / "o.pcd")
    np.testing.assert_allclose(m.points_xyz, xyz.astype(np.float32), rtol=0, atol=0)
    assert (m.fields["red"] == 255).all() and (m.fields["blue"] == 0).all()


# ----------------------------------------------------------------------------- LAS / LAZ
@pytest.mark.parametrize("ext", [".las", ".laz"])
def test_las_round_trip_with_extra_bytes(tmp_path: Path, ext: str) -> None:
    laspy = pytest.importorskip("laspy")
    rng = np.random.default_rng(4)
    n = 400
    hdr = laspy.LasHeader(point_format=3, version="1.2")
    hdr.scales = np.array([0.001, 0.001, 0.001])
    hdr.offsets = np.array([600000.0, 6800000.0, 0.0])
    hdr.add_extra_dim(laspy.ExtraBytesParams(name="range_m", type=np.float32))
    las = laspy.LasData(hdr)
    xi = rng.integers(0, 100000, (n, 3))
    las.X, las.Y, las.Z = xi[:, 0], xi[:, 1], xi[:, 2]
    las.gps_time = 3.5e8 + np.sort(rng.uniform(0, 30, n))
    las.intensity = rng.integers(0, 65535, n).astype(np.uint16)
    las.classification = rng.integers(0, 10, n).astype(np.uint8)
    las.point_source_id = rng.integers(1, 4, n).astype(np.uint16)
    las.return_number = rng.integers(1, 4, n).astype(np.uint8)
    las.red = rng.integers(0, 65535, n).astype(np.uint16)
    las.range_m = rng.random(n).astype(np.float32)
    las.write(str(tmp_path / f"m{ext}"))
    m = read_map(tmp_path / f"m{ext}")
    np.testing.assert_array_equal(m.world_xyz(), xi * 0.001 + [600000.0, 6800000.0, 0.0])
    assert m.origin_xyz[0] != 0 and m.origin_xyz[1] != 0  # large coordinates shifted
    assert m.time_field == "gps_time" and m.time_unit == "s"
    np.testing.assert_array_equal(m.times_s, np.asarray(las.gps_time))
    for name, dtype in [("intensity", np.uint16), ("classification", np.uint8), ("point_source_id", np.uint16),
                        ("return_number", np.uint8), ("red", np.uint16), ("range_m", np.float32)]:  # fmt: skip
        assert m.fields[name].dtype == dtype, name
        np.testing.assert_array_equal(m.fields[name], np.asarray(las[name]))
    assert "X" not in m.fields and "gps_time" not in m.fields


# ----------------------------------------------------------------------------- NPZ
def test_npz_round_trip_and_key_variants(tmp_path: Path) -> None:
    pm = small_map(30)
    write_map(tmp_path / "m.npz", pm)
    assert_same_map(pm.with_fields(f_bool=pm.fields["f_bool"]), _bools_kept(read_map(tmp_path / "m.npz")))
    np.savez(tmp_path / "sep.npz", x=np.arange(3.0), y=np.ones(3), z=np.zeros(3), timestamp_us=np.array([0, 10, 20]),
             intensity=np.array([1, 2, 3], np.uint8), pose=np.eye(4))  # fmt: skip
    m = read_map(tmp_path / "sep.npz")
    assert m.time_unit == "us" and m.time_field == "timestamp_us"
    np.testing.assert_array_equal(m.times_s, [0, 1e-5, 2e-5])
    assert list(m.fields) == ["intensity"]  # the (4, 4) pose is not per-point
    np.savez(tmp_path / "pts.npz", points=np.ones((2, 3), np.float32))
    assert read_map(tmp_path / "pts.npz").n_points == 2
    np.savez(tmp_path / "bad.npz", foo=np.ones((2, 3)))
    with pytest.raises(MapFormatError, match="expected 'xyz' or 'points' \\(N, 3\\) or 'x', 'y', 'z'; found foo"):
        read_map(tmp_path / "bad.npz")


def _bools_kept(m: PointMap) -> PointMap:
    # NPZ keeps bool as bool; compare against the bool->uint8 rule of assert_same_map
    return m.with_fields(f_bool=m.fields["f_bool"].astype(np.uint8))


# ----------------------------------------------------------------------------- bad input corpus
def _valid_bytes(tmp_path: Path, ext: str) -> bytes:
    pm = small_map(200)
    if ext == ".pcd":
        write_pcd(tmp_path / "v.pcd", [("x", pm.points_xyz[:, 0]), ("y", pm.points_xyz[:, 1]),
                                       ("z", pm.points_xyz[:, 2])], "binary")  # fmt: skip
    elif ext in (".las", ".laz"):
        laspy = pytest.importorskip("laspy")
        las = laspy.LasData(laspy.LasHeader(point_format=1, version="1.2"))
        las.x, las.y, las.z = pm.points_xyz.T
        las.write(str(tmp_path / f"v{ext}"))
    else:
        write_map(tmp_path / f"v{ext}", pm)
    return (tmp_path / f"v{ext}").read_bytes()


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".las", ".laz", ".npz"])
@pytest.mark.parametrize("case", ["empty", "garbage", "truncated", "wrong_magic"])
def test_bad_input_raises_map_format_error(tmp_path: Path, ext: str, case: str) -> None:
    good = _valid_bytes(tmp_path, ext)
    if case == "empty":
        data = b""
    elif case == "garbage":
        data = np.random.default_rng(1).integers(0, 256, 3000).astype(np.uint8).tobytes()
    elif case == "truncated":
        data = good[: len(good) * 2 // 3]
    else:
        data = b"hello world\n" + good[12:]
    (tmp_path / f"bad{ext}").write_bytes(data)
    with pytest.raises(MapFormatError) as info:
        read_map(tmp_path / f"bad{ext}")
    msg = str(info.value)
    assert f"bad{ext}" in msg and "\n" not in msg


@pytest.mark.parametrize("data", ["ascii", "binary_compressed"])
def test_pcd_truncated_ascii_and_compressed(tmp_path: Path, data: str) -> None:
    xyz = np.random.default_rng(0).normal(size=(100, 3))
    write_pcd(tmp_path / "m.pcd", [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2])], data)
    raw = (tmp_path / "m.pcd").read_bytes()
    (tmp_path / "t.pcd").write_bytes(raw[: len(raw) - 40])
    with pytest.raises(MapFormatError, match="(found 29[0-9] numbers|compressed bytes \\(truncated)"):
        read_map(tmp_path / "t.pcd")


def test_pcd_compressed_size_that_lzf_cannot_reach(tmp_path: Path) -> None:
    head = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 100000000\nHEIGHT 1\n" \
           b"POINTS 100000000\nDATA binary_compressed\n"  # fmt: skip
    (tmp_path / "z.pcd").write_bytes(head + struct.pack("<II", 10, 1_200_000_000) + bytes(10))
    with pytest.raises(MapFormatError, match="LZF cannot expand that much"):
        read_map(tmp_path / "z.pcd")


def test_ply_odd_but_valid_header_and_bad_ascii_numbers(tmp_path: Path) -> None:
    data = ply_bytes("ascii", [("x", "float"), ("y", "float"), ("z", "float")], [(1.0, 2.0, 3.0)])
    data = data.replace(b"comment test", "comment créé par un scanner".encode())
    (tmp_path / "u.ply").write_bytes(data)
    np.testing.assert_array_equal(read_map(tmp_path / "u.ply").points_xyz, [[1, 2, 3]])
    (tmp_path / "b.ply").write_bytes(data.replace(b"1.0 2.0 3.0", b"1.0 two 3.0"))
    with pytest.raises(MapFormatError, match="expected 1 lines of 3 numbers, found .* \\(or a non-number\\)"):
        read_map(tmp_path / "b.ply")
    (tmp_path / "f.ply").write_bytes(data.replace(b"format ascii", b"format binary_middle_endian"))
    with pytest.raises(MapFormatError, match="PLY format must be ascii, binary_little_endian or binary_big_endian"):
        read_map(tmp_path / "f.ply")
    (tmp_path / "t.ply").write_bytes(data.replace(b"property float y", b"property float128 y"))
    with pytest.raises(MapFormatError, match="expected 'property TYPE NAME'"):
        read_map(tmp_path / "t.ply")
    (tmp_path / "h.ply").write_bytes(data.replace(b"end_header", b"end_hdr"))
    with pytest.raises(MapFormatError, match="no 'end_header' line"):
        read_map(tmp_path / "h.ply")
    with pytest.raises(MapFormatError, match="time unit must be auto, s, ms, us or ns; found 'h'"):
        read_map(tmp_path / "u.ply", time_unit="h")  # type: ignore[arg-type]


def test_missing_file_folder_and_unknown_extension(tmp_path: Path) -> None:
    with pytest.raises(MapFormatError, match="map file not found: .*nope.ply"):
        read_map(tmp_path / "nope.ply")
    (tmp_path / "dir.ply").mkdir()
    with pytest.raises(MapFormatError, match="is a folder"):
        read_map(tmp_path / "dir.ply")
    (tmp_path / "m.xyz").write_text("1 2 3\n")
    with pytest.raises(MapFormatError, match=r"unknown map format '.xyz'; expected one of .ply, .pcd"):
        read_map(tmp_path / "m.xyz")
    with pytest.raises(MapFormatError, match="cannot write '.e57' maps"):
        write_map(tmp_path / "o.e57", small_map(3))
    with pytest.raises(MapFormatError, match="does not exist"):
        write_map(tmp_path / "no" / "o.ply", small_map(3))


@pytest.mark.parametrize("fmt", ["binary_little_endian", "ascii"])
def test_ply_header_that_lies_about_the_count(tmp_path: Path, fmt: str) -> None:
    props = [("x", "float"), ("y", "float"), ("z", "float")]
    (tmp_path / "l.ply").write_bytes(ply_bytes(fmt, props, [(1.0, 2.0, 3.0)] * 4, count=10))
    with pytest.raises(MapFormatError, match="declares 10 vertices .*(only 48 bytes|only 4 vertex lines)"):
        read_map(tmp_path / "l.ply")


def test_ply_zero_vertices_is_empty_map(tmp_path: Path) -> None:
    (tmp_path / "e.ply").write_bytes(ply_bytes("binary_little_endian", [("x", "float"), ("y", "float"),
                                                                         ("z", "float")], []))  # fmt: skip
    with pytest.raises(EmptyMapError, match="0 points"):
        read_map(tmp_path / "e.ply")


def test_non_finite_points_dropped_with_count(tmp_path: Path) -> None:
    props = [("x", "double"), ("y", "double"), ("z", "double"), ("time", "double"), ("i", "uchar")]
    rows = [(0.0, 0.0, 0.0, 1.0, 1), (float("nan"), 0.0, 0.0, 2.0, 2), (1.0, float("inf"), 0.0, 3.0, 3),
            (2.0, 2.0, 2.0, float("nan"), 4), (3.0, 3.0, 3.0, 5.0, 5)]  # fmt: skip
    for fmt in ("binary_little_endian", "ascii"):
        (tmp_path / "n.ply").write_bytes(ply_bytes(fmt, props, rows))
        with pytest.warns(DroppedPointsWarning, match="dropped 3 of 5 points"):
            m = read_map(tmp_path / "n.ply")
        np.testing.assert_array_equal(m.fields["i"], [1, 5])
        np.testing.assert_array_equal(m.times_s, [1.0, 5.0])
        assert m.metadata["dropped_non_finite"] == 3
    (tmp_path / "all.ply").write_bytes(ply_bytes("ascii", props, rows[1:4]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(EmptyMapError, match="all 3 points have a non-finite coordinate or time"):
            read_map(tmp_path / "all.ply")


def test_dropped_rows_are_written_back_in_place(tmp_path: Path) -> None:
    """An output has the input's rows one for one: rows dropped on reading (non-finite coordinate
    or time) go back in their places as the file had them, with the tool fields of a point in no
    patch, whatever the writer, and through a unit conversion."""
    props = [("x", "double"), ("y", "double"), ("z", "double"), ("time", "double"), ("i", "uchar")]
    rows = [(0.5, 0.25, 0.0, 1.0, 1), (float("nan"), 7.0, 0.0, 2.0, 2), (1.0, float("inf"), 0.0, 3.0, 3),
            (2.0, 2.0, 2.0, float("nan"), 4), (3.0, 3.0, 3.0, 5.0, 5)]  # fmt: skip
    want_xyz = np.array([r[:3] for r in rows])
    (tmp_path / "n.ply").write_bytes(ply_bytes("binary_little_endian", props, rows))
    for units in ("auto", "ft"):
        with pytest.warns(DroppedPointsWarning):
            m = read_map(tmp_path / "n.ply", units=units)
        out = m.with_fields(patch=[7, 8], pred=[2, 3], confidence=[0.5, 0.75], label=[1, 0])
        for ext in ("ply", "npz"):
            dest = tmp_path / f"o_{units}.{ext}"
            write_map(dest, out)
            with pytest.warns(DroppedPointsWarning, match="dropped 3 of 5 points"):
                back = read_map(dest)
            world, times, fields = back.file_rows()
            np.testing.assert_array_equal(world, want_xyz)  # NaN and inf where the file had them
            np.testing.assert_array_equal(times, [1.0, 2.0, 3.0, np.nan, 5.0])
            np.testing.assert_array_equal(fields["i"], [1, 2, 3, 4, 5])
            np.testing.assert_array_equal(fields["patch"], [7, -1, -1, -1, 8])
            np.testing.assert_array_equal(fields["pred"], [2, 0, 0, 0, 3])
            np.testing.assert_array_equal(fields["confidence"], [0.5, 0, 0, 0, 0.75])
            np.testing.assert_array_equal(fields["label"], [1, 0, 0, 0, 0])
    # a subset is no longer the file: only its own points are written
    sub = m.subset(np.array([1]))
    assert sub.dropped is None
    write_map(tmp_path / "sub.ply", sub)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        one = read_map(tmp_path / "sub.ply")
    np.testing.assert_array_equal(one.world_xyz(), [[3.0, 3.0, 3.0]])
    assert dropped_notice(m) == ("3 of the file's 5 points have a non-finite coordinate or time and were left "
                                 "out of the analysis; files written keep them in place (patch -1, pred 0)")
    assert dropped_notice(one) is None


def test_no_return_placeholders_at_the_origin_are_left_out_and_written_back(tmp_path: Path) -> None:
    """A driver's (0, 0, 0) for a beam without a return (7% of each fast_gicp scan): two or more
    of them are left out like non-finite rows, told, and written back in place; one point at
    the origin is a point."""
    props = [("x", "float"), ("y", "float"), ("z", "float"), ("intensity", "float")]
    rows = [(1.0, 2.0, 3.0, 5.0), (0.0, 0.0, 0.0, 0.0), (2.0, 2.0, 3.0, 6.0), (0.0, 0.0, 0.0, 0.0),
            (float("nan"), 0.0, 0.0, 0.0), (3.0, 2.0, 3.0, 7.0)]
    (tmp_path / "z.ply").write_bytes(ply_bytes("binary_little_endian", props, rows))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DroppedPointsWarning)
        m = read_map(tmp_path / "z.ply")
    assert m.n_points == 3 and m.metadata["dropped_at_origin"] == 2
    assert m.dropped is not None and m.dropped.index.tolist() == [1, 3, 4]
    assert dropped_notice(m) == (
        "3 of the file's 6 points have a non-finite coordinate or time (1), or coordinates exactly (0, 0, 0) (a "
        "driver's placeholder for a beam without a return) (2) and were left out of the analysis; files written "
        "keep them in place (patch -1, pred 0)")
    assert "dropped: 3 points (1 with a non-finite coordinate or time, 2 at exactly (0, 0, 0): no-return " \
           "placeholders)" in format_summary(describe_map(m))
    write_map(tmp_path / "back.ply", m)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DroppedPointsWarning)
        back = read_map(tmp_path / "back.ply")
    assert back.dropped is not None and back.dropped.n_file_rows == 6 and back.dropped.index.tolist() == [1, 3, 4]
    (tmp_path / "one.ply").write_bytes(ply_bytes("binary_little_endian", props, rows[:3]))
    one = read_map(tmp_path / "one.ply")
    assert one.n_points == 3 and "dropped_at_origin" not in one.metadata
    (tmp_path / "only.ply").write_bytes(ply_bytes("binary_little_endian", props, [rows[1], rows[3]]))
    assert read_map(tmp_path / "only.ply").n_points == 2  # nothing but the origin: no placeholders of points


# ----------------------------------------------------------------------------- origin
def test_large_coordinates_round_trip_lossless(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    n = 1000
    world = np.column_stack([6e5 + rng.integers(0, 300000, n) / 1000, 6.8e6 + rng.integers(0, 300000, n) / 1000,
                             40 + rng.integers(0, 20000, n) / 1000])  # fmt: skip
    pm = PointMap(world, fields={"label": np.ones(n, np.uint8)})
    for binary in (True, False):
        write_ply(tmp_path / "a.ply", pm, binary=binary)
        m = read_map(tmp_path / "a.ply")
        assert (m.origin_xyz == np.round(m.origin_xyz)).all() and abs(m.origin_xyz[1] - 6.80015e6) < 1
        assert np.abs(m.points_xyz[:, :2]).max() < 200  # local
        np.testing.assert_array_equal(m.world_xyz(), world)
        write_ply(tmp_path / "b.ply", m, binary=binary)
        np.testing.assert_array_equal(read_map(tmp_path / "b.ply").world_xyz(), world)
        np.testing.assert_array_equal(read_map(tmp_path / "b.ply", shift_origin=False).points_xyz, world)
    write_map(tmp_path / "c.npz", m)
    np.testing.assert_array_equal(read_map(tmp_path / "c.npz").world_xyz(), world)
    small = PointMap(np.array([[1.0, 2.0, 3.0], [9999.0, 0.0, 0.0]]))
    write_ply(tmp_path / "s.ply", small)
    assert not read_map(tmp_path / "s.ply").origin_xyz.any()
    assert read_map(tmp_path / "s.ply", shift_origin=True).origin_xyz.tolist() == [5000.0, 1.0, 2.0]


def test_choose_origin_exact_rule() -> None:
    pts = np.array([[612345.123, 6.8e6 + 0.001, 0.1], [612399.5, 6.8e6 + 10.0, 100.3]])
    o = choose_origin(pts)
    assert o[0] == 612372.0 and o[1] == 6800005.0
    np.testing.assert_array_equal((pts - o) + o, pts)
    # z = 0.1 .. 100.3: the centre 50 would round 0.1 - 50; floor(min) = 0 means no shift
    assert o[2] == 0.0


# ----------------------------------------------------------------------------- time
def test_integer_ns_stamps_are_rounded_once() -> None:
    # whole seconds and the remainder converted apart: each stamp is the float64 nearest to its
    # exact value (a plain division rounded twice, off by up to 0.24 us on 274 of these)
    from fractions import Fraction

    from mapquality.io.times import to_seconds

    v = np.array([1_700_000_000_123_456_789 + k * 7919 for k in range(1000)], dtype=np.int64)
    got = to_seconds(v, "ns")
    assert [float(Fraction(int(x), 10**9)) for x in v] == got.tolist()


def test_time_unit_detection_rules() -> None:
    assert detect_time_unit("time_ms", np.array([0, 1]))[0] == "ms"
    assert detect_time_unit("timestamp_ms", np.array([0.0, 1.0]))[0] == "ms"
    assert detect_time_unit("t_ns", np.array([0.0, 1.0]))[0] == "ns"
    assert detect_time_unit("gps_time", np.array([0, 1e9]))[0] == "s"
    assert detect_time_unit("utime", np.array([0, 1]))[0] == "us"
    assert detect_time_unit("time", np.array([1.7e18, 1.7e18 + 5e8]))[0] == "ns"  # Unix ns
    assert detect_time_unit("time", np.array([1.7e15, 1.7e15 + 5e5]))[0] == "us"  # Unix us
    assert detect_time_unit("time", np.array([1.7e9, 1.7e9 + 30.0]))[0] == "s"  # Unix s
    assert detect_time_unit("time", np.array([0, 300_000_000], np.int64))[0] == "ns"  # integer clock
    assert detect_time_unit("time", np.array([0.0, 2e12]))[0] == "ns"
    assert detect_time_unit("time", np.array([0.0, 5e9]))[0] == "us"
    assert detect_time_unit("time", np.array([0.0, 5e6]))[0] == "ms"
    assert detect_time_unit("time", np.array([0.0, 3600.0]))[0] == "s"


def test_time_field_and_unit_on_read_and_override(tmp_path: Path) -> None:
    xyz = np.zeros((3, 3))
    np.savez(tmp_path / "ns.npz", xyz=xyz, timestamp=np.array([1_700_000_000_000_000_000, 1_700_000_000_500_000_000,
                                                                1_700_000_001_000_000_000], np.int64))  # fmt: skip
    m = read_map(tmp_path / "ns.npz")
    assert (m.time_field, m.time_unit) == ("timestamp", "ns")
    np.testing.assert_array_equal(m.times_s, [1.7e9, 1.7e9 + 0.5, 1.7e9 + 1.0])
    np.savez(tmp_path / "us.npz", xyz=xyz, Time=np.array([0.0, 2e9, 4e9]), t=np.array([5.0, 6.0, 7.0]))
    m = read_map(tmp_path / "us.npz")
    assert (m.time_field, m.time_unit) == ("Time", "us") and list(m.fields) == ["t"]
    np.testing.assert_array_equal(m.times_s, [0.0, 2000.0, 4000.0])
    m = read_map(tmp_path / "us.npz", time_unit="ns")
    np.testing.assert_array_equal(m.times_s, [0.0, 2.0, 4.0])
    assert m.metadata["time_unit_reason"] == "given"
    m = read_map(tmp_path / "us.npz", time_field="T", time_unit="s")
    assert m.time_field == "t" and list(m.fields) == ["Time"]
    np.testing.assert_array_equal(m.times_s, [5.0, 6.0, 7.0])
    with pytest.raises(MapFormatError, match="time field 'stamp' not found \\(fields: Time, t\\)"):
        read_map(tmp_path / "us.npz", time_field="stamp")


# ----------------------------------------------------------------------------- trajectories
def test_tum_trajectory_and_t_min(tmp_path: Path) -> None:
    s = np.sqrt(0.5)
    (tmp_path / "t.txt").write_text(f"# timestamp x y z qx qy qz qw\n0.2 1 2 3 0 0 {s} {s}\n0.0 0 0 0 0 0 0 1\n"
                                    "0.05, 1, 1, 1, 0, 0, 0, 1\n")  # fmt: skip
    tr = read_trajectory(tmp_path / "t.txt")
    np.testing.assert_array_equal(tr.times_s, [0.0, 0.05, 0.2])
    np.testing.assert_array_equal(tr.positions_xyz[2], [1, 2, 3])
    assert tr.t_min_s == 0.05
    write_trajectory(tmp_path / "w.txt", tr)
    back = read_trajectory(tmp_path / "w.txt", fmt="tum")
    np.testing.assert_array_equal(back.times_s, tr.times_s)
    np.testing.assert_allclose(back.quats_xyzw, tr.quats_xyzw, atol=1e-15)
    (tmp_path / "bad.txt").write_text("0 1 2 3 4\n")
    with pytest.raises(MapFormatError, match="have 5 numbers; expected 8 \\(TUM"):
        read_trajectory(tmp_path / "bad.txt")
    (tmp_path / "q.txt").write_text("0 1 2 3 0 0 0 2\n")
    with pytest.raises(MapFormatError, match="norm 2; expected 1"):
        read_trajectory(tmp_path / "q.txt")
    # a line written twice is one pose; two different poses at one time are refused; a period
    # or times file with a file that has its own times would be ignored: refused
    (tmp_path / "dup.txt").write_text("0 1 2 3 0 0 0 1\n0.1 1 2 4 0 0 0 1\n0.1 1 2 4 0 0 0 1\n0.2 1 2 5 0 0 0 1\n")
    dup = read_trajectory(tmp_path / "dup.txt")
    assert dup.times_s.tolist() == [0.0, 0.1, 0.2] and dup.duplicates_dropped == 1
    (tmp_path / "dup2.txt").write_text("0 1 2 3 0 0 0 1\n0.1 1 2 4 0 0 0 1\n0.1 1 2 9 0 0 0 1\n")
    with pytest.raises(MapFormatError, match="two different poses at time 0.1 s: expected one pose per time"):
        read_trajectory(tmp_path / "dup2.txt")
    with pytest.raises(MapFormatError, match="has a time for every pose: a period"):
        read_trajectory(tmp_path / "dup.txt", period_s=0.1)
    (tmp_path / "r.txt").write_text("0 1 2 3 0.71 0 0 0.71\n")  # written with two decimals: norm 1.004
    np.testing.assert_allclose(read_trajectory(tmp_path / "r.txt").quats_xyzw, [[0.5**0.5, 0, 0, 0.5**0.5]])
    (tmp_path / "e.txt").write_text("# nothing\n")
    with pytest.raises(MapFormatError, match="empty"):
        read_trajectory(tmp_path / "e.txt")
    with pytest.raises(MapFormatError, match="not found"):
        read_trajectory(tmp_path / "none.txt")


def test_trajectory_tables_are_read_by_their_column_names(tmp_path: Path) -> None:
    """EuRoC's ground truth (ns, w first, velocity columns after), Newer College's (sec + nsec),
    an odometry topic exported by ``rostopic echo -p`` (strings among the numbers, the header stamp
    preferred to the receive time): the same two poses from each."""
    h = np.sqrt(0.5)
    want_t = np.array([1403636579.5, 1403636579.75])
    want_p = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    want_q = np.array([[0, 0, 0, 1.0], [0, 0, h, h]])
    (tmp_path / "euroc.csv").write_text(
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
        "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1]\n"
        "1403636579500000000,1,2,3,1,0,0,0,9,9,9\n"
        f"1403636579750000000,4,5,6,{h},0,0,{h},9,9,9\n")
    (tmp_path / "newer.csv").write_text(
        "#sec,nsec,x,y,z,qx,qy,qz,qw\n1403636579,500000000,1,2,3,0,0,0,1\n"
        f"1403636579,750000000,4,5,6,0,0,{h},{h}\n")
    (tmp_path / "odom.csv").write_text(
        "%time,field.header.seq,field.header.stamp,field.header.frame_id,field.child_frame_id,"
        "field.pose.pose.position.x,field.pose.pose.position.y,field.pose.pose.position.z,"
        "field.pose.pose.orientation.x,field.pose.pose.orientation.y,field.pose.pose.orientation.z,"
        "field.pose.pose.orientation.w,field.twist.twist.linear.x\n"
        "1403636579600000000,0,1403636579500000000,map,base_link,1,2,3,0,0,0,1,0.5\n"
        f"1403636579850000000,1,1403636579750000000,map,base_link,4,5,6,0,0,{h},{h},0.5\n")
    for name in ("euroc.csv", "newer.csv", "odom.csv"):
        tr = read_trajectory(tmp_path / name)
        np.testing.assert_allclose(tr.times_s, want_t, rtol=0, atol=1e-6, err_msg=name)
        np.testing.assert_array_equal(tr.positions_xyz, want_p, err_msg=name)
        np.testing.assert_allclose(tr.quats_xyzw, want_q, atol=1e-15, err_msg=name)
    # a spreadsheet's byte-order mark and Windows line ends
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbftimestamp,x,y,z,qx,qy,qz,qw\r\n1.5,1,2,3,0,0,0,1\r\n")
    assert read_trajectory(tmp_path / "bom.csv").times_s.tolist() == [1.5]
    (tmp_path / "bom.txt").write_bytes(b"\xef\xbb\xbf1.5 1 2 3 0 0 0 1\r\n")
    assert read_trajectory(tmp_path / "bom.txt").positions_xyz.tolist() == [[1.0, 2.0, 3.0]]
    (tmp_path / "noq.csv").write_text("time,x,y,z,qw\n0,1,2,3,1\n")
    with pytest.raises(MapFormatError, match="the header names no column for qx, qy, qz \\(its columns: time, x, y, z, "
                                             "qw\\): expected a time, x y z and qx qy qz qw"):
        read_trajectory(tmp_path / "noq.csv")
    (tmp_path / "gap.csv").write_text("time,x,y,z,qx,qy,qz,qw\n0,1,2,3,0,0,0,1\n1,1,,3,0,0,0,1\n")
    with pytest.raises(MapFormatError, match="line 3 has no number in every pose column"):
        read_trajectory(tmp_path / "gap.csv")


def test_kitti_trajectory_times_and_quaternions(tmp_path: Path) -> None:
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    rz90 = np.array([[c, -s, 0, 1.0], [s, c, 0, 2.0], [0, 0, 1, 3.0]])
    rx180 = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.0]])
    eye = np.hstack([np.eye(3), np.zeros((3, 1))])
    np.savetxt(tmp_path / "p.txt", np.stack([eye, rz90, rx180]).reshape(3, 12))
    (tmp_path / "times.txt").write_text("0.0\n0.1\n0.25\n")
    tr = read_trajectory(tmp_path / "p.txt", times_path=tmp_path / "times.txt")
    np.testing.assert_allclose(tr.quats_xyzw, [[0, 0, 0, 1], [0, 0, np.sqrt(0.5), np.sqrt(0.5)], [1, 0, 0, 0]],
                               atol=1e-15)  # fmt: skip
    np.testing.assert_array_equal(tr.positions_xyz[1], [1, 2, 3])
    assert tr.t_min_s == pytest.approx(0.1)
    with pytest.raises(MapFormatError, match="give a times file, one time per line \\(--trajectory-times\\)"):
        read_trajectory(tmp_path / "p.txt")
    assert read_trajectory(tmp_path / "p.txt", period_s=0.1).times_s.tolist() == [0.0, 0.1, 0.2]
    (tmp_path / "t2.txt").write_text("0\n1\n")
    with pytest.raises(MapFormatError, match="2 times for 3 KITTI poses"):
        read_trajectory(tmp_path / "p.txt", times_path=tmp_path / "t2.txt")
    np.savetxt(tmp_path / "skew.txt", (2 * eye).reshape(1, 12))
    with pytest.raises(MapFormatError, match="not a rotation"):
        read_trajectory(tmp_path / "skew.txt", period_s=1.0)


def test_rotation_to_quaternion_matches_axis_angle() -> None:
    rng = np.random.default_rng(0)
    axis = rng.normal(size=(50, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = rng.uniform(0, np.pi, 50)
    ang[:3] = [np.pi, np.pi - 1e-9, 0.0]  # w ~ 0 and identity corner cases
    k = np.zeros((50, 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k -= k.transpose(0, 2, 1)
    R = np.eye(3) + np.sin(ang)[:, None, None] * k + (1 - np.cos(ang))[:, None, None] * (k @ k)
    q = rotation_to_quat_xyzw(R)
    want = np.column_stack([axis * np.sin(ang / 2)[:, None], np.cos(ang / 2)])
    sign = np.where(np.sum(q * want, axis=1) < 0, -1.0, 1.0)[:, None]
    np.testing.assert_allclose(q, want * sign, atol=1e-7)


# ----------------------------------------------------------------------------- summary
def test_describe_map_pinned() -> None:
    pm = PointMap(np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.5, -1.0, 1.0]]), times_s=np.array([10.0, 12.5, 11.0]),
                  fields={"label": np.array([1, 3, 3], np.uint8), "intensity": np.array([1, 2, 3], np.uint16)},
                  origin_xyz=np.array([600000.0, 0.0, 0.0]), source="m.ply", time_field="t", time_unit="s")  # fmt: skip
    d = describe_map(pm)
    json.dumps(d)
    assert d["n_points"] == 3
    assert d["fields"] == {"label": "uint8", "intensity": "uint16"}
    assert d["extent"]["min"] == [600000.0, -1.0, 0.0] and d["extent"]["max"] == [600001.0, 2.0, 3.0]
    assert d["origin"] == [600000.0, 0.0, 0.0]
    assert d["time"] == {"field": "t", "unit": "s", "min_s": 10.0, "max_s": 12.5, "span_s": 2.5,
                         "resolution_s": None, "restarts": None}
    assert {k: v["count"] for k, v in d["labels"].items()} == {"0": 0, "1": 1, "2": 0, "3": 2}
    assert d["pred"] is None
    text = format_summary(d)
    assert text.splitlines()[0] == "m.ply: 3 points"
    assert "x 600000.000..600001.000" in text and "span 2.5 s" in text and "3 suspicious: missed loop closure 2 (66.7%)" in text
    no_time = describe_map(PointMap(np.zeros((1, 3))))
    assert no_time["time"] is None and no_time["labels"] is None
    assert "time: none" in format_summary(no_time)
    constant = format_summary(describe_map(PointMap(np.zeros((2, 3)), np.zeros(2), time_field="gps_time")))
    assert "no clock, classified as a map without time" in constant
    assert "no clock" not in text


def test_trajectory_class_rejects_empty() -> None:
    with pytest.raises(MapFormatError):
        Trajectory(np.zeros(0), np.zeros((0, 3)))


def test_a_point_map_refuses_non_finite_times() -> None:
    """Readers drop points with a non-finite time (with a warning); a map built directly with one
    is refused, saying what was expected, instead of a NaN reaching the time features."""
    with pytest.raises(MapFormatError, match="1 non-finite values: expected a finite time per point"):
        PointMap(np.zeros((3, 3)), np.array([0.0, np.nan, 1.0]))


def _write_e57(path: Path, rng: np.random.Generator) -> np.ndarray:
    """Two scans of the same floor patch in their own frames, the second posed by a 90 degree turn
    about z and a 10 m shift. Returns the patch's points in a scan's own frame."""
    pye57 = pytest.importorskip("pye57")
    from scipy.spatial.transform import Rotation

    n = 3000
    u, v = rng.uniform(0, 5, (2, n))
    local = np.c_[u, v, rng.normal(0, 0.01, n)]
    data = {"cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2],
            "intensity": rng.random(n).astype(np.float32), "colorRed": np.full(n, 200, np.uint8),
            "colorGreen": np.full(n, 10, np.uint8), "colorBlue": np.full(n, 30, np.uint8)}
    e57 = pye57.E57(str(path), mode="w")
    e57.write_scan_raw(data, name="s0")
    x, y, z, w = Rotation.from_euler("z", 90, degrees=True).as_quat()
    e57.write_scan_raw(data, name="s1", rotation=np.array([w, x, y, z]), translation=np.array([10.0, 0, 0]))
    e57.close()
    return local


def test_e57_scans_are_read_with_their_poses(tmp_path: Path) -> None:
    path = tmp_path / "survey.e57"
    a = b = _write_e57(path, np.random.default_rng(0))
    m = read_map(path)
    assert m.n_points == len(a) + len(b) and m.times_s is None  # pye57 writes no start times
    assert m.metadata["format"] == "e57" and m.metadata["e57_scans"] == 2
    np.testing.assert_array_equal(m.fields["scan"], np.repeat([0, 1], len(a)))
    # scan 0 as stored; scan 1 turned by 90 degrees about z, then shifted 10 m along x
    np.testing.assert_allclose(m.points_xyz[: len(a)], a, atol=1e-6)
    posed = np.c_[10.0 - b[:, 1], b[:, 0], b[:, 2]]
    np.testing.assert_allclose(m.points_xyz[len(a):], posed, atol=1e-6)
    assert set(np.unique(m.fields["red"])) == {200} and m.fields["intensity"].dtype == np.float32


def test_e57_scan_start_times_become_the_points_times(tmp_path: Path) -> None:
    """Each scan's acquisitionStart (GPS seconds) is its points' time; scans without one (pye57
    writes 0) leave the map without time."""
    import types

    pye57 = pytest.importorskip("pye57")
    rng = np.random.default_rng(1)
    pts = rng.random((200, 3))
    data = {"cartesianX": pts[:, 0], "cartesianY": pts[:, 1], "cartesianZ": pts[:, 2]}
    path = tmp_path / "timed.e57"
    e57 = pye57.E57(str(path), mode="w")
    for k, start in enumerate((1.0e9, 1.0e9 + 600.0)):
        hdr = types.SimpleNamespace(acquisitionStart_dateTimeValue=start, name=f"s{k}",
                                    rotation=np.array([1.0, 0, 0, 0]), translation=np.zeros(3))
        hdr.xMinimum, hdr.yMinimum, hdr.zMinimum = pts.min(axis=0)
        hdr.xMaximum, hdr.yMaximum, hdr.zMaximum = pts.max(axis=0)
        e57.write_scan_raw(data, name=f"s{k}", scan_header=hdr)
    e57.close()
    m = read_map(path)
    assert m.time_field == "gps_time" and m.time_unit == "s"
    np.testing.assert_array_equal(m.times_s, np.repeat([1.0e9, 1.0e9 + 600.0], 200))


def _write_timed_e57(path: Path, scans: list[dict]) -> None:
    """An E57 file whose scans carry a per-point ``timeStamp`` (pye57 writes none: the scans are
    written through its libE57Format bindings). Each scan: ``xyz`` (n, 3), ``stamp`` (n,) or
    None, optional ``invalid_time`` / ``invalid_xyz`` (n,) 0/1 and ``start`` (acquisitionStart)."""
    pye57 = pytest.importorskip("pye57")
    from pye57 import libe57

    e57 = pye57.E57(str(path), mode="w")
    imf = e57.image_file
    for k, sc in enumerate(scans):
        xyz = sc["xyz"]
        node = libe57.StructureNode(imf)
        node.set("guid", libe57.StringNode(imf, f"{{{k:08d}-0000-0000-0000-000000000000}}"))
        node.set("name", libe57.StringNode(imf, f"s{k}"))
        if sc.get("start") is not None:
            start = libe57.StructureNode(imf)
            start.set("dateTimeValue", libe57.FloatNode(imf, float(sc["start"])))
            start.set("isAtomicClockReferenced", libe57.IntegerNode(imf, 1))
            node.set("acquisitionStart", start)
        proto = libe57.StructureNode(imf)
        fields = {}
        for i, name in enumerate(("cartesianX", "cartesianY", "cartesianZ")):
            proto.set(name, libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, -1e9, 1e9))
            fields[name] = np.ascontiguousarray(xyz[:, i], dtype=np.float64)
        if sc.get("stamp") is not None:
            proto.set("timeStamp", libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, -1e10, 1e10))
            fields["timeStamp"] = np.ascontiguousarray(sc["stamp"], dtype=np.float64)
        for key, name in (("invalid_time", "isTimeStampInvalid"), ("invalid_xyz", "cartesianInvalidState")):
            if sc.get(key) is not None:
                proto.set(name, libe57.IntegerNode(imf, 0, 0, 2))
                fields[name] = np.ascontiguousarray(sc[key], dtype=np.int8)
        points = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
        node.set("points", points)
        e57.data3d.append(node)
        buffers = libe57.VectorSourceDestBuffer()
        for name, arr in fields.items():
            buffers.append(libe57.SourceDestBuffer(imf, name, arr, arr.size, True, True))
        writer = points.writer(buffers)
        writer.write(xyz.shape[0])
        writer.close()
    e57.close()


def test_e57_per_point_time_stamps_are_the_points_times(tmp_path: Path) -> None:
    """A mobile mapper's export: one scan, each point stamped (seconds since the scan's start, as
    the standard says); a point with an invalid time stamp is left out, and a point pye57 drops
    for invalid coordinates takes its time stamp with it (the times stay aligned)."""
    xyz = np.arange(15.0).reshape(5, 3)
    stamp = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    path = tmp_path / "slam.e57"
    _write_timed_e57(path, [{"xyz": xyz, "stamp": stamp, "start": 1.3e9,
                             "invalid_time": np.array([0, 0, 1, 0, 0]),
                             "invalid_xyz": np.array([0, 1, 0, 0, 0])}])
    with pytest.warns(DroppedPointsWarning, match="dropped 1 of 4 points"):
        m = read_map(path)
    assert m.time_field == "gps_time" and m.time_unit == "s"
    np.testing.assert_array_equal(m.times_s, 1.3e9 + np.array([0.0, 1.5, 2.0]))
    np.testing.assert_array_equal(m.points_xyz + m.origin_xyz, xyz[[0, 3, 4]])


def test_e57_time_stamps_on_the_start_clock_are_taken_as_they_are(tmp_path: Path) -> None:
    """Some writers store GPS time in timeStamp itself: stamps within a day of the scan's start
    are not added to it again."""
    xyz = np.random.default_rng(2).random((4, 3))
    path = tmp_path / "gps.e57"
    _write_timed_e57(path, [{"xyz": xyz, "stamp": 1.3e9 + np.arange(4.0), "start": 1.3e9}])
    np.testing.assert_array_equal(read_map(path).times_s, 1.3e9 + np.arange(4.0))


def test_e57_scans_without_start_times_keep_stamps_only_on_one_clock(tmp_path: Path) -> None:
    """Without start times, stamps are used as they are when the scans' ranges do not overlap;
    stamps that each scan restarts cannot be put on one clock: no time, and info says why."""
    xyz = np.random.default_rng(3).random((3, 3))
    apart = tmp_path / "apart.e57"
    _write_timed_e57(apart, [{"xyz": xyz, "stamp": np.array([0.0, 1, 2])},
                             {"xyz": xyz, "stamp": np.array([10.0, 11, 12])}])
    m = read_map(apart)
    assert m.time_field == "timestamp"
    np.testing.assert_array_equal(m.times_s, [0.0, 1, 2, 10, 11, 12])
    restart = tmp_path / "restart.e57"
    _write_timed_e57(restart, [{"xyz": xyz, "stamp": np.array([0.0, 1, 2])},
                               {"xyz": xyz, "stamp": np.array([0.5, 1.5, 2.5])}])
    m = read_map(restart)
    assert m.times_s is None and "overlap" in m.metadata["e57_time_note"]
    from mapquality.io import reading_notices

    assert any("cannot be put on one clock" in n for n in reading_notices(m))
    assert "time: none (E57: the scans' per-point time stamps overlap" in format_summary(describe_map(m))
    partly = tmp_path / "partly.e57"
    _write_timed_e57(partly, [{"xyz": xyz, "stamp": np.array([0.0, 1, 2])}, {"xyz": xyz, "stamp": None}])
    m = read_map(partly)
    assert m.times_s is None and "neither a start time nor per-point time stamps" in m.metadata["e57_time_note"]


def test_e57_scans_mix_time_stamps_and_start_times(tmp_path: Path) -> None:
    """With start times, a scan with stamps counts them from its start and a static scan without
    gets its start for every point."""
    xyz = np.random.default_rng(4).random((2, 3))
    path = tmp_path / "mixed.e57"
    _write_timed_e57(path, [{"xyz": xyz, "stamp": np.array([0.25, 0.75]), "start": 1.0e9},
                            {"xyz": xyz, "stamp": None, "start": 1.0e9 + 60.0}])
    np.testing.assert_array_equal(read_map(path).times_s, [1.0e9 + 0.25, 1.0e9 + 0.75, 1.0e9 + 60, 1.0e9 + 60])


def test_a_corrupt_e57_is_one_clear_error(tmp_path: Path) -> None:
    pytest.importorskip("pye57")
    bad = tmp_path / "bad.e57"
    bad.write_bytes(b"ASTM-E57" + b"\0" * 100)
    with pytest.raises(MapFormatError, match="not a readable E57 file"):
        read_map(bad)


def _foot_las(path: Path, x: np.ndarray) -> None:
    """A LAS file of points ``x`` (file units) whose coordinate system is in US survey feet (WKT)."""
    import laspy

    wkt = ('PROJCS["NAD83 / Oregon GIC Lambert (ft)",GEOGCS["NAD83",UNIT["degree",0.0174532925199433]],'
           'PROJECTION["Lambert_Conformal_Conic_2SP"],UNIT["US survey foot",0.304800609601219]]')
    hdr = laspy.LasHeader(point_format=3, version="1.2")
    hdr.scales = np.array([0.01, 0.01, 0.01])
    hdr.offsets = np.zeros(3)
    hdr.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(wkt))
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = x[:, 0], x[:, 1], x[:, 2]
    las.write(str(path))


def test_a_foot_las_is_analysed_in_metres_and_written_back_in_feet(tmp_path: Path) -> None:
    """A LAS file whose coordinate system is in US survey feet: read in metres (every distance
    setting means what it says), `info` and the notices say so, and a written copy holds the
    file's own coordinates bit for bit."""
    pytest.importorskip("laspy")
    from mapquality.config import PipelineConfig
    from mapquality.io.las import linear_unit
    from mapquality.pipeline import _unit_notices

    ft = 1200 / 3937
    x = np.column_stack([np.arange(7.0) * 1.37, np.arange(7.0) * 0.29, np.full(7, 3.33)])
    _foot_las(tmp_path / "ft.las", x)
    m = read_map(tmp_path / "ft.las")
    assert m.metadata["linear_unit"] == "US survey foot"
    assert m.metadata["metres_per_unit"] == pytest.approx(ft)
    assert m.unit_m == pytest.approx(ft) and m.metadata["unit_source"] == "file"
    np.testing.assert_allclose(m.points_xyz, x * ft, atol=1e-12)  # metres
    np.testing.assert_allclose(m.world_xyz(), x, atol=1e-12)  # the file's unit
    np.testing.assert_allclose(m.to_world(m.points_xyz[:2]), x[:2], atol=1e-12)
    assert "unit: US survey foot (0.304801 m; analysed in metres, written back" in format_summary(describe_map(m))
    note = _unit_notices(m, PipelineConfig())
    assert len(note) == 1 and "analysed in metres (x 0.304801)" in note[0] and "as its file says" in note[0]
    # written back: the very coordinates the file has (a product and a quotient would not give
    # back every one of them)
    write_map(tmp_path / "back.ply", m.subset(np.arange(7)[::-1]))
    back = read_map(tmp_path / "back.ply")
    np.testing.assert_array_equal(back.points_xyz, read_map(tmp_path / "ft.las", units="m").points_xyz[::-1])
    assert back.unit_m == 1.0  # a PLY says nothing of its unit
    # read as metres on purpose: no conversion, and a warning that the distances are then feet
    raw = read_map(tmp_path / "ft.las", units="m")
    assert raw.unit_m == 1.0 and raw.metadata["unit_source"] == "given"
    np.testing.assert_array_equal(raw.points_xyz, m.file_local_xyz())
    note = _unit_notices(raw, PipelineConfig())
    assert len(note) == 1 and "distances (3 m tiles" in note[0] and "read as metres" in note[0]
    assert "read as metres (--units m)" in format_summary(describe_map(raw))
    # a LAS file that declares no unit is read as metres, with a hint; unless the unit was given
    bare = PointMap(np.zeros((2, 3)), metadata={"format": "las/1.2/pf3"})
    (hint,) = _unit_notices(bare, PipelineConfig())
    assert "declares no coordinate unit" in hint and "--units ft" in hint
    given = PointMap(np.zeros((2, 3)), metadata={"format": "las/1.2/pf3", "unit_source": "given"})
    assert _unit_notices(given, PipelineConfig()) == []
    # a metre map, or one that says nothing, gets no notice
    metre = PointMap(np.zeros((2, 3)), metadata={"linear_unit": "metre", "metres_per_unit": 1.0})
    assert _unit_notices(metre, PipelineConfig()) == []
    assert _unit_notices(PointMap(np.zeros((2, 3))), PipelineConfig()) == []
    assert linear_unit([]) is None


def test_info_tells_the_point_sources_and_an_undeclared_las_unit() -> None:
    """`info` on a LAS-format map: its point sources (flight lines) and the median time between
    their starts; a unit the file does not declare is said to be read as metres."""
    m = PointMap(np.zeros((5, 3)), np.array([0.0, 1.0, 100.0, 101.0, 250.0]),
                 fields={"point_source_id": np.array([7, 7, 3, 3, 9], dtype=np.uint16)},
                 metadata={"format": "las/1.4/pf6"})
    d = describe_map(m)
    assert d["flight_lines"] == {"count": 3, "gap_s": 125.0}
    text = format_summary(d)
    assert "point sources (point_source_id; the flight lines of an airborne survey): 3, starting 2.08 min apart" in text
    assert "unit: none declared: read as metres (give --units ft" in text
    assert describe_map(PointMap(np.zeros((2, 3))))["flight_lines"] is None
    scans = describe_map(PointMap(np.zeros((4, 3)), np.array([0.0, 0.05, 0.1, 0.3]),
                                  fields={"scan": np.array([0, 0, 1, 2], dtype=np.int32)}))
    assert scans["scans"] == {"count": 3, "gap_s": 0.15} and scans["flight_lines"] is None
    assert "scans (field 'scan'): 3, starting 150 ms apart (median)" in format_summary(scans)
    given = PointMap(np.zeros((2, 3)), metadata={"format": "las/1.4/pf6", "unit_source": "given",
                                                  "coordinate_unit": "metre"})
    assert "unit: metre" in format_summary(describe_map(given))


def test_units_given_for_a_file_that_says_nothing(tmp_path: Path) -> None:
    """`units="ft"` on a PLY (which has no unit): metres inside, the file's feet in every copy
    written, and the label sidecar's key is the file's points whatever the unit they are read in."""
    from mapquality.labelstore import map_key

    rng = np.random.default_rng(5)
    x = rng.uniform(-300.0, 300.0, (500, 3))
    write_map(tmp_path / "f.ply", PointMap(x, fields={"intensity": np.arange(500, dtype=np.uint16)}))
    m = read_map(tmp_path / "f.ply", units="ft")
    assert m.unit_m == 0.3048 and m.metadata["unit_source"] == "given" and m.metadata["coordinate_unit"] == "foot"
    np.testing.assert_array_equal(m.points_xyz, x * 0.3048)
    assert np.any(m.points_xyz / 0.3048 != x)  # why the file's own coordinates are kept
    write_map(tmp_path / "g.ply", m.with_fields(label=np.ones(500, dtype=np.uint8)))
    g = read_map(tmp_path / "g.ply")
    np.testing.assert_array_equal(g.points_xyz, x)
    np.testing.assert_array_equal(g.fields["intensity"], np.arange(500))
    assert map_key(m.file_local_xyz(), m.origin_xyz) == map_key(read_map(tmp_path / "f.ply").points_xyz)
    sub = m.subset(np.arange(10))
    np.testing.assert_array_equal(sub.world_xyz(), x[:10])
    with pytest.raises(MapFormatError, match="units must be auto, m, ft, us-ft; found 'yards'"):
        read_map(tmp_path / "f.ply", units="yards")


def test_e57_points_marked_invalid_are_not_in_the_map(tmp_path: Path) -> None:
    pye57 = pytest.importorskip("pye57")
    pts = np.random.default_rng(2).random((100, 3))
    invalid = np.zeros(100, dtype=np.int8)
    invalid[::4] = 1
    e57 = pye57.E57(str(tmp_path / "inv.e57"), mode="w")
    e57.write_scan_raw({"cartesianX": pts[:, 0], "cartesianY": pts[:, 1], "cartesianZ": pts[:, 2],
                        "cartesianInvalidState": invalid}, name="s0")
    e57.close()
    m = read_map(tmp_path / "inv.e57")
    np.testing.assert_allclose(m.points_xyz, pts[invalid == 0], atol=1e-6)


def test_a_single_precision_clock_far_from_zero_is_reported(tmp_path: Path) -> None:
    """A float32 time field holding epoch seconds resolves 128 s: `info` and the pipeline's
    notices say so; float32 seconds from the start, or float64 epoch seconds, are fine."""
    from mapquality.io import time_resolution_notice

    props = [("x", "float"), ("y", "float"), ("z", "float"), ("time", "float")]
    for t0, coarse in ((1.7e9, True), (0.0, False)):
        rows = [(float(i), 0.0, 0.0, t0 + 0.01 * i) for i in range(5)]
        (tmp_path / "t.ply").write_bytes(ply_bytes("binary_little_endian", props, rows))
        m = read_map(tmp_path / "t.ply")
        text = format_summary(describe_map(m))
        assert ("stored in single precision: resolves only 128 s" in text) == coarse, text
        note = time_resolution_notice(m)
        assert (note == ("the map's time field 'time' is stored in single precision and at its values resolves "
                         "only 128 s, so points built within that share one time; store times as double "
                         "(float64) or from the recording's start")) == coarse
    double = [(float(i), 0.0, 0.0, 1.7e9 + 0.01 * i) for i in range(5)]
    (tmp_path / "d.ply").write_bytes(ply_bytes("binary_little_endian", props[:3] + [("time", "double")], double))
    assert time_resolution_notice(read_map(tmp_path / "d.ply")) is None


def test_single_precision_coordinates_far_from_zero_are_reported(tmp_path: Path) -> None:
    """float32 UTM-like coordinates (x 5e5 m) resolve 3.125 cm: `info` and every command say so;
    float32 near zero, or float64 far from it, are fine. Large negative coordinates too."""
    from mapquality.io import coordinate_resolution_notice

    props = [("x", "float"), ("y", "float"), ("z", "float")]
    for x0, step in ((5.0e5, 0.03125), (-5.0e5, 0.03125), (1.0e3, None)):
        rows = [(x0 + i, 0.5 * i, 0.0) for i in range(5)]
        (tmp_path / "c.ply").write_bytes(ply_bytes("binary_little_endian", props, rows))
        m = read_map(tmp_path / "c.ply")
        assert m.metadata.get("coordinate_resolution_m") == step
        text = format_summary(describe_map(m))
        assert ("at these values they resolve only 3.12 cm" in text) == (step is not None), text
        note = coordinate_resolution_notice(m)
        assert (note is not None) == (step is not None)
        if note:
            assert note.startswith("the map's coordinates are stored in single precision (float32), which at "
                                   "their values resolves only 3.12 cm")
    double = [(5.0e5 + i, 0.0, 0.0) for i in range(5)]
    (tmp_path / "d.ply").write_bytes(ply_bytes("binary_little_endian", [(a, "double") for a in "xyz"], double))
    assert coordinate_resolution_notice(read_map(tmp_path / "d.ply")) is None


def test_large_negative_coordinates_are_shifted_and_round_trip(tmp_path: Path) -> None:
    xyz = np.array([[-6.0e5 + 0.123, -5.2e6 + 0.5, 10.25], [-6.0e5 + 1.5, -5.2e6, 11.0]])
    m = PointMap(points_xyz=xyz)
    write_map(tmp_path / "n.ply", m)
    back = read_map(tmp_path / "n.ply")
    assert np.all(back.origin_xyz[:2] < -1e5)
    assert np.abs(back.points_xyz).max() < 1e3
    np.testing.assert_array_equal(back.points_xyz + back.origin_xyz, xyz)


def test_a_las_map_is_written_back_as_las_with_its_header_and_every_dimension(tmp_path: Path) -> None:
    """classify a LAS survey to .laz: the file's coordinate system (WKT VLR), scales, offsets and
    point format carry over, every dimension is written back as it was (coordinates to the same
    integers, gps_time, intensity, classification, an array extra dimension), and the tool's
    fields are extra-bytes dimensions a LAS reader sees."""
    laspy = pytest.importorskip("laspy")
    src = tmp_path / "survey.las"
    wkt = ('PROJCS["NAD83 / Oregon GIC Lambert (ft)",GEOGCS["NAD83",UNIT["degree",0.0174532925199433]],'
           'PROJECTION["Lambert_Conformal_Conic_2SP"],UNIT["US survey foot",0.304800609601219]]')
    hdr = laspy.LasHeader(point_format=3, version="1.2")
    hdr.scales = np.array([0.01, 0.01, 0.001])
    hdr.offsets = np.array([630000.0, 4830000.0, 0.0])
    hdr.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(wkt))
    hdr.add_extra_dims([laspy.ExtraBytesParams(name="normal", type="3f4")])
    las = laspy.LasData(hdr)
    rng = np.random.default_rng(5)
    n = 50
    las.x = 630000.0 + rng.uniform(0, 100, n)
    las.y = 4830000.0 + rng.uniform(0, 100, n)
    las.z = rng.uniform(0, 30, n)
    las.gps_time = 3.0e5 + np.arange(n) * 0.5
    las.intensity = rng.integers(0, 65535, n).astype(np.uint16)
    las.classification = rng.integers(0, 10, n).astype(np.uint8)
    las.normal = rng.random((n, 3)).astype(np.float32)
    las.write(str(src))
    m = read_map(src, units="m")
    out = m.with_fields(patch=np.arange(n, dtype=np.int32) - 1, pred=np.full(n, 2, np.uint8),
                        confidence=np.linspace(0, 1, n).astype(np.float32))
    dest = tmp_path / "classified.laz"
    write_map(dest, out)
    back = laspy.read(str(dest))
    orig = laspy.read(str(src))
    for dim in ("X", "Y", "Z", "gps_time", "intensity", "classification", "normal"):
        np.testing.assert_array_equal(np.asarray(back[dim]), np.asarray(orig[dim]))
    np.testing.assert_array_equal(back.header.scales, orig.header.scales)
    np.testing.assert_array_equal(back.header.offsets, orig.header.offsets)
    assert back.header.point_format.id == 3
    assert any("US survey foot" in getattr(v, "string", "") for v in back.header.vlrs)
    np.testing.assert_array_equal(np.asarray(back["patch"]), np.arange(n) - 1)
    np.testing.assert_array_equal(np.asarray(back["pred"]), 2)
    np.testing.assert_array_equal(np.asarray(back["confidence"]), np.linspace(0, 1, n).astype(np.float32))
    # read in metres (its WKT says US survey feet), it is still written back in the file's feet
    in_m = read_map(src)
    assert in_m.unit_m != 1.0
    write_map(tmp_path / "from_metres.las", in_m)
    np.testing.assert_array_equal(np.asarray(laspy.read(str(tmp_path / "from_metres.las")).X), np.asarray(orig.X))
    # and it reads back as the map it was, with the tool's fields
    again = read_map(dest, units="m")
    np.testing.assert_array_equal(again.times_s, m.times_s)
    np.testing.assert_array_equal(again.fields["pred"], 2)


def test_a_ply_map_written_as_las_gets_a_header_of_its_own(tmp_path: Path) -> None:
    """A map from elsewhere: LAS 1.4 point format 6 (7 with colour) with its time as gps_time,
    millimetre scales;
    a field that fits a standard dimension fills it, one that does not (a float intensity) is kept
    beside it as it is; coordinates within half a millimetre; a non-finite coordinate is refused."""
    laspy = pytest.importorskip("laspy")
    rng = np.random.default_rng(6)
    xyz = rng.uniform(-50, 50, (40, 3))
    m = PointMap(xyz, np.arange(40) * 0.1, fields={"classification": np.full(40, 6, np.uint8),
                                                    "red": np.full(40, 255, np.uint8), "green": np.zeros(40, np.uint8),
                                                    "blue": np.full(40, 1, np.uint8), "X": np.ones(40),
                                                    "intensity": rng.random(40).astype(np.float32),
                                                    "ring": (np.arange(40) % 16).astype(np.int64)})
    dest = tmp_path / "map.las"
    write_map(dest, m)
    las = laspy.read(str(dest))
    assert (str(las.header.version), las.header.point_format.id) == ("1.4", 7)  # 7: with colour
    np.testing.assert_array_equal(np.asarray(las.red), 65535)  # 8-bit colour in LAS's 16-bit range
    np.testing.assert_array_equal(np.asarray(las.blue), 257)
    np.testing.assert_array_equal(np.asarray(las["X_value"]), 1.0)  # a field named X is not the raw X
    np.testing.assert_allclose(np.c_[las.x, las.y, las.z], xyz, atol=5e-4)
    np.testing.assert_array_equal(np.asarray(las.gps_time), np.arange(40) * 0.1)
    np.testing.assert_array_equal(np.asarray(las.classification), 6)
    np.testing.assert_array_equal(np.asarray(las["intensity_value"]), m.fields["intensity"])
    np.testing.assert_array_equal(np.asarray(las["ring"]), np.arange(40) % 16)
    bad_xyz = xyz.copy()
    bad_xyz[0, 0] = np.inf
    with pytest.raises(MapFormatError, match="1 rows have a non-finite coordinate"):
        write_map(tmp_path / "bad.las", PointMap(bad_xyz))


def test_a_map_written_as_pcd_reads_back_exactly_and_opens_in_open3d(tmp_path: Path) -> None:
    """Binary PCD out: float32 coordinates when they are float32 values (what PCL's point types
    hold), float64 when they need it; colour packed into PCL's rgb as the reader unpacks it; time
    and the tool's fields kept; open3d (PCL's format, another reader) sees the same points and
    colours."""
    rng = np.random.default_rng(7)
    xyz32 = rng.uniform(-20, 20, (500, 3)).astype(np.float32).astype(np.float64)
    red = rng.integers(0, 256, 500).astype(np.uint8)
    m = PointMap(xyz32, np.arange(500) * 0.01, fields={
        "red": red, "green": np.full(500, 7, np.uint8), "blue": np.full(500, 200, np.uint8),
        "intensity": rng.random(500).astype(np.float32)}).with_fields(pred=np.full(500, 2), patch=np.arange(500))
    dest = tmp_path / "map.pcd"
    write_map(dest, m)
    head = dest.read_bytes().split(b"DATA binary")[0].decode()
    assert "FIELDS x y z time intensity pred patch rgb" in head and "SIZE 4 4 4 8 4 1 4 4" in head
    back = read_map(dest)
    np.testing.assert_array_equal(back.points_xyz + back.origin_xyz, xyz32)
    np.testing.assert_array_equal(back.times_s, m.times_s)
    for name in ("red", "green", "blue", "intensity", "pred", "patch"):
        np.testing.assert_array_equal(back.fields[name], m.fields[name])
    o3d = pytest.importorskip("open3d")
    pc = o3d.io.read_point_cloud(str(dest))
    np.testing.assert_allclose(np.asarray(pc.points), xyz32, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pc.colors)[:, 0] * 255, red, atol=0.5)
    # double coordinates of a map near its zero (a SLAM map) as float32, within a tenth of a mm:
    # Open3D's legacy reader returns zeros for float64 ones
    near = PointMap(rng.uniform(-90, 90, (50, 3)))
    write_map(tmp_path / "near.pcd", near)
    assert b"SIZE 4 4 4" in (tmp_path / "near.pcd").read_bytes()[:300]
    np.testing.assert_allclose(np.asarray(o3d.io.read_point_cloud(str(tmp_path / "near.pcd")).points),
                               near.points_xyz, rtol=0, atol=1e-4)
    # a survey's large coordinates need float64 to come back exactly
    big = PointMap(np.c_[6.0e5 + rng.random(10), 6.8e6 + rng.random(10), rng.random(10)])
    write_map(tmp_path / "big.pcd", big)
    assert b"SIZE 8 8 8" in (tmp_path / "big.pcd").read_bytes()[:300]
    again = read_map(tmp_path / "big.pcd")
    np.testing.assert_array_equal(again.points_xyz + again.origin_xyz, big.points_xyz + big.origin_xyz)


def test_cloudcompares_scalar_fields_are_found_as_time(tmp_path: Path) -> None:
    """CloudCompare writes a PLY's scalar fields as scalar_<name>: its GPS time is the map's time
    (seconds by its name), a name without a prefix still wins, and a named field is as given."""
    from mapquality.io.times import find_time_field, unit_from_name

    assert find_time_field(["x", "y", "z", "scalar_Intensity", "scalar_GpsTime"]) == "scalar_GpsTime"
    assert find_time_field(["scalar_time", "time"]) == "time"
    assert find_time_field(["scalar_Intensity"]) is None
    assert unit_from_name("scalar_GpsTime") == "s" and unit_from_name("scalar_t_ns") == "ns"
    path = tmp_path / "cc.ply"
    pts = np.random.default_rng(3).random((20, 3))
    write_ply(path, PointMap(pts, fields={"scalar_GpsTime": 3.0e5 + np.arange(20.0)}))
    m = read_map(path)
    assert m.time_field == "scalar_GpsTime" and m.time_unit == "s"
    np.testing.assert_array_equal(m.times_s, 3.0e5 + np.arange(20.0))


def test_a_time_field_that_restarts_every_scan_is_told_from_a_clock():
    """Per-scan offsets (an accumulated map saved scan by scan, each point's time within its
    scan) restart in file order: 20 scans are 20 runs. A clock in time order, in random order,
    or keyframes stored out of time order are clocks."""
    from mapquality.io.times import restarting_runs

    rng = np.random.default_rng(4)
    offsets = np.concatenate([np.sort(rng.uniform(0, 0.1, 200)) for _ in range(20)])
    assert restarting_runs(offsets) == 20
    clock = np.sort(rng.uniform(0, 300, 4000))
    assert restarting_runs(clock) is None and restarting_runs(rng.permutation(clock)) is None
    keyframes = np.concatenate([k + np.sort(rng.uniform(0, 0.1, 200)) for k in rng.permutation(20)])
    assert restarting_runs(keyframes) is None
    assert restarting_runs(offsets[:190]) is None  # too few points to say


def test_a_map_too_large_to_read_is_refused_from_its_header(tmp_path: Path, monkeypatch) -> None:
    """A file whose header promises more points than the free memory can read is refused before
    reading (PLY, PCD, LAS alike), with what to do; with the memory, it reads."""
    from mapquality.io import las, pcd, ply

    pm = small_map(400)
    for ext in (".ply", ".pcd", ".laz"):
        write_map(tmp_path / f"m{ext}", pm)
    sizes = {ext: mod.read_size(tmp_path / f"m{ext}") for ext, mod in ((".ply", ply), (".pcd", pcd), (".laz", las))}
    assert all(v is not None and v[0] == 400 for v in sizes.values())
    # a PLY of x y z float and intensity ushort: its file and 14 + 16 bytes a point; ascii: 4 doubles
    for fmt, row in (("binary_little_endian", 14), ("ascii", 32)):
        (tmp_path / "h.ply").write_bytes(ply_bytes(fmt, [("x", "float"), ("y", "float"), ("z", "float"),
                                                         ("intensity", "ushort")], [(1.0, 2.0, 3.0, 4)] * 3))
        assert ply.read_size(tmp_path / "h.ply") == (3, (tmp_path / "h.ply").stat().st_size + 3 * (row + 16))
    monkeypatch.setenv("MAPQUALITY_MEMORY_BYTES", "20000")
    for ext in (".ply", ".pcd", ".laz"):
        with pytest.raises(MapFormatError, match=r"its 400 points need about .* MB to read and 0.019 MB is free: "
                                                 r"split it into parts first"):
            read_map(tmp_path / f"m{ext}")
    monkeypatch.setenv("MAPQUALITY_MEMORY_BYTES", "1e9")
    assert read_map(tmp_path / "m.ply").n_points == 400
    (tmp_path / "bad.ply").write_bytes(b"not a ply")
    assert ply.read_size(tmp_path / "bad.ply") is None  # the reader says what is wrong
    with pytest.raises(MapFormatError, match="not a PLY file"):
        read_map(tmp_path / "bad.ply")
    # a header promising 1e11 points in a file of a few bytes is a truncated file, not a big one
    head = (b"ply\nformat binary_little_endian 1.0\nelement vertex 100000000000\nproperty float x\n"
            b"property float y\nproperty float z\nend_header\n")
    (tmp_path / "cut.ply").write_bytes(head + b"\x00" * 24)
    assert ply.read_size(tmp_path / "cut.ply") is None
    with pytest.raises(MapFormatError) as err:
        read_map(tmp_path / "cut.ply")
    assert "need about" not in str(err.value)


@pytest.mark.parametrize("ext", [".ply", ".npz", ".las"])
def test_a_label_field_keeps_its_type_when_uint8_would_change_it(tmp_path, ext):
    """DESIGN fields are written in their dtype (label uint8) only where that keeps every value:
    an input's int32 label with -1 for "unlabelled" comes back as it was, one of 0-3 in float32
    becomes uint8."""
    from mapquality.io import read_map, write_map
    from mapquality.pointmap import PointMap, design_dtype

    xyz = np.random.default_rng(0).uniform(0, 10, (50, 3))
    lab = np.r_[np.full(10, -1), np.arange(40) % 4].astype(np.int32)
    write_map(tmp_path / f"a{ext}", PointMap(xyz, None, fields={"label": lab}))
    back = read_map(tmp_path / f"a{ext}").fields["label"]
    assert back.dtype.kind == "i" and back.dtype.itemsize >= 2
    np.testing.assert_array_equal(back, lab)
    write_map(tmp_path / f"b{ext}", PointMap(xyz, None, fields={"label": (np.arange(50) % 4).astype(np.float32)}))
    back = read_map(tmp_path / f"b{ext}").fields["label"]
    assert back.dtype == np.uint8 and back.tolist() == (np.arange(50) % 4).tolist()
    assert design_dtype("label", np.array([0.5, 1.0])).dtype == np.float64  # not whole numbers: kept
    assert design_dtype("confidence", np.array([0.25])).dtype == np.float32


def test_one_stray_time_stamp_neither_decides_the_unit_nor_stays_in_the_analysis(tmp_path):
    """A garbage stamp among 20 s of seconds (1e12: "microseconds" by the spread) does not make
    the map's times microseconds; the point is left out like a non-finite time, with a notice,
    and written back in place with its own value."""
    from mapquality.io import read_map, write_map
    from mapquality.io.maps import dropped_notice
    from mapquality.io.times import STRAY_MIN_S, detect_time_unit, stray_times
    from mapquality.pointmap import PointMap

    n = 5000
    t = np.linspace(0.0, 20.0, n)
    assert detect_time_unit("time", t)[0] == "s"
    for bad in (1e7, 1.7e9, 1e12):
        tt = t.copy()
        tt[7] = bad
        assert detect_time_unit("time", tt)[0] == "s", bad
        assert np.flatnonzero(stray_times(tt)).tolist() == [7]
    near = t.copy()
    near[7] = 20.0 + STRAY_MIN_S - 1.0  # within a minute of the recording: a time of it
    assert not stray_times(near).any()
    assert not stray_times(np.r_[t[:100], 1e12]).any()  # too few times to tell a stray
    xyz = np.random.default_rng(1).uniform(0, 10, (n, 3))
    tt = t.copy()
    tt[7] = 1e12
    write_map(tmp_path / "a.ply", PointMap(xyz, tt))
    pmap = read_map(tmp_path / "a.ply")
    assert pmap.n_points == n - 1 and pmap.time_unit == "s" and pmap.metadata["dropped_stray_time"] == 1
    note = dropped_notice(pmap)
    assert note is not None and note.startswith("1 of the file's 5,000 points has a time far outside the rest")
    write_map(tmp_path / "b.ply", pmap)
    back = read_map(tmp_path / "b.ply")  # the stray is in place again, with its value
    np.testing.assert_array_equal(back.file_rows()[0], xyz)
    assert back.dropped is not None and back.dropped.index.tolist() == [7] and back.dropped.times_s[0] == 1e12


def test_an_unwritable_folder_is_named_not_the_temporary_file(tmp_path, monkeypatch):
    from mapquality.io import atomic as atomic_mod
    from mapquality.io.atomic import atomic_write

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(tmp_path / ".out.ply.abc.tmp"))

    monkeypatch.setattr(atomic_mod.tempfile, "mkstemp", refuse)
    with (pytest.raises(MapFormatError, match=f"cannot write {tmp_path / 'out.ply'}: folder {tmp_path} is not writable$"),
          atomic_write(tmp_path / "out.ply") as fh):
        fh.write(b"x")


def test_las_bit_fields_too_narrow_for_the_values_keep_them_beside(tmp_path):
    """A PLY's classification up to 39 (a LAS 1.2 classification holds 5 bits) or return number
    up to 9 (3 bits) is written, the values kept exactly as `<name>_value` (it failed after the
    whole computation, blaming the coordinates)."""
    from mapquality.pointmap import PointMap

    xyz = np.random.default_rng(0).uniform(0, 10, (40, 3))
    cls, rn = (np.arange(40) % 40).astype(np.uint8), (np.arange(40) % 10).astype(np.uint8)
    write_map(tmp_path / "a.las", PointMap(xyz, None, fields={"classification": cls, "return_number": rn}))
    back = read_map(tmp_path / "a.las").fields
    np.testing.assert_array_equal(back["classification_value"], cls)
    np.testing.assert_array_equal(back["return_number_value"], rn)
    small = (np.arange(40) % 5).astype(np.uint8)  # fits: the standard field itself
    write_map(tmp_path / "b.las", PointMap(xyz, None, fields={"classification": small}))
    back = read_map(tmp_path / "b.las").fields
    np.testing.assert_array_equal(back["classification"], small)
    assert "classification_value" not in back
