"""Task parameters y of a conditional target p̃(x | y): distributions p(y) to train over, and a target at fixed y.

* Samplers `sampler(n, rng) -> (n, dy)`: `BoxSampler` (uniform in a box), `ShellSampler` (uniform in a spherical
  shell), `DatasetSampler` (rows of a data set), or any function; `normalisation_of(sampler)` gives the shift and
  scale a conditional model normalises y with; `draw_tasks` draws and checks.
* `FixedTask(target, y)`: p̃(x | y) at one y (or one y per row) as an ordinary target.
"""

import numpy as np

from pinvi.errors import check_finite

__all__ = ["BoxSampler", "ShellSampler", "DatasetSampler", "normalisation_of", "draw_tasks", "FixedTask",
           "check_task_target"]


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
    Y (N, dy), p̃(x_n | y_n) for batches of exactly N rows (one task per row: `pinvi.inference.conditional_seeding`)."""

    def __init__(self, target, y):
        check_task_target(target)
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
        """Bind y for a batch of n rows, for code that calls the terms' experts directly (`pinvi.inference.seeding`)."""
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


def check_task_target(target):
    for name in ("dim", "task_dim", "log_prob", "log_prob_and_grad"):
        if getattr(target, name, None) is None:
            raise ValueError(f"a conditional target must have a {name!r} member (dim, task_dim, log_prob(X, y=), "
                             f"log_prob_and_grad(X, y=)); {type(target).__name__} has not")
