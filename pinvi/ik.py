"""Inverse kinematics on a target's terms: every term with its analytic chart Jacobian, the Gauss–Newton curvature
of the product of experts, and a batched damped Gauss–Newton / Levenberg–Marquardt solver.

* `term_jacobians(target, X)` evaluates every term T_m of a `pinvi.target.Target` with its full chart Jacobian
  J_m = dT_m/dx (the kinematics computed once per group of terms, as in the target; the free-flyer chart's
  dq/dx included).
* `whitened_jacobian(expert, U, J)` is A_m = S_mᵀ J_m with S_m S_mᵀ = C_m, the PSD part of −∂² log p_m/∂u² in the
  expert's own space: in closed form for Gaussians (their precision), soft boxes, bounds, half-planes and convex
  polygons (Σ_e n_e n_eᵀ r_e (z_e + r_e)/σ², r = φ/Φ: zero deep inside, 1/σ² far outside); by central differences of
  the expert's analytic gradient otherwise (`expert_hessian`). `TermJacobians.gauss_newton` is H = Σ_m A_mᵀ A_m.
* `solve_ik(problem, X0, y=None, ...)` solves a batch of IK queries at once (`IKResult`). One iteration is one
  damped Gauss–Newton step on all terms,
      δ = (H + λ D)⁻¹ ∇ log p̃,     H = Σ_m J_mᵀ C_m J_m,
  D = I (Levenberg, λ relative to tr H / nv) or diag H (Marquardt), λ adapted per row (÷3 after a step that
  increases log p̃, ×4 and the step refused otherwise). The hard joint box (the robot's `lower`/`upper` on x) is
  kept: starts are clipped into it, and a step that leaves it fixes the offending coordinates at their bounds and
  re-solves for the others. With priority levels (the terms' `level`, or `levels={name: level}`), level l's step
  lives in the null space of the chart Jacobians of the levels above (δ = δ₀ + N₀ z₁ + …, N = I − J̄⁺J̄), and a
  step is kept when it improves the levels lexicographically. A query is converged when the problem's own
  success checks pass (`problem.checks`: every Gaussian expert within its 99 % region, every normal-CDF factor
  ≥ 0.01); it then stops iterating. Without checks, when a kept step is below `xtol`.
* `project(problem, X0, iters, prior_precision)` (used by `pinvi.inference.seeding`) is `solve_ik` with a pull
  ½ (x − x₀)ᵀ P (x − x₀) towards the start, Marquardt damping from λ = 1, no joint box and a fixed number of
  iterations.

One evaluation is log p̃ and its gradient (the term Jacobians) at one configuration; every evaluation is counted
(`target.evaluations` and the result's `evaluations`). No autodiff: the transformations' analytic Jacobians.
"""

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_triangular

from pinvi.errors import NonFiniteError, check_batch, check_finite
from pinvi.experts import (ConvexPolygon, Gaussian, HalfPlane, HalfPlanes, LowerBound, SoftBox, UpperBound,
                           log_ndtr_and_ratio)
from pinvi.robot.kinematics import Kinematics, Needs, Tangent
from pinvi.tasks import FixedTask
from pinvi.transformations.joints import JointCoordinates

__all__ = ["TermJacobians", "expert_hessian", "soft_box_curvature", "whitened_jacobian", "term_jacobians", "prepare_rows", "IKResult",
           "solve_ik", "success_function", "project"]


# ------------------------------------------------------------------------------------------ curvature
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


def _cdf_weight(z, s):
    """−∂² log Φ(z)/∂(σz)² = r (z + r)/σ² ≥ 0 with r = φ(z)/Φ(z) (0 deep inside, → 1/σ² far outside)."""
    r = log_ndtr_and_ratio(z)[1]
    return np.maximum(r * (z + r), 0.0) / s ** 2


def _per_sample_scalar(expert, name):
    """A scalar parameter (shared, or (N,) per sample) as an array broadcasting against (N, k)."""
    a = getattr(expert, name)
    return a[:, None] if a.ndim == 1 and expert.per_sample(name) else a


def soft_box_curvature(expert, U):
    """The diagonal of −∂² log p/∂u² of a `SoftBox` at U (N, d): Σ over both bounds of r (z + r)/σ², (N, d)."""
    s = expert.std
    if s.ndim == 1 and expert.per_sample("std"):
        s = s[:, None]
    return _cdf_weight((expert.upper - U) / s, s) + _cdf_weight((U - expert.lower) / s, s)


def whitened_jacobian(expert, U, J):
    """A = Sᵀ J (N, r, nv) with S Sᵀ = C, the PSD part of −∂² log p/∂u² at U (N, d), for the chart Jacobian J
    (N, d, nv) of the expert's input: Aᵀ A = Jᵀ C J is the expert's Gauss–Newton curvature on the chart.

    Closed form for `Gaussian` (C = Σ⁻¹), `SoftBox`, `LowerBound`, `UpperBound`, `HalfPlane`, `HalfPlanes` and
    `ConvexPolygon` (C = Σ_e n_e n_eᵀ r_e (z_e + r_e)/σ², r = φ/Φ); other experts by `expert_hessian`.
    """
    U = np.asarray(U, dtype=float)
    if isinstance(expert, Gaussian):
        if expert.kind == "isotropic":
            s = expert.std
            return J / (s[:, None, None] if np.ndim(s) else s)
        if expert.kind == "diagonal":
            return J / expert.std[..., :, None]
        L = expert.chol
        if L.ndim == 2:
            N, d, nv = J.shape
            return solve_triangular(L, J.transpose(1, 0, 2).reshape(d, -1), lower=True).reshape(d, N, nv) \
                .transpose(1, 0, 2)
        return np.linalg.solve(L, J)
    if isinstance(expert, SoftBox):
        return np.sqrt(soft_box_curvature(expert, U))[:, :, None] * J
    if isinstance(expert, (LowerBound, UpperBound)):
        name, sign = ("lower", 1.0) if isinstance(expert, LowerBound) else ("upper", -1.0)
        s = _per_sample_scalar(expert, "std")
        c = _cdf_weight(sign * (U - _per_sample_scalar(expert, name)) / s, s)
        return np.sqrt(c)[:, :, None] * J
    if isinstance(expert, HalfPlane):
        w = expert.normal
        s = _per_sample_scalar(expert, "std")
        z = (_per_sample_scalar(expert, "offset") - np.sum(U * w, axis=1, keepdims=True)) / s
        wJ = np.einsum("nd,ndk->nk", np.broadcast_to(w, U.shape), J)[:, None, :]
        return np.sqrt(_cdf_weight(z, s))[:, :, None] * wJ
    if isinstance(expert, (HalfPlanes, ConvexPolygon)):
        n, b = expert.normals, expert.offsets
        s = _per_sample_scalar(expert, "std")
        nu = U @ n.T if n.ndim == 2 else np.einsum("nd,ned->ne", U, n)
        nJ = np.einsum("ed,ndk->nek", n, J) if n.ndim == 2 else np.einsum("ned,ndk->nek", n, J)
        return np.sqrt(_cdf_weight((b - nu) / s, s))[:, :, None] * nJ
    C = expert_hessian(expert, U)
    w, V = np.linalg.eigh(C)
    return np.sqrt(np.maximum(w, 0.0))[:, :, None] * (np.swapaxes(V, 1, 2) @ J)


# ------------------------------------------------------------------------------------------ term Jacobians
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
        self.assign(rows, other, rows)

    def assign(self, rows, other, other_rows=slice(None)):
        """Overwrite `rows` of this batch with the rows `other_rows` of `other` (in place)."""
        for k, v in self.terms.items():
            for a, b in zip(v, other.terms[k]):
                a[rows] = b[other_rows]
        self.log_prob[rows] = other.log_prob[other_rows]
        self.grad[rows] = other.grad[other_rows]

    def whitened(self, target, names=None):
        """{term name: A_m (N, r_m, nv)} with A_mᵀ A_m the term's Gauss–Newton curvature (`whitened_jacobian`),
        for the target's terms (or those in `names`); the experts' per-row parameters are bound first."""
        prepare_rows(target, len(self))
        out = {}
        for t in target.terms:
            if names is None or t.name in names:
                u, _, _, J = self.terms[t.name]
                out[t.name] = whitened_jacobian(t.expert, u, J)
        return out

    def gauss_newton(self, target, names=None):
        """H = Σ_m J_mᵀ C_m J_m over the target's terms (or those in `names`): (N, nv, nv)."""
        A = list(self.whitened(target, names).values())
        if not A:
            return 0.0
        A = np.concatenate(A, axis=1)
        return np.swapaxes(A, 1, 2) @ A


def prepare_rows(target, n):
    """Targets whose experts take per-sample task parameters (`pinvi.tasks.FixedTask`) bind them for a
    batch of n rows before their experts are called directly."""
    prepare = getattr(target, "prepare", None)
    if prepare is not None:
        prepare(n)


def term_jacobians(target, X):
    """Every term of a `pinvi.target.Target` with its full chart Jacobian at X (N, nv): a `TermJacobians`.

    The kinematics are computed once per group of terms (x itself, and each IK projection a term is
    evaluated at), as in the target. Costs N evaluations (added to `target.evaluations` too). A target at a
    fixed task parameter (`pinvi.tasks.FixedTask`: robot, terms and a `prepare(n)` that binds the task
    parameter for n rows) works too.
    """
    robot = target.robot
    X = np.asarray(X, dtype=float)
    prepare_rows(target, len(X))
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


# ------------------------------------------------------------------------------------------ the solver
@dataclass
class IKResult:
    """The answer to a batch of IK queries.

    X (N, nv): the configurations (chart coordinates; q = robot.to_q(X)); iterations (N,): steps taken by each
    query (0 when its start already passed); converged (N,): the problem's success checks pass at X (without
    checks: the last kept step was below xtol); log_prob (N,): Σ_m log p_m at X (untempered, the pull excluded);
    evaluations: target evaluations spent; seconds: wall-clock; terms: the `TermJacobians` at X; levels: the
    priority levels used (term name -> level index, 0 highest).
    """

    X: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    log_prob: np.ndarray
    evaluations: int
    seconds: float
    terms: TermJacobians = None
    levels: dict = field(default_factory=dict)

    @property
    def success_rate(self):
        return float(np.mean(self.converged)) if len(self.converged) else float("nan")

    def __len__(self):
        return len(self.converged)


def success_function(checks, Y=None):
    """check(tj, rows) -> (n,) bool from success checks {term name: check(u)} (a `Problem`'s `checks`), or
    {term name: check(u, Y)} (a `ConditionalProblem`'s) with the task parameters Y (N, dy) of the batch, of which
    `rows` are evaluated; None without checks."""
    if not checks:
        return None
    checks = dict(checks)

    def check(tj, rows):
        ok = np.ones(len(tj), bool)
        for name, c in checks.items():
            if name not in tj.terms:
                raise KeyError(f"the success check {name!r} names no term of the target "
                               f"(terms: {sorted(tj.terms)})")
            u = tj.terms[name][0]
            ok &= np.asarray(c(u) if Y is None else c(u, Y[rows]), bool)
        return ok
    return check


def _rows_of_y(y, n, dy):
    Y = check_finite("y", y)
    if Y.ndim == 1 and Y.size == dy:
        return np.repeat(Y[None], n, axis=0)
    if Y.ndim == 2 and Y.shape == (n, dy):
        return Y
    if Y.ndim == 2 and Y.shape == (1, dy):
        return np.repeat(Y, n, axis=0)
    raise ValueError(f"y must have shape ({dy},) or ({n}, {dy}) (one task parameter per row of X0), got {Y.shape}")


class _Solver:
    """One batch of queries: the target (at per-row task parameters), its levels, checks, box and pull."""

    def __init__(self, problem, n, y, checks, levels, limits, prior, rcond):
        target = problem.target if hasattr(problem, "checks") and hasattr(problem, "target") else problem
        if not (hasattr(target, "terms") and hasattr(target, "robot")):
            raise ValueError("solve_ik needs a problem or a target built from terms (a pinvi.target.Target or "
                             f"pinvi.tasks.FixedTask); got {type(problem).__name__}")
        self.robot, self.nv = target.robot, int(target.robot.nv)
        dy = getattr(target, "task_dim", None)
        self.Y = None
        if dy is not None:
            if y is None:
                raise ValueError(f"this target has a task parameter: give y ({dy},) or (N, {dy})")
            self.Y = _rows_of_y(y, n, int(dy))
            self.base = target
        elif y is not None:
            raise ValueError("y was given but the target has no task parameter")
        self.target = target
        if checks is None:
            self.check = success_function(getattr(problem, "checks", None), self.Y)
        elif checks is False:
            self.check = None
        elif callable(checks):
            self.check = checks
        elif isinstance(checks, dict):
            self.check = success_function(checks, self.Y)
        else:
            raise ValueError(f"checks must be None, False, a dict of term checks or a function, got {type(checks)}")
        terms = list(target.terms)
        levels = dict(levels or {})
        unknown = sorted(set(levels) - {t.name for t in terms})
        if unknown:
            raise KeyError(f"levels names unknown terms {unknown}; the terms are {[t.name for t in terms]}")
        raw = {t.name: levels.get(t.name, t.level) for t in terms}
        ranks = sorted({v for v in raw.values() if v is not None})
        for name, v in raw.items():
            if v is not None and (not isinstance(v, (int, np.integer)) or v < 0):
                raise ValueError(f"the level of term {name!r} must be a non-negative integer, got {v!r}")
        self.level_of = {name: (0 if v is None else ranks.index(v)) for name, v in raw.items()}
        self.filtering = {name: (raw[name] is not None) for name in raw}
        self.n_levels = max(1, len(ranks))
        self.terms = terms
        # soft boxes on chart coordinates at x itself: their curvature is diagonal, added to H without a product
        self.diagonal = {t.name: t.transformation.indices(self.robot) for t in terms
                         if isinstance(t.transformation, JointCoordinates) and t.at is None
                         and isinstance(t.expert, SoftBox)}
        if limits:
            lo, hi = np.asarray(self.robot.lower, float), np.asarray(self.robot.upper, float)
            self.box = (lo, hi) if np.any(np.isfinite(lo) | np.isfinite(hi)) else None
        else:
            self.box = None
        self.prior = None
        if prior is not None:
            anchor, P = prior
            anchor = check_batch("prior anchor", anchor, self.nv)
            if anchor.shape[0] != n:
                raise ValueError(f"the prior's anchor must have one row per query ({n}), got {anchor.shape[0]}")
            P = np.broadcast_to(check_finite("prior_precision", P), (self.nv,)).astype(float)
            if np.any(P < 0):
                raise ValueError("prior_precision must be non-negative")
            self.prior = (anchor, P)
        self.rcond = float(rcond)

    def clip(self, X):
        return X if self.box is None else np.clip(X, *self.box)

    def evaluate(self, X, rows):
        """TermJacobians, per-level H (L, n, nv, nv), g (L, n, nv), F (n, L), null-space projectors, success."""
        target = FixedTask(self.base, self.Y[rows]) if self.Y is not None else self.target
        tj = term_jacobians(target, X)                     # (binds the rows' task parameters for the experts)
        n, nv, L = len(X), self.nv, self.n_levels
        H = np.zeros((L, n, nv, nv))
        g = np.zeros((L, n, nv))
        F = np.zeros((n, L))
        for lev in range(L):
            terms = [t for t in self.terms if self.level_of[t.name] == lev]
            A = [whitened_jacobian(t.expert, tj.terms[t.name][0], tj.terms[t.name][3]) for t in terms
                 if t.name not in self.diagonal]
            if A:
                Al = np.concatenate(A, axis=1) if len(A) > 1 else A[0]
                H[lev] = np.ascontiguousarray(np.swapaxes(Al, 1, 2)) @ Al        # (a contiguous Aᵀ is faster)
            for t in terms:
                u, lp, gm, _ = tj.terms[t.name]
                if t.name in self.diagonal:
                    idx = self.diagonal[t.name]
                    H[lev][:, idx, idx] += soft_box_curvature(t.expert, u)
                g[lev] += gm
                F[:, lev] += lp
        if self.prior is not None:
            anchor, P = self.prior
            d = X - anchor[rows]
            H[0][:, np.arange(nv), np.arange(nv)] += P
            g[0] -= P * d
            F[:, 0] -= 0.5 * np.sum(P * d * d, axis=1)
        N = None
        if L > 1:
            N = np.empty((L - 1, n, nv, nv))
            for lev in range(1, L):
                J = np.concatenate([tj.terms[t.name][3] for t in self.terms
                                    if self.filtering[t.name] and self.level_of[t.name] < lev], axis=1)
                _, s, Vt = np.linalg.svd(J, full_matrices=False)
                keep = s > self.rcond * np.maximum(s[:, :1], 1e-300)
                V = np.swapaxes(Vt, 1, 2) * keep[:, None, :]
                N[lev - 1] = np.eye(nv) - V @ np.swapaxes(V, 1, 2)
        ok = self.check(tj, rows) if self.check is not None else None
        finite = np.all(np.isfinite(F), axis=1) & np.all(np.isfinite(g), axis=(0, 2))
        return tj, H, g, F, N, ok, finite


def _damped(H, mu, damping):
    """H + λ D: Levenberg D = I with λ = μ tr(H)/nv (scale-free), or Marquardt D = diag H + 1e-9 with λ = μ."""
    nv = H.shape[-1]
    d = np.einsum("nii->ni", H)
    if damping == "marquardt":
        add = mu[:, None] * (d + 1e-9)
    else:
        add = (mu * np.maximum(d.mean(1), 1e-12))[:, None] * np.ones(nv)
    A = H.copy()
    A[:, np.arange(nv), np.arange(nv)] += add
    return A


def _solve(A, b):
    return np.linalg.solve(A, b[..., None])[..., 0]


def _step(H, g, N, mu, damping, X, box):
    """The (hierarchical) damped Gauss–Newton step for rows with curvature H (L, n, nv, nv), gradients g (L, n, nv),
    null-space projectors N (L−1, n, nv, nv) or None; with a box, coordinates that would leave it are fixed at the
    bound and the rest re-solved (single level)."""
    A0 = _damped(H[0], mu, damping)
    delta = _solve(A0, g[0])
    for lev in range(1, H.shape[0]):
        Nl = N[lev - 1]
        rhs = np.einsum("nij,nj->ni", Nl, g[lev] - np.einsum("nij,nj->ni", H[lev], delta))
        M = _damped(Nl @ H[lev] @ Nl, mu, damping)
        delta = delta + np.einsum("nij,nj->ni", Nl, _solve(M, rhs))
    if box is None:
        return delta
    lo, hi = box
    Xn = X + delta
    out = (Xn < lo) | (Xn > hi)
    rows = np.flatnonzero(out.any(axis=1))
    if rows.size and H.shape[0] == 1:
        fixed = out[rows]
        dF = np.where(fixed, np.clip(Xn[rows], lo, hi) - X[rows], 0.0)
        A = A0[rows]
        free = ~fixed
        rhs = np.where(fixed, dF, g[0][rows] - np.einsum("nij,nj->ni", A, dF))
        A = A * (free[:, :, None] & free[:, None, :])
        A[:, np.arange(A.shape[-1]), np.arange(A.shape[-1])] += fixed
        delta[rows] = _solve(A, rhs)
    return np.clip(X + delta, lo, hi) - X


def _better(Fn, F, tol):
    """Lexicographic improvement over the levels (a level changing by less than tol defers to the next)."""
    if F.shape[1] == 1:
        return Fn[:, 0] > F[:, 0]
    dF = Fn - F
    decided = np.zeros(len(F), bool)
    out = np.zeros(len(F), bool)
    for lev in range(F.shape[1]):
        up, down = dF[:, lev] > tol, dF[:, lev] < -tol
        out |= ~decided & up
        decided |= up | down
    out |= ~decided & (dF.sum(1) > 0)
    return out & np.all(np.isfinite(Fn), axis=1)


def solve_ik(problem, X0, y=None, *, max_iters=50, checks=None, levels=None, limits=True, stop="auto",
             damping="levenberg", mu0=1e-3, mu_down=3.0, mu_up=4.0, mu_min=1e-9, mu_max=1e8, max_step=1.0,
             xtol=1e-8, prior=None, priority_tol=1e-3, rcond=1e-9):
    """Solve a batch of IK queries by damped Gauss–Newton / Levenberg–Marquardt steps on the terms' analytic
    Jacobians (see the module docstring): an `IKResult`.

    problem: a `pinvi.problems.Problem` or `ConditionalProblem` (its target and success checks), or a bare target
    (`pinvi.target.Target`, `pinvi.tasks.FixedTask`; no checks). X0 (N, nv): the starts (clipped into the joint
    box). y: the task parameters of a conditional target, (dy,) for every query or (N, dy) one per query.
    max_iters: the cap on steps per query. checks: None (the problem's), False (none), a dict {term name:
    check(u) or check(u, Y)}, or a function (tj, rows) -> (n,) bool. levels: {term name: level} over the terms'
    own `level`s (0 highest; terms without one join the top level). limits: keep the robot's joint box. stop:
    "success" (a query stops once its checks pass), "stationary" (once a kept step is below xtol), None (every
    query takes max_iters steps), "auto" (success with checks, else stationary). damping: "levenberg" (λ = μ
    tr(H)/nv times I) or "marquardt" (μ diag H); mu0, mu_down, mu_up, mu_min, mu_max: its schedule (a query whose
    μ reaches mu_max is stuck and stops). max_step: the largest change of a coordinate in one step (None: no cap).
    prior: (anchor (N, nv), precision (nv,) or scalar) adds −½ (x − anchor)ᵀ P (x − anchor) to the top level.
    priority_tol: nats a higher level may lose for a lower level's gain. rcond: the null spaces' rank cut-off.
    """
    t0 = time.perf_counter()
    target0 = problem.target if hasattr(problem, "checks") and hasattr(problem, "target") else problem
    nv = getattr(getattr(target0, "robot", None), "nv", None)
    if nv is None:
        raise ValueError("solve_ik needs a problem or a target built from terms (a pinvi.target.Target or "
                         f"pinvi.tasks.FixedTask); got {type(problem).__name__}")
    X = check_batch("X0", X0, nv).copy()
    n = X.shape[0]
    if isinstance(max_iters, (bool, np.bool_)) or not isinstance(max_iters, (int, np.integer)) or max_iters < 0:
        raise ValueError(f"max_iters must be a non-negative int, got {max_iters!r}")
    if damping not in ("levenberg", "marquardt"):
        raise ValueError(f"damping must be 'levenberg' or 'marquardt', got {damping!r}")
    if not (mu0 > 0 and mu_down >= 1 and mu_up > 1 and 0 < mu_min <= mu_max):
        raise ValueError("need mu0 > 0, mu_down >= 1, mu_up > 1 and 0 < mu_min <= mu_max")
    if max_step is not None and not max_step > 0:
        raise ValueError(f"max_step must be positive or None, got {max_step}")
    if stop not in ("auto", "success", "stationary", None):
        raise ValueError(f"stop must be 'auto', 'success', 'stationary' or None, got {stop!r}")
    s = _Solver(problem, n, y, checks, levels, limits, prior, rcond)
    if stop == "auto":
        stop = "success" if s.check is not None else "stationary"
    if stop == "success" and s.check is None:
        raise ValueError("stop='success' needs success checks (a problem with checks, or checks=...)")
    evaluations = 0
    iterations = np.zeros(n, int)
    if n == 0:
        return IKResult(X, iterations, np.zeros(0, bool), np.zeros(0), 0, time.perf_counter() - t0, None, s.level_of)
    X = s.clip(X)
    rows = np.arange(n)
    tj, H, g, F, Nsp, ok, finite = s.evaluate(X, rows)
    evaluations += n
    if not np.all(finite):
        bad = int(np.flatnonzero(~finite)[0])
        raise NonFiniteError(f"the target is non-finite at start {bad} (x = {np.array2string(X[bad], precision=4)})")
    converged = ok.copy() if ok is not None else np.zeros(n, bool)
    stationary = np.zeros(n, bool)
    active = ~converged if stop == "success" else np.ones(n, bool)
    mu = np.full(n, float(mu0))
    for _ in range(int(max_iters)):
        a = np.flatnonzero(active)
        if a.size == 0:
            break
        delta = _step(H[:, a], g[:, a], None if Nsp is None else Nsp[:, a], mu[a], damping, X[a], s.box)
        if max_step is not None:
            big = np.max(np.abs(delta), axis=1)
            delta *= np.minimum(1.0, max_step / np.maximum(big, 1e-300))[:, None]
        Xn = X[a] + delta
        tjn, Hn, gn, Fn, Nn, okn, fin = s.evaluate(Xn, a)
        evaluations += a.size
        iterations[a] += 1
        better = _better(Fn, F[a], priority_tol) & fin
        acc, b = a[better], np.flatnonzero(better)
        X[acc], F[acc] = Xn[b], Fn[b]
        H[:, acc], g[:, acc] = Hn[:, b], gn[:, b]
        if Nsp is not None:
            Nsp[:, acc] = Nn[:, b]
        tj.assign(acc, tjn, b)
        mu[a] = np.clip(np.where(better, mu[a] / mu_down, mu[a] * mu_up), mu_min, mu_max)
        small = np.max(np.abs(delta), axis=1) <= xtol
        stationary[acc] = small[b]
        if okn is not None:
            converged[acc] = okn[b]
        if stop == "success":
            active[acc[okn[b]]] = False
        elif stop == "stationary":
            active[acc[small[b]]] = False
        if stop is not None:
            active[a[mu[a] >= mu_max]] = False
    if s.check is None:
        converged = stationary
    log_prob = tj.log_prob.copy()
    return IKResult(X, iterations, converged, log_prob, evaluations, time.perf_counter() - t0, tj, s.level_of)


# ------------------------------------------------------------------------------------------ the seeding climb
def project(problem, X0, iters=10, prior_precision=None, mu0=1.0):
    """Levenberg–Marquardt climb of F(x) = log p̃(x) − ½ (x − x₀)ᵀ diag(P) (x − x₀) from each row of X0: `solve_ik`
    with the pull, Marquardt damping (μ from mu0, ÷3 / ×4, in [1e-6, 1e8]), no joint box, no step cap and exactly
    `iters` steps per row.

    Returns (X, TermJacobians at X, evaluations = N · (iters + 1)). prior_precision: (D,) or scalar P
    (default 0: a plain climb of log p̃). problem: anything with a `target` (its checks are not used).
    """
    target = problem.target
    X0 = check_batch("X0", X0, target.dim)
    D = X0.shape[1]
    P = np.zeros(D) if prior_precision is None else np.broadcast_to(np.asarray(prior_precision, float), (D,))
    r = solve_ik(target, X0, max_iters=int(iters), checks=False, limits=False, stop=None, damping="marquardt",
                 mu0=mu0, mu_down=3.0, mu_up=4.0, mu_min=1e-6, mu_max=1e8, max_step=None, prior=(X0, P))
    return r.X, r.terms, r.evaluations
