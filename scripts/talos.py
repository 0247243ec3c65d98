#!/usr/bin/env python3
"""talos34: a K = 50 Gaussian mixture (pinvi.inference.seeding + whitened VI) against HMC (pinvi.evaluation.hmc) at about the same
wall-clock — the paper's fig:talosvariationalvssampling001 and the benchmark's talos34 metrics.

    python scripts/talos.py                        # full study into results/talos (3 seeds, short and long)
    python scripts/talos.py --quick --out tmp      # CI size (K = 10, budget "tiny", one seed)
    python scripts/talos.py --seeds 0 --budgets short --timed   # strict wall-clock budgets (not reproducible)

Methods (all on make_problem("talos34"): the same target, value and analytic gradient):
* vi-T<T>    — `pinvi.inference.seeding.seed_mixture` (2K Sobol starts, problem.info["seeding"]: base height over
               [−0.6, 0.05] m, so that the legs range from straight to a deep squat; 10 Levenberg–Marquardt
               steps with a weak pull towards the start (prior_scale 1.0 on the legs, 0.3 elsewhere); Laplace / Gauss–Newton
               covariances at cov_scale 0.25, cov_factor 0.5), then `pinvi.inference.seeding.refine` (whitened VI,
               S = 10 samples per component, Adam 0.05 on the factors, cosine decay, target tempered at T:
               maximises E_q log p̃ + T·H(q); one run per --temperatures value, default 0.3 and 0.5). All
               evaluations counted; seconds = seeding + refinement.
* hmc-4      — 4 chains from half_sitting (x = 0), 16 leapfrog steps, step size by dual averaging and a
               diagonal mass matrix adapted in the warm-up (pinvi.evaluation.hmc), warm-up = half the iterations;
               draws = all post-warm-up states of all chains.
* hmc-50     — the same with 50 chains from half_sitting and 10 leapfrog steps (batches amortise the
               per-call overhead of the target: ~6 ms per call here).
* hmc-seeded — 50 chains started at the component means of the same seeding as vi (included in its time).

Budgets: fixed iteration counts (reproducible: same seed → same result), the HMC counts calibrated so that
each method takes about as long as the VI run ("short": VI 100 refine steps, "long": 600 steps with a
smaller step size for the means, 0.003, so that they travel about as far in total); the table shows the
seconds actually measured. With --timed, VI refines until the named budget (10 s, 40 s) and each HMC run
gets the VI's measured seconds (warm-up sized from a pilot timing): equal time, not reproducible.

Metrics (benchmarks.md, talos34): success rate (Problem.success: every expert within its radius) of
10 000 fresh samples of q or of all HMC draws, spread of the successful samples (per-joint std, mean over
the 28 joints, and over the right arm), E log p̃, and for VI −ELBO and entropy from 10 000 fresh samples;
target evaluations; seconds. Outputs in --out: runs.csv, table.md, figure.png (100 samples of each method,
front and side views, line skeletons from Pinocchio joint placements), models/*.npz.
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

# budget name -> settings: VI refine steps; HMC (warm-up, draws) per variant; seconds for --timed
BUDGETS = {
    "tiny": dict(seconds=2.0, vi_steps=40, lr_means=0.01, hmc={"hmc-4": (10, 10), "hmc-50": (8, 8), "hmc-seeded": (8, 8)}),
    "short": dict(seconds=10.0, vi_steps=100, lr_means=0.01, hmc={"hmc-4": (70, 70), "hmc-50": (60, 60), "hmc-seeded": (55, 55)}),
    "long": dict(seconds=40.0, vi_steps=600, lr_means=0.003, hmc={"hmc-4": (400, 400), "hmc-50": (350, 350),
                                                 "hmc-seeded": (330, 330)}),
}
HMC_VARIANTS = {"hmc-4": dict(n_chains=4, n_leapfrog=16, start="posture"),
                "hmc-50": dict(n_chains=50, n_leapfrog=10, start="posture"),
                "hmc-seeded": dict(n_chains=50, n_leapfrog=10, start="seeds")}
METHODS = ("vi",) + tuple(HMC_VARIANTS)
FULL = dict(seeds=[0, 1, 2], budgets=["short", "long"], components=50, n_eval=10000, temperatures=[0.3, 0.5])
QUICK = dict(seeds=[0], budgets=["tiny"], components=10, n_eval=2000, temperatures=[0.3])
COLUMNS = ("method", "budget", "seed", "components", "steps", "evaluations", "seconds", "n_samples", "success",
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
    ap.add_argument("--quick", action="store_true", help="CI size: K = 10, budget tiny, seed 0, 2000 eval samples")
    ap.add_argument("--seeds", type=int, nargs="+", help="seeds (default 0 1 2)")
    ap.add_argument("--budgets", nargs="+", choices=list(BUDGETS), help="budgets (default short long)")
    ap.add_argument("--components", "-K", type=int, help="mixture components (default 50)")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    ap.add_argument("--temperatures", type=float, nargs="+",
                    help="VI target temperatures, one VI run each (default 0.3 0.5; quick 0.3)")
    ap.add_argument("--samples", type=int, default=10, help="VI samples per component and step (default 10)")
    ap.add_argument("--lr-means", type=float,
                    help="VI: step size of the whitened means (default per budget: 0.01 short, 0.003 long)")
    ap.add_argument("--rewhiten", type=int, default=0, help="VI: re-whiten every that many steps (default 0: off)")
    ap.add_argument("--timed", action="store_true", help="strict wall-clock budgets (not reproducible)")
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


def run_vi(problem, K, seed, budget, args, temperature):
    from pinvi.evaluation import metrics
    from pinvi.inference.seeding import refine, seed_mixture

    t0 = time.perf_counter()
    q, ev = seed_mixture(problem, K, "gaussian", seed=seed, iters=10, **problem.info["seeding"])
    seed_seconds = time.perf_counter() - t0
    remaining = max(0.0, budget["seconds"] - seed_seconds) if args.timed else None
    r = refine(problem.target, q, budget["vi_steps"] if not args.timed else 10 ** 6, samples=args.samples,
               lr=0.05, lr_means=budget["lr_means"] if args.lr_means is None else args.lr_means,
               temperature=temperature, seed=seed, time_budget=remaining,
               rewhiten_every=args.rewhiten,
               progress=False)
    seconds = time.perf_counter() - t0
    X = q.sample(args.n_eval, rng=np.random.default_rng(10_000 + seed))
    row = {"method": _vi_name(args, temperature), "steps": r["steps"], "evaluations": ev + r["evaluations"],
           "seconds": seconds}
    row.update(_metrics(problem, X, problem.info["right_arm"]))
    ne = metrics.neg_elbo(q, problem.target, n=args.n_eval, rng=np.random.default_rng(20_000 + seed))
    row.update(neg_elbo=ne.value, neg_elbo_stderr=ne.stderr, entropy=ne.entropy,
               expected_log_p=float(np.mean(problem.target.log_prob(X))),
               note=f"seed {seed_seconds:.1f} s, {ev} evals; refine T = {temperature}, S = {args.samples}")
    return row, q, X


def _vi_name(args, temperature):
    return "vi" if len(args.temperatures) == 1 else f"vi-T{temperature:g}"


def _method_names(args):
    names = []
    for m in args.methods:
        names += [_vi_name(args, T) for T in args.temperatures] if m == "vi" else [m]
    return names


def run_hmc(problem, variant, K, seed, budget, args, seconds=None):
    from pinvi.evaluation.hmc import HMC
    from pinvi.inference.seeding import seed_mixture

    cfg = HMC_VARIANTS[variant]
    C, L = cfg["n_chains"], cfg["n_leapfrog"]
    t0 = time.perf_counter()
    ev0 = 0
    note = ""
    if cfg["start"] == "seeds":
        qs, ev0 = seed_mixture(problem, C, "gaussian", seed=seed, iters=10,
                               **problem.info["seeding"])
        x0 = qs.means
        note = f"seeded ({ev0} evals) "
    else:
        x0 = np.zeros((C, problem.dim))
        note = "from half_sitting "
    sampler = HMC(problem.target, n_chains=C, n_leapfrog=L, step_size=0.01, seed=seed)
    if args.timed:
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
        n_warm, n_draw = budget["hmc"][variant]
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
        cells.setdefault((r["budget"], r["method"]), []).append(r)
    keys = ("success", "spread", "spread_right_arm", "expected_log_p", "neg_elbo", "entropy", "evaluations",
            "seconds")
    return {k: dict({key: _median(v, key) for key in keys}, n=len(v),
                    success_min=min(float(r["success"]) for r in v),
                    spread_min=min(float(r["spread"]) for r in v)) for k, v in cells.items()}


def markdown(rows, args, command):
    cells = summarise(rows)
    fmt = lambda v, f="{:.3f}": "–" if v is None or not np.isfinite(v) else f.format(v)
    seeds = sorted({int(r["seed"]) for r in rows})
    lines = ["# talos34: Gaussian mixture (VI) vs HMC at about the same wall-clock", "",
             f"Command: `{command}`", "",
             f"K = {args.components} Gaussian components; seeds {', '.join(map(str, seeds))}; medians over "
             "seeds (min in brackets for success and spread). Success = every expert within its benchmark "
             "radius (Problem.success); spread = per-joint std of the successful samples, mean over the 28 "
             "joints / over the right arm. VI metrics from "
             f"{args.n_eval} fresh samples of q; HMC from all post-warm-up draws. Seconds as measured on this "
             "machine (shared, 2 cores)" + (" with strict wall-clock budgets." if args.timed else
                                           "; budgets are fixed iteration counts (reproducible), the HMC "
                                           "counts calibrated to take about as long as the VI run of the same "
                                           "budget."), "",
             "| budget | method | success | spread (28 joints) | spread right arm | E log p̃ | −ELBO | entropy "
             "| evaluations | seconds |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    names = _method_names(args)
    for b in args.budgets:
        for m in names:
            c = cells.get((b, m))
            if c is None:
                continue
            lines.append(f"| {b} | {m} | {fmt(c['success'])} ({fmt(c['success_min'])}) | {fmt(c['spread'])} "
                         f"({fmt(c['spread_min'])}) | {fmt(c['spread_right_arm'])} | "
                         f"{fmt(c['expected_log_p'], '{:.2f}')} | {fmt(c['neg_elbo'], '{:.2f}')} | "
                         f"{fmt(c['entropy'], '{:.2f}')} | {c['evaluations']:.0f} | {c['seconds']:.1f} |")
    lines += [f"| ref | reference HMC (4 chains, 12.8 M evals, 714 s) | {REFERENCE['success']} | "
              f"{REFERENCE['spread']} | {REFERENCE['spread_right_arm']} | {REFERENCE['expected_log_p']} | "
              "≥ −36 (floor) | | 12.8 M | 714 |",
              f"| ref | gmmvi 1.1 (600 s) | {GMMVI['success']} | {GMMVI['spread']} | | | {GMMVI['neg_elbo']} | | "
              "≈ 1 M | 600 |", ""]
    tgt = 0.9 * REFERENCE["spread"]
    for b, v in ((b, v) for b in args.budgets for v in names if v.startswith("vi")):
        c = cells.get((b, v))
        if c is None:
            continue
        ok = c["success"] >= 0.9 and c["spread"] >= tgt and (c["seconds"] <= 10.0 or BUDGETS[b]["seconds"] > 10)
        lines.append(f"- {b}, {v}: median success {c['success']:.3f} (target ≥ 0.90), spread {c['spread']:.3f} "
                     f"(target ≥ {tgt:.3f}), {c['seconds']:.1f} s, −ELBO {c['neg_elbo']:.2f}: "
                     + ("**meets**" if ok else "**misses**") + " the benchmark target.")
        for m in HMC_VARIANTS:
            h = cells.get((b, m))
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
    args.seeds = args.seeds if args.seeds is not None else base["seeds"]
    args.budgets = args.budgets if args.budgets is not None else base["budgets"]
    args.components = args.components if args.components is not None else base["components"]
    args.n_eval = args.n_eval if args.n_eval is not None else base["n_eval"]
    args.temperatures = args.temperatures if args.temperatures is not None else base["temperatures"]
    if args.components < 1 or args.samples < 1 or args.n_eval < 10 or not min(args.temperatures) > 0:
        log("talos: error: components, samples must be >= 1, n-eval >= 10, temperature > 0")
        return 2
    from pinvi.problems import make_problem

    out = Path(args.out)
    (out / "models").mkdir(parents=True, exist_ok=True)
    command = "python scripts/talos.py " + " ".join(sys.argv[1:] if argv is None else argv)
    problem = make_problem("talos34")
    rows, shown = [], {}
    t_all = time.perf_counter()
    names = _method_names(args)
    n_runs = len(args.seeds) * len(args.budgets) * len(names)
    log(f"talos: {n_runs} runs (methods {names}, budgets {args.budgets}, seeds {args.seeds}), "
        f"K = {args.components} -> {out}")
    i = 0
    with open(out / "runs.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for b in args.budgets:
            budget = BUDGETS[b]
            for seed in args.seeds:
                vi_seconds = budget["seconds"]
                runs = [("vi", T) for T in args.temperatures if "vi" in args.methods] + \
                    [(m, None) for m in args.methods if m != "vi"]
                for m, T in runs:
                    i += 1
                    if m == "vi":
                        row, q, X = run_vi(problem, args.components, seed, budget, args, T)
                        m = row["method"]
                        vi_seconds = row["seconds"] if T == args.temperatures[0] else vi_seconds
                        q.save(out / "models" / f"{m}_{b}_seed{seed}.npz",
                               metadata={"problem": "talos34", "seed": seed})
                    else:
                        row, X = run_hmc(problem, m, args.components, seed, budget, args, seconds=vi_seconds)
                    row.update(budget=b, seed=seed, components=args.components)
                    rows.append(row)
                    writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
                    fh.flush()
                    if seed == args.seeds[0] and b == args.budgets[0]:
                        shown[m] = X
                    extra = f"  -ELBO {row['neg_elbo']:.2f}" if m.startswith("vi") else ""
                    log(f"[{i:3d}/{n_runs}] {b:4s} {m:10s} seed {seed}: success "
                        f"{row.get('success', float('nan')):.3f}  "
                        f"spread {row.get('spread', float('nan')):.3f} (right arm "
                        f"{row.get('spread_right_arm', float('nan')):.3f}){extra}  {row['evaluations']} evals  "
                        f"{row['seconds']:.1f} s")
    (out / "table.md").write_text(markdown(rows, args, command))
    labels = {m: shown.get(m) for m in names}
    figure(problem, {f"{m} ({args.budgets[0]})": X for m, X in labels.items()}, out / "figure.png",
           seed=args.seeds[0])
    log(f"talos: done in {time.perf_counter() - t_all:.1f} s; wrote {out / 'runs.csv'}, {out / 'table.md'}, "
        f"{out / 'figure.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
