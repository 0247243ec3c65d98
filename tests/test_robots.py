import numpy as np
import pinocchio as pin
import pytest

from conftest import central_jacobian, robot
from pinvi import robot as robots
from pinvi.robot.kinematics import Kinematics, Needs


def test_builtin_robots_have_the_benchmark_dimensions():
    dims = {name: (robot(name).nq, robot(name).nv) for name in ("planar2", "planar10", "bimanual5", "panda", "talos")}
    assert dims == {"planar2": (2, 2), "planar10": (10, 10), "bimanual5": (5, 5), "panda": (7, 7), "talos": (35, 34)}


def test_planar_geometry_matches_benchmark_drawings():
    r = robot("planar2")
    x = np.array([[0.3, -0.7], [0.0, 0.0]])
    kin = Kinematics(r, x, needs=Needs(frames={"ee"}))
    e = np.c_[np.cos(x[:, 0]) + np.cos(x.sum(1)), np.sin(x[:, 0]) + np.sin(x.sum(1))]
    np.testing.assert_allclose(kin.position("ee")[:, :2], e, atol=1e-12)
    b = robot("bimanual5")
    kin = Kinematics(b, np.zeros((1, 5)), needs=Needs(frames={"left_hand", "right_hand"}))
    np.testing.assert_allclose(kin.position("left_hand")[0], [-2, 1, 0], atol=1e-12)
    np.testing.assert_allclose(kin.position("right_hand")[0], [2, 1, 0], atol=1e-12)
    p10 = robot("planar10")
    th = np.random.default_rng(0).normal(size=(1, 10))
    kin = Kinematics(p10, th, needs=Needs(frames={"ee"}))
    c = np.cumsum(th[0])
    np.testing.assert_allclose(kin.position("ee")[0, :2], [np.cos(c).sum(), np.sin(c).sum()], atol=1e-12)


def test_talos_chart_origin_is_half_sitting_and_box_is_shifted():
    t = robot("talos")
    np.testing.assert_allclose(t.to_q(np.zeros((1, 34)))[0], t.postures["half_sitting"])
    lo = t.model.lowerPositionLimit[7:] - t.q_ref[7:]
    np.testing.assert_allclose(t.lower[6:], lo)
    assert np.all(np.isinf(t.lower[:6]))
    assert t.lower.shape == (34,) and np.all(t.lower[6:] < 0) and np.all(t.upper[6:] > 0)


def test_panda_chart_is_q_and_box_is_urdf_limits():
    p = robot("panda")
    np.testing.assert_array_equal(p.q_ref, 0)
    np.testing.assert_allclose(p.lower, [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
    assert "panda_hand_tcp" in p.frames


@pytest.mark.parametrize("name", ["talos", "panda"])
def test_chart_matches_pinocchio_integrate_and_dintegrate(name):
    r = robot(name)
    X = np.random.default_rng(1).normal(size=(20, r.nv)) * 0.5
    Q = r.to_q(X)
    for x, q in zip(X, Q):
        qp = pin.integrate(r.model, r.q_ref, x)
        assert np.allclose(q, qp, atol=1e-12) or np.allclose(q[7:], qp[7:]) and np.allclose(q[3:7], -qp[3:7])
    np.testing.assert_allclose(r.to_x(Q), X, atol=1e-10)
    kind, block = r.chart_jacobian_block(X)
    for x, n in zip(X, range(len(X))):
        D = pin.dIntegrate(r.model, r.q_ref, x, pin.ARG1)
        if kind == "free_flyer":
            np.testing.assert_allclose(block[n], D[:6, :6], atol=1e-12)
            np.testing.assert_allclose(D[6:, 6:], np.eye(r.nv - 6))
        else:
            assert kind == "identity" and np.allclose(D, np.eye(r.nv))


def test_kinematic_hessian_layout_fix_matches_finite_differences():
    t = robot("talos")
    x = np.random.default_rng(2).normal(size=34) * 0.2
    q = t.to_q(x[None])
    frame = "gripper_left_base_link"
    kin = Kinematics(t, Q=q, tangent=Kinematics(t, x[None]).tangent, needs=Needs(hessian_frames={frame}))
    H = kin.frame_hessian_v(frame)[0]
    m, d = t.model, t.model.createData()
    fid = t.frame_id(frame)

    def jac(v):
        qq = pin.integrate(m, q[0], v)
        pin.computeJointJacobians(m, d, qq)
        return pin.getFrameJacobian(m, d, fid, pin.LOCAL_WORLD_ALIGNED)

    Hfd = central_jacobian(jac, np.zeros(34))
    assert np.max(np.abs(H - Hfd)) < 1e-6 * np.max(np.abs(Hfd))


def test_unknown_names_give_clear_errors():
    with pytest.raises(KeyError, match="built-in robots: .*talos"):
        robots.load_robot("atlas")
    with pytest.raises(KeyError, match="did you mean 'gripper_left_base_link'"):
        robot("talos").frame_id("gripper_left_base")
    with pytest.raises(KeyError, match="valid names: .*ee"):
        robot("planar2").frame_id("hand")
    with pytest.raises(ValueError, match=r"shape \(N, 7\)"):
        robot("panda").to_q(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="non-finite"):
        robot("panda").to_q(np.full((1, 7), np.nan))
    with pytest.raises(FileNotFoundError):
        robots.Robot.from_urdf("/nonexistent/robot.urdf")


def test_general_urdf_loader_with_free_flyer_and_locked_joints(tmp_path):
    share = robots.erd_share_dir() / "example-robot-data" / "robots"
    r = robots.Robot.from_urdf(share / "panda_description/urdf/panda.urdf", free_flyer=True,
                               lock=["panda_finger_joint1", "panda_finger_joint2"], reference="neutral")
    assert (r.nq, r.nv) == (14, 13) and r.free_flyer
    with pytest.raises(KeyError, match="cannot lock unknown joint"):
        robots.Robot.from_urdf(share / "panda_description/urdf/panda.urdf", lock=["finger"])
    with pytest.raises(ValueError, match="reference posture"):
        robots.Robot.from_urdf(share / "panda_description/urdf/panda.urdf", free_flyer=True)


def test_robot_files_are_found_through_importlib_resources():
    import importlib.resources
    files = {f.name for f in importlib.resources.files("pinvi.robot_files").iterdir()}
    assert {"planar2.urdf", "planar10.urdf", "bimanual5.urdf", "talos.json", "panda.json"} <= files


def test_free_flyer_tangent_composes_vectors_without_the_block():
    from pinvi.robot import lie
    from pinvi.robot import Tangent
    rng = np.random.default_rng(4)
    nu = rng.normal(size=(50, 6)) * 0.7
    nu[0] = 0.0
    nu[1, 3:] = 1e-5                                      # small-angle branch
    g = rng.normal(size=(50, 34))
    lazy = Tangent("free_flyer", twist=nu).apply(g)
    eager = Tangent("free_flyer", lie.jexp6(nu)).apply(g)
    np.testing.assert_allclose(lazy, eager, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(lie.jexp6_vjp(nu, g[:, :6]), np.einsum("ni,nij->nj", g[:, :6], lie.jexp6(nu)),
                               atol=1e-12)
