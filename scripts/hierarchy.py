#!/usr/bin/env python3
"""The paper's fig:COM_secondary on the hierarchy problem (Talos, soles projected by three IK steps).

    python scripts/hierarchy.py                        # full study into results/hierarchy
    python scripts/hierarchy.py --quick --out tmp      # CI-sized

Fits (Gaussian mixtures on the 34-D chart; every expert and check is evaluated at x̄ = P₃(x)):
  (a) no hierarchy: the gripper as a plain Gaussian expert, N(g | (0.1, 1.0, 1.0), 0.02²)
      (make_problem("hierarchy", unigauss=False)); this is also the "gripper fulfilled" combination;
  (b) hierarchy: the gripper as a Uni-Gauss expert π N(g, 0.02²) + (1 − π) N(g, 0.5²), π = 0.9;
  "gripper abandoned": the same primary experts with the gripper expert replaced by the Uni-Gauss expert's
      wide part N(g, 0.5²) (the problem's implementation of the "uniform" part).
Model selection (the paper's alternative for few tasks): p̃_UG = π p̃_fulfilled + (1 − π) p̃_abandoned exactly,
so the mass of each combination is π Z_f and (1 − π) Z_a; Z is estimated by exp(ELBO) (as the paper
says; a lower bound) and, for comparison, by importance sampling with the fitted q (log mean p̃/q).
The predicted share of samples of p̃_UG meeting all objectives is Σ_c mass_c · share_all(fit c), compared
with (b)'s share.

Fits: `pinvi.solve` with the hierarchy recipe (projected seeding with Laplace covariances, counted; plain Adam
with small steps) on each of the three targets; on (b) the recipe seeds half of the components with the gripper
objective met and half with it abandoned (the Uni-Gauss expert's two parts: components in both modes, equal
weights), so that the fit itself decides their weights.

Table (table.csv / table.md): per fit the share of samples meeting the primary objectives
(problem.info["primary"]: soles, sole rotations, balance, joint limits) and the share meeting all (plus the
gripper), −ELBO ± standard error, IS log Z, evaluations, seconds; model_selection.csv / .md. Figure: Talos
skeletons (joint placements of x̄ = P₃(x)) for samples of (a), (b) and the abandoned fit, coloured by whether
the gripper is met. Same arguments, same numbers.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

FULL = dict(components=None, steps=None, samples=None, eval_samples=10000, n_draw=15)
QUICK = dict(components=4, steps=30, samples=4, eval_samples=400, n_draw=6)
COLUMNS = ["case", "share_primary", "share_all", "share_gripper", "neg_elbo", "neg_elbo_stderr", "log_z_is",
           "ess", "weight_at_gripper", "components", "steps", "samples_per_component", "evaluations",
           "init_evaluations", "seconds", "eval_samples", "seed", "stopped"]
MS_COLUMNS = ["combination", "log_weight", "elbo", "log_mass_elbo", "mass_elbo", "log_z_is", "mass_is",
              "share_all_of_fit", "share_primary_of_fit"]
FRAMES = ["left_sole_link", "right_sole_link", "gripper_left_base_link"]


def parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/hierarchy")
    ap.add_argument("--quick", action="store_true", help="CI-sized study (K = 4, 25 steps, 400 samples)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--components", "-K", type=int, help="components (default: the recipe's 8)")
    ap.add_argument("--steps", type=int, help="steps (default: the recipe's 400)")
    ap.add_argument("--samples", type=int, help="samples per component and step (default: the recipe's 10)")
    ap.add_argument("--eval-samples", type=int, help="samples of q for the table (default 10 000; quick 400)")
    ap.add_argument("--verbose", action="store_true", help="also the fit loop's progress lines")
    return ap


def problems():
    """(a) flat, (b) Uni-Gauss, and the abandoned problem (wide gripper expert), sharing one robot/projection."""
    from pinvi.experts import Gaussian
    from pinvi.problems import HIERARCHY_GRIPPER, Problem, make_problem, talos34_terms
    from pinvi.target import Target

    pa = make_problem("hierarchy", unigauss=False)
    pb = make_problem("hierarchy", unigauss=True)
    ug = next(t.expert for t in pb.target.terms if t.name == "gripper")
    proj = pa.info["projection"]
    terms, checks = talos34_terms(pa.robot, gripper=HIERARCHY_GRIPPER, sole_std=0.001, rot_std=0.005, at=proj,
                                  gripper_expert=Gaussian(HIERARCHY_GRIPPER, std=float(ug.wide.std)))
    pw = Problem("hierarchy-abandoned", pa.robot, Target(pa.robot, terms, name="hierarchy-abandoned"), pa.lower,
                 pa.upper, checks, "hierarchy with the gripper expert replaced by the Uni-Gauss wide part",
                 dict(pa.info), recipe=pa.recipe)
    return pa, pb, pw, float(ug.weight)


def summarise(problem, q, n, seed):
    X, rep = C.sample_report(problem, q, n, seed)
    per = rep["per"]
    prim = np.logical_and.reduce([per[k] for k in problem.info["primary"]])
    allok = np.logical_and.reduce(list(per.values()))
    # weight of the components whose mean meets the gripper check (at its projection)
    _, per_means = C.evaluate_samples(problem, q.means)
    return X, rep, {"share_primary": float(np.mean(prim)), "share_all": float(np.mean(allok)),
                    "share_gripper": float(np.mean(per["gripper"])), "neg_elbo": rep["neg_elbo"],
                    "neg_elbo_stderr": rep["neg_elbo_stderr"], "log_z_is": rep["log_z_is"], "ess": rep["ess"],
                    "weight_at_gripper": float(np.sum(q.weights[per_means["gripper"]])),
                    "gripper_ok": per["gripper"], "eval_samples": n}


def figure(path, runs, n_draw):
    import matplotlib.pyplot as plt
    from pinvi.problems import HIERARCHY_GRIPPER, SUPPORT

    fig = plt.figure(figsize=(5.0 * len(runs), 5.2))
    for i, (title, problem, X, ok) in enumerate(runs):
        ax = fig.add_subplot(1, len(runs), i + 1, projection="3d")
        r = problem.robot
        Qb, _ = problem.info["projection"](r, X[:n_draw])
        segs = C.skeleton_segments(r, Qb, FRAMES)
        good = ok[:n_draw]
        C.draw_skeletons(ax, segs[good], color="C2", alpha=0.5)
        C.draw_skeletons(ax, segs[~good], color="0.35", alpha=0.4)
        g = HIERARCHY_GRIPPER
        ax.scatter([g[0]], [g[1]], [g[2]], marker="*", s=120, color="C3")
        S = np.vstack([SUPPORT, SUPPORT[:1]])
        ax.plot(S[:, 0], S[:, 1], np.zeros(len(S)), "-", color="C1", lw=1)
        C.set_equal_3d(ax, np.vstack([segs.reshape(-1, 3), g[None]]))
        ax.view_init(elev=15, azim=-20)
        ax.set_title(f"{title}\n{int(good.sum())}/{len(good)} drawn meet the gripper (green)", fontsize=8)
    C.save_figure(fig, path)


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(argv)
    from pinvi import solve

    cfg = C.settings(args, QUICK, FULL)
    out = C.out_dir(args.out)
    total = C.Timer()
    pa, pb, pw, pi = problems()
    K = cfg["components"] or pa.recipe.components
    over = dict(components=K, steps=cfg["steps"], samples=cfg["samples"], seed=args.seed, progress=args.verbose,
                evaluate=False)

    rows, fitted = [], {}
    for key, title, problem in (("a", "(a) no hierarchy (gripper Gaussian) = gripper fulfilled", pa),
                                ("b", "(b) hierarchy (gripper Uni-Gauss, π = 0.9)", pb),
                                ("w", "gripper abandoned (wide part only)", pw)):
        res = solve(problem, **over)
        q = res.model
        t = C.Timer()
        X, rep, s = summarise(problem, q, cfg["eval_samples"], args.seed + 1)
        C.log(f"[{key}] primary {s['share_primary']:.3f}, all {s['share_all']:.3f}, −ELBO {s['neg_elbo']:.2f} ± "
              f"{s['neg_elbo_stderr']:.2f}, IS log Z {s['log_z_is']:.2f} ({res.seconds:.1f} s fit, evaluation "
              f"{t():.1f} s)")
        row = {"case": title, **{k: v for k, v in s.items() if k != "gripper_ok"}, "components": K,
               "steps": res.steps, "samples_per_component": res.settings["recipe"]["samples"],
               "evaluations": res.evaluations, "init_evaluations": res.start_evaluations, "seconds": res.seconds,
               "seed": args.seed, "stopped": res.stopped or ""}
        rows.append(row)
        fitted[key] = (title, problem, q, X, s)
        q.save(out / f"model_{key}.npz", metadata={"problem": problem.name, "seed": args.seed})

    # ---- model selection: masses π Z_f and (1 − π) Z_a from the ELBOs (and from IS)
    ra, rb, rw = rows
    comb = [("gripper fulfilled: π · p̃(primary) · N(g, 0.02²)", np.log(pi), ra),
            ("gripper abandoned: (1 − π) · p̃(primary) · N(g, 0.5²)", np.log1p(-pi), rw)]
    lm_elbo = np.array([lw - r["neg_elbo"] for _, lw, r in comb])
    lm_is = np.array([lw + r["log_z_is"] for _, lw, r in comb])
    m_elbo = np.exp(lm_elbo - lm_elbo.max())
    m_elbo /= m_elbo.sum()
    m_is = np.exp(lm_is - lm_is.max())
    m_is /= m_is.sum()
    ms_rows = []
    for (name, lw, r), le, me, mi in zip(comb, lm_elbo, m_elbo, m_is):
        ms_rows.append({"combination": name, "log_weight": lw, "elbo": -r["neg_elbo"], "log_mass_elbo": le,
                        "mass_elbo": me, "log_z_is": r["log_z_is"], "mass_is": mi,
                        "share_all_of_fit": r["share_all"], "share_primary_of_fit": r["share_primary"]})
    pred_all_elbo = float(sum(m * r["share_all"] for m, (_, _, r) in zip(m_elbo, comb)))
    pred_all_is = float(sum(m * r["share_all"] for m, (_, _, r) in zip(m_is, comb)))
    pred_prim_elbo = float(sum(m * r["share_primary"] for m, (_, _, r) in zip(m_elbo, comb)))
    ms_rows.append({"combination": "predicted for p̃_UG (Σ mass · share of the fit)",
                    "mass_elbo": float(m_elbo.sum()), "mass_is": float(m_is.sum()),
                    "share_all_of_fit": pred_all_elbo, "share_primary_of_fit": pred_prim_elbo})
    ms_rows.append({"combination": "predicted share_all with the IS masses", "share_all_of_fit": pred_all_is})
    ms_rows.append({"combination": "(b) Uni-Gauss fit, its own samples", "share_all_of_fit": rb["share_all"],
                    "share_primary_of_fit": rb["share_primary"], "mass_elbo": rb["weight_at_gripper"]})
    C.write_csv(out / "model_selection.csv", ms_rows, MS_COLUMNS)

    notes = [f"Shares over {cfg['eval_samples']} samples of each q (seed {args.seed + 1}), every check at x̄ = P₃(x); "
             "primary = " + ", ".join(pa.info["primary"]) + "; all = primary + gripper (‖g − target‖ ≤ 0.067 m).",
             "−ELBO ± standard error from the same samples; log_z_is = log mean exp(log p̃ − log q), ess its "
             "effective sample size; weight_at_gripper: total weight of the components whose mean meets the "
             "gripper check.",
             f"K = {K} Gaussian, the hierarchy recipe ({pa.recipe.summary()}; steps, S as in the table); "
             "evaluations include the seeding (for (b): both seed sets).",
             f"Command: {C.command_line('hierarchy.py', argv)}; total {total():.1f} s."]
    ms_md = ("## Model selection (one fit per combination of fulfilled / abandoned gripper)\n\n"
             + C.markdown_table(ms_rows, MS_COLUMNS) + "\n\n"
             f"- mass_elbo ∝ exp(log π_c + ELBO_c) (π_c = π = {pi} or 1 − π), normalised; mass_is the same with the "
             "importance-sampling log Z. For the row '(b) Uni-Gauss fit', mass_elbo holds (b)'s total weight of "
             "components at the gripper.\n"
             f"- Predicted share meeting all: {pred_all_elbo:.4f} (ELBO masses), {pred_all_is:.4f} (IS masses); "
             f"(b)'s own share: {rb['share_all']:.4f}.")
    C.write_table(out, "table", rows, COLUMNS,
                  "hierarchy (fig:COM_secondary): shares of samples meeting the primary objectives and all", notes,
                  extra=ms_md)
    (out / "model_selection.md").write_text("# hierarchy: model selection\n\n" + ms_md + "\n")
    figure(out / "figure.png", [(fitted[k][0], fitted[k][1], fitted[k][3], fitted[k][4]["gripper_ok"])
                                for k in ("a", "b", "w")], cfg["n_draw"])
    C.log(f"hierarchy: (a) all {ra['share_all']:.3f} primary {ra['share_primary']:.3f}; (b) all {rb['share_all']:.3f} "
          f"primary {rb['share_primary']:.3f}; predicted all {pred_all_elbo:.4f}; wrote {out} in {total():.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
