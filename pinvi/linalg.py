"""Batched linear algebra on lower-triangular factors (K, d, d), shared by the mixtures, the starts and the
update rules: triangular solves instead of general inverses, Cholesky factors with positive diagonals, and the
raw (log-diagonal) parameterisation of a factor.

NumPy has no batched triangular solve and SciPy's batched `solve_triangular` loops over the batch in Python
(0.1 s for 1024 factors of size 10, against 1 ms here): `tri_inv` and `solve_lower` substitute row by row,
vectorised over the batch (d steps).
"""

import numpy as np

from pinvi.errors import NonFiniteError

__all__ = ["tri_inv", "solve_lower", "solve_upper_t", "chol_raw_from", "chol_from_raw", "chol_raw_grad",
           "covariance_factor_of_precision", "cholesky"]


def solve_lower(L, B):
    """X with L X = B by forward substitution, batched: L (K, d, d) lower-triangular with a non-zero diagonal,
    B (K, d, m). Returns (K, d, m)."""
    L = np.asarray(L, dtype=float)
    B = np.asarray(B, dtype=float)
    d = L.shape[-1]
    X = np.empty(np.broadcast_shapes(L.shape[:-2], B.shape[:-2]) + B.shape[-2:])
    diag = np.diagonal(L, axis1=-2, axis2=-1)
    for i in range(d):
        r = B[..., i, :] - (np.einsum("...j,...jm->...m", L[..., i, :i], X[..., :i, :]) if i else 0.0)
        X[..., i, :] = r / diag[..., i:i + 1]
    return X


def solve_upper_t(L, B):
    """X with Lᵀ X = B by back substitution, batched (L lower-triangular (K, d, d), B (K, d, m))."""
    L = np.asarray(L, dtype=float)
    B = np.asarray(B, dtype=float)
    d = L.shape[-1]
    X = np.empty(np.broadcast_shapes(L.shape[:-2], B.shape[:-2]) + B.shape[-2:])
    diag = np.diagonal(L, axis1=-2, axis2=-1)
    for i in range(d - 1, -1, -1):
        r = B[..., i, :] - (np.einsum("...j,...jm->...m", L[..., i + 1:, i], X[..., i + 1:, :]) if i < d - 1
                             else 0.0)
        X[..., i, :] = r / diag[..., i:i + 1]
    return X


def tri_inv(L, what="chol"):
    """L⁻¹ (lower-triangular) of lower-triangular factors L (K, d, d) by forward substitution. A factor whose
    inverse overflows (numerically singular) raises NonFiniteError naming `what`[k]."""
    L = np.asarray(L, dtype=float)
    K, d = L.shape[0], L.shape[-1]
    X = np.zeros_like(L)
    diag = np.diagonal(L, axis1=1, axis2=2)
    with np.errstate(all="ignore"):
        for i in range(d):
            r = -np.einsum("kj,kjm->km", L[:, i, :i], X[:, :i, :i + 1]) if i else np.zeros((K, 1))
            r[:, i] += 1.0
            X[:, i, :i + 1] = r / diag[:, i:i + 1]
    bad = ~np.all(np.isfinite(X), axis=(1, 2))
    if np.any(bad):
        k = int(np.argmax(bad))
        raise NonFiniteError(f"the factor {what}[{k}] is numerically singular (its inverse overflows)")
    return X


def cholesky(S, what="covariance"):
    """Lower Cholesky factors (K, d, d) of symmetric positive-definite S (symmetrised first); a matrix that is
    not positive definite raises numpy.linalg.LinAlgError naming `what`."""
    S = np.asarray(S, dtype=float)
    try:
        return np.linalg.cholesky(0.5 * (S + np.swapaxes(S, -1, -2)))
    except np.linalg.LinAlgError:
        raise np.linalg.LinAlgError(f"a {what} matrix is not positive definite") from None


def covariance_factor_of_precision(P, scale=1.0):
    """The lower Cholesky factor L of Σ = scale · P⁻¹ for precisions P (K, d, d), without forming P⁻¹ by a
    general inverse: C = chol(P), Σ = scale · C⁻ᵀ C⁻¹, L = chol(Σ)."""
    C = cholesky(P, "precision")
    Ci = tri_inv(C, "precision factor")
    return cholesky(scale * (np.swapaxes(Ci, 1, 2) @ Ci))


def chol_raw_from(L, name="chol"):
    """The raw form (strict lower triangle as is, log diagonal on the diagonal) of lower-triangular factors with a
    positive diagonal (K, d, d), after checking them; ValueError naming `name` otherwise."""
    L = np.asarray(L, dtype=float)
    if L.ndim != 3 or L.shape[1] != L.shape[2]:
        raise ValueError(f"{name} must have shape (K, d, d), got {L.shape}")
    if not np.all(np.isfinite(L)):
        raise ValueError(f"{name} has non-finite entries")
    d = L.shape[-1]
    iu = np.triu_indices(d, 1)
    if np.any(L[:, iu[0], iu[1]] != 0.0):
        raise ValueError(f"{name} must be lower-triangular; its upper triangle is not 0")
    diag = np.diagonal(L, axis1=1, axis2=2)
    if np.any(diag <= 0):
        k, i = np.argwhere(diag <= 0)[0]
        raise ValueError(f"{name}[{k}] has a non-positive diagonal entry {name}[{k}, {i}, {i}] = {diag[k, i]}: "
                         "a Cholesky factor needs a positive diagonal")
    raw = np.tril(L, -1).copy()
    raw[:, np.arange(d), np.arange(d)] = np.log(diag)
    return raw


def chol_from_raw(raw):
    """Lower-triangular factors with the positive diagonal exp(diag raw) from their raw form (K, d, d)."""
    d = raw.shape[-1]
    L = np.tril(raw, -1)
    with np.errstate(over="ignore"):
        L[:, np.arange(d), np.arange(d)] = np.exp(np.diagonal(raw, axis1=1, axis2=2))
    return L


def chol_raw_grad(gL, L):
    """Chain a gradient with respect to the lower triangle of L (K, d, d) to its raw form (log diagonal)."""
    d = L.shape[-1]
    g = np.tril(gL, -1)
    g[:, np.arange(d), np.arange(d)] = np.diagonal(gL, axis1=1, axis2=2) * np.diagonal(L, axis1=1, axis2=2)
    return g
