"""The vehicle's true path: loops around the blocks that cover every street and revisit some.

The route is a walk on the street grid (nodes = intersections), the shortest of several random ones.
Each prefers streets not yet driven,
never turns back on the street it came from unless it must, and when every street has been driven
it drives ``revisit_edges`` more streets, each time the one first driven longest ago, so that they
are seen again minutes after the first time (that is where a missed loop closure shows). The vehicle keeps to the right-hand lane, rounds
corners (the centre line is smoothed over ~10 m) and drives at constant speed.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from mapquality.synth.config import SynthConfig

_STEP_M = 0.25  # polyline sampling, metres


@dataclass
class Route:
    """True vehicle path.

    Attributes:
        arc_m: (M,) float64 arc length of the samples, metres, increasing from 0.
        xy: (M, 2) float64 path samples (true frame), metres.
        yaw: (M,) float64 heading (unwrapped), radians.
        speed_mps: constant speed, m/s.
        sensor_height_m: sensor height above the road, metres.
        nodes: the visited intersections (i, j) in order.
        region_b_start_s: time the route leaves region A (see :func:`plan_nodes`), seconds.
    """

    arc_m: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    speed_mps: float
    sensor_height_m: float
    nodes: list[tuple[int, int]]
    region_b_start_s: float = 0.0

    @property
    def length_m(self) -> float:
        return float(self.arc_m[-1])

    @property
    def duration_s(self) -> float:
        return self.length_m / self.speed_mps

    def pose_at(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True sensor position (N, 3) metres and yaw (N,) radians at the given times (s)."""
        s = np.clip(np.asarray(times_s, dtype=np.float64) * self.speed_mps, 0.0, self.length_m)
        xyz = np.empty((s.shape[0], 3))
        xyz[:, 0] = np.interp(s, self.arc_m, self.xy[:, 0])
        xyz[:, 1] = np.interp(s, self.arc_m, self.xy[:, 1])
        xyz[:, 2] = self.sensor_height_m
        return xyz, np.interp(s, self.arc_m, self.yaw)


def _neighbours(node: tuple[int, int], nx: int, ny: int) -> list[tuple[int, int]]:
    i, j = node
    out = [(i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)]
    return [(a, b) for a, b in out if 0 <= a <= nx and 0 <= b <= ny]


def _edge(a: tuple[int, int], b: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    return (a, b) if a <= b else (b, a)


def _bfs(start: tuple[int, int], prev: tuple[int, int] | None, goal, nx: int, ny: int
         ) -> list[tuple[int, int]]:
    """Shortest node path from ``start`` to the first node satisfying ``goal`` (no U-turn first)."""
    parent: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
    queue = deque([start])
    while queue:
        n = queue.popleft()
        if n != start and goal(n):
            path = [n]
            while parent[path[-1]] is not None:
                path.append(parent[path[-1]])  # type: ignore[arg-type]
            return path[::-1][1:]
        for m in _neighbours(n, nx, ny):
            if n == start and m == prev and len(_neighbours(n, nx, ny)) > 1:
                continue
            if m not in parent:
                parent[m] = n
                queue.append(m)
    return []


def _walk(edges: set, start: tuple[int, int], prev: tuple[int, int] | None, nx: int, ny: int,
          rng: np.random.Generator) -> list[tuple[int, int]]:
    """A random walk from ``start`` that drives every street in ``edges`` at least once.

    Returns the nodes after ``start``. Streets not in ``edges`` may be used to get around.
    """
    todo = set(edges)
    nodes = [start]
    while todo:
        cur = nodes[-1]
        options = [m for m in _neighbours(cur, nx, ny) if _edge(cur, m) in todo and m != prev]
        if not options:
            options = [m for m in _neighbours(cur, nx, ny) if _edge(cur, m) in todo]
        if options:
            path = [options[int(rng.integers(len(options)))]]
        else:
            path = _bfs(cur, prev, lambda n: any(_edge(n, m) in todo for m in _neighbours(n, nx, ny)),
                        nx, ny)
        for n in path:
            todo.discard(_edge(nodes[-1], n))
            prev = nodes[-1]
            nodes.append(n)
    return nodes[1:]


def _best_walk(edges: set, start: tuple[int, int], prev: tuple[int, int] | None, nx: int, ny: int,
               rng: np.random.Generator, n_tries: int) -> list[tuple[int, int]]:
    walks = [_walk(edges, start, prev, nx, ny, rng) for _ in range(n_tries)]
    return walks[int(np.argmin([len(w) for w in walks]))]


def plan_nodes(cfg: SynthConfig, rng: np.random.Generator, n_tries: int = 40
               ) -> tuple[list[tuple[int, int]], int]:
    """Intersections visited, in order, and the index of the node where region B starts.

    Region A is the western part of the grid (node columns ``0 .. blocks_x // 2``; the southern part
    when the grid is one block wide), region B the rest. The walk covers A ``region_a_laps`` times
    (each the shortest of ``n_tries`` random covering walks), then B, then drives back into A and drives ``revisit_edges``
    streets of A again, each time the one first driven longest ago.
    """
    nx, ny = cfg.blocks_x, cfg.blocks_y
    all_edges = {_edge(a, b) for i in range(nx + 1) for j in range(ny + 1)
                 for a in [(i, j)] for b in _neighbours(a, nx, ny)}
    if nx > 1:
        in_a = lambda n: n[0] <= nx // 2
    elif ny > 1:
        in_a = lambda n: n[1] <= ny // 2
    else:
        in_a = lambda n: True
    edges_a = {e for e in all_edges if in_a(e[0]) and in_a(e[1])}
    edges_b = all_edges - edges_a
    nodes = [(0, 0)]
    for _ in range(cfg.region_a_laps):
        nodes += _best_walk(edges_a, nodes[-1], nodes[-2] if len(nodes) > 1 else None, nx, ny, rng,
                            n_tries)
    split = len(nodes) - 1
    if edges_b:
        nodes += _best_walk(edges_b, nodes[-1], nodes[-2], nx, ny, rng, n_tries)
        nodes += _bfs(nodes[-1], nodes[-2], lambda n: in_a(n) and any(
            _edge(n, m) in edges_a for m in _neighbours(n, nx, ny)), nx, ny)
    first_visit: dict = {}
    for k in range(len(nodes) - 1):
        first_visit.setdefault(_edge(nodes[k], nodes[k + 1]), k)
    for _ in range(cfg.revisit_edges):  # drive again the streets first driven longest ago
        cur, prev = nodes[-1], nodes[-2] if len(nodes) > 1 else None
        opts = [m for m in _neighbours(cur, nx, ny) if m != prev] or _neighbours(cur, nx, ny)
        nodes.append(min(opts, key=lambda m: first_visit.get(_edge(cur, m), -1)))
    return nodes, split


def build_route(cfg: SynthConfig, street_x: np.ndarray, street_y: np.ndarray,
                rng: np.random.Generator) -> Route:
    """The true path for ``cfg`` over the street grid (centre lines ``street_x``, ``street_y``)."""
    nodes, split = plan_nodes(cfg, rng)
    pts = np.array([[street_x[i], street_y[j]] for i, j in nodes], dtype=np.float64)
    seg = np.diff(pts, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    arc_nodes = np.concatenate([[0.0], np.cumsum(seg_len)])
    split_arc = float(arc_nodes[split])
    s = np.arange(0.0, arc_nodes[-1], _STEP_M)
    centre = np.column_stack([np.interp(s, arc_nodes, pts[:, 0]), np.interp(s, arc_nodes, pts[:, 1])])
    # round the corners: moving average over ~10 m (edge-padded)
    w = round(10.0 / _STEP_M) | 1
    pad = np.pad(centre, ((w // 2, w // 2), (0, 0)), mode="edge")
    kernel = np.ones(w) / w
    smooth = np.column_stack([np.convolve(pad[:, k], kernel, mode="valid") for k in range(2)])
    tangent = np.gradient(smooth, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    right = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    xy = smooth + cfg.lane_offset_m * right
    d = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], d > 1e-6])
    xy = xy[keep]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    t2 = np.gradient(xy, axis=0)
    yaw = np.unwrap(np.arctan2(t2[:, 1], t2[:, 0]))
    scale = arc[-1] / max(arc_nodes[-1], 1e-9)  # smoothing/offset changes the length slightly
    return Route(arc_m=arc, xy=xy, yaw=yaw, speed_mps=cfg.speed_mps,
                 sensor_height_m=cfg.sensor_height_m, nodes=[(int(i), int(j)) for i, j in nodes],
                 region_b_start_s=split_arc * scale / cfg.speed_mps)
