"""Banana-shaped mixture: component k maps η ~ N(0, I) to

    x = μ_k + U_k f_{κ_k}(U_k L_k η),     f_κ(z) = (z₀ + Σ_{i≥1} κ_i z_i², z₁, …, z_{D−1}),

with U_k = I − 2 u_k u_kᵀ / ‖u_k‖² the Householder reflection of the bend axis u_k (U = Uᵀ = U⁻¹).
f is triangular with a unit diagonal (det 1), so with y = L_k η,

    log q_k(x) = log N(U_k f⁻¹(U_k (x − μ_k)) | 0, L_k L_kᵀ),   f⁻¹(w) = (w₀ − Σ κ_i w_i², w₁, …).

The curvature displaces points along the x-space direction d_k = U_k e₀ (`bend_direction`); the
parameter u_k is the Householder vector (u = e₀ − d bends along the unit vector d; see
`axis_for_direction`). u_k is unconstrained and normalised inside; a bend axis of norm below 1e-12
(a degenerate reflection) is replaced by e₀ and gets a zero gradient. The gradient wrt u_k is
orthogonal to u_k (q is invariant to its scale) and of size ~1/‖u_k‖.

With κ = 0 a component is exactly the Gaussian N(μ_k, L_k L_kᵀ), whatever the bend axis.
"""

import numpy as np

from ..errors import check_finite
from .base import Mixture

_MIN_AXIS_NORM = 1e-12


def _dot(u, A):
    """Column-wise dot products u·a over axis 1 of A (B, D, M): (B, 1, M). u is (B, D, 1) (one vector
    per slab: a batched matmul) or broadcasts against A (one vector per sample)."""
    if u.shape[-1] == 1 and A.ndim == 3:
        return u.transpose(0, 2, 1) @ A
    return np.sum(u * A, axis=1, keepdims=True)


def _sum_cols(B, a):
    """Σ_n a_n B_n for B (K, D, N) and a (K, 1, N): (K, D)."""
    return (B @ a.transpose(0, 2, 1))[:, :, 0]


class BananaMixture(Mixture):
    """K banana-shaped components in D dimensions.

    BananaMixture(means (K, D), chol=None (K, D, D), weights=None (K,) | logits=None (K,),
                  kappa=None (K, D−1) default 0, bend_axis=None (K, D) default e₀,
                  covariance_type="full" | "diag", metadata=None)

    params: logits (K,), means (K, D), chol_raw (K, D, D) or log_std (K, D), kappa (K, D−1),
    bend_axis (K, D). `means` and `chol` are the μ and L of the formula above.
    """

    family = "banana"
    file_fields = ("kappa", "bend_axis")

    def __init__(self, means, chol=None, weights=None, logits=None, kappa=None, bend_axis=None,
                 covariance_type="full", metadata=None):
        super().__init__(means, chol=chol, weights=weights, logits=logits,
                         covariance_type=covariance_type, metadata=metadata)
        K, D = self.n_components, self.dim
        if kappa is None:
            kappa = np.zeros((K, D - 1))
        kappa = check_finite("kappa", kappa).copy()
        if kappa.shape != (K, D - 1):
            raise ValueError(f"kappa must have shape ({K}, {D - 1}) to match means, got {kappa.shape}")
        if bend_axis is None:
            bend_axis = np.zeros((K, D))
            bend_axis[:, 0] = 1.0
        bend_axis = check_finite("bend_axis", bend_axis).copy()
        if bend_axis.shape != (K, D):
            raise ValueError(f"bend_axis must have shape ({K}, {D}) to match means, got {bend_axis.shape}")
        norms = np.linalg.norm(bend_axis, axis=1)
        if np.any(norms < _MIN_AXIS_NORM):
            k = int(np.argmin(norms))
            raise ValueError(f"bend_axis[{k}] has norm {norms[k]:.3g}: a bend axis must be a non-zero vector")
        self._params["kappa"] = kappa
        self._params["bend_axis"] = bend_axis

    @staticmethod
    def axis_for_direction(direction):
        """Bend axes u (…, D) whose reflection maps e₀ to the unit vector(s) `direction` (…, D)."""
        d = np.array(direction, dtype=float)
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        u = -d
        u[..., 0] += 1.0
        small = np.linalg.norm(u, axis=-1) < 1e-8
        if np.any(small):
            if d.shape[-1] < 2:
                raise ValueError("in one dimension every reflection maps e₀ to −e₀")
            u[small] = 0.0
            u[small, 1] = 1.0
        return u

    @property
    def kappa(self):
        return self._params["kappa"]

    @property
    def bend_axis(self):
        """The raw (unnormalised) bend axes u_k, (K, D)."""
        return self._params["bend_axis"]

    def _unit_axes(self):
        u = self._params["bend_axis"]
        scale = np.max(np.abs(u), axis=1, keepdims=True)
        ok = scale[:, 0] > 0
        s = np.where(scale > 0, scale, 1.0)
        v = u / s
        nv = np.linalg.norm(v, axis=1, keepdims=True)
        norm = (nv * s)[:, 0]
        ok &= norm >= _MIN_AXIS_NORM
        uhat = np.where(ok[:, None], v / np.where(nv > 0, nv, 1.0), 0.0)
        uhat[~ok, 0] = 1.0
        inv_norm = np.where(ok, 1.0 / np.where(ok, norm, 1.0), 0.0)
        return uhat, inv_norm

    @property
    def reflections(self):
        """U_k (K, D, D)."""
        uhat, _ = self._unit_axes()
        return np.eye(self.dim) - 2.0 * uhat[:, :, None] * uhat[:, None, :]

    @property
    def bend_direction(self):
        """d_k = U_k e₀ (K, D): the direction along which κ displaces points."""
        uhat, _ = self._unit_axes()
        return np.eye(self.dim)[0] - 2.0 * uhat[:, :1] * uhat

    def family_fields(self):
        return {"kappa": self.kappa.copy(), "bend_axis": self.bend_axis.copy()}

    def family_shapes(self, K, D):
        return {"kappa": (K, D - 1), "bend_axis": (K, D)}

    # --- maps and their vector-Jacobian products -------------------------------------------
    # With d = U e₀ and U U = I, the forward map is x = μ + y + δ(w) d with w = U y, δ(w) = Σ κ_i w_i²,
    # and its inverse is y = a − δ(v) d with a = x − μ, v = U a (f⁻¹ and f share w_i = v_i for i ≥ 1).
    # Points are columns: Y, X, A are (B, D, M); P holds columns (K, D, 1) (see Mixture.component_columns).
    @staticmethod
    def _axis_grad(P, a0, H, B, sH, sB):
        """∂/∂u of a0ᵀ U e₀ + Σ_n H_nᵀ U B_n, given a0 (K, D), H, B (K, D, N) and their dots with û
        sH, sB (K, 1, N)."""
        return BananaMixture._axis_grad_t(P, a0, _sum_cols(H, sB) + _sum_cols(B, sH))

    @staticmethod
    def _axis_grad_t(P, a0, t_pairs):
        """∂/∂u of a0ᵀ U e₀ + Σ_n H_nᵀ U B_n given a0 and t_pairs = Σ_n H_n (û·B_n) + B_n (û·H_n):
        with aᵀ dU b = −2 dûᵀ (a (û·b) + b (û·a)) and dû = (I − ûûᵀ) du / ‖u‖,
        −2/‖u‖ (I − ûûᵀ) t,  t = a0 û₀ + e₀ (û·a0) + t_pairs."""
        uh = P["uhat"][:, :, 0]
        t = a0 * uh[:, :1] + t_pairs
        t[:, 0] += np.sum(uh * a0, axis=1)
        t -= uh * np.sum(uh * t, axis=1, keepdims=True)
        return -2.0 * P["inv_norm"].reshape(-1, 1) * t

    def component_arrays(self):
        uhat, inv_norm = self._unit_axes()
        d = -2.0 * uhat[:, :1] * uhat
        d[:, 0] += 1.0
        return {"means": self._params["means"], "uhat": uhat, "kappa": self._params["kappa"],
                "dir": d, "inv_norm": inv_norm}

    def warp(self, Y, P):
        uh, kap = P["uhat"], P["kappa"]
        s = _dot(uh, Y)
        W1 = Y[:, 1:] - 2.0 * uh[:, 1:] * s                      # (U y) on coordinates ≥ 1
        delta = _dot(kap, W1 * W1)
        X = P["means"] + Y + P["dir"] * delta
        return X, (Y, W1, s, delta)

    def warp_vjp(self, G, cache, P):
        Y, W1, s, delta = cache
        uh, kap = P["uhat"], P["kappa"]
        gd = _dot(P["dir"], G)                                   # G·d (K, 1, S)
        H = np.zeros_like(G)
        H[:, 1:] = (2.0 * kap) * W1 * gd                         # (G·d) ∇_w δ
        sH = _dot(uh, H)
        Gy = G + H - 2.0 * uh * sH                               # G + U H
        g_kappa = _sum_cols(W1 * W1, gd)
        g_u = self._axis_grad(P, _sum_cols(G, delta), H, Y, sH, s)
        return Gy, {"kappa": g_kappa, "bend_axis": g_u}

    def unwarp(self, XT, P, Linv):
        # a = x − μ, s = û·a, v₁: = (U a)_{≥1} = a_{≥1} − 2 û_{≥1} s, δ = Σ κ_i v_i², y = a − δ d,
        # z = L⁻¹ y = L⁻¹ x − L⁻¹ μ − (L⁻¹ d) δ  (a and y are never formed)
        mu, uh, kap = P["means"], P["uhat"], P["kappa"]
        s = _dot(uh, XT[None]) - _dot(uh, mu)                       # (K, 1, N)
        V1 = XT[1:] - mu[:, 1:] - (2.0 * uh[:, 1:]) * s             # (K, D−1, N)
        V1sq = V1 * V1
        delta = _dot(kap, V1sq)                                     # (K, 1, N)
        Z = Linv @ XT
        Z -= Linv @ mu
        Z -= (Linv @ P["dir"]) * delta
        return Z, (XT, V1, V1sq, s, delta)

    def unwarp_vjp(self, Gy, cache, P, wn=None):
        # ∂ℓ/∂a = g − U h with h = (g·d) ∇_v δ = (0, 2 (g·d) κ ⊙ v₁) (component-wise, not formed)
        XT, V1, V1sq, s, delta = cache
        mu, uh, kap = P["means"], P["uhat"], P["kappa"]
        gd = _dot(P["dir"], Gy)                                     # g·d (K, 1, N)
        E = kap * V1                                                # h_{≥1} = 2 (g·d) E
        sH = 2.0 * gd * _dot(uh[:, 1:], E)                          # û·h (K, 1, N)
        gx = Gy.sum(0)
        gx[1:] -= 2.0 * np.einsum("kin,kn->in", E, gd[:, 0, :])
        gx += 2.0 * (uh[:, :, 0].T @ sH[:, 0, :])
        if wn is None:
            return gx, None
        w = wn[None, None, :]
        gdw = gd * w
        g_mu = -(Gy @ wn) - 2.0 * uh[:, :, 0] * (sH @ wn)
        g_mu[:, 1:] += 2.0 * _sum_cols(E, gdw)
        # bend axis: a0ᵀ U e₀ with a0 = −Σ w δ g, and −Σ_n w_n h_nᵀ U a_n
        sHw = sH * w
        t_ha = 2.0 * _sum_cols(E, gdw * s)                          # Σ w h_n (û·a_n), rows ≥ 1
        t_ah = _sum_cols(XT[None], sHw) - mu[:, :, 0] * np.sum(sHw, axis=2)   # Σ w a_n (û·h_n)
        t_pairs = t_ah
        t_pairs[:, 1:] += t_ha
        grads = {"means": g_mu,
                 "kappa": -_sum_cols(V1sq, gdw),
                 "bend_axis": self._axis_grad_t(P, -_sum_cols(Gy, delta * w), -t_pairs)}
        return gx, grads
