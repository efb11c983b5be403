"""``synthesize``: a synthetic urban point-cloud map with known SLAM errors and per-point truth.

Steps: build the town (:mod:`.scene`), plan the drive (:mod:`.route`), draw the pose errors
(:mod:`.errors_model`), ray cast the scanner from the TRUE poses (:mod:`.scanner`), put every return
into the map with the ESTIMATED pose, voxel-filter the map to the point budget (one random point per
map-frame voxel, as SLAM maps are filtered, so a ghost copy is as dense as the surface it doubles),
and label each point by the truth rule (:mod:`.truth`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from scipy.spatial import cKDTree

from mapquality.errors import ConfigError
from mapquality.pointmap import PointMap, Trajectory
from mapquality.synth.aerial import AerialScanner, build_flight_route, build_line_errors
from mapquality.synth.config import SynthConfig, preset_config
from mapquality.synth.errors_model import PoseErrors, build_errors
from mapquality.synth.route import Route, build_route
from mapquality.synth.scanner import KIND_MOVING, Returns, Scanner
from mapquality.synth.scene import KINDS, MovingBox, SceneMesh, build_scene
from mapquality.synth.truth import truth_labels

logger = logging.getLogger(__name__)

_PILOT_RAYS = 40_000


@dataclass
class SynthRun:
    """Everything one simulation produced (for tests and diagnostics).

    Attributes:
        config, seed: what made it.
        mesh, movers, route, errors: the scene, the moving objects, the true path, the pose errors.
        returns: the kept laser returns in the TRUE frame (noise included), sorted by time.
        map_xyz: (N, 3) float64 the same returns in the map frame (estimated poses), metres.
        labels: (N,) uint8 truth labels (1, 2, 3).
        seconds: wall-clock time per step.
        spacing_m: median nearest-neighbour spacing of the true points, metres.
        truth_radius_m: the co-observation cube edge the truth used, metres.
    """

    config: SynthConfig
    seed: int
    mesh: SceneMesh
    movers: list[MovingBox]
    route: Route
    errors: PoseErrors
    returns: Returns
    map_xyz: np.ndarray
    labels: np.ndarray
    seconds: dict[str, float]
    spacing_m: float
    truth_radius_m: float


def median_spacing(xyz: np.ndarray, rng: np.random.Generator, n_sample: int = 20_000) -> float:
    """Median distance (metres) from a random sample of points to their nearest other point."""
    if xyz.shape[0] < 2:
        return 0.0
    tree = cKDTree(xyz)
    pick = rng.choice(xyz.shape[0], size=min(n_sample, xyz.shape[0]), replace=False)
    d, _ = tree.query(xyz[pick], k=2)
    return float(np.median(d[:, 1]))


def voxel_pick(map_xyz: np.ndarray, n_target: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of one random point per map-frame voxel, the voxel size chosen for ~``n_target``.

    SLAM maps are voxel-filtered, so every copy of a surface (first pass, revisit, failed scan
    match) is about as dense as the others, whatever share of the drive it came from. The voxel
    edge is found by bisection (on a log scale, 0.005-2 m) as the largest giving at least
    ``n_target`` voxels (all points when there are fewer).

    Returns:
        (K,) int64 sorted indices, K >= min(n_target, N) when reachable.
    """
    n = map_xyz.shape[0]
    if n <= n_target:
        return np.arange(n)
    perm = rng.permutation(n)
    pts = map_xyz[perm]
    lo_xyz = pts.min(axis=0)

    def firsts(v: float) -> np.ndarray:
        ijk = np.floor((pts - lo_xyz) / v).astype(np.int64)
        span = ijk.max(axis=0) + 1
        key = (ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]
        return np.unique(key, return_index=True)[1]

    lo, hi = np.log(0.005), np.log(2.0)
    best = np.arange(n)
    for _ in range(12):
        mid = 0.5 * (lo + hi)
        idx = firsts(float(np.exp(mid)))
        if idx.shape[0] >= n_target:
            best, lo = idx, mid
        else:
            hi = mid
        if best.shape[0] < 1.03 * n_target and best.shape[0] >= n_target:
            break
    return np.sort(perm[best])


def simulate(config: SynthConfig, seed: int = 0) -> SynthRun:
    """Run the simulation for ``config`` with a ``numpy`` Generator seeded by ``seed``."""
    if not isinstance(config, SynthConfig):
        raise ConfigError(f"config must be a SynthConfig, found {type(config).__name__}")
    rng = np.random.default_rng(seed)
    sec: dict[str, float] = {}
    t0 = time.perf_counter()
    mesh, movers = build_scene(config, rng)
    scanner: Scanner
    if config.platform == "aerial":
        lo, hi = mesh.vertices[:, :2].min(axis=0), mesh.vertices[:, :2].max(axis=0)
        route, windows = build_flight_route(config, lo, hi)
        errors = build_line_errors(config, route, windows, rng)
        sec["scene"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        scanner = AerialScanner(mesh, movers, route, config, windows)
    else:
        route = build_route(config, mesh.street_x, mesh.street_y, rng)
        errors = build_errors(config, route, rng)
        sec["scene"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        scanner = Scanner(mesh, movers, route, config)
    pilot = scanner.cast(_PILOT_RAYS, rng)
    keep_frac = max(pilot.xyz.shape[0] / max(pilot.rays_cast, 1), 0.02)
    n_rays = int(np.ceil(config.n_points * config.oversample / keep_frac * 1.06))
    raw = scanner.cast(n_rays, rng)
    sec["raycast"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    raw_map = errors.apply(raw.xyz, raw.times_s, raw.sensor_xyz)
    sel = voxel_pick(raw_map, config.n_points, rng) if config.oversample > 1.0 else \
        np.arange(raw.xyz.shape[0])
    if sel.shape[0] > config.n_points:
        sel = np.sort(rng.choice(sel, size=config.n_points, replace=False))
    ret = Returns(raw.xyz[sel], raw.times_s[sel], raw.scan[sel], raw.sensor_xyz[sel],
                  raw.surface[sel], raw.triangle[sel], raw.kind[sel], raw.rays_cast)
    map_xyz = raw_map[sel]
    sec["voxel"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    drift_xyz = errors.apply(ret.xyz, ret.times_s, ret.sensor_xyz, local=False) - ret.xyz
    spacing = median_spacing(ret.xyz, rng)
    radius = config.truth_radius_eff_m(spacing)
    err_vis, drift_vis = _visible_displacement(mesh, ret, map_xyz - ret.xyz, drift_xyz)
    labels = truth_labels(
        ret.xyz, err_vis, ret.times_s,
        radius_m=radius, offset_m=config.truth_offset_eff_m,
        local_time_s=config.local_time_s, time_bin_s=config.truth_time_bin_s,
        min_points=config.truth_min_points, min_fraction=config.truth_min_fraction,
        groups=ret.surface, drift_xyz=drift_vis,
    )
    sec["truth"] = time.perf_counter() - t0
    logger.info("synth: %d points, %d rays, %.1f s", ret.xyz.shape[0], ret.rays_cast, sum(sec.values()))
    return SynthRun(config, seed, mesh, movers, route, errors, ret, map_xyz, labels, sec, spacing, radius)


def _visible_displacement(
    mesh: SceneMesh, ret: Returns, error_xyz: np.ndarray, drift_xyz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The part of each point's pose-error displacement that geometry can reveal.

    A plane slid along itself is the same plane: a wall displaced parallel to its face, or the
    ground displaced horizontally, makes no doubled or crossing surface, and no method that looks
    at the map alone (ours, the paper's, a person's) can see it. So on planar surfaces only the
    displacement along the true surface normal counts (``(e . n) n``); a rotation still shows, as
    the normal component then varies over the surface. Clutter (surface -1, moving objects) keeps
    its full displacement.
    """
    e = np.asarray(error_xyz, dtype=np.float64).copy()
    d = np.asarray(drift_xyz, dtype=np.float64).copy()
    planar = (ret.surface >= 0) & (ret.triangle >= 0)
    if planar.any():
        tri = mesh.triangles[ret.triangle[planar]]
        v0, v1, v2 = (mesh.vertices[tri[:, k]] for k in range(3))
        n = np.cross(v1 - v0, v2 - v0)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        e[planar] = np.einsum("ij,ij->i", e[planar], n)[:, None] * n
        d[planar] = np.einsum("ij,ij->i", d[planar], n)[:, None] * n
    return e, d


def _metadata(run: SynthRun, preset: str | None) -> dict[str, Any]:
    cfg, ret = run.config, run.returns
    n = ret.xyz.shape[0]
    shares = {str(c): round(float(np.mean(run.labels == c)), 4) for c in (1, 2, 3)}
    surf_counts = np.bincount(ret.surface[ret.surface >= 0], minlength=run.mesh.n_surfaces)
    kinds = {KINDS.get(int(k), "moving") if k != KIND_MOVING else "moving": int(np.sum(ret.kind == k))
             for k in np.unique(ret.kind)}
    yaw_end, d_end = run.errors.drift_at(np.array([run.route.duration_s]))
    return {
        "generator": "mapquality.synth",
        "preset": preset,
        "seed": int(run.seed),
        "noise_sigma_m": float(cfg.noise_sigma_m),
        "truth": {
            "radius_m": round(run.truth_radius_m, 4), "spacing_m": round(run.spacing_m, 4), "offset_m": cfg.truth_offset_eff_m,
            "local_time_s": cfg.local_time_s, "min_points": cfg.truth_min_points,
            "min_fraction": cfg.truth_min_fraction,
            "rule": "co-observed in the true frame with pose errors differing by > offset; "
                    "2 if |dt| < local_time_s else 3",
        },
        "label_shares": shares,
        "n_points": int(n),
        "rays_cast": int(ret.rays_cast),
        "duration_s": round(run.route.duration_s, 3),
        "route_length_m": round(run.route.length_m, 2),
        "route_nodes": [list(nd) for nd in run.route.nodes],
        "n_scans": int(np.ceil(run.route.duration_s * cfg.scan_rate_hz)),
        "n_surfaces": int(run.mesh.n_surfaces),
        "n_surfaces_with_50_points": int(np.sum(surf_counts >= 50)),
        "n_triangles": int(run.mesh.triangles.shape[0]),
        "points_by_kind": kinds,
        "local_errors": [w.to_dict() for w in run.errors.local],
        **({"flight": run.errors.info} if run.errors.info else {}),
        "drift_start_s": round(run.errors.drift_start_s, 3),
        "drift_at_end": {"yaw_deg": round(float(np.degrees(yaw_end[0])), 5),
                         "translation_m": [round(float(v), 4) for v in d_end[0]]},
        "moving_objects": {"cars": sum(m.kind == "car" for m in run.movers),
                           "people": sum(m.kind == "person" for m in run.movers)},
        "seconds": {k: round(v, 3) for k, v in run.seconds.items()},
        "config": cfg.to_dict(),
    }


def synthesize(
    *,
    preset: Literal["small", "paper", "large", "aerial"] = "small",
    seed: int = 0,
    n_points: int | None = None,
    config: SynthConfig | None = None,
) -> PointMap:
    """A synthetic urban map with known errors.

    Args:
        preset: ``"small"`` (~150k points, a few seconds), ``"paper"`` (~1.3M points, like the
            paper's map), ``"large"`` (~5M points) or ``"aerial"`` (~400k points, an airborne
            survey of the town: :mod:`mapquality.synth.aerial`). Ignored when ``config`` is given.
        seed: seed of the only random generator; same seed, same map.
        n_points: overrides the point budget of the preset or config.
        config: a full configuration instead of a preset.

    Returns:
        A :class:`PointMap` with ``points_xyz`` (N, 3) float64 metres in the (erroneous) map frame,
        ``times_s`` (N,) float64 seconds, fields ``label`` (N,) uint8 truth (1 plausible, 2 local
        mapping error, 3 missed loop closure), ``surface`` (N,) int32 true plane id (-1 = clutter),
        ``scan`` (N,) int32 scan index; ``trajectory`` = the ESTIMATED sensor pose of every scan
        (at the scan's start time); ``metadata`` (JSON-serialisable) with the seed, preset, noise,
        truth parameters, error windows, drift and label shares.

    Raises:
        ConfigError: unknown preset, bad ``n_points`` or invalid configuration (also ValueError).
    """
    if config is None:
        cfg = preset_config(preset, n_points=n_points)
        used_preset: str | None = preset
    else:
        if not isinstance(config, SynthConfig):
            raise ConfigError(f"config must be a SynthConfig, found {type(config).__name__}")
        cfg = config if n_points is None else replace(config, n_points=int(n_points))
        used_preset = None
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, found {seed!r}")
    run = simulate(cfg, int(seed))
    ret = run.returns
    scan_t = np.arange(int(np.ceil(run.route.duration_s * cfg.scan_rate_hz))) / cfg.scan_rate_hz
    pos, quat = run.errors.estimated_poses(scan_t, run.route)
    return PointMap(
        points_xyz=run.map_xyz,
        times_s=ret.times_s,
        fields={"label": run.labels.astype(np.uint8), "surface": ret.surface.astype(np.int32),
                "scan": ret.scan.astype(np.int32)},
        source=f"synth:{used_preset or 'custom'}:{int(seed)}",
        time_field="time",
        time_unit="s",
        trajectory=Trajectory(times_s=scan_t, positions_xyz=pos, quats_xyzw=quat),
        metadata=_metadata(run, used_preset),
    )
