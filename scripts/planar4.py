"""planar4 (benchmarks.md): the planar4 recipe within 1 M target evaluations, over seeds.

    python scripts/planar4.py                       # full study: seeds 0-4, 1 M evaluations each
    python scripts/planar4.py --quick               # CI: one seed, 300 k evaluations, K = 64, ~10 s
    python scripts/planar4.py --seeds 3 --out DIR   # one seed

Each seed: `pinvi.solve(make_problem("planar4"), seed=s)` — the problem's recipe (`pinvi.problems.benchmarks.
planar4_recipe`): 1024 climbed quasi-random starts of the prior, the 256 best with a quota per cluster,
natural-gradient (iBLR) steps with Stein Hessians, mirror-descent weights, splits at 30 % and 60 % of the budget
(256 → 1024 components); every target evaluation counted (the target's own counter is checked). The options
below override single settings of the recipe (a study of its sensitivity). The final −ELBO (fresh samples) is
evaluated after the budget and its evaluations are reported separately; so are the modes and masses per goal.

Record (seed 0 unless noted, −ELBO from fresh samples after 1 M evaluations): Adam on the
reparameterised gradient with scale-free Cholesky steps and whitened mean steps, K = 128,
climbed starts: 16.3 (15.3 with S = 8; 16.6 annealed from T = 10; 18.4 without the score term); iBLR
without splits: K = 128 12.17, K = 256 12.03 (seeds 0-2: 12.03-12.04), K = 384 / 512: 12.02-12.07;
+ splits 256 → 1024: 11.73. No gain: temperature annealing (T0 = 10: 12.03), antithetic samples (12.05),
re-seeding of light components (12.00-12.03, and it can delete the rare modes), re-fitting the weights
to precise per-component ELBOs (+0.01), a third split (256 → 2048: 11.73, twice the time).

Outputs in --out (default results/planar4): results.csv and results.json (one row per seed),
summary.md, planar4.png (−ELBO against evaluations), and per seed model_seed<s>.npz and
history_seed<s>.csv. Progress lines on stderr. The same seed gives the same result.
"""

import argparse
import csv
import json
import platform
import sys
from pathlib import Path

import numpy as np

from pinvi import solve
from pinvi.inference.objectives import neg_elbo
from pinvi.evaluation.metrics import planar4_modes
from pinvi.problems import make_problem
from pinvi.problems.benchmarks import end_effector

GOAL_NAMES = ["(7, 0)", "(-7, 0)", "(0, 7)", "(0, -7)"]
TARGET, STRETCH = 12.3, 11.9
REFERENCES = {"gmmvi 1.1 (this machine)": [(0.90e6, 12.47), (2.66e6, 12.23)],
              "VIPS (5 seeds)": [(4.9e6, 11.87), (12.3e6, 12.12)]}      # final values range over 5 seeds

FULL = dict(seeds=[0, 1, 2, 3, 4], final_samples=20000)
QUICK = dict(seeds=[0], budget=300_000, components=64, starts=512, climb_steps=100, final_samples=10000)
# command-line option -> recipe setting it overrides
OVERRIDES = {"budget": "budget", "components": "components", "samples": "samples", "starts": "starts",
             "climb_steps": "climb_steps", "beta": "beta", "beta_weights": "beta_weights", "allocation": "allocation",
             "split_at": "splits", "split_offset": "split_offset", "per_cluster": "per_cluster", "s0": "s0"}


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def run_seed(seed, cfg, out):
    """One complete run; returns the row of figures and the history."""
    problem = make_problem("planar4")
    target = problem.target
    ev0 = target.evaluations
    overrides = {OVERRIDES[k]: v for k, v in cfg.items() if k in OVERRIDES and v is not None}
    if "splits" in overrides:
        overrides["splits"] = tuple(overrides["splits"])
    res = solve(problem, seed=seed, progress=cfg.get("verbose", False), evaluate=False, **overrides)
    q = res.model
    evaluations = target.evaluations - ev0
    if evaluations != res.evaluations:
        raise RuntimeError(f"evaluation count mismatch: target counted {evaluations}, the solver {res.evaluations}")
    if res.stopped:
        log(f"seed {seed}: {res.stopped}")

    # final figures (evaluations reported separately)
    ev1 = target.evaluations
    ne = neg_elbo(q, target, n=cfg["final_samples"], rng=np.random.default_rng(10_000 + seed))
    final_evaluations = target.evaluations - ev1
    modes = planar4_modes(q.means, q.weights, end_effector, target)
    row = {
        "seed": seed, "neg_elbo": ne.value, "stderr": ne.stderr, "entropy": ne.entropy,
        "evaluations": int(res.evaluations), "climb_evaluations": int(res.start_evaluations),
        "fit_evaluations": int(res.evaluations - res.start_evaluations), "final_evaluations": int(final_evaluations),
        "seconds": res.seconds, "steps": res.steps, "components": q.n_components,
        "modes_total": int(modes["total"]),
        **{f"modes {g}": int(c) for g, c in zip(GOAL_NAMES, modes["counts"])},
        **{f"mass {g}": float(m) for g, m in zip(GOAL_NAMES, modes["masses"])},
        **{f"mass_found {g}": float(m) for g, m in zip(GOAL_NAMES, modes["masses_found"])},
        "stopped": res.stopped or "",
    }
    log(f"seed {seed}: -ELBO {ne.value:.3f} ± {ne.stderr:.3f}  evaluations {res.evaluations}  "
        f"modes {modes['counts'].tolist()}  masses {np.round(modes['masses'], 3).tolist()}  {res.seconds:.1f} s")
    q.save(out / f"model_seed{seed}.npz", metadata={"problem": "planar4", "seed": int(seed)})
    res.save_history(out / f"history_seed{seed}.csv")
    return row, res.history, res.settings["recipe"]


def smooth(y, n=25):
    y = np.asarray(y, float)
    if len(y) < n:
        return y
    c = np.cumsum(np.r_[0.0, y])
    head = c[1:n] / np.arange(1, n)
    return np.r_[head, (c[n:] - c[:-n]) / n]


def figure(rows, hists, path, cfg):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for row, h in zip(rows, hists):
        ev = np.asarray(h["evaluations"], float)
        ax.plot(ev, smooth(h["neg_elbo"]), lw=1, label=f"seed {row['seed']} (in-loop, smoothed)")
        ax.errorbar([row["evaluations"]], [row["neg_elbo"]], yerr=[row["stderr"]], fmt="o", ms=4,
                    color=ax.lines[-1].get_color())
    e, v = zip(*REFERENCES["gmmvi 1.1 (this machine)"])
    ax.plot(e, v, "s--", color="gray", ms=5, lw=0.8, label="gmmvi 1.1 (this machine)")
    (e0, v0), (e1, v1) = REFERENCES["VIPS (5 seeds)"]
    ax.add_patch(plt.Rectangle((e0, 11.87), e1 - e0, 12.12 - 11.87, color="gray", alpha=0.3,
                               label="VIPS, 5 seeds: 11.87–12.12 after 4.9–12.3 M"))
    ax.axhline(TARGET, color="k", lw=0.7, ls="--", label=f"target {TARGET}")
    ax.axhline(STRETCH, color="k", lw=0.7, ls=":", label=f"stretch {STRETCH}")
    ax.set_xscale("log")
    ax.set_ylim(11.5, 16.0)
    budget = max(r["evaluations"] for r in rows)
    ax.set_xlim(budget * 0.15, 1.5e7 if budget >= 5e5 else budget * 1.5)
    ax.set_xlabel("target evaluations (climbs included)")
    ax.set_ylabel("−ELBO")
    ax.set_title("planar4: natural-gradient mixture VI (dots: final, ≥ 10 000 fresh samples)", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def summary(rows, cfg, recipe, path, command):
    v = np.array([r["neg_elbo"] for r in rows])
    lines = ["# planar4 — the planar4 recipe (natural-gradient mixture VI)", "",
             f"Command: `{command}`", "",
             "Recipe as run: " + ", ".join(f"{k} = {v}" for k, v in recipe.items() if v not in (None, [], {})), "",
             "| seed | −ELBO | ± stderr | evaluations | modes (7,0) (−7,0) (0,7) (0,−7) | masses | s |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        modes = " ".join(str(r[f"modes {g}"]) for g in GOAL_NAMES)
        masses = " ".join(f"{r[f'mass {g}']:.3f}" for g in GOAL_NAMES)
        lines.append(f"| {r['seed']} | {r['neg_elbo']:.3f} | {r['stderr']:.3f} | {r['evaluations']} | "
                     f"{modes} (total {r['modes_total']}) | {masses} | {r['seconds']:.1f} |")
    lines += ["", f"Mean −ELBO over {len(rows)} seed(s): {v.mean():.3f} (min {v.min():.3f}, max {v.max():.3f}); "
              f"−ELBO ≤ {TARGET} (target, within 1 M evaluations) by {np.sum(v <= TARGET)}/{len(rows)} seeds, "
              f"≤ {STRETCH} (stretch) by {np.sum(v <= STRETCH)}/{len(rows)}, with at most "
              f"{max(r['evaluations'] for r in rows)} evaluations (budget {recipe['evaluations']}).",
              "", "Evaluations include the climbs; the final estimate's own evaluations "
              f"({rows[0]['final_evaluations']} per seed) are not included.",
              "References: gmmvi 1.1 on this machine 12.47 after 0.90 M, 12.23 after 2.66 M; "
              "VIPS 11.87–12.12 after 4.9 M–12.3 M.",
              f"Machine: {platform.machine()}, Python {platform.python_version()}, NumPy {np.__version__}."]
    path.write_text("\n".join(lines) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="CI mode: one seed, a small budget, < 60 s")
    ap.add_argument("--seeds", "--seed", type=int, nargs="+", help="seeds (default 0-4; quick: 0)")
    ap.add_argument("--out", default="results/planar4", help="output folder (default results/planar4)")
    ap.add_argument("--budget", type=int, help="target evaluations per seed (default 1 000 000)")
    ap.add_argument("--components", "-K", type=int)
    ap.add_argument("--samples", type=float, help="mean samples per component and step")
    ap.add_argument("--starts", type=int, help="climb starts")
    ap.add_argument("--climb-steps", type=int)
    ap.add_argument("--beta", type=float)
    ap.add_argument("--beta-weights", type=float)
    ap.add_argument("--allocation", type=float)
    ap.add_argument("--split-at", type=float, nargs="*", help="budget fractions at which to split all components")
    ap.add_argument("--split-offset", type=float, help="children at ± offset · largest std")
    ap.add_argument("--per-cluster", type=int, help="components kept per cluster of climbed points")
    ap.add_argument("--s0", type=float, help="initial component standard deviation")
    ap.add_argument("--final-samples", type=int, help="fresh samples of the final −ELBO (≥ 10 000)")
    ap.add_argument("--verbose", action="store_true", help="the solver's progress lines")
    args = ap.parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    for k in list(OVERRIDES) + ["seeds", "final_samples", "verbose"]:
        v = getattr(args, k, None)
        if v is not None and v is not False:
            cfg[k] = v
    if cfg["final_samples"] < 10000:
        ap.error("--final-samples must be at least 10 000 (benchmarks.md)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    command = " ".join(["python scripts/planar4.py"] + list(sys.argv[1:] if argv is None else argv))
    rows, hists = [], []
    for seed in cfg["seeds"]:
        row, hist, recipe = run_seed(seed, cfg, out)
        rows.append(row)
        hists.append(hist)
    keys = list(rows[0])
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    (out / "results.json").write_text(json.dumps({"config": cfg, "recipe": recipe, "command": command, "seeds": rows},
                                                 indent=2))
    summary(rows, cfg, recipe, out / "summary.md", command)
    figure(rows, hists, out / "planar4.png", cfg)
    log(f"wrote {out}/results.csv, results.json, summary.md, planar4.png")
    return rows


if __name__ == "__main__":
    main()
