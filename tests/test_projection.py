"""IK projection P_N: values against closed forms and Pinocchio, derivatives against central finite differences."""

import numpy as np
import pinocchio as pin
import pytest

from pinvi.robot.kinematics import Kinematics, Needs, Tangent
from pinvi.robot import Robot, load_robot
from pinvi.transformations.com import CenterOfMass
from pinvi.transformations.frames import FramePosition
from pinvi.transformations.joints import JointCoordinates
from pinvi.transformations.projection import (IKProjection, PoseTarget, PositionTarget, integrate_free_flyer_batch,
                                              jlog6, log6)

EPS = 1e-6
SOLES = {"left_sole_link": (-0.01, 0.085, 0.0), "right_sole_link": (-0.01, -0.085, 0.0)}


@pytest.fixture(scope="module")
def planar2():
    return load_robot("planar2")


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


@pytest.fixture(scope="module")
def talos():
    return load_robot("talos")


def soles_projection(steps=3):
    return IKProjection([PoseTarget(f, pin.SE3(np.eye(3), np.array(p))) for f, p in SOLES.items()],
                        steps=steps, damping=1e-6)


def central_fd(f, X, eps=EPS):
    """d f(x) / dx for f: (M, nv) → (M, d), at every row of X: (N, d, nv)."""
    N, nv = X.shape
    E = np.eye(nv) * eps
    Fp = f((X[:, None] + E[None]).reshape(-1, nv)).reshape(N, nv, -1)
    Fm = f((X[:, None] - E[None]).reshape(-1, nv)).reshape(N, nv, -1)
    return np.swapaxes((Fp - Fm) / (2 * eps), 1, 2)


def assert_rel_close(D, FD, rel):
    err, scale = np.abs(D - FD).max(), np.abs(FD).max()
    assert scale > 0.1, scale
    assert err <= rel * scale, (err, scale)
    return err / scale


def xbar(robot, Q):
    return np.array([pin.difference(robot.model, robot.q_ref, q) for q in Q])


# ------------------------------------------------------------------------------------------------ line2d
def line2d_closed_form(X, lam=1e-3, target=1.2):
    t1, t2 = X[:, 0], X[:, 1]
    ey = np.sin(t1) + np.sin(t1 + t2)
    J = np.stack([np.cos(t1) + np.cos(t1 + t2), np.cos(t1 + t2)], axis=1)      # ∂e_y/∂θ
    return X + J * ((target - ey) / (np.sum(J * J, axis=1) + lam))[:, None]


def test_line2d_equals_closed_form_and_p2_derivative_matches_fd(planar2):
    rng = np.random.default_rng(0)
    X = rng.uniform(-np.pi, np.pi, (400, 2))
    J1 = np.cos(X[:, 0]) + np.cos(X[:, 0] + X[:, 1])
    X = X[J1**2 + np.cos(X[:, 0] + X[:, 1])**2 > 0.2][:50]                  # away from the singular arm
    target = PositionTarget("ee", [0.0, 1.2, 0.0], rows=[1])
    P1, P2 = IKProjection([target], steps=1, damping=1e-3), IKProjection([target], steps=2, damping=1e-3)
    Q1, _ = P1(planar2, X)
    Q2, T2 = P2(planar2, X)
    ref1 = line2d_closed_form(X)
    np.testing.assert_allclose(Q1, ref1, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Q2, line2d_closed_form(ref1), rtol=0, atol=1e-12)
    FD = central_fd(lambda Y: line2d_closed_form(line2d_closed_form(Y)), X)
    assert_rel_close(T2, FD, 1e-7)
    # two steps get closer to the line than one
    r1 = np.abs(np.sin(Q1[:, 0]) + np.sin(Q1.sum(1)) - 1.2)
    r2 = np.abs(np.sin(Q2[:, 0]) + np.sin(Q2.sum(1)) - 1.2)
    assert np.median(r2) < 0.1 * np.median(r1)


# ------------------------------------------------------------------------------------------------ Panda
def test_panda_position_two_steps_derivative_matches_fd(panda):
    rng = np.random.default_rng(1)
    x0 = panda.posture_x("default")
    X = x0 + rng.normal(0, 0.3, (4, panda.nv))
    P = IKProjection([PositionTarget("panda_hand_tcp", (0.5, 0.0, 0.4))], steps=2, damping=1e-2)
    Q, T = P(panda, X)
    FD = central_fd(lambda Y: P(panda, Y)[0], X)
    assert_rel_close(T, FD, 1e-6)
    # the mutation "no kinematic Hessian terms" is visible at this tolerance
    P._omit = frozenset({"hessian"})
    assert np.abs(P(panda, X)[1] - FD).max() > 1e-4 * np.abs(FD).max()


def test_per_sample_positions_and_chunking(panda):
    rng = np.random.default_rng(2)
    X = panda.posture_x("default") + rng.normal(0, 0.2, (5, panda.nv))
    targets = np.array([0.5, 0.0, 0.4]) + rng.normal(0, 0.05, (5, 3))
    P = IKProjection([PositionTarget("panda_hand_tcp", targets, rows=[0, 2])], steps=2, damping=1e-2)
    P.chunk = 2                                                                # three chunks: 2, 2, 1
    Q, T = P(panda, X)
    for n in range(5):
        Pn = IKProjection([PositionTarget("panda_hand_tcp", targets[n], rows=[0, 2])], steps=2, damping=1e-2)
        Qn, Tn = Pn(panda, X[n:n + 1])
        np.testing.assert_allclose(Q[n], Qn[0], rtol=0, atol=1e-14)
        np.testing.assert_allclose(T[n], Tn[0], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="samples"):
        P(panda, X[:3])


# ------------------------------------------------------------------------------------------------ Talos
def test_talos_two_soles_derivative_matches_fd_and_converges(talos):
    rng = np.random.default_rng(3)
    X = rng.normal(0, 0.05, (3, talos.nv))
    P = soles_projection(3)
    Q, T = P.project(talos, talos.to_q(X), Tangent(*talos.chart_jacobian_block(X)))
    assert T.kind == "full" and T.block.shape == (3, talos.nv, talos.nv)
    np.testing.assert_allclose(np.linalg.norm(Q[:, 3:7], axis=1), 1.0, atol=1e-14)
    # dx̄/dx through the kinematics cache, as JointCoordinates would read it
    kin = Kinematics(talos, Q=Q, tangent=T)
    xb, D = kin.chart_coordinates(np.arange(talos.nv))
    np.testing.assert_allclose(xb, xbar(talos, Q), atol=1e-14)
    FD = central_fd(lambda Y: xbar(talos, P(talos, Y)[0]), X)
    tol = 1e-5
    assert_rel_close(D, FD, tol)
    # each derivative term matters at this tolerance (the test can fail)
    for term in ("hessian", "integrate", "jlog"):
        P._omit = frozenset({term})
        Qm, Tm = P(talos, X)
        Dm = Kinematics(talos, Q=Qm, tangent=Tangent("full", Tm)).chart_coordinates(np.arange(talos.nv))[1]
        assert np.abs(Dm - FD).max() > 10 * tol * np.abs(FD).max(), term
    P._omit = frozenset()
    # convergence over the three steps
    res = [np.abs(P.residual(talos, talos.to_q(X))).max(axis=1)]
    for k in (1, 2, 3):
        res.append(np.abs(P.residual(talos, soles_projection(k)(talos, X)[0])).max(axis=1))
    res = np.array(res)                                                        # (4 stages, N)
    assert np.all(res[1:] < 0.1 * res[:-1]), res
    assert res[-1].max() < 1e-8, res


def test_free_flyer_fast_path_equals_pinocchio_path(talos):
    rng = np.random.default_rng(4)
    X = rng.normal(0, 0.05, (3, talos.nv))
    P = soles_projection(2)
    Q, T = P(talos, X)
    general = load_robot("talos")
    general._general = True                                 # per-sample pin.integrate / pin.dIntegrate
    Qg, Tg = P(general, X)
    np.testing.assert_allclose(Q, Qg, rtol=0, atol=1e-12)
    np.testing.assert_allclose(T, Tg, rtol=0, atol=1e-10)


def test_transformations_at_projected_configurations(talos):
    rng = np.random.default_rng(5)
    X = rng.normal(0, 0.05, (3, talos.nv))
    P = soles_projection(3)
    terms = [FramePosition("gripper_left_base_link"), CenterOfMass(rows=[0, 1]),
             JointCoordinates(["arm_left_1_joint", "leg_right_4_joint"])]
    needs = Needs()
    for t in terms:
        needs = needs | t.needs(talos)

    def at_projection(Y):
        QN, TN = P(talos, Y)
        kin = Kinematics(talos, Q=QN, tangent=Tangent("full", TN), needs=needs)
        return [t.evaluate(kin) for t in terms]

    out = at_projection(X)
    for i, t in enumerate(terms):
        FD = central_fd(lambda Y: at_projection(Y)[i][0], X)
        assert_rel_close(out[i][1], FD, 1e-5)
    # the unprojected Jacobian is different: the projection is really composed in
    plain = Kinematics(talos, X, needs=needs)
    assert np.abs(terms[0].evaluate(plain)[1] - out[0][1]).max() > 0.05


def test_general_joint_fallback_derivative_matches_fd():
    m = pin.Model()
    j1 = m.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    j2 = m.addJoint(j1, pin.JointModelRY(), pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.5])), "elbow")
    m.addFrame(pin.Frame("tip", j2, pin.SE3(np.eye(3), np.array([0.4, 0.1, 0.3])), pin.FrameType.OP_FRAME))
    robot = Robot(m, name="ball_arm")
    assert robot._general
    rng = np.random.default_rng(6)
    X = rng.normal(0, 0.3, (3, robot.nv))
    target = pin.SE3(pin.exp3(np.array([0.2, -0.1, 0.3])), np.array([0.3, 0.2, 0.5]))
    P = IKProjection([PoseTarget("tip", target)], steps=2, damping=1e-3)
    Q, T = P(robot, X)
    D = Kinematics(robot, Q=Q, tangent=Tangent("full", T)).chart_coordinates(np.arange(robot.nv))[1]
    FD = central_fd(lambda Y: xbar(robot, P(robot, Y)[0]), X, eps=1e-5)       # quaternion round-off: larger ε
    assert_rel_close(D, FD, 1e-6)
    # per-sample placements (N, 4, 4) give the same as one projection per sample
    Ts = np.array([(target * pin.SE3(pin.exp3(w), 0.1 * w)).homogeneous for w in rng.normal(0, 0.3, (3, 3))])
    Qs, Tsn = IKProjection([PoseTarget("tip", Ts)], steps=2, damping=1e-3)(robot, X)
    for n in range(3):
        Qn, Tn = IKProjection([PoseTarget("tip", pin.SE3(Ts[n]))], steps=2, damping=1e-3)(robot, X[n:n + 1])
        np.testing.assert_allclose(Qs[n], Qn[0], atol=1e-14)
        np.testing.assert_allclose(Tsn[n], Tn[0], atol=1e-12)
    assert np.abs(Qs[0] - Q[0]).max() > 1e-3


# ------------------------------------------------------------------------------------------------ building blocks
def test_batched_log6_jlog6_and_free_flyer_integrate_match_pinocchio():
    rng = np.random.default_rng(7)
    Ms = [pin.SE3(pin.exp3(w), rng.normal(size=3)) for w in rng.normal(0, 1.2, (30, 3))]
    Ms += [pin.SE3(pin.exp3(np.array([0.0, 3.1, 0.0])), np.ones(3)), pin.SE3(pin.exp3(np.array([1e-9, 0, 0])), np.ones(3))]
    R, p = np.array([M.rotation for M in Ms]), np.array([M.translation for M in Ms])
    nu = log6(R, p)
    np.testing.assert_allclose(nu, [pin.log6(M).vector for M in Ms], atol=1e-10)
    np.testing.assert_allclose(jlog6(nu), [pin.Jlog6(M) for M in Ms], atol=1e-9)
    m = pin.Model()
    m.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "ff")
    Q = np.array([pin.randomConfiguration(m, -np.ones(7), np.ones(7)) for _ in range(10)])
    V = rng.normal(0, 0.7, (10, 6))
    out, D0, D1 = integrate_free_flyer_batch(Q, V)
    np.testing.assert_allclose(out, [pin.integrate(m, q, v) for q, v in zip(Q, V)], atol=1e-14)
    np.testing.assert_allclose(D0, [pin.dIntegrate(m, q, v, pin.ARG0) for q, v in zip(Q, V)], atol=1e-13)
    np.testing.assert_allclose(D1, [pin.dIntegrate(m, q, v, pin.ARG1) for q, v in zip(Q, V)], atol=1e-13)


# ------------------------------------------------------------------------------------------------ bad input
def test_bad_input(planar2, panda):
    with pytest.raises(KeyError, match="valid names"):
        IKProjection([PositionTarget("no_such_frame", (0, 0, 0))]).needs(planar2)
    with pytest.raises(KeyError, match="ee"):
        IKProjection([PoseTarget("no_such_frame", np.eye(4))])(planar2, np.zeros((1, 2)))
    with pytest.raises(ValueError, match="damping"):
        IKProjection([PositionTarget("ee", (0, 1, 0))], damping=-1e-3)
    with pytest.raises(ValueError, match="steps"):
        IKProjection([PositionTarget("ee", (0, 1, 0))], steps=0)
    with pytest.raises(ValueError, match="position"):
        PositionTarget("ee", (0.0, 1.2))
    with pytest.raises(ValueError, match="position"):
        PositionTarget("ee", np.zeros((4, 2)))
    with pytest.raises(ValueError, match="rows"):
        PositionTarget("ee", (0, 1, 0), rows=[3])
    with pytest.raises(ValueError, match="placement"):
        PoseTarget("ee", np.eye(3))
    with pytest.raises(ValueError, match="placement"):
        PoseTarget("ee", 2 * np.eye(4))
    with pytest.raises(ValueError, match="same number"):
        IKProjection([PositionTarget("ee", np.zeros((3, 3))), PoseTarget("ee", np.tile(np.eye(4), (2, 1, 1)))])
    with pytest.raises(ValueError, match="targets"):
        IKProjection([])
    P = IKProjection([PositionTarget("ee", (0, 1, 0))])
    with pytest.raises(ValueError, match="Q"):
        P.project(planar2, np.zeros((2, 3)), Tangent("identity"))
    with pytest.raises(ValueError, match="tangent"):
        P.project(planar2, np.zeros((2, 2)), Tangent("full", np.zeros((3, 2, 2))))
    with pytest.raises(ValueError, match="damping 0"):
        IKProjection([PoseTarget("ee", np.eye(4))], damping=0.0).needs(planar2)
