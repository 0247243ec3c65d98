"""Warm starts for inverse kinematics (`pinvi.ik.solve_ik`) from fitted models, the baselines, and the polish of
conditional samples.

Starts (each returns chart points X (N, nv), one per query unless said otherwise):

* `uniform_starts(lower, upper, n, rng)`: uniform in a finite box (the joint box; a free-flyer's base in a box of
  the caller's choice);
* `posture_starts(robot, n, name)`: the robot's posture `name` (an SRDF posture, "neutral", or x = 0);
* `mixture_starts(q, n, rng)`: samples of a fitted mixture q(x) (any family);
* `conditional_starts(model, Y, rng)`: one sample of a conditional model q(x | y) per row of Y (N, dy), drawn for
  all rows at once (the gates, the component means W_k y + c_k and the factors batched over the queries);
* `LinearisedProduct(q, target, term, ...)`: the product q_A(x) · N(y | T(x), σ²) of a precomputed mixture q_A (the
  general constraints, e.g. feet and balance) with an objective on T (e.g. a gripper position), T linearised at
  each component's mean, T(x) ≈ T(μ_a) + J_a (x − μ_a): the objective as a Gaussian preference on the joint space
  per component, multiplied in closed form (`pinvi.distributions.product.observe`). The Jacobians, the Kalman gains
  and the updated factors do not depend on y and are computed once; for a batch of queries only the component
  weights π_a N(y | T(μ_a), J_a Σ_a J_aᵀ + σ² I) and the shifted means μ_a + K_a (y − T(μ_a)) are new.
  `.sample(Y, rng)` one start per query, `.at(y)` the product as a `GaussianMixture`; `.variational(y)` the
  product fitted per component by expected Gauss–Newton (the objective's curvature averaged over each component
  instead of taken at its mean, weights from each component's ELBO): about a hundred evaluations per component,
  much closer to a direct fit where the objective bends across q_A's components.

`polish(problem, model, y, n, rng, iters)`: n samples of q(x | y) followed by at most `iters` IK steps each (the
minimum-norm Gauss–Newton step moves a sample only across the constraints, so the samples keep their spread along
the solution set): an `IKResult`.

Also: `scale_components(q, target)` (each component's covariance scaled by the factor a locally quadratic model of
the target prefers, from Stein's lemma: a cheap correction of a product whose components are too wide where the
objective is curved), `reweight_components(q, target)` (the weights moved to the ELBO's optimum for fixed
components by a mirror-descent step), `drop_terms(problem, names)` (the general constraints of a problem, e.g. talos34 without its
gripper) and `fitted_model(problem, path)` (a saved model, or fit and save it).
"""

import time
from dataclasses import replace

import numpy as np
from scipy.special import log_softmax, logsumexp

from pinvi.distributions import ConditionalGaussianMixture, GaussianMixture
from pinvi.distributions.product import ProductInfo, innovation_factor, kalman_update, log_evidence, observe, prune
from pinvi.errors import check_batch, check_finite
from pinvi.ik import solve_ik, term_jacobians
from pinvi.linalg import covariance_factor_of_precision, tri_inv
from pinvi.target import Target

__all__ = ["fitted_model", "drop_terms", "uniform_starts", "posture_starts", "mixture_starts", "ConditionalStarts",
           "conditional_starts", "LinearisedProduct", "scale_components", "reweight_components",
           "polish"]


def fitted_model(problem, path, seed=0, log=None, **settings):
    """The model of `problem` saved at `path` (an .npz written by `pinvi fit` or by this function); if there is none,
    fit it with `pinvi.solve(problem, seed=seed, **settings)` (the problem's recipe), save it there and say so
    through `log` (a function of one line). A file of another problem is refused (ValueError)."""
    from pathlib import Path

    from pinvi.distributions import load
    from pinvi.inference.solver import solve
    path = Path(path)
    if path.is_file():
        model = load(path)
        stored = model.metadata.get("problem")
        if stored is not None and stored != problem.name:
            raise ValueError(f"{path} holds a model of {stored!r}, not of {problem.name!r}")
        return model
    if log is not None:
        log(f"no model at {path}: fitting {problem.name} with its recipe (seed {seed}); this takes a while")
    t0 = time.perf_counter()
    result = solve(problem, seed=seed, progress=False, **settings)
    path.parent.mkdir(parents=True, exist_ok=True)
    result.model.save(path, metadata={"problem": problem.name, "seed": int(seed), "q_ref": problem.robot.q_ref})
    if log is not None:
        log(f"fitted {problem.name} in {time.perf_counter() - t0:.0f} s ({result.status}); saved to {path}")
    return result.model


def drop_terms(problem, names, name=None):
    """The same (unconditional) problem without the terms `names` and their checks, e.g. talos34 without its
    gripper: the general constraints (feet, balance, limits) whose mixture q_A is precomputed once."""
    target = problem.target
    if getattr(target, "task_dim", None) is not None:
        raise ValueError("drop_terms takes an unconditional problem (e.g. talos34, not talos34c)")
    names = [names] if isinstance(names, str) else list(names)
    unknown = sorted(set(names) - {t.name for t in target.terms})
    if unknown:
        raise KeyError(f"{problem.name} has no terms {unknown}; its terms are {[t.name for t in target.terms]}")
    terms = [t for t in target.terms if t.name not in names]
    label = name or f"{problem.name}-without-{'+'.join(names)}"
    new = Target(target.robot, terms, temperature=target.temperature, projector=target.projector,
                 damping=target.damping, rcond=target.rcond, name=label)
    return replace(problem, name=label, target=new, checks={k: v for k, v in problem.checks.items() if k not in names},
                   description=f"{problem.description}, without {', '.join(names)}")


def _rng(rng):
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _count(n):
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be a non-negative int, got {n!r}")
    return int(n)


def uniform_starts(lower, upper, n, rng=None):
    """n points uniform in the box [lower, upper] (finite, (D,) each)."""
    lo, hi = check_finite("lower", lower).reshape(-1), check_finite("upper", upper).reshape(-1)
    if lo.shape != hi.shape or np.any(hi < lo):
        raise ValueError(f"lower and upper must have the same shape with upper >= lower, got {lo.shape}, {hi.shape}")
    return lo + _rng(rng).random((_count(n), lo.size)) * (hi - lo)


def posture_starts(robot, n, name="neutral"):
    """n copies of the chart point of posture `name` ("zero" for x = 0, the chart origin)."""
    x = np.zeros(robot.nv) if name == "zero" else np.asarray(robot.posture_x(name), float)
    return np.tile(x, (_count(n), 1))


def mixture_starts(q, n, rng=None):
    """n samples of a fitted mixture q(x) (n, D)."""
    return q.sample(_count(n), _rng(rng))


class ConditionalStarts:
    """One sample of q(x | y_i) per row of Y, for all rows at once; the model's arrays (slopes, offsets, factors
    in its normalised task units) are read once, so that single queries cost little: `starts(Y, rng)`."""

    def __init__(self, model):
        if not isinstance(model, ConditionalGaussianMixture):
            raise ValueError(f"model must be a ConditionalGaussianMixture, got {type(model).__name__}")
        self.model = model
        p = model.params
        self.W, self.c, self.chol = p["W"].copy(), p["c"].copy(), model.chol

    def __call__(self, Y, rng=None):
        model = self.model
        Y = model.check_y(Y)
        rng = _rng(rng)
        Yt = model.normalise(Y)
        logh = log_softmax(model.gate_scores(Yt)[0], axis=1)                # (N, K)
        cdf = np.cumsum(np.exp(logh), axis=1)
        k = np.minimum((cdf < (rng.random(len(Y)) * cdf[:, -1])[:, None]).sum(1), model.n_components - 1)
        mean = np.einsum("nde,ne->nd", self.W[k], Yt) + self.c[k]
        return mean + np.einsum("nde,ne->nd", self.chol[k], rng.standard_normal(mean.shape))


def conditional_starts(model, Y, rng=None):
    """One sample of q(x | y_i) per row of Y (N, dy), all rows at once: (N, D) (`ConditionalStarts`)."""
    return ConditionalStarts(model)(Y, rng)


class LinearisedProduct:
    """q_A(x) · N(y | T(x), σ² I) with T linearised at each component mean of q_A (module docstring).

    q: a `GaussianMixture` on the target's chart (q_A); target: a target with terms (its robot and kinematics);
    term: the name of the term whose transformation is T (its expert is not used); std: σ of the objective.
    """

    def __init__(self, q, target, term, std):
        if not isinstance(q, GaussianMixture):
            raise ValueError(f"q must be a GaussianMixture, got {type(q).__name__}")
        if not std > 0:
            raise ValueError(f"std must be positive, got {std}")
        names = [t.name for t in target.terms]
        if term not in names:
            raise KeyError(f"the target has no term {term!r}; its terms are {names}")
        t0 = time.perf_counter()
        tj = term_jacobians(target, q.means)
        u, _, _, J = tj.terms[term]
        self.q, self.std, self.term, self.target = q, float(std), term, target
        self.T, self.J = u.copy(), J.copy()                                    # (K, m), (K, m, D)
        K, m, D = J.shape
        self.R = np.broadcast_to(self.std ** 2 * np.eye(m), (K, m, m))
        Sigma = q.covariances
        self._C, SJt = innovation_factor(Sigma, J, self.R)
        self.gain, cov = kalman_update(Sigma, J, self.R, self._C, SJt)        # (K, D, m), (K, D, D)
        self.chol = np.linalg.cholesky(cov)
        self.seconds = time.perf_counter() - t0                                # the precomputation

    @property
    def n_components(self):
        return self.q.n_components

    def log_weights(self, Y):
        """log of the normalised product weights per query, (N, K), and log ∫ q_A N(y | T, σ²) per query (N,)."""
        Y = check_batch("y", Y, self.T.shape[1])
        lw = self.q.log_weights + log_evidence(self._C, Y[:, None, :] - self.T[None])   # (N, K)
        norm = logsumexp(lw, axis=1)
        return lw - norm[:, None], norm

    def sample(self, Y, rng=None):
        """One sample of the product per row of Y (N, m): (N, D)."""
        rng = _rng(rng)
        Y = check_batch("y", Y, self.T.shape[1])
        lw, _ = self.log_weights(Y)
        cdf = np.cumsum(np.exp(lw), axis=1)
        k = np.minimum((cdf < (rng.random(len(Y)) * cdf[:, -1])[:, None]).sum(1), self.n_components - 1)
        mean = self.q.means[k] + np.einsum("ndm,nm->nd", self.gain[k], Y - self.T[k])
        return mean + np.einsum("nde,ne->nd", self.chol[k], rng.standard_normal(mean.shape))

    def _relinearised(self, y, iterations):
        """The iterated Kalman update per component (in q_A's order): the points x (K, D) where T was last
        linearised, T(x) (K, m) and its Jacobian (K, m, D); `iterations` · K evaluations of the target."""
        q, mu = self.q, self.q.means
        T, J, x, Sigma = self.T, self.J, mu, None
        for _ in range(int(iterations)):
            if Sigma is None:
                Sigma = q.covariances
            C, SJt = innovation_factor(Sigma, J, self.R)
            gain, _ = kalman_update(Sigma, J, self.R, C, SJt)
            x = mu + np.einsum("kdm,km->kd", gain, y - T - np.einsum("kmd,kd->km", J, mu - x))
            tj = term_jacobians(self.target, x)
            T, J = tj.terms[self.term][0], tj.terms[self.term][3]
        return x, T, J

    def at(self, y, max_components=None, mass=None, iterations=0, return_info=False):
        """The product at one y (m,) as a `GaussianMixture` (pruned as `pinvi.distributions.product.prune`).

        iterations: re-linearisations of T at each component's updated mean (the iterated Kalman update: a
        Gauss–Newton minimisation of ½‖x − μ_a‖²_{Σ_a⁻¹} + ½‖y − T(x)‖²/σ² per component), each costing K
        evaluations of the target; 0 is the closed-form product with T linearised at the means of q_A.
        """
        y = check_finite("y", y).reshape(-1)
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
            raise ValueError(f"iterations must be a non-negative int, got {iterations!r}")
        x, T, J = self._relinearised(y, iterations)
        offset = T - np.einsum("kmd,kd->km", J, x)
        out = observe(self.q, J, y, self.R, offset=offset, max_components=max_components, mass=mass,
                      return_info=return_info)
        if return_info:
            out[1].evaluations = int(iterations) * self.n_components
        return out

    def variational(self, y, rounds=5, n=16, beta=0.7, iterations=3, rng=None, max_components=None, mass=None,
                    return_info=False):
        """The product at one y (m,) fitted per component by expected Gauss–Newton: a `GaussianMixture`.

        For component a of q_A, N(μ_a, Σ_a), and ℓ(x) = log N(y | T(x), σ² I), the Gaussian q_a = N(m, Λ⁻¹) that
        maximises F_a = E_q[log N(x | μ_a, Σ_a) + ℓ(x)] + H[q] has Λ = Σ_a⁻¹ + E_q[−∇²ℓ] and Σ_a⁻¹ (μ_a − m) +
        E_q[∇ℓ] = 0 (the Gaussian variational fixed point). With the Gauss–Newton curvature JᵀJ/σ² of ℓ, averaged
        over q instead of taken at one point, the component narrows where T bends across it (the linearisation at
        its mean, `at`, keeps q_A's width along the directions T does not see at the mean, and misses y there).
        Starting from the iterated Kalman update (`iterations`, as `at`), `rounds` damped natural-gradient steps

            Λ ← (1 − β) Λ + β (Σ_a⁻¹ + Ê[J(x)ᵀ J(x)] / σ²),
            m ← m + β Λ⁻¹ (Σ_a⁻¹ (μ_a − m) + Ê[J(x)ᵀ (y − T(x))] / σ²),

        the expectations from n antithetic samples of the current q_a (exact for a linear T: one round with β = 1
        is then the closed-form product). The weights are π_a exp(F_a) normalised, F_a = −KL(q_a ‖ N(μ_a, Σ_a)) +
        Ê[ℓ] from n fresh samples: the weights of the ELBO of q_A(x) N(y | T(x), σ²) for fixed components that
        do not overlap, and log Σ_a π_a exp(F_a) ≤ log ∫ q_A(x) N(y | T(x), σ²) dx (the info's log_normaliser; an
        equality when T is linear). Costs K (iterations + rounds · n + n) evaluations of the target (its kinematics
        with Jacobians). Pruned as `pinvi.distributions.product.prune`; with return_info also a `ProductInfo`.
        """
        y = check_finite("y", y).reshape(-1)
        for name, v, least in (("rounds", rounds, 0), ("iterations", iterations, 0), ("n", n, 2)):
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < least:
                raise ValueError(f"{name} must be an int >= {least}, got {v!r}")
        if n % 2:
            raise ValueError(f"n must be even (antithetic pairs), got {n}")
        if not 0 < beta <= 1:
            raise ValueError(f"beta (the step) must be in (0, 1], got {beta!r}")
        rng = _rng(rng)
        q, s2, n = self.q, self.std ** 2, int(n)
        mu, La = q.means, q.chol
        K, D = mu.shape
        La_inv = tri_inv(La, "q_A's factor")
        prior = np.swapaxes(La_inv, 1, 2) @ La_inv                              # Σ_a⁻¹
        m, T, J = self._relinearised(y, iterations)
        lam = prior + np.einsum("kmd,kme->kde", J, J) / s2

        def draw(L):
            eta = rng.standard_normal((K, n // 2, D))
            return m[:, None, :] + np.einsum("kab,knb->kna", L, np.concatenate([eta, -eta], axis=1))

        for _ in range(int(rounds)):
            X = draw(covariance_factor_of_precision(lam))
            tj = term_jacobians(self.target, X.reshape(-1, D))
            u, Jx = tj.terms[self.term][0].reshape(K, n, -1), tj.terms[self.term][3].reshape(K, n, -1, D)
            grad = np.einsum("kde,ke->kd", prior, mu - m) + np.einsum("knmd,knm->kd", Jx, y - u) / (n * s2)
            lam = (1.0 - beta) * lam + beta * (prior + np.einsum("knmd,knme->kde", Jx, Jx) / (n * s2))
            lam = 0.5 * (lam + np.swapaxes(lam, 1, 2))
            m = m + beta * np.linalg.solve(lam, grad[..., None])[..., 0]
        L = covariance_factor_of_precision(lam)
        u = self.target.evaluate_terms(draw(L).reshape(-1, D), grad=False)[self.term][0].reshape(K, n, -1)
        ell = -0.5 * np.sum((y - u) ** 2, axis=-1).mean(1) / s2 - 0.5 * y.size * np.log(2.0 * np.pi * s2)
        # KL(N(m, L Lᵀ) ‖ N(μ_a, Σ_a)) = ½ (tr(Σ_a⁻¹ L Lᵀ) + ‖La⁻¹ (μ_a − m)‖² − D + log|Σ_a| − log|L Lᵀ|)
        w = np.einsum("kab,kb->ka", La_inv, mu - m)
        half_logdet = np.sum(np.log(np.diagonal(La, axis1=1, axis2=2)) - np.log(np.diagonal(L, axis1=1, axis2=2)), 1)
        kl = 0.5 * (np.sum((La_inv @ L) ** 2, axis=(1, 2)) + np.sum(w * w, axis=1) - D) + half_logdet
        lw = q.log_weights - kl + ell
        idx, dropped = prune(lw, max_components, mass)
        out = GaussianMixture(m[idx], chol=L[idx], logits=lw[idx] - logsumexp(lw[idx]), metadata=dict(q.metadata))
        if not return_info:
            return out
        return out, ProductInfo(float(logsumexp(lw)), K, len(idx), dropped,
                                K * (int(iterations) + int(rounds) * n + n))


def scale_components(q, target, n=64, rounds=2, rng=None, limits=(0.25, 4.0)):
    """q with each component's covariance scaled by c_k, the scale a locally quadratic model of the target prefers:
    for q_k = N(μ_k, c Σ_k), min_c −(D/2) log c + E[−log p̃] gives c = D / tr(H̄ Σ_k), and by Stein's lemma
    tr(H̄ c Σ_k) = E[(x − μ_k)ᵀ ∇(−log p̃)(x)] under q_k; `rounds` fixed-point updates c_k ← c_k D / that estimate
    from n samples per component (each factor limited to `limits`). Costs rounds · n · K target evaluations.
    Returns (the scaled `GaussianMixture`, c (K,))."""
    if not isinstance(q, GaussianMixture):
        raise ValueError(f"q must be a GaussianMixture, got {type(q).__name__}")
    rng = _rng(rng)
    L, mu = q.chol, q.means
    K, D = mu.shape
    c = np.ones(K)
    for _ in range(int(rounds)):
        eta = rng.standard_normal((K, int(n), D))
        dX = np.sqrt(c)[:, None, None] * np.einsum("kab,knb->kna", L, eta)
        _, g = target.log_prob_and_grad((mu[:, None, :] + dX).reshape(-1, D))
        tr = -np.einsum("kna,kna->k", dX, g.reshape(K, int(n), D)) / int(n)
        c = c * np.clip(D / np.maximum(tr, 1e-12), *limits)
    return GaussianMixture(mu, chol=np.sqrt(c)[:, None, None] * L, logits=q.log_weights,
                           metadata=dict(q.metadata)), c


def reweight_components(q, target, n=64, rounds=1, rng=None):
    """q with its weights moved towards the ELBO's optimum for its fixed components: `rounds` mirror-descent steps
    log π_k ← log π_k + E_{q_k}[log p̃ − log q] (normalised), the expectation from n samples per component (at the
    optimum it is the same for every k). Corrects weights that came from an approximation of the target (e.g. the
    linearised evidence of a product). Costs rounds · n · K target evaluations; returns the `GaussianMixture`."""
    if not isinstance(q, GaussianMixture):
        raise ValueError(f"q must be a GaussianMixture, got {type(q).__name__}")
    rng = _rng(rng)
    mu, L = q.means, q.chol
    K, D = mu.shape
    lw = q.log_weights.copy()
    for _ in range(int(rounds)):
        X = (mu[:, None, :] + np.einsum("kab,knb->kna", L, rng.standard_normal((K, int(n), D)))).reshape(-1, D)
        cur = GaussianMixture(mu, chol=L, logits=lw)
        gain = (target.log_prob(X) - cur.log_prob(X)).reshape(K, int(n)).mean(1)
        lw = log_softmax(lw + gain - gain.max())
    return GaussianMixture(mu, chol=L, logits=lw, metadata=dict(q.metadata))


def polish(problem, model, y, n, rng=None, iters=3, **options):
    """n samples of q(x | y) (a `ConditionalGaussianMixture` at one task parameter y), each followed by at most
    `iters` IK steps on the conditional problem's target at y (`pinvi.ik.solve_ik`, its success checks; options go
    to it): an `IKResult` whose `seconds` include the sampling. Rows that pass at once are not moved."""
    t0 = time.perf_counter()
    y = check_finite("y", y).reshape(-1)
    X0 = model.sample(y, _count(n), _rng(rng))
    res = solve_ik(problem, X0, y, max_iters=int(iters), **options)
    res.seconds = time.perf_counter() - t0
    return res
