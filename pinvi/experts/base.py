"""The expert interface and the parameter machinery every expert shares.

An expert is a log-density log p(u | θ) on vectors u ∈ R^d, evaluated on a batch U of shape (N, d).
Its parameters θ are named arrays. Each has a fixed shape for one sample (e.g. a mean (d,)); it may
instead be given per sample, with a leading dimension N (e.g. a mean (N, d)), and then broadcasts
against U row by row (N must equal U's number of rows). `param_grad` returns, per name, the derivative
d log p(u_n | θ_n) / d θ_n of each sample's log-density with respect to that sample's parameter:
shape (N, *shape of one sample's parameter), whether the parameter is shared or per sample.

Parameters are read as attributes (`expert.mean`, read-only arrays) and changed by assigning them
(`expert.mean = Y`) or, several at once, with `expert.set(mean=Y, std=s)`; both validate first and
change nothing on error.
"""

from abc import ABC, abstractmethod

import numpy as np

from pinvi.errors import check_batch, check_finite

LOG_2PI = float(np.log(2.0 * np.pi))


class Param:
    """A named expert parameter: reading returns the stored array, assigning goes through `set`."""

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, obj, objtype=None):
        if obj is None:
            return self
        try:
            return obj._p[self.name]
        except KeyError:
            raise AttributeError(
                f"this {type(obj).__name__} has no parameter {self.name!r}; its parameters are {sorted(obj._p)}"
            ) from None

    def __set__(self, obj, value):
        obj.set(**{self.name: value})


class Expert(ABC):
    """The contract of an expert: parameter storage and validation, batch checks here; subclasses implement
    `log_prob`, `log_prob_and_grad` and `param_grad`, and may override `_validate` (one parameter)
    and `_check` (several parameters together)."""

    dim: int

    def __init__(self, dim):
        self.dim = int(dim)
        self._p = {}  # name -> stored read-only array
        self._shape = {}  # name -> shape of one sample's parameter
        self._n = None  # N of the per-sample parameters, None when every parameter is shared

    # -- parameters -------------------------------------------------------------------------------
    def _declare(self, name, shape):
        self._shape[name] = tuple(int(s) for s in shape)

    @property
    def params(self):
        """The named parameters param_grad differentiates (read-only arrays)."""
        return dict(self._p)

    @property
    def n_samples(self):
        """N of the per-sample parameters, or None if every parameter is shared."""
        return self._n

    def per_sample(self, name):
        """True if parameter `name` is given per sample (has a leading dimension N)."""
        return self._p[name].ndim > len(self._shape[name])

    def set(self, **params):
        """Validate and assign several parameters at once (all or nothing); return self."""
        unknown = [k for k in params if k not in self._shape]
        if unknown:
            raise KeyError(f"{type(self).__name__} has no parameter(s) {unknown}; its parameters are {sorted(self._shape)}")
        new = dict(self._p)
        for name, value in params.items():
            new[name] = self._validate(name, self._shaped(name, value))
        n = self._common_n(new)
        self._check(new)
        for a in new.values():
            a.flags.writeable = False
        self._p, self._n = new, n
        return self

    def _shaped(self, name, value):
        """`value` as a finite float copy of shape `shape` or (N, *shape)."""
        shape = self._shape[name]
        a = np.array(check_finite(name, value), dtype=float)
        if a.shape == shape or (a.ndim == len(shape) + 1 and a.shape[1:] == shape and a.shape[0] >= 1):
            return a
        want = "()" if not shape else str(shape)
        raise ValueError(f"{name} must have shape {want} or (N, {', '.join(map(str, shape))}) per sample, got {a.shape}")

    def _common_n(self, params):
        ns = {k: a.shape[0] for k, a in params.items() if a.ndim > len(self._shape[k])}
        if len(set(ns.values())) > 1:
            raise ValueError(f"per-sample parameters disagree on the number of samples N: {ns}")
        return next(iter(ns.values()), None)

    def _validate(self, name, a):
        """Check one parameter (already shaped and finite); return it."""
        return a

    def _check(self, params):
        """Check the parameters together (e.g. lower < upper)."""

    def _col(self, name, ndim=1):
        """Parameter `name` with `ndim` trailing axes added when it is per sample, to broadcast against (N, ...)."""
        a = self._p[name]
        return a.reshape(a.shape + (1,) * ndim) if self.per_sample(name) else a

    # -- evaluation ---------------------------------------------------------------------------------
    def _rows(self, U):
        """U as a finite (N, dim) array whose N matches the per-sample parameters."""
        U = check_batch("U", U, self.dim)
        if self._n is not None and U.shape[0] != self._n:
            raise ValueError(f"U has {U.shape[0]} rows but the parameters of {type(self).__name__} are given per sample for N = {self._n}")
        return U

    def log_prob(self, U) -> np.ndarray:
        """log p(u_n) for each row of U: (N,)."""
        return self.log_prob_and_grad(U)[0]

    @abstractmethod
    def log_prob_and_grad(self, U) -> tuple:
        """(log p(u_n), d log p / d u_n): ((N,), (N, dim))."""

    @abstractmethod
    def param_grad(self, U) -> dict:
        """{name: d log p(u_n) / d θ_n, shape (N, *shape of one sample's θ)} for every parameter."""

    def __repr__(self):
        shapes = ", ".join(f"{k}{tuple(a.shape)}" for k, a in self._p.items())
        return f"{type(self).__name__}(dim={self.dim}, {shapes})"


def positive(name, a):
    """Raise ValueError naming `name` unless every entry of `a` is > 0; return `a`."""
    if np.any(a <= 0):
        raise ValueError(f"{name} must be > 0, got minimum {np.min(a)}")
    return a


def per_sample_shape(g, n, shape):
    """`g` broadcast to (n, *shape), as a fresh array."""
    return np.array(np.broadcast_to(g, (n,) + tuple(shape)))
