#!/usr/bin/env python3
"""The paper's Table I on line2d: banana and Gaussian mixtures for K = 1, 5, 10, 15, 20, five seeds each.

    python scripts/table1.py                       # the full study into results/table1
    python scripts/table1.py --quick --out tmp     # a CI-sized subset (K = 1, 5; one seed; few steps)
    python scripts/table1.py --components 20 --families banana --seeds 0 1 --steps 2000
    python scripts/table1.py --dask                # the same table on a Dask LocalCluster (one worker per core)
    python scripts/table1.py --scheduler tcp://HOST:8786   # ... on an existing Dask cluster
    python scripts/table1.py --dask --resume       # after an interrupted run: only the fits not done yet

Each fit: `pinvi.solve(make_problem("line2d"), components=K, family=f, seed=s)` — the problem's recipe (EM start
on p̃ at 2¹⁶ Sobol points, whose evaluations are counted; plain Adam, S = 100, 500 steps), `--steps` / `--samples`
override it — then the metrics of /work/shared/benchmarks.md (line2d): BC, OVL, D½ = −2 log BC and the
paper-style 2(1 − BC) on the 512 × 512 grid of cell midpoints of [−π, π]², and the −ELBO with its standard error
from 10 000 fresh samples (`result.metrics`). Seconds are start + fit (not the metrics).

Output folder: fits.csv (one row per fit), table.md (medians over seeds beside the paper's figures),
figure.png (p̃ with iso-lines and q for banana and Gaussian mixtures at the same K), models/*.npz, sweep.jsonl
(each fit's row as it finished: `--resume` skips the fits it holds). The fits are independent tasks of
`pinvi.sweep` (in process by default, `--dask` / `--scheduler` on Dask); each carries its own seed, so every
mode gives the same numbers. Progress lines go to stderr. The same arguments give the same numbers (seeds fix all
randomness).
"""

import argparse
import csv
import os
import statistics
import sys
import time
from pathlib import Path

# one BLAS thread: the arrays are small (2-D, K ≤ 20) and extra threads only fight over a shared machine
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from pinvi.sweep import add_arguments, cached, options, sweep  # noqa: E402

# the paper's Table I: K -> family -> (BC, OVL, D)
PAPER = {
    1: {"banana": (0.452, 0.211, 1.096), "gaussian": (0.313, 0.110, 1.374)},
    5: {"banana": (0.793, 0.561, 0.414), "gaussian": (0.680, 0.439, 0.640)},
    10: {"banana": (0.963, 0.826, 0.073), "gaussian": (0.927, 0.738, 0.146)},
    15: {"banana": (0.977, 0.854, 0.046), "gaussian": (0.948, 0.783, 0.104)},
    20: {"banana": (0.995, 0.936, 0.009), "gaussian": (0.989, 0.895, 0.022)},
}
FAMILIES = ("banana", "gaussian")
COLUMNS = ("family", "components", "seed", "steps", "samples_per_component", "evaluations", "init_evaluations",
           "seconds", "bc", "ovl", "d_half", "paper_d", "neg_elbo", "neg_elbo_stderr", "entropy", "stopped")

FULL = dict(seeds=[0, 1, 2, 3, 4], components=[1, 5, 10, 15, 20], steps=None, samples=None)
QUICK = dict(seeds=[0], components=[1, 5], steps=150, samples=50)


def parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/table1", help="output folder (default: results/table1)")
    ap.add_argument("--quick", action="store_true", help="CI subset: K = 1, 5, seed 0, 150 steps, S = 50")
    ap.add_argument("--seeds", type=int, nargs="+", help="seeds (default 0 1 2 3 4)")
    ap.add_argument("--components", "-K", type=int, nargs="+", help="K values (default 1 5 10 15 20)")
    ap.add_argument("--families", nargs="+", choices=FAMILIES, default=list(FAMILIES))
    ap.add_argument("--steps", type=int, help="optimiser steps per fit (default: the recipe's 500; quick 150)")
    ap.add_argument("--samples", type=int, help="samples per component and step (default: the recipe's 100; "
                    "quick 50)")
    ap.add_argument("--figure-components", type=int, nargs="+", default=[5, 20],
                    help="K values shown in the figure (those that were fitted; default 5 20)")
    ap.add_argument("--verbose", action="store_true", help="also the fit loop's own progress lines")
    ap.add_argument("--resume", action="store_true", help="keep the fits already in OUT/sweep.jsonl (an "
                    "interrupted run of the same settings) and run only the others")
    add_arguments(ap)
    return ap


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def run_one(problem, family, K, seed, args):
    """One fit (the problem's recipe) and its metrics: (row dict, fitted mixture)."""
    from pinvi import solve

    r = solve(problem, components=K, family=family, seed=seed, steps=args.steps, samples=args.samples,
              progress=args.verbose)
    return _row(r, family, K, seed), r.model


def fit_task(task, verbose=False):
    """One sweep task (a dict of settings with its own seed): (row, mixture). The problem is built once per
    process (`pinvi.sweep.cached`)."""
    import types
    from pinvi.problems import make_problem
    problem = cached(("problem", "line2d"), lambda: make_problem("line2d"))
    args = types.SimpleNamespace(steps=task["steps"], samples=task["samples"], verbose=verbose)
    return run_one(problem, task["family"], task["components"], task["seed"], args)


def _row(r, family, K, seed):
    m = r.metrics
    return {"family": family, "components": K, "seed": seed, "steps": r.steps,
           "samples_per_component": r.settings["recipe"]["samples"], "evaluations": r.evaluations,
           "init_evaluations": r.start_evaluations, "seconds": r.seconds, "bc": m["bc"], "ovl": m["ovl"],
           "d_half": m["d_half"], "paper_d": m["paper_d"], "neg_elbo": m["neg_elbo"],
           "neg_elbo_stderr": m["neg_elbo_stderr"], "entropy": m["entropy"], "stopped": r.stopped or ""}


def summarise(rows):
    """{(family, K): dict of medians (bc, ovl, d_half, paper_d, seconds) and max seconds, n seeds}."""
    cells = {}
    for r in rows:
        cells.setdefault((r["family"], r["components"]), []).append(r)
    out = {}
    for key, rs in cells.items():
        med = {k: statistics.median(float(r[k]) for r in rs)
               for k in ("bc", "ovl", "d_half", "paper_d", "seconds", "neg_elbo", "evaluations")}
        med["max_seconds"] = max(float(r["seconds"]) for r in rs)
        med["n"] = len(rs)
        K = key[1]
        if K in PAPER:
            pbc, povl, _ = PAPER[K][key[0]]
            med["beats"] = med["bc"] > pbc and med["ovl"] > povl
        else:
            med["beats"] = None
        out[key] = med
    return out


def markdown(rows, args, command):
    cells = summarise(rows)
    Ks = sorted({k for _, k in cells})
    fams = [f for f in FAMILIES if any(f == fam for fam, _ in cells)]
    seeds = sorted({int(r["seed"]) for r in rows})
    lines = [
        "# Table I (line2d): BC / OVL / D, ours (median over seeds) beside the paper",
        "",
        f"Command: `{command}`",
        "",
        f"Seeds {', '.join(map(str, seeds))}; the line2d recipe (`pinvi.solve`: EM start, plain Adam), "
        f"{rows[0]['steps']} steps, {rows[0]['samples_per_component']} samples per component and step. Metrics on "
        "the 512 × 512 grid of cell midpoints of "
        "[−π, π]² (benchmarks.md). D = 2(1 − BC) as the paper's column; D½ = −2 log BC is also given. "
        "A cell beats the paper when its median BC and median OVL are both higher.",
        "",
        "| K | " + " | ".join(f"{f} (ours) | {f} (paper) | {f} beats | {f} D½" for f in fams) + " |",
        "| --- | " + " | ".join("--- | --- | --- | ---" for _ in fams) + " |",
    ]
    for K in Ks:
        parts = []
        for f in fams:
            c = cells.get((f, K))
            if c is None:
                parts.append(" | | | ")
                continue
            ours = f"{c['bc']:.4f} / {c['ovl']:.4f} / {c['paper_d']:.4f}"
            paper = " / ".join(f"{v:.3f}" for v in PAPER[K][f]) if K in PAPER else "–"
            beats = "–" if c["beats"] is None else ("yes" if c["beats"] else "**no**")
            parts.append(f"{ours} | {paper} | {beats} | {c['d_half']:.4f}")
        lines.append(f"| {K} | " + " | ".join(parts) + " |")
    judged = [c["beats"] for c in cells.values() if c["beats"] is not None]
    lines += ["", f"Cells beating the paper: {sum(judged)} of {len(judged)}"
              + (" (all)." if judged and all(judged) else "."), "",
              "Seconds per fit (initialisation + fit, median / max over seeds), −ELBO (median) and target "
              "evaluations (median, initialisation included):", "",
              "| K | " + " | ".join(f"{f} s (median / max) | {f} −ELBO | {f} evaluations" for f in fams) + " |",
              "| --- | " + " | ".join("--- | --- | ---" for _ in fams) + " |"]
    for K in Ks:
        parts = []
        for f in fams:
            c = cells.get((f, K))
            parts.append(" | | " if c is None else
                         f"{c['seconds']:.1f} / {c['max_seconds']:.1f} | {c['neg_elbo']:.4f} | {c['evaluations']:.0f}")
        lines.append(f"| {K} | " + " | ".join(parts) + " |")
    return "\n".join(lines) + "\n"


def figure(problem, models, Ks, path, seed):
    """p̃ with iso-lines, and q banana / Gaussian for each K in Ks (one row per K)."""
    from pinvi.figures import density_panel, plt, save

    Ks = [K for K in Ks if any((f, K) in models for f in FAMILIES)]
    if not Ks:
        return False
    rng = np.random.default_rng(seed)
    fig, axes = plt.subplots(len(Ks), 3, figsize=(11, 3.6 * len(Ks)), squeeze=False)
    for i, K in enumerate(Ks):
        density_panel(axes[i, 0], problem.target.log_prob, problem.lower, problem.upper, "line2d: p̃")
        for j, f in enumerate(FAMILIES, start=1):
            q = models.get((f, K))
            if q is None:
                axes[i, j].axis("off")
                continue
            density_panel(axes[i, j], q.log_prob, problem.lower, problem.upper, f"q: {f}, K = {K}",
                          samples=q.sample(300, rng))
    for ax in axes.ravel():
        ax.set_xlabel("θ1", fontsize=8)
        ax.set_ylabel("θ2", fontsize=8)
    save(fig, path)
    return True


def main(argv=None):
    args = parser().parse_args(argv)
    base = QUICK if args.quick else FULL
    args.seeds = args.seeds if args.seeds is not None else base["seeds"]
    args.components = args.components if args.components is not None else base["components"]
    args.steps = args.steps if args.steps is not None else base["steps"]
    args.samples = args.samples if args.samples is not None else base["samples"]
    if any(K < 1 for K in args.components) or (args.steps or 1) < 1 or (args.samples or 1) < 1:
        log("table1: error: components, steps and samples must be >= 1")
        return 2
    from pinvi.problems import make_problem

    try:
        where = options(args)
    except ValueError as exc:
        log(f"table1: error: {exc}")
        return 2
    from pinvi.distributions import load

    out = Path(args.out)
    (out / "models").mkdir(parents=True, exist_ok=True)
    command = " ".join(["python scripts/table1.py"] + list(sys.argv[1:] if argv is None else argv))
    problem = make_problem("line2d")
    tasks = [{"family": family, "components": K, "seed": seed, "steps": args.steps, "samples": args.samples}
             for K in args.components for family in args.families for seed in args.seeds]
    n_fits = len(tasks)
    t_all = time.perf_counter()
    log(f"table1: {n_fits} fits (families {args.families}, K {args.components}, seeds {args.seeds}), "
        f"recipe {problem.recipe.summary()} (steps {args.steps or 'recipe'}, S {args.samples or 'recipe'}) -> {out}")
    store = out / "sweep.jsonl"
    if not args.resume and store.exists():
        store.unlink()

    def model_path(task):
        return out / "models" / f"{task['family']}_K{task['components']}_seed{task['seed']}.npz"

    def record(task, result):
        row, q = result
        q.save(model_path(task), metadata={"problem": "line2d", "seed": task["seed"]})
        K, family = task["components"], task["family"]
        ref = PAPER.get(K, {}).get(family)
        paper = f"  (paper {ref[0]:.3f} / {ref[1]:.3f})" if ref else ""
        log(f"{family:8s} K = {K:2d} seed {task['seed']}: BC {row['bc']:.4f} OVL "
            f"{row['ovl']:.4f}{paper}  -ELBO {row['neg_elbo']:.4f} ± {row['neg_elbo_stderr']:.4f}  "
            f"{row['steps']} steps  {row['evaluations']} evals  {row['seconds']:.1f} s"
            + (f"  [{row['stopped']}]" if row["stopped"] else ""))
        return row

    verbose = args.verbose
    done = sweep(lambda task: fit_task(task, verbose), tasks, store=store, record=record, label="table1",
                 cost=lambda t: t["components"] * (2 if t["family"] == "banana" else 1), **where)
    for task, error in done.failed:
        log(f"table1: the fit {task} failed; its row is missing from the table:\n{error}")
    rows = [r for r in done.records if r is not None]
    if not rows:
        log("table1: error: no fit finished")
        return 1
    csv_path = out / "fits.csv"
    with open(csv_path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    models = {(t["family"], t["components"]): load(model_path(t)) for t, r in zip(tasks, done.records)
              if r is not None and t["seed"] == args.seeds[0]}
    (out / "table.md").write_text(markdown(rows, args, command))
    drew = figure(problem, models, args.figure_components or [max(args.components)], out / "figure.png",
                  args.seeds[0])
    if not drew:
        drew = figure(problem, models, [max(args.components)], out / "figure.png", args.seeds[0])
    cells = summarise(rows)
    judged = [c["beats"] for c in cells.values() if c["beats"] is not None]
    log(f"table1: done in {time.perf_counter() - t_all:.1f} s ({done.ran} fits run, {done.reused} reused); "
        f"{sum(judged)} of {len(judged)} cells beat the paper; wrote {csv_path}, {out / 'table.md'}"
        + (f", {out / 'figure.png'}" if drew else ""))
    return 1 if done.failed else 0


if __name__ == "__main__":
    sys.exit(main())
