"""Airborne surveys: a nadir scanner flown in overlapping flight lines, with per-line errors.

The street-level generator drives a spinning scanner through the town; an airborne survey sees the
same town from above, and goes wrong differently. Here (``SynthConfig.platform == "aerial"``):

* **Flight plan** (:func:`build_flight_route`): parallel flight lines at ``altitude_m`` above the
  ground, spaced so that neighbouring swaths overlap by ``line_overlap``, flown alternately in
  opposite directions; with ``passes`` 2 the area is flown again in cross lines (at right angles,
  as calibration and gap-fill lines are). Between lines the aircraft turns for ``turn_s`` seconds
  out of sight of the area: lines over one spot are tens of seconds to minutes apart (the real
  survey in ``bench/realdata.py`` has four lines over 287 s).
* **Scanner** (:class:`AerialScanner`): an oscillating mirror sweeping across track,
  ``scan_rate_hz`` sweeps per second over ``+-swath_deg`` from nadir; a ray's time is its sweep's
  start plus its phase. Rays are cast only while the aircraft is over the area (the turns see
  nothing). Facades are seen obliquely and sparsely, roofs and ground densely.
* **Errors** (:func:`build_line_errors`): what a GNSS/INS trajectory gives an airborne survey: a
  constant offset per flight line (a new GNSS solution after each turn: ``line_offset_m``, the
  standard deviation per axis, height the largest) and a heading error per line
  (``line_yaw_deg``), reached smoothly during the turn; the first line is the reference. They
  form the *drift* of :class:`~mapquality.synth.errors_model.PoseErrors`, so where two lines
  minutes apart overlap and disagree the truth rule calls it a missed loop closure (3) (a strip
  adjustment would have tied them). A share ``line_error_share`` of the lines gets the full
  offset, the others a fifth of it (a survey whose lines are partly well tied). A few short
  **GNSS/INS glitches** within a line (``n_local_errors`` of ``local_duration_s``, a translation
  of ``local_translation_m``) are part of the drift too: a nadir scanner sees a spot once per
  line, so a glitch shows against other lines (a missed loop closure by the time rule). Its start
  and end are steps within one line, which the rule would call local errors where data a moment
  before and after co-observe a spot; consecutive sweeps barely do, so in practice these surveys
  hold no local error (0.0% of the points of seeds 1 and 2). ``local_rotation_deg`` and
  ``local_tilt_deg`` are not used here.
* **Texture**: roofs, ground and walls are not perfect planes seen from above (gravel, grass,
  tiles): each surface gets its own roughness, up to ``surface_roughness_m``, along the beam.

The truth rule, point budget, voxel filter and fields are those of the street-level maps
(:mod:`mapquality.synth.generate`).
"""

from __future__ import annotations

import numpy as np

from mapquality.synth.config import SynthConfig
from mapquality.synth.errors_model import _DT, PoseErrors
from mapquality.synth.route import Route
from mapquality.synth.scanner import Scanner
from mapquality.synth.scene import MovingBox, SceneMesh

_STEP_M = 0.5  # flight path sampling, metres


def flight_lines(cfg: SynthConfig, lo: np.ndarray, hi: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The flight lines over the box ``lo``..``hi`` (XY, metres) in the order flown: (start, end)."""
    swath = 2.0 * cfg.altitude_m * np.tan(np.radians(cfg.swath_deg))
    spacing = max(swath * (1.0 - cfg.line_overlap), 1.0)
    runin = 0.5 * swath  # start and end each line beyond the area, as surveys do
    lines: list[tuple[np.ndarray, np.ndarray]] = []
    for p in range(cfg.passes):
        along = 0 if p % 2 == 0 else 1  # first pass along x, the cross pass along y
        across = 1 - along
        a0, a1 = lo[along] - runin, hi[along] + runin
        c0, c1 = lo[across], hi[across]
        n = max(1, int(np.ceil((c1 - c0) / spacing)) + 1)
        centre = 0.5 * (c0 + c1)
        offs = centre + (np.arange(n) - 0.5 * (n - 1)) * spacing
        for k, c in enumerate(offs):
            s, e = np.zeros(2), np.zeros(2)
            s[along], e[along] = (a0, a1) if k % 2 == 0 else (a1, a0)
            s[across] = e[across] = c
            lines.append((s, e))
    return lines


def build_flight_route(cfg: SynthConfig, lo: np.ndarray, hi: np.ndarray) -> tuple[Route, np.ndarray]:
    """The true flight path and the time windows (L, 2) in seconds of its lines.

    Between two lines the path runs a loop of ``turn_s * speed_mps`` metres away from the area (a
    procedure turn), so the next line starts ``turn_s`` seconds after the last one ended.
    """
    lines = flight_lines(cfg, lo, hi)
    pts: list[np.ndarray] = []
    windows = []
    arc = 0.0
    turn_len = cfg.turn_s * cfg.speed_mps
    for k, (s, e) in enumerate(lines):
        seg = np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(e - s) / _STEP_M)))[:, None] * (e - s) + s
        t0 = arc / cfg.speed_mps
        pts.append(seg)
        arc += float(np.linalg.norm(e - s))
        windows.append((t0, arc / cfg.speed_mps))
        if k + 1 < len(lines):
            # a loop out beyond the end of this line and back to the start of the next one
            s2 = lines[k + 1][0]
            d = (e - s) / max(float(np.linalg.norm(e - s)), 1e-9)
            gap = float(np.linalg.norm(s2 - e))
            out = max(0.5 * (turn_len - gap), 1.0)  # out, across, back: turn_len in all
            far_e, far_s = e + d * out, s2 + d * out
            for a, b in ((e, far_e), (far_e, far_s), (far_s, s2)):
                n = max(2, int(np.linalg.norm(b - a) / _STEP_M))
                pts.append(np.linspace(0.0, 1.0, n)[1:, None] * (b - a) + a)
                arc += float(np.linalg.norm(b - a))
    xy = np.concatenate(pts)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
    xy = xy[keep]
    arc_m = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    tan = np.gradient(xy, axis=0)
    yaw = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
    # arc lengths of the polyline equal the summed segment lengths, so the windows hold
    route = Route(arc_m=arc_m, xy=xy, yaw=yaw, speed_mps=cfg.speed_mps, sensor_height_m=cfg.altitude_m,
                  nodes=[], region_b_start_s=0.0)
    return route, np.asarray(windows, dtype=np.float64)


class AerialScanner(Scanner):
    """An across-track oscillating-mirror scanner looking down (see the module docstring)."""

    def __init__(self, mesh: SceneMesh, movers: list[MovingBox], route: Route, cfg: SynthConfig,
                 windows: np.ndarray) -> None:
        super().__init__(mesh, movers, route, cfg)
        period = 1.0 / cfg.scan_rate_hz
        # the sweeps that start while the aircraft is over the area
        starts = np.arange(self.n_scans) * period
        active = np.zeros(self.n_scans, dtype=bool)
        for t0, t1 in windows:
            active |= (starts >= t0) & (starts < t1)
        self._active = np.flatnonzero(active).astype(np.int32)

    def _rays(self, n_rays: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        cfg = self.cfg
        per = max(1, int(np.ceil(n_rays / max(self._active.size, 1))))
        scan = np.repeat(self._active, per)
        phase = rng.uniform(0.0, 1.0, size=scan.shape[0])
        t = (scan + phase) / cfg.scan_rate_hz
        origin, yaw = self.route.pose_at(t)
        theta = np.radians(rng.uniform(-cfg.swath_deg, cfg.swath_deg, size=scan.shape[0]))
        # body frame: x forward, y left, z up; the mirror sweeps in the y-z plane, about nadir
        by, bz = np.sin(theta), -np.cos(theta)
        c, s = np.cos(yaw), np.sin(yaw)
        direction = np.column_stack([-s * by, c * by, bz])
        return scan, t, origin, direction


def build_line_errors(cfg: SynthConfig, route: Route, windows: np.ndarray, rng: np.random.Generator) -> PoseErrors:
    """Per-line offsets and heading errors, and short glitches within lines (all as drift)."""
    duration = route.duration_s
    t = np.arange(0.0, duration + 2 * _DT, _DT)
    n_lines = windows.shape[0]
    sd = np.asarray(cfg.line_offset_m, dtype=np.float64)
    # some lines get a full offset, the others a fifth of it (a survey is partly well tied)
    scale = np.where(rng.random(n_lines) < cfg.line_error_share, 1.0, 0.2)
    offs = rng.normal(size=(n_lines, 3)) * sd[None, :] * scale[:, None]
    yaws = np.radians(rng.normal(scale=cfg.line_yaw_deg, size=n_lines)) * scale
    offs[0], yaws[0] = 0.0, 0.0  # the first line is the reference
    # piecewise constant over the lines, a smooth (linear) change during each turn
    knots_t = np.concatenate([[w[0], w[1]] for w in windows])
    knots_d = np.repeat(offs, 2, axis=0)
    knots_y = np.repeat(yaws, 2)
    delta = np.column_stack([np.interp(t, knots_t, knots_d[:, k]) for k in range(3)])
    yaw_err = np.interp(t, knots_t, knots_y)

    # glitches: a translation for a moment within a line, on and off over RAMP_S each
    placed: list[tuple[float, float]] = []
    glitches: list[dict[str, object]] = []
    attempts = 0
    while len(placed) < cfg.n_local_errors and attempts < 200:
        attempts += 1
        dur = float(rng.uniform(*cfg.local_duration_s))
        k = int(rng.integers(n_lines))
        lo, hi = windows[k, 0] + 0.2 * (windows[k, 1] - windows[k, 0]), windows[k, 1] - dur
        if hi <= lo:
            continue
        t0 = float(rng.uniform(lo, hi))
        if any(t0 < b + 1.0 and t0 + dur > a - 1.0 for a, b in placed):
            continue
        placed.append((t0, t0 + dur))  # (glitches are listed in the order drawn)
        a = rng.uniform(0, 2 * np.pi)
        direction = np.array([np.cos(a), np.sin(a), rng.normal(scale=0.5)])
        trans = direction / np.linalg.norm(direction) * rng.uniform(*cfg.local_translation_m)
        bump = np.interp(t, [t0 - RAMP_S, t0, t0 + dur, t0 + dur + RAMP_S], [0.0, 1.0, 1.0, 0.0])
        delta += bump[:, None] * trans[None, :]
        glitches.append({"t0_s": round(t0, 3), "t1_s": round(t0 + dur, 3), "line": k,
                         "translation_m": [round(float(v), 4) for v in trans]})
    info: dict[str, object] = {
        "lines": [{"t0_s": round(float(a), 3), "t1_s": round(float(b), 3),
                   "offset_m": [round(float(v), 4) for v in o], "yaw_deg": round(float(np.degrees(y)), 5)}
                  for (a, b), o, y in zip(windows, offs, yaws)],
        "glitches": glitches,
    }
    return PoseErrors(grid_t=t, yaw_err=yaw_err, delta=delta, local=[], drift_start_s=float(windows[0, 1]),
                      info=info)


#: Glitches come on and go off over this long (seconds): one sweep of the mirror at 50 Hz.
RAMP_S = 0.02
