"""Component overlaps a_kl = ∫ q_k q_l dx against numerical integration (2-D) and Monte Carlo (7-D), their
normalisation, and the overlap graph on line2d (one component covering the ring) and planar4 (no edge between
components reaching different goals)."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

import pinvi
from pinvi.distributions import BananaMixture, GaussianMixture
from pinvi.evaluation import metrics
from pinvi.planning.graph import overlap_graph
from pinvi.planning.overlap import bhattacharyya_matrix, log_overlaps, normalised_log_overlaps


def random_mixture(rng, K, D, banana=False, scale=0.6):
    means = rng.normal(size=(K, D)) * 0.8
    chol = np.tril(rng.normal(size=(K, D, D)) * 0.15)
    chol[:, np.arange(D), np.arange(D)] = np.abs(chol[:, np.arange(D), np.arange(D)]) + scale * rng.uniform(0.3, 1, (K, D))
    if banana:
        return BananaMixture(means, chol, kappa=rng.normal(size=(K, D - 1)) * 0.8, bend_axis=rng.normal(size=(K, D)))
    return GaussianMixture(means, chol)


def grid_overlaps(model, lo=-6.0, hi=6.0, n=700):
    """∫ q_k q_l dx on a midpoint grid, from the components' own densities (2-D)."""
    h = (hi - lo) / n
    t = lo + h * (np.arange(n) + 0.5)
    X = np.stack(np.meshgrid(t, t, indexing="ij"), axis=-1).reshape(-1, 2)
    Q = np.exp(model.component_log_prob(X))                       # (n², K)
    return Q.T @ Q * h * h


def test_gaussian_overlaps_match_numerical_integration_2d():
    m = random_mixture(np.random.default_rng(0), 5, 2)
    A = grid_overlaps(m)
    np.testing.assert_allclose(np.exp(log_overlaps(m)), A, rtol=1e-5)
    np.testing.assert_allclose(np.exp(log_overlaps(m, "base")), A, rtol=1e-5)


def test_banana_overlaps_mc_match_numerical_integration_2d():
    m = random_mixture(np.random.default_rng(1), 4, 2, banana=True)
    A = grid_overlaps(m, -8, 8, 900)
    est = np.exp(log_overlaps(m, "mc", n=40000, seed=3))
    np.testing.assert_allclose(est, A, rtol=0.03, atol=3e-4)
    # the base Gaussians ignore the bend: visibly different for κ ~ 0.8
    assert np.max(np.abs(np.exp(log_overlaps(m, "base")) / A - 1)) > 0.1
    with pytest.raises(ValueError, match="closed"):
        log_overlaps(m, "closed")


def test_gaussian_overlaps_match_monte_carlo_7d():
    rng = np.random.default_rng(2)
    m = random_mixture(rng, 4, 7, scale=0.9)
    exact = log_overlaps(m)
    C = m.covariances
    n = 200000
    for k, l in [(0, 1), (1, 3), (2, 2)]:
        X = rng.multivariate_normal(m.means[k], C[k], size=n)       # independent code: SciPy's density
        v = multivariate_normal(m.means[l], C[l]).pdf(X)
        mean, se = v.mean(), v.std() / np.sqrt(n)
        assert abs(np.exp(exact[k, l]) - mean) <= 4 * se + 1e-300, (k, l, np.exp(exact[k, l]), mean, se)


def test_banana_mc_overlaps_7d_against_independent_estimate():
    rng = np.random.default_rng(4)
    m = random_mixture(rng, 3, 7, banana=True, scale=0.9)
    est = log_overlaps(m, "mc", n=20000, seed=0)
    X, lab = m.sample(120000, np.random.default_rng(9), return_labels=True)
    q = np.exp(m.component_log_prob(X))
    for k, l in [(0, 1), (1, 2), (0, 0)]:
        v = q[lab == k, l]
        se = v.std() / np.sqrt(len(v))
        # two Monte Carlo estimates (different draws): within their joint error
        assert abs(np.exp(est[k, l]) - v.mean()) <= 5 * se * 1.5, (k, l)


def test_normalisation_and_bhattacharyya():
    rng = np.random.default_rng(5)
    m = random_mixture(rng, 4, 3)
    ln = normalised_log_overlaps(log_overlaps(m))
    np.testing.assert_allclose(np.diag(ln), 0.0, atol=1e-12)
    assert np.all(ln <= 1e-12)
    # shared covariance: ã = BC²
    L = np.broadcast_to(m.chol[0], m.chol.shape).copy()
    s = GaussianMixture(m.means, L)
    ln = normalised_log_overlaps(log_overlaps(s))
    bc = bhattacharyya_matrix(s)
    np.testing.assert_allclose(np.exp(ln), bc ** 2, rtol=1e-10)
    assert bc[0, 1] == pytest.approx(metrics.gaussian_bhattacharyya(s.means[0], s.covariances[0], s.means[1],
                                                                    s.covariances[1]))
    with pytest.raises(ValueError, match="square"):
        normalised_log_overlaps(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="threshold"):
        overlap_graph(m, threshold=0.0)


def test_graph_connects_chain_and_separates_far_components():
    means = np.array([[0.0, 0], [1.0, 0], [2.0, 0], [10.0, 0]])
    m = GaussianMixture(means, np.broadcast_to(0.6 * np.eye(2), (4, 2, 2)).copy())
    g = overlap_graph(m, threshold=0.1)
    assert g.n_components == 2
    assert g.labels[0] == g.labels[1] == g.labels[2] != g.labels[3]
    assert {tuple(e) for e in g.edges} == {(0, 1), (1, 2)}          # ã(0, 2) = exp(−4/(4·0.36)) < 0.1


@pytest.fixture(scope="module")
def line2d_fit():
    return pinvi.solve(pinvi.make_problem("line2d"), seed=0, steps=250, progress=False).model


def test_line2d_graph_is_one_component_covering_the_ring(line2d_fit):
    m = line2d_fit
    p = pinvi.make_problem("line2d")
    g = overlap_graph(m, threshold=1e-2)
    assert g.n_components == 1, g.summary()
    assert len(g.edges) >= m.n_components - 1
    # the ring: grid points where p̃ is within 1 % of its maximum; the mixture has mass on all of them
    X, _ = metrics.grid_points(p.lower, p.upper, 256)
    lp = p.target.log_prob(X)
    ring = X[lp >= lp.max() + np.log(0.01)]
    lq = m.log_prob(ring)
    assert len(ring) > 100
    assert np.min(lq) >= np.max(m.log_prob(X)) + np.log(1e-3), np.min(lq)


@pytest.mark.slow
def test_planar4_no_edge_between_goals():
    from pinvi.problems.benchmarks import PLANAR4_GOALS, end_effector
    p = pinvi.make_problem("planar4")
    m = pinvi.solve(p, seed=0, components=64, evaluations=300_000, starts=256, progress=False).model
    K = m.n_components
    X = m.reparameterize(np.random.default_rng(0).standard_normal((K, 200, 10)))
    E = end_effector(X.reshape(-1, 10)).reshape(K, 200, 2)
    d = np.linalg.norm(E[:, :, None] - PLANAR4_GOALS[None, None], axis=3)
    near, which = d.min(2) < 0.1, d.argmin(2)
    goal = np.array([np.bincount(which[k][near[k]], minlength=4).argmax() if near[k].mean() > 0.5 else -1
                     for k in range(K)])
    assert len(set(goal[goal >= 0])) == 4
    g = overlap_graph(m, threshold=1e-3)
    assert len(g.edges) > K // 2
    bad = [(k, l) for k, l in g.edges if goal[k] >= 0 and goal[l] >= 0 and goal[k] != goal[l]]
    assert not bad, bad
    assert g.n_components >= 4
