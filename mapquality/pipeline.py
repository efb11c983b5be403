"""The paper's method, step by step (section 4, steps 1-9), as a two-stage estimator.

``prepare`` does the map-only work once (segmentation, patch graph, stage-1 features); a
:class:`MapQualityModel` then learns (``fit``) or infers (``predict``) on prepared maps:

1. spatial node features of every plane patch (eq. 5, plus ours);
2. neighbourhood: the k closest patches within radius s;
3. spatial edge features (eq. 6, plus ours);
4. stage 1: exact MAP by graph cuts -> Y1, plausible (+1) or suspicious (-1);
5. temporal node features of the suspicious patches (eq. 7);
6. their own neighbourhood graph;
7. temporal edge features (eq. 8);
8. stage 2: exact MAP by graph cuts -> Y2, missed loop closure (+1) or local mapping error (-1);
9. Y1 and Y2 combined into labels 1 (plausible), 2 (local error), 3 (loop closure).
"""

from __future__ import annotations

import copy
import dataclasses
import getpass
import json
import logging
import math
import os
import platform
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy.spatial import cKDTree

from mapquality.config import PipelineConfig
from mapquality.crf import UNUSED, BinaryCRF
from mapquality.errors import (
    MissingTimeError,
    ModelFormatError,
    NotFittedError,
    TrainingDataError,
)
from mapquality.evaluation import majority_labels, scores
from mapquality.features import (
    FeatureTransform,
    compute_stage1_features,
    compute_stage2_features,
    estimate_t_min,
)
from mapquality.graph import GraphCache, PatchGraph, build_graph
from mapquality.io.atomic import atomic_write
from mapquality.io.maps import conversion_notice, reading_notices, unit_undeclared
from mapquality.layers import (
    LayerStats,
    VoxelIndex,
    count_slot_s,
    recording_span_s,
    same_instant_sigma,
    second_layer_stats,
)
from mapquality.memory import (
    OVERLAPPED_BYTES_PER_POINT,
    SERIAL_BYTES_PER_POINT,
    available_memory_bytes,
    format_bytes,
)
from mapquality.patches import PatchSet, compute_hulls
from mapquality.per_scan import scan_field, summarize_scans
from mapquality.pointmap import PointMap
from mapquality.segmentation import SegmentResult, floor_notice, segment, sparse_notice
from mapquality.segmentation import segment_map as _segment_map
from mapquality.timeline import MERGE_GAP_SLOTS, error_windows
from mapquality.voxels import coordinate_hash

logger = logging.getLogger(__name__)

MODEL_FORMAT = "mapquality-model"
MODEL_FORMAT_VERSION = 1

#: Edge-strength scales tried when calibrating a stage for MAP inference (see ``_fit_stage``).
EDGE_SCALES = (0.05, 0.1, 0.2, 0.35, 0.5)

#: A recording shorter than this share of the shortest one a model was trained on is judged by
#: stage 1 on its geometry alone (the spatial-only stage). Its time features -- how long a patch
#: was seen, the time gap to the copy over it -- then lie below anything the model learnt from,
#: and the model's output there is an extrapolation that differs from one training draw to the
#: next: on the three real Ouster frames (0.3 s) with the middle one 10 cm off, four models
#: trained by the default recipe on different synthetic seeds found 7-50% of the doubled points
#: with time and 69-71% without it (``bench/realdata.py --timed-stage1 --model M``). Every
#: training map is a few minutes long, so real SLAM maps of a drive are far from the limit. (An
#: airborne survey file of one flight line a few seconds long, a tile or a trim, is short too:
#: the real ones here get no flag either way.)
SHORT_RECORDING_SHARE = 0.1

Progress = Callable[[str, float], None]


def _noop(stage: str, fraction: float) -> None:
    return None


def default_model_path() -> Path:
    """The model shipped with the package (trained on synthetic maps; see README)."""
    return Path(__file__).resolve().parent / "models" / "default_model.json"


#: What :meth:`MapQualityModel.fit` says when its labels cannot train stage 2.
STAGE2_NOT_TRAINED = ("stage 2 was not trained: it needs maps with per-point time and labelled patches of "
                      "both causes (2 = local error, 3 = loop closure)")

#: The models shipped with the package, by the name ``--model`` takes for them.
BUNDLED_MODELS: dict[str, str] = {
    "default": "default_model.json",  # street-level SLAM maps (a spinning scanner on a vehicle)
    "aerial": "aerial_model.json",  # airborne surveys (flight lines of a nadir scanner)
}


def model_path(name_or_path: str | os.PathLike[str] | None) -> Path:
    """The model file for ``--model``: a path, or the name of a bundled model (``default``,
    ``aerial``) when no file of that name exists here; None = the default model."""
    if name_or_path is None:
        return default_model_path()
    p = Path(name_or_path)
    if not p.exists() and str(name_or_path) in BUNDLED_MODELS:
        return default_model_path().parent / BUNDLED_MODELS[str(name_or_path)]
    return p


# ----------------------------------------------------------------------------- preparation
@dataclass
class PreparedMap:
    """A map with everything that does not depend on a model: patches, graph, stage-1 features.

    Attributes:
        pmap: the map.
        patches: its plane patches.
        graph: the stage-1 patch graph (edges over patch ids).
        node_features: (P, F) raw stage-1 node features (before the model's transform).
        edge_features: (E, G) stage-1 edge features in [0, 1] (1 = compatible).
        node_feature_names, edge_feature_names: names for display.
        t_min_s: eq. 8's t_min (trajectory, else estimated from point times), None without time.
        t_min_source: ``"trajectory"``, ``"estimated"`` or ``""``.
        config: the settings it was prepared with.
        timings_s: seconds per step.
        layers: second-layer evidence per patch (flavour "ours"; see :mod:`mapquality.layers`).
        notices: plain sentences for the user about the map as prepared (a prediction and a
            model's fit repeat them): a time field that is no clock, a coordinate unit other
            than the metre, no plane patch at all, a noise estimate below the floor.
        graph_cache: the patch-pair distances behind ``graph``, reused by every stage-2 graph
            (None: computed afresh each time; the same graphs).
    """

    pmap: PointMap
    patches: PatchSet
    graph: PatchGraph
    node_features: np.ndarray
    edge_features: np.ndarray
    node_feature_names: list[str]
    edge_feature_names: list[str]
    t_min_s: float | None
    t_min_source: str
    config: PipelineConfig
    timings_s: dict[str, float] = field(default_factory=dict)
    layers: LayerStats | None = None
    notices: list[str] = field(default_factory=list)
    graph_cache: GraphCache | None = field(default=None, repr=False, compare=False)
    _untimed: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False, compare=False)
    _untimed_lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("_untimed_lock", None)  # a lock cannot be pickled; a copy gets its own
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._untimed_lock = threading.Lock()

    @property
    def n_patches(self) -> int:
        return self.patches.n_patches

    def untimed_features(self) -> tuple[np.ndarray, np.ndarray]:
        """(node, edge) stage-1 features as :func:`prepare` gives them for this map *without* its
        point times (computed once, then cached). A model's spatial-only stage 1, the one maps
        without time get, is trained on these, so that it sees what such a map will show it."""
        if self.pmap.times_s is None:
            return self.node_features, self.edge_features
        # one computation however many threads ask at once (the inspector warms this up in the
        # background after loading, and a retrain may ask for it meanwhile)
        with self._untimed_lock:
            if self._untimed is None:
                cell = None if self.layers is None else self.layers.cell_m
                node, edge, *_ = _stage1_features(
                    self.patches, self.pmap.points_xyz, None, self.graph, self.config, cell_m=cell
                )
                self._untimed = (node, edge)
        return self._untimed

    def point_labels_to_patch(self, point_labels: np.ndarray) -> np.ndarray:
        """(P,) uint8 majority label of each patch's labelled points (0 = none labelled)."""
        return majority_labels(self.patches.assignment, point_labels, self.patches.n_patches)

    def stage2_inputs(
        self, subset: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[list[str], list[str]]]:
        """Stage-2 graph and features over the patches ``subset`` (ids, ascending).

        Returns:
            node (S, F2) raw temporal node features, edges (E2, 2) int64 positions into ``subset``,
            edge features (E2, G2) in [0, 1] (1 = looks like a missed loop closure), and the
            (node, edge) feature names.
        """
        if self.t_min_s is None:
            raise MissingTimeError("stage 2 needs per-point time; the map has none")
        sub = np.asarray(subset, dtype=np.int64)
        g2 = build_graph(self.patches, self.pmap.points_xyz, self.config.graph, subset=sub,
                         cache=self.graph_cache)
        node2, edge2, names2 = compute_stage2_features(
            self.patches, g2, t_min_s=self.t_min_s, flavour=self.config.flavour, subset=sub
        )
        node2 = np.asarray(node2, dtype=np.float64).reshape(sub.size, -1)
        if self.layers is not None:
            # the time gap between a patch and the copy in front of / behind it (NaN = no copy)
            L = self.layers
            gap, gap_med = L.doubled_gap_s[sub], L.doubled_gap_median_s[sub]
            slots = [np.zeros(sub.size) if v is None else v[sub]
                     for v in (L.slot_own, L.slot_copy, L.burst_own, L.burst_copy)]
            node2 = np.column_stack([
                node2, np.log1p(np.nan_to_num(gap, nan=0.0)), np.isfinite(gap).astype(float),
                np.log1p(np.nan_to_num(gap_med, nan=0.0)), L.doubled_share[sub], *slots,
            ])
            names2 = ([*names2[0], *STAGE2_LAYER_NAMES], list(names2[1]))
        return node2, np.asarray(g2.edges, dtype=np.int64).reshape(-1, 2), edge2, names2


def prepare(
    pmap: PointMap, config: PipelineConfig | None = None, *, progress: Progress | None = None
) -> PreparedMap:
    """Segment ``pmap`` into patches, build the patch graph and the stage-1 features (steps 1-3).

    The steps overlap on two worker threads where they do not depend on each other: the
    second-layer evidence's voxel index and cell size (points only) while the map is segmented;
    then the evidence itself (needs the patches, not their hulls or the graph) and the convex
    hulls while this thread builds the patch graph; then the eq. 5-6 features (need hulls and
    graph). numpy's array loops and sorts, Qhull and the KD-tree release the GIL for most of
    their work (``bench/pipeline.py`` measures the whole command). Results do not depend on the
    overlap: each step reads only what the steps before it wrote, and writes nothing another
    running step reads.
    """
    cfg = config or PipelineConfig()
    prog = progress or _noop
    timings: dict[str, float] = {}
    pmap, notices = _without_constant_time(pmap)
    pmap, restart = _without_restarting_time(pmap)
    notices += restart
    notices += reading_notices(pmap) + _unit_notices(pmap, cfg)
    dup = duplicate_notice(pmap)
    if dup:
        notices.append(dup)
    pts, times = pmap.points_xyz, pmap.times_s
    serial = serial_notice(pmap.n_points, available_memory_bytes())
    if serial:
        notices.append(serial)
        logger.info("%s", serial)

    with _workers(2, serial=serial is not None) as pool:
        ours = cfg.flavour == "ours"
        # what the second-layer evidence needs of the points alone, while the map is segmented
        pre = pool.submit(_timed, _layer_prework, pts) if ours else None
        prog("segment", 0.0)
        t0 = time.perf_counter()
        patches = segment(pts, times, cfg.segmentation, hulls=False)
        timings["segment"] = time.perf_counter() - t0
        if patches.n_patches == 0:
            notices.append(_no_patch_notice(pts, cfg))
        for note in (few_in_patches_notice(patches),
                     floor_notice(patches.sigma_m, patches.sigma_source, patches.info),
                     sparse_notice(patches.sigma_m, patches.sigma_source, patches.info,
                                   cfg.segmentation.voxel_size_m)):
            if note:
                notices.append(note)
        logger.info(
            "segmented %d points into %d patches (sigma %.4g m, %s)",
            pmap.n_points, patches.n_patches, patches.sigma_m or float("nan"), patches.sigma_source,
        )
        # the features' noise sigma is needed by the evidence first and by the features after the
        # graph: the evidence's worker computes it, off this thread's path
        sigma_box: Future[float | None] = Future()

        def layers_job(pre: Future[tuple[tuple[float, VoxelIndex], float]]) -> tuple[LayerStats, float]:
            try:
                sigma = _feature_sigma(patches, pts, times, cfg)
            except BaseException as exc:
                sigma_box.set_exception(exc)  # the features' wait fails too instead of hanging
                raise
            sigma_box.set_result(sigma)
            (cell_m, index), pre_s = pre.result()
            layers, seconds = _timed(_layer_stats, patches, pts, times, sigma, cell_m, cfg, index)
            return layers, seconds + pre_s  # the evidence's time includes its prework

        pending = None
        if pre is not None:
            pending = pool.submit(layers_job, pre)
        else:
            sigma_box.set_result(_feature_sigma(patches, pts, times, cfg))
        hulls = pool.submit(_timed, compute_hulls, patches, pts)
        prog("graph", 0.0)
        t0 = time.perf_counter()
        graph_cache = GraphCache(patches, pts, cfg.graph)
        graph = build_graph(patches, pts, cache=graph_cache)
        timings["graph"] = time.perf_counter() - t0
        prog("features", 0.0)
        timings["hulls"] = hulls.result()[1]
        t0 = time.perf_counter()
        sigma = sigma_box.result()
        spatial = compute_stage1_features(patches, pts, graph, sigma_m=sigma, flavour=cfg.flavour)
        timings["features"] = time.perf_counter() - t0
        layers: LayerStats | None = None
        if pending is not None:
            layers, timings["layers"] = pending.result()
    node, edge, node_names, edge_names = _assemble_stage1(spatial, patches, times, graph, layers)
    t_min: float | None = None
    t_src = ""
    if times is not None:
        if pmap.trajectory is not None and pmap.trajectory.t_min_s is not None:
            t_min, t_src = pmap.trajectory.t_min_s, "trajectory"
        else:
            t_min, t_src = float(estimate_t_min(times)), "estimated"
    prog("features", 1.0)
    return PreparedMap(
        pmap=pmap,
        patches=patches,
        graph=graph,
        node_features=node,
        edge_features=edge,
        node_feature_names=node_names,
        edge_feature_names=edge_names,
        t_min_s=t_min,
        t_min_source=t_src,
        config=cfg,
        timings_s=timings,
        layers=layers,
        notices=notices,
        graph_cache=graph_cache,
    )


def _unit_notices(pmap: PointMap, cfg: PipelineConfig) -> list[str]:
    """What the user should know about the map's coordinate unit: every distance setting (tiles,
    neighbourhood, noise floor) is in metres. A map converted from feet says so (it is written
    back in feet); a map whose file declares feet but was read as metres (``--units m``) is
    warned about."""
    converted = conversion_notice(pmap)
    if converted is not None:
        return [converted]
    if unit_undeclared(pmap):
        return ["the LAS file declares no coordinate unit, so it was read as metres; if it is in "
                "feet, give --units ft (or us-ft): every distance setting is in metres"]
    factor = pmap.metadata.get("metres_per_unit")
    if not isinstance(factor, (int, float)) or abs(float(factor) - 1.0) <= 0.01:
        return []
    unit = pmap.metadata.get("linear_unit", "its unit")
    seg = cfg.segmentation
    tiles = "" if seg.tile_size_m is None else f"{seg.tile_size_m:g} m tiles, "
    return [f"the map's coordinate unit is the {unit} ({float(factor):.6g} m, as its file says), but "
            f"it was read as metres, so mapquality's distances ({tiles}{cfg.graph.radius_m:g} m "
            f"neighbourhood, the {seg.sigma_floor_m * 100:g} cm noise floor) are in its unit: "
            f"leave out --units m to have it converted"]


#: Exact repeats of other points are reported when at least this share of a map is one.
DUPLICATE_SHARE = 0.01


def duplicate_notice(pmap: PointMap) -> str | None:
    """The sentence telling the user that many of ``pmap``'s points repeat another exactly (the
    same coordinates, and time when it has one), or None.

    A map saved with its points twice (accumulated twice, two exports merged) is analysed as
    denser than it is: the fast_gicp pair voxel-filtered at 0.1 m with every point written twice
    gave 234 patches against 129 and 45 flagged against 25 (``bench/sparse.py``). Told, not
    removed: the output keeps every row of the file.
    """
    cols = pmap.points_xyz if pmap.times_s is None else np.column_stack([pmap.points_xyz, pmap.times_s])
    h = np.sort(coordinate_hash(cols))
    dup = int(np.count_nonzero(h[1:] == h[:-1]))
    if dup == 0 or dup < DUPLICATE_SHARE * pmap.n_points:
        return None
    same = "coordinates and time" if pmap.times_s is not None else "coordinates"
    return (f"{dup:,} of the map's {pmap.n_points:,} points ({dup / pmap.n_points:.0%}) repeat another point exactly "
            f"(the same {same}): each counts again in its patch, so the map is analysed as denser than it is "
            "(more, smaller patches, a lower noise estimate, other flags); if they are not real, remove the "
            "duplicates first")


#: Under this share of a map's points in a patch, the rest is said to be left unjudged.
FEW_IN_PATCHES = 0.5


def few_in_patches_notice(patches: PatchSet) -> str | None:
    """The sentence telling the user that most of the map is in no plane patch (so neither
    judged nor flagged), or None: vegetation and clutter, or a map too sparse or too filtered
    for planes (the fast_gicp pair voxel-filtered at 0.4 m kept 37% of its points in patches)."""
    n = int(patches.assignment.shape[0])
    inside = int(np.count_nonzero(patches.assignment >= 0))
    if n == 0 or patches.n_patches == 0 or inside >= FEW_IN_PATCHES * n:
        return None
    return (f"only {inside / n:.0%} of the map's points are in a plane patch; the other {n - inside:,} (vegetation, "
            "clutter, or surfaces too sparse for planes: a map thinned or voxel-filtered hard) are not judged, "
            "so no flag there says nothing of them")


def _no_patch_notice(points_xyz: np.ndarray, cfg: PipelineConfig) -> str:
    """What to tell a user whose map gave no plane patch at all."""
    n = points_xyz.shape[0]
    spacing = ""
    if n >= 2:
        idx = np.random.default_rng(0).choice(n, size=min(n, 5000), replace=False)
        d, _ = cKDTree(points_xyz).query(points_xyz[idx], k=2)
        spacing = f" (median point spacing {float(np.median(d[:, 1])):.3g} m)"
    return (f"no plane patch was found in {n:,} points{spacing}: the method needs planar surfaces "
            f"(ground, walls) of at least {cfg.segmentation.min_patch_points} points, in metres; a map "
            "in millimetres (scale it to metres) or in feet (give --units ft), a very sparse one, or "
            "one without planes gives none")


def _without_constant_time(pmap: PointMap) -> tuple[PointMap, list[str]]:
    """``pmap`` unchanged, or, when its time field holds one value for every point (a LAS file
    whose ``gps_time`` was never filled in, a per-file stamp), the map without time -- the value
    kept as the plain field ``time``, in seconds, as the writers store time -- and a notice. A
    constant is no clock: nothing can be told apart by it, and eq. 8's t_min has no meaning."""
    t = pmap.times_s
    if t is None or float(t.max()) > float(t.min()):
        return pmap, []
    src = pmap.time_field or "time"
    name, values = _kept_time(pmap, "constant")
    note = (f"the map's time field '{src}' holds one value for every point, so it is no clock: the map is "
            f"treated as a map without time (the value is kept as the field '{name}')")
    return _untimed(pmap, name, values, note)


def _kept_time(pmap: PointMap, suffix: str) -> tuple[str, np.ndarray]:
    """The name and values a time field that is no clock is kept under as a plain field: the
    file's own (:meth:`PointMap.raw_time`: written back as the file had it), ``_suffix`` added if
    a field of that name exists."""
    raw = pmap.raw_time()
    assert raw is not None
    name, values = raw
    return (f"{name}_{suffix}" if name in pmap.fields else name), values


def _untimed(pmap: PointMap, name: str, values: np.ndarray, note: str) -> tuple[PointMap, list[str]]:
    """``pmap`` without time, its time field kept as the plain field ``name``, and ``note`` -- a
    time field that is no clock."""
    assert pmap.times_s is not None
    logger.info("%s", note)  # the commands and the inspector show it as a note
    dropped = pmap.dropped
    if dropped is not None:  # the file's dropped rows keep their time values in the field too
        every = pmap.file_time()
        assert every is not None
        dropped = dataclasses.replace(dropped, times_s=None, time_raw=None,
                                      fields={**dropped.fields, name: every[1][dropped.index]})
    out = dataclasses.replace(pmap, times_s=None, time_field=None, time_unit=None, time_raw=None,
                              fields={**pmap.fields, name: values}, dropped=dropped)
    return out, [note]


def _without_restarting_time(pmap: PointMap) -> tuple[PointMap, list[str]]:
    """``pmap`` unchanged, or, when its time field restarts scan after scan
    (:func:`mapquality.io.times.restarting_runs`: per-scan offsets, not a clock), the map without
    time -- the values kept as a plain field -- and a notice: judged by such times, every scan's
    data would be "built at once" with every other's, and the copies looked for dismissed."""
    from mapquality.io.times import restarting_runs

    t = pmap.times_s
    runs = None if t is None else restarting_runs(t)
    if runs is None:
        return pmap, []
    assert t is not None
    src = pmap.time_field or "time"
    name, values = _kept_time(pmap, "offsets")
    note = (f"the map's time field '{src}' starts again {runs} times in the file's order, each time over "
            f"{float(t.max() - t.min()):.3g} s: offsets within each scan, not one clock, so the map is "
            f"treated as a map without time (the values are kept as the field '{name}'); a map made of "
            "scans gets its time from their poses with 'mapquality assemble'")
    return _untimed(pmap, name, values, note)


#: Environment variable: "1" runs :func:`prepare`'s steps one after the other in the calling
#: thread (lower peak memory: about a third less on a 1.3M-point map, at ~1.4x the time).
SERIAL_ENV = "MAPQUALITY_SERIAL"


class _Inline(Executor):
    """An executor that runs each task at once in the calling thread (``MAPQUALITY_SERIAL=1``)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        fut: Future[Any] = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except Exception as exc:  # delivered by result(), as a pool would; Ctrl-C goes at once
            fut.set_exception(exc)
        return fut


def _workers(n: int, *, serial: bool = False) -> Executor:
    """A pool of ``n`` worker threads, or the inline executor when ``serial`` or
    ``MAPQUALITY_SERIAL=1``."""
    if serial or os.environ.get(SERIAL_ENV, "").strip() == "1":
        return _Inline()
    return ThreadPoolExecutor(max_workers=n, thread_name_prefix="mapquality-prepare")




def serial_notice(n_points: int, available: int | None) -> str | None:
    """Why :func:`prepare` runs its steps one after the other for a map this large, or None when
    overlapping them fits in ``available`` bytes (unknown: overlap, as before)."""
    if available is None or n_points * OVERLAPPED_BYTES_PER_POINT <= available:
        return None
    text = (f"the steps ran one after the other, not overlapped on two threads: overlapped they would need about "
            f"{format_bytes(n_points * OVERLAPPED_BYTES_PER_POINT)} beside the map, and {format_bytes(available)} is free")
    need = n_points * SERIAL_BYTES_PER_POINT
    if need > available:
        text += (f"; even so they need about {format_bytes(need)} and may run out of memory "
                 "(classify it in tiles: --tile 100)")
    return text


def _timed(fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
    """``fn(*args)`` and the seconds it took."""
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def _feature_sigma(
    patches: PatchSet, points_xyz: np.ndarray, times_s: np.ndarray | None, cfg: PipelineConfig
) -> float | None:
    """The noise sigma the stage-1 features judge offsets by.

    A sigma the user gave (``cfg.segmentation.sigma_m``) is used as given. Otherwise flavour
    "ours" uses the sensor noise of data built at one instant
    (:func:`mapquality.layers.same_instant_sigma`; the segmentation's sigma also holds the map's
    pose errors), never below ``sigma_floor_m`` (the reason is in
    :class:`~mapquality.segmentation.SegmentationConfig`), and falls back to the segmentation's
    sigma without time."""
    seg = cfg.segmentation
    if seg.sigma_m is not None:
        return float(seg.sigma_m)
    noise = same_instant_sigma(patches, points_xyz, times_s) if cfg.flavour == "ours" else None
    return max(float(noise), seg.sigma_floor_m) if noise is not None else patches.sigma_m


def _layer_prework(points_xyz: np.ndarray) -> tuple[float, VoxelIndex]:
    """The second-layer occupancy cell (:func:`layer_cell_m`) and voxel index of the points."""
    return layer_cell_m(points_xyz), VoxelIndex(np.asarray(points_xyz, dtype=np.float64))


def _layer_stats(
    patches: PatchSet, points_xyz: np.ndarray, times_s: np.ndarray | None, sigma: float | None,
    cell_m: float | None, cfg: PipelineConfig, index: VoxelIndex | None = None,
) -> LayerStats:
    """The second-layer evidence on occupancy cells of ``cell_m`` (None = :func:`layer_cell_m`),
    with the settings ``cfg.layers``, using the points' voxel ``index`` when one was built already."""
    return second_layer_stats(
        patches, points_xyz, times_s, sigma_m=float(sigma or 0.02),
        cell_m=layer_cell_m(points_xyz) if cell_m is None else cell_m, index=index,
        same_pose_s=cfg.layers.same_pose_s,
        sparse_layers=cfg.layers.sparse_layers,
    )


def _assemble_stage1(
    spatial: tuple[np.ndarray, np.ndarray, tuple[Sequence[str], Sequence[str]]],
    patches: PatchSet,
    times_s: np.ndarray | None,
    graph: PatchGraph,
    layers: LayerStats | None,
) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """Node (P, F) and edge (E, G) stage-1 features and their names, from the eq. 5-6 (and ours)
    features and, for flavour "ours", the second-layer and time columns."""
    node, edge, names = spatial
    node_names, edge_names = list(names[0]), list(names[1])
    node = np.asarray(node, dtype=np.float64)
    if layers is not None:
        node = np.column_stack([node, *_layer_node_columns(layers, graph)])
        node_names = [*node_names, *LAYER_NODE_NAMES]
        node = np.column_stack([node, *_time_node_columns(patches if times_s is not None else None, layers)])
        node_names = [*node_names, *TIME_NODE_NAMES]
    edge_arr = np.asarray(edge, dtype=np.float64).reshape(len(graph.edges), len(edge_names))
    return node, edge_arr, node_names, edge_names


def _stage1_features(
    patches: PatchSet,
    points_xyz: np.ndarray,
    times_s: np.ndarray | None,
    graph: PatchGraph,
    cfg: PipelineConfig,
    *,
    cell_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray, list[str], list[str], LayerStats | None]:
    """Stage-1 node and edge features of a segmented map with hulls and graph (flavour
    ``cfg.flavour``), as :func:`prepare` computes them (the second-layer evidence on a worker
    thread meanwhile); ``cell_m`` is the second-layer occupancy cell (None = :func:`layer_cell_m`
    of the points).

    Returns node (P, F), edge (E, G), their names and the second-layer evidence (None for flavour
    "paper").
    """
    sigma = _feature_sigma(patches, points_xyz, times_s, cfg)
    layers: LayerStats | None = None
    with _workers(1) as pool:
        pending = (
            pool.submit(_layer_stats, patches, points_xyz, times_s, sigma, cell_m, cfg)
            if cfg.flavour == "ours" else None
        )
        spatial = compute_stage1_features(patches, points_xyz, graph, sigma_m=sigma, flavour=cfg.flavour)
        if pending is not None:
            layers = pending.result()
    return (*_assemble_stage1(spatial, patches, times_s, graph, layers), layers)


def layer_cell_m(points_xyz: np.ndarray, *, sample: int = 20_000, seed: int = 0) -> float:
    """Occupancy cell for the second-layer evidence: 2.5 x the median point spacing, >= 0.25 m.

    A copy must show as >= 3 points in one cell, so the cell follows the map's density (a sparse
    map needs larger cells); the spacing is the median nearest-neighbour distance of a fixed
    random subsample (deterministic)."""
    pts = np.asarray(points_xyz, dtype=np.float64)
    if pts.shape[0] < 2:
        return 0.25
    rng = np.random.default_rng(seed)
    idx = rng.choice(pts.shape[0], size=min(sample, pts.shape[0]), replace=False)
    # an unbalanced tree builds several times faster and answers the same exact queries
    d, _ = cKDTree(pts, balanced_tree=False, compact_nodes=False).query(pts[idx], k=2)
    return float(max(0.25, 2.5 * np.median(d[:, 1])))


LAYER_NODE_NAMES = ("doubled_share", "doubled_share_near", "loose_share", "nbr_max_doubled_share")

#: Stage-2 columns from the second-layer evidence: the time gap to the copy (low quantile and
#: median, log seconds), whether there is a copy, how much of the patch is doubled, and the
#: time-slot evidence (:func:`mapquality.layers.slot_evidence`: bad seconds of the recording,
#: and whether they are a burst, as a failed scan match is, or a long stretch, as a revisit is).
STAGE2_LAYER_NAMES = ("log_doubled_gap_s", "has_copy", "log_doubled_gap_median_s", "doubled_share",
                      "slot_own", "slot_copy", "burst_own", "burst_copy")


#: Stage-1 columns from time (flavour "ours"; all 0 for a map without time). They let stage 1 use
#: the temporal cue too, as the paper's conclusion proposes: a copy built minutes apart is the
#: signature of a missed loop closure, one built seconds apart of a failed scan match. They are
#: the last columns of the node features; a model keeps a spatial-only stage 1 for maps without
#: time (``MapQualityModel.stage1_spatial_``).
TIME_NODE_NAMES = ("log_doubled_gap_s", "has_copy", "log_doubled_gap_median_s", "log_time_std_s", "log_time_span_s")


#: The physical direction of stage-1 node features (+1: more of it speaks only for "plausible",
#: -1: only for "suspicious"); with ``CrfConfig.stage1_signs`` their weights, steps included,
#: are held on that side. A flat patch (eq. 5's x1) is what a consistent surface gives; a thick
#: one, one whose cells lie at different offsets, or one with a copy within 1 m
#: (``doubled_share_near``) or any second-layer point in front of or behind it, is what a doubled
#: surface gives; a neighbour that overlaps or crosses it badly (low compatibility) is the paper's
#: eq. 6 cue. Features without such a reason stay free: shape, orientation, density, time, and
#: the doubled share out to 2.5 m and its neighbours' maximum (a layer a metre or two away is as
#: often structure, a wall behind a fence, as a copy; holding them too gave about the same on
#: ``bench/realdata.py``, so the reason decides).
STAGE1_SIGNS: dict[str, int] = {
    "x1_inv_mse": 1,
    "thickness_over_sigma": -1,
    "local_thickness": -1,
    "thick_cell_share": -1,
    "cell_offset_spread": -1,
    "nbr_mean_local_thickness": -1,
    "nbr_mean_thick_cell_share": -1,
    "nbr_min_x_ij": 1,
    "nbr_min_overlap_compat_0.1m": 1,
    "nbr_min_overlap_compat_0.3m": 1,
    "nbr_min_overlap_compat_1m": 1,
    "nbr_min_cross_compat": 1,
    "nbr_min_pass_compat": 1,
    "doubled_share_near": -1,
    "loose_share": -1,
}


def _time_node_columns(patches: PatchSet | None, layers: LayerStats) -> list[np.ndarray]:
    """The TIME_NODE_NAMES columns; all 0 when ``patches`` is None (the map has no time)."""
    P = layers.doubled_share.shape[0]
    if patches is None or patches.time_var is None or patches.time_min is None or patches.time_max is None:
        return [np.zeros(P) for _ in TIME_NODE_NAMES]
    gap = layers.doubled_gap_s
    return [
        np.log1p(np.nan_to_num(gap, nan=0.0)),
        np.isfinite(gap).astype(np.float64),
        np.log1p(np.nan_to_num(layers.doubled_gap_median_s, nan=0.0)),
        np.log1p(np.sqrt(patches.time_var)),
        np.log1p(patches.time_max - patches.time_min),
    ]


def _layer_node_columns(layers: LayerStats, graph: PatchGraph) -> list[np.ndarray]:
    """Stage-1 columns from the second-layer evidence: own shares, and the largest neighbour's."""
    share = layers.doubled_share
    nbr_max = np.zeros_like(share)
    e = graph.edges
    if len(e):
        np.maximum.at(nbr_max, e[:, 0], share[e[:, 1]])
        np.maximum.at(nbr_max, e[:, 1], share[e[:, 0]])
    return [share, layers.doubled_share_near, layers.loose_share, nbr_max]


# ----------------------------------------------------------------------------- prediction
@dataclass
class Prediction:
    """A classified map.

    Attributes:
        patch_pred: (P,) uint8 label 1..3 per patch.
        patch_confidence: (P,) float64 in [0, 1], probability of the predicted label
            (``p_suspicious`` and ``p_loop`` combined). The labels are decided with balanced
            class weights, so that a missed error and a false alarm count alike, but the
            probabilities are calibrated to the training maps' frequencies
            (:meth:`mapquality.crf.BinaryCRF.fit_calibration`): a patch flagged at the margin can
            have a confidence below 0.5. ``bench/accuracy.py`` prints their calibration.
        p_suspicious: (P,) float64 stage-1 probability of "suspicious".
        p_loop: (P,) float64 stage-2 probability of "missed loop closure"; nan outside stage 2.
        point_pred: (N,) uint8 label per point, 0 for points in no patch.
        point_confidence: (N,) float32, 0 for points in no patch.
        stage1_features: (P, F) transformed stage-1 node features (what the CRF saw).
        stage2_features: (P, F2) transformed stage-2 node features, nan outside stage 2 (or None).
        notices: plain sentences for the user (e.g. "stage 2 needs time").
        timings_s: seconds per stage.
        stage2_feature_names: the names of ``stage2_features``' columns (empty without them).
    """

    patch_pred: np.ndarray
    patch_confidence: np.ndarray
    p_suspicious: np.ndarray
    p_loop: np.ndarray
    point_pred: np.ndarray
    point_confidence: np.ndarray
    stage1_features: np.ndarray
    stage2_features: np.ndarray | None
    notices: list[str] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)
    stage2_feature_names: list[str] = field(default_factory=list)

    def counts(self) -> dict[str, dict[int, int]]:
        """Patches and points per predicted label code."""
        return {
            "patches": {c: int((self.patch_pred == c).sum()) for c in (1, 2, 3)},
            "points": {c: int((self.point_pred == c).sum()) for c in (0, 1, 2, 3)},
        }


@dataclass
class _Stage:
    transform: FeatureTransform
    crf: BinaryCRF
    node_names: list[str]
    edge_names: list[str]

    def to_dict(self) -> dict[str, Any]:
        return {
            "transform": self.transform.to_dict(),
            "crf": self.crf.to_dict(),
            "node_feature_names": self.node_names,
            "edge_feature_names": self.edge_names,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> _Stage:
        return cls(
            transform=FeatureTransform.from_dict(d["transform"]),
            crf=BinaryCRF.from_dict(d["crf"]),
            node_names=list(d.get("node_feature_names", [])),
            edge_names=list(d.get("edge_feature_names", [])),
        )


def _check_names(stage: str, model_names: Sequence[str], map_names: Sequence[str]) -> None:
    """The model's features must be the map's (the first ones, in order)."""
    if list(model_names) != list(map_names[: len(model_names)]):
        missing = [n for n in model_names if n not in map_names]
        raise ModelFormatError(
            f"the model's {stage} features do not match this version's ({len(model_names)} in the model, "
            f"{len(map_names)} computed{'; unknown: ' + ', '.join(missing[:3]) if missing else ''}): "
            "expected a model trained with this version of mapquality, retrain it"
        )


def _balanced_ok(y: np.ndarray) -> bool:
    return bool((y == 1).any() and (y == -1).any())


class MapQualityModel:
    """The two-stage classifier (scikit-learn style: ``fit`` returns self, state ends in ``_``).

    Args:
        config: settings for segmentation, graph, features and learning.
    """

    def __init__(self, config: PipelineConfig | None = None) -> None:
        self.config = config or PipelineConfig()

    # ------------------------------------------------------------------ learning
    def _crf(self, node_signs: Sequence[int] | None = None) -> BinaryCRF:
        """The stage estimator. The paper flavour uses the paper's single edge weight per stage,
        ``lambda * x_ij * y_i * y_j`` (Ising form); ours rewards agreeing pairs separately."""
        c = self.config.crf
        paper = self.config.flavour == "paper"
        return BinaryCRF(
            l2=c.l2,
            tied_edge_weights=c.tied_edge_weights or paper,
            class_weight=c.class_weight,
            max_iter=c.max_iter,
            pairwise="ising" if paper else c.pairwise,
            node_signs=node_signs,
        )

    def _sample(
        self, node: np.ndarray, edges: np.ndarray, edge_features: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A CRF graph sample; without edges when the config asks for the node-only ablation."""
        if self.config.crf.use_edges:
            return node, edges, edge_features
        return node, edges[:0], edge_features[:0]

    def _fit_stage1(
        self, prepared: list[PreparedMap], y1: list[np.ndarray], n_cols: int, info: dict[str, Any], key: str,
        *, untimed: bool = False,
    ) -> _Stage:
        """Stage 1 on the first ``n_cols`` node-feature columns (of the maps' features without
        time when ``untimed``)."""
        feats = [pm.untimed_features() if untimed else (pm.node_features, pm.edge_features) for pm in prepared]
        rows = np.concatenate([f[0][y != 0, :n_cols] for f, y in zip(feats, y1)])
        steps = 0 if self.config.flavour == "paper" else self.config.crf.stage1_steps
        transform = FeatureTransform(steps=steps).fit(rows)
        samples = [
            self._sample(transform.transform(f[0][:, :n_cols]), pm.graph.edges, f[1])
            for f, pm in zip(feats, prepared)
        ]
        names = prepared[0].node_feature_names[:n_cols]
        signs = None
        crf_cfg = self.config.crf
        if self.config.flavour == "ours" and (crf_cfg.stage1_signs or crf_cfg.stage1_unused):
            by_name = np.array([UNUSED if n in crf_cfg.stage1_unused
                                else STAGE1_SIGNS.get(n, 0) if crf_cfg.stage1_signs else 0
                                for n in names], dtype=np.int64)
            signs = by_name[transform.column_parents()].tolist()
        crf, info[key] = self._fit_stage(samples, y1, signs)
        return _Stage(transform, crf, names, prepared[0].edge_feature_names)

    def _fit_stage(
        self,
        samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
        labels: list[np.ndarray],
        node_signs: Sequence[int] | None = None,
    ) -> tuple[BinaryCRF, dict[str, Any]]:
        """Fit one stage's CRF by pseudo-likelihood, then calibrate its edge strength for MAP.

        Pseudo-likelihood conditions every node on its neighbours' *true* labels, so on maps
        whose errors come in spatially coherent regions it learns couplings that are too strong
        for joint MAP inference: the learnt bias compensates for the neighbour reward, and the
        graph cut then floods whole regions with one label. So besides the PL fit (w, lambda) we
        fit the node-only model w0 (logistic regression, the CRF without edges) and pick, by the
        MAP balanced accuracy on the training graphs, among: w0 alone, w0 with alpha * lambda
        for alpha in ``EDGE_SCALES``, and the plain PL fit. Ties go to the simpler model (fewer
        edges). The choice and its scores are kept in the model's provenance.
        """
        if not self.config.crf.use_edges or all(len(s[1]) == 0 for s in samples):
            crf = self._crf(node_signs).fit(samples, labels).fit_calibration(samples, labels)
            return crf, {"choice": "node-only", "edge_scale": 0.0}
        full = self._crf(node_signs).fit(samples, labels)
        node_only = self._crf(node_signs).fit([(s[0], s[1][:0], s[2][:0]) for s in samples], labels)
        candidates: list[tuple[str, float, BinaryCRF]] = []
        for alpha in (0.0, *EDGE_SCALES):
            c = copy.deepcopy(full)
            c.node_weights_ = node_only.node_weights_.copy()
            c.edge_weights_pos_ = full.edge_weights_pos_ * alpha
            c.edge_weights_neg_ = full.edge_weights_neg_ * alpha
            candidates.append((f"node-only weights + {alpha:g} x PL edges", alpha, c))
        candidates.append(("pseudo-likelihood", 1.0, full))
        truth = np.concatenate(labels)
        known = truth != 0
        results = []
        for name, alpha, c in candidates:
            pred = np.concatenate([c.predict(s) for s in samples])
            bal = scores(np.where(truth[known] == 1, 1, 2), np.where(pred[known] == 1, 1, 2))["balanced_accuracy"]
            results.append((round(float(bal), 4), name, alpha, c))
        best = max(results, key=lambda r: r[0])  # first of the best: the simplest
        best[3].fit_calibration(samples, labels)
        return best[3], {
            "choice": best[1],
            "edge_scale": best[2],
            "train_balanced_accuracy": {r[1]: r[0] for r in results},
        }

    def fit(
        self,
        maps: Sequence[PointMap | PreparedMap],
        labels: Sequence[np.ndarray | None] | None = None,
        *,
        progress: Progress | None = None,
        provenance: dict[str, Any] | None = None,
        spatial_stage: bool = True,
    ) -> MapQualityModel:
        """Learn both stages by maximum pseudo-likelihood.

        Args:
            maps: training maps (prepared or not; unprepared ones are prepared with ``config``).
            labels: per map, (N,) uint8 point labels 0..3 (0 = unlabelled); None = the map's own
                ``label`` field. A patch's label is the majority of its labelled points.
            progress: callback(stage, fraction).
            provenance: extra fields for the model's provenance record.
            spatial_stage: also learn the spatial-only stage 1 for maps without time (when the
                training maps have time). False skips it (a model only used on timed maps, such
                as the inspector's validation folds).

        Raises:
            TrainingDataError: no labels, or stage 1 lacks one of its two classes.
        """
        prog = progress or _noop
        t_start = time.perf_counter()
        if len(maps) == 0:
            raise TrainingDataError("no training maps given")
        if labels is not None and len(labels) != len(maps):
            raise TrainingDataError(f"{len(labels)} label arrays for {len(maps)} maps")
        prepared: list[PreparedMap] = []
        truths: list[np.ndarray] = []
        for k, m in enumerate(maps):
            pm = m if isinstance(m, PreparedMap) else prepare(m, self.config)
            lab = labels[k] if labels is not None else None
            if lab is None:
                lab = pm.pmap.labels
            if lab is None:
                raise TrainingDataError(
                    f"map {pm.pmap.source or k} has no labels: expected a per-point 'label' field or a label sidecar"
                )
            lab = np.asarray(lab)
            if lab.shape[0] != pm.pmap.n_points:
                raise TrainingDataError(f"{lab.shape[0]} labels for {pm.pmap.n_points} points")
            prepared.append(pm)
            truths.append(pm.point_labels_to_patch(lab))
            prog("prepare", (k + 1) / len(maps))

        # Stage 1: plausible (+1) vs suspicious (-1).
        prog("stage1", 0.0)
        y1 = [np.where(t == 1, 1, np.where(t >= 2, -1, 0)).astype(np.int64) for t in truths]
        y1_all = np.concatenate(y1)
        if not _balanced_ok(y1_all):
            raise TrainingDataError(
                "stage 1 needs patches of both kinds: plausible (1) and suspicious (2 or 3); found "
                f"{int((y1_all == 1).sum())} plausible and {int((y1_all == -1).sum())} suspicious labelled patches"
            )
        n_all = prepared[0].node_features.shape[1]
        n_spatial = n_all - (len(TIME_NODE_NAMES) if self.config.flavour == "ours" else 0)
        timed = self.config.flavour == "ours" and all(pm.pmap.times_s is not None for pm in prepared)
        stage_info: dict[str, Any] = {}
        stage1 = self._fit_stage1(prepared, y1, n_all if timed else n_spatial, stage_info, "stage1")
        stage1_spatial = (
            self._fit_stage1(prepared, y1, n_spatial, stage_info, "stage1_spatial", untimed=True)
            if timed and spatial_stage else None
        )
        prog("stage1", 1.0)

        # Stage 2, on the truly suspicious patches of each map with time: loop (+1) vs local (-1).
        prog("stage2", 0.0)
        stage2: _Stage | None = None
        samples2: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        y2: list[np.ndarray] = []
        names2: tuple[list[str], list[str]] = ([], [])
        for pm, t in zip(prepared, truths):
            if pm.t_min_s is None:
                continue
            sub = np.flatnonzero(t >= 2)
            if sub.size == 0:
                continue
            node2, edges2, edge2, names2 = pm.stage2_inputs(sub)
            samples2.append((node2, edges2, edge2))
            y2.append(np.where(t[sub] == 3, 1, -1).astype(np.int64))
        # what the maps' preparation had to say (a time field that is no clock), once each
        self.notices_: list[str] = list(dict.fromkeys(n for pm in prepared for n in pm.notices))
        if y2 and _balanced_ok(np.concatenate(y2)):
            transform2 = FeatureTransform().fit(np.concatenate([s[0] for s in samples2]))
            crf2, info2 = self._fit_stage(
                [self._sample(transform2.transform(s[0]), s[1], s[2]) for s in samples2], y2
            )
            stage_info["stage2"] = info2
            stage2 = _Stage(transform2, crf2, list(names2[0]), list(names2[1]))
        else:
            self.notices_.append(STAGE2_NOT_TRAINED)
        prog("stage2", 1.0)

        self.stage1_ = stage1
        self.stage1_spatial_ = stage1_spatial
        spans = [recording_span_s(pm.pmap.times_s) for pm in prepared]
        self.training_recording_s_ = round(min(spans), 3) if timed and all(np.isfinite(spans)) else None
        self.stage2_ = stage2
        counts = np.bincount(np.concatenate(truths), minlength=4)
        self.version_ = int((provenance or {}).get("version", 1))
        self.provenance_ = {
            "trained_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "maps": [pm.pmap.source for pm in prepared],
            "n_patches": int(sum(pm.n_patches for pm in prepared)),
            "labelled_patches": {str(c): int(counts[c]) for c in (1, 2, 3)},
            "train_seconds": round(time.perf_counter() - t_start, 3),
            "edge_calibration": stage_info,
            "host": platform.node(),
            "user": _user(),
            **{k: v for k, v in (provenance or {}).items() if k != "version"},
        }
        return self

    # ------------------------------------------------------------------ inference
    def _check(self) -> None:
        if not hasattr(self, "stage1_"):
            raise NotFittedError("the model is not fitted: call fit() or load a model file first")

    def _model_choice_notices(self, pmap: PointMap) -> list[str]:
        """A hint when a LAS/LAZ file (the airborne survey format) is classified with a
        street-level model: the bundled airborne model is made for those."""
        fmt = str(pmap.metadata.get("format", ""))
        if not fmt.startswith(("las", "laz")) or trained_on_aerial(self):
            return []
        return ["a LAS/LAZ file: if it is an airborne survey, --model aerial is made for those (the "
                "model used was trained on street-level SLAM maps)"]

    def _short_recording(self, pm: PreparedMap) -> str | None:
        """The notice when ``pm``'s recording is too short for the time features of stage 1
        (:data:`SHORT_RECORDING_SHARE`), else None (also for models that do not record how
        long their training recordings were)."""
        shortest = getattr(self, "training_recording_s_", None)
        span = recording_span_s(pm.pmap.times_s)
        if shortest is None or not np.isfinite(span) or span >= SHORT_RECORDING_SHARE * shortest:
            return None
        return (f"the recording is {span:.3g} s long, under {SHORT_RECORDING_SHARE:.0%} of the shortest the model "
                f"was trained on ({shortest:.0f} s): stage 1 judges it by geometry alone (time features of "
                "so short a recording are outside what the model learnt); stage 2 still uses time")

    def predict(self, m: PointMap | PreparedMap, *, progress: Progress | None = None) -> Prediction:
        """Label every patch (steps 4-9) and project the labels back to the points."""
        self._check()
        prog = progress or _noop
        pm = m if isinstance(m, PreparedMap) else prepare(m, self.config, progress=progress)
        timings: dict[str, float] = {}
        notices: list[str] = list(pm.notices) + self._model_choice_notices(pm.pmap)
        P = pm.n_patches

        prog("stage1", 0.0)
        t0 = time.perf_counter()
        st1 = self.stage1_
        node1, edge1 = pm.node_features, pm.edge_features
        if pm.pmap.times_s is None and self.stage1_spatial_ is not None:
            st1 = self.stage1_spatial_  # the map has no time: the spatial-only stage 1
        elif P and self.stage1_spatial_ is not None and (short := self._short_recording(pm)) is not None:
            # the spatial-only stage reads the features as computed without time
            st1 = self.stage1_spatial_
            node1, edge1 = pm.untimed_features()
            notices.append(short)
        _check_names("stage 1", st1.node_names, pm.node_feature_names)
        phi1 = st1.transform.transform(node1[:, : st1.transform.mean_.shape[0]])
        sample1 = self._sample(phi1, pm.graph.edges, edge1)
        y1 = st1.crf.predict(sample1) if P else np.zeros(0, dtype=np.int64)
        p_plaus = st1.crf.calibrated_proba(sample1) if P else np.zeros(0)
        timings["stage1"] = time.perf_counter() - t0
        prog("stage1", 1.0)

        prog("stage2", 0.0)
        t0 = time.perf_counter()
        pred = np.where(y1 == 1, 1, 2).astype(np.uint8)
        p_loop = np.full(P, np.nan)
        phi2_full: np.ndarray | None = None
        sub = np.flatnonzero(y1 == -1)
        if sub.size:
            if pm.t_min_s is None:
                notices.append(
                    "the map has no per-point time: stage 2 (loop closure vs local error) needs it, "
                    "so suspicious patches are shown as local mapping errors (2) without a cause; a map "
                    "made of scans gets its time from their poses with 'mapquality assemble'"
                )
            elif self.stage2_ is None:
                notices.append("the model has no stage 2: suspicious patches are shown as local errors (2)")
            else:
                node2, edges2, edge2, names2 = pm.stage2_inputs(sub)
                _check_names("stage 2", self.stage2_.node_names, names2[0])
                phi2 = self.stage2_.transform.transform(node2)
                sample2 = self._sample(phi2, edges2, edge2)
                y2 = self.stage2_.crf.predict(sample2)
                p_loop[sub] = self.stage2_.crf.calibrated_proba(sample2)
                pred[sub] = np.where(y2 == 1, 3, 2).astype(np.uint8)
                phi2_full = np.full((P, phi2.shape[1]), np.nan)
                phi2_full[sub] = phi2
        timings["stage2"] = time.perf_counter() - t0
        prog("stage2", 1.0)

        p_susp = 1.0 - p_plaus
        conf = np.where(pred == 1, p_plaus, p_susp)
        in2 = np.isfinite(p_loop)
        conf = np.where(in2 & (pred == 3), p_susp * p_loop, conf)
        conf = np.where(in2 & (pred == 2), p_susp * (1.0 - p_loop), conf)

        assign = pm.patches.assignment
        inside = assign >= 0
        point_pred = np.zeros(pm.pmap.n_points, dtype=np.uint8)
        point_pred[inside] = pred[assign[inside]]
        point_conf = np.zeros(pm.pmap.n_points, dtype=np.float32)
        point_conf[inside] = conf[assign[inside]]
        return Prediction(
            patch_pred=pred,
            patch_confidence=conf,
            p_suspicious=p_susp,
            p_loop=p_loop,
            point_pred=point_pred,
            point_confidence=point_conf,
            stage1_features=phi1,
            stage2_features=phi2_full,
            stage2_feature_names=list(self.stage2_.node_names) if phi2_full is not None and self.stage2_ is not None else [],
            notices=notices,
            timings_s=timings,
        )

    # ------------------------------------------------------------------ persistence
    @property
    def version(self) -> int:
        self._check()
        return self.version_

    @property
    def provenance(self) -> dict[str, Any]:
        self._check()
        return self.provenance_

    def to_json(self) -> dict[str, Any]:
        self._check()
        return {
            "format": MODEL_FORMAT,
            "format_version": MODEL_FORMAT_VERSION,
            "version": self.version_,
            "config": self.config.to_dict(),
            "stage1": self.stage1_.to_dict(),
            "stage1_spatial": None if self.stage1_spatial_ is None else self.stage1_spatial_.to_dict(),
            "stage2": None if self.stage2_ is None else self.stage2_.to_dict(),
            "training_recording_s": getattr(self, "training_recording_s_", None),
            "provenance": self.provenance_,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> MapQualityModel:
        if not isinstance(data, dict) or data.get("format") != MODEL_FORMAT:
            raise ModelFormatError(f"not a mapquality model: expected \"format\": \"{MODEL_FORMAT}\"")
        fv = data.get("format_version")
        if fv != MODEL_FORMAT_VERSION:
            raise ModelFormatError(
                f"model format version {fv} is not supported (this mapquality reads version {MODEL_FORMAT_VERSION})"
            )
        try:
            model = cls(PipelineConfig.from_dict(data["config"]))
            model.stage1_ = _Stage.from_dict(data["stage1"])
            sp = data.get("stage1_spatial")
            model.stage1_spatial_ = None if sp is None else _Stage.from_dict(sp)
            model.stage2_ = None if data.get("stage2") is None else _Stage.from_dict(data["stage2"])
            version = data.get("version", 1)
            if isinstance(version, bool) or not isinstance(version, int) or version < 1:
                raise ValueError(f"version must be a whole number >= 1, found {version!r}")
            model.version_ = version
            rec = data.get("training_recording_s")
            if rec is not None and not (math.isfinite(float(rec)) and float(rec) > 0):
                raise ValueError(f"training_recording_s must be seconds > 0, found {rec!r}")
            model.training_recording_s_ = None if rec is None else float(rec)
            model.provenance_ = dict(data.get("provenance", {}))
            model.notices_ = []
        except ModelFormatError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFormatError(f"model file is malformed: {type(exc).__name__}: {exc}") from exc
        return model

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the model as JSON, atomically (temp file + rename)."""
        write_text_atomic(Path(path), json.dumps(self.to_json(), indent=1))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> MapQualityModel:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ModelFormatError(f"model file not found: {p}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ModelFormatError(f"cannot read model file {p}: {exc}") from exc
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ModelFormatError(f"model file {p} is not valid JSON ({exc.msg} at line {exc.lineno})") from None
        return cls.from_json(data)


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) atomically: temp file in the same folder, fsync, rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as fh:
        fh.write(text.encode("utf-8"))


# ----------------------------------------------------------------------------- synthetic prior
#: Synthetic maps a retrain on a user's own labels also learns from (three of the bundled model's
#: small training maps, ~150k points each, ~10 s to make and prepare). Labels of one small map
#: alone move a model little and noisily; with these beside them, a model of the user's scanner
#: keeps what the synthetic maps teach and learns what the labels add (``bench/labelling.py``).
PRIOR_MAPS: tuple[tuple[Literal["small", "paper", "large"], int], ...] = (
    ("small", 903), ("small", 904), ("small", 905))


def prior_config(config: PipelineConfig | None = None) -> PipelineConfig:
    """The settings :func:`prior_maps` prepares with: ``config`` (default settings if None) with
    the noise sigma left to the estimate (a sigma given for the user's sensor is not theirs)."""
    cfg = config or PipelineConfig()
    if cfg.segmentation.sigma_m is None:
        return cfg
    return dataclasses.replace(cfg, segmentation=dataclasses.replace(cfg.segmentation, sigma_m=None))


#: The prior maps of a retrain of the airborne model: two of its three training surveys.
AERIAL_PRIOR_MAPS: tuple[tuple[Literal["aerial"], int], ...] = (("aerial", 906), ("aerial", 907))


def trained_on_aerial(model: MapQualityModel | None) -> bool:
    """Whether ``model`` is an airborne model: its provenance says ``"platform": "aerial"`` (the
    bundled airborne model, ``scripts/train_aerial_model.py``, and every inspector retrain of
    it, which carries the field on)."""
    prov = {} if model is None else (getattr(model, "provenance_", {}) or {})
    return prov.get("platform") == "aerial"


def prior_maps_for(model: MapQualityModel | None) -> tuple[tuple[str, int], ...]:
    """Which synthetic maps steady a retrain of ``model``: airborne surveys for a model trained
    on them (:func:`trained_on_aerial`), else :data:`PRIOR_MAPS`."""
    return AERIAL_PRIOR_MAPS if trained_on_aerial(model) else PRIOR_MAPS


def prior_maps(config: PipelineConfig | None = None,
               maps: Sequence[tuple[str, int]] = PRIOR_MAPS) -> list[PreparedMap]:
    """The synthetic ``maps`` (``(preset, seed)``; :data:`PRIOR_MAPS` by default), synthesized and
    prepared with :func:`prior_config` of ``config``. Each carries its truth ``label`` field,
    which :meth:`MapQualityModel.fit` uses."""
    from mapquality.synth import synthesize

    cfg = prior_config(config)
    out = []
    for preset, seed in maps:
        pmap = synthesize(preset=preset, seed=seed)  # type: ignore[arg-type]
        pmap.source = f"synth:{preset}:{seed}"
        out.append(prepare(pmap, cfg))
    return out


# ----------------------------------------------------------------------------- whole-map helpers
def segment_map(pmap: PointMap, config: PipelineConfig | None = None) -> tuple[PointMap, SegmentResult]:
    """The map with a ``patch`` field (int32, -1 = in no patch), same point order.

    Only the assignment is computed (no per-patch hulls), with the same patch ids that
    :func:`prepare` gets (see :func:`mapquality.segmentation.segment_map`).
    """
    cfg = config or PipelineConfig()
    return _segment_map(pmap, cfg.segmentation)


def classify_map(
    pmap: PointMap, model: MapQualityModel, *, progress: Progress | None = None
) -> tuple[PointMap, Prediction, PreparedMap]:
    """Classify a map; returns the map with ``patch``, ``pred`` and ``confidence`` fields."""
    pm = prepare(pmap, model.config, progress=progress)
    pred = model.predict(pm, progress=progress)
    out = pmap.with_fields(
        patch=pm.patches.assignment, pred=pred.point_pred, confidence=pred.point_confidence
    )
    return out, pred, pm


def rank_suspicious(pred: Prediction, patches: PatchSet) -> np.ndarray:
    """Ids of the patches predicted suspicious (2 or 3), the most suspicious points first: a
    patch's points times its p(suspicious), so a large patch flagged at the margin and a small
    one flagged for certain weigh by what is at stake (ties: the lower id). What ``classify``
    lists and the inspector's *Next suspicious* follows."""
    flagged = np.flatnonzero(np.asarray(pred.patch_pred) >= 2)
    weight = patches.n_points[flagged] * np.asarray(pred.p_suspicious, dtype=np.float64)[flagged]
    return flagged[np.lexsort((flagged, -weight))]


def patch_table(pm: PreparedMap, pred: Prediction, ids: np.ndarray | None = None) -> list[dict[str, Any]]:
    """The report's row per patch (all, or the patches ``ids``): id, points, centroid (the file's
    frame and unit), label, confidence, both stages' probabilities and the evidence behind them."""
    patches = pm.patches
    lay = pm.layers

    def num(v: float, nd: int) -> float | None:
        return round(float(v), nd) if np.isfinite(v) else None

    table = []
    world_centroids = pm.pmap.to_world(patches.centroids)
    for p in (range(pm.n_patches) if ids is None else (int(i) for i in ids)):
        row: dict[str, Any] = {
            "patch": p,
            "n_points": int(patches.n_points[p]),
            "centroid": [round(float(v), 4) for v in world_centroids[p]],
            "pred": int(pred.patch_pred[p]),
            "confidence": round(float(pred.patch_confidence[p]), 4),
            "p_suspicious": round(float(pred.p_suspicious[p]), 4),
            "p_loop": num(pred.p_loop[p], 4),
        }
        if lay is not None:
            # the reason behind a flag: how much of the patch has a copy, how far, built how
            # long apart (None without a copy, or without time)
            row["copy_share"] = round(float(lay.doubled_share[p]), 4)
            row["copy_offset_m"] = num(lay.doubled_offset_m[p], 4) if lay.doubled_share[p] > 0 else None
            row["copy_gap_s"] = num(lay.doubled_gap_median_s[p], 3)
            if lay.odd_share is not None and lay.confirmed_share is not None:
                # of its points in doubled spots: where it is the odd one out (built in fewer
                # seconds of the recording than the copy over it) and where it is confirmed
                row["odd_share"] = round(float(lay.odd_share[p]), 4)
                row["confirmed_share"] = round(float(lay.confirmed_share[p]), 4)
        table.append(row)
    return table


#: "Not given" for the optional ``odd`` of the functions below (None is a value: no odd-one-out evidence).
_UNSET: Any = object()


def report(pm: PreparedMap, pred: Prediction, model: MapQualityModel) -> dict[str, Any]:
    """A JSON-serialisable summary of a classification, with a per-patch table
    (:func:`patch_table`)."""
    counts = pred.counts()
    odd = odd_points(pm)  # the time windows and the scans both need it
    patches = pm.patches
    table = patch_table(pm, pred)
    return {
        "map": pm.pmap.source,
        "n_points": pm.pmap.n_points,
        "n_patches": pm.n_patches,
        "points_in_patches": int((patches.assignment >= 0).sum()),
        "sigma_m": patches.sigma_m,
        "sigma_source": patches.sigma_source,
        "t_min_s": pm.t_min_s,
        "t_min_source": pm.t_min_source,
        "model_version": model.version,
        "patch_counts": {str(k): v for k, v in counts["patches"].items()},
        "point_counts": {str(k): v for k, v in counts["points"].items()},
        "notices": pred.notices,
        "timings_s": {**pm.timings_s, **pred.timings_s},
        "time_windows": time_windows(pm, pred, odd=odd),
        "scans": scan_summary(pm, pred, odd=odd),
        "regions": error_regions_of(pm, pred, odd=odd)[0],
        "patches": table,
    }


def error_regions_of(pm: PreparedMap, pred: Prediction, *,
                     odd: Any = _UNSET) -> tuple[list[dict[str, Any]], np.ndarray]:
    """Where the flagged data is (:func:`mapquality.regions.error_regions`): the report's
    ``regions`` rows, and the region of each point (-1: none). ``odd`` as for
    :func:`scan_summary`."""
    from mapquality.regions import error_regions

    odd = odd_points(pm) if odd is _UNSET else odd
    lay = pm.layers
    # as the report's patch rows give them (what a tiled classification has): p(suspicious) to 4
    # places, a copy's offset only where the patch has a copy
    offset = None if lay is None else np.where(lay.doubled_share > 0, lay.doubled_offset_m, np.nan)
    return error_regions(pm.pmap.points_xyz, pred.point_pred, patch=pm.patches.assignment,
                         p_suspicious=np.round(pred.p_suspicious, 4), copy_offset_m=offset,
                         times_s=pm.pmap.times_s, odd=odd, to_world=pm.pmap.to_world)




def scan_summary(pm: PreparedMap, pred: Prediction, *, odd: Any = _UNSET) -> dict[str, Any] | None:
    """Which scans (or flight lines) of the map hold the flagged data
    (:func:`mapquality.per_scan.summarize_scans`); None for a map without a scan field. ``odd``:
    :func:`odd_points` of ``pm`` when the caller has it already."""
    name = scan_field(pm.pmap.fields)
    if name is None:
        return None
    odd = odd_points(pm) if odd is _UNSET else odd
    return summarize_scans(name, pm.pmap.fields[name], pred.point_pred, odd, pm.pmap.times_s)


def time_windows(pm: PreparedMap, pred: Prediction, *, odd: Any = _UNSET) -> list[dict[str, Any]] | None:
    """When the flagged data was built (:mod:`mapquality.timeline`), JSON-ready, by start time;
    None for a map without time. ``odd`` as for :func:`scan_summary`."""
    t = pm.pmap.times_s
    if t is None:
        return None
    odd = odd_points(pm) if odd is _UNSET else odd
    return windows_of_points(t, pred.point_pred, odd, revisited_points(pm))



def windows_of_points(times_s: np.ndarray, point_pred: np.ndarray, odd: np.ndarray | None,
                      revisited: np.ndarray | None) -> list[dict[str, Any]]:
    """:func:`time_windows` from per-point arrays (the labels, :func:`odd_points`,
    :func:`revisited_points`): a tiled classification has no one prepared map."""
    t0 = float(times_s.min())
    slot = count_slot_s(times_s)  # 1 s, finer for a recording of a few seconds
    return [w.to_dict(t0) for w in error_windows(times_s, point_pred, slot_s=slot, merge_gap_s=MERGE_GAP_SLOTS * slot,
                                                 odd_points=odd, revisited_times=revisited)]


def revisited_points(pm: PreparedMap) -> np.ndarray | None:
    """(N,) seconds: when the copy from another pass over the point's patch was built
    (:class:`mapquality.layers.LayerStats`' ``revisited_time_s``), NaN where none; None without time."""
    L = pm.layers
    return None if L is None or L.revisited_time_s is None else _per_point(pm, L.revisited_time_s, np.nan)


def _per_point(pm: PreparedMap, per_patch: np.ndarray, fill: Any) -> np.ndarray:
    """(N,) each point's value of its patch in ``per_patch`` (P,), ``fill`` for points in no patch."""
    a = pm.patches.assignment
    return np.where(a >= 0, per_patch[np.maximum(a, 0)], fill)


def odd_points(pm: PreparedMap) -> np.ndarray | None:
    """(N,) bool: the point's patch is more often the odd one out than confirmed where it is
    doubled (:class:`mapquality.layers.LayerStats`); None without that evidence (no time)."""
    L = pm.layers
    if L is None or L.odd_share is None or L.confirmed_share is None:
        return None
    return _per_point(pm, L.odd_share > L.confirmed_share, False)


def evaluate_map(
    pmap: PointMap,
    model: MapQualityModel,
    *,
    labels: np.ndarray | None = None,
    tile_m: float | None = None,
    margin_m: float | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Patch- and point-level scores of ``model`` on a map with ground-truth labels.

    With ``tile_m`` the map is classified in tiles (:func:`mapquality.tiles.classify_tiled`,
    ``margin_m`` of context, default :data:`mapquality.tiles.TILE_MARGIN_M`) and scored over the
    tiles' patches (a patch's truth the majority of its own points' labels, as untiled); the
    result then also has ``tiles``.

    Returns the DESIGN keys: ``accuracy`` (patch level), ``balanced_accuracy``, ``confusion``,
    ``confusion_paper``, ``n_patches``, ``point_accuracy``, plus ``per_class``, ``point`` (the
    point-level scores), ``notices`` and ``timings_s``.
    """
    truth_points = labels if labels is not None else pmap.labels
    if truth_points is None:
        raise TrainingDataError("evaluate needs ground truth: expected a per-point 'label' field")
    if not np.isin(np.asarray(truth_points), (1, 2, 3)).any():
        raise TrainingDataError("evaluate needs ground truth: no point is labelled 1, 2 or 3 (plausible, local "
                                "error, loop closure); 0 is unlabelled")
    extra: dict[str, Any] = {}
    if tile_m is not None:
        from mapquality.tiles import TILE_MARGIN_M, classify_tiled

        out, rep = classify_tiled(pmap, model, tile_m, margin_m=TILE_MARGIN_M if margin_m is None else margin_m,
                                  progress=progress)
        patch = out.fields["patch"]
        ids = np.array([r["patch"] for r in rep["patches"]], dtype=np.int64)
        n_ids = int(ids.max()) + 1 if ids.size else 0
        patch_pred = np.zeros(n_ids, np.uint8)  # 0: a margin-only id, no own point, no truth
        patch_pred[ids] = [r["pred"] for r in rep["patches"]]
        truth_patch = majority_labels(patch, truth_points, n_ids)
        s_patch = scores(truth_patch, np.where(patch_pred == 0, 1, patch_pred))
        s_point = scores(truth_points, out.fields["pred"])
        n_patches, notices, timings = len(rep["patches"]), rep["notices"], rep["timings_s"]
        sigma, sigma_source = rep.get("sigma_m"), rep.get("sigma_source")
        extra["tiles"] = {k: v for k, v in rep["tiles"].items() if k != "each"}
    else:
        _, pred, pm = classify_map(pmap, model, progress=progress)
        truth_patch = pm.point_labels_to_patch(truth_points)
        s_patch = scores(truth_patch, pred.patch_pred)
        s_point = scores(truth_points, pred.point_pred)
        n_patches, notices, timings = pm.n_patches, pred.notices, {**pm.timings_s, **pred.timings_s}
        sigma, sigma_source = pm.patches.sigma_m, pm.patches.sigma_source
    if s_patch["n"] == 0:
        raise TrainingDataError("evaluate needs ground truth on the patches: none of the labelled points is in a "
                                "plane patch")
    return {
        "accuracy": s_patch["accuracy"],
        "balanced_accuracy": s_patch["balanced_accuracy"],
        "confusion": s_patch["confusion"],
        "confusion_paper": s_patch["confusion_paper"],
        "per_class": s_patch["per_class"],
        "n_patches": n_patches,
        "n_patches_with_truth": s_patch["n"],
        "point_accuracy": s_point["accuracy"],
        "point": s_point,
        # the noise sigma the patches were cut with, and where it came from (patch scores of one
        # map differ with it: README, "What to expect on your own map")
        "sigma_m": sigma,
        "sigma_source": sigma_source,
        "notices": notices,
        "timings_s": timings,
        **extra,
    }
