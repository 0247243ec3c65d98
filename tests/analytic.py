"""Analytic targets for the tests of the loop, the rules and the starts (value, gradient, counter, temperature)."""

import numpy as np


class GaussianTarget:
    """log N(x | m, C) with its gradient (normalised, so −ELBO → 0 at the optimum)."""

    exact_gradient = True

    def __init__(self, mean, cov):
        self.mean, self.P = np.asarray(mean, float), np.linalg.inv(cov)
        self.dim = len(mean)
        self.logdet = np.linalg.slogdet(cov)[1]
        self.temperature = 1.0
        self.evaluations = 0

    def log_prob_and_grad(self, X):
        self.evaluations += len(X)
        d = X - self.mean
        lp = -0.5 * np.einsum("ni,ij,nj->n", d, self.P, d) - 0.5 * self.logdet - 0.5 * self.dim * np.log(2 * np.pi)
        return lp / self.temperature, -(d @ self.P) / self.temperature

    def log_prob(self, X):
        return self.log_prob_and_grad(X)[0]


class MixtureTarget:
    """log p̃ = log Σ_j w_j N(x | m_j, s_j² I) + c, with evaluation counter and temperature."""

    exact_gradient = True

    def __init__(self, means, stds, weights, const=0.0):
        self.m = np.asarray(means, float)
        self.s = np.asarray(stds, float)
        self.w = np.asarray(weights, float)
        self.c = const
        self.dim = self.m.shape[1]
        self.evaluations = 0
        self.temperature = 1.0

    def terms(self, X):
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
        return self.terms(X)[0] / self.temperature

    def log_prob_and_grad(self, X):
        X = np.atleast_2d(X)
        self.evaluations += len(X)
        v, g = self.terms(X)
        return v / self.temperature, g / self.temperature


def two_modes():
    """0.3 N((−2, 0), 0.2² I) + 0.7 N((2, 1), 0.2² I) in 2-D, normalised."""
    return MixtureTarget([[-2.0, 0.0], [2.0, 1.0]], [0.2, 0.2], [0.3, 0.7])


def two_bumps():
    """0.3 N((3, 0), 0.3² I) + 0.7 N((−3, 1), 0.5² I), log Z = 2."""
    return MixtureTarget([[3.0, 0.0], [-3.0, 1.0]], [0.3, 0.5], [0.3, 0.7], const=2.0)
