"""Products of Gaussian mixtures (pinvi.distributions.product) against numerical integrals on a 2-D grid."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from pinvi.distributions import GaussianMixture
from pinvi.distributions.product import gaussian_product, observe, product, prune

# a grid fine and wide enough for the 2-D integrals below (cell 0.02, ±6)
_G = np.linspace(-6.0, 6.0, 601)
_XX, _YY = np.meshgrid(_G, _G, indexing="ij")
_PTS = np.stack([_XX.ravel(), _YY.ravel()], axis=1)
_CELL = (_G[1] - _G[0]) ** 2


def _moments(density):
    """(mass, mean, covariance) of a density on the grid."""
    p = density * _CELL
    Z = p.sum()
    m = (p[:, None] * _PTS).sum(0) / Z
    d = _PTS - m
    return Z, m, (p[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0) / Z


def _random_cov(rng, scale=1.0):
    A = rng.normal(size=(2, 2)) * scale
    return A @ A.T + 0.05 * np.eye(2)


def _mixture(rng, K, spread=2.0, scale=0.6):
    means = rng.uniform(-spread, spread, (K, 2))
    covs = np.stack([_random_cov(rng, scale) for _ in range(K)])
    w = rng.uniform(0.5, 1.5, K)
    return GaussianMixture.from_covariances(means, covs, weights=w / w.sum())


def test_product_of_two_gaussians_matches_the_integral():
    rng = np.random.default_rng(0)
    ma, mb = np.array([0.5, -0.3]), np.array([-0.4, 0.8])
    Sa, Sb = _random_cov(rng), _random_cov(rng, 0.5)
    log_z, m, S = gaussian_product(ma, Sa, mb, Sb)
    f = multivariate_normal(ma, Sa).pdf(_PTS) * multivariate_normal(mb, Sb).pdf(_PTS)
    Z, m_num, S_num = _moments(f)
    assert np.exp(log_z) == pytest.approx(Z, rel=1e-4)
    np.testing.assert_allclose(m, m_num, atol=1e-4)
    np.testing.assert_allclose(S, S_num, atol=1e-4)
    # the density itself, not only its moments
    np.testing.assert_allclose(np.exp(log_z) * multivariate_normal(m, S).pdf(_PTS[::997]), f[::997], rtol=1e-8,
                               atol=1e-14)


def test_product_with_a_very_narrow_factor_stays_positive_definite():
    log_z, m, S = gaussian_product(np.zeros(2), np.eye(2), np.array([1.0, 2.0]), 1e-12 * np.eye(2))
    assert np.all(np.linalg.eigvalsh(S) > 0)
    np.testing.assert_allclose(m, [1.0, 2.0], atol=1e-9)
    assert log_z == pytest.approx(multivariate_normal(np.zeros(2), np.eye(2)).logpdf([1.0, 2.0]), rel=1e-9)


def test_product_of_two_mixtures_matches_the_integral():
    rng = np.random.default_rng(1)
    qa, qb = _mixture(rng, 3), _mixture(rng, 4)
    q, info = product(qa, qb, return_info=True)
    assert q.n_components == 12 and info.candidates == 12 and info.mass_dropped == pytest.approx(0.0, abs=1e-12)
    f = np.exp(qa.log_prob(_PTS) + qb.log_prob(_PTS))
    Z, m_num, S_num = _moments(f)
    assert np.exp(info.log_normaliser) == pytest.approx(Z, rel=1e-4)
    Zx = np.exp(info.log_normaliser)                 # exact; the grid's Z agrees to its own error (above)
    np.testing.assert_allclose(np.exp(q.log_prob(_PTS)), f / Zx, rtol=1e-9, atol=1e-12 * f.max() / Zx)
    X = q.sample(200000, np.random.default_rng(2))
    np.testing.assert_allclose(X.mean(0), m_num, atol=0.01)


def test_pruning_keeps_the_reported_mass():
    rng = np.random.default_rng(3)
    qa, qb = _mixture(rng, 6, spread=3.0, scale=0.4), _mixture(rng, 5, spread=3.0, scale=0.4)
    full, info_full = product(qa, qb, return_info=True)
    pruned, info = product(qa, qb, max_components=5, return_info=True)
    assert pruned.n_components == 5 and info.kept == 5 and info.candidates == 30
    top = np.sort(full.weights)[::-1]
    assert info.mass_dropped == pytest.approx(1.0 - top[:5].sum(), rel=1e-9)
    assert 0 < info.mass_dropped < 1
    assert info.log_normaliser == pytest.approx(info_full.log_normaliser, rel=1e-12)
    # the kept components are the heaviest ones, renormalised: their density is the full one's restricted part
    f = np.exp(full.log_prob(_PTS))
    g = np.exp(pruned.log_prob(_PTS))
    mass_num = 1.0 - (np.minimum(f, g * (1 - info.mass_dropped)) * _CELL).sum()
    assert mass_num == pytest.approx(info.mass_dropped, abs=2e-3)
    np.testing.assert_allclose(pruned.weights.sum(), 1.0)
    _, by_mass = product(qa, qb, mass=0.9, return_info=True)
    assert by_mass.mass_dropped <= 0.1 + 1e-12 and by_mass.kept < 30
    idx, dropped = prune(np.log([0.5, 0.3, 0.2]), max_components=2)
    assert list(idx) == [0, 1] and dropped == pytest.approx(0.2)


def test_product_on_a_subset_of_coordinates_and_observe():
    rng = np.random.default_rng(4)
    qa = _mixture(rng, 3)
    qb = GaussianMixture(np.array([[0.7], [-1.0]]), chol=np.array([[[0.3]], [[0.5]]]), weights=[0.6, 0.4])
    q, info = product(qa, qb, dims=[1], return_info=True)
    f = np.exp(qa.log_prob(_PTS) + qb.log_prob(_PTS[:, 1:]))
    Z, _, _ = _moments(f)
    assert np.exp(info.log_normaliser) == pytest.approx(Z, rel=1e-4)
    Zx = np.exp(info.log_normaliser)                 # exact; the grid's Z agrees to its own error (above)
    np.testing.assert_allclose(np.exp(q.log_prob(_PTS)), f / Zx, rtol=1e-9, atol=1e-12 * f.max() / Zx)
    # observe: q(x) N(y | H x + h, R) with a per-component H
    H = rng.normal(size=(3, 1, 2))
    h, y, R = np.array([0.2]), np.array([0.5]), np.array([[0.04]])
    qo, io = observe(qa, H, y, R, offset=h, return_info=True)
    comp = qa.component_log_prob(_PTS) + qa.log_weights
    lik = np.stack([multivariate_normal(y, R).logpdf((_PTS @ H[k].T + h)) for k in range(3)], axis=1)
    f = np.exp(comp + lik).sum(1)
    Z, _, _ = _moments(f)
    assert np.exp(io.log_normaliser) == pytest.approx(Z, rel=1e-4)
    Zx = np.exp(io.log_normaliser)
    np.testing.assert_allclose(np.exp(qo.log_prob(_PTS)), f / Zx, rtol=1e-9, atol=1e-12 * f.max() / Zx)


def test_product_bad_input():
    rng = np.random.default_rng(5)
    qa = _mixture(rng, 2)
    with pytest.raises(ValueError, match="same dimension"):
        product(qa, GaussianMixture(np.zeros((1, 3))))
    with pytest.raises(ValueError, match="dims"):
        product(qa, GaussianMixture(np.zeros((1, 1))), dims=[2])
    with pytest.raises(ValueError, match="GaussianMixture"):
        product(qa, "not a mixture")
    with pytest.raises(ValueError, match="max_components"):
        product(qa, qa, max_components=0)
    with pytest.raises(ValueError, match="mean_a"):
        gaussian_product([np.nan, 0.0], np.eye(2), [0.0, 0.0], np.eye(2))
    with pytest.raises(ValueError, match="H must have shape"):
        observe(qa, np.ones((1, 3)), [0.0], np.eye(1))
    with pytest.raises(ValueError, match="positive definite"):
        observe(qa, np.ones((1, 2)), [0.0], -np.eye(1))


# ------------------------------------------------------------------ the product fitted variationally (expected GN)
def _planar2_target(transformation, dim, name="objective"):
    from pinvi.experts import Gaussian
    from pinvi.robot import load_robot
    from pinvi.target import Target, Term
    r = load_robot("planar2")
    return Target(r, [Term(transformation, Gaussian(np.zeros(dim), std=1.0), name=name)])


def _by_mean(q):
    order = np.lexsort(q.means.T[::-1])
    return q.means[order], q.covariances[order], q.log_weights[order]


def test_variational_product_with_a_linear_objective_is_the_closed_form_product():
    """T(x) = x (the joint coordinates): the expected Gauss–Newton step is exact, one round with β = 1 is the
    closed-form product (`observe`) and further rounds stay there; the weights and the bound are exact too."""
    from pinvi.inference.warmstart import LinearisedProduct
    from pinvi.transformations.joints import JointCoordinates
    target = _planar2_target(JointCoordinates([0, 1]), 2)
    rng = np.random.default_rng(6)
    q = _mixture(rng, 3, spread=1.0, scale=0.4)
    y, std = np.array([0.3, -0.2]), 0.3
    lp = LinearisedProduct(q, target, "objective", std)
    ref, rinfo = observe(q, np.eye(2), y, std ** 2 * np.eye(2), return_info=True)
    m_ref, S_ref, lw_ref = _by_mean(ref)
    for rounds in (1, 4):
        qv, info = lp.variational(y, rounds=rounds, beta=1.0, iterations=0, n=2, rng=7, return_info=True)
        m, S, _ = _by_mean(qv)
        np.testing.assert_allclose(m, m_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(S, S_ref, rtol=1e-9, atol=1e-12)
        assert info.candidates == 3 and info.kept == 3 and info.evaluations == 3 * (rounds * 2 + 2)
    # the weights: −KL(q_a ‖ N_a) + E[ℓ] = log ∫ N_a N(y | x, σ²) at the exact product (E[ℓ] from samples)
    qv, info = lp.variational(y, rounds=1, beta=1.0, iterations=0, n=40000, rng=8, return_info=True)
    np.testing.assert_allclose(_by_mean(qv)[2], lw_ref, atol=0.02)
    assert info.log_normaliser == pytest.approx(rinfo.log_normaliser, abs=0.02)
    # damped steps reach the same fixed point
    qd = lp.variational(y, rounds=60, beta=0.5, iterations=0, n=2, rng=9)
    np.testing.assert_allclose(_by_mean(qd)[0], m_ref, atol=1e-9)
    np.testing.assert_allclose(_by_mean(qd)[1], S_ref, atol=1e-9)


def _tip_x(X):
    """The planar arm's tip x = cos a + cos(a + b) and its gradient (independent of the library's kinematics)."""
    a, b = X[..., 0], X[..., 1]
    return np.cos(a) + np.cos(a + b), np.stack([-np.sin(a) - np.sin(a + b), -np.sin(a + b)], axis=-1)


def test_variational_product_is_the_expected_gauss_newton_fixed_point():
    """A curved objective (the arm's tip x, a curve in the joint plane): after enough rounds, each component
    satisfies Λ = Σ_a⁻¹ + E_q[JᵀJ]/σ² and Σ_a⁻¹ (μ_a − m) + E_q[Jᵀ (y − T)]/σ² = 0, the expectations here by
    Gauss–Hermite quadrature with the analytic kinematics; it is narrower than the product linearised at one point
    where the curve bends; its log-normaliser is the bound F = E_q[log N_a + ℓ − log q] (by quadrature), below the
    exact log ∫ N_a N(y | T, σ²) (a 2-D grid integral)."""
    from numpy.polynomial.hermite_e import hermegauss

    from pinvi.inference.warmstart import LinearisedProduct
    from pinvi.transformations.frames import FramePosition
    target = _planar2_target(FramePosition("ee", rows=[0]), 1)
    mu = np.array([[0.3, 1.2], [-0.6, 0.9]])
    Sa = np.stack([np.diag([0.15, 0.25]), np.array([[0.2, 0.05], [0.05, 0.1]])])
    y, std = np.array([1.1]), 0.05
    z, w = hermegauss(60)
    Z = np.stack(np.meshgrid(z, z, indexing="ij"), -1).reshape(-1, 2)
    W = np.outer(w, w).ravel() / (2 * np.pi)
    g = np.linspace(-3.0, 3.0, 1501)                                 # the exact normaliser's grid (±3 rad)
    G, cell = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2), (g[1] - g[0]) ** 2
    lik = np.exp(-0.5 * ((y[0] - _tip_x(G)[0]) / std) ** 2) / np.sqrt(2 * np.pi * std ** 2)
    for j in range(2):
        lp = LinearisedProduct(GaussianMixture.from_covariances(mu[j:j + 1], Sa[j:j + 1]), target, "objective", std)
        prior = np.linalg.inv(Sa[j])
        lin = lp.at(y, iterations=3).covariances[0]
        for rounds, converged in ((0, False), (40, True)):
            qv, info = lp.variational(y, rounds=rounds, beta=0.5, n=4000, iterations=3, rng=10, return_info=True)
            m, P = qv.means[0], qv.covariances[0]
            L = np.linalg.cholesky(P)
            T, J = _tip_x(m + Z @ L.T)
            lam = prior + np.einsum("n,ni,nj->ij", W, J, J) / std ** 2
            grad = prior @ (mu[j] - m) + np.einsum("n,ni,n->i", W, J, y[0] - T) / std ** 2
            # the remaining Newton step in the component's own units, and Λ against its fixed-point value
            step = np.linalg.norm(np.linalg.solve(L, np.linalg.solve(lam, grad)))
            ratio = np.linalg.eigvals(P @ lam).real
            if converged:
                assert step < 0.03
                np.testing.assert_allclose(ratio, 1.0, atol=0.03)
                assert np.linalg.det(P) < 0.9 * np.linalg.det(lin)   # narrower where the curve bends
                # the bound F = E_q[log N_a + ℓ − log q] (quadrature) and the exact log ∫ N_a N(y | T, σ²) (grid)
                X = m + Z @ L.T
                F = W @ (multivariate_normal(mu[j], Sa[j]).logpdf(X) - multivariate_normal(m, P).logpdf(X)
                         - 0.5 * ((y[0] - _tip_x(X)[0]) / std) ** 2 - 0.5 * np.log(2 * np.pi * std ** 2))
                assert info.log_normaliser == pytest.approx(F, abs=0.05)
                assert info.log_normaliser < np.log(np.sum(multivariate_normal(mu[j], Sa[j]).pdf(G) * lik) * cell)
            else:                                                    # the point linearisation is not there
                assert step > 0.2 or np.max(np.abs(ratio - 1.0)) > 0.2


def test_variational_product_bad_input():
    from pinvi.inference.warmstart import LinearisedProduct
    from pinvi.transformations.joints import JointCoordinates
    lp = LinearisedProduct(_mixture(np.random.default_rng(11), 2), _planar2_target(JointCoordinates([0, 1]), 2),
                           "objective", 0.1)
    for bad, match in (({"n": 3}, "even"), ({"n": 0}, "n must be"), ({"beta": 0.0}, "beta"), ({"beta": 1.5}, "beta"),
                       ({"rounds": -1}, "rounds"), ({"iterations": 1.5}, "iterations")):
        with pytest.raises(ValueError, match=match):
            lp.variational([0.0, 0.0], **bad)
    with pytest.raises(ValueError, match="y"):
        lp.variational([np.nan, 0.0])
    with pytest.raises(ValueError, match="iterations"):
        lp.at([0.0, 0.0], iterations=-1)
