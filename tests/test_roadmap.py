"""The planning problems (constants, validity, constraint Jacobians) and the roadmap from a mixture: every returned
path re-checked by independent code (Pinocchio frame placements, pinvi's coal *distances* through the
transformations, the joint box), every step within the resolution."""

import numpy as np
import pinocchio as pin
import pytest
from conftest import assert_close_rel, central_jacobian

import pinvi
from pinvi.planning.roadmap import Roadmap, check_edge, densify, interpolate, path_length, project_points, shortcut
from pinvi.problems.planning import (PANDA_HEIGHT, PANDA_SPHERE_CENTER, PANDA_SPHERE_RADIUS, TALOS_PLATE_CENTER,
                                     TALOS_PLATE_SIZE, planning_panda, planning_talos)
from pinvi.transformations.frames import FrameAxis
from pinvi.robot.kinematics import Kinematics
from pinvi.transformations.collision import Box, CollisionDistance, Sphere


# ------------------------------------------------------------------------------------------ independent re-check
class Recheck:
    """Validity by other code than `PathValidity`: frame placements from Pinocchio's forward kinematics, coal signed
    distances (`CollisionDistance`, distance ≥ 0) instead of boolean collision tests, the box by the robot's limits."""

    def __init__(self, problem):
        self.p = problem
        r = problem.robot
        if problem.name == "planning-panda":
            self.distance = CollisionDistance(r, [Sphere(PANDA_SPHERE_CENTER, PANDA_SPHERE_RADIUS)], mode="min")
        else:
            self.distance = CollisionDistance(r, [Box(TALOS_PLATE_CENTER, TALOS_PLATE_SIZE)], self_collision=True,
                                              mode="min", margin=0.05)

    def states(self, X):
        p, r = self.p, self.p.robot
        X = np.atleast_2d(X)
        ok = np.all((X >= p.lower - 1e-12) & (X <= p.upper + 1e-12), axis=1)
        if p.name == "planning-talos":
            assert np.all(np.abs(X[:, :3]) <= 0.5 + 1e-12) and np.all(np.abs(X[:, 3:6]) <= 0.8 + 1e-12)
        d = self.distance(r, X)[0][:, 0]
        ok &= d >= -1e-9
        m, data = r.model, r.model.createData()
        for n, q in enumerate(r.to_q(X)):
            pin.forwardKinematics(m, data, q)
            pin.updateFramePlacements(m, data)
            if p.name == "planning-panda":
                M = data.oMf[r.frame_id("panda_hand_tcp")]
                ok[n] &= abs(M.translation[2] - PANDA_HEIGHT) <= 2.576 * 0.005
                ok[n] &= np.arccos(np.clip(-M.rotation[2, 2], -1, 1)) <= 0.05
            else:
                for frame, ref in (("left_sole_link", [-0.01, 0.085, 0.0]), ("right_sole_link", [-0.01, -0.085, 0.0])):
                    M = data.oMf[r.frame_id(frame)]
                    ok[n] &= np.linalg.norm(M.translation - ref) / 0.01 <= 3.368
                    ok[n] &= np.linalg.norm(pin.log3(M.rotation)) <= 3.368 * 0.05 / np.sqrt(2)
                c = pin.centerOfMass(m, data, q)
                ok[n] &= -0.11 <= c[0] <= 0.09 and -0.135 <= c[1] <= 0.135
        return ok

    def path(self, path, start, goal):
        P = np.asarray(path)
        assert np.allclose(P[0], start) and np.allclose(P[-1], goal)
        steps = np.max(np.abs(np.diff(P, axis=0)), axis=1)
        assert np.all(steps <= self.p.resolution + 1e-9), steps.max()
        ok = self.states(P)
        assert np.all(ok), f"{(~ok).sum()} invalid states of {len(P)}"
        assert path_length(P) == pytest.approx(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))


@pytest.fixture(scope="module")
def panda():
    return planning_panda()


@pytest.fixture(scope="module")
def panda_model(panda):
    return pinvi.solve(panda, seed=0, components=12, steps=80, progress=False, evaluate=False).model


# ------------------------------------------------------------------------------------------ problems
def test_interpolate_and_densify():
    a, b = np.array([0.0, 1.0, -1.0]), np.array([0.33, 0.9, -1.2])
    P = interpolate(a, b, 0.05)
    assert np.allclose(P[0], a) and np.allclose(P[-1], b)
    assert np.max(np.abs(np.diff(P, axis=0))) <= 0.05 + 1e-12 and len(P) == 8          # ⌈0.33/0.05⌉ = 7 steps
    D = densify(np.stack([a, b, a]), 0.05)
    assert len(D) == 15 and np.allclose(D[7], b)
    a, b = np.array([2.610434542726609, 0.0]), np.array([-1.401605437600255, 1.0])    # a + (b − a) ≠ b here
    assert a[0] + (b[0] - a[0]) != b[0]
    P = interpolate(a, b, 0.05)
    assert np.array_equal(P[0], a) and np.array_equal(P[-1], b)       # bit for bit: b may sit on a joint limit


def test_queries_valid_and_straight_lines_not(panda):
    qs = panda.queries()
    assert len(qs) == 50
    rc = Recheck(panda)
    S, G = np.array([q["start"] for q in qs]), np.array([q["goal"] for q in qs])
    assert np.all(panda.valid(S)[0]) and np.all(panda.valid(G)[0])
    assert np.all(rc.states(S)) and np.all(rc.states(G))
    bad = 0
    for s, g in zip(S[:10], G[:10]):                 # benchmarks.md: the straight line collides
        bad += not np.all(panda.valid(interpolate(s, g, panda.resolution))[0])
    assert bad >= 9


def test_validity_agrees_with_independent_code(panda, panda_model):
    X = np.concatenate([panda_model.sample(150, np.random.default_rng(3)),
                        np.random.default_rng(4).uniform(panda.lower, panda.upper, (50, 7))])
    ok, per = panda.valid(X, all_checks=True)
    assert 0.2 < ok.mean() < 1.0                    # both kinds present
    np.testing.assert_array_equal(ok, Recheck(panda).states(X))
    assert set(per) == {"box", "height", "tilt", "collision"}


def test_talos_validity_agrees_with_independent_code():
    p = planning_talos()
    qs = p.queries()[:6]
    X = np.array([q["start"] for q in qs] + [q["goal"] for q in qs])
    rng = np.random.default_rng(0)
    Y = np.concatenate([X, X + rng.normal(size=X.shape) * 0.05, 0.5 * (X[:6] + X[6:])])
    ok, _ = p.valid(Y)
    assert ok[:12].all() and not ok.all()
    np.testing.assert_array_equal(ok, Recheck(p).states(Y))


@pytest.mark.parametrize("name", ["planning-panda", "planning-talos"])
def test_constraint_jacobian_matches_finite_differences(name, panda):
    p = panda if name == "planning-panda" else planning_talos()
    c = p.constraint
    x = p.queries()[1]["start"] + np.random.default_rng(1).normal(size=p.dim) * 0.05
    assert_close_rel(c.jacobian(x), central_jacobian(c.function, x), rtol=1e-6, what=name)
    assert np.max(np.abs(c.function(p.queries()[1]["start"]))) < 1e-6        # queries lie on the manifold


def test_frame_axis_jacobian(panda):
    r = panda.robot
    T = FrameAxis("panda_hand_tcp", 2)
    x = panda.queries()[0]["start"]

    def f(v):
        return T.evaluate(Kinematics(r, v[None], needs=T.needs(r)), jacobian=False)[0][0]
    J = T.evaluate(Kinematics(r, x[None], needs=T.needs(r)))[1][0]
    assert_close_rel(J, central_jacobian(f, x), rtol=1e-6)
    with pytest.raises(ValueError, match="axis"):
        FrameAxis("panda_hand_tcp", 3)


# ------------------------------------------------------------------------------------------ roadmap
def test_validity_does_not_depend_on_the_states_checked_before():
    """States within GJK's tolerance of contact (found by bisection along straight lines of planning-talos queries)
    get the same collision answer whatever was checked before them (coal's warm start made 4 of 56 flip) and in
    whatever batch (the batch chart map rounds differently from Pinocchio's integrate)."""
    p = planning_talos()
    qs = p.queries()
    rng = np.random.default_rng(0)
    answers = []
    for q in qs[:12]:
        P = interpolate(q["start"], q["goal"], p.resolution)
        col = p.valid(P, all_checks=True)[1]["collision"]
        for i in np.flatnonzero(col[1:] != col[:-1])[:6]:
            lo, hi, c_lo = P[i], P[i + 1], col[i]
            for _ in range(45):
                m = 0.5 * (lo + hi)
                if p.valid(m[None], all_checks=True)[1]["collision"][0] == c_lo:
                    lo = m
                else:
                    hi = m
            for x in (lo, hi):                         # after other states, in small and large batches, alone
                seen = {bool(p.valid(np.vstack([P[rng.integers(len(P), size=n)], x[None]]), all_checks=True)[1]
                             ["collision"][-1]) for _ in range(4) for n in (3, 15)}
                seen.add(bool(p.valid(x[None], all_checks=True)[1]["collision"][0]))
                answers.append(len(seen))
    assert len(answers) > 40 and max(answers) == 1, f"{sum(a > 1 for a in answers)} of {len(answers)} flip"


def test_roadmap_paths_recheck(panda, panda_model):
    road = Roadmap.from_mixture(panda, panda_model, samples=400, seed=0)
    assert road.build_counts["valid"] > 100
    rc = Recheck(panda)
    for q in panda.queries()[:3]:
        r = road.query(q["start"], q["goal"], seconds=20)
        assert r.solved, r.reason
        rc.path(r.path, q["start"], q["goal"])
        assert r.length == pytest.approx(path_length(r.path))
        assert r.projections == 0 and r.checked > 0
    n, labels = road.components()
    assert len(labels) == len(road.nodes) and 1 <= n < len(road.nodes)


def test_shortcut_passes_and_random_tries(panda, panda_model):
    """More greedy passes and random shortcuts shorten a roadmap path further; every result re-checks (valid states,
    steps within the resolution, the same endpoints), the same seed gives the same path, a path is never longer."""
    road = Roadmap.from_mixture(panda, panda_model, samples=400, seed=0)
    rc = Recheck(panda)
    lengths = []
    for q in panda.queries()[:4]:
        r = road.query(q["start"], q["goal"], seconds=20, shortcut=False)
        assert r.solved, r.reason
        one, c1, _ = shortcut(panda, r.path)
        more, c2, _ = shortcut(panda, r.path, passes=4, tries=60, rng=3)
        again, _, _ = shortcut(panda, r.path, passes=4, tries=60, rng=3)
        for P in (one, more):
            rc.path(P, q["start"], q["goal"])
        assert np.array_equal(more, again) and c2 >= c1 > 0
        assert path_length(more) <= path_length(one) + 1e-9 <= path_length(r.path) + 2e-9
        lengths.append((path_length(r.path), path_length(one), path_length(more)))
    raw, one, more = np.sum(lengths, axis=0)
    assert more < one < raw, lengths


def test_roadmap_reasons(panda, panda_model):
    road = Roadmap.from_mixture(panda, panda_model, samples=200, seed=1)
    q = panda.queries()[0]
    bad = q["start"].copy()
    bad[0] = panda.upper[0] + 0.1
    r = road.query(bad, q["goal"])
    assert not r.solved and "start configuration is invalid (box" in r.reason
    tiny = Roadmap(panda, road.nodes[:2], neighbours=1)
    r = tiny.query(q["start"], q["goal"])
    assert not r.solved and "no path in the roadmap" in r.reason
    with pytest.raises(ValueError, match="nodes"):
        Roadmap(panda, np.zeros((3, 5)))


def test_projected_edges_stay_on_the_constraints(panda):
    q = panda.queries()[2]
    a, b = q["start"], q["start"] + 0.3 * (q["goal"] - q["start"])
    pts, checked, proj = check_edge(panda, a, b, project=True)
    assert proj > 0
    if pts is not None:
        assert np.max(np.abs(np.diff(pts, axis=0))) <= panda.resolution + 1e-12
    X, _ = project_points(panda, interpolate(a, b, 0.02)[1:-1])
    lin = interpolate(a, b, 0.02)[1:-1]
    err = lambda Y: np.abs([panda.constraint.function(y) for y in Y]).max()     # noqa: E731
    assert err(X) < 1e-3 and err(X) < 0.1 * err(lin)
