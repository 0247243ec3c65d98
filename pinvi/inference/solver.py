"""`solve`: the one call that fits the best mixture pinvi knows for a problem.

    from pinvi import solve
    from pinvi.problems import make_problem
    result = solve(make_problem("talos34"), seed=0)          # the problem's tested recipe
    result.model, result.history, result.metrics             # the mixture, its history, its figures

A benchmark problem carries its recipe (`problem.recipe`, see `pinvi.problems`); any other target gets
`pinvi.inference.recipes.auto_recipe`. Every setting of the recipe can be overridden by keyword (components,
family, budget, temperature, steps, samples, lr, start, rule, ...: `Recipe.override`); `recipe=` replaces it.
"""

import sys
import time
from pathlib import Path

import numpy as np

from pinvi.errors import NonFiniteError
from pinvi.inference.loop import Budget, read_checkpoint, run
from pinvi.inference.objectives import ELBO, ConditionalELBO, neg_elbo
from pinvi.inference.recipes import Recipe, auto_recipe

__all__ = ["solve", "plan", "as_problem", "TargetProblem", "check_seed"]


def check_seed(seed):
    """A seed: a non-negative int (or a sequence of them); ValueError otherwise."""
    seeds = seed if isinstance(seed, (list, tuple)) else [seed]
    for s in seeds:
        if isinstance(s, (bool, np.bool_)) or not isinstance(s, (int, np.integer)) or s < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return seed


class TargetProblem:
    """A bare target as a problem: its box (`bounds`, or the robot's joint box with the free-flyer base over
    ±base/2), no success checks, no figures beyond the −ELBO."""

    def __init__(self, target, bounds=None, name=None, base=0.4):
        for member in ("dim", "log_prob", "log_prob_and_grad"):
            if not hasattr(target, member):
                raise ValueError(f"solve needs a problem (pinvi.problems) or a target with dim, log_prob and "
                                 f"log_prob_and_grad; {type(target).__name__} has no {member!r}")
        self.target, self.name = target, name or getattr(target, "name", "target")
        self.robot = getattr(target, "robot", None)
        self.checks = {}
        self.info = {}
        D = int(target.dim)
        if bounds is not None:
            lo, hi = (np.broadcast_to(np.asarray(b, float), (D,)).copy() for b in bounds)
        elif self.robot is not None:
            lo, hi = self.robot.lower.copy(), self.robot.upper.copy()
            free = ~np.isfinite(lo) | ~np.isfinite(hi)
            lo[free], hi[free] = -0.5 * base, 0.5 * base
        else:
            lo = hi = None
        if lo is not None and not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
            raise ValueError("bounds must be finite (lower, upper) with upper > lower")
        self.lower, self.upper = lo, hi

    @property
    def dim(self):
        return int(self.target.dim)

    def success(self, X):
        return np.ones(len(X), bool), {}


def as_problem(problem, bounds=None):
    """A problem as it is, or a bare target wrapped as a `TargetProblem`."""
    if not hasattr(problem, "target"):
        return TargetProblem(problem, bounds)
    if bounds is not None:
        raise ValueError("bounds are for a bare target; a problem has its own box")
    return problem


def plan(problem, *, components=None, family=None, budget=None, temperature=None, recipe=None, **settings):
    """The recipe `solve` will run for `problem` with these overrides, checked before anything is computed: unknown
    settings, step-size keys that the model has not, or a rule that does not fit the model raise ValueError."""
    from pinvi.distributions import FAMILIES
    recipe = recipe if recipe is not None else getattr(problem, "recipe", None)
    if recipe is None:
        recipe = auto_recipe(problem)
    if not isinstance(recipe, Recipe):
        raise ValueError(f"recipe must be a pinvi.inference.recipes.Recipe, got {type(recipe).__name__}")
    if components is not None:
        recipe = recipe.for_components(components)
    recipe = recipe.for_temperature(temperature if temperature is not None else recipe.temperature)
    if isinstance(budget, Budget):
        settings.update(steps=budget.steps, evaluations=budget.evaluations, seconds=budget.seconds)
    elif budget is not None:
        settings["evaluations"] = budget
    recipe = recipe.override(family=family, temperature=temperature, **settings)
    objective = _objective(problem, recipe)
    D = int(problem.target.dim)
    if objective.conditional:
        if recipe.family != "conditional_gaussian":
            raise ValueError(f"a conditional problem fits a conditional_gaussian model, not {recipe.family!r}")
        probe = FAMILIES["conditional_gaussian"](np.zeros((1, D)), task_dim=int(problem.target.task_dim))
    else:
        if recipe.family == "conditional_gaussian":
            raise ValueError("a conditional_gaussian model needs a conditional problem (a target with a task "
                             "parameter and a task sampler)")
        probe = FAMILIES[recipe.family](np.zeros((1, D)))
    recipe.rule.prepare(probe, objective)                     # unknown step sizes, unsuitable rules: now
    return recipe


def _objective(problem, recipe):
    if getattr(problem.target, "task_dim", None) is not None and hasattr(problem, "sampler"):
        if recipe.spread_bonus:
            raise ValueError("the spread bonus is for unconditional mixtures")
        return ConditionalELBO(problem.target, problem.sampler, recipe.tasks or 8)
    return ELBO(problem.target, spread_bonus=recipe.spread_bonus, spread_index=recipe.joints(problem))


def _default_metrics(problem, model, seed, n=10000):
    ne = neg_elbo(model, problem.target, n=n, rng=np.random.default_rng([int(np.sum(seed)), 1]))
    return {"neg_elbo": ne.value, "neg_elbo_stderr": ne.stderr, "entropy": ne.entropy, "n_eval": n}


def solve(problem, *, components=None, family=None, budget=None, temperature=None, seed=0, recipe=None,
          bounds=None, progress=True, out=None, checkpoint=None, resume=False, evaluate=True, **settings):
    """Fit a mixture (a mixture of experts for a conditional problem) to `problem`; return a
    `pinvi.inference.loop.Result` with `model`, `history`, `metrics` (the problem's figures from fresh samples)
    and `settings` (the recipe as run).

    problem: a `pinvi.problems` problem, or a target (dim, log_prob, log_prob_and_grad; `bounds` = (lower,
    upper) gives its box); components, family, temperature: the usual overrides; budget: target evaluations of
    the whole fit (the start's included), or a `Budget`; seed: the run's seed; recipe: a `Recipe` instead of the
    problem's; settings: any other recipe setting (`Recipe.override`), e.g. steps=, samples=, lr=, seconds= (a
    wall-clock budget), start=, rule=; progress / out: progress lines (stderr); checkpoint / resume: an .npz
    checkpoint path and whether to continue from it (it must belong to the same run); evaluate: compute the
    figures at the end (−ELBO from 10 000 fresh samples and the problem's own checks).
    """
    check_seed(seed)
    out = out or sys.stderr
    problem = as_problem(problem, bounds)
    recipe = plan(problem, components=components, family=family, budget=budget, temperature=temperature,
                  recipe=recipe, **settings)
    name = getattr(problem, "name", "target")
    objective = _objective(problem, recipe)
    signature = {"problem": name, "seed": seed, **recipe.describe()}
    label = f"pinvi {name}"
    if progress:
        print(f"{label}: {recipe.summary()}, seed {seed}", file=out, flush=True)
    t0 = time.perf_counter()
    if checkpoint is not None and resume and Path(checkpoint).exists():
        state = read_checkpoint(checkpoint, signature)
        model = state["model"]
        start_evaluations, start_seconds = int(state["progress"][3]), float(state["progress"][4])
        if progress:
            print(f"{label}: resuming from {checkpoint} after step {int(state['progress'][0])}", file=out, flush=True)
    else:
        model, start_evaluations = recipe.start.build(problem, recipe.components, recipe.family, seed)
        start_seconds = time.perf_counter() - t0
        if progress:
            print(f"{label}: {recipe.start.name} start, {start_evaluations} evaluations, {start_seconds:.1f} s",
                  file=out, flush=True)
    evaluations = None
    if recipe.evaluations is not None:
        evaluations = recipe.evaluations - start_evaluations
        if evaluations < 1:
            raise ValueError(f"the budget of {recipe.evaluations} evaluations is spent by the start "
                             f"({start_evaluations}); give a larger budget")
    seconds = None if recipe.seconds is None else max(recipe.seconds - start_seconds, 1e-3)
    loop_budget = Budget(steps=recipe.steps, evaluations=evaluations, seconds=seconds)
    result = run(objective, model, recipe.rule, loop_budget, hooks=recipe.hooks(problem), decay=recipe.decay, seed=seed,
                 progress=progress, out=out, checkpoint=checkpoint, resume=resume, signature=signature,
                 start_evaluations=start_evaluations, start_seconds=start_seconds, label=label)
    result.settings.update(problem=name, seed=seed, recipe=recipe.describe(), note=recipe.note)
    result.recipe = recipe
    if evaluate:
        t = time.perf_counter()
        try:
            if hasattr(problem, "evaluate"):
                result.metrics = problem.evaluate(model, seed=seed)
            else:
                result.metrics = _default_metrics(problem, model, seed)
        except NonFiniteError as exc:
            result.metrics = {"error": f"the figures could not be computed: {exc}"}
        result.metrics["evaluation_seconds"] = time.perf_counter() - t
    return result
