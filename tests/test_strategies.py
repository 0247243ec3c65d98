"""Unit tests of pinvi.strategies (starts, climbs, selection, clusters, iBLR pieces, the NGVI fit)."""

import numpy as np
import pytest

from pinvi.metrics import neg_elbo
from pinvi.mixtures import GaussianMixture
from pinvi.strategies import (allocate_samples, climb, cluster_labels, fit_ngvi, iblr_step, normal_starts,
                              reseed, select_starts, split_components, stein_hessian, step_schedule,
                              weight_step)


class GaussianMixtureTarget:
    """An analytic target: log p̃ = log Σ_j w_j N(x | m_j, s_j² I) + c, with evaluation counter and temperature."""

    def __init__(self, means, stds, weights, const=0.0):
        self.m = np.asarray(means, float)
        self.s = np.asarray(stds, float)
        self.w = np.asarray(weights, float)
        self.c = const
        self.dim = self.m.shape[1]
        self.exact_gradient = True
        self.evaluations = 0
        self.temperature = 1.0

    def _terms(self, X):
        d = X[:, None, :] - self.m[None]
        D = self.dim
        lc = (np.log(self.w) - D * np.log(self.s) - 0.5 * D * np.log(2 * np.pi))[None] \
            - 0.5 * np.sum(d * d, 2) / self.s[None] ** 2
        top = lc.max(1, keepdims=True)
        lse = top[:, 0] + np.log(np.exp(lc - top).sum(1))
        r = np.exp(lc - lse[:, None])
        g = -np.einsum("nj,njd->nd", r / self.s[None] ** 2, d)
        return lse + self.c, g

    def log_prob(self, X):
        X = np.atleast_2d(X)
        self.evaluations += len(X)
        return self._terms(X)[0] / self.temperature

    def log_prob_and_grad(self, X):
        X = np.atleast_2d(X)
        self.evaluations += len(X)
        v, g = self._terms(X)
        return v / self.temperature, g / self.temperature


# ------------------------------------------------------------------------------------------- starts
def test_normal_starts_moments_and_determinism():
    std = np.array([1.0, 0.2, 3.0])
    X = normal_starts(4096, std, seed=3, mean=[1.0, 0.0, -2.0])
    assert X.shape == (4096, 3)
    np.testing.assert_allclose(X.mean(0), [1.0, 0.0, -2.0], atol=0.02 * std.max())
    np.testing.assert_allclose(X.std(0), std, rtol=0.03)
    np.testing.assert_array_equal(X, normal_starts(4096, std, seed=3, mean=[1.0, 0.0, -2.0]))
    assert not np.array_equal(X, normal_starts(4096, std, seed=4, mean=[1.0, 0.0, -2.0]))
    with pytest.raises(ValueError):
        normal_starts(10, [1.0, -1.0])
    with pytest.raises(ValueError):
        normal_starts(0, [1.0])


def test_climb_reaches_the_modes_and_counts_evaluations():
    t = GaussianMixtureTarget([[2.0, 0.0], [-2.0, 0.0]], [0.1, 0.1], [0.5, 0.5])
    X0 = np.array([[1.5, 0.4], [-2.5, -0.3], [1.0, 0.0]])
    res = climb(t, X0, 200, lr=0.05, lr_final=1e-3)
    np.testing.assert_allclose(res.X, [[2, 0], [-2, 0], [2, 0]], atol=2e-3)
    assert res.evaluations == 3 * 201 == t.evaluations
    assert np.all(res.log_p > t._terms(X0)[0])
    with pytest.raises(ValueError):
        climb(t, np.zeros((2, 3)), 5)


# ------------------------------------------------------------------------------------------- selection
def test_select_starts_best_distance_and_quota():
    X = np.array([[0.0, 0], [0.01, 0], [1, 0], [2, 0], [5, 5]])
    lp = np.array([10.0, 9.0, 8.0, 7.0, -50.0])
    np.testing.assert_array_equal(select_starts(X, lp, 2), [0, 1])
    np.testing.assert_array_equal(select_starts(X, lp, 2, min_distance=0.5), [0, 2])
    groups = np.array([0, 0, 0, 0, 1])
    got = select_starts(X, lp, 2, groups=groups, min_per_group=1)
    assert set(got) == {0, 4}                                   # the poor group still gets its row
    # fill-up when the distance rule leaves too few
    assert len(select_starts(X, lp, 5, min_distance=100.0)) == 5
    assert len(set(select_starts(X, lp, 4, min_distance=100.0))) == 4


def test_cluster_labels_single_linkage_and_mask():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(20, 3)) * 0.05
    B = rng.normal(size=(15, 3)) * 0.05 + 3.0
    X = np.r_[A, B, [[10.0, 10, 10]]]
    mask = np.ones(len(X), bool)
    mask[-1] = False
    lab = cluster_labels(X, 0.5, mask=mask)
    assert lab[-1] == -1
    assert len(set(lab[:20])) == 1 and len(set(lab[20:35])) == 1 and lab[0] != lab[20]
    assert lab[0] == 0 and lab[20] == 1                          # numbered by first appearance
    assert len(set(cluster_labels(X, 100.0))) == 1


# ------------------------------------------------------------------------------------------- pieces
def test_step_schedule_endpoints():
    for kind in ("geometric", "cosine", "linear"):
        f = step_schedule(kind, 0.2, 0.01)
        assert f(0.0) == pytest.approx(0.2) and f(1.0) == pytest.approx(0.01)
        vals = [f(x) for x in np.linspace(0, 1, 11)]
        assert np.all(np.diff(vals) <= 1e-12)
        assert f(2.0) == pytest.approx(0.01)
    assert step_schedule("geometric", 0.2, 0.01)(0.5) == pytest.approx(np.sqrt(0.2 * 0.01))
    assert step_schedule("constant", 0.3, 0.01)(0.7) == 0.3
    with pytest.raises(ValueError):
        step_schedule("stairs", 0.1, 0.01)


def test_allocate_samples():
    w = np.array([0.7, 0.1, 0.1, 0.1])
    S = allocate_samples(w, 40, minimum=2, share=0.5)
    assert S.sum() <= 40 and S.sum() >= 37 and np.all(S >= 2)
    assert S[0] > S[1] == S[2] == S[3]
    np.testing.assert_array_equal(allocate_samples(w, 40, minimum=2, share=0.0), [10, 10, 10, 10])
    np.testing.assert_array_equal(allocate_samples(w, 8, minimum=2, share=1.0), [2, 2, 2, 2])
    with pytest.raises(ValueError):
        allocate_samples(w, 7, minimum=2)


def test_stein_hessian_recovers_a_quadratic():
    rng = np.random.default_rng(1)
    D, K, S = 3, 2, 40000
    H = np.array([[[-2.0, 0.5, 0], [0.5, -1.0, 0.2], [0, 0.2, -3.0]], [[-1.0, 0, 0], [0, -5.0, 1.0], [0, 1.0, -2.0]]])
    b = np.array([[1.0, 0, -1], [0.5, 2, 0]])
    L = np.array([np.diag([0.5, 1.0, 0.2]), [[1.0, 0, 0], [0.3, 0.5, 0], [0.1, -0.2, 0.4]]])
    eta = rng.standard_normal((K * S, D))
    comp = np.repeat(np.arange(K), S)
    # gradient of f(x) = bᵀ(x−μ) + ½ (x−μ)ᵀ H (x−μ) at x = μ + L η (μ = 0)
    h = b[comp] + np.einsum("nij,nj->ni", H[comp], np.einsum("nij,nj->ni", L[comp], eta))
    est = stein_hessian(h, eta, np.linalg.inv(L), np.full(K, S))
    np.testing.assert_allclose(est, H, atol=0.1)
    np.testing.assert_allclose(est, est.transpose(0, 2, 1))
    with pytest.raises(ValueError):
        stein_hessian(h[:3], eta[:3], np.linalg.inv(L)[:1], np.array([3]) - 2)


def test_iblr_step_converges_to_a_gaussian_target():
    # single component, target N(m, P⁻¹): f = log p − log q, E∇f = −P(μ − m), E∇²f = −P + Λ
    m = np.array([1.0, -2.0])
    P = np.array([[4.0, 1.0], [1.0, 2.0]])
    mu, L = np.zeros((1, 2)), np.eye(2)[None] * 3.0
    for _ in range(60):
        Lam = np.linalg.inv(L[0] @ L[0].T)
        mu, L = iblr_step(mu, L, (-P @ (mu[0] - m))[None], (-P + Lam)[None], 0.5)
    np.testing.assert_allclose(mu[0], m, atol=1e-6)
    np.testing.assert_allclose(L[0] @ L[0].T, np.linalg.inv(P), atol=1e-6)


def test_iblr_step_stays_positive_definite_and_clips():
    L = np.eye(2)[None]
    hess = np.array([[[50.0, 0.0], [0.0, -50.0]]])            # a wild estimate in both directions
    for beta in (0.1, 1.0, 10.0):
        _, L2 = iblr_step(np.zeros((1, 2)), L, np.zeros((1, 2)), hess, beta)
        ev = np.linalg.eigvalsh(L2[0] @ L2[0].T)
        assert np.all(ev > 0) and np.all(ev <= 2.0 + 1e-12)      # whitened precision ≥ I/2
    _, L3 = iblr_step(np.zeros((1, 2)), L, np.zeros((1, 2)), hess, 1.0, max_step=0.1)
    ev = np.sort(np.linalg.eigvalsh(L3[0] @ L3[0].T))
    np.testing.assert_allclose(ev, np.sort(1 / np.array([1 - 0.1 + 0.005, 1 + 0.1 + 0.005])), rtol=1e-9)


def test_weight_step_fixed_point():
    e = np.array([-1.0, -3.0, 0.5])                               # per-component ELBOs
    lw = np.log(np.full(3, 1 / 3))
    for _ in range(200):
        m = lw - e                                                  # m_k = log π_k − ELBO_k (no overlap)
        lw = weight_step(lw, m, 0.2)
    np.testing.assert_allclose(np.exp(lw), np.exp(e) / np.exp(e).sum(), rtol=1e-6)
    assert np.exp(lw).sum() == pytest.approx(1.0)


def test_split_components_preserves_moments():
    rng = np.random.default_rng(2)
    means = rng.normal(size=(3, 4))
    A = rng.normal(size=(3, 4, 4))
    chol = np.linalg.cholesky(A @ A.transpose(0, 2, 1) + 0.1 * np.eye(4))
    lw = np.log([0.5, 0.3, 0.2])
    m2, c2, l2, parent = split_components(means, chol, lw, which=[0, 2], offset=0.6)
    assert m2.shape == (5, 4) and c2.shape == (5, 4, 4) and l2.shape == (5,)
    np.testing.assert_array_equal(parent, [0, 1, 2, 0, 2])
    assert np.exp(l2).sum() == pytest.approx(1.0)
    for k, child in ((0, 3), (2, 4)):
        pair_mean = 0.5 * (m2[k] + m2[child])
        S = lambda i: c2[i] @ c2[i].T
        d = m2[k] - pair_mean
        pair_cov = 0.5 * (S(k) + S(child)) + np.outer(d, d)
        np.testing.assert_allclose(pair_mean, means[k], atol=1e-12)
        np.testing.assert_allclose(pair_cov, chol[k] @ chol[k].T, atol=1e-10)
        assert np.linalg.norm(d) > 0
    np.testing.assert_array_equal(m2[1], means[1])


def test_reseed_moves_light_components():
    means = np.zeros((3, 2))
    chol = np.stack([np.eye(2), 2 * np.eye(2), 3 * np.eye(2)])
    lw = np.log([0.6, 0.399, 0.001])
    X = np.array([[1.0, 1], [5, 5], [2, 2]])
    m2, c2, l2, moved = reseed(means, chol, lw, X, np.array([0.0, 3.0, 1.0]), np.array([0, 1, 0]), 0.05)
    np.testing.assert_array_equal(moved, [2])
    np.testing.assert_array_equal(m2[2], [5, 5])
    np.testing.assert_array_equal(c2[2], 2 * np.eye(2))            # the covariance of the source component
    assert np.exp(l2)[2] == pytest.approx(0.05 / 3, rel=1e-6) and np.exp(l2).sum() == pytest.approx(1)


# ------------------------------------------------------------------------------------------- the fit
def _two_bumps():
    return GaussianMixtureTarget([[3.0, 0.0], [-3.0, 1.0]], [0.3, 0.5], [0.3, 0.7], const=2.0)


def test_fit_ngvi_fits_a_gaussian_mixture_target():
    t = _two_bumps()
    q0 = GaussianMixture(np.array([[2.5, 0.3], [-2.5, 0.5]]), chol=np.broadcast_to(np.eye(2), (2, 2, 2)).copy())
    res = fit_ngvi(t, q0, budget=20000, samples=8, beta=0.3, beta_final=0.02, progress=False, seed=1)
    assert res.evaluations <= 20000 and res.evaluations == t.evaluations
    q = res.mixture
    ne = neg_elbo(q, t, n=20000, rng=np.random.default_rng(0))
    assert ne.value == pytest.approx(-2.0, abs=0.02)             # −log Z = −2: q = p exactly possible
    order = np.argsort(q.means[:, 0])
    np.testing.assert_allclose(q.weights[order], [0.7, 0.3], atol=0.03)
    np.testing.assert_allclose(q.means[order], [[-3, 1], [3, 0]], atol=0.05)
    np.testing.assert_allclose(q.covariances[order],
                               [0.25 * np.eye(2), 0.09 * np.eye(2)], atol=0.03)
    np.testing.assert_allclose(q0.means, q.means)                # same size: updated in place too


def test_fit_ngvi_is_deterministic_splits_and_restores_temperature():
    runs = []
    for _ in range(2):
        t = _two_bumps()
        q0 = GaussianMixture(np.array([[2.5, 0.3], [-2.5, 0.5]]), chol=np.broadcast_to(np.eye(2), (2, 2, 2)).copy())
        res = fit_ngvi(t, q0, budget=6000, samples=4, split_at=[0.5], temperature=lambda f: 1 + 9 * (1 - f),
                       progress=False, seed=7)
        assert t.temperature == 1.0
        runs.append(res)
    a, b = runs
    assert a.mixture.n_components == 4
    np.testing.assert_array_equal(a.mixture.means, b.mixture.means)
    np.testing.assert_array_equal(a.history["neg_elbo"], b.history["neg_elbo"])
    assert a.history["temperature"][0] > 5 and a.history["temperature"][-1] < 1.1
    assert np.all(np.diff(a.history["evaluations"]) > 0) and a.evaluations <= 6000


def test_fit_ngvi_rejects_bad_input():
    t = _two_bumps()
    q = GaussianMixture(np.zeros((2, 2)))
    with pytest.raises(ValueError):
        fit_ngvi(t, q, budget=100, samples=1)                     # below min_samples
    with pytest.raises(ValueError):
        fit_ngvi(t, GaussianMixture(np.zeros((2, 3))), budget=100)
