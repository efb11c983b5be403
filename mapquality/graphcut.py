"""Exact MAP of a binary pairwise model with agreement rewards, by one s-t minimum cut.

The model scores a labelling ``y in {+1, -1}^N`` as

    S(y) = sum_i ( [y_i = +1] * unary_pos_i + [y_i = -1] * unary_neg_i )
         + sum_(i,j) ( pair_pp_ij * [y_i = y_j = +1] + pair_nn_ij * [y_i = y_j = -1] )

and :func:`map_graphcut` returns ``argmax_y S(y)`` (equivalently ``argmin`` of the energy
``E(y) = -S(y)``, :func:`labelling_energy`). With ``pair_pp, pair_nn >= 0`` only agreeing pairs are
rewarded, so every pairwise energy satisfies ``E(+,+) + E(-,-) <= E(+,-) + E(-,+)`` (submodular)
and one minimum cut gives the global optimum (Kolmogorov & Zabih 2004).

Construction. Node ``i`` lies in the source segment (``x_i = 0``) when ``y_i = +1`` and in the sink
segment (``x_i = 1``) when ``y_i = -1``. An edge's energy table ``A = E(0,0) = -pp``,
``B = E(0,1) = 0``, ``C = E(1,0) = 0``, ``D = E(1,1) = -nn`` is rewritten exactly as

    A + (C - A) x_i + (D - C) x_j + (B + C - A - D) (1 - x_i) x_j,

i.e. a constant, ``+pp`` on ``x_i``, ``-nn`` on ``x_j`` and a non-negative cut cost ``pp + nn`` on
the arc ``i -> j``. All linear terms are collected per node into one terminal arc (source side when
the coefficient of ``x_i`` is positive, sink side otherwise), so every capacity is non-negative.

Ties. When several labellings share the optimal score, the minimiser set of a submodular function is
a lattice and the Boykov-Kolmogorov solver, asked for the segment of nodes outside both search trees
with the default "source", returns the maximal source set: the optimum whose set of ``+1`` nodes
is the union of the ``+1`` sets of all optima. So ties are resolved towards ``+1`` ("plausible"),
deterministically; an isolated node with equal unaries gets ``+1``. (Exact ties need exactly
representable scores; with general floats, round-off decides between labellings within ~1e-12.)
"""

from __future__ import annotations

import logging

import maxflow
import numpy as np

from mapquality.errors import GraphFormatError

logger = logging.getLogger(__name__)

__all__ = ["labelling_energy", "map_graphcut", "validate_edges"]


def validate_edges(edges: np.ndarray, n_nodes: int, *, what: str = "edges") -> np.ndarray:
    """Check an undirected edge list and return it as a contiguous (E, 2) int64 array.

    Args:
        edges: (E, 2) integer node indices in ``[0, n_nodes)``, ``i != j``, each unordered pair at
            most once. ``E = 0`` is allowed (shape (0, 2) or an empty array).
        n_nodes: number of nodes N.
        what: name used in error messages.

    Returns:
        (E, 2) int64 copy-free view where possible.

    Raises:
        GraphFormatError: wrong shape or dtype, out-of-range index, self-loop or duplicate pair.
    """
    arr = np.asarray(edges)
    if arr.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise GraphFormatError(f"{what}: expected shape (E, 2), found {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise GraphFormatError(f"{what}: expected an integer array, found dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.int64)
    lo, hi = int(arr.min()), int(arr.max())
    if lo < 0 or hi >= n_nodes:
        raise GraphFormatError(
            f"{what}: expected node indices in [0, {n_nodes}), found range [{lo}, {hi}]"
        )
    loops = arr[:, 0] == arr[:, 1]
    if loops.any():
        k = int(np.flatnonzero(loops)[0])
        raise GraphFormatError(f"{what}: expected i != j, found self-loop at row {k} ({arr[k, 0]})")
    key = np.minimum(arr[:, 0], arr[:, 1]) * n_nodes + np.maximum(arr[:, 0], arr[:, 1])
    if np.unique(key).size != key.size:
        raise GraphFormatError(
            f"{what}: expected each undirected pair once, found {key.size - np.unique(key).size} "
            "duplicate(s)"
        )
    return arr


def _vector(values: np.ndarray, n: int, name: str, *, nonneg: bool = False) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != (n,):
        raise GraphFormatError(f"{name}: expected shape ({n},), found {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise GraphFormatError(f"{name}: expected finite values, found NaN or inf")
    if nonneg and arr.size and float(arr.min()) < 0.0:
        raise GraphFormatError(
            f"{name}: expected >= 0 (submodular agreement rewards), found min {float(arr.min())}"
        )
    return arr


def labelling_energy(
    unary_pos: np.ndarray,
    unary_neg: np.ndarray,
    edges: np.ndarray,
    pair_pp: np.ndarray,
    pair_nn: np.ndarray,
    y: np.ndarray,
) -> float:
    """Energy ``E(y) = -S(y)`` of a labelling (lower is better); see the module docstring.

    Args:
        unary_pos, unary_neg: (N,) float64 scores for ``y_i = +1`` / ``y_i = -1``.
        edges: (E, 2) int node pairs.
        pair_pp, pair_nn: (E,) float64 rewards for ``y_i = y_j = +1`` / ``y_i = y_j = -1``.
        y: (N,) int labels in {+1, -1}.

    Returns:
        The energy (a Python float).
    """
    y = np.asarray(y)
    pos = y == 1
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    pp = pos[e[:, 0]] & pos[e[:, 1]]
    nn = ~pos[e[:, 0]] & ~pos[e[:, 1]]
    score = (
        np.sum(np.where(pos, unary_pos, unary_neg))
        + np.sum(np.asarray(pair_pp)[pp])
        + np.sum(np.asarray(pair_nn)[nn])
    )
    return -float(score)


def map_graphcut(
    unary_pos: np.ndarray,
    unary_neg: np.ndarray,
    edges: np.ndarray,
    pair_pp: np.ndarray,
    pair_nn: np.ndarray,
) -> np.ndarray:
    """Exact MAP labelling ``argmax_y S(y)`` by one minimum cut (PyMaxflow, Boykov-Kolmogorov).

    Args:
        unary_pos: (N,) float64 score of ``y_i = +1``.
        unary_neg: (N,) float64 score of ``y_i = -1``.
        edges: (E, 2) int node pairs, ``i != j``, each unordered pair once.
        pair_pp: (E,) float64 >= 0, reward when both ends are ``+1``.
        pair_nn: (E,) float64 >= 0, reward when both ends are ``-1``.

    Returns:
        (N,) int64 labels in {+1, -1}; ties go to ``+1`` (see the module docstring).

    Raises:
        GraphFormatError: shapes disagree, values are not finite, a reward is negative, or the
            edge list is invalid (see :func:`validate_edges`).
    """
    up = np.asarray(unary_pos, dtype=np.float64)
    if up.ndim != 1:
        raise GraphFormatError(f"unary_pos: expected shape (N,), found {up.shape}")
    n = up.shape[0]
    up = _vector(up, n, "unary_pos")
    un = _vector(unary_neg, n, "unary_neg")
    e = validate_edges(edges, n)
    n_e = e.shape[0]
    pp = _vector(pair_pp, n_e, "pair_pp", nonneg=True)
    nn = _vector(pair_nn, n_e, "pair_nn", nonneg=True)
    if n == 0:
        return np.zeros(0, dtype=np.int64)

    # Coefficient of x_i (x_i = 1 <=> y_i = -1) in the energy, up to a constant.
    coef = up - un
    if n_e:
        coef += np.bincount(e[:, 0], weights=pp, minlength=n)
        coef -= np.bincount(e[:, 1], weights=nn, minlength=n)
    g = maxflow.Graph[float](n, n_e)
    ids = g.add_nodes(n)
    # Cost paid when x_i = 1 (sink side) goes on the source arc; when x_i = 0, on the sink arc.
    g.add_grid_tedges(ids, np.maximum(coef, 0.0), np.maximum(-coef, 0.0))
    if n_e:
        g.add_edges(e[:, 0], e[:, 1], pp + nn, np.zeros(n_e))
    g.maxflow()
    sink = g.get_grid_segments(ids)
    return np.where(sink, -1, 1).astype(np.int64)
