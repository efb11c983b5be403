"""The ``mapquality`` command line: it parses, calls one library function per command, prints.

Exit status: 0 success; 1 bad input or a known failure, with one plain line on stderr saying what
was expected; 2 usage errors (argparse). Heavy imports happen inside the commands so that
``mapquality --help`` is instant.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import warnings
from pathlib import Path
from typing import Any, ClassVar

logger = logging.getLogger("mapquality")

# written out, not imported, so that ``--help`` does not load numpy; tests/test_cli.py checks
# they are mapquality.io's (UNITS_CHOICES, and "auto" with the keys of UNIT_SCALE)
TIME_UNITS = ("auto", "s", "ms", "us", "ns")
UNITS = ("auto", "m", "ft", "us-ft")
MAP_OUT = (".ply", ".pcd", ".npz", ".las", ".laz")  # mapquality.io.WRITE_EXTENSIONS


def _map_out(text: str) -> Path:
    """An argparse type: an output map path whose extension a writer understands, checked before
    the work rather than after it."""
    path = Path(text)
    if path.suffix.lower() not in MAP_OUT:
        raise argparse.ArgumentTypeError(
            f"cannot write '{path.suffix or '(no extension)'}' maps; expected {', '.join(MAP_OUT)}")
    return path


def _positive(unit: str, example: str) -> Any:
    """An argparse type: a finite number of ``unit`` > 0 (``--sigma`` in metres, ``--period`` in
    seconds), with a message naming the unit and an example."""

    def parse(text: str) -> float:
        import math

        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"expected a number of {unit} > 0 (e.g. {example}), found {text!r}")
        return value

    return parse


_metres = _positive("metres", "0.02")
_seconds = _positive("seconds", "0.1")

#: Smallest ``--tile``, metres: a tile is judged with its margin of context around it, and
#: squares smaller than a few patch tiles (3 m) would only repeat the margins' work.
MIN_TILE_M = 10.0


def _tile_size(text: str) -> float:
    """An argparse type: ``--tile``, metres, at least :data:`MIN_TILE_M`."""
    value = _positive("metres", "--tile 200")(text)
    if value < MIN_TILE_M:
        raise argparse.ArgumentTypeError(f"expected tiles of at least {MIN_TILE_M:g} m (e.g. --tile 100), found {text!r}")
    return value


def _whole(least: int, example: str) -> Any:
    """An argparse type: a whole number of at least ``least``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = least - 1
        if value < least:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {least} (e.g. {example}), found {text!r}")
        return value

    return parse


def _port(text: str) -> int:
    """An argparse type: a TCP port, 1-65535."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 1-65535 (e.g. --port 8080), found {text!r}")
    return value


def _add_units_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--units", default="auto", choices=UNITS,
                   help="unit of the map's coordinates (default: what the file declares, else metres); "
                        "a map in feet is analysed in metres and written back in feet")


def _add_map_options(p: argparse.ArgumentParser) -> None:
    _add_units_option(p)
    p.add_argument("--time-field", default=None, help="name of the per-point time field (default: auto)")
    p.add_argument("--time-unit", default="auto", choices=TIME_UNITS, help="unit of the time field")
    p.add_argument("--trajectory", type=Path, default=None, help="TUM or KITTI trajectory (supplies t_min)")
    p.add_argument("--trajectory-times", type=Path, default=None, help="times file for a KITTI trajectory")


def _add_sigma_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sigma", type=_metres, default=None, help="range-noise sigma in metres (default: estimated)")


def _add_model_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", type=Path, default=None,
                   help="model JSON, or a bundled model: default (street-level SLAM maps) or aerial "
                        "(airborne surveys); default: default")
    _add_sigma_option(p)


def _read(path: Path, args: argparse.Namespace) -> Any:
    from mapquality.io import read_map, read_trajectory

    pmap = read_map(path, time_field=args.time_field, time_unit=args.time_unit, units=args.units)
    if getattr(args, "trajectory", None) is not None:
        pmap.trajectory = read_trajectory(args.trajectory, times_path=args.trajectory_times)
    return pmap


def _check_outputs(inputs: list[Path], outputs: list[tuple[str, Path | None]], *,
                   may_replace_input: tuple[str, ...] = ()) -> None:
    """Refuse, before any work, an output that could not be written or would destroy data: a
    folder, a folder that does not exist or cannot be written to, an input file (except the
    outputs named in ``may_replace_input``: a classified map written over its own map keeps every
    field of it), or the same file as another output.

    Args:
        inputs: the files the command reads.
        outputs: ``(option, path)`` pairs (``("-o", Path("out.ply"))``; None = not asked for).
        may_replace_input: the options whose file may be an input.

    Raises:
        MapFormatError: with which option and what was expected.
    """
    from mapquality.errors import MapFormatError

    def same(a: Path, b: Path) -> bool:
        try:
            return os.path.samefile(a, b)
        except OSError:  # one of them does not exist (yet)
            return os.path.abspath(a) == os.path.abspath(b)

    named = [(opt, path) for opt, path in outputs if path is not None]
    for k, (opt, path) in enumerate(named):
        if path.is_dir():
            raise MapFormatError(f"cannot write {path} ({opt}): expected a file path, found a folder")
        folder = path.parent if str(path.parent) else Path(".")
        if not folder.is_dir():
            raise MapFormatError(f"cannot write {path} ({opt}): folder {folder} does not exist")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise MapFormatError(f"cannot write {path} ({opt}): folder {folder} is not writable")
        if opt not in may_replace_input:
            for src in inputs:
                if same(path, src):
                    raise MapFormatError(f"{opt} {path} is the input {src}: it would be overwritten; "
                                         "expected another file")
        for other, earlier in named[:k]:
            if same(path, earlier):
                raise MapFormatError(f"{other} and {opt} are both {path}: expected two different files")


def _config(args: argparse.Namespace) -> Any:
    from mapquality.config import PipelineConfig

    return PipelineConfig(flavour=getattr(args, "flavour", None) or "ours").with_sigma(getattr(args, "sigma", None))


def _load_model(path: Path | None) -> Any:
    from mapquality.pipeline import MapQualityModel, model_path

    return MapQualityModel.load(model_path(path))


def _with_overrides(model: Any, args: argparse.Namespace) -> Any:
    """Apply a --sigma override to a loaded model's segmentation settings."""
    model.config = model.config.with_sigma(getattr(args, "sigma", None))
    return model


class TerminalProgress:
    """The step a long command is at, on one line of a terminal: ``mapquality: segment (12 s)``,
    rewritten in place and cleared at the end; nothing when the stream is not a terminal (a pipe,
    a log file, the tests), so that output stays exactly the results."""

    STEPS: ClassVar[dict[str, str]] = {
        "scans": "reading the scans", "clouds": "reading the clouds",
        "segment": "segmenting into plane patches", "graph": "building the patch graph",
        "features": "computing the features and the second-layer evidence",
        "prepare": "preparing the training maps", "tile": "classifying tile by tile",
        "stage1": "stage 1 (plausible or suspicious)", "stage2": "stage 2 (local error or loop closure)",
        "writing": "writing the map",
    }

    def __init__(self, stream: Any = None) -> None:
        import time

        self.stream = stream if stream is not None else sys.stderr
        self.on = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.width = 0

    def __call__(self, step: str, frac: float) -> None:
        import time

        if not self.on:
            return
        done = f" {frac:.0%}" if 0.0 < frac < 1.0 else ""
        text = f"mapquality: {self.STEPS.get(step, step)}{done} ({time.perf_counter() - self.t0:.0f} s)"
        self.stream.write("\r" + text.ljust(self.width))
        self.stream.flush()
        self.width = len(text)

    def clear(self) -> None:
        if self.on and self.width:
            self.stream.write("\r" + " " * self.width + "\r")
            self.stream.flush()
            self.width = 0


# ----------------------------------------------------------------------------- commands
def cmd_info(args: argparse.Namespace) -> int:
    from mapquality.io.rosbag import bag_summary, is_bag
    from mapquality.summary import describe_map, format_summary

    if is_bag(args.map):
        topics, span = bag_summary(args.map)

        def rate(n: int) -> float | None:
            return round((n - 1) / span, 2) if span > 0 and n > 1 else None

        if args.json:
            print(json.dumps({"source": str(args.map), "format": "rosbag", "duration_s": round(span, 3),
                              "topics": [{"topic": t, "type": m, "messages": n, "per_second": rate(n)}
                                         for t, m, n in topics]}, indent=1))
        else:
            print(f"{args.map}: ROS recording of {span:.1f} s, {len(topics)} topic{'s' if len(topics) != 1 else ''}")
            for t, m, n in topics:
                hz = rate(n)
                print(f"  {t}  {m}  {n:,} message{'s' if n != 1 else ''}" + (f" (about {hz:g} a second over the recording)"
                                                        if hz is not None else ""))
            print(f"put its clouds together with: mapquality assemble {args.map} --topic CLOUDS "
                  "--trajectory-topic POSES (an odometry topic, or /tf; or --trajectory FILE) -o map.ply")
        return 0
    pmap = _read(args.map, args)
    summary = describe_map(pmap)
    memory = _memory_needs(pmap)
    if args.json:
        print(json.dumps({**summary, "memory": memory}, indent=1))
        return 0
    print(format_summary(summary))
    print(_memory_line(memory))
    return 0


def _memory_needs(pmap: Any) -> dict[str, Any]:
    """What classifying the map takes beside the map itself (steps overlapped / one after the
    other), what is free, and the tiles ``classify`` would pick (None: the whole map at once)."""
    from mapquality.memory import (
        OVERLAPPED_BYTES_PER_POINT,
        SERIAL_BYTES_PER_POINT,
        available_memory_bytes,
    )
    from mapquality.tiles import TILE_MARGIN_M, tile_to_fit

    avail = available_memory_bytes()
    return {"overlapped_bytes": pmap.n_points * OVERLAPPED_BYTES_PER_POINT,
            "serial_bytes": pmap.n_points * SERIAL_BYTES_PER_POINT, "available_bytes": avail,
            "tile_m": tile_to_fit(pmap.points_xyz[:, :2], SERIAL_BYTES_PER_POINT, avail, margin_m=TILE_MARGIN_M)}


def _memory_line(m: dict[str, Any]) -> str:
    from mapquality.memory import format_bytes

    text = (f"memory: classifying it takes about {format_bytes(m['overlapped_bytes'])} beside the map "
            f"({format_bytes(m['serial_bytes'])} with its steps one after the other)")
    if m["available_bytes"] is not None:
        text += f"; {format_bytes(m['available_bytes'])} is free"
        if m["tile_m"] is not None:
            text += f": classify will work in tiles of {m['tile_m']:g} m"
        elif m["overlapped_bytes"] > m["available_bytes"]:
            text += ": its steps will run one after the other"
    return text


def cmd_synth(args: argparse.Namespace) -> int:
    from mapquality.io import write_map
    from mapquality.synth import synthesize

    _check_outputs([], [("OUT", args.out)])
    pmap = synthesize(preset=args.preset, seed=args.seed, n_points=args.points)
    write_map(args.out, pmap)
    lab = pmap.labels
    shares = "" if lab is None else ", ".join(
        f"{name} {100.0 * float((lab == c).mean()):.1f}%" for c, name in ((1, "plausible"), (2, "local"), (3, "loop"))
    )
    print(f"wrote {args.out}: {pmap.n_points} points ({shares})")
    return 0


def cmd_assemble(args: argparse.Namespace) -> int:
    from mapquality.errors import MapFormatError
    from mapquality.io import read_scans, read_trajectory, write_map
    from mapquality.io.rosbag import is_bag, read_bag
    from mapquality.io.scans import parse_extrinsic

    bag = len(args.scans) == 1 and is_bag(args.scans[0])
    _check_outputs([*args.scans, *(p for p in (args.trajectory, args.trajectory_times) if p is not None)],
                   [("-o", args.out)])
    if args.trajectory is None and not (bag and (args.trajectory_topic is not None or args.registered)):
        raise MapFormatError("give the poses: --trajectory FILE (TUM or KITTI)"
                             + (", or --trajectory-topic TOPIC of the bag, or --registered for clouds in the "
                                "map's frame already" if bag else ""))
    for name in ("topic", "trajectory_topic", "world_frame", "registered", "every"):
        if getattr(args, name) is not None and not bag:
            raise MapFormatError(f"--{name.replace('_', '-')} is for a ROS bag; {args.scans[0]} is not one")
    traj = None if args.trajectory is None else read_trajectory(
        args.trajectory, times_path=args.trajectory_times, period_s=args.period)
    extrinsic = None if args.extrinsic is None else parse_extrinsic(args.extrinsic)
    # KITTI poses a period apart, without times: pose i is i periods after the first point
    from_first = args.period is not None and args.trajectory_times is None
    progress = TerminalProgress()
    try:
        if bag:
            pmap = read_bag(args.scans[0], traj, topic=args.topic, trajectory_topic=args.trajectory_topic,
                            world_frame=args.world_frame, registered=bool(args.registered), extrinsic=extrinsic, every=args.every or 1, deskew=args.deskew, time_field=args.time_field,
                            time_unit=args.time_unit, clock_from_first_point=from_first, progress=progress)
        else:
            assert traj is not None
            pmap = read_scans(args.scans, traj, deskew=args.deskew, pose_stamp=args.pose_stamp,
                              time_field=args.time_field, time_unit=args.time_unit,
                              clock_from_first_point=from_first, extrinsic=extrinsic, progress=progress)
        progress("writing", 0.0)
        write_map(args.out, pmap)
    finally:
        progress.clear()
    meta = pmap.metadata
    how = ("in the map's frame already, as they are" if meta.get("registered") else
           {"order": "one pose per scan, in order", "time": "poses at the scans' own times"}[meta["pose_match"]])
    times = {"own": "their own per-point times", "offsets": "pose time + per-point offsets",
             "pose": "their pose's time", "mixed": "per-point offsets where a scan has them, else its pose's time"}
    t = pmap.times_s
    span = 0.0 if t is None else float(t.max() - t.min())
    scans = f"{meta['scans']} scan{'s' if meta['scans'] != 1 else ''}"
    if "scan" in pmap.fields:
        import numpy as np

        ids = int(np.unique(pmap.fields["scan"]).size)
        if ids != meta["scans"]:  # one file spanning several poses: its scans are the poses' intervals
            scans = (f"{meta['scans']} file{'s' if meta['scans'] != 1 else ''}, {ids} scans by the poses' "
                     "intervals")
    print(f"wrote {args.out}: {pmap.n_points:,} points from {scans} ({how}; times: "
          f"{times[meta['scan_times']]}, {span:.3f} s){'; deskewed' if meta['deskewed'] else ''}")
    if meta.get("bag_scans_outside"):
        print(f"note: {meta['bag_scans_outside']} clouds recorded outside the poses' times were left out",
              file=sys.stderr)
    if traj is not None and traj.duplicates_dropped:
        print(f"note: {traj.duplicates_dropped} pose line{'s' if traj.duplicates_dropped != 1 else ''} of "
              f"{args.trajectory} written twice (same time, same pose) taken once", file=sys.stderr)
    for note in [*meta.get("bag_notes", []), *meta.get("assemble_notes", [])]:
        print(f"note: {note}", file=sys.stderr)
    from mapquality.io import reading_notices

    for note in reading_notices(pmap):
        print(f"note: {note}", file=sys.stderr)
    return 0


def cmd_segment(args: argparse.Namespace) -> int:
    from mapquality.io import conversion_notice, reading_notices, write_map
    from mapquality.segmentation import (  # not pipeline's: no scipy on this path
        floor_notice,
        segment_map,
        sparse_notice,
    )

    _check_outputs([args.map], [("-o", args.out)], may_replace_input=("-o",))
    pmap = _read(args.map, args)
    for note in [*reading_notices(pmap), conversion_notice(pmap)]:
        if note:
            print(f"note: {note}", file=sys.stderr)
    seg_cfg = _config(args).segmentation
    out, res = segment_map(pmap, seg_cfg)
    write_map(args.out, out)
    print(
        f"wrote {args.out}: {res.n_patches} patches covering {res.points_in_patches} of {pmap.n_points} "
        f"points (noise sigma {res.sigma_m:.4f} m, {res.sigma_source})"
    )
    for note in (floor_notice(res.sigma_m, res.sigma_source, res.info),
                 sparse_notice(res.sigma_m, res.sigma_source, res.info, seg_cfg.voxel_size_m)):
        if note:
            print(f"note: {note}", file=sys.stderr)
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from mapquality.labelstore import labels_of
    from mapquality.pipeline import MapQualityModel

    _check_outputs(list(args.maps), [("-o", args.out)])
    maps, labels = [], []
    for path in args.maps:
        pmap = _read(path, args)
        maps.append(pmap)
        labels.append(labels_of(path, pmap))  # the sidecar's hand labels over the file's, point by point
    progress = TerminalProgress()
    try:
        model = MapQualityModel(_config(args)).fit(maps, labels, progress=progress,
                                                   provenance={"command": "mapquality train"})
    finally:
        progress.clear()
    model.save(args.out)
    prov = model.provenance
    print(
        f"wrote {args.out}: trained on {len(maps)} map(s), {prov['n_patches']} patches "
        f"(labelled: {prov['labelled_patches']}) in {prov['train_seconds']:.1f} s"
    )
    for notice in getattr(model, "notices_", []):
        print(f"note: {notice}", file=sys.stderr)
    return 0


def cmd_classify(args: argparse.Namespace) -> int:
    from mapquality.io import write_map
    from mapquality.pipeline import classify_map, rank_suspicious, report

    _check_outputs([args.map, *(p for p in (args.model, args.trajectory) if p is not None)],
                   [("-o", args.out), ("--report", args.report), ("--html", args.html)], may_replace_input=("-o",))
    model = _with_overrides(_load_model(args.model), args)
    pmap = _read(args.map, args)
    tile, auto_tile = _tile_for(pmap, args)
    progress = TerminalProgress()
    try:
        if tile is None:
            out, pred, pm = classify_map(pmap, model, progress=progress)
            rep = report(pm, pred, model)
            flagged = [rep["patches"][p] for p in rank_suspicious(pred, pm.patches)]
        else:
            from mapquality.tiles import classify_tiled

            out, rep = classify_tiled(pmap, model, tile, margin_m=args.tile_margin, progress=progress)
            if auto_tile:
                rep["notices"].insert(0, auto_tile)
            # as rank_suspicious orders them: most suspicious points (points x p(suspicious)) first
            flagged = sorted((r for r in rep["patches"] if r["pred"] != 1),
                             key=lambda r: (-r["n_points"] * r["p_suspicious"], r["patch"]))
        progress("writing", 0.0)
        write_map(args.out, out)
    finally:
        progress.clear()
    if args.report is not None:
        from mapquality.pipeline import write_text_atomic

        write_text_atomic(args.report, json.dumps(rep, indent=1))
    from mapquality.summary import classification_lines

    tiles = f" in {rep['tiles']['count']} tiles of {tile:g} m" if tile is not None else ""
    lines = classification_lines(rep, flagged, tiles=tiles)
    print(f"wrote {args.out}: " + "\n".join(lines))
    if args.html is not None:
        _write_html(args.html, out, rep, lines)
    for notice in rep["notices"]:
        print(f"note: {notice}", file=sys.stderr)
    return 0


def _tile_for(pmap: Any, args: argparse.Namespace) -> tuple[float | None, str]:
    """``--tile``, or the tile size picked when the map would not fit in the free memory at once
    (with the notice that says so); None = the whole map at once."""
    if args.tile is not None:
        return args.tile, ""
    from mapquality.memory import SERIAL_BYTES_PER_POINT, available_memory_bytes
    from mapquality.tiles import tile_to_fit

    tile = tile_to_fit(pmap.points_xyz[:, :2], SERIAL_BYTES_PER_POINT, available_memory_bytes(),
                       margin_m=args.tile_margin)
    if tile is None:
        return None, ""
    return tile, (f"the map is too large to classify at once in the free memory: it was classified in "
                  f"tiles of {tile:g} m with a {args.tile_margin:g} m margin (--tile sets their size)")


def _write_html(path: Path, out: Any, rep: dict[str, Any], lines: list[str]) -> None:
    """The classified map as one standalone HTML page (points coloured by label, as the
    inspector's export) with ``classify``'s summary and notes beside it."""
    from mapquality.export import export_html
    from mapquality.labels import colors_for
    from mapquality.pipeline import write_text_atomic

    colors = colors_for(out.fields["pred"])
    summary = [*lines, *(f"note: {n}" for n in rep["notices"])]  # the page's panel
    write_text_atomic(path, export_html(out.points_xyz, colors, title=f"{Path(out.source).name} — mapquality",
                                        summary=summary))


def cmd_evaluate(args: argparse.Namespace) -> int:
    from mapquality.pipeline import evaluate_map

    model = _with_overrides(_load_model(args.model), args)
    pmap = _read(args.map, args)
    tile, auto_tile = _tile_for(pmap, args)
    progress = TerminalProgress()
    try:
        res = evaluate_map(pmap, model, tile_m=tile, margin_m=args.tile_margin, progress=progress)
    finally:
        progress.clear()
    if auto_tile:
        res["notices"].insert(0, auto_tile)
    if args.json:
        print(json.dumps(_json_safe(res), allow_nan=False))
        return 0
    tiles = f" in {res['tiles']['count']} tiles of {tile:g} m" if tile is not None else ""
    sigma = res.get("sigma_m")
    noise = f"; noise sigma {100 * sigma:.2g} cm, {res.get('sigma_source')}" if sigma else ""
    print(f"patches: {res['n_patches']} ({res['n_patches_with_truth']} with truth){tiles}{noise}")
    print(f"accuracy {res['accuracy']:.4f}  balanced accuracy {res['balanced_accuracy']:.4f}  "
          f"point accuracy {res['point_accuracy']:.4f}")
    print("confusion (rows truth plausible/local/loop, columns prediction):")
    for row in res["confusion"]:
        print("  " + " ".join(f"{v:7d}" for v in row))
    for name, pc in res["per_class"].items():
        pr = "-" if pc["precision"] is None else f"{pc['precision']:.3f}"
        rc = "-" if pc["recall"] is None else f"{pc['recall']:.3f}"
        print(f"  {name:13s} precision {pr}  recall {rc}  support {pc['support']}")
    for notice in res["notices"]:
        print(f"note: {notice}", file=sys.stderr)
    return 0


def _json_safe(value: Any) -> Any:
    """``value`` with every non-finite float as None (JSON has no NaN: strict parsers refuse it)."""
    import math

    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def cmd_serve(args: argparse.Namespace) -> int:
    # The library never imports the UI: the inspector registers itself under the entry-point
    # group "mapquality.apps" (pyproject.toml), and is looked up by name here.
    from importlib.metadata import entry_points

    from mapquality.errors import MapFormatError, MapQualityError

    found = [ep for ep in entry_points(group="mapquality.apps") if ep.name == "inspector"]
    if not found:
        raise MapQualityError(
            "the inspector is not installed: expected an entry point 'inspector' in group "
            "'mapquality.apps' (install the mapquality package with its app/ folder)"
        )
    if args.port is not None:  # a port asked for must be the one served on
        import socket

        with socket.socket() as sock:
            try:
                sock.bind((args.host, args.port))
            except OSError as exc:
                raise MapFormatError(f"cannot serve on {args.host}:{args.port} ({exc.strerror or exc}): expected a "
                                     "free port (leave out --port to take the next free one)") from None
    pmap = None
    if args.map is not None:  # a map that cannot be read (or is missing) is refused here, not after serving
        from mapquality.io import read_map

        pmap = read_map(args.map, units=args.units)
    run_server = found[0].load()
    run_server(args.map, args.model, host=args.host, port=8080 if args.port is None else args.port,
               sigma_m=args.sigma, units=args.units, pmap=pmap)
    return 0


# ----------------------------------------------------------------------------- parser
def _add_tile_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tile", type=_tile_size, default=None, metavar="M",
                   help="classify the map in squares of M metres, each with a margin of context (a map too "
                        "large for memory; default: the whole map at once, or tiles when it would not fit)")
    p.add_argument("--tile-margin", type=_positive("metres", "--tile-margin 20"), default=20.0, metavar="M",
                   help="the context around each tile, metres (default 20)")


def _version() -> str:
    """The installed package's version (without importing the package: ``--help`` stays instant)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mapquality")
    except PackageNotFoundError:
        return "(not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mapquality",
        description="Where is a 3D point-cloud map wrong, and why (plausible / local mapping error / missed loop closure).",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    parser.add_argument("--version", action="version", version=f"mapquality {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("info", help="points, fields, extent, time range, labels")
    p.add_argument("map", type=Path)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    _add_map_options(p)
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("synth", help="write a synthetic urban map with known errors and truth labels")
    p.add_argument("out", type=Path)
    p.add_argument("--seed", type=_whole(0, "--seed 7"), default=0)
    p.add_argument("--preset", choices=("small", "paper", "large", "aerial"), default="small")  # synth.PRESETS
    p.add_argument("--points", type=_whole(1000, "--points 200000"), default=None, help="approximate number of points")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("assemble", help="one map with time from scans in the sensor frame and their poses")
    p.add_argument("scans", type=Path, nargs="+",
                   help="scan files in order, one folder of them (natural order), or a ROS bag (.bag, .db3, .mcap, "
                        "a ROS 2 bag folder)")
    p.add_argument("--trajectory", type=Path, default=None,
                   help="the sensor's poses: TUM (t x y z qx qy qz qw) or KITTI (3x4) with --trajectory-times or --period")
    p.add_argument("--topic", default=None, help="ROS bag: the PointCloud2 topic (default: the only one)")
    p.add_argument("--trajectory-topic", default=None,
                   help="ROS bag: take the poses from this Odometry / PoseStamped topic instead of --trajectory, "
                        "or from the transform tree (/tf, with /tf_static): the clouds' frame looked up in it")
    p.add_argument("--registered", action="store_true", default=None,
                   help="ROS bag: the clouds are in the map's frame already (a SLAM system's registered scans, "
                        "as FAST-LIO's /cloud_registered): put them together as they are, with no poses")
    p.add_argument("--world-frame", default=None,
                   help="ROS bag, poses from /tf: the fixed frame to place the clouds in (default: the root of "
                        "the clouds' frame's tree, as map)")
    p.add_argument("--extrinsic", default=None, metavar="'X Y Z QX QY QZ QW'",
                   help="the sensor's pose in the frame the poses are of (an odometry's body): scans are moved by it first")
    p.add_argument("--every", type=int, default=None, help="ROS bag: keep every N-th cloud (default: all)")
    p.add_argument("--trajectory-times", type=Path, default=None, help="times file for a KITTI trajectory")
    p.add_argument("--period", type=_seconds, default=None,
                   help="KITTI without a times file: seconds between poses (the first pose at the scans' first point)")
    p.add_argument("--deskew", action="store_true",
                   help="place every point with the pose at its own time (scans as the driver recorded them)")
    p.add_argument("--pose-stamp", choices=("start", "middle", "end"), default="start",
                   help="for per-point times that are offsets within a scan: the instant of the scan its pose is of")
    p.add_argument("-o", "--out", type=_map_out, required=True)
    p.add_argument("--time-field", default=None, help="name of the scans' per-point time field (default: auto)")
    p.add_argument("--time-unit", default="auto", choices=TIME_UNITS,
                   help="unit of the scans' per-point times (default: detected; the trajectory's are detected)")
    p.set_defaults(func=cmd_assemble)

    p = sub.add_parser("segment", help="add a `patch` field (plane patches by region growing)")
    p.add_argument("map", type=Path)
    p.add_argument("-o", "--out", type=_map_out, required=True)
    _add_sigma_option(p)
    _add_map_options(p)
    p.set_defaults(func=cmd_segment)

    p = sub.add_parser("train", help="learn a model from labelled maps (`label` field or label sidecar)")
    p.add_argument("maps", type=Path, nargs="+")
    p.add_argument("-o", "--out", type=Path, required=True)
    p.add_argument("--flavour", choices=("ours", "paper"), default="ours")
    _add_sigma_option(p)
    _add_map_options(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("classify", help="add patch, pred and confidence fields")
    p.add_argument("map", type=Path)
    p.add_argument("-o", "--out", type=_map_out, required=True)
    p.add_argument("--report", type=Path, default=None, help="also write a JSON report")
    p.add_argument("--html", type=Path, default=None,
                   help="also write the classified map as one standalone HTML page with the summary (to share)")
    _add_tile_options(p)
    _add_model_options(p)
    _add_map_options(p)
    p.set_defaults(func=cmd_classify)

    p = sub.add_parser("evaluate", help="score a model on a map with ground-truth `label`")
    p.add_argument("map", type=Path)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    _add_tile_options(p)
    _add_model_options(p)
    _add_map_options(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("serve", help="the web inspector (viser)")
    p.add_argument("map", type=Path, nargs="?", default=None, help="map to open (default: a bundled sample)")
    p.add_argument("--model", type=Path, default=None,
                   help="model JSON, or a bundled model: default or aerial (default: default)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=_port, default=None,
                   help="the port to serve on (default 8080, or the next free one when it is taken)")
    _add_sigma_option(p)
    _add_units_option(p)
    p.set_defaults(func=cmd_serve)
    return parser


def _one_line(exc: BaseException) -> str:
    """An error as one line: a library's message quoted inside ours (a YAML parser's, a LAS
    reader's) may span several."""
    return " ".join(str(exc).split())


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    logging.captureWarnings(True)
    if args.command != "serve" and "numpy" not in sys.modules:
        # A command is a short-lived process that touches most of its memory once: numpy's
        # transparent-huge-page advice makes each first touch of a fresh array fault in (and
        # zero) 2 MB at a time, about a tenth of `segment` on the paper map here (0.25 s of
        # 2.5 s, medians of six alternating runs of each setting, timed by hand). The
        # long-lived inspector keeps numpy's default. A value the user set wins.
        os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")
    from mapquality.errors import MapQualityError
    from mapquality.io.assemble import DroppedPointsWarning

    # said once as a note by every command (`info`'s "dropped:", the others' notices)
    warnings.filterwarnings("ignore", category=DroppedPointsWarning)

    quiet, quiet_err = _QuietPipe(sys.stdout), _QuietPipe(sys.stderr)
    sys.stdout, sys.stderr = quiet, quiet_err  # type: ignore[assignment]
    try:
        return int(args.func(args))
    except MapQualityError as exc:
        print(f"mapquality: {_one_line(exc)}", file=sys.stderr)
        return 1
    except (OSError, ValueError) as exc:  # unwritable output, a bad option value ...
        print(f"mapquality: {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("mapquality: interrupted", file=sys.stderr)
        return 130
    finally:
        if sys.stdout is quiet:
            sys.stdout = quiet.stream
        if sys.stderr is quiet_err:
            sys.stderr = quiet_err.stream


class _QuietPipe:
    """Standard output that a closed reader (``mapquality classify ... | head -1``) does not
    stop: once the pipe is gone the rest of the printing is dropped and the command goes on to
    write its files (Python would raise BrokenPipeError at the next print)."""

    def __init__(self, stream: Any) -> None:
        self.stream = stream
        self.broken = False

    def write(self, text: str) -> int:
        if not self.broken:
            try:
                return int(self.stream.write(text))
            except BrokenPipeError:
                self._drop()
        return len(text)

    def flush(self) -> None:
        if not self.broken:
            try:
                self.stream.flush()
            except BrokenPipeError:
                self._drop()

    def _drop(self) -> None:
        self.broken = True
        # the interpreter flushes stdout once more at exit: point the descriptor at /dev/null
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self.stream.fileno())
            os.close(devnull)
        except (OSError, ValueError, AttributeError):  # no real descriptor (a test's capture)
            pass

    def __getattr__(self, name: str) -> Any:
        return getattr(self.stream, name)


if __name__ == "__main__":
    sys.exit(main())
