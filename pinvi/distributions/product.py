"""Products of Gaussian mixtures in closed form: the intersection of two objective sets without optimisation.

For two Gaussians, N(x | μ_a, Σ_a) · N(x | μ_b, Σ_b) = z_ab N(x | μ, Σ) with the overlap integral
z_ab = ∫ N(x | μ_a, Σ_a) N(x | μ_b, Σ_b) dx = N(μ_b | μ_a, Σ_a + Σ_b) and

    K = Σ_a S⁻¹,  S = Σ_a + Σ_b,   μ = μ_a + K (μ_b − μ_a),   Σ = (I − K) Σ_a (I − K)ᵀ + K Σ_b Kᵀ

(the Kalman / information form; the Joseph form of Σ keeps it symmetric positive definite however narrow Σ_b is).
For mixtures q_A = Σ_a π_a N_a and q_B = Σ_b ρ_b N_b, q_A q_B / ∫ q_A q_B is the mixture of the K_A K_B products
with weights π_a ρ_b z_ab / Σ π ρ z (Gales & Airey 2006), pruned here to its heaviest components (the dropped mass
is reported, the kept weights renormalised).

More generally `observe` is the product of a mixture with a linear-Gaussian factor N(y | H x + h, R) of x (H may be
per component, e.g. an objective linearised at each component's mean): S = H Σ Hᵀ + R, K = Σ Hᵀ S⁻¹, z = N(y |
H μ + h, S). A mixture on a subset I of the coordinates (a joint-space preference) is the case H = the selection of
I (`product(qa, qb, dims=I)`).

Every result is a `GaussianMixture` (full covariances), so it samples, evaluates, saves and seeds like any other.
All quantities are computed through Cholesky factors and triangular solves; weights in log space (log-sum-exp).
"""

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from ..errors import check_finite
from ..linalg import tri_inv
from .gaussian import GaussianMixture

LOG_2PI = float(np.log(2.0 * np.pi))

__all__ = ["ProductInfo", "gaussian_product", "observe", "product", "prune", "innovation_factor", "log_evidence",
           "kalman_update"]


@dataclass
class ProductInfo:
    """How a product came out: log_normaliser = log ∫ q_A q_B (or log ∫ q(x) N(y | Hx + h, R) dx; a lower bound
    of it for a product fitted variationally), the number of candidate components (K_A K_B), the number kept, the
    normalised mass of the dropped ones, and the target evaluations spent (0 in closed form)."""

    log_normaliser: float
    candidates: int
    kept: int
    mass_dropped: float
    evaluations: int = 0


def _chol(S, what):
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise ValueError(f"{what} is not positive definite") from None


def innovation_factor(Sigma, H, R):
    """The Cholesky factor C of S = H Σ Hᵀ + R and Σ Hᵀ, per row: Sigma (P, D, D), H (P, m, D), R (P, m, m)."""
    SHt = Sigma @ np.swapaxes(H, 1, 2)                                  # (P, D, m)
    S = H @ SHt + R
    return _chol(0.5 * (S + np.swapaxes(S, 1, 2)), "H Σ Hᵀ + R"), SHt


def log_evidence(C, e):
    """log N(e | 0, C Cᵀ) for innovations e (..., P, m) and lower-triangular factors C (P, m, m): (..., P)."""
    w = np.einsum("pab,...pb->...pa", tri_inv(C, "H Σ Hᵀ + R"), e)     # C⁻¹ e
    m = e.shape[-1]
    logdet = 2.0 * np.sum(np.log(np.diagonal(C, axis1=1, axis2=2)), axis=1)
    return -0.5 * (np.sum(w * w, axis=-1) + logdet + m * LOG_2PI)


def kalman_update(Sigma, H, R, C, SHt):
    """The gain K = Σ Hᵀ S⁻¹ (P, D, m) and the Joseph-form covariance (I − K H) Σ (I − K H)ᵀ + K R Kᵀ (P, D, D) of
    the product with N(y | H x + h, R); the mean is then μ + K (y − H μ − h)."""
    Kt = np.linalg.solve(np.swapaxes(C, 1, 2), np.linalg.solve(C, np.swapaxes(SHt, 1, 2)))   # S⁻¹ H Σ (P, m, D)
    K = np.swapaxes(Kt, 1, 2)
    A = np.eye(Sigma.shape[-1]) - K @ H
    cov = A @ Sigma @ np.swapaxes(A, 1, 2) + K @ R @ Kt
    return K, 0.5 * (cov + np.swapaxes(cov, 1, 2))


def _overlap(mu, Sigma, H, h, y, R):
    """Per row: the factor C of S, the innovation e = y − H μ − h, log z = log N(e | 0, S), and Σ Hᵀ."""
    C, SHt = innovation_factor(Sigma, H, R)
    e = y - np.einsum("pmd,pd->pm", H, mu) - h
    return C, e, log_evidence(C, e), SHt


def _posterior(mu, Sigma, H, R, C, e, SHt):
    K, cov = kalman_update(Sigma, H, R, C, SHt)
    return mu + np.einsum("pdm,pm->pd", K, e), cov


def gaussian_product(mean_a, cov_a, mean_b, cov_b):
    """N(x | μ_a, Σ_a) N(x | μ_b, Σ_b) = exp(log_z) N(x | μ, Σ): returns (log_z, μ, Σ) for one pair (D,), (D, D)."""
    mean_a, mean_b = check_finite("mean_a", mean_a).reshape(-1), check_finite("mean_b", mean_b).reshape(-1)
    D = mean_a.size
    cov_a, cov_b = check_finite("cov_a", cov_a), check_finite("cov_b", cov_b)
    if mean_b.size != D or cov_a.shape != (D, D) or cov_b.shape != (D, D):
        raise ValueError(f"need means (D,) and covariances (D, D) of the same D; got {mean_a.shape}, {cov_a.shape}, "
                         f"{mean_b.shape}, {cov_b.shape}")
    H = np.eye(D)[None]
    C, e, log_z, SHt = _overlap(mean_a[None], cov_a[None], H, np.zeros((1, D)), mean_b[None], cov_b[None])
    mean, cov = _posterior(mean_a[None], cov_a[None], H, cov_b[None], C, e, SHt)
    return float(log_z[0]), mean[0], cov[0]


def prune(log_weights, max_components=None, mass=None):
    """Indices of the heaviest components (by weight, descending) to keep and the normalised mass dropped:
    at most max_components of them, and only as many as needed to cover `mass` (a fraction in (0, 1]) if given."""
    lw = np.asarray(log_weights, float)
    lw = lw - logsumexp(lw)
    order = np.argsort(-lw, kind="stable")
    keep = len(lw) if max_components is None else int(max_components)
    if keep < 1:
        raise ValueError(f"max_components must be at least 1, got {max_components}")
    if mass is not None:
        if not 0 < mass <= 1:
            raise ValueError(f"mass must be in (0, 1], got {mass}")
        cum = np.cumsum(np.exp(lw[order]))
        keep = min(keep, int(np.searchsorted(cum, mass * (1 - 1e-12))) + 1)
    idx = order[:keep]
    idx = idx[np.isfinite(lw[idx])]
    if idx.size == 0:
        raise ValueError("every component of the product has zero weight (the two mixtures do not overlap)")
    dropped = float(max(0.0, 1.0 - np.exp(logsumexp(lw[idx]))))
    return idx, dropped


def _mixture_arrays(q, name):
    if not isinstance(q, GaussianMixture):
        raise ValueError(f"{name} must be a GaussianMixture (a product of Gaussian components), got "
                         f"{type(q).__name__}")
    return q.log_weights, q.means, q.covariances


def observe(q, H, y, R, offset=None, max_components=None, mass=None, return_info=False):
    """The mixture ∝ q(x) N(y | H x + offset, R): its components are q's, each updated in closed form and
    reweighted by its evidence N(y | H μ_k + offset, H Σ_k Hᵀ + R) (see the module docstring).

    q: a `GaussianMixture` (K components, D dimensions); H: (m, D) or per component (K, m, D); y: (m,);
    R: (m, m) or (K, m, m), positive definite; offset: (m,) or (K, m) (default 0). max_components / mass: the
    pruning (`prune`). Returns the `GaussianMixture` (and a `ProductInfo` with return_info=True).
    """
    lw, mu, Sigma = _mixture_arrays(q, "q")
    K, D = mu.shape
    y = check_finite("y", y).reshape(-1)
    m = y.size
    H = check_finite("H", H)
    H = np.broadcast_to(H, (K, m, D)) if H.shape == (m, D) else H
    if H.shape != (K, m, D):
        raise ValueError(f"H must have shape ({m}, {D}) or ({K}, {m}, {D}), got {H.shape}")
    R = check_finite("R", R)
    R = np.broadcast_to(R, (K, m, m)) if R.shape == (m, m) else R
    if R.shape != (K, m, m):
        raise ValueError(f"R must have shape ({m}, {m}) or ({K}, {m}, {m}), got {R.shape}")
    h = np.zeros((K, m)) if offset is None else np.broadcast_to(check_finite("offset", offset), (K, m))
    C, e, log_z, SHt = _overlap(mu, Sigma, H, h, np.broadcast_to(y, (K, m)), R)
    lwp = lw + log_z
    idx, dropped = prune(lwp, max_components, mass)
    mean, cov = _posterior(mu[idx], Sigma[idx], H[idx], R[idx], C[idx], e[idx], SHt[idx])
    out = GaussianMixture.from_covariances(mean, cov, logits=lwp[idx] - logsumexp(lwp[idx]),
                                           metadata=dict(q.metadata))
    info = ProductInfo(float(logsumexp(lwp)), K, len(idx), dropped)
    return (out, info) if return_info else out


def product(qa, qb, max_components=None, mass=None, dims=None, chunk=None, return_info=False):
    """q_A q_B / ∫ q_A q_B for Gaussian mixtures, in closed form: the K_A K_B pairwise products weighted by
    π_a ρ_b z_ab, pruned to the heaviest (`prune`: at most max_components, covering `mass`).

    qa: a `GaussianMixture` on R^D; qb: a `GaussianMixture` on R^D, or on the coordinates `dims` (a list of d
    indices) of R^D when given (a preference on some coordinates only, e.g. some joints). chunk: components of
    q_A processed at once (memory). Returns the `GaussianMixture` (K ≤ max_components) (and a `ProductInfo`).
    """
    lwa, mua, Sa = _mixture_arrays(qa, "qa")
    lwb, mub, Sb = _mixture_arrays(qb, "qb")
    Ka, D = mua.shape
    Kb, d = mub.shape
    if dims is None:
        if d != D:
            raise ValueError(f"qa and qb must have the same dimension (or give dims), got {D} and {d}")
        sel = np.arange(D)
    else:
        sel = np.asarray(dims, int).reshape(-1)
        if sel.size != d or len(set(sel.tolist())) != d or sel.min() < 0 or sel.max() >= D:
            raise ValueError(f"dims must be {d} distinct indices in [0, {D}) (qb's dimension), got {list(sel)}")
    H = np.eye(D)[sel]
    step = max(1, int(chunk) if chunk else max(1, 2 ** 21 // max(1, Kb * D * D)))
    log_z = np.empty((Ka, Kb))
    for a0 in range(0, Ka, step):
        a = np.arange(a0, min(Ka, a0 + step))
        ia, ib = np.repeat(a, Kb), np.tile(np.arange(Kb), a.size)
        P = ia.size
        log_z[a] = _overlap(mua[ia], Sa[ia], np.broadcast_to(H, (P, d, D)), np.zeros((P, d)), mub[ib],
                            Sb[ib])[2].reshape(a.size, Kb)
    lw = (lwa[:, None] + lwb[None, :] + log_z).reshape(-1)
    idx, dropped = prune(lw, max_components, mass)
    ia, ib = idx // Kb, idx % Kb
    P = idx.size
    Hp = np.broadcast_to(H, (P, d, D))
    C, e, _, SHt = _overlap(mua[ia], Sa[ia], Hp, np.zeros((P, d)), mub[ib], Sb[ib])
    mean, cov = _posterior(mua[ia], Sa[ia], Hp, Sb[ib], C, e, SHt)
    out = GaussianMixture.from_covariances(mean, cov, logits=lw[idx] - logsumexp(lw[idx]),
                                           metadata=dict(qa.metadata))
    info = ProductInfo(float(logsumexp(lw)), Ka * Kb, P, dropped)
    return (out, info) if return_info else out
