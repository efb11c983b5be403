"""Shared helpers for the benchmarks: cached synthetic maps, peak memory, a table printer."""

from __future__ import annotations

import json
import os
import resource
import time
from pathlib import Path

import numpy as np

CACHE = Path(os.environ.get("MAPQUALITY_BENCH_CACHE", Path(__file__).resolve().parent / ".cache"))


def synth_map(preset: str, seed: int, n_points: int | None = None):
    """``synthesize(preset, seed)``, cached as NPZ under bench/.cache (deterministic by seed)."""
    from mapquality.io import read_map, write_map
    from mapquality.synth import synthesize

    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"{preset}_{seed}_{n_points or 'default'}.npz"
    if path.exists():
        return read_map(path)
    pmap = synthesize(preset=preset, seed=seed, n_points=n_points)
    write_map(path, pmap)
    path.with_suffix(".json").write_text(json.dumps(pmap.metadata))
    return read_map(path)


def synth_metadata(preset: str, seed: int, n_points: int | None = None) -> dict:
    """The generator's metadata of ``synth_map(preset, seed)`` (its error windows, drift...): the
    NPZ keeps no metadata, so it is cached beside it (made again if missing)."""
    from mapquality.synth import synthesize

    path = CACHE / f"{preset}_{seed}_{n_points or 'default'}.json"
    if not path.exists():
        CACHE.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(synthesize(preset=preset, seed=seed, n_points=n_points).metadata))
    return json.loads(path.read_text())


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Timer:
    def __enter__(self) -> Timer:
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.seconds = time.perf_counter() - self.t0


def table(rows: list[list[object]], header: list[str]) -> str:
    cells = [[str(c) for c in header]] + [[f"{c:.4g}" if isinstance(c, float) else str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def fmt_cm(cm) -> str:
    return "[" + " / ".join(" ".join(f"{v:4d}" for v in row) for row in np.asarray(cm)) + "]"
