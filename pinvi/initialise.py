"""Initial mixtures: component means spread over a box, isotropic covariances.

`initial_mixture(problem, K, family, seed)` draws K means uniformly in the problem's box (scrambled Sobol
points, so that they cover it evenly) with Cholesky factors scale·I, scale = a fraction of the box width.
Optionally each mean first climbs log p̃ by a few Adam steps on its gradient (`climb` steps): this costs
K · climb target evaluations, which the caller must count (returned as `evaluations`).

`method="em"` instead fits the initial mixture to p̃ itself, for low-dimensional problems: p̃ is evaluated
at `n_points` scrambled Sobol points of the box (importance weights ∝ p̃, since the points are uniform) and
a K-component Gaussian mixture is fitted to the weighted points by EM (`weighted_em`, seeded by weighted
k-means++); its weights, means and covariances start the fit (bananas start unbent, κ = 0). This costs
`n_points` evaluations of log p̃ (returned as `evaluations`). The box must resolve p̃: the point spacing
(vol / n_points)^(1/D) must be below p̃'s narrowest width, so it is meant for D ≲ 3.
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


def initial_mixture(problem, n_components, family="gaussian", seed=0, scale=0.1, climb_steps=0, lr=0.05,
                    method="box", n_points=2 ** 16):
    """(mixture, evaluations) with K means in the problem's box; see the module docstring.

    method: "box" (Sobol means, isotropic covariances; optionally climbed) or "em" (EM on p̃ at `n_points`
    Sobol points of the box; `scale`, `climb_steps` and `lr` are then unused).
    """
    if not isinstance(n_components, (int, np.integer)) or n_components < 1:
        raise ValueError(f"the number of components must be a positive integer, got {n_components!r}")
    if family not in ("gaussian", "banana"):
        raise ValueError(f"family must be 'gaussian' or 'banana', got {family!r}")
    if method not in ("box", "em"):
        raise ValueError(f"method must be 'box' or 'em', got {method!r}")
    lo, hi = problem.lower, problem.upper
    if method == "em":
        return em_mixture(problem.target, lo, hi, n_components, family, seed=seed, n_points=n_points)
    means = box_points(lo, hi, n_components, seed)
    evaluations = 0
    if climb_steps:
        means = climb(problem.target, means, climb_steps, lr)
        evaluations = n_components * climb_steps
    D = len(lo)
    chol = np.broadcast_to(np.diag(scale * (hi - lo)), (n_components, D, D)).copy()
    cls = GaussianMixture if family == "gaussian" else BananaMixture
    return cls(means, chol=chol), evaluations


def _kmeans_pp(X, w, K, rng):
    """K weighted k-means++ centres among the rows of X (weights w summing to 1)."""
    centres = [X[rng.choice(len(X), p=w)]]
    d2 = np.sum((X - centres[0]) ** 2, axis=1)
    for _ in range(1, K):
        pr = w * d2
        total = pr.sum()
        centres.append(X[rng.choice(len(X), p=pr / total)] if total > 0 else X[rng.choice(len(X), p=w)])
        d2 = np.minimum(d2, np.sum((X - centres[-1]) ** 2, axis=1))
    return np.array(centres)


def weighted_em(X, weights, n_components, seed=0, iters=100, tol=1e-6, reg=1e-8, kmeans_iters=20):
    """A Gaussian mixture fitted by EM to the points X (N, D) with non-negative weights (N,).

    Start: weighted k-means++ centres (seeded), `kmeans_iters` weighted k-means iterations, cluster weights
    and covariances. Then EM until the weighted mean log-likelihood improves by less than `tol` or `iters`
    iterations. `reg` (scalar or (D,)) is added to every covariance's diagonal. A component that loses all
    weight keeps its previous parameters. Returns (weights (K,), means (K, D), covariances (K, D, D)).
    """
    X = np.asarray(X, dtype=float)
    w = np.asarray(weights, dtype=float)
    if X.ndim != 2 or w.shape != (len(X),) or not np.all(np.isfinite(X)) or not np.all(np.isfinite(w)) \
            or np.any(w < 0) or not w.sum() > 0:
        raise ValueError("X must be (N, D) and weights (N,) finite, non-negative, not all zero")
    K = int(n_components)
    w = w / w.sum()
    N, D = X.shape
    R = np.broadcast_to(np.asarray(reg, dtype=float), (D,)) * np.eye(D)
    rng = np.random.default_rng(seed)
    mu = _kmeans_pp(X, w, K, rng)
    for _ in range(kmeans_iters):
        lab = np.argmin(np.sum((X[:, None, :] - mu[None]) ** 2, axis=2), axis=1)
        for k in range(K):
            m = lab == k
            if w[m].sum() > 0:
                mu[k] = w[m] @ X[m] / w[m].sum()
    lab = np.argmin(np.sum((X[:, None, :] - mu[None]) ** 2, axis=2), axis=1)
    d = X - w @ X
    glob = (w[:, None] * d).T @ d
    C = np.empty((K, D, D))
    pi = np.empty(K)
    for k in range(K):
        m = lab == k
        pi[k] = w[m].sum()
        if pi[k] > 0:
            d = X[m] - mu[k]
            C[k] = (w[m, None] * d).T @ d / pi[k] + R
        else:
            C[k] = glob / K + R
    pi = np.maximum(pi, 1e-12)
    pi /= pi.sum()
    last = -np.inf
    for _ in range(iters):
        L = np.linalg.cholesky(C)
        Linv = np.linalg.inv(L)
        Z = (X[None] - mu[:, None, :]) @ np.swapaxes(Linv, 1, 2)                # (K, N, D)
        ll = -0.5 * np.sum(Z * Z, axis=2) - np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)[:, None] \
            + np.log(pi)[:, None]                                               # (K, N), up to a constant
        mx = ll.max(axis=0)
        lse = mx + np.log(np.sum(np.exp(ll - mx), axis=0))
        value = float(w @ lse)
        Rk = np.exp(ll - lse) * w                                               # (K, N) weighted responsibilities
        Nk = Rk.sum(axis=1)
        ok = Nk > 1e-300
        pi = np.where(ok, Nk, 1e-300) / Nk.sum()
        mu_new = Rk @ X / np.where(ok, Nk, 1.0)[:, None]
        mu = np.where(ok[:, None], mu_new, mu)
        d = X[None] - mu[:, None, :]                                            # (K, N, D)
        C_new = np.swapaxes(Rk[:, :, None] * d, 1, 2) @ d / np.where(ok, Nk, 1.0)[:, None, None] + R
        C = np.where(ok[:, None, None], C_new, C)
        if value - last < tol:
            break
        last = value
    return pi, mu, C


def em_mixture(target, lower, upper, n_components, family="gaussian", seed=0, n_points=2 ** 16,
               min_log_weight=-25.0, **em_options):
    """(mixture, evaluations): EM on p̃ at n_points Sobol points of the box (see the module docstring).

    Points with log p̃ below its maximum + min_log_weight are dropped before EM (they carry no weight);
    the covariance regularisation is (1e-3 · box width)² per coordinate unless `reg` is given.
    """
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    X = box_points(lo, hi, int(n_points), seed)
    lp = np.asarray(target.log_prob(X), dtype=float)
    good = np.isfinite(lp)
    if not np.any(good):
        raise ValueError("log p̃ is not finite at any initialisation point")
    keep = good & (lp >= lp[good].max() + min_log_weight)
    em_options.setdefault("reg", (1e-3 * (hi - lo)) ** 2)
    pi, mu, C = weighted_em(X[keep], np.exp(lp[keep] - lp[keep].max()), n_components, seed=seed, **em_options)
    cls = GaussianMixture if family == "gaussian" else BananaMixture
    return cls(mu, chol=np.linalg.cholesky(C), weights=pi), int(n_points)
