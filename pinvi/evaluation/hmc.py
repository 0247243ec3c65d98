"""Hamiltonian Monte Carlo on a pinvi target (the reference sampler the mixtures are compared with).

    sampler = HMC(target, n_chains=4, n_leapfrog=16, step_size=0.1, seed=0)
    result = sampler.run(x0, n_draws=1000, n_warmup=500, budget=None)      # or hmc(target, x0, 1000, ...)
    result.samples            # (n_chains, n_draws, D)
    result.rhat(), result.ess()

* Leapfrog integrator with a diagonal mass matrix M = diag(m): p ~ N(0, M), H(x, p) = −log p̃(x) + ½ pᵀM⁻¹p.
  Every trajectory has `n_leapfrog` = L steps (jitter = 0), or, with `jitter` j > 0 (default 0.5), a
  number drawn uniformly from [L(1 − j), L(1 + j)] per iteration, the same for all chains.
* The chains run in lockstep: each leapfrog step is one batched call `target.log_prob_and_grad(X)` on the
  rows of the chains still integrating.
* Warm-up (Stan-like): step sizes adapted by dual averaging (Hoffman & Gelman 2014, Alg. 5: t0 = 10,
  κ = 0.75, μ = log 10ε, but γ = 0.2: see DUAL_AVERAGING) towards a mean acceptance statistic
  `target_accept`, per chain or shared (the statistic averaged over chains); the inverse mass M⁻¹ set at
  the end of each slow window
  (windows 25, 50, 100, ... after a fast buffer of 75 and before a final buffer of 50 iterations; 15 % /
  75 % / 10 % when the warm-up is shorter than 150) to the within-chain variance of the window's draws,
  pooled over the chains and regularised as Stan does, (n/(n+5)) var + 10⁻³ · 5/(n+5); the dual
  averaging restarts after each window (from the current step size ε, μ = log 10ε). After the warm-up each
  chain keeps its averaged step size ε̄.
* Divergence: a non-finite value or gradient (or position) on the trajectory, or an energy error
  H − H0 > `max_energy_error`: that chain stops integrating (no further evaluations in this iteration), the
  proposal is rejected (acceptance statistic 0) and the divergence is counted. A target that raises
  `NonFiniteError` (pinvi's Target does) on a batch is re-evaluated row by row to find the bad rows.
* Evaluations: one = value + gradient at one configuration; counted by the sampler over every row it sends
  to the target (warm-up and the initial evaluation included; a batch that raised is counted too, as are its
  row-by-row re-evaluations). Without divergences: evaluations = n_chains · Σ leapfrog_steps + n_chains
  (= n_chains · n_leapfrog · (n_warmup + n_draws) + n_chains with jitter = 0).
* Budget: wall-clock seconds, checked after every iteration; when exceeded the run stops and returns what it
  has (possibly fewer draws, or still in warm-up); overshoot at most one iteration.
* Seed: the same seed (and settings) gives the same draws; a budget only cuts the sequence short.

Targets whose `exact_gradient` is False (priority-filtered gradients: the gradient of no density) are
refused. No autodiff: the target's analytic gradient is used.
"""

import time
from dataclasses import dataclass, field

import numpy as np

from pinvi.errors import NonFiniteError

__all__ = ["HMC", "HMCResult", "hmc", "split_rhat", "ess", "warmup_windows"]


# ---------------------------------------------------------------------------------------------- diagnostics
def _as_chains(samples, name="samples"):
    """(C, N) or (C, N, D) -> (C, N, D) float array."""
    s = np.asarray(samples, dtype=float)
    if s.ndim == 2:
        s = s[:, :, None]
    if s.ndim != 3:
        raise ValueError(f"{name} must have shape (n_chains, n_draws) or (n_chains, n_draws, D), got {s.shape}")
    return s


def _split(s):
    """Split every chain into two halves (dropping the middle draw of an odd length): (2C, N // 2, D)."""
    n = s.shape[1] // 2
    if n < 2:
        raise ValueError(f"samples need at least 4 draws per chain to be split, got {s.shape[1]}")
    return np.concatenate([s[:, :n], s[:, -n:]], axis=0)


def split_rhat(samples):
    """Split-R̂ (Gelman et al., BDA3) per coordinate: (D,) (a float for (C, N) input).

    Each chain is cut in two halves; R̂ = sqrt(var⁺ / W), var⁺ = (n−1)/n W + B/n, W the mean within-half
    variance and B/n the variance of the half means.
    """
    s0 = np.asarray(samples)
    s = _split(_as_chains(samples))
    n = s.shape[1]
    W = np.mean(np.var(s, axis=1, ddof=1), axis=0)
    B_n = np.var(np.mean(s, axis=1), axis=0, ddof=1)
    var_plus = (n - 1) / n * W + B_n
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.sqrt(var_plus / W)
    r = np.where((W == 0) & (var_plus == 0), 1.0, r)
    return float(r[0]) if s0.ndim == 2 else r


def _autocov(x):
    """Biased autocovariance of each row of x (C, n) by FFT: (C, n)."""
    n = x.shape[1]
    x = x - x.mean(axis=1, keepdims=True)
    size = 1 << int(np.ceil(np.log2(2 * n)))
    f = np.fft.rfft(x, size, axis=1)
    return np.fft.irfft(f * np.conj(f), size, axis=1)[:, :n] / n


def _ess_1d(x):
    """Multi-chain ESS of x (C, n) with Geyer's initial monotone sequence (Stan's estimator)."""
    C, n = x.shape
    acov = _autocov(x)
    mean_var = np.mean(acov[:, 0]) * n / (n - 1)
    var_plus = mean_var * (n - 1) / n + (np.var(x.mean(axis=1), ddof=1) if C > 1 else 0.0)
    if not var_plus > 0:
        return float(C * n)
    rho = 1.0 - (mean_var - np.mean(acov, axis=0)) / var_plus
    rho[0] = 1.0
    # sums of consecutive pairs Γ_k = ρ_2k + ρ_2k+1 while positive, made monotone
    m = (n - 1) // 2
    pairs = rho[0:2 * m:2] + rho[1:2 * m:2]
    neg = np.nonzero(pairs <= 0)[0]
    pairs = pairs[:neg[0]] if neg.size else pairs
    pairs = np.minimum.accumulate(pairs)
    tau = -1.0 + 2.0 * np.sum(pairs)
    N = C * n
    tau = max(tau, 1.0 / np.log10(N))
    return float(N / tau)


def ess(samples, split=True):
    """Effective sample size per coordinate (D,) (a float for (C, N) input), over all chains.

    Stan's estimator: autocorrelations from the multi-chain variance estimate var⁺, truncated at the first
    non-positive sum of a pair (Geyer's initial positive sequence) and made monotone; by default on split
    chains (so that a drifting chain lowers the ESS). Antithetic chains can give ESS > C·N.
    """
    s0 = np.asarray(samples)
    s = _as_chains(samples)
    if split:
        s = _split(s)
    elif s.shape[1] < 4:
        raise ValueError(f"samples need at least 4 draws per chain, got {s.shape[1]}")
    out = np.array([_ess_1d(s[:, :, k]) for k in range(s.shape[2])])
    return float(out[0]) if s0.ndim == 2 else out


# ---------------------------------------------------------------------------------------------- adaptation
def warmup_windows(n_warmup, init_buffer=75, term_buffer=50, base_window=25):
    """Stan's slow windows [(start, end), ...] for the mass matrix (end exclusive); [] if too short (< 20)."""
    if n_warmup < 20:
        return []
    if init_buffer + base_window + term_buffer > n_warmup:
        init_buffer, term_buffer = int(0.15 * n_warmup), int(0.1 * n_warmup)
        base_window = n_warmup - init_buffer - term_buffer
    end_slow = n_warmup - term_buffer
    windows, start, size = [], init_buffer, base_window
    while start < end_slow:
        end = start + size
        if end + 2 * size > end_slow:                # the next window would not fit: stretch this one
            end = end_slow
        windows.append((start, end))
        start, size = end, 2 * size
    return windows


# Dual averaging constants. Hoffman & Gelman use γ = 0.05 for NUTS; with a fixed (or jittered) number of
# leapfrog steps the acceptance statistic of one trajectory is much noisier, and the acceptance of the
# averaged step size then lands well above the goal (0.94-0.97 measured for a goal of 0.8 on a 5-D
# Gaussian, a banana and a two-bump density; 4 chains, 500 warm-up iterations). γ = 0.2 gives 0.75-0.86
# for a goal of 0.8 (0.86-0.91 for 0.9; 0.54-0.78 for 0.65) on the same targets with jitter 0.5.
# mu_restart: the restarts after each mass-matrix window shrink towards log(mu_restart · ε).
DUAL_AVERAGING = {"gamma": 0.2, "t0": 10.0, "kappa": 0.75, "mu_restart": 10.0}


class DualAveraging:
    """Nesterov dual averaging of log ε (Hoffman & Gelman 2014, Alg. 5), vectorised over chains."""

    def __init__(self, step_size, target_accept=0.8, gamma=None, t0=None, kappa=None):
        """gamma, t0, kappa: None for the module's DUAL_AVERAGING values."""
        c = DUAL_AVERAGING
        self.delta = target_accept
        self.gamma = c["gamma"] if gamma is None else gamma
        self.t0 = c["t0"] if t0 is None else t0
        self.kappa = c["kappa"] if kappa is None else kappa
        self.restart(step_size)

    def restart(self, step_size, mu_factor=10.0):
        """Start again from step_size, shrinking towards μ = log(mu_factor · step_size)."""
        step_size = np.asarray(step_size, dtype=float)
        self.mu = np.log(mu_factor * step_size)
        self.t = 0
        self.h_bar = np.zeros_like(step_size)
        self.log_eps_bar = np.zeros_like(step_size)

    def update(self, accept_stat):
        """One update with the acceptance statistic(s); returns the step size(s) to use next."""
        self.t += 1
        eta = 1.0 / (self.t + self.t0)
        self.h_bar = (1 - eta) * self.h_bar + eta * (self.delta - np.asarray(accept_stat, dtype=float))
        log_eps = self.mu - np.sqrt(self.t) / self.gamma * self.h_bar
        w = self.t ** -self.kappa
        self.log_eps_bar = w * log_eps + (1 - w) * self.log_eps_bar
        return np.exp(log_eps)

    @property
    def final(self):
        """The averaged step size ε̄ (to keep after the warm-up)."""
        return np.exp(self.log_eps_bar)


# ---------------------------------------------------------------------------------------------- result
@dataclass
class HMCResult:
    """What a run returns. Draws are after the warm-up; warm-up draws are kept separately."""

    samples: np.ndarray              # (C, N, D)
    log_prob: np.ndarray             # (C, N) log p̃ of the draws
    accepted: np.ndarray             # (C, N) bool: the proposal was accepted
    accept_stat: np.ndarray          # (C, N) min(1, exp(−ΔH)), 0 for a divergence
    divergent: np.ndarray            # (C, N) bool
    step_size: np.ndarray            # (C,) step sizes used for the draws
    inv_mass: np.ndarray             # (D,) diagonal of M⁻¹ (≈ the marginal variances after adaptation)
    evaluations: int                 # value + gradient evaluations, warm-up and initial included
    seconds: float                   # wall-clock of the whole run
    n_warmup: int                    # warm-up iterations completed
    warmup_samples: np.ndarray       # (C, n_warmup, D)
    warmup_log_prob: np.ndarray      # (C, n_warmup)
    warmup_divergent: np.ndarray     # (C, n_warmup) bool
    leapfrog_steps: np.ndarray       # (n_warmup + N,) leapfrog steps of every iteration
    stopped_by_budget: bool = False
    info: dict = field(default_factory=dict)

    @property
    def n_chains(self):
        return self.samples.shape[0]

    @property
    def n_draws(self):
        return self.samples.shape[1]

    @property
    def mass(self):
        """(D,) diagonal of the mass matrix M."""
        return 1.0 / self.inv_mass

    @property
    def acceptance_rate(self):
        """(C,) fraction of accepted proposals after the warm-up (NaN without draws)."""
        with np.errstate(invalid="ignore"):
            return self.accepted.mean(axis=1) if self.n_draws else np.full(self.n_chains, np.nan)

    @property
    def mean_accept_stat(self):
        """(C,) mean acceptance statistic after the warm-up (what dual averaging aims at)."""
        return self.accept_stat.mean(axis=1) if self.n_draws else np.full(self.n_chains, np.nan)

    @property
    def divergences(self):
        """(C,) divergences after the warm-up."""
        return self.divergent.sum(axis=1)

    def flat(self):
        """All draws of all chains: (C·N, D)."""
        return self.samples.reshape(-1, self.samples.shape[2])

    def rhat(self):
        """Split-R̂ per coordinate (D,)."""
        return split_rhat(self.samples)

    def ess(self, split=True):
        """Effective sample size per coordinate (D,) over all chains."""
        return ess(self.samples, split=split)

    def summary(self):
        """A dict of scalar figures for logs and reports."""
        out = {"n_chains": self.n_chains, "n_draws": self.n_draws, "n_warmup": self.n_warmup,
               "evaluations": self.evaluations, "seconds": self.seconds,
               "stopped_by_budget": self.stopped_by_budget,
               "acceptance_rate": float(np.mean(self.acceptance_rate)) if self.n_draws else float("nan"),
               "step_size": float(np.mean(self.step_size)),
               "divergences": int(self.divergences.sum()), "warmup_divergences": int(self.warmup_divergent.sum())}
        if self.n_draws >= 4:
            r, e = self.rhat(), self.ess()
            out.update(max_rhat=float(np.max(r)), min_ess=float(np.min(e)), median_ess=float(np.median(e)),
                       mean_log_prob=float(np.mean(self.log_prob)))
        return out


# ---------------------------------------------------------------------------------------------- sampler
class HMC:
    """Batched HMC with dual-averaging step sizes and a windowed diagonal mass matrix (see the module doc).

    target: dim, log_prob_and_grad(X) -> ((N,), (N, dim)), exact_gradient (must not be False).
    n_chains ≥ 1; n_leapfrog ≥ 1 steps per trajectory; step_size > 0 (initial, or fixed without warm-up);
    jitter in [0, 1): the number of steps per iteration is uniform in [L(1−jitter), L(1+jitter)] (0: fixed;
    the default 0.5 avoids the resonance of a fixed length, which on the 5-D Gaussian of the tests gives an
    ESS of 20-43 for the squares x_k² against 1000-1300 with jitter 0.5, from the same 4000 draws);
    target_accept in (0, 1); shared_step: one step size for all chains (adapted on the chains' mean
    statistic) instead of one per chain; adapt_mass: adapt M⁻¹ in the warm-up; inv_mass: initial M⁻¹ (D,)
    (default ones); max_energy_error: the energy error that counts as a divergence; seed: int, None or a
    numpy Generator.
    """

    def __init__(self, target, n_chains=4, n_leapfrog=16, step_size=0.1, *, jitter=0.5, target_accept=0.8,
                 shared_step=False, adapt_mass=True, inv_mass=None, max_energy_error=1000.0, seed=None):
        for member in ("dim", "log_prob_and_grad"):
            if not hasattr(target, member):
                raise ValueError(f"target must have `{member}` (got {type(target).__name__})")
        if getattr(target, "exact_gradient", True) is False:
            raise ValueError(
                f"target {getattr(target, 'name', type(target).__name__)!r} has exact_gradient False: its "
                "gradient is filtered through priority null spaces and is the gradient of no density, so HMC "
                "cannot sample it; use a target without priority levels")
        self.target = target
        self.dim = int(target.dim)
        if isinstance(n_chains, bool) or not isinstance(n_chains, (int, np.integer)) or n_chains < 1:
            raise ValueError(f"n_chains must be an integer ≥ 1, got {n_chains!r}")
        if isinstance(n_leapfrog, bool) or not isinstance(n_leapfrog, (int, np.integer)) or n_leapfrog < 1:
            raise ValueError(f"n_leapfrog must be an integer ≥ 1, got {n_leapfrog!r}")
        step = np.asarray(step_size, dtype=float)
        if step.ndim > 1 or (step.ndim == 1 and step.size != n_chains) or not np.all(np.isfinite(step)) \
                or np.any(step <= 0):
            raise ValueError(f"step_size must be positive and finite (a scalar or one per chain), got {step_size!r}")
        if not (np.isfinite(jitter) and 0 <= jitter < 1):
            raise ValueError(f"jitter must be in [0, 1), got {jitter!r}")
        if not (np.isfinite(target_accept) and 0 < target_accept < 1):
            raise ValueError(f"target_accept must be in (0, 1), got {target_accept!r}")
        if not max_energy_error > 0:
            raise ValueError(f"max_energy_error must be positive, got {max_energy_error!r}")
        if inv_mass is None:
            inv_mass = np.ones(self.dim)
        inv_mass = np.asarray(inv_mass, dtype=float)
        if inv_mass.shape != (self.dim,) or not np.all(np.isfinite(inv_mass)) or np.any(inv_mass <= 0):
            raise ValueError(f"inv_mass must be a positive finite vector of shape ({self.dim},), got "
                             f"{np.shape(inv_mass)}")
        self.n_chains, self.n_leapfrog = int(n_chains), int(n_leapfrog)
        self.step_size = np.broadcast_to(step, (self.n_chains,)).copy()
        self.jitter, self.target_accept = float(jitter), float(target_accept)
        self.shared_step, self.adapt_mass = bool(shared_step), bool(adapt_mass)
        self.inv_mass = inv_mass.copy()
        self.max_energy_error = float(max_energy_error)
        self.seed = seed
        self.evaluations = 0

    # ---------------------------------------------------------------------------------------- evaluation
    def _call(self, X):
        self.evaluations += X.shape[0]
        lp, g = self.target.log_prob_and_grad(X)
        return np.asarray(lp, dtype=float).reshape(X.shape[0]), np.asarray(g, dtype=float).reshape(X.shape)

    def _evaluate(self, X):
        """log p̃ and gradient of the rows of X, and a mask of the rows where both are finite."""
        n = X.shape[0]
        lp, g = np.full(n, np.nan), np.full((n, self.dim), np.nan)
        rows = np.nonzero(np.all(np.isfinite(X), axis=1))[0]
        if rows.size:
            try:
                lp[rows], g[rows] = self._call(X[rows])
            except (NonFiniteError, FloatingPointError):
                for r in rows:                      # find the offending rows
                    try:
                        lp[r:r + 1], g[r:r + 1] = self._call(X[r:r + 1])
                    except (NonFiniteError, FloatingPointError):
                        pass
        ok = np.isfinite(lp) & np.all(np.isfinite(g), axis=1)
        return lp, g, ok

    def _start(self, x0):
        x0 = np.asarray(x0, dtype=float)
        if x0.shape == (self.dim,):
            x0 = np.tile(x0, (self.n_chains, 1))
        if x0.shape != (self.n_chains, self.dim):
            raise ValueError(f"x0 must have shape ({self.dim},) or (n_chains, D) = ({self.n_chains}, {self.dim}), "
                             f"got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            bad = np.argwhere(~np.isfinite(x0))[0]
            raise ValueError(f"x0 has a non-finite entry (chain {bad[0]}, coordinate {bad[1]})")
        try:
            lp, g = self._call(x0)
        except NonFiniteError as e:
            raise ValueError(f"x0: the target is not finite at the starting point: {e}") from e
        if lp.shape != (self.n_chains,) or g.shape != x0.shape:
            raise ValueError(f"target.log_prob_and_grad must return ((N,), (N, {self.dim})), got "
                             f"{lp.shape}, {g.shape}")
        bad = ~(np.isfinite(lp) & np.all(np.isfinite(g), axis=1))
        if np.any(bad):
            c = int(np.argmax(bad))
            raise ValueError(f"x0: log p̃ or its gradient is not finite at the start of chain {c} "
                             f"(log p̃ = {lp[c]})")
        return x0.copy(), lp, g

    # ---------------------------------------------------------------------------------------- one iteration
    def _transition(self, x, lp, g, eps, inv_mass, n_steps, rng):
        """One HMC iteration for all chains; returns (x, lp, g, accepted, accept_stat, divergent)."""
        C = x.shape[0]
        p = rng.standard_normal((C, self.dim)) / np.sqrt(inv_mass)
        log_u = np.log(rng.random(C))
        h0 = -lp + 0.5 * np.sum(p * p * inv_mass, axis=1)
        xn, pn, gn, lpn = x.copy(), p, g.copy(), lp.copy()
        h = h0.copy()
        divergent = np.zeros(C, bool)
        active = np.arange(C)
        with np.errstate(over="ignore", invalid="ignore"):
            for _ in range(n_steps):
                e = eps[active, None]
                pa = pn[active] + 0.5 * e * gn[active]
                xa = xn[active] + e * pa * inv_mass
                lpa, ga, ok = self._evaluate(xa)
                pa = pa + 0.5 * e * ga
                ha = -lpa + 0.5 * np.sum(pa * pa * inv_mass, axis=1)
                xn[active], pn[active], gn[active], lpn[active], h[active] = xa, pa, ga, lpa, ha
                bad = ~ok | ~np.isfinite(ha) | (ha - h0[active] > self.max_energy_error)
                if np.any(bad):
                    divergent[active[bad]] = True
                    active = active[~bad]
                    if active.size == 0:
                        break
            dh = h - h0
            accept_stat = np.where(divergent, 0.0, np.minimum(1.0, np.exp(-dh)))
        accepted = ~divergent & (log_u < -dh)
        x, lp, g = x.copy(), lp.copy(), g.copy()
        x[accepted], lp[accepted], g[accepted] = xn[accepted], lpn[accepted], gn[accepted]
        return x, lp, g, accepted, np.nan_to_num(accept_stat, nan=0.0), divergent

    def _steps(self, rng):
        if self.jitter == 0:
            return self.n_leapfrog
        lo = max(1, int(round(self.n_leapfrog * (1 - self.jitter))))
        hi = max(lo, int(round(self.n_leapfrog * (1 + self.jitter))))
        return int(rng.integers(lo, hi + 1))

    # ---------------------------------------------------------------------------------------- run
    def run(self, x0, n_draws, n_warmup=500, budget=None):
        """Warm up for n_warmup iterations, then draw n_draws per chain (each draw = one trajectory).

        x0: (D,) (all chains start there) or (n_chains, D). budget: wall-clock seconds or None.
        """
        t_start = time.perf_counter()
        for name, v in (("n_draws", n_draws), ("n_warmup", n_warmup)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
        if budget is not None and not budget > 0:
            raise ValueError(f"budget must be positive seconds or None, got {budget!r}")
        rng = np.random.default_rng(self.seed)
        self.evaluations = 0
        C, D = self.n_chains, self.dim
        x, lp, g = self._start(x0)
        eps = self.step_size.copy()
        inv_mass = self.inv_mass.copy()
        da = DualAveraging(eps[:1] if self.shared_step else eps, self.target_accept)
        windows = dict((end, start) for start, end in (warmup_windows(n_warmup) if self.adapt_mass else []))

        total = n_warmup + n_draws
        xs = np.empty((C, total, D))
        lps = np.empty((C, total))
        acc = np.zeros((C, total), bool)
        stat = np.zeros((C, total))
        div = np.zeros((C, total), bool)
        steps = np.zeros(total, int)
        done, stopped = 0, False
        for it in range(total):
            if budget is not None and time.perf_counter() - t_start > budget:
                stopped = True
                break
            steps[it] = self._steps(rng)
            x, lp, g, acc[:, it], stat[:, it], div[:, it] = self._transition(x, lp, g, eps, inv_mass, steps[it], rng)
            xs[:, it], lps[:, it] = x, lp
            done = it + 1
            if it < n_warmup:                                       # adaptation
                a = stat[:, it].mean(keepdims=True) if self.shared_step else stat[:, it]
                eps = np.broadcast_to(da.update(a), (C,)).copy()
                if done in windows:
                    w = xs[:, windows[done]:done]
                    n = w.shape[0] * w.shape[1]
                    var = np.mean(np.var(w, axis=1, ddof=1), axis=0) if w.shape[1] > 1 else inv_mass
                    inv_mass = n / (n + 5.0) * var + 1e-3 * 5.0 / (n + 5.0)
                    da.restart(eps[:1] if self.shared_step else eps, DUAL_AVERAGING["mu_restart"])
                if done == n_warmup:
                    eps = np.broadcast_to(da.final, (C,)).copy()
        w_done = min(done, n_warmup)
        return HMCResult(
            samples=xs[:, n_warmup:done], log_prob=lps[:, n_warmup:done], accepted=acc[:, n_warmup:done],
            accept_stat=stat[:, n_warmup:done], divergent=div[:, n_warmup:done], step_size=eps,
            inv_mass=inv_mass, evaluations=int(self.evaluations), seconds=time.perf_counter() - t_start,
            n_warmup=w_done, warmup_samples=xs[:, :w_done], warmup_log_prob=lps[:, :w_done],
            warmup_divergent=div[:, :w_done], leapfrog_steps=steps[:done], stopped_by_budget=stopped,
            info={"target_accept": self.target_accept, "n_leapfrog": self.n_leapfrog, "jitter": self.jitter,
                  "shared_step": self.shared_step, "warmup_requested": n_warmup, "draws_requested": n_draws})


def hmc(target, x0, n_draws, n_warmup=500, budget=None, **options):
    """One call: HMC(target, **options).run(x0, n_draws, n_warmup, budget); options as for HMC."""
    if "n_chains" not in options:
        a = np.asarray(x0)
        if a.ndim == 2:
            options["n_chains"] = a.shape[0]
    return HMC(target, **options).run(x0, n_draws, n_warmup=n_warmup, budget=budget)
