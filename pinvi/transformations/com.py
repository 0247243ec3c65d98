"""Centre of mass, alone or relative to a frame or to the midpoint of several frames (world axes).

T(x) = c(x) − (1/F) Σ_f p_f(x), with Jacobian J_com − (1/F) Σ_f J_lin,f; rows select e.g. (x, y).
"""

from pinvi.robot.kinematics import Needs
from pinvi.transformations.base import Transformation, row_index, select_rows


class CenterOfMass(Transformation):
    def __init__(self, relative_to=(), rows=None):
        self.relative_to = [relative_to] if isinstance(relative_to, str) else list(relative_to)
        self.rows = select_rows(rows, 3)
        self.dim = len(self.rows)
        self._rows = row_index(self.rows)
        self.name = "com" + (f"-mid({','.join(self.relative_to)})" if self.relative_to else "")

    def needs(self, robot):
        for f in self.relative_to:
            robot.frame_id(f)
        return Needs(frames=set(self.relative_to), com=True)

    def value(self, kin):
        c = kin.com()
        if self.relative_to:
            c = c - sum(kin.position(f) for f in self.relative_to) / len(self.relative_to)
        return c[:, self._rows]

    def jacobian_v(self, kin):
        J = kin.com_jacobian_v()
        if self.relative_to:
            J = J - sum(kin.frame_jacobian_v(f)[:, :3] for f in self.relative_to) / len(self.relative_to)
        return J[:, self._rows]
