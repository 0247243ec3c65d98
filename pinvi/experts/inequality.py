"""Inequality experts built on the normal CDF Φ: soft constraints g(u) ≤ 0 with a margin σ.

Each factor is log P(y ≤ b) for y ~ N(s(u), σ²), i.e. log Φ((b − s(u))/σ), so the constraint is
continuous and σ sets the safety margin. Values use scipy.special.log_ndtr; the derivative
d log Φ(z)/dz = φ(z)/Φ(z) is computed as √(2/π) / erfcx(−z/√2), exact and finite for every finite z
(≈ −z far outside, z → −∞; ≈ 0 deep inside).
"""

import numpy as np
from scipy.special import erfcx, log_ndtr

from pinvi.errors import check_finite
from pinvi.experts.base import Expert, Param, positive

_SQRT_2_OVER_PI = float(np.sqrt(2.0 / np.pi))


# Beyond z = 8.5, 1 − Φ(z) < 1e-17 and φ(z) < 1e-15: log Φ(z) = 0 and φ/Φ = 0 to double precision
# (deep inside a constraint, the usual case for joint limits), so the special functions are skipped there.
_DEEP_INSIDE = 8.5


def _log_ndtr_and_ratio(z):
    # erfcx(x) ≈ 2 exp(x²) overflows below x ≈ −26.6, where φ/Φ < 1e-293 anyway: clip there.
    return log_ndtr(z), _SQRT_2_OVER_PI / erfcx(np.maximum(-z / np.sqrt(2.0), -26.0))


def log_ndtr_and_ratio(z):
    """(log Φ(z), φ(z)/Φ(z)), both finite for every finite z."""
    z = np.asarray(z, dtype=float)
    near = z < _DEEP_INSIDE
    if near.all():
        return _log_ndtr_and_ratio(z)
    lp, ratio = np.zeros_like(z), np.zeros_like(z)
    lp[near], ratio[near] = _log_ndtr_and_ratio(z[near])
    return lp, ratio


def _std_shape(std, d):
    """Shape of one sample's `std`: () for a shared scalar, (d,) for one std per coordinate."""
    s = check_finite("std", std)
    if s.ndim == 0:
        return ()
    if s.ndim in (1, 2) and s.shape[-1] == d:
        return (d,)
    raise ValueError(
        f"std must be a scalar or have shape ({d},) or (N, {d}), got {s.shape}; "
        "for a per-sample scalar std build with a scalar and then assign the (N,) array"
    )


class HalfPlane(Expert):
    """Soft half-space wᵀu ≤ b: log p(u) = log Φ((b − wᵀu)/σ), u ∈ R^d.

    w (`normal`, (d,)) is used as given, not normalised: σ is measured along wᵀu (a unit w makes σ a
    distance). param_grad names: `normal` (N, d), `offset` (N,), `std` (N,).
    """

    normal = Param()
    offset = Param()
    std = Param()

    def __init__(self, normal, offset, std):
        w = check_finite("normal", normal)
        if w.ndim not in (1, 2) or w.shape[-1] == 0:
            raise ValueError(f"normal must have shape (d,) or (N, d), got {w.shape}")
        super().__init__(w.shape[-1])
        self._declare("normal", (self.dim,))
        self._declare("offset", ())
        self._declare("std", ())
        self.set(normal=w, offset=offset, std=std)

    def _validate(self, name, a):
        if name == "std":
            return positive("std", a)
        if name == "normal" and np.any(np.all(a == 0, axis=-1)):
            raise ValueError("normal must be nonzero")
        return a

    def _z(self, U):
        return (self.offset - np.sum(U * self.normal, axis=1)) / self.std

    def log_prob(self, U):
        return log_ndtr(self._z(self._rows(U)))

    def log_prob_and_grad(self, U):
        z = self._z(self._rows(U))
        value, ratio = log_ndtr_and_ratio(z)
        return value, -(ratio / self.std)[:, None] * self.normal

    def param_grad(self, U):
        U = self._rows(U)
        z = self._z(U)
        k = log_ndtr_and_ratio(z)[1] / self.std
        return {"normal": -k[:, None] * U, "offset": k, "std": -k * z}


class _Bound(Expert):
    """1-D soft bound: log Φ(s (u − c)/σ) with s = −1 (upper bound c) or +1 (lower bound c)."""

    _sign = 0.0
    _name = ""
    std = Param()

    def __init__(self, bound, std):
        super().__init__(1)
        self._declare(self._name, ())
        self._declare("std", ())
        self.set(**{self._name: bound, "std": std})

    def _validate(self, name, a):
        return positive("std", a) if name == "std" else a

    def _z(self, U):
        return self._sign * (U[:, 0] - self._p[self._name]) / self.std

    def log_prob(self, U):
        return log_ndtr(self._z(self._rows(U)))

    def log_prob_and_grad(self, U):
        value, ratio = log_ndtr_and_ratio(self._z(self._rows(U)))
        return value, (self._sign * ratio / self.std)[:, None]

    def param_grad(self, U):
        z = self._z(self._rows(U))
        k = log_ndtr_and_ratio(z)[1] / self.std
        return {self._name: -self._sign * k, "std": -k * z}


class UpperBound(_Bound):
    """Soft u ≤ b on a scalar u (U: (N, 1)): log Φ((b − u)/σ). param_grad names: `upper`, `std` (N,)."""

    _sign = -1.0
    _name = "upper"
    upper = Param()


class LowerBound(_Bound):
    """Soft u ≥ a on a scalar u (U: (N, 1)): log Φ((u − a)/σ). param_grad names: `lower`, `std` (N,)."""

    _sign = 1.0
    _name = "lower"
    lower = Param()


class SoftBox(Expert):
    """Soft box a ≤ u ≤ b (e.g. joint limits): Σ_i [log Φ((b_i − u_i)/σ_i) + log Φ((u_i − a_i)/σ_i)].

    lower a, upper b: (d,) (a scalar is a 1-D box), a < b checked; std σ: a scalar shared by all
    coordinates or one per coordinate (d,). param_grad names: `lower` (N, d), `upper` (N, d),
    `std` (N,) or (N, d).
    """

    lower = Param()
    upper = Param()
    std = Param()

    def __init__(self, lower, upper, std):
        a = np.atleast_1d(check_finite("lower", lower))
        b = np.atleast_1d(check_finite("upper", upper))
        if a.ndim > 2 or a.shape[-1:] != b.shape[-1:]:
            raise ValueError(f"lower and upper must have shapes (d,) or (N, d) with the same d, got {a.shape} and {b.shape}")
        super().__init__(a.shape[-1])
        self._declare("lower", (self.dim,))
        self._declare("upper", (self.dim,))
        self._declare("std", _std_shape(std, self.dim))
        self.set(lower=a, upper=b, std=std)

    def _validate(self, name, a):
        return positive("std", a) if name == "std" else a

    def _check(self, params):
        bad = ~(params["lower"] < params["upper"])
        if np.any(bad):
            raise ValueError(f"lower must be < upper in every coordinate; fails at {tuple(np.argwhere(bad)[0])}")

    def _z(self, U):
        s = self._col("std") if self._shape["std"] == () else self.std
        return (self.upper - U) / s, (U - self.lower) / s, s

    def log_prob(self, U):
        zu, zl, _ = self._z(self._rows(U))
        return np.sum(log_ndtr(zu) + log_ndtr(zl), axis=1)

    def log_prob_and_grad(self, U):
        zu, zl, s = self._z(self._rows(U))
        vu, ru = log_ndtr_and_ratio(zu)
        vl, rl = log_ndtr_and_ratio(zl)
        return np.sum(vu + vl, axis=1), (rl - ru) / s

    def param_grad(self, U):
        zu, zl, s = self._z(self._rows(U))
        ru = log_ndtr_and_ratio(zu)[1] / s
        rl = log_ndtr_and_ratio(zl)[1] / s
        gs = -(ru * zu + rl * zl)
        return {
            "lower": -rl,
            "upper": ru,
            "std": np.sum(gs, axis=1) if self._shape["std"] == () else gs,
        }


def _orientation(v):
    """+1 for counter-clockwise vertices (V, 2), −1 for clockwise (per polygon for (N, V, 2)): the sign of the shoelace area."""
    x, y = v[..., 0], v[..., 1]
    area2 = np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1)
    return np.where(area2 >= 0, 1.0, -1.0)


class ConvexPolygon(Expert):
    """Soft point-in-convex-polygon for u ∈ R²: Σ_edges log Φ((b_e − n_eᵀ u)/σ), n_e unit outward normals.

    vertices: (V, 2), V ≥ 3, in either orientation (kept as given; the orientation is detected), strictly
    convex (no repeated or collinear vertices, no self-intersection). Edge e runs from vertex e to
    vertex e+1 (cyclically): n_e = o (t_y, −t_x)/|t| with t = v_{e+1} − v_e and o = +1 counter-clockwise,
    −1 clockwise; b_e = n_eᵀ v_e. param_grad names: `vertices` (N, V, 2), `std` (N,).
    """

    vertices = Param()
    std = Param()

    def __init__(self, vertices, std):
        v = check_finite("vertices", vertices)
        if v.ndim not in (2, 3) or v.shape[-1] != 2:
            raise ValueError(f"vertices must have shape (V, 2) or (N, V, 2), got {v.shape}")
        if v.shape[-2] < 3:
            raise ValueError(f"a polygon needs at least 3 vertices, got {v.shape[-2]}")
        super().__init__(2)
        self._declare("vertices", v.shape[-2:])
        self._declare("std", ())
        self.set(vertices=v, std=std)

    def _validate(self, name, a):
        if name == "std":
            return positive("std", a)
        t = np.roll(a, -1, axis=-2) - a
        length = np.linalg.norm(t, axis=-1)
        scale = np.max(np.abs(a)) + 1e-300
        if np.any(length <= 1e-12 * scale):
            i = np.argwhere(length <= 1e-12 * scale)[0][-1]
            raise ValueError(f"vertices describe a degenerate polygon: edge {i} (vertices {i} and {(i + 1) % a.shape[-2]}) has zero length")
        tn = np.roll(t, -1, axis=-2)  # turn at vertex e+1 between edges e and e+1
        cross = t[..., 0] * tn[..., 1] - t[..., 1] * tn[..., 0]
        sine = cross / (length * np.roll(length, -1, axis=-1))
        s = sine * _orientation(a)[..., None]
        if np.any(np.abs(sine) <= 1e-9):
            i = np.argwhere(np.abs(sine) <= 1e-9)[0][-1]
            raise ValueError(f"vertices describe a degenerate polygon: vertex {(i + 1) % a.shape[-2]} is collinear with its neighbours")
        if np.any(s < 0):
            i = np.argwhere(s < 0)[0][-1]
            raise ValueError(f"vertices describe a non-convex polygon: it turns the wrong way at vertex {(i + 1) % a.shape[-2]}")
        turning = np.sum(np.arctan2(np.abs(cross), np.sum(t * tn, axis=-1)), axis=-1)
        if np.any(np.abs(turning - 2 * np.pi) > 1e-6):
            raise ValueError("vertices describe a non-convex polygon: its boundary winds more than once (self-intersecting)")
        return a

    def _edges(self):
        """(t, |t|, o, n, b): edge vectors, lengths, orientation, unit outward normals, offsets."""
        v = self.vertices
        t = np.roll(v, -1, axis=-2) - v
        length = np.linalg.norm(t, axis=-1)
        o = _orientation(v)
        n = (np.asarray(o)[..., None, None] / length[..., None]) * np.stack([t[..., 1], -t[..., 0]], axis=-1)
        return t, length, o, n, np.sum(n * v, axis=-1)

    @property
    def normals(self):
        """Unit outward edge normals n_e: (V, 2) or (N, V, 2)."""
        return self._edges()[3]

    @property
    def offsets(self):
        """Edge offsets b_e = n_eᵀ v_e: (V,) or (N, V); inside is n_eᵀ u ≤ b_e for every e."""
        return self._edges()[4]

    def _z(self, U):
        """z_e = (b_e − n_eᵀ u)/σ: (N, V), and the edges."""
        edges = self._edges()
        n, b = edges[3], edges[4]
        nu = U @ n.T if n.ndim == 2 else np.einsum("nd,ned->ne", U, n)
        return (b - nu) / self._col("std"), edges

    def log_prob(self, U):
        return np.sum(log_ndtr(self._z(self._rows(U))[0]), axis=1)

    def log_prob_and_grad(self, U):
        z, edges = self._z(self._rows(U))
        n = edges[3]
        value, ratio = log_ndtr_and_ratio(z)
        k = ratio / self._col("std")
        grad = -(k @ n) if n.ndim == 2 else -np.einsum("ne,ned->nd", k, n)
        return np.sum(value, axis=1), grad

    def param_grad(self, U):
        U = self._rows(U)
        z, (t, length, o, n, _) = self._z(U)
        k = log_ndtr_and_ratio(z)[1] / self._col("std")  # d log p / d s_e, s_e = n_eᵀ (v_e − u)
        # s_e = o g / |t| with g = t_y w_x − t_x w_y, w = v_e − u:
        # ds/dw = n_e, ds/dt = o (Rᵀw/|t| − g t/|t|³) with Rᵀw = (−w_y, w_x); t = v_{e+1} − v_e.
        w = self.vertices - U[:, None, :]
        g = t[..., 1] * w[..., 0] - t[..., 0] * w[..., 1]
        Rw = np.stack([-w[..., 1], w[..., 0]], axis=-1)
        oc = np.asarray(o)[..., None, None]
        ds_dt = oc * (Rw / length[..., None] - (g / length**3)[..., None] * t)
        kk = k[..., None]
        G = kk * (n - ds_dt) + np.roll(kk * ds_dt, 1, axis=1)
        return {"vertices": G, "std": -np.sum(k * z, axis=1)}


class HalfPlanes(Expert):
    """Soft intersection of half-planes n_eᵀ u ≤ b_e in R²: Σ_e log Φ((b_e − n_eᵀ u)/σ).

    normals (E, 2) (used as given; unit normals make σ a distance), offsets (E,), std σ (scalar); normals and
    offsets may be per sample, (N, E, 2) and (N, E). param_grad names: normals (N, E, 2), offsets (N, E),
    std (N,)."""

    normals = Param()
    offsets = Param()
    std = Param()

    def __init__(self, normals, offsets, std):
        n = check_finite("normals", normals)
        if n.ndim not in (2, 3) or n.shape[-1] != 2:
            raise ValueError(f"normals must have shape (E, 2) or (N, E, 2), got {n.shape}")
        super().__init__(2)
        E = n.shape[-2]
        self._declare("normals", (E, 2))
        self._declare("offsets", (E,))
        self._declare("std", ())
        self.set(normals=n, offsets=offsets, std=std)

    def _validate(self, name, a):
        return positive("std", a) if name == "std" else a

    def _z(self, U):
        n = self.normals
        nu = U @ n.T if n.ndim == 2 else np.einsum("nd,ned->ne", U, n)
        return (self.offsets - nu) / self._col("std")

    def log_prob(self, U):
        return np.sum(log_ndtr(self._z(self._rows(U))), axis=1)

    def log_prob_and_grad(self, U):
        z = self._z(self._rows(U))
        value, ratio = log_ndtr_and_ratio(z)
        k = ratio / self._col("std")
        n = self.normals
        return np.sum(value, axis=1), -(k @ n) if n.ndim == 2 else -np.einsum("ne,ned->nd", k, n)

    def param_grad(self, U):
        U = self._rows(U)
        z = self._z(U)
        k = log_ndtr_and_ratio(z)[1] / self._col("std")
        return {"normals": -k[..., None] * U[:, None, :], "offsets": k, "std": -np.sum(k * z, axis=1)}
