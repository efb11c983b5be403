"""Ground-truth labels: which points lie where the map disagrees with itself, and why.

Truth rule (per point ``p``, observed at time ``t_p``; its pose-error displacement is
``e_p = x_map - x_true``, of which ``d_p`` is due to the slow drift alone):

* ``p`` and ``q`` are **co-observations** when they hit the same true surface (same ``surface`` id;
  all clutter counts as one group) and their TRUE positions lie in the same cube of edge ``r``
  (``SynthConfig.truth_radius_eff_m``: max(0.3 m, 5 sigma, 4 x the median point spacing)). Nearness
  is judged in the true frame on purpose: a wall doubled by 1.5 m is one wall observed twice,
  although its two copies are 1.5 m apart in the map.
* they **conflict** when their pose errors differ there by more than ``delta``
  (``truth_offset_eff_m``, default 3 sigma): ``|e_p - e_q| > delta``. The drift is integrated, so
  data of one pass agrees with itself; a failed scan match or a revisit does not.
* a conflict closer in time than ``T`` (``local_time_s``, default 30 s) is **near**; one ``T`` or
  more apart is **far** and counts only when (a) the drift parts differ too, ``|d_p - d_q| > delta``
  (a failed scan match seen again by a later, consistent pass marks the bad data, not the later
  pass), and (b) the conflicting points are at least ``min_fraction`` (``SynthConfig`` default 0.3) of the cube's
  points (a few returns of a far-away later pass make no visible second copy of a densely observed
  surface; the sparse copy itself is still flagged).
* ``p`` is a **local mapping error (2)** when it has a near conflict, else a **missed loop closure
  (3)** when it has a far conflict, else **plausible (1)**. Local wins when both occur: a failed
  scan match is visible within one pass on its own, whatever later passes add.
* moving objects, foliage and railings follow the same rule (labelled by where their data
  disagrees, not by what they are); a moving car is not an error by itself.

Computation (vectorised, O(N log N)): points are grouped by (surface, cube); groups whose
displacement spread is at most ``delta / sqrt(3)`` per axis cannot conflict and are plausible at
once. In the other groups the points are summarised by representatives (same group, same
``time_bin_s`` time bin, same ``delta / 4`` displacement cell; mean displacement, drift and time), and
all representative pairs within a group are compared. The summary makes the rule exact up to
``delta / 4`` in displacement and ``time_bin_s`` in time.
"""

from __future__ import annotations

import numpy as np

from mapquality.errors import ConfigError

_MAX_PAIRS = 4_000_000


def _group_starts(keys_sorted: np.ndarray) -> np.ndarray:
    change = np.flatnonzero(keys_sorted[1:] != keys_sorted[:-1]) + 1
    return np.concatenate([[0], change, [keys_sorted.shape[0]]])


def _cube_keys(xyz: np.ndarray, r: float) -> np.ndarray:
    ijk = np.floor(xyz / r).astype(np.int64)
    ijk -= ijk.min(axis=0)
    span = ijk.max(axis=0) + 1
    return (ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]


def truth_labels(
    true_xyz: np.ndarray,
    error_xyz: np.ndarray,
    times_s: np.ndarray,
    *,
    radius_m: float,
    offset_m: float,
    local_time_s: float,
    time_bin_s: float = 1.0,
    min_points: int = 1,
    min_fraction: float = 0.0,
    groups: np.ndarray | None = None,
    drift_xyz: np.ndarray | None = None,
) -> np.ndarray:
    """Apply the truth rule of the module docstring.

    Args:
        true_xyz: (N, 3) float64 true positions, metres.
        error_xyz: (N, 3) float64 pose-error displacement of each point (map - true), metres.
        times_s: (N,) float64 observation times, seconds.
        radius_m: co-observation cube edge ``r``, metres (> 0).
        offset_m: conflict threshold ``delta``, metres (> 0).
        local_time_s: ``T``, seconds (> 0).
        time_bin_s: time resolution of the summary, seconds (> 0).
        min_points: a conflict needs at least this many conflicting points in the cube (>= 1).
        min_fraction: a conflict far apart in time needs at least this fraction of the cube's
            points too (in [0, 1)): a few returns from a far-away later pass do not make a
            visible second copy of a densely observed surface.
        groups: (N,) integer group per point (the true surface id); points co-observe only within
            their group. None = one group.
        drift_xyz: (N, 3) float64 the part of ``error_xyz`` due to the slow drift alone, metres.
            When given, a conflict far apart in time counts only if the drift parts differ by more
            than ``offset_m`` too (a local error seen again minutes later is not a missed loop
            closure). None = use ``error_xyz``.

    Returns:
        (N,) uint8 labels in {1, 2, 3}.

    Raises:
        ConfigError: non-positive parameters or arrays of mismatched lengths.
    """
    x = np.asarray(true_xyz, dtype=np.float64).reshape(-1, 3)
    e = np.asarray(error_xyz, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if not (x.shape[0] == e.shape[0] == t.shape[0]):
        raise ConfigError(
            f"truth_labels needs equal lengths, found {x.shape[0]} points, {e.shape[0]} errors, "
            f"{t.shape[0]} times"
        )
    for name, v in (("radius_m", radius_m), ("offset_m", offset_m), ("local_time_s", local_time_s),
                    ("time_bin_s", time_bin_s)):
        if not (np.isfinite(v) and v > 0):
            raise ConfigError(f"{name} must be a finite number > 0, found {v}")
    if int(min_points) < 1 or not (0.0 <= min_fraction < 1.0):
        raise ConfigError(f"min_points must be >= 1 and min_fraction in [0, 1), found {min_points}, "
                          f"{min_fraction}")
    n = x.shape[0]
    d = e if drift_xyz is None else np.asarray(drift_xyz, dtype=np.float64).reshape(-1, 3)
    if d.shape[0] != n:
        raise ConfigError(f"drift_xyz has {d.shape[0]} rows for {n} points")
    labels = np.ones(n, dtype=np.uint8)
    if n == 0:
        return labels

    cube = _cube_keys(x, radius_m)
    if groups is not None:
        gr = np.asarray(groups).astype(np.int64).reshape(-1)
        if gr.shape[0] != n:
            raise ConfigError(f"groups has {gr.shape[0]} values for {n} points")
        cube = np.unique(np.column_stack([gr, cube]), axis=0, return_inverse=True)[1].reshape(-1)
    order = np.argsort(cube, kind="stable")
    starts = _group_starts(cube[order])
    es = e[order]
    spread = np.maximum.reduceat(es, starts[:-1], axis=0) - np.minimum.reduceat(es, starts[:-1], axis=0)
    cand_cube = spread.max(axis=1) > offset_m / np.sqrt(3.0)
    sizes = np.diff(starts)
    cand_pts = order[np.repeat(cand_cube, sizes)]
    if cand_pts.size == 0:
        return labels

    # representatives: (cube, time bin, displacement cell)
    q = offset_m / 4.0
    cell = np.floor(e[cand_pts] / q).astype(np.int64)
    cell -= cell.min(axis=0)
    tb = np.floor(t[cand_pts] / time_bin_s).astype(np.int64)
    tb -= tb.min()
    rep_key = np.column_stack([cube[cand_pts], tb, cell])
    uniq, rep_of = np.unique(rep_key, axis=0, return_inverse=True)
    rep_of = rep_of.reshape(-1)
    n_rep = uniq.shape[0]
    cnt = np.bincount(rep_of, minlength=n_rep).astype(np.float64)
    rep_e = np.column_stack([np.bincount(rep_of, weights=e[cand_pts, k], minlength=n_rep)
                             for k in range(3)]) / cnt[:, None]
    rep_t = np.bincount(rep_of, weights=t[cand_pts], minlength=n_rep) / cnt
    rep_d = np.column_stack([np.bincount(rep_of, weights=d[cand_pts, k], minlength=n_rep)
                             for k in range(3)]) / cnt[:, None]
    rep_cube = uniq[:, 0]  # np.unique sorts rows, so representatives are grouped by cube

    rstarts = _group_starts(rep_cube)
    g = np.diff(rstarts)
    near_cnt = np.zeros(n_rep)
    far_cnt = np.zeros(n_rep)
    # all ordered pairs within each cube, processed in chunks of cubes to bound memory
    pairs_per_cube = g.astype(np.int64) ** 2
    cum = np.cumsum(pairs_per_cube)
    c0 = 0
    while c0 < g.shape[0]:
        base = cum[c0 - 1] if c0 > 0 else 0
        c1 = int(np.searchsorted(cum, base + _MAX_PAIRS, side="right"))
        c1 = max(c1, c0 + 1)
        gg = g[c0:c1]
        ss = rstarts[c0:c1]
        # i runs over reps of these cubes; each i pairs with every rep of its cube
        i_idx = np.repeat(np.arange(ss[0], ss[-1] + gg[-1]), np.repeat(gg, gg))
        cube_of_i = np.repeat(np.arange(c1 - c0), gg * gg)
        within = np.arange(i_idx.shape[0]) - np.repeat(np.cumsum(gg * gg) - gg * gg, gg * gg)
        j_idx = ss[cube_of_i] + within % np.repeat(gg, gg * gg)
        disp = np.linalg.norm(rep_e[i_idx] - rep_e[j_idx], axis=1)
        conflict = disp > offset_m
        dt = np.abs(rep_t[i_idx] - rep_t[j_idx])
        near = conflict & (dt < local_time_s)
        far = conflict & (dt >= local_time_s)
        if drift_xyz is not None:
            far &= np.linalg.norm(rep_d[i_idx] - rep_d[j_idx], axis=1) > offset_m
        near_cnt += np.bincount(i_idx[near], weights=cnt[j_idx[near]], minlength=n_rep)
        far_cnt += np.bincount(i_idx[far], weights=cnt[j_idx[far]], minlength=n_rep)
        c0 = c1
    cube_total = np.repeat(np.add.reduceat(cnt, rstarts[:-1]), g)
    need_far = np.maximum(float(min_points), min_fraction * cube_total)
    rep_label = np.ones(n_rep, dtype=np.uint8)
    rep_label[far_cnt >= need_far] = 3
    rep_label[near_cnt >= min_points] = 2
    labels[cand_pts] = rep_label[rep_of]
    return labels
