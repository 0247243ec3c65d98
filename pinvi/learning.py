"""Learning the experts' parameters θ from demonstrated configurations (the paper's §Learning objectives).

    params = Parameters(target, {"goal.means": "real", "goal.weights": "simplex", "goal.std": "positive"})
    q = pinvi.solve(target, ...).model                   # a mixture fitted to p̃(· | θ₀)
    result = learn(target, X, params, q, iterations=300, seed=0)
    result.values                                         # {name: θ̂}, also set in the target's experts
    result.save("learned.npz")                            # with the target's description; load_learned(...)

**Maximum likelihood.** p(x | θ) = p̃(x | θ) / C(θ) with p̃ = Π_m p_m(T_m(x) | θ_m)^(1/T). The gradient of the
average log-likelihood of the data X = {x_n} (eq. `poe_gradient`) is

    ∂/∂θ_m (1/N) Σ_n log p(x_n | θ) = (1/N) Σ_n ∂ log p̃_m(x_n)/∂θ_m − E_{p(·|θ)}[∂ log p̃_m/∂θ_m],

the experts' own `param_grad` at T_m(x) (divided by the temperature). The expectation under the intractable
p(· | θ) is estimated by self-normalised importance sampling with a mixture q fitted by VI to the current p̃:
M draws x_i ~ q, w_i ∝ p̃(x_i | θ)/q(x_i), E_p[f] ≈ Σ_i w_i f(x_i); its effective sample size
ESS = (Σ w)² / Σ w² is reported, and q is refitted (a longer VI run) when ESS/M falls below `refit_ess`.
Optionally q is replaced by a fresh fit every `refresh_every` iterations (`refresh`). The same draws give log Ĉ = log (1/M) Σ_i p̃(x_i)/q(x_i), hence the objective (the average log-likelihood)
of every iteration. Each iteration alternates a warm-started VI update of q (`pinvi.inference.loop.run`,
the one loop, with any rule and hooks) and an Adam step on θ (`pinvi.inference.adam.Adam`, a cosine step-size
schedule); θ̂ is the average of the last quarter of the iterates (`average`, Polyak–Ruppert: the steps' Monte-Carlo
noise averaged out). MAP: `priors` {name: prior} add (1/N) Σ log prior(θ) to the objective.

**Chains for high dimension** (`expectation="hmc"`). In high dimension a VI fit under-covers p and the weights
degenerate (learn-talos, 34-D: ESS 2–20 of 10⁵), so the IS expectation carries q's shape into θ̂. Then q serves as
initialiser and proposal of persistent MCMC chains that leave p(· | θ) invariant: every iteration an independence
Metropolis–Hastings move proposed by q (accepted with min(1, w(x')/w(x)), w = p̃/q, both at the current θ and q:
the jump between modes with q's masses) and k HMC transitions in coordinates whitened by q's (later the chains')
covariance; E_p[score] is the average over the chains' states (stochastic approximation: Younes 1989, Tieleman
2008). `standard_errors(..., draws=)` takes the Fisher information from draws of p (`hmc_draws`) instead of IS.
Where θ̂ sits at a boundary (a width run to zero: no demonstration reaches an inequality's edge) the asymptotic SE
does not measure the uncertainty; `log_likelihood_ratio` gives the likelihood-ratio statistic between two θ (the
normalisers' ratio from draws of the wider density), whose signed root is the analogue of z there.

**Parameters and their constraints.** A learnable parameter is named "term.key" (a term of the target and a
parameter of its expert, `expert.params`); it is shared (no per-sample values). Adam works on free
coordinates φ: "real" θ = φ; "positive" θ = exp φ (widths); "unit" θ = sigmoid φ (a Uni-Gauss weight);
"simplex" θ = softmax φ over the last axis (mixing weights). Without a constraint, the name decides: std → positive,
weights → simplex, weight → unit, anything else real.

**Baselines** (`contrastive_divergence`): CD-k replaces the expectation by the average over k HMC transitions
(`pinvi.evaluation.hmc.HMC`; the diagonal mass and the first step size from a short adaptation at θ₀, the step size
then nudged after every iteration towards a mean acceptance statistic of 0.8, since θ moves) started at the data;
persistent CD keeps the chains from one iteration to the next. Started inside the data's modes, the chains do
not move between separated modes, so the relative mass of the modes does not enter the gradient (Hinton 2002;
the paper's argument for q).

**History, progress, checkpoints, seed** are as in the solver: one history row per iteration
(`HISTORY_KEYS` and one column per parameter entry, "θ:name[i][j]"), a progress line every `progress_every` seconds
(stderr), an atomic checkpoint every `checkpoint_every` iterations and at the end (`resume=True` continues
bit-identically after checking the run's signature), a non-finite gradient stops cleanly with the last good θ
(`status` "non-finite"); the same seed gives the same result.
"""

import hashlib
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.special import expit, logit, logsumexp, softmax

from pinvi.distributions.io import model_from_state, model_state
from pinvi.errors import NonFiniteError, check_finite
from pinvi.evaluation.hmc import HMC
from pinvi.evaluation.hmc import ess as chain_ess
from pinvi.files import FileFormatError, atomic_write, read_checkpoint_file, read_npz, save_npz, write_checkpoint
from pinvi.inference.adam import Adam
from pinvi.inference.hooks import cosine
from pinvi.inference.loop import Budget, run
from pinvi.inference.objectives import ELBO
from pinvi.inference.rules import IBLR
from pinvi.inference.rules import Adam as AdamRule

__all__ = ["CONSTRAINTS", "Parameters", "NormalPrior", "LogNormalPrior", "DirichletPrior", "learn",
           "contrastive_divergence", "LearnResult", "HISTORY_KEYS", "LEARNED_FORMAT", "CHECKPOINT_FORMAT",
           "save_learned", "load_learned", "check_data", "log_normaliser", "held_out_log_likelihood",
           "score_covariance", "standard_errors", "log_likelihood_ratio", "expected_scores", "theta_gradient", "tail_average",
           "tune_hmc", "Whitened",
           "whitening", "hmc_moves", "hmc_draws"]

CONSTRAINTS = ("real", "positive", "unit", "simplex")
LEARNED_FORMAT = "pinvi-learned/1"
CHECKPOINT_FORMAT = "pinvi-learn-checkpoint/1"
HISTORY_KEYS = ("iteration", "objective", "log_z", "ess", "ess_fraction", "refits", "q_neg_elbo", "accept",
                "q_accept", "grad_norm", "lr_scale", "evaluations", "seconds")


def default_constraint(key):
    """The constraint a parameter named `key` gets when none is given (see the module docstring)."""
    last = key.rsplit(".", 1)[-1]
    return {"std": "positive", "weights": "simplex", "weight": "unit"}.get(last, "real")


def check_data(name, X, dim):
    """Demonstrations as a finite (N, dim) float array with N ≥ 1; ValueError naming `name` otherwise (an empty
    set, a wrong dimension, NaN or infinite rows — the first rows named)."""
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}) (one configuration per row), got {X.shape}")
    if X.shape[0] == 0:
        raise ValueError(f"{name} is empty: learning needs at least one demonstration")
    bad = np.flatnonzero(~np.all(np.isfinite(X), axis=1))
    if bad.size:
        rows = bad[:10].tolist() + (["..."] if bad.size > 10 else [])
        raise ValueError(f"{name} has {bad.size} row(s) with NaN or infinite entries: rows {rows}")
    return X


# ------------------------------------------------------------------------------------------ parameters
def _to_free(theta, constraint):
    if constraint == "real":
        return theta.copy()
    if constraint == "positive":
        return np.log(theta)
    if constraint == "unit":
        return logit(theta)
    lw = np.log(theta)
    return lw - lw.mean(axis=-1, keepdims=True)


def _from_free(phi, constraint):
    if constraint == "real":
        return phi.copy()
    if constraint == "positive":
        return np.exp(phi)
    if constraint == "unit":
        return expit(phi)
    return softmax(phi, axis=-1)


def _free_grad(theta, g, constraint):
    """d/dφ from d/dθ at θ."""
    if constraint == "real":
        return g
    if constraint == "positive":
        return theta * g
    if constraint == "unit":
        return theta * (1.0 - theta) * g
    return theta * (g - np.sum(theta * g, axis=-1, keepdims=True))


def _check_constraint(name, a, constraint):
    if constraint == "positive" and np.any(a <= 0):
        raise ValueError(f"{name} must be > 0 (constraint 'positive'), got minimum {np.min(a)}")
    if constraint == "unit" and np.any((a <= 0) | (a >= 1)):
        raise ValueError(f"{name} must be in (0, 1) (constraint 'unit')")
    if constraint == "simplex":
        if a.ndim == 0 or np.any(a <= 0) or np.any(np.abs(a.sum(axis=-1) - 1.0) > 1e-9):
            raise ValueError(f"{name} must be positive weights summing to 1 along the last axis (constraint 'simplex')")


class Parameters:
    """The learnable parameters of a target: names "term.key", constraints, values, free coordinates and the
    per-sample scores ∂ log p̃(x)/∂θ (see the module docstring).

    target: a `pinvi.target.Target` (terms with experts; no task parameter); names: a list of "term.key" (default
    constraints) or a dict {"term.key": constraint}. KeyError for an unknown term or parameter (the known ones
    listed), ValueError for a per-sample parameter, an unknown constraint or a value that violates it.
    """

    def __init__(self, target, names):
        if not hasattr(target, "terms") or not hasattr(target, "evaluate_terms"):
            raise ValueError(f"target must be a pinvi.target.Target (terms with experts), got {type(target).__name__}")
        if getattr(target, "task_dim", None) is not None:
            raise ValueError("learning needs a target without a task parameter (bind y first: pinvi.tasks.FixedTask)")
        if isinstance(names, str):
            names = [names]
        spec = dict(names) if isinstance(names, dict) else {n: None for n in names}
        if not spec:
            raise ValueError("give at least one parameter to learn")
        terms = {t.name: t for t in target.terms}
        self.target = target
        self.names, self.constraints, self.shapes, self._where = [], {}, {}, {}
        for name, constraint in spec.items():
            if not isinstance(name, str) or "." not in name:
                raise ValueError(f"a learnable parameter is named 'term.key' (e.g. 'gripper.mean'), got {name!r}")
            term, key = name.split(".", 1)
            if term not in terms:
                raise KeyError(f"unknown term {term!r} in parameter {name!r}; the target's terms are {sorted(terms)}")
            expert = terms[term].expert
            params = expert.params
            if key not in params:
                raise KeyError(f"term {term!r} ({type(expert).__name__}) has no parameter {key!r}; its parameters are "
                               f"{sorted(params)}")
            try:
                per_sample = bool(expert.per_sample(key))
            except (KeyError, AttributeError):       # a nested expert's parameter ("expert.mean"): by its holder
                per_sample = getattr(expert, "n_samples", None) is not None
            if per_sample:
                raise ValueError(f"{name} is given per sample; only shared parameters can be learned")
            constraint = default_constraint(key) if constraint is None else constraint
            if constraint not in CONSTRAINTS:
                raise ValueError(f"unknown constraint {constraint!r} for {name}; constraints are {CONSTRAINTS}")
            value = np.asarray(params[key], dtype=float)
            _check_constraint(name, value, constraint)
            self.names.append(name)
            self.constraints[name] = constraint
            self.shapes[name] = value.shape
            self._where[name] = (terms[term], key)

    # ---------------------------------------------------------------------------------------- values
    def values(self):
        """{name: θ (a copy)}."""
        return {n: np.array(self._where[n][0].expert.params[self._where[n][1]], dtype=float) for n in self.names}

    def set(self, values):
        """Assign θ {name: value} (a subset is fine) into the experts, checked (all or nothing per term)."""
        by_term = {}
        for name, v in values.items():
            if name not in self.constraints:
                raise KeyError(f"unknown learnable parameter {name!r}; the learnable parameters are {self.names}")
            a = check_finite(name, v)
            if a.shape != self.shapes[name]:
                raise ValueError(f"{name} must have shape {self.shapes[name]}, got {a.shape}")
            _check_constraint(name, a, self.constraints[name])
            term, key = self._where[name]
            by_term.setdefault(term.name, (term, {}))[1][key] = a
        for term, kw in by_term.values():
            term.expert.set(**kw)

    def free(self, values=None):
        """The free coordinates φ {name: array} of θ (default the current values)."""
        values = self.values() if values is None else values
        return {n: np.array(_to_free(np.asarray(values[n], float), self.constraints[n]), dtype=float)
                for n in self.names}

    def from_free(self, phi):
        """θ {name: array} from the free coordinates φ."""
        return {n: np.array(_from_free(np.asarray(phi[n], float), self.constraints[n]), dtype=float)
                for n in self.names}

    def free_grad(self, values, grads):
        """d/dφ {name: array} from d/dθ at θ = values."""
        return {n: _free_grad(np.asarray(values[n], float), np.asarray(grads[n], float), self.constraints[n])
                for n in self.names}

    def columns(self):
        """The history's parameter columns: "θ:name" for a scalar, "θ:name[i][j]" per entry."""
        cols = []
        for n in self.names:
            shape = self.shapes[n]
            if shape == ():
                cols.append(f"θ:{n}")
            else:
                cols += [f"θ:{n}" + "".join(f"[{i}]" for i in idx) for idx in np.ndindex(*shape)]
        return cols

    def flat(self, values=None):
        """θ as one vector, in the order of `columns`."""
        values = self.values() if values is None else values
        return np.concatenate([np.ravel(values[n]) for n in self.names])

    def flat_rows(self, per_row):
        """{name: (N, *shape)} (per-row values, e.g. the scores of N configurations) as one (N, P) array, columns in
        the order of `columns` (the batched `flat`)."""
        N = len(next(iter(per_row.values())))
        return np.concatenate([np.asarray(per_row[n], float).reshape(N, -1) for n in self.names], axis=1)

    def unflat(self, vector):
        """θ {name: array} from one vector in the order of `columns` (the inverse of `flat`)."""
        v = np.asarray(vector, dtype=float).reshape(-1)
        sizes = [int(np.prod(self.shapes[n], dtype=int)) for n in self.names]
        if v.size != sum(sizes):
            raise ValueError(f"θ has {sum(sizes)} entries ({', '.join(self.columns())}), got {v.size}")
        out, i = {}, 0
        for n, k in zip(self.names, sizes):
            out[n] = v[i:i + k].reshape(self.shapes[n]).copy()
            i += k
        return out

    # ---------------------------------------------------------------------------------------- scores
    def _term_scores(self, term, U):
        T = self.target.temperature
        grads = term.expert.param_grad(U)
        return {n: np.asarray(grads[k], float) / T for n, (t, k) in self._where.items() if t is term}

    def scores(self, X):
        """(log p̃ (N,), {name: ∂ log p̃(x_n)/∂θ (N, *shape)}) at the configurations X (N, dim)."""
        terms = self.target.evaluate_terms(X, grad=False)
        T = self.target.temperature
        lp = sum(v[1] for v in terms.values()) / T
        out = {}
        for term in {id(t): t for t, _ in self._where.values()}.values():
            out.update(self._term_scores(term, terms[term.name][0]))
        return lp, out

    def cache(self, X):
        """The learnable terms' outputs at fixed configurations (they do not depend on θ), for repeated scores."""
        return _DataCache(self, X)

    def describe(self):
        """The target's description: name, dimension, terms (expert class and parameter shapes), temperature."""
        t = self.target
        return {"target": getattr(t, "name", type(t).__name__), "dim": int(t.dim),
                "terms": [{"name": term.name, "expert": type(term.expert).__name__,
                           "params": {k: list(np.shape(v)) for k, v in term.expert.params.items()}}
                          for term in t.terms]}

    def __repr__(self):
        return "Parameters(" + ", ".join(f"{n}: {self.constraints[n]} {self.shapes[n]}" for n in self.names) + ")"


class _DataCache:
    """log p̃ and the scores at fixed configurations: the non-learnable terms' log-density once, the learnable
    terms' outputs u = T_m(x) once; each call evaluates only the learnable experts at the current θ."""

    def __init__(self, parameters, X):
        self.parameters = parameters
        target = parameters.target
        terms = target.evaluate_terms(X, grad=False)
        self.learnable = {id(t): t for t, _ in parameters._where.values()}
        self.U = {t.name: terms[t.name][0] for t in self.learnable.values()}
        self.fixed = sum(v[1] for name, v in terms.items() if name not in self.U)
        self.n = X.shape[0]

    def log_prob(self):
        T = self.parameters.target.temperature
        return (self.fixed + sum(t.expert.log_prob(self.U[t.name]) for t in self.learnable.values())) / T

    def scores(self):
        out = {}
        for t in self.learnable.values():
            out.update(self.parameters._term_scores(t, self.U[t.name]))
        return out


# ------------------------------------------------------------------------------------------ priors
class NormalPrior:
    """θ ~ N(mean, std²) entrywise (MAP): log p = −½ Σ ((θ − mean)/std)² + const."""

    def __init__(self, mean, std):
        self.mean = check_finite("mean", mean)
        self.std = check_finite("std", std)
        if np.any(self.std <= 0):
            raise ValueError("the prior's std must be > 0")

    def log_prob_and_grad(self, theta):
        z = (theta - self.mean) / self.std
        return float(-0.5 * np.sum(z**2)), -z / self.std


class LogNormalPrior:
    """log θ ~ N(log median, sigma²) entrywise, for positive θ: log p = −½ Σ ((log θ − log median)/σ)² − Σ log θ."""

    def __init__(self, median, sigma):
        self.median = check_finite("median", median)
        self.sigma = check_finite("sigma", sigma)
        if np.any(self.median <= 0) or np.any(self.sigma <= 0):
            raise ValueError("the prior's median and sigma must be > 0")

    def log_prob_and_grad(self, theta):
        z = (np.log(theta) - np.log(self.median)) / self.sigma
        return float(np.sum(-0.5 * z**2 - np.log(theta))), (-z / self.sigma - 1.0) / theta


class DirichletPrior:
    """Weights θ on the simplex ~ Dirichlet(alpha): log p = Σ (α − 1) log θ + const."""

    def __init__(self, alpha):
        self.alpha = check_finite("alpha", alpha)
        if np.any(self.alpha <= 0):
            raise ValueError("the Dirichlet prior's alpha must be > 0")

    def log_prob_and_grad(self, theta):
        return float(np.sum((self.alpha - 1.0) * np.log(theta))), (self.alpha - 1.0) / theta


def _check_priors(priors, parameters):
    priors = dict(priors or {})
    for name, prior in priors.items():
        if name not in parameters.constraints:
            raise KeyError(f"a prior for {name!r}, which is not learned; the learnable parameters are "
                           f"{parameters.names}")
        if not hasattr(prior, "log_prob_and_grad"):
            raise ValueError(f"the prior of {name} must have log_prob_and_grad(theta) (NormalPrior, ...)")
    return priors


def _prior_terms(priors, values):
    lp, grads = 0.0, {}
    for name, prior in priors.items():
        v, g = prior.log_prob_and_grad(values[name])
        lp += v
        grads[name] = np.asarray(g, float)
    return lp, grads


# ------------------------------------------------------------------------------------------ estimates
def expected_scores(scores, log_w):
    """Self-normalised importance-sampling averages Σ_i w_i s_i with w ∝ exp(log_w), and the ESS."""
    log_w = np.asarray(log_w, float)
    w = np.exp(log_w - logsumexp(log_w))
    return {k: np.tensordot(w, s, axes=(0, 0)) for k, s in scores.items()}, float(1.0 / np.sum(w**2))


def _chunked_scores(parameters, X, chunk):
    """(log p̃ (N,), {name: score (N, ...)}) of `parameters.scores` over X in chunks of `chunk` rows."""
    lps, S = [], []
    for s in range(0, len(X), chunk):
        lp, sc = parameters.scores(X[s:s + chunk])
        lps.append(lp)
        S.append(sc)
    return np.concatenate(lps), {k: np.concatenate([s[k] for s in S]) for k in S[0]}


def _lw_and_scores(parameters, q, X, chunk):
    lp, scores = _chunked_scores(parameters, X, chunk)
    lq = np.concatenate([q.log_prob(X[s:s + chunk]) for s in range(0, len(X), chunk)])
    return lp - lq, scores


@dataclass
class Normaliser:
    """log C = log ∫ p̃ estimated by importance sampling with q: value, standard error, ESS, draws."""
    log_z: float
    stderr: float
    ess: float
    n: int


def log_normaliser(target, q, n=100_000, rng=None, chunk=20_000):
    """log C = log E_q[p̃/q] from n draws of q, with its standard error (delta method: std(w)/(√n mean w)) and
    the ESS of the weights."""
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n must be an integer ≥ 2, got {n!r}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    lw = []
    for s in range(0, n, chunk):
        X = q.sample(min(chunk, n - s), rng)
        lw.append(np.asarray(target.log_prob(X), float) - q.log_prob(X))
    lw = check_finite("log p̃ − log q at the draws of q", np.concatenate(lw))
    return Normaliser(*_log_mean_weight(lw, n), int(n))


def _log_mean_weight(lw, n_eff):
    """(log mean w, its standard error by the delta method std(w) / (√n_eff mean w), the weights' ESS) of
    importance weights given as log w (M,); n_eff: the draws' effective number (M for independent draws)."""
    w = np.exp(lw - lw.max())
    se = float(np.std(w, ddof=1) / (np.sqrt(n_eff) * w.mean())) if len(lw) > 1 else float("nan")
    return float(lw.max() + np.log(w.mean())), se, float(w.sum() ** 2 / np.sum(w**2))


def held_out_log_likelihood(target, X, q, n=100_000, rng=None):
    """The average log-likelihood (1/N) Σ log p̃(x_n) − log C of held-out configurations X, log C from n draws
    of q (`log_normaliser`). Returns dict mean, stderr (both parts), data_stderr (of the mean over X),
    log_z, log_z_stderr, ess."""
    X = check_data("X", X, int(target.dim))
    lp = np.asarray(target.log_prob(X), float)
    z = log_normaliser(target, q, n, rng)
    data_se = float(np.std(lp, ddof=1) / np.sqrt(len(lp))) if len(lp) > 1 else float("nan")
    return {"mean": float(lp.mean() - z.log_z), "stderr": float(np.hypot(data_se, z.stderr)),
            "data_stderr": data_se, "log_z": z.log_z, "log_z_stderr": z.stderr, "ess": z.ess, "n": z.n}


def score_covariance(parameters, q=None, n=20_000, rng=None, free=False, chunk=20_000, draws=None):
    """Cov_p[∂ log p̃/∂θ] (the Fisher information per demonstration of the exponential-family-like model p(x|θ)):
    (P, P) over `parameters.flat` entries (free coordinates φ if `free`), and an effective sample size. By
    self-normalised importance sampling with n draws of q (ESS of the weights), or, with `draws` (configurations
    drawn from p, (N, dim) or chains (C, N, dim), e.g. `hmc_draws`), their plain covariance (for chains the ESS is
    the smallest over the score entries, `pinvi.evaluation.hmc.ess`, else N). A VI fit under-covers p in high
    dimension, and with degenerate weights the IS covariance carries q's shape: give draws there."""
    if draws is not None:
        D = np.asarray(draws, float)
        X = check_data("draws", D.reshape(-1, D.shape[-1]) if D.ndim == 3 else D, int(parameters.target.dim))
        S = _chunked_scores(parameters, X, chunk)[1]
    else:
        if q is None:
            raise ValueError("give q (an importance sampler) or draws (configurations drawn from p)")
        rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        X = q.sample(n, rng)
        lw, S = _lw_and_scores(parameters, q, X, chunk)
    N = len(X)
    if free:
        S = parameters.free_grad({k: np.broadcast_to(v, (N,) + v.shape) for k, v in parameters.values().items()}, S)
    F = parameters.flat_rows(S)
    if draws is not None:                                 # plain draws of p: their covariance
        C = np.atleast_2d(np.cov(F.T))
        return C, float(np.min(chain_ess(F.reshape(D.shape[0], D.shape[1], -1)))) if D.ndim == 3 else float(N)
    w = np.exp(lw - logsumexp(lw))
    mu = w @ F
    return (F - mu).T @ ((F - mu) * w[:, None]), float(1.0 / np.sum(w**2))


def standard_errors(parameters, q=None, n_data=None, n=20_000, rng=None, draws=None, free=False):
    """Asymptotic standard errors of the maximum-likelihood θ̂ from n_data independent demonstrations:
    √diag(I⁻¹ / n_data), I = Cov_p[score] (`score_covariance`, by IS with q or from `draws` of p; a pseudo-inverse
    where I is singular, e.g. the weights on a simplex). `free`: of the free coordinates φ instead (log of a width:
    SE(log σ̂) = SE(σ̂)/σ̂), where the log-likelihood of a width is closer to quadratic at small n, so that
    (φ̂ − φ)/SE is closer to N(0, 1). Returns (se in the order of `parameters.columns()`, effective sample size)."""
    if n_data is None or n_data < 1:
        raise ValueError(f"n_data must be the number of demonstrations (≥ 1), got {n_data!r}")
    C, e = score_covariance(parameters, q, n, rng, free=free, draws=draws)
    return np.sqrt(np.clip(np.diag(np.linalg.pinv(C)), 0.0, None) / float(n_data)), e


def log_likelihood_ratio(parameters, X, theta_a, theta_b, draws_b):
    """The likelihood-ratio statistic 2 [ℓ(θ_a) − ℓ(θ_b)] of the demonstrations X (N, dim), ℓ(θ) = Σ_n log p(x_n | θ),
    with the normalisers' ratio by importance sampling from draws of p(· | θ_b):
    log C(θ_a) − log C(θ_b) = log E_{p(·|θ_b)}[p̃(x | θ_a) / p̃(x | θ_b)].

    Unlike the asymptotic standard error (`standard_errors`), it needs no quadratic log-likelihood: it stays valid
    where θ̂ sits at a boundary of the parameter space (a width run to zero when no demonstration reaches an
    inequality's edge), and its signed root is the likelihood-ratio analogue of z = (θ̂ − θ)/SE (≈ N(0, 1) at the
    truth; 2 [ℓ(θ̂) − ℓ(θ)] ≤ 4 is "within two standard errors" for one parameter). Give draws of the *wider* of
    the two densities as θ_b (the ratio's weights are then bounded where p(· | θ_a) has its mass).

    theta_a, theta_b: {name: value} (every learnable parameter) or vectors in the order of `columns`; draws_b:
    configurations (M, dim) or chains (C, M, dim) of p(· | θ_b), e.g. `hmc_draws`. The experts' values are left as
    they were. Returns dict statistic, stderr (from the normaliser ratio's: delta method over the draws, for chains
    their effective number, `pinvi.evaluation.hmc.ess`, of the weights),
    log_c_ratio, log_c_ratio_stderr, ess (of the weights), data_term (Σ_n log p̃_a − log p̃_b), n."""
    X = check_data("X", X, int(parameters.target.dim))
    D = np.asarray(draws_b, float)
    D_shape = D.shape
    D = check_data("draws_b", D.reshape(-1, D.shape[-1]) if D.ndim == 3 else D, int(parameters.target.dim))
    thetas = [parameters.unflat(t) if not isinstance(t, dict) else t for t in (theta_a, theta_b)]
    for t in thetas:
        missing = [n for n in parameters.names if n not in t]
        if missing:
            raise ValueError(f"θ must give every learnable parameter; missing {missing}")
    saved = parameters.values()
    cx, cd = parameters.cache(X), parameters.cache(D)
    try:
        lp = []
        for t in thetas:
            parameters.set(t)
            lp.append((np.asarray(cx.log_prob(), float), np.asarray(cd.log_prob(), float)))
    finally:
        parameters.set(saved)
    data = float(np.sum(check_finite("log p̃ at the demonstrations", lp[0][0] - lp[1][0])))
    lw = check_finite("log p̃_a − log p̃_b at the draws of p(· | θ_b)", lp[0][1] - lp[1][1])
    w = np.exp(lw - lw.max())
    m_eff = float(np.min(chain_ess(w.reshape(D_shape[0], D_shape[1], 1)))) if len(D_shape) == 3 else float(len(lw))
    log_ratio, se, ess = _log_mean_weight(lw, m_eff)
    n = len(X)
    return {"statistic": 2.0 * (data - n * log_ratio), "stderr": 2.0 * n * se, "log_c_ratio": log_ratio,
            "log_c_ratio_stderr": se, "ess": ess, "data_term": data, "n": n}


def theta_gradient(parameters, data, expected, priors=None):
    """The gradient (eq. `poe_gradient`) of the average log-likelihood (1/N) Σ_n log p(x_n | θ) (+ (1/N) Σ log
    prior(θ) with `priors`) with respect to θ, {name: array}: the data's mean score minus `expected` (E_p[score]
    {name: array}, e.g. from `expected_scores`). data: the demonstrations X (N, dim) or `parameters.cache(X)`.
    `parameters.free_grad(parameters.values(), g)` turns it into the gradient in the free coordinates."""
    if not isinstance(data, _DataCache):
        data = parameters.cache(check_data("data", data, int(parameters.target.dim)))
    S = data.scores()
    missing = [n for n in parameters.names if n not in expected]
    if missing:
        raise KeyError(f"expected has no entry for {missing}")
    g = {n: S[n].mean(axis=0) - np.asarray(expected[n], float) for n in parameters.names}
    for n, gp in _prior_terms(_check_priors(priors, parameters), parameters.values())[1].items():
        g[n] = g[n] + gp / data.n
    return g


# ------------------------------------------------------------------------------------------ whitened HMC
class Whitened:
    """p̃ in whitened coordinates z, x = m + L z (a dense metric for HMC, whose mass matrix is diagonal):
    log p̃_z(z) = log p̃(m + L z), ∇_z = Lᵀ ∇_x (a linear map: no Jacobian term, the same density up to a
    constant, so draws of z map to draws of p)."""

    exact_gradient = True

    def __init__(self, target, mean, chol):
        self.target = target
        self.mean, self.chol = np.asarray(mean, float), np.asarray(chol, float)
        self.dim = int(target.dim)
        if self.mean.shape != (self.dim,) or self.chol.shape != (self.dim, self.dim):
            raise ValueError(f"mean and chol must have shapes ({self.dim},) and ({self.dim}, {self.dim})")
        self.name = getattr(target, "name", "target") + " (whitened)"

    def to_x(self, Z):
        return self.mean + np.asarray(Z, float) @ self.chol.T

    def to_z(self, X):
        return np.linalg.solve(self.chol, (np.asarray(X, float) - self.mean).T).T

    def log_prob_and_grad(self, Z):
        lp, g = self.target.log_prob_and_grad(self.to_x(Z))
        return lp, g @ self.chol


def whitening(target, X):
    """`Whitened` coordinates for `target` from configurations X (N, dim): their mean and the Cholesky factor of
    their covariance (a 10⁻¹⁰-relative ridge keeps it positive definite)."""
    X = check_data("X", X, int(target.dim))
    if len(X) < 2:
        raise ValueError("whitening needs at least two configurations")
    C = np.atleast_2d(np.cov(X.T))
    return Whitened(target, X.mean(axis=0), np.linalg.cholesky(C + 1e-10 * np.trace(C) / len(C) * np.eye(len(C))))


def hmc_moves(target, X, k, n_leapfrog, step_size, *, inv_mass=None, jitter=0.0, target_accept=0.8, seed=0):
    """k HMC transitions (`pinvi.evaluation.hmc.HMC`, no adaptation) of the chains X (C, dim) on `target`, then the
    step size nudged towards the acceptance goal, log ε += clip(mean acceptance statistic − target_accept, ±0.5)
    (θ moves between calls, so the step size follows). Returns (HMCResult, new step size)."""
    sampler = HMC(target, n_chains=len(X), n_leapfrog=n_leapfrog, step_size=step_size, jitter=jitter,
                  adapt_mass=False, inv_mass=inv_mass, seed=seed)
    res = sampler.run(X, n_draws=k, n_warmup=0)
    stat = float(np.mean(res.accept_stat))
    return res, float(step_size * np.exp(np.clip(stat - target_accept, -0.5, 0.5)))


def hmc_draws(target, x0, n_draws, n_warmup=100, metric=None, n_leapfrog=16, step_size=0.1, seed=0):
    """Draws of p ∝ p̃ by HMC in whitened coordinates (`whitening` of `metric`, configurations (M, dim), default
    x0): chains started at x0 (C, dim), a warm-up of `n_warmup` iterations (one dual-averaged step size; the
    whitened mass left at one), then `n_draws` per chain. HMC does not jump between separated modes: the chains
    keep the mode shares of x0, so start them at draws of p (e.g. `LearnResult.chains`, which q's independence
    moves keep at p's shares). Returns (draws (C, n_draws, dim), the HMCResult in whitened coordinates)."""
    x0 = check_data("x0", x0, int(target.dim))
    W = whitening(target, x0 if metric is None else metric)
    res = HMC(W, n_chains=len(x0), n_leapfrog=n_leapfrog, step_size=step_size, shared_step=True, adapt_mass=False,
              seed=seed).run(W.to_z(x0), n_draws=n_draws, n_warmup=n_warmup)
    return W.to_x(res.samples.reshape(-1, W.dim)).reshape(res.samples.shape), res


# ------------------------------------------------------------------------------------------ estimators
class _QEstimator:
    """What the estimators built on q share: q's replacement on a schedule (`refresh`) and its warm-started VI
    updates (`pinvi.inference.loop.run`), and q in the checkpoint."""

    def __init__(self, parameters, q, rule, hooks, q_steps, seed, refresh, refresh_every):
        self.parameters, self.q, self.rule, self.hooks = parameters, q, rule, list(hooks)
        self.q_steps, self.seed = q_steps, seed
        self.refresh, self.refresh_every = refresh, refresh_every
        self.refreshes = 0
        self.objective = ELBO(parameters.target)

    def _update(self, it, steps, tag):
        res = run(self.objective, self.q, self.rule, Budget(steps=steps), hooks=self.hooks, decay=None,
                  seed=[int(np.sum(self.seed)), it, tag], progress=False)
        if res.status == "non-finite":
            raise NonFiniteError(f"the VI update of q in iteration {it + 1}: {res.stopped}")
        return res

    def _refresh_and_update(self, it):
        """q replaced (every refresh_every iterations) and updated (q_steps VI steps); (evaluations, −ELBO)."""
        evaluations, neg_elbo = 0, float("nan")
        if self.refresh is not None and it > 0 and it % self.refresh_every == 0:
            fresh = self.refresh(self.parameters.target, it)
            model, spent = fresh if isinstance(fresh, tuple) else (fresh, 0)
            if getattr(model, "family", None) != self.q.family or model.dim != self.q.dim:
                raise ValueError(f"refresh must return a {self.q.family} mixture of dimension {self.q.dim}")
            self.q = model.copy()
            self.refreshes += 1
            evaluations += int(spent)
        if self.q_steps:
            res = self._update(it, self.q_steps, 0)
            evaluations += res.evaluations
            neg_elbo = res.history["neg_elbo"][-1]
        return evaluations, neg_elbo

    def _q_state(self):
        out = model_state(self.q, "model/")
        out["refreshes"] = np.array(self.refreshes)
        return out

    def _load_q(self, state, where):
        saved = model_from_state(state, where, "model/")
        if saved.family != self.q.family or saved.dim != self.q.dim:
            raise FileFormatError(f"cannot resume: {where} holds a {saved.family} model of dimension {saved.dim}")
        if saved.n_components != self.q.n_components:
            self.q = saved
        else:
            self.q.replace_params(saved.params)
        self.refreshes = int(state["refreshes"])

    def _q_signature(self):
        return {"q_steps": self.q_steps, "rule": {k: _plain(v) for k, v in self.rule.settings().items()},
                "hooks": [type(h).__name__ for h in self.hooks], "q_components": self.q.n_components,
                "refresh_every": self.refresh_every if self.refresh is not None else None}


class _ImportanceEstimator(_QEstimator):
    """E_p by self-normalised IS with a mixture q, warm-started VI updates of q each iteration."""

    name = "pinvi"

    def __init__(self, parameters, q, rule, hooks, samples, q_steps, refit_ess, refit_steps, chunk, seed,
                 refresh=None, refresh_every=None):
        super().__init__(parameters, q, rule, hooks, q_steps, seed, refresh, refresh_every)
        self.samples, self.refit_ess, self.refit_steps = samples, refit_ess, refit_steps
        self.chunk = chunk
        self.refits = 0

    def expectation(self, it, rng):
        evaluations, neg_elbo = self._refresh_and_update(it)
        refits = 0
        while True:
            X = self.q.sample(self.samples, rng)
            lw, S = _lw_and_scores(self.parameters, self.q, X, self.chunk)
            evaluations += self.samples
            E, ess = expected_scores(S, lw)
            if ess >= self.refit_ess * self.samples or refits >= 1 or not self.refit_steps:
                break
            res = self._update(it, self.refit_steps, 1 + refits)
            evaluations += res.evaluations
            neg_elbo = res.history["neg_elbo"][-1]
            refits += 1
        self.refits += refits
        log_z = float(logsumexp(lw) - np.log(self.samples))
        return E, {"log_z": log_z, "ess": ess, "ess_fraction": ess / self.samples, "refits": self.refits,
                   "q_neg_elbo": neg_elbo, "accept": float("nan"), "q_accept": float("nan"),
                   "evaluations": evaluations}

    def state_dict(self):
        return {**self._q_state(), "refits": np.array(self.refits)}

    def load_state_dict(self, state, where):
        self._load_q(state, where)
        self.refits = int(state["refits"])

    def signature(self):
        return {"samples": self.samples, "refit_ess": self.refit_ess, "refit_steps": self.refit_steps,
                **self._q_signature()}


class _ChainEstimator(_QEstimator):
    """E_p by persistent MCMC chains initialised and moved by q (expectation="hmc"; see `learn`): each iteration an
    independence Metropolis–Hastings move proposed by q (the jump between modes, with q's masses) and k HMC
    transitions in coordinates whitened by q's (then the chains') covariance (the local correction of q's shape);
    E_p[score] is the average over the chains' states."""

    name = "pinvi"

    def __init__(self, parameters, q, rule, hooks, q_steps, chains, hmc_steps, n_leapfrog, burn_in, rewhiten_every,
                 q_moves, chunk, seed, refresh=None, refresh_every=None):
        super().__init__(parameters, q, rule, hooks, q_steps, seed, refresh, refresh_every)
        self.chains, self.hmc_steps, self.n_leapfrog, self.burn_in = chains, hmc_steps, n_leapfrog, burn_in
        self.rewhiten_every, self.q_moves, self.chunk = rewhiten_every, q_moves, chunk
        self.X = self.step_size = self.white = None
        self.buffer = []
        self.moves = 0

    def _seed(self, it, tag):
        return [int(np.sum(self.seed)), it, tag]

    def _start(self, it, rng):
        """Chains at draws of q, whitened by the covariance of 20·dim draws, then `burn_in` HMC iterations with a
        dual-averaged step size."""
        target = self.parameters.target
        metric = self.q.sample(max(1000, 20 * int(target.dim)), rng)
        X0 = self.q.sample(self.chains, rng)
        _, res = hmc_draws(target, X0, 0, n_warmup=self.burn_in, metric=metric, n_leapfrog=self.n_leapfrog,
                           seed=self._seed(it, 1))
        self.white = whitening(target, metric)
        self.X = self.white.to_x(res.warmup_samples[:, -1]) if self.burn_in else X0
        self.step_size = float(np.mean(res.step_size))
        return res.evaluations

    def expectation(self, it, rng):
        target = self.parameters.target
        evaluations, neg_elbo = self._refresh_and_update(it)
        if self.X is None:
            evaluations += self._start(it, rng)
        # q's independence move: propose x' ~ q, accept with min(1, [p̃(x')/q(x')] / [p̃(x)/q(x)]), both at the
        # current θ and q (θ moved since the chains' last log p̃: it is evaluated afresh, with the proposals)
        Xp = self.q.sample(self.chains, rng)
        both = np.concatenate([self.X, Xp]) if self.q_moves else Xp
        lp_both = np.asarray(target.log_prob(both), float)
        evaluations += len(both)
        lp_p = lp_both[-self.chains:]
        lw_p = lp_p - self.q.log_prob(Xp)
        ok = np.isfinite(lw_p)
        if self.q_moves:
            lw_x = lp_both[:self.chains] - self.q.log_prob(self.X)
            take = ok & (np.log(rng.random(self.chains)) < lw_p - lw_x)
            self.X = self.X.copy()
            self.X[take] = Xp[take]
            q_accept = float(np.mean(take))
            self.moves += int(take.sum())
        else:
            q_accept = float("nan")
        lw = lw_p[ok]
        ess = float(np.exp(2 * logsumexp(lw) - logsumexp(2 * lw))) if lw.size else 0.0
        log_z = float(logsumexp(lw) - np.log(self.chains)) if lw.size else float("-inf")
        # k HMC transitions in the whitened coordinates
        res, self.step_size = hmc_moves(self.white, self.white.to_z(self.X), self.hmc_steps, self.n_leapfrog,
                                        self.step_size, jitter=0.5, seed=self._seed(it, 2))
        evaluations += res.evaluations
        states = self.white.to_x(res.samples.reshape(-1, self.white.dim))
        self.X = states.reshape(res.samples.shape)[:, -1].copy()
        E = {k: v.mean(axis=0) for k, v in _chunked_scores(self.parameters, states, self.chunk)[1].items()}
        if self.rewhiten_every:
            self.buffer.append(states)
            if len(self.buffer) >= self.rewhiten_every:
                self.white = whitening(target, np.concatenate(self.buffer))
                self.buffer = []
        return E, {"log_z": log_z, "ess": ess, "ess_fraction": ess / self.chains, "refits": 0,
                   "q_neg_elbo": neg_elbo, "accept": float(res.accepted.mean()), "q_accept": q_accept,
                   "evaluations": evaluations}

    def state_dict(self):
        out = {**self._q_state(), "moves": np.array(self.moves), "started": np.array(self.X is not None)}
        if self.X is not None:
            out.update(X=self.X.copy(), step_size=np.array(self.step_size),
                       white_mean=self.white.mean.copy(), white_chol=self.white.chol.copy(),
                       buffer=np.stack(self.buffer) if self.buffer else np.zeros((0, 0, int(self.q.dim))))
        return out

    def load_state_dict(self, state, where):
        self._load_q(state, where)
        self.moves = int(state["moves"])
        if bool(state["started"]):
            X = np.asarray(state["X"], float)
            if X.shape != (self.chains, self.q.dim):
                raise FileFormatError(f"cannot resume: {where} holds chains of shape {X.shape}")
            self.X, self.step_size = X, float(state["step_size"])
            self.white = Whitened(self.parameters.target, state["white_mean"], state["white_chol"])
            self.buffer = [np.asarray(b, float) for b in state["buffer"]]

    def signature(self):
        return {"expectation": "hmc", "chains": self.chains, "hmc_steps": self.hmc_steps,
                "n_leapfrog": self.n_leapfrog, "burn_in": self.burn_in, "rewhiten_every": self.rewhiten_every,
                "q_moves": self.q_moves, **self._q_signature()}


class _ContrastiveEstimator:
    """E_p by the end points of k HMC transitions started at the data (CD-k) or at the persistent chains (PCD)."""

    def __init__(self, parameters, X, k, persistent, n_leapfrog, step_size, inv_mass, seed):
        self.parameters, self.k, self.persistent = parameters, k, persistent
        self.n_leapfrog, self.step_size, self.inv_mass, self.seed = n_leapfrog, step_size, inv_mass, seed
        self.data = X
        self.chains = X.copy()
        self.target_accept = 0.8
        self.name = "pcd" if persistent else f"cd-{k}"

    def expectation(self, it, rng):
        x0 = self.chains if self.persistent else self.data
        res, self.step_size = hmc_moves(self.parameters.target, x0, self.k, self.n_leapfrog, self.step_size,
                                        inv_mass=self.inv_mass, target_accept=self.target_accept,
                                        seed=[int(np.sum(self.seed)), it])
        X = res.samples[:, -1]
        if self.persistent:
            self.chains = X.copy()
        _, S = self.parameters.scores(X)
        E = {k: v.mean(axis=0) for k, v in S.items()}
        return E, {"log_z": float("nan"), "ess": float("nan"), "ess_fraction": float("nan"), "refits": 0,
                   "q_neg_elbo": float("nan"), "accept": float(res.accepted.mean()), "q_accept": float("nan"),
                   "step_size": self.step_size,
                   "evaluations": int(res.evaluations + len(X))}

    def state_dict(self):
        return {"chains": self.chains.copy(), "step_size": np.array(self.step_size)}

    def load_state_dict(self, state, where):
        chains = np.asarray(state["chains"], float)
        if chains.shape != self.chains.shape:
            raise FileFormatError(f"cannot resume: {where} holds {chains.shape} chains, this run has "
                                  f"{self.chains.shape}")
        self.chains = chains
        self.step_size = float(state["step_size"])

    def signature(self):
        return {"k": self.k, "persistent": self.persistent, "n_leapfrog": self.n_leapfrog,
                "step_size": float(np.mean(self.step_size)),
                "inv_mass": hashlib.sha1(np.ascontiguousarray(self.inv_mass, float).tobytes()).hexdigest()[:16]}


# ------------------------------------------------------------------------------------------ result
@dataclass
class LearnResult:
    """What `learn` and `contrastive_divergence` return: the learned θ (also set in the target), q (pinvi only),
    the history (one row per iteration), the totals and how the run ended."""

    method: str
    parameters: Parameters
    values: dict
    initial: dict
    history: dict
    iterations: int
    evaluations: int
    seconds: float
    status: str = "completed"
    stopped: str = None
    model: object = None
    settings: dict = field(default_factory=dict)
    chains: np.ndarray = None        # the final states of the chains (expectation="hmc"): draws of p(· | last)
    last: dict = None                # θ after the final step (`values` is the average of the last iterates)

    def save(self, path, metadata=None):
        """The learned parameters with the target's description (`save_learned`)."""
        meta = {"method": self.method, "iterations": self.iterations, **(metadata or {})}
        return save_learned(path, self.parameters, self.values, meta)

    def save_history(self, path):
        """The history as CSV (one row per iteration), atomically."""
        keys = list(self.history)
        rows = np.column_stack([np.asarray(self.history[k], float) for k in keys]) if self.history["iteration"] \
            else np.zeros((0, len(keys)))

        def write(tmp):
            np.savetxt(tmp, rows, delimiter=",", header=",".join(keys), comments="", fmt="%.10g")
        atomic_write(path, write, suffix=".csv")


def _plain(v):
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in np.asarray(v, dtype=object).ravel()] if isinstance(v, np.ndarray) else \
            [_plain(x) for x in v]
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    return v


def _lr_dict(lr, parameters):
    if isinstance(lr, dict):
        unknown = sorted(set(lr) - set(parameters.names))
        if unknown:
            raise KeyError(f"step sizes for {unknown}, which are not learned; the learnable parameters are "
                           f"{parameters.names}")
        base = 0.02
        out = {n: float(lr.get(n, base)) for n in parameters.names}
    else:
        out = {n: float(lr) for n in parameters.names}
    for n, v in out.items():
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"the step size of {n} must be a non-negative number, got {v!r}")
    return out


def _positive_int(name, v, zero=False):
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < (0 if zero else 1):
        raise ValueError(f"{name} must be a {'non-negative' if zero else 'positive'} integer, got {v!r}")
    return int(v)


def _data_hash(X):
    return hashlib.sha1(np.ascontiguousarray(X).tobytes()).hexdigest()[:16]


def _check_average(average):
    if isinstance(average, (bool, np.bool_)) or not isinstance(average, (int, float, np.integer, np.floating)) \
            or not 0.0 <= float(average) < 1.0:
        raise ValueError(f"average must be a fraction in [0, 1) of the iterations (0: the last iterate), got "
                         f"{average!r}")
    return float(average)


def tail_average(parameters, history, last, k):
    """The mean, in free coordinates φ, of the last k iterates: the history's θ rows (θ before each iteration's
    step) after the first len − (k − 1), and `last` (θ after the final step). Polyak–Ruppert (suffix) averaging:
    the stochastic-approximation noise of the final iterate averaged out (k ≤ 1: `last` itself)."""
    if k <= 1:
        return last
    H = np.array([history[c] for c in parameters.columns()], float).T
    free = [parameters.free(v) for v in [parameters.unflat(h) for h in H[max(len(H) - (int(k) - 1), 0):]] + [last]]
    return parameters.from_free({n: np.mean([f[n] for f in free], axis=0) for n in parameters.names})


def _optimise(method, parameters, X, estimator, *, iterations, lr, decay, average, priors, seed, seconds, progress,
              progress_every, out, checkpoint, checkpoint_every, resume, label, settings):
    """The θ loop shared by `learn` and `contrastive_divergence`."""
    out = out or sys.stderr
    data = parameters.cache(X)
    N = len(X)
    lr = _lr_dict(lr, parameters)
    opt = Adam(lr=max(max(lr.values()), 1e-12), group_lr=lr,
               frozen=[n for n, v in lr.items() if v == 0.0])
    phi = parameters.free()
    initial = parameters.values()
    rng = np.random.default_rng(seed)
    columns = parameters.columns()
    history = {k: [] for k in (*HISTORY_KEYS, *columns)}
    it, evaluations, seconds_before = 0, int(N), 0.0
    signature = {"method": method, "target": parameters.describe(), "parameters": parameters.constraints,
                 "data": _data_hash(X), "n_data": N, "iterations": iterations, "lr": lr, "decay": decay,
                 "seed": _plain(seed), "priors": sorted(priors), **estimator.signature()}
    signature = json.loads(json.dumps(_plain(signature), sort_keys=True))
    if checkpoint is not None and resume and Path(checkpoint).exists():
        it, evaluations, seconds_before, phi, history = _resume(checkpoint, signature, opt, rng, estimator,
                                                                parameters, history)
        parameters.set(parameters.from_free(phi))
    t0 = time.perf_counter() - seconds_before
    last_print = time.perf_counter()
    status, stopped = "completed", None
    n_done = it

    def save():
        if checkpoint is not None:
            fields = {f"phi/{k}": v for k, v in phi.items()}
            fields.update({f"adam/{k}": v for k, v in opt.state_dict().items()})
            fields.update({f"estimator/{k}": v for k, v in estimator.state_dict().items()})
            write_checkpoint(checkpoint, CHECKPOINT_FORMAT, signature, rng,
                             [it, evaluations, time.perf_counter() - t0], history, fields)

    try:
        while it < iterations:
            values = parameters.values()
            try:
                E, info = estimator.expectation(it, rng)
                g = theta_gradient(parameters, data, E, priors)
                lp_prior = _prior_terms(priors, values)[0]
                g_phi = parameters.free_grad(values, g)
                flat = np.concatenate([np.ravel(v) for v in g_phi.values()])
                if not np.all(np.isfinite(flat)):
                    raise NonFiniteError(f"the θ-gradient is not finite in iteration {it + 1}")
                objective = float(np.mean(data.log_prob()) - info["log_z"] + lp_prior / N)
                fraction = it / iterations
                scale = 1.0 if decay is None else cosine(fraction, decay)
                new_phi = {k: v.copy() for k, v in phi.items()}
                opt.step(new_phi, {k: -v for k, v in g_phi.items()}, lr_scale=scale)
                theta = parameters.from_free(new_phi)
                parameters.set(theta)
            except (NonFiniteError, np.linalg.LinAlgError) as exc:
                parameters.set(parameters.from_free(phi))
                stopped = f"stopped in iteration {it + 1}: {exc}; θ after iteration {it} is kept"
                status = "non-finite"
                print(f"{label}: {stopped}", file=out, flush=True)
                break
            phi = new_phi
            it += 1
            evaluations += int(info["evaluations"])
            elapsed = time.perf_counter() - t0
            row = {"iteration": it, "objective": objective, "log_z": info["log_z"], "ess": info["ess"],
                   "ess_fraction": info["ess_fraction"], "refits": info["refits"], "q_neg_elbo": info["q_neg_elbo"],
                   "accept": info["accept"], "q_accept": info["q_accept"],
                   "grad_norm": float(np.linalg.norm(flat)), "lr_scale": scale,
                   "evaluations": evaluations, "seconds": elapsed}
            row.update(zip(columns, parameters.flat(values)))
            for k in history:
                history[k].append(row[k])
            now = time.perf_counter()
            over = seconds is not None and elapsed >= seconds and it < iterations
            if progress and (now - last_print >= progress_every or it == iterations or over):
                last_print = now
                rate = (it - n_done) / max(now - t0 - seconds_before, 1e-9)
                extra = (f"  log-lik {objective:10.4f}  ESS {info['ess']:8.1f}  refits {info['refits']:3d}"
                         if np.isfinite(info["ess"]) else f"  accept {info['accept']:.2f}")
                print(f"{label} iteration {it:5d}/{iterations}{extra}  |g| {row['grad_norm']:9.3g}  "
                      f"evals {evaluations:9d}  {elapsed:7.1f} s  {rate:5.2f} it/s", file=out, flush=True)
            if checkpoint is not None and it % checkpoint_every == 0:
                save()
            if over:
                stopped = f"time budget of {seconds:g} s reached after iteration {it}"
                status = "time budget"
                break
    except KeyboardInterrupt:
        save()
        raise
    save()
    chains = getattr(estimator, "X", None)
    last = parameters.values()
    k = int(np.ceil(average * iterations)) if status == "completed" else 1
    values = tail_average(parameters, history, last, k)
    parameters.set(values)
    return LearnResult(method, parameters, values, initial, history, it, evaluations,
                       time.perf_counter() - t0, status, stopped, getattr(estimator, "q", None),
                       {**settings, "lr": lr, "decay": decay, "average": average, "averaged_iterates": k,
                        "iterations": iterations, "seed": _plain(seed), "priors": sorted(priors)},
                       None if chains is None else chains.copy(), last)


def _resume(path, signature, opt, rng, estimator, parameters, history):
    where = f"checkpoint {str(path)!r}"
    data, _, stored_history, rng_state, progress = read_checkpoint_file(path, CHECKPOINT_FORMAT, signature)
    phi = {k[4:]: np.array(v, float) for k, v in data.items() if k.startswith("phi/")}
    if sorted(phi) != sorted(parameters.names):
        raise FileFormatError(f"cannot resume: {where} holds parameters {sorted(phi)}")
    opt.load_state_dict(data, prefix="adam/")
    estimator.load_state_dict({k[10:]: v for k, v in data.items() if k.startswith("estimator/")}, where)
    rng.bit_generator.state = rng_state
    if sorted(stored_history) != sorted(history):
        raise FileFormatError(f"cannot resume: {where} has history columns {sorted(stored_history)}")
    it, evaluations, seconds = progress
    return int(it), int(evaluations), float(seconds), phi, stored_history


def _prepare(target, data, parameters, initial, priors):
    if not isinstance(parameters, Parameters):
        parameters = Parameters(target, parameters)
    elif parameters.target is not target:
        raise ValueError("parameters were built for another target")
    X = check_data("data", data, int(target.dim))
    if initial:
        parameters.set(initial)
    return parameters, X, _check_priors(priors, parameters)


# ------------------------------------------------------------------------------------------ the methods
def learn(target, data, parameters, q, *, iterations=200, lr=0.02, decay=0.1, average=0.25, samples=2000, q_steps=5, rule=None,
          hooks=(), refit_ess=0.05, refit_steps=100, refresh=None, refresh_every=None, expectation="importance",
          chains=128, hmc_steps=2, n_leapfrog=16, burn_in=50, rewhiten_every=25, q_moves=True, priors=None,
          initial=None, seed=0, seconds=None, progress=True, progress_every=5.0, out=None, checkpoint=None,
          checkpoint_every=25, resume=False, chunk=20_000, label="pinvi learn"):
    """Maximum-likelihood (MAP with `priors`) θ from demonstrations `data` (N, dim), alternating warm-started VI
    updates of the mixture q and Adam steps on θ (see the module docstring). Returns a `LearnResult`; the target's
    experts hold the learned θ, `result.model` the final q (a copy of the given one).

    parameters: a `Parameters` or its names (list or {name: constraint}); q: a Gaussian or banana mixture fitted to
    p̃(· | θ₀); iterations: θ steps; lr: Adam's step size on the free coordinates (a number or {name: lr});
    decay: final multiplier of the cosine schedule (None: constant); average: θ̂ is the mean (in free coordinates)
    of the last ⌈average · iterations⌉ iterates (`tail_average`; 0: the last iterate; a run stopped early by the
    budget or a non-finite gradient returns its last iterate), `result.last` the last iterate; samples: importance
    draws of q per iteration; q_steps: VI steps of q per iteration (`rule`, default natural-gradient iBLR steps for full-covariance Gaussian
    mixtures, Adam otherwise; `hooks` as for `pinvi.inference.loop.run`); refit_ess, refit_steps: when ESS/samples
    falls below refit_ess, q takes refit_steps more VI steps and the draws are redrawn (once per iteration);
    refresh, refresh_every: every refresh_every iterations q is replaced by refresh(target, iteration) (a mixture,
    or (mixture, evaluations) — e.g. a fresh `pinvi.solve` at the current θ): warm-started VI follows the modes it
    has but cannot find new ones (a sub-mode that separates as a width shrinks), which a low ESS does not reveal;
    priors: {name: NormalPrior | LogNormalPrior | DirichletPrior | any with log_prob_and_grad}; initial: θ₀
    {name: value} (default the experts' current values); seed, seconds (a wall-clock budget), progress,
    checkpoint, checkpoint_every, resume: as in the solver.

    expectation: "importance" (E_p by self-normalised IS with `samples` draws of q, as above) or "hmc" (E_p
    corrected by MCMC with q as initialiser and proposal: `chains` persistent chains started at draws of q and
    moved `burn_in` HMC iterations at θ₀; then every iteration an independence Metropolis–Hastings move proposed by
    q (q_moves; the jump between modes, with q's masses) and `hmc_steps` HMC transitions of `n_leapfrog` steps in
    coordinates whitened by the covariance of q's draws, re-whitened from the chains' states every
    `rewhiten_every` iterations, the step size following the acceptance; E_p[score] is the average over the
    chains' states). In high dimension a VI fit under-covers p and its importance weights degenerate (learn-talos:
    ESS 2–20 of 10⁵ draws, E_q[score] far from E_p), so IS puts q's bias into θ̂; the chains remove it (they
    leave p(· | θ) invariant) at the price of the usual stochastic-approximation noise, which the decaying steps
    damp but do not remove (learn-talos, 128 chains: θ̂ wanders by about one standard error before the decay, and
    by 0.2–0.35 of one over the last 100 iterations after it: the tail average removes most of that).
    `result.chains` holds the final states (draws of p(· | θ) at the last iterate, within the noise of θ̂: warm
    them up at θ̂ before using them as its draws, as `hmc_draws` does). The history's log_z, ess
    and objective then come from the `chains` proposals of q alone (a diagnostic of q: with degenerate weights
    the objective is not the log-likelihood; use `held_out_log_likelihood`); q_accept is the share of independence
    moves taken (learn-talos: 0 — there the chains are moved by HMC alone), accept HMC's.
    """
    parameters, X, priors = _prepare(target, data, parameters, initial, priors)
    iterations = _positive_int("iterations", iterations)
    average = _check_average(average)
    samples = _positive_int("samples", samples)
    q_steps = _positive_int("q_steps", q_steps, zero=True)
    refit_steps = _positive_int("refit_steps", refit_steps, zero=True)
    checkpoint_every = _positive_int("checkpoint_every", checkpoint_every)
    if not (0 <= refit_ess <= 1):
        raise ValueError(f"refit_ess must be a fraction in [0, 1], got {refit_ess!r}")
    if getattr(q, "family", None) not in ("gaussian", "banana") or getattr(q, "dim", None) != int(target.dim):
        raise ValueError(f"q must be a Gaussian or banana mixture on the target's {target.dim}-D chart, got "
                         f"{type(q).__name__}")
    if rule is None:
        rule = IBLR() if q.family == "gaussian" and getattr(q, "covariance_type", "full") == "full" else AdamRule(samples=10)
    if refresh is not None:
        if not callable(refresh):
            raise ValueError("refresh must be a callable (target, iteration) -> mixture")
        refresh_every = _positive_int("refresh_every", refresh_every)
    settings = {"expectation": expectation, "q_steps": q_steps, "rule": rule.settings(),
                "refresh_every": refresh_every if refresh is not None else None}
    if expectation == "importance":
        estimator = _ImportanceEstimator(parameters, q.copy(), rule, hooks, samples, q_steps, float(refit_ess),
                                         refit_steps, int(chunk), seed, refresh, refresh_every)
        settings.update(samples=samples, refit_ess=refit_ess, refit_steps=refit_steps)
    elif expectation == "hmc":
        chains = _positive_int("chains", chains)
        if chains < 2:
            raise ValueError(f"chains must be at least 2, got {chains}")
        estimator = _ChainEstimator(parameters, q.copy(), rule, hooks, q_steps, chains,
                                    _positive_int("hmc_steps", hmc_steps), _positive_int("n_leapfrog", n_leapfrog),
                                    _positive_int("burn_in", burn_in, zero=True),
                                    _positive_int("rewhiten_every", rewhiten_every, zero=True), bool(q_moves),
                                    int(chunk), seed, refresh, refresh_every)
        settings.update(chains=chains, hmc_steps=hmc_steps, n_leapfrog=n_leapfrog, burn_in=burn_in,
                        rewhiten_every=rewhiten_every, q_moves=bool(q_moves))
    else:
        raise ValueError(f"expectation must be 'importance' or 'hmc', got {expectation!r}")
    return _optimise("pinvi", parameters, X, estimator, iterations=iterations, lr=lr, decay=decay, average=average,
                     priors=priors,
                     seed=seed, seconds=seconds, progress=progress, progress_every=progress_every, out=out,
                     checkpoint=checkpoint, checkpoint_every=checkpoint_every, resume=resume, label=label,
                     settings=settings)


def tune_hmc(target, X, n_leapfrog=10, n_chains=16, warmup=200, seed=0):
    """A step size and a diagonal inverse mass for the CD chains: HMC's own warm-up (dual averaging, windowed mass
    adaptation) on `n_chains` chains started at rows of X. Returns (step_size, inv_mass, evaluations)."""
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(X), size=min(n_chains, len(X)), replace=False)
    sampler = HMC(target, n_chains=len(rows), n_leapfrog=n_leapfrog, step_size=0.01, shared_step=True, seed=seed)
    res = sampler.run(X[rows], n_draws=0, n_warmup=warmup)
    return float(np.mean(res.step_size)), res.inv_mass, int(res.evaluations)


def contrastive_divergence(target, data, parameters, *, k=1, persistent=False, iterations=200, lr=0.02, decay=0.1,
                           average=0.25, n_leapfrog=10, step_size=None, inv_mass=None, tune=200, priors=None, initial=None, seed=0,
                           seconds=None, progress=True, progress_every=5.0, out=None, checkpoint=None,
                           checkpoint_every=25, resume=False, label=None):
    """The CD-k baseline (PCD with `persistent`): E_p replaced by the end points of k HMC transitions
    (`n_leapfrog` leapfrog steps each) started at the data (or at the chains of the previous iteration). Without
    `step_size`, the step size and the diagonal mass come from `tune` warm-up iterations of HMC at θ₀ (`tune_hmc`,
    counted in the evaluations). Other arguments as for `learn`; `result.model` is None."""
    parameters, X, priors = _prepare(target, data, parameters, initial, priors)
    iterations = _positive_int("iterations", iterations)
    average = _check_average(average)
    k = _positive_int("k", k)
    n_leapfrog = _positive_int("n_leapfrog", n_leapfrog)
    checkpoint_every = _positive_int("checkpoint_every", checkpoint_every)
    tune_evals = 0
    if step_size is None:
        step_size, tuned_mass, tune_evals = tune_hmc(target, X, n_leapfrog, warmup=_positive_int("tune", tune),
                                                     seed=[int(np.sum(seed)), 7])
        inv_mass = tuned_mass if inv_mass is None else inv_mass
    inv_mass = np.ones(int(target.dim)) if inv_mass is None else np.asarray(inv_mass, float)
    estimator = _ContrastiveEstimator(parameters, X, k, bool(persistent), n_leapfrog, step_size, inv_mass, seed)
    name = estimator.name
    settings = {"k": k, "persistent": bool(persistent), "n_leapfrog": n_leapfrog, "step_size": float(step_size),
                "tune_evaluations": tune_evals}
    res = _optimise(name, parameters, X, estimator, iterations=iterations, lr=lr, decay=decay, average=average,
                    priors=priors,
                    seed=seed, seconds=seconds, progress=progress, progress_every=progress_every, out=out,
                    checkpoint=checkpoint, checkpoint_every=checkpoint_every, resume=resume,
                    label=label or f"pinvi {name}", settings=settings)
    res.evaluations += tune_evals
    return res


# ------------------------------------------------------------------------------------------ files
def save_learned(path, parameters, values=None, metadata=None):
    """Write learned parameters (default the current values) with the target's description (`Parameters.describe`),
    atomically: an .npz with format, description (JSON), names, constraints, value:<name> arrays, metadata (JSON)."""
    values = parameters.values() if values is None else values
    fields = {"format": np.array(LEARNED_FORMAT), "description": np.array(json.dumps(parameters.describe())),
              "names": np.array(parameters.names, dtype=str),
              "constraints": np.array([parameters.constraints[n] for n in parameters.names], dtype=str),
              "metadata": np.array(json.dumps(_plain(metadata or {})))}
    for n in parameters.names:
        fields[f"value:{n}"] = np.asarray(values[n], float)
    return save_npz(path, fields)


def load_learned(path, target, apply=True):
    """Read a file of `save_learned` for `target`: checks that the file describes this target (terms, experts and
    their parameter shapes), then sets the values into its experts (unless apply=False). Returns (Parameters,
    {name: value}, metadata). FileFormatError naming the file for an unreadable file or another target."""
    data = read_npz(path, required=("format", "description", "names", "constraints"), what="learned-parameter file")
    where = f"learned-parameter file {str(path)!r}"
    if str(data["format"]) != LEARNED_FORMAT:
        raise FileFormatError(f"{where} has format {str(data['format'])!r}, expected {LEARNED_FORMAT!r}")
    names = [str(n) for n in np.atleast_1d(data["names"])]
    constraints = [str(c) for c in np.atleast_1d(data["constraints"])]
    if len(names) != len(constraints):
        raise FileFormatError(f"{where}: names and constraints differ in length")
    missing = [n for n in names if f"value:{n}" not in data]
    if missing:
        raise FileFormatError(f"{where} lacks the values of {missing}")
    try:
        stored = json.loads(str(data["description"]))
    except ValueError:
        raise FileFormatError(f"{where} has an unreadable description") from None
    try:
        parameters = Parameters(target, dict(zip(names, constraints)))
    except (KeyError, ValueError) as exc:
        raise FileFormatError(f"{where} does not fit this target: {exc}") from None
    mine = parameters.describe()
    if stored.get("terms") != mine["terms"] or stored.get("dim") != mine["dim"]:
        theirs = {t["name"]: t for t in stored.get("terms", [])}
        ours = {t["name"]: t for t in mine["terms"]}
        diff = sorted(n for n in set(theirs) | set(ours) if theirs.get(n) != ours.get(n))
        raise FileFormatError(f"{where} was written for target {stored.get('target')!r} whose terms differ from "
                              f"this target's ({mine['target']!r}) in {diff or ['dimension']}")
    values = {n: np.array(data[f"value:{n}"], float) for n in names}
    if apply:
        try:
            parameters.set(values)
        except (KeyError, ValueError) as exc:
            raise FileFormatError(f"{where}: {exc}") from None
    meta = json.loads(str(data["metadata"])) if "metadata" in data else {}
    return parameters, values, meta
