"""The IK solver (pinvi.ik.solve_ik): its curvature and steps against finite differences of the residuals, joint
limits, priorities, convergence by the problems' success checks, bad input; the warm starts and the polish of
conditional samples (pinvi.inference.warmstart)."""

import numpy as np
import pytest

from conftest import central_jacobian
from pinvi.distributions import ConditionalGaussianMixture, GaussianMixture
from pinvi.distributions.product import observe
from pinvi.errors import NonFiniteError
from pinvi.experts import (ConvexPolygon, Gaussian, HalfPlane, HalfPlanes, LowerBound, SoftBox, UniGauss, UpperBound,
                           rotation_gaussian)
from pinvi.ik import expert_hessian, project, solve_ik, term_jacobians, whitened_jacobian
from pinvi.inference.warmstart import (ConditionalStarts, LinearisedProduct, drop_terms, polish, posture_starts,
                                       uniform_starts)
from pinvi.problems import make_problem
from pinvi.target import Target


@pytest.fixture(scope="module")
def panda7c():
    return make_problem("panda7c")


@pytest.fixture(scope="module")
def talos34c():
    return make_problem("talos34c")


# ------------------------------------------------------------------------------------------ curvature
@pytest.mark.parametrize("expert, U", [
    (Gaussian([0.1, 0.2, 0.3], std=0.05), None),
    (Gaussian([0.1, 0.2], std=[0.05, 0.2]), None),
    (Gaussian([0.1, 0.2], cov=[[0.04, 0.01], [0.01, 0.02]]), None),
    (rotation_gaussian(np.eye(3), 0.05), None),
    (SoftBox([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], 0.05), np.array([[0.0, 0.98, -1.03], [1.2, -0.95, 0.5]])),
    (LowerBound(0.02, 0.01), np.array([[0.015], [0.1], [-0.05]])),
    (UpperBound(0.5, 0.02), np.array([[0.49], [0.6]])),
    (HalfPlane([1.0, 2.0], 0.3, 0.05), np.array([[0.2, 0.1], [0.5, 0.4]])),
    (HalfPlanes(np.array([[1.0, 0.0], [0.0, 1.0], [-0.6, -0.8]]), np.array([0.1, 0.2, 0.1]), 0.01),
     np.array([[0.09, 0.21], [0.0, 0.0], [0.3, -0.2]])),
    (ConvexPolygon([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]], 0.01),
     np.array([[0.095, 0.13], [0.0, 0.0], [-0.2, 0.05]])),
    (UniGauss(Gaussian([0.0, 0.0], std=0.05), 0.9, 0.5), np.array([[0.01, 0.02], [0.3, 0.1]])),
])
def test_whitened_jacobian_matches_the_finite_difference_hessian(expert, U):
    rng = np.random.default_rng(0)
    if U is None:
        U = expert.mean + 0.05 * rng.normal(size=(3, expert.dim)) if expert.mean.ndim == 1 else None
    J = rng.normal(size=(len(U), expert.dim, 5))
    A = whitened_jacobian(expert, U, J)
    H = np.swapaxes(A, 1, 2) @ A
    C = expert_hessian(expert, U)
    ref = np.swapaxes(J, 1, 2) @ C @ J
    np.testing.assert_allclose(H, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())


def test_whitened_jacobian_per_sample_parameters():
    U = np.array([[0.1, 0.0], [0.0, 0.3]])
    g = Gaussian(np.zeros(2), std=0.1)
    g.std = np.array([0.1, 0.5])
    J = np.broadcast_to(np.eye(2), (2, 2, 2))
    A = whitened_jacobian(g, U, J)
    np.testing.assert_allclose(A[:, 0, 0], [10.0, 2.0])
    hp = HalfPlanes(np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([0.0, 0.0]), 0.05)
    hp.set(normals=np.array([[[1.0, 0.0], [0.0, 1.0]], [[0.0, 1.0], [1.0, 0.0]]]), offsets=np.zeros((2, 2)))
    H = np.swapaxes(whitened_jacobian(hp, U, J), 1, 2) @ whitened_jacobian(hp, U, J)
    np.testing.assert_allclose(H, expert_hessian(hp, U), rtol=1e-5, atol=1e-3)


# ------------------------------------------------------------------------------------------ the step
def _residuals(target, gaussians):
    """Stacked whitened residuals r(x) = (u_m(x) − m_m)/σ_m of isotropic Gaussian terms."""
    def r(x):
        out = target.evaluate_terms(x[None], grad=False)
        return np.concatenate([(out[t.name][0][0] - t.expert.mean) / float(t.expert.std) for t in gaussians])
    return r


@pytest.mark.parametrize("name", ["panda7", "talos34"])
def test_first_step_is_the_gauss_newton_step_of_the_finite_difference_residuals(name):
    """One iteration = δ = (J_rᵀ J_r + λ I)⁻¹ (−J_rᵀ r) with J_r the central-difference Jacobian of the whitened
    residuals (the free-flyer chart included for Talos), λ = μ₀ tr(J_rᵀ J_r)/nv."""
    p = make_problem(name)
    gaussians = [t for t in p.target.terms if isinstance(t.expert, Gaussian)]
    target = Target(p.robot, gaussians, name=f"{name}-gaussians")
    rng = np.random.default_rng(3)
    X0 = 0.05 * rng.normal(size=(2, p.dim))
    res = solve_ik(target, X0, max_iters=1, limits=False, max_step=None, stop=None, mu0=1e-2)
    r = _residuals(target, gaussians)
    for n in range(2):
        Jr = central_jacobian(r, X0[n], eps=1e-6)
        H = Jr.T @ Jr
        lam = 1e-2 * np.trace(H) / p.dim
        delta = np.linalg.solve(H + lam * np.eye(p.dim), -Jr.T @ r(X0[n]))
        np.testing.assert_allclose(res.X[n] - X0[n], delta, rtol=1e-5, atol=1e-7 * np.abs(delta).max())
        assert np.sum(r(res.X[n]) ** 2) < np.sum(r(X0[n]) ** 2)            # the step was kept: it improved
    assert list(res.iterations) == [1, 1] and res.evaluations == 4


def test_marquardt_damping_and_the_pull_of_project():
    p = make_problem("panda7")
    X0 = np.random.default_rng(4).uniform(-1, 1, (3, 7)) * 0.5
    P = np.full(7, 0.2)
    X, tj, ev = project(p, X0, iters=1, prior_precision=P, mu0=0.5)
    tj0 = term_jacobians(p.target, X0)
    H = tj0.gauss_newton(p.target) + np.diag(P)
    D = np.einsum("nii->ni", H) + 1e-9
    delta = np.linalg.solve(H + 0.5 * D[:, :, None] * np.eye(7), tj0.grad[..., None])[..., 0]
    F = lambda x, t: t.log_prob - 0.5 * np.sum(P * (x - X0) ** 2, axis=1)
    kept = F(X0 + delta, term_jacobians(p.target, X0 + delta)) > F(X0, tj0)
    np.testing.assert_allclose(X[kept], (X0 + delta)[kept], rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(X[~kept], X0[~kept])
    assert ev == 6


# ------------------------------------------------------------------------------------------ solving
def test_converges_by_the_problems_checks_and_stops_converged_queries(panda7c):
    Y = np.random.default_rng(0).uniform(panda7c.sampler.lower, panda7c.sampler.upper, (30, 3))
    X0 = posture_starts(panda7c.robot, 30, "default")
    before = panda7c.target.evaluations
    res = solve_ik(panda7c, X0, Y, max_iters=30)
    ok, _ = panda7c.success(res.X, Y)
    np.testing.assert_array_equal(res.converged, ok)                   # the flag is the problem's own checks
    assert res.success_rate >= 0.95
    assert res.evaluations == 30 + res.iterations.sum() == panda7c.target.evaluations - before
    assert np.all(res.iterations[res.converged] <= 30)
    # a query that passes at its start is not moved and takes no iteration
    res2 = solve_ik(panda7c, res.X[res.converged][:5], Y[res.converged][:5])
    np.testing.assert_array_equal(res2.iterations, 0)
    np.testing.assert_array_equal(res2.X, res.X[res.converged][:5])
    np.testing.assert_allclose(res.log_prob, panda7c.target.log_prob(res.X, y=Y), rtol=1e-10)


def test_joint_limits_are_kept(panda7c):
    r = panda7c.robot
    rng = np.random.default_rng(1)
    X0 = rng.uniform(r.lower - 0.5, r.upper + 0.5, (40, 7))                # starts partly outside the box
    Y = rng.uniform(panda7c.sampler.lower, panda7c.sampler.upper, (40, 3))
    res = solve_ik(panda7c, X0, Y, max_iters=40)
    assert np.all(res.X >= r.lower) and np.all(res.X <= r.upper)
    assert res.success_rate >= 0.8
    free = solve_ik(panda7c, X0, Y, max_iters=40, limits=False)
    assert np.any((free.X < r.lower) | (free.X > r.upper))                # without the box the solver leaves it


def test_talos_queries_from_half_sitting(talos34c):
    Y = np.random.default_rng(0).uniform(talos34c.sampler.lower, talos34c.sampler.upper, (20, 3))
    res = solve_ik(talos34c, np.zeros((20, 34)), Y, max_iters=20)
    assert res.success_rate == 1.0 and np.median(res.iterations) <= 3
    ok, per = talos34c.success(res.X, Y)
    assert ok.all()


def test_priority_levels_keep_the_primary_task():
    """bimanual5 with conflicting hands: with the left hand primary it is reached exactly while the right one
    gets as close as it can in the left's null space; without priorities both miss (a compromise)."""
    flat = make_problem("bimanual5", targets="conflicting")
    prio = make_problem("bimanual5", targets="conflicting", priority=True)
    X0 = np.random.default_rng(2).uniform(-1, 1, (10, 5))
    a = solve_ik(flat, X0, max_iters=60, stop="stationary", checks=False)
    b = solve_ik(prio, X0, max_iters=60, stop="stationary", checks=False)
    c = solve_ik(flat, X0, max_iters=60, stop="stationary", checks=False,
                 levels={"left_hand": 0, "right_hand": 1})
    np.testing.assert_allclose(b.X, c.X)                                 # levels= is the terms' own levels
    err = lambda r, k: np.linalg.norm(r.terms.terms[k][0] - flat.info["left" if k == "left_hand" else "right"],
                                      axis=1)
    assert np.median(err(b, "left_hand")) < 0.01 < np.median(err(a, "left_hand"))
    assert np.median(err(b, "right_hand")) > np.median(err(a, "right_hand"))
    _, per = flat.success(b.X)
    assert per["left_hand"].mean() >= 0.9 and per["right_hand"].mean() == 0.0
    assert b.levels == {"joint_limits": 0, "left_hand": 0, "right_hand": 1}


def test_unreachable_target_is_reported_not_converged(panda7c):
    Y = np.array([[2.0, 0.0, 0.4], [0.5, 0.0, 0.4]])                    # 2 m away is out of reach
    res = solve_ik(panda7c, posture_starts(panda7c.robot, 2, "default"), Y, max_iters=15)
    assert not res.converged[0] and res.converged[1]
    assert res.iterations[0] <= 15 and np.all(np.isfinite(res.X))
    ok, _ = panda7c.success(res.X, Y)
    np.testing.assert_array_equal(ok, res.converged)


def test_bad_input_gets_clear_errors(panda7c):
    X0 = np.zeros((2, 7))
    Y = np.array([[0.5, 0.0, 0.4]] * 2)
    with pytest.raises(ValueError, match="X0 must have shape"):
        solve_ik(panda7c, np.zeros((2, 6)), Y)
    with pytest.raises(ValueError, match="X0 has 1 non-finite"):
        solve_ik(panda7c, np.array([[np.nan] + [0.0] * 6, [0.0] * 7]), Y)
    with pytest.raises(ValueError, match="y must have shape"):
        solve_ik(panda7c, X0, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="y has 1 non-finite"):
        solve_ik(panda7c, X0, np.array([np.nan, 0.0, 0.4]))
    with pytest.raises(ValueError, match="task parameter: give y"):
        solve_ik(panda7c, X0)
    with pytest.raises(ValueError, match="no task parameter"):
        solve_ik(make_problem("panda7"), X0, Y)
    with pytest.raises(ValueError, match="max_iters"):
        solve_ik(panda7c, X0, Y, max_iters=-1)
    with pytest.raises(KeyError, match="unknown terms"):
        solve_ik(panda7c, X0, Y, levels={"elbow": 1})
    with pytest.raises(ValueError, match="needs success checks"):
        solve_ik(panda7c.target.terms and make_problem("panda7").target, X0, stop="success")
    with pytest.raises(ValueError, match="a problem or a target"):
        solve_ik("panda7", X0)
    with pytest.raises(ValueError, match="damping"):
        solve_ik(panda7c, X0, Y, damping="newton")


def test_non_finite_target_at_a_start_is_named():
    p = make_problem("panda7")
    terms = list(p.target.terms)
    bad = Target(p.robot, [terms[0], type(terms[1])(terms[1].transformation, _NaNExpert(7), name="broken")])
    with pytest.raises(NonFiniteError, match="non-finite at start 0"):
        solve_ik(bad, np.zeros((1, 7)))


class _NaNExpert(Gaussian):
    def __init__(self, d):
        super().__init__(np.zeros(d), std=1.0)

    def log_prob_and_grad(self, U):
        v, g = super().log_prob_and_grad(U)
        return v * np.nan, g


# ------------------------------------------------------------------------------------------ warm starts
def test_conditional_starts_are_samples_of_q_at_each_y():
    rng = np.random.default_rng(0)
    K, D, dy = 4, 3, 2
    model = ConditionalGaussianMixture(rng.normal(size=(K, D)), W=rng.normal(size=(K, D, dy)),
                                       chol=np.broadcast_to(0.3 * np.eye(D), (K, D, D)),
                                       gate_A=rng.normal(size=(K, dy)), gate_b=rng.normal(size=K))
    y = np.array([0.3, -0.2])
    X = ConditionalStarts(model)(np.tile(y, (40000, 1)), np.random.default_rng(1))
    ref = model.sample(y, 40000, np.random.default_rng(2))
    np.testing.assert_allclose(X.mean(0), ref.mean(0), atol=0.03)
    np.testing.assert_allclose(np.cov(X.T), np.cov(ref.T), atol=0.05)
    Y = np.array([[0.3, -0.2], [-1.0, 1.0]])
    assert ConditionalStarts(model)(Y, 0).shape == (2, D)
    with pytest.raises(ValueError, match="ConditionalGaussianMixture"):
        ConditionalStarts(GaussianMixture(np.zeros((1, 2))))


def test_linearised_product_is_the_closed_form_product_at_each_component():
    p = make_problem("panda7")
    rng = np.random.default_rng(5)
    means = rng.uniform(-0.5, 0.5, (3, 7)) + np.array([0, 0, 0, -1.5, 0, 1.5, 0])
    q = GaussianMixture(means, chol=np.broadcast_to(0.2 * np.eye(7), (3, 7, 7)))
    lp = LinearisedProduct(q, p.target, "gripper", 0.01)
    y = np.array([0.45, 0.05, 0.45])
    qy, info = lp.at(y, return_info=True)
    tj = term_jacobians(p.target, means)
    u, _, _, J = tj.terms["gripper"]
    ref = observe(q, J, y, 1e-4 * np.eye(3), offset=u - np.einsum("kmd,kd->km", J, means))
    np.testing.assert_allclose(qy.means, ref.means)
    np.testing.assert_allclose(qy.covariances, ref.covariances, rtol=1e-9, atol=1e-14)
    lw, _ = lp.log_weights(y[None])
    np.testing.assert_allclose(np.sort(np.exp(lw[0]))[::-1][:qy.n_components], np.sort(qy.weights)[::-1],
                               rtol=1e-9)
    S = lp.sample(np.tile(y, (20000, 1)), np.random.default_rng(6))
    np.testing.assert_allclose(S.mean(0), qy.sample(20000, np.random.default_rng(7)).mean(0), atol=0.01)
    # the linearised objective: the component means' gripper positions move towards y
    g_after = term_jacobians(p.target, qy.means).terms["gripper"][0]
    assert np.all(np.linalg.norm(g_after - y, axis=1) < np.linalg.norm(u[np.argsort(-lw[0])][:len(g_after)] - y,
                                                                        axis=1))


def test_scale_components_is_the_quadratic_optimum():
    """For a Gaussian target N(m, P⁻¹), the best scale of N(μ, c Σ) is c = D / tr(P Σ) (any μ)."""
    from pinvi.inference.warmstart import scale_components
    rng = np.random.default_rng(8)
    D = 4
    A = rng.normal(size=(D, D))
    P = A @ A.T + np.eye(D)

    class Quadratic:
        dim = D

        def log_prob_and_grad(self, X):
            return -0.5 * np.einsum("na,ab,nb->n", X, P, X), -X @ P

    covs = np.stack([np.diag(rng.uniform(0.2, 2.0, D)) for _ in range(3)])
    q = GaussianMixture.from_covariances(rng.normal(size=(3, D)), covs)
    qs, c = scale_components(q, Quadratic(), n=4000, rounds=2, rng=0)
    np.testing.assert_allclose(c, [D / np.trace(P @ S) for S in covs], rtol=0.05)
    np.testing.assert_allclose(qs.covariances, c[:, None, None] * covs, rtol=1e-10)
    np.testing.assert_allclose(qs.means, q.means)


def test_reweight_components_finds_the_weights_of_fixed_components():
    """Components equal to a target's well-separated components: one step gives the target's weights."""
    from pinvi.inference.warmstart import reweight_components
    means = np.array([[-5.0, 0.0], [5.0, 1.0]])
    chol = np.broadcast_to(0.5 * np.eye(2), (2, 2, 2))
    truth = GaussianMixture(means, chol=chol, weights=[0.8, 0.2])

    class Target:
        dim = 2

        def log_prob(self, X):
            return truth.log_prob(X) + 3.0                        # unnormalised

    q = GaussianMixture(means, chol=chol)
    np.testing.assert_allclose(reweight_components(q, Target(), n=200, rng=0).weights, [0.8, 0.2], atol=1e-6)


def test_drop_terms_and_box_starts():
    p = make_problem("talos34")
    a = drop_terms(p, ["gripper"])
    assert [t.name for t in a.target.terms] == [t.name for t in p.target.terms if t.name != "gripper"]
    assert "gripper" not in a.checks and a.name == "talos34-without-gripper"
    with pytest.raises(KeyError, match="no terms"):
        drop_terms(p, ["elbow"])
    with pytest.raises(ValueError, match="unconditional"):
        drop_terms(make_problem("talos34c"), ["gripper"])
    X = uniform_starts(p.lower, p.upper, 50, 0)
    assert X.shape == (50, 34) and np.all((X >= p.lower) & (X <= p.upper))
    np.testing.assert_array_equal(posture_starts(p.robot, 3, "zero"), np.zeros((3, 34)))
    np.testing.assert_allclose(posture_starts(p.robot, 2, "half_sitting"), 0.0, atol=1e-12)


def test_polish_makes_conditional_samples_valid_and_keeps_their_spread(panda7c):
    from pinvi.inference.seeding import seed_conditional
    model, _ = seed_conditional(panda7c, 8, seed=0)
    y = np.array([0.45, 0.1, 0.35])
    raw = model.sample(y, 400, np.random.default_rng(0))
    res = polish(panda7c, model, y, 400, np.random.default_rng(0), iters=3)
    ok_raw, _ = panda7c.success(raw, y)
    assert res.success_rate >= 0.97 > ok_raw.mean()
    sd_raw, sd = raw.std(0).mean(), res.X.std(0).mean()
    assert abs(sd - sd_raw) <= 0.1 * sd_raw
    assert np.all(res.iterations <= 3)


@pytest.mark.slow
def test_warm_start_study_quick(tmp_path):
    """scripts/warm_start.py --quick: both tables written; polishing raises every problem's success."""
    import csv
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, str(root / "scripts" / "warm_start.py"), "--quick", "--out", str(tmp_path / "out"),
                    "--models", str(tmp_path / "models"), "--components-a", "8"], check=True, cwd=root)
    rows = list(csv.DictReader(open(tmp_path / "out" / "polish.csv")))
    by = {(r["problem"], r["ik_steps"]): float(r["success"]) for r in rows}
    for name in ("panda7c", "talos34c", "talos34f"):
        assert by[(name, "2")] >= 0.95 and by[(name, "2")] > by[(name, "0")]
    product = list(csv.DictReader(open(tmp_path / "out" / "product.csv")))
    methods = [r["method"] for r in product]
    assert methods[0] == "direct fit of A ∩ B" and len(product) == 9
    assert "product, gripper fitted per component (expected Gauss–Newton ×5)" in methods
    assert all(np.isfinite(float(r["neg_elbo"])) and float(r["evaluations"]) > 0 for r in product)
    assert (tmp_path / "out" / "product.md").read_text().count("|") > 20
