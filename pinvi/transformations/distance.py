"""Relative distance space: distances from points on the robot to given objects (points or spheres).

d_ij = ‖p_i(x) − o_j‖ − r_j for robot points p_i (frame origins or offsets in frames) and objects (o_j, r_j);
∂d_ij/∂x = (p_i − o_j)ᵀ/‖p_i − o_j‖ · ∂p_i/∂x.
"""

import numpy as np

from pinvi.errors import check_finite
from pinvi.robot.kinematics import Needs
from pinvi.transformations.base import Transformation
from pinvi.transformations.frames import point_on_frame


class PointDistances(Transformation):
    """Distances from robot points to objects; output ordered point-major: (point i, object j) at i·M + j.

    points: frame names, or (frame, offset) pairs; centers: (M, 3); radii: (M,) (0 for points).
    """

    def __init__(self, points, centers, radii=None):
        self.points = [(p, None) if isinstance(p, str) else (p[0], np.asarray(p[1], float).reshape(3))
                       for p in points]
        self.centers = check_finite("centers", np.atleast_2d(np.asarray(centers, dtype=float)))
        if self.centers.shape[1] != 3:
            raise ValueError(f"centers must have shape (M, 3), got {self.centers.shape}")
        M = len(self.centers)
        self.radii = np.zeros(M) if radii is None else np.broadcast_to(np.asarray(radii, float), (M,)).copy()
        if np.any(self.radii < 0):
            raise ValueError("radii must be non-negative")
        self.dim = len(self.points) * M
        self.name = "distances"

    def needs(self, robot):
        for f, _ in self.points:
            robot.frame_id(f)
        return Needs(frames={f for f, _ in self.points})

    def _parts(self, kin):
        out = []
        for f, off in self.points:
            p, Jp = point_on_frame(kin, f, off)
            diff = p[:, None, :] - self.centers[None]                  # (N, M, 3)
            dist = np.linalg.norm(diff, axis=-1)
            if np.any(dist < 1e-12):
                raise ValueError(f"a robot point on {f!r} coincides with an object centre: distance not differentiable")
            out.append((dist, diff, Jp))
        return out

    def value(self, kin):
        return np.concatenate([dist - self.radii for dist, _, _ in self._parts(kin)], axis=1)

    def jacobian_v(self, kin):
        return np.concatenate([np.einsum("nmi,nik->nmk", diff / dist[..., None], Jp)
                               for dist, diff, Jp in self._parts(kin)], axis=1)
