#!/usr/bin/env python3
"""The paper's fig:ik_001 on the ik_projection problem (line2d through two damped IK steps).

    python scripts/ik_projection.py                        # full study into results/ik_projection
    python scripts/ik_projection.py --quick --out tmp      # CI-sized (fewer steps, coarser grids)

(a) line2d's p̃ (colour map exp(−c) with iso-lines of c); (b) the ik_projection target's p̃: the points from
which two IK steps P₂ (λ = 1e-3) land on the line e_y = 1.2 (σ = 0.01); (c) a Gaussian mixture q fitted to
(b), with samples x of q and their projections P₂(x) (problem.info["projection"]).

Table (table.csv / table.md): quantiles (5, 25, 50, 75, 95 %) of |e_y(x) − 1.2| and |e_y(P₂(x)) − 1.2| for
samples of q, and for reference those of a mixture fitted to line2d itself (σ = 0.05, no projection).
fits.csv: per fit K, family, steps, evaluations (initialisation included), seconds, −ELBO ± standard error
(10 000 samples), success rate, and BC / OVL against its own p̃ on a grid of [−π, π]².
Initialisation: EM on p̃ at Sobol points of the box (`pinvi.inference.starts`, method "em"; counted).
Same arguments, same numbers.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

QUANTILES = (5, 25, 50, 75, 95)
FULL = dict(components=10, steps=1000, samples=100, n_points=2 ** 16, grid=512, eval_samples=10000, panel=200)
QUICK = dict(components=5, steps=150, samples=40, n_points=2 ** 12, grid=128, eval_samples=4000, panel=100)


def parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/ik_projection")
    ap.add_argument("--quick", action="store_true", help="CI-sized study (K = 5, 150 steps, coarse grids)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--components", "-K", type=int)
    ap.add_argument("--family", choices=["gaussian", "banana"], default="gaussian",
                    help="mixture family (the paper's figure: gaussian)")
    ap.add_argument("--steps", type=int)
    ap.add_argument("--samples", type=int, help="samples per component and step")
    ap.add_argument("--verbose", action="store_true", help="also the fit loop's progress lines")
    return ap


def wrap(X):
    return (X + np.pi) % (2 * np.pi) - np.pi


def e_y(robot, Q):
    return C.frame_positions(robot, Q, "ee")[:, 1]


def quantile_row(label, err, radius):
    row = {"points": label, "n": len(err), "mean": float(np.mean(err)),
           "within_success_radius": float(np.mean(err <= radius))}
    for p, v in zip(QUANTILES, np.percentile(err, QUANTILES)):
        row[f"q{p}"] = float(v)
    return row


def run_fit(problem, cfg, args, label):
    from pinvi.evaluation import metrics

    G, _ = metrics.grid_points(problem.lower, problem.upper, cfg["grid"])
    grid_lp = problem.target.log_prob(G)                 # p̃ on the grid, once (not counted as fit evaluations)
    res = C.fit(problem, label=label, verbose=args.verbose, components=cfg["components"], family=args.family,
                steps=cfg["steps"], samples=cfg["samples"], start="em", n_points=cfg["n_points"], seed=args.seed)
    q, secs, evals, init_evals = res.model, res.seconds, res.evaluations, res.start_evaluations
    X, rep = C.sample_report(problem, q, cfg["eval_samples"], args.seed + 1)
    ok = np.logical_and.reduce(list(rep["per"].values()))
    g = metrics.grid_metrics(grid_lp, q.log_prob(G))
    row = {"problem": problem.name, "family": args.family, "components": cfg["components"], "seed": args.seed,
           "steps": res.steps, "samples_per_component": cfg["samples"], "evaluations": evals,
           "init_evaluations": init_evals, "seconds": secs, "neg_elbo": rep["neg_elbo"],
           "neg_elbo_stderr": rep["neg_elbo_stderr"], "success_rate": float(np.mean(ok)), "bc": g["bc"],
           "ovl": g["ovl"], "grid": f"{cfg['grid']}x{cfg['grid']}", "stopped": res.stopped or ""}
    C.log(f"[{label}] −ELBO {rep['neg_elbo']:.3f} ± {rep['neg_elbo_stderr']:.3f}, success {row['success_rate']:.3f}, "
          f"BC {g['bc']:.3f}, OVL {g['ovl']:.3f}")
    return q, X, row


def figure(path, line, ikp, q, X, XP, n_panel):
    import matplotlib.pyplot as plt
    from pinvi.figures import density_panel, grid

    lo, hi = ikp.lower, ikp.upper
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.3))
    density_panel(axes[0], line.target.log_prob, lo, hi, "(a) line2d: exp(−c(x)), iso-lines of c", n=n_panel)
    density_panel(axes[1], ikp.target.log_prob, lo, hi, "(b) p̃(x) ∝ N(e_y(P₂(x)) | 1.2, 0.01²) · box",
                  n=n_panel)
    density_panel(axes[2], q.log_prob, lo, hi,
                  f"(c) q ({q.family}, K = {q.n_components}): samples x (red), P₂(x) (cyan)", n=n_panel,
                  isolines=False)
    # the manifold e_y = 1.2 as a reference line on (c)
    xs, ys, P = grid(lo, hi, n_panel)
    ey = np.sin(P[:, 0]) + np.sin(P[:, 0] + P[:, 1])
    axes[2].contour(xs, ys, ey.reshape(n_panel, n_panel), levels=[1.2], colors="w", linewidths=0.6,
                    linestyles="--")
    m = min(400, len(X))
    axes[2].plot(X[:m, 0], X[:m, 1], ".", color="r", ms=2.5, alpha=0.6)
    Pw = wrap(XP[:m])
    axes[2].plot(Pw[:, 0], Pw[:, 1], ".", color="c", ms=2.5, alpha=0.8)
    for ax in axes:
        ax.set_xlabel("θ1")
        ax.set_ylabel("θ2")
    C.save_figure(fig, path)


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(argv)
    from pinvi.problems import make_problem, radius

    cfg = C.settings(args, QUICK, FULL)
    out = C.out_dir(args.out)
    total = C.Timer()
    ikp = make_problem("ik_projection")
    line = make_problem("line2d")
    robot, proj = ikp.robot, ikp.info["projection"]

    q, X, fit_ik = run_fit(ikp, cfg, args, "ik_projection")
    q_line, X_line, fit_line = run_fit(line, cfg, args, "line2d")
    QP, _ = proj(robot, X)
    XP = robot.to_x(QP)

    r_ik = radius(1) * 0.01                       # the ik_projection success radius on e_y(P₂(x))
    rows = [quantile_row("ik_projection q: x", np.abs(e_y(robot, robot.to_q(X)) - 1.2), r_ik),
            quantile_row("ik_projection q: P₂(x)", np.abs(e_y(robot, QP) - 1.2), r_ik),
            quantile_row("line2d q: x (reference)", np.abs(e_y(robot, robot.to_q(X_line)) - 1.2), r_ik)]
    for r in rows:
        r.update(seed=args.seed, components=cfg["components"], family=args.family)
    cols = ["points"] + [f"q{p}" for p in QUANTILES] + ["mean", "within_success_radius", "n", "components",
                                                       "family", "seed"]
    fcols = ["problem", "family", "components", "seed", "steps", "samples_per_component", "evaluations",
             "init_evaluations", "seconds", "neg_elbo", "neg_elbo_stderr", "success_rate", "bc", "ovl", "grid",
             "stopped"]
    C.write_csv(out / "fits.csv", [fit_ik, fit_line], fcols)
    notes = [f"|e_y − 1.2| in metres for {rows[0]['n']} samples of each q (seed {args.seed + 1}); "
             f"within_success_radius: share ≤ 2.58 · 0.01 = {r_ik:.4f} m (the ik_projection success radius).",
             "P₂: two damped Gauss–Newton steps on e_y (λ = 1e-3), problem.info['projection'].",
             "line2d's own q (σ = 0.05, no projection) is shown for scale.",
             "Fits: `pinvi.solve` (EM start, plain Adam; the settings in the table); BC / OVL against the fit's own p̃ "
             "on the grid of cell midpoints of [−π, π]² (the reverse-KL fit trades coverage for −ELBO on "
             "ik_projection, whose p̃ is broken by thin regions where P₂ fails).",
             f"Command: {C.command_line('ik_projection.py', argv)}; total {total():.1f} s."]
    extra = "## Fits\n\n" + C.markdown_table([fit_ik, fit_line], fcols)
    C.write_table(out, "table", rows, cols, "ik_projection (fig:ik_001): |e_y − 1.2| quantiles for samples of q",
                  notes, extra=extra)
    figure(out / "figure.png", line, ikp, q, X, XP, cfg["panel"])
    q.save(out / "model_ik_projection.npz", metadata={"problem": "ik_projection", "seed": args.seed})
    C.log(f"ik_projection: median |e_y(x) − 1.2| = {rows[0]['q50']:.4f}, "
          f"median |e_y(P₂(x)) − 1.2| = {rows[1]['q50']:.2e}; wrote {out} in {total():.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
