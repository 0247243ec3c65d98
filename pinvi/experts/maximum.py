"""Best of several experts: log p(u) = max_g log p_g(u) (planar4's goals); the gradient is the attaining one's.

Not a normalised density (nor smooth where two experts tie); it is the benchmark's definition.
"""

import numpy as np

from pinvi.experts.base import Expert


class BestOf(Expert):
    """max over experts of the same input dimension; param_grad keys are prefixed `g<i>.`."""

    def __init__(self, experts):
        experts = list(experts)
        if not experts:
            raise ValueError("BestOf needs at least one expert")
        dims = {e.dim for e in experts}
        if len(dims) != 1:
            raise ValueError(f"BestOf experts must share one input dimension, got {sorted(dims)}")
        super().__init__(dims.pop())
        self.experts = experts

    @property
    def params(self):
        return {f"g{i}.{k}": v for i, e in enumerate(self.experts) for k, v in e.params.items()}

    def _all(self, U):
        out = [e.log_prob_and_grad(U) for e in self.experts]
        lp = np.stack([v for v, _ in out], axis=1)
        return lp, np.argmax(lp, axis=1), out

    def log_prob(self, U):
        U = self._rows(U)
        return np.max(np.stack([e.log_prob(U) for e in self.experts], axis=1), axis=1)

    def log_prob_and_grad(self, U):
        U = self._rows(U)
        lp, best, out = self._all(U)
        grads = np.stack([g for _, g in out], axis=1)
        n = np.arange(U.shape[0])
        return lp[n, best], grads[n, best]

    def param_grad(self, U):
        U = self._rows(U)
        _, best, _ = self._all(U)
        res = {}
        for i, e in enumerate(self.experts):
            mask = (best == i).astype(float)
            for k, g in e.param_grad(U).items():
                res[f"g{i}.{k}"] = g * mask.reshape((-1,) + (1,) * (g.ndim - 1))
        return res
