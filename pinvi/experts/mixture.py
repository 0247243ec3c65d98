"""Gaussian-mixture expert: several goals with their masses (learn-planar's goal expert).

    log p(u) = log Σ_j w_j N(u | m_j, s_j² I),   w on the simplex (w_j > 0, Σ_j w_j = 1)

A normalised density (unlike `BestOf`, the maximum of several experts). `std` is one width shared by the J
components (a scalar) or one per component (J,); `means` (J, d); `weights` (J,). Each may be given per sample
with a leading N.

Derivatives, with the responsibilities r_j = w_j N_j(u) / p(u):
    d log p/du    = Σ_j r_j (m_j − u)/s_j²
    d log p/dm_j  = r_j (u − m_j)/s_j²
    d log p/dw_j  = N_j(u)/p(u) = r_j / w_j        (the weights as free coordinates; on the simplex the
                                                    softmax logits a get r_j − w_j)
    d log p/ds_j  = r_j (‖u − m_j‖²/s_j³ − d/s_j)   (shared s: the sum over j)
"""

import numpy as np
from scipy.special import logsumexp

from pinvi.errors import check_finite
from pinvi.experts.base import LOG_2PI, Expert, Param, positive

__all__ = ["GaussianMixtureExpert"]


class GaussianMixtureExpert(Expert):
    """Σ_j w_j N(u | m_j, s_j² I) (see the module docstring). param_grad names: `means` (N, J, d), `weights`
    (N, J), `std` (N,) for a shared width or (N, J) for one per component."""

    means = Param()
    weights = Param()
    std = Param()

    def __init__(self, means, weights, std):
        m = check_finite("means", means)
        if m.ndim not in (2, 3) or m.shape[-1] == 0 or m.shape[-2] == 0:
            raise ValueError(f"means must have shape (J, d) or (N, J, d), got {m.shape}")
        J, d = m.shape[-2:]
        super().__init__(d)
        self.n_goals = int(J)
        s = check_finite("std", std)
        if s.ndim == 0:
            self._declare("std", ())
        elif s.shape[-1:] == (J,) and s.ndim in (1, 2):
            self._declare("std", (J,))
        else:
            raise ValueError(f"std must be a scalar (shared) or have shape ({J},) (one per component), got {s.shape}; "
                             "for a per-sample shared width build with a scalar and then assign the (N,) array")
        self._declare("means", (J, d))
        self._declare("weights", (J,))
        self.set(means=m, weights=weights, std=s)

    def _validate(self, name, a):
        if name == "std":
            return positive("std", a)
        if name == "weights":
            positive("weights", a)
            total = np.sum(a, axis=-1)
            if np.any(np.abs(total - 1.0) > 1e-9):
                raise ValueError(f"weights must sum to 1 (the simplex), got sums in [{np.min(total)}, {np.max(total)}]")
        return a

    def _std_jn(self):
        """s_j broadcast to (N or 1, J)."""
        s = self.std
        if self._shape["std"] == ():
            s = np.asarray(s)[..., None] if s.ndim == 1 else np.full((1, self.n_goals), float(s))
        return s if s.ndim == 2 else s[None, :]

    def _terms(self, U):
        """R = u − m_j (N, J, d), s (N|1, J), the weighted log-densities A (N, J) and log p (N,)."""
        U = self._rows(U)
        R = U[:, None, :] - self.means
        s = self._std_jn()
        w = self.weights
        logw = np.log(w if w.ndim == 2 else w[None, :])
        A = logw - 0.5 * np.sum(R**2, axis=2) / s**2 - self.dim * np.log(s) - 0.5 * self.dim * LOG_2PI
        return R, s, A, logsumexp(A, axis=1)

    def log_prob(self, U):
        return self._terms(U)[3]

    def log_prob_and_grad(self, U):
        R, s, A, lp = self._terms(U)
        resp = np.exp(A - lp[:, None])
        return lp, -np.einsum("nj,njd->nd", resp / s**2, R)

    def responsibilities(self, U):
        """r_j(u) = w_j N_j(u) / p(u): (N, J)."""
        _, _, A, lp = self._terms(U)
        return np.exp(A - lp[:, None])

    def param_grad(self, U):
        R, s, A, lp = self._terms(U)
        n = R.shape[0]
        resp = np.exp(A - lp[:, None])
        w = self.weights
        gs = resp * (np.sum(R**2, axis=2) / s**3 - self.dim / s)
        return {"means": resp[:, :, None] * R / s[:, :, None] ** 2,
                "weights": resp / (w if w.ndim == 2 else w[None, :]),
                "std": np.sum(gs, axis=1) if self._shape["std"] == () else np.broadcast_to(gs, (n, self.n_goals)).copy()}
