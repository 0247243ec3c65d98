"""IK projection: damped Gauss–Newton steps toward frame targets, as a configuration-valued map with its exact
derivative.

One step, on the manifold:  q⁺ = integrate(q, δ),  δ = −Jᵀ (J Jᵀ + λ I)⁻¹ e,  e and J stacked over the targets:
- `PositionTarget(frame, position, rows)`: e = p_f(q)[rows] − p_t[rows], J = rows of the LOCAL_WORLD_ALIGNED
  linear Jacobian (= dp/dv);
- `PoseTarget(frame, placement)`: e = log6(T_t⁻¹ M_f(q)) (Pinocchio's (v, ω) order), J = J_L, the LOCAL frame
  Jacobian, J_L = diag(Rᵀ, Rᵀ) J_A (J_A the LOCAL_WORLD_ALIGNED one).
P_N = P ∘ … ∘ P (N steps).

Derivative of a step, with respect to the tangent w at q (q ⊕ w), H_k = ∂J/∂w_k, G = de/dw, y = A⁻¹ e,
A = J Jᵀ + λ I:
    dδ/dw[:, k] = −H_kᵀ y − Jᵀ A⁻¹ (G[:, k] − H_k Jᵀ y − J H_kᵀ y)
- positions: G = J, H_k = rows of the LOCAL_WORLD_ALIGNED kinematic Hessian (from `Kinematics`);
- poses: G = Jlog6(E) J_L (E = T_t⁻¹ M), and since dR/dw_k = [ω_k]× R (ω_k = J_A[3:, k]),
  ∂J_L/∂w_k = diag(Rᵀ, Rᵀ) (H_A[:, :, k] − diag([ω_k]×, [ω_k]×) J_A).
Then dq⁺/dx = (dIntegrate(q, δ, ARG0) + dIntegrate(q, δ, ARG1) · dδ/dw) · dq/dx (identities for 1-DoF joints;
for a free-flyer root, base blocks Ad(exp6(δ_b)⁻¹) and Jexp6(δ_b)).

Everything is batched NumPy except the per-sample Pinocchio loop inside `Kinematics`; robots with joints
other than 1-DoF joints and a free-flyer root fall back to per-sample `pin.integrate` / `pin.dIntegrate`.
"""

import numpy as np
import pinocchio as pin

from pinvi.robot import lie
from pinvi.errors import check_batch, check_finite
from pinvi.robot.kinematics import Kinematics, Needs, Tangent
from pinvi.transformations.base import select_rows


# ------------------------------------------------------------------------------------------ batched SE(3) helpers
def rotation_to_quaternion(R):
    """Unit quaternions (x, y, z, w) with w ≥ 0 of rotation matrices (N, 3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    diag = np.stack([r00 + r11 + r22, r00, r11, r22], axis=-1)
    case = np.argmax(diag, axis=-1)
    a21, a02, a10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    cand = np.empty(R.shape[:-2] + (4, 4))          # [..., case, (x, y, z, w)]
    s = 2.0 * np.sqrt(np.maximum(1.0 + diag[..., 0], 1e-300))
    cand[..., 0, :] = np.stack([a21 / s, a02 / s, a10 / s, s / 4], axis=-1)
    s = 2.0 * np.sqrt(np.maximum(1.0 + r00 - r11 - r22, 1e-300))
    cand[..., 1, :] = np.stack([s / 4, s01 / s, s02 / s, a21 / s], axis=-1)
    s = 2.0 * np.sqrt(np.maximum(1.0 + r11 - r00 - r22, 1e-300))
    cand[..., 2, :] = np.stack([s01 / s, s / 4, s12 / s, a02 / s], axis=-1)
    s = 2.0 * np.sqrt(np.maximum(1.0 + r22 - r00 - r11, 1e-300))
    cand[..., 3, :] = np.stack([s02 / s, s12 / s, s / 4, a10 / s], axis=-1)
    quat = np.take_along_axis(cand, case[..., None, None], axis=-2)[..., 0, :]
    quat = np.where(quat[..., 3:] < 0, -quat, quat)
    return quat / np.linalg.norm(quat, axis=-1, keepdims=True)


def log3(R):
    """ω = log(R) for rotation matrices (N, 3, 3), ‖ω‖ ≤ π: (N, 3)."""
    quat = rotation_to_quaternion(R)
    u, w = quat[..., :3], quat[..., 3]
    s = np.linalg.norm(u, axis=-1)
    small = s < 1e-8
    ratio = np.where(small, 2.0 / np.where(w > 0, w, 1.0), 2.0 * np.arctan2(s, w) / np.where(small, 1.0, s))
    return ratio[..., None] * u


def log6(R, p):
    """Twist ν = (v, ω) = log6 of placements (R (N, 3, 3), p (N, 3)), with v = V(ω)⁻¹ p: (N, 6)."""
    w = log3(R)
    V = lie.jexp3(-w)                                # V(ω) = I + b[ω]× + c[ω]×² = Jexp3(−ω)
    v = np.linalg.solve(V, p[..., None])[..., 0]
    return np.concatenate([v, w], axis=-1)


def jlog6(nu):
    """Jlog6 at exp6(ν) = Jexp6(ν)⁻¹ (Pinocchio's right Jacobian convention): (N, 6, 6)."""
    return np.linalg.inv(lie.jexp6(nu))


def _block_rt(R, X):
    """diag(Rᵀ, Rᵀ) X for X of shape (N, 6, k)."""
    Rt = np.swapaxes(R, -1, -2)
    return np.concatenate([Rt @ X[:, :3], Rt @ X[:, 3:]], axis=1)


# ------------------------------------------------------------------------------------------------------ targets
class PositionTarget:
    """e = p_f(q)[rows] − position[rows]; position (3,) or per sample (N, 3)."""

    kind = "position"

    def __init__(self, frame, position, rows=None):
        if not isinstance(frame, str):
            raise ValueError(f"frame must be a frame name (str), got {frame!r}")
        self.frame = frame
        self.rows = select_rows(rows, 3)
        pos = check_finite("position", position)
        if pos.shape != (3,) and not (pos.ndim == 2 and pos.shape[1] == 3 and pos.shape[0] >= 1):
            raise ValueError(f"position must have shape (3,) or (N, 3), got {pos.shape}")
        self.position = pos
        self.dim = len(self.rows)

    @property
    def per_sample(self):
        return None if self.position.ndim == 1 else self.position.shape[0]

    def _slice(self, sl):
        return self.position[None] if self.position.ndim == 1 else self.position[sl]

    def __repr__(self):
        return f"PositionTarget({self.frame!r}, rows={self.rows.tolist()})"


class PoseTarget:
    """e = log6(T_t⁻¹ M_f(q)) (6-D, (v, ω)); placement a pin.SE3 or a 4×4 matrix, or per sample (N, 4, 4)."""

    kind = "pose"
    dim = 6

    def __init__(self, frame, placement):
        if not isinstance(frame, str):
            raise ValueError(f"frame must be a frame name (str), got {frame!r}")
        self.frame = frame
        if isinstance(placement, pin.SE3):
            placement = placement.homogeneous
        T = check_finite("placement", placement)
        if T.shape != (4, 4) and not (T.ndim == 3 and T.shape[1:] == (4, 4) and T.shape[0] >= 1):
            raise ValueError(f"placement must be a pin.SE3, a 4×4 matrix or (N, 4, 4), got shape {T.shape}")
        Tb = T.reshape(-1, 4, 4)
        R = Tb[:, :3, :3]
        if (np.abs(Tb[:, 3] - [0, 0, 0, 1]).max() > 1e-12
                or np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R).min() < 0):
            raise ValueError("placement must be a rigid transformation (orthonormal rotation, last row 0 0 0 1)")
        self.placement = T
        self.rows = np.arange(6)

    @property
    def per_sample(self):
        return None if self.placement.ndim == 2 else self.placement.shape[0]

    def _slice(self, sl):
        return self.placement[None] if self.placement.ndim == 2 else self.placement[sl]

    def __repr__(self):
        return f"PoseTarget({self.frame!r})"


# --------------------------------------------------------------------------------------------------- projection
class IKProjection:
    """P_N: `steps` damped Gauss–Newton steps toward `targets` (PositionTarget / PoseTarget), damping λ ≥ 0.

    `project(robot, Q, tangent)` maps configurations Q (N, nq) with dq/dx (a `Tangent`) to
    (Q_N, Tangent("full", dq_N/dx)); build `Kinematics(robot, Q=Q_N, tangent=T)` on the result to evaluate any
    transformation at P_N(x) with Jacobians with respect to x.
    """

    chunk = 256                   # samples per internal batch (bounds the memory of the Hessians)
    _omit = frozenset()           # for tests only: derivative terms to leave out ("hessian", "integrate", "jlog")

    def __init__(self, targets, steps=1, damping=1e-3):
        if isinstance(targets, (PositionTarget, PoseTarget)):
            targets = [targets]
        targets = list(targets)
        if not targets or not all(isinstance(t, (PositionTarget, PoseTarget)) for t in targets):
            raise ValueError("targets must be a non-empty list of PositionTarget / PoseTarget")
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
            raise ValueError(f"steps must be an integer ≥ 1, got {steps!r}")
        damping = float(damping)
        if not np.isfinite(damping) or damping < 0:
            raise ValueError(f"damping must be finite and ≥ 0, got {damping}")
        sizes = {t.per_sample for t in targets} - {None}
        if len(sizes) > 1:
            raise ValueError(f"per-sample targets must all have the same number of samples, got {sorted(sizes)}")
        self.targets, self.steps, self.damping = targets, int(steps), damping
        self.per_sample = sizes.pop() if sizes else None
        self.dim = sum(t.dim for t in targets)
        self.name = f"ik{self.steps}(" + ",".join(t.frame for t in targets) + ")"

    # -------------------------------------------------------------------------------------------- interface
    def needs(self, robot):
        """Validates the frame names; returns what each step's own Kinematics computes (placements, Jacobians
        and Hessians of the target frames). Not needed by a Kinematics built at the projected configurations."""
        frames = set()
        for t in self.targets:
            robot.frame_id(t.frame)
            frames.add(t.frame)
        if self.damping == 0 and self.dim > robot.nv:
            raise ValueError(f"damping 0 with {self.dim} error rows > nv = {robot.nv}: J Jᵀ is singular")
        return Needs(frames=set(frames), hessian_frames=set(frames))

    def __call__(self, robot, X):
        """P_N on chart points X (N, nv): (Q_N (N, nq), dq_N/dx (N, nv, nv))."""
        X = check_batch("x", X, robot.nv)
        Q, T = self.project(robot, robot.to_q(X), Tangent(*robot.chart_jacobian_block(X)))
        return Q, T.block

    def project(self, robot, Q, tangent=None):
        """(Q_N (N, nq), Tangent("full", dq_N/dx (N, nv, nv))); tangent None means dq/dx = identity."""
        needs = self.needs(robot)
        Q = check_batch("Q", Q, robot.nq)
        N, nv = Q.shape[0], robot.nv
        tangent = Tangent("identity") if tangent is None else tangent
        if not isinstance(tangent, Tangent):
            raise ValueError(f"tangent must be a pinvi.robot.kinematics.Tangent, got {type(tangent).__name__}")
        if tangent.kind != "identity":
            want = (N, 6, 6) if tangent.kind == "free_flyer" else (N, nv, nv)
            if np.shape(tangent.block) != want:
                raise ValueError(f"tangent block must have shape {want}, got {np.shape(tangent.block)}")
        self._check_samples(N)
        Qout, Tout = np.empty_like(Q), np.empty((N, nv, nv))
        for start in range(0, N, self.chunk):
            sl = slice(start, min(N, start + self.chunk))
            tan = tangent if tangent.kind == "identity" else Tangent(tangent.kind, tangent.block[sl])
            Qout[sl], Tout[sl] = self._project_chunk(robot, needs, Q[sl], tan, sl)
        return Qout, Tangent("full", Tout)

    def residual(self, robot, Q):
        """Stacked errors e(q) (N, dim) at configurations Q (no derivatives)."""
        Q = check_batch("Q", Q, robot.nq)
        needs = self.needs(robot)
        self._check_samples(Q.shape[0])
        kin = Kinematics(robot, Q=Q, tangent=Tangent("identity"), needs=Needs(frames=needs.frames))
        return np.concatenate([self._error(kin, t, t._slice(slice(None)), False)[0] for t in self.targets], axis=1)

    def _check_samples(self, N):
        if self.per_sample is not None and self.per_sample != N:
            raise ValueError(f"targets are given for {self.per_sample} samples but the batch has {N}")

    # --------------------------------------------------------------------------------------------- one step
    def _error(self, kin, t, value, derivatives=True):
        """e (n, m) of one target; with derivatives also J (n, m, nv), G = de/dw (n, m, nv) and what the
        Hessian contractions need (`_hessian_terms`)."""
        f = t.frame
        if t.kind == "position":
            r = t.rows
            e = kin.position(f)[:, r] - value[:, r]
            if not derivatives:
                return (e,)
            J = kin.frame_jacobian_v(f)[:, r]
            return e, J, J, None
        R, p = kin.rotation(f), kin.position(f)
        Rt_t = np.swapaxes(value[:, :3, :3], 1, 2)
        pE = (Rt_t @ (p - value[:, :3, 3])[..., None])[..., 0]
        e = log6(Rt_t @ R, pE)
        if not derivatives:
            return (e,)
        JL = _block_rt(R, kin.frame_jacobian_v(f))
        G = JL if "jlog" in self._omit else jlog6(e) @ JL
        return e, JL, G, R

    def _hessian_terms(self, kin, t, R, y, u):
        """Σ_a H[a, j, k] y_a (n, nv, nv) and H_k u (n, m, nv) for the target's step Jacobian J (rows a),
        H_k = ∂J/∂w_k, without forming H for poses: J_L = diag(Rᵀ, Rᵀ) J_A, ∂J_L/∂w_k = diag(Rᵀ, Rᵀ)(H_A,k − [ω_k]× J_A)."""
        n = y.shape[0]
        HA = kin.frame_hessian_v(t.frame)                           # (n, 6, nv, nv)
        nv = HA.shape[-1]
        if t.kind == "position":
            y3 = np.zeros((n, 3))
            y3[:, t.rows] = y
            HTy = (y3[:, None, :] @ HA[:, :3].reshape(n, 3, nv * nv)).reshape(n, nv, nv)
            Hu = (u[:, None, None, :] @ HA[:, :3])[:, :, 0, :]
            return HTy, Hu[:, t.rows]
        JA = kin.frame_jacobian_v(t.frame)
        W = JA[:, 3:]
        yt = np.concatenate([R @ y[:, :3, None], R @ y[:, 3:, None]], axis=1)[..., 0]       # diag(R, R) y
        HTy = (yt[:, None, :] @ HA.reshape(n, 6, nv * nv)).reshape(n, nv, nv)
        # − Σ_b ỹ_b · (ω_k × J_b,j) over the linear and angular blocks b = − (J_bᵀ [ỹ_b]× W)[j, k]
        HTy -= np.swapaxes(JA[:, :3], 1, 2) @ (lie.skew(yt[:, :3]) @ W)
        HTy -= np.swapaxes(JA[:, 3:], 1, 2) @ (lie.skew(yt[:, 3:]) @ W)
        Hu = (u[:, None, None, :] @ HA)[:, :, 0, :]                              # (n, 6, nv)
        s = (JA @ u[:, :, None])[..., 0]                                         # (n, 6)
        Hu[:, :3] += lie.skew(s[:, :3]) @ W                                      # − ω_k × s = [s]× ω_k
        Hu[:, 3:] += lie.skew(s[:, 3:]) @ W
        return HTy, _block_rt(R, Hu)

    def _step(self, kin, values):
        """δ (n, nv) and dδ/dw (n, nv, nv) at kin's configurations."""
        parts = [self._error(kin, t, v) for t, v in zip(self.targets, values)]
        e, J, G = (np.concatenate(x, axis=1) for x in list(zip(*parts))[:3])
        n, m, nv = J.shape
        A = J @ np.swapaxes(J, 1, 2) + self.damping * np.eye(m)
        y = np.linalg.solve(A, e[..., None])[..., 0]
        JTy = (y[:, None, :] @ J)[:, 0]
        delta = -JTy
        B = G
        if "hessian" not in self._omit:
            HTy = np.zeros((n, nv, nv))
            Hu = []
            start = 0
            for t, part in zip(self.targets, parts):
                h, hu = self._hessian_terms(kin, t, part[3], y[:, start:start + t.dim], JTy)
                HTy += h
                Hu.append(hu)
                start += t.dim
            B = G - np.concatenate(Hu, axis=1) - J @ HTy                     # G − H_k Jᵀy − J H_kᵀ y
        Z = np.linalg.solve(A, B)
        ddelta = -(np.swapaxes(J, 1, 2) @ Z)
        if "hessian" not in self._omit:
            ddelta -= HTy
        return delta, ddelta

    def _project_chunk(self, robot, needs, Q, tangent, sl):
        values = [t._slice(sl) for t in self.targets]
        values = [np.broadcast_to(v, (Q.shape[0],) + v.shape[1:]) for v in values]
        for _ in range(self.steps):
            kin = Kinematics(robot, Q=Q, tangent=tangent, needs=needs)
            delta, ddelta = self._step(kin, values)
            Q, M = self._integrate(robot, Q, delta, ddelta)
            tangent = Tangent("full", M @ tangent.block if tangent.kind == "full" else tangent.apply(M))
        return Q, tangent.block

    # ---------------------------------------------------------------------------------------------- integrate
    def _integrate(self, robot, Q, delta, ddelta):
        """q⁺ = integrate(q, δ) and M = dIntegrate(ARG0) + dIntegrate(ARG1) · dδ/dw: ((n, nq), (n, nv, nv))."""
        n, nv = delta.shape
        plain = "integrate" in self._omit
        if robot._general:
            m = robot.model
            Qn = np.array([pin.integrate(m, q, d) for q, d in zip(Q, delta)])
            if plain:
                return Qn, ddelta + np.eye(nv)
            D0 = np.array([pin.dIntegrate(m, q, d, pin.ARG0) for q, d in zip(Q, delta)])
            D1 = np.array([pin.dIntegrate(m, q, d, pin.ARG1) for q, d in zip(Q, delta)])
            return Qn, D0 + D1 @ ddelta
        Qn = Q.copy()
        iv = robot.actuated
        iq = robot._q_of_v[iv]
        Qn[:, iq] += delta[:, iv]
        M = ddelta.copy()
        M[:, iv, iv] += 1.0
        if robot._ff_root:
            Qn[:, :7], D0, D1 = integrate_free_flyer_batch(Q[:, :7], delta[:, :6])
            if plain:
                M[:, np.arange(6), np.arange(6)] += 1.0
            else:
                M[:, :6] = D1 @ ddelta[:, :6]
                M[:, :6, :6] += D0
        return Qn, M


def integrate_free_flyer_batch(qb, nu):
    """Free-flyer q (N, 7) ⊕ ν (N, 6) = q · exp6(ν), with dIntegrate ARG0 = Ad(exp6(ν)⁻¹) and ARG1 = Jexp6(ν)."""
    v, w = nu[:, :3], nu[:, 3:]
    R = lie.quat_to_matrix(qb[:, 3:7])
    Rd = lie.exp3(w)
    td = np.einsum("nij,nj->ni", lie.jexp3(-w), v)              # V(ω) v
    out = np.empty_like(qb)
    out[:, :3] = qb[:, :3] + np.einsum("nij,nj->ni", R, td)
    quat = lie.quat_mul(qb[:, 3:7], lie.quat_exp(w))
    out[:, 3:] = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    RdT = np.swapaxes(Rd, 1, 2)
    D0 = np.zeros((nu.shape[0], 6, 6))
    D0[:, :3, :3] = RdT
    D0[:, 3:, 3:] = RdT
    D0[:, :3, 3:] = -RdT @ lie.skew(td)
    return out, D0, lie.jexp6(nu)


__all__ = ["IKProjection", "PositionTarget", "PoseTarget", "log3", "log6", "jlog6", "rotation_to_quaternion",
           "integrate_free_flyer_batch"]
