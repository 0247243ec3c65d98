"""Starting mixtures for robot targets: diverse projected starts with Laplace (Gauss–Newton) covariances,
and a whitened (preconditioned) VI warm-up.

`seed_mixture(problem, K, family, seed)` returns `(mixture, evaluations)`:

1. **Candidates.** `n_candidates` (default 2K) scrambled Sobol points in the problem's box (joint
   coordinates over the central `shrink` of their range; the free-flyer base over ±base_width/2), or in
   an explicit `start_box` = (lower, upper).
2. **Projection.** Every candidate x₀ climbs
       F(x) = log p̃(x) − ½ (x − x₀)ᵀ P (x − x₀)
   by Levenberg–Marquardt steps δ = (H + P + μ diag(H + P))⁻¹ ∇F, with H = Σ_m J_mᵀ C_m J_m the
   Gauss–Newton curvature of the terms (J_m = dT_m/dx from the transformations' analytic Jacobians, C_m
   the PSD part of −∂² log p_m/∂u² in the expert's own space, by central differences of its analytic
   gradient — exact for Gaussians), P = diag(1/(prior_scale · width)²) a weak pull towards the start (so
   the projection keeps the candidate's place along the constraint manifold: diversity), μ adapted per
   point (a step is kept only if F increases). One evaluation per candidate and iteration.
3. **Selection.** The first K candidates (Sobol order) that pass the problem's success checks (read from
   the same term outputs: no extra evaluation); then, if fewer than K pass, the rest by log p̃.
4. **Covariances.** The Laplace / Gauss–Newton approximation at each selected point,
       Σ_k = cov_factor · (H(μ_k) + diag(1/s_k²))⁻¹,
       s_k = min(cov_scale · width, (distance of μ_k to its nearest joint limit + edge_margin) / edge_z),
   i.e. as narrow as the experts across the constraint manifold and about cov_scale · joint range along
   its null space, narrower next to a joint limit so that it does not spill over it. Equal weights;
   bananas start unbent (κ = 0) with the same μ and L.

`refine(target, mixture, steps, ...)` then runs VI steps in whitened coordinates (see its docstring): every
component is parameterised relative to its own starting factor, so that one Adam step size suits
directions whose widths differ by two orders of magnitude (plain Adam on (μ, L) does not).

Evaluations: one = log p̃ and its gradient (here: all term Jacobians) at one configuration; every one is
counted and returned. No autodiff: derivatives are the transformations' analytic Jacobians.
"""

import sys
import time

import numpy as np
from scipy.stats import qmc

from pinvi.kinematics import Kinematics, Needs, Tangent
from pinvi.mixtures import BananaMixture, GaussianMixture

__all__ = ["TermJacobians", "expert_hessian", "term_jacobians", "box_scale", "candidates", "project",
           "laplace_precision", "seed_mixture", "refine"]


# --------------------------------------------------------------------------------------------- curvature
def expert_hessian(expert, U, rel_step=1e-5):
    """PSD part of −∂² log p(u)/∂u² per sample, (N, d, d), by central differences of the expert's gradient.

    Experts are cheap (no kinematics): 2d gradient calls on (N, d). For a Gaussian expert the result is its
    precision (up to rounding); inside a soft box it is ≈ 0, beyond a bound ≈ 1/σ². Negative eigenvalues
    are clipped to 0 (diagonal results elementwise, without an eigendecomposition).
    """
    U = np.asarray(U, dtype=float)
    N, d = U.shape
    h = rel_step * np.maximum(1.0, np.abs(U))
    H = np.empty((N, d, d))
    for i in range(d):
        Up, Um = U.copy(), U.copy()
        Up[:, i] += h[:, i]
        Um[:, i] -= h[:, i]
        gp = expert.log_prob_and_grad(Up)[1]
        gm = expert.log_prob_and_grad(Um)[1]
        H[:, :, i] = -(gp - gm) / (2 * h[:, i:i + 1])
    H = 0.5 * (H + np.swapaxes(H, 1, 2))
    diag = np.einsum("nii->ni", H)
    if d == 1 or np.all(H == diag[:, :, None] * np.eye(d)):
        return np.maximum(diag, 0.0)[:, :, None] * np.eye(d)
    w, V = np.linalg.eigh(H)
    return (V * np.maximum(w, 0.0)[:, None, :]) @ np.swapaxes(V, 1, 2)


class TermJacobians:
    """Term outputs at a batch: `terms[name] = (u, log p_m, ∇_x log p_m, J_m = dT_m/dx)`; `log_prob`, `grad`
    their sums (untempered)."""

    def __init__(self, terms, log_prob, grad):
        self.terms, self.log_prob, self.grad = terms, log_prob, grad

    def __len__(self):
        return len(self.log_prob)

    def take(self, rows):
        """The same for a subset of the rows."""
        return TermJacobians({k: tuple(a[rows] for a in v) for k, v in self.terms.items()},
                             self.log_prob[rows], self.grad[rows])

    def put(self, rows, other):
        """Overwrite `rows` (boolean mask or indices) with the same rows of `other` (in place)."""
        for k, v in self.terms.items():
            for a, b in zip(v, other.terms[k]):
                a[rows] = b[rows]
        self.log_prob[rows] = other.log_prob[rows]
        self.grad[rows] = other.grad[rows]

    def gauss_newton(self, target, names=None):
        """H = Σ_m J_mᵀ C_m J_m over the target's terms (or those in `names`): (N, nv, nv)."""
        _prepare(target, len(self))
        H = 0.0
        for t in target.terms:
            if names is not None and t.name not in names:
                continue
            u, _, _, J = self.terms[t.name]
            H = H + np.swapaxes(J, 1, 2) @ expert_hessian(t.expert, u) @ J
        return H


def _prepare(target, n):
    """Targets whose experts take per-sample task parameters (`pinvi.conditional.FixedTask`) bind them for a
    batch of n rows before their experts are called directly."""
    prepare = getattr(target, "prepare", None)
    if prepare is not None:
        prepare(n)


def term_jacobians(target, X):
    """Every term of a `pinvi.target.Target` with its full chart Jacobian at X (N, nv): a `TermJacobians`.

    The kinematics are computed once per group of terms (x itself, and each IK projection a term is
    evaluated at), as in the target. Costs N evaluations (added to `target.evaluations` too). A target at a
    fixed task parameter (`pinvi.conditional.FixedTask`: robot, terms and a `prepare(n)` that binds the task
    parameter for n rows) works too.
    """
    robot = target.robot
    X = np.asarray(X, dtype=float)
    _prepare(target, len(X))
    Q = robot.to_q(X)
    tangent = Tangent(*robot.chart_jacobian_block(X))
    groups = {}
    for t in target.terms:
        needs, members = groups.get(t.at, (Needs(), []))
        groups[t.at] = (needs | t.transformation.needs(robot), members + [t])
    out = {}
    lp = np.zeros(len(X))
    g = np.zeros_like(X)
    for at, (needs, members) in groups.items():
        if at is None:
            kin = Kinematics(robot, X, Q=Q, tangent=tangent, needs=needs)
        else:
            Qn, Tn = at.project(robot, Q, tangent)
            kin = Kinematics(robot, Q=Qn, tangent=Tn, needs=needs)
        for t in members:
            u, J = t.transformation.evaluate(kin, jacobian=True)
            lpm, du = t.expert.log_prob_and_grad(u)
            gm = np.einsum("nd,ndk->nk", du, J)
            out[t.name] = (u, lpm, gm, J)
            lp = lp + lpm
            g = g + gm
    target.evaluations += len(X)
    return TermJacobians(out, lp, g)


# --------------------------------------------------------------------------------------------- starts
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
    m = max(0, int(np.ceil(np.log2(max(int(n), 1)))))
    u = qmc.Sobol(problem.dim, scramble=True, seed=seed).random_base2(m)[:int(n)]
    return c - h + 2 * h * u


def project(problem, X0, iters=10, prior_precision=None, mu0=1.0):
    """Levenberg–Marquardt climb of F(x) = log p̃(x) − ½ (x − x₀)ᵀ diag(P) (x − x₀) from each row of X0.

    Returns (X, TermJacobians at X, evaluations = N · (iters + 1)). prior_precision: (D,) or scalar P
    (default 0: a plain climb of log p̃).
    """
    target = problem.target
    X0 = np.asarray(X0, dtype=float)
    N, D = X0.shape
    P = np.zeros(D) if prior_precision is None else np.broadcast_to(np.asarray(prior_precision, float), (D,))
    X = X0.copy()
    tj = term_jacobians(target, X)
    evaluations = N
    F = tj.log_prob.copy()
    mu = np.full(N, float(mu0))
    eye = np.eye(D)
    for _ in range(int(iters)):
        H = tj.gauss_newton(target)
        scale = np.einsum("nii->ni", H) + P + 1e-9
        A = H + (P + mu[:, None] * scale)[:, :, None] * eye
        step = np.linalg.solve(A, (tj.grad - P * (X - X0))[..., None])[..., 0]
        Xn = X + step
        tjn = term_jacobians(target, Xn)
        evaluations += N
        Fn = tjn.log_prob - 0.5 * np.sum(P * (Xn - X0) ** 2, axis=1)
        better = Fn > F
        X[better], F[better] = Xn[better], Fn[better]
        tj.put(better, tjn)
        mu = np.clip(np.where(better, mu / 3.0, mu * 4.0), 1e-6, 1e8)
    return X, tj, evaluations


def _successes(problem, tj):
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


def seed_mixture(problem, n_components, family="gaussian", seed=0, *, n_candidates=None, iters=10,
                 start_box=None, shrink=1.0, base_width=0.4, prior_scale=0.3, cov_scale=0.25, cov_factor=0.5,
                 edge_z=3.0, edge_margin=0.1, return_info=False):
    """(mixture, evaluations) for a robot `problem` (a `pinvi.problems.Problem`); see the module docstring.

    n_candidates: starts to project (default 2K); iters: LM iterations; start_box, shrink, base_width:
    where the starts are drawn; prior_scale (scalar or (D,)): the pull towards the start, as a fraction
    of the box width; cov_scale, cov_factor, edge_z, edge_margin: the component covariances.
    With return_info=True also a dict: X (projected candidates), success (their checks), log_prob,
    picked (indices of the components' means among them), n_success, seconds.
    """
    if isinstance(n_components, bool) or not isinstance(n_components, (int, np.integer)) or n_components < 1:
        raise ValueError(f"the number of components must be a positive integer, got {n_components!r}")
    if family not in ("gaussian", "banana"):
        raise ValueError(f"family must be 'gaussian' or 'banana', got {family!r}")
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
    ok = _successes(problem, tj)
    bad = np.flatnonzero(~ok)
    order = np.r_[np.flatnonzero(ok), bad[np.argsort(-tj.log_prob[bad], kind="stable")]].astype(int)
    pick = order[:K]
    prec = laplace_precision(problem, X[pick], tj.take(pick), cov_scale=cov_scale, base_width=base_width,
                             edge_z=edge_z, edge_margin=edge_margin)
    cov = cov_factor * np.linalg.inv(prec)
    chol = np.linalg.cholesky(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    cls = GaussianMixture if family == "gaussian" else BananaMixture
    mixture = cls(X[pick], chol=chol)
    if return_info:
        return mixture, evaluations, {"X": X, "success": ok, "log_prob": tj.log_prob, "picked": pick,
                                      "n_success": int(ok.sum()), "seconds": time.perf_counter() - t0}
    return mixture, evaluations


# --------------------------------------------------------------------------------------------- whitened VI
def _set_whitened(P, mu0, L0, m, a_raw, idx):
    A = np.tril(a_raw, -1)
    dA = np.exp(np.clip(a_raw[:, idx, idx], -30.0, 30.0))
    A[:, idx, idx] = dA
    L = np.tril(L0 @ A)
    dL = L[:, idx, idx]
    P["means"][:] = mu0 + np.einsum("kij,kj->ki", L0, m)
    P["chol_raw"][:] = np.tril(L, -1)
    P["chol_raw"][:, idx, idx] = np.log(dL)
    return dA, dL


def refine(target, mixture, steps, samples=10, lr=0.05, lr_means=0.01, lr_logits=0.0, lr_other=0.02,
           lr_final=0.1, temperature=1.0, seed=0, time_budget=None, score=False, rewhiten_every=0,
           progress=None, progress_every=2.0):
    """Whitened VI steps on `mixture` (updated in place); returns a dict (see below).

    Component k is parameterised relative to its starting mean μ⁰_k and Cholesky factor L⁰_k (e.g. the
    Laplace factors of `seed_mixture`):  μ_k = μ⁰_k + L⁰_k m_k,  L_k = L⁰_k A_k, A_k lower-triangular with
    a log-diagonal, (m, A) starting at (0, I). The gradient is the reparameterised −ELBO gradient of
    `pinvi.elbo.neg_elbo_and_grad` (mixture entropy included; score=False: the "sticking the landing"
    estimator), chained by hand:  ∂/∂m_k = L⁰_kᵀ ∂/∂μ_k,  ∂/∂A_k = tril(L⁰_kᵀ ∂/∂L_k); then Adam
    (minimising).
    `temperature` T tempers the target (log p̃ / T: the objective is E_q log p̃ + T·H(q)); the history is
    the −ELBO for T = 1.

    lr: step size of A; lr_means: of m; lr_logits: of the logits (0: weights fixed); lr_other: banana
    parameters (κ, bend axis; plain gradients); all step sizes decay by a cosine from 1 to lr_final times
    their value over `steps`. rewhiten_every: if > 0, every that many steps the current (μ, L) become the new
    reference (μ⁰, L⁰) and the Adam moments of (m, A) restart — for starts whose scales are far off.
    time_budget: stop after this many seconds. progress: None /
    False (silent), True (stderr) or a file. Costs K · samples evaluations per step.
    Returns dict: evaluations, steps, seconds, neg_elbo (list), entropy (list), stopped (None or why).
    """
    from pinvi.adam import Adam
    from pinvi.elbo import neg_elbo_and_grad

    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be a non-negative integer, got {steps!r}")
    if mixture.covariance_type != "full":
        raise ValueError("refine needs a full-covariance mixture")
    if not temperature > 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    out = sys.stderr if progress is True else progress
    K, D = mixture.n_components, mixture.dim
    P = mixture.params
    mu0, L0 = P["means"].copy(), mixture.chol.copy()
    L0T = np.swapaxes(L0, 1, 2)
    idx = np.arange(D)
    w = {"m": np.zeros((K, D)), "a_raw": np.zeros((K, D, D))}
    group_lr = {"m": lr_means, "a_raw": lr}
    other = [k for k in P if k not in ("means", "chol_raw", "logits")]
    for k in other:
        w[k] = P[k]
        group_lr[k] = lr_other
    if lr_logits > 0 and K > 1:
        w["logits"] = P["logits"]
        group_lr["logits"] = lr_logits
    opt = Adam(lr=lr, group_lr=group_lr)
    rng = np.random.default_rng(seed)
    old_temperature = target.temperature
    hist = {"neg_elbo": [], "entropy": []}
    evaluations, stopped = 0, None
    t0 = last = time.perf_counter()
    try:
        target.temperature = temperature
        for step in range(steps):
            if rewhiten_every and step and step % rewhiten_every == 0:
                _set_whitened(P, mu0, L0, w["m"], w["a_raw"], idx)
                mu0, L0 = P["means"].copy(), mixture.chol.copy()
                L0T = np.swapaxes(L0, 1, 2)
                w["m"][:] = 0.0
                w["a_raw"][:] = 0.0
                opt.reset("m", "a_raw")
            dA, dL = _set_whitened(P, mu0, L0, w["m"], w["a_raw"], idx)
            _, grads, info = neg_elbo_and_grad(mixture, target, samples, rng=rng, score=score)
            evaluations += info["evaluations"]
            gL = np.tril(grads["chol_raw"], -1)
            gL[:, idx, idx] = grads["chol_raw"][:, idx, idx] / dL
            gA = np.tril(L0T @ gL)
            gA[:, idx, idx] *= dA
            g = {"m": np.einsum("kji,kj->ki", L0, grads["means"]), "a_raw": gA}
            g.update({k: grads[k] for k in w if k not in g})
            opt.step(w, g, lr_scale=lr_final + (1 - lr_final) * 0.5 * (1 + np.cos(np.pi * step / max(steps, 1))))
            hist["neg_elbo"].append(-info["entropy"] - temperature * info["expected_log_p"])
            hist["entropy"].append(info["entropy"])
            elapsed = time.perf_counter() - t0
            if out and (time.perf_counter() - last >= progress_every or step + 1 == steps):
                last = time.perf_counter()
                print(f"refine {step + 1:5d}/{steps}  -ELBO {hist['neg_elbo'][-1]:10.3f}  entropy "
                      f"{info['entropy']:9.3f}  T {temperature:.3g}  evals {evaluations:8d}  {elapsed:6.1f} s",
                      file=out, flush=True)
            if time_budget is not None and elapsed >= time_budget:
                if step + 1 < steps:
                    stopped = f"time budget of {time_budget} s reached at step {step + 1}"
                break
    finally:
        target.temperature = old_temperature
        _set_whitened(P, mu0, L0, w["m"], w["a_raw"], idx)
    return {"evaluations": int(evaluations), "steps": len(hist["neg_elbo"]), "seconds": time.perf_counter() - t0,
            "neg_elbo": hist["neg_elbo"], "entropy": hist["entropy"], "stopped": stopped}
