"""CollisionDistance: analytic gradients vs central differences, values vs independent coal calls, pairs, errors."""

import xml.etree.ElementTree as ET

import coal
import numpy as np
import pinocchio as pin
import pytest

from conftest import assert_close_rel, robot
from pinvi.robot.kinematics import Kinematics
from pinvi.transformations.collision import (Box, Capsule, CollisionDistance, Cylinder, Mesh, Sphere, convex_hull,
                                             obstacle, robot_geometry)
from pinvi.transformations.frames import FramePosition

EPS = 1e-6
ROT_X90 = pin.utils.rotate("x", np.pi / 2)


def fd_batched(T, r, x, eps=EPS):
    """Central differences of T's values at x in the chart (x ± eps e_k through robot.to_q), in one batch.

    Returns (d value / dx (dim, nv), values at the 2 nv perturbed points (2 nv, dim))."""
    E = np.eye(r.nv) * eps
    Xp = np.concatenate([x + E, x - E])
    V, _ = T(r, Xp)
    return ((V[: r.nv] - V[r.nv:]) / (2 * eps)).T, V


def argmin_is_stable(T_pairs, r, x, eps=EPS):
    """True if the closest pair at x is also the closest at every x ± eps e_k (no switch inside the stencil)."""
    v0, _ = T_pairs(r, x)
    _, V = fd_batched(T_pairs, r, x, eps)
    return np.all(np.argmin(V, axis=1) == np.argmin(v0[0]))


def check_gradient(T, r, x, rtol=1e-5, what=""):
    v, J = T(r, x)
    assert v.shape == (1, T.dim) and J.shape == (1, T.dim, r.nv)
    Jfd, _ = fd_batched(T, r, x)
    assert_close_rel(J[0], Jfd, rtol=rtol, atol=1e-9, what=what)
    return v[0], J[0]


def placed(r, x, name, capsules=True):
    """World placement (SE3) and coal geometry of the robot collision object `name` at x (placed by hand)."""
    gm = robot_geometry(r, capsules).gmodel
    go = gm.geometryObjects[gm.getGeometryId(name)]
    d = r.model.createData()
    pin.forwardKinematics(r.model, d, r.to_q(x)[0])
    return d.oMi[go.parentJoint] * go.placement, go.geometry


def segment_distance(c, M, half_length):
    """Distance from point c to the segment of half-length h along the z axis of placement M."""
    a, u = M.translation, M.rotation[:, 2]
    t = np.clip((c - a) @ u, -half_length, half_length)
    return np.linalg.norm(c - a - t * u)


# ------------------------------------------------------------------------------------- gradients: Panda


PANDA_OBSTACLES = {
    "sphere": lambda: Sphere([0.35, 0.0, 0.65], 0.10),
    "box": lambda: Box([0.4, 0.1, 0.5], [0.1, 0.2, 0.3], rotation=pin.utils.rotate("z", 0.3)),
    "capsule": lambda: Capsule([0.4, -0.1, 0.5], 0.05, 0.3, rotation=ROT_X90),
}


@pytest.mark.parametrize("kind", list(PANDA_OBSTACLES))
def test_panda_gradients_match_central_differences(panda, kind):
    r = panda
    obs = PANDA_OBSTACLES[kind]()
    T_min = CollisionDistance(r, [obs], mode="min")
    T_pairs = CollisionDistance(r, [obs], mode="pairs")
    rng = np.random.default_rng(["sphere", "box", "capsule"].index(kind))
    checked, negative = 0, 0
    for _attempt in range(30):
        if checked == 4:
            break
        x = rng.uniform(r.lower, r.upper) * 0.8
        vp, _ = check_gradient(T_pairs, r, x, what=f"panda {kind} pairs")
        negative += int(np.any(vp < 0))
        if not argmin_is_stable(T_pairs, r, x):
            continue
        vm, _ = check_gradient(T_min, r, x, what=f"panda {kind} min")
        assert vm[0] == pytest.approx(vp.min(), abs=1e-12)
        checked += 1
    assert checked == 4, "the closest pair switched inside the stencil at too many configurations"
    assert negative > 0 or kind == "sphere"          # the box and capsule cases include penetration


def test_panda_penetrating_sphere_gives_negative_distance_and_correct_gradient(panda):
    r = panda
    x = np.array([0.3, -0.4, 0.2, -2.0, 0.1, 1.8, 0.5])
    M, cap = placed(r, x, "panda_hand_0")                          # the hand: a capsule (merged cylinder)
    assert isinstance(cap, coal.Capsule)
    center = M.act(np.array([0.02, 0.01, 0.03]))
    ob = Sphere(center, 0.05)
    T_min = CollisionDistance(r, [ob], mode="min")
    T_pairs = CollisionDistance(r, [ob], mode="pairs")
    vp, _ = check_gradient(T_pairs, r, x, what="panda penetrating pairs")
    k = T_pairs.pair_names.index(("panda_hand_0", "obstacle_0_sphere"))
    expected = segment_distance(center, M, cap.halfLength) - cap.radius - 0.05
    assert expected < -0.05
    assert vp[k] == pytest.approx(expected, abs=1e-9)
    assert argmin_is_stable(T_pairs, r, x)
    vm, Jm = check_gradient(T_min, r, x, what="panda penetrating min")
    assert vm[0] < -0.05 and np.abs(Jm).max() > 0.1


# ------------------------------------------------------------------------------------- gradients: Talos


def test_talos_obstacle_gradients_in_the_chart(talos):
    r = talos
    obs = [Sphere([0.30, 0.40, 0.85], 0.08), Box([0.35, -0.45, 0.8], [0.1, 0.2, 0.3])]
    T_min = CollisionDistance(r, obs, mode="min")
    T_pairs = CollisionDistance(r, obs, mode="pairs")
    rng = np.random.default_rng(7)
    checked = 0
    for _attempt in range(30):
        if checked == 3:
            break
        x = rng.normal(0.0, 0.2, r.nv)
        _, Jp = check_gradient(T_pairs, r, x, what="talos obstacles pairs")
        assert np.abs(Jp[:, :6]).max() > 0.1           # the free-flyer moves the robot, not the obstacles
        if not argmin_is_stable(T_pairs, r, x):
            continue
        check_gradient(T_min, r, x, what="talos obstacles min")
        checked += 1
    assert checked == 3


def test_talos_self_collision_gradients_within_margin(talos):
    r = talos
    margin = 0.05
    T_pairs = CollisionDistance(r, self_collision=True, margin=margin, mode="pairs")
    T_min = CollisionDistance(r, self_collision=True, margin=margin, mode="min")
    rng = np.random.default_rng(11)
    checked = 0
    for _attempt in range(30):
        if checked == 2:
            break
        x = rng.normal(0.0, 0.2, r.nv)
        v, J = check_gradient(T_pairs, r, x, what="talos self pairs")
        inside = v < margin
        assert 0 < inside.sum() < T_pairs.n_pairs
        assert np.all(v <= margin) and np.all(J[~inside] == 0) and np.all(np.abs(J[inside]).max(axis=1) > 0)
        assert np.abs(J[:, :6]).max() < 1e-9           # self distances do not depend on the base
        if not argmin_is_stable(T_pairs, r, x):
            continue
        vm, _ = check_gradient(T_min, r, x, what="talos self min")
        assert vm[0] == pytest.approx(v.min(), abs=1e-12)
        checked += 1
    assert checked == 2


def test_gradient_equals_the_point_jacobian_formula(talos):
    # dd/dv = nᵀ (J_p2 − J_p1) with J_pi the LOCAL_WORLD_ALIGNED Jacobian of the witness point on body i
    r = talos
    T = CollisionDistance(r, self_collision=True, margin=0.05, mode="pairs")
    x = np.random.default_rng(5).normal(0.0, 0.2, r.nv)
    kin = Kinematics(r, x[None], needs=T.needs(r))
    grad_v = kin.extras[T]["grad"][0]
    m, d = r.model, r.model.createData()
    q = kin.Q[0]
    pin.computeJointJacobians(m, d, q)
    gm, gd = T.gmodel, pin.GeometryData(T.gmodel)
    pin.updateGeometryPlacements(m, d, gm, gd)
    k = int(np.argmin(kin.extras[T]["values"][0]))
    res = pin.computeDistance(gm, gd, k)
    cp = gm.collisionPairs[k]
    g = np.zeros(m.nv)
    for gi, p, s in ((cp.first, res.getNearestPoint1(), -1), (cp.second, res.getNearestPoint2(), +1)):
        j = gm.geometryObjects[gi].parentJoint
        Jp = pin.getFrameJacobian(m, d, j, pin.SE3(np.eye(3), d.oMi[j].actInv(p)), pin.LOCAL_WORLD_ALIGNED)[:3]
        g += s * res.normal @ Jp
    np.testing.assert_allclose(grad_v[k], g, atol=1e-12)
    assert np.abs(g).max() > 0.01


# ------------------------------------------------------------------------------------- values


def test_sphere_sphere_distance_agrees_with_coal_and_closed_form(panda):
    r = panda
    x = np.array([0.1, 0.3, -0.2, -1.5, 0.2, 1.2, -0.4])
    M, sph = placed(r, x, "panda_hand_1", capsules=False)          # the URDF's primitives, unmerged
    assert isinstance(sph, coal.Sphere)
    c, rad = M.translation, sph.radius
    for offset, sign in (([0.25, -0.1, 0.05], +1), ([0.03, 0.0, -0.02], -1)):
        center = c + np.array(offset)
        T = CollisionDistance(r, [Sphere(center, 0.07)], links=["panda_hand"], mode="pairs", capsules=False)
        k = T.pair_names.index(("panda_hand_1", "obstacle_0_sphere"))
        value = T(r, x)[0][0, k]
        req, res = coal.DistanceRequest(), coal.DistanceResult()
        ref = coal.distance(coal.Sphere(rad), coal.Transform3s(np.eye(3), c),
                            coal.Sphere(0.07), coal.Transform3s(np.eye(3), center), req, res)
        assert value == pytest.approx(ref, abs=1e-10)
        assert value == pytest.approx(np.linalg.norm(offset) - rad - 0.07, abs=1e-10)
        assert np.sign(value) == sign


def test_merged_capsules_equal_the_union_of_cylinder_and_end_spheres(panda):
    r = panda
    obs = [Sphere([0.35, 0.0, 0.65], 0.10), Sphere([-0.3, 0.3, 0.3], 0.05)]
    T_cap = CollisionDistance(r, obs, mode="pairs")
    T_raw = CollisionDistance(r, obs, mode="pairs", capsules=False, cylinders="exact")
    assert all(isinstance(o.geometry, coal.Capsule) for o in robot_geometry(r).gmodel.geometryObjects)
    assert T_cap.n_pairs == 2 * 13 and T_raw.n_pairs == 2 * 39
    X = np.random.default_rng(3).uniform(r.lower, r.upper, (20, r.nv)) * 0.8
    v_cap, _ = T_cap(r, X)
    v_raw, _ = T_raw(r, X)
    raw = {p: v_raw[:, i] for i, p in enumerate(T_raw.pair_names)}
    checked = 0
    for i, (g, o) in enumerate(T_cap.pair_names):
        union = np.min([raw[(g[:-1] + str(int(g[-1]) + j), o)] for j in range(3)], axis=0)
        ok = union > 0                                   # for separated shapes: distance to a union = min
        np.testing.assert_allclose(v_cap[ok, i], union[ok], atol=1e-4)        # URDF rounding of the caps
        checked += ok.sum()
    assert checked > 200
    vm_cap, _ = CollisionDistance(r, obs)(r, X)
    assert np.all(vm_cap[:, 0] <= v_raw.min(axis=1) + 1e-4)


def test_mesh_obstacle_hull_matches_box_and_mesh_file(panda, tmp_path):
    r = panda
    size, center = np.array([0.12, 0.2, 0.3]), np.array([0.45, 0.05, 0.45])
    corners = np.array([[i, j, k] for i in (-0.5, 0.5) for j in (-0.5, 0.5) for k in (-0.5, 0.5)]) * size
    obj = tmp_path / "cube.obj"
    faces = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
             [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    obj.write_text("".join(f"v {a} {b} {c}\n" for a, b, c in corners)
                   + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces))
    X = np.random.default_rng(2).uniform(r.lower, r.upper, (5, r.nv)) * 0.8
    ref, _ = CollisionDistance(r, [Box(center, size)], mode="pairs")(r, X)
    for ob in (Mesh(corners + center, faces), Mesh(corners, center=center), Mesh(path=obj, center=center)):
        v, _ = CollisionDistance(r, [ob], mode="pairs")(r, X)
        np.testing.assert_allclose(v, ref, atol=1e-8)
    assert ref.min() < 0 < ref.max()


def test_margin_clips_values_and_zeroes_gradients(panda):
    r = panda
    obs = [Sphere([0.35, 0.0, 0.65], 0.10), Box([0.4, 0.1, 0.5], [0.1, 0.2, 0.3])]
    X = np.random.default_rng(4).uniform(r.lower, r.upper, (6, r.nv)) * 0.8
    v, J = CollisionDistance(r, obs, mode="pairs")(r, X)
    vm, Jm = CollisionDistance(r, obs, mode="pairs", margin=0.1)(r, X)
    inside = v < 0.1
    assert 0 < inside.sum() < inside.size
    np.testing.assert_allclose(vm, np.minimum(v, 0.1))
    np.testing.assert_allclose(Jm[inside], J[inside])
    assert np.all(Jm[~inside] == 0)
    vmin, _ = CollisionDistance(r, obs, margin=0.1)(r, X)
    np.testing.assert_allclose(vmin[:, 0], np.minimum(v.min(axis=1), 0.1))


def test_pruned_min_equals_the_min_over_all_pairs(talos):
    # many pairs: mode "min" visits pairs by bounding-sphere lower bound and stops early
    r = talos
    X = np.random.default_rng(9).normal(0.0, 0.2, (20, r.nv))
    obs = [Sphere([0.3, 0.4, 0.85], 0.08), Box([0.35, -0.45, 0.8], [0.1, 0.2, 0.3]),
           Capsule([0.25, 0.0, 0.35], 0.05, 0.5, rotation=ROT_X90)]
    for kw in (dict(obstacles=obs), dict(self_collision=True), dict(self_collision=True, margin=0.02)):
        T_min = CollisionDistance(r, **kw)
        T_all = CollisionDistance(r, mode="pairs", **kw)
        assert T_min._prune and T_min.n_pairs > 150
        v_min, J_min = T_min(r, X)
        v_all, J_all = T_all(r, X)
        np.testing.assert_array_equal(v_min[:, 0], v_all.min(axis=1))
        k = np.argmin(v_all, axis=1)
        np.testing.assert_allclose(J_min[:, 0], J_all[np.arange(len(X)), k], atol=1e-12)


def test_moving_an_obstacle_equals_rebuilding(panda):
    r = panda
    X = np.random.default_rng(6).uniform(r.lower, r.upper, (4, r.nv)) * 0.8
    T = CollisionDistance(r, [Box([0.4, 0.1, 0.5], [0.1, 0.2, 0.3])], mode="pairs")
    T.set_obstacle_pose(0, [0.3, -0.2, 0.6], pin.utils.rotate("y", 0.4))
    moved, _ = T(r, X)
    fresh, _ = CollisionDistance(r, [Box([0.3, -0.2, 0.6], [0.1, 0.2, 0.3], pin.utils.rotate("y", 0.4))],
                                 mode="pairs")(r, X)
    np.testing.assert_allclose(moved, fresh, atol=1e-12)


def test_values_do_not_depend_on_the_batch_order(panda):
    # coal warm-starts GJK from the previous call by default; EPA on a cylinder then lands on different
    # (wrong) penetration depths depending on which configuration came before (seen: 1.2 cm apart)
    r = panda
    T = CollisionDistance(r, [PANDA_OBSTACLES["capsule"]()], mode="pairs", capsules=False, cylinders="exact")
    x = np.random.default_rng(1).uniform(r.lower, r.upper) * 0.8
    E = np.eye(r.nv) * 1e-3
    X = np.concatenate([x + E, x - E])
    batch, _ = T(r, X)
    alone = np.concatenate([T(r, xx)[0] for xx in X])
    reverse, _ = T(r, X[::-1])
    assert np.any(batch < 0)
    np.testing.assert_allclose(batch, alone, rtol=0, atol=1e-9)
    np.testing.assert_allclose(batch, reverse[::-1], rtol=0, atol=1e-9)


def test_shared_kinematics_with_other_terms(talos):
    r = talos
    X = np.random.default_rng(8).normal(0.0, 0.2, (3, r.nv))
    T = CollisionDistance(r, [Sphere([0.3, 0.4, 0.85], 0.08)], self_collision=True, margin=0.05)
    F = FramePosition("gripper_left_base_link")
    kin = Kinematics(r, X, needs=F.needs(r) | T.needs(r))
    for t in (T, F):
        v, J = t.evaluate(kin)
        v1, J1 = t(r, X)
        np.testing.assert_allclose(v, v1)
        np.testing.assert_allclose(J, J1)
    v2, J2 = T.evaluate(kin)                          # a second evaluate does not compose the chart twice
    np.testing.assert_allclose(J2, T(r, X)[1])


def test_sparse_chart_composition_equals_dense(talos):
    # few rows with a gradient (margin): the chart is applied to those rows only
    r = talos
    obs = [Sphere([0.30, 0.40, 0.85], 0.08), Box([0.35, -0.45, 0.8], [0.1, 0.2, 0.3])]
    X = np.random.default_rng(12).normal(0.0, 0.2, (6, r.nv))
    v, J = CollisionDistance(r, obs, mode="pairs")(r, X)
    vm, Jm = CollisionDistance(r, obs, mode="pairs", margin=0.12)(r, X)
    inside = v < 0.12
    assert 0 < inside.mean() < 0.25
    np.testing.assert_allclose(Jm[inside], J[inside], atol=1e-12)
    assert np.abs(J[inside][:, :6]).max() > 0.1 and np.all(Jm[~inside] == 0)


# ------------------------------------------------------------------------------------- pairs


def _srdf_disabled(path):
    return {frozenset((e.get("link1"), e.get("link2"))) for e in ET.parse(path).getroot().iter("disable_collisions")}


@pytest.mark.parametrize("name", ["panda", "talos"])
def test_self_pairs_skip_srdf_and_same_joint_pairs(name):
    r = robot(name)
    T = CollisionDistance(r, self_collision=True, margin=0.05, mode="pairs")
    base = robot_geometry(r)
    link = dict(zip(base.names, base.links))
    joint = {o.name: o.parentJoint for o in base.gmodel.geometryObjects}
    disabled = _srdf_disabled(r.srdf)
    names = T.pair_names
    assert len(names) == len(set(map(frozenset, names))) == T.n_pairs == T.dim
    assert all(joint[a] != joint[b] for a, b in names)
    assert not any(frozenset((link[a], link[b])) in disabled for a, b in names)
    n_geoms = len(base.names)
    all_pairs = sum(1 for i in range(n_geoms) for j in range(i + 1, n_geoms)
                    if joint[base.names[i]] != joint[base.names[j]])
    assert 0 < T.n_pairs < all_pairs               # the SRDF removed some pairs
    if name == "talos":
        assert T.n_pairs == 883
        assert all(isinstance(o.geometry, (coal.Convex, coal.Box, coal.Cylinder))
                   for o in base.gmodel.geometryObjects)            # meshes became convex hulls


def test_links_subset_and_pair_order(panda):
    r = panda
    obs = [Sphere([0.4, 0, 0.6], 0.1), Capsule([0.3, 0.3, 0.4], 0.05, 0.3)]
    T = CollisionDistance(r, obs, links=["panda_hand", "panda_link7"], mode="pairs")
    hand = [n for n in robot_geometry(r).names if n.startswith(("panda_hand_", "panda_link7_"))]
    assert T.pair_names == [(g, o) for o in ("obstacle_0_sphere", "obstacle_1_capsule") for g in hand]
    assert CollisionDistance(r, obs).n_pairs == 2 * len(robot_geometry(r).names)


# ------------------------------------------------------------------------------------- errors


@pytest.mark.parametrize("make, match", [
    (lambda: Sphere([0, 0, 0], -0.1), "radius"),
    (lambda: Sphere([0, 0], 0.1), "center"),
    (lambda: Sphere([0, np.nan, 0], 0.1), "center"),
    (lambda: Box([0, 0, 0], [0.1, 0.2]), "size"),
    (lambda: Box([0, 0, 0], [0.1, 0.0, 0.2]), "size"),
    (lambda: Box([0, 0, 0], [0.1, 0.1, 0.1], rotation=np.diag([1.0, 1.0, 2.0])), "rotation"),
    (lambda: Box([0, 0, 0], [0.1, 0.1, 0.1], rotation=np.diag([1.0, 1.0, -1.0])), "rotation"),
    (lambda: Capsule([0, 0, 0], 0.1, -1.0), "length"),
    (lambda: Cylinder([0, 0, 0], "a", 1.0), "radius"),
    (lambda: Mesh(np.zeros((3, 3))), "at least 4 points"),
    (lambda: Mesh(np.c_[np.random.default_rng(0).random((10, 2)), np.zeros(10)]), "flat"),
    (lambda: Mesh(np.random.default_rng(0).random((10, 3)), faces=[[0, 1, 10]]), "faces"),
    (lambda: Mesh(np.random.default_rng(0).random((10, 2))), "vertices"),
    (lambda: Mesh(), "exactly one"),
    (lambda: obstacle({"type": "cone", "center": [0, 0, 0]}), "unknown obstacle type"),
    (lambda: obstacle({"type": "sphere", "center": [0, 0, 0], "radius": 0.1, "colour": 1}), "bad arguments"),
    (lambda: obstacle([0, 0, 0]), "dict"),
])
def test_bad_obstacles_raise_value_errors(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_flat_point_set_is_rejected_before_qhull():
    # qhull inside coal crashes the interpreter on a flat point set: the check must come first
    V = np.c_[np.random.default_rng(1).random((10, 2)), 1e-12 * np.random.default_rng(2).random(10)]
    with pytest.raises(ValueError, match="flat"):
        convex_hull(V)


def test_bad_transformation_arguments(panda, talos):
    ob = Sphere([0.4, 0, 0.6], 0.1)
    with pytest.raises(KeyError, match="no link 'panda_hnad'.*did you mean 'panda_hand'"):
        CollisionDistance(panda, [ob], links=["panda_hnad"])
    with pytest.raises(ValueError, match="margin"):
        CollisionDistance(panda, [ob], margin=0.0)
    with pytest.raises(ValueError, match="mode"):
        CollisionDistance(panda, [ob], mode="max")
    with pytest.raises(ValueError, match="obstacles or self_collision"):
        CollisionDistance(panda, [])
    with pytest.raises(ValueError, match="already used"):
        CollisionDistance(panda, [Sphere([0, 0, 1], 0.1, name="panda_hand_0")])
    with pytest.raises(FileNotFoundError):
        Mesh(path="/nonexistent/mesh.stl")
    T = CollisionDistance(panda, [ob])
    with pytest.raises(ValueError, match="built for a model with nq=7"):
        T(talos, np.zeros((1, talos.nv)))
