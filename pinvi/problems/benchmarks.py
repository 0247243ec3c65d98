"""The benchmark problems, with exactly the constants of the shared benchmark definitions, each with its tested
recipe (`problem.recipe`) and its own figures (`problem.figures`).

Problems: line2d, planar4, panda7, talos34, bimanual5, ik_projection, hierarchy, obstacles. The recipes' figures
(measured through `pinvi fit PROBLEM`, seed 0, on this 2-core machine) are in the README's problem table.
"""

import numpy as np

from pinvi.evaluation import metrics
from pinvi.experts import ConvexPolygon, Gaussian, LowerBound, UniGauss, rotation_gaussian
from pinvi.experts.maximum import BestOf
from pinvi.inference.recipes import BoxStart, ClimbedStart, EMStart, Recipe, SeededStart
from pinvi.inference.rules import IBLR, Adam, WhitenedAdam
from pinvi.problems.base import CDF_MARGIN, Problem, gaussian_check, radius, rotation_check, soft_box_term
from pinvi.robot import load_robot
from pinvi.target import Target, Term
from pinvi.transformations.com import CenterOfMass
from pinvi.transformations.frames import FramePosition, FrameRotation
from pinvi.transformations.joints import JointCoordinates

__all__ = ["BENCHMARKS", "line2d", "planar4", "panda7", "talos34", "bimanual5", "ik_projection", "hierarchy",
           "obstacles", "talos34_terms", "talos_box", "TALOS_START", "LEFT_SOLE", "RIGHT_SOLE", "SUPPORT",
           "TALOS_GRIPPER", "HIERARCHY_GRIPPER", "PLANAR4_GOALS", "PLANAR4_PRIOR_STD", "BIMANUAL_TARGETS",
           "OBSTACLE_CENTER", "OBSTACLE_RADIUS", "balance_check"]


# ------------------------------------------------------------------------------------------ line2d
def line2d_recipe():
    """EM start on p̃ (2¹⁶ Sobol points), banana K = 20, plain Adam, S = 100, 500 steps, re-seeding every 50."""
    return Recipe(components=20, family="banana", start=EMStart(), rule=Adam(samples=100), steps=500,
                  reseed_every=50, note="Table I: BC 0.999, OVL 0.977 (paper 0.995 / 0.936)")


def grid_figures(problem, model, X, ok, rng):
    """BC, OVL, Rényi D½ and 2(1 − BC) on the 512 × 512 grid of cell midpoints of the problem's box."""
    g = metrics.grid_metrics(problem.target.log_prob, model.log_prob, problem.lower, problem.upper)
    return {k: g[k] for k in ("bc", "ovl", "d_half", "paper_d")}


def line2d():
    r = load_robot("planar2")
    box, box_ok = soft_box_term(r, 0.05)
    terms = [Term(FramePosition("ee", rows=[1]), Gaussian([1.2], std=0.05), name="ee_y"), box]
    return Problem("line2d", r, Target(r, terms, name="line2d"), -np.pi * np.ones(2), np.pi * np.ones(2),
                   {"ee_y": gaussian_check([1.2], 0.05), "joint_limits": box_ok},
                   "2-DoF planar arm, end-effector height 1.2 (σ 0.05), soft box [−π, π] (σ 0.05)",
                   recipe=line2d_recipe(), figures=grid_figures)


# ------------------------------------------------------------------------------------------ planar4
PLANAR4_GOALS = metrics.PLANAR4_GOALS
PLANAR4_PRIOR_STD = np.r_[1.0, 0.2 * np.ones(9)]          # benchmarks.md: N(0, diag(1.0², 0.2², …, 0.2²))


def planar4_recipe():
    """1024 climbed quasi-random starts of the prior (150 Adam steps, 0.03 → 3e-4), the K = 256 best (at least 4
    per cluster of climbed points) with factors 1e-3 · I; natural-gradient (iBLR) steps, 4 samples per component
    and step (half by weight), β 0.15 → 0.01 by a cosine, weights by mirror descent (0.1) after 20 % of the
    budget, every component split in two at 30 % and 60 % (256 → 1024); 1 M evaluations in all."""
    return Recipe(components=256, start=ClimbedStart(starts=1024, climb_steps=150, std=PLANAR4_PRIOR_STD),
                  rule=IBLR(samples=4.0, beta=0.15, beta_weights=0.1, allocation=0.5), evaluations=1_000_000,
                  decay=0.01 / 0.15, weight_freeze=0.2, splits=(0.3, 0.6),
                  note="−ELBO 11.73 after 1 M evaluations (VIPS 11.87–12.12 after 4.9–12.3 M; gmmvi 12.47 after 0.9 M)")


def end_effector(X):
    """planar4's e(x) = Σ_i (cos, sin)(θ1 + … + θi) for links of length 1: (N, 2)."""
    c = np.cumsum(np.asarray(X, dtype=float), axis=1)
    return np.stack([np.cos(c).sum(1), np.sin(c).sum(1)], axis=1)


def planar4_figures(problem, model, X, ok, rng):
    """Modes per goal and mass per goal (benchmarks.md, planar4)."""
    m = metrics.planar4_modes(model.means, model.weights, end_effector, problem.target)
    return {"modes_total": int(m["total"]), "modes_per_goal": [int(c) for c in m["counts"]],
            "mass_per_goal": [float(v) for v in m["masses"]]}


def planar4():
    r = load_robot("planar10")
    goals = BestOf([Gaussian(g, std=0.01) for g in PLANAR4_GOALS])
    terms = [Term(JointCoordinates(), Gaussian(np.zeros(10), std=PLANAR4_PRIOR_STD), name="prior"),
             Term(FramePosition("ee", rows=[0, 1]), goals, name="goal")]
    goal_ok = lambda u: np.min(np.linalg.norm(u[:, None] - PLANAR4_GOALS[None], axis=2), axis=1) <= radius(2) * 0.01
    return Problem("planar4", r, Target(r, terms, name="planar4"), -np.pi * np.ones(10), np.pi * np.ones(10),
                   {"goal": goal_ok}, "10-link planar arm, four goals (VIPS/gmmvi Planar4)",
                   {"goals": PLANAR4_GOALS}, recipe=planar4_recipe(), figures=planar4_figures)


# ------------------------------------------------------------------------------------------ panda7
PANDA7_SIZES = {1: dict(steps=1000, samples=100), 10: dict(steps=2000, samples=50), 100: dict(steps=1000, samples=20)}


def panda7_recipe():
    """Projected seeding (20 Levenberg–Marquardt steps, Laplace covariances at cov_factor 1), plain Adam with
    re-seeding; steps and samples per K as tested for Table II (1: 1000 × 100, 10: 2000 × 50, 100: 1000 × 20)."""
    return Recipe(components=10, start=SeededStart(iters=20, cov_factor=1.0), rule=Adam(samples=50), steps=2000,
                  reseed_every=50, sizes=PANDA7_SIZES,
                  note="Table II: BC K = 1, 10, 100 banana 0.177, 0.435, 0.762 / Gaussian 0.157, 0.373, 0.728 "
                       "(paper 0.091, 0.362, 0.587 / 0.085, 0.225, 0.505)")


def panda7_figures(problem, model, X, ok, rng):
    """BC against p̃ over the joint box by defensive importance sampling (n = 2²⁰ points, IS seed 0; the
    Table II figure is the mean over IS seeds 0-3, `scripts/table2.py`) and the per-joint spread."""
    m = metrics.defensive_is(problem.target.log_prob, model, problem.lower, problem.upper, n=2 ** 20, seed=0,
                             chunk=16384)
    sp = metrics.spread(X, ok)["per_coordinate"]
    return {"bc": m["bc"], "paper_d": m["paper_d"], "ovl": m["ovl"], "spread_per_joint": [float(v) for v in sp]}


def panda7():
    r = load_robot("panda")
    target = np.array([0.5, 0.0, 0.4])
    box, box_ok = soft_box_term(r, 0.05)
    terms = [Term(FramePosition("panda_hand_tcp"), Gaussian(target, std=0.05), name="gripper"), box]
    return Problem("panda7", r, Target(r, terms, name="panda7"), r.lower.copy(), r.upper.copy(),
                   {"gripper": gaussian_check(target, 0.05), "joint_limits": box_ok},
                   "Franka Panda, panda_hand_tcp at (0.5, 0, 0.4) (σ 0.05), soft joint box (σ 0.05)",
                   {"gripper_target": target}, recipe=panda7_recipe(), figures=panda7_figures)


# ------------------------------------------------------------------------------------------ Talos


LEFT_SOLE = np.array([-0.01, 0.085, 0.0])
RIGHT_SOLE = np.array([-0.01, -0.085, 0.0])
SUPPORT = np.array([[-0.11, -0.135], [0.09, -0.135], [0.09, 0.135], [-0.11, 0.135]])
TALOS_GRIPPER = np.array([0.1, 0.5, 1.0])


def talos_box(r):
    lo, hi = r.lower.copy(), r.upper.copy()
    lo[:6], hi[:6] = -0.2, 0.2                    # finite base box for initialisation only
    return lo, hi


def balance_check(std):
    ctr = np.array([-0.01, 0.0])
    half = np.array([0.10, 0.135])
    return lambda u: np.all(half + CDF_MARGIN * std - np.abs(u - ctr) >= 0, axis=1)


def talos34_terms(r, gripper=TALOS_GRIPPER, sole_std=0.01, rot_std=0.05, gripper_std=0.02, at=None,
                  gripper_expert=None):
    """The talos34 experts (optionally evaluated at a projection `at`), with their success checks."""
    box, box_ok = soft_box_term(r, 0.05)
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
              "balance": balance_check(0.01), "joint_limits": box_ok}
    return terms, checks


# where the projected seeding starts on Talos: base x, y ±0.1 m, z from −0.6 to +0.05 m (squat to straight legs),
# rotations ±0.3 rad; a weak pull (prior_scale 1.0) on the leg joints, whose null space given the feet is the
# base pose, so that the projection lets them follow; 0.3 elsewhere
TALOS_START = dict(base_box=((-0.1, -0.1, -0.6, -0.3, -0.3, -0.3), (0.1, 0.1, 0.05, 0.3, 0.3, 0.3)),
                   joint_prior_scale={"leg_": 1.0})


def talos34_recipe():
    """At T = 1: projected seeding (2K Sobol starts in the Talos start box, a weak pull on the legs, 10 LM steps,
    Laplace covariances); natural-gradient (iBLR) steps, S = 20 per component, β = 0.6 over the first 20 % of the
    budget then geometric to 0.002, weights fixed and equal, the target sharpened to 0.9 T during the fit, a spread
    bonus λ = 7 on the 28 joints (`pinvi.inference.objectives.ELBO`: reverse KL narrows the components where the
    target is a flat joint box, the right arm above all, and gathers their means); after the fit two free splits
    along each component's freest joint (50 → 200 components, no evaluation); 700 k evaluations in all (800 k gave
    −30.35 / 0.84 / 0.59 but 62–70 s on the slower 2-core VM of 2026-12-21; 700 k: −30.25 to −30.38, 54–56 s).
    The pure −ELBO optimum of the same steps (`--set spread_bonus=0 --set temper=1`) reaches −30.7 but spread 0.49
    and success 0.78; the bonus and the sharpening cost 0.3 nats for spread 0.59 and success 0.84.
    At T ≤ 0.5: the same start, whitened Adam relative to the starting factors (S = 10; factors 0.05, means 0.01,
    weights fixed), 100 steps (success 0.98, spread 0.65 in a few seconds)."""
    refine = WhitenedAdam(samples=10, rewhiten_every=0, lr={"means": 0.01, "chol_raw": 0.05, "logits": 0.0})
    sharp = dict(steps=100, rule=refine, temper=1.0, spread_bonus=0.0, final_splits=0, decay=0.1)
    return Recipe(components=50, start=SeededStart(**TALOS_START), rule=IBLR(samples=20, beta=0.6),
                  evaluations=700_000, decay={"kind": "geometric", "final": 0.002 / 0.6, "hold": 0.2},
                  weight_freeze=1.0, temper=0.9, spread_bonus=7.0, final_splits=2, temperatures={0.5: sharp},
                  note="T = 1: −ELBO −30.3, success 0.84, spread 0.59 (seeds 0-2); T = 0.3: success 0.98, spread 0.65")


def talos_figures(problem, model, X, ok, rng):
    """The spread of the successful samples over the right arm (which only balance touches)."""
    sp = metrics.spread(X, ok, subset=problem.info["right_arm"])
    return {"spread_right_arm": sp["subset_mean"] if ok.sum() > 1 else float("nan")}


def talos34():
    r = load_robot("talos")
    terms, checks = talos34_terms(r)
    lo, hi = talos_box(r)
    return Problem("talos34", r, Target(r, terms, name="talos34"), lo, hi, checks,
                   "Talos, left gripper at (0.1, 0.5, 1.0), feet on their targets, CoM in the support polygon",
                   {"right_arm": [r.tangent_index(f"arm_right_{i}_joint") for i in range(1, 8)]},
                   recipe=talos34_recipe(), figures=talos_figures)


BIMANUAL_TARGETS = {"compatible": (np.array([-1.5, 1.5]), np.array([1.5, 1.5])),
                    "conflicting": (np.array([-1.0, -0.5]), np.array([2.6, 1.0]))}


def bimanual5_recipe():
    """K = 10 Sobol means climbed by 100 Adam steps (factors 0.05 · width), plain Adam, S = 100, 1500 steps."""
    return Recipe(components=10, start=BoxStart(scale=0.05, climb_steps=100), rule=Adam(samples=100), steps=1500,
                  reseed_every=50, note="fig:nullspace, (a) compatible: success 0.961, −ELBO −0.61")


def bimanual5(targets="compatible", priority=False, arms="both", projector="exact"):
    """bimanual5; targets 'compatible' or 'conflicting'; priority: right arm filtered by the left arm's
    null space; arms: 'both', 'left' (primary alone) or 'right'."""
    if targets not in BIMANUAL_TARGETS:
        raise ValueError(f"targets must be one of {sorted(BIMANUAL_TARGETS)}, got {targets!r}")
    if arms not in ("both", "left", "right"):
        raise ValueError(f"arms must be 'both', 'left' or 'right', got {arms!r}")
    r = load_robot("bimanual5")
    left, right = BIMANUAL_TARGETS[targets]
    box, box_ok = soft_box_term(r, 0.05)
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
                   np.pi * np.ones(5), checks, "5-DoF planar bimanual robot", {"left": left, "right": right},
                   recipe=bimanual5_recipe())


def ik_projection_recipe():
    """EM start on p̃, Gaussian K = 10, plain Adam, S = 100, 1000 steps."""
    return Recipe(components=10, start=EMStart(), rule=Adam(samples=100), steps=1000, reseed_every=50,
                  note="fig:ik_001: success 0.971, −ELBO 9.6")


def ik_projection_figures(problem, model, X, ok, rng):
    """Quantiles (5, 25, 50, 75, 95 %) of |e_y − 1.2| at x and at P₂(x) for the samples."""
    from pinvi.robot.kinematics import Kinematics
    proj = problem.info["projection"]
    u = problem.target.evaluate_terms(X, grad=False)["ee_y_projected"][0][:, 0]
    ee = FramePosition("ee", rows=[1])
    raw = ee.evaluate(Kinematics(problem.robot, X, needs=ee.needs(problem.robot)), jacobian=False)[0][:, 0]
    q = [5, 25, 50, 75, 95]
    return {"residual_quantiles_x": np.percentile(np.abs(raw - 1.2), q).tolist(),
            "residual_quantiles_projected": np.percentile(np.abs(u - 1.2), q).tolist(),
            "projection_steps": proj.steps}


def ik_projection(steps=2, damping=1e-3):
    from pinvi.transformations.projection import IKProjection, PositionTarget
    r = load_robot("planar2")
    proj = IKProjection([PositionTarget("ee", [0.0, 1.2, 0.0], rows=[1])], steps=steps, damping=damping)
    box, box_ok = soft_box_term(r, 0.05)
    terms = [Term(FramePosition("ee", rows=[1]), Gaussian([1.2], std=0.01), name="ee_y_projected", at=proj), box]
    return Problem("ik_projection", r, Target(r, terms, name="ik_projection"), -np.pi * np.ones(2),
                   np.pi * np.ones(2), {"ee_y_projected": gaussian_check([1.2], 0.01), "joint_limits": box_ok},
                   "line2d through two IK steps (λ = 1e-3), σ = 0.01", {"projection": proj},
                   recipe=ik_projection_recipe(), figures=ik_projection_figures)


HIERARCHY_GRIPPER = np.array([0.1, 1.0, 1.0])


def hierarchy_recipe():
    """Projected seeding, half of the components with the gripper objective met and half with it abandoned (the
    Uni-Gauss expert's two parts), plain Adam with small steps (0.005 on the means and factors: the default 0.05
    overshoots the narrow 34-D target), K = 8, S = 10, 800 steps (400 steps: −ELBO −102 to −112 over seeds 0-2;
    800: −114.9 to −116.3)."""
    return Recipe(components=8, start=SeededStart(alternatives=True),
                  rule=Adam(samples=10, lr={"means": 0.005, "chol_raw": 0.005}),
                  steps=800, reseed_every=50,
                  note="fig:COM_secondary (b) Uni-Gauss: share primary 0.89-0.90, −ELBO −114.9 to −116.3 (seeds 0-2)")


def hierarchy_figures(problem, model, X, ok, rng):
    """The shares of samples meeting the primary objectives (soles, sole rotations, balance, joint limits, at
    x̄ = P₃(x)) and meeting all (plus the gripper)."""
    _, per = problem.success(X)
    primary = np.logical_and.reduce([per[k] for k in problem.info["primary"]])
    return {"share_primary": float(primary.mean()), "share_all": float(ok.mean())}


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
    lo, hi = talos_box(r)
    name = "hierarchy" + ("" if unigauss else "-flat")
    return Problem(name, r, Target(r, terms, name=name), lo, hi, checks,
                   "Talos with soles projected by IK and the gripper as a secondary objective",
                   {"projection": proj, "primary": [k for k in checks if k != "gripper"]},
                   recipe=hierarchy_recipe(), figures=hierarchy_figures)


OBSTACLE_CENTER = np.array([0.35, 0.0, 0.65])
OBSTACLE_RADIUS = 0.10


def obstacles_recipe():
    """Projected seeding, plain Adam, K = 20, S = 30, 1000 steps."""
    return Recipe(components=20, start=SeededStart(), rule=Adam(samples=30), steps=1000, reseed_every=50,
                  note="with the obstacle expert: success 0.955, −ELBO −7.02")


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
                   {"center": OBSTACLE_CENTER, "radius": OBSTACLE_RADIUS, **p.info}, recipe=obstacles_recipe())


BENCHMARKS = {"line2d": line2d, "planar4": planar4, "panda7": panda7, "talos34": talos34, "bimanual5": bimanual5,
              "ik_projection": ik_projection, "hierarchy": hierarchy, "obstacles": obstacles}
