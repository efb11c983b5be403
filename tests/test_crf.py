"""Tests of mapquality.graphcut (exact MAP) and mapquality.crf (the binary pairwise CRF)."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from mapquality.crf import (
    BinaryCRF,
    bp_marginals,
    build_pl_design,
    pseudo_likelihood_objective,
)
from mapquality.errors import (
    GraphFormatError,
    ModelFormatError,
    NotFittedError,
    TrainingDataError,
)
from mapquality.graphcut import labelling_energy, map_graphcut

# ----------------------------------------------------------------------------------------------
# helpers


def all_labellings(n: int) -> np.ndarray:
    """(2^n, n) int64, every labelling in {+1, -1}^n."""
    return np.array(list(itertools.product([1, -1], repeat=n)), dtype=np.int64).reshape(-1, n)


def brute_energies(up, un, edges, pp, nn, ys: np.ndarray) -> np.ndarray:
    """Energies of many labellings at once, written independently of labelling_energy."""
    pos = ys == 1
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    score = np.where(pos, up, un).sum(axis=1)
    both_pos = pos[:, e[:, 0]] & pos[:, e[:, 1]]
    both_neg = ~pos[:, e[:, 0]] & ~pos[:, e[:, 1]]
    score = score + (both_pos * pp).sum(axis=1) + (both_neg * nn).sum(axis=1)
    return -score


def random_graph(rng: np.random.Generator, n: int, p: float) -> np.ndarray:
    iu, ju = np.triu_indices(n, 1)
    keep = rng.random(iu.size) < p
    e = np.stack([iu[keep], ju[keep]], axis=1).astype(np.int64)
    flip = rng.random(e.shape[0]) < 0.5  # both orientations must work
    e[flip] = e[flip][:, ::-1]
    return e[rng.permutation(e.shape[0])]


def model_from_weights(w, lp, ln, **params) -> BinaryCRF:
    """A 'fitted' model with given weights, through the public from_dict."""
    base = BinaryCRF(**params).get_params()
    return BinaryCRF.from_dict(
        {
            "format": "mapquality.BinaryCRF",
            "format_version": 1,
            "params": base,
            "node_weights": list(map(float, w)),
            "edge_weights_pos": list(map(float, lp)),
            "edge_weights_neg": list(map(float, ln)),
            "n_features_in": len(w) - 1,
            "n_edge_features_in": len(lp),
            "fit_info": {},
        }
    )


def bipartite_graph(rng: np.random.Generator, n: int, mean_degree: int) -> np.ndarray:
    """Random edges only between nodes [0, n/2) and [n/2, n): two-colourable for block Gibbs."""
    half = n // 2
    m = n * mean_degree // 2
    a = rng.integers(0, half, m)
    b = rng.integers(half, n, m)
    key = np.unique(a * n + b)
    return np.stack([key // n, key % n], axis=1).astype(np.int64)


def gibbs_sample(rng, phi, edges, ef, w, lp, ln, sweeps: int = 200) -> np.ndarray:
    """Exact block Gibbs sampler of the agreement model on a bipartite graph (independent code)."""
    n = phi.shape[0]
    half = n // 2
    a = np.c_[phi, np.ones(n)] @ w
    pp = ef @ lp
    nn = (1.0 - ef) @ ln
    src = np.r_[edges[:, 0], edges[:, 1]]
    dst = np.r_[edges[:, 1], edges[:, 0]]
    pp2, nn2 = np.r_[pp, pp], np.r_[nn, nn]
    y = rng.choice([-1, 1], n)
    for _ in range(sweeps):
        for block in (slice(0, half), slice(half, n)):
            # log p(+1|rest) - log p(-1|rest), from the model's definition
            d = 2 * a + np.bincount(src, pp2 * (y[dst] == 1) - nn2 * (y[dst] == -1), minlength=n)
            draw = np.where(rng.random(n) < 1.0 / (1.0 + np.exp(-d)), 1, -1)
            y[block] = draw[block]
    return y


def small_sample(rng, n=30, f=2, g=2, p=0.15):
    e = random_graph(rng, n, p)
    return rng.normal(size=(n, f)), e, rng.random((e.shape[0], g))


# ----------------------------------------------------------------------------------------------
# map_graphcut


def test_graphcut_equals_brute_force_on_random_graphs() -> None:
    rng = np.random.default_rng(7)
    n_unique = 0
    for trial in range(150):
        n = int(rng.integers(1, 13))
        e = random_graph(rng, n, float(rng.uniform(0.0, 0.6)))
        m = e.shape[0]
        up, un = rng.normal(size=n) * 2, rng.normal(size=n) * 2
        pp, nn = rng.exponential(size=m), rng.exponential(size=m)
        nn[rng.random(m) < 0.2] = 0.0
        ys = all_labellings(n)
        energies = brute_energies(up, un, e, pp, nn, ys)
        y = map_graphcut(up, un, e, pp, nn)
        assert y.dtype == np.int64 and set(np.unique(y)) <= {1, -1}
        e_cut = labelling_energy(up, un, e, pp, nn, y)
        assert e_cut == pytest.approx(energies.min(), abs=1e-9)
        order = np.sort(energies)
        if order.size == 1 or order[1] - order[0] > 1e-6:
            n_unique += 1
            assert np.array_equal(y, ys[np.argmin(energies)])
    assert n_unique > 100


def test_graphcut_ties_go_to_plus_one_as_the_union_of_all_optima() -> None:
    # Integer potentials make exact ties common; the rule: the +1 set is the union over optima.
    rng = np.random.default_rng(3)
    for _ in range(150):
        n = int(rng.integers(1, 10))
        e = random_graph(rng, n, 0.4)
        m = e.shape[0]
        up = rng.integers(-2, 3, n).astype(float)
        un = rng.integers(-2, 3, n).astype(float)
        pp = rng.integers(0, 3, m).astype(float)
        nn = rng.integers(0, 3, m).astype(float)
        ys = all_labellings(n)
        energies = brute_energies(up, un, e, pp, nn, ys)
        optima = ys[energies == energies.min()]
        expected = np.where((optima == 1).any(axis=0), 1, -1)
        assert np.array_equal(map_graphcut(up, un, e, pp, nn), expected)


def test_graphcut_edge_cases() -> None:
    # no nodes
    assert map_graphcut(np.zeros(0), np.zeros(0), np.zeros((0, 2), int), [], []).shape == (0,)
    # no edges: each node independently; the tie (node 2) goes to +1
    y = map_graphcut([1.0, -1.0, 0.5], [0.0, 0.0, 0.5], np.zeros((0, 2), int), [], [])
    assert y.tolist() == [1, -1, 1]
    # all-equal potentials: everything ties -> all +1
    e = np.array([[0, 1], [1, 2], [2, 0], [2, 3]])
    assert map_graphcut(np.ones(5), np.ones(5), e, np.full(4, 0.7), np.full(4, 0.7)).tolist() == [
        1,
        1,
        1,
        1,
        1,
    ]
    # isolated node 3 among a chain 0-1-2: the chain is pulled to -1 by strong nn rewards
    e = np.array([[0, 1], [1, 2]])
    y = map_graphcut([0.5, 0.5, -2.0, 0.2], [0.0, 0.0, 0.0, 0.0], e, [0.0, 0.0], [2.0, 2.0])
    # all -1 on the chain: score 2 + 2 + 0 = 4 (vs all +1: 1.0 - 2.0 = -1.0); node 3 alone: +1
    assert y.tolist() == [-1, -1, -1, 1]


def test_graphcut_triangle_pinned() -> None:
    # Node 0 wants -1 weakly (-0.3), nodes 1, 2 want +1; a strong ++ reward on (0,1) and (0,2)
    # makes +1 everywhere best: score 0.2+0.2-0.3+1+1 = 2.1 vs y0=-1: 0.4 + 0 = 0.4.
    up = np.array([-0.3, 0.2, 0.2])
    un = np.zeros(3)
    e = np.array([[0, 1], [0, 2], [1, 2]])
    pp = np.array([1.0, 1.0, 0.0])
    nn = np.array([0.0, 0.0, 0.0])
    assert map_graphcut(up, un, e, pp, nn).tolist() == [1, 1, 1]
    assert labelling_energy(up, un, e, pp, nn, np.array([1, 1, 1])) == pytest.approx(-2.1)
    # Weaken the rewards to 0.1: y0 = -1 wins (0.4 vs 0.1 + 0.2 = 0.3).
    assert map_graphcut(up, un, e, pp * 0.1, nn).tolist() == [-1, 1, 1]


def test_graphcut_is_invariant_to_edge_order_and_orientation() -> None:
    rng = np.random.default_rng(11)
    n = 200
    e = random_graph(rng, n, 0.03)
    up, un = rng.normal(size=n), rng.normal(size=n)
    pp, nn = rng.exponential(size=len(e)), rng.exponential(size=len(e))
    y = map_graphcut(up, un, e, pp, nn)
    perm = rng.permutation(len(e))
    assert np.array_equal(map_graphcut(up, un, e[perm, ::-1], pp[perm], nn[perm]), y)


@pytest.mark.parametrize(
    ("edges", "pp", "match"),
    [
        (np.array([[0, 1]]), [-0.1], "submodular"),
        (np.array([[0, 0]]), [0.1], "self-loop"),
        (np.array([[0, 1], [1, 0]]), [0.1, 0.1], "duplicate"),
        (np.array([[0, 3]]), [0.1], r"\[0, 3\)"),
        (np.array([0, 1]), [0.1], r"shape \(E, 2\)"),
        (np.array([[0.0, 1.0]]), [0.1], "integer"),
        (np.array([[0, 1]]), [0.1, 0.2], r"pair_pp: expected shape \(1,\)"),
    ],
)
def test_graphcut_bad_input(edges, pp, match) -> None:
    with pytest.raises(GraphFormatError, match=match):
        map_graphcut(np.zeros(3), np.zeros(3), edges, np.asarray(pp), np.zeros(len(pp)))


def test_graphcut_rejects_non_finite_unary() -> None:
    with pytest.raises(GraphFormatError, match="finite"):
        map_graphcut(np.array([np.nan, 0.0]), np.zeros(2), np.zeros((0, 2), int), [], [])


# ----------------------------------------------------------------------------------------------
# the model: energy, conditionals, pseudo-likelihood


def test_energy_pinned_on_a_triangle() -> None:
    # w = [1, 0(bias)], lam_pos = [2], lam_neg = [3]; phi = [0.5, -1, 0.25]
    model = model_from_weights([1.0, 0.0], [2.0], [3.0])
    phi = np.array([[0.5], [-1.0], [0.25]])
    e = np.array([[0, 1], [1, 2], [0, 2]])
    ef = np.array([[1.0], [0.5], [0.25]])
    graph = (phi, e, ef)
    # y = (+1, +1, -1): node terms 0.5 - 1 - 0.25 = -0.75; edge (0,1) ++: 2 * 1.0 = 2; score 1.25
    assert model.energy(graph, np.array([1, 1, -1])) == pytest.approx(-1.25)
    # y = all -1: node terms -0.5 + 1 - 0.25 = 0.25; -- rewards 3 * (0 + 0.5 + 0.75) = 3.75
    assert model.energy(graph, np.array([-1, -1, -1])) == pytest.approx(-4.0)
    ys = all_labellings(3)
    energies = np.array([model.energy(graph, y) for y in ys])
    assert np.array_equal(model.predict(graph), ys[np.argmin(energies)])
    assert model.predict(graph).tolist() == [-1, -1, -1]


@pytest.mark.parametrize("pairwise", ["agreement", "ising"])
def test_predict_equals_brute_force_of_energy(pairwise) -> None:
    rng = np.random.default_rng(5)
    model = model_from_weights([0.8, -0.6, 0.1], [1.5, 0.3], [0.7, 1.1], pairwise=pairwise)
    for _ in range(20):
        phi, e, ef = small_sample(rng, n=int(rng.integers(2, 11)), p=0.4)
        ys = all_labellings(phi.shape[0])
        energies = np.array([model.energy((phi, e, ef), y) for y in ys])
        y = model.predict((phi, e, ef))
        assert model.energy((phi, e, ef), y) == pytest.approx(energies.min(), abs=1e-9)


def test_the_bias_is_not_regularised() -> None:
    # the L2 term pulls the feature and edge weights to 0, never the bias (a rare class's
    # offset is not evidence to shrink)
    rng = np.random.default_rng(0)
    phi = rng.normal(size=(6, 2))
    e = np.array([[0, 1], [2, 3]])
    ef = np.array([[0.5], [1.0]])
    y = np.array([1, -1, 1, 1, -1, 1])
    d = build_pl_design((phi, e, ef), y)
    assert d.regularised.tolist() == [True, True, False, True, True]
    bias_only = np.array([0.0, 0.0, 0.7, 0.0, 0.0])
    f0, g0 = pseudo_likelihood_objective(bias_only, d, 0.0)
    f1, g1 = pseudo_likelihood_objective(bias_only, d, 100.0)
    assert f1 == pytest.approx(f0, rel=1e-12)
    np.testing.assert_allclose(g1, g0, rtol=1e-12, atol=1e-15)


def test_pseudo_likelihood_of_a_confident_wrong_node_is_finite() -> None:
    # log(1 - expit(d)) underflowed to -inf past d = 37; the exact value is -log(1 + e^d)
    model = model_from_weights([30.0, 0.0], [0.0], [0.0])
    phi = np.array([[1.0], [1.0]])
    e = np.zeros((0, 2), dtype=np.int64)
    ef = np.zeros((0, 1))
    got = model.pseudo_log_likelihood((phi, e, ef), np.array([-1, 1]))
    d = 2.0 * 30.0
    assert got == pytest.approx(-(d + math.log1p(math.exp(-d))) - math.log1p(math.exp(-d)), rel=1e-12)


@pytest.mark.parametrize("pairwise", ["agreement", "ising"])
def test_pseudo_likelihood_matches_its_definition_with_unknown_labels(pairwise) -> None:
    # log p(y_i | rest) from energies of the model restricted to the labelled nodes' subgraph.
    rng = np.random.default_rng(2)
    w, lp = [0.8, -0.6, 0.1], [1.5, 0.3]
    ln = [0.7, 1.1] if pairwise == "agreement" else lp  # ising: one weight per edge feature
    model = model_from_weights(w, lp, ln, pairwise=pairwise)
    phi, e, ef = small_sample(rng, n=9, p=0.5)
    y = rng.choice([-1, 1], 9)
    y[[2, 6]] = 0
    keep = np.flatnonzero(y != 0)
    remap = -np.ones(9, dtype=np.int64)
    remap[keep] = np.arange(keep.size)
    inside = (y[e[:, 0]] != 0) & (y[e[:, 1]] != 0)
    sub = (phi[keep], remap[e[inside]], ef[inside])
    ys = y[keep]
    expected = 0.0
    for i in range(keep.size):
        flipped = ys.copy()
        flipped[i] = -flipped[i]
        d = model.energy(sub, flipped) - model.energy(sub, ys)  # E(flip) - E(obs)
        expected += -np.log1p(np.exp(-d))
    assert model.pseudo_log_likelihood((phi, e, ef), y) == pytest.approx(expected, rel=1e-12)
    # and the design/objective used by fit computes the same number (l2 = 0, unit weights)
    design = build_pl_design((phi, e, ef), y, pairwise=pairwise)
    theta = np.r_[w, lp, ln] if pairwise == "agreement" else np.r_[w, lp]
    f, _ = pseudo_likelihood_objective(theta, design, 0.0)
    assert f * keep.size == pytest.approx(-expected, rel=1e-12)


@pytest.mark.parametrize(
    ("pairwise", "tied", "class_weight"),
    [("agreement", False, None), ("agreement", True, "balanced"), ("ising", False, {1: 2.0})],
)
def test_pseudo_likelihood_gradient_matches_finite_differences(pairwise, tied, class_weight):
    rng = np.random.default_rng(4)
    graphs = [small_sample(rng, n=40, f=3, g=2, p=0.1) for _ in range(2)]
    labels = [rng.choice([-1, 0, 1], 40, p=[0.3, 0.2, 0.5]) for _ in range(2)]
    design = build_pl_design(
        graphs, labels, pairwise=pairwise, tied_edge_weights=tied, class_weight=class_weight
    )
    theta = rng.normal(size=design.X.shape[1])
    f0, grad = pseudo_likelihood_objective(theta, design, 0.7)
    h = 1e-6
    numeric = np.array(
        [
            (
                pseudo_likelihood_objective(theta + h * np.eye(theta.size)[k], design, 0.7)[0]
                - pseudo_likelihood_objective(theta - h * np.eye(theta.size)[k], design, 0.7)[0]
            )
            / (2 * h)
            for k in range(theta.size)
        ]
    )
    np.testing.assert_allclose(grad, numeric, rtol=1e-6, atol=1e-8)
    assert np.isfinite(f0)


def test_conditional_proba_without_edges_is_logistic() -> None:
    model = model_from_weights([1.5, -0.25], [0.4], [0.9])
    phi = np.array([[0.0], [1.0], [-2.0]])
    graph = (phi, np.zeros((0, 2), np.int64), np.zeros((0, 1)))
    expected = 1.0 / (1.0 + np.exp(-2.0 * (1.5 * phi[:, 0] - 0.25)))
    np.testing.assert_allclose(model.conditional_proba(graph, np.zeros(3, int)), expected)
    np.testing.assert_allclose(model.predict_proba(graph), expected)
    assert model.predict(graph).tolist() == [-1, 1, -1]


# ----------------------------------------------------------------------------------------------
# BP confidence


def exact_marginals(model: BinaryCRF, graph) -> np.ndarray:
    phi, e, ef = graph
    a = np.c_[phi, np.ones(len(phi))] @ model.node_weights_
    pp, nn = ef @ model.edge_weights_pos_, (1.0 - ef) @ model.edge_weights_neg_
    ys = all_labellings(phi.shape[0])
    energies = brute_energies(a, -a, e, pp, nn, ys)
    assert energies[3] == pytest.approx(model.energy(graph, ys[3]))
    p = np.exp(-(energies - energies.min()))
    return ((p / p.sum())[:, None] * (ys == 1)).sum(axis=0)


def test_bp_is_exact_on_a_tree_and_beats_local_conditionals_on_loopy_graphs() -> None:
    rng = np.random.default_rng(9)
    n = 10
    model = model_from_weights([0.7, -0.4, 0.2], [1.3, 0.5], [0.8, 1.6])
    parent = np.array([int(rng.integers(0, i)) for i in range(1, n)])
    tree = np.stack([np.arange(1, n), parent], axis=1)
    graph = (rng.normal(size=(n, 2)), tree, rng.random((n - 1, 2)))
    np.testing.assert_allclose(model.predict_proba(graph), exact_marginals(model, graph), atol=1e-6)
    # Loopy graphs (10 nodes, edge probability 0.3, far denser in short cycles than a patch
    # graph): BP is approximate; measured mean |error| 0.06 vs 0.20 for the local conditional
    # given the MAP neighbours (the alternative confidence).
    err_bp, err_local = [], []
    for _ in range(20):
        e = random_graph(rng, n, 0.3)
        graph = (rng.normal(size=(n, 2)), e, rng.random((len(e), 2)))
        exact = exact_marginals(model, graph)
        err_bp.append(np.abs(model.predict_proba(graph) - exact).mean())
        local = model.conditional_proba(graph, model.predict(graph))
        err_local.append(np.abs(local - exact).mean())
    assert np.mean(err_bp) < 0.1
    assert np.mean(err_bp) < 0.5 * np.mean(err_local)


def test_bp_marginals_no_edges_and_convergence_flag() -> None:
    h, ok = bp_marginals([1.0, 0.0], [0.0, 2.0], np.zeros((0, 2), int), [], [])
    assert ok and h.tolist() == [1.0, -2.0]


# ----------------------------------------------------------------------------------------------
# learning


def test_learning_recovers_parameters_from_gibbs_samples() -> None:
    # Four graphs of 3,000 nodes (mean degree 4), labels drawn by block Gibbs (200 sweeps) from
    # the model with known weights. PL is consistent; over 10 seeds at half this size the
    # estimates were unbiased with standard deviation <= 0.04 (node weights) and <= 0.13 (edge
    # weights), i.e. <= 0.03 / 0.09 here; the tolerances below are ~4 standard deviations.
    rng = np.random.default_rng(2024)
    w = np.array([1.0, -0.5, 0.2])
    lp, ln = np.array([1.2, 0.4]), np.array([0.6, 1.0])
    graphs, labels = [], []
    for _ in range(4):
        n = 3000
        e = bipartite_graph(rng, n, 4)
        phi = rng.normal(size=(n, 2))
        ef = rng.random((len(e), 2))
        graphs.append((phi, e, ef))
        labels.append(gibbs_sample(rng, phi, e, ef, w, lp, ln))
    model = BinaryCRF(l2=0.0).fit(graphs, labels)
    assert model.fit_info_["converged"]
    np.testing.assert_allclose(model.node_weights_, w, atol=0.12)
    np.testing.assert_allclose(model.edge_weights_pos_, lp, atol=0.35)
    np.testing.assert_allclose(model.edge_weights_neg_, ln, atol=0.35)
    # the fit maximises PL (l2 = 0), so its PL is at least that of the true parameters
    truth = model_from_weights(w, lp, ln)
    assert model.pseudo_log_likelihood(graphs, labels) >= truth.pseudo_log_likelihood(
        graphs, labels
    )


def test_edge_weights_stay_at_the_bound_when_data_is_anti_correlated() -> None:
    # Alternating labels on a chain: neighbours always disagree; an unbounded fit would make the
    # agreement rewards negative. They must stay at exactly 0.
    n = 60
    e = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    phi = np.random.default_rng(0).normal(size=(n, 1))
    y = np.where(np.arange(n) % 2 == 0, 1, -1)
    model = BinaryCRF(l2=0.1).fit((phi, e, np.full((n - 1, 1), 0.5)), y)
    assert model.edge_weights_pos_.tolist() == [0.0] and model.edge_weights_neg_.tolist() == [0.0]


def test_node_signs_hold_a_weight_on_its_side() -> None:
    # both features speak for +1; feature 1 is held <= 0. The constrained optimum then has its
    # weight exactly at the bound, and the rest equals the fit without that feature at all
    rng = np.random.default_rng(4)
    graph = small_sample(rng, n=200, f=2, g=1, p=0.03)
    phi, e, ef = graph
    y = np.where(phi[:, 0] + phi[:, 1] + 0.5 * rng.normal(size=200) > 0, 1, -1)
    free = BinaryCRF(l2=0.5).fit(graph, y)
    assert free.node_weights_[0] > 0.3 and free.node_weights_[1] > 0.3
    held = BinaryCRF(l2=0.5, node_signs=[0, -1]).fit(graph, y)
    assert held.node_weights_[1] == 0.0
    without = BinaryCRF(l2=0.5).fit((np.c_[phi[:, :1], np.zeros(200)], e, ef), y)
    np.testing.assert_allclose(held.node_weights_, without.node_weights_, atol=1e-4)
    np.testing.assert_allclose(held.edge_weights_pos_, without.edge_weights_pos_, atol=1e-4)
    # a sign the data agrees with changes nothing
    agree = BinaryCRF(l2=0.5, node_signs=[1, 1]).fit(graph, y)
    np.testing.assert_allclose(agree.node_weights_, free.node_weights_, atol=1e-5)
    assert np.array_equal(agree.predict(graph), free.predict(graph))
    # kept in the model file
    back = BinaryCRF.from_dict(json.loads(json.dumps(held.to_dict())))
    assert back.get_params()["node_signs"] == (0, -1)
    with pytest.raises(ValueError, match="one sign per node feature"):
        BinaryCRF(node_signs=[1]).fit(graph, y)
    with pytest.raises(ValueError, match="-1, 0, \\+1 or 2"):
        BinaryCRF(node_signs=[3, 0]).fit(graph, y)
    # UNUSED holds a weight at 0 whichever way the data points: the fit without that feature
    from mapquality.crf import UNUSED

    unused = BinaryCRF(l2=0.5, node_signs=[0, UNUSED]).fit(graph, y)
    assert unused.node_weights_[1] == 0.0
    np.testing.assert_allclose(unused.node_weights_, without.node_weights_, atol=1e-4)


def test_fit_shape_and_tied_and_ising_weights() -> None:
    rng = np.random.default_rng(1)
    graph = small_sample(rng, n=80, f=3, g=2, p=0.06)
    y = np.where(graph[0][:, 0] + 0.3 * rng.normal(size=80) > 0, 1, -1)
    m = BinaryCRF().fit(graph, y)
    assert m.node_weights_.shape == (4,) and m.edge_weights_pos_.shape == (2,)
    assert m.n_features_in_ == 3 and m.n_edge_features_in_ == 2
    assert m.node_weights_[0] > 0.5  # the informative feature
    assert set(m.fit_info_) == {"iterations", "converged", "objective", "n_labelled", "message"}
    assert m.fit_info_["n_labelled"] == 80 and m.fit_info_["converged"]
    for params in ({"tied_edge_weights": True}, {"pairwise": "ising"}):
        mt = BinaryCRF(**params).fit(graph, y)
        assert np.array_equal(mt.edge_weights_pos_, mt.edge_weights_neg_)
    assert np.array_equal(m.predict(graph), BinaryCRF().fit([graph], [y]).predict(graph))


def test_refit_after_relabel_equals_fresh_fit() -> None:
    rng = np.random.default_rng(8)
    graph = small_sample(rng, n=100, p=0.05)
    y1 = rng.choice([-1, 1], 100)
    y2 = y1.copy()
    y2[:20] = -y2[:20]
    y2[50:55] = 0
    model = BinaryCRF(class_weight="balanced").fit(graph, y1).fit(graph, y2)
    fresh = BinaryCRF(class_weight="balanced").fit(graph, y2)
    assert model.to_dict() == fresh.to_dict()


def test_unknown_labels_equal_dropping_those_nodes() -> None:
    rng = np.random.default_rng(12)
    phi, e, ef = small_sample(rng, n=120, p=0.04)
    y = rng.choice([-1, 1], 120)
    y[rng.random(120) < 0.25] = 0
    keep = np.flatnonzero(y != 0)
    remap = -np.ones(120, dtype=np.int64)
    remap[keep] = np.arange(keep.size)
    inside = (y[e[:, 0]] != 0) & (y[e[:, 1]] != 0)
    a = BinaryCRF().fit((phi, e, ef), y)
    b = BinaryCRF().fit((phi[keep], remap[e[inside]], ef[inside]), y[keep])
    np.testing.assert_allclose(a.node_weights_, b.node_weights_, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(a.edge_weights_pos_, b.edge_weights_pos_, rtol=1e-7, atol=1e-9)


def test_class_weights() -> None:
    rng = np.random.default_rng(6)
    graph = small_sample(rng, n=200, p=0.02)
    y = np.where(rng.random(200) < 0.15, -1, 1)
    n_neg = int(np.sum(y == -1))
    none = BinaryCRF().fit(graph, y)
    ones = BinaryCRF(class_weight={1: 1.0, -1: 1.0}).fit(graph, y)
    assert none.to_dict()["node_weights"] == ones.to_dict()["node_weights"]
    bal = BinaryCRF(class_weight="balanced").fit(graph, y)
    explicit = BinaryCRF(class_weight={1: 200 / (2 * (200 - n_neg)), -1: 200 / (2 * n_neg)})
    explicit.fit(graph, y)
    np.testing.assert_allclose(bal.node_weights_, explicit.node_weights_, rtol=1e-12)
    # up-weighting the minority class -1 lowers the bias (towards -1)
    assert bal.node_weights_[-1] < none.node_weights_[-1]


def test_calibration_undoes_the_class_weights() -> None:
    # features that say nothing, 1 in 4 patches suspicious (-1): the balanced fit learns even
    # odds (its training set, re-weighted, is half and half); calibrated on the labelled graph,
    # the probability is the data's 0.75; the MAP decision stays the balanced one
    n = 400
    phi = np.zeros((n, 1))
    y = np.where(np.arange(n) % 4 == 0, -1, 1)
    graph = (phi, np.zeros((0, 2), dtype=np.int64), np.zeros((0, 1)))
    bal = BinaryCRF(class_weight="balanced").fit(graph, y)
    np.testing.assert_allclose(bal.predict_proba(graph), 0.5, atol=1e-6)
    np.testing.assert_allclose(bal.calibrated_proba(graph), 0.5, atol=1e-6)  # not calibrated yet
    before = bal.predict(graph)
    bal.fit_calibration(graph, y)
    np.testing.assert_allclose(bal.calibrated_proba(graph), 0.75, atol=1e-6)
    np.testing.assert_array_equal(bal.predict(graph), before)
    # an informative feature, labels drawn from a known logistic model: the calibrated
    # probabilities of the balanced fit are those of the model that drew them
    rng = np.random.default_rng(3)
    x = rng.normal(size=(20000, 1))
    true_p = 1.0 / (1.0 + np.exp(-(2.0 * x[:, 0] + 1.5)))
    y2 = np.where(rng.random(20000) < true_p, 1, -1)
    g2 = (x, np.zeros((0, 2), dtype=np.int64), np.zeros((0, 1)))
    m = BinaryCRF(class_weight="balanced", l2=0.0).fit(g2, y2)
    assert np.abs(m.predict_proba(g2) - true_p).mean() > 0.05  # the weights bend them
    m.fit_calibration(g2, y2)
    assert np.abs(m.calibrated_proba(g2) - true_p).mean() < 0.01
    # kept in the model file; files from before it load uncalibrated
    again = BinaryCRF.from_dict(json.loads(json.dumps(bal.to_dict())))
    np.testing.assert_array_equal(again.calibrated_proba(graph), bal.calibrated_proba(graph))
    legacy = bal.to_dict()
    del legacy["calibration"]
    np.testing.assert_array_equal(BinaryCRF.from_dict(legacy).calibrated_proba(graph), bal.predict_proba(graph))
    bad = bal.to_dict()
    bad["calibration"] = [-1.0, 0.0]
    with pytest.raises(ModelFormatError, match="calibration"):
        BinaryCRF.from_dict(bad)


def test_training_errors() -> None:
    rng = np.random.default_rng(0)
    graph = small_sample(rng, n=10)
    with pytest.raises(TrainingDataError, match="both classes"):
        BinaryCRF().fit(graph, np.ones(10, int))
    with pytest.raises(TrainingDataError, match="found none"):
        BinaryCRF().fit(graph, np.zeros(10, int))
    with pytest.raises(GraphFormatError, match="expected values in"):
        BinaryCRF().fit(graph, np.full(10, 2))
    with pytest.raises(GraphFormatError, match=r"labels: expected shape \(10,\)"):
        BinaryCRF().fit(graph, np.ones(9, int))
    with pytest.raises(GraphFormatError, match="one label array per graph"):
        BinaryCRF().fit([graph, graph], [np.ones(10, int)])
    bad_ef = (graph[0], graph[1], graph[2] + 1.5)
    with pytest.raises(GraphFormatError, match=r"\[0, 1\]"):
        BinaryCRF().fit(bad_ef, np.r_[np.ones(5, int), -np.ones(5, int)])
    with pytest.raises(ValueError, match="l2"):
        BinaryCRF(l2=-1.0).fit(graph, np.r_[np.ones(5, int), -np.ones(5, int)])
    with pytest.raises(ValueError, match="pairwise"):
        BinaryCRF(pairwise="potts").fit(graph, np.r_[np.ones(5, int), -np.ones(5, int)])


def test_not_fitted_and_wrong_feature_counts() -> None:
    rng = np.random.default_rng(0)
    graph = small_sample(rng, n=10)
    for call in (
        lambda m: m.predict(graph),
        lambda m: m.predict_proba(graph),
        lambda m: m.energy(graph, np.ones(10, int)),
        lambda m: m.to_dict(),
    ):
        with pytest.raises(NotFittedError, match="fit"):
            call(BinaryCRF())
    model = BinaryCRF().fit(graph, np.r_[np.ones(5, int), -np.ones(5, int)])
    with pytest.raises(GraphFormatError, match="expected 2 features per node, found 3"):
        model.predict((np.zeros((10, 3)), graph[1], graph[2]))
    with pytest.raises(GraphFormatError, match="expected 2 features per edge, found 1"):
        model.predict((graph[0], graph[1], graph[2][:, :1]))


# ----------------------------------------------------------------------------------------------
# parameters and serialisation


def test_get_set_params() -> None:
    m = BinaryCRF(l2=0.5, class_weight="balanced")
    assert m.get_params() == {
        "l2": 0.5,
        "tied_edge_weights": False,
        "class_weight": "balanced",
        "pairwise": "agreement",
        "max_iter": 2000,
        "tol": 1e-7,
        "node_signs": None,
    }
    assert m.set_params(tied_edge_weights=True) is m and m.tied_edge_weights
    assert BinaryCRF(**m.get_params()).get_params() == m.get_params()
    with pytest.raises(ValueError, match="lr"):
        m.set_params(lr=1.0)


def test_json_round_trip_is_exact() -> None:
    rng = np.random.default_rng(13)
    graph = small_sample(rng, n=150, p=0.03)
    y = np.where(graph[0][:, 1] > 0.2, 1, -1)
    model = BinaryCRF(l2=0.3, class_weight={1: 1.0, -1: 3.0}).fit(graph, y)
    text = json.dumps(model.to_dict())
    back = BinaryCRF.from_dict(json.loads(text))
    assert back.to_dict() == model.to_dict()
    assert np.array_equal(back.node_weights_, model.node_weights_)
    assert np.array_equal(back.edge_weights_neg_, model.edge_weights_neg_)
    assert back.get_params() == model.get_params()
    assert np.array_equal(back.predict(graph), model.predict(graph))
    assert np.array_equal(back.predict_proba(graph), model.predict_proba(graph))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"format": "other"}, "expected format"),
        ({"format_version": 99}, "format_version 1"),
        ({"node_weights": [1.0]}, "node and"),
        ({"edge_weights_pos": [-1.0, 0.0]}, ">= 0"),
        ({"params": {"l2": -2.0}}, "to_dict"),
        ({"calibration": [0.0, 0.0]}, r"calibration \[a > 0, b\]"),  # a flat map of every patch to one p
    ],
)
def test_from_dict_rejects_bad_models(change, match) -> None:
    rng = np.random.default_rng(13)
    graph = small_sample(rng, n=40, p=0.1)
    data = BinaryCRF().fit(graph, np.where(graph[0][:, 0] > 0, 1, -1)).to_dict()
    data.update(change)
    with pytest.raises(ModelFormatError, match=match):
        BinaryCRF.from_dict(data)
