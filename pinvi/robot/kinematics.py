"""Per-batch kinematics cache: Pinocchio is called once per configuration, every term reads the results.

For a batch of configurations, one loop over samples runs `computeJointJacobians` (forward kinematics and
joint Jacobians), then reads the frame placements and LOCAL_WORLD_ALIGNED frame Jacobians of the frames
the terms need, the centre of mass and its Jacobian, and kinematic Hessians where asked. Everything else
is batched NumPy.

Jacobians are kept with respect to the tangent v at q (`frame_jacobian_v`) and composed with the chart on
request: J_x = J_v · dq/dx (`frame_jacobian`). dq/dx is dIntegrate(q_ref, x, ARG1) for the robot's chart,
or any (N, nv, nv) tangent map given by the caller (e.g. the derivative of an IK projection).

LOCAL_WORLD_ALIGNED: rows [linear; angular], J[:3] = dp/dv and R(q ⊕ δv) ≈ exp3(J[3:] δv) R.
"""

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from pinvi.robot.robot import Tangent  # noqa: F401  (re-exported: the chart derivative dq/dx)


LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def fix_hessian_layout(H):
    """Pinocchio 4.1 exposes kinematic Hessians with C strides on a column-major buffer: re-read them.

    Result[a, j, k] = ∂J[a, j] / ∂v_k (see ../shared notes; checked against finite differences in tests).
    """
    H = np.asarray(H)
    return H.reshape(-1).reshape(H.shape, order="F")


@dataclass
class Needs:
    """What a set of terms needs from Pinocchio for one batch.

    hooks: objects with `start(kin) -> state` and `visit(state, n, model, data)`; `visit` runs inside the
    per-sample loop right after `computeJointJacobians` (so `data.oMi` and `data.J` are current), and the
    state is available afterwards as `kin.extras[hook]` (used e.g. by coal distances).
    """

    frames: set = field(default_factory=set)
    com: bool = False
    hessian_frames: set = field(default_factory=set)
    hooks: tuple = ()

    def __or__(self, other):
        hooks = self.hooks + tuple(h for h in other.hooks if h not in self.hooks)
        return Needs(self.frames | other.frames | other.hessian_frames | self.hessian_frames,
                     self.com or other.com, self.hessian_frames | other.hessian_frames, hooks)


class Kinematics:
    """Kinematic quantities of a batch of configurations, computed once.

    Build it from chart coordinates X (N, nv) (Q = to_q(X) and the chart tangent may be passed if already
    computed), or from configurations Q (N, nq) with a Tangent dq/dx (e.g. the output of an IK projection).
    """

    def __init__(self, robot, X=None, *, Q=None, tangent=None, needs=None):
        self.robot = robot
        needs = needs or Needs()
        m = robot.model
        self.X = X
        if X is not None:
            Q = robot.to_q(X) if Q is None else Q
            tangent = robot.chart_tangent(X) if tangent is None else tangent
        elif Q is None or tangent is None:
            raise ValueError("Kinematics needs X, or Q together with its tangent map")
        self.Q, self.tangent = Q, tangent
        self.N = N = Q.shape[0]
        nv = m.nv
        self.frame_names = sorted(needs.frames | needs.hessian_frames)
        self._index = {f: i for i, f in enumerate(self.frame_names)}
        fids = [robot.frame_id(f) for f in self.frame_names]
        hess = [self._index[f] for f in sorted(needs.hessian_frames)]
        F = len(fids)
        self._poses = np.empty((N, F, 4, 4))
        self._jv = np.empty((N, F, 6, nv))
        self._hv = np.empty((N, len(hess), 6, nv, nv)) if hess else None
        self._hess_index = {self.frame_names[i]: h for h, i in enumerate(hess)}
        self._com = np.empty((N, 3)) if needs.com else None
        self._jcom_v = np.empty((N, 3, nv)) if needs.com else None
        self._cache = {}
        self.extras = {h: h.start(self) for h in needs.hooks}
        hooks = [(h.visit, self.extras[h]) for h in needs.hooks]
        data = robot.data
        ff = list(enumerate(fids))
        hh = [(h, fids[i]) for h, i in enumerate(hess)]
        poses, jv, hv, com, jcom = self._poses, self._jv, self._hv, self._com, self._jcom_v
        for n in range(N):
            pin.computeJointJacobians(m, data, Q[n])
            for visit, state in hooks:
                visit(state, n, m, data)
            for i, fid in ff:
                jv[n, i] = pin.getFrameJacobian(m, data, fid, LWA)
                poses[n, i] = data.oMf[fid].homogeneous
            if com is not None:
                jcom[n] = pin.jacobianCenterOfMass(m, data, False)
                com[n] = data.com[0]
            if hh:
                pin.computeJointKinematicHessians(m, data)
                for h, fid in hh:
                    hv[n, h] = fix_hessian_layout(pin.getFrameKinematicHessian(m, data, fid, LWA))

    def _i(self, frame):
        try:
            return self._index[frame]
        except KeyError:
            raise KeyError(f"frame {frame!r} was not requested from this Kinematics "
                           f"(requested: {self.frame_names})") from None

    # --------------------------------------------------------------------------- frame quantities
    def position(self, frame):
        """World position of a frame: (N, 3)."""
        return self._poses[:, self._i(frame), :3, 3]

    def rotation(self, frame):
        """World rotation matrix of a frame: (N, 3, 3)."""
        return self._poses[:, self._i(frame), :3, :3]

    def frame_jacobian_v(self, frame):
        """LOCAL_WORLD_ALIGNED frame Jacobian with respect to v at q: (N, 6, nv)."""
        return self._jv[:, self._i(frame)]

    def frame_jacobian(self, frame):
        """LOCAL_WORLD_ALIGNED frame Jacobian with respect to the chart x: (N, 6, nv)."""
        key = ("J", frame)
        if key not in self._cache:
            self._cache[key] = self.tangent.apply(self.frame_jacobian_v(frame))
        return self._cache[key]

    def frame_hessian_v(self, frame):
        """∂J_v[a, j]/∂v_k of the LOCAL_WORLD_ALIGNED frame Jacobian: (N, 6, nv, nv)."""
        if frame not in self._hess_index:
            raise KeyError(f"no kinematic Hessian was requested for frame {frame!r}")
        return self._hv[:, self._hess_index[frame]]

    # --------------------------------------------------------------------------- centre of mass
    def com(self):
        """World centre of mass: (N, 3)."""
        if self._com is None:
            raise KeyError("the centre of mass was not requested from this Kinematics")
        return self._com

    def com_jacobian(self):
        """Centre-of-mass Jacobian with respect to the chart x: (N, 3, nv)."""
        if "Jcom" not in self._cache:
            self.com()
            self._cache["Jcom"] = self.tangent.apply(self._jcom_v)
        return self._cache["Jcom"]

    # --------------------------------------------------------------------------- chart coordinates
    def chart_coordinates(self, idx):
        """x̄[idx] with x̄ = difference(q_ref, q), and dx̄[idx]/dx: (N, m), (N, m, nv)."""
        robot, N, nv = self.robot, self.N, self.robot.nv
        idx = np.asarray(idx, dtype=int)
        if self.X is not None:
            J = np.zeros((N, len(idx), nv))
            J[:, np.arange(len(idx)), idx] = 1.0
            return self.X[:, idx], J
        T = self.tangent.full_matrix(N, nv)
        if robot._vector_space[idx].all():
            iq = robot._q_of_v[idx]
            return self.Q[:, iq] - robot.q_ref[iq], T[:, idx, :]
        m, q0 = robot.model, robot.q_ref
        xbar = np.array([pin.difference(m, q0, q) for q in self.Q])
        D = np.array([pin.dDifference(m, q0, q, pin.ARG1) for q in self.Q])
        return xbar[:, idx], np.einsum("nij,njk->nik", D[:, idx, :], T)

    def com_jacobian_v(self):
        self.com()
        return self._jcom_v


__all__ = ["Kinematics", "Needs", "Tangent", "fix_hessian_layout", "LWA"]
