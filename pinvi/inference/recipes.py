"""Recipes: everything that decides how a problem is fitted — the start, the update rule, the schedule, the
budget — as one overridable object. Each benchmark problem carries its tested recipe (`problem.recipe`); any
other target gets `auto_recipe`.

    Recipe(components=50, family="gaussian", start=SeededStart(), rule=WhitenedAdam(samples=10),
           steps=600, temperature=1.0, decay=0.1, weight_freeze=1.0)

Starts (`build(problem, K, family, seed) -> (model, evaluations)`):
* `BoxStart` — Sobol means in the problem's box, isotropic factors, optionally climbed (`pinvi.inference.starts`);
* `EMStart` — EM on p̃ at 2¹⁶ Sobol points (D ≲ 3);
* `ClimbedStart` — climbed normal starts with a quota per cluster (sharp multimodal targets: planar4);
* `SeededStart` — projected Sobol starts with Laplace covariances (robot targets; `pinvi.inference.seeding`);
* `ConditionalSeededStart`, `ConditionalBoxStart` — the same for a mixture of experts q(x | y);
* `GivenStart(model)` — a model of your own (copied).

Budget: `steps` and/or `evaluations` (target evaluations of the whole fit, the start's included) and
`seconds`. `sizes` maps a number of components to the settings tested for it (e.g. panda7: K = 1, 10, 100);
the entry with the largest K not above the requested one applies (the smallest entry below it).
`temperatures` maps a temperature to the settings tested up to it (e.g. talos34 at T ≤ 0.5: a short budget).

`recipe.override(**settings)` returns a new recipe: recipe fields by name (components, family, steps,
evaluations, seconds, temperature, decay, weight_freeze, reseed_every, reseed_threshold, splits,
split_offset, max_condition, tasks, start, rule), the rule's options (samples, lr, score, beta, ...: see
`pinvi.inference.rules`) and the start's options (n_candidates, iters, ...) — an unknown name is an error that
lists the valid ones. `start` and `rule` also take names ("box", "em", "climbed", "seeded"; "adam",
"whitened", "iblr").
"""

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from pinvi.inference import seeding, starts
from pinvi.inference.hooks import (FactorRepair, FinalSplit, Reseed, Split, TemperatureSchedule, WeightFreeze, anneal,
                                   constant, step_schedule)
from pinvi.inference.rules import IBLR, RULES, Adam, UpdateRule, WhitenedAdam

__all__ = ["Recipe", "Start", "BoxStart", "EMStart", "ClimbedStart", "SeededStart", "ConditionalSeededStart",
           "ConditionalBoxStart", "GivenStart", "STARTS", "auto_recipe", "anneal", "constant"]


def _resolve_seeding(problem, options):
    """The seeding options of `seed_mixture` / `seed_conditional` from a start's options: `base_box` (lower,
    upper) of the free-flyer base coordinates becomes a start box (the problem's box elsewhere), and
    `joint_prior_scale` {name prefix: scale} sets the pull towards the start of the joints whose tangent names
    start with the prefix (the rest keep `prior_scale`)."""
    options = dict(options)
    base_box = options.pop("base_box", None)
    by_prefix = options.pop("joint_prior_scale", None)
    robot = problem.robot
    if base_box is not None:
        if options.get("start_box") is not None:
            raise ValueError("give base_box or start_box, not both")
        lo, hi = (np.array(b, float) for b in _box(problem))
        base = np.setdiff1d(np.arange(problem.dim), robot.actuated)
        blo, bhi = (np.broadcast_to(np.asarray(b, float), (len(base),)) for b in base_box)
        lo[base], hi[base] = blo, bhi
        options["start_box"] = (lo, hi)
    if by_prefix:
        ps = np.broadcast_to(np.asarray(options.get("prior_scale", 0.3), float), (problem.dim,)).copy()
        for prefix, value in by_prefix.items():
            idx = [robot.tangent_index(n) for n in robot.tangent_names if n.startswith(prefix)]
            if not idx:
                raise ValueError(f"joint_prior_scale: no joint of {robot.name} starts with {prefix!r}")
            ps[idx] = float(value)
        options["prior_scale"] = ps
    return options


# ------------------------------------------------------------------------------------------ starts
class Start:
    """Base class of the start specifications (dataclasses: their fields are the options)."""

    name = ""
    conditional = False

    def build(self, problem, n_components, family, seed):
        raise NotImplementedError

    def options(self):
        return dataclasses.asdict(self)

    def replace(self, **changes):
        unknown = sorted(set(changes) - set(self.options()))
        if unknown:
            raise ValueError(f"unknown option(s) {unknown} of the {self.name} start; its options are "
                             f"{sorted(self.options())}")
        return dataclasses.replace(self, **changes)

    def describe(self):
        return {"start": self.name, **{k: _plain(v) for k, v in self.options().items()}}


def _plain(v):
    """A JSON-able version of a setting (arrays as lists)."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def _box(problem):
    lo, hi = getattr(problem, "lower", None), getattr(problem, "upper", None)
    if lo is None or hi is None:
        raise ValueError("this start needs a finite box (the problem's lower and upper)")
    return np.asarray(lo, float), np.asarray(hi, float)


@dataclass
class BoxStart(Start):
    """K Sobol means in the box, factors scale · width, optionally climbed by `climb_steps` Adam steps."""
    scale: float = 0.1
    climb_steps: int = 0
    climb_lr: float = 0.05
    name = "box"

    def build(self, problem, n_components, family, seed):
        lo, hi = _box(problem)
        return starts.box_mixture(problem.target, lo, hi, n_components, family, seed=seed, scale=self.scale,
                                  climb_steps=self.climb_steps, lr=self.climb_lr)


@dataclass
class EMStart(Start):
    """EM on p̃ at n_points Sobol points of the box (low-dimensional problems)."""
    n_points: int = 2 ** 16
    name = "em"

    def build(self, problem, n_components, family, seed):
        lo, hi = _box(problem)
        return starts.em_mixture(problem.target, lo, hi, n_components, family, seed=seed, n_points=self.n_points)


@dataclass
class ClimbedStart(Start):
    """Climbed quasi-random normal starts (mean, std; default the box's centre and a sixth of its width)."""
    starts: int = 1024
    climb_steps: int = 150
    lr: float = 0.03
    lr_final: float = 3e-4
    std: object = None
    mean: object = None
    s0: float = 1e-3
    good_within: float = 12.0
    cluster_distance: float = 0.8
    per_cluster: int = 4
    name = "climbed"

    def build(self, problem, n_components, family, seed):
        if family != "gaussian":
            raise ValueError("the climbed start builds Gaussian mixtures (family 'gaussian')")
        if self.std is None:
            lo, hi = _box(problem)
            std, mean = (hi - lo) / 6.0, 0.5 * (lo + hi)
        else:
            std = np.asarray(self.std, float)
            mean = np.zeros(std.size) if self.mean is None else np.asarray(self.mean, float)
        return starts.climbed_mixture(problem.target, n_components, std, seed=seed, mean=mean, starts=self.starts,
                                      climb_steps=self.climb_steps, lr=self.lr, lr_final=self.lr_final, s0=self.s0,
                                      good_within=self.good_within, cluster_distance=self.cluster_distance,
                                      per_cluster=self.per_cluster)


@dataclass
class SeededStart(Start):
    """Projected Sobol starts with Laplace covariances (`pinvi.inference.seeding.seed_mixture`)."""
    n_candidates: int = None
    iters: int = 10
    start_box: object = None
    shrink: float = 1.0
    base_width: float = 0.4
    prior_scale: object = 0.3
    cov_scale: float = 0.25
    cov_factor: float = 0.5
    edge_z: float = 3.0
    edge_margin: float = 0.1
    base_box: object = None
    joint_prior_scale: dict = None
    alternatives: bool = False
    name = "seeded"

    def build(self, problem, n_components, family, seed):
        return seeding.seed_mixture(problem, n_components, family, seed=seed,
                                    **_resolve_seeding(problem, self.options()))


@dataclass
class ConditionalSeededStart(SeededStart):
    """Projected anchors with their linear response to y and local gates (`seeding.seed_conditional`); the
    seeding options of `SeededStart` (but `alternatives`) and the gates'."""
    gate: str = "softmax"
    gate_width: float = 0.5
    name = "seeded"
    conditional = True

    def build(self, problem, n_components, family, seed):
        if family not in (None, "gaussian", "conditional_gaussian"):
            raise ValueError(f"a conditional model has Gaussian components, not {family!r}")
        if self.alternatives:
            raise ValueError("alternatives are for unconditional starts")
        options = {k: v for k, v in self.options().items() if k != "alternatives"}
        return seeding.seed_conditional(problem, n_components, seed=seed, **_resolve_seeding(problem, options))


@dataclass
class ConditionalBoxStart(Start):
    """Offsets at Sobol points of the box, zero slopes, uniform gates (`starts.conditional_box_mixture`)."""
    scale: float = 0.1
    gate: str = "softmax"
    name = "box"
    conditional = True

    def build(self, problem, n_components, family, seed):
        lo, hi = _box(problem)
        return starts.conditional_box_mixture(lo, hi, n_components, problem.sampler, seed=seed, scale=self.scale,
                                              gate=self.gate, dy=problem.target.task_dim), 0


@dataclass
class GivenStart(Start):
    """A model of your own (copied; its K and family are the fit's), and the target evaluations it cost."""
    model: object = None
    evaluations: int = 0
    name = "given"

    def build(self, problem, n_components, family, seed):
        if self.model is None:
            raise ValueError("GivenStart needs a model")
        return self.model.copy(), int(self.evaluations)

    def describe(self):
        m = self.model
        return {"start": "given", "family": getattr(m, "family", None), "components": getattr(m, "n_components", None)}


STARTS = {"box": BoxStart, "em": EMStart, "climbed": ClimbedStart, "seeded": SeededStart}
CONDITIONAL_STARTS = {"box": ConditionalBoxStart, "seeded": ConditionalSeededStart}


# ------------------------------------------------------------------------------------------ recipes
@dataclass
class Recipe:
    """How a problem is fitted (see the module docstring). `note` says where the settings come from."""

    components: int = 20
    family: str = "gaussian"
    start: Start = field(default_factory=BoxStart)
    rule: UpdateRule = field(default_factory=Adam)
    steps: int = None
    evaluations: int = None
    seconds: float = None
    temperature: object = 1.0
    temper: float = 1.0
    decay: object = 0.1
    weight_freeze: float = 0.2
    reseed_every: int = 0
    reseed_threshold: float = 1e-3
    splits: tuple = ()
    split_offset: float = 0.6
    max_condition: float = None
    spread_bonus: float = 0.0
    spread_joints: bool = True
    final_splits: int = 0
    final_split_offset: float = 1.15
    final_split_shrink: float = 0.67
    tasks: int = None
    sizes: dict = field(default_factory=dict)
    temperatures: dict = field(default_factory=dict)
    note: str = ""

    RECIPE_FIELDS = ("components", "family", "start", "rule", "steps", "evaluations", "seconds", "temperature",
                     "temper", "decay", "weight_freeze", "reseed_every", "reseed_threshold", "splits", "split_offset",
                     "max_condition", "spread_bonus", "spread_joints", "final_splits", "final_split_offset",
                     "final_split_shrink", "tasks")

    def __post_init__(self):
        self.validate()

    def validate(self):
        K = self.components
        if isinstance(K, (bool, np.bool_)) or not isinstance(K, (int, np.integer)) or K < 1:
            raise ValueError(f"components must be a positive integer, got {K!r}")
        if self.family not in ("gaussian", "banana", "conditional_gaussian"):
            raise ValueError(f"family must be 'gaussian' or 'banana', got {self.family!r}")
        for name in ("steps", "evaluations"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < 1):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.steps is None and self.evaluations is None:
            raise ValueError("a recipe needs a budget: steps or evaluations")
        s = self.seconds
        if s is not None and (isinstance(s, bool) or not isinstance(s, (int, float)) or not np.isfinite(s) or s <= 0):
            raise ValueError(f"the time budget (seconds) must be a positive number, got {s!r}")
        T = self.temperature
        if not callable(T) and (isinstance(T, bool) or not isinstance(T, (int, float, np.floating))
                                or not np.isfinite(T) or T <= 0):
            raise ValueError(f"the temperature must be a positive number (or a schedule), got {T!r}")
        step_schedule(self.decay)                           # None, a final multiplier, or a dict: checked there
        if not (isinstance(self.temper, (int, float)) and 0 < self.temper <= 1):
            raise ValueError(f"temper (the fit's temperature factor) must be in (0, 1], got {self.temper!r}")
        if not (isinstance(self.spread_bonus, (int, float)) and np.isfinite(self.spread_bonus)
                and self.spread_bonus >= 0):
            raise ValueError(f"spread_bonus must be a non-negative number, got {self.spread_bonus!r}")
        if not (isinstance(self.weight_freeze, (int, float)) and 0 <= self.weight_freeze <= 1):
            raise ValueError(f"weight_freeze must be a fraction in [0, 1], got {self.weight_freeze!r}")
        if not isinstance(self.start, Start):
            raise ValueError(f"start must be a pinvi.inference.recipes.Start, got {type(self.start).__name__}")
        if not isinstance(self.rule, UpdateRule):
            raise ValueError(f"rule must be a pinvi.inference.rules.UpdateRule, got {type(self.rule).__name__}")
        if self.tasks is not None and (isinstance(self.tasks, bool) or not isinstance(self.tasks, (int, np.integer))
                                       or self.tasks < 1):
            raise ValueError(f"tasks must be a positive integer, got {self.tasks!r}")
        self.splits = tuple(float(a) for a in self.splits)
        # the hooks validate their own settings
        self.hooks()

    # -------------------------------------------------------------------------------------- overrides
    def settings_names(self):
        """Every name `override` accepts."""
        return sorted(set(self.RECIPE_FIELDS) | set(self.rule.options()) | set(self.start.options()))

    def override(self, **settings):
        """A new recipe with `settings` changed (see the module docstring); None values are ignored."""
        settings = {k: v for k, v in settings.items() if v is not None}
        new = dataclasses.replace(self)
        rule_changes, start_changes = {}, {}
        if "rule" in settings:
            r = settings.pop("rule")
            if isinstance(r, str):
                if r not in RULES:
                    raise ValueError(f"unknown update rule {r!r}; rules: {', '.join(RULES)}")
                r = RULES[r]()
            new.rule = r
        if "start" in settings:
            s = settings.pop("start")
            if isinstance(s, str):
                table = CONDITIONAL_STARTS if self.start.conditional else STARTS
                if s not in table:
                    raise ValueError(f"unknown start {s!r}; starts: {', '.join(table)}")
                s = table[s]()
            new.start = s
        if "evaluations" in settings and "steps" not in settings:
            new.steps = None                       # an evaluation budget replaces the recipe's step count
        if "steps" in settings and "evaluations" not in settings:
            new.evaluations = None
        for key, value in settings.items():
            if key in self.RECIPE_FIELDS:
                setattr(new, key, value)
            elif key in new.rule.options():
                rule_changes[key] = value
            elif key in new.start.options():
                start_changes[key] = value
            else:
                raise ValueError(f"unknown setting {key!r}; the settings of this recipe are "
                                 f"{', '.join(new.settings_names())}")
        if rule_changes:
            new.rule = new.rule.replace(**rule_changes)
        if start_changes:
            new.start = new.start.replace(**start_changes)
        new.validate()
        return new

    def for_temperature(self, T):
        """The recipe with the `temperatures` entry for T applied: the entry with the smallest key ≥ T (a setting
        tested for temperatures up to that key), none if T is above every key."""
        if not self.temperatures or callable(T):
            return self
        keys = sorted(k for k in self.temperatures if T <= k)
        return self.override(**self.temperatures[keys[0]]) if keys else self

    def for_components(self, K):
        """The recipe with the `sizes` entry for K applied (and components = K)."""
        if not self.sizes:
            return self.override(components=K)
        keys = sorted(self.sizes)
        below = [k for k in keys if k <= K]
        entry = self.sizes[below[-1] if below else keys[0]]
        return self.override(components=K, **entry)

    # -------------------------------------------------------------------------------------- pieces
    def joints(self, problem):
        """The coordinates the spread bonus and the final splits act on: the robot's 1-DoF joints
        (`spread_joints`, a problem with a robot) or all."""
        robot = getattr(problem, "robot", None)
        return robot.actuated if self.spread_joints and robot is not None else None

    def hooks(self, problem=None):
        """The loop's hooks for this recipe (`problem`: for the joints of the final splits)."""
        T = self.temperature
        schedule = (lambda f: self.temper * T(f)) if callable(T) else constant(self.temper * T)
        hooks = [TemperatureSchedule(schedule), WeightFreeze(self.weight_freeze)]
        if self.reseed_every:
            hooks.append(Reseed(self.reseed_every, self.reseed_threshold))
        if self.splits:
            hooks.append(Split(self.splits, self.split_offset))
        if self.max_condition is not None:
            hooks.append(FactorRepair(self.max_condition))
        if self.final_splits:
            hooks.append(FinalSplit(self.final_splits, self.joints(problem), self.final_split_offset,
                                    self.final_split_shrink))
        return hooks

    def describe(self):
        """The recipe as plain data (for metrics.json, the progress header and the checkpoint signature)."""
        T = self.temperature
        return {"components": self.components, "family": self.family, **self.start.describe(),
                **{k: _plain(v) for k, v in self.rule.settings().items()}, "steps": self.steps,
                "evaluations": self.evaluations, "temperature": getattr(T, "description", T), "temper": self.temper,
                "decay": _plain(self.decay), "weight_freeze": self.weight_freeze, "reseed_every": self.reseed_every,
                "splits": list(self.splits), "max_condition": self.max_condition, "spread_bonus": self.spread_bonus,
                "final_splits": self.final_splits, "tasks": self.tasks}

    def summary(self):
        """One line: K, family, start, rule, budget."""
        budget = " + ".join(x for x in (f"{self.steps} steps" if self.steps else "",
                                        f"{self.evaluations} evaluations" if self.evaluations else "") if x)
        T = self.temperature
        extra = "".join(x for x in (f", fitted at {self.temper:g} T" if self.temper != 1 else "",
                                    f", spread bonus {self.spread_bonus:g}" if self.spread_bonus else "",
                                    f", {self.final_splits} final splits" if self.final_splits else "") if x)
        return (f"{self.family} K = {self.components}, {self.start.name} start, {self.rule.name} steps "
                f"(S = {self.rule.samples:g}), {budget}, T = {getattr(T, 'description', T)}{extra}")


def auto_recipe(problem):
    """A recipe for a target without one of its own (see `pinvi.solve`):

    * D ≤ 3 with a finite box: EM start on p̃ (2¹⁶ Sobol points), banana K = 10, Adam with S = 100, 500 steps;
    * a robot target (`pinvi.target.Target`, terms with analytic Jacobians): projected seeding with Laplace
      covariances and whitened Adam steps, K = 20, S = 10, 600 steps, weights fixed (the talos34 recipe's
      ingredients);
    * any other target: climbed quasi-random starts and natural-gradient (iBLR) steps, K = 64 split to 256, 300 k
      evaluations (the planar4 recipe's ingredients: sharp, multimodal landscapes).
    """
    target = problem.target
    D = int(target.dim)
    lo, hi = getattr(problem, "lower", None), getattr(problem, "upper", None)
    finite = lo is not None and hi is not None and np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
    if getattr(target, "task_dim", None) is not None and hasattr(problem, "sampler"):
        return Recipe(components=20, family="conditional_gaussian", start=ConditionalSeededStart(gate_width=0.6),
                      rule=WhitenedAdam(samples=2, lr={"c": 0.01, "W": 0.01, "chol_raw": 0.01}, score=0.3),
                      steps=1000, tasks=8, weight_freeze=0.2, max_condition=1e8,
                      note="automatic: a conditional robot target")
    if D <= 3 and finite:
        return Recipe(components=10, family="banana", start=EMStart(), rule=Adam(samples=100), steps=500,
                      reseed_every=50, note="automatic: a low-dimensional target (EM start)")
    if hasattr(target, "terms") and hasattr(target, "robot"):
        return Recipe(components=20, start=SeededStart(), rule=WhitenedAdam(samples=10, rewhiten_every=0,
                                                                            lr={"means": 0.01, "chol_raw": 0.05,
                                                                                "logits": 0.0}),
                      steps=600, weight_freeze=1.0, note="automatic: a robot target (projected seeding)")
    return Recipe(components=64, start=ClimbedStart(std=np.ones(D) if not finite else None),
                  rule=IBLR(samples=4.0), evaluations=300_000, decay=0.01 / 0.15, splits=(0.3, 0.6),
                  note="automatic: a general target (climbed starts, natural-gradient steps)")
