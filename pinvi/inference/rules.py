"""Update rules: one training step of a model on an objective (the gmmvi design: the loop delegates the step to
a rule, the rule to the objective for its estimate).

A rule has `prepare(model, objective)` (checks and fresh state), `step(model, objective, ctx)` → info (value,
entropy, expected_log_p, evaluations, X, log_p, log_q, component, ...), `evaluations_per_step`, a `state_dict` /
`load_state_dict` for checkpoints, and `components_changed` for the hooks that move, add or repair components.
The step context `ctx` (`StepContext`) carries the step, the fraction of the budget spent, the step-size
multiplier of the schedule (`lr_scale`), whether the weights are frozen, and the random generator.

* `Adam` — plain Adam on the reparameterised gradient of the unconstrained parameters (`params`).
* `WhitenedAdam` — Adam in coordinates whitened by each component's own factor L_k: location
  (means, or c and W) = location₀ + L₀ m, L = L₀ A with A lower-triangular and a log-diagonal, (m, A) = (0, I)
  at the reference (L₀, location₀). The reference is the start (`rewhiten_every=0`), or the current model every
  that many steps: every step (1; the Adam moments carry over), or every N > 1 steps (the moments of the whitened
  coordinates restart then, since their scale changed). A step then moves a mean by about lr standard deviations of its own
  component and changes its factor by about the fraction lr, whatever its scale: one step size suits directions
  whose widths differ by orders of magnitude, as on a robot's constraint manifold. The gradient is chained by
  hand: ∂/∂m = L₀ᵀ ∂/∂location, ∂/∂A = tril(L₀ᵀ ∂/∂L) (∂/∂log A_ii = A_ii ∂/∂A_ii).
* `IBLR` — natural-gradient mixture VI: every Gaussian component follows the improved Bayesian learning rule
  (Lin, Schmidt & Khan 2020), Λ ← Λ + β G + (β²/2) G Λ⁻¹ G, μ ← μ + β Λ⁻¹ E[∇(log p̃ − log q)], with
  G = −E_qk[∇²(log p̃ − log q)] from the component's own samples by Stein's lemma (`stein_hessian`), in the
  component's whitened frame (`iblr_step`, positive definite for any β); weights by mirror descent
  (`weight_step`); samples per component partly by weight (`allocate_samples`).

Step sizes are dicts keyed by the model's parameter names (`model.params`); an unknown key is an error; a step
size of 0 freezes that group.
"""

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from pinvi.errors import NonFiniteError
from pinvi.inference.adam import Adam as AdamOptimizer
from pinvi.linalg import tri_inv

__all__ = ["StepContext", "UpdateRule", "Adam", "WhitenedAdam", "IBLR", "RULES", "allocate_samples",
           "stein_hessian", "iblr_step", "weight_step"]


@dataclass
class StepContext:
    """What a step knows of the run: step index, fraction of the budget spent (0 … 1), the schedule's step-size
    multiplier, whether the weights (logits or gates) are frozen this step, and the random generator."""
    step: int
    fraction: float
    lr_scale: float
    rng: np.random.Generator
    freeze_weights: bool = False
    info: dict = field(default_factory=dict)


def _check_positive_int(name, v):
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return int(v)


def _check_score(score):
    if isinstance(score, (bool, np.bool_)):
        return bool(score)
    if isinstance(score, (int, float)) and 0.0 <= score <= 1.0 and not isinstance(score, bool):
        return float(score)
    raise ValueError(f"score must be True, False or a fraction in [0, 1] (the score term during that share of the "
                     f"budget), got {score!r}")


class UpdateRule(ABC):
    """Base class of the update rules (see the module docstring)."""

    name = ""
    DEFAULT_LR = {}

    def __init__(self, samples, score=True, lr=None):
        self.samples = samples
        self.score = _check_score(score)
        self.lr = dict(lr or {})
        for k, v in self.lr.items():
            if not isinstance(k, str):
                raise ValueError(f"step-size keys must be parameter names (str), got {k!r}")
            if not (isinstance(v, (int, float, np.floating)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"step size lr[{k!r}] must be a non-negative number, got {v!r}")

    def options(self):
        """The keyword arguments that rebuild this rule (`type(rule)(**rule.options())`)."""
        return {"samples": self.samples, "score": self.score, "lr": dict(self.lr)}

    def settings(self):
        """The rule's name and options (for the recipe summary and the checkpoint signature)."""
        return {"rule": self.name, **self.options()}

    def replace(self, **changes):
        """A new rule of the same kind with some options changed (ValueError naming an unknown option)."""
        opts = self.options()
        unknown = sorted(set(changes) - set(opts))
        if unknown:
            raise ValueError(f"unknown option(s) {unknown} of the {self.name} rule; its options are {sorted(opts)}")
        opts.update(changes)
        return type(self)(**opts)

    def rates(self, model):
        """Step sizes per parameter group of `model`: the defaults updated by `lr`; ValueError on an unknown key."""
        unknown = sorted(k for k in self.lr if k not in model.params)
        if unknown:
            raise ValueError(f"unknown step-size key(s) {unknown} for a {model.family} model; its parameter groups "
                             f"are {sorted(model.params)}")
        rates = {k: self.DEFAULT_LR.get(k, 0.05) for k in model.params}
        rates.update({k: float(v) for k, v in self.lr.items()})
        return rates

    def with_score(self, ctx):
        return self.score if isinstance(self.score, bool) else ctx.fraction < self.score

    def evaluations_per_step(self, model, objective):
        return objective.evaluations_per_step(model, self.samples)

    @abstractmethod
    def prepare(self, model, objective):
        """Check that the rule applies to `model` and `objective`; start a fresh state."""

    @abstractmethod
    def step(self, model, objective, ctx):
        """One update of `model` (in place); returns the step's info dict."""

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        if state:
            raise ValueError(f"the {self.name} rule has no state, the checkpoint holds {sorted(state)[:5]}")

    def components_changed(self, model, rows=None, parent=None, groups=None):
        """Hooks changed components: `rows` (indices) were moved or repaired (only the parameter `groups` if
        given), or the components were rebuilt from old ones (`parent[j]` = the old row of new row j)."""


class _AdamBased(UpdateRule):
    def _frozen(self, model, ctx, rates):
        frozen = {k for k, v in rates.items() if v == 0.0}
        if ctx.freeze_weights or model.n_components == 1:
            frozen |= set(model.weight_keys)
        return tuple(frozen)

    def state_dict(self):
        return self.opt.state_dict(prefix="adam/")

    def load_state_dict(self, state):
        self.opt.load_state_dict(state, prefix="adam/")


class Adam(_AdamBased):
    """Plain Adam on the unconstrained parameters; `samples` S per component (and task) and step."""

    name = "adam"
    DEFAULT_LR = {"logits": 0.05, "means": 0.05, "chol_raw": 0.05, "log_std": 0.05, "kappa": 0.02, "bend_axis": 0.05,
                  "gate_A": 0.05, "gate_means": 0.05, "gate_chol_raw": 0.05, "W": 0.05, "c": 0.05}

    def __init__(self, samples=20, lr=None, score=True):
        super().__init__(_check_positive_int("samples", samples), score, lr)

    def prepare(self, model, objective):
        objective.check(model)
        self._rates = self.rates(model)
        self.opt = AdamOptimizer(lr=0.05, group_lr=self._rates)

    def step(self, model, objective, ctx):
        _, grads, info = objective.estimate(model, self.samples, ctx.rng, score=self.with_score(ctx))
        self.opt.step(model.params, grads, lr_scale=ctx.lr_scale, frozen=self._frozen(model, ctx, self._rates))
        model.check_params_finite()
        return info

    def components_changed(self, model, rows=None, parent=None, groups=None):
        if parent is not None:
            self.opt.take_rows(parent, n_rows=int(np.max(parent)) + 1)
        if rows is not None and len(rows):
            self.opt.reset_rows(rows, groups=groups, n_rows=None if groups else model.n_components)


class WhitenedAdam(_AdamBased):
    """Adam in each component's whitened coordinates (see the module docstring); full-covariance models."""

    name = "whitened"
    DEFAULT_LR = {"logits": 0.05, "means": 0.02, "chol_raw": 0.02, "kappa": 0.02, "bend_axis": 0.02,
                  "gate_A": 0.05, "gate_means": 0.05, "gate_chol_raw": 0.05, "W": 0.02, "c": 0.02}

    def __init__(self, samples=10, lr=None, score=True, rewhiten_every=1):
        super().__init__(_check_positive_int("samples", samples), score, lr)
        if isinstance(rewhiten_every, (bool, np.bool_)) or not isinstance(rewhiten_every, (int, np.integer)) \
                or rewhiten_every < 0:
            raise ValueError(f"rewhiten_every must be a non-negative integer (0: never), got {rewhiten_every!r}")
        self.rewhiten_every = int(rewhiten_every)

    def options(self):
        return dict(super().options(), rewhiten_every=self.rewhiten_every)

    def prepare(self, model, objective):
        objective.check(model)
        if "chol_raw" not in model.params:
            raise ValueError("whitened steps need full-covariance components (chol_raw); this model has "
                             f"{sorted(model.params)}")
        self._rates = self.rates(model)
        self.opt = AdamOptimizer(lr=0.05, group_lr=self._rates)
        self._fold(model)

    # the reference (location₀, L₀, log diag L₀) and the whitened coordinates (m per location key, a)
    def _fold(self, model, rows=None):
        p = model.params
        if rows is None:
            self.ref = {k: p[k].copy() for k in model.location_keys}
            self.ref["L"] = model.chol
            self.ref["logd"] = np.diagonal(p["chol_raw"], axis1=1, axis2=2).copy()
            self.w = {k: np.zeros_like(p[k]) for k in (*model.location_keys, "chol_raw")}
            return
        L = model.chol
        for k in model.location_keys:
            self.ref[k][rows] = p[k][rows]
        self.ref["L"][rows] = L[rows]
        self.ref["logd"][rows] = np.diagonal(p["chol_raw"], axis1=1, axis2=2)[rows]
        for k in self.w:
            self.w[k][rows] = 0.0

    def _whitened_grads(self, model, grads):
        L0, D = self.ref["L"], model.dim
        d = np.arange(D)
        L0T = np.swapaxes(L0, 1, 2)
        g = {k: grads[k] for k in model.params if k not in self.w}
        for k in model.location_keys:
            gk = grads[k]
            g[k] = np.einsum("kji,kj->ki", L0, gk) if gk.ndim == 2 else L0T @ gk
        L = model.chol
        gL = np.tril(grads["chol_raw"], -1)
        gL[:, d, d] = grads["chol_raw"][:, d, d] / L[:, d, d]
        gA = np.tril(L0T @ gL)
        gA[:, d, d] *= np.exp(self.w["chol_raw"][:, d, d])
        g["chol_raw"] = gA
        return g

    def _apply(self, model):
        p, D = model.params, model.dim
        d = np.arange(D)
        L0 = self.ref["L"]
        for k in model.location_keys:
            m = self.w[k]
            p[k][...] = self.ref[k] + (np.einsum("kij,kj->ki", L0, m) if m.ndim == 2 else L0 @ m)
        a = self.w["chol_raw"]
        A = np.tril(a, -1)
        with np.errstate(over="ignore"):
            A[:, d, d] = np.exp(a[:, d, d])
        L = np.tril(L0 @ A)
        p["chol_raw"][...] = np.tril(L, -1)
        p["chol_raw"][:, d, d] = self.ref["logd"] + a[:, d, d]

    def step(self, model, objective, ctx):
        if self.rewhiten_every and ctx.step % self.rewhiten_every == 0:
            self._fold(model)
            if self.rewhiten_every > 1 and ctx.step > 0:       # the coordinates' scale changed: fresh moments
                self.opt.reset(*[k for k in self.w if k in self.opt.m])
        _, grads, info = objective.estimate(model, self.samples, ctx.rng, score=self.with_score(ctx))
        g = self._whitened_grads(model, grads)
        coords = dict(self.w)
        coords.update({k: model.params[k] for k in model.params if k not in self.w})
        self.opt.step(coords, g, lr_scale=ctx.lr_scale, frozen=self._frozen(model, ctx, self._rates))
        self._apply(model)
        model.check_params_finite()
        return info

    def state_dict(self):
        state = super().state_dict()
        state.update({f"whitened/ref:{k}": v.copy() for k, v in self.ref.items()})
        state.update({f"whitened/w:{k}": v.copy() for k, v in self.w.items()})
        return state

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self.ref = {k[len("whitened/ref:"):]: np.array(v, float) for k, v in state.items()
                    if k.startswith("whitened/ref:")}
        self.w = {k[len("whitened/w:"):]: np.array(v, float) for k, v in state.items() if k.startswith("whitened/w:")}
        if "L" not in self.ref or "chol_raw" not in self.w:
            raise ValueError("the checkpoint lacks the whitened rule's reference")

    def components_changed(self, model, rows=None, parent=None, groups=None):
        if parent is not None:
            self._fold(model)
            self.opt.take_rows(parent, n_rows=int(np.max(parent)) + 1)
            return
        if rows is not None and len(rows):
            self._fold(model, rows)
            self.opt.reset_rows(rows, groups=groups, n_rows=None if groups else model.n_components)


class IBLR(UpdateRule):
    """Natural-gradient steps of full-covariance Gaussian mixtures (see the module docstring).

    samples: mean samples per component and step (a step costs about K · samples evaluations); min_samples,
    allocation: see `allocate_samples`; beta: the components' step (times the schedule's lr_scale); beta_means:
    the means' step if different (None: beta); beta_weights: the weights' mirror-descent step (not decayed);
    max_step: clip of the whitened precision step (None: none).
    """

    name = "iblr"

    def __init__(self, samples=4.0, beta=0.15, beta_weights=0.1, beta_means=None, min_samples=2, allocation=0.5,
                 max_step=None):
        if not (isinstance(samples, (int, float)) and not isinstance(samples, bool) and samples >= 2):
            raise ValueError(f"samples (mean per component) must be a number >= 2, got {samples!r}")
        super().__init__(float(samples), True, None)
        for name, v in (("beta", beta), ("beta_weights", beta_weights)):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {v!r}")
        if beta_means is not None and not (np.isfinite(beta_means) and beta_means >= 0):
            raise ValueError(f"beta_means must be None or a non-negative number, got {beta_means!r}")
        self.min_samples = _check_positive_int("min_samples", min_samples)
        if self.min_samples < 2:
            raise ValueError("min_samples must be at least 2 (the centred Stein estimate)")
        if not 0.0 <= allocation <= 1.0:
            raise ValueError(f"allocation must be in [0, 1], got {allocation}")
        self.beta, self.beta_weights, self.beta_means = float(beta), float(beta_weights), beta_means
        self.allocation, self.max_step = float(allocation), max_step

    def options(self):
        return {"samples": self.samples, "beta": self.beta, "beta_weights": self.beta_weights,
                "beta_means": self.beta_means, "min_samples": self.min_samples, "allocation": self.allocation,
                "max_step": self.max_step}

    def prepare(self, model, objective):
        objective.check(model)
        if model.family != "gaussian" or model.covariance_type != "full" or objective.conditional:
            raise ValueError("the natural-gradient rule (iblr) needs an unconditional full-covariance Gaussian "
                             f"mixture, got a {model.family} model")

    def _counts(self, model):
        K = model.n_components
        total = max(int(round(self.samples * K)), K * self.min_samples)
        return allocate_samples(model.weights, total, self.min_samples, self.allocation)

    def evaluations_per_step(self, model, objective):
        return int(self._counts(model).sum())

    def step(self, model, objective, ctx):
        counts = self._counts(model)
        st = objective.statistics(model, counts, ctx.rng)
        means, chol = model.means.copy(), model.chol
        h = st["grad_log_p"] - st["grad_log_q"]
        hbar = np.add.reduceat(h, st["starts"], axis=0) / counts[:, None] + st.get("mean_bonus", 0.0)
        hess = stein_hessian(h, st["eta"], tri_inv(chol), counts)
        b = self.beta * ctx.lr_scale
        bm = None if self.beta_means is None else self.beta_means * ctx.lr_scale
        new_means, new_chol = iblr_step(means, chol, hbar, hess, b, max_step=self.max_step, beta_means=bm)
        if not (np.all(np.isfinite(new_means)) and np.all(np.isfinite(new_chol))):
            raise NonFiniteError("the natural-gradient component update went non-finite")
        p = model.params
        D = model.dim
        p["means"][...] = new_means
        p["chol_raw"][...] = np.tril(new_chol, -1)
        p["chol_raw"][:, np.arange(D), np.arange(D)] = np.log(np.diagonal(new_chol, axis1=1, axis2=2))
        if not ctx.freeze_weights and model.n_components > 1:
            p["logits"][...] = weight_step(model.log_weights, st["values"], self.beta_weights)
        model.check_params_finite()
        return st


RULES = {"adam": Adam, "whitened": WhitenedAdam, "iblr": IBLR}


# ------------------------------------------------------------------------------------------ the iBLR pieces
def allocate_samples(weights, total, minimum=2, share=0.5):
    """Samples per component (K,) ints: `minimum` each, the rest split (1 − share) evenly and share ∝ weight.

    The sum is at most `total` (floors); total must be at least K · minimum.
    """
    w = np.asarray(weights, dtype=float)
    K = w.size
    if w.ndim != 1 or K < 1 or np.any(~np.isfinite(w)) or np.any(w < 0) or not w.sum() > 0:
        raise ValueError("weights must be a 1-D array of non-negative numbers with a positive sum")
    if minimum < 1 or total < K * minimum:
        raise ValueError(f"total ({total}) must be at least K · minimum = {K} · {minimum}")
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"share must be in [0, 1], got {share}")
    w = w / w.sum()
    extra = int(total) - K * int(minimum)
    return int(minimum) + np.floor(extra * ((1.0 - share) / K + share * w) + 1e-9).astype(int)



def stein_hessian(h, eta, chol_inv, counts):
    """Per-component Stein estimates of E_qk[∇² f] from gradients h = ∇f at x = μ_k + L_k η.

    h, eta: (N, D), rows grouped by component (counts (K,) rows each, every count ≥ 2);
    chol_inv: (K, D, D) the L_k⁻¹. Returns (K, D, D) symmetric:
    sym( Σ_s (h_s − h̄_k) η_sᵀ / (S_k − 1) · L_k⁻¹ ), unbiased for E[∇f ηᵀ] L⁻¹ = E[∇² f] (Stein's lemma).
    """
    h = np.asarray(h, dtype=float)
    eta = np.asarray(eta, dtype=float)
    counts = np.asarray(counts, dtype=int)
    K = counts.size
    if h.shape != eta.shape or h.ndim != 2 or h.shape[0] != counts.sum():
        raise ValueError("h and eta must be (N, D) with N = sum(counts)")
    if np.any(counts < 2):
        raise ValueError("every component needs at least 2 samples for the centred Stein estimate")
    if chol_inv.shape != (K, h.shape[1], h.shape[1]):
        raise ValueError(f"chol_inv must have shape ({K}, D, D)")
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    comp = np.repeat(np.arange(K), counts)
    hbar = np.add.reduceat(h, starts, axis=0) / counts[:, None]
    C = np.add.reduceat(np.einsum("ni,nj->nij", h - hbar[comp], eta), starts, axis=0)
    A = (C / (counts - 1)[:, None, None]) @ chol_inv
    return 0.5 * (A + A.transpose(0, 2, 1))



def iblr_step(means, chol, grad_mean, hess, beta, max_step=None, beta_means=None):
    """One iBLR step of every Gaussian component; returns (means, chol) new.

    grad_mean: (K, D) E_qk[∇f]; hess: (K, D, D) E_qk[∇²f] (symmetric), f = log p̃ − log q; beta: scalar or
    (K,). In the whitened frame of component k (x = μ + L z) G = −Lᵀ hess L = V diag(g) Vᵀ and the new
    precision is I + βG + (β²/2) G² = V diag(1 + βg + β²g²/2) Vᵀ ≥ I/2 (positive definite for any β);
    with max_step, βg is clipped to [−max_step, max_step] first. Σ_new = L V diag(1/λ) Vᵀ Lᵀ, and
    μ_new = μ + β_μ Σ_new grad_mean with β_μ = beta_means (default: beta).
    """
    means = np.asarray(means, dtype=float)
    chol = np.asarray(chol, dtype=float)
    K, D = means.shape
    beta = np.broadcast_to(np.asarray(beta, dtype=float), (K,))
    if np.any(~np.isfinite(beta)) or np.any(beta < 0):
        raise ValueError("beta must be non-negative")
    Gw = -(chol.transpose(0, 2, 1) @ hess @ chol)
    Gw = 0.5 * (Gw + Gw.transpose(0, 2, 1))
    g, V = np.linalg.eigh(Gw)
    bg = beta[:, None] * g
    if max_step is not None:
        bg = np.clip(bg, -max_step, max_step)
    lam = 1.0 + bg + 0.5 * bg * bg
    B = chol @ V                                              # Σ_new = B diag(1/λ) Bᵀ
    Sig = (B / lam[:, None, :]) @ B.transpose(0, 2, 1)
    Sig = 0.5 * (Sig + Sig.transpose(0, 2, 1))
    beta_m = beta if beta_means is None else np.broadcast_to(np.asarray(beta_means, dtype=float), (K,))
    new_means = means + beta_m[:, None] * np.einsum("kij,kj->ki", Sig, grad_mean)
    new_chol = np.linalg.cholesky(Sig)
    return new_means, new_chol



def weight_step(log_w, m, beta):
    """Mirror descent on the weights: log π ← log π − β (m − Σ π m), normalised. Returns the new log π."""
    log_w = np.asarray(log_w, dtype=float)
    m = np.asarray(m, dtype=float)
    if log_w.shape != m.shape or log_w.ndim != 1:
        raise ValueError("log_w and m must be 1-D arrays of the same length")
    w = np.exp(log_w - np.max(log_w))
    w /= w.sum()
    new = log_w - beta * (m - w @ m)
    return new - (np.max(new) + np.log(np.sum(np.exp(new - np.max(new)))))
