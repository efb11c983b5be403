"""Finding the per-point time field of a map and the unit it is stored in.

Detection order (DESIGN.md, "Files"):

1. **Field**: the first of :data:`TIME_FIELD_CANDIDATES` present in the file (case-insensitive; also
   with CloudCompare's ``scalar_`` prefix, ``scalar_GpsTime``), unless the caller names the field.
2. **Unit**, unless the caller gives it:

   a. the name decides when it carries a unit: a ``_ns`` / ``nsec`` suffix -> ns, ``_us`` / ``usec`` /
      ``utime`` -> us, ``_ms`` / ``msec`` -> ms, ``_s`` / ``sec`` -> s; GPS time (``gps_time``) is
      always seconds (LAS);
   b. values that look like Unix time (every value within 1e9 .. 4.1e9 s, i.e. 2001 .. 2099) in s, ms,
      us or ns decide that unit;
   c. integer values spanning more than 1e6 ticks are nanoseconds: an integer clock must resolve
      the microseconds between laser returns, and ns is what ROS 2, Ouster and Livox record;
   d. otherwise the *spread* (max - min) decides, assuming a map is recorded over less than about
      11 days: spread > 1e12 -> ns, > 1e9 -> us, > 1e6 -> ms, else s.

   Rules b-d look at the middle 99.9% of the values (:data:`BULK_SHARE`) when there are enough of
   them (:data:`BULK_MIN_POINTS`): one lost or garbage stamp of a driver packet (1e12 among
   seconds of a recording) must not turn the whole map's seconds into microseconds.
3. **Stray times** (:func:`stray_times`): a time farther from the middle 99.9% of the map's times
   than :data:`STRAY_SPANS` times their span (at least :data:`STRAY_MIN_S`) is no time of this
   recording; readers leave such points out of the analysis like a non-finite time (kept in
   every file written, with a notice).

   The rule that decided is recorded (``PointMap.metadata["time_unit_reason"]``) so a wrong guess is
   easy to spot and to override with ``time_unit=``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from mapquality.errors import MapFormatError

TimeUnit = Literal["s", "ms", "us", "ns"]
TimeUnitArg = Literal["auto", "s", "ms", "us", "ns"]

#: Names tried, in priority order, for the per-point time field (compared case-insensitively).
TIME_FIELD_CANDIDATES: tuple[str, ...] = (
    "time",
    "t",
    "timestamp",
    "time_stamp",
    "gps_time",
    "gpstime",
    "t_ns",
    "t_us",
    "t_ms",
    "timestamp_ns",
    "timestamp_us",
    "timestamp_ms",
    "time_ns",
    "time_us",
    "time_ms",
    "offset_time",
    "utime",
    "stamp",
    "times",
)

#: The prefix CloudCompare gives the scalar fields it writes to PLY (``scalar_GpsTime``): a time
#: field is found under its name without it.
_SCALAR_PREFIX = "scalar_"

#: Ticks per second of each unit (exact in float64).
UNIT_SCALE: dict[str, int] = {"s": 1, "ms": 1_000, "us": 1_000_000, "ns": 1_000_000_000}

_UNIX_LOW_S = 1.0e9  # 2001-09-09
_UNIX_HIGH_S = 4.1e9  # 2099-12-04


def find_time_field(names: list[str], requested: str | None = None) -> str | None:
    """The name of the time field among ``names``.

    Args:
        names: the per-point field names of a file, in file order.
        requested: a field the caller names (case-insensitive); it must exist.

    Returns:
        The field's name as spelled in the file, or None when no candidate is present.

    Raises:
        MapFormatError: ``requested`` is not among ``names``.
    """
    lower = {n.lower(): n for n in reversed(names)}  # first spelling wins on case clashes
    for n in reversed(names):  # CloudCompare writes a PLY's scalar fields as "scalar_<name>"
        if n.lower().startswith(_SCALAR_PREFIX) and n.lower()[len(_SCALAR_PREFIX):] not in lower:
            lower.setdefault(n.lower()[len(_SCALAR_PREFIX):], n)
    if requested is not None:
        found = lower.get(requested.lower())
        if found is None:
            raise MapFormatError(
                f"time field '{requested}' not found (fields: {', '.join(names) or 'none'})"
            )
        return found
    for cand in TIME_FIELD_CANDIDATES:
        if cand in lower:
            return lower[cand]
    return None


#: The share of the values, in the middle, that rules 2b-2d and the stray test go by.
BULK_SHARE = 0.999
#: ... when there are at least this many (fewer: all of them; a stray among a few cannot be told).
BULK_MIN_POINTS = 2000
#: A time farther than this many spans of the bulk from it is a stray (rule 3) ...
STRAY_SPANS = 10.0
#: ... and at least this far, seconds (a recording of a fraction of a second still has a clock).
STRAY_MIN_S = 60.0


def _bulk(values: np.ndarray) -> tuple[float, float]:
    """The lowest and highest of the middle :data:`BULK_SHARE` of ``values`` (finite, 1-D), or
    their min and max when there are fewer than :data:`BULK_MIN_POINTS`."""
    if values.size < BULK_MIN_POINTS:
        return float(values.min()), float(values.max())
    cut = 0.5 * (1.0 - BULK_SHARE)
    lo, hi = np.quantile(values, [cut, 1.0 - cut], method="nearest")
    return float(lo), float(hi)


def stray_times(times_s: np.ndarray) -> np.ndarray:
    """(N,) bool: the times of ``times_s`` (seconds; non-finite ones are not strays) that lie
    farther from the middle of the map's times than :data:`STRAY_SPANS` times its span, and at
    least :data:`STRAY_MIN_S` (module docstring, rule 3). All False for fewer than
    :data:`BULK_MIN_POINTS` finite times."""
    t = np.asarray(times_s, dtype=np.float64)
    fin = np.isfinite(t)
    out = np.zeros(t.shape, dtype=bool)
    if int(fin.sum()) < BULK_MIN_POINTS:
        return out
    lo, hi = _bulk(t[fin] if not fin.all() else t)
    reach = max(STRAY_SPANS * (hi - lo), STRAY_MIN_S)
    out[fin] = (t[fin] < lo - reach) | (t[fin] > hi + reach)
    return out


def unit_from_name(name: str) -> TimeUnit | None:
    """The unit a field name states, or None (rule 2a of the module docstring)."""
    n = name.lower().removeprefix(_SCALAR_PREFIX)
    if n in ("gps_time", "gpstime"):
        return "s"
    if n.endswith(("_ns", "nsec", "nanoseconds")):
        return "ns"
    if n.endswith(("_us", "usec", "microseconds")) or n == "utime":
        return "us"
    if n.endswith(("_ms", "msec", "milliseconds")):
        return "ms"
    if n.endswith(("_s", "_sec", "seconds")):
        return "s"
    return None


def detect_time_unit(name: str, values: np.ndarray) -> tuple[TimeUnit, str]:
    """Guess the unit of a time field (rules 2a-2d of the module docstring).

    Args:
        name: the field name in the file.
        values: (N,) the raw time values, any numeric dtype; non-finite values are ignored.

    Returns:
        ``(unit, reason)``, the reason being a short phrase for logs and metadata.
    """
    by_name = unit_from_name(name)
    if by_name is not None:
        return by_name, f"field name '{name}'"
    v = np.asarray(values)
    if v.dtype.kind == "f":
        fin = np.isfinite(v)
        if not fin.all():  # copy only when there is something to drop
            v = v[fin]
    if v.size == 0:
        return "s", "no finite values (seconds assumed)"
    lo, hi = _bulk(v)  # the middle 99.9%: a stray stamp does not decide the unit
    for unit in ("s", "ms", "us", "ns"):
        scale = UNIT_SCALE[unit]
        if _UNIX_LOW_S * scale <= lo and hi <= _UNIX_HIGH_S * scale:
            return unit, f"values look like Unix time in {unit}"  # type: ignore[return-value]
    spread = hi - lo
    if v.dtype.kind in "iu" and spread > 1e6:
        return "ns", f"integer clock spanning {spread:.3g} ticks"
    if spread > 1e12:
        return "ns", f"spread {spread:.3g} > 1e12"
    if spread > 1e9:
        return "us", f"spread {spread:.3g} > 1e9"
    if spread > 1e6:
        return "ms", f"spread {spread:.3g} > 1e6"
    return "s", f"spread {spread:.3g} <= 1e6"


def _scale(unit: str) -> int:
    """Ticks a second of ``unit``; an unknown unit is an error."""
    if unit not in UNIT_SCALE:
        raise MapFormatError(f"time unit must be one of s, ms, us, ns; found '{unit}'")
    return UNIT_SCALE[unit]


def to_seconds(values: np.ndarray, unit: str) -> np.ndarray:
    """Convert raw time values to float64 seconds.

    Integer ticks are split into whole seconds and a remainder before the conversion, so a 64-bit
    nanosecond Unix stamp is rounded once (to float64's ~0.2 us at 1.7e9 s), not twice.

    Args:
        values: (N,) numeric.
        unit: one of ``s``, ``ms``, ``us``, ``ns``.

    Returns:
        (N,) float64 seconds.

    Raises:
        MapFormatError: an unknown unit.
    """
    scale = _scale(unit)
    v = np.asarray(values)
    if v.dtype.kind in "iu" and scale > 1:
        whole, rem = np.divmod(v.astype(np.int64) if v.dtype.kind == "i" else v, scale)
        return whole.astype(np.float64) + rem.astype(np.float64) / scale
    out = v.astype(np.float64)
    return out / scale if scale > 1 else out


def from_seconds(seconds: np.ndarray, unit: str, dtype: np.dtype | str) -> np.ndarray:
    """The raw values :func:`to_seconds` reads as ``seconds``: in ``unit``, as ``dtype`` (an
    integer type rounded to the nearest tick, whole seconds and the remainder apart so that the
    remainder is not rounded with the seconds; non-finite seconds give 0 there).

    Raises:
        MapFormatError: an unknown unit.
    """
    scale = _scale(unit)
    dt = np.dtype(dtype)
    t = np.asarray(seconds, dtype=np.float64)
    if dt.kind not in "iu":
        return (t * scale if scale > 1 else t).astype(dt)
    t = np.where(np.isfinite(t), t, 0.0)
    whole = np.floor(t)
    ticks = whole.astype(np.int64) * np.int64(scale) + np.round((t - whole) * scale).astype(np.int64)
    return ticks.astype(dt)


#: A time field that restarts at least this many times in file order, each run covering most of
#: its span, is per-scan offsets, not a clock (:func:`restarting_runs`).
MIN_RESTART_RUNS = 10
#: ... with runs of at least this many points (median): a clock in random point order drops back
#: all the time too, but in runs of a point or two (a thinned map keeps a few dozen points a scan).
MIN_RUN_POINTS = 20


def restarting_runs(times_s: np.ndarray) -> int | None:
    """How many runs a time field restarts in, when it is per-scan offsets rather than a clock,
    else None.

    An accumulated map saved scan by scan with each point's time *within its scan* (0 .. 0.1 s
    for every scan: some SLAM systems' saved maps, a ``curvature`` or ``time`` field kept from the
    driver) makes every scan look built at the same instants: the copies the two stages look for
    would all be "built at once" and dismissed as structure. Its signature in file order: at
    least :data:`MIN_RESTART_RUNS` runs that each climb over most of the span (a median run
    covering half of it or more) and hold :data:`MIN_RUN_POINTS` points or more (median), mostly
    increasing within (90% of the steps), separated by drops of over half the span. A clock in
    time order has no such drops; one in random order drops constantly but in runs of a point or
    two; keyframes in another order than time each cover a small part of a long span.
    """
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if t.size < MIN_RESTART_RUNS * MIN_RUN_POINTS:
        return None
    span = float(t.max() - t.min())
    if not span > 0:
        return None
    d = np.diff(t)
    drops = np.flatnonzero(d < -0.5 * span)
    if drops.size + 1 < MIN_RESTART_RUNS:
        return None
    starts = np.r_[0, drops + 1]
    ends = np.r_[drops + 1, t.size]
    if float(np.median(ends - starts)) < MIN_RUN_POINTS:
        return None
    cover = np.maximum.reduceat(t, starts) - np.minimum.reduceat(t, starts)
    if float(np.median(cover)) < 0.5 * span:
        return None
    within = np.ones(d.size, dtype=bool)
    within[drops] = False
    if float(np.mean(d[within] >= 0)) < 0.9:
        return None
    return int(starts.size)


#: Per-point times within this of a reference instant (seconds: a day) are on its clock already,
#: rather than offsets from it.
SAME_CLOCK_S = 86_400.0


def on_clock_of(times_s: np.ndarray, reference_s: float) -> bool:
    """Whether per-point times are on the clock of ``reference_s`` (an E57 scan's start, a ROS
    message's stamp): their median within :data:`SAME_CLOCK_S` of it, rather than seconds since
    it. False when no time is finite."""
    finite = np.asarray(times_s, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    return finite.size > 0 and float(np.median(np.abs(finite - reference_s))) <= SAME_CLOCK_S
