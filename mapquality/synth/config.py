"""Configuration of the synthetic urban map generator: one frozen dataclass and its presets.

Every default is written once, here, with its unit. Derived values (the truth radius and the
conflict threshold, which scale with the range noise) are filled in by the ``*_eff`` properties
and nowhere else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Literal

from mapquality.errors import ConfigError

Preset = Literal["small", "paper", "large"]
PRESETS: tuple[str, ...] = ("small", "paper", "large", "aerial")


def _range(name: str, lo_hi: tuple[float, float], *, positive: bool = True) -> None:
    lo, hi = lo_hi
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi or (positive and lo < 0):
        raise ConfigError(f"{name} must be a finite (low, high) pair with 0 <= low <= high, found {lo_hi}")


@dataclass(frozen=True)
class SynthConfig:
    """Everything that shapes a synthetic map. Lengths in metres, angles in degrees, times in s.

    Scene:
        blocks_x, blocks_y: city blocks along x and y; streets run around and between them.
        block_size_m: edge of one block (raised pavement plinth), metres.
        street_width_m: road width kerb to kerb, metres.
        pavement_width_m: pavement between kerb and facades, metres.
        kerb_height_m: height of the pavement above the road, metres.
        floor_height_m: storey height (one row of windows per storey), metres.
        building_height_m: (low, high) uniform range of building heights, metres.
        bay_width_m: (low, high) width of one facade bay between pillars, metres.
        trees_per_block: foliage blobs (trees) on each block's pavement.
        railings_per_block: railing runs (posts + rails) on each block's pavement.
        n_cars, n_people: moving objects (cars on the roads, people on the pavements).
        archway: whether one street segment is spanned by a bridge building (an archway).

    Sensor and vehicle:
        speed_mps: vehicle speed, m/s.
        scan_rate_hz: rotations per second of the spinning scanner (one scan per rotation).
        n_beams: laser beams, evenly spread over ``fov_deg``.
        fov_deg: (lowest, highest) beam elevation, degrees.
        sensor_height_m: scanner height above the road, metres.
        max_range_m, min_range_m: returns outside this range are dropped, metres.
        max_incidence_deg: returns hitting a surface more obliquely than this are dropped.
        noise_sigma_m: Gaussian range noise (1 sigma), metres.
        surface_roughness_m: (low, high) range of each surface's texture (1 sigma along the beam,
            on top of the range noise: gravel, grass, roof tiles), metres; (0, 0) = none.
        n_points: point budget of the map (exact unless the scene yields fewer returns).
        oversample: raw returns cast per kept point; the raw map is voxel-filtered in the MAP frame
            down to ``n_points`` (as SLAM maps are), so every copy of a surface is equally dense.
            1 = no voxel filter (uniform random subsample of the rays).
        lane_offset_m: the vehicle drives this far right of the street centre line, metres.
        revisit_edges: streets of region A driven again at the end (the missed loop closure).
        region_a_laps: times the route covers region A (where loop closures succeed) before it
            leaves for region B (see :mod:`mapquality.synth.route`).

    Airborne survey (``platform="aerial"``; see :mod:`mapquality.synth.aerial`; the spinning
    scanner's ``n_beams``, ``fov_deg``, ``sensor_height_m`` and the route's ``lane_offset_m``,
    ``revisit_edges``, ``region_a_laps`` and drift rates are not used then):
        platform: ``"car"`` (a spinning scanner driven through the streets) or ``"aerial"`` (a
            nadir scanner flown in overlapping flight lines).
        altitude_m: flying height above the ground, metres.
        swath_deg: half the across-track scan angle, degrees from nadir.
        line_overlap: share of a swath the next line's swath overlaps, in [0, 0.9].
        passes: 1 = parallel lines, 2 = then cross lines at right angles.
        turn_s: time between the end of a line and the start of the next, seconds.
        line_offset_m: (x, y, z) standard deviation of the constant offset of each flight line
            (the first line is the reference), metres.
        line_yaw_deg: standard deviation of each line's heading error, degrees.
        line_error_share: share of the lines with the full offset; the others get a fifth.
        local_tilt_deg: standard deviation of the roll and pitch of a local error, degrees
            (both platforms).

    Errors (see :mod:`mapquality.synth.errors_model`):
        drift_yaw_deg_per_min: heading drift rate of the estimated trajectory, deg/min.
        drift_xy_m_per_min, drift_z_m_per_min: translation drift rates, metres/min.
        drift_wiggle: relative amplitude of the smooth random wiggle on top of linear growth.
        drift_start_fraction: the SLAM's last successful loop closure, as a fraction of the route's
            duration: the map is consistent before it and drifts after it (0 = drift all along);
            None = when the route leaves region A (see :mod:`mapquality.synth.route`).
        n_local_errors: short windows of scans with one sudden rigid error (failed scan match).
        local_duration_s: (low, high) window length, seconds.
        local_translation_m: (low, high) translation magnitude of a local error, metres.
        local_rotation_deg: (low, high) rotation magnitude of a local error, degrees.

    Truth (see :mod:`mapquality.synth.truth`):
        truth_radius_m: co-observation cube edge in the true frame, metres; None = max(0.3,
            5 sigma, 4 x the median nearest-neighbour spacing of the points), so that a cube holds
            several points even in a sparse map.
        truth_offset_m: error-displacement difference that counts as a conflict, metres;
            None = 3 sigma (at least 1 cm).
        local_time_s: conflicts closer in time than this are local errors (2), others missed
            loop closures (3), seconds.
        truth_time_bin_s: time resolution of the truth computation, seconds.
        truth_min_points: a conflict counts when the conflicting points in the cube are at least
            this many.
        truth_min_fraction: a conflict far apart in time counts when the conflicting points are
            also at least this fraction of the cube's points (a few stray returns of a far-away
            later pass do not make a visible second copy of a densely observed surface).
    """

    # scene
    blocks_x: int = 2
    blocks_y: int = 2
    block_size_m: float = 44.0
    street_width_m: float = 11.0
    pavement_width_m: float = 3.0
    kerb_height_m: float = 0.15
    floor_height_m: float = 3.3
    building_height_m: tuple[float, float] = (8.0, 20.0)
    bay_width_m: tuple[float, float] = (2.6, 4.5)
    trees_per_block: int = 4
    railings_per_block: int = 1
    n_cars: int = 4
    n_people: int = 8
    archway: bool = True
    # sensor and vehicle
    speed_mps: float = 5.0
    scan_rate_hz: float = 10.0
    n_beams: int = 16
    fov_deg: tuple[float, float] = (-15.0, 15.0)
    sensor_height_m: float = 1.9
    max_range_m: float = 50.0
    min_range_m: float = 1.5
    max_incidence_deg: float = 86.0
    noise_sigma_m: float = 0.02
    surface_roughness_m: tuple[float, float] = (0.0, 0.0)
    n_points: int = 150_000
    oversample: float = 3.0
    lane_offset_m: float = 2.0
    revisit_edges: int = 2
    region_a_laps: int = 2
    # errors
    drift_yaw_deg_per_min: float = 0.08
    drift_xy_m_per_min: float = 0.15
    drift_z_m_per_min: float = 0.04
    drift_wiggle: float = 0.3
    drift_start_fraction: float | None = None
    n_local_errors: int = 10
    local_duration_s: tuple[float, float] = (2.0, 6.0)
    local_translation_m: tuple[float, float] = (0.2, 1.0)
    local_rotation_deg: tuple[float, float] = (1.0, 4.0)
    local_tilt_deg: float = 0.3
    # airborne
    platform: str = "car"
    altitude_m: float = 120.0
    swath_deg: float = 30.0
    line_overlap: float = 0.5
    passes: int = 2
    turn_s: float = 60.0
    line_offset_m: tuple[float, float, float] = (0.05, 0.05, 0.08)
    line_yaw_deg: float = 0.005
    line_error_share: float = 0.5
    # truth
    truth_radius_m: float | None = None
    truth_offset_m: float | None = None
    local_time_s: float = 30.0
    truth_time_bin_s: float = 1.0
    truth_min_points: int = 1
    truth_min_fraction: float = 0.3

    def __post_init__(self) -> None:
        for name in ("blocks_x", "blocks_y"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1, found {getattr(self, name)}")
        for name in (
            "block_size_m", "street_width_m", "pavement_width_m", "floor_height_m", "speed_mps",
            "scan_rate_hz", "sensor_height_m", "max_range_m", "local_time_s", "truth_time_bin_s",
        ):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0, found {getattr(self, name)}")
        for name in (
            "kerb_height_m", "min_range_m", "noise_sigma_m", "lane_offset_m", "drift_yaw_deg_per_min",
            "drift_xy_m_per_min", "drift_z_m_per_min", "drift_wiggle",
        ):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, found {getattr(self, name)}")
        for name in ("trees_per_block", "railings_per_block", "n_cars", "n_people", "n_local_errors",
                     "revisit_edges"):
            if int(getattr(self, name)) < 0:
                raise ConfigError(f"{name} must be >= 0, found {getattr(self, name)}")
        if self.region_a_laps < 1:
            raise ConfigError(f"region_a_laps must be >= 1, found {self.region_a_laps}")
        if self.n_beams < 1:
            raise ConfigError(f"n_beams must be >= 1, found {self.n_beams}")
        if not (math.isfinite(self.oversample) and 1.0 <= self.oversample <= 20.0):
            raise ConfigError(f"oversample must be in [1, 20], found {self.oversample}")
        if self.n_points < 100:
            raise ConfigError(f"n_points must be >= 100, found {self.n_points}")
        if self.min_range_m >= self.max_range_m:
            raise ConfigError(
                f"min_range_m must be below max_range_m, found {self.min_range_m} >= {self.max_range_m}"
            )
        if not (0.0 < self.max_incidence_deg <= 90.0):
            raise ConfigError(f"max_incidence_deg must be in (0, 90], found {self.max_incidence_deg}")
        if 2.0 * self.pavement_width_m + 4.0 > self.block_size_m:
            raise ConfigError(
                f"block_size_m must exceed 2 pavements + 4 m, found {self.block_size_m} "
                f"with pavement {self.pavement_width_m}"
            )
        if self.drift_start_fraction is not None and not (0.0 <= self.drift_start_fraction < 1.0):
            raise ConfigError(f"drift_start_fraction must be in [0, 1), found {self.drift_start_fraction}")
        _range("building_height_m", self.building_height_m)
        if self.building_height_m[0] < self.floor_height_m:
            raise ConfigError(
                f"building_height_m low must be >= floor_height_m, found {self.building_height_m}"
            )
        _range("bay_width_m", self.bay_width_m)
        if self.bay_width_m[0] < 1.5:
            raise ConfigError(f"bay_width_m low must be >= 1.5 m, found {self.bay_width_m}")
        _range("fov_deg", self.fov_deg, positive=False)
        if not (-90.0 < self.fov_deg[0] and self.fov_deg[1] < 90.0):
            raise ConfigError(f"fov_deg must lie inside (-90, 90), found {self.fov_deg}")
        if len(self.surface_roughness_m) != 2 or not (0.0 <= self.surface_roughness_m[0] <= self.surface_roughness_m[1]):
            raise ConfigError(f"surface_roughness_m must be (low, high) with 0 <= low <= high, found {self.surface_roughness_m}")
        _range("local_duration_s", self.local_duration_s)
        _range("local_translation_m", self.local_translation_m)
        _range("local_rotation_deg", self.local_rotation_deg)
        if self.truth_min_points < 1 or not (0.0 <= self.truth_min_fraction < 1.0):
            raise ConfigError(
                f"truth_min_points must be >= 1 and truth_min_fraction in [0, 1), found "
                f"{self.truth_min_points}, {self.truth_min_fraction}"
            )
        if self.platform not in ("car", "aerial"):
            raise ConfigError(f"platform must be 'car' or 'aerial', found {self.platform!r}")
        for name in ("altitude_m", "turn_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0, found {getattr(self, name)}")
        if not (0.0 < self.swath_deg < 75.0):
            raise ConfigError(f"swath_deg must be in (0, 75), found {self.swath_deg}")
        if not (0.0 <= self.line_overlap <= 0.9):
            raise ConfigError(f"line_overlap must be in [0, 0.9], found {self.line_overlap}")
        if not (0.0 <= self.line_error_share <= 1.0):
            raise ConfigError(f"line_error_share must be in [0, 1], found {self.line_error_share}")
        if self.passes not in (1, 2):
            raise ConfigError(f"passes must be 1 or 2, found {self.passes}")
        if len(self.line_offset_m) != 3 or not all(math.isfinite(v) and v >= 0 for v in self.line_offset_m):
            raise ConfigError(f"line_offset_m must be three numbers >= 0, found {self.line_offset_m}")
        for name in ("line_yaw_deg", "local_tilt_deg"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, found {v}")
        for name in ("truth_radius_m", "truth_offset_m"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be None or a finite number > 0, found {v}")

    # ------------------------------------------------------------- derived values (one place)
    def truth_radius_eff_m(self, spacing_m: float = 0.0) -> float:
        """Co-observation cube edge (metres).

        Args:
            spacing_m: median nearest-neighbour spacing of the map's points, metres.

        Returns:
            ``truth_radius_m`` if set, else max(0.3, 5 sigma, 4 spacing).
        """
        if self.truth_radius_m is not None:
            return float(self.truth_radius_m)
        return max(0.3, 5.0 * self.noise_sigma_m, 4.0 * float(spacing_m))

    @property
    def truth_offset_eff_m(self) -> float:
        """Conflict threshold (metres): ``truth_offset_m`` or 3 sigma (at least 1 cm)."""
        if self.truth_offset_m is not None:
            return float(self.truth_offset_m)
        return max(0.01, 3.0 * self.noise_sigma_m)

    def to_dict(self) -> dict[str, object]:
        """JSON-serialisable copy of every field (tuples become lists)."""
        out: dict[str, object] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out


def preset_config(preset: str, *, n_points: int | None = None) -> SynthConfig:
    """The configuration of a named preset.

    Args:
        preset: ``"small"`` (150k points, 2 x 2 compact blocks of 24 m), ``"paper"`` (1.3M points, 2 x 2 blocks,
            region A driven 3 times; like the paper's 1.3M-point map, ~3,200 patches with the
            current segmenter where the paper has ~1,400) or ``"large"``
            (5M points, 3 x 3 blocks, 32 beams, ~2.5 min), or ``"aerial"`` (400k points: the
            ``paper`` town surveyed from 120 m in 2 x 2 overlapping flight lines and 2 cross
            lines, a 50 Hz mirror over +-30 deg, 3 cm range noise, per-line offsets of 5 / 5 / 8
            cm (x / y / z; half the lines a fifth of that) and four GNSS/INS glitches of 10-40 cm
            for 0.5-1.5 s; :mod:`mapquality.synth.aerial`).
        n_points: overrides the preset's point budget.

    Raises:
        ConfigError: unknown preset name or invalid ``n_points`` (a ``ValueError`` too).
    """
    if preset == "small":
        # A compact town (blocks of 24 m, lower buildings, 35 m range) so that 150k points are
        # dense enough (~0.1 m spacing on facades) for plane patches to mean something.
        cfg = SynthConfig(
            block_size_m=24.0, street_width_m=9.0, building_height_m=(6.6, 12.0), max_range_m=35.0,
            trees_per_block=2, n_cars=3, n_people=6, n_local_errors=6,
        )
    elif preset == "paper":
        cfg = SynthConfig(
            blocks_x=2, blocks_y=2, n_points=1_300_000, max_range_m=50.0, oversample=2.5, n_cars=8,
            n_people=16,
            trees_per_block=5, n_local_errors=10, revisit_edges=2, region_a_laps=3,
        )
    elif preset == "large":
        cfg = SynthConfig(
            blocks_x=3, blocks_y=3, n_points=5_000_000, max_range_m=60.0, oversample=2.0, n_beams=32,
            n_cars=14, n_people=30, trees_per_block=5, n_local_errors=14, revisit_edges=2,
            region_a_laps=3,
        )
    elif preset == "aerial":
        cfg = SynthConfig(
            platform="aerial", blocks_x=2, blocks_y=2, n_points=400_000, oversample=2.0, n_cars=8,
            n_people=0, trees_per_block=5, speed_mps=50.0, scan_rate_hz=50.0, altitude_m=120.0,
            swath_deg=30.0, max_range_m=400.0, min_range_m=20.0, noise_sigma_m=0.03, n_local_errors=4,
            surface_roughness_m=(0.0, 0.04),
            local_duration_s=(0.5, 1.5), local_translation_m=(0.1, 0.4),
        )
    else:
        raise ConfigError(f"preset must be one of {', '.join(PRESETS)}, found {preset!r}")
    if n_points is not None:
        cfg = replace(cfg, n_points=int(n_points))
    return cfg
