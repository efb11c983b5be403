"""Pose errors a SLAM system leaves: smooth drift (missed loop closure) and local jumps.

Points are ray cast from the TRUE pose and put into the map with the ESTIMATED pose, so erroneous
data is a rigidly moved copy of real geometry. A point ``x`` observed at time ``t`` lands at

    x_est = L_w( Rz(psi(t)) (x - p(t)) + p(t) + delta(t) )

where ``p(t)`` is the true sensor position and

* **drift** (never corrected, since the loop closure is missed): a heading error ``psi(t)`` and a
  position error ``delta(t)``, both zero until the route leaves region A (or ``drift_start_fraction`` of
  the route when that is set): the SLAM's loop closures kept the map consistent up to there. ``psi`` grows linearly at ``drift_yaw_deg_per_min`` (random sign) with a
  smooth wiggle; ``delta`` is the dead-reckoning integral of the heading error,
  ``integral (Rz(psi) - I) v(t) dt``, plus a translation random drift growing linearly at
  ``drift_xy_m_per_min`` (random horizontal direction) and ``drift_z_m_per_min`` (random sign), again
  with a smooth wiggle. Because the position error is *integrated* from the heading error, data taken
  a few seconds apart stays consistent (the map is bent slowly, not smeared), while a street driven
  again minutes later is doubled and offset.
* **local errors**: a few windows of scans (``local_duration_s``) during which one fixed rigid error
  ``L_w`` (a failed scan match: translation ``local_translation_m`` and/or rotation
  ``local_rotation_deg`` about the sensor position at the window's start) is applied on top of the
  drift; it vanishes when the window ends (the matcher recovers).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from mapquality.synth.config import SynthConfig
from mapquality.synth.route import Route

_DT = 0.05  # drift sampling, seconds


@dataclass(frozen=True)
class LocalError:
    """One failed scan match: ``x -> R (x - centre) + centre + translation`` for t0 <= t < t1."""

    t0_s: float
    t1_s: float
    rotation: np.ndarray  # (3, 3)
    centre_xyz: np.ndarray  # (3,)
    translation_xyz: np.ndarray  # (3,)

    def to_dict(self) -> dict[str, object]:
        rv = Rotation.from_matrix(self.rotation).as_rotvec()
        return {
            "t0_s": round(self.t0_s, 4), "t1_s": round(self.t1_s, 4),
            "translation_m": [round(float(v), 4) for v in self.translation_xyz],
            "rotation_deg": round(float(np.degrees(np.linalg.norm(rv))), 4),
            "rotation_axis": [round(float(v), 4) for v in (rv / max(np.linalg.norm(rv), 1e-12))],
            "centre_m": [round(float(v), 3) for v in self.centre_xyz],
        }


@dataclass
class PoseErrors:
    """Error model of one run, sampled on a time grid.

    Attributes:
        grid_t: (G,) float64 seconds; yaw_err: (G,) radians; delta: (G, 3) metres.
        local: the local error windows, sorted by start time.
        drift_start_s: when the drift starts (the last successful loop closure), seconds.
        info: JSON-serialisable description of what was drawn beyond the above (the airborne
            flight lines' offsets and glitches), for the map's metadata.
    """

    grid_t: np.ndarray
    yaw_err: np.ndarray
    delta: np.ndarray
    local: list[LocalError]
    drift_start_s: float = 0.0
    info: dict[str, object] = field(default_factory=dict)

    def drift_at(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Heading error (N,) radians and position error (N, 3) metres at the given times."""
        t = np.asarray(times_s, dtype=np.float64)
        yaw = np.interp(t, self.grid_t, self.yaw_err)
        d = np.column_stack([np.interp(t, self.grid_t, self.delta[:, k]) for k in range(3)])
        return yaw, d

    def window_index(self, times_s: np.ndarray) -> np.ndarray:
        """(N,) int32 index of the local error window active at each time, -1 = none."""
        t = np.asarray(times_s, dtype=np.float64)
        out = np.full(t.shape[0], -1, dtype=np.int32)
        for k, w in enumerate(self.local):
            out[(t >= w.t0_s) & (t < w.t1_s)] = k
        return out

    def apply(self, points_xyz: np.ndarray, times_s: np.ndarray, sensor_xyz: np.ndarray,
              *, local: bool = True) -> np.ndarray:
        """Map true points into the (erroneous) map frame (drift only when ``local`` is False).

        Args:
            points_xyz: (N, 3) float64 true positions, metres.
            times_s: (N,) float64 observation times, seconds.
            sensor_xyz: (N, 3) float64 true sensor position at those times, metres.

        Returns:
            (N, 3) float64 map positions.
        """
        yaw, d = self.drift_at(times_s)
        rel = points_xyz - sensor_xyz
        c, s = np.cos(yaw), np.sin(yaw)
        out = np.empty_like(rel)
        out[:, 0] = c * rel[:, 0] - s * rel[:, 1]
        out[:, 1] = s * rel[:, 0] + c * rel[:, 1]
        out[:, 2] = rel[:, 2]
        out += sensor_xyz + d
        win = self.window_index(times_s) if local else np.full(out.shape[0], -1)
        for k, w in enumerate(self.local):
            m = win == k
            if np.any(m):
                out[m] = (out[m] - w.centre_xyz) @ w.rotation.T + w.centre_xyz + w.translation_xyz
        return out

    def estimated_poses(self, times_s: np.ndarray, route: Route) -> tuple[np.ndarray, np.ndarray]:
        """Estimated sensor positions (N, 3) metres and orientations (N, 4) quaternions xyzw."""
        t = np.asarray(times_s, dtype=np.float64)
        p, yaw_true = route.pose_at(t)
        yaw_e, d = self.drift_at(t)
        pos = p + d
        rot = Rotation.from_euler("z", (yaw_true + yaw_e)[:, None])
        win = self.window_index(t)
        mats = rot.as_matrix()
        for k, w in enumerate(self.local):
            m = win == k
            if np.any(m):
                pos[m] = (pos[m] - w.centre_xyz) @ w.rotation.T + w.centre_xyz + w.translation_xyz
                mats[m] = w.rotation @ mats[m]
        return pos, Rotation.from_matrix(mats).as_quat()


def _wiggle(t: np.ndarray, amplitude: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth positive rate factor 1 + amplitude * sum of slow cosines (mean 1, stays > 0)."""
    k = 3
    periods = rng.uniform(40.0, 200.0, size=k)
    phases = rng.uniform(0, 2 * np.pi, size=k)
    weights = rng.dirichlet(np.ones(k))
    a = min(amplitude, 0.95)
    return 1.0 + a * np.sum(weights[:, None] * np.cos(2 * np.pi * t[None, :] / periods[:, None]
                                                     + phases[:, None]), axis=0)


def build_errors(cfg: SynthConfig, route: Route, rng: np.random.Generator) -> PoseErrors:
    """Draw the drift and the local error windows for one run (see the module docstring)."""
    duration = route.duration_s
    t = np.arange(0.0, duration + 2 * _DT, _DT)
    t_start = route.region_b_start_s if cfg.drift_start_fraction is None \
        else cfg.drift_start_fraction * duration
    on = (t >= t_start).astype(np.float64)  # after the last successful loop closure
    # heading drift: linear growth with a smooth varying rate, random sign
    yaw_rate = np.radians(cfg.drift_yaw_deg_per_min) / 60.0 * rng.choice([-1.0, 1.0])
    yaw_err = np.concatenate([[0.0], np.cumsum((yaw_rate * on * _wiggle(t, cfg.drift_wiggle, rng))[:-1] * _DT)])
    # dead reckoning with the heading error
    p, _ = route.pose_at(t)
    v = np.gradient(p[:, :2], _DT, axis=0)
    c, s = np.cos(yaw_err) - 1.0, np.sin(yaw_err)
    dv = np.column_stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]])
    integ = np.concatenate([np.zeros((1, 2)), np.cumsum(dv[:-1] * _DT, axis=0)])
    # translation drift
    ang = rng.uniform(0, 2 * np.pi)
    xy_rate = cfg.drift_xy_m_per_min / 60.0 * np.array([np.cos(ang), np.sin(ang)])
    xy_prog = np.concatenate([[0.0], np.cumsum((on * _wiggle(t, cfg.drift_wiggle, rng))[:-1] * _DT)])
    z_rate = cfg.drift_z_m_per_min / 60.0 * rng.choice([-1.0, 1.0])
    z_prog = np.concatenate([[0.0], np.cumsum((on * _wiggle(t, cfg.drift_wiggle, rng))[:-1] * _DT)])
    delta = np.column_stack([integ + xy_prog[:, None] * xy_rate[None, :], z_rate * z_prog])

    local: list[LocalError] = []
    attempts = 0
    while len(local) < cfg.n_local_errors and attempts < 200:
        attempts += 1
        dur = float(rng.uniform(*cfg.local_duration_s))
        lo, hi = 5.0, duration - dur - 5.0
        if hi <= lo:
            break
        t0 = float(rng.uniform(lo, hi))
        if any(t0 < w.t1_s + 10.0 and t0 + dur > w.t0_s - 10.0 for w in local):
            continue
        kind = int(rng.integers(3))  # 0 translation, 1 rotation, 2 both
        trans = np.zeros(3)
        rot = np.eye(3)
        if kind in (0, 2):
            a = rng.uniform(0, 2 * np.pi)
            direction = np.array([np.cos(a), np.sin(a), rng.normal(scale=0.2)])
            trans = direction / np.linalg.norm(direction) * rng.uniform(*cfg.local_translation_m)
        if kind in (1, 2):
            yaw = np.radians(rng.uniform(*cfg.local_rotation_deg)) * rng.choice([-1.0, 1.0])
            roll, pitch = np.radians(rng.normal(scale=cfg.local_tilt_deg, size=2))
            rot = Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()
        ps, _ = route.pose_at(np.array([t0]))
        yaw0, d0 = np.interp(t0, t, yaw_err), np.array([np.interp(t0, t, delta[:, k]) for k in range(3)])
        del yaw0
        local.append(LocalError(t0, t0 + dur, rot, ps[0] + d0, trans))
    local.sort(key=lambda w: w.t0_s)
    return PoseErrors(grid_t=t, yaw_err=yaw_err, delta=delta, local=local, drift_start_s=float(t_start))
