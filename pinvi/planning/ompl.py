"""pinvi as OMPL's valid-state sampler, and OMPL's own constrained planning, on a planning problem.

OMPL (PyPI `ompl`, an optional dependency: `pip install "pinvi[planning]"`) plans; pinvi provides the states:

* space="projected" — OMPL's `ProjectedStateSpace` on the problem's equality constraint (`problem.constraint`:
  c(x) = 0 with its analytic chart Jacobian; OMPL's Newton projection, tolerance 1e-3, delta 0.05, lambda 2), with a
  motion validator that also checks the end state of a motion (OMPL's constrained motion check does not).
  sampler="uniform" is OMPL's own constrained planning (its `ProjectedStateSampler`: a uniform state, projected);
  sampler="pinvi" draws the roadmap's states from the mixture (valid draws, projected onto the manifold).
* space="chart" — the problem's constraint set itself, as the benchmark defines validity: an unconstrained
  `RealVectorStateSpace` on the chart box, every state checked by `problem.valid`, motions checked along the straight
  line at the problem's resolution (`pinvi.planning.roadmap.interpolate`, the same points the path is re-checked
  at). Uniform states almost never satisfy precise constraints, so only the mixture's samples make this space
  plannable: sampler="pinvi".

Only planners that draw their states through `SpaceInformation.allocValidStateSampler` use a custom sampler
(OMPL 2.0.1's Python bindings expose `setValidStateSamplerAllocator` but no state-sampler allocator of a state
space): PRM and PRM*; RRTConnect always samples uniformly (and projects on the projected space). A PRM keeps its
roadmap between queries (`clearQuery`): `OMPLPlanner.grow` builds it once from the sampler, each `solve` then
connects the query's start and goal.

**Endpoint bridges** (`bridge=`, for a PRM with pinvi's sampler and a grown roadmap). Query configurations can
sit where the mixture has little mass (the planning-talos starts: IK solutions under the plate with joints at their
limits, 3–5 rad in the chart from every milestone), so none of their nearest milestones is reachable by a checked
motion. When the PRM has not solved a query after `bridge["after"]` seconds, each endpoint x is joined to the
roadmap's largest connected component (the roadmap also keeps earlier queries' endpoints and the small components
their failed attempts grew: joining those never connects the query): directly when one of its nearest milestones
there is reachable; else through a **retreat** (`bridge["retreat"]`: distances s), an IK solution from x and pulled
towards it (`pinvi.ik.solve_ik`, the problem's other terms kept) with the bridge term moved to y + d, d = ±s along
each of its axes (an endpoint whose gripper touches the plate reaches the roadmap once the gripper has backed off a
few centimetres); else through draws of the product of the mixture with the query's
task objective at that endpoint, q(x) · N(y | T(x), σ²) (`pinvi.inference.warmstart.LinearisedProduct`: T the
problem's term `bridge["term"]`, e.g. the gripper position, y the query's target): configurations that put the
gripper where the endpoint has it but are typical of q elsewhere, so they often reach both the endpoint and the
roadmap; last, draws of the product at a retreat's target, from that retreat. A bridge is x → (retreat and/or
draw →) milestone, every motion checked by the motion validator; the PRM then connects
the two milestones, and the path is bridge + roadmap path + bridge (every state re-checked).

Counts per query: `projections` = calls of the constraint's projection (OMPL's Newton projection, for sampling,
interpolation and motion checks alike), `checked` = states checked for validity. Every returned path is densified to
the problem's resolution (geodesic interpolation on the projected space, then straight cuts) so that every state of
it is a checked state; `PlanResult.info["valid"]` says whether all of them pass `problem.valid` (a re-check: OMPL's
PRM on a projected space can return paths over edges checked in the other direction).
"""

import time

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pinvi.experts import Gaussian
from pinvi.ik import solve_ik
from pinvi.inference.warmstart import LinearisedProduct
from pinvi.planning.roadmap import PlanResult, densify, interpolate, path_length, shortcut
from pinvi.target import Target, Term

__all__ = ["OMPLMissing", "require_ompl", "OMPLPlanner", "PLANNERS", "SPACES", "SAMPLERS"]

PLANNERS = ("RRTConnect", "PRM", "PRMstar")
SPACES = ("projected", "chart")
SAMPLERS = ("uniform", "pinvi")


class OMPLMissing(ImportError):
    """OMPL is not installed (the message says how to install it)."""


def require_ompl():
    """(ompl.base, ompl.geometric, ompl.util), or OMPLMissing with the install line."""
    try:
        from ompl import base as ob, geometric as og, util as ou
    except ImportError as exc:
        raise OMPLMissing("pinvi's planning with OMPL needs the `ompl` package (PyPI ompl ≥ 2.0.1): "
                          f"pip install 'pinvi[planning]' or pip install ompl ({exc})") from None
    return ob, og, ou


def _classes(ob):
    """The OMPL subclasses (defined once OMPL is imported)."""

    class Constraint(ob.Constraint):
        def __init__(self, owner):
            c = owner.problem.constraint
            super().__init__(owner.problem.dim, c.dim, owner.tolerance)
            self.owner, self.c = owner, c

        def function(self, x, out):
            self.owner.counts["functions"] += 1
            out[:] = self.c.function(np.asarray(x))

        def jacobian(self, x, out):
            out[:, :] = self.c.jacobian(np.asarray(x))

        def project(self, x):
            self.owner.counts["projections"] += 1
            return ob.Constraint.project(self, x)

    class Sampler(ob.ValidStateSampler):
        def __init__(self, si, owner):
            super().__init__(si)
            self.owner = owner
            self.setName("pinvi")

        def sample(self, state):
            x = self.owner.draw()
            if x is None:
                return False
            self.owner.write(state, x)
            return True

        def sampleNear(self, state, near, distance):
            x = self.owner.draw(near=self.owner.read(near), distance=distance)
            if x is None:
                return False
            self.owner.write(state, x)
            return True

    class Motion(ob.MotionValidator):
        def __init__(self, si, owner, inner=None):
            super().__init__(si)
            self.owner, self.inner = owner, inner

        def checkMotion(self, s1, s2):
            o = self.owner
            if self.inner is not None:                     # the geodesic (OMPL), then its end state
                return bool(self.inner.checkMotion(s1, s2)) and o.valid_one(o.read(s2))
            P = interpolate(o.read(s1), o.read(s2), o.problem.resolution)
            o.counts["checked"] += len(P) - 1
            ok, _ = o.problem.valid(P[1:])
            return bool(np.all(ok))

    return Constraint, Sampler, Motion


class OMPLPlanner:
    """An OMPL planner on a planning problem (see the module docstring).

    planner: "RRTConnect", "PRM" or "PRMstar"; space: "projected" or "chart"; sampler: "uniform" or "pinvi" (needs
    `model`, a fitted mixture on the problem's chart); seed seeds OMPL's RNG (once per process: OMPL's seed is global)
    and the mixture's draws; batch: mixture draws per refill; tolerance, delta, lam: the projected space's settings;
    step: RRTConnect's range (None: OMPL's default); neighbours: PRM's k; bridge: None or the endpoint bridges'
    settings (module docstring) {"term", "std", "draws" (per endpoint), "candidates" (draws nearest to the endpoint
    tried), "after" (seconds of the plain PRM first), optionally "retreat" (distances)}, used by `solve` when it is
    given the query's `targets`.
    """

    def __init__(self, problem, planner="RRTConnect", space="projected", sampler="uniform", model=None, seed=0,
                 batch=256, tolerance=1e-3, delta=0.05, lam=2.0, step=None, neighbours=10, bridge=None):
        ob, og, ou = require_ompl()
        for name, value, valid in (("planner", planner, PLANNERS), ("space", space, SPACES),
                                   ("sampler", sampler, SAMPLERS)):
            if value not in valid:
                raise ValueError(f"{name} must be one of {', '.join(valid)}, got {value!r}")
        if sampler == "pinvi" and model is None:
            raise ValueError("sampler='pinvi' needs the fitted mixture (model=)")
        if sampler == "uniform" and space == "chart":
            raise ValueError("uniform states (almost) never satisfy the constraints: space='chart' needs sampler='pinvi'")
        if sampler == "pinvi" and planner == "RRTConnect":
            raise ValueError("RRTConnect samples through the state space's own sampler, which OMPL's Python bindings "
                             "do not let pinvi replace: use planner='PRM' (or 'PRMstar') with sampler='pinvi'")
        if space == "projected" and getattr(problem, "constraint", None) is None:
            raise ValueError(f"problem {problem.name!r} has no equality constraint for a projected space")
        if bridge is not None:
            if sampler != "pinvi" or planner == "RRTConnect":
                raise ValueError("endpoint bridges need a PRM with the mixture's samples (sampler='pinvi')")
            missing = {"term", "std", "draws", "candidates", "after"} - set(bridge)
            if missing:
                raise ValueError(f"bridge settings miss {sorted(missing)}")
            names = [t.name for t in problem.target.terms]
            if bridge["term"] not in names:
                raise ValueError(f"bridge term {bridge['term']!r} is not a term of {problem.name} ({names})")
            retreat = bridge.get("retreat", ())
            if not (isinstance(retreat, (tuple, list)) and all(isinstance(v, (int, float)) and v > 0 for v in retreat)):
                raise ValueError(f"bridge retreat must be a sequence of positive distances, got {retreat!r}")
        self.bridge, self._product = (dict(bridge) if bridge is not None else None), None
        self._retreat_target = None
        ou.setLogLevel(ou.LOG_WARN)
        _seed_ompl(ou, seed)
        self.ob, self.og = ob, og
        self.problem, self.planner_name, self.space_name, self.sampler_name = problem, planner, space, sampler
        self.model, self.batch, self.tolerance = model, int(batch), float(tolerance)
        self.rng = np.random.default_rng([int(seed), 7])
        self.counts = {"projections": 0, "functions": 0, "checked": 0, "drawn": 0}
        self.buffer = np.zeros((0, problem.dim))
        Constraint, Sampler, Motion = _classes(ob)
        D = problem.dim
        ambient = ob.RealVectorStateSpace(D)
        bounds = ob.RealVectorBounds(D)
        for i in range(D):
            bounds.setLow(i, float(problem.lower[i]))
            bounds.setHigh(i, float(problem.upper[i]))
        ambient.setBounds(bounds)
        if space == "projected":
            self.constraint = Constraint(self)
            self.space = ob.ProjectedStateSpace(ambient, self.constraint)
            self.space.setDelta(float(delta))
            self.space.setLambda(float(lam))
            self.si = ob.ConstrainedSpaceInformation(self.space)
        else:
            self.constraint = None
            self.space = ambient
            self.si = ob.SpaceInformation(ambient)
        self.si.setStateValidityChecker(lambda s: self.valid_one(self.read(s)))
        if space == "projected":
            self.motion = Motion(self.si, self, ob.ConstrainedMotionValidator(self.si))
        else:
            self.motion = Motion(self.si, self)
        self.si.setMotionValidator(self.motion)
        self._samplers = []
        if sampler == "pinvi":
            self.si.setValidStateSamplerAllocator(self._allocate)
        self.si.setup()
        self.setup = og.SimpleSetup(self.si)
        if planner == "RRTConnect":
            self.planner = og.RRTConnect(self.si)
            if step is not None:
                self.planner.setRange(float(step))
        else:
            self.planner = og.PRM(self.si) if planner == "PRM" else og.PRMstar(self.si)
            if planner == "PRM":
                self.planner.setMaxNearestNeighbors(int(neighbours))
        self.setup.setPlanner(self.planner)
        self.grown = {"seconds": 0.0, "milestones": 0, "projections": 0, "checked": 0, "drawn": 0}
        self.settings = None                                   # the problem's query settings (`for_problem`)

    @classmethod
    def for_problem(cls, problem, model, space=None, seed=0, milestones=None, simplify=None, build_seconds=600.0):
        """OMPL's PRM with pinvi's sampler as the problem plans (`problem.planner`: the space, the roadmap's
        milestones and its share of expansion, the endpoint bridges, OMPL's simplifier seconds, pinvi's shortcut,
        the query time limit), its roadmap grown (`self.grown`); `plan(query)` then answers a query with those
        settings. space, milestones, simplify override the problem's for a study; build_seconds caps the build."""
        own = problem.planner
        space = own.get("space", "chart") if space is None else space
        planner = cls(problem, "PRM", space, "pinvi", model=model, seed=seed, bridge=own.get("bridge"))
        n = milestones or own["chart_milestones" if space == "chart" else "projected_milestones"]
        planner.grow(milestones=n, seconds=build_seconds, expand=own.get("expand", 0.0))
        planner.settings = dict(seconds=float(own.get("seconds", 10.0)),
                                simplify=float(own.get("simplify", 0.0) if simplify is None else simplify),
                                shorten=own.get("shortcut", True))
        return planner

    def plan(self, query, seconds=None):
        """One query of `problem.queries()` (start, goal and, for the bridges, start_target and goal_target) with
        the settings of `for_problem` (seconds: the time limit, default the problem's): a `PlanResult`."""
        s = self.settings
        if s is None:
            raise ValueError("plan() answers with a problem's settings: build the planner with "
                             "OMPLPlanner.for_problem(problem, model)")
        targets = (query["start_target"], query["goal_target"]) if self.bridge is not None else None
        return self.solve(query["start"], query["goal"], seconds=s["seconds"] if seconds is None else seconds,
                          simplify=s["simplify"], shorten=s["shorten"], targets=targets)

    # ------------------------------------------------------------------------------------------ states
    def _allocate(self, si):
        s = _classes(self.ob)[1](si, self)
        self._samplers.append(s)                       # keep the Python side alive
        return s

    def read(self, state):
        return np.array([state[i] for i in range(self.problem.dim)])

    def write(self, state, x):
        if self.space_name == "projected":
            state.copy([float(v) for v in x])
        else:
            for i, v in enumerate(x):
                state[i] = float(v)

    def valid_one(self, x):
        self.counts["checked"] += 1
        return bool(self.problem.valid(x[None])[0][0])

    def _state(self, x):
        s = self.space.allocState()
        self.write(s, np.asarray(x, float))
        return s

    def draw(self, near=None, distance=None):
        """A valid state from the mixture (projected onto the manifold on a projected space); near a state: one of
        the buffered draws within `distance` if any, else a fresh one."""
        for _ in range(20):
            if len(self.buffer) == 0:
                self._refill()
            if len(self.buffer) == 0:
                continue
            if near is not None:
                d = np.linalg.norm(self.buffer - near, axis=1)
                close = np.flatnonzero(d <= distance)
                i = int(close[0]) if len(close) else 0
            else:
                i = 0
            x = self.buffer[i]
            self.buffer = np.delete(self.buffer, i, axis=0)
            return x
        return None

    def _refill(self):
        X = self.model.sample(self.batch, self.rng)
        self.counts["drawn"] += len(X)
        self.buffer = self._valid_draws(X)

    def _valid_rows(self, X):
        """(X, ok): the states X, each projected onto the manifold first on a projected space, and which of them
        projected and are valid (the projected ones counted as checked)."""
        X = np.array(X, dtype=float).reshape(-1, self.problem.dim)          # a copy, projected row by row in place
        ok = np.ones(len(X), bool)
        if self.space_name == "projected":
            ok = np.array([bool(self.constraint.project(x)) for x in X], bool).reshape(-1)
        if ok.any():
            self.counts["checked"] += int(ok.sum())
            ok[ok] = self.problem.valid(X[ok])[0]
        return X, ok

    def _valid_draws(self, X):
        """The draws X that are valid, each projected onto the manifold first on a projected space (counted)."""
        X, ok = self._valid_rows(X)
        return X[ok]

    # ------------------------------------------------------------------------------------------ planning
    def grow(self, seconds=None, milestones=None, expand=0.0):
        """Grow a PRM's roadmap from the sampler before the queries, until `milestones` milestones or `seconds`
        (one of them is needed). expand: the share of the milestones from OMPL's roadmap expansion (random bounce
        walks from the milestones with the fewest connections, in slices alternating with the sampling, as OMPL's
        PRM alternates while it solves: a third of its time there); it fills the gaps between far-apart milestones. Returns (and adds to
        `self.grown`) the time, milestones and counts of the build."""
        if self.planner_name == "RRTConnect":
            raise ValueError("only a PRM has a roadmap to grow")
        if seconds is None and milestones is None:
            raise ValueError("grow needs seconds= or milestones=")
        ob = self.ob
        before = dict(self.counts)
        t0 = time.perf_counter()
        self.setup.setup()
        limit = np.inf if seconds is None else float(seconds)
        target = np.inf if milestones is None else int(milestones)
        cond = ob.PlannerTerminationCondition(
            lambda: time.perf_counter() - t0 > limit or self.planner.milestoneCount() >= target)
        if not 0.0 <= float(expand) < 1.0:
            raise ValueError(f"expand must be in [0, 1), got {expand!r}")
        # slices counted in milestones and checks, not seconds, so that the same seed builds the same roadmap: 20
        # from the sampler, then as many from the expansion as makes its share `expand` (or, where its walks find
        # few valid states, at most 2000 checked states per milestone it was to add)
        grown = round(20 * expand / (1.0 - expand)) if expand > 0 else 0
        while not cond():
            if grown:
                stop = min(self.planner.milestoneCount() + 20, target)
                self.planner.growRoadmapPtc(ob.PlannerTerminationCondition(
                    lambda: cond() or self.planner.milestoneCount() >= stop))
                stop, checks = min(self.planner.milestoneCount() + grown, target), self.counts["checked"] + 2000 * grown
                self.planner.expandRoadmapPtc(ob.PlannerTerminationCondition(
                    lambda: cond() or self.planner.milestoneCount() >= stop or self.counts["checked"] >= checks))
            else:
                self.planner.growRoadmapPtc(cond)
        out = {"seconds": time.perf_counter() - t0, "milestones": self.planner.milestoneCount(),
               **{k: self.counts[k] - before[k] for k in ("projections", "checked", "drawn")}}
        for k, v in out.items():
            self.grown[k] = v if k == "milestones" else self.grown[k] + v
        return out

    def _query(self, start, goal, seconds):
        if self.planner_name == "RRTConnect":
            self.setup.clear()
        else:
            self.planner.clearQuery()
            self.setup.getProblemDefinition().clearSolutionPaths()
        self.setup.setStartAndGoalStates(self._state(start), self._state(goal))
        return self.setup.solve(float(seconds))

    def _segment(self, a, b):
        """The states of the motion a → b as the motion validator checks it (the geodesic on a projected space)."""
        if self.space_name != "projected":
            return np.stack([a, b])
        seg = self.og.PathGeometric(self.si, self._state(a), self._state(b))
        seg.interpolate()
        return np.array([self.read(s) for s in seg.getStates()])

    def _dense(self, P, ends, either):
        """The path through the solution's states P (and the bridges `ends`, in their checked directions) at the
        problem's resolution: each motion as the validator checks it (the geodesic on a projected space). With
        `either`, a roadmap edge whose geodesic is invalid is taken as the reversed geodesic of the other direction
        when that one is valid (OMPL's PRM checks a roadmap edge in one direction and may use it in the other)."""
        res = self.problem.resolution
        pieces = []
        def valid(S):
            D = densify(S, res)
            self.counts["checked"] += len(D)
            return bool(np.all(self.problem.valid(D)[0]))

        for a, b in zip(P[:-1], P[1:]):
            S = self._segment(a, b)
            if either and not valid(S):
                R = self._segment(b, a)[::-1]
                if valid(R):
                    S = R
            pieces.append(S[:-1])
        states = np.concatenate(pieces + [P[-1:]])
        if ends is not None:                                   # bridge + roadmap path + bridge (checked directions)
            head = [self._segment(a, b)[:-1] for a, b in zip(ends[0][:-1], ends[0][1:])]
            tail = [self._segment(a, b)[::-1][1:] for a, b in zip(ends[1][:-1], ends[1][1:])][::-1]
            states = np.concatenate(head + [states] + tail)
        return densify(states, res)

    def milestones(self, largest=True):
        """The roadmap's milestones, (M, dim): those of its largest connected component (largest=True: where a
        query's endpoints should join it, since the roadmap also keeps the endpoints of earlier queries and the small
        components their failed attempts grew), else every milestone with an edge."""
        data = self.ob.PlannerData(self.si)
        self.planner.getPlannerData(data)
        n = data.numVertices()
        pairs = np.array([(i, j) for i in range(n) for j in data.getEdges(i)], int).reshape(-1, 2)
        if largest and len(pairs):
            A = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
            _, label = connected_components(A, directed=False)
            keep = np.flatnonzero(label == np.bincount(label[pairs[:, 0]]).argmax())
        else:
            keep = np.unique(pairs)
        return np.array([self.read(data.getVertex(int(i)).getState()) for i in keep]).reshape(-1, self.problem.dim)

    def _reach(self, x, V, k):
        """The first of the k milestones nearest to x that a checked motion x → milestone reaches, or None."""
        for i in np.argsort(np.linalg.norm(V - x, axis=1))[:k]:
            if self.motion.checkMotion(self._state(x), self._state(V[i])):
                return V[i]
        return None

    def _retreats(self, x, y):
        """The endpoint's retreats (module docstring), nearest first, as (state, its target y + d): IK solutions from
        x, pulled towards it, with the bridge term at y + d for the offsets d = ±s e_i (s in bridge["retreat"],
        σ = min s / 10), projected onto the manifold on a projected space, valid, and reached from x by a checked
        motion."""
        b = self.bridge
        if self._retreat_target is None:
            t = next(t for t in self.problem.target.terms if t.name == b["term"])
            g = Gaussian(np.zeros(t.transformation.dim), std=min(b["retreat"]) / 10)

            def bind(Y):
                g.mean = Y
            terms = [u for u in self.problem.target.terms if u is not t] + [Term(t.transformation, g, name=t.name)]
            self._retreat_target = Target(self.problem.robot, terms, name=f"{self.problem.name}-retreat",
                                          task_dim=t.transformation.dim, bind=bind)
        m = self._retreat_target.task_dim
        D = np.concatenate([s * np.concatenate([np.eye(m), -np.eye(m)]) for s in b["retreat"]])
        X0 = np.repeat(x[None], len(D), axis=0)
        R = solve_ik(self._retreat_target, X0, y=y[None] + D, max_iters=60, checks=False, prior=(X0, 1.0)).X
        R, ok = self._valid_rows(R)
        order = [i for i in np.argsort(np.linalg.norm(R - x, axis=1)) if ok[i]]
        return [(R[i], y + D[i]) for i in order if self.motion.checkMotion(self._state(x), self._state(R[i]))]

    def _through_draws(self, s, y, V, k, candidates, deadline):
        """(draw, milestone) for a state s: a draw of the product at y that s reaches and that reaches a milestone of V
        (the `candidates` draws nearest to s tried), else None."""
        b = self.bridge
        if self._product is None:
            self._product = LinearisedProduct(self.model, self.problem.target, b["term"], b["std"])
        D = self._valid_draws(self._product.sample(np.repeat(y[None], int(b["draws"]), axis=0), self.rng))
        for j in np.argsort(np.linalg.norm(D - s, axis=1))[:int(candidates)]:
            if time.perf_counter() > deadline:
                return None
            if self.motion.checkMotion(self._state(s), self._state(D[j])):
                v = self._reach(D[j], V, k)
                if v is not None:
                    return D[j], v
        return None

    def _bridge_end(self, x, y, V, deadline):
        """(path [x, ..., milestone], how): x's own nearest reachable milestone ("direct"), else one a retreat of x
        reaches ("retreat"), else one through a draw of the product of the mixture with the task objective at y
        ("product"; module docstring), else through a draw of the product at a retreat's target, from that retreat
        ("retreat+product": the nearest six retreats, a quarter of the candidates each); (None, None) if none is
        found before `deadline`."""
        b, k = self.bridge, self.planner.getMaxNearestNeighbors()
        v = self._reach(x, V, k)
        if v is not None:
            return [x, v], "direct"
        y = np.asarray(y, float).reshape(-1)
        R = self._retreats(x, y) if b.get("retreat") else []
        for r, _ in R:
            if time.perf_counter() > deadline:
                return None, None
            v = self._reach(r, V, k)
            if v is not None:
                return [x, r, v], "retreat"
        hit = self._through_draws(x, y, V, k, b["candidates"], deadline)
        if hit is not None:
            return [x, *hit], "product"
        for r, yr in R[:6]:
            hit = self._through_draws(r, yr, V, k, max(1, int(b["candidates"]) // 4), deadline)
            if hit is not None:
                return [x, r, *hit], "retreat+product"
        return None, None

    def _routes(self):
        """The bridges' routes tried, for a reason."""
        n = self.bridge["draws"]
        if self.bridge.get("retreat"):
            return f"directly, through a retreat, or through {n} product draws (also from its retreats)"
        return f"directly or through {n} product draws"

    def solve(self, start, goal, seconds=10.0, simplify=0.0, shorten=False, targets=None):
        """One query: a `PlanResult` with the densified path (None if OMPL found no exact solution in `seconds`),
        its counts and `info` (status, valid, states of the raw solution, bridged endpoints). simplify: seconds of
        OMPL's path simplifier; shorten: then pinvi's shortcuts over the dense path (`roadmap.shortcut`: straight
        edges in the chart checked at the resolution, no projection; True: one greedy pass, or a dict of its passes
        and random tries), counted in the query's time and checks; targets: the query's task targets (y_start, y_goal) for the endpoint bridges (module docstring;
        needs `bridge=` at construction)."""
        start, goal = (np.asarray(v, float).reshape(-1) for v in (start, goal))
        if targets is not None and self.bridge is None:
            raise ValueError("targets are for the endpoint bridges: construct the planner with bridge=")
        before = dict(self.counts)
        t0 = time.perf_counter()
        first = float(seconds) if targets is None else min(float(seconds), float(self.bridge["after"]))
        status = self._query(start, goal, first)
        exact = bool(self.setup.haveExactSolutionPath())
        ends, bridged = None, []
        if not exact and targets is not None:
            deadline = t0 + float(seconds)
            V = self.milestones(largest=True)
            ends, bridged = zip(*[self._bridge_end(x, y, V, deadline) for x, y in ((start, targets[0]),
                                                                                     (goal, targets[1]))])
            ends, bridged = list(ends), list(bridged)
            if time.perf_counter() < deadline:
                if all(e is not None for e in ends):
                    status = self._query(ends[0][-1], ends[1][-1], deadline - time.perf_counter())
                else:                                       # no bridge: the plain PRM for the rest of the time
                    ends = None
                    status = self._query(start, goal, deadline - time.perf_counter())
                exact = bool(self.setup.haveExactSolutionPath())
        path, raw, ok = None, 0, None
        if exact:
            if simplify > 0:
                self.setup.simplifySolution(float(simplify))
            sol = self.og.PathGeometric(self.setup.getSolutionPath())
            raw = sol.getStateCount()
            P = np.array([self.read(s) for s in sol.getStates()])
            path = self._dense(P, ends, either=False)
            ok = self.problem.valid(path)[0]
            if self.space_name == "projected" and not np.all(ok):
                path = self._dense(P, ends, either=True)
                ok = self.problem.valid(path)[0]
            if shorten and np.all(ok):
                path, checked, _ = shortcut(self.problem, path, **({} if shorten is True else dict(shorten)),
                                            rng=self.rng)
                self.counts["checked"] += checked
                ok = None                                      # a new path: re-checked below
        seconds_used = time.perf_counter() - t0
        out = PlanResult(path=path, seconds=seconds_used,
                         reason="" if exact else f"OMPL: {status.asString()} within {seconds:g} s" + "".join(
                             f"; the {w} reaches no milestone, {self._routes()}"
                             for w, b in zip(("start", "goal"), bridged) if b is None),
                         checked=self.counts["checked"] - before["checked"],
                         projections=self.counts["projections"] - before["projections"])
        out.info.update(status=status.asString(), raw_states=raw, drawn=self.counts["drawn"] - before["drawn"],
                        functions=self.counts["functions"] - before["functions"], bridged=bridged)
        if path is not None:
            out.length = path_length(path)
            if ok is None:
                ok = self.problem.valid(path)[0]
            out.info["valid"] = bool(np.all(ok))
            out.info["invalid_states"] = int((~ok).sum())
            if not out.info["valid"]:
                out.reason = f"the returned path has {int((~ok).sum())} invalid states"
        return out


_SEEDED = []


def _seed_ompl(ou, seed):
    """OMPL's global seed can be set once per process, before its first random number generator."""
    if not _SEEDED:
        ou.RNG.setSeed(int(seed) + 1)
        _SEEDED.append(int(seed))
