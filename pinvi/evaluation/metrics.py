"""Evaluation metrics, exactly as /work/shared/benchmarks.md defines them.

* ``grid_points``, ``grid_metrics``: BC, OVL, Rényi D½ and the paper's 2(1 − BC) on the grid of cell
  midpoints of a box (line2d: 512 × 512 on [−π, π]²).
* ``defensive_is``, ``defensive_is_seeds``: the same by defensive importance sampling restricted to a box
  (panda7), in log space so that p̃ ≈ exp(−40000) does not underflow.
* the −ELBO from fresh samples is the objective's own estimate: `pinvi.inference.objectives.neg_elbo`.
* ``planar4_modes``: modes found and mass per goal.
* ``success_mask``, ``success_rate``, ``success_rates``, ``mahalanobis_radius``, ``normal_cdf_margin``,
  ``rotation_angle_radius``: success of samples.
* ``spread``: per-coordinate standard deviation of (successful) samples.
* ``gaussian_overlap``, ``log_gaussian_overlap``: a_kl = ∫ q_k q_l dx = N(μ_k | μ_l, Σ_k + Σ_l).
* ``gaussian_bhattacharyya``: closed-form BC of two Gaussians (for checks).

A "log density" argument may be a callable ``f(X) -> (N,)`` or an object with ``log_prob(X)``; a
distribution ``q`` is an object with ``sample(n, rng) -> (n, D)`` and ``log_prob(X) -> (n,)``.
Log values may be −inf (zero density) but not NaN or +inf (NonFiniteError).
"""

import warnings

import numpy as np
from scipy.special import logsumexp
from scipy.stats import chi2, norm
from scipy.stats.qmc import Sobol

from pinvi.errors import NonFiniteError, check_finite
from pinvi.linalg import solve_lower

LOG_2PI = float(np.log(2.0 * np.pi))


# ---------------------------------------------------------------------------------------------- helpers
def _logpdf(f, name):
    if hasattr(f, "log_prob"):
        return f.log_prob
    if callable(f):
        return f
    raise ValueError(f"{name} must be a callable X -> log density or have a log_prob method")


def _check_log(name, a, n=None):
    """Log-density values: a float array, −inf allowed, NaN and +inf not."""
    a = np.asarray(a, dtype=float)
    if n is not None and a.shape != (n,):
        raise ValueError(f"{name} must return shape ({n},), got {a.shape}")
    bad = np.isnan(a) | (a == np.inf)
    if np.any(bad):
        idx = np.argwhere(bad)
        raise NonFiniteError(f"{name} has {len(idx)} NaN or +inf entries (first at index {tuple(idx[0])})")
    return a


def _eval_chunks(f, X, name, chunk):
    out = np.empty(len(X))
    for s in range(0, len(X), chunk):
        out[s:s + chunk] = _check_log(name, f(X[s:s + chunk]), len(X[s:s + chunk]))
    return out


def _lse(a):
    """log Σ exp(a) over all entries (scipy): −inf for an empty or all −inf array."""
    a = np.asarray(a, dtype=float).reshape(-1)
    return float(logsumexp(a)) if a.size else -np.inf


def _box(lo, hi, name="box"):
    lo = check_finite(f"{name} lo", np.atleast_1d(np.asarray(lo, dtype=float)))
    hi = check_finite(f"{name} hi", np.atleast_1d(np.asarray(hi, dtype=float)))
    if lo.ndim != 1 or lo.shape != hi.shape:
        raise ValueError(f"{name}: lo and hi must be vectors of the same length, got {lo.shape} and {hi.shape}")
    if np.any(hi <= lo):
        raise ValueError(f"{name}: every hi must exceed lo")
    return lo, hi


def _chunk(chunk):
    chunk = int(chunk)
    if chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk}")
    return chunk


def _rng(rng):
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(rng)


def _divergences(log_bc):
    bc = float(np.exp(log_bc))
    return {"bc": bc, "log_bc": float(log_bc), "d_half": float(-2.0 * log_bc), "paper_d": 2.0 * (1.0 - bc)}


# ---------------------------------------------------------------------------------------------- grid metrics
def grid_points(lo, hi, n=512):
    """The n^D cell midpoints of the box [lo, hi] (D = len(lo)), as an (n^D, D) array, and the cell volume.

    Ordering: ``np.meshgrid(..., indexing="ij")`` flattened (the last coordinate varies fastest), so values
    reshape to (n,) * D with axis d along coordinate d. For line2d: ``grid_points([-pi, -pi], [pi, pi])``.
    """
    lo, hi = _box(lo, hi)
    n = int(n)
    if n < 1:
        raise ValueError(f"n must be a positive integer, got {n}")
    h = (hi - lo) / n
    axes = [lo[d] + h[d] * (np.arange(n) + 0.5) for d in range(len(lo))]
    mesh = np.meshgrid(*axes, indexing="ij")
    X = np.stack([m.reshape(-1) for m in mesh], axis=1)
    return X, float(np.prod(h))


def grid_metrics(log_p, log_q, lo=None, hi=None, n=512, chunk=65536):
    """BC, OVL, Rényi D½ and 2(1 − BC) between p̃ and q normalised over a grid.

    ``log_p`` and ``log_q`` are either arrays of log values on the same grid points (any shape, same size;
    then lo, hi, n are unused) or log densities (callable / ``log_prob``) evaluated on
    ``grid_points(lo, hi, n)`` in chunks of ``chunk`` points. Unnormalised values are fine.

    With p_i = p̃_i / Σ_j p̃_j and q_i likewise (log-sum-exp):
    BC = Σ √(p_i q_i), OVL = Σ min(p_i, q_i), D½ = −2 log BC, paper_d = 2(1 − BC).
    Returns dict: bc, log_bc, ovl, d_half, paper_d, n_points.
    """
    arrays = [not (callable(f) or hasattr(f, "log_prob")) for f in (log_p, log_q)]
    X = None
    if not all(arrays):
        if lo is None or hi is None:
            raise ValueError("lo and hi are needed when log_p or log_q is a density to evaluate")
        X, _ = grid_points(lo, hi, n)
    chunk = _chunk(chunk)
    vals = []
    for f, is_array, name in zip((log_p, log_q), arrays, ("log_p", "log_q")):
        if is_array:
            vals.append(_check_log(name, f).reshape(-1))
        else:
            vals.append(_eval_chunks(_logpdf(f, name), X, name, chunk))
    lp, lq = vals
    if lp.shape != lq.shape:
        raise ValueError(f"log_p and log_q must have the same number of values, got {lp.size} and {lq.size}")
    zp, zq = _lse(lp), _lse(lq)
    if zp == -np.inf:
        raise ValueError("log_p is −inf at every grid point")
    if zq == -np.inf:
        raise ValueError("log_q is −inf at every grid point")
    lp = lp - zp
    lq = lq - zq
    out = _divergences(_lse(0.5 * (lp + lq)))
    out["ovl"] = float(np.exp(_lse(np.minimum(lp, lq))))
    out["n_points"] = int(lp.size)
    return out


# ---------------------------------------------------------------------------------------------- defensive IS
def defensive_is(log_target, q, lo, hi, n=2 ** 20, seed=0, chunk=65536):
    """BC (and OVL) between p̃ and q restricted to the box B = [lo, hi], by defensive importance sampling.

    Points: n_u = n // 2 scrambled Sobol points uniform in B (density u = 1/vol B; drawn in successive
    chunks of one ``Sobol(D, scramble=True)`` engine) and n − n_u samples of q (``q.sample`` in chunks of
    ``chunk``); q samples outside B are dropped. Every kept point gets weight w = 1/r, r = ½u + ½q(x).
    Then, in log space (log-sum-exp):

        S_p = Σ w p̃,  S_q = Σ w q,   BC = Σ w √(p̃ q) / √(S_p S_q)
        OVL = Σ w min(p̃ / S_p, q / S_q)

    (S_p / n estimates ∫_B p̃ = Z_p and S_q / n estimates q(B); OVL is thus ∫_B min(p, q_B) with p̃ and
    q both normalised over B by the same estimates as BC uses, consistent with the BC formula.)
    ``seed`` (int or SeedSequence) is split into two independent streams, for the Sobol scrambling and for q.

    Returns dict: bc, log_bc, d_half (−2 log BC), paper_d (2(1 − BC)), ovl, log_zp (log of the estimate of
    ∫_B p̃), log_q_box (log of the estimate of q(B)), ess_p (effective sample size of the weights w p̃),
    n_uniform, n_q, n_q_inside, n_points.
    """
    lo, hi = _box(lo, hi, "B")
    D = len(lo)
    n = int(n)
    if n < 2:
        raise ValueError(f"n must be at least 2, got {n}")
    chunk = _chunk(chunk)
    f_p = _logpdf(log_target, "log_target")
    if not (hasattr(q, "sample") and hasattr(q, "log_prob")):
        raise ValueError("q must have sample(n, rng) and log_prob(X)")
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    ss_sobol, ss_q = ss.spawn(2)
    log_u = -float(np.sum(np.log(hi - lo)))
    n_u = n // 2
    n_q = n - n_u

    lps, lqs = [], []
    engine = Sobol(D, scramble=True, seed=np.random.default_rng(ss_sobol))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*balance properties of Sobol.*")
        for s in range(0, n_u, chunk):
            m = min(chunk, n_u - s)
            X = lo + (hi - lo) * engine.random(m)
            lps.append(_check_log("log_target", f_p(X), m))
            lqs.append(_check_log("q.log_prob", q.log_prob(X), m))
    rng_q = np.random.default_rng(ss_q)
    n_inside = 0
    for s in range(0, n_q, chunk):
        m = min(chunk, n_q - s)
        X = np.asarray(q.sample(m, rng_q), dtype=float)
        if X.shape != (m, D):
            raise ValueError(f"q.sample({m}, rng) must return shape ({m}, {D}), got {X.shape}")
        X = check_finite("q.sample", X)
        X = X[np.all((X >= lo) & (X <= hi), axis=1)]
        n_inside += len(X)
        if len(X):
            lps.append(_check_log("log_target", f_p(X), len(X)))
            lqs.append(_check_log("q.log_prob", q.log_prob(X), len(X)))
    lp = np.concatenate(lps)
    lq = np.concatenate(lqs)
    log_w = -(np.logaddexp(log_u, lq) - np.log(2.0))       # w = 1 / (½u + ½q)

    log_sp = _lse(log_w + lp)
    log_sq = _lse(log_w + lq)
    if log_sp == -np.inf:
        raise ValueError("log_target is −inf at every point in the box")
    log_bc = _lse(log_w + 0.5 * (lp + lq)) - 0.5 * (log_sp + log_sq)
    out = _divergences(log_bc)
    out["ovl"] = float(np.exp(_lse(log_w + np.minimum(lp - log_sp, lq - log_sq))))
    out["log_zp"] = float(log_sp - np.log(n))
    out["log_q_box"] = float(log_sq - np.log(n))
    out["ess_p"] = float(np.exp(2.0 * log_sp - _lse(2.0 * (log_w + lp))))
    out.update(n_uniform=n_u, n_q=n_q, n_q_inside=n_inside, n_points=int(len(lp)))
    return out


def defensive_is_seeds(log_target, q, lo, hi, seeds=(0, 1, 2, 3), n=2 ** 20, chunk=65536):
    """``defensive_is`` for each seed; mean and standard deviation (ddof = 1; 0 for one seed) of each metric.

    Returns dict with, for key in (bc, paper_d, d_half, ovl, log_zp): ``<key>_mean``, ``<key>_std``,
    ``<key>_values`` (array over seeds), plus ``runs`` (the list of per-seed dicts) and ``seeds``.
    """
    seeds = list(seeds)
    if not seeds:
        raise ValueError("seeds must not be empty")
    runs = [defensive_is(log_target, q, lo, hi, n=n, seed=s, chunk=chunk) for s in seeds]
    out = {"runs": runs, "seeds": seeds}
    for key in ("bc", "paper_d", "d_half", "ovl", "log_zp"):
        vals = np.array([r[key] for r in runs])
        out[f"{key}_values"] = vals
        out[f"{key}_mean"] = float(np.mean(vals))
        out[f"{key}_std"] = float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0
    return out


# ---------------------------------------------------------------------------------------------- planar4
PLANAR4_GOALS = np.array([[7.0, 0.0], [-7.0, 0.0], [0.0, 7.0], [0.0, -7.0]])


def planar4_modes(means, weights, end_effector, log_target, goals=PLANAR4_GOALS, radius=0.05,
                  min_log_p=-7.0, gap=0.4):
    """Modes found per goal and mass per goal (benchmarks.md, planar4).

    Modes: for goal g, the candidates are the components k with ‖e(μ_k) − g‖ ≤ radius and
    log p̃(μ_k) > min_log_p; their first joint angles μ_k[0] (not wrapped) are sorted and split into
    clusters wherever two consecutive sorted angles differ by more than ``gap``; the mode count of g is the
    number of clusters (0 without candidates). A component can be a candidate of several goals only if
    the goals are within 2·radius of each other.

    Mass (weights normalised to sum 1):
    * ``masses[g]``: the weights of *all* components, each assigned to the goal nearest (Euclidean) to its
      mean's end-effector (ties: the first goal); the masses sum to 1.
    * ``masses_found[g]``: the weights of the candidate components of g only (those that count as modes);
      ``unassigned`` = 1 − Σ masses_found (when no component is a candidate of two goals).

    ``end_effector``: callable (K, D) -> (K, 2); ``log_target``: callable or object with ``log_prob``.
    Returns dict: counts (int array per goal), total (int), masses, masses_found (arrays per goal),
    unassigned (float), cluster_angles and cluster_masses (per goal, arrays over its clusters: mean first
    joint angle and summed normalised weight), candidates (per goal, the component indices).
    """
    means = check_finite("means", np.asarray(means, dtype=float))
    if means.ndim != 2:
        raise ValueError(f"means must have shape (K, D), got {means.shape}")
    K = len(means)
    w = check_finite("weights", np.asarray(weights, dtype=float))
    if w.shape != (K,) or np.any(w < 0) or not np.sum(w) > 0:
        raise ValueError(f"weights must be {K} non-negative numbers with a positive sum")
    w = w / np.sum(w)
    goals = check_finite("goals", np.asarray(goals, dtype=float))
    if goals.ndim != 2:
        raise ValueError(f"goals must have shape (G, d), got {goals.shape}")
    E = check_finite("end_effector(means)", np.asarray(end_effector(means), dtype=float))
    if E.shape != (K, goals.shape[1]):
        raise ValueError(f"end_effector must return shape ({K}, {goals.shape[1]}), got {E.shape}")
    lp = _check_log("log_target(means)", _logpdf(log_target, "log_target")(means), K)

    dist = np.linalg.norm(E[:, None, :] - goals[None, :, :], axis=2)      # (K, G)
    nearest = np.argmin(dist, axis=1)
    G = len(goals)
    counts = np.zeros(G, dtype=int)
    masses = np.array([np.sum(w[nearest == g]) for g in range(G)])
    masses_found = np.zeros(G)
    cluster_angles, cluster_masses, candidates = [], [], []
    for g in range(G):
        idx = np.flatnonzero((dist[:, g] <= radius) & (lp > min_log_p))
        candidates.append(idx)
        masses_found[g] = np.sum(w[idx])
        if len(idx) == 0:
            cluster_angles.append(np.zeros(0))
            cluster_masses.append(np.zeros(0))
            continue
        order = idx[np.argsort(means[idx, 0], kind="stable")]
        ang = means[order, 0]
        labels = np.concatenate([[0], np.cumsum(np.diff(ang) > gap)])
        nc = int(labels[-1]) + 1
        counts[g] = nc
        cluster_angles.append(np.array([np.mean(ang[labels == c]) for c in range(nc)]))
        cluster_masses.append(np.array([np.sum(w[order[labels == c]]) for c in range(nc)]))
    return {
        "counts": counts, "total": int(np.sum(counts)), "masses": masses, "masses_found": masses_found,
        "unassigned": float(max(0.0, 1.0 - np.sum(masses_found))), "cluster_angles": cluster_angles,
        "cluster_masses": cluster_masses, "candidates": candidates,
    }


# ---------------------------------------------------------------------------------------------- success
def mahalanobis_radius(d, level=0.99):
    """√χ²_{d, level}: 2.58 for d = 1, 3.03 for d = 2, 3.37 for d = 3 at level 0.99 (array d allowed)."""
    d = np.asarray(d, dtype=float)
    if np.any(d < 1) or not 0 < level < 1:
        raise ValueError("d must be ≥ 1 and level in (0, 1)")
    r = np.sqrt(chi2.ppf(level, d))
    return float(r) if r.ndim == 0 else r


def normal_cdf_margin(min_cdf=0.01):
    """How many σ beyond its bound a normal-CDF factor Φ(·) may be while Φ ≥ min_cdf: −Φ⁻¹(min_cdf) (2.33)."""
    if not 0 < min_cdf < 1:
        raise ValueError("min_cdf must be in (0, 1)")
    return float(-norm.ppf(min_cdf))


def rotation_angle_radius(sigma, level=0.99):
    """Success radius of the rotation angle for a Gaussian with std σ on a rotation's 9 entries:
    √χ²_{3, level} · σ/√2 (3.37 σ/√2 at 0.99)."""
    return mahalanobis_radius(3, level) * float(sigma) / np.sqrt(2.0)


def _success_arrays(per_expert):
    if isinstance(per_expert, dict):
        names = list(per_expert)
        arrs = [np.asarray(per_expert[k]) for k in names]
    else:
        arrs = [np.asarray(a) for a in per_expert]
        names = list(range(len(arrs)))
    if not arrs:
        raise ValueError("per_expert must hold at least one success array")
    n = arrs[0].shape
    for k, a in zip(names, arrs):
        if a.dtype != bool or a.ndim != 1 or a.shape != n:
            raise ValueError(f"success array {k!r} must be a boolean (N,) array like the first, got "
                             f"{a.dtype} {a.shape}")
    if n[0] == 0:
        raise ValueError("success arrays are empty")
    return names, arrs


def success_mask(per_expert):
    """Per-sample success: the AND over experts. ``per_expert``: dict name -> (N,) bool, a list of them,
    or an (M, N) boolean array."""
    _, arrs = _success_arrays(per_expert)
    return np.logical_and.reduce(arrs)


def success_rate(per_expert):
    """The overall success rate: the share of samples that succeed for every expert."""
    return float(np.mean(success_mask(per_expert)))


def success_rates(per_expert):
    """dict: each expert's own rate (keyed by name, or index for a list) and ``"all"``: the overall rate."""
    names, arrs = _success_arrays(per_expert)
    out = {k: float(np.mean(a)) for k, a in zip(names, arrs)}
    out["all"] = float(np.mean(np.logical_and.reduce(arrs)))
    return out


# ---------------------------------------------------------------------------------------------- spread
def spread(samples, success=None, subset=None, ddof=1):
    """Per-coordinate standard deviation of the (successful) samples, its mean over coordinates and over
    ``subset`` (coordinate indices).

    ``success``: optional (N,) boolean mask of the samples to use. With fewer than ddof + 1 samples the
    stds are NaN (no warning). Returns dict: per_coordinate (D,), mean, subset_mean (None without a
    subset), n (samples used).
    """
    X = np.asarray(samples, dtype=float)
    if X.ndim != 2:
        raise ValueError(f"samples must have shape (N, D), got {X.shape}")
    X = check_finite("samples", X)
    if success is not None:
        success = np.asarray(success)
        if success.dtype != bool or success.shape != (len(X),):
            raise ValueError(f"success must be a boolean array of shape ({len(X)},)")
        X = X[success]
    if len(X) > ddof:
        per = np.std(X, axis=0, ddof=ddof)
    else:
        per = np.full(X.shape[1], np.nan)
    sub = None
    if subset is not None:
        subset = np.asarray(subset, dtype=int).reshape(-1)
        if subset.size == 0 or np.any(subset < -X.shape[1]) or np.any(subset >= X.shape[1]):
            raise ValueError(f"subset must hold coordinate indices in [0, {X.shape[1]})")
        sub = float(np.mean(per[subset]))
    return {"per_coordinate": per, "mean": float(np.mean(per)), "subset_mean": sub, "n": int(len(X))}


# ---------------------------------------------------------------------------------------------- Gaussians
def _covs(means, covs, chols):
    means = check_finite("means", np.asarray(means, dtype=float))
    if means.ndim != 2:
        raise ValueError(f"means must have shape (K, D), got {means.shape}")
    K, D = means.shape
    if (covs is None) == (chols is None):
        raise ValueError("give exactly one of covs and chols")
    if chols is not None:
        L = check_finite("chols", np.asarray(chols, dtype=float))
        if L.shape != (K, D, D):
            raise ValueError(f"chols must have shape ({K}, {D}, {D}), got {L.shape}")
        C = L @ np.swapaxes(L, 1, 2)
    else:
        C = check_finite("covs", np.asarray(covs, dtype=float))
        if C.shape != (K, D, D):
            raise ValueError(f"covs must have shape ({K}, {D}, {D}), got {C.shape}")
    return means, C


def log_gaussian_overlap(means, covs=None, *, chols=None):
    """log a_kl, a_kl = ∫ N(x | μ_k, Σ_k) N(x | μ_l, Σ_l) dx = N(μ_k | μ_l, Σ_k + Σ_l), as a (K, K) array.

    Give the covariances ``covs`` (K, D, D) or lower Cholesky factors ``chols`` (Σ = L Lᵀ). Symmetric.
    """
    means, C = _covs(means, covs, chols)
    K, D = means.shape
    out = np.empty((K, K))
    for k in range(K):
        S = C[k] + C[k:]                                          # (K − k, D, D)
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError as e:
            raise ValueError(f"Σ_{k} + Σ_l is not positive definite for some l ≥ {k}: check covs/chols") from e
        diff = (means[k] - means[k:])[..., None]                  # (K − k, D, 1)
        z = solve_lower(L, diff)[..., 0]
        logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)
        row = -0.5 * np.sum(z * z, axis=1) - 0.5 * logdet - 0.5 * D * LOG_2PI
        out[k, k:] = row
        out[k:, k] = row
    return out


def gaussian_overlap(means, covs=None, *, chols=None):
    """a_kl = N(μ_k | μ_l, Σ_k + Σ_l) as a (K, K) array (see ``log_gaussian_overlap``)."""
    return np.exp(log_gaussian_overlap(means, covs, chols=chols))


def gaussian_bhattacharyya(mean1, cov1, mean2, cov2):
    """Closed-form Bhattacharyya coefficient ∫ √(N(x|μ1,Σ1) N(x|μ2,Σ2)) dx = exp(−D_B), with
    D_B = ⅛ Δᵀ Σ⁻¹ Δ + ½ log(det Σ / √(det Σ1 det Σ2)), Σ = (Σ1 + Σ2)/2, Δ = μ1 − μ2."""
    m1, m2 = np.atleast_1d(np.asarray(mean1, float)), np.atleast_1d(np.asarray(mean2, float))
    S1, S2 = np.atleast_2d(np.asarray(cov1, float)), np.atleast_2d(np.asarray(cov2, float))
    S = 0.5 * (S1 + S2)
    d = m1 - m2
    _, ld = np.linalg.slogdet(S)
    _, ld1 = np.linalg.slogdet(S1)
    _, ld2 = np.linalg.slogdet(S2)
    db = 0.125 * d @ np.linalg.solve(S, d) + 0.5 * (ld - 0.5 * (ld1 + ld2))
    return float(np.exp(-db))
