"""Transformation: a map T(x) from the chart to a task space, with its Jacobian dT/dx, batched.

A transformation says what it needs from Pinocchio (`needs`) and computes its value and Jacobian from a
shared `Kinematics` cache (`evaluate`), so that the kinematics of a batch are computed once for all terms.
"""

import numpy as np

from pinvi.kinematics import Kinematics, Needs


class Transformation:
    """Base class. Subclasses set `dim` and implement `needs(robot)` and `evaluate(kin)`."""

    dim: int
    name = "transformation"

    def needs(self, robot) -> Needs:
        """What the kinematics cache must compute; also validates names against the robot."""
        return Needs()

    def evaluate(self, kin, jacobian=True):
        """Value (N, dim) and Jacobian with respect to x (N, dim, nv).

        With jacobian=False a transformation that has a cheaper `vjp` may return (value, None).
        """
        raise NotImplementedError

    def vjp(self, kin, cotangent, jacobian=None):
        """cotangentᵀ · dT/dx: (N, nv), for a cotangent (N, dim) (e.g. ∂ log p/∂u); uses `jacobian` if given."""
        if jacobian is None:
            jacobian = self.evaluate(kin)[1]
        return np.einsum("nd,ndk->nk", cotangent, jacobian)

    def __call__(self, robot, X):
        """Evaluate on a batch X (N, nv) of a robot (builds its own Kinematics: for tests and scripts)."""
        kin = Kinematics(robot, np.atleast_2d(np.asarray(X, dtype=float)), needs=self.needs(robot))
        return self.evaluate(kin)

    def __repr__(self):
        return f"{type(self).__name__}({self.name})"


def select_rows(rows, dim):
    """Validated row indices (None: all)."""
    if rows is None:
        return np.arange(dim)
    rows = np.atleast_1d(np.asarray(rows, dtype=int))
    if rows.ndim != 1 or len(rows) == 0 or rows.min() < 0 or rows.max() >= dim or len(set(rows)) != len(rows):
        raise ValueError(f"rows must be distinct indices in [0, {dim}), got {rows.tolist()}")
    return rows
