"""The fitting loop: minimise −ELBO = E_q[log q − log p̃] by Adam on reparameterised gradients.

One step draws S samples per component, evaluates the target once on all K·S of them, forms the
hand-derived gradient (`pinvi.elbo`) and takes an Adam step. Around that loop:

- a first phase (default 20 % of the steps) with the logits frozen, so that every component reaches mass
  before the weights move;
- step sizes decaying by a cosine to `lr_final` of their value;
- `schedule(step, steps) -> dict` sets per step the target's `temperature` and an `lr_scale`;
  `callback(step, mixture, info)` may change anything else (e.g. a Uni-Gauss expert's width);
- re-seeding: every `reseed_every` steps after the first phase, components whose weight fell below
  `reseed_threshold / K` are moved to the sample of the current batch where p̃/q is largest;
- progress lines, a history (−ELBO, entropy, E_q log p̃, evaluations, seconds), a wall-clock budget;
- checkpoints (`checkpoint=path`): parameters, Adam state, random state and history; with `resume=True`
  an interrupted fit continues where it stopped and gives the same result as an uninterrupted one;
- a NaN or infinity stops the fit with a message naming where it arose, keeping the last good parameters.

With prioritised targets the loop follows the target's (filtered) gradient; the history's −ELBO is always
computed from the unfiltered log p̃.
"""

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pinvi.adam import Adam
from pinvi.elbo import neg_elbo_and_grad
from pinvi.errors import NonFiniteError

DEFAULT_LR = {"logits": 0.05, "means": 0.05, "chol_raw": 0.05, "log_std": 0.05, "kappa": 0.02, "bend_axis": 0.05}
HISTORY_KEYS = ("step", "neg_elbo", "entropy", "expected_log_p", "evaluations", "seconds", "temperature")


@dataclass
class FitResult:
    """What a fit returns: the fitted mixture, its history, and how it ended (`stopped`: None if normal)."""

    mixture: object
    history: dict
    optimizer: Adam
    steps: int
    evaluations: int
    seconds: float
    stopped: str = None
    info: dict = field(default_factory=dict)

    def save_history(self, path):
        """Write the history as CSV (one row per step)."""
        keys = list(self.history)
        rows = np.column_stack([np.asarray(self.history[k], float) for k in keys]) if self.history["step"] else \
            np.zeros((0, len(keys)))
        np.savetxt(path, rows, delimiter=",", header=",".join(keys), comments="", fmt="%.10g")


def constant(**values):
    """A schedule returning the same settings at every step."""
    return lambda step, steps: dict(values)


def anneal(t0, t1=1.0, fraction=0.5, kind="geometric"):
    """Temperature from t0 to t1 over the first `fraction` of the steps (geometric or linear), then t1."""
    if t0 <= 0 or t1 <= 0:
        raise ValueError("temperatures must be positive")

    def schedule(step, steps):
        s = min(1.0, step / max(1.0, fraction * steps))
        t = t0 * (t1 / t0) ** s if kind == "geometric" else t0 + (t1 - t0) * s
        return {"temperature": t}
    return schedule


def cosine_decay(step, steps, lr_final):
    """Step-size multiplier decaying by a cosine from 1 at step 0 to lr_final at the last step."""
    return lr_final + (1 - lr_final) * 0.5 * (1 + np.cos(np.pi * step / max(steps, 1)))


def stop_message(step, exc):
    """The message of a fit stopped by a non-finite number or a singular factor at `step`."""
    where = "" if isinstance(exc, NonFiniteError) else "a mixture factor became singular: "
    return f"stopped at step {step}: {where}{exc}; the parameters of step {step - 1} are kept"


def record_step(history, step, info, evaluations, elapsed, temperature, **extra):
    """Append one history row (HISTORY_KEYS, then `extra`); return the −ELBO of the untempered target,
    log p̃ = T · (tempered log p̃)."""
    neg_elbo = -info["entropy"] - temperature * info["expected_log_p"]
    row = (step, neg_elbo, info["entropy"], temperature * info["expected_log_p"], evaluations, elapsed, temperature)
    for k, v in zip(HISTORY_KEYS, row):
        history[k].append(v)
    for k, v in extra.items():
        history[k].append(v)
    return neg_elbo


def progress_line(step, steps, neg_elbo, entropy, temperature, evaluations, elapsed, rate):
    return (f"step {step + 1:6d}/{steps}  -ELBO {neg_elbo:12.4f}  entropy {entropy:9.3f}  "
            f"T {temperature:7.3g}  evals {evaluations:9d}  {elapsed:7.1f} s  {rate:7.1f} steps/s")


class LoopOutput:
    """What a fit loop (`fit`, `pinvi.conditional.fit_conditional`) does after each step besides optimising:
    a progress line every `progress_every` seconds (and at the last step) to `out`, a checkpoint every
    `checkpoint_every` steps and at the end, and the wall-clock budget."""

    def __init__(self, steps, start, seconds_before, *, progress, progress_every, out, checkpoint, checkpoint_every,
                 time_budget):
        self.steps, self.start, self.seconds_before = steps, start, seconds_before
        self.progress, self.progress_every, self.out = progress, progress_every, out
        self.checkpoint, self.checkpoint_every, self.time_budget = checkpoint, checkpoint_every, time_budget
        self.last_print = time.perf_counter()

    def end_step(self, step, neg_elbo, entropy, temperature, evaluations, elapsed, model, opt, rng, history):
        """Progress line and checkpoint when due; True when the time budget is spent."""
        now = time.perf_counter()
        if self.progress and (now - self.last_print >= self.progress_every or step + 1 == self.steps):
            self.last_print = now
            rate = (step + 1 - self.start) / max(elapsed - self.seconds_before, 1e-9)
            print(progress_line(step, self.steps, neg_elbo, entropy, temperature, evaluations, elapsed, rate),
                  file=self.out, flush=True)
        if self.checkpoint is not None and (step + 1) % self.checkpoint_every == 0:
            _save_checkpoint(self.checkpoint, model, opt, rng, history, step + 1, evaluations, elapsed)
        return self.time_budget is not None and elapsed >= self.time_budget

    def budget_message(self, step):
        """The `stopped` message when the budget ends the loop after `step` (None if that was the last step)."""
        return None if step + 1 == self.steps else f"time budget of {self.time_budget} s reached at step {step + 1}"

    def finish(self, steps_done, model, opt, rng, history, evaluations, elapsed):
        """The final checkpoint."""
        if self.checkpoint is not None:
            _save_checkpoint(self.checkpoint, model, opt, rng, history, steps_done, evaluations, elapsed)


def _validate(target, mixture, steps, samples, uniform_fraction):
    if not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be a non-negative integer, got {steps!r}")
    if not isinstance(samples, (int, np.integer)) or samples < 1:
        raise ValueError(f"samples (per component) must be a positive integer, got {samples!r}")
    if not 0.0 <= uniform_fraction <= 1.0:
        raise ValueError(f"uniform_fraction must be in [0, 1], got {uniform_fraction}")
    if int(target.dim) != mixture.dim:
        raise ValueError(f"the target's dimension {target.dim} does not match the mixture's {mixture.dim}")


def _reseed(mixture, opt, info, threshold, rng):
    """Move collapsed components to the batch samples with the largest log p̃ − log q; return their indices."""
    K = mixture.n_components
    w = mixture.weights
    dead = np.flatnonzero(w < threshold / K)
    if len(dead) == 0 or len(dead) == K:
        return dead[:0]
    p = mixture.params
    alive = np.setdiff1d(np.arange(K), dead)
    score = info["log_p"] - info["log_q"]
    order = np.argsort(-score)
    X = info["X"]
    log_total = np.log(np.sum(np.exp(p["logits"] - p["logits"].max()))) + p["logits"].max()
    for i, k in enumerate(dead):
        p["means"][k] = X[order[i % len(order)]]
        for key in p:
            if key not in ("means", "logits"):
                p[key][k] = np.median(p[key][alive], axis=0) if key != "bend_axis" else p[key][k]
        p["logits"][k] = log_total + np.log(1.0 / K)
    opt.reset_rows(dead, n_rows=K)
    return dead


def _save_checkpoint(path, mixture, opt, rng, history, step, evaluations, seconds):
    arrays = {f"param:{k}": v for k, v in mixture.params.items()}
    arrays.update({f"adam/{k}": v for k, v in opt.state_dict().items()})
    arrays.update({f"history:{k}": np.asarray(v, float) for k, v in history.items()})
    arrays["rng_state"] = np.array(json.dumps(rng.bit_generator.state))
    arrays["progress"] = np.array([step, evaluations, seconds], float)
    tmp = Path(str(path) + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def _load_checkpoint(path, mixture, opt, rng):
    with np.load(path, allow_pickle=False) as z:
        mixture.set_params({k[6:]: z[k] for k in z.files if k.startswith("param:")})
        opt.load_state_dict({k[5:]: z[k] for k in z.files if k.startswith("adam/")})
        rng.bit_generator.state = json.loads(str(z["rng_state"]))
        history = {k[8:]: z[k].tolist() for k in z.files if k.startswith("history:")}
        step, evaluations, seconds = z["progress"]
    return history, int(step), int(evaluations), float(seconds)


def fit(target, mixture, *, steps=1000, samples=20, lr=None, seed=0, uniform_fraction=0.2, schedule=None,
        callback=None, lr_final=0.1, reseed_every=50, reseed_threshold=1e-3, time_budget=None, progress=True,
        progress_every=5.0, checkpoint=None, checkpoint_every=200, resume=False, evaluations_offset=0,
        out=None):
    """Fit `mixture` (updated in place) to `target`; return a FitResult.

    steps: optimiser steps; samples: S per component and step; lr: step sizes per parameter group (merged
    over DEFAULT_LR); seed: the noise and re-seeding randomness; uniform_fraction: share of the steps with
    the logits frozen; schedule / callback: see the module docstring; lr_final: the step sizes decay by a
    cosine from 1 to lr_final times their value over the run (times the schedule's lr_scale); reseed_every: 0 disables re-seeding;
    time_budget: stop after this many seconds; progress: print progress lines (to `out`, default stderr)
    every `progress_every` seconds; checkpoint: path of an .npz written every `checkpoint_every` steps and
    at the end; resume: continue from the checkpoint if it exists; evaluations_offset: target
    evaluations already spent (initialisation), counted in the history.
    """
    _validate(target, mixture, steps, samples, uniform_fraction)
    out = out or sys.stderr
    K = mixture.n_components
    rates = dict(DEFAULT_LR)
    rates.update(lr or {})
    opt = Adam(lr=0.05, group_lr={k: v for k, v in rates.items() if k in mixture.params})
    rng = np.random.default_rng(seed)
    history = {k: [] for k in HISTORY_KEYS}
    start, evaluations, seconds_before = 0, int(evaluations_offset), 0.0
    if checkpoint is not None and resume and Path(checkpoint).exists():
        history, start, evaluations, seconds_before = _load_checkpoint(checkpoint, mixture, opt, rng)
    uniform_steps = int(round(uniform_fraction * steps))
    t0 = time.perf_counter() - seconds_before
    output = LoopOutput(steps, start, seconds_before, progress=progress, progress_every=progress_every, out=out,
                        checkpoint=checkpoint, checkpoint_every=checkpoint_every, time_budget=time_budget)
    stopped, step = None, start
    info = {}
    for step in range(start, steps):
        settings = schedule(step, steps) if schedule else {}
        if "temperature" in settings:
            target.temperature = settings["temperature"]
        good = mixture.get_params()
        try:
            value, grads, info = neg_elbo_and_grad(mixture, target, samples, rng=rng)
            frozen = ("logits",) if step < uniform_steps or K == 1 else ()
            lr_scale = cosine_decay(step, steps, lr_final) * settings.get("lr_scale", 1.0)
            opt.step(mixture.params, grads, lr_scale=lr_scale, frozen=frozen)
            mixture.check_params_finite()
        except (NonFiniteError, np.linalg.LinAlgError) as exc:
            mixture.set_params(good)
            stopped = stop_message(step, exc)
            print(f"pinvi fit: {stopped}", file=out)
            break
        evaluations += info["evaluations"]
        temperature = getattr(target, "temperature", 1.0)
        elapsed = time.perf_counter() - t0
        neg_elbo = record_step(history, step, info, evaluations, elapsed, temperature)
        if reseed_every and step >= uniform_steps and (step + 1) % reseed_every == 0 and step + 1 < steps:
            _reseed(mixture, opt, info, reseed_threshold, rng)
        if callback is not None:
            callback(step, mixture, info)
        if output.end_step(step, neg_elbo, info["entropy"], temperature, evaluations, elapsed, mixture, opt, rng,
                           history):
            stopped = output.budget_message(step)
            step += 1
            break
    else:
        step = steps
    elapsed = time.perf_counter() - t0
    output.finish(step, mixture, opt, rng, history, evaluations, elapsed)
    return FitResult(mixture, history, opt, step, evaluations, elapsed, stopped, info)
