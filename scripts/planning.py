#!/usr/bin/env python3
"""Planning with a mixture (the paper's §Planning): the component-overlap graph, and pinvi as OMPL's sampler.

    python scripts/planning.py                                   # full study into results/planning
    python scripts/planning.py --quick --out tmp                 # CI-sized (planning-panda, 3 queries)
    python scripts/planning.py --studies planning --problems planning-talos --queries 10

Studies:
* graph — line2d (its recipe) and planar4 (a reduced fit: K = 64 split to 256, 300 000 evaluations): the overlap
  graph at normalised overlap ã ≥ threshold (`pinvi.planning.graph`), a figure per problem (components as 2σ
  ellipses — for planar4 along the two principal axes of the means —, edges, colours by graph
  component) and `graph.md`.
* planning — planning-panda and planning-talos (benchmarks.md "planning", the 50 queries of the shared data files):
  the mixture from `pinvi.solve` with the problem's recipe (cached in --out as model-<problem>-seed<seed>.npz), then
  per query and method: solved, valid (every state of the densified path re-checked), seconds, projections,
  states checked, path length in the chart. Methods:
    ompl-rrtconnect   OMPL's own constrained planning: ProjectedStateSpace, uniform states projected, RRTConnect
    ompl-prm          the same with OMPL's PRM (a roadmap per query)
    pinvi-prm-chart   OMPL's PRM on the constraint set itself, pinvi's samples as its valid-state sampler, one
                      roadmap for all queries (grown first; its cost is reported separately and amortised); the
                      path then shortened by pinvi's greedy shortcut (checked straight edges, counted in its time)
    pinvi-prm-proj    OMPL's PRM on the projected space with pinvi's samples (projected), one roadmap for all queries
    pinvi-roadmap     pinvi's lazy roadmap from the mixture (`pinvi.planning.roadmap`)
  The pinvi-prm-* planners are the problem's own (`OMPLPlanner.for_problem`: milestones, the build's share of
  roadmap expansion, the endpoint bridges, OMPL's simplifier and pinvi's shortcut per solution, the time limit, all
  from `PlanningProblem.planner`); --prm-milestones, --proj-milestones, --simplify, --time-limit override them for a
  study.
  Medians count time-outs at the limit (benchmarks.md). Tables planning-<problem>.csv (per query) and
  planning.md (summary beside the anchors), figures planning-<problem>.png.

A missing `ompl` leaves out the OMPL methods with a message (exit code 2 if only OMPL methods were asked for).
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402
from _common import plt  # noqa: E402

METHODS = ("ompl-rrtconnect", "ompl-prm", "pinvi-prm-chart", "pinvi-prm-proj", "pinvi-roadmap")
ANCHORS = {"planning-panda": dict(solved="50/50", time=0.49, projections=23400, length=5.65),
           "planning-talos": dict(solved="45/50", time=4.3, projections=40300, length=9.8)}
FULL = dict(queries=50, problems=["planning-panda", "planning-talos"], studies=["graph", "planning"],
            methods=list(METHODS), milestones=None, proj_milestones=None, simplify=None,   # None: the problem's
            roadmap_samples=1500, fit={})
QUICK = dict(queries=2, problems=["planning-panda"], studies=["graph", "planning"],
             methods=["ompl-rrtconnect", "pinvi-prm-chart", "pinvi-roadmap"],
             milestones={"planning-panda": 200, "planning-talos": 200},
             proj_milestones={"planning-panda": 40, "planning-talos": 40}, simplify=None, roadmap_samples=400,
             fit=dict(components=12, steps=80))
COLUMNS = ["problem", "method", "query", "solved", "valid", "seconds", "projections", "checked", "length", "reason"]


def parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/planning")
    ap.add_argument("--quick", action="store_true", help="CI-sized: planning-panda, 3 queries, small fit")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--studies", nargs="+", choices=["graph", "planning"])
    ap.add_argument("--problems", nargs="+", choices=["planning-panda", "planning-talos"])
    ap.add_argument("--methods", nargs="+", choices=METHODS)
    ap.add_argument("--queries", type=int, help="the first N queries (default 50)")
    ap.add_argument("--time-limit", type=float, help="seconds per query (default 10 panda, 30 talos)")
    ap.add_argument("--prm-milestones", type=int, help="milestones of pinvi-prm-chart's roadmap (every problem)")
    ap.add_argument("--proj-milestones", type=int, help="milestones of pinvi-prm-proj's roadmap (every problem)")
    ap.add_argument("--simplify", type=float, help="seconds of OMPL's simplifier on pinvi-prm-* solutions "
                                                   "(default: the problem's, `PlanningProblem.planner`)")
    return ap


# ------------------------------------------------------------------------------------------ graph study
def ellipse(ax, mean, cov, color, lw=0.8):
    w, V = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, 60)
    pts = mean[:, None] + 2 * (V * np.sqrt(np.maximum(w, 0))) @ np.stack([np.cos(t), np.sin(t)])
    ax.plot(pts[0], pts[1], color=color, lw=lw)


def graph_figure(ax, centres, covs, graph, title):
    cmap = plt.get_cmap("tab10" if graph.n_components <= 10 else "tab20")
    for k, l in graph.edges:
        ax.plot(*np.stack([centres[k], centres[l]]).T, color="0.6", lw=0.5, zorder=1)
    for k in range(len(centres)):
        ellipse(ax, centres[k], covs[k], cmap(graph.labels[k] % cmap.N))
    ax.scatter(*centres.T, c=[cmap(c % cmap.N) for c in graph.labels], s=8, zorder=3)
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal", adjustable="datalim")


def graph_study(out, cfg, seed, rows):
    import pinvi
    from pinvi.planning.graph import overlap_graph
    from pinvi.problems.benchmarks import PLANAR4_GOALS, end_effector

    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    line = pinvi.make_problem("line2d")
    res = C.fit(line, label="graph", seed=seed, **({"steps": 250} if cfg["fit"] else {}))
    m = res.model
    g = overlap_graph(m, threshold=1e-2)
    rows.append({"problem": "line2d", "family": "banana (MC overlaps, n 2000)", **g.summary()})
    graph_figure(axes[0], m.means, m.covariances, g, f"line2d: K {m.n_components}, ã ≥ 0.01: "
                                                      f"{g.n_components} graph component(s)")
    axes[0].set_xlabel("θ1")
    axes[0].set_ylabel("θ2")
    p4 = pinvi.make_problem("planar4")
    overrides = dict(components=16, evaluations=120_000, starts=64) if cfg["fit"] else \
        dict(components=64, evaluations=300_000, starts=256)
    res = C.fit(p4, label="graph", seed=seed, **overrides)
    m = res.model
    g = overlap_graph(m, threshold=1e-3)
    # the 10-D chart seen along the two principal axes of the component means
    _, _, Vt = np.linalg.svd(m.means - m.means.mean(0), full_matrices=False)
    V = Vt[:2]
    E = (m.means - m.means.mean(0)) @ V.T
    covs = V @ m.covariances @ V.T
    K = m.n_components
    X = m.reparameterize(np.random.default_rng(seed).standard_normal((K, 200, 10)))
    Ee = end_effector(X.reshape(-1, 10)).reshape(K, 200, 2)
    d = np.linalg.norm(Ee[:, :, None] - PLANAR4_GOALS[None, None], axis=3)
    near, which = d.min(2) < 0.1, d.argmin(2)
    goal = np.array([np.bincount(which[k][near[k]], minlength=4).argmax() if near[k].mean() > 0.5 else -1
                     for k in range(K)])
    bad = sum(goal[k] >= 0 and goal[l] >= 0 and goal[k] != goal[l] for k, l in g.edges)
    rows.append({"problem": "planar4", "family": "gaussian (closed form)", **g.summary(), "cross_goal_edges": bad,
                 "goals_reached": len(set(goal[goal >= 0]))})
    graph_figure(axes[1], E, covs, g, f"planar4: K {K}, ã ≥ 0.001: {g.n_components} graph components, "
                                      f"{bad} edges across goals")
    axes[1].set_xlabel("principal axis 1 of the means (chart)")
    axes[1].set_ylabel("principal axis 2")
    C.save_figure(fig, out / "graph.png")


# ------------------------------------------------------------------------------------------ planning study
def mixture(problem, out, seed, cfg):
    import pinvi
    path = out / f"model-{problem.name}-seed{seed}{'-quick' if cfg['fit'] else ''}.npz"
    if path.is_file():
        C.log(f"[{problem.name}] mixture from {path}")
        return pinvi.load(path)
    res = C.fit(problem, label=problem.name, seed=seed, **cfg["fit"])
    res.model.save(path, metadata={"problem": problem.name, "seed": seed})
    return res.model


def run_method(method, problem, model, queries, limit, cfg, seed):
    """(per-query rows, build info) of one method."""
    from pinvi.planning.roadmap import Roadmap
    build = {}
    rows = []
    if method == "pinvi-roadmap":
        t0 = time.perf_counter()
        road = Roadmap.from_mixture(problem, model, samples=cfg["roadmap_samples"], seed=seed)
        build = {"seconds": time.perf_counter() - t0, "nodes": len(road.nodes), "projections": 0}
        solve = lambda q: road.query(q["start"], q["goal"], seconds=limit)  # noqa: E731
    else:
        from pinvi.planning.ompl import OMPLPlanner
        if method.startswith("pinvi-prm-"):                    # the problem's own settings (PlanningProblem.planner)
            space = {"pinvi-prm-chart": "chart", "pinvi-prm-proj": "projected"}[method]
            n = (cfg["milestones" if space == "chart" else "proj_milestones"] or {}).get(problem.name)
            planner = OMPLPlanner.for_problem(problem, model, space=space, seed=seed, milestones=n,
                                              simplify=(cfg["simplify"] or {}).get(problem.name))
            build = dict(planner.grown)
            solve = lambda q: planner.plan(q, seconds=limit)  # noqa: E731
        else:                                                   # OMPL's own constrained planning
            kind = {"ompl-rrtconnect": "RRTConnect", "ompl-prm": "PRM"}[method]
            planner = OMPLPlanner(problem, kind, "projected", "uniform", seed=seed)

            def solve(q):
                if kind == "PRM":
                    planner.planner.clear()                      # a roadmap per query
                return planner.solve(q["start"], q["goal"], seconds=limit)
    for q in queries:
        r = solve(q)
        valid = bool(r.solved and r.info.get("valid", True))
        rows.append({"problem": problem.name, "method": method, "query": q["query"], "solved": r.solved,
                     "valid": valid, "seconds": r.seconds, "projections": r.projections, "checked": r.checked,
                     "length": r.length, "reason": r.reason, "path": r.path})
        C.log(f"[{problem.name}] {method} query {q['query']}: {'valid' if valid else r.reason or 'invalid'} "
              f"{r.seconds:.2f} s, {r.projections} projections, length {r.length:.2f}")
    return rows, build


def summarise(rows, build, limit, n_queries):
    t = np.array([r["seconds"] if r["valid"] else max(r["seconds"], limit) for r in rows])
    proj = np.array([r["projections"] for r in rows], float)
    lengths = np.array([r["length"] for r in rows if r["valid"]])
    amort = build.get("seconds", 0.0) / max(n_queries, 1)
    amort_p = build.get("projections", 0) / max(n_queries, 1)
    return {"solved": f"{sum(r['solved'] for r in rows)}/{len(rows)}", "valid": f"{sum(r['valid'] for r in rows)}/{len(rows)}",
            "median_s": float(np.median(t)), "p90_s": float(np.percentile(t, 90)),
            "median_projections": float(np.median(proj)), "median_length": float(np.median(lengths)) if len(lengths) else float("nan"),
            "build_s": build.get("seconds", 0.0), "build_projections": build.get("projections", 0),
            "amortised_median_s": float(np.median(t)) + amort, "amortised_projections": float(np.median(proj)) + amort_p}


def recheck(problem, path):
    """Every state valid and consecutive states within the resolution (what the summary's "valid" reports)."""
    ok, _ = problem.valid(path)
    steps = np.max(np.abs(np.diff(path, axis=0)), axis=1) if len(path) > 1 else np.zeros(0)
    return bool(np.all(ok) and np.all(steps <= problem.resolution + 1e-9))


def planning_study(out, cfg, seed, limit_override, summary_rows):
    from pinvi.planning.ompl import OMPLMissing, require_ompl
    from pinvi.problems.planning import PLANNING
    methods = list(cfg["methods"])
    try:
        require_ompl()
    except OMPLMissing as exc:
        dropped = [m for m in methods if m != "pinvi-roadmap"]
        if dropped:
            C.log(f"{exc}\n  leaving out: {', '.join(dropped)}")
        methods = [m for m in methods if m == "pinvi-roadmap"]
        if not methods:
            raise SystemExit(2)
    for name in cfg["problems"]:
        problem = PLANNING[name]()
        queries = problem.queries()[:cfg["queries"]]
        limit = limit_override or problem.planner["seconds"]
        model = mixture(problem, out, seed, cfg)
        rows = []
        for method in methods:
            r, build = run_method(method, problem, model, queries, limit, cfg, seed)
            for row in r:
                if row["valid"]:
                    row["valid"] = recheck(problem, row["path"])
            rows += r
            summary_rows.append({"problem": name, "method": method, **summarise(r, build, limit, len(queries)),
                                 "limit_s": limit})
        C.write_csv(out / f"planning-{name}.csv", rows, COLUMNS)
        figure(out / f"planning-{name}.png", name, rows, methods, limit)


def figure(path, name, rows, methods, limit):
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.8))
    by = {m: [r for r in rows if r["method"] == m] for m in methods}
    axes[0].bar(range(len(methods)), [np.mean([r["valid"] for r in by[m]]) for m in methods], color="C0")
    axes[0].set_ylabel("valid paths (share of queries)")
    for ax, key, label in ((axes[1], "seconds", "planning time (s)"), (axes[2], "projections", "projection calls"),
                           (axes[3], "length", "path length (chart)")):
        data = [[(r[key] if key != "seconds" or r["valid"] else limit) for r in by[m]
                 if key != "length" or r["valid"]] or [np.nan] for m in methods]
        ax.boxplot(data)
        ax.set_ylabel(label)
        if key in ("seconds", "projections"):
            ax.set_yscale("symlog", linthresh=1.0 if key == "seconds" else 10.0)
        anchor = ANCHORS[name].get({"seconds": "time"}.get(key, key))
        if anchor:
            ax.axhline(anchor, color="r", lw=0.8, ls="--", label="anchor (benchmarks.md)")
            ax.legend(fontsize=7)
    for ax in axes:
        ax.set_xticks(range(1, len(methods) + 1) if ax is not axes[0] else range(len(methods)))
        ax.set_xticklabels(methods, rotation=30, ha="right", fontsize=7)
    fig.suptitle(f"{name}: {len(by[methods[0]])} queries", fontsize=10)
    C.save_figure(fig, path)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser().parse_args(argv)
    cfg = C.settings(args, QUICK, FULL)
    names = ("planning-panda", "planning-talos")
    if args.prm_milestones:
        cfg["milestones"] = {k: args.prm_milestones for k in names}
    if args.proj_milestones:
        cfg["proj_milestones"] = {k: args.proj_milestones for k in names}
    if args.simplify is not None:
        cfg["simplify"] = {k: args.simplify for k in names}
    out = C.out_dir(args.out)
    t0 = time.perf_counter()
    graph_rows, summary_rows = [], []
    if "graph" in cfg["studies"]:
        graph_study(out, cfg, args.seed, graph_rows)
        C.write_table(out, "graph", graph_rows, ["problem", "family", "components", "edges", "threshold",
                                                  "graph_components", "largest_mass", "cross_goal_edges",
                                                  "goals_reached"],
                      "Overlap graphs (normalised overlap ã = a_kl / √(a_kk a_ll) ≥ threshold)",
                      notes=[f"command: {C.command_line('planning.py', argv)}"])
    if "planning" in cfg["studies"]:
        planning_study(out, cfg, args.seed, args.time_limit, summary_rows)
        notes = [f"command: {C.command_line('planning.py', argv)}",
                 "valid: every state of the path densified to the resolution passes the problem's checks (re-checked)",
                 "median_s counts time-outs and invalid paths at the limit; build_*: the roadmap grown once before the "
                 "queries (pinvi-prm-*: OMPL's PRM from pinvi's sampler; pinvi-roadmap: the mixture's nodes), "
                 "amortised_*: the median plus the build divided by the number of queries",
                 "anchors (benchmarks.md, OMPL RRTConnect): " + "; ".join(
                     f"{k} {v['solved']}, {v['time']} s, {v['projections']} projections, length {v['length']}"
                     for k, v in ANCHORS.items())]
        C.write_table(out, "planning", summary_rows,
                      ["problem", "method", "solved", "valid", "median_s", "p90_s", "median_projections",
                       "median_length", "build_s", "build_projections", "amortised_median_s",
                       "amortised_projections", "limit_s"], "Planning over the benchmark queries", notes=notes)
    (out / "run.json").write_text(json.dumps({"argv": argv, "seconds": time.perf_counter() - t0}, indent=1) + "\n")
    C.log(f"done in {time.perf_counter() - t0:.0f} s -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
