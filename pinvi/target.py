"""Target: the product of experts log p̃(x) = (1/T) Σ_m log p_m(T_m(x)), its gradient, and priorities.

∇_x log p_m(T_m(x)) = (∂ log p_m/∂u)(T_m(x)) · J_m(x), J_m = dT_m/dx. The kinematics of a batch are
computed once for all terms (terms evaluated at an IK projection P_N(x) share one cache per projection).

Priorities: a term may carry a `level` (0 = highest). The gradient of level l is filtered through the null
space of the stacked chart Jacobians J̄ of all terms of levels < l,
    g = g_free + Σ_l g_l N_{<l},   N = I − J̄⁺ J̄   (exact: SVD with a rank cut-off; or damped:
    N = I − J̄ᵀ (J̄ J̄ᵀ + λ I)⁻¹ J̄),
terms without a level (priors, joint limits) are neither filtered nor filtering. A filtered gradient is the
gradient of no density: then `exact_gradient` is False; `log_prob` is always the unfiltered log p̃.

Task parameters: a target built with `task_dim` and `bind` is p̃(x | y); every evaluation takes y (N, task_dim)
(one row per configuration, or one row for all) and `bind(Y)` sets the experts' per-sample parameters
(e.g. a frame-position expert's mean) before the terms are evaluated.
"""

import numpy as np

from pinvi.errors import NonFiniteError, check_batch
from pinvi.robot.kinematics import Kinematics, Needs


class Term:
    """One factor p_m(T_m(x)) of the product: a transformation, an expert on its output, and options.

    level: None (plain factor) or a priority level (0 highest); at: an IK projection whose output the
    transformation is evaluated at (None: at x itself).
    """

    def __init__(self, transformation, expert, *, level=None, at=None, name=None):
        if level is not None and (not isinstance(level, (int, np.integer)) or level < 0):
            raise ValueError(f"level must be None or a non-negative integer, got {level!r}")
        self.transformation, self.expert, self.level, self.at = transformation, expert, level, at
        self.name = name or transformation.name

    def __repr__(self):
        return f"Term({self.name!r}, {type(self.expert).__name__}, level={self.level})"


class Target:
    """Unnormalised density on the chart of a robot, built from terms; batched value and gradient."""

    def __init__(self, robot, terms, *, temperature=1.0, projector="exact", damping=1e-6, rcond=1e-9,
                 name=None, task_dim=None, bind=None):
        if not terms:
            raise ValueError("a target needs at least one term")
        if projector not in ("exact", "damped"):
            raise ValueError(f"projector must be 'exact' or 'damped', got {projector!r}")
        self.robot, self.terms = robot, list(terms)
        self.dim = robot.nv
        self.name = name or robot.name
        self.temperature = temperature
        self.projector, self.damping, self.rcond = projector, damping, rcond
        self.evaluations = 0
        if (task_dim is None) != (bind is None):
            raise ValueError("a task parameter needs both task_dim and bind (a function Y -> None that sets "
                             "the experts' per-sample parameters)")
        self.task_dim, self.bind = task_dim, bind
        names = [t.name for t in self.terms]
        if len(set(names)) != len(names):
            raise ValueError(f"term names must be unique, got {names}")
        self._groups = {}                      # projection (or None) -> (needs, [terms])
        for t in self.terms:
            needs = t.transformation.needs(robot)
            if t.expert.dim != t.transformation.dim:
                raise ValueError(f"term {t.name!r}: expert dimension {t.expert.dim} does not match the "
                                 f"transformation's output dimension {t.transformation.dim}")
            if t.at is not None:
                t.at.needs(robot)
            prev, members = self._groups.get(t.at, (Needs(), []))
            self._groups[t.at] = (prev | needs, members + [t])
        self.levels = sorted({t.level for t in self.terms if t.level is not None})
        self.exact_gradient = len(self.levels) < 2
        # full Jacobians are needed only of the terms whose Jacobians filter lower levels
        self._need_jacobian = set() if self.exact_gradient else {
            t.name for t in self.terms if t.level is not None and t.level < self.levels[-1]}

    @property
    def temperature(self):
        return self._temperature

    @temperature.setter
    def temperature(self, value):
        if not np.isfinite(value) or value <= 0:
            raise ValueError(f"temperature must be positive and finite, got {value}")
        self._temperature = float(value)

    # ------------------------------------------------------------------------------ evaluation
    def _kinematics(self, X):
        """One Kinematics per group of terms (x itself, and each IK projection)."""
        robot = self.robot
        Q = robot.to_q(X)
        tangent = robot.chart_tangent(X)
        out = {}
        for at, (needs, _) in self._groups.items():
            if at is None:
                out[at] = Kinematics(robot, X, Q=Q, tangent=tangent, needs=needs)
            else:
                Qn, Tn = at.project(robot, Q, tangent)
                out[at] = Kinematics(robot, Q=Qn, tangent=Tn, needs=needs)
        return out

    def _bind(self, X, y):
        """Check the task parameters y (N, task_dim) and set the experts' per-sample parameters from them."""
        if self.task_dim is None:
            if y is not None:
                raise ValueError(f"target {self.name!r} has no task parameter, but y was given")
            return
        if y is None:
            raise ValueError(f"target {self.name!r} needs its task parameter y (N, {self.task_dim})")
        Y = check_batch("y", y, self.task_dim)
        if Y.shape[0] == 1 and X.shape[0] > 1:
            Y = np.repeat(Y, X.shape[0], axis=0)
        if Y.shape[0] != X.shape[0]:
            raise ValueError(f"y has {Y.shape[0]} rows but x has {X.shape[0]}")
        self.bind(Y)

    def _term_loop(self, X, grad, y):
        """Yield (term, kin, u, log p_m(u), ∂ log p_m/∂u or None, dT/dx or None) for every term."""
        self._bind(X, y)
        kins = self._kinematics(X)
        for at, (_, members) in self._groups.items():
            kin = kins[at]
            for t in members:
                u, J = t.transformation.evaluate(kin, jacobian=grad and t.name in self._need_jacobian)
                if grad:
                    lp, du = t.expert.log_prob_and_grad(u)
                else:
                    lp, du = t.expert.log_prob(u), None
                yield t, kin, u, lp, du, J

    def _check(self, t, X, lp, g=None):
        bad = ~np.isfinite(lp) if g is None else ~(np.isfinite(lp) & np.all(np.isfinite(g), axis=1))
        if np.any(bad):
            n = int(np.argmax(bad))
            raise NonFiniteError(f"term {t.name!r} gave a non-finite log-density or gradient at "
                                 f"sample {n} (x = {np.array2string(X[n], precision=4)})")

    def evaluate_terms(self, X, grad=True, y=None):
        """Per term: (u = T(x) (N, d), log p_m(u) (N,), ∂ log p_m/∂x (N, nv) or None, dT/dx or None).

        Values are unscaled by the temperature; dT/dx is kept only for terms whose Jacobian filters others.
        """
        X = check_batch("x", X, self.dim)
        out = {}
        for t, kin, u, lp, du, J in self._term_loop(X, grad, y):
            g = t.transformation.vjp(kin, du, J) if grad else None
            self._check(t, X, lp, g)
            out[t.name] = (u, lp, g, J)
        return out

    def log_prob(self, X, y=None):
        """log p̃(x) (unfiltered, tempered by 1/T): (N,); y: task parameters (N, task_dim) if the target has them."""
        X = check_batch("x", X, self.dim)
        terms = self.evaluate_terms(X, grad=False, y=y)
        self.evaluations += X.shape[0]
        return sum(lp for _, lp, _, _ in terms.values()) / self._temperature

    def log_prob_and_grad(self, X, filtered=True, y=None):
        """log p̃(x) (N,) and its gradient (N, nv); with priorities and filtered=True, the filtered one."""
        X = check_batch("x", X, self.dim)
        self.evaluations += X.shape[0]
        if filtered and not self.exact_gradient:
            terms = self.evaluate_terms(X, grad=True, y=y)
            lp = sum(v[1] for v in terms.values())
            return lp / self._temperature, self._filtered_gradient(terms) / self._temperature
        # the plain gradient: cotangents pulled back to v are summed per kinematics and composed once
        lp, g, g_v, parts = 0.0, 0.0, {}, []
        for t, kin, u, lp_t, du, J in self._term_loop(X, True, y):
            gt, space = t.transformation.pullback(kin, du, J)
            parts.append((t, lp_t, gt))
            lp = lp + lp_t
            if space == "v":
                g_v[id(kin)] = (kin, g_v[id(kin)][1] + gt if id(kin) in g_v else gt)
            else:
                g = g + gt
        for kin, gv in g_v.values():
            g = g + kin.tangent.apply(gv)
        if not (np.all(np.isfinite(lp)) and np.all(np.isfinite(g))):
            for t, lp_t, gt in parts:                  # name the term it came from
                self._check(t, X, lp_t, gt)
            raise NonFiniteError("the target's log-density or gradient is non-finite (summing the terms)")
        return lp / self._temperature, g / self._temperature

    def cost(self, X, y=None):
        """c(x) = −log p̃(x)."""
        return -self.log_prob(X, y=y)

    # ------------------------------------------------------------------------------ priorities
    def _filtered_gradient(self, terms):
        g = sum(terms[t.name][2] for t in self.terms if t.level is None)
        g = 0.0 if isinstance(g, int) else g
        J_above = []
        for level in self.levels:
            members = [t for t in self.terms if t.level == level]
            g_l = sum(terms[t.name][2] for t in members)
            if J_above:
                g_l = self.nullspace_filter(np.concatenate(J_above, axis=1), g_l)
            g = g + g_l
            J_above += [terms[t.name][3] for t in members]
        return g

    def nullspace_filter(self, J, g):
        """g N with N = I − J⁺J (exact, SVD rank cut-off rcond·σ_max) or the damped variant. J: (N, m, nv)."""
        if self.projector == "damped":
            A = J @ np.swapaxes(J, 1, 2) + self.damping * np.eye(J.shape[1])
            Jg = np.einsum("nmk,nk->nm", J, g)
            return g - np.einsum("nmk,nm->nk", J, np.linalg.solve(A, Jg[..., None])[..., 0])
        _, s, Vt = np.linalg.svd(J, full_matrices=False)
        keep = s > self.rcond * np.maximum(s[:, :1], 1e-300)
        Vg = np.einsum("nrk,nk->nr", Vt, g) * keep
        return g - np.einsum("nrk,nr->nk", Vt, Vg)

    def __repr__(self):
        return f"Target({self.name!r}, nv={self.dim}, terms={[t.name for t in self.terms]})"
