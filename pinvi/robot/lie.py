"""Batched SO(3) / SE(3) maps used by the free-flyer chart (NumPy, Pinocchio's conventions).

A twist is ν = (v, ω) (linear first). exp6(ν) = (exp3(ω), V(ω) v) with
V(ω) = I + (1 − cos θ)/θ² [ω]× + (θ − sin θ)/θ³ [ω]×², θ = ‖ω‖. Jexp3 and Jexp6 are the right Jacobians
(Pinocchio's `Jexp3`, `Jexp6`): d log(exp(ν)⁻¹ exp(ν + δ)) / dδ at δ = 0. Quaternions are (x, y, z, w).
All functions take a leading batch axis.
"""

import numpy as np


def skew(w):
    """[w]× for w of shape (..., 3): (..., 3, 3)."""
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return S


def _coefficients(theta):
    """a = sin θ/θ, b = (1 − cos θ)/θ², c = (θ − sin θ)/θ³, with Taylor series near θ = 0."""
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    t2 = theta * theta
    a = np.where(small, 1 - t2 / 6, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24, (1 - np.cos(t)) / t**2)
    c = np.where(small, 1 / 6 - t2 / 120, (t - np.sin(t)) / t**3)
    return a, b, c


def exp3(w):
    """Rodrigues: R = I + a [ω]× + b [ω]×²."""
    a, b, _ = _coefficients(np.linalg.norm(w, axis=-1))
    S = skew(w)
    return np.eye(3) + a[..., None, None] * S + b[..., None, None] * (S @ S)


def jexp3(w):
    """Right Jacobian of SO(3): I − b [ω]× + c [ω]×²."""
    _, b, c = _coefficients(np.linalg.norm(w, axis=-1))
    S = skew(w)
    return np.eye(3) - b[..., None, None] * S + c[..., None, None] * (S @ S)


def _q_left(rho, phi):
    """Barfoot's Q(ρ, φ) block of the SE(3) left Jacobian."""
    theta = np.linalg.norm(phi, axis=-1)
    small = theta < 1e-3
    t = np.where(small, 1.0, theta)
    t2 = theta**2
    c1 = np.where(small, 1 / 6 - t2 / 120, (t - np.sin(t)) / t**3)
    c2 = np.where(small, 1 / 24 - t2 / 720, (t**2 + 2 * np.cos(t) - 2) / (2 * t**4))
    c3 = np.where(small, 1 / 120 - t2 / 2520, (2 * t - 3 * np.sin(t) + t * np.cos(t)) / (2 * t**5))
    P, R = skew(phi), skew(rho)
    PR, RP = P @ R, R @ P
    PRP = PR @ P
    return (0.5 * R + c1[..., None, None] * (PR + RP + PRP)
            + c2[..., None, None] * (P @ PR + RP @ P - 3 * PRP)
            + c3[..., None, None] * (PRP @ P + P @ PRP))


def jexp6(nu):
    """Right Jacobian of SE(3) at ν = (v, ω): [[Jexp3(ω), Q(−v, −ω)], [0, Jexp3(ω)]] (6 × 6)."""
    J = np.zeros(nu.shape[:-1] + (6, 6))
    Jr = jexp3(nu[..., 3:])
    J[..., :3, :3] = Jr
    J[..., 3:, 3:] = Jr
    J[..., :3, 3:] = _q_left(-nu[..., :3], -nu[..., 3:])
    return J


def _cross(a, b):
    """a × b for (N, 3) arrays (component formula: cheaper than np.cross for small rows)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def jexp6_vjp(nu, g):
    """g · Jexp6(ν) for row vectors g (N, 6), without forming the matrix (cross products only).

    With B = [[Jr, Q], [0, Jr]], Q = Q_left(−v, −ω): (g B)_lin = Jrᵀ g_lin, (g B)_ang = Qᵀ g_lin + Jrᵀ g_ang,
    Jrᵀ y = y + b ω × y + c ω × (ω × y), and Qᵀ = −½R + c1 (RP + PR − PRP) + c2 (3 PRP − RPP − PPR)
    + c3 (PPRP + PRPP) with R = [ρ]×, P = [φ]×, ρ = −v, φ = −ω.
    """
    v, w = nu[:, :3], nu[:, 3:]
    theta = np.linalg.norm(w, axis=1)
    _, b, c = _coefficients(theta)
    small = theta < 1e-3
    t = np.where(small, 1.0, theta)
    t2 = theta**2
    c1 = np.where(small, 1 / 6 - t2 / 120, (t - np.sin(t)) / t**3)[:, None]
    c2 = np.where(small, 1 / 24 - t2 / 720, (t**2 + 2 * np.cos(t) - 2) / (2 * t**4))[:, None]
    c3 = np.where(small, 1 / 120 - t2 / 2520, (2 * t - 3 * np.sin(t) + t * np.cos(t)) / (2 * t**5))[:, None]
    b, c = b[:, None], c[:, None]

    def jr_t(y):
        wy = _cross(w, y)
        return y + b * wy + c * _cross(w, wy)

    y = g[:, :3]
    rho, phi = -v, -w
    Py = _cross(phi, y)
    Ry = _cross(rho, y)
    RPy, PRy = _cross(rho, Py), _cross(phi, Ry)
    PRPy = _cross(phi, RPy)
    PPy = _cross(phi, Py)
    RPPy, PPRy = _cross(rho, PPy), _cross(phi, PRy)
    PPRPy, PRPPy = _cross(phi, PRPy), _cross(phi, RPPy)
    qt = -0.5 * Ry + c1 * (RPy + PRy - PRPy) + c2 * (3 * PRPy - RPPy - PPRy) + c3 * (PPRPy + PRPPy)
    return np.concatenate([jr_t(y), qt + jr_t(g[:, 3:])], axis=1)


def quat_exp(w):
    """Unit quaternion (x, y, z, w) of exp3(ω)."""
    theta = np.linalg.norm(w, axis=-1)
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    s = np.where(small, 0.5 - theta**2 / 48, np.sin(t / 2) / t)
    return np.concatenate([s[..., None] * w, np.cos(theta / 2)[..., None]], axis=-1)


def quat_mul(p, q):
    """Hamilton product p ⊗ q of (x, y, z, w) quaternions."""
    pv, pw = p[..., :3], p[..., 3:]
    qv, qw = q[..., :3], q[..., 3:]
    v = pw * qv + qw * pv + np.cross(pv, qv)
    w = pw * qw - np.sum(pv * qv, axis=-1, keepdims=True)
    return np.concatenate([v, w], axis=-1)


def quat_to_matrix(q):
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def integrate_free_flyer(q0, nu):
    """Free-flyer q0 (7,) = (p, quat) composed with exp6(ν) for a batch ν (N, 6): (N, 7)."""
    R0 = quat_to_matrix(q0[3:7])
    v, w = nu[:, :3], nu[:, 3:]
    _, b, c = _coefficients(np.linalg.norm(w, axis=-1))
    S = skew(w)
    Sv = np.einsum("nij,nj->ni", S, v)
    Vv = v + b[:, None] * Sv + c[:, None] * np.einsum("nij,nj->ni", S, Sv)
    out = np.empty((nu.shape[0], 7))
    out[:, :3] = q0[:3] + Vv @ R0.T
    quat = quat_mul(np.broadcast_to(q0[3:7], (nu.shape[0], 4)), quat_exp(w))
    out[:, 3:] = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    return out
