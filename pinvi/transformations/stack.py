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

    def evaluate(self, kin, jacobian=True):
        out = [t.evaluate(kin) for t in self.parts]
        return np.concatenate([v for v, _ in out], axis=1), np.concatenate([j for _, j in out], axis=1)
