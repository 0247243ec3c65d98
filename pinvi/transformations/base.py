"""Transformation: a map T(x) from the chart to a task space, with its Jacobian dT/dx, batched.

A transformation says what it needs from Pinocchio (`needs`) and computes its value and Jacobian from a
shared `Kinematics` cache (`evaluate`), so that the kinematics of a batch are computed once for all terms.
"""

from abc import ABC, abstractmethod

import numpy as np

from pinvi.robot.kinematics import Kinematics, Needs


class Transformation(ABC):
    """The contract of a transformation (as pink's tasks): subclasses set `dim` (or compute it in `needs`),
    implement `needs(robot)`, `value(kin)` and `jacobian_v(kin)` (the Jacobian with respect to the tangent v at q),
    and may implement a cheaper `vjp_v(kin, w)`. `output_dim(robot)` gives the output dimension on a robot without
    building a target.

    The chart Jacobian is dT/dx = (dT/dv)(dq/dx): `evaluate` composes it; `vjp` pulls a cotangent back to v
    and composes the resulting vector only, which is what a target's gradient needs.
    """

    dim: int
    name = "transformation"

    def needs(self, robot) -> Needs:
        """What the kinematics cache must compute; also validates names against the robot."""
        return Needs()

    def output_dim(self, robot) -> int:
        """The output dimension d of T on `robot` (validates the transformation's names against it)."""
        self.needs(robot)
        return int(self.dim)

    @abstractmethod
    def value(self, kin) -> np.ndarray:
        """T at the batch: (N, dim)."""

    @abstractmethod
    def jacobian_v(self, kin) -> np.ndarray:
        """dT/dv at the batch: (N, dim, nv)."""

    def vjp_v(self, kin, cotangent):
        """cotangentᵀ dT/dv: (N, nv)."""
        return np.einsum("nd,ndk->nk", cotangent, self.jacobian_v(kin))

    def evaluate(self, kin, jacobian=True):
        """Value (N, dim) and Jacobian with respect to x (N, dim, nv), or (value, None)."""
        return self.value(kin), (kin.tangent.apply(self.jacobian_v(kin)) if jacobian else None)

    def pullback(self, kin, cotangent, jacobian=None):
        """(g, space): cotangentᵀ dT/dv with space "v" (still to compose with dq/dx), or, when the chart
        Jacobian is given, cotangentᵀ dT/dx with space "x". Lets a target compose a sum of terms once."""
        if jacobian is not None:
            return np.einsum("nd,ndk->nk", cotangent, jacobian), "x"
        return self.vjp_v(kin, cotangent), "v"

    def vjp(self, kin, cotangent, jacobian=None):
        """cotangentᵀ · dT/dx: (N, nv), for a cotangent (N, dim) (e.g. ∂ log p/∂u); uses `jacobian` if given."""
        g, space = self.pullback(kin, cotangent, jacobian)
        return kin.tangent.apply(g) if space == "v" else g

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


def row_index(rows):
    """A slice for contiguous increasing rows (indexing then gives views, not copies), else the rows."""
    rows = np.asarray(rows)
    if len(rows) and np.all(np.diff(rows) == 1):
        return slice(int(rows[0]), int(rows[-1]) + 1)
    return rows
