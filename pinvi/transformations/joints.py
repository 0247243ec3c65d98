"""Joint coordinates: T(x) = x_I, a subset of the chart coordinates (e.g. the actuated joints)."""

import numpy as np

from pinvi.transformations.base import Transformation


class JointCoordinates(Transformation):
    """T(x) = x[I] with I given by joint names or indices (default: all 1-DoF joints).

    At a projected configuration q̄ (kinematics built from an IK projection) it is the chart coordinates of
    q̄, x̄ = difference(q_ref, q̄), with Jacobian dx̄/dx.
    """

    def __init__(self, joints=None):
        self.joints = joints
        self.name = "joints" if joints is None else f"joints{list(joints)}"
        self._idx = None

    def needs(self, robot):
        idx = robot.actuated if self.joints is None else [robot.tangent_index(j) for j in self.joints]
        idx = np.asarray(idx, dtype=int)
        if len(idx) == 0 or len(set(idx.tolist())) != len(idx):
            raise ValueError(f"joint coordinates must be distinct and not empty, got {self.joints}")
        self._idx = idx
        self.dim = len(idx)
        return super().needs(robot)

    def indices(self, robot):
        self.needs(robot)
        return self._idx

    def value(self, kin):
        return self.evaluate(kin, jacobian=False)[0]

    def jacobian_v(self, kin):
        """dx_I/dv: a selection of the 1-DoF joints' tangent coordinates (dq_i = dv_i for such joints)."""
        idx = self.indices(kin.robot)
        J = np.zeros((kin.N, len(idx), kin.robot.nv))
        J[:, np.arange(len(idx)), idx] = 1.0
        return J

    def evaluate(self, kin, jacobian=True):
        idx = self.indices(kin.robot)
        if kin.X is not None and not jacobian:
            return kin.X[:, idx], None                  # dx[idx]/dx is a selection: see vjp
        return kin.chart_coordinates(idx)

    def pullback(self, kin, cotangent, jacobian=None):
        """Chart coordinates are native (space "x"): a scatter at x itself, the chart-coordinate Jacobian
        otherwise."""
        if jacobian is None and kin.X is not None:
            g = np.zeros((kin.N, kin.robot.nv))
            g[:, self.indices(kin.robot)] = cotangent
            return g, "x"
        if jacobian is None:
            jacobian = kin.chart_coordinates(self.indices(kin.robot))[1]
        return np.einsum("nd,ndk->nk", cotangent, jacobian), "x"
