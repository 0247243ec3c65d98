"""Central finite differences against every transformation's analytic Jacobian, on planar, Panda and Talos."""

import numpy as np
import pytest

from conftest import assert_close_rel, central_jacobian, robot
from pinvi.robot.kinematics import Kinematics
from pinvi.transformations.com import CenterOfMass
from pinvi.transformations.distance import PointDistances
from pinvi.transformations.frames import FramePosition, FrameRotation, RelativePosition
from pinvi.transformations.joints import JointCoordinates
from pinvi.transformations.stack import Stack

FRAMES = {"planar2": ("ee", "link1"), "bimanual5": ("left_hand", "right_hand"),
          "panda": ("panda_hand_tcp", "panda_link4"), "talos": ("gripper_left_base_link", "left_sole_link")}


def cases(name):
    a, b = FRAMES[name]
    return [
        FramePosition(a),
        FramePosition(a, offset=[0.1, -0.2, 0.05]),
        FramePosition(b, rows=[0, 1]),
        FrameRotation(a),
        RelativePosition(a, b),
        RelativePosition(a, b, expressed_in="b"),
        CenterOfMass(),
        CenterOfMass(relative_to=a, rows=[0, 1]),
        CenterOfMass(relative_to=[a, b]),
        PointDistances([a, (b, [0.0, 0.1, 0.0])], centers=[[0.5, 0.2, 0.3], [-1.0, 0.5, 1.0]], radii=[0.1, 0.0]),
        JointCoordinates(),
        Stack(FramePosition(a), FrameRotation(a), CenterOfMass(rows=[0, 1])),
    ]


@pytest.mark.parametrize("name", ["planar2", "bimanual5", "panda", "talos"])
def test_transformation_jacobians_match_central_differences(name):
    r = robot(name)
    rng = np.random.default_rng(hash(name) % 2**32)
    X = rng.normal(size=(3, r.nv)) * 0.4
    for T in cases(name):
        value, J = T(r, X)
        assert value.shape == (3, T.dim) and J.shape == (3, T.dim, r.nv), T
        for n in range(3):
            Jfd = central_jacobian(lambda x: T(r, x[None])[0][0], X[n])
            assert_close_rel(J[n], Jfd, rtol=1e-6, what=f"{name} {T}")


def test_one_kinematics_serves_all_terms_and_values_are_consistent():
    r = robot("talos")
    X = np.random.default_rng(3).normal(size=(4, r.nv)) * 0.3
    ts = cases("talos")
    needs = ts[0].needs(r)
    for t in ts[1:]:
        needs = needs | t.needs(r)
    kin = Kinematics(r, X, needs=needs)
    for t in ts:
        v_shared, J_shared = t.evaluate(kin)
        v_alone, J_alone = t(r, X)
        np.testing.assert_allclose(v_shared, v_alone)
        np.testing.assert_allclose(J_shared, J_alone)
    R = FrameRotation("left_sole_link").evaluate(kin)[0].reshape(-1, 3, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    d = PointDistances(["left_sole_link"], centers=[[0.0, 0.0, 0.0]]).evaluate(kin)[0][:, 0]
    np.testing.assert_allclose(d, np.linalg.norm(kin.position("left_sole_link"), axis=1))


def test_bad_transformation_input_is_rejected():
    r = robot("panda")
    with pytest.raises(KeyError, match="has no frame 'hand'"):
        FramePosition("hand").needs(r)
    with pytest.raises(ValueError, match="rows must be distinct"):
        FramePosition("panda_hand_tcp", rows=[0, 3])
    with pytest.raises(ValueError, match="expressed_in"):
        RelativePosition("panda_link1", "panda_link2", expressed_in="a")
    with pytest.raises(ValueError, match="radii"):
        PointDistances(["panda_link1"], centers=[[0, 0, 0]], radii=[-1])
    with pytest.raises(ValueError, match="shape"):
        FramePosition("panda_hand_tcp")(r, np.zeros((2, 6)))
    with pytest.raises(ValueError, match="non-finite"):
        FramePosition("panda_hand_tcp")(r, np.full((1, 7), np.inf))
    with pytest.raises(KeyError, match="no joint coordinate"):
        JointCoordinates(["panda_joint9"]).needs(r)
    with pytest.raises(ValueError, match="at least one"):
        Stack()


def test_output_dimensions_are_known_without_a_target_and_the_contracts_are_abstract(talos):
    import pytest as _pytest
    from pinvi.experts.base import Expert
    from pinvi.transformations.base import Transformation
    from pinvi.transformations.com import CenterOfMass
    from pinvi.transformations.frames import FramePosition, FrameRotation
    from pinvi.transformations.joints import JointCoordinates
    assert JointCoordinates().output_dim(talos) == 28
    assert FramePosition("left_sole_link").output_dim(talos) == 3
    assert FrameRotation("left_sole_link").output_dim(talos) == 9
    assert CenterOfMass(rows=[0, 1]).output_dim(talos) == 2
    with _pytest.raises(TypeError):
        Transformation()
    with _pytest.raises(TypeError):
        Expert(3)
    with _pytest.raises(KeyError):
        FramePosition("no_such_frame").output_dim(talos)


def test_joint_coordinates_jacobian_v_is_the_selection_of_the_chart_jacobian(talos):
    import numpy as np
    from pinvi.robot.kinematics import Kinematics
    from pinvi.transformations.joints import JointCoordinates
    jc = JointCoordinates()
    X = np.random.default_rng(0).normal(size=(3, 34)) * 0.1
    kin = Kinematics(talos, X, needs=jc.needs(talos))
    _, J = jc.evaluate(kin, jacobian=True)
    np.testing.assert_allclose(kin.tangent.apply(jc.jacobian_v(kin)), J, atol=1e-12)
