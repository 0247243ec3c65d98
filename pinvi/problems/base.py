"""What a benchmark problem is: a robot, a target, a finite box, the success checks of the benchmarks, the tested
recipe, and the figures a fit is reported with (`Problem.evaluate`).

Success of a sample (benchmarks.md): every Gaussian expert's residual within the Mahalanobis radius
√χ²_{d,0.99} (a rotation Gaussian with std σ: rotation angle ≤ 3.37 σ/√2), and every normal-CDF factor
Φ(·) ≥ 0.01, i.e. at most 2.326 σ beyond its bound.
"""

from dataclasses import dataclass, field

import numpy as np

from pinvi.evaluation import metrics
from pinvi.experts import SoftBox
from pinvi.inference.objectives import neg_elbo
from pinvi.target import Term
from pinvi.transformations.joints import JointCoordinates

__all__ = ["CDF_MARGIN", "radius", "gaussian_check", "rotation_check", "box_check", "soft_box_term", "Problem",
           "unmet_objectives"]

CDF_MARGIN = metrics.normal_cdf_margin(0.01)          # 2.326: Φ(z) ≥ 0.01  ⇔  z ≥ −2.326


def radius(d):
    """√χ²_{d, 0.99}: 2.58 (d = 1), 3.03 (d = 2), 3.37 (d = 3)."""
    return metrics.mahalanobis_radius(d, 0.99)


def gaussian_check(mean, std):
    """Isotropic Gaussian success: ‖u − m‖/σ ≤ √χ²_{d,0.99}."""
    mean = np.asarray(mean, float)
    r = radius(mean.size)
    return lambda u: np.linalg.norm((u - mean) / std, axis=1) <= r


def rotation_check(std):
    """Rotation Gaussian on 9 entries (target I): angle ≤ 3.37 σ/√2 (3 degrees of freedom)."""
    limit = metrics.rotation_angle_radius(std, 0.99)

    def check(u):
        tr = u[:, 0] + u[:, 4] + u[:, 8]
        return np.arccos(np.clip((tr - 1) / 2, -1, 1)) <= limit
    return check


def box_check(lower, upper, std):
    """Soft box success: no coordinate more than 2.326 σ beyond its bound."""
    return lambda u: np.all(((upper - u) / std >= -CDF_MARGIN) & ((u - lower) / std >= -CDF_MARGIN), axis=1)


def soft_box_term(robot, std=0.05, joints=None):
    """The joint-limit term (soft box on the 1-DoF joints, σ = std) and its success check."""
    jc = JointCoordinates(joints)
    idx = jc.indices(robot)
    lo, hi = robot.lower[idx], robot.upper[idx]
    return Term(jc, SoftBox(lo, hi, std), name="joint_limits"), box_check(lo, hi, std)


def unmet_objectives(per_expert):
    """The names of the checks that no sample passes (an objective nobody meets: unreachable, or a fit that
    missed it), from {name: (N,) bool}."""
    return sorted(k for k, v in per_expert.items() if len(v) and not np.any(v))


@dataclass
class Problem:
    """A named benchmark problem: robot, target, finite box, success checks, its recipe and its figures.

    checks: term name -> predicate on that term's output u; recipe: the tested `pinvi.inference.Recipe`
    (None: `pinvi.inference.recipes.auto_recipe`); figures: optional function (problem, model, X, ok, rng) -> dict
    of the problem's own figures, added to `evaluate`'s.
    """

    name: str
    robot: object
    target: object
    lower: np.ndarray
    upper: np.ndarray
    checks: dict = field(default_factory=dict)
    description: str = ""
    info: dict = field(default_factory=dict)
    recipe: object = None
    figures: object = None

    @property
    def dim(self):
        return self.robot.nv

    def success(self, X, terms=None):
        """(all checks pass (N,), {term: (N,) bool}) for a batch of chart points."""
        out = self.target.evaluate_terms(X, grad=False)
        per = {name: check(out[name][0]) for name, check in self.checks.items() if terms is None or name in terms}
        ok = np.all(np.stack(list(per.values())), axis=0) if per else np.ones(len(X), bool)
        return ok, per

    def evaluate(self, model, seed=0, n=10000):
        """The benchmark figures of a fitted mixture from n fresh samples (seeded by `seed`): −ELBO ± stderr and
        entropy against the untempered target, success rate (and per check), spread of the successful samples
        (per-joint std, mean over the 1-DoF joints), the checks no sample meets, and the problem's own figures."""
        rng = np.random.default_rng([int(np.sum(seed)), 1])
        T = self.target.temperature
        self.target.temperature = 1.0
        try:
            ne = neg_elbo(model, self.target, n=n, rng=rng)
            X = model.sample(n, rng)
            ok, per = self.success(X)
            sp = metrics.spread(X, ok)
            joints = self.robot.actuated
            out = {"neg_elbo": ne.value, "neg_elbo_stderr": ne.stderr, "entropy": ne.entropy, "n_eval": n,
                   "success_rate": float(ok.mean()), "success_per_expert": {k: float(v.mean()) for k, v in per.items()},
                   "spread": float(np.mean(sp["per_coordinate"][joints])) if ok.sum() > 1 else float("nan"),
                   "unmet": unmet_objectives(per)}
            if self.figures is not None:
                out.update(self.figures(self, model, X, ok, rng))
        finally:
            self.target.temperature = T
        return out
