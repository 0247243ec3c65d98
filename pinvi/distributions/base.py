"""Common machinery of the mixture families: weights, base Gaussians, sampling, densities, save/load.

Every component k of a mixture is a smooth, invertible, volume-preserving map T_k of a base Gaussian
y ~ N(0, L_k L_kᵀ) (y = L_k η, η ~ N(0, I)):

    x = T_k(y),    log q_k(x) = log N(T_k⁻¹(x) | 0, L_k L_kᵀ)    (|det ∂T_k/∂y| = 1).

For a Gaussian component T_k(y) = μ_k + y; for a banana component see `pinvi.distributions.banana`.
A subclass supplies the map (`warp`), its inverse (`unwarp`) and their vector-Jacobian products;
this class does the rest (weights, Cholesky factors, log-sum-exp, gradients, sampling, files).

Parameters (`params`, a dict of unconstrained float arrays):

- ``logits`` (K,): the weights are softmax(logits);
- ``means`` (K, D);
- ``chol_raw`` (K, D, D) for ``covariance_type="full"``: the strictly lower triangle holds the
  off-diagonal entries of L_k, the diagonal holds log diag(L_k); the upper triangle is ignored (its
  gradient is zero); or ``log_std`` (K, D) for ``covariance_type="diag"``: L_k = diag(exp(log_std_k));
- plus the family's own parameters (bananas: ``kappa`` (K, D−1), ``bend_axis`` (K, D)).

`params` returns the live storage dict: an optimiser updates its arrays in place
(``p = m.params; p["means"] -= lr * g["means"]``), or rebinds a key to a new array of the same shape,
or calls `set_params(new)`, which copies values into the same arrays. Every derived quantity
(`weights`, `chol`, ...) is recomputed from `params` on access, so updates take effect immediately.
`pinvi.inference.objectives.neg_elbo_and_grad` returns gradients with exactly the keys and shapes of `params`.

Files (`save` / `load`): an .npz with family ("gaussian" | "banana"), weights (K,), means (K, D),
chol (K, D, D) lower-triangular with Σ_k = chol_k chol_kᵀ; bananas add kappa (K, D−1) and
bend_axis (K, D) (the raw Householder vectors u_k, not normalised); diagonal mixtures add
covariance_type = "diag"; optional metadata problem (str), seed (int), q_ref (1-D array).

Internally a batch of points is stored column-wise, (K, D, N), so that per-component vectors
broadcast along the samples and the K triangular products are batched matrix products.
"""

from abc import ABC, abstractmethod

import numpy as np
from scipy.special import log_softmax, logsumexp

from ..errors import NonFiniteError, check_batch, check_finite
from ..files import FileFormatError, save_npz
from ..linalg import tri_inv

LOG_2PI = float(np.log(2.0 * np.pi))
_CHUNK_ELEMENTS = 1 << 16          # K · rows · D entries per block of X (cache-sized intermediates) ...
_MIN_ROWS = 64                    # ... but at least this many rows (long inner loops for broadcasting)
_METADATA_KEYS = ("problem", "seed", "q_ref")


def mixture_terms(A, LinvT, Z, grad=True):
    """For the weighted component log-densities A (K, N) = log π_j + log q_j(x_n) of a block of points and their
    whitened residuals Z (K, D, N) (y_j = L_j z_j): log q (N,), and, if grad, the responsibilities R (K, N) and
    Gh (K, D, N) = r_nj ∂ log q_j(x_n)/∂y = −r_nj L_j⁻ᵀ z_nj (the per-component pull-back of ∇ log q)."""
    v = logsumexp(A, axis=0)
    if not grad:
        return v, None, None
    R = np.exp(A - v)
    Gh = LinvT @ Z
    Gh *= -R[:, None, :]
    return v, R, Gh


def check_metadata(metadata):
    """The metadata of a model file (problem str, seed int, q_ref 1-D array), checked; None entries dropped."""
    out = {}
    if metadata is None:
        return out
    if not isinstance(metadata, dict):
        raise ValueError(f"metadata must be a dict with keys among {_METADATA_KEYS}, got {type(metadata)}")
    for key, value in metadata.items():
        if key not in _METADATA_KEYS:
            raise ValueError(f"metadata key {key!r} is not one of {_METADATA_KEYS}")
        if value is None:
            continue
        if key == "problem":
            if not isinstance(value, (str, np.str_)):
                raise ValueError(f"metadata['problem'] must be a str, got {type(value)}")
            out[key] = str(value)
        elif key == "seed":
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"metadata['seed'] must be an int, got {value!r}")
            out[key] = int(value)
        else:
            q = check_finite("metadata['q_ref']", value)
            if q.ndim != 1:
                raise ValueError(f"metadata['q_ref'] must be a 1-D array, got shape {q.shape}")
            out[key] = q.copy()
    return out


class ParameterStore:
    """Named unconstrained parameter arrays (`_params`) that an optimiser updates in place."""

    @property
    def params(self):
        """The live dict of unconstrained parameter arrays (update in place or through `set_params`)."""
        return self._params

    def get_params(self):
        """A deep copy of `params`."""
        return {k: v.copy() for k, v in self._params.items()}

    def set_params(self, new):
        """Copy the arrays of `new` (same keys and shapes as `params`; a subset is fine) into `params`."""
        for key, value in new.items():
            if key not in self._params:
                raise KeyError(f"unknown parameter {key!r}; the parameters are {list(self._params)}")
            value = np.asarray(value, dtype=float)
            if value.shape != self._params[key].shape:
                raise ValueError(f"parameter {key!r} must have shape {self._params[key].shape}, got {value.shape}")
            self._params[key][...] = value

    _STRUCTURE = ()              # attributes besides params and metadata that define a model (checkpoints)
    location_keys = ("means",)   # the parameters that place the components ((K, D, ...) arrays), the first (K, D)

    @property
    def n_components(self):
        return self._params[self.location_keys[0]].shape[0]

    @property
    def dim(self):
        return self._params[self.location_keys[0]].shape[1]

    def structure(self):
        """The attributes besides `params` and `metadata` that define the model (`pinvi.distributions.io`)."""
        return {k: getattr(self, k) for k in self._STRUCTURE}

    @classmethod
    def from_state(cls, structure, params, metadata):
        """The model with these structure attributes, unconstrained params (copied as they are) and metadata."""
        missing = [k for k in cls._STRUCTURE if k not in structure]
        if missing:
            raise ValueError(f"the {cls.family} model state lacks {missing}")
        new = object.__new__(cls)
        for k in cls._STRUCTURE:
            v = structure[k]
            setattr(new, k, str(v) if np.asarray(v).dtype.kind in "US" else np.array(v, dtype=float))
        new._params = {k: np.array(v, dtype=float) for k, v in params.items()}
        new.metadata = metadata
        new.check_state()
        return new

    def check_state(self):
        """Check that `params` has the family's keys with consistent shapes (ValueError otherwise)."""

    def replace_params(self, new):
        """Replace the parameter arrays by `new` (the same keys; the number of components may change, e.g. when
        components are split); the model object stays the same."""
        if set(new) != set(self._params):
            raise ValueError(f"replace_params needs the keys {sorted(self._params)}, got {sorted(new)}")
        old = self._params
        self._params = {k: np.array(v, dtype=float) for k, v in new.items()}
        try:
            self.check_state()
        except ValueError:
            self._params = old
            raise

    def _halve_weight(self, k, src):
        """Component k takes half of the weight of component src (log-weights: both get log w_src − log 2)."""
        lg = self._params["logits"]
        lg[src] -= np.log(2.0)
        lg[k] = lg[src]

    def copy(self):
        """A copy with its own parameter arrays and metadata."""
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new._params = self.get_params()
        new.metadata = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self.metadata.items()}
        return new

    def _write(self, path, fields, metadata):
        """Write the family's `fields` plus self.metadata updated by `metadata` (checked keys) atomically."""
        meta = dict(self.metadata)
        meta.update(check_metadata(metadata))
        fields = dict(fields)
        for key, value in meta.items():
            fields[key] = np.asarray(value)
        save_npz(path, fields)

    @staticmethod
    def read_metadata(data):
        """The metadata entries (problem str, seed int, q_ref array) of a loaded file's fields."""
        meta = {}
        for key in _METADATA_KEYS:
            if key in data:
                v = data[key]
                meta[key] = str(v) if key == "problem" else int(v) if key == "seed" else v
        return meta

    def check_params_finite(self):
        """Raise NonFiniteError naming the mixture parameter that holds a NaN or an infinity."""
        for key, value in self._params.items():
            if not np.all(np.isfinite(value)):
                raise NonFiniteError(f"mixture parameter {key!r} has non-finite entries "
                                     f"(the {self.family} mixture's own numbers went non-finite)")


class Mixture(ParameterStore, ABC):
    """Base class of the mixture families: the family protocol the objective and the update rules use.

    A family supplies its component map (`warp`), the inverse (`unwarp`) and their vector-Jacobian products
    (`warp_vjp`, `unwarp_vjp`), the per-component arrays they read (`component_arrays`) and its file fields
    (`file_fields`, `family_fields`); this class does the rest. The public methods `factors`,
    `component_columns`, `warp`, `warp_vjp`, `density_pass` and `raw_chol_grad` are what
    `pinvi.inference.objectives` calls; nothing else of a family is used from outside.
    """

    family = None

    # ------------------------------------------------------------------ construction
    def __init__(self, means, chol=None, weights=None, logits=None, covariance_type="full",
                 metadata=None):
        means = np.array(means, dtype=float)
        if means.ndim != 2:
            raise ValueError(f"means must have shape (K, D), got shape {means.shape}")
        K, D = means.shape
        if K < 1:
            raise ValueError(f"a mixture needs n_components K >= 1, got means of shape {means.shape}")
        if D < 1:
            raise ValueError(f"means must have at least one column (dimension D >= 1), got {means.shape}")
        check_finite("means", means)
        if covariance_type not in ("full", "diag"):
            raise ValueError(f"covariance_type must be 'full' or 'diag', got {covariance_type!r}")
        self.covariance_type = covariance_type

        if weights is not None and logits is not None:
            raise ValueError("give weights or logits, not both")
        if logits is not None:
            logits = check_finite("logits", logits).copy()
            if logits.shape != (K,):
                raise ValueError(f"logits must have shape ({K},) to match means, got {logits.shape}")
        elif weights is not None:
            w = check_finite("weights", weights)
            if w.shape != (K,):
                raise ValueError(f"weights must have shape ({K},) to match means, got {w.shape}")
            if np.any(w <= 0):
                raise ValueError(f"weights must be positive, got min {w.min()}")
            if abs(w.sum() - 1.0) > 1e-6:
                raise ValueError(f"weights must sum to 1, got sum {w.sum()}")
            logits = np.log(w)
        else:
            logits = np.zeros(K)

        if chol is None:
            chol = np.broadcast_to(np.eye(D), (K, D, D))
        chol = check_finite("chol", chol)
        if chol.shape != (K, D, D):
            raise ValueError(f"chol must have shape ({K}, {D}, {D}) to match means, got {chol.shape}")
        iu = np.triu_indices(D, 1)
        if np.any(chol[:, iu[0], iu[1]] != 0.0):
            raise ValueError("chol must be lower-triangular (Σ_k = chol_k chol_kᵀ); its upper triangle is not 0")
        diag = np.diagonal(chol, axis1=1, axis2=2)
        if np.any(diag <= 0):
            k, i = np.argwhere(diag <= 0)[0]
            raise ValueError(f"chol[{k}] has a non-positive diagonal entry chol[{k}, {i}, {i}] = {diag[k, i]}: "
                             "a Cholesky factor needs a positive diagonal")
        params = {"logits": logits, "means": means}
        if covariance_type == "full":
            raw = np.tril(chol, -1).copy()
            raw[:, np.arange(D), np.arange(D)] = np.log(diag)
            params["chol_raw"] = raw
        else:
            il = np.tril_indices(D, -1)
            if np.any(chol[:, il[0], il[1]] != 0.0):
                raise ValueError("covariance_type='diag' needs a diagonal chol; its lower triangle is not 0")
            params["log_std"] = np.log(diag).copy()
        self._params = params
        self.metadata = check_metadata(metadata)

    # ------------------------------------------------------------------ parameters (see ParameterStore)

    @property
    def logits(self):
        return self._params["logits"]

    @property
    def log_weights(self):
        return log_softmax(self._params["logits"])

    @property
    def weights(self):
        return np.exp(self.log_weights)

    @property
    def means(self):
        """Component locations μ_k (K, D) (for bananas the μ of x = μ + U f(U L η), not E[x])."""
        return self._params["means"]

    def _log_diag(self):
        if self.covariance_type == "full":
            return np.diagonal(self._params["chol_raw"], axis1=1, axis2=2)
        return self._params["log_std"]

    @property
    def chol(self):
        """The lower-triangular Cholesky factors L_k (K, D, D), positive diagonal."""
        K, D = self.n_components, self.dim
        with np.errstate(over="ignore"):
            d = np.exp(self._log_diag())
        if self.covariance_type == "full":
            L = np.tril(self._params["chol_raw"], -1)
        else:
            L = np.zeros((K, D, D))
        L[:, np.arange(D), np.arange(D)] = d
        return L

    @property
    def covariances(self):
        """L_k L_kᵀ (K, D, D): the covariance of a Gaussian component, of the base Gaussian of a banana."""
        L = self.chol
        return L @ L.transpose(0, 2, 1)

    def factors(self) -> tuple:
        """(L, L⁻¹, log diag L) with L⁻¹ lower-triangular."""
        L = self.chol
        logd = self._log_diag()
        if self.covariance_type == "diag":
            D = self.dim
            Linv = np.zeros_like(L)
            with np.errstate(over="ignore"):
                Linv[:, np.arange(D), np.arange(D)] = np.exp(-logd)
        else:
            Linv = tri_inv(L)
        return L, Linv, logd

    def raw_chol_grad(self, gL, L):
        """Chain a gradient wrt the lower triangle of L (K, D, D) to the unconstrained parameter."""
        D = self.dim
        gdiag = np.diagonal(gL, axis1=1, axis2=2) * np.diagonal(L, axis1=1, axis2=2)
        if self.covariance_type == "diag":
            return "log_std", gdiag
        g = np.tril(gL, -1)
        g[:, np.arange(D), np.arange(D)] = gdiag
        return "chol_raw", g

    # ------------------------------------------------------------------ family hooks
    # Internally points are stored column-wise: a batch is (B, D, M) with B = K (one slab per
    # component) or 1, and per-component arrays are columns (K, D, 1) broadcasting along the samples
    # (or (1, D, M) when every sample has its own component, as in `sample`).
    def component_arrays(self):
        """Per-component arrays the warp needs: dict of arrays with leading dimension K."""
        return {"means": self._params["means"]}

    @abstractmethod
    def warp(self, Y: np.ndarray, P: dict) -> tuple:
        """x = T(y) for base points Y (B, D, M), P from `component_columns`. Returns (X, cache for `warp_vjp`)."""
        raise NotImplementedError

    @abstractmethod
    def warp_vjp(self, G: np.ndarray, cache, P: dict) -> tuple:
        """Given G = ∂ℓ/∂x (K, D, S): return (∂ℓ/∂y (K, D, S), dict of the gradients wrt the family's own
        parameters summed over the samples; 'means' excluded: its gradient is Σ_s G)."""
        raise NotImplementedError

    @abstractmethod
    def unwarp(self, XT: np.ndarray, P: dict, Linv: np.ndarray) -> tuple:
        """z = L_k⁻¹ T_k⁻¹(x) for every component: XT (D, N), P columns (K, D, 1), Linv (K, D, D).
        Returns (Z (K, D, N), cache for `unwarp_vjp`)."""
        raise NotImplementedError

    @abstractmethod
    def unwarp_vjp(self, Gy: np.ndarray, cache, P: dict, wn: np.ndarray = None) -> tuple:
        """Given Gy = ∂ℓ/∂y (K, D, N) at fixed x (y = T_k⁻¹(x)): return (Σ_k ∂ℓ/∂x through component k,
        (D, N); and, if per-sample weights wn (N,) are given, the dict of Σ_n wn ∂ℓ/∂λ_k through T_k⁻¹
        for 'means' and the family's own parameters, else None)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ densities
    def component_columns(self):
        return {k: v.reshape(v.shape[0], int(np.prod(v.shape[1:])), 1)
                for k, v in self.component_arrays().items()}

    def _comp_terms(self, XT, factors, P):
        """log q_j(x_n) (K, N) for XT (D, N), with z = L⁻¹ y (K, D, N) and the unwarp cache."""
        L, Linv, logd = factors
        Z, ucache = self.unwarp(XT, P, Linv)
        lq = (-0.5 * self.dim * LOG_2PI - logd.sum(1))[:, None] - 0.5 * np.einsum("kdn,kdn->kn", Z, Z)
        return lq, Z, ucache

    def _chunks(self, N, elements=None):
        """Blocks of samples whose (K, D, rows) intermediates stay cache-sized."""
        elements = _CHUNK_ELEMENTS if elements is None else elements
        size = max(_MIN_ROWS, elements // max(1, self.n_components * self.dim))
        return [slice(i, min(N, i + size)) for i in range(0, N, size)]

    def density_pass(self, X, factors, P, grad=True, wn=None):
        """log q(x_n) (N,) and, if grad, ∇_x log q (N, D); if per-sample weights wn (N,) are given, also
        the score sums Σ_n wn ∂ log q(x_n)/∂λ at fixed x, as (c, gL, family) with c_j = Σ_n wn r_nj
        (the logits' part is c − π Σ wn), gL (K, D, D) the part wrt L at fixed y, and the dict of the
        other parameters' parts (means and the family's own)."""
        L, Linv, logd = factors
        lw = self.log_weights
        N, D = X.shape
        K = self.n_components
        XT = np.ascontiguousarray(X.T)
        log_q = np.empty(N)
        gx = np.empty((D, N)) if grad else None
        score = None
        if wn is not None:
            c = np.zeros(K)
            gL = np.zeros((K, D, D))
            fam = {}
        LinvT = np.ascontiguousarray(Linv.transpose(0, 2, 1))
        for sl in self._chunks(N):
            lq, Z, uc = self._comp_terms(XT[:, sl], factors, P)
            log_q[sl], R, Gh = mixture_terms(lw[:, None] + lq, LinvT, Z, grad)
            if not grad:
                continue
            w = None if wn is None else wn[sl]
            gx[:, sl], sc = self.unwarp_vjp(Gh, uc, P, w)
            if wn is not None:
                c += R @ w
                Z *= w                                            # Z is not needed unweighted any more
                gL -= Gh @ Z.transpose(0, 2, 1)                   # Σ_n c_nj L⁻ᵀ z zᵀ = −Σ_n w ĝ_y zᵀ
                for key, g in sc.items():
                    fam[key] = fam[key] + g if key in fam else g
        if wn is not None:
            gL[:, np.arange(D), np.arange(D)] -= c[:, None] * np.exp(-logd)
            score = (c, gL, fam)
        return log_q, (gx.T if grad else None), score

    def component_log_prob(self, X):
        """log q_k(x_n) without the weights, (N, K)."""
        X = check_batch("X", X, self.dim)
        factors, P = self.factors(), self.component_columns()
        out = np.empty((X.shape[0], self.n_components))
        with np.errstate(over="ignore", invalid="ignore"):
            for sl in self._chunks(X.shape[0]):
                out[sl] = self._comp_terms(np.ascontiguousarray(X[sl].T), factors, P)[0].T
        return out

    def log_prob(self, X):
        """log q(x_n) = logsumexp_k (log π_k + log q_k(x_n)), (N,)."""
        X = check_batch("X", X, self.dim)
        with np.errstate(over="ignore", invalid="ignore"):
            return self.density_pass(X, self.factors(), self.component_columns(), grad=False)[0]

    def predict_proba(self, X):
        """Responsibilities π_k q_k(x_n) / q(x_n), (N, K)."""
        A = self.component_log_prob(X).T + self.log_weights[:, None]
        lse = logsumexp(A, axis=0)
        return np.exp(A - lse).T

    def log_prob_and_grad(self, X):
        """(log q(x_n) (N,), ∂ log q / ∂x (N, D))."""
        X = check_batch("X", X, self.dim)
        with np.errstate(over="ignore", invalid="ignore"):
            v, g, _ = self.density_pass(X, self.factors(), self.component_columns())
        return v, g

    # ------------------------------------------------------------------ sampling
    def reparameterize(self, eta):
        """Component k's reparameterised map of η: eta (K, S, D) ~ N(0, I) → x (K, S, D)."""
        eta = np.asarray(eta, dtype=float)
        K, D = self.n_components, self.dim
        if eta.ndim != 3 or eta.shape[0] != K or eta.shape[2] != D:
            raise ValueError(f"eta must have shape ({K}, S, {D}), got {eta.shape}")
        Y = self.chol @ eta.transpose(0, 2, 1)
        return self.warp(Y, self.component_columns())[0].transpose(0, 2, 1)

    def sample(self, n, rng=None, return_labels=False):
        """n samples x ~ q, (n, D); with return_labels=True also the component of each, (n,) int."""
        if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n must be a non-negative int, got {n!r}")
        rng = np.random.default_rng() if rng is None else rng
        K, D = self.n_components, self.dim
        n = int(n)
        labels = rng.choice(K, size=n, p=self.weights)
        eta = rng.standard_normal((n, D))
        L = self.chol
        if D <= 4:                  # y = L_k η: gathered factors for small D ...
            Y = np.einsum("nab,nb->na", L[labels], eta)
        else:                       # ... else grouped by component (a loop over the components present)
            Y = np.empty((n, D))
            order = np.argsort(labels, kind="stable")
            counts = np.bincount(labels, minlength=K)
            bounds = np.concatenate([[0], np.cumsum(counts)])
            for k in np.flatnonzero(counts):
                idx = order[bounds[k]:bounds[k + 1]]
                Y[idx] = eta[idx] @ L[k].T
        comp = self.component_arrays()
        P = {k: v[labels].reshape(n, int(np.prod(v.shape[1:]))).T[None] for k, v in comp.items()}
        X = self.warp(Y.T[None], P)[0][0].T
        return (X, labels) if return_labels else X

    # ------------------------------------------------------------------ files
    def family_fields(self):
        return {}

    def save(self, path, metadata=None):
        """Write an .npz file (numpy appends '.npz' to a path without it). Fields: family, weights (K,),
        means (K, D), chol (K, D, D) [+ kappa (K, D−1), bend_axis (K, D) for bananas]
        [+ covariance_type = 'diag' for diagonal mixtures] [+ problem, seed, q_ref from metadata].
        `metadata` entries are merged over `self.metadata`."""
        fields = {"family": np.array(self.family), "weights": self.weights, "means": self.means.copy(),
                  "chol": self.chol}
        fields.update(self.family_fields())
        if self.covariance_type == "diag":
            fields["covariance_type"] = np.array("diag")
        self._write(path, fields, metadata)

    @classmethod
    def load(cls, path):
        """Read a file written by `save`; see `pinvi.distributions.io.load` (any family) for the checks."""
        from .io import load
        model = load(path)
        if cls is not Mixture and not isinstance(model, cls):
            raise FileFormatError(f"model file {str(path)!r} holds a {model.family} model, not a {cls.family} one")
        return model

    _STRUCTURE = ("covariance_type",)
    weight_keys = ("logits",)

    def relocate(self, rows, sources, X, Y=None):
        """Move components `rows` to the points X (one per row), each with the factor and family parameters of
        the component `sources[i]` that drew X[i] and half of its weight (`pinvi.inference.hooks.Reseed`)."""
        p = self._params
        for k, src, x in zip(np.asarray(rows, int), np.asarray(sources, int), np.asarray(X, float)):
            p["means"][k] = x
            for key in p:
                if key not in ("means", "logits"):
                    p[key][k] = p[key][src]
            self._halve_weight(k, src)

    @classmethod
    def required_fields(cls, data):
        """The fields a file of this family must have."""
        return ("weights", "means", "chol") + tuple(cls.file_fields)

    def check_state(self):
        p = self._params
        if "means" not in p or "logits" not in p or p["means"].ndim != 2:
            raise ValueError("the state lacks means (K, D) or logits")
        K, D = p["means"].shape
        need = {"logits": (K,), "means": (K, D)}
        need.update({"chol_raw": (K, D, D)} if self.covariance_type == "full" else {"log_std": (K, D)})
        need.update(self.family_shapes(K, D))
        for key, shape in need.items():
            if key not in p or p[key].shape != shape:
                raise ValueError(f"parameter {key!r} must have shape {shape}, got "
                                 f"{None if key not in p else p[key].shape}")
        extra = set(p) - set(need)
        if extra:
            raise ValueError(f"unknown parameters {sorted(extra)} for a {self.family} mixture")

    def family_shapes(self, K, D):
        """Shapes of the family's own parameters."""
        return {}

    @classmethod
    def from_fields(cls, data):
        """The mixture described by the fields of its file (see `save`); ValueError on inconsistent fields."""
        cov = str(data["covariance_type"]) if "covariance_type" in data else "full"
        kwargs = {k: data[k] for k in cls.file_fields}
        return cls(means=data["means"], chol=data["chol"], weights=data["weights"], covariance_type=cov,
                   metadata=cls.read_metadata(data), **kwargs)

    def __repr__(self):
        return (f"{type(self).__name__}(n_components={self.n_components}, dim={self.dim}, "
                f"covariance_type={self.covariance_type!r})")
