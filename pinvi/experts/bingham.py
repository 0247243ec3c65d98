"""Matrix Bingham–von Mises–Fisher expert on matrices, and the Gaussian-on-entries rotation target.

A matrix X (n × p, a rotation matrix when n = p = 3) is passed as the row-major flattening of its
entries: u = (X₁₁, X₁₂, X₁₃, X₂₁, …, X₃₃), i.e. u = X.ravel() and X = u.reshape(n, p).
"""

import numpy as np

from pinvi.errors import check_finite
from pinvi.experts.base import Expert, Param
from pinvi.experts.gaussian import Gaussian


class MatrixBinghamVonMisesFisher(Expert):
    """Matrix Bingham–von Mises–Fisher: log p(X) = tr(Cᵀ X + B Xᵀ A X), UNNORMALISED.

    Its normalising constant has no closed form (it needs a saddle-point approximation) and is left
    out: log_prob is the log-density up to an additive constant that depends on A, B, C.
    A: (n, n), B: (p, p), C: (n, p) (each per sample with a leading N); default zeros, shape (3, 3)
    unless `shape` or a given matrix says otherwise. U: (N, n·p), row-major flattening of X.

    Gradients: d/dX = C + A X B + Aᵀ X Bᵀ; d/dA = X Bᵀ Xᵀ; d/dB = Xᵀ Aᵀ X; d/dC = X.
    param_grad names: `A` (N, n, n), `B` (N, p, p), `C` (N, n, p).
    """

    A = Param()
    B = Param()
    C = Param()

    def __init__(self, A=None, B=None, C=None, shape=None):
        if shape is None:  # n from C or A, p from C or B; a missing side copies the other, else 3
            c = np.shape(C)[-2:] if C is not None and np.ndim(C) >= 2 else None
            n = c[0] if c else np.shape(A)[-1] if A is not None and np.ndim(A) else None
            p = c[1] if c else np.shape(B)[-1] if B is not None and np.ndim(B) else None
            shape = (n or p or 3, p or n or 3)
        if len(shape) != 2 or min(shape) < 1:
            raise ValueError(f"shape must be (n, p) with n, p ≥ 1, got {shape}")
        n, p = (int(s) for s in shape)
        super().__init__(n * p)
        self.shape = (n, p)
        self._declare("A", (n, n))
        self._declare("B", (p, p))
        self._declare("C", (n, p))
        self.set(
            A=np.zeros((n, n)) if A is None else A,
            B=np.zeros((p, p)) if B is None else B,
            C=np.zeros((n, p)) if C is None else C,
        )

    def _matrices(self, U):
        return self._rows(U).reshape(-1, *self.shape)

    def log_prob(self, U):
        X = self._matrices(U)
        A, B, C = self.A, self.B, self.C
        return np.sum(X * (C + A @ X @ B), axis=(1, 2))

    def log_prob_and_grad(self, U):
        X = self._matrices(U)
        A, B, C = self.A, self.B, self.C
        AXB = A @ X @ B
        value = np.sum(X * (C + AXB), axis=(1, 2))
        grad = C + AXB + np.swapaxes(A, -1, -2) @ X @ np.swapaxes(B, -1, -2)
        return value, grad.reshape(len(X), self.dim)

    def param_grad(self, U):
        X = self._matrices(U)
        Xt = np.swapaxes(X, -1, -2)
        return {
            "A": X @ np.swapaxes(self.B, -1, -2) @ Xt,
            "B": Xt @ np.swapaxes(self.A, -1, -2) @ X,
            "C": X.copy(),
        }


def rotation_gaussian(target, std):
    """The rotation target R_t with std σ as a Gaussian on the 9 entries (row-major, see module doc):

        log p(X) = −‖X − R_t‖²_F / (2σ²) − 4.5 log(2πσ²)
                 = (tr(R_tᵀ X) − 3) / σ² − 4.5 log(2πσ²)   for rotation matrices X,

    i.e. a matrix von Mises–Fisher (C = R_t/σ², A = B = 0) with a closed-form constant. target: (3, 3)
    or per sample (N, 3, 3), each a rotation matrix; returns `Gaussian(mean=target (9,) or (N, 9), std=σ)`
    (params `mean`, `std`; a new target is set with `g.mean = R.reshape(-1, 9)`).
    """
    R = check_finite("target", target)
    if R.shape[-2:] != (3, 3) or R.ndim not in (2, 3):
        raise ValueError(f"target must have shape (3, 3) or (N, 3, 3), got {R.shape}")
    err = np.max(np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)))
    if err > 1e-6 or np.any(np.linalg.det(R) < 0):
        raise ValueError(f"target must be a rotation matrix (orthonormal with det +1); |RᵀR − I| reaches {err:.3g}")
    return Gaussian(mean=R.reshape(R.shape[:-2] + (9,)), std=std)
