"""The objectives the loop minimises, with their hand-derived gradients: the mixture −ELBO and the conditional
−ELBO of a mixture of experts q(x | y); and the fresh-sample estimate of −ELBO the figures are reported with.

**Mixture −ELBO.** L(λ) = E_q[log q(x) − log p̃(x)] = Σ_k π_k E_{q_k}[log q(x) − log p̃(x)], estimated with S
reparameterised samples per component, x_{k,s} = T_k(L_k η_{k,s}), η ~ N(0, I):

    L̂ = Σ_k π_k m_k,    m_k = (1/S) Σ_s [log q(x_{k,s}) − log p̃(x_{k,s})].

Its exact gradient (for fixed η) has, with w_{k,s} = π_k / S and r_j(x) = π_j q_j(x) / q(x):

- the weight term Σ_k ∂π_k/∂a_i m_k = π_i (m_i − L̂) on the logits a;
- the path term Σ_{k,s} w_{k,s} (∇_x log q − ∇_x log p̃)(x_{k,s})ᵀ ∂x_{k,s}/∂λ_k;
- the score term Σ_{k,s} w_{k,s} ∂ log q(x)/∂λ at fixed x = x_{k,s}
  = Σ_{k,s} w_{k,s} Σ_j r_j(x_{k,s}) [∂ log π_j/∂λ + ∂ log q_j(x_{k,s})/∂λ_j]
  (zero in expectation, but part of the estimator's derivative).

A target is any object with `dim`, `log_prob(X)`, `log_prob_and_grad(X)` → ((N,), (N, dim)) and
`exact_gradient`; it is called once per step on all K·S samples stacked (component-major). The family's side
goes through the public family protocol of `pinvi.distributions.base.Mixture` only.

**Conditional −ELBO** (the paper's "Conditional distribution: Mixture of experts"):

    L(λ) = E_{p(y)} Σ_k h_k(y) E_{q_k(·|y)}[log q(x | y) − log p̃(x | y)],

per step at Ny task parameters y⁽ⁿ⁾ ~ p(y) and S samples per task and component, x_{n,k,s} = μ_k(y⁽ⁿ⁾) + L_k η,
μ_k(y) = W_k ỹ + c_k (ỹ the normalised y); L̂ = (1/Ny) Σ_n Σ_k h_nk m_nk. Its exact gradient for fixed (y, η),
with g_nk the unnormalised log-gates, w_nks = h_nk / (Ny S) and r_j(x | y) = h_j(y) q_j(x | y) / q(x | y):
the weight term (1/Ny) h_ni (m_ni − Σ_k h_nk m_nk) on the log-gates; the path term Σ w_nks (∇_x log q −
∇_x log p̃)ᵀ ∂x/∂λ_k with ∂x/∂c_k = I, ∂x/∂W_k = (· ỹ_nᵀ), ∂x/∂L_k = (· ηᵀ); the score term at fixed x; the
log-gates' gradient chained to the gates' parameters. With score=False the score term is left out in both
("sticking the landing", Roeder et al. 2017: unbiased, and of zero variance when q ∝ p̃).

The loop sees an objective as `ELBO(target)` or `ConditionalELBO(target, sampler, tasks)`:
`estimate(model, samples, rng, score)` → (value, grads, info), `statistics(model, counts, rng)` (samples and
gradients per component for the natural-gradient rule), `temperature`, `evaluations_per_step(model, samples)`.
"""

import time
from typing import NamedTuple

import numpy as np
from scipy.special import log_softmax

from pinvi.errors import NonFiniteError, check_finite
from pinvi.linalg import chol_raw_grad
from pinvi.tasks import check_task_target, draw_tasks

__all__ = ["ELBO", "ConditionalELBO", "neg_elbo_and_grad", "conditional_neg_elbo_and_grad", "checked_target_call",
           "draw_eta", "draw_eta_conditional", "neg_elbo", "NegElbo"]


def _check_target(mixture, target):
    for name in ("dim", "log_prob", "log_prob_and_grad"):
        if not hasattr(target, name):
            raise ValueError(f"target must have a {name!r} member (dim, log_prob, log_prob_and_grad, "
                             f"exact_gradient), {type(target).__name__} has not")
    if int(target.dim) != mixture.dim:
        raise ValueError(f"target.dim = {target.dim} does not match the mixture's dimension {mixture.dim}")


def _component_list(bad_rows, S):
    comps = sorted(set((np.asarray(bad_rows) // S).tolist()))
    return comps if len(comps) <= 10 else comps[:10] + ["..."]


def draw_eta(mixture, n_samples, rng=None):
    """Standard normal noise (K, S, D) for `neg_elbo_and_grad`."""
    rng = np.random.default_rng() if rng is None else rng
    return rng.standard_normal((mixture.n_components, int(n_samples), mixture.dim))


def _noise(eta, shape, n_samples, draw, what):
    """The standard normal noise of an estimate: drawn (`draw(S)`) for S = n_samples, or the given eta checked
    against `shape` (None marks the samples axis S ≥ 1, which must equal n_samples when both are given)."""
    if eta is None:
        if n_samples is None:
            raise ValueError(f"give n_samples ({what}) or eta")
        if isinstance(n_samples, (bool, np.bool_)) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
            raise ValueError(f"n_samples must be a positive int, got {n_samples!r}")
        return draw(int(n_samples))
    eta = np.asarray(eta, dtype=float)
    axis = shape.index(None)
    want = "(" + ", ".join("S" if d is None else str(d) for d in shape) + ")"
    if eta.ndim != len(shape) or any(d is not None and e != d for e, d in zip(eta.shape, shape)) \
            or eta.shape[axis] < 1:
        raise ValueError(f"eta must have shape {want} with S >= 1, got {eta.shape}")
    if n_samples is not None and eta.shape[axis] != n_samples:
        raise ValueError(f"eta has {eta.shape[axis]} {what} but n_samples = {n_samples}")
    if not np.all(np.isfinite(eta)):
        raise NonFiniteError("eta (the noise) has non-finite entries")
    return eta


def checked_target_call(target, X, where, **kwargs):
    """(log p̃ (N,), ∇ log p̃ (N, D), seconds) at the samples X (N, D) from `target.log_prob_and_grad(X,
    **kwargs)`, checked: ValueError on wrong shapes, NonFiniteError naming `where(bad rows)` on a non-finite
    value or gradient."""
    N, D = X.shape
    t = time.perf_counter()
    log_p, grad_p = target.log_prob_and_grad(X, **kwargs)
    seconds = time.perf_counter() - t
    log_p = np.asarray(log_p, dtype=float)
    grad_p = np.asarray(grad_p, dtype=float)
    if log_p.shape != (N,) or grad_p.shape != (N, D):
        raise ValueError(f"target.log_prob_and_grad returned shapes {log_p.shape}, {grad_p.shape} "
                         f"for a batch of {N}; expected ({N},), ({N}, {D})")
    bad = np.flatnonzero(~(np.isfinite(log_p) & np.all(np.isfinite(grad_p), axis=1)))
    if bad.size:
        what = "log_prob" if not np.all(np.isfinite(log_p[bad])) else "gradient"
        raise NonFiniteError(f"the target returned a non-finite {what} at {bad.size} of {N} samples, from "
                             f"{where(bad)}")
    return log_p, grad_p, seconds


def neg_elbo_and_grad(mixture, target, n_samples=None, rng=None, eta=None, score=True):
    """The reparameterised estimate of −ELBO = E_q[log q − log p̃] and its exact gradient.

    mixture: a `pinvi.distributions.Mixture`; target: see the module docstring;
    n_samples: S, samples per component (may be omitted when eta is given);
    rng: numpy Generator for the noise (default: a fresh one); eta: the noise (K, S, D) itself
    (common random numbers), which overrides rng;
    score: include the score term (the derivative through log q's own dependence on λ at fixed x),
    so that the gradient is the exact derivative of the estimate (default). With score=False it is
    left out: the gradient is then no longer the estimate's derivative, but it is still unbiased (the
    term has expectation E_q[∂ log q/∂λ] = 0) and has lower variance near the optimum (zero variance
    when q ∝ p̃: the "sticking the landing" estimator of Roeder et al. 2017).

    Returns (value, grads, info): grads has the keys and shapes of `mixture.params` (gradient wrt the
    unconstrained parameters); info holds
      values (K,)        m_k = mean_s [log q − log p̃](x_{k,s}), value = Σ π_k m_k
      X (K·S, D)         the samples, component-major (X.reshape(K, S, D)[k] are component k's)
      eta (K, S, D)      the noise used
      log_p (K·S,)       log p̃(X);  grad_log_p (K·S, D) its gradient as returned by the target
      log_q (K·S,)       log q(X)
      entropy            Σ_k π_k mean_s [−log q(x_{k,s})]  (an estimate of H(q) = E_q[−log q])
      expected_log_p     Σ_k π_k mean_s log p̃(x_{k,s})
      evaluations        K·S target evaluations (value and gradient) spent
      exact_gradient     target.exact_gradient
      score              whether the score term is in the gradient
      target_seconds, total_seconds   wall-clock of the target call and of the whole function
    """
    t0 = time.perf_counter()
    _check_target(mixture, target)
    K, D = mixture.n_components, mixture.dim
    eta = _noise(eta, (K, None, D), n_samples, lambda S: draw_eta(mixture, S, rng), "samples per component")
    S = eta.shape[1]
    N = K * S
    mixture.check_params_finite()

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        # --- samples: x_{k,s} = T_k(L_k η_{k,s}), as columns (K, D, S)
        P = mixture.component_columns()
        L, Linv, logd = factors = mixture.factors()
        etaT = eta.transpose(0, 2, 1)
        Y = L @ etaT
        XT3, wcache = mixture.warp(Y, P)
        X = XT3.transpose(0, 2, 1).reshape(N, D)
        if not np.all(np.isfinite(X)) or not np.all(np.isfinite(Linv)):
            bad = np.flatnonzero(~np.all(np.isfinite(X), axis=1))
            raise NonFiniteError(f"the {mixture.family} mixture's own samples went non-finite "
                                 f"(components {_component_list(bad, S)}); its parameters overflow")

        # --- target, once on all K·S samples
        log_p, grad_p, target_seconds = checked_target_call(
            target, X, lambda bad: f"the samples of components {_component_list(bad, S)} (first bad sample x = "
                                   f"{X[bad[0]].tolist()})")

        # --- log q, its x-gradient and its score sums, at every sample under every component
        lw = mixture.log_weights
        pi = np.exp(lw)
        wn = np.repeat(pi / S, S)                                      # w_{k,s}, (N,)
        log_q, grad_q, sums = mixture.density_pass(X, factors, P, wn=wn if score else None)
        if not (np.all(np.isfinite(log_q)) and np.all(np.isfinite(grad_q))):
            bad = np.flatnonzero(~(np.isfinite(log_q) & np.all(np.isfinite(grad_q), axis=1)))
            raise NonFiniteError(f"the {mixture.family} mixture's own log q or its gradient went non-finite "
                                 f"at samples of components {_component_list(bad, S)}")

        diff = (log_q - log_p).reshape(K, S)
        values = diff.mean(1)
        value = float(pi @ values)

        # --- path term: Σ_{k,s} w_{k,s} (∇ log q − ∇ log p̃)ᵀ ∂x_{k,s}/∂λ_k
        G = (wn[:, None] * (grad_q - grad_p)).reshape(K, S, D).transpose(0, 2, 1)    # (K, D, S)
        Gy, path = mixture.warp_vjp(G, wcache, P)
        grads_nat = {"means": G.sum(2)}
        grads_nat.update(path)
        # L: path Σ_s g_y ηᵀ; score Σ_n c_nj (L⁻ᵀ z zᵀ − diag(1/L)) with c_nj = w_n r_nj
        gL = Gy @ eta
        # logits: weight term π_i (m_i − L̂) + score term Σ_n w_n (r_ni − π_i)
        grads_nat["logits"] = pi * (values - value)
        if score:
            c, gL_score, fam = sums
            for key, g in fam.items():
                grads_nat[key] = grads_nat[key] + g if key in grads_nat else g
            gL += gL_score
            grads_nat["logits"] += c - pi
        key, g_chol = mixture.raw_chol_grad(gL, L)
        grads_nat[key] = g_chol

    grads = {}
    for key, ref in mixture.params.items():
        g = np.asarray(grads_nat[key], dtype=float).reshape(ref.shape)
        if not np.all(np.isfinite(g)):
            raise NonFiniteError(f"the gradient wrt mixture parameter {key!r} went non-finite "
                                 f"(the {mixture.family} mixture's own numbers overflow)")
        grads[key] = g
    if not np.isfinite(value):
        raise NonFiniteError("the −ELBO estimate went non-finite")

    info = {
        "values": values,
        "X": X,
        "eta": eta,
        "log_p": log_p,
        "grad_log_p": grad_p,
        "log_q": log_q,
        "grad_log_q": grad_q,
        "component": np.repeat(np.arange(K), S),
        "entropy": float(-(pi @ log_q.reshape(K, S).mean(1))),
        "expected_log_p": float(pi @ log_p.reshape(K, S).mean(1)),
        "evaluations": N,
        "exact_gradient": bool(getattr(target, "exact_gradient", True)),
        "score": bool(score),
        "target_seconds": target_seconds,
        "total_seconds": time.perf_counter() - t0,
    }
    return value, grads, info



def _check_conditional_target(model, target):
    check_task_target(target)
    if int(target.dim) != model.dim:
        raise ValueError(f"target.dim = {target.dim} does not match the model's dimension {model.dim}")
    if int(target.task_dim) != model.task_dim:
        raise ValueError(f"target.task_dim = {target.task_dim} does not match the model's task dimension "
                         f"{model.task_dim}")



def draw_eta_conditional(model, n_tasks, n_samples, rng=None):
    """Standard normal noise (Ny, K, S, D) for `neg_elbo_and_grad`."""
    rng = np.random.default_rng() if rng is None else rng
    return rng.standard_normal((int(n_tasks), model.n_components, int(n_samples), model.dim))


def _components(rows, K, S):
    comps = sorted(set(((np.asarray(rows) // S) % K).tolist()))
    return comps if len(comps) <= 10 else comps[:10] + ["..."]


def conditional_neg_elbo_and_grad(model, target, Y, n_samples=None, rng=None, eta=None, score=True):
    """The reparameterised estimate of E_{p(y)} E_q[log q(x | y) − log p̃(x | y)] at the task parameters
    Y (Ny, dy) (draws of p(y)), and its exact gradient for the fixed noise.

    n_samples: S per task and component (may be omitted when eta (Ny, K, S, D) is given); rng: for the noise;
    score: include the score term (exact derivative of the estimate; default) or not (see `pinvi.inference.objectives`).

    Returns (value, grads, info): grads with the keys and shapes of `model.params`; info holds
      values (Ny, K) m_nk; per_task (Ny,) Σ_k h_nk m_nk; gates (Ny, K) h_nk; Y (Ny, dy);
      X (Ny·K·S, D) the samples (task-major, then component, then sample); task_index (Ny·K·S,);
      eta; log_p, grad_log_p, log_q per sample; entropy, expected_log_p (averages over tasks);
      evaluations (Ny·K·S); exact_gradient; score; target_seconds, total_seconds.
    """
    t0 = time.perf_counter()
    _check_conditional_target(model, target)
    Y = model.check_y(Y, name="Y")
    Ny, K, D = Y.shape[0], model.n_components, model.dim
    eta = _noise(eta, (Ny, K, None, D), n_samples, lambda S: draw_eta_conditional(model, Ny, S, rng),
                 "samples per task and component")
    S = eta.shape[2]
    M = Ny * K * S
    model.check_params_finite()

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        Yt = model.normalise(Y)
        g, gcache = model.gate_scores(Yt)
        logh = log_softmax(g, axis=1)
        H = np.exp(logh)                                                   # (Ny, K)
        L, Linv, logd = factors = model.factors()
        Mu = model.means_at(Yt)                                              # (Ny, K, D)
        X4 = np.einsum("kab,nksb->nksa", L, eta)
        X4 += Mu[:, :, None, :]
        X = X4.reshape(M, D)
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Linv)) and np.all(np.isfinite(logh))):
            bad = np.flatnonzero(~np.all(np.isfinite(X), axis=1))
            raise NonFiniteError(f"the conditional mixture's own samples or gates went non-finite (components "
                                 f"{_components(bad, K, S)}); its parameters overflow")
        idx = np.repeat(np.arange(Ny), K * S)

        log_p, grad_p, target_seconds = checked_target_call(
            target, X, lambda bad: f"components {_components(bad, K, S)} (first bad sample x = "
                                   f"{X[bad[0]].tolist()}, y = {Y[idx[bad[0]]].tolist()})", y=Y[idx])

        wn = np.repeat((H / (Ny * S)).reshape(-1), S)                      # w_nks, (M,)
        log_q, grad_q, sums = model.density_pass(X, Yt, idx, logh, factors, wn=wn if score else None)
        if not (np.all(np.isfinite(log_q)) and np.all(np.isfinite(grad_q))):
            bad = np.flatnonzero(~(np.isfinite(log_q) & np.all(np.isfinite(grad_q), axis=1)))
            raise NonFiniteError(f"the conditional mixture's own log q or its gradient went non-finite at "
                                 f"samples of components {_components(bad, K, S)}")

        diff = (log_q - log_p).reshape(Ny, K, S)
        values = diff.mean(2)                                              # m_nk
        per_task = np.sum(H * values, axis=1)
        value = float(per_task.mean())

        Gg = H * (values - per_task[:, None]) / Ny                         # weight term on the log-gates
        G = (wn[:, None] * (grad_q - grad_p)).reshape(Ny, K, S, D)         # path term
        g_c = G.sum(axis=(0, 2))
        g_W = np.einsum("nksd,ne->kde", G, Yt)
        gL = np.einsum("nksa,nksb->kab", G, eta)
        if score:
            Gg = Gg + sums["gate_scores"]
            g_c += sums["c"]
            g_W += sums["W"]
            gL += sums["L"]
        grads_nat = model.gate_vjp(Gg, Yt, gcache)
        grads_nat.update(c=g_c, W=g_W, chol_raw=chol_raw_grad(gL, L))

    grads = {}
    for key, ref in model.params.items():
        gk = np.asarray(grads_nat[key], dtype=float).reshape(ref.shape)
        if not np.all(np.isfinite(gk)):
            raise NonFiniteError(f"the gradient wrt mixture parameter {key!r} went non-finite "
                                 "(the conditional mixture's own numbers overflow)")
        grads[key] = gk
    if not np.isfinite(value):
        raise NonFiniteError("the −ELBO estimate went non-finite")
    lq = log_q.reshape(Ny, K, S).mean(2)
    lp = log_p.reshape(Ny, K, S).mean(2)
    info = {
        "values": values, "per_task": per_task, "gates": H, "Y": Y, "X": X, "task_index": idx, "eta": eta,
        "log_p": log_p, "grad_log_p": grad_p, "log_q": log_q, "grad_log_q": grad_q,
        "component": np.tile(np.repeat(np.arange(K), S), Ny),
        "entropy": float(-np.mean(np.sum(H * lq, axis=1))),
        "expected_log_p": float(np.mean(np.sum(H * lp, axis=1))),
        "evaluations": M, "exact_gradient": bool(getattr(target, "exact_gradient", True)), "score": bool(score),
        "target_seconds": target_seconds, "total_seconds": time.perf_counter() - t0,
    }
    return value, grads, info



class NegElbo(NamedTuple):
    """−ELBO = E_q[log q − log p̃] and the entropy H = E_q[−log q], with standard errors (std / √n)."""
    value: float
    stderr: float
    entropy: float
    entropy_stderr: float
    n: int


def _log_values(name, f, X, chunk):
    out = np.empty(len(X))
    for s in range(0, len(X), chunk):
        v = np.asarray(f(X[s:s + chunk]), dtype=float)
        if v.shape != (len(X[s:s + chunk]),):
            raise ValueError(f"{name} returned shape {v.shape} for a batch of {len(X[s:s + chunk])}")
        out[s:s + chunk] = v
    bad = ~np.isfinite(out)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise NonFiniteError(f"{name} is not finite ({out[i]}) at {int(bad.sum())} of {len(X)} samples (first x = "
                             f"{np.array2string(X[i], precision=4)})")
    return out


def neg_elbo(q, target, n=10000, rng=None, chunk=65536):
    """Monte Carlo −ELBO E_q[log q − log p̃] from n fresh samples of q, with its standard error.

    target: an object with `log_prob` (or a callable X -> log p̃). The benchmarks require n ≥ 10 000 (the
    default). Returns NegElbo(value, stderr, entropy, entropy_stderr, n); stderr = sample std (ddof 1) / √n.
    NonFiniteError if log p̃ or log q is not finite at a sample.
    """
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n must be an int >= 2, got {n!r}")
    chunk = int(chunk)
    if chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    f_p = target.log_prob if hasattr(target, "log_prob") else target
    if not callable(f_p):
        raise ValueError("target must have a log_prob method or be a callable X -> log p̃")
    n = int(n)
    with np.errstate(over="ignore", invalid="ignore"):
        X = np.asarray(q.sample(n, rng), dtype=float)
    if X.ndim != 2 or len(X) != n:
        raise ValueError(f"q.sample({n}, rng) must return shape ({n}, D), got {X.shape}")
    check_finite("the samples of q", X)
    lq = _log_values("log q", q.log_prob, X, chunk)
    lp = _log_values("log p̃ (the target)", f_p, X, chunk)
    d = lq - lp
    return NegElbo(float(np.mean(d)), float(np.std(d, ddof=1) / np.sqrt(n)),
                   float(-np.mean(lq)), float(np.std(lq, ddof=1) / np.sqrt(n)), n)


# ------------------------------------------------------------------------------------------ the objectives
class _Objective:
    """What the loop needs of an objective besides the estimate: the target's temperature and counter."""

    conditional = False

    @property
    def temperature(self):
        return float(getattr(self.target, "temperature", 1.0))

    @temperature.setter
    def temperature(self, value):
        if hasattr(self.target, "temperature"):
            self.target.temperature = value
        elif value != 1.0:
            raise ValueError(f"the target {type(self.target).__name__} has no temperature to set")

    @property
    def dim(self):
        return int(self.target.dim)


class ELBO(_Objective):
    """The mixture −ELBO against `target` (see the module docstring).

    spread_bonus λ ≥ 0 (default 0): the fit maximises ELBO + λ R instead, R = the mean over the coordinates
    `spread_index` (default all) of the mixture's per-coordinate standard deviation (from its moments), through the
    component means: ∂R/∂μ_kj = π_k (μ_kj − μ̄_j) / (n sd_j). Reverse KL under-disperses a mixture of Gaussians
    where the target is a flat box (a joint range nothing constrains: the best single Gaussian has 0.6-0.7 of a
    uniform's width, and the components' means gather in the middle); the bonus pushes the means apart where that
    is cheapest. The reported −ELBO never includes it.
    """

    def __init__(self, target, spread_bonus=0.0, spread_index=None):
        for name in ("dim", "log_prob", "log_prob_and_grad"):
            if not hasattr(target, name):
                raise ValueError(f"target must have a {name!r} member (dim, log_prob, log_prob_and_grad, "
                                 f"exact_gradient), {type(target).__name__} has not")
        if not (isinstance(spread_bonus, (int, float, np.floating)) and np.isfinite(spread_bonus)
                and spread_bonus >= 0):
            raise ValueError(f"spread_bonus must be a non-negative number, got {spread_bonus!r}")
        self.target = target
        self.spread_bonus = float(spread_bonus)
        self.spread_index = None if spread_index is None else np.asarray(spread_index, dtype=int)

    def spread_gradient(self, model):
        """∂(λ R)/∂μ_k / π_k (K, D): the bonus's pull on every component's mean (zero without a bonus)."""
        K, D = model.n_components, model.dim
        out = np.zeros((K, D))
        if self.spread_bonus == 0.0:
            return out
        idx = np.arange(D) if self.spread_index is None else self.spread_index
        w = model.weights
        mu = model.means[:, idx]
        var = np.einsum("kii->ki", model.covariances)[:, idx]
        mbar = w @ mu
        sd = np.sqrt(np.maximum(w @ (var + mu ** 2) - mbar ** 2, 1e-300))
        out[:, idx] = self.spread_bonus * (mu - mbar) / (len(idx) * sd)
        return out

    def check(self, model):
        if getattr(model, "family", None) not in ("gaussian", "banana"):
            raise ValueError(f"the mixture −ELBO needs a Gaussian or banana mixture, got {type(model).__name__}")
        _check_target(model, self.target)

    def evaluations_per_step(self, model, samples):
        return model.n_components * int(samples)

    def estimate(self, model, samples, rng, score=True):
        value, grads, info = neg_elbo_and_grad(model, self.target, samples, rng=rng, score=score)
        if self.spread_bonus:
            grads["means"] = grads["means"] - model.weights[:, None] * self.spread_gradient(model)
        return value, grads, info

    def statistics(self, model, counts, rng):
        """Samples of every component (counts[k] of component k, component-major) with log p̃, log q and their
        gradients: dict X, eta, component, log_p, grad_log_p, log_q, grad_log_q, values m_k (K,), value
        Σ π_k m_k, entropy, expected_log_p, evaluations, and mean_bonus (`spread_gradient`). Gaussian mixtures
        only (no score, no path)."""
        K, D = model.n_components, model.dim
        counts = np.asarray(counts, dtype=int)
        comp = np.repeat(np.arange(K), counts)
        starts = np.r_[0, np.cumsum(counts)[:-1]]
        eta = rng.standard_normal((len(comp), D))
        X = model.means[comp] + np.einsum("nij,nj->ni", model.chol[comp], eta)
        if not np.all(np.isfinite(X)):
            raise NonFiniteError("the mixture's own samples went non-finite; its parameters overflow")
        log_p, grad_p, _ = checked_target_call(
            self.target, X, lambda bad: f"the samples of components {sorted(set(comp[bad].tolist()))[:10]}")
        log_q, grad_q = model.log_prob_and_grad(X)
        if not (np.all(np.isfinite(log_q)) and np.all(np.isfinite(grad_q))):
            raise NonFiniteError("the mixture's own log q or its gradient went non-finite")
        pi = model.weights
        m = np.add.reduceat(log_q - log_p, starts) / counts
        return {"X": X, "eta": eta, "component": comp, "counts": counts, "starts": starts, "log_p": log_p,
                "grad_log_p": grad_p, "log_q": log_q, "grad_log_q": grad_q, "values": m, "value": float(pi @ m),
                "mean_bonus": self.spread_gradient(model),
                "entropy": float(-(pi @ (np.add.reduceat(log_q, starts) / counts))),
                "expected_log_p": float(pi @ (np.add.reduceat(log_p, starts) / counts)),
                "evaluations": int(len(comp))}


class ConditionalELBO(_Objective):
    """The conditional −ELBO of a mixture of experts against the conditional target over p(y) = `sampler`, with
    `tasks` task parameters drawn per step (see the module docstring)."""

    conditional = True

    def __init__(self, target, sampler, tasks=8):
        check_task_target(target)
        if not callable(sampler):
            raise ValueError(f"the task sampler must be callable as sampler(n, rng) -> (n, dy), got {type(sampler)}")
        if isinstance(tasks, (bool, np.bool_)) or not isinstance(tasks, (int, np.integer)) or tasks < 1:
            raise ValueError(f"tasks (task parameters per step) must be a positive integer, got {tasks!r}")
        self.target, self.sampler, self.tasks = target, sampler, int(tasks)

    def check(self, model):
        if getattr(model, "family", None) != "conditional_gaussian":
            raise ValueError(f"the conditional −ELBO needs a ConditionalGaussianMixture, got {type(model).__name__}")
        _check_conditional_target(model, self.target)

    def evaluations_per_step(self, model, samples):
        return self.tasks * model.n_components * int(samples)

    def draw(self, n, rng):
        """n task parameters of p(y), checked."""
        return draw_tasks(self.sampler, n, rng, int(self.target.task_dim))

    def estimate(self, model, samples, rng, score=True):
        Y = self.draw(self.tasks, rng)
        return conditional_neg_elbo_and_grad(model, self.target, Y, samples, rng=rng, score=score)

    def statistics(self, model, counts, rng):
        raise ValueError("the natural-gradient rule (iBLR) works on unconditional Gaussian mixtures only")
