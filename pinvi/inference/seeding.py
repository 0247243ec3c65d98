"""Starts for robot targets: diverse projected configurations with Laplace (Gauss–Newton) covariances, for a
mixture q(x) and for a mixture of experts q(x | y).

`seed_mixture(problem, K, family, seed)` returns `(mixture, evaluations)`:

1. **Candidates.** `n_candidates` (default 2K) scrambled Sobol points in the problem's box (joint
   coordinates over the central `shrink` of their range; the free-flyer base over ±base_width/2), or in
   an explicit `start_box` = (lower, upper).
2. **Projection.** Every candidate x₀ climbs F(x) = log p̃(x) − ½ (x − x₀)ᵀ P (x − x₀) by the
   Levenberg–Marquardt steps of `pinvi.ik.project`, P = diag(1/(prior_scale · width)²) a weak pull towards the
   start (so the projection keeps the candidate's place along the constraint manifold: diversity).
3. **Selection.** The first K candidates (Sobol order) that pass the problem's success checks (read from
   the same term outputs: no extra evaluation); then, if fewer than K pass, the rest by log p̃.
4. **Covariances.** The Laplace / Gauss–Newton approximation at each selected point,
       Σ_k = cov_factor · (H(μ_k) + diag(1/s_k²))⁻¹,
       s_k = min(cov_scale · width, (distance of μ_k to its nearest joint limit + edge_margin) / edge_z),
   i.e. as narrow as the experts across the constraint manifold and about cov_scale · joint range along
   its null space, narrower next to a joint limit so that it does not spill over it (the factor of Σ_k from
   the Cholesky factor of the precision by triangular solves). Equal weights; bananas start unbent.

`seed_conditional(problem, K, seed)` returns `(model, evaluations)` for a conditional problem:

1. **Anchors.** 2K pairs (y_i, x⁰_i): y_i Sobol points of the task box (a `BoxSampler`; other samplers: draws),
   x⁰_i the candidates above.
2. **Projection** as above, every row at its own task parameter; selection as above.
3. **Linear response.** Around an anchor, the mode of the Laplace approximation moves with y as
       dx*/dy = Λ⁻¹ ∂²log p̃/∂x∂y,      Λ = H + diag(1/s²)
   (implicit function theorem on ∇_x log p̃ = 0). The mixed derivative is the central difference in y of the
   target's analytic gradient (2·dy evaluations per anchor). Component k: W_k = dx*/dy, c_k = x_k − W_k y_k,
   L_k L_kᵀ = cov_factor · Λ⁻¹.
4. **Gates.** Component k is responsible near its anchor: softmax gates with scores −‖ỹ − ỹ_k‖² / (2 w²) (the
   quadratic term common to all k drops out, leaving affine scores), or Gaussian gates N(ỹ | ỹ_k, w² I).

Evaluations: one = log p̃ and its gradient (term Jacobians) at one configuration; all are counted and returned.
No autodiff: derivatives are the transformations' analytic Jacobians.
"""

import time
from dataclasses import replace

import numpy as np

from pinvi.distributions import ConditionalGaussianMixture
from pinvi.ik import project
from pinvi.inference.starts import box_points, check_components, family_class
from pinvi.linalg import cholesky, covariance_factor_of_precision, solve_lower, solve_upper_t
from pinvi.tasks import BoxSampler, FixedTask, draw_tasks, normalisation_of

__all__ = ["box_scale", "candidates", "successes", "laplace_precision", "seed_mixture", "alternative_problems",
           "anchors", "task_response", "seed_conditional"]


def _actuated_mask(problem):
    act = np.zeros(problem.dim, bool)
    act[problem.robot.actuated] = True
    return act


def box_scale(problem, base_width=None):
    """Per-coordinate widths of the problem's box; `base_width` for the non-joint (base) coordinates if given."""
    w = np.asarray(problem.upper, float) - np.asarray(problem.lower, float)
    if base_width is not None:
        w = np.where(_actuated_mask(problem), w, float(base_width))
    return w


def candidates(problem, n, seed=0, shrink=1.0, base_width=0.4, start_box=None):
    """n scrambled Sobol points: joint coordinates over the central `shrink` of the problem's box, base
    coordinates over ±base_width/2 around the box centre (None: the box); or uniform in `start_box`."""
    if start_box is not None:
        lo, hi = (np.broadcast_to(np.asarray(b, float), (problem.dim,)) for b in start_box)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
            raise ValueError("start_box must be finite (lower, upper) with upper >= lower")
        c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    else:
        if not 0 < shrink <= 1:
            raise ValueError(f"shrink must be in (0, 1], got {shrink}")
        lo, hi = np.asarray(problem.lower, float), np.asarray(problem.upper, float)
        c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
        base = h if base_width is None else np.full_like(h, 0.5 * base_width)
        h = np.where(_actuated_mask(problem), shrink * h, base)
        if not np.all(np.isfinite(c - h)) or not np.all(np.isfinite(c + h)):
            raise ValueError("the candidate box is not finite: give base_width or start_box")
    return box_points(c - h, c + h, n, seed)


def successes(problem, tj):
    if not problem.checks:
        return np.ones(len(tj), bool)
    return np.all(np.stack([check(tj.terms[name][0]) for name, check in problem.checks.items()]), axis=0)


def laplace_precision(problem, X, tj, cov_scale=0.25, base_width=0.4, edge_z=3.0, edge_margin=0.1):
    """Σ⁻¹ = H + diag(1/s²) at the points X (N, D) of `tj`, with the prior widths of the module docstring."""
    H = tj.gauss_newton(problem.target)
    w = box_scale(problem, base_width)
    s = np.broadcast_to(cov_scale * w, X.shape).copy()
    act = problem.robot.actuated
    if edge_z:
        lo, hi = problem.robot.lower[act], problem.robot.upper[act]
        d = np.maximum(np.minimum(X[:, act] - lo, hi - X[:, act]), 0.0)
        d = np.where(np.isfinite(d), d, np.inf)
        s[:, act] = np.minimum(s[:, act], (d + edge_margin) / edge_z)
    return H + (1.0 / s ** 2)[:, :, None] * np.eye(X.shape[1])


def alternative_problems(problem):
    """For a target with a Uni-Gauss term π p_task + (1 − π) p_wide (the first one), the two problems with that
    term's expert replaced by p_task (objective met) and by p_wide (objective abandoned): the product target is the
    mixture π p̃_task + (1 − π) p̃_wide of the two, whose modes a start should cover. None without such a term."""
    from pinvi.experts import UniGauss
    from pinvi.target import Target, Term
    target = problem.target
    terms = list(getattr(target, "terms", ()))
    which = next((i for i, t in enumerate(terms) if isinstance(t.expert, UniGauss)), None)
    if which is None:
        return None
    t = terms[which]
    out = []
    for expert in (t.expert.expert, t.expert.wide):
        new = list(terms)
        new[which] = Term(t.transformation, expert, level=t.level, at=t.at, name=t.name)
        tg = Target(target.robot, new, temperature=target.temperature, projector=target.projector,
                    damping=target.damping, rcond=target.rcond, name=target.name)
        out.append(replace(problem, target=tg))
    return out


def seed_mixture(problem, n_components, family="gaussian", seed=0, *, n_candidates=None, iters=10,
                 start_box=None, shrink=1.0, base_width=0.4, prior_scale=0.3, cov_scale=0.25, cov_factor=0.5,
                 edge_z=3.0, edge_margin=0.1, alternatives=False, return_info=False):
    """(mixture, evaluations) for a robot `problem` (a `pinvi.problems.Problem`); see the module docstring.

    n_candidates: starts to project (default 2K); iters: LM iterations; start_box, shrink, base_width:
    where the starts are drawn; prior_scale (scalar or (D,)): the pull towards the start, as a fraction
    of the box width; cov_scale, cov_factor, edge_z, edge_margin: the component covariances; alternatives: for
    a target with a Uni-Gauss term, half of the components are seeded on the problem with the objective met and
    half with it abandoned (`alternative_problems`; n_candidates starts each, evaluations of both counted), equal
    weights.
    With return_info=True also a dict: X (projected candidates), success (their checks), log_prob,
    picked (indices of the components' means among them), n_success, seconds.
    """
    check_components(n_components)
    family_class(family)
    if alternatives and n_components > 1 and alternative_problems(problem) is not None:
        options = dict(n_candidates=n_candidates or 2 * n_components, iters=iters, start_box=start_box, shrink=shrink,
                       base_width=base_width, prior_scale=prior_scale, cov_scale=cov_scale, cov_factor=cov_factor,
                       edge_z=edge_z, edge_margin=edge_margin)
        met, abandoned = alternative_problems(problem)
        k = n_components // 2
        qa, ea = seed_mixture(met, k, family, seed, **options)
        qb, eb = seed_mixture(abandoned, n_components - k, family, seed, **options)
        mixture = family_class(family)(np.vstack([qa.means, qb.means]), chol=np.vstack([qa.chol, qb.chol]))
        return (mixture, ea + eb, {}) if return_info else (mixture, ea + eb)
    if not (cov_scale > 0 and cov_factor > 0):
        raise ValueError("cov_scale and cov_factor must be positive")
    t0 = time.perf_counter()
    K = int(n_components)
    n = int(n_candidates or 2 * K)
    if n < K:
        raise ValueError(f"n_candidates ({n}) must be at least the number of components ({K})")
    X0 = candidates(problem, n, seed=seed, shrink=shrink, base_width=base_width, start_box=start_box)
    w = box_scale(problem, base_width)
    prior = 1.0 / (np.asarray(prior_scale, float) * w) ** 2
    X, tj, evaluations = project(problem, X0, iters=iters, prior_precision=prior)
    ok = successes(problem, tj)
    bad = np.flatnonzero(~ok)
    order = np.r_[np.flatnonzero(ok), bad[np.argsort(-tj.log_prob[bad], kind="stable")]].astype(int)
    pick = order[:K]
    prec = laplace_precision(problem, X[pick], tj.take(pick), cov_scale=cov_scale, base_width=base_width,
                             edge_z=edge_z, edge_margin=edge_margin)
    chol = covariance_factor_of_precision(prec, cov_factor)
    mixture = family_class(family)(X[pick], chol=chol)
    if return_info:
        return mixture, evaluations, {"X": X, "success": ok, "log_prob": tj.log_prob, "picked": pick,
                                      "n_success": int(ok.sum()), "seconds": time.perf_counter() - t0}
    return mixture, evaluations



# --------------------------------------------------------------------------------------------- conditional
def anchors(sampler, n, seed=0, dy=None):
    """n task parameters spread over p(y): scrambled Sobol points of a `BoxSampler`'s box, else n draws."""
    if isinstance(sampler, BoxSampler):
        return box_points(sampler.lower, sampler.upper, n, seed + 7)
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
    C = cholesky(precision, "Laplace precision")
    return solve_upper_t(C, solve_lower(C, G))


def seed_conditional(problem, n_components, seed=0, *, n_candidates=None, iters=10, gate="softmax",
                     gate_width=0.5, prior_scale=0.3, cov_scale=0.25, cov_factor=0.5, start_box=None, shrink=1.0,
                     base_width=0.4, edge_z=3.0, edge_margin=0.1, return_info=False):
    """(model, evaluations) for a `pinvi.problems.conditional.ConditionalProblem` (target with task_dim,
    sampler, lower/upper, checks check(u, Y)); see the module docstring.

    n_candidates, iters, start_box, shrink, base_width, prior_scale, cov_scale, cov_factor, edge_z,
    edge_margin: as `pinvi.inference.seeding.seed_mixture`; gate: "softmax" | "gaussian"; gate_width: w, in units of
    the model's normalised task parameter (the sampler's half-widths for a box). With return_info=True also a
    dict: X, Y (the projected anchors), success, picked, n_success, seconds.
    """
    check_components(n_components)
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
    chol = covariance_factor_of_precision(prec, cov_factor)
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

