"""Errors raised by pinvi and the checks that raise them."""

import numpy as np


class NonFiniteError(ValueError):
    """A NaN or an infinity where a finite number is required."""


def check_finite(name, array):
    """Raise NonFiniteError naming `name` if `array` holds a NaN or an infinity; return it as an ndarray."""
    a = np.asarray(array, dtype=float)
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))
        raise NonFiniteError(f"{name} has {len(bad)} non-finite entries (first at index {tuple(bad[0])})")
    return a


def check_batch(name, X, dim):
    """Return X as a finite float array of shape (N, dim); a single vector (dim,) becomes (1, dim)."""
    X = np.asarray(X, dtype=float)
    if X.ndim == 1:
        X = X[None, :]
    if X.ndim != 2 or X.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}), got {np.shape(X)}")
    return check_finite(name, X)
