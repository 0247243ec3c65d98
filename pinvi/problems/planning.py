"""The planning benchmarks (benchmarks.md, "planning"): planning-panda and planning-talos, with exactly the shared
constants, their path validity (`PlanningProblem.valid`), the equality constraints OMPL's projection uses
(`PlanningProblem.constraint`), their query sets, and the recipe of the mixture pinvi plans with.

* planning-panda — panda7's robot; along the whole path: panda_hand_tcp at height z = 0.45 (valid when
  |z − 0.45| ≤ 2.576 · 0.005), the hand's z axis down (angle to −z_world ≤ 0.05 rad), joint limits (hard), no
  robot geometry penetrating the sphere of radius 0.08 at (0.45, 0, 0.45) (coal). Resolution 0.05 rad.
* planning-talos — talos34's robot; along the whole path: the soles and sole rotations within talos34's success
  radii, the CoM (x, y) inside [−0.11, 0.09] × [−0.135, 0.135] (no margin), hard joint limits, the base within
  ±0.5 m / ±0.8 rad of half_sitting in the chart, no self-collision among the pairs talos.srdf leaves enabled and
  no collision with the plate (a box centred at (0.35, 0.5, 0.92), full size 0.4 × 0.5 × 0.04). Resolution 0.01.

Validity is computed state by state with Pinocchio and coal (`PathValidity`): the chart box first (vectorised),
then forward kinematics, frame and CoM checks, and coal collision tests last, on the pairs whose bounding spheres
overlap (a sphere test proves the others apart). The benchmark's definition — every coal distance ≥ 0 — is the same
predicate as "no coal collision" on these convex shapes; the tests re-check paths with `CollisionDistance`
distances through the problem's target terms, i.e. with other code.

The target of each problem (what `pinvi.solve` fits, `problem.recipe`) is the product of experts of the constraint
set — Gaussians on the equality-type constraints with the benchmark's σ, soft bounds on the inequalities placed
inside the valid set — times a soft box on the gripper's workspace covering the queries' start and goal regions
(and, for Talos, the way around the plate): the mixture then puts its mass where the queries need it. The
mixture's samples are filtered by `valid`; nothing of the target decides validity.

Queries come from the shared data files `planning_panda_queries.json`, `planning_talos_queries.json` (the fixed
start and goal configurations, copied from the shared benchmark data and shipped with pinvi in
`robots/planning/`; the environment variable PINVI_PLANNING_DATA names another folder to read them from).
"""

import json
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin

from pinvi.experts import ConvexPolygon, Gaussian, LowerBound, SoftBox, rotation_gaussian
from pinvi.inference.recipes import Recipe, SeededStart
from pinvi.inference.rules import Adam, WhitenedAdam
from pinvi.problems.base import Problem, gaussian_check, rotation_check
from pinvi.robot.robot import robot_files
from pinvi.problems.benchmarks import LEFT_SOLE, RIGHT_SOLE, TALOS_START
from pinvi.robot import load_robot
from pinvi.target import Target, Term
from pinvi.transformations.collision import Box, CollisionDistance, Sphere
from pinvi.transformations.com import CenterOfMass
from pinvi.transformations.frames import FrameAxis, FramePosition, FrameRotation
from pinvi.transformations.joints import JointCoordinates

__all__ = ["PlanningProblem", "PathValidity", "CollisionTest", "planning_panda", "planning_talos",
           "PLANNING", "PANDA_HEIGHT", "PANDA_HEIGHT_STD", "PANDA_TILT", "PANDA_SPHERE_CENTER", "PANDA_SPHERE_RADIUS",
           "TALOS_PLATE_CENTER", "TALOS_PLATE_SIZE", "TALOS_SUPPORT_BOX", "TALOS_BASE_LIMITS", "query_file",
           "HEIGHT_MARGIN"]

HEIGHT_MARGIN = 2.576                                   # |z − 0.45| ≤ 2.576 σ
PANDA_TCP = "panda_hand_tcp"
PANDA_HEIGHT, PANDA_HEIGHT_STD, PANDA_TILT = 0.45, 0.005, 0.05
PANDA_SPHERE_CENTER, PANDA_SPHERE_RADIUS = np.array([0.45, 0.0, 0.45]), 0.08
PANDA_WORKSPACE = (np.array([0.25, -0.45]), np.array([0.70, 0.45]))          # gripper (x, y) region of the queries

TALOS_GRIPPER = "gripper_left_base_link"
TALOS_PLATE_CENTER, TALOS_PLATE_SIZE = np.array([0.35, 0.5, 0.92]), np.array([0.4, 0.5, 0.04])
TALOS_SUPPORT_BOX = (np.array([-0.11, -0.135]), np.array([0.09, 0.135]))
TALOS_BASE_LIMITS = (0.5, 0.8)                           # |base translation| ≤ 0.5 m, |base rotation| ≤ 0.8 rad
TALOS_WORKSPACE = (np.array([-0.05, 0.05, 0.62]), np.array([0.55, 0.75, 1.22]))   # left gripper: under, around, above


def query_file(name):
    """The query file of a planning problem ('panda' or 'talos'): $PINVI_PLANNING_DATA/ when set, else the copy of
    the shared benchmark data shipped with pinvi (`robots/planning/` in the source tree, `pinvi.robot_files`
    installed). FileNotFoundError naming the places looked at."""
    fname = f"planning_{name}_queries.json"
    places = []
    if os.environ.get("PINVI_PLANNING_DATA"):
        places.append(Path(os.environ["PINVI_PLANNING_DATA"]))
    places.append(Path(str(robot_files().joinpath("planning"))))
    for p in places:
        if (p / fname).is_file():
            return p / fname
    raise FileNotFoundError(f"{fname} not found in {', '.join(map(str, places))} (set PINVI_PLANNING_DATA to the "
                            "folder holding the planning data, or reinstall pinvi)")


# ------------------------------------------------------------------------------------------ transformations
# ------------------------------------------------------------------------------------------ validity
class CollisionTest:
    """Boolean coal collision test of a set of geometry pairs (those of a `CollisionDistance`), with a
    bounding-sphere pre-test: only pairs whose spheres overlap reach coal. No GJK warm start from the previous call
    (coal's cached guess, on by default in Pinocchio's requests): with it, a state within GJK's tolerance of contact
    was valid after some states and invalid after others (4 of 56 such states on planning-talos), so a path checked
    piecewise could fail its re-check."""

    def __init__(self, distance):
        self.gmodel = distance.gmodel
        self.gdata = pin.GeometryData(self.gmodel)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            for req in self.gdata.collisionRequests:
                req.enable_cached_gjk_guess = False
                req.gjk_initial_guess = coal.GJKInitialGuess.DefaultGuess
        objs = self.gmodel.geometryObjects
        joints, centre, radius = [], [], []
        for o in objs:
            g = o.geometry
            g.computeLocalAABB()
            joints.append(int(o.parentJoint))
            centre.append(np.append(o.placement.act(np.array(g.aabb_center, float)), 1.0))   # in the joint frame
            radius.append(float(g.aabb_radius))
        self.joints = sorted(set(joints))
        self.slot = np.searchsorted(self.joints, joints)
        self.centre, self.radius = np.array(centre), np.array(radius)
        self.first = np.array([cp.first for cp in self.gmodel.collisionPairs])
        self.second = np.array([cp.second for cp in self.gmodel.collisionPairs])
        self.pair_names = list(distance.pair_names)
        self.reach = self.radius[self.first] + self.radius[self.second]

    def collides(self, model, data):
        """True if any pair collides at the configuration whose kinematics are in `data` (oMi current)."""
        gm, gd = self.gmodel, self.gdata
        oMi = data.oMi
        H = np.array([oMi[j].homogeneous for j in self.joints])[self.slot]          # (G, 4, 4)
        W = np.einsum("gij,gj->gi", H[:, :3], self.centre)
        gap = np.linalg.norm(W[self.first] - W[self.second], axis=1) - self.reach
        near = np.flatnonzero(gap < 0)
        if not len(near):
            return False
        pin.updateGeometryPlacements(model, data, gm, gd)
        for k in near[np.argsort(gap[near])].tolist():
            if pin.computeCollision(gm, gd, k):
                return True
        return False


class PathValidity:
    """Validity of chart points, state by state (see the module docstring).

    box: (lower, upper) on x, hard; frames: {check name: (frame, predicate(p (3,), R (3, 3)) -> bool)};
    com: predicate(c (3,)) -> bool or None; collision: a `CollisionTest` or None.
    """

    def __init__(self, robot, box, frames=None, com=None, collision=None):
        self.robot, self.box = robot, box
        self.frames = dict(frames or {})
        self.com, self.collision = com, collision
        self.frame_ids = {name: robot.frame_id(f) for name, (f, _) in self.frames.items()}
        self.names = ["box"] + list(self.frames) + (["com"] if com else []) + (["collision"] if collision else [])
        self.data = robot.model.createData()
        self.calls = 0

    def __call__(self, X, all_checks=False):
        """(ok (N,), {check: (N,) bool}) for chart points X (N, nv). Without all_checks the checks stop at a
        row's first failure (later checks of that row read False); with it every check runs on every row."""
        X = np.atleast_2d(np.asarray(X, float))
        N = len(X)
        self.calls += N
        lo, hi = self.box
        per = {name: np.zeros(N, bool) for name in self.names}
        per["box"] = np.all((X >= lo) & (X <= hi), axis=1)
        rows = range(N) if all_checks else np.flatnonzero(per["box"]).tolist()
        if not len(rows):
            return per["box"].copy(), per
        model, data, q_ref = self.robot.model, self.data, self.robot.q_ref
        for n in rows:
            # state by state through Pinocchio's integrate, whatever the batch: `Robot.to_q` takes a NumPy formula
            # for large batches that rounds differently, and a state within GJK's tolerance of contact then had
            # another answer alone than inside a path
            q = pin.integrate(model, q_ref, X[n])
            if self.com:
                pin.centerOfMass(model, data, q, False)                # forward kinematics and the CoM
            else:
                pin.forwardKinematics(model, data, q)
            good = True
            for name, (frame, pred) in self.frames.items():
                M = pin.updateFramePlacement(model, data, self.frame_ids[name])
                per[name][n] = bool(pred(M.translation, M.rotation))
                good &= per[name][n]
                if not good and not all_checks:
                    break
            if self.com and (good or all_checks):
                per["com"][n] = bool(self.com(data.com[0]))
                good &= per["com"][n]
            if self.collision and (good or all_checks):
                per["collision"][n] = not self.collision.collides(model, data)
        ok = np.logical_and.reduce([per[k] for k in self.names])
        return ok, per


# ------------------------------------------------------------------------------------------ constraints
class EqualityConstraint:
    """The equality manifold a constrained planner projects onto, c(x) = 0, state by state (for OMPL's
    `Constraint`): `function(x) -> (m,)`, `jacobian(x) -> (m, nv)` (chart Jacobian, analytic)."""

    def __init__(self, robot, parts, tolerance=1e-3):
        self.robot, self.parts, self.tolerance = robot, parts, tolerance
        self.ids = [robot.frame_id(f) for _, f, _ in parts]
        self.dim = sum({"height": 1, "axis_xy": 2, "position": 3, "rotation": 3}[kind] for kind, _, _ in parts)
        self.data = robot.model.createData()

    def _frames(self, x, jacobian):
        model, data = self.robot.model, self.data
        x = np.asarray(x, float)
        q = pin.integrate(model, self.robot.q_ref, x)                 # the chart, state by state
        if jacobian:
            pin.computeJointJacobians(model, data, q)
        else:
            pin.forwardKinematics(model, data, q)
        return x, q

    def function(self, x):
        self._frames(x, False)
        out = []
        for (kind, _, ref), fid in zip(self.parts, self.ids):
            M = pin.updateFramePlacement(self.robot.model, self.data, fid)
            if kind == "height":
                out.append([M.translation[2] - ref])
            elif kind == "axis_xy":
                out.append(M.rotation[:2, 2])
            elif kind == "position":
                out.append(M.translation - ref)
            else:
                out.append(pin.log3(M.rotation))
        return np.concatenate(out)

    def jacobian(self, x):
        X, q = self._frames(x, True)
        model, data = self.robot.model, self.data
        rows = []
        for (kind, _, ref), fid in zip(self.parts, self.ids):
            M = pin.updateFramePlacement(model, data, fid)
            J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            if kind == "height":
                rows.append(J[2:3])
            elif kind == "axis_xy":
                a = M.rotation[:, 2]
                rows.append((-pin.skew(a) @ J[3:])[:2])                 # d(R e_z) = ω × (R e_z)
            elif kind == "position":
                rows.append(J[:3])
            else:
                rows.append(pin.Jlog3(M.rotation) @ M.rotation.T @ J[3:])
        Jv = np.concatenate(rows)
        if self.robot.free_flyer:
            return Jv @ pin.dIntegrate(model, self.robot.q_ref, X, pin.ARG1)
        return Jv


# ------------------------------------------------------------------------------------------ problems
@dataclass
class PlanningProblem(Problem):
    """A planning benchmark: a `Problem` (robot, target of the constraint set, box, recipe) with the path validity
    (`valid`, also what `success` reports), the checking resolution, the equality constraint of OMPL's projected
    space, the constraint-only problem the IK projection climbs (`constraint_problem`), whether roadmap edges
    project their intermediate points (`project_edges`), the query set, and the settings pinvi plans it with
    (`planner`, read by `pinvi.planning.ompl.OMPLPlanner.for_problem`: the space OMPL's PRM plans on with pinvi's
    samples ("space": "chart", the constraint set itself, or "projected"), the query time limit of benchmarks.md
    ("seconds"), milestones of the roadmap grown once from the mixture for the PRM on the constraint set
    ("chart_milestones") and on OMPL's projected space ("projected_milestones"), the share of that build given to
    OMPL's roadmap expansion ("expand", `OMPLPlanner.grow`), seconds of OMPL's path simplifier
    on each solution before pinvi's shortcut ("simplify"), optionally that shortcut's passes and random tries
    ("shortcut", `pinvi.planning.roadmap.shortcut`; default one greedy pass) and the endpoint bridges ("bridge", the
    settings of `pinvi.planning.ompl.OMPLPlanner`'s bridge=))."""

    resolution: float = 0.05
    validity: object = None
    constraint: object = None
    constraint_problem: object = None
    project_edges: bool = False
    query_name: str = ""
    query_keys: tuple = ("x_start", "x_goal")
    terms_for_recheck: dict = field(default_factory=dict)
    planner: dict = field(default_factory=lambda: dict(space="chart", seconds=10.0, chart_milestones=1000,
                                                       projected_milestones=300, expand=0.0, simplify=0.0))

    def valid(self, X, all_checks=False):
        """(ok (N,), {check: (N,) bool}): the benchmark's validity of chart points (hard, state by state)."""
        return self.validity(X, all_checks=all_checks)

    def success(self, X, terms=None):
        ok, per = self.valid(X, all_checks=True)
        if terms is not None:
            per = {k: v for k, v in per.items() if k in terms}
        return ok, per

    def queries(self, path=None):
        """The query set: a list of {"query", "start", "goal", "start_target", "goal_target"} (chart points)."""
        p = Path(path) if path is not None else query_file(self.query_name)
        try:
            data = json.loads(p.read_text())
            out = []
            for q in data["queries"]:
                out.append({"query": int(q["query"]), "start": np.array(q[self.query_keys[0]], float),
                            "goal": np.array(q[self.query_keys[1]], float),
                            "start_target": np.array(q["start_target"], float),
                            "goal_target": np.array(q["goal_target"], float)})
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"cannot read the planning queries {p}: {exc}") from None
        for q in out:
            if q["start"].shape != (self.dim,) or q["goal"].shape != (self.dim,):
                raise ValueError(f"{p}: query {q['query']} has configurations of the wrong size (nv = {self.dim})")
        return out


def _tilt_ok(limit):
    return lambda p, R: np.arccos(np.clip(-R[2, 2], -1.0, 1.0)) <= limit


def planning_panda_recipe():
    """Projected seeding (Laplace covariances), plain Adam with re-seeding, K = 40, S = 20, 500 steps."""
    return Recipe(components=40, start=SeededStart(iters=20), rule=Adam(samples=20), steps=500, reseed_every=50,
                  note="mixture over the constraint set (height, tilt, joint limits, sphere) and the query workspace")


def planning_panda():
    r = load_robot("panda")
    lo, hi = r.lower.copy(), r.upper.copy()
    sphere = Sphere(PANDA_SPHERE_CENTER, PANDA_SPHERE_RADIUS)
    dist = CollisionDistance(r, obstacles=[sphere], mode="min")
    tilt_std = PANDA_TILT / 3.03                        # 99 % of a 2-D deviation within the 0.05 rad limit
    terms = [Term(FramePosition(PANDA_TCP, rows=[2]), Gaussian([PANDA_HEIGHT], std=PANDA_HEIGHT_STD), name="height"),
             Term(FrameAxis(PANDA_TCP, 2), Gaussian([0.0, 0.0, -1.0], std=tilt_std), name="tilt"),
             Term(JointCoordinates(), SoftBox(lo + 0.02, hi - 0.02, 0.01), name="joint_limits"),
             Term(dist, LowerBound(0.01, 0.005), name="obstacle"),
             Term(FramePosition(PANDA_TCP, rows=[0, 1]), SoftBox(*PANDA_WORKSPACE, 0.03), name="workspace")]
    target = Target(r, terms, name="planning-panda")
    band = HEIGHT_MARGIN * PANDA_HEIGHT_STD
    validity = PathValidity(r, (lo, hi), frames={
        "height": (PANDA_TCP, lambda p, R: abs(p[2] - PANDA_HEIGHT) <= band),
        "tilt": (PANDA_TCP, _tilt_ok(PANDA_TILT))}, collision=CollisionTest(dist))
    constraint = EqualityConstraint(r, [("height", PANDA_TCP, PANDA_HEIGHT), ("axis_xy", PANDA_TCP, None)])
    cterms = [Term(FramePosition(PANDA_TCP, rows=[2]), Gaussian([PANDA_HEIGHT], std=PANDA_HEIGHT_STD / 10), name="height"),
              Term(FrameAxis(PANDA_TCP, 2), Gaussian([0.0, 0.0, -1.0], std=tilt_std / 10), name="tilt")]
    cproblem = Problem("planning-panda-constraints", r, Target(r, cterms, name="planning-panda-constraints"), lo, hi)
    recheck = {"height": lambda u: np.abs(u[:, 0] - PANDA_HEIGHT) <= band,
               "tilt": lambda u: np.arccos(np.clip(-u[:, 2], -1, 1)) <= PANDA_TILT,
               "obstacle": lambda u: u[:, 0] >= 0.0}
    return PlanningProblem("planning-panda", r, target, lo, hi, {}, "Panda: gripper upright at z = 0.45 around a sphere",
                           {"sphere": (PANDA_SPHERE_CENTER, PANDA_SPHERE_RADIUS), "workspace": PANDA_WORKSPACE},
                           recipe=planning_panda_recipe(), resolution=0.05, validity=validity, constraint=constraint,
                           constraint_problem=cproblem, query_name="panda", query_keys=("q_start", "q_goal"),
                           terms_for_recheck=recheck,
                           planner=dict(space="chart", seconds=10.0, chart_milestones=1000, projected_milestones=300,
                                        expand=0.0, simplify=0.0))


def talos_planning_box(r):
    """The chart box of planning-talos: base ±0.5 m / ±0.8 rad around half_sitting, hard joint limits."""
    lo, hi = r.lower.copy(), r.upper.copy()
    t, a = TALOS_BASE_LIMITS
    lo[:3], hi[:3], lo[3:6], hi[3:6] = -t, t, -a, a
    return lo, hi


def planning_talos_recipe():
    """talos34's start (projected seeding from the Talos start box and pull), then whitened Adam (S = 10; factors
    0.05, means 0.01, weights fixed), K = 60, 400 steps."""
    refine = WhitenedAdam(samples=10, rewhiten_every=0, lr={"means": 0.01, "chol_raw": 0.05, "logits": 0.0})
    return Recipe(components=60, start=SeededStart(**TALOS_START), rule=refine, steps=400, weight_freeze=1.0,
                  note="mixture over the constraint set (feet, balance, limits, plate) and the left gripper's workspace")


def planning_talos():
    r = load_robot("talos")
    lo, hi = talos_planning_box(r)
    plate = Box(TALOS_PLATE_CENTER, TALOS_PLATE_SIZE)
    everything = CollisionDistance(r, obstacles=[plate], self_collision=True, mode="min", margin=0.05)
    plate_distance = CollisionDistance(r, obstacles=[plate], mode="min", margin=0.2)
    slo, shi = TALOS_SUPPORT_BOX
    inner = np.array([[slo[0], slo[1]], [shi[0], slo[1]], [shi[0], shi[1]], [slo[0], shi[1]]])
    shrink = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * 0.015
    box = np.zeros(r.nv, bool)
    box[r.actuated] = True
    joints = JointCoordinates()
    jl, jh = lo[r.actuated], hi[r.actuated]
    terms = [Term(FramePosition("left_sole_link"), Gaussian(LEFT_SOLE, std=0.01), name="left_sole"),
             Term(FramePosition("right_sole_link"), Gaussian(RIGHT_SOLE, std=0.01), name="right_sole"),
             Term(FrameRotation("left_sole_link"), rotation_gaussian(np.eye(3), 0.05), name="left_sole_rot"),
             Term(FrameRotation("right_sole_link"), rotation_gaussian(np.eye(3), 0.05), name="right_sole_rot"),
             Term(CenterOfMass(rows=[0, 1]), ConvexPolygon(inner + shrink, 0.005), name="balance"),
             Term(joints, SoftBox(jl + 0.02, jh - 0.02, 0.01), name="joint_limits"),
             Term(plate_distance, LowerBound(0.02, 0.01), name="plate"),
             Term(FramePosition(TALOS_GRIPPER), SoftBox(*TALOS_WORKSPACE, 0.03), name="workspace")]
    target = Target(r, terms, name="planning-talos")
    sole_l, sole_r = gaussian_check(LEFT_SOLE, 0.01), gaussian_check(RIGHT_SOLE, 0.01)
    rot = rotation_check(0.05)
    validity = PathValidity(r, (lo, hi), frames={
        "left_sole": ("left_sole_link", lambda p, R: bool(sole_l(p[None])[0])),
        "right_sole": ("right_sole_link", lambda p, R: bool(sole_r(p[None])[0])),
        "left_sole_rot": ("left_sole_link", lambda p, R: bool(rot(R.reshape(1, 9))[0])),
        "right_sole_rot": ("right_sole_link", lambda p, R: bool(rot(R.reshape(1, 9))[0]))},
        com=lambda c: bool(np.all((c[:2] >= slo) & (c[:2] <= shi))), collision=CollisionTest(everything))
    constraint = EqualityConstraint(r, [("position", "left_sole_link", LEFT_SOLE),
                                        ("position", "right_sole_link", RIGHT_SOLE),
                                        ("rotation", "left_sole_link", None), ("rotation", "right_sole_link", None)])
    cterms = [Term(FramePosition("left_sole_link"), Gaussian(LEFT_SOLE, std=0.001), name="left_sole"),
              Term(FramePosition("right_sole_link"), Gaussian(RIGHT_SOLE, std=0.001), name="right_sole"),
              Term(FrameRotation("left_sole_link"), rotation_gaussian(np.eye(3), 0.005), name="left_sole_rot"),
              Term(FrameRotation("right_sole_link"), rotation_gaussian(np.eye(3), 0.005), name="right_sole_rot")]
    cproblem = Problem("planning-talos-constraints", r, Target(r, cterms, name="planning-talos-constraints"), lo, hi)
    recheck = {"left_sole": sole_l, "right_sole": sole_r, "left_sole_rot": rot, "right_sole_rot": rot,
               "balance": lambda u: np.all((u >= slo) & (u <= shi), axis=1),
               "collision": lambda u: u[:, 0] >= 0.0}
    return PlanningProblem("planning-talos", r, target, lo, hi, {},
                           "Talos: feet fixed and balanced, left gripper from under a plate to above it",
                           {"plate": (TALOS_PLATE_CENTER, TALOS_PLATE_SIZE), "workspace": TALOS_WORKSPACE,
                            "collision_distance": everything},
                           recipe=planning_talos_recipe(), resolution=0.01, validity=validity, constraint=constraint,
                           constraint_problem=cproblem, query_name="talos", query_keys=("x_start", "x_goal"),
                           terms_for_recheck=recheck,
                           # a third of the build expands the roadmap (median path 12 -> 5); bridges for the starts
                           # under the plate that no milestone reaches
                           planner=dict(space="projected", seconds=30.0, chart_milestones=1500,
                                        projected_milestones=300, expand=1 / 3, simplify=1.0,
                                        shortcut=dict(passes=4, tries=100),
                                        bridge=dict(term="workspace", std=0.03, draws=512, candidates=60, after=5.0,
                                                    retreat=(0.05, 0.1, 0.15))))


PLANNING = {"planning-panda": planning_panda, "planning-talos": planning_talos}
