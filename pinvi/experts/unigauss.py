"""Uni-Gauss expert (Hinton 1999): a task that holds with probability π.

    p(u) = π p_task(u) + (1 − π) p_wide(u),   log p = logaddexp(log π + log p_task, log(1 − π) + log p_wide)

The "uniform" part is a wide expert of the same family (flat but with a gradient), whose width the
caller may widen or narrow during optimisation (`ug.wide.std = 1.0` for a Gaussian wide part).
"""

import numpy as np

from pinvi.experts.base import Expert, Param
from pinvi.experts.gaussian import Gaussian


class UniGauss(Expert):
    """log(π p(u) + (1 − π) p_wide(u)) for an expert p and a wide expert p_wide of the same dimension.

    expert: the task's expert; weight π ∈ (0, 1) (scalar, or (N,) per sample); wide: an Expert, or a
    positive number s when `expert` is a Gaussian, meaning `Gaussian(mean=expert.mean, std=s)` (a copy
    of the mean: when the task's mean changes, assign both `ug.expert.mean` and `ug.wide.mean`).
    Change the wide width with `ug.wide.std = s` (or `ug.set(**{"wide.std": s})`).

    d log p/du = r ∇log p_task + (1 − r) ∇log p_wide with r = π p_task / p, the task's responsibility.
    param_grad names: `weight` (N,), then the inner experts' names prefixed `expert.` and `wide.`
    (e.g. `expert.mean`, `expert.std`, `wide.mean`, `wide.std`), scaled by r and 1 − r.
    """

    weight = Param()

    def __init__(self, expert, weight, wide):
        if not isinstance(expert, Expert):
            raise ValueError(f"expert must be an Expert, got {type(expert).__name__}")
        if not isinstance(wide, Expert):
            if not isinstance(expert, Gaussian):
                raise ValueError("wide must be an Expert (a number is accepted only when expert is a Gaussian)")
            wide = Gaussian(mean=expert.mean, std=wide)
        if wide.dim != expert.dim:
            raise ValueError(f"wide has dimension {wide.dim} but expert has dimension {expert.dim}")
        super().__init__(expert.dim)
        self.expert = expert
        self.wide = wide
        self._declare("weight", ())
        self.set(weight=weight)

    def _validate(self, name, a):
        if np.any(~((a > 0) & (a < 1))):
            raise ValueError(f"weight must be in (0, 1), got values in [{np.min(a)}, {np.max(a)}]")
        return a

    @property
    def params(self):
        out = dict(self._p)
        for prefix, e in (("expert", self.expert), ("wide", self.wide)):
            out.update({f"{prefix}.{k}": v for k, v in e.params.items()})
        return out

    def set(self, **params):
        """Assign `weight` and/or dotted inner parameters such as `expert.mean` or `wide.std`; return self."""
        inner = {"expert": {}, "wide": {}}
        own = {}
        for k, v in params.items():
            prefix, dot, rest = k.partition(".")
            if dot and prefix in inner:
                inner[prefix][rest] = v
            else:
                own[k] = v
        if own:
            super().set(**own)
        for prefix, kw in inner.items():
            if kw:
                getattr(self, prefix).set(**kw)
        return self

    def _mix(self, lp, lw):
        """(log p, r, 1 − r) from the two parts' log-densities."""
        pi = self.weight
        a, b = np.log(pi) + lp, np.log1p(-pi) + lw
        total = np.logaddexp(a, b)
        return total, np.exp(a - total), np.exp(b - total)

    def log_prob(self, U):
        U = self._rows(U)
        return self._mix(self.expert.log_prob(U), self.wide.log_prob(U))[0]

    def log_prob_and_grad(self, U):
        U = self._rows(U)
        lp, gp = self.expert.log_prob_and_grad(U)
        lw, gw = self.wide.log_prob_and_grad(U)
        total, r, rw = self._mix(lp, lw)
        return total, r[:, None] * gp + rw[:, None] * gw

    def param_grad(self, U):
        U = self._rows(U)
        lp, lw = self.expert.log_prob(U), self.wide.log_prob(U)
        total, r, rw = self._mix(lp, lw)
        # d/dπ log(π p + (1 − π) p_w) = (p − p_w)/(π p + (1 − π) p_w)
        out = {"weight": np.exp(lp - total) - np.exp(lw - total)}
        for prefix, e, resp in (("expert", self.expert, r), ("wide", self.wide, rw)):
            for k, g in e.param_grad(U).items():
                out[f"{prefix}.{k}"] = resp.reshape((-1,) + (1,) * (g.ndim - 1)) * g
        return out
