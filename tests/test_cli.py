"""The command line as a user runs it: exit codes, one-line errors, every sample map."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLES = sorted((REPO / "sample_maps").glob("*.ply"))
MQ = [sys.executable, "-m", "mapquality.cli"]


def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*MQ, *map(str, args)], capture_output=True, text=True, timeout=timeout)


def assert_one_line_error(res: subprocess.CompletedProcess) -> None:
    assert res.returncode == 1, res
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("mapquality: ")
    assert "Traceback" not in res.stderr


def test_the_unit_choices_are_the_readers():
    """The CLI writes its --units and --time-unit choices out (so --help loads no numpy): they
    must be what read_map accepts, no more and no fewer."""
    from mapquality import cli
    from mapquality.io import UNITS_CHOICES
    from mapquality.io.times import UNIT_SCALE

    assert cli.UNITS == UNITS_CHOICES
    assert cli.TIME_UNITS == ("auto", *UNIT_SCALE)
    from mapquality.io import WRITE_EXTENSIONS

    assert cli.MAP_OUT == WRITE_EXTENSIONS


def test_an_output_map_no_writer_understands_is_refused_before_the_work(tmp_path):
    res = run("classify", REPO / "sample_maps" / "town_small_seed1.ply", "-o", tmp_path / "out.xyz")
    assert res.returncode == 2 and "cannot write '.xyz' maps; expected .ply, .pcd, .npz, .las, .laz" in res.stderr
    assert not (tmp_path / "out.xyz").exists()


@pytest.mark.parametrize(("exc", "said"), [
    ("format", "mapquality: bad header at line 3\n"),
    ("disk", "mapquality: OSError: [Errno 28] No space left on device\n"),
])
def test_a_failure_is_one_line_on_stderr_and_exit_1(monkeypatch, capsys, exc, said):
    # a library's message over several lines is joined; a system error (a full disk) is told
    # by name, not as a traceback
    from mapquality import cli
    from mapquality.errors import MapFormatError

    def boom(args):
        raise MapFormatError("bad header\n  at line 3") if exc == "format" else OSError(28, "No space left on device")

    parser = cli.build_parser
    monkeypatch.setattr(cli, "build_parser", lambda: _with_func(parser(), "info", boom))
    assert cli.main(["info", "m.ply"]) == 1
    assert capsys.readouterr().err == said


def _with_func(parser, command, fn):
    """``parser`` with ``command`` run by ``fn`` (set_defaults of its sub-parser)."""
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            action.choices[command].set_defaults(func=fn)
    return parser


def test_help_and_usage_errors():
    assert run("--help").returncode == 0
    assert run().returncode == 2
    assert run("info").returncode == 2
    assert run("synth", "x.ply", "--preset", "huge").returncode == 2


def test_bad_files_give_one_line_errors(tmp_path):
    missing = tmp_path / "missing.ply"
    assert_one_line_error(run("info", missing))
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"\x00\xff garbage \x13" * 100)
    assert_one_line_error(run("info", garbage))
    empty = tmp_path / "empty.pcd"
    empty.write_bytes(b"")
    assert_one_line_error(run("info", empty))
    trunc = tmp_path / "trunc.ply"
    trunc.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
                      b"property float y\nproperty float z\nend_header\n" + b"\x00" * 50)
    assert_one_line_error(run("info", trunc))
    unknown = tmp_path / "map.xyz123"
    unknown.write_text("1 2 3\n")
    assert_one_line_error(run("info", unknown))
    assert_one_line_error(run("evaluate", garbage, "--model", tmp_path / "nomodel.json"))


@pytest.mark.skipif(not SAMPLES, reason="no sample maps in sample_maps/")
@pytest.mark.slow
@pytest.mark.parametrize("sample", SAMPLES, ids=[p.name for p in SAMPLES])
def test_every_sample_map_runs_through_every_command(sample, tmp_path):
    res = run("info", sample)
    assert res.returncode == 0, res.stderr
    assert "points" in res.stdout
    res = run("info", sample, "--json")
    info = json.loads(res.stdout)
    assert info["n_points"] > 0
    seg = tmp_path / "seg.ply"
    res = run("segment", sample, "-o", seg)
    assert res.returncode == 0, res.stderr
    out = tmp_path / "out.ply"
    rep = tmp_path / "rep.json"
    res = run("classify", sample, "-o", out, "--report", rep)
    assert res.returncode == 0, res.stderr
    from mapquality.io import read_map

    src, classified = read_map(sample), read_map(out)
    assert classified.n_points == src.n_points
    assert np.allclose(classified.world_xyz(), src.world_xyz())  # same points, same order
    for name in ("patch", "pred", "confidence", "label"):
        assert name in classified.fields
    table = json.loads(rep.read_text())
    assert table["n_patches"] > 0
    assert {"copy_share", "copy_offset_m", "copy_gap_s"} <= set(table["patches"][0])
    # the suspicious patches are listed, most suspicious points first, where and why
    flagged = sorted((r for r in table["patches"] if r["pred"] > 1),
                     key=lambda r: (-r["n_points"] * r["p_suspicious"], r["patch"]))
    assert flagged, "the sample map has errors the bundled model finds"
    lines = res.stdout.splitlines()
    head = lines.index(next(ln for ln in lines if ln.startswith("suspicious patches, most suspicious points first")))
    listed = [int(ln.split()[1].rstrip(":")) for ln in lines[head + 1:head + 6] if ln.startswith("  patch ")]
    assert listed == [r["patch"] for r in flagged[:5]]
    top = flagged[0]
    assert f"{top['n_points']:,} points at" in lines[head + 1]
    # what it is ranked by, and stage 2's say on the cause (the sample maps have time)
    assert f"(p(suspicious) {top['p_suspicious']:.2f}, p(loop closure) {top['p_loop']:.2f})" in lines[head + 1]
    res = run("evaluate", sample, "--json")
    assert res.returncode == 0, res.stderr
    ev = json.loads(res.stdout)
    for key in ("accuracy", "balanced_accuracy", "confusion", "confusion_paper", "n_patches", "point_accuracy"):
        assert key in ev


@pytest.mark.slow
def test_synth_then_train_then_evaluate(tmp_path):
    a, b, model = tmp_path / "a.ply", tmp_path / "b.ply", tmp_path / "m.json"
    res = run("synth", a, "--seed", "7", "--preset", "small", "--points", "60000")
    assert res.returncode == 0, res.stderr
    from mapquality.io import read_map

    m = read_map(a)
    assert m.times_s is not None
    assert {"label", "surface"} <= set(m.fields)
    assert set(np.unique(m.fields["label"])) == {1, 2, 3}
    assert run("synth", b, "--seed", "8", "--preset", "small", "--points", "60000").returncode == 0
    res = run("train", a, "-o", model)
    assert res.returncode == 0, res.stderr
    assert json.loads(model.read_text())["format"] == "mapquality-model"
    res = run("evaluate", b, "--model", model, "--json")
    assert res.returncode == 0, res.stderr
    ev = json.loads(res.stdout)
    assert 0.0 <= ev["accuracy"] <= 1.0


def test_a_bad_sigma_is_a_usage_error_saying_what_was_expected():
    res = run("classify", "map.ply", "-o", "out.ply", "--sigma", "-0.01")
    assert res.returncode == 2 and "expected a number of metres > 0" in res.stderr
    assert "--sigma" in run("serve", "--help").stdout


def test_serve_finds_the_inspector_through_its_entry_point():
    from importlib.metadata import entry_points

    from app.server import run_server

    found = [ep for ep in entry_points(group="mapquality.apps") if ep.name == "inspector"]
    assert len(found) == 1 and found[0].load() is run_server
    assert run("serve", "--help").returncode == 0


def test_points_with_no_finite_coordinate_stay_in_the_outputs_rows(tmp_path):
    """A map with NaN rows (a driver's no-return points): `segment` and `classify` analyse the
    rest, say so once as a note (no Python warning), and write every row back where it was, in no
    patch, so the output lines up with the input row for row; the report's notices say it too."""
    from mapquality.io import read_map, write_map
    from mapquality.pointmap import PointMap

    rng = np.random.default_rng(4)
    g = np.stack(np.meshgrid(np.arange(0.0, 4.0, 0.05), np.arange(0.0, 4.0, 0.05), indexing="ij"), -1).reshape(-1, 2)
    x = np.column_stack([g, rng.normal(0.0, 0.004, len(g))])
    x[::10] = np.nan
    write_map(tmp_path / "holes.ply", PointMap(np.nan_to_num(x), np.arange(len(x)) * 1e-3))
    raw = (tmp_path / "holes.ply").read_bytes()
    head = raw[: raw.index(b"end_header\n") + 11]
    rec = np.frombuffer(raw[len(head):], dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("time", "<f8")]).copy()
    for k, axis in enumerate("xyz"):
        rec[axis] = x[:, k]
    (tmp_path / "holes.ply").write_bytes(head + rec.tobytes())
    note = f"{len(x[::10]):,} of the file's {len(x):,} points have a non-finite coordinate or time"
    for cmd in (["segment"], ["classify", "--report", tmp_path / "r.json"]):
        res = run(cmd[0], tmp_path / "holes.ply", "-o", tmp_path / "out.ply", *cmd[1:])
        assert res.returncode == 0, res.stderr
        assert res.stderr.count(note) == 1 and "Warning" not in res.stderr, res.stderr
        with pytest.warns(UserWarning, match=f"dropped {len(x[::10])} of {len(x)} points"):
            out = read_map(tmp_path / "out.ply")
        world, times, fields = out.file_rows()
        np.testing.assert_array_equal(world, x)
        np.testing.assert_array_equal(times, np.arange(len(x)) * 1e-3)
        patch = fields["patch"]
        assert (patch[::10] == -1).all() and (np.delete(patch, np.s_[::10]) >= 0).mean() > 0.99
    assert any(n.startswith(note) for n in json.loads((tmp_path / "r.json").read_text())["notices"])


def test_segment_in_feet_tiles_in_metres_and_writes_feet_back(tmp_path):
    """A 30 x 2 strip of ground in feet is 9.1 m long: `--units ft` cuts it into three tiles of
    at most 3 m (read as metres, 30 m: ten), says so, and the output holds the input's coordinates
    exactly."""
    from mapquality.io import read_map, write_map
    from mapquality.pointmap import PointMap

    rng = np.random.default_rng(3)
    g = np.stack(np.meshgrid(np.arange(0.0, 30.0, 0.05), np.arange(0.0, 2.0, 0.05), indexing="ij"), -1).reshape(-1, 2)
    x = np.column_stack([g + rng.uniform(-0.01, 0.01, g.shape), rng.normal(0.0, 0.004, len(g))])
    write_map(tmp_path / "strip.ply", PointMap(x))
    counts = {}
    for units in ("ft", "m"):
        res = run("segment", tmp_path / "strip.ply", "-o", tmp_path / f"out_{units}.ply", "--units", units)
        assert res.returncode == 0, res.stderr
        out = read_map(tmp_path / f"out_{units}.ply")
        np.testing.assert_array_equal(out.points_xyz, x)
        patch = out.fields["patch"]
        assert (patch >= 0).mean() > 0.99
        counts[units] = len(np.unique(patch[patch >= 0]))
        assert ("analysed in metres (x 0.3048)" in res.stderr) == (units == "ft")
    assert counts == {"ft": 3, "m": 10}
    assert run("segment", tmp_path / "strip.ply", "-o", tmp_path / "o.ply", "--units", "yd").returncode == 2


def test_progress_is_shown_on_a_terminal_only():
    """A long command says the step it is at on one terminal line, rewritten and cleared at the
    end; into a pipe or a file it writes nothing (the output stays the results)."""
    import io

    from mapquality.cli import TerminalProgress

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty = Tty()
    p = TerminalProgress(tty)
    p("segment", 0.0)
    p("prepare", 0.5)
    p.clear()
    text = tty.getvalue()
    assert text.startswith("\rmapquality: segmenting into plane patches (0 s)")
    assert "\rmapquality: preparing the training maps 50% (0 s)" in text
    assert text.endswith("\r" + " " * len("mapquality: preparing the training maps 50% (0 s)") + "\r")
    pipe = io.StringIO()
    q = TerminalProgress(pipe)
    q("segment", 0.0)
    q.clear()
    assert pipe.getvalue() == ""


def test_classify_writes_a_standalone_page_to_share(tmp_path):
    """--html: every point of the sample map in the colour of its predicted label, and the
    summary classify prints beside it."""
    import base64
    import re

    from mapquality.io import read_map
    from mapquality.labels import colors_for

    sample = REPO / "sample_maps" / "town_small_seed1.ply"
    res = run("classify", sample, "-o", tmp_path / "c.ply", "--html", tmp_path / "c.html")
    assert res.returncode == 0, res.stderr
    page = (tmp_path / "c.html").read_text()
    data = json.loads(re.search(r'<script id="data" type="application/json">(.*?)</script>', page, re.DOTALL).group(1))
    rgb = np.frombuffer(base64.b64decode(data["rgb"]), np.uint8).reshape(-1, 3)
    out = read_map(tmp_path / "c.ply")
    assert data["n"] == out.n_points == 100_000
    np.testing.assert_array_equal(rgb, colors_for(out.fields["pred"]))
    counts = res.stdout.splitlines()[0].split(": ", 1)[1]
    assert f'<pre id="summary-text">{counts}' in page and "suspicious patches, most suspicious points first" in page


def test_info_says_what_classifying_the_map_takes_and_whether_it_will_tile(tmp_path):
    """`info` prints the memory classify needs beside the map (500 / 300 bytes a point, the
    bench's constants) against what is free, and the tiles classify would pick; --json has it."""
    import os

    sample = Path(__file__).resolve().parents[1] / "sample_maps" / "town_small_seed1.ply"
    env = dict(os.environ, MAPQUALITY_MEMORY_BYTES="2e7")  # less than the 30 MB serial preparation
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "info", str(sample)], capture_output=True,
                         text=True, env=env, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == ("memory: classifying it takes about 48 MB beside the map (29 MB "
                                                   "with its steps one after the other); 19 MB is free: classify "
                                                   "will work in tiles of 50 m")
    env["MAPQUALITY_MEMORY_BYTES"] = "1e10"
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "info", str(sample), "--json"], capture_output=True,
                         text=True, env=env, check=False)
    mem = json.loads(res.stdout)["memory"]
    assert mem["overlapped_bytes"] == 100_000 * 500 and mem["serial_bytes"] == 100_000 * 300
    assert mem["tile_m"] is None and 0 < mem["available_bytes"] <= 1e10


def test_an_output_that_would_overwrite_an_input_or_another_output_is_refused_before_the_work(tmp_path):
    """`--report` naming the map, `train -o` naming a training map, two outputs on one file, an
    output in a folder that does not exist or naming a folder: one line, exit 1, before any work,
    and the input untouched."""
    m = tmp_path / "m.ply"
    m.write_bytes((REPO / "sample_maps" / "town_small_seed1.ply").read_bytes())
    before = m.read_bytes()
    cases = [
        (("classify", m, "-o", tmp_path / "o.ply", "--report", m), "--report"),
        (("classify", m, "-o", tmp_path / "o.ply", "--html", m), "--html"),
        (("classify", m, "-o", tmp_path / "c.ply", "--report", tmp_path / "c.ply"), "-o and --report are both"),
        (("classify", m, "-o", tmp_path / "o.ply", "--report", tmp_path / "r.json", "--html", tmp_path / "r.json"),
         "--report and --html are both"),
        (("train", m, "-o", m), "is the input"),
        (("classify", m, "-o", tmp_path / "o.ply", "--report", tmp_path / "nodir" / "r.json"), "does not exist"),
        (("classify", m, "-o", tmp_path / "o.ply", "--report", tmp_path), "found a folder"),
        (("assemble", m, "--trajectory", tmp_path / "t.txt", "-o", m), "is the input"),
    ]
    for args, says in cases:
        res = run(*args)
        assert_one_line_error(res)
        assert says in res.stderr, (args, res.stderr)
        assert m.read_bytes() == before
    assert not (tmp_path / "o.ply").exists() and not (tmp_path / "c.ply").exists()


def test_evaluate_without_any_truth_says_so_instead_of_printing_nan(tmp_path):
    from mapquality.io import read_map, write_map

    pmap = read_map(REPO / "sample_maps" / "town_small_seed1.ply")
    write_map(tmp_path / "u.ply", pmap.with_fields(label=np.zeros(pmap.n_points, np.uint8)))
    res = run("evaluate", tmp_path / "u.ply", "--json")
    assert_one_line_error(res)
    assert "no point is labelled 1, 2 or 3" in res.stderr and res.stdout == ""


def test_ports_tiles_and_version_are_checked_as_usage():
    res = run("serve", "--port", "99999")
    assert res.returncode == 2 and "expected a port number 1-65535" in res.stderr
    res = run("classify", "m.ply", "-o", "o.ply", "--tile", "2")
    assert res.returncode == 2 and "expected tiles of at least 10 m" in res.stderr
    res = run("--version")
    assert res.returncode == 0 and res.stdout.startswith("mapquality ")
    assert_one_line_error(run("serve", "no_such_map.ply"))
    assert run("synth", "x.ply", "--points", "0").returncode == 2 and run("synth", "x.ply", "--seed", "-1").returncode == 2


def test_serve_refuses_a_map_it_cannot_read_and_a_port_in_use_before_serving(tmp_path):
    import socket

    (tmp_path / "junk.ply").write_text("junk")
    res = run("serve", tmp_path / "junk.ply", timeout=60)
    assert_one_line_error(res)
    assert "not a PLY file" in res.stderr
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        res = run("serve", "--port", str(port), timeout=60)
    assert_one_line_error(res)
    assert f"cannot serve on 127.0.0.1:{port}" in res.stderr


def test_a_reader_that_stops_early_does_not_stop_the_files_being_written(tmp_path):
    """`mapquality classify ... | head -1`: the pipe closes before the summary is printed; the
    report and the page are still written and the command succeeds."""
    proc = subprocess.Popen([*MQ, "classify", str(REPO / "sample_maps" / "town_small_seed1.ply"), "-o",
                             str(tmp_path / "o.ply"), "--report", str(tmp_path / "r.json"), "--html",
                             str(tmp_path / "p.html")], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader is gone before anything is printed
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == 0, err
    assert "BrokenPipe" not in err
    assert (tmp_path / "r.json").exists() and (tmp_path / "p.html").exists()
    # `... 2>&1 | head`: the notes (a map without time has one) go to the closed pipe too
    from mapquality.io import read_map, write_map
    from mapquality.pointmap import PointMap

    pm = read_map(REPO / "sample_maps" / "town_small_seed1.ply")
    write_map(tmp_path / "notime.ply", PointMap(pm.points_xyz + pm.origin_xyz, None))
    proc = subprocess.Popen([*MQ, "classify", str(tmp_path / "notime.ply"), "-o", str(tmp_path / "o2.ply")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    assert proc.stdout is not None
    proc.stdout.close()
    assert proc.wait(timeout=300) == 0 and (tmp_path / "o2.ply").exists()


def test_label_values_other_than_the_codes_are_refused_by_train_and_evaluate(tmp_path):
    """A `label` field of another scheme (-1 for unlabelled, 7 for a class) is one line, exit 1,
    by train and evaluate, not quietly read as unlabelled or as 255; classify ignores it and
    keeps it as it was."""
    from mapquality.io import read_map, write_map

    pmap = read_map(REPO / "sample_maps" / "town_small_seed1.ply")
    lab = pmap.fields["label"].astype(np.int32)
    lab[::7] = -1
    write_map(tmp_path / "m.ply", pmap.with_fields(label=lab))
    for args in (("train", tmp_path / "m.ply", "-o", tmp_path / "model.json"), ("evaluate", tmp_path / "m.ply")):
        res = run(*args)
        assert_one_line_error(res)
        assert "values other than the label codes 0-3" in res.stderr and "-1 on 14,286 points" in res.stderr
    assert not (tmp_path / "model.json").exists()
    res = run("classify", tmp_path / "m.ply", "-o", tmp_path / "out.ply")
    assert res.returncode == 0, res.stderr
    np.testing.assert_array_equal(read_map(tmp_path / "out.ply").fields["label"], lab)


def test_bag_only_assemble_options_are_refused_for_scan_files(tmp_path):
    res = run("assemble", REPO / "sample_maps" / "town_small_seed1.ply", "--trajectory", tmp_path / "t.txt",
              "--every", "3", "-o", tmp_path / "o.ply")
    assert_one_line_error(res)
    assert "--every is for a ROS bag" in res.stderr
