"""Optimisation strategies for sharp, multimodal targets (planar4 and the like).

The plain loop of `pinvi.fit` (Adam on the reparameterised −ELBO gradient from random starts) is far off
on planar4 (−ELBO in the hundreds after 1 M evaluations). What this module adds, every target evaluation
counted by the caller through the returned `evaluations`:

* **Starts and climbs.** `normal_starts` gives scrambled Sobol points mapped through the normal quantile
  (a quasi-random sample of N(mean, diag(std²))); `climb` moves them uphill on log p̃ with Adam and a
  geometrically decaying step size (n · (steps + 1) evaluations); `select_starts` keeps the best ones,
  optionally at least a minimum distance apart and with a quota per group, e.g. per single-linkage
  cluster of the climbed points (`cluster_labels`), so that rare modes keep some components.
* **Natural-gradient mixture VI** (`fit_ngvi`): every Gaussian component k follows the
  improved Bayesian learning rule (iBLR, Lin, Schmidt & Khan 2020) on the mixture ELBO,

      Λ_k ← Λ_k + β G_k + (β²/2) G_k Λ_k⁻¹ G_k,     G_k = −E_qk[∇²(log p̃ − log q)],
      μ_k ← μ_k + β Λ_k⁻¹ E_qk[∇(log p̃ − log q)],

  with the expected Hessian from the gradients at the component's own samples by Stein's lemma,
  E_qk[∇² f] = E_qk[∇f (x − μ_k)ᵀ] Σ_k⁻¹ (`stein_hessian`), and the weights by mirror descent,
  log π_k ← log π_k − β_w (m_k − Σ_j π_j m_j), m_k = E_qk[log q − log p̃] (`weight_step`). The update
  is done in the component's whitened frame (`iblr_step`), where it is an eigenvalue map that keeps the
  precision positive definite for any step, optionally clipped (a trust region on each whitened
  eigen-direction). Samples per component can follow the weights (`allocate_samples`). Step sizes follow a
  schedule (`step_schedule`); the target's temperature may follow one too (annealing).
* **Component splitting** (`split_components`, `fit_ngvi(split_at=...)`): at given fractions of the
  budget every component is split in two along its largest-variance direction (mean and covariance of
  the pair preserved), so that a few hundred components converge fast and then refine into ~1000.
* **Re-seeding** (`reseed`): components whose weight fell below a threshold move to the batch samples
  with the largest log p̃ − log q (kept as an option: on planar4 it did not help, see scripts/planar4.py).

The fitted model is a `pinvi.mixtures.GaussianMixture`, so every metric and file format of pinvi applies.
"""

import sys
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import norm, qmc

from pinvi.adam import Adam
from pinvi.errors import NonFiniteError
from pinvi.mixtures import GaussianMixture

__all__ = ["normal_starts", "climb", "ClimbResult", "select_starts", "cluster_labels", "step_schedule", "allocate_samples",
           "stein_hessian", "iblr_step", "weight_step", "split_components", "reseed", "fit_ngvi", "NGVIResult",
           "NGVI_HISTORY_KEYS"]


# ---------------------------------------------------------------------------------------------- starts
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
    m = max(0, int(np.ceil(np.log2(n))))
    u = qmc.Sobol(D, scramble=True, seed=seed).random_base2(m)[:n]
    u = np.clip(u, 1e-12, 1 - 1e-12)
    return mean + norm.ppf(u) * std * scale


@dataclass
class ClimbResult:
    """Climbed points X (n, D), their log p̃ (n,) at the end, and the target evaluations spent."""
    X: np.ndarray
    log_p: np.ndarray
    evaluations: int


def climb(target, X, steps, lr=0.03, lr_final=3e-4):
    """Adam ascent on log p̃ from every row of X, step size decaying geometrically from lr to lr_final.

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


# ---------------------------------------------------------------------------------------------- pieces
def step_schedule(kind, start, final):
    """fraction in [0, 1] -> step size: 'constant' (start), 'geometric', 'cosine' or 'linear' start → final."""
    if not (start > 0 and final > 0):
        raise ValueError("step sizes must be positive")
    if kind == "constant":
        return lambda f: float(start)
    if kind == "geometric":
        return lambda f: float(start * (final / start) ** min(max(f, 0.0), 1.0))
    if kind == "cosine":
        return lambda f: float(final + (start - final) * 0.5 * (1 + np.cos(np.pi * min(max(f, 0.0), 1.0))))
    if kind == "linear":
        return lambda f: float(start + (final - start) * min(max(f, 0.0), 1.0))
    raise ValueError(f"unknown schedule kind {kind!r} (constant, geometric, cosine, linear)")


def allocate_samples(weights, total, minimum=2, share=0.5):
    """Samples per component (K,) ints: `minimum` each, the rest split (1 − share) evenly and share ∝ weight.

    The sum is at most `total` (floors); total must be at least K · minimum.
    """
    w = np.asarray(weights, dtype=float)
    K = w.size
    if w.ndim != 1 or K < 1 or np.any(~np.isfinite(w)) or np.any(w < 0) or not w.sum() > 0:
        raise ValueError("weights must be a 1-D array of non-negative numbers with a positive sum")
    if minimum < 1 or total < K * minimum:
        raise ValueError(f"total ({total}) must be at least K · minimum = {K} · {minimum}")
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"share must be in [0, 1], got {share}")
    w = w / w.sum()
    extra = int(total) - K * int(minimum)
    return int(minimum) + np.floor(extra * ((1.0 - share) / K + share * w) + 1e-9).astype(int)


def stein_hessian(h, eta, chol_inv, counts):
    """Per-component Stein estimates of E_qk[∇² f] from gradients h = ∇f at x = μ_k + L_k η.

    h, eta: (N, D), rows grouped by component (counts (K,) rows each, every count ≥ 2);
    chol_inv: (K, D, D) the L_k⁻¹. Returns (K, D, D) symmetric:
    sym( Σ_s (h_s − h̄_k) η_sᵀ / (S_k − 1) · L_k⁻¹ ), unbiased for E[∇f ηᵀ] L⁻¹ = E[∇² f] (Stein's lemma).
    """
    h = np.asarray(h, dtype=float)
    eta = np.asarray(eta, dtype=float)
    counts = np.asarray(counts, dtype=int)
    K = counts.size
    if h.shape != eta.shape or h.ndim != 2 or h.shape[0] != counts.sum():
        raise ValueError("h and eta must be (N, D) with N = sum(counts)")
    if np.any(counts < 2):
        raise ValueError("every component needs at least 2 samples for the centred Stein estimate")
    if chol_inv.shape != (K, h.shape[1], h.shape[1]):
        raise ValueError(f"chol_inv must have shape ({K}, D, D)")
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    comp = np.repeat(np.arange(K), counts)
    hbar = np.add.reduceat(h, starts, axis=0) / counts[:, None]
    C = np.add.reduceat(np.einsum("ni,nj->nij", h - hbar[comp], eta), starts, axis=0)
    A = (C / (counts - 1)[:, None, None]) @ chol_inv
    return 0.5 * (A + A.transpose(0, 2, 1))


def iblr_step(means, chol, grad_mean, hess, beta, max_step=None):
    """One iBLR step of every Gaussian component; returns (means, chol) new.

    grad_mean: (K, D) E_qk[∇f]; hess: (K, D, D) E_qk[∇²f] (symmetric), f = log p̃ − log q; beta: scalar or
    (K,). In the whitened frame of component k (x = μ + L z) G = −Lᵀ hess L = V diag(g) Vᵀ and the new
    precision is I + βG + (β²/2) G² = V diag(1 + βg + β²g²/2) Vᵀ ≥ I/2 (positive definite for any β);
    with max_step, βg is clipped to [−max_step, max_step] first. Σ_new = L V diag(1/λ) Vᵀ Lᵀ, and
    μ_new = μ + β Σ_new grad_mean.
    """
    means = np.asarray(means, dtype=float)
    chol = np.asarray(chol, dtype=float)
    K, D = means.shape
    beta = np.broadcast_to(np.asarray(beta, dtype=float), (K,))
    if np.any(~np.isfinite(beta)) or np.any(beta < 0):
        raise ValueError("beta must be non-negative")
    Gw = -(chol.transpose(0, 2, 1) @ hess @ chol)
    Gw = 0.5 * (Gw + Gw.transpose(0, 2, 1))
    g, V = np.linalg.eigh(Gw)
    bg = beta[:, None] * g
    if max_step is not None:
        bg = np.clip(bg, -max_step, max_step)
    lam = 1.0 + bg + 0.5 * bg * bg
    B = chol @ V                                              # Σ_new = B diag(1/λ) Bᵀ
    Sig = (B / lam[:, None, :]) @ B.transpose(0, 2, 1)
    Sig = 0.5 * (Sig + Sig.transpose(0, 2, 1))
    new_means = means + beta[:, None] * np.einsum("kij,kj->ki", Sig, grad_mean)
    new_chol = np.linalg.cholesky(Sig)
    return new_means, new_chol


def split_components(means, chol, log_w, which=None, offset=0.6):
    """Split components in two along the direction of their largest variance, moments preserved.

    Component k with largest eigenpair (s², v) of Σ_k becomes μ_k ± offset·s·v, each with covariance
    Σ_k − offset² s² v vᵀ and half the weight (the pair has the parent's mean and covariance).
    which: indices to split (default all). Returns (means, chol, log_w, parent) with the children of
    component which[i] at rows K + i (the first child stays at row which[i]); parent (K_new,) maps rows to
    the original component.
    """
    means = np.asarray(means, dtype=float)
    chol = np.asarray(chol, dtype=float)
    log_w = np.asarray(log_w, dtype=float)
    K, D = means.shape
    which = np.arange(K) if which is None else np.asarray(which, dtype=int)
    if not 0.0 < offset < 1.0:
        raise ValueError(f"offset must be in (0, 1), got {offset}")
    Sig = chol[which] @ chol[which].transpose(0, 2, 1)
    ev, V = np.linalg.eigh(Sig)
    s2, v = ev[:, -1], V[:, :, -1]
    d = offset * np.sqrt(s2)[:, None] * v
    Sig_c = Sig - (offset ** 2 * s2)[:, None, None] * np.einsum("ki,kj->kij", v, v)
    L_c = np.linalg.cholesky(0.5 * (Sig_c + Sig_c.transpose(0, 2, 1)))
    new_means = means.copy()
    new_chol = chol.copy()
    new_lw = log_w.copy()
    new_means[which] = means[which] + d
    new_chol[which] = L_c
    new_lw[which] = log_w[which] - np.log(2.0)
    parent = np.r_[np.arange(K), which]
    return (np.concatenate([new_means, means[which] - d]), np.concatenate([new_chol, L_c]),
            np.concatenate([new_lw, log_w[which] - np.log(2.0)]), parent)


def weight_step(log_w, m, beta):
    """Mirror descent on the weights: log π ← log π − β (m − Σ π m), normalised. Returns the new log π."""
    log_w = np.asarray(log_w, dtype=float)
    m = np.asarray(m, dtype=float)
    if log_w.shape != m.shape or log_w.ndim != 1:
        raise ValueError("log_w and m must be 1-D arrays of the same length")
    w = np.exp(log_w - np.max(log_w))
    w /= w.sum()
    new = log_w - beta * (m - w @ m)
    return new - (np.max(new) + np.log(np.sum(np.exp(new - np.max(new)))))


def reseed(means, chol, log_w, X, score, source, threshold, shrink=1.0):
    """Move components with weight < threshold / K to the rows of X with the largest score.

    source (N,): the component each row of X was drawn from (its covariance, times shrink, is copied);
    the moved component gets weight threshold / K (the others are scaled to make up the rest; requires
    threshold < 1). Returns (means, chol, log_w, moved indices), new arrays.
    """
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"threshold must be in (0, 1), got {threshold}")
    means, chol, log_w = means.copy(), chol.copy(), np.asarray(log_w, dtype=float).copy()
    K = len(means)
    w = np.exp(log_w - np.max(log_w))
    w /= w.sum()
    dead = np.flatnonzero(w < threshold / K)
    if len(dead) == 0 or len(dead) == K:
        return means, chol, log_w, dead[:0]
    best = np.argsort(-np.asarray(score, dtype=float), kind="stable")[:len(dead)]
    dead = dead[:len(best)]
    for d, i in zip(dead, best):
        means[d] = X[i]
        chol[d] = chol[source[i]] * np.sqrt(shrink)
    alive = np.setdiff1d(np.arange(K), dead)
    w_new = w.copy()
    w_new[dead] = threshold / K
    w_new[alive] *= (1.0 - len(dead) * threshold / K) / np.sum(w[alive])
    return means, chol, np.log(w_new), dead


# ---------------------------------------------------------------------------------------------- the fit
NGVI_HISTORY_KEYS = ("step", "neg_elbo", "evaluations", "seconds", "temperature", "beta")


@dataclass
class NGVIResult:
    """A natural-gradient fit: the mixture, its history (per step), evaluations spent, steps, seconds."""
    mixture: GaussianMixture
    history: dict
    evaluations: int
    steps: int
    seconds: float
    stopped: str = None
    info: dict = field(default_factory=dict)


def _check_int(name, v, low):
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < low:
        raise ValueError(f"{name} must be an int >= {low}, got {v!r}")


def fit_ngvi(target, mixture, *, budget, samples=4, min_samples=2, allocation=0.5, beta=0.15,
             beta_final=0.01, beta_schedule="cosine", beta_weights=0.1, weight_freeze=0.2, max_step=None,
             temperature=None, split_at=(), split_offset=0.6, reseed_every=0, reseed_threshold=0.05,
             reseed_shrink=1.0, seed=0, progress=True, progress_every=5.0, out=None, callback=None):
    """Fit the Gaussian `mixture` to `target` by natural-gradient VI within `budget` target evaluations.

    budget: evaluations this fit may spend (it stops before a step would exceed it); samples: mean samples
    per component and step (a step costs about K · samples evaluations); min_samples / allocation: see
    `allocate_samples`; beta, beta_final, beta_schedule: the components' iBLR step size over the
    budget (`step_schedule` of the fraction of the budget spent); beta_weights: the weights' step;
    weight_freeze: share of the budget with the weights fixed; max_step: clip of the whitened precision step (None: no clip); temperature: None or a callable
    fraction -> T (the target's temperature, log p̃ / T; 1 at the end); reseed_every (0: never),
    reseed_threshold, reseed_shrink: see `reseed`; seed: the noise. progress lines go to `out` (stderr).
    callback(step, mixture, info) is called after every step.

    The history's −ELBO is the in-loop estimate Σ π_k m_k against the untempered target (optimistic by
    a few hundredths, since the weights follow the same samples): use pinvi.metrics.neg_elbo for figures.
    split_at: fractions of the budget at which every component is split in two (`split_components`,
    offset split_offset), so that K doubles each time. The schedules run over the fraction of the budget.
    Returns NGVIResult; its `mixture` is the fitted GaussianMixture (a new object; `mixture` itself is
    updated in place too when no split changed its size).
    """
    if mixture.covariance_type != "full" or mixture.family != "gaussian":
        raise ValueError("fit_ngvi needs a full-covariance GaussianMixture")
    if int(target.dim) != mixture.dim:
        raise ValueError(f"target.dim = {target.dim} does not match the mixture's dimension {mixture.dim}")
    _check_int("budget", budget, 0)
    _check_int("min_samples", min_samples, 2)
    K, D = mixture.n_components, mixture.dim
    per_step = int(round(samples * K))
    if per_step < K * min_samples:
        raise ValueError(f"samples ({samples}) must be at least min_samples ({min_samples})")
    out = out or sys.stderr
    beta_of = step_schedule(beta_schedule, beta, beta_final)
    rng = np.random.default_rng(seed)
    steps = max(1, budget // per_step)                         # planned steps (for the progress lines)
    splits = sorted(float(f) for f in split_at)
    means, chol = mixture.means.copy(), mixture.chol.copy()
    log_w = mixture.log_weights.copy()
    history = {k: [] for k in NGVI_HISTORY_KEYS}
    evaluations, step, stopped = 0, 0, None
    t0 = time.perf_counter()
    last_print = t0
    T_prev = getattr(target, "temperature", 1.0)
    n_reseeded = 0
    info = {}
    try:
        while True:
            frac = evaluations / max(budget, 1)
            while splits and frac >= splits[0]:
                splits.pop(0)
                means, chol, log_w, _ = split_components(means, chol, log_w, offset=split_offset)
                K = len(means)
                per_step = int(round(samples * K))
                steps = step + max(1, (budget - evaluations) // per_step)
            counts = allocate_samples(np.exp(log_w), per_step, min_samples, allocation)
            N = int(counts.sum())
            if evaluations + N > budget:
                break
            T = float(temperature(frac)) if temperature is not None else 1.0
            if temperature is not None:
                target.temperature = T
            b = beta_of(frac)
            comp = np.repeat(np.arange(K), counts)
            starts = np.r_[0, np.cumsum(counts)[:-1]]
            eta = rng.standard_normal((N, D))
            X = means[comp] + np.einsum("nij,nj->ni", chol[comp], eta)
            log_p, grad_p = target.log_prob_and_grad(X)
            log_p, grad_p = np.asarray(log_p, dtype=float), np.asarray(grad_p, dtype=float)
            evaluations += N
            if not (np.all(np.isfinite(log_p)) and np.all(np.isfinite(grad_p))):
                raise NonFiniteError(f"the target returned non-finite values at step {step}")
            q = GaussianMixture(means, chol=chol, logits=log_w)
            log_q, grad_q = q.log_prob_and_grad(X)
            h = grad_p - grad_q
            m = np.add.reduceat(log_q - log_p, starts) / counts
            hbar = np.add.reduceat(h, starts, axis=0) / counts[:, None]
            hess = stein_hessian(h, eta, np.linalg.inv(chol), counts)
            new_means, new_chol = iblr_step(means, chol, hbar, hess, b, max_step=max_step)
            if not (np.all(np.isfinite(new_means)) and np.all(np.isfinite(new_chol))):
                raise NonFiniteError(f"the component update went non-finite at step {step}")
            means, chol = new_means, new_chol
            w = np.exp(log_w)
            neg_elbo_T = float(w @ m)                          # tempered: E[log q − log p̃ / T]
            if frac >= weight_freeze:
                log_w = weight_step(log_w, m, beta_weights)
                if reseed_every and step % reseed_every == 0 and frac < 0.8:
                    means, chol, log_w, moved = reseed(means, chol, log_w, X, log_p - log_q, comp,
                                                       reseed_threshold, reseed_shrink)
                    n_reseeded += len(moved)
            # −ELBO against the untempered target: log p̃ = T · tempered log p̃
            neg_elbo = float(w @ (np.add.reduceat(log_q - T * log_p, starts) / counts)) if T != 1.0 else neg_elbo_T
            elapsed = time.perf_counter() - t0
            for key, v in zip(NGVI_HISTORY_KEYS, (step, neg_elbo, evaluations, elapsed, T, b)):
                history[key].append(v)
            info = {"X": X, "log_p": log_p, "log_q": log_q, "component": comp, "counts": counts,
                    "values": m, "reseeded": n_reseeded}
            step += 1
            if callback is not None:
                callback(step, GaussianMixture(means, chol=chol, logits=log_w), info)
            if progress and time.perf_counter() - last_print >= progress_every:
                last_print = time.perf_counter()
                print(f"ngvi step {step:6d}/{steps}  -ELBO {neg_elbo:10.4f}  T {T:6.3g}  beta {b:.4f}  "
                      f"evals {evaluations:9d}  {elapsed:7.1f} s", file=out, flush=True)
    except NonFiniteError as exc:
        stopped = f"stopped at step {step}: {exc}; the parameters of the step before are kept"
        print(f"pinvi fit_ngvi: {stopped}", file=out)
    finally:
        if temperature is not None:
            target.temperature = T_prev
    fitted = GaussianMixture(means, chol=chol, logits=log_w, metadata=getattr(mixture, "metadata", None))
    if fitted.n_components == mixture.n_components:
        mixture.set_params(fitted.params)
    return NGVIResult(fitted, history, evaluations, step, time.perf_counter() - t0, stopped,
                      {"reseeded": n_reseeded, **info})
