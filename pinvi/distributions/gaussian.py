"""Gaussian mixture q(x) = Σ_k π_k N(x | μ_k, L_k L_kᵀ); component k's reparameterised map x = μ_k + L_k η."""

import numpy as np

from .base import Mixture


class GaussianMixture(Mixture):
    """K Gaussian components in D dimensions.

    GaussianMixture(means (K, D), chol=None (K, D, D) lower-triangular with positive diagonal, default I;
                    weights=None (K,) positive summing to 1, or logits=None (K,), default uniform;
                    covariance_type="full" | "diag", metadata=None)

    params: logits (K,), means (K, D), chol_raw (K, D, D) ["full"] or log_std (K, D) ["diag"];
    see `pinvi.distributions.base` for their meaning and how to update them.
    """

    family = "gaussian"
    file_fields = ()

    @classmethod
    def from_covariances(cls, means, covariances, **kwargs):
        """Build from covariance matrices (K, D, D) instead of Cholesky factors."""
        cov = np.asarray(covariances, dtype=float)
        try:
            chol = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError as e:
            raise ValueError(f"covariances must be symmetric positive definite ({e})") from None
        return cls(means, chol=chol, **kwargs)

    def warp(self, Y, P):
        return P["means"] + Y, None

    def warp_vjp(self, G, cache, P):
        return G, {}

    def unwarp(self, XT, P, Linv):
        Z = Linv @ XT
        Z -= Linv @ P["means"]
        return Z, None

    def unwarp_vjp(self, Gy, cache, P, wn=None):
        gx = Gy.sum(0)
        if wn is None:
            return gx, None
        return gx, {"means": -(Gy @ wn)}
