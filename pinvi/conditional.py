"""Conditional variational inference: one mixture of experts q(x | y) for a whole distribution p(y) of tasks.

Objective (the paper's "Conditional distribution: Mixture of experts"):

    L(λ) = E_{p(y)} E_{q(x|y)}[log q(x | y) − log p̃(x | y)]
         = E_{p(y)} Σ_k h_k(y) E_{q_k(·|y)}[log q(x | y) − log p̃(x | y)],

estimated per step by drawing Ny task parameters y⁽ⁿ⁾ ~ p(y) and, for each and each component k, S samples
x_{n,k,s} = μ_k(y⁽ⁿ⁾) + L_k η_{n,k,s}, μ_k(y) = W_k ỹ + c_k (ỹ the normalised y, see
`pinvi.mixtures.conditional`), η ~ N(0, I):

    L̂ = (1/Ny) Σ_n Σ_k h_nk m_nk,    m_nk = (1/S) Σ_s [log q(x_nks | y_n) − log p̃(x_nks | y_n)].

Its exact gradient for fixed (y, η), with g_nk the unnormalised log-gates (h_n = softmax(g_n)),
w_nks = h_nk / (Ny S) and r_j(x | y) = h_j(y) q_j(x | y) / q(x | y):

- weight term, on the log-gates: ∂L̂/∂g_ni ∋ (1/Ny) h_ni (m_ni − Σ_k h_nk m_nk);
- path term: Σ w_nks (∇_x log q − ∇_x log p̃)(x_nks)ᵀ ∂x_nks/∂λ_k with ∂x/∂c_k = I, ∂x/∂W_k = (· ỹ_nᵀ),
  ∂x/∂L_k = (· η_nksᵀ);
- score term: Σ w_nks ∂ log q(x | y_n)/∂λ at fixed x, i.e. on the log-gates Σ_{k,s} w_nks (r_i − h_ni) and on
  component j's parameters Σ w_nks r_j [Σ_j⁻¹ (x − μ_j) for c_j; the same times ỹ_nᵀ for W_j;
  L_j⁻ᵀ z zᵀ − diag(1/L_j) for L_j], z = L_j⁻¹ (x − μ_j);

and the log-gates' gradient is chained to the gates' parameters (affine scores: Σ_n and Σ_n ỹ_n; Gaussian
gates: the score of N(ỹ | m_k, S_k S_kᵀ) in m_k and S_k). The lower triangle of L_k (and S_k) is chained
to its raw form (log diagonal). With score=False the score term is left out ("sticking the landing").

A target is p̃(x | y): `dim`, `task_dim`, `log_prob(X, y=Y)`, `log_prob_and_grad(X, y=Y)` with one row of Y
per row of X (`pinvi.target.Target` built with task_dim and bind). p(y) is any sampler `sampler(n, rng) ->
(n, dy)`: `BoxSampler`, `ShellSampler`, `DatasetSampler` here, or a user function.

`fit_conditional` is `pinvi.fit.fit` for this objective: gates frozen during a first phase, cosine step-size
decay, schedule / callback, re-seeding of dead components, progress lines, history, checkpoints and resume
(bit-identical continuation), a stop on a non-finite number keeping the last good parameters, a time budget.
Its component steps are whitened by default: taken in coordinates scaled by each component's own factor L_k
(`_whitened_step`), so that one step size suits components whose widths differ by orders of magnitude, as on
a robot's constraint manifold (plain Adam steps on (c, W, L) diverged on the Talos problems from a seeded
start). One safeguard of its own: a component factor L_k whose condition number exceeds `max_condition` is
reset to its diagonal (plain noisy steps on the off-diagonal entries can make the triangle numerically
singular). A good start for robot problems: `pinvi.conditional_seeding.seed_conditional`.
"""

import sys
import time
from pathlib import Path

import numpy as np

from pinvi.adam import Adam
from pinvi.elbo import checked_target_call
from pinvi.errors import NonFiniteError, check_finite
from pinvi.fit import (HISTORY_KEYS, FitResult, LoopOutput, _load_checkpoint, cosine_decay, record_step,
                       stop_message)
from pinvi.mixtures.conditional import (ConditionalGaussianMixture, _log_softmax_rows, _raw_grad)

DEFAULT_LR = {"logits": 0.05, "gate_A": 0.05, "gate_means": 0.05, "gate_chol_raw": 0.05,
              "W": 0.05, "c": 0.05, "chol_raw": 0.05}
DEFAULT_LR_WHITENED = {"logits": 0.05, "gate_A": 0.05, "gate_means": 0.05, "gate_chol_raw": 0.05,
                       "W": 0.02, "c": 0.02, "chol_raw": 0.02}


# ------------------------------------------------------------------------------------------ task samplers
class BoxSampler:
    """y uniform in the box [lower, upper] (dy,)."""

    def __init__(self, lower, upper):
        lo = np.atleast_1d(check_finite("lower", lower)).astype(float)
        hi = np.atleast_1d(check_finite("upper", upper)).astype(float)
        if lo.ndim != 1 or lo.shape != hi.shape:
            raise ValueError(f"lower and upper must be vectors of the same length, got {lo.shape} and {hi.shape}")
        if np.any(hi < lo):
            raise ValueError("upper must be >= lower in every coordinate")
        self.lower, self.upper, self.dim = lo, hi, lo.size

    def __call__(self, n, rng):
        return self.lower + rng.random((int(n), self.dim)) * (self.upper - self.lower)

    def normalisation(self):
        """(shift, scale) for the model's normalised task parameter: the box centre and half-widths."""
        half = 0.5 * (self.upper - self.lower)
        return 0.5 * (self.lower + self.upper), np.where(half > 0, half, 1.0)

    def __repr__(self):
        return f"BoxSampler({self.lower.tolist()}, {self.upper.tolist()})"


class ShellSampler:
    """y uniform in the volume of the spherical shell r_min ≤ ‖y − center‖ ≤ r_max (any dimension)."""

    def __init__(self, center, r_min, r_max):
        self.center = np.atleast_1d(check_finite("center", center)).astype(float)
        if self.center.ndim != 1:
            raise ValueError(f"center must be a vector, got shape {self.center.shape}")
        if not (np.isfinite(r_min) and np.isfinite(r_max) and 0 <= r_min <= r_max and r_max > 0):
            raise ValueError(f"need 0 <= r_min <= r_max and r_max > 0, got r_min = {r_min}, r_max = {r_max}")
        self.r_min, self.r_max, self.dim = float(r_min), float(r_max), self.center.size

    def __call__(self, n, rng):
        n, d = int(n), self.dim
        u = rng.standard_normal((n, d))
        u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
        a, b = self.r_min ** d, self.r_max ** d
        r = (a + rng.random(n) * (b - a)) ** (1.0 / d)
        return self.center + r[:, None] * u

    def normalisation(self):
        return self.center.copy(), np.full(self.dim, self.r_max)

    def __repr__(self):
        return f"ShellSampler({self.center.tolist()}, {self.r_min}, {self.r_max})"


class DatasetSampler:
    """y drawn uniformly (with replacement) from the rows of a data set Y (M, dy)."""

    def __init__(self, Y):
        Y = np.asarray(check_finite("Y", Y), dtype=float)
        if Y.ndim == 1:
            Y = Y[None]
        if Y.ndim != 2 or Y.shape[0] < 1:
            raise ValueError(f"the data set must have shape (M, dy) with M >= 1, got {Y.shape}")
        self.data, self.dim = Y.copy(), Y.shape[1]

    def __call__(self, n, rng):
        return self.data[rng.integers(0, len(self.data), size=int(n))]

    def normalisation(self):
        sd = self.data.std(axis=0)
        return self.data.mean(axis=0), np.where(sd > 1e-12, sd, 1.0)

    def __repr__(self):
        return f"DatasetSampler({len(self.data)} rows, dy = {self.dim})"


def normalisation_of(sampler, dy=None, n=4096, seed=12345):
    """(shift, scale) for a sampler: its own `normalisation()` if it has one, else the mean and std of n draws."""
    if hasattr(sampler, "normalisation"):
        return sampler.normalisation()
    Y = draw_tasks(sampler, n, np.random.default_rng(seed), dy)
    sd = Y.std(axis=0)
    return Y.mean(axis=0), np.where(sd > 1e-12, sd, 1.0)


def draw_tasks(sampler, n, rng, dy=None):
    """n task parameters from `sampler(n, rng)`, checked: (n, dy), finite."""
    if not callable(sampler):
        raise ValueError(f"the task sampler must be callable as sampler(n, rng) -> (n, dy), got {type(sampler)}")
    Y = np.asarray(sampler(n, rng), dtype=float)
    if Y.ndim != 2 or Y.shape[0] != n or (dy is not None and Y.shape[1] != dy):
        raise ValueError(f"the task sampler returned shape {Y.shape} for n = {n}; expected ({n}, "
                         f"{dy if dy is not None else 'dy'})")
    if not np.all(np.isfinite(Y)):
        bad = np.argwhere(~np.isfinite(Y))[0]
        # a plain ValueError (bad input), not a NonFiniteError: the fit loop must not treat it as divergence
        raise ValueError(f"the task sampler returned non-finite task parameters (first at index {tuple(bad)})")
    return Y


# ------------------------------------------------------------------------------------------ targets
class FixedTask:
    """p̃(x | y) at one fixed task parameter y (dy,), as an ordinary (unconditional) target; or, with rows
    Y (N, dy), p̃(x_n | y_n) for batches of exactly N rows (one task per row: `pinvi.conditional_seeding`)."""

    def __init__(self, target, y):
        _check_task_target(target)
        dy = int(target.task_dim)
        a = np.asarray(y, dtype=float)
        if a.ndim == 2 and a.shape[1] == dy and a.shape[0] >= 1:
            y = a
        elif a.size == dy and a.ndim <= 1:
            y = a.reshape(1, dy)
        else:
            raise ValueError(f"y must have shape ({dy},) (or (N, {dy}), one per row), got {np.shape(y)}")
        self.target, self.y = target, check_finite("y", y)
        self.dim = int(target.dim)
        self.exact_gradient = bool(getattr(target, "exact_gradient", True))

    @property
    def temperature(self):
        return getattr(self.target, "temperature", 1.0)

    @temperature.setter
    def temperature(self, value):
        self.target.temperature = value

    @property
    def evaluations(self):
        return getattr(self.target, "evaluations", 0)

    @evaluations.setter
    def evaluations(self, value):
        self.target.evaluations = value

    @property
    def robot(self):
        return self.target.robot

    @property
    def terms(self):
        return self.target.terms

    def prepare(self, n):
        """Bind y for a batch of n rows, for code that calls the terms' experts directly (`pinvi.seeding`)."""
        if len(self.y) == 1:
            self.target.bind(np.repeat(self.y, int(n), axis=0))
        elif int(n) == len(self.y):
            self.target.bind(self.y)
        else:
            raise ValueError(f"this FixedTask has {len(self.y)} task rows, the batch has {n}")

    def log_prob(self, X):
        return self.target.log_prob(X, y=self.y)

    def evaluate_terms(self, X, grad=True):
        return self.target.evaluate_terms(X, grad=grad, y=self.y)

    def log_prob_and_grad(self, X):
        return self.target.log_prob_and_grad(X, y=self.y)


def _check_task_target(target):
    for name in ("dim", "task_dim", "log_prob", "log_prob_and_grad"):
        if getattr(target, name, None) is None:
            raise ValueError(f"a conditional target must have a {name!r} member (dim, task_dim, log_prob(X, y=), "
                             f"log_prob_and_grad(X, y=)); {type(target).__name__} has not")


def _check_target(model, target):
    _check_task_target(target)
    if int(target.dim) != model.dim:
        raise ValueError(f"target.dim = {target.dim} does not match the model's dimension {model.dim}")
    if int(target.task_dim) != model.task_dim:
        raise ValueError(f"target.task_dim = {target.task_dim} does not match the model's task dimension "
                         f"{model.task_dim}")


# ------------------------------------------------------------------------------------------ the objective
def draw_eta(model, n_tasks, n_samples, rng=None):
    """Standard normal noise (Ny, K, S, D) for `neg_elbo_and_grad`."""
    rng = np.random.default_rng() if rng is None else rng
    return rng.standard_normal((int(n_tasks), model.n_components, int(n_samples), model.dim))


def _components(rows, K, S):
    comps = sorted(set(((np.asarray(rows) // S) % K).tolist()))
    return comps if len(comps) <= 10 else comps[:10] + ["..."]


def neg_elbo_and_grad(model, target, Y, n_samples=None, rng=None, eta=None, score=True):
    """The reparameterised estimate of E_{p(y)} E_q[log q(x | y) − log p̃(x | y)] at the task parameters
    Y (Ny, dy) (draws of p(y)), and its exact gradient for the fixed noise.

    n_samples: S per task and component (may be omitted when eta (Ny, K, S, D) is given); rng: for the noise;
    score: include the score term (exact derivative of the estimate; default) or not (see `pinvi.elbo`).

    Returns (value, grads, info): grads with the keys and shapes of `model.params`; info holds
      values (Ny, K) m_nk; per_task (Ny,) Σ_k h_nk m_nk; gates (Ny, K) h_nk; Y (Ny, dy);
      X (Ny·K·S, D) the samples (task-major, then component, then sample); task_index (Ny·K·S,);
      eta; log_p, grad_log_p, log_q per sample; entropy, expected_log_p (averages over tasks);
      evaluations (Ny·K·S); exact_gradient; score; target_seconds, total_seconds.
    """
    t0 = time.perf_counter()
    _check_target(model, target)
    Y = model.check_y(Y, name="Y")
    Ny, K, D = Y.shape[0], model.n_components, model.dim
    if eta is None:
        if n_samples is None:
            raise ValueError("give n_samples (samples per task and component) or eta")
        if isinstance(n_samples, (bool, np.bool_)) or not isinstance(n_samples, (int, np.integer)) \
                or n_samples < 1:
            raise ValueError(f"n_samples must be a positive int, got {n_samples!r}")
        eta = draw_eta(model, Ny, n_samples, rng)
    else:
        eta = np.asarray(eta, dtype=float)
        if eta.ndim != 4 or eta.shape[:2] != (Ny, K) or eta.shape[3] != D or eta.shape[2] < 1:
            raise ValueError(f"eta must have shape ({Ny}, {K}, S, {D}) with S >= 1, got {eta.shape}")
        if n_samples is not None and eta.shape[2] != n_samples:
            raise ValueError(f"eta has {eta.shape[2]} samples per component but n_samples = {n_samples}")
        if not np.all(np.isfinite(eta)):
            raise NonFiniteError("eta (the noise) has non-finite entries")
    S = eta.shape[2]
    M = Ny * K * S
    model.check_params_finite()

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        Yt = model.normalise(Y)
        g, gcache = model._gate_scores(Yt)
        logh = _log_softmax_rows(g)
        H = np.exp(logh)                                                   # (Ny, K)
        L, Linv, logd = factors = model._factors()
        Mu = model._means(Yt)                                              # (Ny, K, D)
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
        log_q, grad_q, sums = model._density_pass(X, Yt, idx, logh, factors, wn=wn if score else None)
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
        grads_nat = model._gate_vjp(Gg, Yt, gcache)
        grads_nat.update(c=g_c, W=g_W, chol_raw=_raw_grad(gL, L))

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
        "log_p": log_p, "grad_log_p": grad_p, "log_q": log_q,
        "entropy": float(-np.mean(np.sum(H * lq, axis=1))),
        "expected_log_p": float(np.mean(np.sum(H * lp, axis=1))),
        "evaluations": M, "exact_gradient": bool(getattr(target, "exact_gradient", True)), "score": bool(score),
        "target_seconds": target_seconds, "total_seconds": time.perf_counter() - t0,
    }
    return value, grads, info


def neg_elbo_at(model, target, y, n=10000, rng=None):
    """Monte Carlo −ELBO of q(· | y) against p̃(· | y) at one task parameter y, from n fresh samples:
    a `pinvi.metrics.NegElbo` (value, stderr, entropy, entropy_stderr, n)."""
    from pinvi.metrics import neg_elbo
    return neg_elbo(model.at(y), FixedTask(target, y), n=n, rng=rng)


# ------------------------------------------------------------------------------------------ initialisation
def initial_conditional(lower, upper, n_components, sampler, seed=0, scale=0.1, gate="softmax", dy=None):
    """A starting model: component offsets c_k at scrambled Sobol points of the box [lower, upper] (the same
    as `pinvi.initialise.initial_mixture`), W_k = 0, L_k = scale · diag(upper − lower), uniform gates
    (softmax: zero slopes; gaussian: gate means at Sobol points of the task box centre ± scale of the sampler's
    normalisation, gate factors half of it); the task normalisation from the sampler."""
    from pinvi.initialise import box_points
    from scipy.stats import qmc
    if not isinstance(n_components, (int, np.integer)) or n_components < 1:
        raise ValueError(f"the number of components must be a positive integer, got {n_components!r}")
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    shift, yscale = normalisation_of(sampler, dy)
    dy = len(shift)
    c = box_points(lo, hi, n_components, seed)
    D = len(lo)
    chol = np.broadcast_to(np.diag(scale * (hi - lo)), (n_components, D, D)).copy()
    kw = {}
    if gate == "gaussian":
        m = max(0, int(np.ceil(np.log2(n_components))))
        u = qmc.Sobol(dy, scramble=True, seed=seed + 1).random_base2(m)[:n_components]
        kw = dict(gate_means=shift + yscale * (2 * u - 1),
                  gate_chol=np.broadcast_to(np.diag(0.5 * yscale), (n_components, dy, dy)).copy())
    return ConditionalGaussianMixture(c, W=np.zeros((n_components, D, dy)), chol=chol, gate=gate,
                                      y_shift=shift, y_scale=yscale, **kw)


# ------------------------------------------------------------------------------------------ the loop
def _reseed(model, opt, info, threshold, Y_probe):
    """Move components whose mean gate over the probe tasks Y_probe (many draws of p(y): gates only, no target
    evaluation) fell below threshold / K to the samples with the largest log p̃ − log q (keeping the slopes and
    gates of the component that drew the sample). The probe matters with local gates: over the few tasks of
    one step, most components of a well-spread model have tiny gates without being dead."""
    K = model.n_components
    mass = model.gates(Y_probe).mean(0)
    dead = np.flatnonzero(mass < threshold / K)
    if len(dead) == 0 or len(dead) == K:
        return dead[:0]
    p = model.params
    alive = np.setdiff1d(np.arange(K), dead)
    S = info["eta"].shape[2]
    order = np.argsort(-(info["log_p"] - info["log_q"]))
    Yt = model.normalise(info["Y"])
    chol_med = np.median(p["chol_raw"][alive], axis=0)
    for i, k in enumerate(dead):
        m = order[i % len(order)]
        n, src = info["task_index"][m], (m // S) % K
        p["W"][k] = p["W"][src]
        p["c"][k] = info["X"][m] - p["W"][src] @ Yt[n]
        p["chol_raw"][k] = chol_med
        for key in model.gate_keys:
            p[key][k] = p[key][src]
        if "gate_means" in p:
            p["gate_means"][k] = Yt[n]
    opt.reset_rows(dead, n_rows=K)
    return dead


def _repair_factors(model, opt, max_condition):
    """Components whose Cholesky factor has a condition number above max_condition lose its off-diagonal part
    (L_k ← diag(L_k)) and the optimiser state of their factor; returns their indices. Noisy Adam steps move
    every off-diagonal entry by about the step size while the thin directions' diagonal entries shrink, and the
    triangle's inverse then grows like (off-diagonal / diagonal)^D until log q is lost to rounding."""
    raw = model.params["chol_raw"]
    with np.errstate(all="ignore"):
        cond = np.linalg.cond(model.chol)
    bad = np.flatnonzero(~(cond <= max_condition))
    if len(bad):
        D = model.dim
        keep = np.diagonal(raw[bad], axis1=1, axis2=2).copy()
        raw[bad] = 0.0
        raw[bad[:, None], np.arange(D), np.arange(D)] = keep
        opt.reset_rows(bad, groups=["chol_raw"])
    return bad


def whitened_grads(model, grads):
    """The gradient `grads` (keys of `model.params`) in the components' whitened coordinates at (m, V, A) = (0,
    0, I) (see `_whitened_step`): c → Lᵀ g_c, W → Lᵀ g_W, chol_raw → tril(Lᵀ ∂/∂L) (its diagonal the log-
    diagonal of A); the gates' entries as they are."""
    L = model.chol
    d = np.arange(model.dim)
    LT = L.transpose(0, 2, 1)
    gL = np.tril(grads["chol_raw"], -1)
    gL[:, d, d] = grads["chol_raw"][:, d, d] / L[:, d, d]
    g = {k: grads[k] for k in model.gate_keys}
    g.update(c=np.einsum("kji,kj->ki", L, grads["c"]), W=LT @ grads["W"], chol_raw=np.tril(LT @ gL))
    return g


def apply_whitened(model, delta):
    """Move the components by whitened increments delta = {c: m (K, D), W: V (K, D, dy), chol_raw: a (K, D, D)}:
    c_k += L_k m_k, W_k += L_k V_k, L_k ← L_k A_k with A_k = tril(a_k, −1) + diag(exp(diag a_k))."""
    p = model.params
    L = model.chol
    d = np.arange(model.dim)
    p["c"] += np.einsum("kij,kj->ki", L, delta["c"])
    p["W"] += L @ delta["W"]
    A = np.tril(delta["chol_raw"], -1)
    A[:, d, d] = np.exp(delta["chol_raw"][:, d, d])
    diag = p["chol_raw"][:, d, d] + delta["chol_raw"][:, d, d]
    p["chol_raw"][:] = np.tril(L @ A, -1)
    p["chol_raw"][:, d, d] = diag


def _whitened_step(model, opt, grads, lr_scale, frozen):
    """One Adam step on the components in coordinates whitened by their current factors L_k:
    c_k = c_k + L_k m_k, W_k = W_k + L_k V_k, L_k ← L_k A_k (A_k lower-triangular, log-diagonal, A = I at
    m = V = 0), so that a step moves a mean by about lr standard deviations of its own component and changes its
    factor by about the fraction lr whatever its scale (plain steps on (c, W, L) move every entry by about lr in
    absolute units: far too much across the thin directions of a robot's constraint manifold, far too little
    along its null space). The gradient is chained by hand (`whitened_grads`):
        ∂/∂m_k = L_kᵀ ∂/∂c_k,   ∂/∂V_k = L_kᵀ ∂/∂W_k,   ∂/∂A_k = tril(L_kᵀ ∂/∂L_k) (at A = I);
    the Adam moments live in these coordinates (same shapes as c, W, chol_raw: checkpoints are unchanged).
    The gates' parameters take plain steps."""
    p = model.params
    w = {k: p[k] for k in model.gate_keys}
    for key in ("c", "W", "chol_raw"):
        w[key] = np.zeros_like(p[key])
    opt.step(w, whitened_grads(model, grads), lr_scale=lr_scale, frozen=frozen)
    apply_whitened(model, w)


def fit_conditional(target, model, sampler, *, steps=1000, tasks=8, samples=4, lr=None, seed=0,
                    gate_fraction=0.2, schedule=None, callback=None, lr_final=0.1, reseed_every=50,
                    reseed_threshold=1e-3, max_condition=1e8, time_budget=None, progress=True, progress_every=5.0,
                    checkpoint=None, checkpoint_every=200, resume=False, evaluations_offset=0, score=True,
                    whitened=True, out=None):
    """Fit the conditional mixture `model` (updated in place) to the conditional target over p(y) = `sampler`;
    return a `pinvi.fit.FitResult` (history keys as `pinvi.fit`; −ELBO averaged over the step's tasks).

    tasks: Ny task parameters drawn per step; samples: S per task and component (Ny·K·S target evaluations a
    step); lr: step sizes per parameter group (merged over DEFAULT_LR); seed: tasks, noise and re-seeding;
    gate_fraction: share of the steps with every gate parameter frozen; schedule(step, steps) -> dict with
    'temperature' and/or 'lr_scale'; callback(step, model, info); lr_final: cosine decay to this fraction;
    reseed_every (0: never) / reseed_threshold: see `_reseed` (its probe: 1024 draws of p(y)); max_condition: after every step, a component
    factor L_k with a larger condition number is reset to its diagonal (see `_repair_factors`; None: never; the
    history's 'repaired' column counts them); time_budget: seconds; progress lines every
    progress_every seconds to `out` (default stderr); checkpoint: .npz path written every checkpoint_every
    steps and at the end, resume=True continues from it; score: True / False (see `neg_elbo_and_grad`), or a
    fraction f in [0, 1]: the score term during the first f·steps, then the score-free ("sticking the landing")
    gradient, whose variance vanishes near the optimum (the score term stabilises the early steps);
    whitened: component steps in coordinates whitened by their own factors (`_whitened_step`, default; its
    step sizes are DEFAULT_LR_WHITENED) or plain Adam steps on (c, W, chol_raw) (DEFAULT_LR).
    """
    if not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be a non-negative integer, got {steps!r}")
    for name, v in (("tasks", tasks), ("samples", samples)):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if not isinstance(score, (bool, np.bool_)) and not (isinstance(score, (float, int)) and 0.0 <= score <= 1.0):
        raise ValueError(f"score must be True, False or a fraction in [0, 1], got {score!r}")
    if not 0.0 <= gate_fraction <= 1.0:
        raise ValueError(f"gate_fraction must be in [0, 1], got {gate_fraction}")
    _check_target(model, target)
    out = out or sys.stderr
    K = model.n_components
    rates = dict(DEFAULT_LR_WHITENED if whitened else DEFAULT_LR)
    rates.update(lr or {})
    unknown = [k for k in (lr or {}) if k not in DEFAULT_LR]
    if unknown:
        raise KeyError(f"unknown parameter group(s) {unknown} in lr; groups: {list(DEFAULT_LR)}")
    opt = Adam(lr=0.05, group_lr={k: v for k, v in rates.items() if k in model.params})
    rng = np.random.default_rng(seed)
    history = {k: [] for k in HISTORY_KEYS + ("repaired",)}
    start, evaluations, seconds_before = 0, int(evaluations_offset), 0.0
    if checkpoint is not None and resume and Path(checkpoint).exists():
        history, start, evaluations, seconds_before = _load_checkpoint(checkpoint, model, opt, rng)
    gate_steps = int(round(gate_fraction * steps))
    t0 = time.perf_counter() - seconds_before
    output = LoopOutput(steps, start, seconds_before, progress=progress, progress_every=progress_every, out=out,
                        checkpoint=checkpoint, checkpoint_every=checkpoint_every, time_budget=time_budget)
    stopped, step, info = None, start, {}
    dy = model.task_dim
    for step in range(start, steps):
        settings = schedule(step, steps) if schedule else {}
        if "temperature" in settings:
            target.temperature = settings["temperature"]
        good = model.get_params()
        Y = draw_tasks(sampler, tasks, rng, dy)
        try:
            with_score = bool(score) if isinstance(score, (bool, np.bool_)) else step < score * steps
            value, grads, info = neg_elbo_and_grad(model, target, Y, samples, rng=rng, score=with_score)
            frozen = tuple(model.gate_keys) if step < gate_steps or K == 1 else ()
            lr_scale = cosine_decay(step, steps, lr_final) * settings.get("lr_scale", 1.0)
            if whitened:
                _whitened_step(model, opt, grads, lr_scale, frozen)
            else:
                opt.step(model.params, grads, lr_scale=lr_scale, frozen=frozen)
            model.check_params_finite()
            repaired = 0 if max_condition is None else len(_repair_factors(model, opt, max_condition))
        except (NonFiniteError, np.linalg.LinAlgError) as exc:
            model.set_params(good)
            stopped = stop_message(step, exc)
            print(f"pinvi fit_conditional: {stopped}", file=out)
            break
        evaluations += info["evaluations"]
        temperature = getattr(target, "temperature", 1.0)
        elapsed = time.perf_counter() - t0
        neg_elbo = record_step(history, step, info, evaluations, elapsed, temperature, repaired=repaired)
        if reseed_every and step >= gate_steps and (step + 1) % reseed_every == 0 and step + 1 < steps:
            _reseed(model, opt, info, reseed_threshold, draw_tasks(sampler, 1024, rng, dy))
        if callback is not None:
            callback(step, model, info)
        if output.end_step(step, neg_elbo, info["entropy"], temperature, evaluations, elapsed, model, opt, rng,
                           history):
            stopped = output.budget_message(step)
            step += 1
            break
    else:
        step = steps
    elapsed = time.perf_counter() - t0
    output.finish(step, model, opt, rng, history, evaluations, elapsed)
    return FitResult(model, history, opt, step, evaluations, elapsed, stopped, info)
