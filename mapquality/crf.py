"""A binary pairwise CRF over the patch graph: pseudo-likelihood learning, graph-cut MAP, BP confidence.

Model (DESIGN, "Pipeline"). Labels ``y_i in {+1, -1}`` (+1 = the stage's "negative" class, e.g.
plausible). Node features ``phi_i`` (N, F), standardised by the caller; a bias column of ones is
appended here, ``phi~_i = [phi_i, 1]`` (F + 1,). Edge features ``e_ij`` (E, G) in [0, 1]
(1 = compatible). With ``pairwise="agreement"`` (the default):

    log p(y|x) = sum_i y_i * (w . phi~_i)
               + sum_ij sum_g ( lam_pos_g * e_ijg * [y_i = y_j = +1]
                              + lam_neg_g * (1 - e_ijg) * [y_i = y_j = -1] )  -  log Z(x)

with ``lam_pos, lam_neg >= 0`` (L-BFGS-B bounds), so only agreeing pairs are rewarded: every edge
is submodular and the MAP is exact by one graph cut (:func:`mapquality.graphcut.map_graphcut`).
A compatible edge pulls both ends towards +1; an incompatible one (a bad alignment) pulls *both*
towards -1. ``tied_edge_weights=True`` forces ``lam_pos = lam_neg`` per feature.
``pairwise="ising"`` is the paper's flavour, ``lam_g * x_ijg * y_i * y_j`` (the CRF-toolbox
form), written up to a per-edge constant as an agreement reward ``lam_g * e_ijg * [y_i = y_j]``;
it has one weight per edge feature (``edge_weights_pos_ == edge_weights_neg_``).

Learning: maximum pseudo-likelihood (Besag 1975). Node i's conditional given its neighbours is a
logistic model, ``p(y_i = +1 | y_N(i)) = sigmoid(D_i)`` with

    D_i = 2 w . phi~_i + sum_j in N(i) ( pp_ij [y_j = +1] - nn_ij [y_j = -1] ),

``pp_ij = lam_pos . e_ij`` and ``nn_ij = lam_neg . (1 - e_ij)``; ``D_i`` is linear in the
parameters, so PL is a (concave) logistic regression on ``[2 phi~_i, P_i, -M_i]`` where ``P_i``
and ``M_i`` are neighbour sums of edge features computed with one sparse incidence product. We
minimise ``sum_i c_i * softplus(-y_i D_i) + l2/2 * ||theta without the bias||^2`` (``c_i`` the
class weight; divided by ``sum c_i`` internally, which changes nothing but the conditioning).
Label 0 = unknown: such nodes contribute no PL term and are left out of their neighbours' sums,
i.e. we maximise the pseudo-likelihood of the model restricted to the subgraph induced by the
labelled nodes. The optimiser always starts from zero, so a refit equals a fresh fit.

Confidence: :meth:`BinaryCRF.predict_proba` returns loopy belief-propagation (sum-product) marginals
``P(y_i = +1 | x)`` -- exact on trees and forests, usually well calibrated on sparse graphs such as
the patch graph (degree ~4), and cheap (vectorised over directed edges, damped, <= 200 sweeps).
The local conditional given the MAP neighbours is overconfident (neighbours are taken as certain)
and mean field is overconfident by construction, hence BP. The MAP labelling (:meth:`predict`) is
joint, so a node's MAP label can disagree with its marginal's majority in rare frustrated cases.
With class weights the marginals are those of the re-weighted training set (``"balanced"``: as if
both classes were equally common), and a model's own form bends them too, so
:meth:`BinaryCRF.fit_calibration` fits ``P = expit(a h + b)`` to the BP log-odds ``h`` of labelled
graphs (Platt scaling, unweighted: the data's own class shares) and
:meth:`BinaryCRF.calibrated_proba` applies it.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.sparse
import scipy.special

from mapquality.errors import (
    GraphFormatError,
    ModelFormatError,
    NotFittedError,
    TrainingDataError,
)
from mapquality.graphcut import labelling_energy, map_graphcut, validate_edges

logger = logging.getLogger(__name__)

__all__ = [
    "BinaryCRF",
    "GraphSample",
    "PLDesign",
    "bp_marginals",
    "build_pl_design",
    "pseudo_likelihood_objective",
]

#: L-BFGS-B bounds of a node weight by its sign constraint (``BinaryCRF(node_signs=...)``).
#: ``UNUSED`` holds the weight at 0: the feature is not used.
UNUSED = 2
_SIGN_BOUNDS: dict[int, tuple[float | None, float | None]] = {
    1: (0.0, None), -1: (None, 0.0), 0: (None, None), UNUSED: (0.0, 0.0),
}

GraphSample = tuple[np.ndarray, np.ndarray, np.ndarray]
"""``(node_features (N, F) float64, edges (E, 2) int64, edge_features (E, G) float64 in [0, 1])``."""

Pairwise = Literal["agreement", "ising"]
ClassWeight = None | Literal["balanced"] | Mapping[int, float]

_FORMAT = "mapquality.BinaryCRF"
_FORMAT_VERSION = 1
_BP_MAX_ITER = 200
# L-BFGS-B stops on the projected gradient (``tol``) or when an iteration lowers the (normalised,
# O(1)) objective by less than 1e-8 relative. Measured on a synthetic paper map with stage 1's
# ~180 step columns: 1e-8 instead of ~10 machine epsilons stops after ~300 instead of 500 (the
# cap) iterations, fits in a third of the time, and changes 0.3% of the unseen map's labels
# (accuracy equal to 4 decimals).
_FTOL = 1e-8


def single_threaded_blas() -> Any:
    """A context limiting BLAS to one thread (threadpoolctl), or a no-op without threadpoolctl.

    The CRF fit's matrix-vector products are too small for BLAS threads to pay, and on a busy
    machine OpenBLAS's spinning worker threads make them many times slower (measured here:
    `mapquality train` on a paper map 28 s with 2 threads, 18.6 s with 1, another job running).
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")
_BP_TOL = 1e-7
_BP_DAMPING = 0.3


@dataclass(frozen=True)
class _Graph:
    phi: np.ndarray  # (N, F + 1) with the bias column
    edges: np.ndarray  # (E, 2) int64
    ef: np.ndarray  # (E, G) float64

    @property
    def n(self) -> int:
        return int(self.phi.shape[0])


def _check_graph(
    graph: GraphSample, *, n_features: int | None = None, n_edge_features: int | None = None
) -> _Graph:
    """Validate one graph sample (raises GraphFormatError) and append the bias column."""
    if not isinstance(graph, (tuple, list)) or len(graph) != 3:
        raise GraphFormatError(
            "graph: expected a (node_features, edges, edge_features) triple, "
            f"found {type(graph).__name__}"
        )
    phi = np.asarray(graph[0], dtype=np.float64)
    if phi.ndim != 2:
        raise GraphFormatError(f"node_features: expected shape (N, F), found {phi.shape}")
    if not np.all(np.isfinite(phi)):
        raise GraphFormatError("node_features: expected finite values, found NaN or inf")
    if n_features is not None and phi.shape[1] != n_features:
        raise GraphFormatError(
            f"node_features: expected {n_features} features per node, found {phi.shape[1]}"
        )
    n = phi.shape[0]
    edges = validate_edges(graph[1], n)
    ef = np.asarray(graph[2], dtype=np.float64)
    if ef.ndim == 1 and ef.size == 0 and edges.shape[0] == 0:
        ef = np.zeros((0, 0 if n_edge_features is None else n_edge_features))
    if ef.ndim != 2 or ef.shape[0] != edges.shape[0]:
        raise GraphFormatError(
            f"edge_features: expected shape ({edges.shape[0]}, G), found {ef.shape}"
        )
    if n_edge_features is not None and ef.shape[1] != n_edge_features:
        raise GraphFormatError(
            f"edge_features: expected {n_edge_features} features per edge, found {ef.shape[1]}"
        )
    if ef.size and not (np.all(np.isfinite(ef)) and ef.min() >= 0.0 and ef.max() <= 1.0):
        raise GraphFormatError(
            f"edge_features: expected finite values in [0, 1], found range "
            f"[{np.nanmin(ef)}, {np.nanmax(ef)}]"
        )
    phi_b = np.concatenate([phi, np.ones((n, 1))], axis=1)
    return _Graph(phi_b, edges, ef)


def _check_labels(labels: np.ndarray, n: int, *, allow_unknown: bool) -> np.ndarray:
    arr = np.asarray(labels)
    if arr.shape != (n,):
        raise GraphFormatError(f"labels: expected shape ({n},), found {arr.shape}")
    allowed = (-1, 0, 1) if allow_unknown else (-1, 1)
    if arr.size and not np.all(np.isin(arr, allowed)):
        bad = np.unique(arr[~np.isin(arr, allowed)])[:5]
        raise GraphFormatError(f"labels: expected values in {set(allowed)}, found {bad.tolist()}")
    return arr.astype(np.int64)


def _edge_factors(ef: np.ndarray, pairwise: Pairwise) -> tuple[np.ndarray, np.ndarray]:
    """Per-edge factors multiplying lam_pos (for [++]) and lam_neg (for [--]); (E, G) each."""
    if pairwise == "agreement":
        return ef, 1.0 - ef
    return ef, ef


def _neighbour_sums(g: _Graph, y: np.ndarray, pairwise: Pairwise) -> tuple[np.ndarray, np.ndarray]:
    """P_i = sum over neighbours j with y_j = +1 of f_pos_ij; M_i likewise for y_j = -1 and f_neg.

    Neighbours with ``y_j = 0`` are skipped. Returns two (N, G) float64 arrays.
    """
    n, n_e = g.n, g.edges.shape[0]
    n_g = g.ef.shape[1]
    if n_e == 0:
        return np.zeros((n, n_g)), np.zeros((n, n_g))
    src = np.concatenate([g.edges[:, 0], g.edges[:, 1]])
    dst = np.concatenate([g.edges[:, 1], g.edges[:, 0]])
    f_pos, f_neg = _edge_factors(g.ef, pairwise)
    f_pos2 = np.concatenate([f_pos, f_pos])
    f_neg2 = np.concatenate([f_neg, f_neg])
    incidence = scipy.sparse.csr_matrix(
        (np.ones(2 * n_e), (src, np.arange(2 * n_e))), shape=(n, 2 * n_e)
    )
    yd = y[dst]
    p = incidence @ (f_pos2 * (yd == 1)[:, None])
    m = incidence @ (f_neg2 * (yd == -1)[:, None])
    return np.asarray(p), np.asarray(m)


def _n_edge_params(n_g: int, pairwise: Pairwise, tied: bool) -> int:
    return n_g if (tied or pairwise == "ising") else 2 * n_g


def _edge_columns(p: np.ndarray, m: np.ndarray, pairwise: Pairwise, tied: bool) -> np.ndarray:
    if tied or pairwise == "ising":
        return p - m
    return np.concatenate([p, -m], axis=1)


def _split_theta(
    theta: np.ndarray, n_f1: int, n_g: int, pairwise: Pairwise, tied: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w = theta[:n_f1]
    lam = theta[n_f1:]
    if tied or pairwise == "ising":
        return w, lam.copy(), lam.copy()
    return w, lam[:n_g].copy(), lam[n_g:].copy()


@dataclass(frozen=True)
class PLDesign:
    """The pseudo-likelihood as a weighted logistic regression (see the module docstring).

    Attributes:
        X: (L, F + 1 + K) float64, one row per labelled node: ``[2 phi~_i, edge columns]``; K is
            G (tied or ising) or 2G.
        y: (L,) float64 in {+1, -1}.
        c: (L,) float64 class weights.
        regularised: (F + 1 + K,) bool, False for the bias.
        n_features: F; n_edge_features: G.
    """

    X: np.ndarray
    y: np.ndarray
    c: np.ndarray
    regularised: np.ndarray
    n_features: int
    n_edge_features: int


def _as_samples(
    graphs: GraphSample | Sequence[GraphSample], labels: np.ndarray | Sequence[np.ndarray]
) -> tuple[list[GraphSample], list[np.ndarray]]:
    single = (
        isinstance(graphs, tuple)
        and len(graphs) == 3
        and isinstance(graphs[0], np.ndarray)
        and graphs[0].ndim == 2
    )
    if single:
        return [graphs], [np.asarray(labels)]  # type: ignore[list-item]
    g_list: list[GraphSample] = list(graphs)  # type: ignore[arg-type]
    l_list = [np.asarray(lab) for lab in labels]
    if len(g_list) != len(l_list):
        raise GraphFormatError(
            f"fit: expected one label array per graph, found {len(g_list)} graphs and "
            f"{len(l_list)} label arrays"
        )
    if not g_list:
        raise TrainingDataError("fit: expected at least one graph, found none")
    return g_list, l_list


def _class_weights(y: np.ndarray, class_weight: ClassWeight) -> np.ndarray:
    if class_weight is None:
        return np.ones(y.shape[0])
    if isinstance(class_weight, str):
        if class_weight != "balanced":
            raise ValueError(
                f"class_weight: expected None, 'balanced' or a dict, found {class_weight!r}"
            )
        n_pos = int(np.sum(y == 1))
        n_neg = y.shape[0] - n_pos
        w_pos = y.shape[0] / (2.0 * n_pos)
        w_neg = y.shape[0] / (2.0 * n_neg)
        return np.where(y == 1, w_pos, w_neg)
    cw = {int(k): float(v) for k, v in class_weight.items()}
    if set(cw) - {1, -1} or any(not (math.isfinite(v) and v > 0) for v in cw.values()):
        raise ValueError(
            f"class_weight: expected keys in {{1, -1}} with positive weights, found {cw}"
        )
    return np.where(y == 1, cw.get(1, 1.0), cw.get(-1, 1.0))


def build_pl_design(
    graphs: GraphSample | Sequence[GraphSample],
    labels: np.ndarray | Sequence[np.ndarray],
    *,
    pairwise: Pairwise = "agreement",
    tied_edge_weights: bool = False,
    class_weight: ClassWeight = None,
) -> PLDesign:
    """Stack every labelled node of every graph into the PL logistic-regression design.

    Args:
        graphs: one :data:`GraphSample` or a sequence of them (same F and G in all).
        labels: (N,) int in {+1, -1, 0} per graph; 0 = unknown (no term, not a neighbour).
        pairwise, tied_edge_weights, class_weight: as in :class:`BinaryCRF`.

    Returns:
        The :class:`PLDesign`.

    Raises:
        GraphFormatError: a malformed graph or label array.
        TrainingDataError: no labelled node, or only one class among the labelled nodes.
    """
    g_list, l_list = _as_samples(graphs, labels)
    first = _check_graph(g_list[0])
    n_f, n_g = first.phi.shape[1] - 1, first.ef.shape[1]
    rows, ys = [], []
    for k, (graph, lab) in enumerate(zip(g_list, l_list)):
        g = first if k == 0 else _check_graph(graph, n_features=n_f, n_edge_features=n_g)
        y = _check_labels(lab, g.n, allow_unknown=True)
        p, m = _neighbour_sums(g, y, pairwise)
        x = np.concatenate([2.0 * g.phi, _edge_columns(p, m, pairwise, tied_edge_weights)], axis=1)
        known = y != 0
        rows.append(x[known])
        ys.append(y[known].astype(np.float64))
    X = np.concatenate(rows, axis=0)
    yv = np.concatenate(ys)
    if yv.size == 0:
        raise TrainingDataError("fit: expected labelled nodes (labels +1 or -1), found none")
    if np.all(yv == yv[0]):
        raise TrainingDataError(
            f"fit: expected both classes +1 and -1 among labelled nodes, found only {int(yv[0]):+d}"
        )
    reg = np.ones(X.shape[1], dtype=bool)
    reg[n_f] = False
    return PLDesign(X, yv, _class_weights(yv, class_weight), reg, n_f, n_g)


def pseudo_likelihood_objective(
    theta: np.ndarray, design: PLDesign, l2: float
) -> tuple[float, np.ndarray]:
    """Normalised negative log pseudo-likelihood with L2, and its gradient.

    ``f(theta) = ( sum_i c_i softplus(-y_i X_i theta) + l2/2 ||theta[regularised]||^2 ) / sum_i c_i``.

    Args:
        theta: (F + 1 + K,) float64 ``[w, lam]``.
        design: from :func:`build_pl_design`.
        l2: L2 strength (>= 0), the precision of a Gaussian prior on the non-bias weights.

    Returns:
        ``(f, grad)``, grad (F + 1 + K,) float64.
    """
    total = float(design.c.sum())
    z = design.y * (design.X @ theta)
    loss = float(np.dot(design.c, np.logaddexp(0.0, -z)))
    th_r = np.where(design.regularised, theta, 0.0)
    f = (loss + 0.5 * l2 * float(th_r @ th_r)) / total
    s = design.c * design.y * scipy.special.expit(-z)
    grad = (-(design.X.T @ s) + l2 * th_r) / total
    return f, grad


def bp_marginals(
    unary_pos: np.ndarray,
    unary_neg: np.ndarray,
    edges: np.ndarray,
    pair_pp: np.ndarray,
    pair_nn: np.ndarray,
    *,
    max_iter: int = _BP_MAX_ITER,
    tol: float = _BP_TOL,
    damping: float = _BP_DAMPING,
) -> tuple[np.ndarray, bool]:
    """Damped loopy sum-product BP log-odds ``log P(y_i=+1) - log P(y_i=-1)`` (exact on forests).

    Messages are log-ratios ``r_st = m_st(+1) - m_st(-1)`` on the 2E directed edges; one sweep
    updates all of them in parallel: ``c = H_s - r_ts``,
    ``r_st <- logaddexp(c + pp, 0) - logaddexp(c, nn)``, ``H = (unary_pos - unary_neg) + sum r``.

    Args:
        unary_pos, unary_neg: (N,) float64; edges: (E, 2) int; pair_pp, pair_nn: (E,) float64.
        max_iter: parallel sweeps at most; tol: stop when no message moves more than this;
        damping: weight of the old message in each update (0 = undamped).

    Returns:
        ``(log_odds (N,) float64, converged)``.
    """
    u = np.asarray(unary_pos, dtype=np.float64) - np.asarray(unary_neg, dtype=np.float64)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    n, n_e = u.shape[0], e.shape[0]
    if n_e == 0:
        return u.copy(), True
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    rev = np.concatenate([np.arange(n_e, 2 * n_e), np.arange(n_e)])
    pp = np.concatenate([pair_pp, pair_pp])
    nn = np.concatenate([pair_nn, pair_nn])
    r = np.zeros(2 * n_e)
    h = u.copy()
    converged = False
    for _ in range(max_iter):
        c = h[src] - r[rev]
        r_new = np.logaddexp(c + pp, 0.0) - np.logaddexp(c, nn)
        r_new = damping * r + (1.0 - damping) * r_new
        delta = float(np.max(np.abs(r_new - r)))
        r = r_new
        h = u + np.bincount(dst, weights=r, minlength=n)
        if delta < tol:
            converged = True
            break
    return h, converged


class BinaryCRF:
    """Binary pairwise CRF on a graph, learnt by maximum pseudo-likelihood, MAP by graph cut.

    Follows scikit-learn's estimator rules: ``__init__`` stores hyperparameters; :meth:`fit`
    returns ``self``; learned state ends in ``_``. See the module docstring for the model.

    Args:
        l2: L2 strength on every weight except the bias (sum-over-nodes convention: the precision
            of a zero-mean Gaussian prior; 1.0 is mild for hundreds of nodes and more).
        tied_edge_weights: force ``lam_pos = lam_neg`` per edge feature (the paper's single edge
            weight).
        class_weight: None, ``"balanced"`` (``n / (2 n_class)``, as scikit-learn) or
            ``{+1: w, -1: w}``; weights each node's PL term by its class.
        pairwise: ``"agreement"`` (DESIGN's form) or ``"ising"`` (the paper's ``lam x_ij y_i y_j``).
        max_iter: L-BFGS-B iterations at most.
        tol: L-BFGS-B ``gtol``: largest projected-gradient entry of the normalised (per unit
            class weight) objective at convergence.
        node_signs: None, or one of -1, 0, +1 per node feature: +1 keeps that feature's weight
            >= 0 (more of it can only speak for label +1), -1 keeps it <= 0, 0 leaves it free (a
            physical prior the caller knows, such as "a doubled surface is never evidence of a
            plausible one"; the bias is always free); ``UNUSED`` (2) holds it at 0 (a feature
            that is no evidence on this kind of data).

    Attributes:
        node_weights_: (F + 1,) float64 ``w``; the last entry is the bias.
        edge_weights_pos_: (G,) float64 ``lam_pos >= 0``.
        edge_weights_neg_: (G,) float64 ``lam_neg >= 0``.
        n_features_in_: F; n_edge_features_in_: G.
        fit_info_: ``{"iterations", "converged", "objective", "n_labelled", "message"}``.
        calibration_: ``(a, b)`` of :meth:`calibrated_proba`; ``(1, 0)`` until
            :meth:`fit_calibration` (the marginals as they are).
    """

    _PARAMS = ("l2", "tied_edge_weights", "class_weight", "pairwise", "max_iter", "tol", "node_signs")

    def __init__(
        self,
        *,
        l2: float = 1.0,
        tied_edge_weights: bool = False,
        class_weight: ClassWeight = None,
        pairwise: Pairwise = "agreement",
        max_iter: int = 2000,
        tol: float = 1e-7,
        node_signs: Sequence[int] | None = None,
    ) -> None:
        self.l2 = l2
        self.tied_edge_weights = tied_edge_weights
        self.class_weight = class_weight
        self.pairwise = pairwise
        self.max_iter = max_iter
        self.tol = tol
        self.node_signs = None if node_signs is None else tuple(int(v) for v in node_signs)

    # -- scikit-learn protocol ---------------------------------------------------------------
    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Hyperparameters as a dict (``deep`` is accepted for scikit-learn compatibility)."""
        return {name: getattr(self, name) for name in self._PARAMS}

    def set_params(self, **params: Any) -> BinaryCRF:
        """Set hyperparameters by name; returns ``self``. Raises ValueError on an unknown name."""
        for name, value in params.items():
            if name not in self._PARAMS:
                raise ValueError(f"set_params: expected one of {self._PARAMS}, found {name!r}")
            setattr(self, name, value)
        return self

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"BinaryCRF({args})"

    def _validate_params(self) -> None:
        if not (isinstance(self.l2, (int, float)) and math.isfinite(self.l2) and self.l2 >= 0):
            raise ValueError(f"l2: expected a finite number >= 0, found {self.l2!r}")
        if self.pairwise not in ("agreement", "ising"):
            raise ValueError(f"pairwise: expected 'agreement' or 'ising', found {self.pairwise!r}")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ValueError(f"max_iter: expected an int >= 1, found {self.max_iter!r}")
        if not (isinstance(self.tol, (int, float)) and self.tol > 0):
            raise ValueError(f"tol: expected a number > 0, found {self.tol!r}")
        _class_weights(np.array([1.0, -1.0]), self.class_weight)
        if self.node_signs is not None and any(v not in _SIGN_BOUNDS for v in self.node_signs):
            raise ValueError(f"node_signs: expected -1, 0, +1 or {UNUSED} per node feature, found {self.node_signs!r}")

    def _check_fitted(self) -> None:
        if not hasattr(self, "node_weights_"):
            raise NotFittedError("BinaryCRF: expected a fitted model (call fit first), found none")

    # -- learning ----------------------------------------------------------------------------
    def fit(
        self,
        graphs: GraphSample | Sequence[GraphSample],
        labels: np.ndarray | Sequence[np.ndarray],
    ) -> BinaryCRF:
        """Maximum pseudo-likelihood fit (L-BFGS-B, analytic gradient, ``lam >= 0``).

        Args:
            graphs: one :data:`GraphSample` or a sequence (same F and G in all).
            labels: (N,) int in {+1, -1, 0} per graph; 0 = unknown: no PL term of its own and
                excluded from its neighbours' sums.

        Returns:
            ``self``.

        Raises:
            GraphFormatError: malformed graphs or labels. TrainingDataError: no labelled nodes or
                one class only. ValueError: invalid hyperparameters.
        """
        self._validate_params()
        tied = bool(self.tied_edge_weights)
        pairwise: Pairwise = self.pairwise
        design = build_pl_design(
            graphs,
            labels,
            pairwise=pairwise,
            tied_edge_weights=tied,
            class_weight=self.class_weight,
        )
        n_f1 = design.n_features + 1
        n_theta = design.X.shape[1]
        node_bounds: list[tuple[float | None, float | None]] = [(None, None)] * n_f1
        if self.node_signs is not None:
            if len(self.node_signs) != design.n_features:
                raise ValueError(
                    f"node_signs: expected one sign per node feature ({design.n_features}), "
                    f"found {len(self.node_signs)}"
                )
            node_bounds = [_SIGN_BOUNDS[v] for v in self.node_signs] + [(None, None)]  # bias free
        bounds = node_bounds + [(0.0, None)] * (n_theta - n_f1)
        import scipy.optimize  # here: predicting (classify, the inspector) never needs it (~0.1 s)

        with single_threaded_blas():
            res = scipy.optimize.minimize(
                pseudo_likelihood_objective,
                np.zeros(n_theta),
                args=(design, float(self.l2)),
                jac=True,
                method="L-BFGS-B",
                bounds=bounds,
                options={"maxiter": self.max_iter, "ftol": _FTOL, "gtol": self.tol},
            )
        if not res.success:
            logger.warning("BinaryCRF.fit did not converge: %s", res.message)
        theta = np.asarray(res.x, dtype=np.float64)
        w, lam_p, lam_n = _split_theta(theta, n_f1, design.n_edge_features, pairwise, tied)
        self.node_weights_ = w.copy()
        self.edge_weights_pos_ = np.maximum(lam_p, 0.0)
        self.edge_weights_neg_ = np.maximum(lam_n, 0.0)
        self.n_features_in_ = design.n_features
        self.n_edge_features_in_ = design.n_edge_features
        self.calibration_ = (1.0, 0.0)
        self.fit_info_ = {
            "iterations": int(res.nit),
            "converged": bool(res.success),
            "objective": float(res.fun),
            "n_labelled": int(design.y.shape[0]),
            "message": str(res.message),
        }
        logger.debug("BinaryCRF.fit: %s", self.fit_info_)
        return self

    # -- potentials and inference --------------------------------------------------------------
    def _potentials(
        self, graph: GraphSample
    ) -> tuple[_Graph, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        self._check_fitted()
        g = _check_graph(
            graph, n_features=self.n_features_in_, n_edge_features=self.n_edge_features_in_
        )
        a = g.phi @ self.node_weights_
        f_pos, f_neg = _edge_factors(g.ef, self.pairwise)
        pp = f_pos @ self.edge_weights_pos_ if g.edges.shape[0] else np.zeros(0)
        nn = f_neg @ self.edge_weights_neg_ if g.edges.shape[0] else np.zeros(0)
        return g, a, -a, pp, nn

    def predict(self, graph: GraphSample) -> np.ndarray:
        """Exact MAP labels by one graph cut.

        Args:
            graph: a :data:`GraphSample` with the fitted F and G.

        Returns:
            (N,) int64 in {+1, -1}; ties go to +1 (see :mod:`mapquality.graphcut`).

        Raises:
            NotFittedError: before :meth:`fit`. GraphFormatError: malformed graph.
        """
        g, up, un, pp, nn = self._potentials(graph)
        return map_graphcut(up, un, g.edges, pp, nn)

    def energy(self, graph: GraphSample, y: np.ndarray) -> float:
        """``-(log p(y|x) + log Z(x))`` of labels ``y`` ((N,) in {+1, -1}); MAP minimises it."""
        g, up, un, pp, nn = self._potentials(graph)
        yy = _check_labels(y, g.n, allow_unknown=False)
        return labelling_energy(up, un, g.edges, pp, nn, yy)

    def decision_function(self, graph: GraphSample) -> np.ndarray:
        """(N,) float64 BP log-odds ``log P(y_i=+1|x) - log P(y_i=-1|x)`` (module docstring)."""
        g, up, un, pp, nn = self._potentials(graph)
        h, converged = bp_marginals(up, un, g.edges, pp, nn)
        if not converged:
            logger.info(
                "loopy BP did not converge in %d sweeps; using the last beliefs", _BP_MAX_ITER
            )
        return h

    def predict_proba(self, graph: GraphSample) -> np.ndarray:
        """(N,) float64 ``P(y_i = +1 | x)``, loopy-BP marginals (exact on forests)."""
        return scipy.special.expit(self.decision_function(graph))

    def fit_calibration(
        self, graphs: GraphSample | Sequence[GraphSample], labels: np.ndarray | Sequence[np.ndarray]
    ) -> BinaryCRF:
        """Fit the calibration ``P(y_i = +1) = expit(a h_i + b)`` of the BP log-odds ``h`` on labelled
        graphs (labels +1 / -1; 0 = left out), by unweighted maximum likelihood (Platt scaling).

        A class-weighted fit's marginals are those of its re-weighted training set, and its
        edges, regularisation and clipped features bend them further: this maps them to the
        frequencies of the graphs given. The MAP decision is not touched (balanced: a missed error
        and a false alarm count alike); the probabilities are what a confidence should say.
        Returns ``self``.
        """
        self._check_fitted()
        g_list, l_list = _as_samples(graphs, labels)
        h_l, y_l = [], []
        for graph, lab in zip(g_list, l_list):
            y = np.asarray(lab)
            known = y != 0
            if known.any():
                h_l.append(self.decision_function(graph)[known])
                y_l.append((y[known] == 1).astype(np.float64))
        if not h_l:
            return self
        h, yv = np.concatenate(h_l), np.concatenate(y_l)
        if yv.min() == yv.max():
            return self  # one class only: nothing to calibrate against

        def nll(ab: np.ndarray) -> tuple[float, np.ndarray]:
            z = ab[0] * h + ab[1]
            r = scipy.special.expit(z) - yv
            return float(np.sum(np.logaddexp(0.0, z) - yv * z)), np.array([r @ h, r.sum()])

        import scipy.optimize

        res = scipy.optimize.minimize(nll, np.array([1.0, 0.0]), jac=True, method="BFGS")
        a, b = (float(v) for v in res.x)
        if math.isfinite(a) and math.isfinite(b) and a > 0:
            self.calibration_ = (a, b)
        return self

    def calibrated_proba(self, graph: GraphSample) -> np.ndarray:
        """(N,) float64 ``P(y_i = +1 | x)`` calibrated by :meth:`fit_calibration` (the BP
        marginals themselves before it)."""
        a, b = self.calibration_
        return scipy.special.expit(a * self.decision_function(graph) + b)

    def conditional_proba(self, graph: GraphSample, y: np.ndarray) -> np.ndarray:
        """(N,) float64 local conditionals ``P(y_i = +1 | y_N(i), x)``; ``y`` in {+1, -1, 0}.

        Neighbours labelled 0 are left out, as in :meth:`fit`.
        """
        return scipy.special.expit(self._conditional_logit(graph, y))

    def _conditional_logit(self, graph: GraphSample, y: np.ndarray) -> np.ndarray:
        """(N,) log-odds of :meth:`conditional_proba`."""
        g, up, _, _, _ = self._potentials(graph)
        yy = _check_labels(y, g.n, allow_unknown=True)
        p, m = _neighbour_sums(g, yy, self.pairwise)
        return np.asarray(2.0 * up + p @ self.edge_weights_pos_ - m @ self.edge_weights_neg_)

    def pseudo_log_likelihood(
        self,
        graphs: GraphSample | Sequence[GraphSample],
        labels: np.ndarray | Sequence[np.ndarray],
    ) -> float:
        """Unweighted ``sum_i log p(y_i | y_N(i), x)`` over labelled nodes (0 = unknown)."""
        self._check_fitted()
        g_list, l_list = _as_samples(graphs, labels)
        total = 0.0
        for graph, lab in zip(g_list, l_list):
            y = np.asarray(lab)
            d = self._conditional_logit(graph, y)
            known = y != 0
            # log expit(y d) = -log(1 + exp(-y d)), finite however confident (log(1 - p)
            # underflowed to -inf past d = 37)
            total -= float(np.sum(np.logaddexp(0.0, -np.sign(y[known]) * d[known])))
        return total

    # -- serialisation ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable state (plain lists, floats, ints; floats round-trip exactly)."""
        self._check_fitted()
        cw: Any = self.class_weight
        if cw is not None and not isinstance(cw, str):
            cw = {str(int(k)): float(v) for k, v in cw.items()}  # JSON keys are strings
        return {
            "format": _FORMAT,
            "format_version": _FORMAT_VERSION,
            "params": {
                "l2": float(self.l2),
                "tied_edge_weights": bool(self.tied_edge_weights),
                "class_weight": cw,
                "pairwise": str(self.pairwise),
                "max_iter": int(self.max_iter),
                "tol": float(self.tol),
                "node_signs": None if self.node_signs is None else list(self.node_signs),
            },
            "node_weights": [float(v) for v in self.node_weights_],
            "edge_weights_pos": [float(v) for v in self.edge_weights_pos_],
            "edge_weights_neg": [float(v) for v in self.edge_weights_neg_],
            "n_features_in": int(self.n_features_in_),
            "n_edge_features_in": int(self.n_edge_features_in_),
            "fit_info": dict(self.fit_info_),
            "calibration": [float(v) for v in self.calibration_],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> BinaryCRF:
        """Rebuild a fitted model from :meth:`to_dict` output.

        Raises:
            ModelFormatError: wrong format tag or version, missing keys, wrong lengths, non-finite
                or negative edge weights.
        """
        if not isinstance(data, Mapping) or data.get("format") != _FORMAT:
            found = data.get("format") if isinstance(data, Mapping) else type(data).__name__
            raise ModelFormatError(f"CRF model: expected format {_FORMAT!r}, found {found!r}")
        if data.get("format_version") != _FORMAT_VERSION:
            raise ModelFormatError(
                f"CRF model: expected format_version {_FORMAT_VERSION}, "
                f"found {data.get('format_version')!r}"
            )
        try:
            params = dict(data["params"])
            cw = params.get("class_weight")
            if isinstance(cw, Mapping):
                params["class_weight"] = {int(k): float(v) for k, v in cw.items()}
            model = cls(**params)
            model._validate_params()
            n_f = int(data["n_features_in"])
            n_g = int(data["n_edge_features_in"])
            w = np.asarray(data["node_weights"], dtype=np.float64)
            lp = np.asarray(data["edge_weights_pos"], dtype=np.float64)
            ln = np.asarray(data["edge_weights_neg"], dtype=np.float64)
            info = dict(data["fit_info"])
            # models written before it: the marginals as they are
            cal = tuple(float(v) for v in data.get("calibration", (1.0, 0.0)))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFormatError(
                f"CRF model: expected the to_dict() fields, found {exc!r}"
            ) from exc
        if w.shape != (n_f + 1,) or lp.shape != (n_g,) or ln.shape != (n_g,):
            raise ModelFormatError(
                f"CRF model: expected {n_f + 1} node and {n_g}+{n_g} edge weights, found "
                f"{w.shape}, {lp.shape}, {ln.shape}"
            )
        allw = np.concatenate([w, lp, ln])
        if not np.all(np.isfinite(allw)) or (n_g and min(lp.min(), ln.min()) < 0):
            raise ModelFormatError("CRF model: expected finite weights and edge weights >= 0")
        if len(cal) != 2 or not all(math.isfinite(v) for v in cal) or cal[0] <= 0:
            raise ModelFormatError(f"CRF model: expected calibration [a > 0, b], found {list(cal)}")
        model.node_weights_ = w
        model.edge_weights_pos_ = lp
        model.edge_weights_neg_ = ln
        model.n_features_in_ = n_f
        model.n_edge_features_in_ = n_g
        model.fit_info_ = info
        model.calibration_ = (cal[0], cal[1])
        return model
