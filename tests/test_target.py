"""The whole target: gradient against finite differences, priorities, errors."""

import numpy as np
import pytest

from conftest import assert_close_rel, central_jacobian, robot
from pinvi.errors import NonFiniteError
from pinvi.experts import Gaussian, SoftBox
from pinvi.problems import make_problem
from pinvi.target import Target, Term
from pinvi.transformations.frames import FramePosition
from pinvi.transformations.joints import JointCoordinates


@pytest.mark.parametrize("name", ["line2d", "planar4", "panda7", "talos34", "bimanual5", "ik_projection", "hierarchy", "obstacles"])
def test_target_gradient_matches_central_differences(name):
    p = make_problem(name)
    rng = np.random.default_rng(7)
    X = (p.lower + p.upper) / 2 + rng.normal(size=(3, p.dim)) * 0.3
    lp, g = p.target.log_prob_and_grad(X)
    np.testing.assert_allclose(lp, p.target.log_prob(X))
    for n in range(3):
        gfd = central_jacobian(lambda x: p.target.log_prob(x[None])[0], X[n])
        assert_close_rel(g[n], gfd, rtol=1e-6, what=name)


def test_temperature_scales_value_and_gradient():
    p = make_problem("panda7")
    X = np.random.default_rng(0).normal(size=(4, 7)) * 0.3
    lp, g = p.target.log_prob_and_grad(X)
    p.target.temperature = 4.0
    lp4, g4 = p.target.log_prob_and_grad(X)
    np.testing.assert_allclose(lp4, lp / 4)
    np.testing.assert_allclose(g4, g / 4)
    np.testing.assert_allclose(p.target.cost(X), -lp / 4)
    with pytest.raises(ValueError, match="temperature"):
        p.target.temperature = 0.0


def test_evaluations_are_counted():
    p = make_problem("line2d")
    p.target.log_prob_and_grad(np.zeros((5, 2)))
    p.target.log_prob(np.zeros((3, 2)))
    assert p.target.evaluations == 8


@pytest.mark.parametrize("projector", ["exact", "damped"])
def test_priority_gradient_lies_in_the_primary_null_space(projector):
    p = make_problem("bimanual5", targets="conflicting", priority=True, projector=projector)
    t = p.target
    assert not t.exact_gradient
    X = np.random.default_rng(3).normal(size=(50, 5))
    terms = t.evaluate_terms(X)
    J1 = terms["left_hand"][3]
    g2 = terms["right_hand"][2]
    filtered = t.nullspace_filter(J1, g2)
    residual = np.linalg.norm(np.einsum("nmk,nk->nm", J1, filtered), axis=1)
    tol = 1e-9 if projector == "exact" else 1e-4
    assert np.all(residual <= tol * np.linalg.norm(g2, axis=1))
    # the secondary gradient is really changed (the test could fail if filtering did nothing)
    assert np.mean(np.linalg.norm(filtered - g2, axis=1)) > 1e-3 * np.mean(np.linalg.norm(g2, axis=1))
    _, g = t.log_prob_and_grad(X)
    expected = terms["joint_limits"][2] + terms["left_hand"][2] + filtered
    np.testing.assert_allclose(g, expected, rtol=1e-12, atol=1e-12)
    _, g_true = t.log_prob_and_grad(X, filtered=False)
    np.testing.assert_allclose(g_true, terms["joint_limits"][2] + terms["left_hand"][2] + g2)


def test_exact_projector_handles_rank_deficiency():
    t = make_problem("bimanual5", priority=True).target
    J = np.zeros((1, 2, 5))
    J[0, 0, :] = [1.0, 2.0, 0.0, 0.0, 0.0]
    J[0, 1, :] = [2.0, 4.0, 0.0, 0.0, 0.0]                # rank 1
    g = np.array([[1.0, 1.0, 1.0, 0.0, 0.0]])
    f = t.nullspace_filter(J, g)
    assert abs(J[0, 0] @ f[0]) <= 1e-9 * np.linalg.norm(g)
    np.testing.assert_allclose(f[0, 2:], [1.0, 0.0, 0.0])   # untouched outside the primary's span


def test_bad_target_input_is_rejected():
    r = robot("panda")
    with pytest.raises(ValueError, match="does not match"):
        Target(r, [Term(FramePosition("panda_hand_tcp"), Gaussian(np.zeros(2), std=0.1))])
    with pytest.raises(ValueError, match="at least one term"):
        Target(r, [])
    with pytest.raises(ValueError, match="unique"):
        t = Term(JointCoordinates(), SoftBox(r.lower, r.upper, 0.05))
        Target(r, [t, t])
    with pytest.raises(ValueError, match="level"):
        Term(JointCoordinates(), SoftBox(r.lower, r.upper, 0.05), level=-1)
    target = make_problem("panda7").target
    with pytest.raises(ValueError, match="non-finite"):
        target.log_prob(np.array([[np.nan] * 7]))
    with pytest.raises(ValueError, match=r"shape \(N, 7\)"):
        target.log_prob_and_grad(np.zeros((2, 3)))
    with pytest.raises(KeyError, match="unknown problem 'line3d'; problems: line2d"):
        make_problem("line3d")


def test_non_finite_term_is_named():
    r = robot("planar2")
    box = SoftBox(r.lower, r.upper, 0.05)
    t = Target(r, [Term(JointCoordinates(), box, name="limits")])
    with pytest.raises(NonFiniteError, match="term 'limits'.*sample 0"):
        t.log_prob(np.array([[1e200, 0.0]]))
    with pytest.raises(NonFiniteError, match="term 'limits'.*sample 1"):
        t.log_prob_and_grad(np.array([[0.0, 0.0], [1e200, 0.0]]))


def test_planar4_constants():
    t = make_problem("planar4").target
    np.testing.assert_allclose(t.log_prob(np.zeros((1, 10)))[0], -44987.332, atol=1e-3)


def test_success_check_radii():
    p = make_problem("talos34")
    ok, per = p.success(np.zeros((2, 34)))
    assert set(per) == {"gripper", "left_sole", "right_sole", "left_sole_rot", "right_sole_rot", "balance",
                        "joint_limits"}
    assert per["joint_limits"].all() and not per["gripper"].any()
    line = make_problem("line2d")
    # e_y = 1.2 exactly at θ = (asin(0.6), 0): inside; 0.05·2.6 away: outside
    th = np.arcsin(0.6)
    ok, per = line.success(np.array([[th, 0.0], [np.arcsin((1.2 + 0.05 * 2.6) / 2), 0.0]]))
    assert per["ee_y"].tolist() == [True, False]


def test_task_parameter_sets_per_sample_expert_parameters():
    r = robot("panda")
    g = Gaussian(np.zeros(3), std=0.05)
    def bind(Y):
        g.mean = Y
    t = Target(r, [Term(FramePosition("panda_hand_tcp"), g, name="gripper")], task_dim=3, bind=bind)
    X = np.random.default_rng(0).normal(size=(4, 7)) * 0.3
    Y = np.random.default_rng(1).uniform(0.2, 0.6, size=(4, 3))
    lp, grad = t.log_prob_and_grad(X, y=Y)
    p, J = FramePosition("panda_hand_tcp")(r, X)
    expected = -0.5 * np.sum((p - Y) ** 2, 1) / 0.05**2 - 1.5 * np.log(2 * np.pi * 0.05**2)
    np.testing.assert_allclose(lp, expected)
    np.testing.assert_allclose(grad, np.einsum("nd,ndk->nk", -(p - Y) / 0.05**2, J))
    np.testing.assert_allclose(t.log_prob(X, y=Y[:1]), t.log_prob(X, y=np.repeat(Y[:1], 4, 0)))
    with pytest.raises(ValueError, match="needs its task parameter"):
        t.log_prob(X)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        t.log_prob(X, y=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        t.log_prob(X, y=np.full((4, 3), np.nan))
    with pytest.raises(ValueError, match="has no task parameter"):
        make_problem("panda7").target.log_prob(X, y=Y)
