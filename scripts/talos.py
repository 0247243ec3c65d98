#!/usr/bin/env python3
"""talos34: the talos34 recipe (`pinvi.solve`, at T = 1 and at T = 0.3) against HMC (pinvi.evaluation.hmc) at the same
wall-clock — the paper's fig:talosvariationalvssampling001 and the benchmark's talos34 metrics.

    python scripts/talos.py                        # full study into results/talos (seeds 0-2, T = 1 and 0.3)
    python scripts/talos.py --quick --out tmp      # CI size (K = 10, 40 steps at T = 0.3, short HMC, one seed)
    python scripts/talos.py --seeds 0 --temperatures 1

Methods (all on make_problem("talos34"): the same target, value and analytic gradient):
* vi-T<T>    — `pinvi.solve(problem, temperature=T, seed=s)`: the problem's recipe (its start, rule, schedule and
               budget at that temperature; `problem.recipe.summary()` in the table). All evaluations counted;
               seconds = start + fit.
* hmc-4      — 4 chains from half_sitting (x = 0), 16 leapfrog steps, step size by dual averaging and a
               diagonal mass matrix adapted in the warm-up (pinvi.evaluation.hmc), warm-up = half the run;
               draws = all post-warm-up states of all chains.
* hmc-50     — the same with 50 chains from half_sitting and 10 leapfrog steps.
* hmc-seeded — 50 chains started at the component means of the recipe's own start (its cost included).

Equal wall-clock: each HMC run gets the seconds its VI run took (the warm-up sized from a pilot timing), so the HMC
rows depend on the machine's load; the VI rows are reproducible (same seed → same numbers). `--hmc-iterations W D`
gives fixed iteration counts instead (reproducible; the quick mode uses them).

Metrics (benchmarks.md, talos34): success rate (Problem.success: every expert within its radius) of fresh samples
of q or of all HMC draws, spread of the successful samples (per-joint std, mean over the 28 joints, and over the
right arm), E log p̃, and for VI −ELBO and entropy (against the untempered target); target evaluations; seconds.
Outputs in --out: runs.csv, table.md, figure.png (100 samples of each method, front and side views, line
skeletons from Pinocchio joint placements), models/*.npz.
"""

import argparse
import csv
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REFERENCE = {"success": 0.949, "spread": 0.660, "spread_right_arm": 0.885, "expected_log_p": 59.92}
GMMVI = {"success": 0.68, "spread": 0.44, "neg_elbo": -27.5}
HMC_VARIANTS = {"hmc-4": dict(n_chains=4, n_leapfrog=16, start="posture"),
                "hmc-50": dict(n_chains=50, n_leapfrog=10, start="posture"),
                "hmc-seeded": dict(n_chains=50, n_leapfrog=10, start="seeds")}
METHODS = ("vi",) + tuple(HMC_VARIANTS)
FULL = dict(seeds=[0, 1, 2], temperatures=[1.0, 0.3], n_eval=10000, components=None, steps=None,
            hmc_iterations=None)
QUICK = dict(seeds=[0], temperatures=[0.3], n_eval=2000, components=10, steps=40, hmc_iterations=[8, 8])
COLUMNS = ("method", "temperature", "seed", "components", "steps", "evaluations", "seconds", "n_samples", "success",
           "spread", "spread_right_arm", "expected_log_p", "neg_elbo", "neg_elbo_stderr", "entropy",
           "success_gripper", "success_left_sole", "success_right_sole", "success_left_sole_rot",
           "success_right_sole_rot", "success_balance", "success_joint_limits", "acceptance", "step_size",
           "max_rhat", "note")


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/talos", help="output folder (default: results/talos)")
    ap.add_argument("--quick", action="store_true", help="CI size: K = 10, 40 steps at T = 0.3, short HMC, seed 0")
    ap.add_argument("--seeds", type=int, nargs="+", help="seeds (default 0 1 2)")
    ap.add_argument("--temperatures", type=float, nargs="+", help="VI temperatures, one VI run each (default 1 0.3)")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    ap.add_argument("--components", "-K", type=int, help="VI components (default: the recipe's)")
    ap.add_argument("--steps", type=int, help="VI steps (default: the recipe's budget)")
    ap.add_argument("--hmc-iterations", type=int, nargs=2, metavar=("WARMUP", "DRAWS"),
                    help="fixed HMC iteration counts instead of the VI run's seconds (reproducible)")
    ap.add_argument("--n-eval", type=int, help="fresh samples of q for the metrics (default 10000)")
    return ap


# ---------------------------------------------------------------------------------------------- rendering
TALOS_FRAMES = ("gripper_left_base_link", "gripper_right_base_link", "left_sole_link", "right_sole_link", "rgbd_link")


def figure(problem, samples, path, seed=0, n=100):
    """samples: {label: (M, nv) array}; n random ones of each, front and side views."""
    from pinvi.figures import draw_skeletons, plt, save, skeleton_segments
    from pinvi.problems import TALOS_GRIPPER

    rng = np.random.default_rng(seed)
    labels = [k for k, v in samples.items() if v is not None and len(v)]
    segs = {}
    for k in labels:
        X = samples[k]
        pick = rng.choice(len(X), size=min(n, len(X)), replace=False)
        segs[k] = skeleton_segments(problem.robot, problem.robot.to_q(X[pick]), TALOS_FRAMES)
    allpts = np.concatenate([s.reshape(-1, 3) for s in segs.values()]) if segs else np.zeros((1, 3))
    lim = np.stack([allpts.min(0) - 0.05, allpts.max(0) + 0.05], axis=1)
    fig = plt.figure(figsize=(3.6 * max(1, len(labels)), 7.5))
    colors = ["tab:blue", "tab:red", "tab:orange", "tab:green", "tab:purple"]
    for c, k in enumerate(labels):
        for r, view in enumerate(("front", "side")):
            ax = fig.add_subplot(2, len(labels), r * len(labels) + c + 1, projection="3d")
            draw_skeletons(ax, segs[k], colors[c % len(colors)], alpha=0.12, view=view, limits=lim)
            ax.scatter(*TALOS_GRIPPER, color="k", marker="x", s=30)
            ax.set_title(f"{k} ({view})", fontsize=9)
    save(fig, path)


# ---------------------------------------------------------------------------------------------- runs
def _metrics(problem, X, info_right_arm):
    from pinvi.evaluation import metrics

    ok, per = problem.success(X)
    sp = metrics.spread(X, ok, subset=info_right_arm)
    joints = problem.robot.actuated
    row = {"n_samples": len(X), "success": float(ok.mean()),
           "spread": float(np.mean(sp["per_coordinate"][joints])) if ok.sum() > 1 else float("nan"),
           "spread_right_arm": float(sp["subset_mean"]) if ok.sum() > 1 else float("nan")}
    row.update({f"success_{k}": float(v.mean()) for k, v in per.items()})
    return row


def run_vi(problem, seed, temperature, args):
    from pinvi import solve
    from pinvi.inference.objectives import neg_elbo

    r = solve(problem, temperature=temperature, seed=seed, components=args.components, steps=args.steps,
              progress=False, evaluate=False)
    q = r.model
    X = q.sample(args.n_eval, rng=np.random.default_rng(10_000 + seed))
    row = {"method": f"vi-T{temperature:g}", "steps": r.steps, "evaluations": r.evaluations, "seconds": r.seconds}
    row.update(_metrics(problem, X, problem.info["right_arm"]))
    ne = neg_elbo(q, problem.target, n=args.n_eval, rng=np.random.default_rng(20_000 + seed))
    row.update(neg_elbo=ne.value, neg_elbo_stderr=ne.stderr, entropy=ne.entropy,
               expected_log_p=float(np.mean(problem.target.log_prob(X))),
               note=f"start {r.start_seconds:.1f} s, {r.start_evaluations} evals; {r.recipe.summary()}")
    return row, q, X


def run_hmc(problem, variant, seed, args, seconds):
    from pinvi.evaluation.hmc import HMC

    cfg = HMC_VARIANTS[variant]
    C, L = cfg["n_chains"], cfg["n_leapfrog"]
    t0 = time.perf_counter()
    ev0 = 0
    note = ""
    if cfg["start"] == "seeds":
        qs, ev0 = problem.recipe.start.build(problem, C, "gaussian", seed)      # the recipe's own start
        x0 = qs.means
        note = f"seeded ({ev0} evals) "
    else:
        x0 = np.zeros((C, problem.dim))
        note = "from half_sitting "
    sampler = HMC(problem.target, n_chains=C, n_leapfrog=L, step_size=0.01, seed=seed)
    if args.hmc_iterations is None:
        left = max(0.5, seconds - (time.perf_counter() - t0))
        t1 = time.perf_counter()
        for _ in range(3):                                     # pilot: one leapfrog call on C chains
            problem.target.log_prob_and_grad(x0)
        ev0 += 3 * C
        per_iter = (time.perf_counter() - t1) / 3 * L
        left -= time.perf_counter() - t1
        n_warm = max(5, int(0.5 * left / per_iter))
        res = sampler.run(x0, n_draws=10 ** 6, n_warmup=n_warm, budget=left)
    else:
        n_warm, n_draw = args.hmc_iterations
        res = sampler.run(x0, n_draws=n_draw, n_warmup=n_warm)
    seconds = time.perf_counter() - t0
    X = res.flat()
    row = {"method": variant, "steps": int(res.n_warmup + res.n_draws), "evaluations": ev0 + res.evaluations,
           "seconds": seconds}
    if len(X):
        row.update(_metrics(problem, X, problem.info["right_arm"]))
        row["expected_log_p"] = float(np.mean(res.log_prob))
        s = res.summary()
        row.update(acceptance=s["acceptance_rate"], step_size=s["step_size"], max_rhat=s.get("max_rhat", float("nan")))
    else:
        row.update(n_samples=0, success=float("nan"))
    row["note"] = note + f"{C} chains, L = {L}, warm-up {res.n_warmup}, draws {res.n_draws}"
    return row, X


# ---------------------------------------------------------------------------------------------- tables
def _median(rows, key):
    vals = [float(r[key]) for r in rows if r.get(key) not in (None, "") and np.isfinite(float(r[key]))]
    return statistics.median(vals) if vals else float("nan")


def summarise(rows):
    cells = {}
    for r in rows:
        cells.setdefault((r["temperature"], r["method"]), []).append(r)
    keys = ("success", "spread", "spread_right_arm", "expected_log_p", "neg_elbo", "entropy", "evaluations",
            "seconds")
    return {k: dict({key: _median(v, key) for key in keys}, n=len(v),
                    success_min=min(float(r["success"]) for r in v),
                    spread_min=min(float(r["spread"]) for r in v)) for k, v in cells.items()}


def markdown(rows, args, command, recipes):
    cells = summarise(rows)
    fmt = lambda v, f="{:.3f}": "–" if v is None or not np.isfinite(v) else f.format(v)
    seeds = sorted({int(r["seed"]) for r in rows})
    lines = ["# talos34: the recipe (VI) against HMC at the same wall-clock", "",
             f"Command: `{command}`", "",
             f"Seeds {', '.join(map(str, seeds))}; medians over seeds (min in brackets for success and spread). "
             "Success = every expert within its benchmark radius (Problem.success); spread = per-joint std of the "
             "successful samples, mean over the 28 joints / over the right arm. VI metrics from "
             f"{args.n_eval} fresh samples of q (−ELBO against the untempered target); HMC from all post-warm-up "
             "draws. Seconds as measured on this machine (2 cores); "
             + ("HMC given fixed iteration counts." if args.hmc_iterations else
                "each HMC run given the seconds of its VI run (equal wall-clock)."), ""]
    lines += [f"- VI at T = {T:g}: {summary}" for T, summary in recipes.items()]
    lines += ["", "| T | method | success | spread (28 joints) | spread right arm | E log p̃ | −ELBO | entropy "
              "| evaluations | seconds |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for T in args.temperatures:
        for m in [f"vi-T{T:g}", *HMC_VARIANTS]:
            c = cells.get((T, m))
            if c is None:
                continue
            lines.append(f"| {T:g} | {m} | {fmt(c['success'])} ({fmt(c['success_min'])}) | {fmt(c['spread'])} "
                         f"({fmt(c['spread_min'])}) | {fmt(c['spread_right_arm'])} | "
                         f"{fmt(c['expected_log_p'], '{:.2f}')} | {fmt(c['neg_elbo'], '{:.2f}')} | "
                         f"{fmt(c['entropy'], '{:.2f}')} | {c['evaluations']:.0f} | {c['seconds']:.1f} |")
    lines += [f"| ref | reference HMC (4 chains, 12.8 M evals, 714 s) | {REFERENCE['success']} | "
              f"{REFERENCE['spread']} | {REFERENCE['spread_right_arm']} | {REFERENCE['expected_log_p']} | "
              "≥ −36 (floor) | | 12.8 M | 714 |",
              f"| ref | gmmvi 1.1 (600 s) | {GMMVI['success']} | {GMMVI['spread']} | | | {GMMVI['neg_elbo']} | | "
              "≈ 1 M | 600 |", ""]
    tgt = 0.9 * REFERENCE["spread"]
    for T in args.temperatures:
        c = cells.get((T, f"vi-T{T:g}"))
        if c is None:
            continue
        ok = c["success"] >= 0.9 and c["spread"] >= tgt and c["seconds"] <= 10.0
        lines.append(f"- VI at T = {T:g}: median success {c['success']:.3f}, spread {c['spread']:.3f}, "
                     f"{c['seconds']:.1f} s, −ELBO {c['neg_elbo']:.2f}; the benchmark's target (success ≥ 0.90, "
                     f"spread ≥ {tgt:.3f} within 10 s): " + ("**met**" if ok else "not met") + ".")
        for m in HMC_VARIANTS:
            h = cells.get((T, m))
            if h is None:
                continue
            ahead = c["success"] > h["success"] and c["spread"] > h["spread"]
            lines.append(f"  - vs {m} ({h['seconds']:.1f} s): success {c['success']:.3f} vs {h['success']:.3f}, "
                         f"spread {c['spread']:.3f} vs {h['spread']:.3f}: VI "
                         + ("ahead on both" if ahead else "**not ahead on both**") + ".")
    lines += ["", "Per-run rows (with per-expert success rates, HMC acceptance, step size and R̂) are in "
              "runs.csv; figure.png shows 100 samples of each method (front and side views)."]
    return "\n".join(lines) + "\n"


def main(argv=None):
    args = parser().parse_args(argv)
    base = QUICK if args.quick else FULL
    for key in ("seeds", "temperatures", "n_eval", "components", "steps", "hmc_iterations"):
        if getattr(args, key) is None:
            setattr(args, key, base[key])
    if (args.components is not None and args.components < 1) or (args.steps is not None and args.steps < 1) or \
            args.n_eval < 10 or not min(args.temperatures) > 0:
        log("talos: error: components and steps must be >= 1, n-eval >= 10, temperatures > 0")
        return 2
    from pinvi.problems import make_problem

    out = Path(args.out)
    (out / "models").mkdir(parents=True, exist_ok=True)
    command = "python scripts/talos.py " + " ".join(sys.argv[1:] if argv is None else argv)
    problem = make_problem("talos34")
    rows, shown, recipes = [], {}, {}
    t_all = time.perf_counter()
    n_runs = len(args.seeds) * len(args.temperatures) * len(args.methods)
    log(f"talos: {n_runs} runs (methods {args.methods}, temperatures {args.temperatures}, seeds {args.seeds}) -> {out}")
    i = 0
    with open(out / "runs.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for T in args.temperatures:
            recipes[T] = problem.recipe.for_temperature(T).override(
                components=args.components, steps=args.steps).summary()
            for seed in args.seeds:
                vi_seconds = None
                for m in args.methods:
                    i += 1
                    if m == "vi":
                        row, q, X = run_vi(problem, seed, T, args)
                        vi_seconds = row["seconds"]
                        q.save(out / "models" / f"vi_T{T:g}_seed{seed}.npz",
                               metadata={"problem": "talos34", "seed": seed})
                    else:
                        row, X = run_hmc(problem, m, seed, args, seconds=vi_seconds or 10.0)
                    row.update(temperature=T, seed=seed, components=args.components or problem.recipe.components)
                    rows.append(row)
                    writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
                    fh.flush()
                    if seed == args.seeds[0] and T == args.temperatures[0]:
                        shown[row["method"]] = X
                    extra = f"  -ELBO {row['neg_elbo']:.2f}" if m == "vi" else ""
                    log(f"[{i:3d}/{n_runs}] T {T:g} {row['method']:10s} seed {seed}: success "
                        f"{row.get('success', float('nan')):.3f}  spread {row.get('spread', float('nan')):.3f} "
                        f"(right arm {row.get('spread_right_arm', float('nan')):.3f}){extra}  "
                        f"{row['evaluations']} evals  {row['seconds']:.1f} s")
    (out / "table.md").write_text(markdown(rows, args, command, recipes))
    figure(problem, {f"{k} (T {args.temperatures[0]:g})": X for k, X in shown.items()}, out / "figure.png",
           seed=args.seeds[0])
    log(f"talos: done in {time.perf_counter() - t_all:.1f} s; wrote {out / 'runs.csv'}, {out / 'table.md'}, "
        f"{out / 'figure.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
