"""Centre of mass, alone or relative to a frame or to the midpoint of several frames (world axes).

T(x) = c(x) − (1/F) Σ_f p_f(x), with Jacobian J_com − (1/F) Σ_f J_lin,f; rows select e.g. (x, y).
"""

import numpy as np

from pinvi.kinematics import Needs
from pinvi.transformations.base import Transformation, select_rows


class CenterOfMass(Transformation):
    def __init__(self, relative_to=(), rows=None):
        self.relative_to = [relative_to] if isinstance(relative_to, str) else list(relative_to)
        self.rows = select_rows(rows, 3)
        self.dim = len(self.rows)
        self.name = "com" + (f"-mid({','.join(self.relative_to)})" if self.relative_to else "")

    def needs(self, robot):
        for f in self.relative_to:
            robot.frame_id(f)
        return Needs(frames=set(self.relative_to), com=True)

    def evaluate(self, kin, jacobian=True):
        c, J = kin.com(), kin.com_jacobian()
        if self.relative_to:
            F = len(self.relative_to)
            c = c - sum(kin.position(f) for f in self.relative_to) / F
            J = J - sum(kin.frame_jacobian(f)[:, :3] for f in self.relative_to) / F
        return c[:, self.rows], J[:, self.rows]
