"""Signed distances (coal) between the robot's collision geometry, obstacles, and itself.

`CollisionDistance(robot, obstacles, ...)` is a transformation T(x) built on a set of geometry pairs:
- obstacle pairs: every robot collision geometry (or those of the given `links`) with every obstacle;
- self pairs (`self_collision=True`): all pairs of robot geometries, minus the pairs on the same parent
  joint, the SRDF's `disable_collisions`, and the robot's pair filter (`Robot.collision_filter`, set by
  `Robot.from_urdf(self_collision=...)`, or given here): pairs on adjacent (parent/child) joints, pairs
  already closer than `touching` at the reference posture q_ref (parts that overlap permanently, e.g. G1's
  links at their joints: their coal distances are noise), and an explicit exclude list of link or geometry
  names. `self_pair_filter` says which pairs each rule drops.

Outputs (with d_k the signed distance of pair k: negative when the shapes penetrate):
- `mode="min"`:   T(x) = min(min_k d_k(x), margin)      (dim 1)
- `mode="pairs"`: T_k(x) = min(d_k(x), margin)          (dim P = number of pairs, in the order of
  `pair_names`: obstacle pairs obstacle-major, then self pairs).
`margin` defaults to +inf (no clipping). With a finite margin, a pair at distance ≥ margin reports exactly
`margin` with a zero gradient: that is the exact derivative of the clipped function, and such pairs are
mostly not computed at all (a bounding-sphere test proves d ≥ margin). Use a margin (e.g. 0.05) for
self-collision: Talos has 883 self pairs.

Robot geometry is prepared once per robot and cached (`robot_geometry`):
- meshes → convex hulls (coal.Convex): signed distances (EPA on penetration) and fast; ≤ the mesh distances;
- a cylinder capped by two spheres of its radius (all of panda_collision.urdf) → one exact coal.Capsule;
- other cylinders → circumscribed 32-sided prisms (option `cylinders="exact"` keeps them): with coal 3.0,
  GJK/EPA on cylinders gives witness normals off by ~1e-5 near contact and, when penetrating, depths wrong
  by > 2 mm for a few % of pairs.
Obstacles are placed on the universe (joint 0); a Mesh obstacle is its convex hull.

coal settings: GJK tolerance 1e-12 and EPA tolerance 1e-10 (so that gradients match finite differences of
curved shapes), and no warm start (`gjk_initial_guess=DefaultGuess`): with coal's default warm start from
the previous call, results depended on the order of the configurations in a batch.

Gradient (witness points p_1 on body 1, p_2 on body 2, unit normal n from 1 to 2):
    dd/dv = nᵀ (J_p2 − J_p1),   J_pi = LOCAL_WORLD_ALIGNED Jacobian of the point p_i fixed on body i.
It is computed from the WORLD joint Jacobians of `computeJointJacobians` (data.J, columns masked to each
joint's support): nᵀ J_p = [n; p × n]ᵀ J^W, identical to the point-Jacobian form; joint 0 gives zero.
Then dT/dx = dT/dv · dq/dx through the chart (`kin.tangent`).

The closest pair can switch between configurations: T is continuous but only piecewise smooth, and the
gradient of `mode="min"` is that of the attaining pair.

Not thread-safe across threads sharing one Kinematics; every batch gets its own GeometryData.
"""

import difflib
import warnings
import weakref
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin

from pinvi.errors import NonFiniteError, check_finite
from pinvi.robot.kinematics import Needs
from pinvi.robot.robot import collision_filter
from pinvi.transformations.base import Transformation

# [n, vec(p nᵀ)] · (C J) = nᵀ J_lin + (p × n)ᵀ J_ang: rows 3 + 3 j + k of C hold ε_ijk on the angular rows
_C = np.zeros((12, 6))
_C[:3, :3] = np.eye(3)
for _i, _j, _k, _s in [(0, 1, 2, 1), (0, 2, 1, -1), (1, 2, 0, 1), (1, 0, 2, -1), (2, 0, 1, 1), (2, 1, 0, -1)]:
    _C[3 + 3 * _j + _k, 3 + _i] = _s

# ============================================================================================ obstacles


def _vector3(name, value):
    a = check_finite(name, np.asarray(value, dtype=float))
    if a.shape != (3,):
        raise ValueError(f"{name} must be a 3-vector, got shape {a.shape}")
    return a


def _positive(name, value):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")
    return v


def _rotation(name, value):
    """A 3×3 rotation matrix (checked: orthonormal to 1e-6 with det +1), re-orthonormalised."""
    if value is None:
        return np.eye(3)
    R = check_finite(name, np.asarray(value, dtype=float))
    if R.shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 rotation matrix, got shape {R.shape}")
    if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-6 or np.linalg.det(R) <= 0:
        raise ValueError(f"{name} is not a rotation matrix (RᵀR ≠ I or det ≤ 0)")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


class Obstacle:
    """A fixed shape in the world: a coal geometry placed at (rotation, center). Use the subclasses."""

    kind = "obstacle"

    def __init__(self, geometry, center, rotation=None, name=None):
        self.geometry = geometry
        self.center = _vector3("center", center)
        self.rotation = _rotation("rotation", rotation)
        if name is not None and (not isinstance(name, str) or not name):
            raise ValueError(f"obstacle name must be a non-empty string, got {name!r}")
        self.name = name

    @property
    def placement(self):
        return pin.SE3(self.rotation, self.center)

    def _local_bounding_sphere(self):
        return _bounding_sphere(self.geometry)

    def __repr__(self):
        return f"{type(self).__name__}(name={self.name!r}, center={self.center.tolist()})"


class Sphere(Obstacle):
    """Sphere of `radius` at `center`."""

    kind = "sphere"

    def __init__(self, center, radius, name=None):
        self.radius = _positive("radius", radius)
        super().__init__(coal.Sphere(self.radius), center, None, name)


class Box(Obstacle):
    """Box of full side lengths `size` (3,) centred at `center`, axes = columns of `rotation`."""

    kind = "box"

    def __init__(self, center, size, rotation=None, name=None):
        size = check_finite("size", np.asarray(size, dtype=float))
        if size.shape != (3,) or np.any(size <= 0):
            raise ValueError(f"size must be 3 positive side lengths, got {size.tolist()}")
        self.size = size
        super().__init__(coal.Box(*size), center, rotation, name)


class Capsule(Obstacle):
    """Capsule: segment of full `length` along the local z axis (column 2 of `rotation`), swept by `radius`."""

    kind = "capsule"

    def __init__(self, center, radius, length, rotation=None, name=None):
        self.radius = _positive("radius", radius)
        self.length = _positive("length", length)
        super().__init__(coal.Capsule(self.radius, self.length), center, rotation, name)


class Cylinder(Obstacle):
    """Cylinder of `radius` and full `length` along the local z axis."""

    kind = "cylinder"

    def __init__(self, center, radius, length, rotation=None, name=None):
        self.radius = _positive("radius", radius)
        self.length = _positive("length", length)
        super().__init__(coal.Cylinder(self.radius, self.length), center, rotation, name)


class Mesh(Obstacle):
    """The convex hull of a mesh: `vertices` (V, 3) [+ `faces` (F, 3), only checked: the hull uses the
    vertices], or a mesh file `path` (any format coal/assimp reads) scaled by `scale`; then placed at
    (rotation, center) (default: the mesh's own coordinates are world coordinates)."""

    kind = "mesh"

    def __init__(self, vertices=None, faces=None, *, path=None, scale=1.0, center=(0.0, 0.0, 0.0),
                 rotation=None, name=None):
        if (vertices is None) == (path is None):
            raise ValueError("Mesh needs exactly one of `vertices` or `path`")
        if path is not None:
            p = Path(path)
            if not p.is_file():
                raise FileNotFoundError(f"mesh file not found: {p}")
            s = np.broadcast_to(np.asarray(scale, dtype=float), (3,)).copy()
            if not np.all(np.isfinite(s)) or np.any(s <= 0):
                raise ValueError(f"scale must be positive, got {scale!r}")
            try:
                bvh = coal.MeshLoader().load(str(p), s)
            except Exception as exc:                                   # coal raises ValueError
                raise ValueError(f"cannot load mesh file {p}: {str(exc).splitlines()[-1]}") from None
            V = np.array(bvh.vertices(), dtype=float).reshape(-1, 3)
            what = f"mesh file {p}"
        else:
            V = check_finite("vertices", np.asarray(vertices, dtype=float))
            if V.ndim != 2 or V.shape[1] != 3:
                raise ValueError(f"vertices must have shape (V, 3), got {V.shape}")
            if faces is not None:
                F = np.asarray(faces)
                if F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
                    raise ValueError(f"faces must be integer triangles of shape (F, 3), got {F.shape} {F.dtype}")
                if F.size and (F.min() < 0 or F.max() >= len(V)):
                    raise ValueError(f"faces index vertices out of range [0, {len(V)})")
            what = "mesh vertices"
        self.vertices = V
        super().__init__(convex_hull(V, what), center, rotation, name)


def convex_hull(vertices, what="vertices"):
    """coal.Convex hull of points (V, 3); ValueError for fewer than 4 points or (nearly) flat sets.

    The checks matter: qhull inside coal crashes the interpreter on flat point sets.
    """
    V = check_finite(what, np.asarray(vertices, dtype=float))
    if V.ndim != 2 or V.shape[1] != 3 or len(V) < 4:
        raise ValueError(f"{what}: a convex hull needs at least 4 points in 3D, got shape {V.shape}")
    s = np.linalg.svd(V - V.mean(axis=0), compute_uv=False)
    if s[0] <= 0 or s[2] < 1e-5 * s[0]:
        raise ValueError(f"{what}: the points are (nearly) flat or degenerate (thickness ratio "
                         f"{s[2] / max(s[0], 1e-300):.1e}); give the mesh a thickness (e.g. use a Box)")
    bvh = coal.BVHModelOBBRSS()
    bvh.beginModel(0, len(V))
    bvh.addVertices(np.ascontiguousarray(V))
    bvh.endModel()
    try:
        bvh.buildConvexHull(True, "Qt")
    except RuntimeError as exc:                                     # e.g. "Too many neighbors."
        raise ValueError(f"{what}: coal could not build a convex hull: {str(exc).splitlines()[-1]}") from None
    hull = bvh.convex
    if hull is None or hull.num_points < 4:
        raise ValueError(f"{what}: coal could not build a convex hull")
    return hull


_KINDS = {"sphere": Sphere, "box": Box, "capsule": Capsule, "cylinder": Cylinder, "mesh": Mesh}


def obstacle(spec):
    """An Obstacle from a dict {"type": "sphere" | "box" | "capsule" | "cylinder" | "mesh", **arguments}
    (e.g. read from JSON), or an Obstacle (returned as is)."""
    if isinstance(spec, Obstacle):
        return spec
    if not isinstance(spec, dict) or "type" not in spec:
        raise ValueError(f"an obstacle must be an Obstacle or a dict with a 'type' key, got {spec!r}")
    kw = dict(spec)
    kind = kw.pop("type")
    if kind not in _KINDS:
        raise ValueError(f"unknown obstacle type {kind!r}; valid types: {', '.join(_KINDS)}")
    try:
        return _KINDS[kind](**kw)
    except TypeError as exc:
        raise ValueError(f"bad arguments for a {kind} obstacle: {exc}") from None


# ============================================================================================ geometry


def _bounding_sphere(geom):
    """(center (3,), radius) of a sphere containing `geom`, in the geometry's frame (radius inf if unbounded)."""
    if isinstance(geom, coal.Sphere):
        return np.zeros(3), float(geom.radius)
    if isinstance(geom, coal.Box):
        return np.zeros(3), float(np.linalg.norm(geom.halfSide))
    if isinstance(geom, coal.Capsule):
        return np.zeros(3), float(geom.halfLength + geom.radius)
    if isinstance(geom, coal.Cylinder):
        return np.zeros(3), float(np.hypot(geom.radius, geom.halfLength))
    if isinstance(geom, coal.ConvexBase):
        P = np.array(geom.points(), dtype=float).reshape(-1, 3)
        c = 0.5 * (P.min(axis=0) + P.max(axis=0))
        return c, float(np.linalg.norm(P - c, axis=1).max())
    if isinstance(geom, coal.BVHModelBase):
        P = np.array(geom.vertices(), dtype=float).reshape(-1, 3)
        c = 0.5 * (P.min(axis=0) + P.max(axis=0))
        return c, float(np.linalg.norm(P - c, axis=1).max())
    try:
        geom.computeLocalAABB()
        c, r = np.array(geom.aabb_center, dtype=float), float(geom.aabb_radius)
        if np.all(np.isfinite(c)) and np.isfinite(r):
            return c, r
    except Exception:
        pass
    return np.zeros(3), np.inf


def _capsules_from_capped_cylinders(gm):
    """Replace each Cylinder capped by two Spheres of its radius at its end centres (same parent joint) by one
    Capsule; the spheres are dropped. The union is exactly the capsule (up to the URDF's rounding)."""
    objs = list(gm.geometryObjects)
    spheres = [i for i, o in enumerate(objs) if isinstance(o.geometry, coal.Sphere)]
    drop, replace = set(), {}
    for i, o in enumerate(objs):
        cyl = o.geometry
        if not isinstance(cyl, coal.Cylinder):
            continue
        r, hl = cyl.radius, cyl.halfLength
        tol = 1e-4 + 1e-3 * r
        ends = [o.placement.act(np.array([0.0, 0.0, s * hl])) for s in (-1.0, 1.0)]
        caps = []
        for end in ends:
            match = [j for j in spheres if j not in drop and j not in caps
                     and objs[j].parentJoint == o.parentJoint and abs(objs[j].geometry.radius - r) <= tol
                     and np.linalg.norm(objs[j].placement.translation - end) <= tol]
            if match:
                caps.append(match[0])
        if len(caps) == 2:
            drop.update(caps)
            replace[i] = coal.Capsule(r, 2 * hl)
    if not replace:
        return gm
    out = pin.GeometryModel()
    for i, o in enumerate(objs):
        if i in drop:
            continue
        o = pin.GeometryObject(o)
        if i in replace:
            o.geometry = replace[i]
        out.addGeometryObject(o)
    return out


PRISM_SIDES = 32


def cylinder_prism(radius, length, sides=PRISM_SIDES):
    """coal.Convex prism circumscribing a z-axis cylinder (radius grows by 1/cos(π/sides) − 1 = 0.48 %)."""
    th = 2 * np.pi * np.arange(sides) / sides
    rc = radius / np.cos(np.pi / sides)
    ring = np.c_[rc * np.cos(th), rc * np.sin(th)]
    V = np.concatenate([np.c_[ring, np.full(sides, z)] for z in (-length / 2, length / 2)])
    return convex_hull(V, "cylinder prism")


class _RobotGeometry:
    """A robot's collision GeometryModel prepared for signed distances (built once per robot and option):
    meshes → convex hulls; with `capsules`, capped cylinders → capsules; with cylinders="prism", the
    remaining cylinders → circumscribed prisms."""

    def __init__(self, robot, capsules=True, cylinders="prism"):
        m = robot.model
        gm = robot.geometry_model("collision")
        if gm.ngeoms == 0:
            raise ValueError(f"robot {robot.name!r} has no collision geometry")
        for o in gm.geometryObjects:
            if not 0 <= o.parentJoint < m.njoints:
                raise ValueError(f"geometry {o.name!r} has parent joint {o.parentJoint} outside the model "
                                 f"({m.njoints} joints)")
            geo = o.geometry
            if isinstance(geo, coal.BVHModelBase):
                try:
                    o.geometry = convex_hull(np.array(geo.vertices(), dtype=float).reshape(-1, 3),
                                             f"collision mesh of {o.name!r}")
                except ValueError as exc:
                    warnings.warn(f"{exc}: kept as a mesh (unsigned distance, slower)", stacklevel=3)
        if capsules:
            gm = _capsules_from_capped_cylinders(gm)
        if cylinders == "prism":
            for o in gm.geometryObjects:
                if isinstance(o.geometry, coal.Cylinder):
                    o.geometry = cylinder_prism(o.geometry.radius, 2 * o.geometry.halfLength)
        self.gmodel = gm
        self.names = [o.name for o in gm.geometryObjects]
        self.links = [m.frames[o.parentFrame].name for o in gm.geometryObjects]
        self.nq, self.nv, self.njoints = m.nq, m.nv, m.njoints


_GEOMETRY_CACHE = weakref.WeakKeyDictionary()


def robot_geometry(robot, capsules=True, cylinders="prism"):
    """The cached prepared collision geometry of `robot` (built on first use, per option values)."""
    if cylinders not in ("prism", "exact"):
        raise ValueError(f"cylinders must be 'prism' or 'exact', got {cylinders!r}")
    per_robot = _GEOMETRY_CACHE.setdefault(robot, {})
    key = (bool(capsules), cylinders)
    if key not in per_robot:
        per_robot[key] = _RobotGeometry(robot, *key)
    return per_robot[key]


TOUCHING_TOLERANCE = 1e-6           # a pair within this of the `touching` distance counts as touching (coal's default)


def self_pair_filter(robot, base, srdf=None, adjacent=False, touching=None, exclude=()):
    """The robot's self-collision pairs of the prepared geometry `base` (`robot_geometry`) and what each filter
    dropped: (pairs [(a, b)], {"same_joint", "srdf", "adjacent", "touching", "exclude": [(name_a, name_b)]}).

    Pairs on the same parent joint are always dropped, then the SRDF's disabled pairs (`srdf`), then with
    `adjacent` the pairs whose parent joints are parent and child in the kinematic tree, then with `touching`
    (metres) the pairs whose signed distance at the robot's reference posture q_ref is at most it (+ 1e-6: parts
    in exact contact), then the
    `exclude` pairs (each a pair of link names or geometry names)."""
    m = robot.model
    objs = base.gmodel.geometryObjects
    names = base.names
    selfm = pin.GeometryModel()
    for o in objs:
        selfm.addGeometryObject(pin.GeometryObject(o))
    selfm.addAllCollisionPairs()                       # skips pairs on the same parent joint
    everything = [(i, j) for i in range(len(objs)) for j in range(i + 1, len(objs))]
    dropped = {"same_joint": [], "srdf": [], "adjacent": [], "touching": [], "exclude": []}
    pairs = [(cp.first, cp.second) for cp in selfm.collisionPairs]
    kept = set(pairs)
    dropped["same_joint"] = [(names[a], names[b]) for a, b in everything if (a, b) not in kept]
    if srdf is not None:
        if not Path(srdf).is_file():
            raise FileNotFoundError(f"SRDF not found: {srdf}")
        pin.removeCollisionPairs(m, selfm, str(srdf), False)
        left = {(cp.first, cp.second) for cp in selfm.collisionPairs}
        dropped["srdf"] = [(names[a], names[b]) for a, b in pairs if (a, b) not in left]
        pairs = [p for p in pairs if p in left]
    pairs = [(a, b) for a, b in pairs if objs[a].parentJoint != objs[b].parentJoint]
    if adjacent:
        parents = list(m.parents)

        def adjacent_joints(a, b):
            ja, jb = objs[a].parentJoint, objs[b].parentJoint
            return parents[ja] == jb or parents[jb] == ja
        dropped["adjacent"] = [(names[a], names[b]) for a, b in pairs if adjacent_joints(a, b)]
        pairs = [(a, b) for a, b in pairs if not adjacent_joints(a, b)]
    if touching is not None and pairs:
        gm = pin.GeometryModel()
        for o in objs:
            gm.addGeometryObject(pin.GeometryObject(o))
        for a, b in pairs:
            gm.addCollisionPair(pin.CollisionPair(a, b))
        gd, data = pin.GeometryData(gm), m.createData()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            for req in gd.distanceRequests:                 # the tolerances CollisionDistance evaluates with
                req.gjk_tolerance, req.epa_tolerance = 1e-12, 1e-10
                req.enable_cached_gjk_guess = False
        pin.updateGeometryPlacements(m, data, gm, gd, robot.q_ref)
        dist = [pin.computeDistance(gm, gd, k).min_distance for k in range(len(pairs))]
        limit = touching + TOUCHING_TOLERANCE
        dropped["touching"] = [(names[a], names[b]) for (a, b), d in zip(pairs, dist) if d <= limit]
        pairs = [p for p, d in zip(pairs, dist) if not d <= limit]
    if exclude:
        links = base.links
        valid = sorted(set(names) | set(links))
        wanted = set()
        for x, y in exclude:
            for n in (x, y):
                if n not in valid:
                    raise KeyError(f"self-collision exclude: robot {robot.name!r} has no link or collision geometry "
                                   f"{n!r}" + _close(n, valid))
            wanted.add(frozenset((x, y)))

        def excluded(a, b):
            return any(frozenset(p) in wanted for p in ((names[a], names[b]), (links[a], links[b]),
                                                         (names[a], links[b]), (links[a], names[b])))
        dropped["exclude"] = [(names[a], names[b]) for a, b in pairs if excluded(a, b)]
        pairs = [(a, b) for a, b in pairs if not excluded(a, b)]
    return pairs, dropped


def _close(name, valid):
    near = difflib.get_close_matches(str(name), valid, n=5)
    hint = f" (did you mean {', '.join(map(repr, near))}?)" if near else ""
    return f"{hint}; valid names: {', '.join(valid)}"


# ============================================================================================ transformation


class CollisionDistance(Transformation):
    """Signed distances between the robot's collision geometry and obstacles, and/or itself (see module).

    robot: the pinvi Robot (its geometry is prepared here, once; evaluate only on this robot's model).
    obstacles: Obstacle objects (Sphere, Box, Capsule, Cylinder, Mesh) or dicts for `obstacle()`.
    links: robot links (frame names carrying collision geometry) paired with the obstacles; None: all.
    self_collision: add the robot's self pairs (filtered by same parent joint, by `srdf`, default the
        robot's SRDF, and by the robot's pair filter `robot.collision_filter`; see `self_pair_filter`).
    adjacent, touching, exclude: the pair filter instead of the robot's (None: the robot's): drop pairs on
        parent/child joints; drop pairs closer than `touching` metres at q_ref; drop the listed pairs of link
        or geometry names. `dropped_pairs` says what each rule dropped.
    margin: clip every distance at this value (> 0; default inf): T = min(d, margin).
    mode: "min" (dim 1) or "pairs" (dim P, see `pair_names`).
    capsules: replace each cylinder capped by two spheres of its radius (Panda's panda_collision.urdf) by
        one exact coal.Capsule (fewer pairs; capsule distances are closed-form or GJK on a segment, while
        EPA on a cylinder is unreliable in coal 3.0: wrong by > 2 mm for ~4 % of penetrating pairs).
    cylinders: "prism" (default) replaces the remaining robot cylinders (e.g. Talos's wrist discs) by
        circumscribed 32-sided prisms (0.48 % larger radius): polytopes give exact witness points, while
        GJK on a cylinder leaves ~1e-5 errors in the normal near contact and EPA can fail; "exact" keeps them.
    gjk_tolerance, epa_tolerance: coal's convergence tolerances (coal's defaults are 1e-6). Tight values
        make the distances of curved shapes (cylinders, capsules) accurate to ~1e-12 so that the gradient
        matches finite differences; an EPA run that fails at the tight tolerance (coal returns −DBL_MAX)
        is redone with 1e-6, and a second failure raises NonFiniteError.
    """

    def __init__(self, robot, obstacles=(), *, links=None, self_collision=False, srdf=None,
                 margin=np.inf, mode="min", capsules=True, cylinders="prism", gjk_tolerance=1e-12,
                 epa_tolerance=1e-10, name=None, adjacent=None, touching=None, exclude=None):
        if mode not in ("min", "pairs"):
            raise ValueError(f"mode must be 'min' or 'pairs', got {mode!r}")
        try:
            margin = float(margin)
        except (TypeError, ValueError):
            raise ValueError(f"margin must be a positive number or inf, got {margin!r}") from None
        if not margin > 0:                                          # also rejects NaN
            raise ValueError(f"margin must be > 0 (or inf), got {margin!r}")
        self.gjk_tolerance = _positive("gjk_tolerance", gjk_tolerance)
        self.epa_tolerance = _positive("epa_tolerance", epa_tolerance)
        if isinstance(obstacles, (Obstacle, dict)):
            obstacles = [obstacles]
        self.obstacles = [obstacle(o) for o in obstacles]
        if not self.obstacles and not self_collision:
            raise ValueError("CollisionDistance needs obstacles or self_collision=True")
        self.robot, self.mode, self.margin, self.self_collision = robot, mode, margin, bool(self_collision)
        base = robot_geometry(robot, capsules, cylinders)
        self.capsules, self.cylinders = bool(capsules), cylinders
        self._nq, self._nv, self._njoints = base.nq, base.nv, base.njoints

        # ---- robot geometries paired with the obstacles
        if links is None:
            robot_ids = list(range(len(base.names)))
        else:
            if isinstance(links, str):
                links = [links]
            valid = sorted(set(base.links), key=base.links.index)
            for link in links:
                if link not in valid:
                    raise KeyError(f"robot {robot.name!r} has no link {link!r} with collision geometry"
                                   + _close(link, valid))
            robot_ids = [i for i, l in enumerate(base.links) if l in set(links)]        # model order

        # ---- the GeometryModel: the robot's objects (geometries shared with the cache) + obstacles
        gm = pin.GeometryModel()
        for o in base.gmodel.geometryObjects:
            gm.addGeometryObject(pin.GeometryObject(o))
        used = set(base.names)
        self._obstacle_ids = []
        for j, ob in enumerate(self.obstacles):
            oname = ob.name or f"obstacle_{j}_{ob.kind}"
            if oname in used:
                raise ValueError(f"obstacle name {oname!r} is already used (names must be unique)")
            used.add(oname)
            self._obstacle_ids.append(gm.addGeometryObject(pin.GeometryObject(oname, 0, 0, ob.placement,
                                                                              ob.geometry)))
        pairs = [(i, gid) for gid in self._obstacle_ids for i in robot_ids]
        self.n_obstacle_pairs = len(pairs)
        self.dropped_pairs = {}
        if self.self_collision:
            options = dict(getattr(robot, "collision_filter", None) or {})
            options.update({k: v for k, v in (("adjacent", adjacent), ("touching", touching), ("exclude", exclude))
                            if v is not None})
            options = collision_filter(options)
            own, self.dropped_pairs = self_pair_filter(robot, base, srdf if srdf is not None else robot.srdf,
                                                       **options)
            pairs += own
        if not pairs:
            raise ValueError("CollisionDistance has no geometry pairs")
        for a, b in pairs:
            gm.addCollisionPair(pin.CollisionPair(a, b))
        if len(gm.collisionPairs) != len(pairs):
            raise RuntimeError("pinocchio dropped collision pairs (duplicates?)")
        self.gmodel = gm
        self.pair_names = [(gm.geometryObjects[a].name, gm.geometryObjects[b].name) for a, b in pairs]
        self.n_pairs = len(pairs)
        self.dim = 1 if mode == "min" else self.n_pairs
        self.name = name or ("min_distance" if mode == "min" else "pair_distances")

        # ---- arrays for the per-sample loop
        objs = gm.geometryObjects
        self._first = np.array([a for a, _ in pairs])
        self._second = np.array([b for _, b in pairs])
        joints = np.array([o.parentJoint for o in objs])
        self._ujoints = np.unique(joints)                               # joints carrying geometry
        self._geom_ujoint = np.searchsorted(self._ujoints, joints)
        self._joint1 = joints[self._first]
        self._joint2 = joints[self._second]
        self._radius = np.empty(len(objs))
        self._center_in_joint = np.empty((len(objs), 4))
        for g, o in enumerate(objs):
            c, r = _bounding_sphere(o.geometry)
            self._radius[g] = r
            self._center_in_joint[g] = np.append(o.placement.act(c), 1.0)
        self._floor = (-(self._radius[self._first] + self._radius[self._second]) - 1e-9).tolist()
        self._prune = self.n_pairs > 150       # else all pairs in one pass (cheaper for a few obstacles)
        m = robot.model
        support = np.zeros((m.njoints, m.nv))                            # 1 on the columns moving joint j
        for j in range(1, m.njoints):
            for s in m.supports[j]:
                if s > 0:
                    jm = m.joints[s]
                    support[j, jm.idx_v:jm.idx_v + jm.nv] = 1.0
        self._mask1, self._mask2 = support[self._joint1], support[self._joint2]      # (P, nv)

    # ------------------------------------------------------------------------------------------ API
    def set_obstacle_pose(self, index, center, rotation=None):
        """Move obstacle `index` (no rebuild needed; affects later evaluations)."""
        if not 0 <= index < len(self.obstacles):
            raise IndexError(f"obstacle index {index} out of range ({len(self.obstacles)} obstacles)")
        ob = self.obstacles[index]
        ob.center, ob.rotation = _vector3("center", center), _rotation("rotation", rotation)
        gid = self._obstacle_ids[index]
        self.gmodel.geometryObjects[gid].placement = ob.placement
        c, _ = _bounding_sphere(ob.geometry)
        self._center_in_joint[gid] = np.append(ob.placement.act(c), 1.0)

    def _check_model(self, model):
        if model.nq != self._nq or model.nv != self._nv or model.njoints != self._njoints:
            raise ValueError(f"CollisionDistance was built for a model with nq={self._nq}, nv={self._nv}, "
                             f"njoints={self._njoints}; got nq={model.nq}, nv={model.nv}, "
                             f"njoints={model.njoints} (use it on the robot it was built with)")

    def needs(self, robot):
        self._check_model(robot.model)
        return Needs(hooks=(self,))

    # ------------------------------------------------------------------------------------------ hook
    def start(self, kin):
        self._check_model(kin.robot.model)
        N, nv = kin.N, kin.robot.nv
        gd = pin.GeometryData(self.gmodel)                 # fresh: matches the final GeometryModel
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            for req in gd.distanceRequests:
                req.gjk_tolerance, req.epa_tolerance = self.gjk_tolerance, self.epa_tolerance
                # no warm start from the previous call: T(x) must not depend on the batch order
                req.enable_cached_gjk_guess = False
                req.gjk_initial_guess = coal.GJKInitialGuess.DefaultGuess
        return {"values": np.full((N, self.dim), self.margin), "grad": np.zeros((N, self.dim, nv)),
                "gdata": gd, "model": kin.robot.model}

    def _lower_bounds(self, data):
        """Bounding-sphere lower bounds of every pair's distance (P,)."""
        oMi = data.oMi
        H = np.array([oMi[int(j)].homogeneous for j in self._ujoints])     # (U, 4, 4)
        W = np.einsum("gij,gj->gi", H[self._geom_ujoint, :3], self._center_in_joint)
        a, b = self._first, self._second
        return np.linalg.norm(W[a] - W[b], axis=1) - self._radius[a] - self._radius[b]

    def _plausible(self, k, d):
        # a signed distance of shapes inside spheres of radii r1, r2 is ≥ −(r1 + r2) (coal's EPA failure
        # returns −DBL_MAX); NaN fails the comparison
        return self._floor[k] <= d < 1e100

    def _result(self, gm, gd, k):
        """(distance, DistanceResult) of pair k, redone at coal's default tolerances if implausible."""
        k = int(k)
        res = pin.computeDistance(gm, gd, k)
        d = res.min_distance
        if not self._plausible(k, d):
            req = gd.distanceRequests[k]
            req.gjk_tolerance, req.epa_tolerance = 1e-6, 1e-6
            try:
                res = pin.computeDistance(gm, gd, k)
            finally:
                req.gjk_tolerance, req.epa_tolerance = self.gjk_tolerance, self.epa_tolerance
            d = res.min_distance
            if not self._plausible(k, d):
                a, b = self.pair_names[k]
                raise NonFiniteError(f"coal failed on the pair ({a}, {b}): distance {d}")
        return d, res

    def _min_pruned(self, gm, gd, data):
        """Closest pair below the margin, visiting pairs by increasing bounding-sphere lower bound."""
        lb = self._lower_bounds(data)
        best, best_k, best_res = self.margin, -1, None
        for k in np.argsort(lb).tolist():
            if lb[k] >= best:
                break
            d, res = self._result(gm, gd, k)
            if d < best:
                best, best_k, best_res = d, k, res
        return best, best_k, best_res

    def visit(self, state, n, model, data):
        if model is not state["model"]:
            self._check_model(model)
            state["model"] = model
        gm, gd, margin = self.gmodel, state["gdata"], self.margin
        pin.updateGeometryPlacements(model, data, gm, gd)
        rows, ks, hits = [], [], []                 # output row, pair index, DistanceResult
        if self.mode == "min":
            if self._prune:
                best, best_k, best_res = self._min_pruned(gm, gd, data)
            else:
                best_k = pin.computeDistances(gm, gd)                  # all pairs in C++: the argmin
                best_res = gd.distanceResults[best_k]
                best = best_res.min_distance
                if not self._plausible(best_k, best):                  # rare: redo pair by pair
                    best, best_k, best_res = self._min_pruned(gm, gd, data)
                elif best >= margin:
                    best, best_k = margin, -1
            state["values"][n, 0] = best
            if best_k >= 0:
                rows, ks, hits = [0], [best_k], [best_res]
        else:
            values = state["values"][n]
            if self._prune and margin < np.inf:
                candidates = [(k, pin.computeDistance(gm, gd, k))
                              for k in np.flatnonzero(self._lower_bounds(data) < margin).tolist()]
            else:
                pin.computeDistances(gm, gd)                           # all pairs in one C++ pass
                candidates = enumerate(gd.distanceResults)
            for k, res in candidates:
                d = res.min_distance
                if not self._plausible(k, d):
                    d, res = self._result(gm, gd, k)
                if d < margin:
                    values[k] = d
                    ks.append(k)
                    hits.append(res)
            rows = ks
        if not hits:
            return
        K = len(hits)
        w = np.concatenate([a for h in hits for a in (h.normal, h.getNearestPoint1(), h.getNearestPoint2())])
        w = w.reshape(K, 3, 3)                                          # (n, p1, p2) per hit
        if not np.all(np.isfinite(w)):
            raise NonFiniteError("coal returned non-finite witness points or normals")
        # nᵀ J_p = nᵀ J^W_lin + (p × n)ᵀ J^W_ang = [n, vec(p nᵀ)] · (C J^W)   (J^W: WORLD joint Jacobian)
        F = np.empty((K, 2, 12))
        F[:, :, :3] = w[:, None, 0]
        F[:, :, 3:] = (w[:, 1:, :, None] * w[:, None, 0, None, :]).reshape(K, 2, 9)
        G = F @ (_C @ data.J)                                           # (K, 2, nv): nᵀ J_p1, nᵀ J_p2
        state["grad"][n, rows] = G[:, 1] * self._mask2[ks] - G[:, 0] * self._mask1[ks]

    # ------------------------------------------------------------------------------------------ value
    def value(self, kin):
        """Signed distances (N, dim) computed in the kinematics loop."""
        return kin.extras[self]["values"]

    def jacobian_v(self, kin):
        """dT/dv (N, dim, nv) from the witness points; the base class composes the chart (or, for a
        gradient, pulls the cotangent back in v and composes only that vector)."""
        return kin.extras[self]["grad"]

    def __repr__(self):
        return (f"CollisionDistance({self.name}, robot={self.robot.name!r}, obstacles={len(self.obstacles)}, "
                f"pairs={self.n_pairs}, mode={self.mode!r}, margin={self.margin})")


__all__ = ["CollisionDistance", "Obstacle", "Sphere", "Box", "Capsule", "Cylinder", "Mesh", "obstacle",
           "convex_hull", "robot_geometry", "self_pair_filter"]
