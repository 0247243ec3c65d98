"""Frame transformations: position of a point on a frame, rotation matrix, relative position of two frames.

With J = [J_lin; J_ang] the LOCAL_WORLD_ALIGNED Jacobian of frame f (with respect to v; the chart
Jacobian follows by dq/dx):
- point p = p_f + R_f o (o a fixed offset in the frame):  dp/dv = J_lin − [R_f o]× J_ang;
- rotation R_f (its 9 entries, row-major):                 dR/dv_k = [J_ang[:, k]]× R_f
  (so the pull-back of a cotangent W is J_angᵀ Σ_c R[:, c] × W[:, c]);
- relative position d = p_a − p_b (world axes):            dd/dv = J_a − J_b;
  expressed in frame b, r = R_bᵀ d:                        dr/dv = R_bᵀ (J_a − J_b + [d]× J_ang,b).
"""

import numpy as np

from pinvi.robot.kinematics import Needs
from pinvi.robot.lie import skew
from pinvi.transformations.base import Transformation, row_index, select_rows


def point_on_frame(kin, frame, offset):
    """World position (N, 3) and Jacobian with respect to v (N, 3, nv) of a point at `offset` in `frame`."""
    p, J = kin.position(frame), kin.frame_jacobian_v(frame)
    if offset is None:
        return p, J[:, :3]
    r = kin.rotation(frame) @ offset
    return p + r, J[:, :3] - skew(r) @ J[:, 3:]


def point_position(kin, frame, offset):
    p = kin.position(frame)
    return p if offset is None else p + kin.rotation(frame) @ offset


class FramePosition(Transformation):
    """World position of a frame (or of a point at `offset` in it), optionally only some rows."""

    def __init__(self, frame, offset=None, rows=None):
        self.frame = frame
        self.offset = None if offset is None else np.asarray(offset, dtype=float).reshape(3)
        self.rows = select_rows(rows, 3)
        self.dim = len(self.rows)
        self._rows = row_index(self.rows)
        self.name = f"position({frame})"

    def needs(self, robot):
        robot.frame_id(self.frame)
        return Needs(frames={self.frame})

    def value(self, kin):
        return point_position(kin, self.frame, self.offset)[:, self._rows]

    def jacobian_v(self, kin):
        return point_on_frame(kin, self.frame, self.offset)[1][:, self._rows]


class FrameRotation(Transformation):
    """The 9 entries of a frame's world rotation matrix, row-major (entry (i, j) at 3 i + j)."""

    dim = 9

    def __init__(self, frame):
        self.frame = frame
        self.name = f"rotation({frame})"

    def needs(self, robot):
        robot.frame_id(self.frame)
        return Needs(frames={self.frame})

    def value(self, kin):
        return kin.rotation(self.frame).reshape(-1, 9)

    def jacobian_v(self, kin):
        R = kin.rotation(self.frame)
        W = kin.frame_jacobian_v(self.frame)[:, 3:, None, :]        # (N, 3, 1, nv): ω_k per axis
        Rc = R[:, :, :, None]                                       # (N, 3, 3, 1): row i, column c
        dR = np.stack([W[:, 1] * Rc[:, 2] - W[:, 2] * Rc[:, 1],     # (ω_k × R[:, c])_i
                       W[:, 2] * Rc[:, 0] - W[:, 0] * Rc[:, 2],
                       W[:, 0] * Rc[:, 1] - W[:, 1] * Rc[:, 0]], axis=1)
        return dR.reshape(R.shape[0], 9, -1)

    def vjp_v(self, kin, cotangent):
        """Σ_ic w_ic (ω_k × R_c)_i = ω_k · Σ_c R_c × w_c: one 3-vector per sample against the angular rows."""
        R = kin.rotation(self.frame)
        a = np.cross(R, cotangent.reshape(-1, 3, 3), axis=1).sum(axis=2)
        return np.einsum("ni,nik->nk", a, kin.frame_jacobian_v(self.frame)[:, 3:])


class RelativePosition(Transformation):
    """p_a − p_b in world axes, or R_bᵀ (p_a − p_b) with expressed_in='b'."""

    def __init__(self, frame_a, frame_b, expressed_in="world", rows=None):
        if expressed_in not in ("world", "b"):
            raise ValueError(f"expressed_in must be 'world' or 'b', got {expressed_in!r}")
        self.frame_a, self.frame_b, self.expressed_in = frame_a, frame_b, expressed_in
        self.rows = select_rows(rows, 3)
        self.dim = len(self.rows)
        self._rows = row_index(self.rows)
        self.name = f"relative({frame_a}-{frame_b})"

    def needs(self, robot):
        robot.frame_id(self.frame_a)
        robot.frame_id(self.frame_b)
        return Needs(frames={self.frame_a, self.frame_b})

    def value(self, kin):
        d = kin.position(self.frame_a) - kin.position(self.frame_b)
        if self.expressed_in == "b":
            d = np.einsum("nji,nj->ni", kin.rotation(self.frame_b), d)
        return d[:, self._rows]

    def jacobian_v(self, kin):
        a, b = self.frame_a, self.frame_b
        Ja, Jb = kin.frame_jacobian_v(a), kin.frame_jacobian_v(b)
        J = Ja[:, :3] - Jb[:, :3]
        if self.expressed_in == "b":
            d = kin.position(a) - kin.position(b)
            J = np.swapaxes(kin.rotation(b), 1, 2) @ (J + skew(d) @ Jb[:, 3:])
        return J[:, self._rows]


class FrameAxis(FrameRotation):
    """One column of a frame's world rotation (its x, y or z axis in world coordinates): (N, 3)."""

    dim = 3

    def __init__(self, frame, axis=2):
        super().__init__(frame)
        if axis not in (0, 1, 2):
            raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
        self.axis = axis
        self._cols = [axis, 3 + axis, 6 + axis]
        self.name = f"axis{axis}({frame})"

    def value(self, kin):
        return super().value(kin)[:, self._cols]

    def jacobian_v(self, kin):
        return super().jacobian_v(kin)[:, self._cols]

    def vjp_v(self, kin, cotangent):
        full = np.zeros((cotangent.shape[0], 9))
        full[:, self._cols] = cotangent
        return super().vjp_v(kin, full)
