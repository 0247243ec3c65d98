"""A starting mixture of experts q(x | y) for a conditional robot problem: projected anchors and their linear
response to the task parameter.

`seed_conditional(problem, K, seed)` returns `(model, evaluations)`:

1. **Anchors.** n_candidates (default 2K) pairs (y_i, x⁰_i): y_i scrambled Sobol points of the task box (a
   `BoxSampler`; other samplers: draws), x⁰_i the Sobol starts of `pinvi.seeding.candidates`.
2. **Projection.** Each x⁰_i climbs log p̃(x | y_i) − ½ (x − x⁰_i)ᵀ P (x − x⁰_i) by the Levenberg–Marquardt
   steps of `pinvi.seeding.project`, every row at its own task parameter; the first K rows that pass the
   problem's checks are kept (then the rest by log p̃), as in `pinvi.seeding.seed_mixture`.
3. **Linear response.** Around an anchor, the mode of the Laplace approximation moves with y as
       dx*/dy = Λ⁻¹ ∂²log p̃/∂x∂y,      Λ = H + diag(1/s²)
   (implicit function theorem on ∇_x log p̃ = 0; Λ the Gauss–Newton precision of `pinvi.seeding.
   laplace_precision`, whose prior term makes the response the minimum-norm one along the null space).
   The mixed derivative is the central difference in y of the target's analytic gradient ∇_x log p̃ (2·dy
   evaluations per anchor). Component k: W_k = dx*/dy, c_k = x_k − W_k y_k, L_k L_kᵀ = cov_factor · Λ⁻¹.
4. **Gates.** Component k is responsible near its anchor: softmax gates with scores
   −‖ỹ − ỹ_k‖² / (2 w²) (ỹ the model's normalised task parameter, w = gate_width; the quadratic term is
   common to all k and drops out, leaving the affine scores ỹ_kᵀ ỹ / w² − ‖ỹ_k‖² / (2 w²)), or Gaussian
   gates N(ỹ | ỹ_k, w² I).

Evaluations: one = log p̃ and its gradient (term Jacobians) at one (x, y); all are counted and returned.
"""

import time
from dataclasses import replace

import numpy as np
from scipy.stats import qmc

from pinvi.conditional import BoxSampler, FixedTask, draw_tasks, normalisation_of
from pinvi.mixtures.conditional import ConditionalGaussianMixture
from pinvi.seeding import box_scale, candidates, laplace_precision, project

__all__ = ["anchors", "task_response", "seed_conditional"]


def anchors(sampler, n, seed=0, dy=None):
    """n task parameters spread over p(y): scrambled Sobol points of a `BoxSampler`'s box, else n draws."""
    if isinstance(sampler, BoxSampler):
        m = max(0, int(np.ceil(np.log2(max(int(n), 1)))))
        u = qmc.Sobol(sampler.dim, scramble=True, seed=seed + 7).random_base2(m)[:int(n)]
        return sampler.lower + u * (sampler.upper - sampler.lower)
    return draw_tasks(sampler, int(n), np.random.default_rng([seed, 7]), dy)


def task_response(target, X, Y, precision, rel_step=1e-4, scale=None):
    """dx*/dy = Λ⁻¹ ∂²log p̃/∂x∂y (N, D, dy) at rows (X, Y), Λ = precision (N, D, D), the mixed derivative by
    central differences in y (step rel_step · scale per coordinate, scale default max(1, |y|)) of the analytic
    gradient. Costs 2·dy·N evaluations."""
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    N, dy = Y.shape
    h = rel_step * (np.maximum(1.0, np.abs(Y)) if scale is None else np.broadcast_to(scale, Y.shape))
    G = np.empty((N, X.shape[1], dy))
    for j in range(dy):
        Yp, Ym = Y.copy(), Y.copy()
        Yp[:, j] += h[:, j]
        Ym[:, j] -= h[:, j]
        gp = target.log_prob_and_grad(X, y=Yp)[1]
        gm = target.log_prob_and_grad(X, y=Ym)[1]
        G[:, :, j] = (gp - gm) / (2 * h[:, j:j + 1])
    return np.linalg.solve(precision, G)


def seed_conditional(problem, n_components, seed=0, *, n_candidates=None, iters=10, gate="softmax",
                     gate_width=0.5, prior_scale=0.3, cov_scale=0.25, cov_factor=0.5, start_box=None, shrink=1.0,
                     base_width=0.4, edge_z=3.0, edge_margin=0.1, return_info=False):
    """(model, evaluations) for a `pinvi.problems_conditional.ConditionalProblem` (target with task_dim,
    sampler, lower/upper, checks check(u, Y)); see the module docstring.

    n_candidates, iters, start_box, shrink, base_width, prior_scale, cov_scale, cov_factor, edge_z,
    edge_margin: as `pinvi.seeding.seed_mixture`; gate: "softmax" | "gaussian"; gate_width: w, in units of
    the model's normalised task parameter (the sampler's half-widths for a box). With return_info=True also a
    dict: X, Y (the projected anchors), success, picked, n_success, seconds.
    """
    if isinstance(n_components, bool) or not isinstance(n_components, (int, np.integer)) or n_components < 1:
        raise ValueError(f"the number of components must be a positive integer, got {n_components!r}")
    if not gate_width > 0:
        raise ValueError(f"gate_width must be positive, got {gate_width}")
    if not (cov_scale > 0 and cov_factor > 0):
        raise ValueError("cov_scale and cov_factor must be positive")
    t0 = time.perf_counter()
    K, target = int(n_components), problem.target
    dy = int(target.task_dim)
    n = int(n_candidates or 2 * K)
    if n < K:
        raise ValueError(f"n_candidates ({n}) must be at least the number of components ({K})")
    Y = anchors(problem.sampler, n, seed, dy)
    X0 = candidates(problem, n, seed=seed, shrink=shrink, base_width=base_width, start_box=start_box)
    prior = 1.0 / (np.asarray(prior_scale, float) * box_scale(problem, base_width)) ** 2
    X, tj, evaluations = project(replace(problem, target=FixedTask(target, Y)), X0, iters=iters,
                                 prior_precision=prior)
    ok = np.ones(n, bool)
    for name, check in problem.checks.items():
        ok &= check(tj.terms[name][0], Y)
    bad = np.flatnonzero(~ok)
    pick = np.r_[np.flatnonzero(ok), bad[np.argsort(-tj.log_prob[bad], kind="stable")]].astype(int)[:K]
    Xk, Yk = X[pick], Y[pick]
    rows = replace(problem, target=FixedTask(target, Yk))
    prec = laplace_precision(rows, Xk, tj.take(pick), cov_scale=cov_scale, base_width=base_width, edge_z=edge_z,
                             edge_margin=edge_margin)
    shift, yscale = normalisation_of(problem.sampler, dy)
    W = task_response(target, Xk, Yk, prec, scale=yscale)
    evaluations += 2 * dy * K
    cov = cov_factor * np.linalg.inv(prec)
    chol = np.linalg.cholesky(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    c = Xk - np.einsum("kde,ke->kd", W, Yk)
    Yt = (Yk - shift) / yscale
    w2 = float(gate_width) ** 2
    if gate == "softmax":
        A = Yt / w2 / yscale                                         # plain-y slopes of the scores ỹ_kᵀ ỹ / w²
        b = -0.5 * np.sum(Yt ** 2, axis=1) / w2 - A @ shift
        kw = dict(gate_A=A, gate_b=b)
    elif gate == "gaussian":
        kw = dict(gate_means=Yk, gate_chol=np.broadcast_to(np.diag(gate_width * yscale), (K, dy, dy)).copy())
    else:
        raise ValueError(f"gate must be 'softmax' or 'gaussian', got {gate!r}")
    model = ConditionalGaussianMixture(c, W=W, chol=chol, gate=gate, y_shift=shift, y_scale=yscale, **kw)
    if return_info:
        return model, evaluations, {"X": X, "Y": Y, "success": ok, "picked": pick, "n_success": int(ok.sum()),
                                    "seconds": time.perf_counter() - t0}
    return model, evaluations

