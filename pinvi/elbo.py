"""The negative ELBO of a mixture q against an unnormalised target p̃, and its hand-derived gradient.

    L(λ) = E_q[log q(x) − log p̃(x)] = Σ_k π_k E_{q_k}[log q(x) − log p̃(x)],

estimated with S reparameterised samples per component, x_{k,s} = T_k(L_k η_{k,s}), η ~ N(0, I):

    L̂ = Σ_k π_k m_k,    m_k = (1/S) Σ_s [log q(x_{k,s}) − log p̃(x_{k,s})].

Its exact gradient (for fixed η) has, with w_{k,s} = π_k / S and r_j(x) = π_j q_j(x) / q(x):

- the weight term Σ_k ∂π_k/∂a_i m_k = π_i (m_i − L̂) on the logits a;
- the path term Σ_{k,s} w_{k,s} (∇_x log q − ∇_x log p̃)(x_{k,s})ᵀ ∂x_{k,s}/∂λ_k;
- the score term Σ_{k,s} w_{k,s} ∂ log q(x)/∂λ at fixed x = x_{k,s}
  = Σ_{k,s} w_{k,s} Σ_j r_j(x_{k,s}) [∂ log π_j/∂λ + ∂ log q_j(x_{k,s})/∂λ_j]
  (zero in expectation, but part of the estimator's derivative).

A target is any object with `dim`, `log_prob(X)`, `log_prob_and_grad(X)` → ((N,), (N, dim)) and
`exact_gradient`; it is called once per step on all K·S samples stacked (component-major).
"""

import time

import numpy as np

from .errors import NonFiniteError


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

    mixture: a `pinvi.mixtures.Mixture`; target: see the module docstring;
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
    if eta is None:
        if n_samples is None:
            raise ValueError("give n_samples (samples per component) or eta")
        if isinstance(n_samples, (bool, np.bool_)) or not isinstance(n_samples, (int, np.integer)) \
                or n_samples < 1:
            raise ValueError(f"n_samples must be a positive int, got {n_samples!r}")
        eta = draw_eta(mixture, n_samples, rng)
    else:
        eta = np.asarray(eta, dtype=float)
        if eta.ndim != 3 or eta.shape[0] != K or eta.shape[2] != D or eta.shape[1] < 1:
            raise ValueError(f"eta must have shape ({K}, S, {D}) with S >= 1, got {eta.shape}")
        if n_samples is not None and eta.shape[1] != n_samples:
            raise ValueError(f"eta has {eta.shape[1]} samples per component but n_samples = {n_samples}")
        if not np.all(np.isfinite(eta)):
            raise NonFiniteError("eta (the noise) has non-finite entries")
    S = eta.shape[1]
    N = K * S
    mixture.check_params_finite()

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        # --- samples: x_{k,s} = T_k(L_k η_{k,s}), as columns (K, D, S)
        P = mixture._P_cols()
        L, Linv, logd = factors = mixture._factors()
        etaT = eta.transpose(0, 2, 1)
        Y = L @ etaT
        XT3, wcache = mixture._warp(Y, P)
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
        log_q, grad_q, sums = mixture._density_pass(X, factors, P, wn=wn if score else None)
        if not (np.all(np.isfinite(log_q)) and np.all(np.isfinite(grad_q))):
            bad = np.flatnonzero(~(np.isfinite(log_q) & np.all(np.isfinite(grad_q), axis=1)))
            raise NonFiniteError(f"the {mixture.family} mixture's own log q or its gradient went non-finite "
                                 f"at samples of components {_component_list(bad, S)}")

        diff = (log_q - log_p).reshape(K, S)
        values = diff.mean(1)
        value = float(pi @ values)

        # --- path term: Σ_{k,s} w_{k,s} (∇ log q − ∇ log p̃)ᵀ ∂x_{k,s}/∂λ_k
        G = (wn[:, None] * (grad_q - grad_p)).reshape(K, S, D).transpose(0, 2, 1)    # (K, D, S)
        Gy, path = mixture._warp_vjp(G, wcache, P)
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
        key, g_chol = mixture._raw_chol_grad(gL, L)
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
        "entropy": float(-(pi @ log_q.reshape(K, S).mean(1))),
        "expected_log_p": float(pi @ log_p.reshape(K, S).mean(1)),
        "evaluations": N,
        "exact_gradient": bool(getattr(target, "exact_gradient", True)),
        "score": bool(score),
        "target_seconds": target_seconds,
        "total_seconds": time.perf_counter() - t0,
    }
    return value, grads, info


def neg_elbo_estimate(mixture, target, n, rng=None):
    """Plain Monte Carlo estimate of −ELBO = E_q[log q − log p̃] from n fresh samples x ~ q.

    Returns (value, standard error). Calls target.log_prob once on the n samples.
    """
    _check_target(mixture, target)
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n must be an int >= 2, got {n!r}")
    mixture.check_params_finite()
    rng = np.random.default_rng() if rng is None else rng
    with np.errstate(over="ignore", invalid="ignore"):
        X = mixture.sample(int(n), rng)
    if not np.all(np.isfinite(X)):
        raise NonFiniteError(f"the {mixture.family} mixture's own samples went non-finite")
    log_q = mixture.log_prob(X)
    log_p = np.asarray(target.log_prob(X), dtype=float)
    if log_p.shape != (n,):
        raise ValueError(f"target.log_prob returned shape {log_p.shape} for a batch of {n}")
    if not np.all(np.isfinite(log_p)):
        bad = np.flatnonzero(~np.isfinite(log_p))
        raise NonFiniteError(f"the target returned a non-finite log_prob at {bad.size} of {n} samples "
                             f"(first bad sample x = {X[bad[0]].tolist()})")
    if not np.all(np.isfinite(log_q)):
        raise NonFiniteError(f"the {mixture.family} mixture's own log q went non-finite")
    d = log_q - log_p
    return float(d.mean()), float(d.std(ddof=1) / np.sqrt(n))
