"""Tests of mapquality.voxels: grid look-ups, connected components, moments and eigenvectors,
with exact answers on tiny hand-made inputs and brute-force references."""

from __future__ import annotations

import numpy as np
import pytest

import mapquality.voxels as vx
from mapquality.voxels import (
    OFFSETS_27,
    connected_components,
    eigh3,
    group_moments,
    smallest_eigvec,
    sorted_group_moments,
    voxelize,
)


def test_connected_components_exact() -> None:
    # {0, 3, 5}, {1}, {2, 6}, {4}: numbered by their smallest node; a self loop and a repeated
    # edge change nothing
    n, count = 7, 4
    ei = np.array([0, 3, 2, 1, 5])
    ej = np.array([3, 5, 6, 1, 3])
    got_count, label = connected_components(n, ei, ej)
    assert got_count == count
    assert label.tolist() == [0, 1, 2, 0, 3, 0, 2]
    assert connected_components(3, np.zeros(0, int), np.zeros(0, int))[1].tolist() == [0, 1, 2]


def test_connected_components_long_chain_in_reverse_order() -> None:
    n = 50_000
    ei = np.arange(n - 1)[::-1].copy()
    count, label = connected_components(n, ei, ei + 1)
    assert count == 1 and not label.any()


def test_connected_components_match_scipy() -> None:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as scipy_cc

    rng = np.random.default_rng(0)
    for n, e in [(10, 4), (1000, 700), (20_000, 15_000), (20_000, 40_000)]:
        ei, ej = rng.integers(0, n, e), rng.integers(0, n, e)
        count, label = scipy_cc(coo_matrix((np.ones(e), (ei, ej)), shape=(n, n)), directed=False)
        got_count, got = connected_components(n, ei, ej)
        assert got_count == count
        assert np.array_equal(got, label)


def _grid() -> vx.VoxelGrid:
    # 1 m cells: (0,0,0) twice, (1,0,0), (3,0,0), (1,1,1)
    pts = np.array(
        [[0.2, 0.2, 0.2], [0.7, 0.5, 0.1], [1.5, 0.5, 0.5], [3.5, 0.5, 0.5], [1.5, 1.5, 1.5]]
    )
    return voxelize(pts, 1.0)


def test_grid_neighbours_exact() -> None:
    g = _grid()
    assert g.n_cells == 4 and g.counts.tolist() == [2, 1, 1, 1]
    nb = g.neighbours()
    assert nb.shape == (27, 4)
    offsets = [tuple(o) for o in OFFSETS_27.tolist()]

    def cell(ijk: tuple[int, int, int]) -> int:
        return int(np.flatnonzero((g.ijk == np.array(ijk) + 1).all(axis=1))[0])  # +1: margin

    a, b, c, d = cell((0, 0, 0)), cell((1, 0, 0)), cell((3, 0, 0)), cell((1, 1, 1))
    around_a = {offsets[j]: int(nb[j, a]) for j in range(27) if nb[j, a] >= 0}
    assert around_a == {(0, 0, 0): a, (1, 0, 0): b, (1, 1, 1): d}
    assert sorted(int(x) for x in nb[:, c] if x >= 0) == [c]  # (3,0,0) is alone
    around_d = {offsets[j] for j in range(27) if nb[j, d] >= 0}
    assert around_d == {(0, 0, 0), (-1, -1, -1), (0, -1, -1)}


def test_grid_find_dense_table_and_binary_search_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 20, (3000, 3))
    dense = voxelize(pts, 0.7)
    nb_dense = dense.neighbours()
    assert dense._table is not None
    monkeypatch.setattr(vx, "DENSE_MIN_KEYS", 0)
    monkeypatch.setattr(vx, "DENSE_KEYS_PER_CELL", 0)
    searched = voxelize(pts, 0.7)
    assert np.array_equal(searched.neighbours(), nb_dense)
    assert searched._table is None
    q = np.concatenate([searched.keys, searched.keys + 1])
    assert np.array_equal(searched.find(q), dense.find(q))


def test_cell_of_point_is_lazy_and_exact() -> None:
    g = _grid()
    assert g._cell_of_point is None
    cop = g.cell_of_point
    for c in range(g.n_cells):
        assert set(np.flatnonzero(cop == c)) == set(g.order[g.starts[c] : g.starts[c + 1]])


def _brute_moments(xyz: np.ndarray, group: np.ndarray, G: int) -> tuple[np.ndarray, np.ndarray]:
    cen = np.zeros((G, 3))
    cov = np.zeros((G, 3, 3))
    for k in range(G):
        q = xyz[group == k]
        if len(q):
            cen[k] = q.mean(axis=0)
            cov[k] = (q - cen[k]).T @ (q - cen[k]) / len(q)
    return cen, cov


def test_moments_match_brute_force() -> None:
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(500, 3)) * [3.0, 1.0, 0.1] + 100.0
    group = np.sort(rng.integers(0, 40, 500))
    G = int(group.max()) + 1
    cen, cov = _brute_moments(xyz, group, G)
    counts, c2, v2 = group_moments(xyz, group, G)
    assert np.array_equal(counts, np.bincount(group, minlength=G))
    assert np.allclose(c2, cen, atol=1e-12) and np.allclose(v2, cov, atol=1e-12)
    used = np.flatnonzero(counts)
    starts = np.r_[np.searchsorted(group, used), len(group)]
    c3, v3 = sorted_group_moments(xyz, starts)
    assert np.allclose(c3, cen[used], atol=1e-12) and np.allclose(v3, cov[used], atol=1e-12)


def test_smallest_eigvec_matches_eigh_and_handles_degenerate_matrices() -> None:
    rng = np.random.default_rng(4)
    a = rng.normal(size=(300, 10, 3)) * [1.0, 0.5, 0.02]
    cov = np.einsum("kni,knj->kij", a, a) / 10
    cov = np.concatenate([cov, [np.eye(3), np.diag([1.0, 1.0, 2.0]), np.diag([1.0, 2.0, 2.0])]])
    cov = np.concatenate([cov, np.zeros((1, 3, 3))])
    v = smallest_eigvec(cov)
    ev, vecs = eigh3(cov)
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0)
    # an eigenvector of the smallest eigenvalue
    assert np.allclose(np.einsum("kij,kj->ki", cov, v), ev[:, :1] * v, atol=1e-9)
    # the same direction as eigh3's first column where that eigenvalue is simple
    simple = ev[:, 1] - ev[:, 0] > 1e-6
    assert np.allclose(np.abs(np.einsum("ki,ki->k", v[simple], vecs[simple, :, 0])), 1.0)
    ref = np.linalg.eigh(cov[:300])[1][:, :, 0]
    assert np.allclose(np.abs(np.einsum("ki,ki->k", v[:300], ref)), 1.0, atol=1e-9)
