"""The benchmark problems by name (the shared benchmark definitions), each with its success checks, its tested
recipe (`problem.recipe`, what `pinvi.solve` and `pinvi fit` use) and its figures (`problem.evaluate`).

    make_problem("talos34")           # a Problem: robot, target, box, checks, recipe
    make_problem("talos34f")          # a ConditionalProblem: target p̃(x | y), task sampler p(y), ...
    PROBLEMS                          # name -> builder; `describe(name)` a one-line description

Unconditional: line2d, planar4, panda7, talos34, bimanual5, ik_projection, hierarchy, obstacles
(`pinvi.problems.benchmarks`); conditional: panda7c, talos34c, talos34f (`pinvi.problems.conditional`); planning:
planning-panda, planning-talos (`pinvi.problems.planning`); learning: learn-planar, learn-talos
(`pinvi.problems.learning`). Robot spec files give problems too (`pinvi.problems.spec`).
"""

from pinvi.problems.base import (CDF_MARGIN, Problem, box_check, gaussian_check, radius, rotation_check,
                                 soft_box_term, unmet_objectives)
from pinvi.problems.benchmarks import (BENCHMARKS, HIERARCHY_GRIPPER, LEFT_SOLE, PLANAR4_GOALS, PLANAR4_PRIOR_STD,
                                       RIGHT_SOLE, SUPPORT, TALOS_GRIPPER, TALOS_START, talos34_terms, talos_box)
from pinvi.problems.conditional import CONDITIONAL, ConditionalProblem
from pinvi.problems.learning import LEARNING
from pinvi.problems.planning import PLANNING, PlanningProblem

PROBLEMS = {**BENCHMARKS, **CONDITIONAL, **PLANNING, **LEARNING}

# one line per problem for `pinvi problems` and `pinvi fit --help` (dimension nv and what it is)
DESCRIPTIONS = {
    "line2d": (2, "2-DoF planar arm, end-effector on a line (Table I)"),
    "planar4": (10, "10-link planar arm, four goals (VIPS / gmmvi Planar4)"),
    "panda7": (7, "Franka Panda, gripper position (Table II)"),
    "talos34": (34, "Talos humanoid: left gripper target, feet fixed, balance"),
    "bimanual5": (5, "5-DoF planar bimanual robot, both hands on targets"),
    "ik_projection": (2, "line2d through two IK steps (fig:ik_001)"),
    "hierarchy": (34, "Talos, soles projected by IK, Uni-Gauss secondary gripper (fig:COM_secondary)"),
    "obstacles": (7, "panda7 with a sphere obstacle (coal distances)"),
    "panda7c": (7, "q(x | y): Panda gripper target y in a box (conditional)"),
    "talos34c": (34, "q(x | y): Talos left-gripper target y in a box (conditional)"),
    "talos34f": (34, "q(x | y): Talos left-foot placement y = (dx, dy, dyaw) (conditional)"),
    "planning-panda": (7, "Panda: gripper upright at z = 0.45 around a sphere (planning)"),
    "planning-talos": (34, "Talos: feet fixed and balanced, left gripper under → above a plate (planning)"),
    "learn-planar": (10, "planar4's arm, three goals: positions, masses, width to learn (learning)"),
    "learn-talos": (34, "talos34 with the gripper target and the balance margin to learn (learning)"),
}

__all__ = ["PROBLEMS", "BENCHMARKS", "CONDITIONAL", "PLANNING", "LEARNING", "PlanningProblem", "DESCRIPTIONS", "make_problem", "describe", "Problem", "ConditionalProblem", "CDF_MARGIN",
           "radius", "gaussian_check", "rotation_check", "box_check", "soft_box_term", "unmet_objectives",
           "talos34_terms", "talos_box", "TALOS_START", "LEFT_SOLE", "RIGHT_SOLE", "SUPPORT", "TALOS_GRIPPER",
           "HIERARCHY_GRIPPER", "PLANAR4_GOALS", "PLANAR4_PRIOR_STD"]


def make_problem(name, **options):
    """Build a problem by name (see PROBLEMS); options go to its builder (e.g. bimanual5(targets=...))."""
    if name not in PROBLEMS:
        raise KeyError(f"unknown problem {name!r}; problems: {', '.join(PROBLEMS)}")
    return PROBLEMS[name](**options)


def describe(name):
    """'name (nv D): what it is'."""
    nv, text = DESCRIPTIONS[name]
    return f"{name} (nv {nv}): {text}"
