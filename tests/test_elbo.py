"""The mixture −ELBO estimator and its hand-derived gradient."""

import zlib

import numpy as np
import pytest

from pinvi.inference.objectives import draw_eta, neg_elbo, neg_elbo_and_grad
from pinvi.errors import NonFiniteError
from pinvi.distributions import BananaMixture, GaussianMixture


# ------------------------------------------------------------------ analytic targets
class GaussianTarget:
    """log p̃(x) = log N(x | m, Σ) + log_z (normalising constant Z = exp(log_z))."""

    exact_gradient = True

    def __init__(self, mean, cov, log_z=0.0):
        self.mean = np.asarray(mean, float)
        self.cov = np.asarray(cov, float)
        self.dim = len(self.mean)
        self.prec = np.linalg.inv(self.cov)
        self.log_z = log_z
        self.const = log_z - 0.5 * (self.dim * np.log(2 * np.pi) + np.linalg.slogdet(self.cov)[1])
        self.evaluations = 0
        self.calls = []

    def log_prob(self, X):
        d = X - self.mean
        return self.const - 0.5 * np.einsum("na,ab,nb->n", d, self.prec, d)

    def log_prob_and_grad(self, X):
        self.evaluations += len(X)
        self.calls.append(X.shape)
        d = X - self.mean
        return self.log_prob(X), -d @ self.prec


class BananaTarget:
    """log p̃ = −(x1 − x0²)²/0.1 − x0²/2 − Σ_{i≥2} x_i²/2 (non-Gaussian, strongly curved)."""

    exact_gradient = True

    def __init__(self, dim):
        self.dim = dim

    def log_prob(self, X):
        r = X[:, 1] - X[:, 0] ** 2
        return -r ** 2 / 0.1 - 0.5 * X[:, 0] ** 2 - 0.5 * np.sum(X[:, 2:] ** 2, axis=1)

    def log_prob_and_grad(self, X):
        r = X[:, 1] - X[:, 0] ** 2
        g = np.zeros_like(X)
        g[:, 0] = 4 * r * X[:, 0] / 0.1 - X[:, 0]
        g[:, 1] = -2 * r / 0.1
        g[:, 2:] = -X[:, 2:]
        return self.log_prob(X), g


def correlated_gaussian_target(D, rng, log_z=0.0):
    A = rng.normal(size=(D, D))
    return GaussianTarget(rng.normal(size=D) * 0.5, A @ A.T / D + 0.3 * np.eye(D), log_z)


def random_mixture(family, rng, K, D, covariance_type="full"):
    L = np.zeros((K, D, D)) if covariance_type == "diag" else np.tril(rng.normal(size=(K, D, D)) * 0.3, -1)
    L[:, np.arange(D), np.arange(D)] = np.exp(rng.normal(size=(K, D)) * 0.3 - 0.5)
    kw = dict(means=rng.normal(size=(K, D)) * 0.7, chol=L, logits=rng.normal(size=K),
              covariance_type=covariance_type)
    if family == "banana":
        return BananaMixture(kappa=rng.normal(size=(K, D - 1)) * 0.5, bend_axis=rng.normal(size=(K, D)), **kw)
    return GaussianMixture(**kw)


def fd_gradient(mixture, target, eta, h=1e-6):
    out = {}
    for key, p in mixture.params.items():
        g = np.zeros_like(p)
        for idx in np.ndindex(p.shape):
            old = p[idx]
            p[idx] = old + h
            up = neg_elbo_and_grad(mixture, target, eta=eta)[0]
            p[idx] = old - h
            down = neg_elbo_and_grad(mixture, target, eta=eta)[0]
            p[idx] = old
            g[idx] = (up - down) / (2 * h)
        out[key] = g
    return out


# ------------------------------------------------------------------ gradient vs finite differences
@pytest.mark.parametrize("family,cov", [("gaussian", "full"), ("banana", "full"), ("gaussian", "diag"),
                                        ("banana", "diag")])
@pytest.mark.parametrize("target_name", ["correlated_gaussian", "banana"])
def test_gradient_matches_finite_differences(family, cov, target_name):
    rng = np.random.default_rng(zlib.crc32(f"{family}-{cov}-{target_name}".encode()))
    K, D, S = 3, 3, 6
    mixture = random_mixture(family, rng, K, D, cov)
    target = correlated_gaussian_target(D, rng) if target_name == "correlated_gaussian" else BananaTarget(D)
    eta = draw_eta(mixture, S, rng)
    value, grads, info = neg_elbo_and_grad(mixture, target, eta=eta)
    assert set(grads) == set(mixture.params)
    fd = fd_gradient(mixture, target, eta)
    for key in mixture.params:
        assert grads[key].shape == mixture.params[key].shape
        scale = np.abs(fd[key]).max()
        assert scale > 1e-3 or key == "chol_raw", key          # every group is exercised
        err = np.linalg.norm(grads[key] - fd[key]) / np.linalg.norm(fd[key])
        assert err < 1e-5, (key, err)
        np.testing.assert_allclose(grads[key], fd[key], rtol=1e-5, atol=1e-6 * scale, err_msg=key)
    if "chol_raw" in grads:                                      # the ignored upper triangle
        iu = np.triu_indices(D, 1)
        assert np.all(grads["chol_raw"][:, iu[0], iu[1]] == 0)


@pytest.mark.parametrize("family", ["gaussian", "banana"])
def test_score_term_is_the_fixed_sample_derivative_and_matters(family):
    """grad(score=True) − grad(score=False) is the derivative of Σ_k π_k mean_s log q(x_ks) with the
    samples and the outer weights π held fixed (log q's own λ-dependence), and it is far from
    negligible at random parameters: a gradient without it would miss the FD tolerance by orders."""
    rng = np.random.default_rng(20)
    K, D, S = 3, 3, 6
    m = random_mixture(family, rng, K, D)
    target = BananaTarget(D)
    eta = draw_eta(m, S, rng)
    _, full, info = neg_elbo_and_grad(m, target, eta=eta)
    _, path, info2 = neg_elbo_and_grad(m, target, eta=eta, score=False)
    assert info["score"] and not info2["score"]
    X = info["X"].copy()
    pi_fixed = m.weights.copy()

    def fixed_x_value():
        return float(pi_fixed @ m.log_prob(X).reshape(K, S).mean(1))

    h = 1e-6
    for key, p in m.params.items():
        sc = np.zeros_like(p)
        for idx in np.ndindex(p.shape):
            old = p[idx]
            p[idx] = old + h
            up = fixed_x_value()
            p[idx] = old - h
            down = fixed_x_value()
            p[idx] = old
            sc[idx] = (up - down) / (2 * h)
        np.testing.assert_allclose(full[key] - path[key], sc, rtol=1e-5, atol=1e-6 * np.abs(sc).max(),
                                   err_msg=key)
        assert np.linalg.norm(sc) > 1e-4 * np.linalg.norm(full[key]), key    # 10x the FD tolerance


# ------------------------------------------------------------------ value
def gaussian_kl(m0, S0, m1, S1):
    D = len(m0)
    P1 = np.linalg.inv(S1)
    d = m1 - m0
    return 0.5 * (np.trace(P1 @ S0) + d @ P1 @ d - D + np.linalg.slogdet(S1)[1] - np.linalg.slogdet(S0)[1])


def test_value_is_kl_minus_log_z_in_expectation():
    """E_q[log q − log p̃] = KL(q ‖ p) − log Z for p̃ = Z p."""
    rng = np.random.default_rng(21)
    D = 3
    target = correlated_gaussian_target(D, rng, log_z=2.5)
    L = np.tril(rng.normal(size=(1, D, D)) * 0.3, -1) + np.diag([0.8, 0.6, 0.9])
    q = GaussianMixture(rng.normal(size=(1, D)) * 0.3, L)
    exact = gaussian_kl(q.means[0], q.covariances[0], target.mean, target.cov) - target.log_z
    S = 40_000
    value, _, info = neg_elbo_and_grad(q, target, S, rng)
    diff = info["log_q"] - info["log_p"]
    se = diff.std() / np.sqrt(S)
    assert abs(value - exact) < 4 * se, (value, exact, se)
    # entropy of a single Gaussian
    H = 0.5 * D * (1 + np.log(2 * np.pi)) + np.log(np.diag(L[0])).sum()
    assert abs(info["entropy"] - H) < 4 * info["log_q"].std() / np.sqrt(S)
    # plain Monte Carlo estimator with its standard error
    est, stderr = neg_elbo(q, target, 40_000, rng)[:2]
    assert 0 < stderr < 0.05 and abs(est - exact) < 4 * stderr
    # q = p: log q − log p̃ = −log Z at every sample, so the value is exact and the gradient zero
    p = GaussianMixture(target.mean[None], np.linalg.cholesky(target.cov)[None])
    value, grads, _ = neg_elbo_and_grad(p, target, 50, rng, score=False)
    assert abs(value + target.log_z) < 1e-12
    for key, g in grads.items():                     # "sticking the landing": zero variance at q = p
        np.testing.assert_allclose(g, 0, atol=1e-12, err_msg=key)
    # with the score term the gradient is the estimate's exact derivative: zero only in expectation
    S = 20_000
    value, grads, _ = neg_elbo_and_grad(p, target, S, rng)
    assert abs(value + target.log_z) < 1e-12
    se_means = np.sqrt(np.diag(target.prec) / S)
    assert np.all(np.abs(grads["means"][0]) < 5 * se_means)
    assert np.abs(grads["chol_raw"]).max() < 0.05
    est, stderr = neg_elbo(p, target, 100, rng)[:2]
    assert abs(est + target.log_z) < 1e-12 and stderr < 1e-12


def test_mixture_value_is_kl_in_expectation_for_a_matching_mixture_target():
    """With p̃ = Z q itself (a 3-component mixture), the value is −log Z at every sample."""
    rng = np.random.default_rng(22)
    q = random_mixture("banana", rng, K=3, D=3)

    class MixtureTarget:
        dim = 3
        exact_gradient = True

        def log_prob(self, X):
            return q.log_prob(X) + 1.7

        def log_prob_and_grad(self, X):
            v, g = q.log_prob_and_grad(X)
            return v + 1.7, g

    value, grads, info = neg_elbo_and_grad(q, MixtureTarget(), 20, rng)
    assert abs(value + 1.7) < 1e-10
    np.testing.assert_allclose(info["values"], -1.7, atol=1e-10)
    # the expected gradient is zero, but the estimator's is the score part only (its mean is zero)
    assert np.all(np.isfinite(grads["kappa"]))


# ------------------------------------------------------------------ interface
def test_info_and_one_target_call_per_step():
    rng = np.random.default_rng(23)
    K, D, S = 4, 3, 7
    m = random_mixture("gaussian", rng, K, D)
    target = correlated_gaussian_target(D, rng)
    value, grads, info = neg_elbo_and_grad(m, target, S, rng)
    assert target.calls == [(K * S, D)]
    assert info["evaluations"] == K * S == target.evaluations
    assert info["X"].shape == (K * S, D) and info["eta"].shape == (K, S, D)
    np.testing.assert_allclose(info["X"].reshape(K, S, D), m.reparameterize(info["eta"]))
    np.testing.assert_allclose(info["log_p"], target.log_prob(info["X"]))
    np.testing.assert_allclose(info["log_q"], m.log_prob(info["X"]))
    assert info["values"].shape == (K,)
    np.testing.assert_allclose(value, m.weights @ info["values"])
    np.testing.assert_allclose(value, -info["entropy"] - info["expected_log_p"])
    assert info["exact_gradient"] is True
    # common random numbers: same eta → same value and gradient
    v2, g2, _ = neg_elbo_and_grad(m, target, eta=info["eta"])
    assert v2 == value and all(np.array_equal(g2[k], grads[k]) for k in grads)
    with pytest.raises(ValueError, match="eta"):
        neg_elbo_and_grad(m, target, eta=np.zeros((K + 1, S, D)))
    with pytest.raises(ValueError, match="n_samples"):
        neg_elbo_and_grad(m, target, S + 1, eta=info["eta"])
    with pytest.raises(ValueError, match="n_samples"):
        neg_elbo_and_grad(m, target, 0, rng)
    with pytest.raises(ValueError, match="dim"):
        neg_elbo_and_grad(m, BananaTarget(D + 1), S, rng)


def test_non_finite_target_raises_naming_the_target():
    rng = np.random.default_rng(24)
    K, D, S = 3, 3, 5
    m = random_mixture("banana", rng, K, D)
    eta = draw_eta(m, S, rng)

    class NaNTarget(BananaTarget):
        def __init__(self, dim, bad_value=True):
            super().__init__(dim)
            self.bad_value = bad_value

        def log_prob_and_grad(self, X):
            v, g = super().log_prob_and_grad(X)
            if self.bad_value:
                v[2 * S + 1] = np.nan                     # a sample of component 2
            else:
                g[S, 0] = np.inf                          # a sample of component 1
            return v, g

    with pytest.raises(NonFiniteError, match=r"target.*log_prob.*components \[2\]"):
        neg_elbo_and_grad(m, NaNTarget(D), eta=eta)
    with pytest.raises(NonFiniteError, match=r"target.*gradient.*components \[1\]"):
        neg_elbo_and_grad(m, NaNTarget(D, bad_value=False), eta=eta)

    class NaNLogProb(BananaTarget):
        def log_prob(self, X):
            v = super().log_prob(X)
            v[0] = np.nan
            return v

    with pytest.raises(NonFiniteError, match="target"):
        neg_elbo(m, NaNLogProb(D), 100, rng)


def test_non_finite_mixture_raises_naming_the_mixture():
    rng = np.random.default_rng(25)
    m = random_mixture("gaussian", rng, 2, 3)
    m.params["means"][1, 0] = np.nan
    with pytest.raises(NonFiniteError, match="mixture parameter 'means'"):
        neg_elbo_and_grad(m, BananaTarget(3), 4, rng)
    m = random_mixture("banana", rng, 2, 3)
    m.params["chol_raw"][0, 1, 1] = 800.0                 # exp overflows
    with pytest.raises(NonFiniteError, match="mixture"):
        neg_elbo_and_grad(m, BananaTarget(3), 4, rng)
