"""Conditional Gaussian mixture (a mixture of experts) for a density over x that depends on a task parameter y:

    q(x | y) = Σ_k h_k(y) N(x | W_k y + c_k, L_k L_kᵀ),      Σ_k h_k(y) = 1,

component k's reparameterised map being x = W_k y + c_k + L_k η, η ~ N(0, I). Two kinds of gates:

- ``gate="softmax"`` (default): h(y) = softmax_k(a_kᵀ y + b_k), affine scores;
- ``gate="gaussian"``: h_k(y) = π_k N(y | m_k, S_k S_kᵀ) / Σ_j π_j N(y | m_j, S_j S_jᵀ) (normalised Gaussian
  gates, as in a joint Gaussian mixture over (x, y) conditioned on y).

Internal coordinates. The task parameter enters through ỹ = (y − y_shift) / y_scale (fixed per model, e.g.
the centre and half-width of the training box), so that every parameter is O(1) for the optimiser. The
constructor, the files and the properties `W`, `c`, `gate_A`, ... are in plain y units; only `params` (what
the optimiser and `pinvi.inference.conditional` work on) is in ỹ units:

- ``logits`` (K,): the gates' offsets b̃_k (softmax) or log π_k (gaussian);
- ``gate_A`` (K, dy) (softmax): the slopes ã_k, score_k = b̃_k + ã_kᵀ ỹ;
- ``gate_means`` (K, dy), ``gate_chol_raw`` (K, dy, dy) (gaussian): m̃_k and S̃_k of N(ỹ | m̃_k, S̃_k S̃_kᵀ),
  S̃_k's strict lower triangle as is and its diagonal as log diag(S̃_k);
- ``W`` (K, D, dy), ``c`` (K, D): the component means W̃_k ỹ + c̃_k;
- ``chol_raw`` (K, D, D): L_k's strict lower triangle, and log diag(L_k) on the diagonal (upper ignored).

`params` is the live storage (an optimiser updates it in place, as for `pinvi.distributions.GaussianMixture`);
everything else is recomputed from it on access.

File format (`save` / `load`, an .npz; plain y units, so the file is usable without pinvi):

- ``family`` = "conditional_gaussian", ``gate`` = "softmax" | "gaussian";
- ``W`` (K, D, dy), ``c`` (K, D), ``chol`` (K, D, D) lower-triangular, positive diagonal:
  x = W_k y + c_k + chol_k η;
- softmax gates: ``gate_A`` (K, dy), ``gate_b`` (K,): h(y) = softmax(gate_A y + gate_b);
- gaussian gates: ``gate_weights`` (K,) (positive, sum 1), ``gate_means`` (K, dy), ``gate_chol`` (K, dy, dy)
  lower-triangular: h_k(y) ∝ gate_weights_k N(y | gate_means_k, gate_chol_k gate_cholᵀ_k);
- ``y_shift`` (dy,), ``y_scale`` (dy,): the internal normalisation (restored by `load`);
- optional metadata: ``problem`` (str), ``seed`` (int), ``q_ref`` (1-D array).
"""

import numpy as np
from scipy.special import log_softmax

from ..errors import check_batch, check_finite
from ..files import FileFormatError
from ..linalg import chol_from_raw, chol_raw_from, chol_raw_grad, tri_inv
from .base import LOG_2PI, ParameterStore, check_metadata, mixture_terms
from .gaussian import GaussianMixture

GATES = ("softmax", "gaussian")
GATE_KEYS = ("logits", "gate_A", "gate_means", "gate_chol_raw")
_CHUNK_ELEMENTS = 1 << 17         # K · D · rows entries per block of rows
_MIN_ROWS = 64


class ConditionalGaussianMixture(ParameterStore):
    """K Gaussian components in D dimensions whose means and weights depend on a task parameter y ∈ R^dy.

    ConditionalGaussianMixture(c (K, D), W=None (K, D, dy) default 0, chol=None (K, D, D) default I,
        task_dim=None (dy; needed when W is not given), gate="softmax" | "gaussian",
        gate_A=None (K, dy) default 0, gate_b=None (K,) default 0            [softmax gates]
        gate_weights=None (K,) default uniform, gate_means=None (K, dy) default y_shift,
        gate_chol=None (K, dy, dy) default diag(y_scale)                    [gaussian gates]
        y_shift=None (dy,) default 0, y_scale=None (dy,) default 1, metadata=None)

    All arguments are in plain y units (see the module docstring for `params`, in normalised units).
    """

    family = "conditional_gaussian"

    def __init__(self, c, W=None, chol=None, *, task_dim=None, gate="softmax", gate_A=None, gate_b=None,
                 gate_weights=None, gate_means=None, gate_chol=None, y_shift=None, y_scale=None, metadata=None):
        c = np.array(check_finite("c", c), dtype=float)
        if c.ndim != 2 or c.shape[0] < 1 or c.shape[1] < 1:
            raise ValueError(f"c must have shape (K, D) with K, D >= 1, got {c.shape}")
        K, D = c.shape
        if gate not in GATES:
            raise ValueError(f"gate must be one of {GATES}, got {gate!r}")
        if W is None:
            if task_dim is None:
                raise ValueError("give W (K, D, dy) or task_dim (dy)")
            if isinstance(task_dim, (bool, np.bool_)) or not isinstance(task_dim, (int, np.integer)) or task_dim < 1:
                raise ValueError(f"task_dim must be a positive int, got {task_dim!r}")
            W = np.zeros((K, D, int(task_dim)))
        W = np.array(check_finite("W", W), dtype=float)
        if W.ndim != 3 or W.shape[:2] != (K, D) or W.shape[2] < 1:
            raise ValueError(f"W must have shape ({K}, {D}, dy) to match c, got {W.shape}")
        dy = W.shape[2]
        if task_dim is not None and int(task_dim) != dy:
            raise ValueError(f"task_dim = {task_dim} does not match W's last dimension {dy}")
        shift = np.zeros(dy) if y_shift is None else np.array(check_finite("y_shift", y_shift), float).reshape(-1)
        scale = np.ones(dy) if y_scale is None else np.array(check_finite("y_scale", y_scale), float).reshape(-1)
        if shift.shape != (dy,) or scale.shape != (dy,):
            raise ValueError(f"y_shift and y_scale must have shape ({dy},), got {shift.shape}, {scale.shape}")
        if np.any(scale <= 0):
            raise ValueError(f"y_scale must be positive, got {scale}")
        self.y_shift, self.y_scale = shift, scale
        self.gate = gate

        if chol is None:
            chol = np.broadcast_to(np.eye(D), (K, D, D))
        chol = np.asarray(check_finite("chol", chol), dtype=float)
        if chol.shape != (K, D, D):
            raise ValueError(f"chol must have shape ({K}, {D}, {D}) to match c, got {chol.shape}")
        params = {}
        if gate == "softmax":
            if gate_weights is not None or gate_means is not None or gate_chol is not None:
                raise ValueError("gate_weights, gate_means and gate_chol are for gate='gaussian'")
            A = np.zeros((K, dy)) if gate_A is None else np.asarray(check_finite("gate_A", gate_A), float)
            b = np.zeros(K) if gate_b is None else np.asarray(check_finite("gate_b", gate_b), float)
            if A.shape != (K, dy):
                raise ValueError(f"gate_A must have shape ({K}, {dy}), got {A.shape}")
            if b.shape != (K,):
                raise ValueError(f"gate_b must have shape ({K},), got {b.shape}")
            params["logits"] = b + A @ shift
            params["gate_A"] = A * scale
        else:
            if gate_A is not None or gate_b is not None:
                raise ValueError("gate_A and gate_b are for gate='softmax'")
            if gate_weights is None:
                logits = np.zeros(K)
            else:
                w = check_finite("gate_weights", gate_weights)
                if w.shape != (K,):
                    raise ValueError(f"gate_weights must have shape ({K},), got {w.shape}")
                if np.any(w <= 0) or abs(w.sum() - 1.0) > 1e-6:
                    raise ValueError(f"gate_weights must be positive and sum to 1, got min {w.min()}, sum {w.sum()}")
                logits = np.log(w)
            m = np.broadcast_to(shift, (K, dy)) if gate_means is None else check_finite("gate_means", gate_means)
            if m.shape != (K, dy):
                raise ValueError(f"gate_means must have shape ({K}, {dy}), got {m.shape}")
            S = np.broadcast_to(np.diag(scale), (K, dy, dy)) if gate_chol is None else \
                np.asarray(check_finite("gate_chol", gate_chol), float)
            if S.shape != (K, dy, dy):
                raise ValueError(f"gate_chol must have shape ({K}, {dy}, {dy}), got {S.shape}")
            chol_raw_from(S, "gate_chol")
            params["logits"] = np.array(logits, dtype=float)
            params["gate_means"] = (np.asarray(m, float) - shift) / scale
            params["gate_chol_raw"] = chol_raw_from(S / scale[None, :, None], "gate_chol")
        params["W"] = W * scale
        params["c"] = c + W @ shift
        params["chol_raw"] = chol_raw_from(chol, "chol")
        self._params = params
        self.metadata = check_metadata(metadata)

    # ------------------------------------------------------------------ parameters
    # `params` (in normalised ỹ units, see the module docstring), get_params, set_params: ParameterStore
    def copy(self):
        new = super().copy()
        new.y_shift, new.y_scale = self.y_shift.copy(), self.y_scale.copy()
        return new

    @property
    def gate_keys(self):
        """The names of the gates' parameters in `params`."""
        return [k for k in GATE_KEYS if k in self._params]

    @property
    def task_dim(self):
        return self._params["W"].shape[2]

    @property
    def chol(self):
        """Component Cholesky factors L_k (K, D, D)."""
        return chol_from_raw(self._params["chol_raw"])

    @property
    def covariances(self):
        L = self.chol
        return L @ L.transpose(0, 2, 1)

    @property
    def W(self):
        """Slopes in plain y units (K, D, dy): the component means are W_k y + c_k."""
        return self._params["W"] / self.y_scale

    @property
    def c(self):
        """Offsets in plain y units (K, D)."""
        return self._params["c"] - self.W @ self.y_shift

    def raw_gate_parameters(self):
        """The gates' parameters in plain y units (the file's fields): dict."""
        p, s, sc = self._params, self.y_shift, self.y_scale
        if self.gate == "softmax":
            A = p["gate_A"] / sc
            return {"gate_A": A, "gate_b": p["logits"] - A @ s}
        w = np.exp(p["logits"] - np.max(p["logits"]))
        return {"gate_weights": w / w.sum(), "gate_means": s + sc * p["gate_means"],
                "gate_chol": sc[None, :, None] * chol_from_raw(p["gate_chol_raw"])}

    def factors(self):
        L = self.chol
        return L, tri_inv(L), np.diagonal(self._params["chol_raw"], axis1=1, axis2=2)

    # ------------------------------------------------------------------ task parameters and gates
    def check_y(self, y, n=None, name="y"):
        """y as a finite (N, dy) array (a single (dy,) vector becomes one row); with n, N must be 1 or n."""
        dy = self.task_dim
        a = np.asarray(y, dtype=float)
        if a.ndim == 0 or a.ndim > 2 or a.shape[-1] != dy:
            raise ValueError(f"{name} must have shape ({dy},) or (N, {dy}) (the task dimension is {dy}), "
                             f"got shape {np.shape(y)}")
        Y = check_batch(name, a, dy)
        if n is not None and Y.shape[0] not in (1, n):
            raise ValueError(f"{name} has {Y.shape[0]} rows but x has {n} (give one row, or one per row of x)")
        return Y

    def normalise(self, Y):
        """ỹ = (y − y_shift) / y_scale."""
        return (Y - self.y_shift) / self.y_scale

    def gate_scores(self, Yt):
        """Unnormalised log-gates g (N, K) at normalised task parameters Yt (N, dy), and a cache."""
        p = self._params
        if self.gate == "softmax":
            return p["logits"] + Yt @ p["gate_A"].T, None
        S = chol_from_raw(p["gate_chol_raw"])
        Sinv = tri_inv(S, "gate_chol")
        dy = self.task_dim
        Zg = np.einsum("kab,nkb->nka", Sinv, Yt[:, None, :] - p["gate_means"][None])
        logd = np.diagonal(p["gate_chol_raw"], axis1=1, axis2=2).sum(1)
        g = p["logits"] - logd - 0.5 * dy * LOG_2PI - 0.5 * np.einsum("nka,nka->nk", Zg, Zg)
        return g, (S, Sinv, Zg)

    def gate_vjp(self, Gg, Yt, cache):
        """Chain ∂ℓ/∂g (N, K) to the gates' parameters: dict."""
        if self.gate == "softmax":
            return {"logits": Gg.sum(0), "gate_A": Gg.T @ Yt}
        S, Sinv, Zg = cache
        U = np.einsum("kba,nkb->nka", Sinv, Zg)                      # S⁻ᵀ z = ∂ log N / ∂m
        gm = np.einsum("nk,nka->ka", Gg, U)
        gS = np.einsum("nk,nka,nkb->kab", Gg, U, Zg)                  # Σ_n G (S⁻ᵀ z zᵀ − diag(1/S))
        dy = self.task_dim
        gS[:, np.arange(dy), np.arange(dy)] -= Gg.sum(0)[:, None] / np.diagonal(S, axis1=1, axis2=2)
        return {"logits": Gg.sum(0), "gate_means": gm, "gate_chol_raw": chol_raw_grad(gS, S)}

    def log_gates(self, y):
        """log h_k(y) (N, K)."""
        Y = self.check_y(y)
        return log_softmax(self.gate_scores(self.normalise(Y))[0], axis=1)

    def gates(self, y):
        """h_k(y) (N, K), rows summing to one."""
        return np.exp(self.log_gates(y))

    def means_at(self, Yt):
        """Component means at normalised task parameters: (N, K, D)."""
        p = self._params
        return np.einsum("kde,ne->nkd", p["W"], Yt) + p["c"][None]

    def component_means(self, y):
        """W_k y + c_k (N, K, D)."""
        return self.means_at(self.normalise(self.check_y(y)))

    def at(self, y):
        """The Gaussian mixture q(· | y) at one task parameter y (dy,), as a `GaussianMixture`."""
        Y = self.check_y(y)
        if Y.shape[0] != 1:
            raise ValueError(f"at() takes one task parameter, got {Y.shape[0]} rows")
        Yt = self.normalise(Y)
        lh = log_softmax(self.gate_scores(Yt)[0], axis=1)[0]
        return GaussianMixture(self.means_at(Yt)[0], chol=self.chol, logits=lh, metadata=dict(self.metadata))

    # ------------------------------------------------------------------ densities
    def _chunks(self, N):
        size = max(_MIN_ROWS, _CHUNK_ELEMENTS // max(1, self.n_components * self.dim))
        return [slice(i, min(N, i + size)) for i in range(0, N, size)]

    def density_pass(self, X, Yt_u, idx, logh_u, factors, grad=True, wn=None):
        """log q(x_m | y_idx[m]) (M,) and ∇_x (M, D) for rows X (M, D) whose task parameters are the rows
        idx (M,) of Yt_u (U, dy) (normalised), with log-gates logh_u (U, K).

        With per-row weights wn (M,), also the score sums at fixed x, Σ_m wn_m ∂ log q(x_m | y_m)/∂λ, as a dict:
        ``gate_scores`` (U, K) (wrt the unnormalised log-gates g: Σ_{m∈u} w_m (r_mj − h_uj)), ``c`` (K, D),
        ``W`` (K, D, dy) and ``L`` (K, D, D) (wrt the lower triangle of L)."""
        L, Linv, logd = factors
        M, D = X.shape
        K = self.n_components
        U = Yt_u.shape[0]
        few = U * K * D <= _CHUNK_ELEMENTS                                 # few tasks: their means once
        if few:
            LinvMu = np.einsum("kab,ukb->kau", Linv, self.means_at(Yt_u))   # (K, D, U)
        const = (-0.5 * D * LOG_2PI - logd.sum(1))[:, None]
        XT = np.ascontiguousarray(X.T)
        LinvT = np.ascontiguousarray(Linv.transpose(0, 2, 1))
        log_q = np.empty(M)
        gx = np.empty((D, M)) if grad else None
        if wn is not None:
            cnt = np.zeros((K, U))
            c_s = np.zeros((K, D))
            W_s = np.zeros((K, D, self.task_dim))
            gL = np.zeros((K, D, D))
        for sl in self._chunks(M):
            ix = idx[sl]
            Z = Linv @ XT[:, sl]
            Z -= LinvMu[:, :, ix] if few else np.einsum("kab,mkb->kam", Linv, self.means_at(Yt_u[ix]))
            lq = const - 0.5 * np.einsum("kdn,kdn->kn", Z, Z)
            log_q[sl], R, Gh = mixture_terms(logh_u[ix].T + lq, LinvT, Z, grad)   # Gh: ∂ log q/∂x via component j
            if not grad:
                continue
            gx[:, sl] = Gh.sum(0)
            if wn is not None:
                w = wn[sl]
                m = len(w)
                if few:
                    E = np.zeros((m, U))
                    E[np.arange(m), ix] = w
                    cnt += R @ E                                          # Σ_{m∈u} w_m r_mj
                else:
                    np.add.at(cnt.T, ix, (R * w).T)
                Gh *= -w                                                  # w r Σ⁻¹ (x − μ) = ∂/∂μ at fixed x
                c_s += Gh.sum(2)
                W_s += Gh @ Yt_u[ix]
                gL += Gh @ Z.transpose(0, 2, 1)
        score = None
        if wn is not None:
            tot = cnt.sum(1)
            gL[:, np.arange(D), np.arange(D)] -= tot[:, None] * np.exp(-logd)
            per_task = np.zeros(U)
            np.add.at(per_task, idx, wn)
            score = {"gate_scores": cnt.T - np.exp(logh_u) * per_task[:, None], "c": c_s, "W": W_s, "L": gL}
        return log_q, (gx.T if grad else None), score

    def _prepare(self, X, y):
        X = check_batch("x", X, self.dim)
        Y = self.check_y(y, n=X.shape[0])
        Yt = self.normalise(Y)
        idx = np.zeros(X.shape[0], dtype=int) if Y.shape[0] == 1 else np.arange(X.shape[0])
        logh = log_softmax(self.gate_scores(Yt)[0], axis=1)
        return X, Yt, idx, logh

    def log_prob(self, x, y):
        """log q(x_n | y_n) (N,); y: one task parameter (dy,) for all rows, or one per row (N, dy)."""
        X, Yt, idx, logh = self._prepare(x, y)
        with np.errstate(over="ignore", invalid="ignore"):
            return self.density_pass(X, Yt, idx, logh, self.factors(), grad=False)[0]

    def log_prob_and_grad(self, x, y):
        """(log q(x_n | y_n) (N,), ∂ log q / ∂x (N, D))."""
        X, Yt, idx, logh = self._prepare(x, y)
        with np.errstate(over="ignore", invalid="ignore"):
            v, g, _ = self.density_pass(X, Yt, idx, logh, self.factors())
        return v, g

    def predict_proba(self, x, y):
        """Responsibilities h_k(y) q_k(x | y) / q(x | y) (N, K)."""
        X, Yt, idx, logh = self._prepare(x, y)
        L, Linv, logd = self.factors()
        Mu = self.means_at(Yt)[idx]                                         # (N, K, D)
        Z = np.einsum("kab,nkb->nka", Linv, X[:, None, :] - Mu)
        A = logh[idx] - logd.sum(1) - 0.5 * np.einsum("nka,nka->nk", Z, Z)
        return np.exp(log_softmax(A, axis=1))

    # ------------------------------------------------------------------ sampling
    def sample(self, y, n, rng=None, return_labels=False):
        """n samples of q(· | y): (n, D) for one task parameter y (dy,); (N, n, D) for y of shape (N, dy)
        with N > 1 (n per row). With return_labels=True also the component of each sample."""
        if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n must be a non-negative int, got {n!r}")
        single = np.ndim(y) == 1 or (np.ndim(y) == 2 and np.shape(y)[0] == 1)
        Y = self.check_y(y)
        rng = np.random.default_rng() if rng is None else rng
        n = int(n)
        K, D = self.n_components, self.dim
        Yt = self.normalise(Y)
        H = np.exp(log_softmax(self.gate_scores(Yt)[0], axis=1))
        Mu = self.means_at(Yt)
        L = self.chol
        out = np.empty((Y.shape[0], n, D))
        labels = np.empty((Y.shape[0], n), dtype=int)
        for i in range(Y.shape[0]):
            h = H[i] / H[i].sum()
            counts = rng.multinomial(n, h)
            eta = rng.standard_normal((n, D))
            lab = np.repeat(np.arange(K), counts)
            start = 0
            for k in np.flatnonzero(counts):
                stop = start + counts[k]
                out[i, start:stop] = eta[start:stop] @ L[k].T
                out[i, start:stop] += Mu[i, k]
                start = stop
            perm = rng.permutation(n)
            out[i] = out[i, perm]
            labels[i] = lab[perm]
        if single:
            out, labels = out[0], labels[0]
        return (out, labels) if return_labels else out

    # ------------------------------------------------------------------ files
    def save(self, path, metadata=None):
        """Write an .npz file (see the module docstring for its fields); `metadata` merges over self.metadata."""
        fields = {"family": np.array(self.family), "gate": np.array(self.gate), "W": self.W, "c": self.c,
                  "chol": self.chol, "y_shift": self.y_shift.copy(), "y_scale": self.y_scale.copy()}
        fields.update(self.raw_gate_parameters())
        self._write(path, fields, metadata)

    @classmethod
    def load(cls, path):
        """Read a file written by `save` (checked: `pinvi.distributions.io.load`)."""
        from .io import load
        model = load(path)
        if not isinstance(model, cls):
            raise FileFormatError(f"model file {str(path)!r} holds a {model.family!r} model, not a {cls.family!r} one "
                                  "(use pinvi.distributions.load for any family)")
        return model

    _STRUCTURE = ("gate", "y_shift", "y_scale")
    location_keys = ("c", "W")

    @property
    def weight_keys(self):
        return tuple(self.gate_keys)

    def relocate(self, rows, sources, X, Y=None):
        """Move components `rows` to the points X at task parameters Y (one each): c_k = x − W_src ỹ with the
        slopes, factor and gates of the component `sources[i]` that drew X[i], a Gaussian gate centred at ỹ, and
        half of the source's gate mass (`pinvi.inference.hooks.Reseed`)."""
        p = self._params
        Yt = self.normalise(self.check_y(Y))
        for k, src, x, yt in zip(np.asarray(rows, int), np.asarray(sources, int), np.asarray(X, float), Yt):
            for key in p:
                if key not in ("c", "logits"):
                    p[key][k] = p[key][src]
            p["c"][k] = x - p["W"][src] @ yt
            if "gate_means" in p:
                p["gate_means"][k] = yt
            self._halve_weight(k, src)

    @staticmethod
    def required_fields(data):
        gate = str(data.get("gate", "softmax"))
        gates = ("gate_A", "gate_b") if gate == "softmax" else ("gate_weights", "gate_means", "gate_chol")
        return ("gate", "W", "c", "chol", "y_shift", "y_scale") + gates

    @classmethod
    def from_fields(cls, data):
        gate = str(data["gate"])
        if gate not in GATES:
            raise ValueError(f"gate must be one of {GATES}, got {gate!r}")
        keys = ("gate_A", "gate_b") if gate == "softmax" else ("gate_weights", "gate_means", "gate_chol")
        return cls(data["c"], W=data["W"], chol=data["chol"], gate=gate, y_shift=data["y_shift"],
                   y_scale=data["y_scale"], metadata=cls.read_metadata(data), **{k: data[k] for k in keys})

    def check_state(self):
        if self.gate not in GATES:
            raise ValueError(f"gate must be one of {GATES}, got {self.gate!r}")
        p = self._params
        if "c" not in p or "W" not in p or p["c"].ndim != 2 or p["W"].ndim != 3:
            raise ValueError("the state lacks c (K, D) or W (K, D, dy)")
        K, D = p["c"].shape
        dy = p["W"].shape[2]
        need = {"logits": (K,), "c": (K, D), "W": (K, D, dy), "chol_raw": (K, D, D)}
        need.update({"gate_A": (K, dy)} if self.gate == "softmax" else {"gate_means": (K, dy),
                                                                        "gate_chol_raw": (K, dy, dy)})
        for key, shape in need.items():
            if key not in p or p[key].shape != shape:
                raise ValueError(f"parameter {key!r} must have shape {shape}")
        if self.y_shift.shape != (dy,) or self.y_scale.shape != (dy,):
            raise ValueError(f"y_shift and y_scale must have shape ({dy},)")

    def __repr__(self):
        return (f"{type(self).__name__}(n_components={self.n_components}, dim={self.dim}, "
                f"task_dim={self.task_dim}, gate={self.gate!r})")
