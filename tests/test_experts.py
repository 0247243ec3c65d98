"""Experts: values against scipy, every gradient against central finite differences, stability far
outside, and validation of bad input."""

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import multivariate_normal, norm

from pinvi.errors import NonFiniteError
from pinvi.experts import (
    ConvexPolygon,
    Gaussian,
    HalfPlane,
    LowerBound,
    MatrixBinghamVonMisesFisher,
    SoftBox,
    UniGauss,
    UpperBound,
    log_ndtr_and_ratio,
    rotation_gaussian,
)

H = 1e-6
RTOL = 1e-5


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def assert_close(analytic, fd, value_scale, what):
    """analytic ≈ fd to RTOL, with an absolute floor for the finite-difference round-off (≈ 1e-10 |f|)."""
    atol = 1e-7 * max(1.0, value_scale)
    np.testing.assert_allclose(analytic, fd, rtol=RTOL, atol=atol, err_msg=what)


def check_input_grad(expert, U):
    value, grad = expert.log_prob_and_grad(U)
    assert value.shape == (len(U),) and grad.shape == U.shape
    np.testing.assert_allclose(value, expert.log_prob(U), rtol=1e-12, atol=1e-12)
    fd = np.empty_like(U)
    for j in range(U.shape[1]):
        E = np.zeros_like(U)
        E[:, j] = H
        fd[:, j] = (expert.log_prob(U + E) - expert.log_prob(U - E)) / (2 * H)
    assert_close(grad, fd, np.max(np.abs(value)), "d log p / d u")
    assert np.max(np.abs(grad)) > 1e-3  # a test point where the gradient is not trivially zero


def check_param_grads(expert, U, skip=lambda name, idx: False):
    """Every entry of param_grad against central differences; returns the names checked."""
    grads = expert.param_grad(U)
    params = expert.params
    assert set(grads) == set(params)
    scale = np.max(np.abs(expert.log_prob(U)))
    for name, value in params.items():
        shape = grads[name].shape[1:]
        assert grads[name].shape == (len(U),) + shape
        per_sample = value.ndim == len(shape) + 1
        if per_sample:
            assert value.shape[0] == len(U)
        for idx in np.ndindex(*shape):
            if skip(name, idx):
                continue
            key = (slice(None),) + idx if per_sample else idx
            vp, vm = value.copy(), value.copy()
            vp[key] += H
            vm[key] -= H
            expert.set(**{name: vp})
            fp = expert.log_prob(U)
            expert.set(**{name: vm})
            fm = expert.log_prob(U)
            expert.set(**{name: value})
            assert_close(grads[name][(slice(None),) + idx], (fp - fm) / (2 * H), scale, f"d log p / d {name}{idx}")
    return set(grads)


def check_all_grads(expert, U, **kw):
    check_input_grad(expert, U)
    return check_param_grads(expert, U, **kw)


def random_spd(rng, d):
    A = rng.normal(size=(d, d))
    return A @ A.T + 0.5 * np.eye(d)


# -- Gaussian ---------------------------------------------------------------------------------------------


def test_gaussian_values_match_scipy(rng):
    d, n = 3, 6
    m, U = rng.normal(size=d), rng.normal(size=(n, d))
    S = random_spd(rng, d)
    s = rng.uniform(0.3, 2.0, size=d)
    np.testing.assert_allclose(Gaussian(m, std=0.7).log_prob(U), multivariate_normal(m, 0.49 * np.eye(d)).logpdf(U), rtol=1e-12)
    np.testing.assert_allclose(Gaussian(m, std=s).log_prob(U), multivariate_normal(m, np.diag(s**2)).logpdf(U), rtol=1e-12)
    np.testing.assert_allclose(Gaussian(m, cov=S).log_prob(U), multivariate_normal(m, S).logpdf(U), rtol=1e-12)
    np.testing.assert_allclose(Gaussian(m, chol=np.linalg.cholesky(S)).log_prob(U), multivariate_normal(m, S).logpdf(U), rtol=1e-12)
    # per-sample mean and covariance
    M = rng.normal(size=(n, d))
    Ss = np.stack([random_spd(rng, d) for _ in range(n)])
    want = [multivariate_normal(M[i], Ss[i]).logpdf(U[i]) for i in range(n)]
    np.testing.assert_allclose(Gaussian(M, cov=Ss).log_prob(U), want, rtol=1e-12)
    g = Gaussian(M, std=1.0)
    g.std = s_n = rng.uniform(0.3, 2.0, size=n)
    want = [multivariate_normal(M[i], s_n[i] ** 2 * np.eye(d)).logpdf(U[i]) for i in range(n)]
    np.testing.assert_allclose(g.log_prob(U), want, rtol=1e-12)
    assert g.kind == "isotropic" and g.cov.shape == (n, d, d)
    np.testing.assert_allclose(g.cov[2], s_n[2] ** 2 * np.eye(d))


@pytest.mark.parametrize("kind", ["isotropic", "diagonal", "full"])
@pytest.mark.parametrize("per_sample", [False, True])
def test_gaussian_gradients(rng, kind, per_sample):
    d, n = 3, 5
    lead = (n,) if per_sample else ()
    m = rng.normal(size=lead + (d,))
    U = rng.normal(size=(n, d))
    if kind == "isotropic":
        g = Gaussian(m, std=0.8)
        if per_sample:
            g.std = rng.uniform(0.5, 1.5, size=n)
        names = check_all_grads(g, U)
        assert names == {"mean", "std"}
    elif kind == "diagonal":
        g = Gaussian(m, std=rng.uniform(0.5, 1.5, size=lead + (d,)))
        assert check_all_grads(g, U) == {"mean", "std"}
    else:
        S = np.stack([random_spd(rng, d) for _ in range(n)]) if per_sample else random_spd(rng, d)
        g = Gaussian(m, cov=S)
        assert check_all_grads(g, U, skip=lambda name, idx: name == "chol" and idx[0] < idx[1]) == {"mean", "chol"}
        G = g.param_grad(U)["chol"]
        assert np.all(np.triu(G, 1) == 0) and np.all(np.abs(G[:, *np.tril_indices(d)]) > 0)
    assert g.kind == kind


def test_gaussian_chol_with_negative_diagonal_is_a_valid_covariance(rng):
    d = 3
    L = np.linalg.cholesky(random_spd(rng, d)) @ np.diag([1.0, -1.0, 1.0])
    m, U = rng.normal(size=d), rng.normal(size=(4, d))
    g = Gaussian(m, chol=L)
    np.testing.assert_allclose(g.log_prob(U), multivariate_normal(m, L @ L.T).logpdf(U), rtol=1e-12)
    check_all_grads(g, U, skip=lambda name, idx: name == "chol" and idx[0] < idx[1])


def test_gaussian_cov_assignment_and_per_sample_mean(rng):
    d, n = 2, 4
    g = Gaussian(np.zeros(d), cov=np.eye(d))
    S = random_spd(rng, d)
    g.cov = S
    np.testing.assert_allclose(g.cov, S, rtol=1e-12)
    Y, U = rng.normal(size=(n, d)), rng.normal(size=(n, d))
    g.mean = Y
    assert g.n_samples == n and g.per_sample("mean")
    np.testing.assert_allclose(g.log_prob(U), [multivariate_normal(Y[i], S).logpdf(U[i]) for i in range(n)], rtol=1e-12)
    with pytest.raises(ValueError, match="U has 3 rows.*N = 4"):
        g.log_prob(U[:3])
    g.mean = np.zeros(d)  # back to shared: any N works again
    assert g.n_samples is None and g.log_prob(U[:3]).shape == (3,)


def test_gaussian_far_outside_is_finite():
    g = Gaussian(np.zeros(2), std=1e-3)
    value, grad = g.log_prob_and_grad(np.array([[1e4, -1e4]]))
    assert np.isfinite(value).all() and np.isfinite(grad).all()
    np.testing.assert_allclose(value, -0.5 * 2e8 / 1e-6 - 2 * np.log(1e-3) - np.log(2 * np.pi), rtol=1e-12)


def test_gaussian_bad_input(rng):
    with pytest.raises(ValueError, match="std must be > 0"):
        Gaussian(np.zeros(2), std=0.0)
    with pytest.raises(ValueError, match="std must be > 0"):
        Gaussian(np.zeros(2), std=[1.0, -0.1])
    with pytest.raises(ValueError, match="not positive definite"):
        Gaussian(np.zeros(2), cov=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="symmetric"):
        Gaussian(np.zeros(2), cov=[[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(ValueError, match="lower triangular"):
        Gaussian(np.zeros(2), chol=[[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(ValueError, match="exactly one of cov, std or chol"):
        Gaussian(np.zeros(2))
    with pytest.raises(ValueError, match="exactly one of cov, std or chol"):
        Gaussian(np.zeros(2), cov=np.eye(2), std=1.0)
    with pytest.raises(NonFiniteError, match="mean"):
        Gaussian([0.0, np.nan], std=1.0)
    g = Gaussian(np.zeros(2), std=1.0)
    with pytest.raises(ValueError, match=r"U must have shape \(N, 2\)"):
        g.log_prob(np.zeros((4, 3)))
    with pytest.raises(NonFiniteError, match="U has 1 non-finite"):
        g.log_prob_and_grad(np.array([[0.0, np.inf]]))
    with pytest.raises(ValueError, match=r"mean must have shape \(2,\) or \(N, 2\)"):
        g.mean = np.zeros(3)
    with pytest.raises(ValueError, match="std must be > 0"):
        g.std = -1.0
    assert g.std == 1.0  # a failed assignment changes nothing
    with pytest.raises(ValueError, match="disagree on the number of samples"):
        g.set(mean=np.zeros((3, 2)), std=np.ones(4))
    with pytest.raises(ValueError, match="cov can be assigned only on a full-covariance"):
        g.cov = np.eye(2)
    with pytest.raises(AttributeError, match="no parameter 'chol'"):
        g.chol
    with pytest.raises(KeyError, match="no parameter"):
        g.set(sigma=1.0)


# -- Matrix Bingham–von Mises–Fisher and rotation targets -------------------------------------------------


def test_bmf_value_is_the_trace_formula_and_flattening_is_row_major(rng):
    A, B, C = rng.normal(size=(3, 3, 3))
    X = Rotation.random(5, random_state=1).as_matrix()
    bmf = MatrixBinghamVonMisesFisher(A, B, C)
    want = [np.trace(C.T @ x + B @ x.T @ A @ x) for x in X]
    np.testing.assert_allclose(bmf.log_prob(X.reshape(5, 9)), want, rtol=1e-12)
    E = np.zeros((3, 3))
    E[0, 1] = 1.0
    U = rng.normal(size=(4, 9))
    np.testing.assert_allclose(MatrixBinghamVonMisesFisher(C=E).log_prob(U), U[:, 1], rtol=1e-15)


@pytest.mark.parametrize("per_sample", [False, True])
def test_bmf_gradients(rng, per_sample):
    n = 4
    lead = (n,) if per_sample else ()
    A, B, C = (rng.normal(size=lead + (3, 3)) for _ in range(3))
    bmf = MatrixBinghamVonMisesFisher(A, B, C)
    U = Rotation.random(n, random_state=2).as_matrix().reshape(n, 9) + 0.1 * rng.normal(size=(n, 9))
    assert check_all_grads(bmf, U) == {"A", "B", "C"}


def test_bmf_non_square_shape(rng):
    A, B, C = rng.normal(size=(2, 2)), rng.normal(size=(3, 3)), rng.normal(size=(2, 3))
    bmf = MatrixBinghamVonMisesFisher(A, B, C)
    assert bmf.dim == 6 and bmf.shape == (2, 3)
    X = rng.normal(size=(3, 2, 3))
    np.testing.assert_allclose(bmf.log_prob(X.reshape(3, 6)), [np.trace(C.T @ x + B @ x.T @ A @ x) for x in X], rtol=1e-12)
    check_all_grads(bmf, X.reshape(3, 6))


def test_rotation_gaussian_matches_trace_form(rng):
    sigma = 0.05
    X = Rotation.random(8, random_state=3).as_matrix()
    g = rotation_gaussian(np.eye(3), sigma)
    want = (np.trace(X, axis1=1, axis2=2) - 3) / sigma**2 - 4.5 * np.log(2 * np.pi * sigma**2)
    np.testing.assert_allclose(g.log_prob(X.reshape(8, 9)), want, rtol=1e-12)
    np.testing.assert_allclose(g.log_prob(X.reshape(8, 9)), multivariate_normal(np.eye(3).ravel(), sigma**2 * np.eye(9)).logpdf(X.reshape(8, 9)), rtol=1e-12)


def test_bmf_with_linear_term_differs_from_rotation_gaussian_by_a_constant(rng):
    sigma = 0.3
    Rt = Rotation.random(random_state=4).as_matrix()
    X = Rotation.random(10, random_state=5).as_matrix().reshape(10, 9)
    diff = MatrixBinghamVonMisesFisher(C=Rt / sigma**2).log_prob(X) - rotation_gaussian(Rt, sigma).log_prob(X)
    assert np.ptp(diff) < 1e-10 * np.max(np.abs(diff))
    np.testing.assert_allclose(diff, 3 / sigma**2 + 4.5 * np.log(2 * np.pi * sigma**2), rtol=1e-12)


def test_rotation_gaussian_per_sample_targets(rng):
    n, sigma = 5, 0.1
    Rt = Rotation.random(n, random_state=6).as_matrix()
    X = Rotation.random(n, random_state=7).as_matrix()
    g = rotation_gaussian(Rt, sigma)
    want = (np.einsum("nij,nij->n", Rt, X) - 3) / sigma**2 - 4.5 * np.log(2 * np.pi * sigma**2)
    np.testing.assert_allclose(g.log_prob(X.reshape(n, 9)), want, rtol=1e-12)


def test_bmf_and_rotation_bad_input(rng):
    with pytest.raises(ValueError, match=r"A must have shape \(3, 3\)"):
        MatrixBinghamVonMisesFisher(A=np.zeros((2, 2)), C=np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"U must have shape \(N, 9\)"):
        MatrixBinghamVonMisesFisher().log_prob(np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="target must be a rotation matrix"):
        rotation_gaussian(2 * np.eye(3), 0.1)
    with pytest.raises(ValueError, match="target must be a rotation matrix"):
        rotation_gaussian(-np.eye(3), 0.1)
    with pytest.raises(ValueError, match="std must be > 0"):
        rotation_gaussian(np.eye(3), -0.1)


# -- normal-CDF inequality experts ------------------------------------------------------------------------


def test_log_ndtr_ratio_is_accurate_and_finite_everywhere():
    z = np.linspace(-8, 8, 33)
    logcdf, ratio = log_ndtr_and_ratio(z)
    np.testing.assert_allclose(logcdf, norm.logcdf(z), rtol=1e-12)
    np.testing.assert_allclose(ratio, norm.pdf(z) / norm.cdf(z), rtol=1e-10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        logcdf, ratio = log_ndtr_and_ratio(np.array([-40.0, -1e4, 40.0, 1e4]))
    assert np.all(np.isfinite(logcdf)) and np.all(np.isfinite(ratio))
    for i, zz in enumerate([-40.0, -1e4]):  # Mills ratio asymptotics: φ/Φ = |z| / (1 − z⁻² + 3z⁻⁴ − 15z⁻⁶ …)
        np.testing.assert_allclose(ratio[i], -zz / (1 - zz**-2 + 3 * zz**-4 - 15 * zz**-6), rtol=1e-10)
    np.testing.assert_allclose(logcdf[:2], [norm.logcdf(-40.0), -0.5e8 - np.log(1e4) - 0.5 * np.log(2 * np.pi)], rtol=1e-12)
    assert ratio[2] < 1e-290 and ratio[3] < 1e-290 and logcdf[3] == 0.0


@pytest.mark.parametrize("per_sample", [False, True])
def test_half_plane(rng, per_sample):
    n, d = 6, 3
    lead = (n,) if per_sample else ()
    w, b = rng.normal(size=lead + (d,)), rng.normal(size=lead)
    e = HalfPlane(w, b, 0.7)
    if per_sample:
        e.std = rng.uniform(0.5, 1.5, size=n)
    U = rng.normal(size=(n, d))
    s = e.std if per_sample else 0.7
    np.testing.assert_allclose(e.log_prob(U), norm.logcdf((b - np.sum(U * w, axis=-1)) / s), rtol=1e-12)
    assert check_all_grads(e, U) == {"normal", "offset", "std"}


def test_bounds(rng):
    n = 7
    U = rng.normal(size=(n, 1))
    up, lo = UpperBound(0.3, 0.4), LowerBound(-0.2, 0.6)
    np.testing.assert_allclose(up.log_prob(U), norm.logcdf((0.3 - U[:, 0]) / 0.4), rtol=1e-12)
    np.testing.assert_allclose(lo.log_prob(U), norm.logcdf((U[:, 0] + 0.2) / 0.6), rtol=1e-12)
    assert check_all_grads(up, U) == {"upper", "std"}
    assert check_all_grads(lo, U) == {"lower", "std"}
    lo.set(lower=rng.normal(size=n), std=rng.uniform(0.3, 1.0, size=n))  # per sample
    np.testing.assert_allclose(lo.log_prob(U), norm.logcdf((U[:, 0] - lo.lower) / lo.std), rtol=1e-12)
    check_all_grads(lo, U)


@pytest.mark.parametrize("std_kind", ["scalar", "vector", "per_sample"])
def test_soft_box(rng, std_kind):
    n, d = 5, 4
    a = rng.uniform(-2, -0.5, size=d)
    b = rng.uniform(0.5, 2, size=d)
    std = {"scalar": 0.3, "vector": rng.uniform(0.2, 0.6, size=d), "per_sample": rng.uniform(0.2, 0.6, size=(n, d))}[std_kind]
    box = SoftBox(a, b, std)
    U = rng.uniform(-2.5, 2.5, size=(n, d))
    s = np.broadcast_to(std, (n, d))
    np.testing.assert_allclose(box.log_prob(U), np.sum(norm.logcdf((b - U) / s) + norm.logcdf((U - a) / s), axis=1), rtol=1e-12)
    assert check_all_grads(box, U) == {"lower", "upper", "std"}
    assert box.param_grad(U)["std"].shape == ((n,) if std_kind == "scalar" else (n, d))
    box.set(lower=a + 0.1 * rng.normal(size=(n, d)), upper=b + 0.1 * rng.normal(size=(n, d)))  # per-sample bounds
    check_all_grads(box, U)


def test_inequalities_far_outside_are_finite():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        box = SoftBox([-np.pi], [np.pi], 0.05)
        U = np.array([[np.pi + 2.0], [-np.pi - 1e3], [0.0]])  # z = −40, −2e4 outside, +63 inside
        value, grad = box.log_prob_and_grad(U)
        pg = box.param_grad(U)
        assert np.all(np.isfinite(value)) and np.all(np.isfinite(grad)) and all(np.all(np.isfinite(g)) for g in pg.values())
        np.testing.assert_allclose(value[0], norm.logcdf(-40.0), rtol=1e-12)
        np.testing.assert_allclose(grad[:2, 0], [-40.0 / 0.05, 2e4 / 0.05], rtol=1e-3)  # ≈ |z|/σ pulling back inside
        assert abs(grad[2, 0]) < 1e-200
        hp = HalfPlane([0.0, 1.0], 0.0, 0.01)
        value, grad = hp.log_prob_and_grad(np.array([[0.0, 0.4], [0.0, -0.4]]))
        np.testing.assert_allclose(value[0], norm.logcdf(-40.0), rtol=1e-12)
        np.testing.assert_allclose(grad[0], [0.0, -40.0 / 0.01], rtol=1e-3)
        assert value[1] == 0.0 and np.all(np.isfinite(grad))


def rectangle():
    return np.array([[-0.11, -0.135], [0.09, -0.135], [0.09, 0.135], [-0.11, 0.135]])


def test_convex_polygon_rectangle_value_and_normals(rng):
    sigma = 0.01
    poly = ConvexPolygon(rectangle(), sigma)
    np.testing.assert_allclose(poly.normals, [[0, -1], [1, 0], [0, 1], [-1, 0]], atol=1e-15)
    np.testing.assert_allclose(poly.offsets, [0.135, 0.09, 0.135, 0.11], rtol=1e-12)
    U = rng.uniform(-0.2, 0.2, size=(9, 2))
    x, y = U[:, 0], U[:, 1]
    want = norm.logcdf((0.09 - x) / sigma) + norm.logcdf((x + 0.11) / sigma) + norm.logcdf((0.135 - y) / sigma) + norm.logcdf((y + 0.135) / sigma)
    np.testing.assert_allclose(poly.log_prob(U), want, rtol=1e-12)
    clockwise = ConvexPolygon(rectangle()[::-1], sigma)  # same polygon, other orientation
    np.testing.assert_allclose(clockwise.log_prob(U), want, rtol=1e-12)
    np.testing.assert_allclose(clockwise.log_prob_and_grad(U)[1], poly.log_prob_and_grad(U)[1], rtol=1e-12)


@pytest.mark.parametrize("orientation", [1, -1])
@pytest.mark.parametrize("per_sample", [False, True])
def test_convex_polygon_gradients(rng, orientation, per_sample):
    n = 5
    angles = (2 * np.pi / 6 * np.arange(6) + rng.uniform(-0.3, 0.3, size=6))[::orientation]
    V = np.stack([np.cos(angles), 0.7 * np.sin(angles)], axis=1) + [0.2, -0.1]
    poly = ConvexPolygon(V, 0.4)
    if per_sample:
        poly.set(vertices=V + 0.05 * rng.normal(size=(n, 6, 2)), std=rng.uniform(0.3, 0.6, size=n))
    U = rng.uniform(-1.5, 1.5, size=(n, 2))
    assert check_all_grads(poly, U) == {"vertices", "std"}


def test_convex_polygon_bad_input():
    with pytest.raises(ValueError, match="non-convex"):
        ConvexPolygon([[0, 0], [2, 0], [1, 0.5], [2, 2], [0, 2]], 0.1)
    with pytest.raises(ValueError, match="non-convex.*self-intersecting"):
        star = [[np.cos(a), np.sin(a)] for a in np.pi / 2 + 4 * np.pi / 5 * np.arange(5)]
        ConvexPolygon(star, 0.1)
    with pytest.raises(ValueError, match="at least 3 vertices"):
        ConvexPolygon([[0, 0], [1, 0]], 0.1)
    with pytest.raises(ValueError, match="degenerate.*zero length"):
        ConvexPolygon([[0, 0], [1, 0], [1, 0], [0, 1]], 0.1)
    with pytest.raises(ValueError, match="degenerate.*collinear"):
        ConvexPolygon([[0, 0], [1, 0], [2, 0], [0, 1]], 0.1)
    with pytest.raises(ValueError, match="degenerate.*collinear"):
        ConvexPolygon([[0, 0], [1, 0], [2, 0]], 0.1)
    with pytest.raises(ValueError, match="std must be > 0"):
        ConvexPolygon(rectangle(), 0.0)
    with pytest.raises(ValueError, match=r"U must have shape \(N, 2\)"):
        ConvexPolygon(rectangle(), 0.1).log_prob(np.zeros((3, 3)))


def test_inequality_bad_input():
    with pytest.raises(ValueError, match="lower must be < upper"):
        SoftBox([0.0, 1.0], [1.0, 1.0], 0.1)
    box = SoftBox([0.0, 0.0], [1.0, 1.0], 0.1)
    with pytest.raises(ValueError, match="lower must be < upper"):
        box.lower = [0.0, 2.0]
    box.set(lower=[1.5, 1.5], upper=[2.0, 2.0])  # moving both at once past the old bounds is fine
    with pytest.raises(ValueError, match="std must be > 0"):
        SoftBox([0.0], [1.0], -0.1)
    with pytest.raises(ValueError, match=r"std must be a scalar or have shape \(2,\)"):
        SoftBox([0.0, 0.0], [1.0, 1.0], [0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="std must be > 0"):
        UpperBound(1.0, 0.0)
    with pytest.raises(ValueError, match="std must be > 0"):
        HalfPlane([1.0, 0.0], 0.0, -1.0)
    with pytest.raises(ValueError, match="normal must be nonzero"):
        HalfPlane([0.0, 0.0], 0.0, 1.0)
    with pytest.raises(NonFiniteError, match="offset"):
        HalfPlane([1.0, 0.0], np.nan, 1.0)
    with pytest.raises(NonFiniteError, match="U"):
        LowerBound(0.0, 1.0).log_prob([[np.nan]])


# -- Uni-Gauss --------------------------------------------------------------------------------------------


def test_unigauss_value_and_wide_width(rng):
    d, n, pi = 2, 6, 0.9
    m = rng.normal(size=d)
    task = Gaussian(m, std=0.1)
    ug = UniGauss(task, pi, Gaussian(m, std=0.5))
    U = m + 0.3 * rng.normal(size=(n, d))
    def direct(ws):
        return np.log(pi * multivariate_normal(m, 0.01 * np.eye(d)).pdf(U) + (1 - pi) * multivariate_normal(m, ws**2 * np.eye(d)).pdf(U))
    np.testing.assert_allclose(ug.log_prob(U), direct(0.5), rtol=1e-12)
    ug.wide.std = 1.0  # widen the "uniform" part during optimisation
    np.testing.assert_allclose(ug.log_prob(U), direct(1.0), rtol=1e-12)
    ug.set(**{"wide.std": 2.0, "weight": pi})
    np.testing.assert_allclose(ug.log_prob(U), direct(2.0), rtol=1e-12)
    by_number = UniGauss(Gaussian(m, std=0.1), pi, 2.0)
    np.testing.assert_allclose(by_number.log_prob(U), direct(2.0), rtol=1e-12)


@pytest.mark.parametrize("per_sample", [False, True])
def test_unigauss_gradients(rng, per_sample):
    d, n = 3, 5
    m = rng.normal(size=(n, d)) if per_sample else rng.normal(size=d)
    ug = UniGauss(Gaussian(m, std=0.4), 0.7, Gaussian(m, std=1.2))
    if per_sample:
        ug.weight = rng.uniform(0.2, 0.9, size=n)
    U = rng.normal(size=(n, d)) * 0.6 + (m if per_sample else m[None])
    names = check_all_grads(ug, U)
    assert names == {"weight", "expert.mean", "expert.std", "wide.mean", "wide.std"}
    # responsibilities sit strictly between 0 and 1 at these points, so both parts contribute
    g = ug.param_grad(U)
    assert np.all(np.abs(g["expert.mean"]) > 0) and np.all(np.abs(g["wide.mean"]) > 0)


def test_unigauss_of_inequality_expert(rng):
    n = 6
    ug = UniGauss(SoftBox([-1.0, -1.0], [1.0, 1.0], 0.1), 0.8, SoftBox([-1.0, -1.0], [1.0, 1.0], 1.0))
    U = rng.uniform(-1.5, 1.5, size=(n, 2))
    assert check_all_grads(ug, U) == {"weight", "expert.lower", "expert.upper", "expert.std", "wide.lower", "wide.upper", "wide.std"}


def test_unigauss_far_from_task_follows_the_wide_part():
    task, wide = Gaussian(np.zeros(2), std=0.01), Gaussian(np.zeros(2), std=0.5)
    ug = UniGauss(task, 0.9, wide)
    U = np.array([[3.0, -2.0], [40.0, 0.0]])
    value, grad = ug.log_prob_and_grad(U)
    wv, wg = wide.log_prob_and_grad(U)
    np.testing.assert_allclose(value, np.log(0.1) + wv, rtol=1e-12)
    np.testing.assert_allclose(grad, wg, rtol=1e-12)
    pg = ug.param_grad(U)
    np.testing.assert_allclose(pg["weight"], -1 / 0.1, rtol=1e-12)
    assert np.all(pg["expert.mean"] == 0) and np.all(np.isfinite(pg["expert.std"]))


def test_unigauss_bad_input():
    g = Gaussian(np.zeros(2), std=0.1)
    for bad in (0.0, 1.0, 1.5, -0.2):
        with pytest.raises(ValueError, match=r"weight must be in \(0, 1\)"):
            UniGauss(g, bad, 0.5)
    ug = UniGauss(g, 0.5, 0.5)
    with pytest.raises(ValueError, match=r"weight must be in \(0, 1\)"):
        ug.weight = [0.5, 1.0]
    with pytest.raises(ValueError, match="wide has dimension 3"):
        UniGauss(g, 0.5, Gaussian(np.zeros(3), std=1.0))
    with pytest.raises(ValueError, match="std must be > 0"):
        ug.wide.std = 0.0
    with pytest.raises(ValueError, match="wide must be an Expert"):
        UniGauss(SoftBox([0.0], [1.0], 0.1), 0.5, 2.0)
    ug.expert.mean = np.zeros((4, 2))
    with pytest.raises(ValueError, match="U has 3 rows"):
        ug.log_prob(np.zeros((3, 2)))


def test_log_ndtr_shortcut_deep_inside_is_exact_to_double_precision():
    from scipy.special import log_ndtr
    from pinvi.experts import log_ndtr_and_ratio
    z = np.linspace(-30.0, 60.0, 2001)
    lp, ratio = log_ndtr_and_ratio(z)
    np.testing.assert_allclose(lp, log_ndtr(z), rtol=1e-12, atol=1e-16)
    phi = np.exp(-0.5 * z**2) / np.sqrt(2 * np.pi)
    inside = z > 0
    np.testing.assert_allclose(ratio[inside], phi[inside] / np.exp(log_ndtr(z[inside])), rtol=1e-12, atol=1e-15)
