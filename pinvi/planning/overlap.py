"""Overlaps of mixture components, a_kl = ∫ q_k(x) q_l(x) dx (the paper's eq. overlap), in the log domain.

* Gaussian components: closed form, a_kl = N(μ_k | μ_l, Σ_k + Σ_l) (`pinvi.evaluation.metrics.log_gaussian_overlap`).
* Banana components: method="base" uses their base Gaussians N(μ_k, L_k L_kᵀ) (exact for κ = 0, an approximation
  that ignores the bend otherwise); method="mc" estimates a_kl = E_{x ~ q_k}[q_l(x)] by Monte Carlo with n draws per
  component (reparameterised, seeded), symmetrised as the mean of the two estimates (k → l and l → k).

Normalisation (a_kl has units of 1/volume; a threshold needs a unitless number): the cosine normalisation
    ã_kl = a_kl / √(a_kk a_ll) ∈ (0, 1],
the L² inner product of the two densities over their norms (1 for identical components; for Gaussians with a shared
covariance Σ it is exp(−¼ Δᵀ Σ⁻¹ Δ), the square of their Bhattacharyya coefficient). `normalised_log_overlaps`
returns log ã. The Bhattacharyya coefficient itself is available for Gaussian components (`bhattacharyya_matrix`,
pairwise `metrics.gaussian_bhattacharyya`).
"""

import numpy as np
from scipy.special import logsumexp

from pinvi.evaluation import metrics

__all__ = ["log_overlaps", "normalised_log_overlaps", "bhattacharyya_matrix", "METHODS"]

METHODS = ("auto", "closed", "base", "mc")


def _is_banana(model):
    return hasattr(model, "kappa")


def log_overlaps(model, method="auto", n=2000, seed=0):
    """log a_kl (K, K) of a fitted mixture's components (weights not included).

    method: "auto" (closed form for Gaussians, Monte Carlo for bananas), "closed" (Gaussians only), "base"
    (the base Gaussians: bananas without their bend), "mc" (Monte Carlo, n draws per component, `seed`).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    banana = _is_banana(model)
    if method == "auto":
        method = "mc" if banana else "closed"
    if method == "closed" and banana:
        raise ValueError("method='closed' is for Gaussian components; use 'base' or 'mc' for bananas")
    if method in ("closed", "base"):
        return metrics.log_gaussian_overlap(model.means, chols=model.chol)
    if not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n must be an integer ≥ 2, got {n!r}")
    K, D = model.n_components, model.dim
    eta = np.random.default_rng(seed).standard_normal((K, int(n), D))
    X = model.reparameterize(eta).reshape(K * int(n), D)              # n draws of each component
    L = model.component_log_prob(X).reshape(K, int(n), K)             # log q_l at draws of q_k
    est = logsumexp(L, axis=1) - np.log(n)                             # log E_{q_k}[q_l]: (K, K)
    return np.logaddexp(est, est.T) - np.log(2.0)


def normalised_log_overlaps(log_a):
    """log ã_kl = log a_kl − ½ (log a_kk + log a_ll) (≤ 0 up to Monte Carlo noise; 0 on the diagonal)."""
    log_a = np.asarray(log_a, float)
    if log_a.ndim != 2 or log_a.shape[0] != log_a.shape[1]:
        raise ValueError(f"log_a must be a square (K, K) array, got shape {log_a.shape}")
    d = np.diag(log_a)
    return log_a - 0.5 * (d[:, None] + d[None, :])


def bhattacharyya_matrix(model):
    """BC_kl of Gaussian components (K, K), pair by pair (`metrics.gaussian_bhattacharyya`; K² calls)."""
    if _is_banana(model):
        raise ValueError("the Bhattacharyya matrix is closed-form for Gaussian components only")
    C = model.covariances
    K = model.n_components
    out = np.eye(K)
    for k in range(K):
        for l in range(k + 1, K):
            out[k, l] = out[l, k] = metrics.gaussian_bhattacharyya(model.means[k], C[k], model.means[l], C[l])
    return out
