"""Stack: several transformations concatenated, T(x) = (T_1(x), …, T_M(x)), so one expert can couple them."""

import numpy as np

from pinvi.transformations.base import Transformation


class Stack(Transformation):
    def __init__(self, *transformations):
        if len(transformations) == 1 and isinstance(transformations[0], (list, tuple)):
            transformations = tuple(transformations[0])
        if not transformations:
            raise ValueError("Stack needs at least one transformation")
        self.parts = list(transformations)
        self.name = "stack(" + ", ".join(t.name for t in self.parts) + ")"

    def needs(self, robot):
        needs = self.parts[0].needs(robot)
        for t in self.parts[1:]:
            needs = needs | t.needs(robot)
        self.dim = sum(t.dim for t in self.parts)
        return needs

    def value(self, kin):
        return np.concatenate([t.value(kin) for t in self.parts], axis=1)

    def jacobian_v(self, kin):
        return np.concatenate([t.jacobian_v(kin) for t in self.parts], axis=1)

    def evaluate(self, kin, jacobian=True):
        out = [t.evaluate(kin, jacobian) for t in self.parts]
        J = np.concatenate([j for _, j in out], axis=1) if jacobian else None
        return np.concatenate([v for v, _ in out], axis=1), J

    def pullback(self, kin, cotangent, jacobian=None):
        if jacobian is not None:
            return super().pullback(kin, cotangent, jacobian)
        splits = np.cumsum([t.dim for t in self.parts])[:-1]
        parts = [t.pullback(kin, w) for t, w in zip(self.parts, np.split(cotangent, splits, axis=1))]
        if all(space == "v" for _, space in parts):
            return sum(g for g, _ in parts), "v"
        return sum(kin.tangent.apply(g) if space == "v" else g for g, space in parts), "x"
