#!/usr/bin/env python3
"""The paper's Table II on panda7: banana and Gaussian mixtures for K = 1, 10, 100, three seeds each,
evaluated by defensive importance sampling over the joint box (benchmarks.md, panda7).

    python scripts/table2.py                       # the full study into results/table2
    python scripts/table2.py --quick --out tmp     # CI size (K = 1, 10; seed 0; short fits; n = 2^14)
    python scripts/table2.py --components 10 --families banana --seeds 0 1 2
    python scripts/table2.py --dask                # the same table on a Dask LocalCluster (one worker per core)
    python scripts/table2.py --dask --resume       # after an interrupted run: only the fits not done yet

Each fit: `pinvi.solve(make_problem("panda7"), components=K, family=f, seed=s)` — the panda7 recipe: projected
seeding (2K Sobol starts in the joint box, 20 Levenberg–Marquardt steps onto the gripper target, Laplace /
Gauss–Newton covariances; its evaluations counted), plain Adam on the reparameterised −ELBO, steps and samples per
component tested per K (1: 1000 × 100, 10: 2000 × 50, 100: 1000 × 20). Metrics:
`pinvi.evaluation.metrics.defensive_is` over the joint box B with n = 2²⁰ points and IS seeds 0–3 (mean ± std over
the IS seeds): BC, OVL, D½ = −2 log BC and 2(1 − BC) (compared with the paper's D column); −ELBO with
its standard error from 10 000 fresh samples; success rate; per-joint standard deviation of the successful
samples (joint 7, the wrist, barely matters for a position target and should stay wide). The uniform half
of the IS points is the same for every model (it depends only on the IS seed), so log p̃ there is computed
once and reused (a lookup by the points' bytes: identical numbers).

Outputs in --out: fits.csv (one row per fit), table.md (beside the paper's Table II), figure.png (the
paper's fig:pandagmmvsgaussian: three samples solid and 200 transparent, K = 10 and a single Gaussian, two
views, skeletons from Pinocchio joint placements), models/*.npz, sweep.jsonl (each fit's row as it finished:
`--resume` skips the fits it holds; the fits are `pinvi.sweep` tasks, in process by default, `--dask` /
`--scheduler` on Dask, each with its own seed: the same numbers in every mode). Progress on stderr; same seeds → same
numbers.
"""

import argparse
import csv
import hashlib
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from pinvi.sweep import add_arguments, cached, options, sweep

sys.path.insert(0, str(Path(__file__).resolve().parent))

PAPER = {1: {"banana": (0.091, 1.81), "gaussian": (0.085, 1.89)},
         10: {"banana": (0.362, 1.27), "gaussian": (0.225, 1.55)},
         100: {"banana": (0.587, 0.82), "gaussian": (0.505, 0.98)}}
FAMILIES = ("banana", "gaussian")
QUICK_FIT = {1: (150, 50), 10: (150, 20), 100: (100, 5)}          # --quick: K -> (steps, samples) for CI
FULL = dict(seeds=[0, 1, 2], components=[1, 10, 100], is_n=2 ** 20, is_seeds=[0, 1, 2, 3], n_eval=10000)
QUICK = dict(seeds=[0], components=[1, 10], is_n=2 ** 14, is_seeds=[0, 1], n_eval=2000)
JOINTS = [f"joint{i}" for i in range(1, 8)]
COLUMNS = ("family", "components", "seed", "steps", "samples_per_component", "evaluations", "init_evaluations",
           "init_seconds", "fit_seconds", "seconds", "bc", "bc_std", "paper_d", "paper_d_std", "d_half", "ovl",
           "log_zp", "neg_elbo", "neg_elbo_stderr", "entropy", "success") + \
    tuple(f"spread_{j}" for j in JOINTS) + ("stopped",)


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/table2", help="output folder (default: results/table2)")
    ap.add_argument("--quick", action="store_true", help="CI size: K = 1, 10; seed 0; short fits; n = 2^14")
    ap.add_argument("--seeds", type=int, nargs="+", help="fit seeds (default 0 1 2)")
    ap.add_argument("--components", "-K", type=int, nargs="+", help="K values (default 1 10 100)")
    ap.add_argument("--families", nargs="+", choices=FAMILIES, default=list(FAMILIES))
    ap.add_argument("--steps", type=int, help="optimiser steps per fit (default by K: 1000, 2000, 1000)")
    ap.add_argument("--samples", type=int, help="samples per component and step (default by K: 100, 50, 20)")
    ap.add_argument("--is-n", type=int, help="defensive IS points per IS seed (default 2^20)")
    ap.add_argument("--is-seeds", type=int, nargs="+", help="defensive IS seeds (default 0 1 2 3)")
    ap.add_argument("--n-eval", type=int, help="fresh samples for −ELBO, success, spread (default 10000)")
    ap.add_argument("--verbose", action="store_true", help="also the fit loop's own progress lines")
    ap.add_argument("--resume", action="store_true", help="keep the fits already in OUT/sweep.jsonl (an "
                    "interrupted run of the same settings) and run only the others")
    add_arguments(ap)
    return ap


class CachedLogTarget:
    """log p̃ with a lookup table keyed by the bytes of the batch: batches seen while `store` is True are kept
    (the uniform IS points, identical for every model), everything else is computed. Same numbers."""

    def __init__(self, target):
        self.target, self.cache, self.store, self.hits = target, {}, True, 0

    def __call__(self, X):
        X = np.ascontiguousarray(X, dtype=float)
        key = hashlib.blake2b(X.tobytes() + repr(X.shape).encode(), digest_size=20).digest()
        if key in self.cache:
            self.hits += len(X)
            return self.cache[key].copy()
        v = np.asarray(self.target.log_prob(X), dtype=float)
        if self.store:
            self.cache[key] = v.copy()
        return v


def run_one(problem, log_target, family, K, seed, args):
    from pinvi import solve
    from pinvi.evaluation import metrics
    from pinvi.inference.objectives import neg_elbo

    steps, samples = QUICK_FIT.get(K, (100, 5)) if args.quick else (None, None)
    steps = args.steps if args.steps is not None else steps
    samples = args.samples if args.samples is not None else samples
    result = solve(problem, components=K, family=family, seed=seed, steps=steps, samples=samples,
                   progress=args.verbose, evaluate=False)
    q = result.model
    log_target.store = not log_target.cache      # keep the uniform points of the first model's IS runs
    m = metrics.defensive_is_seeds(log_target, q, problem.lower, problem.upper, seeds=args.is_seeds, n=args.is_n,
                                   chunk=16384)
    log_target.store = False
    ne = neg_elbo(q, problem.target, n=args.n_eval, rng=np.random.default_rng(1000 + seed))
    X = q.sample(args.n_eval, rng=np.random.default_rng(2000 + seed))
    ok, _ = problem.success(X)
    sp = metrics.spread(X, ok)["per_coordinate"]
    row = {"family": family, "components": K, "seed": seed, "steps": result.steps,
           "samples_per_component": result.settings["recipe"]["samples"], "evaluations": result.evaluations,
           "init_evaluations": result.start_evaluations, "init_seconds": result.start_seconds,
           "fit_seconds": result.seconds - result.start_seconds, "seconds": result.seconds,
           "bc": m["bc_mean"], "bc_std": m["bc_std"], "paper_d": m["paper_d_mean"], "paper_d_std": m["paper_d_std"],
           "d_half": m["d_half_mean"], "ovl": m["ovl_mean"], "log_zp": m["log_zp_mean"],
           "neg_elbo": ne.value, "neg_elbo_stderr": ne.stderr, "entropy": ne.entropy, "success": float(ok.mean()),
           "stopped": result.stopped or ""}
    row.update({f"spread_{j}": float(s) for j, s in zip(JOINTS, sp)})
    return row, q


def fit_task(task, verbose=False):
    """One sweep task (a dict of settings with its own seed): (row, mixture). The problem and the IS cache are
    built once per process (`pinvi.sweep.cached`); the cache gives identical numbers."""
    import types
    from pinvi.problems import make_problem
    problem = cached(("problem", "panda7"), lambda: make_problem("panda7"))
    log_target = cached(("log_target", "panda7", task["is_n"], tuple(task["is_seeds"])),
                        lambda: CachedLogTarget(problem.target))
    args = types.SimpleNamespace(verbose=verbose, **{k: task[k] for k in ("quick", "steps", "samples", "is_n",
                                                                          "is_seeds", "n_eval")})
    return run_one(problem, log_target, task["family"], task["components"], task["seed"], args)


def summarise(rows):
    cells = {}
    for r in rows:
        cells.setdefault((r["family"], int(r["components"])), []).append(r)
    out = {}
    for key, rs in cells.items():
        bc = [float(r["bc"]) for r in rs]
        c = {"n": len(rs), "bc_mean": float(np.mean(bc)), "bc_std": float(np.std(bc, ddof=1)) if len(bc) > 1 else 0.0,
             "bc_min": min(bc), "bc_median": statistics.median(bc),
             "is_std": float(np.mean([float(r["bc_std"]) for r in rs]))}
        for k in ("paper_d", "ovl", "d_half", "neg_elbo", "success", "seconds", "evaluations") + \
                tuple(f"spread_{j}" for j in JOINTS):
            c[k] = statistics.median(float(r[k]) for r in rs)
        c["max_seconds"] = max(float(r["seconds"]) for r in rs)
        ref = PAPER.get(key[1], {}).get(key[0])
        c["beats"] = None if ref is None else c["bc_min"] > ref[0]
        out[key] = c
    return out


def markdown(rows, args, command, box_std):
    cells = summarise(rows)
    Ks = sorted({k for _, k in cells})
    fams = [f for f in FAMILIES if any(f == fam for fam, _ in cells)]
    seeds = sorted({int(r["seed"]) for r in rows})
    lines = ["# Table II (panda7): Bhattacharyya coefficient and 2(1 − BC), ours beside the paper", "",
             f"Command: `{command}`", "",
             f"Fit seeds {', '.join(map(str, seeds))}. Each fit's BC is the mean over defensive-IS seeds "
             f"{', '.join(map(str, args.is_seeds))} (n = {args.is_n} points each, restricted to the joint box); "
             "the cells give mean ± std over fit seeds, [min], and the mean IS std of one fit. A cell beats the "
             "paper when its *minimum* BC over seeds is higher. D = 2(1 − BC) (the paper's D column), "
             "median over seeds.", "",
             "| K | " + " | ".join(f"{f} BC (ours) | {f} BC (paper) | beats | {f} 2(1−BC) | {f} D (paper)"
                                  for f in fams) + " |",
             "| --- | " + " | ".join("--- | --- | --- | --- | ---" for _ in fams) + " |"]
    for K in Ks:
        parts = []
        for f in fams:
            c = cells.get((f, K))
            if c is None:
                parts.append(" | | | | ")
                continue
            ref = PAPER.get(K, {}).get(f)
            beats = "–" if c["beats"] is None else ("yes" if c["beats"] else "**no**")
            parts.append(f"{c['bc_mean']:.3f} ± {c['bc_std']:.3f} [{c['bc_min']:.3f}] (IS ± {c['is_std']:.3f}) | "
                         f"{ref[0] if ref else '–'} | {beats} | {c['paper_d']:.3f} | {ref[1] if ref else '–'}")
        lines.append(f"| {K} | " + " | ".join(parts) + " |")
    judged = [c["beats"] for c in cells.values() if c["beats"] is not None]
    lines += ["", f"Cells beating the paper: {sum(judged)} of {len(judged)}"
              + (" (all)." if judged and all(judged) else "."), "",
              "Fits (medians over seeds): −ELBO from fresh samples, success rate, seconds (seeding + fit) and "
              "target evaluations (seeding included):", "",
              "| family | K | −ELBO | success | OVL | D½ | seconds (median / max) | evaluations |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for f in fams:
        for K in Ks:
            c = cells.get((f, K))
            if c is not None:
                lines.append(f"| {f} | {K} | {c['neg_elbo']:.3f} | {c['success']:.3f} | {c['ovl']:.3f} | "
                             f"{c['d_half']:.3f} | {c['seconds']:.1f} / {c['max_seconds']:.1f} | "
                             f"{c['evaluations']:.0f} |")
    lines += ["", "Per-joint spread: standard deviation of the successful samples of q (median over seeds); the "
              "last row is a uniform distribution over the joint box. Joint 7 (the wrist) does not move the "
              "TCP position much, so it should stay wide.", "",
              "| family | K | " + " | ".join(JOINTS) + " |",
              "| --- | --- | " + " | ".join("---" for _ in JOINTS) + " |"]
    for f in fams:
        for K in Ks:
            c = cells.get((f, K))
            if c is not None:
                lines.append(f"| {f} | {K} | " + " | ".join(f"{c[f'spread_{j}']:.2f}" for j in JOINTS) + " |")
    lines.append("| uniform | box | " + " | ".join(f"{s:.2f}" for s in box_std) + " |")
    return "\n".join(lines) + "\n"


PANDA_FRAMES = ("panda_hand_tcp",)


def figure(problem, models, path, seed=0):
    """models: {title: mixture}; per model 3 samples solid and 200 transparent, two views."""
    from pinvi.figures import plt, save
    from pinvi.figures import skeleton_segments
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    rng = np.random.default_rng(seed)
    items = [(k, q) for k, q in models.items() if q is not None]
    if not items:
        return False
    segs = {}
    for k, q in items:
        X = q.sample(2000, rng=rng)
        ok, _ = problem.success(X)
        X = X[ok] if ok.sum() >= 203 else X
        segs[k] = skeleton_segments(problem.robot, problem.robot.to_q(X[:203]), PANDA_FRAMES)
    pts = np.concatenate([s.reshape(-1, 3) for s in segs.values()])
    lim = np.stack([pts.min(0) - 0.05, pts.max(0) + 0.05], axis=1)
    target = problem.info["gripper_target"]
    fig = plt.figure(figsize=(4.2 * len(items), 8))
    for c, (k, _) in enumerate(items):
        for r, (elev, azim, name) in enumerate(((20, -60, "perspective"), (0, -90, "side"))):
            ax = fig.add_subplot(2, len(items), r * len(items) + c + 1, projection="3d")
            s = segs[k]
            ax.add_collection3d(Line3DCollection(s[3:].reshape(-1, 2, 3), colors="tab:blue", alpha=0.06,
                                                 linewidths=0.8))
            for i, col in zip(range(min(3, len(s))), ("tab:red", "tab:green", "tab:orange")):
                ax.add_collection3d(Line3DCollection(s[i], colors=col, linewidths=2.2))
            ax.scatter(*target, color="k", marker="x", s=40)
            ax.set_xlim(*lim[0])
            ax.set_ylim(*lim[1])
            ax.set_zlim(*lim[2])
            ax.set_box_aspect(tuple(lim[:, 1] - lim[:, 0]))
            ax.view_init(elev=elev, azim=azim)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_zticks([])
            ax.set_title(f"{k} ({name})", fontsize=9)
    save(fig, path)
    return True


def main(argv=None):
    args = parser().parse_args(argv)
    base = QUICK if args.quick else FULL
    args.seeds = args.seeds if args.seeds is not None else base["seeds"]
    args.components = args.components if args.components is not None else base["components"]
    args.is_n = args.is_n if args.is_n is not None else base["is_n"]
    args.is_seeds = args.is_seeds if args.is_seeds is not None else base["is_seeds"]
    args.n_eval = args.n_eval if args.n_eval is not None else base["n_eval"]
    if any(K < 1 for K in args.components) or (args.steps is not None and args.steps < 0) or \
            (args.samples is not None and args.samples < 1) or args.is_n < 2 or args.n_eval < 10:
        log("table2: error: components, samples must be >= 1, steps >= 0, is-n >= 2, n-eval >= 10")
        return 2
    from pinvi.problems import make_problem

    try:
        where = options(args)
    except ValueError as exc:
        log(f"table2: error: {exc}")
        return 2
    from pinvi.distributions import load

    out = Path(args.out)
    (out / "models").mkdir(parents=True, exist_ok=True)
    command = "python scripts/table2.py " + " ".join(sys.argv[1:] if argv is None else argv)
    problem = make_problem("panda7")
    tasks = [{"family": family, "components": K, "seed": seed, "quick": args.quick, "steps": args.steps,
              "samples": args.samples, "is_n": args.is_n, "is_seeds": list(args.is_seeds), "n_eval": args.n_eval}
             for K in args.components for family in args.families for seed in args.seeds]
    n_fits = len(tasks)
    t_all = time.perf_counter()
    log(f"table2: {n_fits} fits (families {args.families}, K {args.components}, seeds {args.seeds}); defensive "
        f"IS n = {args.is_n}, IS seeds {args.is_seeds} -> {out}")
    store = out / "sweep.jsonl"
    if not args.resume and store.exists():
        store.unlink()

    def model_path(task):
        return out / "models" / f"{task['family']}_K{task['components']}_seed{task['seed']}.npz"

    def record(task, result):
        row, q = result
        q.save(model_path(task), metadata={"problem": "panda7", "seed": task["seed"]})
        K, family = task["components"], task["family"]
        ref = PAPER.get(K, {}).get(family)
        paper = f" (paper {ref[0]:.3f})" if ref else ""
        log(f"{family:8s} K = {K:3d} seed {task['seed']}: BC {row['bc']:.4f} ± {row['bc_std']:.4f}"
            f"{paper}  2(1-BC) {row['paper_d']:.3f}  -ELBO {row['neg_elbo']:.3f}  success "
            f"{row['success']:.3f}  joint7 sd {row['spread_joint7']:.2f}  {row['evaluations']} evals  "
            f"fit {row['seconds']:.1f} s")
        return row

    verbose = args.verbose
    done = sweep(lambda task: fit_task(task, verbose), tasks, store=store, record=record, label="table2",
                 cost=lambda t: t["components"] * (2 if t["family"] == "banana" else 1), **where)
    for task, error in done.failed:
        log(f"table2: the fit {task} failed; its row is missing from the table:\n{error}")
    rows = [r for r in done.records if r is not None]
    if not rows:
        log("table2: error: no fit finished")
        return 1
    with open(out / "fits.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    models = {(t["family"], t["components"]): load(model_path(t)) for t, r in zip(tasks, done.records)
              if r is not None and t["seed"] == args.seeds[0]}
    box_std = (problem.upper - problem.lower) / np.sqrt(12.0)
    (out / "table.md").write_text(markdown(rows, args, command, box_std))
    shown = {}
    K10 = 10 if ("gaussian", 10) in models else max((k for f, k in models if f == "gaussian"), default=None)
    if K10 is not None:
        shown[f"Gaussian mixture, K = {K10}"] = models.get(("gaussian", K10))
    if ("gaussian", 1) in models:
        shown["single Gaussian (K = 1)"] = models[("gaussian", 1)]
    if not shown:
        shown = {f"{f}, K = {k}": q for (f, k), q in models.items()}
    drew = figure(problem, shown, out / "figure.png", seed=args.seeds[0])
    cells = summarise(rows)
    judged = [c["beats"] for c in cells.values() if c["beats"] is not None]
    log(f"table2: done in {time.perf_counter() - t_all:.1f} s ({done.ran} fits run, {done.reused} reused); "
        f"{sum(judged)} of {len(judged)} cells beat the paper; wrote {out / 'fits.csv'}, {out / 'table.md'}"
        + (f", {out / 'figure.png'}" if drew else ""))
    return 1 if done.failed else 0


if __name__ == "__main__":
    sys.exit(main())
