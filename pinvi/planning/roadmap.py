"""A roadmap from a mixture: nodes are the component means and samples of a fitted mixture, edges are checked along
the interpolated path in the chart at the problem's resolution against its validity checks; a query connects a start
and a goal configuration and returns a path whose every checked point is valid, or says why there is none.

* Interpolation: straight lines in the chart, cut so that no coordinate changes by more than the resolution between
  consecutive checked states (`interpolate`: the largest joint change, base translation in metres counted the same,
  benchmarks.md). With `project=True` (or where the problem asks for it, `problem.project_edges`) every intermediate
  point is projected back onto the problem's constraints by the IK solver (`project_points`, the one place that
  calls it) from the straight-line point at half the resolution, and the edge is valid only if consecutive projected
  points stay within the resolution.
* Edges are checked lazily (Lazy PRM, Bohlin & Kavraki 2000): a query searches the shortest path over the candidate
  edges (k nearest neighbours of every node, L2 lengths in the chart), checks the unchecked edges on it, drops the
  invalid ones and searches again; checked edges are remembered across queries. Finally the node sequence is
  shortened greedily (an edge from a node to the farthest later node it sees, checked the same way).
* `Roadmap.query` returns a `PlanResult`: the dense path (every checked state, consecutive states within the
  resolution), its length in the chart (sum of L2 steps), the counts (states checked, projections) and the reason
  when no path was found.
"""

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from pinvi import ik

__all__ = ["PlanResult", "Roadmap", "interpolate", "path_length", "densify", "project_points", "check_edge", "shortcut"]


@dataclass
class PlanResult:
    """The outcome of one query: `path` (M, D) of checked states or None, `reason` ("" when solved), `length` (chart,
    L2), `seconds`, and counts: `checked` states, `projections` (points projected onto the constraints), `edges`
    checked."""

    path: object = None
    reason: str = ""
    length: float = float("nan")
    seconds: float = 0.0
    checked: int = 0
    projections: int = 0
    edges: int = 0
    info: dict = field(default_factory=dict)

    @property
    def solved(self):
        return self.path is not None


def path_length(path):
    """Length of a polyline in the chart: Σ ‖x_{i+1} − x_i‖₂."""
    P = np.asarray(path, float)
    return float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1))) if len(P) > 1 else 0.0


def interpolate(a, b, resolution):
    """Straight line a → b in the chart, both ends included (bit for bit), no coordinate changing by more than
    `resolution` between consecutive points: (n + 1, D) with n = ⌈max|b − a| / resolution⌉."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(1, int(np.ceil(np.max(np.abs(b - a)) / resolution - 1e-12)))
    P = a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)
    P[-1] = b                       # exactly: a + (b − a) can round past b (an endpoint at a joint limit left the box)
    return P


def densify(path, resolution):
    """A polyline with every segment cut by `interpolate` (the vertices kept)."""
    P = np.asarray(path, float)
    parts = [interpolate(P[i], P[i + 1], resolution)[:-1] for i in range(len(P) - 1)]
    return np.concatenate(parts + [P[-1:]]) if parts else P.copy()


def project_points(problem, X, iters=20):
    """Project chart points onto the problem's constraints with the IK solver (`pinvi.ik.solve_ik` on the problem's
    `constraint_problem`, or the problem itself: damped Gauss–Newton steps with a pull ½ ‖x − x₀‖² towards the point,
    the joint box kept, at most `iters` steps): (X projected, evaluations). The one place the planning package calls
    the IK solver."""
    cp = getattr(problem, "constraint_problem", None) or problem
    X = np.atleast_2d(np.asarray(X, float))
    res = ik.solve_ik(cp, X, max_iters=iters, checks=False, stop="stationary", prior=(X, 1.0))
    return res.X, res.evaluations


def _valid_in_order(problem, X, chunk=8, batch=4):
    """All rows of X valid? Rows are visited in a coarse-to-fine order (every chunk-th first), `batch` at a time (the
    validity is state by state, so a small batch costs little more per state and a failing edge stops early;
    `benchmarks/planning_checks.py`), and the check stops at the first invalid batch: (ok, states checked)."""
    n = len(X)
    order = np.concatenate([np.arange(s, n, chunk) for s in range(chunk)]) if n > chunk else np.arange(n)
    checked = 0
    for i in range(0, n, batch):
        rows = order[i:i + batch]
        ok, _ = problem.valid(X[rows])
        checked += len(rows)
        if not np.all(ok):
            return False, checked
    return True, checked


def check_edge(problem, a, b, project=False, resolution=None):
    """(points (n, D) or None, states checked, projections): the checked states of the edge a → b, None when a state
    is invalid (or, projected, when consecutive projected points are farther apart than the resolution)."""
    res = problem.resolution if resolution is None else resolution
    if not project:
        P = interpolate(a, b, res)
        ok, checked = _valid_in_order(problem, P[1:-1]) if len(P) > 2 else (True, 0)
        return (P if ok else None), checked, 0
    P = interpolate(a, b, 0.5 * res)
    inner, _ = project_points(problem, P[1:-1]) if len(P) > 2 else (np.zeros((0, len(a))), 0)
    P = np.concatenate([P[:1], inner, P[-1:]])
    if np.max(np.abs(np.diff(P, axis=0))) > res:
        return None, 0, len(inner)
    ok, checked = _valid_in_order(problem, P[1:-1]) if len(P) > 2 else (True, 0)
    return (P if ok else None), checked, len(inner)


def _greedy_pass(problem, P, candidates, project):
    """One greedy pass of `shortcut`: (path, states checked, projections)."""
    out, i, checked, projections = [P[:1]], 0, 0, 0
    while i < len(P) - 1:
        js = np.unique(np.linspace(i + 1, len(P) - 1, candidates).round().astype(int))[::-1]
        for j in js:
            if j == i + 1:
                out.append(P[j:j + 1])
                break
            pts, c, pr = check_edge(problem, P[i], P[j], project)
            checked, projections = checked + c, projections + pr
            if pts is not None:
                out.append(pts[1:])
                break
        i = int(j)
    return np.concatenate(out), checked, projections


def shortcut(problem, path, candidates=12, project=False, passes=1, tries=0, rng=None):
    """Shortening of a valid dense path. A greedy pass: from state i, the farthest of `candidates` later states
    (evenly spaced up to the end) that a checked straight edge reaches replaces the stretch in between; up to `passes`
    passes, until one shortens the path by less than 1 %. Then `tries` random shortcuts (OMPL's `shortcutPath`
    idea): two states i < j drawn from `rng` (a seed or Generator), the stretch between them replaced by a checked
    straight edge when that is at least 5 % shorter. Returns (path, states checked, projections); the result's states
    are all checked, consecutive ones within the resolution."""
    P = np.asarray(path, float)
    checked = projections = 0
    for _ in range(int(passes)):
        before = path_length(P)
        P, c, pr = _greedy_pass(problem, P, candidates, project)
        checked, projections = checked + c, projections + pr
        if path_length(P) > 0.99 * before:
            break
    rng = np.random.default_rng(rng)
    for _ in range(int(tries)):
        if len(P) < 3:
            break
        i, j = np.sort(rng.choice(len(P), 2, replace=False))
        if j - i < 2 or np.linalg.norm(P[j] - P[i]) > 0.95 * path_length(P[i:j + 1]):
            continue
        pts, c, pr = check_edge(problem, P[i], P[j], project)
        checked, projections = checked + c, projections + pr
        if pts is not None:
            P = np.concatenate([P[:i], pts, P[j + 1:]])
    return P, checked, projections


class Roadmap:
    """A lazy roadmap on chart points (see the module docstring).

    problem: a planning problem (`valid(X)`, `resolution`, optionally `project_edges`, `constraint_problem`);
    nodes: (M, D) valid chart points; neighbours: candidate edges per node (k nearest, L2);
    max_edge: candidate edges longer than this (L2) are left out (None: no limit).
    """

    def __init__(self, problem, nodes, neighbours=10, max_edge=None, project=None):
        nodes = np.atleast_2d(np.asarray(nodes, float))
        if nodes.ndim != 2 or nodes.shape[1] != problem.dim:
            raise ValueError(f"nodes must have shape (M, {problem.dim}), got {nodes.shape}")
        if not isinstance(neighbours, (int, np.integer)) or neighbours < 1:
            raise ValueError(f"neighbours must be a positive integer, got {neighbours!r}")
        self.problem, self.neighbours, self.max_edge = problem, int(neighbours), max_edge
        self.project = bool(getattr(problem, "project_edges", False) if project is None else project)
        self.nodes = nodes
        self.status = {}                        # (i, j), i < j -> checked points (valid) or None (invalid)
        self.counts = {"checked": 0, "projections": 0, "edges": 0}
        self._candidates()

    # ------------------------------------------------------------------------------------------ building
    @classmethod
    def from_mixture(cls, problem, model, samples=500, seed=0, means=True, **options):
        """Nodes from a fitted mixture: its valid component means and its valid samples (`samples` drawn with
        `seed`); with projection, the points are first projected onto the constraints. The counts of the build are
        in `roadmap.build_counts`."""
        rng = np.random.default_rng(seed)
        X = model.sample(int(samples), rng)
        if means:
            X = np.concatenate([model.means, X])
        project = bool(getattr(problem, "project_edges", False) if options.get("project") is None
                       else options["project"])
        projections = 0
        if project:
            X, _ = project_points(problem, X)
            projections = len(X)
        ok, _ = problem.valid(X)
        if not np.any(ok):
            raise ValueError(f"none of the {len(X)} points drawn from the mixture is valid for {problem.name}")
        road = cls(problem, X[ok], **options)
        road.build_counts = {"drawn": len(X), "valid": int(ok.sum()), "checked": len(X), "projections": projections}
        return road

    def _candidates(self):
        M = len(self.nodes)
        k = min(self.neighbours + 1, M)
        tree = cKDTree(self.nodes)
        d, idx = tree.query(self.nodes, k=k)
        d, idx = np.atleast_2d(d), np.atleast_2d(idx)
        pairs = {}
        for i in range(M):
            for dist, j in zip(d[i, 1:], idx[i, 1:]):
                if j >= M or (self.max_edge is not None and dist > self.max_edge):
                    continue
                pairs[(min(i, int(j)), max(i, int(j)))] = float(dist)
        self.tree, self.candidates = tree, pairs

    def components(self, checked_only=True):
        """(number, labels (M,)) of the connected components over the valid checked edges (or all candidates)."""
        M = len(self.nodes)
        keys = [e for e in self.candidates if not checked_only or self.status.get(e) is not None]
        if not keys:
            return M, np.arange(M)
        i, j = np.array(keys).T
        A = coo_matrix((np.ones(len(keys)), (i, j)), shape=(M, M))
        return connected_components(A, directed=False)

    def check_all(self):
        """Check every candidate edge (not lazily); returns the number of valid edges."""
        for e in self.candidates:
            self._edge(*e)
        return sum(self.status[e] is not None for e in self.candidates)

    # ------------------------------------------------------------------------------------------ edges
    def _edge(self, i, j, nodes=None):
        key = (min(i, j), max(i, j))
        if key not in self.status:
            X = self.nodes if nodes is None else nodes
            pts, checked, proj = check_edge(self.problem, X[key[0]], X[key[1]], self.project)
            self.status[key] = pts
            self.counts["checked"] += checked
            self.counts["projections"] += proj
            self.counts["edges"] += 1
        pts = self.status[key]
        if pts is None:
            return None
        return pts if i < j else pts[::-1]

    # ------------------------------------------------------------------------------------------ queries
    def query(self, start, goal, seconds=30.0, shortcut=True):
        """A path from `start` to `goal` (valid chart points) through the roadmap: a `PlanResult`."""
        t0 = time.perf_counter()
        before = dict(self.counts)
        start, goal = (np.asarray(v, float).reshape(-1) for v in (start, goal))
        for name, v in (("start", start), ("goal", goal)):
            if v.shape != (self.problem.dim,):
                raise ValueError(f"{name} must have shape ({self.problem.dim},), got {v.shape}")
        ok, per = self.problem.valid(np.stack([start, goal]), all_checks=True)
        self.counts["checked"] += 2

        def done(path=None, reason=""):
            out = PlanResult(path=path, reason=reason, seconds=time.perf_counter() - t0,
                             **{k: self.counts[k] - before[k] for k in before})
            if path is not None:
                out.length = path_length(path)
            return out

        for n, name in enumerate(("start", "goal")):
            if not ok[n]:
                failed = [k for k, v in per.items() if not v[n]]
                return done(reason=f"the {name} configuration is invalid ({', '.join(failed)})")
        M = len(self.nodes)
        X = np.concatenate([self.nodes, start[None], goal[None]])
        s, g = M, M + 1
        extra = {}
        for v, node in ((start, s), (goal, g)):
            d, idx = self.tree.query(v, k=min(self.neighbours, M))
            for dist, j in zip(np.atleast_1d(d), np.atleast_1d(idx)):
                extra[(int(j), node)] = float(dist)
        direct = float(np.linalg.norm(goal - start))
        extra[(s, g)] = direct
        local = {}                                         # the query's own edges: start/goal with nodes

        def edge(i, j):
            key = (min(i, j), max(i, j))
            if key[1] < M:
                return self._edge(i, j)
            if key not in local:
                pts, checked, proj = check_edge(self.problem, X[key[0]], X[key[1]], self.project)
                local[key] = pts
                self.counts["checked"] += checked
                self.counts["projections"] += proj
                self.counts["edges"] += 1
            pts = local[key]
            return None if pts is None else (pts if i < j else pts[::-1])

        def invalid(key):
            return (self.status.get(key, 0) is None) if key[1] < M else (local.get(key, 0) is None)

        while True:
            if time.perf_counter() - t0 > seconds:
                return done(reason=f"time limit ({seconds:g} s) reached")
            keys = [e for e in list(self.candidates) + list(extra) if not invalid(e)]
            w = [self.candidates.get(e, extra.get(e)) for e in keys]
            i, j = np.array(keys).T
            A = coo_matrix((np.maximum(w, 1e-12), (i, j)), shape=(M + 2, M + 2)).tocsr()
            dist, pred = dijkstra(A, directed=False, indices=s, return_predecessors=True)
            if not np.isfinite(dist[g]):
                reachable = int(np.isfinite(dist).sum()) - 1
                return done(reason=f"no path in the roadmap: the start reaches {reachable} of {M} nodes and not "
                                   "the goal (the goal's valid edges lead elsewhere)")
            seq = [g]
            while seq[-1] != s:
                seq.append(int(pred[seq[-1]]))
            seq = seq[::-1]
            pieces, good = [], True
            for a, b in zip(seq[:-1], seq[1:]):
                pts = edge(a, b)
                if pts is None:
                    good = False
                    break
                pieces.append(pts)
            if good:
                break
        if shortcut and len(seq) > 2:
            seq, pieces = self._shortcut(seq, pieces, X, local)
        path = np.concatenate([p[:-1] for p in pieces] + [pieces[-1][-1:]])
        result = done(path=path)
        result.info["nodes"] = seq
        return result

    def _shortcut(self, seq, pieces, X, local):
        """Greedy shortening of the node sequence: from each node, the farthest later node it reaches by a valid
        edge (checked like any other, not remembered in the roadmap)."""
        out_seq, out_pieces, i = [seq[0]], [], 0
        while i < len(seq) - 1:
            for j in range(len(seq) - 1, i, -1):
                if j == i + 1:
                    out_pieces.append(pieces[i])
                    break
                pts, checked, proj = check_edge(self.problem, X[seq[i]], X[seq[j]], self.project)
                self.counts["checked"] += checked
                self.counts["projections"] += proj
                self.counts["edges"] += 1
                if pts is not None:
                    out_pieces.append(pts)
                    break
            i = j
            out_seq.append(seq[i])
        return out_seq, out_pieces
