"""Starting mixtures from a box, from p̃ itself (EM), or from climbed quasi-random starts.

* `box_points(lower, upper, n, seed)`: n scrambled Sobol points in a box (every Sobol set of pinvi comes from here);
  `box_mixture`: K means at such points with covariances (scale · width)², optionally climbed (`climb`).
* `em_mixture`: for low-dimensional problems (D ≲ 3), p̃ at `n_points` Sobol points of the box (importance weights
  ∝ p̃, the points being uniform) and a K-component Gaussian mixture fitted to the weighted points by EM
  (`weighted_em`, seeded by weighted k-means++). The point spacing (vol / n_points)^(1/D) must be below p̃'s
  narrowest width.
* Climbed starts for sharp multimodal targets (planar4): `normal_starts` (Sobol through the normal quantile: a
  quasi-random sample of N(mean, diag(std²))), `climb` (Adam ascent on log p̃ with a geometric step decay),
  `select_starts` (the best ones, with a quota per single-linkage cluster, `cluster_labels`, so that rare modes
  keep components), and `climbed_mixture` (all of it).

Each returns (mixture, evaluations) with every target evaluation counted. Robot targets start from
`pinvi.inference.seeding` instead (projected starts with Laplace covariances).
"""

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp
from scipy.stats import norm, qmc

from pinvi.distributions import BananaMixture, ConditionalGaussianMixture, GaussianMixture
from pinvi.inference.adam import Adam
from pinvi.linalg import solve_lower
from pinvi.tasks import normalisation_of

__all__ = ["box_points", "box_mixture", "climb", "ClimbResult", "normal_starts", "select_starts", "cluster_labels",
           "climbed_mixture", "weighted_em", "em_mixture", "family_class", "conditional_box_mixture"]


def family_class(family):
    """GaussianMixture or BananaMixture for 'gaussian' / 'banana' (ValueError otherwise)."""
    if family not in ("gaussian", "banana"):
        raise ValueError(f"family must be 'gaussian' or 'banana', got {family!r}")
    return GaussianMixture if family == "gaussian" else BananaMixture


def check_components(K):
    if isinstance(K, (bool, np.bool_)) or not isinstance(K, (int, np.integer)) or K < 1:
        raise ValueError(f"the number of components must be a positive integer, got {K!r}")
    return int(K)


def box_points(lower, upper, n, seed):
    """n scrambled Sobol points in the box [lower, upper] (finite, upper ≥ lower)."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) and np.all(upper >= lower)):
        raise ValueError("the box must be finite with upper >= lower")
    m = max(0, int(np.ceil(np.log2(max(int(n), 1)))))
    u = qmc.Sobol(len(lower), scramble=True, seed=seed).random_base2(m)[:int(n)]
    return lower + u * (upper - lower)


def box_mixture(target, lower, upper, n_components, family="gaussian", seed=0, scale=0.1, climb_steps=0,
                lr=0.05):
    """(mixture, evaluations): K means at Sobol points of the box, factors scale · diag(upper − lower); with
    climb_steps > 0 each mean first climbs log p̃ by that many Adam steps of size lr (K · (climb_steps + 1)
    evaluations)."""
    K = check_components(n_components)
    cls = family_class(family)
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    if not np.all(hi > lo):
        raise ValueError("the initialisation box needs upper > lower")
    means = box_points(lo, hi, K, seed)
    evaluations = 0
    if climb_steps:
        c = climb(target, means, int(climb_steps), lr=lr, lr_final=lr)
        means, evaluations = c.X, c.evaluations
    D = len(lo)
    chol = np.broadcast_to(np.diag(scale * (hi - lo)), (K, D, D)).copy()
    return cls(means, chol=chol), evaluations


def climb(target, X, steps, lr=0.03, lr_final=3e-4):
    """Adam ascent on log p̃ from every row of X, step size decaying geometrically from lr to lr_final
    (lr_final = lr: a constant step).

    Each step costs one evaluation (value and gradient) per point; the returned log_p are the values of a
    last value-only evaluation, counted too: evaluations = n · (steps + 1).
    """
    X = np.array(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != int(target.dim):
        raise ValueError(f"X must have shape (n, {target.dim}), got {X.shape}")
    if isinstance(steps, (bool, np.bool_)) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be a non-negative int, got {steps!r}")
    if not (lr > 0 and lr_final > 0):
        raise ValueError("lr and lr_final must be positive")
    opt = Adam(lr=1.0)
    params = {"x": X}
    for i in range(steps):
        _, g = target.log_prob_and_grad(params["x"])
        rate = lr * (lr_final / lr) ** (i / max(steps - 1, 1))
        opt.step(params, {"x": -np.asarray(g, dtype=float)}, lr_scale=rate)
    log_p = np.asarray(target.log_prob(params["x"]), dtype=float)
    return ClimbResult(params["x"], log_p, len(X) * (steps + 1))


@dataclass
class ClimbResult:
    """Climbed points X (n, D), their log p̃ (n,) at the end, and the target evaluations spent."""
    X: np.ndarray
    log_p: np.ndarray
    evaluations: int


def normal_starts(n, std, seed=0, mean=None, scale=1.0):
    """n quasi-random points of N(mean, diag((scale·std)²)): scrambled Sobol through the normal quantile.

    std: (D,) positive; mean: (D,) (default 0); returns (n, D).
    """
    std = np.asarray(std, dtype=float)
    if std.ndim != 1 or std.size < 1 or not np.all(np.isfinite(std)) or np.any(std <= 0):
        raise ValueError("std must be a 1-D array of positive numbers")
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be positive, got {scale}")
    D = std.size
    mean = np.zeros(D) if mean is None else np.asarray(mean, dtype=float)
    if mean.shape != (D,):
        raise ValueError(f"mean must have shape ({D},), got {mean.shape}")
    u = box_points(np.zeros(D), np.ones(D), n, seed)
    u = np.clip(u, 1e-12, 1 - 1e-12)
    return mean + norm.ppf(u) * std * scale


def select_starts(X, log_p, k, min_distance=0.0, groups=None, min_per_group=0):
    """Indices of k rows of X: by decreasing log_p, skipping rows closer than min_distance (Euclidean) to
    one already taken; with `groups` (labels (n,), −1 = no group), first up to `min_per_group` best rows
    of every group (groups with the best rows first).

    If fewer than k rows pass the distance rule, the best skipped rows fill up the selection.
    Returns an int array of k distinct indices (all of them, ordered by log_p, if k ≥ n).
    """
    X = np.asarray(X, dtype=float)
    log_p = np.asarray(log_p, dtype=float)
    n = len(X)
    if log_p.shape != (n,):
        raise ValueError(f"log_p must have shape ({n},), got {log_p.shape}")
    if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive int, got {k!r}")
    score = np.where(np.isfinite(log_p), log_p, -np.inf)
    order = np.argsort(-score, kind="stable")
    if k >= n:
        return order
    chosen = []
    taken = np.zeros(n, bool)

    def far(i):
        if min_distance <= 0 or not chosen:
            return True
        return np.min(np.linalg.norm(X[chosen] - X[i], axis=1)) >= min_distance

    if groups is not None:
        groups = np.asarray(groups)
        if groups.shape != (n,):
            raise ValueError(f"groups must have shape ({n},), got {groups.shape}")
        seen = []
        for i in order:
            if groups[i] >= 0 and groups[i] not in seen:
                seen.append(groups[i])
        for g in seen:
            members = [i for i in order if groups[i] == g]
            got = 0
            for i in members:
                if got >= min_per_group or len(chosen) >= k:
                    break
                if far(i):
                    chosen.append(i)
                    taken[i] = True
                    got += 1
    for i in order:
        if len(chosen) >= k:
            break
        if not taken[i] and far(i):
            chosen.append(i)
            taken[i] = True
    for i in order:                      # fill up if the distance rule left too few
        if len(chosen) >= k:
            break
        if not taken[i]:
            chosen.append(i)
            taken[i] = True
    chosen = np.array(chosen, dtype=int)
    return chosen[np.argsort(-score[chosen], kind="stable")]


def cluster_labels(X, threshold, mask=None):
    """Single-linkage clusters of the rows of X (Euclidean, merge distance < threshold): labels (n,) ≥ 0.

    Rows outside `mask` (bool (n,)) get label −1 and take no part. Labels are numbered from 0 in order
    of first appearance.
    """
    X = np.asarray(X, dtype=float)
    n = len(X)
    mask = np.ones(n, bool) if mask is None else np.asarray(mask, dtype=bool)
    if mask.shape != (n,):
        raise ValueError(f"mask must have shape ({n},), got {mask.shape}")
    if not threshold > 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    labels = np.full(n, -1, dtype=int)
    idx = np.flatnonzero(mask)
    if len(idx) == 1:
        labels[idx] = 0
    elif len(idx) > 1:
        from scipy.cluster.hierarchy import fcluster, linkage
        raw = fcluster(linkage(X[idx], "single"), threshold, "distance")
        _, first, inv = np.unique(raw, return_index=True, return_inverse=True)
        rank = np.argsort(np.argsort(first))
        labels[idx] = rank[inv]
    return labels



def climbed_mixture(target, n_components, std, seed=0, mean=None, starts=1024, climb_steps=150, lr=0.03,
                    lr_final=3e-4, s0=1e-3, good_within=12.0, cluster_distance=0.8, per_cluster=4):
    """(mixture, evaluations): `starts` normal starts (std, mean) climbed by `climb`; the K best become the means
    of Gaussians with factors s0 · I and equal weights, every single-linkage cluster (distance cluster_distance)
    of the climbed points within good_within nats of the best keeping at least per_cluster of them."""
    K = check_components(n_components)
    X0 = normal_starts(int(starts), std, seed=seed, mean=mean)
    cl = climb(target, X0, int(climb_steps), lr=lr, lr_final=lr_final)
    good = cl.log_p >= np.max(cl.log_p) - good_within
    groups = cluster_labels(cl.X, cluster_distance, mask=good)
    idx = select_starts(cl.X, cl.log_p, K, groups=groups, min_per_group=per_cluster)
    D = X0.shape[1]
    return GaussianMixture(cl.X[idx], chol=np.broadcast_to(s0 * np.eye(D), (len(idx), D, D)).copy()), cl.evaluations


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
        Z = np.swapaxes(solve_lower(L, np.swapaxes(X[None] - mu[:, None, :], 1, 2)), 1, 2)    # (K, N, D)
        ll = -0.5 * np.sum(Z * Z, axis=2) - np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)[:, None] \
            + np.log(pi)[:, None]                                               # (K, N), up to a constant
        lse = logsumexp(ll, axis=0)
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
    return family_class(family)(mu, chol=np.linalg.cholesky(C), weights=pi), int(n_points)


def conditional_box_mixture(lower, upper, n_components, sampler, seed=0, scale=0.1, gate="softmax", dy=None):
    """A starting model: component offsets c_k at scrambled Sobol points of the box [lower, upper] (the same
    as `box_mixture`), W_k = 0, L_k = scale · diag(upper − lower), uniform gates
    (softmax: zero slopes; gaussian: gate means at Sobol points of the task box centre ± scale of the sampler's
    normalisation, gate factors half of it); the task normalisation from the sampler."""
    check_components(n_components)
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    shift, yscale = normalisation_of(sampler, dy)
    dy = len(shift)
    c = box_points(lo, hi, n_components, seed)
    D = len(lo)
    chol = np.broadcast_to(np.diag(scale * (hi - lo)), (n_components, D, D)).copy()
    kw = {}
    if gate == "gaussian":
        u = box_points(np.zeros(dy), np.ones(dy), n_components, seed + 1)
        kw = dict(gate_means=shift + yscale * (2 * u - 1),
                  gate_chol=np.broadcast_to(np.diag(0.5 * yscale), (n_components, dy, dy)).copy())
    return ConditionalGaussianMixture(c, W=np.zeros((n_components, D, dy)), chol=chol, gate=gate,
                                      y_shift=shift, y_scale=yscale, **kw)
