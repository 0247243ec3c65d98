"""Hooks: what the loop does around a step besides the update, each in one place.

* `TemperatureSchedule(schedule)` — the target's temperature T at each step, a function of the fraction of the
  budget spent (`constant(T)`, `anneal(T0, T1, fraction)`); the loop restores the target's own temperature at the
  end, however the run ends.
* `WeightFreeze(fraction)` — the weights (logits, or the gates of a conditional model) are held fixed over the
  first `fraction` of the budget, so that every component reaches mass before the weights move.
* `Reseed(every, threshold)` — every `every` steps (weights released, before `until` of the budget), components
  whose mass is below threshold / K (the weights; for a conditional model the mean gates over 1024 draws of
  p(y)) move to the step's samples with the largest log p̃ − log q, taking half the weight of the component that
  drew the sample (`model.relocate`).
* `Split(at, offset)` — at the given fractions of the budget every Gaussian component is split in two along its
  largest-variance direction, mean and covariance of the pair preserved (`split_components`): K doubles.
* `FactorRepair(max_condition)` — a factor L_k whose condition number exceeds max_condition loses its
  off-diagonal part (noisy steps on the off-diagonal entries can make a triangle numerically singular).

`after_step` returns the number of components it changed (the history's `changed` column).
"""

import numpy as np

from pinvi.linalg import tri_inv

__all__ = ["Hook", "TemperatureSchedule", "WeightFreeze", "Reseed", "Split", "FinalSplit", "FactorRepair",
           "constant", "anneal", "cosine", "geometric", "step_schedule", "split_components", "split_free"]


def cosine(fraction, final):
    """The step-size multiplier at `fraction` of the budget: a cosine from 1 to `final`."""
    f = min(max(float(fraction), 0.0), 1.0)
    return final + (1.0 - final) * 0.5 * (1.0 + np.cos(np.pi * f))


def geometric(fraction, final, hold=0.0):
    """The step-size multiplier at `fraction`: 1 over the first `hold` of the budget, then geometric to `final`."""
    f = min(max(float(fraction), 0.0), 1.0)
    if f <= hold:
        return 1.0
    return float(final ** ((f - hold) / (1.0 - hold)))


def step_schedule(decay):
    """The multiplier schedule fraction -> scale of a recipe's `decay`: None (constant), a number (a cosine to it),
    or a dict {"kind": "cosine" | "geometric", "final": f, "hold": h} (hold: geometric only)."""
    if decay is None:
        return lambda f: 1.0
    if isinstance(decay, (int, float)) and not isinstance(decay, bool):
        final = float(decay)
        kind, hold = "cosine", 0.0
    elif isinstance(decay, dict) and set(decay) <= {"kind", "final", "hold"} and "final" in decay:
        kind, final, hold = decay.get("kind", "cosine"), float(decay["final"]), float(decay.get("hold", 0.0))
    else:
        raise ValueError(f"decay must be None, a final multiplier in (0, 1], or a dict with kind, final, hold; got "
                         f"{decay!r}")
    if not (0 < final <= 1) or not (0 <= hold < 1) or kind not in ("cosine", "geometric"):
        raise ValueError(f"decay: final must be in (0, 1], hold in [0, 1) and kind 'cosine' or 'geometric', got "
                         f"{decay!r}")
    if kind == "cosine":
        return lambda f: cosine(f, final)
    return lambda f: geometric(f, final, hold)


def constant(temperature):
    """A temperature schedule that keeps T."""
    if not (np.isfinite(temperature) and temperature > 0):
        raise ValueError(f"the temperature must be positive and finite, got {temperature!r}")
    t = float(temperature)

    def schedule(fraction):
        return t
    schedule.description = f"T = {t:g}"
    return schedule


def anneal(t0, t1=1.0, fraction=0.5, kind="geometric"):
    """Temperature from t0 to t1 over the first `fraction` of the budget (geometric or linear), then t1."""
    if not (np.isfinite(t0) and np.isfinite(t1) and t0 > 0 and t1 > 0):
        raise ValueError("temperatures must be positive and finite")
    if not 0 < fraction <= 1 or kind not in ("geometric", "linear"):
        raise ValueError("fraction must be in (0, 1] and kind 'geometric' or 'linear'")

    def schedule(f):
        s = min(1.0, f / fraction)
        return t0 * (t1 / t0) ** s if kind == "geometric" else t0 + (t1 - t0) * s
    schedule.description = f"T {t0:g} → {t1:g} ({kind}, over {fraction:g} of the budget)"
    return schedule


class Hook:
    """Base class: `before_step(ctx, model, objective, rule)` and `after_step(ctx, model, objective, rule, info)`,
    each returning the number of components it changed (or None); `state_dict` / `load_state_dict` for what a
    checkpoint must keep."""

    def before_step(self, ctx, model, objective, rule):
        return 0

    def after_step(self, ctx, model, objective, rule, info):
        return 0

    def after_run(self, model, objective, rule):
        """Called once when the run ends normally (not on a non-finite stop); returns components changed."""
        return 0

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass

    def settings(self):
        return {}


class TemperatureSchedule(Hook):
    def __init__(self, schedule):
        self.schedule = constant(schedule) if isinstance(schedule, (int, float)) else schedule
        if not callable(self.schedule):
            raise ValueError("a temperature schedule is a number or a function fraction -> T")

    def before_step(self, ctx, model, objective, rule):
        objective.temperature = float(self.schedule(ctx.fraction))
        return 0

    def settings(self):
        return {"temperature": getattr(self.schedule, "description", repr(self.schedule))}


class WeightFreeze(Hook):
    def __init__(self, fraction=0.2):
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"the weight-freeze fraction must be in [0, 1], got {fraction}")
        self.fraction = float(fraction)

    def before_step(self, ctx, model, objective, rule):
        ctx.freeze_weights = ctx.freeze_weights or ctx.fraction < self.fraction
        return 0

    def settings(self):
        return {"weight_freeze": self.fraction}


class Reseed(Hook):
    def __init__(self, every=50, threshold=1e-3, until=0.8, probe=1024):
        if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
            raise ValueError(f"reseed every must be a positive integer, got {every!r}")
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"the reseed threshold must be in (0, 1), got {threshold}")
        self.every, self.threshold, self.until, self.probe = int(every), float(threshold), float(until), int(probe)

    def settings(self):
        return {"reseed_every": self.every, "reseed_threshold": self.threshold}

    def after_step(self, ctx, model, objective, rule, info):
        if ctx.freeze_weights or (ctx.step + 1) % self.every or ctx.fraction >= self.until:
            return 0
        K = model.n_components
        if objective.conditional:
            mass = model.gates(objective.draw(self.probe, ctx.rng)).mean(0)
        else:
            mass = model.weights
        dead = np.flatnonzero(mass < self.threshold / K)
        if len(dead) == 0 or len(dead) == K:
            return 0
        order = np.argsort(-(info["log_p"] - info["log_q"]), kind="stable")[:len(dead)]
        dead = dead[:len(order)]
        rows = info["X"][order]
        sources = info["component"][order]
        Y = info["Y"][info["task_index"][order]] if objective.conditional else None
        model.relocate(dead, sources, rows, Y)
        rule.components_changed(model, rows=dead)
        return len(dead)


class Split(Hook):
    def __init__(self, at=(0.3, 0.6), offset=0.6):
        at = tuple(sorted(float(a) for a in at))
        if any(not 0.0 <= a < 1.0 for a in at):
            raise ValueError(f"split fractions must be in [0, 1), got {at}")
        if not 0.0 < offset < 1.0:
            raise ValueError(f"the split offset must be in (0, 1), got {offset}")
        self.at, self.offset, self.done = at, float(offset), 0

    def settings(self):
        return {"splits": list(self.at), "split_offset": self.offset}

    def before_step(self, ctx, model, objective, rule):
        changed = 0
        while self.done < len(self.at) and ctx.fraction >= self.at[self.done]:
            if model.family != "gaussian":
                raise ValueError(f"component splitting needs a Gaussian mixture, got a {model.family} model")
            p = model.params
            K, D = model.n_components, model.dim
            means, chol, logits, parent = split_components(p["means"], model.chol, model.log_weights,
                                                           offset=self.offset)
            raw = np.tril(chol, -1)
            raw[:, np.arange(D), np.arange(D)] = np.log(np.diagonal(chol, axis1=1, axis2=2))
            model.replace_params({"logits": logits, "means": means, "chol_raw": raw})
            rule.components_changed(model, parent=parent)
            self.done += 1
            changed += K
        return changed

    def state_dict(self):
        return {"split/done": np.array(self.done)}

    def load_state_dict(self, state):
        self.done = int(state.get("split/done", 0))


class FinalSplit(Hook):
    """After the fit (no target evaluation): `times` times, every Gaussian component is split in two along its
    freest coordinate among `index` (`split_free`: a two-piece fit of a box-like marginal, not moment-preserving)."""

    def __init__(self, times=2, index=None, offset=1.15, shrink=0.67):
        if isinstance(times, bool) or not isinstance(times, (int, np.integer)) or times < 0:
            raise ValueError(f"the number of final splits must be a non-negative integer, got {times!r}")
        if not (offset > 0 and 0 < shrink <= 1):
            raise ValueError(f"the final split's offset must be positive and its shrink in (0, 1], got {offset}, "
                             f"{shrink}")
        self.times, self.index, self.offset, self.shrink, self.done = int(times), index, float(offset), \
            float(shrink), 0

    def settings(self):
        return {"final_splits": self.times, "final_split_offset": self.offset, "final_split_shrink": self.shrink}

    def after_run(self, model, objective, rule):
        changed = 0
        while self.done < self.times:
            if model.family != "gaussian":
                raise ValueError(f"component splitting needs a Gaussian mixture, got a {model.family} model")
            D = model.dim
            means, chol, logits, parent = split_free(model.means, model.chol, model.log_weights, self.index,
                                                     self.offset, self.shrink)
            raw = np.tril(chol, -1)
            raw[:, np.arange(D), np.arange(D)] = np.log(np.diagonal(chol, axis1=1, axis2=2))
            changed += model.n_components
            model.replace_params({"logits": logits, "means": means, "chol_raw": raw})
            rule.components_changed(model, parent=parent)
            self.done += 1
        return changed

    def state_dict(self):
        return {"final_split/done": np.array(self.done)}

    def load_state_dict(self, state):
        self.done = int(state.get("final_split/done", 0))


class FactorRepair(Hook):
    def __init__(self, max_condition=1e8):
        if not max_condition > 1:
            raise ValueError(f"max_condition must exceed 1, got {max_condition}")
        self.max_condition = float(max_condition)

    def settings(self):
        return {"max_condition": self.max_condition}

    def after_step(self, ctx, model, objective, rule, info):
        raw = model.params["chol_raw"]
        with np.errstate(all="ignore"):
            cond = np.linalg.cond(model.chol)
        bad = np.flatnonzero(~(cond <= self.max_condition))
        if len(bad):
            D = model.dim
            keep = np.diagonal(raw[bad], axis1=1, axis2=2).copy()
            raw[bad] = 0.0
            raw[bad[:, None], np.arange(D), np.arange(D)] = keep
            rule.components_changed(model, rows=bad, groups=["chol_raw"])
        return len(bad)


def split_components(means, chol, log_w, which=None, offset=0.6):
    """Split components in two along the direction of their largest variance, moments preserved.

    Component k with largest eigenpair (s², v) of Σ_k becomes μ_k ± offset·s·v, each with covariance
    Σ_k − offset² s² v vᵀ and half the weight (the pair has the parent's mean and covariance).
    which: indices to split (default all). Returns (means, chol, log_w, parent) with the children of
    component which[i] at rows K + i (the first child stays at row which[i]); parent (K_new,) maps rows to
    the original component.
    """
    means = np.asarray(means, dtype=float)
    chol = np.asarray(chol, dtype=float)
    log_w = np.asarray(log_w, dtype=float)
    K, D = means.shape
    which = np.arange(K) if which is None else np.asarray(which, dtype=int)
    if not 0.0 < offset < 1.0:
        raise ValueError(f"offset must be in (0, 1), got {offset}")
    Sig = chol[which] @ chol[which].transpose(0, 2, 1)
    ev, V = np.linalg.eigh(Sig)
    s2, v = ev[:, -1], V[:, :, -1]
    d = offset * np.sqrt(s2)[:, None] * v
    Sig_c = Sig - (offset ** 2 * s2)[:, None, None] * np.einsum("ki,kj->kij", v, v)
    L_c = np.linalg.cholesky(0.5 * (Sig_c + Sig_c.transpose(0, 2, 1)))
    new_means = means.copy()
    new_chol = chol.copy()
    new_lw = log_w.copy()
    new_means[which] = means[which] + d
    new_chol[which] = L_c
    new_lw[which] = log_w[which] - np.log(2.0)
    parent = np.r_[np.arange(K), which]
    return (np.concatenate([new_means, means[which] - d]), np.concatenate([new_chol, L_c]),
            np.concatenate([new_lw, log_w[which] - np.log(2.0)]), parent)


def split_free(means, chol, log_w, index=None, offset=1.15, shrink=0.67):
    """Split every component in two along its freest coordinate: a two-piece fit of a box-like marginal.

    For component k the coordinate j (among `index`, default all) with the largest conditional std
    1/√((Σ_k⁻¹)_jj) is chosen (a joint the experts leave free: its Gaussian is then a one-piece fit of a box); with
    s = √Σ_jj and v = Σ e_j / s (x_j moves, the other coordinates follow their regression on it) the children are
    μ ± offset · v with covariance Σ − (1 − shrink²) v vᵀ (x_j's std becomes shrink · s) and half the weight each.
    offset 1.15 and shrink 0.67 are the best two-component reverse-KL fit of a uniform with soft edges relative to
    the best single Gaussian (the variance along x_j grows by 1.77: not moment-preserving, on purpose).
    Returns (means, chol, log_w, parent) with the children of k at rows k and K + k (parent (2K,) maps rows to k).
    """
    means = np.asarray(means, dtype=float)
    chol = np.asarray(chol, dtype=float)
    log_w = np.asarray(log_w, dtype=float)
    K, D = means.shape
    idx = np.arange(D) if index is None else np.asarray(index, dtype=int)
    Sig = chol @ chol.transpose(0, 2, 1)
    Linv = tri_inv(chol)
    prec_diag = np.einsum("kij,kij->kj", Linv, Linv)          # (Σ⁻¹)_jj = Σ_i (L⁻¹)_ij²
    j = idx[np.argmax(1.0 / np.sqrt(prec_diag[:, idx]), axis=1)]
    rows = np.arange(K)
    s = np.sqrt(Sig[rows, j, j])
    v = Sig[rows, :, j] / s[:, None]
    Sc = Sig - (1.0 - shrink ** 2) * np.einsum("ki,kj->kij", v, v)
    Lc = np.linalg.cholesky(0.5 * (Sc + Sc.transpose(0, 2, 1)))
    d = offset * v
    return (np.concatenate([means + d, means - d]), np.concatenate([Lc, Lc]),
            np.concatenate([log_w, log_w]) - np.log(2.0), np.r_[rows, rows])
