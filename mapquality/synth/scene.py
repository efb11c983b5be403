"""The static urban scene as a triangle mesh, plus the moving objects.

The town is a grid of ``blocks_x x blocks_y`` blocks with streets around and between them, and a ring
of buildings facing the outer streets. Every block is a raised plinth (pavement, with kerbs) carrying
a few buildings. Facades are broken into many planes, as real ones are: corner pillars, bays between
pillars (often recessed), windows and doors cut into the bays and recessed, with their reveals. One
street segment is spanned by a bridge building (an archway the vehicle drives through). Trees
(foliage blobs of small random triangles), railings (thin bars) and moving cars and people are
non-planar clutter.

Surface ids: every planar scene polygon gets its own id (a bay wall, a pillar face, a window's back
plane, each reveal, a kerb face, the road). Coplanar pieces that are connected (the wall pieces around
the windows of one bay) share one id. Clutter (foliage, trunks, railings, moving objects) has id -1.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np

from mapquality.synth.config import SynthConfig

logger = logging.getLogger(__name__)

#: Kinds of triangles, for statistics (``SceneMesh.tri_kind``).
KINDS: dict[int, str] = {
    0: "ground", 1: "kerb", 2: "facade", 3: "window", 4: "archway", 5: "foliage", 6: "trunk",
    7: "railing",
}
_UP = np.array([0.0, 0.0, 1.0])


@dataclass
class SceneMesh:
    """The static scene.

    Attributes:
        vertices: (V, 3) float64 metres, true world frame.
        triangles: (T, 3) int32 vertex indices.
        tri_surface: (T,) int32 true plane id per triangle, -1 = non-planar clutter.
        tri_kind: (T,) uint8 kind code per triangle (see :data:`KINDS`).
        n_surfaces: number of plane ids (ids are 0..n_surfaces-1).
        street_x, street_y: street centre lines (x = const, resp. y = const), metres.
        extent_min, extent_max: (2,) float64 XY extent of the streets, metres.
        pavements: (K, 4) float64 pavement centre-line segments ``x0, y0, x1, y1`` (people walk there).
        archway: (4,) float64 ``x0, y0, x1, y1`` footprint of the bridge building, or None.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    tri_surface: np.ndarray
    tri_kind: np.ndarray
    n_surfaces: int
    street_x: np.ndarray
    street_y: np.ndarray
    extent_min: np.ndarray
    extent_max: np.ndarray
    pavements: np.ndarray
    archway: np.ndarray | None = None


@dataclass
class MovingBox:
    """A moving object made of axis-aligned boxes that shuttles along a straight segment.

    Attributes:
        boxes_lo, boxes_hi: (B, 3) float64 box corners in the object frame (x = along travel).
        start_xy: (2,) float64 segment start, metres; axis: 0 = travels along x, 1 = along y.
        length_m: segment length, metres; speed_mps: speed; phase_m: position at t = 0 along it.
        z0: base height (road or pavement), metres.
        kind: ``"car"`` or ``"person"``.
    """

    boxes_lo: np.ndarray
    boxes_hi: np.ndarray
    start_xy: np.ndarray
    axis: int
    length_m: float
    speed_mps: float
    phase_m: float
    z0: float
    kind: str

    def offset_at(self, times_s: np.ndarray) -> np.ndarray:
        """(N, 3) float64 world position of the object frame's origin at each time (ping-pong)."""
        s = np.mod(self.phase_m + self.speed_mps * np.asarray(times_s, dtype=np.float64),
                   2.0 * self.length_m)
        s = np.where(s > self.length_m, 2.0 * self.length_m - s, s)
        out = np.empty((s.shape[0], 3))
        out[:, 0] = self.start_xy[0]
        out[:, 1] = self.start_xy[1]
        out[:, self.axis] += s
        out[:, 2] = self.z0
        return out

    def world_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Box corners (B, 3) with the object's local x mapped onto its travel axis."""
        lo, hi = self.boxes_lo.copy(), self.boxes_hi.copy()
        if self.axis == 1:
            lo = lo[:, [1, 0, 2]]
            hi = hi[:, [1, 0, 2]]
        return lo, hi


@dataclass
class _Builder:
    verts: list[np.ndarray] = field(default_factory=list)
    tris: list[np.ndarray] = field(default_factory=list)
    surf: list[np.ndarray] = field(default_factory=list)
    kind: list[np.ndarray] = field(default_factory=list)
    n_verts: int = 0
    n_surfaces: int = 0

    def new_surface(self) -> int:
        self.n_surfaces += 1
        return self.n_surfaces - 1

    def quad(self, p0: np.ndarray, u: np.ndarray, v: np.ndarray, surface: int, kind: int) -> None:
        """Rectangle with corners p0, p0+u, p0+u+v, p0+v (degenerate ones are skipped)."""
        if np.linalg.norm(np.cross(u, v)) < 1e-8:
            return
        self.verts.append(np.stack([p0, p0 + u, p0 + u + v, p0 + v]))
        b = self.n_verts
        self.tris.append(np.array([[b, b + 1, b + 2], [b, b + 2, b + 3]], dtype=np.int64))
        self.surf.append(np.full(2, surface, dtype=np.int32))
        self.kind.append(np.full(2, kind, dtype=np.uint8))
        self.n_verts += 4

    def box(self, lo: np.ndarray, hi: np.ndarray, kind: int, *, planar: bool = False) -> None:
        """Axis-aligned box; its faces get their own surface ids when ``planar`` else -1."""
        lo = np.asarray(lo, dtype=np.float64)
        d = np.asarray(hi, dtype=np.float64) - lo
        ex, ey, ez = np.diag(d)
        for p0, u, v in (
            (lo, ex, ey), (lo + ez, ex, ey), (lo, ex, ez), (lo + ey, ex, ez), (lo, ey, ez),
            (lo + ex, ey, ez),
        ):
            self.quad(p0, u, v, self.new_surface() if planar else -1, kind)

    def soup(self, tri_xyz: np.ndarray, kind: int) -> None:
        """(K, 3, 3) free triangles (clutter, surface -1)."""
        k = tri_xyz.shape[0]
        self.verts.append(tri_xyz.reshape(-1, 3))
        self.tris.append(self.n_verts + np.arange(3 * k, dtype=np.int64).reshape(k, 3))
        self.surf.append(np.full(k, -1, dtype=np.int32))
        self.kind.append(np.full(k, kind, dtype=np.uint8))
        self.n_verts += 3 * k


# --------------------------------------------------------------------------------------- facades
def _facade(b: _Builder, origin: np.ndarray, a: np.ndarray, n: np.ndarray, width: float,
            height: float, cfg: SynthConfig, rng: np.random.Generator) -> None:
    """One facade: corner pillars, bays (maybe recessed) with windows/doors, pillars between."""

    def pt(u: float, v: float, w: float) -> np.ndarray:
        return origin + u * a + v * _UP + w * n

    if width < 1.0:
        return
    corner = float(rng.uniform(0.5, 0.9)) if width > 4.0 else width / 2.0
    pillar = float(rng.uniform(0.35, 0.7))
    inner = width - 2.0 * corner
    bw_mean = float(rng.uniform(*cfg.bay_width_m))
    n_bays = int(max(0, np.floor((inner + pillar) / (bw_mean + pillar)))) if inner > 1.5 else 0
    # segments: (u0, u1, depth, is_bay)
    segs: list[tuple[float, float, float, bool]] = [(0.0, corner, 0.0, False)]
    recess = float(rng.uniform(0.15, 0.6)) if rng.random() < 0.75 else 0.0
    if n_bays >= 1:
        bay_w = (inner - (n_bays - 1) * pillar) / n_bays
        u = corner
        for k in range(n_bays):
            segs.append((u, u + bay_w, -recess, True))
            u += bay_w
            if k < n_bays - 1:
                segs.append((u, u + pillar, 0.0, False))
                u += pillar
    elif inner > 0:
        segs.append((corner, width - corner, 0.0, False))
    segs.append((width - corner, width, 0.0, False))

    flat_id = b.new_surface() if recess == 0.0 else -1
    n_floors = max(1, int(height // cfg.floor_height_m))
    fh = cfg.floor_height_m
    win_frac = float(rng.uniform(0.4, 0.7))
    win_h = float(rng.uniform(1.3, 1.8))
    win_d = float(rng.uniform(0.12, 0.3))
    shopfront = rng.random() < 0.35
    for i, (u0, u1, w, is_bay) in enumerate(segs):
        sid = flat_id if flat_id >= 0 else b.new_surface()
        holes: list[tuple[float, float, float, float, float]] = []  # wa, wb, v0, v1, depth
        if is_bay:
            bw = u1 - u0
            ww = win_frac * bw
            for f in range(n_floors):
                v0 = f * fh + 0.9
                v1 = v0 + win_h
                if v1 > height - 0.4:
                    break
                if f == 0 and rng.random() < 0.3:  # a door
                    dw = min(bw - 0.4, float(rng.uniform(1.1, 1.8)))
                    c = u0 + bw / 2.0
                    holes.append((c - dw / 2, c + dw / 2, 0.0, 2.3, float(rng.uniform(0.3, 0.6))))
                elif f == 0 and shopfront:
                    holes.append((u0 + 0.25, u1 - 0.25, 0.4, min(fh - 0.3, 3.0), win_d))
                else:
                    c = u0 + bw / 2.0
                    holes.append((c - ww / 2, c + ww / 2, v0, v1, win_d))
        _wall_with_holes(b, pt, u0, u1, w, height, holes, sid)
        if i + 1 < len(segs) and segs[i + 1][2] != w:  # step between depths
            w2 = segs[i + 1][2]
            b.quad(pt(u1, 0.0, min(w, w2)), (abs(w2 - w)) * n, height * _UP, b.new_surface(), 2)


def _wall_with_holes(b: _Builder, pt, u0: float, u1: float, w: float, height: float,
                     holes: list[tuple[float, float, float, float, float]], sid: int) -> None:
    """Wall rectangle [u0, u1] x [0, height] at depth w minus recessed rectangular holes."""
    a_vec = pt(1.0, 0.0, 0.0) - pt(0.0, 0.0, 0.0)
    n_vec = pt(0.0, 0.0, 1.0) - pt(0.0, 0.0, 0.0)
    breaks = sorted({u0, u1, *[h[0] for h in holes], *[h[1] for h in holes]})
    for ua, ub in pairwise(breaks):
        cut = sorted((h[2], h[3]) for h in holes if h[0] <= ua + 1e-9 and h[1] >= ub - 1e-9)
        v = 0.0
        for v0, v1 in [*cut, (height, height)]:
            if v0 > v + 1e-9:
                b.quad(pt(ua, v, w), (ub - ua) * a_vec, (v0 - v) * _UP, sid, 2)
            v = max(v, v1)
    for wa, wb, v0, v1, d in holes:
        back = w - d
        b.quad(pt(wa, v0, back), (wb - wa) * a_vec, (v1 - v0) * _UP, b.new_surface(), 3)
        b.quad(pt(wa, v0, back), d * n_vec, (v1 - v0) * _UP, b.new_surface(), 3)  # left reveal
        b.quad(pt(wb, v0, back), d * n_vec, (v1 - v0) * _UP, b.new_surface(), 3)  # right reveal
        if v0 > 0.0:
            b.quad(pt(wa, v0, back), (wb - wa) * a_vec, d * n_vec, b.new_surface(), 3)  # sill
        b.quad(pt(wa, v1, back), (wb - wa) * a_vec, d * n_vec, b.new_surface(), 3)  # lintel


def _building(b: _Builder, x0: float, y0: float, x1: float, y1: float, z0: float, height: float,
              cfg: SynthConfig, rng: np.random.Generator) -> None:
    """Four facades of a box building (counter-clockwise, outward normals)."""
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    for k in range(4):
        p = np.array([*corners[k], z0])
        q = np.array([*corners[(k + 1) % 4], z0])
        along = q - p
        width = float(np.linalg.norm(along))
        a = along / width
        n = np.array([a[1], -a[0], 0.0])  # right of the counter-clockwise direction = outward
        _facade(b, p, a, n, width, height, cfg, rng)


def _block(b: _Builder, x0: float, y0: float, x1: float, y1: float, cfg: SynthConfig,
           rng: np.random.Generator) -> None:
    """Raised plinth (pavement top + 4 kerb faces) and 1..6 buildings on it."""
    kh = cfg.kerb_height_m
    b.quad(np.array([x0, y0, kh]), np.array([x1 - x0, 0, 0.0]), np.array([0, y1 - y0, 0.0]),
           b.new_surface(), 0)
    if kh > 0:
        for p0, u in (((x0, y0), (x1 - x0, 0)), ((x0, y1), (x1 - x0, 0)), ((x0, y0), (0, y1 - y0)),
                      ((x1, y0), (0, y1 - y0))):
            b.quad(np.array([*p0, 0.0]), np.array([*u, 0.0]), kh * _UP, b.new_surface(), 1)
    pw = cfg.pavement_width_m
    bx0, by0, bx1, by1 = x0 + pw, y0 + pw, x1 - pw, y1 - pw
    for xa, xb in _split(bx0, bx1, rng):
        for ya, yb in _split(by0, by1, rng):
            h = float(rng.uniform(*cfg.building_height_m))
            _building(b, xa, ya, xb, yb, kh, h, cfg, rng)


def _split(a0: float, a1: float, rng: np.random.Generator) -> list[tuple[float, float]]:
    """Split [a0, a1] into 1-3 building spans, sometimes with an alley between them."""
    length = a1 - a0
    n = 1 if length < 14.0 else int(rng.integers(1, 3 if length < 30.0 else 4))
    cuts = np.sort(rng.uniform(0.3, 0.7, size=n - 1)) if n > 1 else np.zeros(0)
    if n == 3:
        cuts = np.array([rng.uniform(0.25, 0.4), rng.uniform(0.6, 0.75)])
    edges = [a0, *(a0 + c * length for c in cuts), a1]
    spans = []
    for s0, s1 in pairwise(edges):
        gap = float(rng.uniform(1.5, 3.0)) if rng.random() < 0.4 else 0.0
        spans.append((s0 + (gap / 2 if s0 > a0 else 0.0), s1 - (gap / 2 if s1 < a1 else 0.0)))
    return spans


# --------------------------------------------------------------------------------------- clutter
def _tree(b: _Builder, x: float, y: float, z0: float, rng: np.random.Generator) -> None:
    trunk_h = float(rng.uniform(2.0, 3.2))
    b.box(np.array([x - 0.15, y - 0.15, z0]), np.array([x + 0.15, y + 0.15, z0 + trunk_h]), 6)
    radius = float(rng.uniform(1.5, 2.8))
    k = int(rng.integers(250, 450))
    centre = np.array([x, y, z0 + trunk_h + radius * 0.9])
    d = rng.normal(size=(k, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = centre + d * (radius * rng.random(k) ** (1 / 3))[:, None] * np.array([1.0, 1.0, 0.8])
    tri = c[:, None, :] + rng.normal(scale=0.18, size=(k, 3, 3))
    b.soup(tri, 5)


def _railing(b: _Builder, p: np.ndarray, a: np.ndarray, length: float, z0: float) -> None:
    n_posts = max(2, int(length // 1.2) + 1)
    s = np.linspace(0.0, length, n_posts)
    for si in s:
        c = p + si * a
        b.box(np.array([c[0] - 0.03, c[1] - 0.03, z0]), np.array([c[0] + 0.03, c[1] + 0.03, z0 + 1.0]), 7)
    q = p + length * a
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    for zr in (0.5, 0.97):
        b.box(np.array([lo[0] - 0.025, lo[1] - 0.025, z0 + zr]),
              np.array([hi[0] + 0.025, hi[1] + 0.025, z0 + zr + 0.05]), 7)


def build_scene(cfg: SynthConfig, rng: np.random.Generator) -> tuple[SceneMesh, list[MovingBox]]:
    """Build the town for ``cfg``.

    Args:
        cfg: the generator configuration (scene part).
        rng: the only source of randomness.

    Returns:
        The static mesh and the moving objects.
    """
    b = _Builder()
    sw, bs, pw, kh = cfg.street_width_m, cfg.block_size_m, cfg.pavement_width_m, cfg.kerb_height_m
    pitch = bs + sw
    street_x = np.arange(cfg.blocks_x + 1) * pitch
    street_y = np.arange(cfg.blocks_y + 1) * pitch
    xmax, ymax = float(street_x[-1]), float(street_y[-1])
    ring = 16.0
    lo = np.array([-sw / 2 - ring, -sw / 2 - ring])
    hi = np.array([xmax + sw / 2 + ring, ymax + sw / 2 + ring])
    road = b.new_surface()
    b.quad(np.array([lo[0] - 30, lo[1] - 30, 0.0]), np.array([hi[0] - lo[0] + 60, 0, 0.0]),
           np.array([0, hi[1] - lo[1] + 60, 0.0]), road, 0)

    blocks: list[tuple[float, float, float, float]] = []
    for i in range(cfg.blocks_x):
        for j in range(cfg.blocks_y):
            blocks.append((street_x[i] + sw / 2, street_y[j] + sw / 2,
                           street_x[i + 1] - sw / 2, street_y[j + 1] - sw / 2))
    for x0, y0, x1, y1 in blocks:
        _block(b, x0, y0, x1, y1, cfg, rng)
    # ring of blocks facing the outer streets (so outer streets have buildings on both sides)
    ring_blocks = [
        (lo[0], lo[1], -sw / 2, hi[1]), (xmax + sw / 2, lo[1], hi[0], hi[1]),
        (-sw / 2 + 0.0, lo[1], xmax + sw / 2, -sw / 2), (-sw / 2, ymax + sw / 2, xmax + sw / 2, hi[1]),
    ]
    for x0, y0, x1, y1 in ring_blocks:
        _block(b, x0, y0, x1, y1, cfg, rng)

    # pavement centre lines around each inner block (people walk, trees and railings stand there)
    pav = []
    for x0, y0, x1, y1 in blocks:
        m = pw / 2
        pav += [(x0 + m, y0 + m, x1 - m, y0 + m), (x1 - m, y0 + m, x1 - m, y1 - m),
                (x0 + m, y1 - m, x1 - m, y1 - m), (x0 + m, y0 + m, x0 + m, y1 - m)]
    pavements = np.array(pav, dtype=np.float64)
    for x0, y0, x1, y1 in blocks:
        for _ in range(cfg.trees_per_block):
            side = int(rng.integers(4))
            s = float(rng.uniform(3.0, bs - 3.0))
            off = 1.0  # from the kerb
            x, y = [(x0 + s, y0 + off), (x1 - off, y0 + s), (x0 + s, y1 - off), (x0 + off, y0 + s)][side]
            _tree(b, x, y, kh, rng)
        for _ in range(cfg.railings_per_block):
            side = int(rng.integers(4))
            length = float(rng.uniform(8.0, min(20.0, bs - 8.0)))
            s = float(rng.uniform(4.0, bs - 4.0 - length))
            off = 0.4
            p, a = [((x0 + s, y0 + off), (1, 0)), ((x1 - off, y0 + s), (0, 1)),
                    ((x0 + s, y1 - off), (1, 0)), ((x0 + off, y0 + s), (0, 1))][side]
            _railing(b, np.array([*p, 0.0]), np.array([*a, 0.0]), length, kh)

    arch = None
    if cfg.archway and (cfg.blocks_x > 1 or cfg.blocks_y > 1):
        # a bridge building over an inner street segment, between two blocks
        if cfg.blocks_x > 1:
            i = int(rng.integers(1, cfg.blocks_x))
            j = int(rng.integers(cfg.blocks_y))
            cx = float(street_x[i])
            cy = float(street_y[j] + pitch / 2 + rng.uniform(-bs / 4, bs / 4))
            fx0, fx1 = cx - sw / 2 - pw, cx + sw / 2 + pw
            fy0, fy1 = cy - 4.0, cy + 4.0
        else:
            j = int(rng.integers(1, cfg.blocks_y))
            cy = float(street_y[j])
            cx = float(street_x[0] + pitch / 2)
            fx0, fx1 = cx - 4.0, cx + 4.0
            fy0, fy1 = cy - sw / 2 - pw, cy + sw / 2 + pw
        z0, z1 = 4.5, float(rng.uniform(9.0, 14.0))
        sid = [b.new_surface() for _ in range(5)]
        b.quad(np.array([fx0, fy0, z0]), np.array([fx1 - fx0, 0, 0.0]), np.array([0, fy1 - fy0, 0.0]), sid[0], 4)
        b.quad(np.array([fx0, fy0, z0]), np.array([fx1 - fx0, 0, 0.0]), (z1 - z0) * _UP, sid[1], 4)
        b.quad(np.array([fx0, fy1, z0]), np.array([fx1 - fx0, 0, 0.0]), (z1 - z0) * _UP, sid[2], 4)
        b.quad(np.array([fx0, fy0, z0]), np.array([0, fy1 - fy0, 0.0]), (z1 - z0) * _UP, sid[3], 4)
        b.quad(np.array([fx1, fy0, z0]), np.array([0, fy1 - fy0, 0.0]), (z1 - z0) * _UP, sid[4], 4)
        arch = np.array([fx0, fy0, fx1, fy1])

    movers: list[MovingBox] = []
    for _ in range(cfg.n_cars):
        axis = int(rng.integers(2))
        lines = street_x if axis == 1 else street_y
        c = float(lines[int(rng.integers(lines.shape[0]))]) + float(rng.choice([-2.2, 2.2]))
        length = (ymax if axis == 1 else xmax) + sw
        start = np.array([c, -sw / 2]) if axis == 1 else np.array([-sw / 2, c])
        body_l, body_w = float(rng.uniform(3.8, 4.8)), float(rng.uniform(1.7, 1.9))
        lo_b = np.array([[-body_l / 2, -body_w / 2, 0.25], [-body_l / 4, -body_w / 2 + 0.1, 1.0]])
        hi_b = np.array([[body_l / 2, body_w / 2, 1.0], [body_l / 4, body_w / 2 - 0.1, 1.5]])
        movers.append(MovingBox(lo_b, hi_b, start, axis, float(length), float(rng.uniform(4.0, 10.0)),
                                float(rng.uniform(0, 2 * length)), 0.0, "car"))
    for _ in range(cfg.n_people):
        if pavements.shape[0] == 0:
            break
        x0, y0, x1, y1 = pavements[int(rng.integers(pavements.shape[0]))]
        axis = 0 if abs(x1 - x0) > abs(y1 - y0) else 1
        length = float(max(abs(x1 - x0), abs(y1 - y0)))
        lo_b = np.array([[-0.2, -0.25, 0.0]])
        hi_b = np.array([[0.2, 0.25, float(rng.uniform(1.55, 1.9))]])
        movers.append(MovingBox(lo_b, hi_b, np.array([min(x0, x1), min(y0, y1)]), axis, length,
                                float(rng.uniform(0.8, 1.6)), float(rng.uniform(0, 2 * length)), kh,
                                "person"))

    mesh = SceneMesh(
        vertices=np.concatenate(b.verts).astype(np.float64),
        triangles=np.concatenate(b.tris).astype(np.int32),
        tri_surface=np.concatenate(b.surf),
        tri_kind=np.concatenate(b.kind),
        n_surfaces=b.n_surfaces,
        street_x=street_x.astype(np.float64),
        street_y=street_y.astype(np.float64),
        extent_min=np.array([-sw / 2, -sw / 2]),
        extent_max=np.array([xmax + sw / 2, ymax + sw / 2]),
        pavements=pavements,
        archway=arch,
    )
    logger.debug("scene: %d triangles, %d surfaces, %d movers", mesh.triangles.shape[0],
                 mesh.n_surfaces, len(movers))
    return mesh, movers
