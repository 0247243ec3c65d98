#!/usr/bin/env python3
"""The paper's fig:nullspace on bimanual5: compatible targets, conflicting targets without and with priority.

    python scripts/nullspace.py                        # full study into results/nullspace
    python scripts/nullspace.py --quick --out tmp      # CI-sized

Cases (bimanual5, left arm = primary):
  (a) compatible targets;  (b) conflicting targets, no priority;  (c) conflicting targets, the right arm's
  gradient filtered through the null space of the left arm's chart Jacobian (priority=True);
  primary-only: conflicting targets with the left-arm expert alone (arms="left").
Every fit follows the target's own gradient (filtered in (c)); −ELBO is reported with the unfiltered log p̃
(target.log_prob). Fits: `pinvi.solve` with the bimanual5 recipe (K means at Sobol points of [−π, π]⁵ climbed by
Adam on the same (filtered) gradient, isotropic covariances, counted; plain Adam steps).

Table (table.csv / table.md): each arm's median task error ‖hand − target‖ over samples of q, success
rates, −ELBO ± standard error, evaluations, seconds. The requirement checked: (c)'s primary (left) error
≤ 1.1 × the primary-only fit's and below (b)'s. Figure: the planar robot for 30 samples per case
(torso grey, left arm blue, right arm orange), targets marked. Same arguments, same numbers.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

CASES = {                                  # name -> (title, make_problem options)
    "a": ("(a) compatible", dict(targets="compatible", priority=False)),
    "b": ("(b) conflicting, no priority", dict(targets="conflicting", priority=False)),
    "c": ("(c) conflicting, priority (right arm in the left's null space)", dict(targets="conflicting",
                                                                                  priority=True)),
    "primary": ("primary only (left arm alone)", dict(targets="conflicting", arms="left")),
}
FULL = dict(components=None, steps=None, samples=None, eval_samples=10000)
QUICK = dict(components=6, steps=300, samples=40, eval_samples=4000)
COLUMNS = ["case", "targets", "priority", "arms", "left_error_median", "right_error_median", "left_success",
           "right_success", "success_rate", "neg_elbo", "neg_elbo_stderr", "components", "steps",
           "samples_per_component", "evaluations", "init_evaluations", "seconds", "seed", "stopped"]


def parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/nullspace")
    ap.add_argument("--quick", action="store_true", help="CI-sized study (K = 6, 300 steps)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--components", "-K", type=int)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--samples", type=int, help="samples per component and step")
    ap.add_argument("--verbose", action="store_true", help="also the fit loop's progress lines")
    return ap


def hand_errors(problem, X):
    """‖hand − target‖ for both hands (N,), (N,), against the case's targets (problem.info)."""
    r = problem.robot
    _, F = C.forward(r, r.to_q(X), ["left_hand", "right_hand"])
    return (np.linalg.norm(F[:, 0, :2] - problem.info["left"], axis=1),
            np.linalg.norm(F[:, 1, :2] - problem.info["right"], axis=1))


def run_case(key, cfg, args):
    from pinvi.problems import make_problem

    title, options = CASES[key]
    problem = make_problem("bimanual5", **options)
    res = C.fit(problem, label=key, verbose=args.verbose, components=cfg["components"], steps=cfg["steps"],
                samples=cfg["samples"], seed=args.seed)
    q, secs, evals, init_evals = res.model, res.seconds, res.evaluations, res.start_evaluations
    X, rep = C.sample_report(problem, q, cfg["eval_samples"], args.seed + 1)
    el, er = hand_errors(problem, X)
    per = rep["per"]
    # success per arm against the case's targets (also for an arm without its expert)
    from pinvi.problems import radius
    rl, rr = radius(2) * 0.05, radius(2) * 0.05
    ok = np.logical_and.reduce(list(per.values()))
    row = {"case": title, "targets": options["targets"], "priority": options.get("priority", False),
           "arms": options.get("arms", "both"), "left_error_median": float(np.median(el)),
           "right_error_median": float(np.median(er)), "left_success": float(np.mean(el <= rl)),
           "right_success": float(np.mean(er <= rr)), "success_rate": float(np.mean(ok)),
           "neg_elbo": rep["neg_elbo"], "neg_elbo_stderr": rep["neg_elbo_stderr"],
           "components": res.model.n_components, "steps": res.steps,
           "samples_per_component": res.settings["recipe"]["samples"],
           "evaluations": evals, "init_evaluations": init_evals, "seconds": secs, "seed": args.seed,
           "stopped": res.stopped or ""}
    C.log(f"[{key}] left error {row['left_error_median']:.4f}, right error {row['right_error_median']:.4f}, "
          f"−ELBO {rep['neg_elbo']:.3f} ± {rep['neg_elbo_stderr']:.3f}")
    return problem, q, X, row


def figure(path, runs, n_draw=30):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs), 4.4))
    for ax, (key, (problem, q, X, row)) in zip(np.atleast_1d(axes), runs.items()):
        r = problem.robot
        Jp, F = C.forward(r, r.to_q(X[:n_draw]), ["left_hand", "right_hand"])
        # joints: 1 joint0 (origin), 2 joint1 (shoulder, left), 3 joint2 (left elbow), 4 joint3, 5 joint4
        for n in range(len(Jp)):
            P = Jp[n, :, :2]
            ax.plot([P[1, 0], P[2, 0]], [P[1, 1], P[2, 1]], "-", color="0.45", lw=1.2, alpha=0.5)
            ax.plot([P[2, 0], P[3, 0], F[n, 0, 0]], [P[2, 1], P[3, 1], F[n, 0, 1]], "-", color="C0", lw=1,
                    alpha=0.5)
            ax.plot([P[4, 0], P[5, 0], F[n, 1, 0]], [P[4, 1], P[5, 1], F[n, 1, 1]], "-", color="C1", lw=1,
                    alpha=0.5)
        left, right = problem.info["left"], problem.info["right"]
        ax.plot(*left, "x", color="C0", ms=10, mew=2.5)
        ax.plot(*right, "x", color="C1", ms=10, mew=2.5, alpha=1.0 if row["arms"] != "left" else 0.35)
        ax.plot(0, 0, "ks", ms=5)
        ax.set_xlim(-3.2, 3.2)
        ax.set_ylim(-3.2, 3.2)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_title(f"{row['case']}\nleft err {row['left_error_median']:.3f}, right err "
                     f"{row['right_error_median']:.3f}", fontsize=8)
    C.save_figure(fig, path)


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(argv)
    cfg = C.settings(args, QUICK, FULL)
    out = C.out_dir(args.out)
    total = C.Timer()
    runs = {key: run_case(key, cfg, args) for key in CASES}
    rows = [runs[k][3] for k in CASES]
    b, c, p = runs["b"][3], runs["c"][3], runs["primary"][3]
    ratio = c["left_error_median"] / p["left_error_median"]
    met = ratio <= 1.1 and c["left_error_median"] < b["left_error_median"]
    notes = [f"Errors: median over {cfg['eval_samples']} samples of q (seed {args.seed + 1}) of ‖hand − target‖ "
             "(metres), against the case's targets; primary-only has no right-arm expert (its right error is "
             "shown against the conflicting right target).",
             "Success: ‖hand − target‖ ≤ 3.03 · 0.05 per arm; success_rate: every expert of the case's target.",
             "−ELBO: unfiltered log p̃ (target.log_prob); (c) was fitted with the filtered gradient.",
             f"Requirement: (c) left error / primary-only left error = {ratio:.3f} (≤ 1.1) and (c) left "
             f"{c['left_error_median']:.4f} < (b) left {b['left_error_median']:.4f}: "
             f"{'met' if met else 'NOT met'}.",
             f"Command: {C.command_line('nullspace.py', argv)}; total {total():.1f} s."]
    C.write_table(out, "table", rows, COLUMNS, "bimanual5 (fig:nullspace): median task errors per arm", notes)
    (out / "requirement.txt").write_text(f"ratio_c_over_primary {ratio:.6f}\nc_left {c['left_error_median']:.6f}\n"
                                         f"b_left {b['left_error_median']:.6f}\nmet {met}\n")
    figure(out / "figure.png", runs)
    for k, (_, q, _, _) in runs.items():
        q.save(out / f"model_{k}.npz", metadata={"problem": "bimanual5", "seed": args.seed})
    C.log(f"nullspace: (c)/primary left error ratio {ratio:.3f}, (b) left {b['left_error_median']:.4f}, "
          f"(c) left {c['left_error_median']:.4f}: requirement {'met' if met else 'NOT met'}; "
          f"wrote {out} in {total():.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
