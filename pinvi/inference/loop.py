"""The inference loop: one loop for every objective × update rule × hooks.

    result = run(ELBO(target), mixture, WhitenedAdam(samples=10), Budget(steps=500),
                 hooks=[WeightFreeze(0.2), TemperatureSchedule(0.3)], seed=0)

Each step: the fraction of the budget spent (steps and/or evaluations) sets the step-size multiplier (a cosine
from 1 to `decay`, `pinvi.inference.hooks.cosine`); the hooks' `before_step` run (temperature, weight freeze,
splits), the rule takes its step (`pinvi.inference.rules`), the hooks' `after_step` run (re-seeding, factor
repair); one history row is written. Around the steps, in this one place:

* **History** (`HISTORY_KEYS`, one row per completed step, step numbers counted from 1 as in the progress
  lines): −ELBO of the untempered target (the in-loop estimate from the step's samples), entropy, E_q log p̃,
  evaluations (the start's included), seconds (the start's included), temperature, step-size multiplier,
  components, components changed by the hooks.
* **Budget** (`Budget`): steps, target evaluations (a step that would exceed them is not taken) and/or
  wall-clock seconds (a normal end, checked after each step).
* **Progress**: one line every `progress_every` seconds and at the end, to `out` (default stderr).
* **Non-finite numbers**: a NaN or infinity in a step (or a singular factor) stops the run cleanly: the model of
  the last good step is kept, `stopped` says in which step and where it came from, `status` is "non-finite",
  and the results are returned (and checkpointed) as they are.
* **Temperature**: the target's temperature is restored when the run ends, however it ends.
* **After the run**: when the budget is spent (not after a time budget or a non-finite stop) every hook's
  `after_run` runs once (e.g. `FinalSplit`); its state is checkpointed, so a resumed finished run does not repeat it.
* **Checkpoints** (`checkpoint=path`, every `checkpoint_every` steps, at the end, and on Ctrl-C): the model's
  exact parameters, the rule's and hooks' state, the random state, the history and the counters, written
  atomically; `resume=True` continues from it bit-identically, after checking that it belongs to this run
  (`signature`: problem, family, K, seed, budget, rule settings — a mismatch names the differing entries).
"""

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pinvi.distributions.io import model_from_state, model_state
from pinvi.errors import NonFiniteError
from pinvi.files import CheckpointError, atomic_write, read_checkpoint_file, write_checkpoint
from pinvi.inference.hooks import step_schedule
from pinvi.inference.rules import StepContext

__all__ = ["Budget", "Result", "run", "HISTORY_KEYS", "CheckpointError", "read_checkpoint", "CHECKPOINT_FORMAT"]

HISTORY_KEYS = ("step", "neg_elbo", "entropy", "expected_log_p", "evaluations", "seconds", "temperature",
                "lr_scale", "components", "changed")
CHECKPOINT_FORMAT = "pinvi-checkpoint/2"


def _positive_int_or_none(name, v):
    if v is None:
        return None
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return int(v)


@dataclass
class Budget:
    """How long a run may go: optimiser steps, target evaluations of the loop itself (the start's not included)
    and wall-clock seconds; at least steps or evaluations. The schedules run over the fraction of steps or
    evaluations spent (the larger of the two when both are given)."""

    steps: int = None
    evaluations: int = None
    seconds: float = None

    def __post_init__(self):
        self.steps = _positive_int_or_none("the budget's steps", self.steps)
        self.evaluations = _positive_int_or_none("the budget's evaluations", self.evaluations)
        if self.seconds is not None:
            s = self.seconds
            if isinstance(s, bool) or not isinstance(s, (int, float, np.floating)) or not np.isfinite(s) or s <= 0:
                raise ValueError(f"the time budget must be a positive number of seconds, got {s!r}")
            self.seconds = float(s)
        if self.steps is None and self.evaluations is None:
            raise ValueError("a budget needs steps or evaluations")

    def fraction(self, step, evaluations):
        f = 0.0
        if self.steps:
            f = max(f, step / self.steps)
        if self.evaluations:
            f = max(f, evaluations / self.evaluations)
        return min(f, 1.0)

    def as_dict(self):
        return {"steps": self.steps, "evaluations": self.evaluations}


@dataclass
class Result:
    """What a run returns: the fitted model (updated in place), its history, how it ended, and the totals
    (evaluations and seconds include the start's). `metrics` is filled by `pinvi.solve`."""

    model: object
    history: dict
    steps: int
    evaluations: int
    seconds: float
    stopped: str = None
    status: str = "completed"
    start_evaluations: int = 0
    start_seconds: float = 0.0
    settings: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)

    @property
    def mixture(self):
        """The fitted model (the same object as `model`)."""
        return self.model

    def save_history(self, path):
        """Write the history as CSV (one row per step, header HISTORY_KEYS), atomically."""
        keys = list(self.history)
        rows = np.column_stack([np.asarray(self.history[k], float) for k in keys]) if self.history["step"] else \
            np.zeros((0, len(keys)))

        def write(tmp):
            np.savetxt(tmp, rows, delimiter=",", header=",".join(keys), comments="", fmt="%.10g")
        atomic_write(path, write, suffix=".csv")


def _progress_line(label, step, planned, neg_elbo, entropy, temperature, K, evaluations, elapsed, rate):
    return (f"{label} step {step:6d}/{planned}  -ELBO {neg_elbo:12.4f}  entropy {entropy:9.3f}  T {temperature:6.3g}  "
            f"K {K:4d}  evals {evaluations:9d}  {elapsed:7.1f} s  {rate:6.1f} steps/s")


def _snapshot(model):
    return {k: v.copy() for k, v in model.params.items()}


def _write_checkpoint(path, signature, model, rule, hooks, rng, history, step, evaluations, seconds,
                      start_evaluations, start_seconds):
    fields = model_state(model, "model/")
    fields.update({f"rule/{k}": v for k, v in rule.state_dict().items()})
    for i, h in enumerate(hooks):
        fields.update({f"hook{i}/{k}": v for k, v in h.state_dict().items()})
    write_checkpoint(path, CHECKPOINT_FORMAT, signature, rng,
                     [step, evaluations, seconds, start_evaluations, start_seconds], history, fields)


def read_checkpoint(path, signature=None):
    """The checkpoint at `path` as a dict (model, rule, hooks, history, rng_state, progress, signature); checks
    its format and, if `signature` is given, that it belongs to the same run (CheckpointError otherwise)."""
    data, stored, history, rng_state, progress = read_checkpoint_file(path, CHECKPOINT_FORMAT, signature)
    where = f"checkpoint {str(path)!r}"
    model = model_from_state(data, where, "model/")
    return {"model": model, "signature": stored, "rule": {k[5:]: v for k, v in data.items() if k.startswith("rule/")},
            "hooks": data, "history": history, "rng_state": rng_state, "progress": progress}


def _restore(state, model, rule, hooks, rng, path):
    saved = state["model"]
    if saved.family != model.family:
        raise CheckpointError(f"cannot resume: checkpoint {str(path)!r} holds a {saved.family} model, this run fits "
                              f"a {model.family} one")
    if saved.dim != model.dim:
        raise CheckpointError(f"cannot resume: checkpoint {str(path)!r} holds a model of dimension {saved.dim}, "
                              f"this run's is {model.dim}")
    model.replace_params(saved.params)
    try:
        rule.load_state_dict(state["rule"])
        for i, h in enumerate(hooks):
            h.load_state_dict({k[len(f"hook{i}/"):]: v for k, v in state["hooks"].items()
                               if k.startswith(f"hook{i}/")})
        rng.bit_generator.state = state["rng_state"]
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(f"cannot resume: checkpoint {str(path)!r} does not fit this run's update rule: "
                              f"{exc}") from None
    history = state["history"]
    if sorted(history) != sorted(HISTORY_KEYS):
        raise CheckpointError(f"cannot resume: checkpoint {str(path)!r} has history columns {sorted(history)}")
    step, evaluations, seconds, start_evaluations, start_seconds = state["progress"]
    return history, int(step), int(evaluations), float(seconds), int(start_evaluations), float(start_seconds)


def run(objective, model, rule, budget, *, hooks=(), decay=0.1, seed=0, progress=True, progress_every=5.0,
        out=None, checkpoint=None, checkpoint_every=200, resume=False, signature=None, start_evaluations=0,
        start_seconds=0.0, label="pinvi"):
    """Fit `model` (updated in place) to `objective` with `rule` within `budget`; return a `Result`.

    hooks: `pinvi.inference.hooks` objects; decay: the step-size multiplier's schedule (`hooks.step_schedule`: a
    final multiplier for a cosine, a dict for a geometric one, None: constant, or a callable fraction -> scale); seed: the run's randomness (an int, or a sequence of ints); progress: print progress lines (to
    `out`) every `progress_every` seconds; checkpoint / checkpoint_every / resume / signature: see the module
    docstring; start_evaluations, start_seconds: what the start cost (counted in the totals); label: the prefix
    of the progress lines.
    """
    if not isinstance(budget, Budget):
        raise ValueError(f"budget must be a pinvi.inference.loop.Budget, got {type(budget).__name__}")
    schedule = decay if callable(decay) else step_schedule(decay)
    checkpoint_every = _positive_int_or_none("checkpoint_every", checkpoint_every)
    out = out or sys.stderr
    hooks = list(hooks)
    rng = np.random.default_rng(seed)
    rule.prepare(model, objective)
    history = {k: [] for k in HISTORY_KEYS}
    step, evals_fit, seconds_before = 0, 0, 0.0
    start_evaluations, start_seconds = int(start_evaluations), float(start_seconds)
    signature = dict(signature or {})
    if checkpoint is not None and resume and Path(checkpoint).exists():
        state = read_checkpoint(checkpoint, signature)
        history, step, evals_fit, seconds_before, start_evaluations, start_seconds = _restore(
            state, model, rule, hooks, rng, checkpoint)
    first = step
    T_before = objective.temperature
    t0 = time.perf_counter() - seconds_before
    last_print = time.perf_counter()
    stopped, status = None, "completed"

    def total_seconds():
        return start_seconds + time.perf_counter() - t0

    def save():
        if checkpoint is not None:
            _write_checkpoint(checkpoint, signature, model, rule, hooks, rng, history, step, evals_fit,
                              time.perf_counter() - t0, start_evaluations, start_seconds)

    def planned(per_step):
        if budget.steps is not None:
            return budget.steps
        return step + max(0, (budget.evaluations - evals_fit) // max(per_step, 1))

    try:
        while True:
            per_step = rule.evaluations_per_step(model, objective)
            if budget.steps is not None and step >= budget.steps:
                break
            if budget.evaluations is not None and evals_fit + per_step > budget.evaluations:
                break
            fraction = budget.fraction(step, evals_fit)
            ctx = StepContext(step=step, fraction=fraction, rng=rng, lr_scale=float(schedule(fraction)))
            good = _snapshot(model)
            try:
                changed = sum(int(h.before_step(ctx, model, objective, rule) or 0) for h in hooks)
                info = rule.step(model, objective, ctx)
                changed += sum(int(h.after_step(ctx, model, objective, rule, info) or 0) for h in hooks)
                model.factors()                         # the new model must be usable: its factors invertible
            except (NonFiniteError, np.linalg.LinAlgError) as exc:
                model.replace_params(good)
                kind = "" if isinstance(exc, NonFiniteError) else "a factor became singular: "
                stopped = (f"stopped in step {step + 1}: {kind}{exc}; the model after step {step} is kept")
                status = "non-finite"
                print(f"{label}: {stopped}", file=out, flush=True)
                break
            evals_fit += int(info["evaluations"])
            T = objective.temperature
            neg_elbo = -info["entropy"] - T * info["expected_log_p"]
            step += 1
            elapsed = total_seconds()
            row = (step, neg_elbo, info["entropy"], T * info["expected_log_p"], start_evaluations + evals_fit,
                   elapsed, T, ctx.lr_scale, model.n_components, changed)
            for k, v in zip(HISTORY_KEYS, row):
                history[k].append(v)
            done = (budget.steps is not None and step >= budget.steps) or (
                budget.evaluations is not None and
                evals_fit + rule.evaluations_per_step(model, objective) > budget.evaluations)
            over = budget.seconds is not None and elapsed - start_seconds >= budget.seconds and not done
            now = time.perf_counter()
            if progress and (now - last_print >= progress_every or done or over):
                last_print = now
                rate = (step - first) / max(now - t0 - seconds_before, 1e-9)
                print(_progress_line(label, step, planned(per_step), neg_elbo, info["entropy"], T, model.n_components,
                                     start_evaluations + evals_fit, elapsed, rate), file=out, flush=True)
            if checkpoint is not None and step % checkpoint_every == 0:
                save()
            if over:
                stopped = f"time budget of {budget.seconds:g} s reached after step {step}"
                status = "time budget"
                break
        if status == "completed":
            for h in hooks:                                   # e.g. the final splits (no target evaluation)
                h.after_run(model, objective, rule)
    except KeyboardInterrupt:
        save()
        raise
    finally:
        objective.temperature = T_before
    save()
    return Result(model, history, step, start_evaluations + evals_fit, total_seconds(), stopped, status,
                  start_evaluations, start_seconds, {"rule": rule.settings(), "budget": budget.as_dict(),
                                                     "hooks": {k: v for h in hooks for k, v in h.settings().items()},
                                                     "decay": None if callable(decay) else decay})
