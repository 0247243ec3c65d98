"""Problems from spec files: a robot (URDF, SRDF, locked joints, postures, frames, self-collision filter) and its
experts in one JSON (or YAML) file, so that a new robot needs no Python.

    problem = load_spec("robots/g1.json")            # a pinvi.problems.Problem
    pinvi.solve(problem)                              # its recipe: automatic, or the spec's overrides of it
    pinvi fit robots/g1.json                          # the same from the command line

A spec is a dict with the robot's keys (`pinvi.robot.robot.ROBOT_KEYS`: urdf, srdf, collision_urdf, free_flyer,
lock, lock_at, reference, postures, frames, package_dirs, self_collision, description, name) — or `"robot"`: a
built-in robot's name, a robot spec dict or a robot spec file — and the problem's keys:

* `experts`: a list of terms, each {"type": ..., "name": ... (default: the type, numbered if repeated), ...}:
  - `position`: frame, target ([x, y, z], or "reference": where the frame is at the reference posture),
    std (metres), optional offset (a point in the frame) and rows (a subset of x, y, z);
  - `rotation`: frame, target (a 3x3 matrix, "reference", or {"rpy": [r, p, y]}), std;
  - `balance`: the centre of mass (x, y) in a soft support polygon: support = [[x, y], ...] (counter-clockwise
    or clockwise, convex), or {"frames": [...], "half_size": [hx, hy], "offset": [dx, dy]} (the convex hull of
    rectangles around the frames' positions and yaws at the reference posture); std (metres);
  - `joint_limits`: the soft joint box of the 1-DoF joints (or of `joints`), std (default 0.05);
  - `self_collision`: the minimum self-distance (coal) above min_distance (default 0) with a normal-CDF
    factor of std (default 0.005), distances clipped at margin (default 0.05); the pair filter is the robot's
    `self_collision` (or adjacent / touching / exclude given here);
  - `obstacles`: the minimum distance to obstacles ([{"type": "sphere", "center": ..., "radius": ...}, ...],
    as `pinvi.transformations.collision.obstacle`) above min_distance (default 0.02), std (default 0.01),
    optional links;
  - `posture`: a Gaussian prior of std around a posture (default the reference) on the 1-DoF joints (or
    `joints`); it has no success check.
* `recipe`: "auto" (default: `pinvi.inference.recipes.auto_recipe`) or a dict of overrides of the automatic
  recipe (components, steps, samples, lr, start, rule, ...: `Recipe.override`).
* `box`: the half-width of the free-flyer base coordinates of the problem's box (default 0.2; the joints' box
  is their limits).
* `evaluation_samples`: the fresh samples of the figures at the end of a fit (default 10 000; fewer for a robot
  whose target is slow, e.g. many self-collision pairs).
* `name`, `description`.

Success checks as in the benchmarks (`pinvi.problems.base`): Gaussians within the 99 % radius, normal-CDF
factors ≥ 0.01.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pinvi.experts import ConvexPolygon, Gaussian, LowerBound, rotation_gaussian
from pinvi.problems.base import CDF_MARGIN, Problem, gaussian_check, soft_box_term
from pinvi.robot.robot import ROBOT_KEYS, Robot, builtin_robots, builtin_spec, load_robot, read_spec_file
from pinvi.evaluation import metrics
from pinvi.target import Target, Term
from pinvi.transformations.com import CenterOfMass
from pinvi.transformations.frames import FramePosition, FrameRotation
from pinvi.transformations.joints import JointCoordinates

__all__ = ["PROBLEM_KEYS", "EXPERT_TYPES", "load_spec", "problem_from_spec", "is_spec_path", "spec_problems",
           "builtin_spec_path", "resolve_problem", "SpecProblem"]

PROBLEM_KEYS = ("experts", "recipe", "box", "robot", "evaluation_samples")
SPEC_SUFFIXES = (".json", ".yaml", ".yml")


def is_spec_path(text):
    """Whether a PROBLEM argument names a spec file (by its suffix) rather than a problem."""
    return str(text).lower().endswith(SPEC_SUFFIXES)


def spec_problems():
    """The built-in robots whose spec holds a problem (`experts`): {name: description}."""
    out = {}
    for name in builtin_robots():
        spec = builtin_spec(name)
        if spec.get("experts"):
            out[name] = spec.get("description", "")
    return out


def load_spec(path, name=None):
    """The `Problem` of a spec file (JSON, or YAML with PyYAML); FileNotFoundError / ValueError / KeyError naming
    the file and the entry that is wrong."""
    path = Path(path)
    spec = read_spec_file(path)
    try:
        problem = problem_from_spec(spec, base=path.parent, name=name or spec.get("name") or path.stem)
        problem.spec_path = str(path.resolve())
        return problem
    except (ValueError, KeyError, FileNotFoundError) as exc:
        msg = exc.args[0] if exc.args else str(exc)
        raise type(exc)(f"{path}: {msg}") from None


def _robot(spec, base, name):
    robot_keys = {k: v for k, v in spec.items() if k in ROBOT_KEYS and k not in ("name", "description")}
    given = spec.get("robot")
    if given is not None and robot_keys:
        raise ValueError(f"give the robot either as 'robot' or by its keys ({', '.join(sorted(robot_keys))}), "
                         "not both")
    if given is None:
        return Robot.from_spec({**robot_keys, "description": spec.get("description", "")}, base=base, name=name)
    if isinstance(given, dict):
        return Robot.from_spec(given, base=base, name=given.get("name") or name)
    if isinstance(given, str) and given in builtin_robots():
        return load_robot(given)
    if isinstance(given, str):
        p = Path(given) if Path(given).is_absolute() or base is None else Path(base) / given
        return Robot.from_spec(p)
    raise ValueError(f"robot must be a built-in robot's name, a robot spec dict or a spec file, got {given!r}")


def _number(entry, key, default=None, positive=True):
    v = entry.get(key, default)
    if v is None:
        raise ValueError(f"expert {entry.get('name', entry.get('type'))!r} needs {key!r}")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or (positive and v <= 0):
        raise ValueError(f"expert {entry.get('name', entry.get('type'))!r}: {key} must be a "
                         f"{'positive ' if positive else ''}finite number, got {v!r}")
    return float(v)


def _vector(entry, key, size):
    a = np.asarray(entry.get(key), dtype=float)
    if a.shape != (size,) or not np.all(np.isfinite(a)):
        raise ValueError(f"expert {entry.get('name')!r}: {key} must be {size} finite numbers, got {entry.get(key)!r}")
    return a


def _frame_pose(robot, frame, q=None):
    import pinocchio as pin
    m = robot.model
    d = m.createData()
    pin.framesForwardKinematics(m, d, robot.q_ref if q is None else q)
    M = d.oMf[robot.frame_id(frame)]
    return M.translation.copy(), M.rotation.copy()


def _rotation_check(target, std):
    """Rotation Gaussian success towards R_t: angle(R_tᵀ R) ≤ 3.37 σ/√2."""
    limit = metrics.rotation_angle_radius(std, 0.99)
    flat = np.asarray(target, float).reshape(9)

    def check(u):
        tr = u @ flat                                   # tr(R_tᵀ R) from the row-major entries
        return np.arccos(np.clip((tr - 1) / 2, -1, 1)) <= limit
    return check


def _lower_bound_check(bound, std):
    return lambda u: np.min((u - bound) / std, axis=1) >= -CDF_MARGIN


def _polygon_check(expert):
    normals, offsets, std = expert.normals, expert.offsets, float(expert.std)
    return lambda u: np.all(offsets - u @ normals.T >= -CDF_MARGIN * std, axis=1)


def _support(robot, support, name):
    if isinstance(support, dict):
        from scipy.spatial import ConvexHull
        unknown = sorted(set(support) - {"frames", "half_size", "offset"})
        if unknown or "frames" not in support or "half_size" not in support:
            raise ValueError(f"expert {name!r}: support takes frames, half_size and optionally offset, got "
                             f"{sorted(support)}")
        half = np.asarray(support["half_size"], float)
        off = np.asarray(support.get("offset", [0.0, 0.0]), float)
        if half.shape != (2,) or np.any(half <= 0) or off.shape != (2,):
            raise ValueError(f"expert {name!r}: half_size must be 2 positive numbers and offset 2 numbers")
        corners = []
        for frame in support["frames"]:
            p, R = _frame_pose(robot, frame)
            yaw = np.arctan2(R[1, 0], R[0, 0])
            c, s = np.cos(yaw), np.sin(yaw)
            for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                local = off + np.array([sx, sy]) * half
                corners.append(p[:2] + [c * local[0] - s * local[1], s * local[0] + c * local[1]])
        P = np.array(corners)
        return P[ConvexHull(P).vertices]                 # counter-clockwise, no collinear vertices
    V = np.asarray(support, dtype=float)
    if V.ndim != 2 or V.shape[1] != 2 or len(V) < 3:
        raise ValueError(f"expert {name!r}: support must be [[x, y], ...] (3 or more vertices) or a dict of frames")
    return V


def _term(robot, entry, name):
    """(Term, check or None, marker info) of one expert entry."""
    kind = entry["type"]
    allowed = {"position": {"frame", "target", "std", "offset", "rows"},
               "rotation": {"frame", "target", "std"},
               "balance": {"support", "std"},
               "joint_limits": {"std", "joints"},
               "self_collision": {"min_distance", "std", "margin", "adjacent", "touching", "exclude"},
               "obstacles": {"obstacles", "links", "min_distance", "std", "margin"},
               "posture": {"posture", "std", "joints"}}[kind]
    unknown = sorted(set(entry) - allowed - {"type", "name"})
    if unknown:
        raise ValueError(f"expert {name!r} ({kind}): unknown key(s) {unknown}; keys: {', '.join(sorted(allowed))}")
    if kind == "position":
        frame = entry.get("frame")
        robot.frame_id(frame)
        offset = None if entry.get("offset") is None else _vector(entry, "offset", 3)
        rows = entry.get("rows")
        T = FramePosition(frame, offset=offset, rows=rows)
        std = _number(entry, "std")
        target = entry.get("target")
        if isinstance(target, str) and target == "reference":
            p, R = _frame_pose(robot, frame)
            full = p + (R @ offset if offset is not None else 0.0)
            target = full[np.asarray(T.rows)]
        target = _vector({"name": name, "target": target}, "target", T.dim)
        return Term(T, Gaussian(target, std=std), name=name), gaussian_check(target, std)
    if kind == "rotation":
        frame = entry.get("frame")
        robot.frame_id(frame)
        std = _number(entry, "std")
        target = entry.get("target")
        if isinstance(target, str) and target == "reference":
            R = _frame_pose(robot, frame)[1]
        elif isinstance(target, dict) and set(target) == {"rpy"}:
            import pinocchio as pin
            R = pin.rpy.rpyToMatrix(*_vector({"name": name, "rpy": target["rpy"]}, "rpy", 3))
        else:
            R = np.asarray(target, dtype=float)
            if R.shape != (3, 3):
                raise ValueError(f"expert {name!r}: target must be a 3x3 rotation matrix, \"reference\" or "
                                 f"{{\"rpy\": [r, p, y]}}, got {target!r}")
        return Term(FrameRotation(frame), rotation_gaussian(R, std), name=name), _rotation_check(R, std)
    if kind == "balance":
        std = _number(entry, "std")
        if "support" not in entry:
            raise ValueError(f"expert {name!r} (balance) needs 'support'")
        expert = ConvexPolygon(_support(robot, entry["support"], name), std)
        return Term(CenterOfMass(rows=[0, 1]), expert, name=name), _polygon_check(expert)
    if kind == "joint_limits":
        term, check = soft_box_term(robot, _number(entry, "std", 0.05), entry.get("joints"))
        term.name = name
        return term, check
    if kind == "posture":
        std = _number(entry, "std")
        posture = entry.get("posture", "reference")
        x0 = np.zeros(robot.nv) if posture == "reference" else robot.posture_x(posture)
        jc = JointCoordinates(entry.get("joints"))
        idx = jc.indices(robot)
        return Term(jc, Gaussian(x0[idx], std=std), name=name), None
    from pinvi.transformations.collision import CollisionDistance
    if kind == "self_collision":
        bound, std = _number(entry, "min_distance", 0.0, positive=False), _number(entry, "std", 0.005)
        margin = _number(entry, "margin", 0.05)
        if margin <= bound:
            raise ValueError(f"expert {name!r}: margin ({margin}) must be above min_distance ({bound})")
        d = CollisionDistance(robot, self_collision=True, mode="min", margin=margin, adjacent=entry.get("adjacent"),
                              touching=entry.get("touching"), exclude=entry.get("exclude"), name=name)
        return Term(d, LowerBound(bound, std), name=name), _lower_bound_check(bound, std)
    bound, std = _number(entry, "min_distance", 0.02, positive=False), _number(entry, "std", 0.01)
    obstacles = entry.get("obstacles")
    if not obstacles:
        raise ValueError(f"expert {name!r} (obstacles) needs a non-empty 'obstacles' list")
    margin = entry.get("margin")
    d = CollisionDistance(robot, obstacles, links=entry.get("links"), mode="min",
                          margin=np.inf if margin is None else _number(entry, "margin"), name=name)
    return Term(d, LowerBound(bound, std), name=name), _lower_bound_check(bound, std)


@dataclass
class SpecProblem(Problem):
    """A problem read from a spec: a `Problem` whose figures use `evaluation_samples` fresh samples."""

    evaluation_samples: int = 10000
    spec_path: str = None

    def evaluate(self, model, seed=0, n=None):
        return super().evaluate(model, seed=seed, n=n or self.evaluation_samples)


EXPERT_TYPES = ("position", "rotation", "balance", "joint_limits", "self_collision", "obstacles", "posture")


def problem_from_spec(spec, base=None, name=None):
    """A `Problem` from a spec dict (see the module docstring); `base`: the folder relative paths start from."""
    if not isinstance(spec, dict):
        raise ValueError(f"a spec must be a mapping, got {type(spec).__name__}")
    unknown = sorted(set(spec) - set(ROBOT_KEYS) - set(PROBLEM_KEYS))
    if unknown:
        raise ValueError(f"unknown spec key(s) {unknown}; keys: {', '.join(ROBOT_KEYS + PROBLEM_KEYS)}")
    name = name or spec.get("name") or "spec"
    experts = spec.get("experts")
    if not isinstance(experts, list) or not experts:
        raise ValueError("a problem spec needs 'experts': a non-empty list of expert entries")
    robot = _robot(spec, base, name)
    terms, checks, seen = [], {}, {}
    for i, entry in enumerate(experts):
        if not isinstance(entry, dict) or entry.get("type") not in EXPERT_TYPES:
            got = entry.get("type") if isinstance(entry, dict) else entry
            raise ValueError(f"experts[{i}]: type must be one of {', '.join(EXPERT_TYPES)}, got {got!r}")
        kind = entry["type"]
        seen[kind] = seen.get(kind, 0) + 1
        tname = entry.get("name") or (kind if seen[kind] == 1 else f"{kind}_{seen[kind]}")
        try:
            term, check = _term(robot, entry, tname)
        except (ValueError, KeyError) as exc:
            msg = exc.args[0] if exc.args else str(exc)
            raise type(exc)(f"experts[{i}] ({tname}): {msg}") from None
        terms.append(term)
        if check is not None:
            checks[tname] = check
    half = spec.get("box", 0.2)
    if isinstance(half, bool) or not isinstance(half, (int, float)) or not half > 0:
        raise ValueError(f"box must be the positive half-width of the free-flyer base box, got {half!r}")
    lo, hi = robot.lower.copy(), robot.upper.copy()
    free = ~np.isfinite(lo) | ~np.isfinite(hi)
    lo[free], hi[free] = -float(half), float(half)
    n_eval = spec.get("evaluation_samples", 10000)
    if isinstance(n_eval, bool) or not isinstance(n_eval, int) or n_eval < 10:
        raise ValueError(f"evaluation_samples must be an integer of at least 10, got {n_eval!r}")
    target = Target(robot, terms, name=name)
    problem = SpecProblem(name, robot, target, lo, hi, checks, spec.get("description", robot.description),
                          {"spec": True}, evaluation_samples=n_eval)
    recipe = spec.get("recipe", "auto")
    if recipe not in (None, "auto"):
        if not isinstance(recipe, dict):
            raise ValueError(f"recipe must be \"auto\" or a dict of settings, got {recipe!r}")
        from pinvi.inference.recipes import auto_recipe
        settings = {k: tuple(v) if isinstance(v, list) else v for k, v in recipe.items()}
        problem.recipe = auto_recipe(problem).override(**settings)
    return problem


def builtin_spec_path(name):
    """The spec file of a built-in robot (`robots/NAME.json` in the source tree, `pinvi.robot_files` installed)."""
    from pinvi.robot.robot import robot_files
    return Path(str(robot_files().joinpath(f"{name}.json")))


def resolve_problem(text):
    """The problem a PROBLEM argument (or a model file's `problem` metadata) names: a benchmark problem
    (`pinvi.problems.PROBLEMS`), a built-in robot whose spec holds a problem (`spec_problems()`: g1, ur5), or a
    spec file path (.json, .yaml, .yml). KeyError listing what exists otherwise."""
    from pinvi.problems import PROBLEMS, make_problem
    text = str(text)
    if text in PROBLEMS:
        return make_problem(text)
    specs = spec_problems()
    if text in specs:
        return load_spec(builtin_spec_path(text), name=text)
    if is_spec_path(text):
        return load_spec(text)
    raise KeyError(f"unknown problem {text!r}; problems: {', '.join(PROBLEMS)}; robot specs: "
                   f"{', '.join(specs)}; or a spec file (.json, .yaml)")
