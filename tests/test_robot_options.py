"""Robot.from_urdf's options for any robot: postures as arrays or dicts, the chart origin as an array or a dict,
extra frames, package folders found from package:// names, joint limits matching JointCoordinates, and the
self-collision pair filter (adjacent links, pairs touching at the reference posture, an exclude list)."""

import shutil

import numpy as np
import pinocchio as pin
import pytest

from conftest import robot
from pinvi.robot.kinematics import Kinematics
from pinvi.robot.robot import Robot, erd_share_dir, package_dirs_for
from pinvi.transformations.collision import CollisionDistance, robot_geometry, self_pair_filter
from pinvi.transformations.joints import JointCoordinates

ROBOTS = erd_share_dir() / "example-robot-data" / "robots"
G1 = ROBOTS / "g1_description" / "urdf" / "g1_29dof_rev_1_0.urdf"
TALOS = ROBOTS / "talos_data" / "robots" / "talos_reduced.urdf"
STANDING = {"root_joint": [0.0, 0.0, 0.7842, 0.0, 0.0, 0.0, 1.0], "left_knee_joint": 0.3, "right_knee_joint": 0.3}


@pytest.fixture(scope="module")
def g1():
    return Robot.from_urdf(G1, free_flyer=True, reference=STANDING)


def test_a_free_flyer_reference_can_be_a_dict_or_an_array(g1):
    q = g1.q_ref
    assert q.shape == (g1.nq,) and q[2] == 0.7842 and q[6] == 1.0
    assert q[g1.model.joints[g1.model.getJointId("left_knee_joint")].idx_q] == 0.3
    np.testing.assert_array_equal(g1.postures["reference"], q)
    again = Robot.from_urdf(G1, free_flyer=True, reference=q)                     # the same as an array
    np.testing.assert_array_equal(again.q_ref, q)
    # the chart origin is the reference: x = 0 is q_ref
    np.testing.assert_allclose(g1.to_q(np.zeros((1, g1.nv)))[0], q, atol=1e-15)


def test_postures_by_dict_and_by_name_and_their_errors(g1):
    r = Robot.from_urdf(G1, free_flyer=True, postures={"standing": STANDING, "crouch": {**STANDING, "left_knee_joint": 1.0}},
                        reference="standing")
    np.testing.assert_array_equal(r.q_ref, g1.q_ref)
    assert r.posture_x("crouch")[r.tangent_index("left_knee_joint")] == pytest.approx(0.7)
    with pytest.raises(KeyError, match="unknown joint 'left_kne_joint'.*left_knee_joint"):
        Robot.from_urdf(G1, free_flyer=True, reference={"left_kne_joint": 0.3})
    with pytest.raises(ValueError, match="takes 7 finite value"):
        Robot.from_urdf(G1, free_flyer=True, reference={"root_joint": [0, 0, 1]})
    with pytest.raises(ValueError, match="size 36"):
        Robot.from_urdf(G1, free_flyer=True, reference=np.zeros(5))
    with pytest.raises(ValueError, match="needs a reference posture"):
        Robot.from_urdf(G1, free_flyer=True)


def test_an_array_posture_of_the_reduced_model_and_locking_at_a_dict_posture():
    full = Robot.from_urdf(TALOS, ROBOTS / "talos_data" / "srdf" / "talos.srdf", free_flyer=True,
                           reference="half_sitting")
    lock = ["head_1_joint", "head_2_joint"]
    posture = {"root_joint": full.q_ref[:7].tolist(), "head_1_joint": 0.4}
    r = Robot.from_urdf(TALOS, free_flyer=True, lock=lock, lock_at="look", postures={"look": posture},
                        reference="look")
    assert r.nv == full.nv - 2
    m, d = r.model, r.model.createData()
    pin.framesForwardKinematics(m, d, r.q_ref)
    mf, df = full.model, full.model.createData()
    qf = pin.neutral(mf)
    qf[:7] = full.q_ref[:7]
    qf[mf.joints[mf.getJointId("head_1_joint")].idx_q] = 0.4
    pin.framesForwardKinematics(mf, df, qf)
    for f in ("rgbd_link", "gripper_left_base_link"):                 # the locked head turned by 0.4 rad
        np.testing.assert_allclose(d.oMf[m.getFrameId(f)].translation, df.oMf[mf.getFrameId(f)].translation, atol=1e-12)
    again = Robot.from_urdf(TALOS, free_flyer=True, lock=lock, lock_at="look", postures={"look": posture},
                            reference=r.q_ref)                          # an array of the reduced model's nq
    np.testing.assert_array_equal(again.q_ref, r.q_ref)


def test_extra_frames_are_placed_in_their_parent(g1):
    r = Robot.from_urdf(G1, free_flyer=True, reference=STANDING,
                        frames={"sole": {"parent": "left_ankle_roll_link", "translation": [0.035, 0, -0.035],
                                         "rpy": [0, 0, 0.5]}})
    m, d = r.model, r.model.createData()
    pin.framesForwardKinematics(m, d, r.q_ref)
    M = d.oMf[m.getFrameId("left_ankle_roll_link")]
    S = d.oMf[r.frame_id("sole")]
    np.testing.assert_allclose(S.translation, M.act(np.array([0.035, 0, -0.035])), atol=1e-12)
    np.testing.assert_allclose(S.rotation, M.rotation @ pin.rpy.rpyToMatrix(0, 0, 0.5), atol=1e-12)
    with pytest.raises(KeyError, match="unknown parent frame 'left_ankle'"):
        Robot.from_urdf(G1, free_flyer=True, reference=STANDING, frames={"s": {"parent": "left_ankle"}})


def test_package_folders_are_found_from_the_urdf_for_a_copied_robot(tmp_path):
    """A URDF outside example-robot-data with package://NAME/... meshes: the folder above NAME is found."""
    pkg = tmp_path / "somewhere" / "my_robot_description"
    shutil.copytree(ROBOTS / "ur_description" / "meshes", pkg / "meshes")
    (pkg / "urdf").mkdir()
    text = (ROBOTS / "ur_description" / "urdf" / "ur5_robot.urdf").read_text()
    text = text.replace("package://example-robot-data/robots/ur_description/", "package://my_robot_description/")
    urdf = pkg / "urdf" / "ur5.urdf"
    urdf.write_text(text)
    assert str(tmp_path / "somewhere") == package_dirs_for(urdf)[0]
    r = Robot.from_urdf(urdf)
    gm = r.geometry_model("visual")
    assert gm.ngeoms == 7 and all(str(pkg) in o.meshPath for o in gm.geometryObjects)
    # a mesh folder that is nowhere to be found: a clear error naming the folders searched
    moved = tmp_path / "bare.urdf"
    moved.write_text(text.replace("package://my_robot_description/", "package://missing_description/"))
    with pytest.raises(FileNotFoundError, match="searched the package folders"):
        Robot.from_urdf(moved).geometry_model("visual")
    # given folders come first
    assert Robot.from_urdf(moved, package_dirs=[str(tmp_path)]).package_dirs[0] == str(tmp_path)


def test_joint_limits_match_joint_coordinates_on_a_free_flyer():
    talos = robot("talos")
    lo, hi = talos.joint_limits()
    idx = JointCoordinates().indices(talos)
    assert len(lo) == len(idx) == talos.nv - 6 and np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
    np.testing.assert_array_equal(lo, talos.lower[idx])
    names = ["arm_left_4_joint", "leg_right_3_joint"]
    lo2, hi2 = talos.joint_limits(names)
    np.testing.assert_array_equal(hi2, talos.upper[JointCoordinates(names).indices(talos)])


def test_g1_without_srdf_overlapping_adjacent_links_are_dropped(g1):
    base = robot_geometry(g1)
    pairs, dropped = self_pair_filter(g1, base)
    cd = CollisionDistance(g1, self_collision=True, mode="pairs")
    v = cd.value(Kinematics(g1, np.zeros((1, g1.nv)), needs=cd.needs(g1)))[0]
    assert v.min() < -0.04                                    # parent/child links overlap by 4.6 cm at the posture
    filtered = CollisionDistance(g1, self_collision=True, mode="pairs", adjacent=True, touching=0.0)
    v2 = filtered.value(Kinematics(g1, np.zeros((1, g1.nv)), needs=filtered.needs(g1)))[0]
    assert v2.min() > 0 and len(filtered.dropped_pairs["adjacent"]) > 20
    assert filtered.n_pairs == len(pairs) - len(filtered.dropped_pairs["adjacent"]) \
        - len(filtered.dropped_pairs["touching"])
    names = set(cd.pair_names) - set(filtered.pair_names)
    assert ("left_wrist_roll_link_0", "left_wrist_pitch_link_0") in names
    # every dropped adjacent pair is on a parent/child pair of joints
    m = g1.model
    joint = {o.name: o.parentJoint for o in base.gmodel.geometryObjects}
    for a, b in filtered.dropped_pairs["adjacent"]:
        assert m.parents[joint[a]] == joint[b] or m.parents[joint[b]] == joint[a]


def test_touching_and_exclude_filters_and_the_robot_default(g1):
    r = Robot.from_urdf(G1, free_flyer=True, reference=STANDING,
                        self_collision={"touching": 0.0, "exclude": [["torso_link", "left_shoulder_yaw_link"]]})
    cd = CollisionDistance(r, self_collision=True, mode="pairs")
    v = cd.value(Kinematics(r, np.zeros((1, r.nv)), needs=cd.needs(r)))[0]
    assert v.min() >= 0.0                                    # every pair overlapping at the reference is gone
    assert len(cd.dropped_pairs["touching"]) >= 12 and not cd.dropped_pairs["adjacent"]
    assert cd.dropped_pairs["exclude"] == [("torso_link_0", "left_shoulder_yaw_link_0")]
    # a touching threshold of 1 cm also drops the near-contacts
    wide = CollisionDistance(r, self_collision=True, mode="pairs", touching=0.01)
    assert len(wide.dropped_pairs["touching"]) > len(cd.dropped_pairs["touching"])
    with pytest.raises(KeyError, match="no link or collision geometry 'torso'"):
        CollisionDistance(r, self_collision=True, exclude=[["torso", "head_link"]])
    with pytest.raises(ValueError, match="unknown self_collision option"):
        Robot.from_urdf(G1, free_flyer=True, reference=STANDING, self_collision={"adjacant": True})


def test_the_srdf_filter_still_applies_and_talos_pairs_are_unchanged(talos):
    cd = CollisionDistance(talos, self_collision=True, margin=0.05)
    assert cd.n_pairs == 883 and len(cd.dropped_pairs["srdf"]) > 300
