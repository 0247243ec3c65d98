"""Multivariate normal expert N(u | m, Σ), with its normalising constant.

    log p(u) = −½ (u − m)ᵀ Σ⁻¹ (u − m) − ½ log det Σ − (d/2) log 2π

Three kinds, fixed at construction:
- isotropic: Σ = σ² I, `std` a scalar (per sample: (N,));
- diagonal:  Σ = diag(σ²), `std` of shape (d,) (per sample: (N, d));
- full:      Σ = L Lᵀ, `chol` L lower triangular (d, d) (per sample: (N, d, d)); built from `cov` by
  Cholesky, or from `chol` directly.
The isotropic and diagonal kinds use no matrix solve.
"""

import numpy as np
from scipy.linalg import solve_triangular

from pinvi.errors import check_finite
from pinvi.experts.base import LOG_2PI, Expert, Param, per_sample_shape, positive


def cholesky(cov, name="cov"):
    """Lower Cholesky factor of a symmetric positive definite (d, d) or (N, d, d) matrix."""
    c = check_finite(name, cov)
    if c.ndim not in (2, 3) or c.shape[-1] != c.shape[-2]:
        raise ValueError(f"{name} must have shape (d, d) or (N, d, d), got {c.shape}")
    scale = max(1.0, float(np.max(np.abs(c)))) if c.size else 1.0
    if not np.allclose(c, np.swapaxes(c, -1, -2), rtol=0.0, atol=1e-10 * scale):
        raise ValueError(f"{name} must be symmetric")
    try:
        return np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        raise ValueError(f"{name} is not positive definite (its Cholesky factorisation failed)") from None


class Gaussian(Expert):
    """N(u | mean, Σ) with Σ from exactly one of `cov` (full), `std` (scalar: isotropic; (d,) or
    (N, d): diagonal) or `chol` (full, Σ = chol cholᵀ).

    Params (param_grad names): `mean` and `std` (isotropic, diagonal) or `mean` and `chol` (full; the
    gradient is with respect to the lower triangle, its strict upper triangle is zero).
    Set per-sample parameters by assignment: `g.mean = Y` with Y (N, d); `g.std = s` with s (N,)
    (isotropic) or (N, d) (diagonal); `g.chol = L` or `g.cov = S` (full). For a per-sample isotropic
    std, build with a scalar std and then assign the (N,) array.
    """

    mean = Param()
    std = Param()
    chol = Param()

    def __init__(self, mean, cov=None, std=None, chol=None):
        m = check_finite("mean", mean)
        if m.ndim not in (1, 2) or m.shape[-1] == 0:
            raise ValueError(f"mean must have shape (d,) or (N, d), got {m.shape}")
        d = m.shape[-1]
        given = [k for k, v in (("cov", cov), ("std", std), ("chol", chol)) if v is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of cov, std or chol, got {given or 'none'}")
        super().__init__(d)
        self._declare("mean", (d,))
        if std is not None:
            s = check_finite("std", std)
            if s.ndim == 0:
                self.kind = "isotropic"
                self._declare("std", ())
            elif s.shape[-1:] == (d,) and s.ndim in (1, 2):
                self.kind = "diagonal"
                self._declare("std", (d,))
            else:
                raise ValueError(
                    f"std must be a scalar (isotropic), shape ({d},) or (N, {d}) (diagonal), got {s.shape}; "
                    "for a per-sample isotropic std build with a scalar std and then assign the (N,) array"
                )
            self.set(mean=m, std=s)
        else:
            self.kind = "full"
            self._declare("chol", (d, d))
            self.set(mean=m, chol=cholesky(cov) if cov is not None else chol)

    def _validate(self, name, a):
        if name == "std":
            return positive("std", a)
        if name == "chol":
            if np.any(np.triu(a, 1) != 0):
                raise ValueError("chol must be lower triangular (its strict upper triangle is not zero)")
            if np.any(np.diagonal(a, axis1=-2, axis2=-1) == 0):
                raise ValueError("chol has a zero on its diagonal: the covariance chol cholᵀ is singular")
        return a

    @property
    def cov(self):
        """Σ: (d, d), or (N, d, d) if a per-sample std or chol is set. Assignable for the full kind."""
        if self.kind == "full":
            L = self.chol
            return L @ np.swapaxes(L, -1, -2)
        var = self.std**2
        if self.kind == "isotropic":
            return np.multiply.outer(var, np.eye(self.dim))
        return var[..., :, None] * np.eye(self.dim)

    @cov.setter
    def cov(self, value):
        if self.kind != "full":
            raise ValueError(f"cov can be assigned only on a full-covariance Gaussian; this one is {self.kind}: assign std")
        self.set(chol=cholesky(value))

    # -- evaluation ---------------------------------------------------------------------------------
    def _log_norm(self):
        """−½ log det Σ − (d/2) log 2π: scalar or (N,)."""
        if self.kind == "isotropic":
            logdet_half = self.dim * np.log(self.std)
        elif self.kind == "diagonal":
            logdet_half = np.sum(np.log(self.std), axis=-1)
        else:
            logdet_half = np.sum(np.log(np.abs(np.diagonal(self.chol, axis1=-2, axis2=-1))), axis=-1)
        return -logdet_half - 0.5 * self.dim * LOG_2PI

    def _std_rows(self):
        """std broadcastable against (N, d) residuals (isotropic and diagonal kinds)."""
        return self._col("std") if self.kind == "isotropic" else self.std

    def _whiten(self, R):
        """z = L⁻¹ r (full kind)."""
        L = self.chol
        if L.ndim == 2:
            return solve_triangular(L, R.T, lower=True).T
        return np.linalg.solve(L, R[..., None])[..., 0]

    def _precision_times(self, R):
        """(Σ⁻¹ r, z = L⁻¹ r) for each row of R; z is None for the isotropic and diagonal kinds."""
        if self.kind != "full":
            return R / self._std_rows() ** 2, None
        Z = self._whiten(R)
        L = self.chol
        if L.ndim == 2:
            return solve_triangular(L, Z.T, lower=True, trans="T").T, Z
        return np.linalg.solve(np.swapaxes(L, -1, -2), Z[..., None])[..., 0], Z

    def log_prob(self, U):
        R = self._rows(U) - self.mean
        if self.kind == "full":
            maha = np.sum(self._whiten(R) ** 2, axis=1)
        else:
            maha = np.sum((R / self._std_rows()) ** 2, axis=1)
        return -0.5 * maha + self._log_norm()

    def log_prob_and_grad(self, U):
        R = self._rows(U) - self.mean
        A, Z = self._precision_times(R)
        maha = np.sum(R * A, axis=1) if Z is None else np.sum(Z**2, axis=1)
        return -0.5 * maha + self._log_norm(), -A

    def param_grad(self, U):
        R = self._rows(U) - self.mean
        n, d = R.shape
        A, Z = self._precision_times(R)
        out = {"mean": A}
        if self.kind == "isotropic":
            s = self.std
            out["std"] = per_sample_shape(np.sum(R**2, axis=1) / s**3 - d / s, n, ())
        elif self.kind == "diagonal":
            s = self.std
            out["std"] = per_sample_shape(R**2 / s**3 - 1.0 / s, n, (d,))
        else:
            # d/dL [−½ rᵀ (L Lᵀ)⁻¹ r] = (Σ⁻¹ r)(L⁻¹ r)ᵀ ; d/dL [−Σ log|L_ii|] = −diag(1/L_ii)
            G = A[:, :, None] * Z[:, None, :]
            G -= per_sample_shape(np.eye(d) / np.diagonal(self.chol, axis1=-2, axis2=-1)[..., None, :], n, (d, d))
            out["chol"] = np.tril(G)
        return out
