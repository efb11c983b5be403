"""Shared test builders: plane point samplers and the location of ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path | None:
    """The third-party test data folder (``shared/data`` beside the checkout), or None."""
    env = os.environ.get("MAPQUALITY_SHARED_DATA")
    candidates = [Path(env)] if env else []
    candidates += [REPO.parent / "shared" / "data", REPO.parent.parent / "shared" / "data"]
    for c in candidates:
        if c.is_dir():
            return c
    return None


@pytest.fixture
def shared_data() -> Path:
    d = shared_data_dir()
    if d is None:
        pytest.skip("../shared/data is absent: the real third-party point clouds are not available here")
    return d


def sample_plane(
    rng: np.random.Generator,
    origin: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    size_u: float,
    size_v: float,
    *,
    spacing: float = 0.05,
    sigma: float = 0.0,
) -> np.ndarray:
    """Points on the rectangle origin + a*u + b*v (a in [0,size_u], b in [0,size_v]) with noise.

    Returns:
        (K, 3) float64 metres: a jittered grid at ``spacing``, plus Gaussian noise of ``sigma``
        along the plane normal.
    """
    u = np.asarray(u, float) / np.linalg.norm(u)
    v = np.asarray(v, float) / np.linalg.norm(v)
    n = np.cross(u, v)
    na, nb = max(int(size_u / spacing), 1), max(int(size_v / spacing), 1)
    a, b = np.meshgrid((np.arange(na) + 0.5) * size_u / na, (np.arange(nb) + 0.5) * size_v / nb)
    a = a.ravel() + rng.uniform(-0.2, 0.2, a.size) * spacing
    b = b.ravel() + rng.uniform(-0.2, 0.2, b.size) * spacing
    pts = np.asarray(origin, float) + a[:, None] * u + b[:, None] * v
    if sigma > 0:
        pts = pts + rng.normal(0.0, sigma, a.size)[:, None] * n
    return pts


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
