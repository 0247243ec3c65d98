"""pinvi as OMPL's valid-state sampler and OMPL's own constrained planning on planning-panda (a few queries, short
limits): every returned path re-checked by independent code; a missing `ompl` gives a clear message."""

import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from test_roadmap import Recheck, panda, panda_model  # noqa: F401  (the shared fixtures)

from pinvi.planning import ompl as pompl
from pinvi.problems.planning import planning_panda

ROOT = Path(__file__).resolve().parents[1]


def test_missing_ompl_is_a_clear_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "ompl", None)            # import ompl now raises ImportError
    with pytest.raises(pompl.OMPLMissing, match="pip install 'pinvi\\[planning\\]'"):
        pompl.require_ompl()
    with pytest.raises(pompl.OMPLMissing):
        pompl.OMPLPlanner(planning_panda())


def test_script_without_ompl_says_so(monkeypatch, tmp_path, capsys):
    sys.path.insert(0, str(ROOT / "scripts"))
    import planning as script
    monkeypatch.setitem(sys.modules, "ompl", None)
    with pytest.raises(SystemExit) as exc:
        script.main(["--quick", "--studies", "planning", "--methods", "ompl-rrtconnect", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "needs the `ompl` package" in capsys.readouterr().err


ompl = pytest.importorskip("ompl", reason="the optional dependency ompl (pip install 'pinvi[planning]')")


def test_bad_settings(panda, panda_model):
    with pytest.raises(ValueError, match="needs the fitted mixture"):
        pompl.OMPLPlanner(panda, "PRM", "chart", "pinvi")
    with pytest.raises(ValueError, match="RRTConnect samples"):
        pompl.OMPLPlanner(panda, "RRTConnect", "projected", "pinvi", model=panda_model)
    with pytest.raises(ValueError, match="planner must be one of"):
        pompl.OMPLPlanner(panda, "RRT*")
    with pytest.raises(ValueError, match="space='chart' needs sampler='pinvi'"):
        pompl.OMPLPlanner(panda, "PRM", "chart", "uniform")


def test_ompl_constrained_rrtconnect(panda):
    planner = pompl.OMPLPlanner(panda, "RRTConnect", "projected", "uniform", seed=0)
    q = panda.queries()[4]
    r = planner.solve(q["start"], q["goal"], seconds=10)
    assert r.solved and r.info["valid"], r.reason
    assert r.projections > 100                              # OMPL projects every sample and geodesic step
    Recheck(panda).path(r.path, q["start"], q["goal"])


def test_pinvi_sampler_prm_on_the_constraint_set(panda, panda_model):
    planner = pompl.OMPLPlanner(panda, "PRM", "chart", "pinvi", model=panda_model, seed=0)
    grown = planner.grow(milestones=150, seconds=60)
    assert grown["milestones"] >= 150 and grown["drawn"] > 0 and grown["projections"] == 0
    rc = Recheck(panda)
    for q in panda.queries()[:3]:
        r = planner.solve(q["start"], q["goal"], seconds=5)
        assert r.solved and r.info["valid"], r.reason
        assert r.projections == 0
        rc.path(r.path, q["start"], q["goal"])


def test_pinvi_sampler_prm_on_the_projected_space(panda, panda_model):
    planner = pompl.OMPLPlanner(panda, "PRM", "projected", "pinvi", model=panda_model, seed=0)
    grown = planner.grow(milestones=10, seconds=60)
    assert grown["projections"] >= grown["milestones"] - 2          # each drawn state projected (starts excluded)
    q = panda.queries()[5]
    r = planner.solve(q["start"], q["goal"], seconds=10)
    assert r.solved, r.reason
    if r.info["valid"]:
        Recheck(panda).path(r.path, q["start"], q["goal"])
    else:                                        # the direction issue of benchmarks.md: reported, not hidden
        assert "invalid states" in r.reason


def test_script_quick(tmp_path):
    sys.path.insert(0, str(ROOT / "scripts"))
    import planning as script
    assert script.main(["--quick", "--out", str(tmp_path)]) == 0
    import csv
    rows = list(csv.DictReader(open(tmp_path / "planning.csv")))
    assert {r["method"] for r in rows} == {"ompl-rrtconnect", "pinvi-prm-chart", "pinvi-roadmap"}
    for r in rows:
        assert r["valid"] == "2/2", r                     # panda: every method plans both queries validly
    pinvi_rows = [r for r in rows if r["method"].startswith("pinvi")]
    assert all(float(r["median_projections"]) == 0 for r in pinvi_rows)
    per_query = list(csv.DictReader(open(tmp_path / "planning-planning-panda.csv")))
    assert len(per_query) == 6
    graph = list(csv.DictReader(open(tmp_path / "graph.csv")))
    assert graph[0]["problem"] == "line2d" and graph[0]["graph_components"] == "1"
    assert (tmp_path / "graph.png").is_file() and (tmp_path / "planning-planning-panda.png").is_file()


def test_endpoint_bridge_through_product_draws(panda, panda_model, monkeypatch):
    """An endpoint no milestone reaches directly is bridged through a draw of q · N(y | T(x), σ²) (forced here by
    refusing the endpoint's direct connections); the bridged path is re-checked by independent code."""
    bridge = dict(term="workspace", std=0.1, draws=64, candidates=30, after=0.0)
    planner = pompl.OMPLPlanner(panda, "PRM", "chart", "pinvi", model=panda_model, seed=0, bridge=bridge)
    planner.grow(milestones=150, seconds=60)
    q = panda.queries()[2]
    reach = planner._reach
    refused = []

    def no_direct(x, V, k):                          # the endpoints themselves reach no milestone
        if any(np.array_equal(x, e) for e in (q["start"], q["goal"])):
            refused.append(True)
            return None
        return reach(x, V, k)

    monkeypatch.setattr(planner, "_reach", no_direct)
    monkeypatch.setattr(planner, "_query", lambda s, g, t, real=planner._query: real(s, g, t if len(refused) else 0.0))
    targets = (q["start_target"][:2], q["goal_target"][:2])          # the workspace term is the gripper's (x, y)
    r = planner.solve(q["start"], q["goal"], seconds=20, targets=targets)
    assert len(refused) == 2 and r.info["bridged"] == ["product", "product"], r.reason
    assert r.solved and r.info["valid"], r.reason
    Recheck(panda).path(r.path, q["start"], q["goal"])
    with pytest.raises(ValueError, match="bridge="):
        pompl.OMPLPlanner(panda, "PRM", "chart", "pinvi", model=panda_model, seed=0).solve(
            q["start"], q["goal"], targets=targets)
    with pytest.raises(ValueError, match="not a term"):
        pompl.OMPLPlanner(panda, "PRM", "chart", "pinvi", model=panda_model, bridge={**bridge, "term": "nope"})
    with pytest.raises(ValueError, match="PRM with the mixture"):
        pompl.OMPLPlanner(panda, "RRTConnect", "projected", "uniform", bridge=bridge)
    for bad in ((0.05, -0.1), 0.05, ("a",)):
        with pytest.raises(ValueError, match="retreat must be a sequence of positive distances"):
            pompl.OMPLPlanner(panda, "PRM", "chart", "pinvi", model=panda_model, bridge={**bridge, "retreat": bad})


def test_endpoint_bridge_through_a_retreat(panda, panda_model, monkeypatch):
    """An endpoint no milestone reaches directly is bridged through a retreat (an IK solution near it with the
    bridge term moved by a few centimetres) before any product draw: forced by refusing the endpoints' direct
    connections; each retreat state keeps the constraints, sits at its offset and the path is re-checked."""
    bridge = dict(term="workspace", std=0.1, draws=64, candidates=30, after=0.0, retreat=(0.03, 0.06))
    planner = pompl.OMPLPlanner(panda, "PRM", "chart", "pinvi", model=panda_model, seed=0, bridge=bridge)
    planner.grow(milestones=150, seconds=60)
    q = panda.queries()[3]
    reach, retreats = planner._reach, planner._retreats
    seen = []

    def no_direct(x, V, k):
        if any(np.array_equal(x, e) for e in (q["start"], q["goal"])):
            return None
        return reach(x, V, k)

    def recorded(x, y):
        R = retreats(x, y)
        seen.append((x, y, R))
        return R

    monkeypatch.setattr(planner, "_reach", no_direct)
    monkeypatch.setattr(planner, "_retreats", recorded)
    monkeypatch.setattr(planner, "_query", lambda s, g, t, real=planner._query: real(s, g, t if len(seen) else 0.0))
    targets = (q["start_target"][:2], q["goal_target"][:2])
    r = planner.solve(q["start"], q["goal"], seconds=20, targets=targets)
    assert r.info["bridged"] == ["retreat", "retreat"], r.reason
    assert r.solved and r.info["valid"], r.reason
    rc = Recheck(panda)
    rc.path(r.path, q["start"], q["goal"])
    tcp = panda.robot.frame_id("panda_hand_tcp")
    for x, y, pairs in seen:
        assert len(pairs) > 0
        R, Y = np.array([r for r, _ in pairs]), np.array([t for _, t in pairs])
        assert rc.states(R).all()
        data = panda.robot.model.createData()
        for v, t in zip(R, Y):                               # the gripper moved by one of the offsets ±s e_i
            pin.framesForwardKinematics(panda.robot.model, data, panda.robot.to_q(v[None])[0])
            shift = np.abs(data.oMf[tcp].translation[:2] - y)
            assert min(abs(shift.max() - s) for s in bridge["retreat"]) < 0.01 and shift.min() < 0.01, shift
            assert np.linalg.norm(data.oMf[tcp].translation[:2] - t) < 0.01         # ... to the target it reports
        d = np.linalg.norm(R - x, axis=1)
        assert np.all(np.diff(d) >= 0)                       # nearest first


def test_endpoint_bridge_through_a_retreat_then_a_product_draw(panda, panda_model, monkeypatch):
    """When neither the endpoint nor its retreats reach a milestone and no product draw at the endpoint's target
    helps (all forced here), a product draw at a retreat's target, from that retreat, bridges it; re-checked."""
    bridge = dict(term="workspace", std=0.1, draws=64, candidates=40, after=0.0, retreat=(0.03, 0.06))
    planner = pompl.OMPLPlanner(panda, "PRM", "chart", "pinvi", model=panda_model, seed=0, bridge=bridge)
    planner.grow(milestones=150, seconds=60)
    q = panda.queries()[3]
    ends, retreat_states, used = [q["start"], q["goal"]], [], []
    real_retreats, real_reach, real_through = planner._retreats, planner._reach, planner._through_draws

    def retreats(x, y):
        R = real_retreats(x, y)
        retreat_states.extend(r for r, _ in R)
        return R

    def reach(x, V, k):
        return None if any(np.array_equal(x, e) for e in ends + retreat_states) else real_reach(x, V, k)

    def through(s, y, V, k, candidates, deadline):
        if any(np.array_equal(s, e) for e in ends):
            return None
        used.append(s)
        return real_through(s, y, V, k, candidates, deadline)

    for name, f in (("_retreats", retreats), ("_reach", reach), ("_through_draws", through)):
        monkeypatch.setattr(planner, name, f)
    r = planner.solve(q["start"], q["goal"], seconds=20, targets=(q["start_target"][:2], q["goal_target"][:2]))
    assert r.info["bridged"] == ["retreat+product", "retreat+product"], r.reason
    assert used and all(any(np.array_equal(u, v) for v in retreat_states) for u in used)
    assert r.solved and r.info["valid"], r.reason
    Recheck(panda).path(r.path, q["start"], q["goal"])


def test_milestones_of_the_largest_component(panda, panda_model):
    """The bridges join the roadmap's largest connected component (found here by a breadth-first search of OMPL's
    planner data): a small build has several components, and `milestones()` returns exactly the largest."""
    planner = pompl.OMPLPlanner(panda, "PRM", "chart", "pinvi", model=panda_model, seed=0)
    planner.grow(milestones=25, seconds=60)
    data = planner.ob.PlannerData(planner.si)
    planner.planner.getPlannerData(data)
    n = data.numVertices()
    nbrs = [set(data.getEdges(i)) for i in range(n)]
    for i in range(n):
        for j in list(nbrs[i]):
            nbrs[j].add(i)
    seen, parts = set(), []
    for i in range(n):
        if i in seen or not nbrs[i]:
            continue
        part, todo = set(), [i]
        while todo:
            v = todo.pop()
            if v not in part:
                part.add(v)
                todo += list(nbrs[v] - part)
        seen |= part
        parts.append(part)
    assert len(parts) > 1, "the small build should leave the roadmap in pieces"
    big = max(parts, key=len)
    expect = np.array([planner.read(data.getVertex(i).getState()) for i in sorted(big)])
    got = planner.milestones()
    assert got.shape == expect.shape and np.allclose(np.sort(got, axis=0), np.sort(expect, axis=0))
    assert len(planner.milestones(largest=False)) == sum(len(p) for p in parts)


def test_grow_with_roadmap_expansion(panda, panda_model):
    """A build that alternates pinvi's samples and OMPL's expansion reaches its milestones and plans valid paths."""
    planner = pompl.OMPLPlanner(panda, "PRM", "chart", "pinvi", model=panda_model, seed=0)
    grown = planner.grow(milestones=150, seconds=60, expand=1 / 3)
    assert grown["milestones"] >= 150 and grown["drawn"] > 0
    q = panda.queries()[1]
    r = planner.solve(q["start"], q["goal"], seconds=5)
    assert r.solved and r.info["valid"], r.reason
    Recheck(panda).path(r.path, q["start"], q["goal"])
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="expand"):
            planner.grow(milestones=160, expand=bad)


def test_for_problem_plans_with_the_problem_s_settings(panda, panda_model):
    """`OMPLPlanner.for_problem` builds the planner the problem asks for (its space, milestones unless overridden,
    time limit, simplifier, shortcut, bridges) and `plan(query)` returns a re-checked path; `plan` on a planner built
    by hand says how to build one."""
    planner = pompl.OMPLPlanner.for_problem(panda, panda_model, seed=0, milestones=150)
    own = panda.planner
    assert planner.space_name == own["space"] and planner.sampler_name == "pinvi" and planner.planner_name == "PRM"
    assert planner.grown["milestones"] >= 150 and planner.bridge == own.get("bridge")
    assert planner.settings == dict(seconds=own["seconds"], simplify=own["simplify"], shorten=own.get("shortcut", True))
    q = panda.queries()[6]
    r = planner.plan(q)
    assert r.solved and r.info["valid"], r.reason
    Recheck(panda).path(r.path, q["start"], q["goal"])
    with pytest.raises(ValueError, match="for_problem"):
        pompl.OMPLPlanner(panda, "PRM", "chart", "pinvi", model=panda_model).plan(q)


@pytest.mark.slow
def test_planning_talos_paths_recheck():
    """planning-talos as a user plans it (the recipe's mixture, `for_problem`, `plan`): a plain query, one whose
    endpoints need the largest component (2) and one whose goal needs a retreat (29); every path re-checked by
    independent code (coal distances, Pinocchio's placements). About 5 minutes."""
    import pinvi
    from pinvi.problems.planning import planning_talos
    problem = planning_talos()
    model = pinvi.solve(problem, seed=0, progress=False, evaluate=False).model
    planner = pompl.OMPLPlanner.for_problem(problem, model, seed=0)
    rc = Recheck(problem)
    for i in (0, 2, 29):
        q = problem.queries()[i]
        r = planner.plan(q)
        assert r.solved and r.info["valid"], (i, r.reason)
        rc.path(r.path, q["start"], q["goal"])
