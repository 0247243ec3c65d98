"""The IK building blocks (pinvi.ik: expert curvatures, term Jacobians, the LM projection) and the robot seeding
(pinvi.inference.seeding: candidates, Laplace covariances, seed_mixture)."""

import numpy as np
import pytest

from conftest import central_jacobian
from pinvi.experts import ConvexPolygon, Gaussian, SoftBox, rotation_gaussian
from pinvi.distributions import BananaMixture, GaussianMixture
from pinvi.problems import make_problem
from pinvi.ik import expert_hessian, project, term_jacobians
from pinvi.inference.seeding import candidates, laplace_precision, seed_mixture


@pytest.fixture(scope="module")
def panda7():
    return make_problem("panda7")


# ------------------------------------------------------------------------------------------ curvature
def test_expert_hessian_gaussian_is_its_precision():
    g = Gaussian([0.5, 0.0, 0.4], std=0.05)
    U = np.random.default_rng(0).normal(size=(4, 3))
    np.testing.assert_allclose(expert_hessian(g, U), np.broadcast_to(np.eye(3) / 0.05 ** 2, (4, 3, 3)), rtol=1e-6)
    full = Gaussian(np.zeros(2), cov=[[1.0, 0.3], [0.3, 0.5]])
    np.testing.assert_allclose(expert_hessian(full, U[:, :2])[0], np.linalg.inv([[1.0, 0.3], [0.3, 0.5]]),
                               rtol=1e-6)


def test_expert_hessian_soft_box_inside_zero_outside_one_over_sigma2():
    box = SoftBox([-1.0, -1.0], [1.0, 1.0], 0.05)
    H = expert_hessian(box, np.array([[0.0, 0.5], [1.5, 0.0]]))
    assert np.all(H[0] < 1e-6)                               # deep inside: flat
    assert H[1, 0, 0] == pytest.approx(1 / 0.05 ** 2, rel=0.02)   # 10 σ beyond the bound: ≈ quadratic
    assert H[1, 1, 1] < 1e-6 and H[1, 0, 1] == 0.0


def test_expert_hessian_rotation_and_polygon_are_psd():
    rot = rotation_gaussian(np.eye(3), 0.05)
    np.testing.assert_allclose(expert_hessian(rot, np.eye(3).reshape(1, 9))[0], np.eye(9) / 0.05 ** 2, rtol=1e-6)
    poly = ConvexPolygon([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]], 0.01)
    H = expert_hessian(poly, np.array([[0.12, 0.13], [0.0, 0.0], [-0.2, 0.05]]))
    assert np.all(np.linalg.eigvalsh(H) >= -1e-9)
    assert np.linalg.eigvalsh(H[0]).max() > 1000 and np.abs(H[1]).max() < 1.0


# ------------------------------------------------------------------------------------------ term Jacobians
def test_term_jacobians_match_target_and_finite_differences(panda7):
    t = panda7.target
    X = np.random.default_rng(1).uniform(panda7.lower, panda7.upper, size=(3, 7)) * 0.5
    before = t.evaluations
    tj = term_jacobians(t, X)
    assert t.evaluations - before == 3
    lp, g = t.log_prob_and_grad(X)
    np.testing.assert_allclose(tj.log_prob, lp, rtol=1e-12)
    np.testing.assert_allclose(tj.grad, g, rtol=1e-10, atol=1e-10)
    u, _, _, J = tj.terms["gripper"]
    for n in range(3):
        num = central_jacobian(lambda x: term_jacobians(t, x[None]).terms["gripper"][0][0], X[n])
        np.testing.assert_allclose(J[n], num, rtol=1e-5, atol=1e-7)
    H = tj.gauss_newton(t, names={"gripper"})
    np.testing.assert_allclose(H, np.swapaxes(J, 1, 2) @ J / 0.05 ** 2, rtol=1e-6, atol=1e-6)


def test_term_jacobians_free_flyer_and_rotation_terms():
    p = make_problem("talos34")
    X = np.random.default_rng(2).normal(size=(2, 34)) * 0.05
    tj = term_jacobians(p.target, X)
    lp, g = p.target.log_prob_and_grad(X)
    np.testing.assert_allclose(tj.grad, g, rtol=1e-9, atol=1e-9)
    num = central_jacobian(lambda x: term_jacobians(p.target, x[None]).terms["left_sole_rot"][0][0], X[0])
    np.testing.assert_allclose(tj.terms["left_sole_rot"][3][0], num, rtol=1e-5, atol=1e-7)


# ------------------------------------------------------------------------------------------ projection
def test_project_reaches_the_gripper_target_and_counts(panda7):
    X0 = candidates(panda7, 16, seed=0)
    assert np.all((X0 >= panda7.lower) & (X0 <= panda7.upper))
    lp0 = panda7.target.log_prob(X0)
    before = panda7.target.evaluations
    X, tj, ev = project(panda7, X0, iters=12, prior_precision=0.1)
    assert ev == 16 * 13 and panda7.target.evaluations - before == ev
    F = tj.log_prob - 0.05 * np.sum((X - X0) ** 2, axis=1)
    assert np.all(F >= lp0 - 1e-9)                           # LM only keeps improving steps
    ok, _ = panda7.success(X)
    assert ok.mean() >= 0.75                                 # (a few uniform starts stall at a joint limit)
    ok0, _ = panda7.success(X0)
    assert ok0.mean() <= 0.2
    err = np.linalg.norm(tj.terms["gripper"][0] - panda7.info["gripper_target"], axis=1)
    assert np.median(err) < 0.05
    np.testing.assert_allclose(tj.log_prob, panda7.target.log_prob(X), rtol=1e-10)


def test_laplace_precision_narrow_at_joint_limits(panda7):
    X = np.zeros((1, 7))
    X[0, 6] = panda7.upper[6] - 0.02                         # joint 7 just inside its upper limit
    X[0, 3] = -1.5
    tj = term_jacobians(panda7.target, X)
    P = laplace_precision(panda7, X, tj, cov_scale=0.25, edge_z=3.0, edge_margin=0.1)
    H = tj.gauss_newton(panda7.target)
    prior = np.diag(P[0] - H[0])
    assert prior[6] == pytest.approx((3.0 / 0.12) ** 2, rel=1e-6)
    assert prior[0] == pytest.approx((3.0 / (panda7.upper[0] + 0.1)) ** 2, rel=1e-6)   # 2.9 rad from a limit
    P0 = laplace_precision(panda7, X, tj, cov_scale=0.25, edge_z=0)
    w = panda7.upper - panda7.lower
    np.testing.assert_allclose(np.diag(P0[0] - H[0]), 1 / (0.25 * w) ** 2, rtol=1e-6)


# ------------------------------------------------------------------------------------------ seed_mixture
def test_seed_mixture_panda(panda7):
    before = panda7.target.evaluations
    q, ev, info = seed_mixture(panda7, 6, "gaussian", seed=3, iters=15, cov_factor=1.0, return_info=True)
    assert isinstance(q, GaussianMixture) and q.n_components == 6 and q.dim == 7
    assert ev == 12 * 16 and panda7.target.evaluations - before == ev
    assert info["success"][info["picked"]].all()
    np.testing.assert_allclose(q.weights, np.full(6, 1 / 6))
    ok, _ = panda7.success(q.means)
    assert ok.all()
    # Laplace: across the target (J Σ Jᵀ) the TCP moves by σ = 0.05, a little less for the prior;
    # along the null space (e.g. the wrist, joint 7) the component is wide
    J = term_jacobians(panda7.target, q.means).terms["gripper"][3]
    ev_tcp = np.linalg.eigvalsh(J @ q.covariances @ np.swapaxes(J, 1, 2))
    assert np.all(ev_tcp < 0.05 ** 2) and np.all(ev_tcp[:, -1] > 0.6 * 0.05 ** 2), ev_tcp   # (near-singular
    # directions of J are held by the prior instead)
    assert np.median(np.sqrt(q.covariances[:, 6, 6])) > 0.2
    narrow, _ = seed_mixture(panda7, 6, "gaussian", seed=3, iters=15, cov_factor=1.0, cov_scale=0.03)
    S = narrow.sample(3000, rng=np.random.default_rng(0))
    tcp = panda7.target.evaluate_terms(S, grad=False)["gripper"][0]
    sd = np.sqrt(np.mean(np.sum((tcp - panda7.info["gripper_target"]) ** 2, axis=1)) / 3)
    assert 0.025 < sd < 0.055, sd
    q2, _ = seed_mixture(panda7, 6, "gaussian", seed=3, iters=15, cov_factor=1.0)
    np.testing.assert_array_equal(q.means, q2.means)
    q3, _ = seed_mixture(panda7, 6, "banana", seed=4, iters=15)
    assert isinstance(q3, BananaMixture) and not np.allclose(q3.means, q.means)
    assert np.all(q3.params["kappa"] == 0)


def test_seed_mixture_validates(panda7):
    with pytest.raises(ValueError):
        seed_mixture(panda7, 0)
    with pytest.raises(ValueError):
        seed_mixture(panda7, 3, "student")
    with pytest.raises(ValueError):
        seed_mixture(panda7, 5, n_candidates=4)
