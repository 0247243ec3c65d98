"""Benchmark problems by name, with exactly the constants of the shared benchmark definitions.

`make_problem(name, **options)` returns a `Problem`: the robot, the target (product of experts), a finite
box for initialisation and grid metrics, and the success check of the benchmarks: every Gaussian expert's
residual within the Mahalanobis radius √χ²_{d,0.99} (a rotation Gaussian with std σ: rotation angle
≤ 3.37 σ/√2), and every normal-CDF factor Φ(·) ≥ 0.01, i.e. at most 2.326 σ beyond its bound.

Problems: line2d, planar4, panda7, talos34, bimanual5, ik_projection, hierarchy, obstacles.
"""

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2, norm

from pinvi.experts import ConvexPolygon, Gaussian, LowerBound, SoftBox, UniGauss, rotation_gaussian
from pinvi.experts.maximum import BestOf
from pinvi.robots import load_robot
from pinvi.target import Target, Term
from pinvi.transformations.com import CenterOfMass
from pinvi.transformations.frames import FramePosition, FrameRotation
from pinvi.transformations.joints import JointCoordinates

CDF_MARGIN = float(-norm.ppf(0.01))          # 2.326: Φ(z) ≥ 0.01  ⇔  z ≥ −2.326


def radius(d):
    """√χ²_{d, 0.99}: 2.58 (d = 1), 3.03 (d = 2), 3.37 (d = 3)."""
    return float(np.sqrt(chi2.ppf(0.99, d)))


def gaussian_check(mean, std):
    """Isotropic Gaussian success: ‖u − m‖/σ ≤ √χ²_{d,0.99}."""
    mean = np.asarray(mean, float)
    r = radius(mean.size)
    return lambda u: np.linalg.norm((u - mean) / std, axis=1) <= r


def rotation_check(std):
    """Rotation Gaussian on 9 entries (target I): angle ≤ 3.37 σ/√2 (3 degrees of freedom)."""
    limit = radius(3) * std / np.sqrt(2)

    def check(u):
        tr = u[:, 0] + u[:, 4] + u[:, 8]
        return np.arccos(np.clip((tr - 1) / 2, -1, 1)) <= limit
    return check


def box_check(lower, upper, std):
    return lambda u: np.all(((upper - u) / std >= -CDF_MARGIN) & ((u - lower) / std >= -CDF_MARGIN), axis=1)


@dataclass
class Problem:
    """A named benchmark problem: robot, target, finite initialisation box, success checks."""

    name: str
    robot: object
    target: Target
    lower: np.ndarray
    upper: np.ndarray
    checks: dict = field(default_factory=dict)     # term name -> predicate on that term's output u
    description: str = ""
    info: dict = field(default_factory=dict)

    @property
    def dim(self):
        return self.robot.nv

    def success(self, X, terms=None):
        """(all checks pass (N,), {term: (N,) bool}) for a batch of chart points."""
        out = self.target.evaluate_terms(X, grad=False)
        per = {name: check(out[name][0]) for name, check in self.checks.items() if terms is None or name in terms}
        ok = np.all(np.stack(list(per.values())), axis=0) if per else np.ones(len(X), bool)
        return ok, per


def _soft_box(robot, std=0.05, joints=None):
    jc = JointCoordinates(joints)
    idx = jc.indices(robot)
    lo, hi = robot.lower[idx], robot.upper[idx]
    return Term(jc, SoftBox(lo, hi, std), name="joint_limits"), box_check(lo, hi, std)


def line2d():
    r = load_robot("planar2")
    box, box_ok = _soft_box(r, 0.05)
    terms = [Term(FramePosition("ee", rows=[1]), Gaussian([1.2], std=0.05), name="ee_y"), box]
    return Problem("line2d", r, Target(r, terms, name="line2d"), -np.pi * np.ones(2), np.pi * np.ones(2),
                   {"ee_y": gaussian_check([1.2], 0.05), "joint_limits": box_ok},
                   "2-DoF planar arm, end-effector height 1.2 (σ 0.05), soft box [−π, π] (σ 0.05)")


PLANAR4_GOALS = np.array([[7.0, 0.0], [-7.0, 0.0], [0.0, 7.0], [0.0, -7.0]])


def planar4():
    r = load_robot("planar10")
    prior_std = np.r_[1.0, 0.2 * np.ones(9)]
    goals = BestOf([Gaussian(g, std=0.01) for g in PLANAR4_GOALS])
    terms = [Term(JointCoordinates(), Gaussian(np.zeros(10), std=prior_std), name="prior"),
             Term(FramePosition("ee", rows=[0, 1]), goals, name="goal")]
    goal_ok = lambda u: np.min(np.linalg.norm(u[:, None] - PLANAR4_GOALS[None], axis=2), axis=1) <= radius(2) * 0.01
    return Problem("planar4", r, Target(r, terms, name="planar4"), -np.pi * np.ones(10), np.pi * np.ones(10),
                   {"goal": goal_ok}, "10-link planar arm, four goals (VIPS/gmmvi Planar4)",
                   {"goals": PLANAR4_GOALS})


def panda7():
    r = load_robot("panda")
    target = np.array([0.5, 0.0, 0.4])
    box, box_ok = _soft_box(r, 0.05)
    terms = [Term(FramePosition("panda_hand_tcp"), Gaussian(target, std=0.05), name="gripper"), box]
    return Problem("panda7", r, Target(r, terms, name="panda7"), r.lower.copy(), r.upper.copy(),
                   {"gripper": gaussian_check(target, 0.05), "joint_limits": box_ok},
                   "Franka Panda, panda_hand_tcp at (0.5, 0, 0.4) (σ 0.05), soft joint box (σ 0.05)",
                   {"gripper_target": target})


LEFT_SOLE = np.array([-0.01, 0.085, 0.0])
RIGHT_SOLE = np.array([-0.01, -0.085, 0.0])
SUPPORT = np.array([[-0.11, -0.135], [0.09, -0.135], [0.09, 0.135], [-0.11, 0.135]])
TALOS_GRIPPER = np.array([0.1, 0.5, 1.0])


def _talos_box(r):
    lo, hi = r.lower.copy(), r.upper.copy()
    lo[:6], hi[:6] = -0.2, 0.2                    # finite base box for initialisation only
    return lo, hi


def _balance_check(std):
    ctr = np.array([-0.01, 0.0])
    half = np.array([0.10, 0.135])
    return lambda u: np.all(half + CDF_MARGIN * std - np.abs(u - ctr) >= 0, axis=1)


def talos34_terms(r, gripper=TALOS_GRIPPER, sole_std=0.01, rot_std=0.05, gripper_std=0.02, at=None,
                  gripper_expert=None):
    """The talos34 experts (optionally evaluated at a projection `at`), with their success checks."""
    box, box_ok = _soft_box(r, 0.05)
    box.at = at
    g_expert = gripper_expert or Gaussian(gripper, std=gripper_std)
    terms = [
        Term(FramePosition("gripper_left_base_link"), g_expert, name="gripper", at=at),
        Term(FramePosition("left_sole_link"), Gaussian(LEFT_SOLE, std=sole_std), name="left_sole", at=at),
        Term(FramePosition("right_sole_link"), Gaussian(RIGHT_SOLE, std=sole_std), name="right_sole", at=at),
        Term(FrameRotation("left_sole_link"), rotation_gaussian(np.eye(3), rot_std), name="left_sole_rot", at=at),
        Term(FrameRotation("right_sole_link"), rotation_gaussian(np.eye(3), rot_std), name="right_sole_rot", at=at),
        Term(CenterOfMass(rows=[0, 1]), ConvexPolygon(SUPPORT, 0.01), name="balance", at=at),
        box,
    ]
    checks = {"gripper": gaussian_check(gripper, gripper_std),
              "left_sole": gaussian_check(LEFT_SOLE, sole_std), "right_sole": gaussian_check(RIGHT_SOLE, sole_std),
              "left_sole_rot": rotation_check(rot_std), "right_sole_rot": rotation_check(rot_std),
              "balance": _balance_check(0.01), "joint_limits": box_ok}
    return terms, checks


# where `pinvi.seeding.seed_mixture` starts on Talos: base x, y ±0.1 m, z from −0.6 to +0.05 m (squat to
# straight legs), rotations ±0.3 rad; a weak pull (prior_scale 1.0) on the leg joints, whose null space given
# the feet is the base pose, so that the projection lets them follow; 0.3 elsewhere
TALOS_BASE_START = (np.array([-0.1, -0.1, -0.6, -0.3, -0.3, -0.3]), np.array([0.1, 0.1, 0.05, 0.3, 0.3, 0.3]))


def talos_seeding(robot, lower, upper):
    """Keyword arguments of `pinvi.seeding.seed_mixture` for the Talos problems: start_box, prior_scale."""
    lo, hi = np.array(lower, float), np.array(upper, float)
    lo[:6], hi[:6] = TALOS_BASE_START
    ps = np.full(robot.nv, 0.3)
    ps[[robot.tangent_index(n) for n in robot.tangent_names if n.startswith("leg_")]] = 1.0
    return {"start_box": (lo, hi), "prior_scale": ps}


def talos34():
    r = load_robot("talos")
    terms, checks = talos34_terms(r)
    lo, hi = _talos_box(r)
    return Problem("talos34", r, Target(r, terms, name="talos34"), lo, hi, checks,
                   "Talos, left gripper at (0.1, 0.5, 1.0), feet on their targets, CoM in the support polygon",
                   {"right_arm": [r.tangent_index(f"arm_right_{i}_joint") for i in range(1, 8)],
                    "seeding": talos_seeding(r, lo, hi)})


BIMANUAL_TARGETS = {"compatible": (np.array([-1.5, 1.5]), np.array([1.5, 1.5])),
                    "conflicting": (np.array([-1.0, -0.5]), np.array([2.6, 1.0]))}


def bimanual5(targets="compatible", priority=False, arms="both", projector="exact"):
    """bimanual5; targets 'compatible' or 'conflicting'; priority: right arm filtered by the left arm's
    null space; arms: 'both', 'left' (primary alone) or 'right'."""
    if targets not in BIMANUAL_TARGETS:
        raise ValueError(f"targets must be one of {sorted(BIMANUAL_TARGETS)}, got {targets!r}")
    if arms not in ("both", "left", "right"):
        raise ValueError(f"arms must be 'both', 'left' or 'right', got {arms!r}")
    r = load_robot("bimanual5")
    left, right = BIMANUAL_TARGETS[targets]
    box, box_ok = _soft_box(r, 0.05)
    terms, checks = [box], {"joint_limits": box_ok}
    if arms in ("both", "left"):
        terms.append(Term(FramePosition("left_hand", rows=[0, 1]), Gaussian(left, std=0.05), name="left_hand",
                          level=0 if priority else None))
        checks["left_hand"] = gaussian_check(left, 0.05)
    if arms in ("both", "right"):
        terms.append(Term(FramePosition("right_hand", rows=[0, 1]), Gaussian(right, std=0.05), name="right_hand",
                          level=1 if priority else None))
        checks["right_hand"] = gaussian_check(right, 0.05)
    name = f"bimanual5-{targets}" + ("-priority" if priority else "") + ("" if arms == "both" else f"-{arms}")
    return Problem(name, r, Target(r, terms, name=name, projector=projector), -np.pi * np.ones(5),
                   np.pi * np.ones(5), checks, "5-DoF planar bimanual robot", {"left": left, "right": right})


def ik_projection(steps=2, damping=1e-3):
    from pinvi.transformations.projection import IKProjection, PositionTarget
    r = load_robot("planar2")
    proj = IKProjection([PositionTarget("ee", [0.0, 1.2, 0.0], rows=[1])], steps=steps, damping=damping)
    box, box_ok = _soft_box(r, 0.05)
    terms = [Term(FramePosition("ee", rows=[1]), Gaussian([1.2], std=0.01), name="ee_y_projected", at=proj), box]
    return Problem("ik_projection", r, Target(r, terms, name="ik_projection"), -np.pi * np.ones(2),
                   np.pi * np.ones(2), {"ee_y_projected": gaussian_check([1.2], 0.01), "joint_limits": box_ok},
                   "line2d through two IK steps (λ = 1e-3), σ = 0.01", {"projection": proj})


HIERARCHY_GRIPPER = np.array([0.1, 1.0, 1.0])


def hierarchy(unigauss=True, steps=3, damping=1e-6):
    """Talos: soles projected by 3 Gauss–Newton steps; gripper secondary (Uni-Gauss π = 0.9, wide σ 0.5)."""
    import pinocchio as pin
    from pinvi.transformations.projection import IKProjection, PoseTarget
    r = load_robot("talos")
    proj = IKProjection([PoseTarget("left_sole_link", pin.SE3(np.eye(3), LEFT_SOLE)),
                         PoseTarget("right_sole_link", pin.SE3(np.eye(3), RIGHT_SOLE))],
                        steps=steps, damping=damping)
    g = Gaussian(HIERARCHY_GRIPPER, std=0.02)
    expert = UniGauss(g, 0.9, Gaussian(HIERARCHY_GRIPPER, std=0.5)) if unigauss else g
    terms, checks = talos34_terms(r, gripper=HIERARCHY_GRIPPER, sole_std=0.001, rot_std=0.005, at=proj,
                                  gripper_expert=expert)
    lo, hi = _talos_box(r)
    name = "hierarchy" + ("" if unigauss else "-flat")
    return Problem(name, r, Target(r, terms, name=name), lo, hi, checks,
                   "Talos with soles projected by IK and the gripper as a secondary objective",
                   {"projection": proj, "primary": [k for k in checks if k != "gripper"]})


OBSTACLE_CENTER = np.array([0.35, 0.0, 0.65])
OBSTACLE_RADIUS = 0.10


def obstacles(obstacle=True):
    from pinvi.transformations.collision import CollisionDistance, Sphere
    p = panda7()
    r = p.robot
    terms = list(p.target.terms)
    checks = dict(p.checks)
    if obstacle:
        d = CollisionDistance(r, obstacles=[Sphere(OBSTACLE_CENTER, OBSTACLE_RADIUS)], mode="min")
        terms.append(Term(d, LowerBound(0.02, 0.01), name="obstacle"))
        checks["obstacle"] = lambda u: (u[:, 0] - 0.02) / 0.01 >= -CDF_MARGIN
    name = "obstacles" if obstacle else "obstacles-free"
    return Problem(name, r, Target(r, terms, name=name), p.lower, p.upper, checks,
                   "panda7 with a sphere (r 0.10) at (0.35, 0, 0.65)",
                   {"center": OBSTACLE_CENTER, "radius": OBSTACLE_RADIUS, **p.info})


PROBLEMS = {"line2d": line2d, "planar4": planar4, "panda7": panda7, "talos34": talos34, "bimanual5": bimanual5,
            "ik_projection": ik_projection, "hierarchy": hierarchy, "obstacles": obstacles}


def make_problem(name, **options):
    """Build a benchmark problem by name (see PROBLEMS); options go to its builder."""
    if name not in PROBLEMS:
        raise KeyError(f"unknown problem {name!r}; problems: {', '.join(PROBLEMS)}")
    return PROBLEMS[name](**options)
