"""A spinning 3D laser scanner simulated by ray casting (open3d ``RaycastingScene``).

The scanner has ``n_beams`` beams evenly spread over ``fov_deg`` and turns ``scan_rate_hz`` times a
second; one turn is one scan. A ray's time is ``scan start + azimuth / 360 deg * period`` and it leaves
the TRUE sensor pose at that time (the vehicle moves during a turn). Each scan casts a random subset
of its beam x azimuth pattern (uniform random subsampling of a dense scan, which keeps the coverage
of every surface); ``synthesize`` casts ``oversample`` times the point budget and voxel-filters the
map down to it (:func:`mapquality.synth.generate.voxel_pick`). Returns closer than ``min_range_m``, further
than ``max_range_m`` or more grazing than ``max_incidence_deg`` are dropped; the range gets Gaussian
noise of ``noise_sigma_m``. Moving objects (axis-aligned boxes shuttling along streets) are intersected
analytically at each ray's own time.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from mapquality.synth.config import SynthConfig
from mapquality.synth.route import Route
from mapquality.synth.scene import MovingBox, SceneMesh

logger = logging.getLogger(__name__)

#: ``kind`` code of returns from moving objects (static kinds are in scene.KINDS).
KIND_MOVING = 8
_CHUNK = 1_000_000


@dataclass
class Returns:
    """Valid laser returns, sorted by time.

    Attributes:
        xyz: (N, 3) float64 metres, true frame, range noise included.
        times_s: (N,) float64 seconds.
        scan: (N,) int32 scan index (scan k starts at k / scan_rate_hz).
        sensor_xyz: (N, 3) float64 true sensor position at each return's time.
        surface: (N,) int32 true plane id, -1 = clutter or moving object.
        triangle: (N,) int64 hit triangle, -1 = moving object.
        kind: (N,) uint8 kind code (scene.KINDS, or KIND_MOVING).
        rays_cast: number of rays cast for these returns.
    """

    xyz: np.ndarray
    times_s: np.ndarray
    scan: np.ndarray
    sensor_xyz: np.ndarray
    surface: np.ndarray
    triangle: np.ndarray
    kind: np.ndarray
    rays_cast: int


class Scanner:
    """Casts scanner rays into a scene (static mesh + moving boxes)."""

    def __init__(self, mesh: SceneMesh, movers: list[MovingBox], route: Route, cfg: SynthConfig):
        self.mesh, self.movers, self.route, self.cfg = mesh, movers, route, cfg
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)),
        )
        self.n_scans = max(1, int(np.floor(route.duration_s * cfg.scan_rate_hz)))
        self._rough: np.ndarray | None = None  # each surface's texture sigma, drawn at the first cast
        lo, hi = cfg.fov_deg
        self._elev = np.radians(np.linspace(lo, hi, cfg.n_beams) if cfg.n_beams > 1 else [0.5 * (lo + hi)])

    def _rays(self, n_rays: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        per = max(1, int(np.ceil(n_rays / self.n_scans)))
        scan = np.repeat(np.arange(self.n_scans, dtype=np.int32), per)
        az = rng.uniform(0.0, 2.0 * np.pi, size=scan.shape[0])
        el = self._elev[rng.integers(self._elev.shape[0], size=scan.shape[0])]
        t = (scan + az / (2.0 * np.pi)) / self.cfg.scan_rate_hz
        origin, yaw = self.route.pose_at(t)
        heading = yaw + az
        ce = np.cos(el)
        direction = np.column_stack([ce * np.cos(heading), ce * np.sin(heading), np.sin(el)])
        return scan, t, origin, direction

    def _cast_static(self, origin: np.ndarray, direction: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t_hit = np.empty(origin.shape[0], dtype=np.float64)
        prim = np.empty(origin.shape[0], dtype=np.int64)
        cosang = np.empty(origin.shape[0], dtype=np.float64)
        for a in range(0, origin.shape[0], _CHUNK):
            b = min(a + _CHUNK, origin.shape[0])
            rays = np.hstack([origin[a:b], direction[a:b]]).astype(np.float32)
            ans = self._scene.cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays)))
            th = ans["t_hit"].numpy().astype(np.float64)
            pid = ans["primitive_ids"].numpy().astype(np.int64)
            nrm = ans["primitive_normals"].numpy().astype(np.float64)
            miss = ~np.isfinite(th)
            pid[miss] = -1
            t_hit[a:b] = th
            prim[a:b] = pid
            cosang[a:b] = np.abs(np.einsum("ij,ij->i", nrm, direction[a:b]))
        return t_hit, prim, cosang

    def _cast_movers(self, scan: np.ndarray, times: np.ndarray, origin: np.ndarray,
                     direction: np.ndarray) -> np.ndarray:
        """(N,) float64 distance to the nearest moving object along each ray (inf = none)."""
        best = np.full(origin.shape[0], np.inf)
        scan_t = (np.arange(self.n_scans) + 0.5) / self.cfg.scan_rate_hz
        scan_pos, _ = self.route.pose_at(scan_t)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / direction
        for mv in self.movers:
            near = np.linalg.norm(mv.offset_at(scan_t)[:, :2] - scan_pos[:, :2], axis=1)
            near_scan = near < self.cfg.max_range_m + 10.0 + self.cfg.speed_mps
            idx = np.flatnonzero(near_scan[scan])
            if idx.size == 0:
                continue
            off = mv.offset_at(times[idx])
            o = origin[idx] - off
            lo_all, hi_all = mv.world_boxes()
            for lo, hi in zip(lo_all, hi_all):
                with np.errstate(invalid="ignore"):
                    t1 = (lo - o) * inv[idx]
                    t2 = (hi - o) * inv[idx]
                tmin = np.nanmax(np.minimum(t1, t2), axis=1)
                tmax = np.nanmin(np.maximum(t1, t2), axis=1)
                hit = (tmax >= tmin) & (tmin > 0)
                cand = np.where(hit, tmin, np.inf)
                best[idx] = np.minimum(best[idx], cand)
        return best

    def _roughness(self, rng: np.random.Generator, lo: float, hi: float) -> np.ndarray:
        """(S,) float64 the texture sigma of every surface, drawn once per scanner."""
        if self._rough is None:
            self._rough = rng.uniform(lo, hi, size=max(self.mesh.n_surfaces, 1))
        return self._rough

    def cast(self, n_rays: int, rng: np.random.Generator) -> Returns:
        """Cast about ``n_rays`` rays, spread evenly over all scans, and keep the valid returns."""
        cfg = self.cfg
        scan, t, origin, direction = self._rays(n_rays, rng)
        t_static, prim, cosang = self._cast_static(origin, direction)
        t_move = self._cast_movers(scan, t, origin, direction) if self.movers else np.full(t.shape, np.inf)
        moving = t_move < t_static
        t_hit = np.where(moving, t_move, t_static)
        ok = np.isfinite(t_hit) & (t_hit > cfg.min_range_m) & (t_hit < cfg.max_range_m)
        ok &= moving | (cosang >= np.cos(np.radians(cfg.max_incidence_deg)))
        rng_noise: np.ndarray = np.zeros(t_hit.shape[0])
        if cfg.noise_sigma_m > 0:
            rng_noise = np.asarray(rng.normal(scale=cfg.noise_sigma_m, size=t_hit.shape[0]))
        idx = np.flatnonzero(ok)
        tri = np.where(moving[idx], -1, prim[idx])
        surface = np.where(tri >= 0, self.mesh.tri_surface[np.maximum(tri, 0)], -1).astype(np.int32)
        r = t_hit[idx] + rng_noise[idx]
        lo_r, hi_r = cfg.surface_roughness_m
        if hi_r > 0 and surface.size:
            # texture (gravel, grass, tiles): each surface its own roughness, along the beam
            rough = self._roughness(rng, lo_r, hi_r)
            r = r + rng.normal(size=r.shape[0]) * np.where(surface >= 0, rough[np.maximum(surface, 0)], 0.0)
        xyz = origin[idx] + r[:, None] * direction[idx]
        kind = np.where(tri >= 0, self.mesh.tri_kind[np.maximum(tri, 0)], KIND_MOVING).astype(np.uint8)
        order = np.argsort(t[idx], kind="stable")
        return Returns(
            xyz=xyz[order], times_s=t[idx][order], scan=scan[idx][order],
            sensor_xyz=origin[idx][order], surface=surface[order], triangle=tri[order],
            kind=kind[order], rays_cast=int(t.shape[0]),
        )
