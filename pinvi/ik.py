"""Inverse-kinematics building blocks on a target's terms: every term with its analytic chart Jacobian, the
Gauss–Newton curvature of the product of experts, and a batched Levenberg–Marquardt climb of log p̃.

`term_jacobians(target, X)` evaluates every term T_m of a `pinvi.target.Target` with its full chart Jacobian
J_m = dT_m/dx (the kinematics computed once per group of terms, as in the target), and
`TermJacobians.gauss_newton` forms H = Σ_m J_mᵀ C_m J_m with C_m the PSD part of −∂² log p_m/∂u² in the expert's
own space (`expert_hessian`, by central differences of the expert's analytic gradient; exact for Gaussians).

`project(problem, X0, iters, prior_precision)` climbs F(x) = log p̃(x) − ½ (x − x₀)ᵀ P (x − x₀) from every row of
X0 by Levenberg–Marquardt steps δ = (H + P + μ diag(H + P))⁻¹ ∇F, μ adapted per row (a step is kept only if F
increases). One evaluation per row and iteration. No autodiff: the transformations' analytic Jacobians.
"""

import numpy as np

from pinvi.robot.kinematics import Kinematics, Needs, Tangent

__all__ = ["TermJacobians", "expert_hessian", "term_jacobians", "prepare_rows", "project"]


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
        prepare_rows(target, len(self))
        H = 0.0
        for t in target.terms:
            if names is not None and t.name not in names:
                continue
            u, _, _, J = self.terms[t.name]
            H = H + np.swapaxes(J, 1, 2) @ expert_hessian(t.expert, u) @ J
        return H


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
