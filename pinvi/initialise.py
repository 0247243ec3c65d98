"""Initial mixtures: component means spread over a box, isotropic covariances.

`initial_mixture(problem, K, family, seed)` draws K means uniformly in the problem's box (scrambled Sobol
points, so that they cover it evenly) with Cholesky factors scale·I, scale = a fraction of the box width.
Optionally each mean first climbs log p̃ by a few Adam steps on its gradient (`climb` steps): this costs
K · climb target evaluations, which the caller must count (returned as `evaluations`).
"""

import numpy as np
from scipy.stats import qmc

from pinvi.adam import Adam
from pinvi.mixtures import BananaMixture, GaussianMixture


def box_points(lower, upper, n, seed):
    """n scrambled Sobol points in the box [lower, upper] (finite)."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) and np.all(upper > lower)):
        raise ValueError("the initialisation box must be finite with upper > lower")
    m = max(0, int(np.ceil(np.log2(max(n, 1)))))
    u = qmc.Sobol(len(lower), scramble=True, seed=seed).random_base2(m)[:n]
    return lower + u * (upper - lower)


def climb(target, X, steps, lr=0.05):
    """Gradient ascent on log p̃ from the rows of X (Adam, per point); returns the moved points."""
    X = np.array(X, dtype=float)
    opt = Adam(lr=lr)
    params = {"x": X}
    for _ in range(steps):
        _, g = target.log_prob_and_grad(params["x"])
        opt.step(params, {"x": -g})
    return params["x"]


def initial_mixture(problem, n_components, family="gaussian", seed=0, scale=0.1, climb_steps=0, lr=0.05):
    """(mixture, evaluations) with K means in the problem's box; see the module docstring."""
    if not isinstance(n_components, (int, np.integer)) or n_components < 1:
        raise ValueError(f"the number of components must be a positive integer, got {n_components!r}")
    if family not in ("gaussian", "banana"):
        raise ValueError(f"family must be 'gaussian' or 'banana', got {family!r}")
    lo, hi = problem.lower, problem.upper
    means = box_points(lo, hi, n_components, seed)
    evaluations = 0
    if climb_steps:
        means = climb(problem.target, means, climb_steps, lr)
        evaluations = n_components * climb_steps
    D = len(lo)
    chol = np.broadcast_to(np.diag(scale * (hi - lo)), (n_components, D, D)).copy()
    cls = GaussianMixture if family == "gaussian" else BananaMixture
    return cls(means, chol=chol), evaluations
