"""Adam (Kingma & Ba, 2015) over a dict of named parameter arrays, for minimisation.

    opt = Adam(lr=1e-2, group_lr={"logits": 3e-2}, frozen={"logits"})
    for it in range(n_steps):
        grads = ...                                  # d loss / d params[name], same shapes
        opt.step(params, grads, lr_scale=schedule(it))
        if it == 500:
            opt.unfreeze("logits")

Update of every element that is not frozen or masked out, with t its own step count:

    t ← t + 1;  m ← β1 m + (1 − β1) g;  v ← β2 v + (1 − β2) g²
    m̂ = m / (1 − β1^t);  v̂ = v / (1 − β2^t)
    x ← x − lr_group · lr_scale · m̂ / (√v̂ + ε)

Design decisions:

* ``step`` updates the arrays of ``params`` **in place** (``x -= Δ``), so a mixture's own ``params`` dict
  sees the change; it returns the same dict for convenience. Arrays must be float ndarrays.
* The step count t is kept **per element** (an int array of the parameter's shape). A frozen group, or an
  element masked out at a step, is left completely untouched: parameter, m, v and t. When it is released
  it therefore starts like a fresh Adam with correct bias correction (no tiny first steps), and a row
  reset (``reset_rows``) gives that row correct bias correction too.
* ``state_dict()`` holds the moments, the step counts and the hyper-parameters as plain arrays (no
  pickles), so it can go into an ``.npz`` beside the model; ``load_state_dict`` restores it and the
  continuation is bit-identical to an uninterrupted run.
"""

import numpy as np

from pinvi.errors import check_finite


def _names(x, what):
    if x is None:
        return set()
    if isinstance(x, str):
        return {x}
    out = set(x)
    for n in out:
        if not isinstance(n, str):
            raise ValueError(f"{what} must hold group names (str), got {n!r}")
    return out


class Adam:
    """Adam for minimisation over a dict ``name -> ndarray``.

    Parameters
    ----------
    lr : float
        Default step size for every group.
    group_lr : dict[str, float], optional
        Step size per group name, overriding ``lr``. Every name must be a group of the params passed to
        ``step`` (KeyError otherwise, to catch typos).
    beta1, beta2, eps : float
        The usual Adam constants (0 ≤ β < 1, ε > 0).
    frozen : iterable of str, optional
        Groups that are held fixed until ``unfreeze`` (see also the ``frozen`` argument of ``step``).
    """

    def __init__(self, lr=1e-3, group_lr=None, beta1=0.9, beta2=0.999, eps=1e-8, frozen=()):
        self.lr = float(lr)
        self.group_lr = {str(k): float(v) for k, v in (group_lr or {}).items()}
        self.beta1 = float(beta1)
        self.beta2 = float(beta2)
        self.eps = float(eps)
        self.frozen = _names(frozen, "frozen")
        self.step_count = 0          # number of calls to step()
        self.m = {}                  # first moments, per group
        self.v = {}                  # second moments, per group
        self.t = {}                  # per-element step counts (int64), per group
        self._check_hyper()

    def _check_hyper(self):
        if not (np.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a positive number, got {self.lr}")
        for k, v in self.group_lr.items():
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"group_lr[{k!r}] must be a non-negative number, got {v}")
        for name in ("beta1", "beta2"):
            b = getattr(self, name)
            if not 0.0 <= b < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {b}")
        if not (np.isfinite(self.eps) and self.eps > 0):
            raise ValueError(f"eps must be a positive number, got {self.eps}")

    # ------------------------------------------------------------------ freezing
    def freeze(self, *names):
        """Hold the named groups fixed (parameters and optimiser state) until ``unfreeze``."""
        self.frozen |= _names(names, "names")

    def unfreeze(self, *names):
        """Release the named groups (all groups when called without names)."""
        if not names:
            self.frozen = set()
        else:
            self.frozen -= _names(names, "names")

    def lr_of(self, name):
        """The base step size of group ``name``."""
        return self.group_lr.get(name, self.lr)

    # ------------------------------------------------------------------ the step
    def _ensure_state(self, name, shape):
        if name not in self.m:
            self.m[name] = np.zeros(shape)
            self.v[name] = np.zeros(shape)
            self.t[name] = np.zeros(shape, dtype=np.int64)
        elif self.m[name].shape != shape:
            raise ValueError(
                f"params[{name!r}] has shape {shape} but the optimiser state has {self.m[name].shape}; "
                "use take_rows() or reset() when a group changes shape")

    def step(self, params, grads, lr_scale=1.0, frozen=None, masks=None):
        """One Adam step of minimisation; updates ``params`` in place and returns it.

        Parameters
        ----------
        params : dict[str, ndarray]
            Float arrays, modified in place.
        grads : dict[str, array_like]
            Gradient of the loss per group (same shapes). May omit frozen groups.
        lr_scale : float or dict[str, float]
            Multiplier of the step sizes at this step (schedules); a dict gives one per group (missing = 1).
        frozen : iterable of str, optional
            Groups frozen for this step only, in addition to ``self.frozen``.
        masks : dict[str, array_like of bool], optional
            Per group, a boolean array broadcastable to the group's shape: True = update the element,
            False = leave the element, its moments and its step count untouched at this step.
        """
        if not isinstance(params, dict) or not isinstance(grads, dict):
            raise ValueError("params and grads must be dicts name -> array")
        for k in grads:
            if k not in params:
                raise KeyError(f"grads has group {k!r} that is not in params")
        for k in self.group_lr:
            if k not in params:
                raise KeyError(f"group_lr has group {k!r} that is not in params")
        masks = masks or {}
        for k in masks:
            if k not in params:
                raise KeyError(f"masks has group {k!r} that is not in params")
        if isinstance(lr_scale, dict):
            for k in lr_scale:
                if k not in params:
                    raise KeyError(f"lr_scale has group {k!r} that is not in params")
            scales = {k: float(lr_scale.get(k, 1.0)) for k in params}
        else:
            scales = {k: float(lr_scale) for k in params}
        for k, s in scales.items():
            if not (np.isfinite(s) and s >= 0):
                raise ValueError(f"lr_scale for {k!r} must be a non-negative number, got {s}")
        frozen_now = self.frozen | _names(frozen, "frozen")

        b1, b2, eps = self.beta1, self.beta2, self.eps
        updates = []
        for name, x in params.items():
            if name in frozen_now:
                continue
            if not isinstance(x, np.ndarray) or x.dtype.kind != "f":
                raise ValueError(f"params[{name!r}] must be a float ndarray (updated in place)")
            if name not in grads:
                raise KeyError(f"grads has no entry for the non-frozen group {name!r}")
            g = check_finite(f"grads[{name!r}]", grads[name])
            if g.shape != x.shape:
                raise ValueError(f"grads[{name!r}] has shape {g.shape}, params has {x.shape}")
            self._ensure_state(name, x.shape)
            sel = None
            if name in masks:
                sel = np.broadcast_to(np.asarray(masks[name], dtype=bool), x.shape)
            updates.append((name, x, g, sel))

        for name, x, g, sel in updates:
            m, v, t = self.m[name], self.v[name], self.t[name]
            t_new = t + 1
            m_new = b1 * m + (1.0 - b1) * g
            v_new = b2 * v + (1.0 - b2) * (g * g)
            m_hat = m_new / (1.0 - b1 ** t_new)
            v_hat = v_new / (1.0 - b2 ** t_new)
            delta = (self.lr_of(name) * scales[name]) * m_hat / (np.sqrt(v_hat) + eps)
            if sel is None:
                self.m[name], self.v[name], self.t[name] = m_new, v_new, t_new
                x -= delta
            else:
                self.m[name] = np.where(sel, m_new, m)
                self.v[name] = np.where(sel, v_new, v)
                self.t[name] = np.where(sel, t_new, t)
                x -= np.where(sel, delta, 0.0)
        self.step_count += 1
        return params

    # ------------------------------------------------------------------ state surgery
    def reset(self, *names):
        """Forget the state (moments and step counts) of the named groups (all when no names)."""
        for name in (names or list(self.m)):
            if name not in self.m:
                raise KeyError(f"the optimiser has no state for group {name!r}")
            self.m[name][...] = 0.0
            self.v[name][...] = 0.0
            self.t[name][...] = 0

    def _row_groups(self, groups, n_rows):
        if groups is None:
            if n_rows is None:
                raise ValueError("give groups or n_rows (the length of the first axis to match)")
            return [k for k, m in self.m.items() if m.ndim >= 1 and m.shape[0] == int(n_rows)]
        groups = list(_names(groups, "groups"))
        for k in groups:
            if k not in self.m:
                raise KeyError(f"the optimiser has no state for group {k!r}")
            if self.m[k].ndim == 0:
                raise ValueError(f"group {k!r} is a scalar, it has no rows")
        return groups

    def reset_rows(self, rows, groups=None, n_rows=None):
        """Zero m, v and the step counts of rows ``rows`` (indices or a boolean mask on axis 0).

        ``groups``: the group names to reset; default: every group whose first axis has length ``n_rows``
        (e.g. K, to reset component k in "logits", "means", "chol_offdiag", "log_diag" at once).
        Returns the list of groups that were reset.
        """
        names = self._row_groups(groups, n_rows)
        for k in names:
            r = np.asarray(rows)
            if r.dtype == bool and r.shape != (self.m[k].shape[0],):
                raise ValueError(f"boolean rows must have shape ({self.m[k].shape[0]},), got {r.shape}")
            self.m[k][r] = 0.0
            self.v[k][r] = 0.0
            self.t[k][r] = 0
        return names

    def take_rows(self, index, groups=None, n_rows=None):
        """Re-index the state along axis 0 when components are removed, permuted or added.

        ``index[j]`` is the old row that becomes row j; −1 makes row j fresh (zero state). Applies to
        ``groups`` or to every group whose first axis has length ``n_rows`` (the old K). Returns the groups.
        """
        index = np.asarray(index, dtype=np.int64)
        if index.ndim != 1:
            raise ValueError("index must be a 1-D integer array")
        names = self._row_groups(groups, n_rows)
        for k in names:
            n_old = self.m[k].shape[0]
            if np.any(index >= n_old) or np.any(index < -1):
                raise ValueError(f"index must hold rows in [-1, {n_old}) for group {k!r}")
            fresh = index < 0
            safe = np.where(fresh, 0, index)
            for store in (self.m, self.v, self.t):
                new = store[k][safe].copy()
                new[fresh] = 0
                store[k] = new
        return names

    # ------------------------------------------------------------------ persistence
    def state_dict(self, prefix=""):
        """The full state as a flat dict of ndarrays (keys start with ``prefix``), for ``np.savez``.

        Keys: step_count, lr, beta1, beta2, eps, group_lr_names, group_lr_values, frozen, and per group
        ``m:<name>``, ``v:<name>``, ``t:<name>``.
        """
        names = sorted(self.group_lr)
        d = {
            "step_count": np.array(self.step_count, dtype=np.int64),
            "lr": np.array(self.lr),
            "beta1": np.array(self.beta1),
            "beta2": np.array(self.beta2),
            "eps": np.array(self.eps),
            "group_lr_names": np.array(names, dtype=str),
            "group_lr_values": np.array([self.group_lr[n] for n in names], dtype=float),
            "frozen": np.array(sorted(self.frozen), dtype=str),
        }
        for k in self.m:
            d[f"m:{k}"] = self.m[k].copy()
            d[f"v:{k}"] = self.v[k].copy()
            d[f"t:{k}"] = self.t[k].copy()
        return {prefix + k: v for k, v in d.items()}

    def load_state_dict(self, state, prefix=""):
        """Restore a ``state_dict()`` (a dict or an ``np.load`` NpzFile); keys without ``prefix`` are ignored."""
        keys = [k[len(prefix):] for k in state.keys() if k.startswith(prefix)]

        def get(k):
            if k not in keys:
                raise KeyError(f"state has no entry {prefix + k!r}")
            return np.asarray(state[prefix + k])

        self.step_count = int(get("step_count"))
        self.lr = float(get("lr"))
        self.beta1 = float(get("beta1"))
        self.beta2 = float(get("beta2"))
        self.eps = float(get("eps"))
        names = [str(n) for n in get("group_lr_names").reshape(-1)]
        values = get("group_lr_values").reshape(-1)
        if len(names) != len(values):
            raise ValueError("group_lr_names and group_lr_values differ in length")
        self.group_lr = dict(zip(names, map(float, values)))
        self.frozen = {str(n) for n in get("frozen").reshape(-1)}
        self.m, self.v, self.t = {}, {}, {}
        for k in keys:
            if k.startswith("m:"):
                name = k[2:]
                m, v, t = get("m:" + name), get("v:" + name), get("t:" + name)
                if not (m.shape == v.shape == t.shape):
                    raise ValueError(f"state for group {name!r} has inconsistent shapes")
                self.m[name] = np.array(m, dtype=float)
                self.v[name] = np.array(v, dtype=float)
                self.t[name] = np.array(t, dtype=np.int64)
        self._check_hyper()
        return self

    @classmethod
    def from_state_dict(cls, state, prefix=""):
        """A new Adam restored from ``state_dict()``."""
        return cls().load_state_dict(state, prefix=prefix)
