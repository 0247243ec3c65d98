"""Warm-starting IK (the paper's §Warm-starting inverse kinematics): intersecting objective sets as a product of
Gaussian mixtures, and polishing conditional samples by a few IK steps.

    python scripts/warm_start.py                              # both studies, into results/warm_start/
    python scripts/warm_start.py --study polish --models /work/models
    python scripts/warm_start.py --quick --out /tmp/ws        # CI-sized: small models, few targets

**product** (talos34 = A ∩ B): q_A is a mixture fitted once to the general constraints A (talos34 without its gripper:
soles, sole rotations, balance, joint limits; K_A = --components-a), B the left gripper at (0.1, 0.5, 1.0), σ 0.02.
Against a direct fit of A ∩ B (`pinvi.solve(talos34)`, its recipe, timed in the same run):
  - product with q_B fitted alone (the gripper, the joint limits and a soft base box, `pinvi.solve` with the automatic
    recipe; K_B = 50), `pinvi.distributions.product.product` pruned to 50 components;
  - product with the gripper as a joint-space preference linearised at each component of q_A
    (`LinearisedProduct.at`, closed form), and iterated (3 re-linearisations at the updated means);
  - for K_A > 50 the iterated product pruned to its 50 heaviest components;
  - that product (≤ 50 components) with each component's covariance scaled by the factor a locally quadratic model
    of the target prefers (`scale_components`: Stein's lemma, 2 × 64 samples per component), then its weights moved
    to the ELBO's optimum for these components (`reweight_components`: one mirror-descent step, 64 samples per
    component). (A short VI refinement from there, 60–100 whitened Adam steps, made it worse: not listed.)
  - from there, 60 natural-gradient steps through `pinvi.solve` (`GivenStart`, the talos34 recipe's rule iBLR with
    S = 20 but β = 0.3 and the weights free, its other settings as they are: 0.9 T, spread bonus, two final splits);
  - the product fitted per component by expected Gauss–Newton (`LinearisedProduct.variational`: from the iterated
    product, 5 damped natural-gradient rounds with the gripper's Gauss–Newton curvature averaged over 16 antithetic
    samples of each component, weights from each component's ELBO), all K_A components; then its weights moved to
    the ELBO's optimum against the whole target (`reweight_components`, 32 samples per component); and the same
    pruned to its 50 heaviest components before the re-weighting.
−ELBO (± standard error), success and spread from 10 000 fresh samples against the A ∩ B target (`Problem.evaluate`);
seconds are the work done for this objective (q_A is precomputed once: its fit time is listed separately).

**polish** (panda7c, talos34c, talos34f): for --heldout task parameters never used in training (the stream of
`ConditionalProblem.evaluate`), --samples samples of q(x | y) and the same samples after at most 1, 2, 3 IK steps
(`pinvi.ik.solve_ik`, the problem's success checks): success rate, spread (per-joint std over the 1-DoF joints, mean)
of all raw samples, of the valid raw ones and of the valid polished ones, and milliseconds for sampling + polishing.

Models are read from --models (NAME/model.npz, as `pinvi fit NAME --out DIR/NAME` writes them); missing ones are
fitted with their recipes and saved there (panda7c about 1 min, talos34c / talos34f 2–6 min, q_A 1–5 min).
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from _common import command_line, load_note, log, out_dir, write_table
from pinvi import solve
from pinvi.distributions.product import product
from pinvi.evaluation import metrics
from pinvi.experts import SoftBox
from pinvi.ik import solve_ik
from pinvi.inference.recipes import GivenStart
from pinvi.inference.rules import IBLR
from pinvi.inference.warmstart import (LinearisedProduct, drop_terms, fitted_model, reweight_components,
                                       scale_components)
from pinvi.problems import TALOS_GRIPPER, TALOS_START, make_problem
from pinvi.target import Target, Term
from pinvi.transformations.joints import JointCoordinates

def parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--study", default="product,polish", help="comma-separated: product, polish")
    ap.add_argument("--out", default="results/warm_start")
    ap.add_argument("--models", default="pinvi-out", help="folder of NAME/model.npz (missing models are fitted)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="CI-sized: small models, few held-out targets")
    ap.add_argument("--components-a", default="50,200", help="K_A of the q_A models (comma-separated)")
    ap.add_argument("--heldout", type=int, default=50)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--problems", default="panda7c,talos34c,talos34f")
    return ap


def model_path(folder, name):
    return Path(folder) / name / "model.npz"


def timed_model(problem, folder, name, quick, **settings):
    """fitted_model with its fit seconds remembered beside it (fit.json)."""
    path = model_path(folder, name)
    side = path.parent / "fit.json"
    if quick:
        settings = dict(settings, components=min(settings.get("components") or 8, 8), steps=20)
    t0 = time.perf_counter()
    fresh = not path.is_file()
    model = fitted_model(problem, path, log=log, **settings)
    if fresh:
        side.write_text(json.dumps({"seconds": time.perf_counter() - t0, "settings": {k: str(v) for k, v in
                                                                                       settings.items()}}))
    seconds = json.loads(side.read_text())["seconds"] if side.is_file() else float("nan")
    return model, seconds


def figures(problem, q, seed, n):
    e = problem.evaluate(q, seed=seed, n=n)
    return {"neg_elbo": e["neg_elbo"], "neg_elbo_stderr": e["neg_elbo_stderr"], "success": e["success_rate"],
            "spread": e["spread"], "components": q.n_components}


def gripper_alone(full):
    """B alone: the gripper objective with the joint limits and a soft box on the free-flyer base (talos34's seeding
    box, σ 0.05), so that the density is proper."""
    r = full.robot
    terms = {t.name: t for t in full.target.terms}
    lo, hi = (np.asarray(b, float) for b in TALOS_START["base_box"])
    base = Term(JointCoordinates(list(range(6))), SoftBox(lo, hi, 0.05), name="base_box")
    target = Target(r, [terms["gripper"], terms["joint_limits"], base], name="talos-gripper-alone")
    from dataclasses import replace
    return replace(full, name="talos-gripper-alone", target=target,
                   checks={k: full.checks[k] for k in ("gripper", "joint_limits")}, recipe=None,
                   figures=None, description="Talos, left gripper alone (joint limits, soft base box)")


def product_study(args, out):
    full = make_problem("talos34")
    A = drop_terms(full, ["gripper"])
    y = TALOS_GRIPPER
    std = 0.02
    n_eval = 2000 if args.quick else 10000
    rows = []
    load_start = os.getloadavg()
    log("[product] direct fit of A ∩ B (talos34, its recipe)")
    t0 = time.perf_counter()
    direct = solve(full, seed=args.seed, progress=False, evaluate=False, **({"steps": 20, "components": 8}
                                                                             if args.quick else {}))
    t_direct = time.perf_counter() - t0
    rows.append({"method": "direct fit of A ∩ B", "K_A": "", **figures(full, direct.model, args.seed, n_eval),
                 "seconds": t_direct, "evaluations": direct.evaluations})
    log(f"[product] direct: {t_direct:.1f} s, −ELBO {rows[-1]['neg_elbo']:.2f}")
    B = gripper_alone(full)
    t0 = time.perf_counter()
    fit_b = solve(B, components=8 if args.quick else 50, seed=args.seed, progress=False, evaluate=False,
                  **({"steps": 20} if args.quick else {}))
    qb, t_qb = fit_b.model, time.perf_counter() - t0
    for K in [int(k) for k in args.components_a.split(",")]:
        name = "talos34-without-gripper" + ("" if K == 50 else f"-K{K}")
        qa, t_qa = timed_model(A, args.models, name, args.quick, components=K)
        K = qa.n_components
        a_fig = figures(A, qa, args.seed, n_eval)
        log(f"[product] q_A K={K}: on A −ELBO {a_fig['neg_elbo']:.2f}, success {a_fig['success']:.3f}; fitted in "
            f"{t_qa:.0f} s (once)")
        note = f"q_A precomputed once: {t_qa:.0f} s"

        def add(method, q, seconds, evaluations, info=None, extra=""):
            row = {"method": method, "K_A": K, **figures(full, q, args.seed, n_eval), "seconds": seconds,
                   "evaluations": evaluations, "mass_dropped": None if info is None else info.mass_dropped,
                   "note": (note + extra)}
            rows.append(row)
            log(f"[product] K_A={K} {method}: −ELBO {row['neg_elbo']:.2f} ± {row['neg_elbo_stderr']:.2f}, success "
                f"{row['success']:.3f}, {seconds:.3f} s")

        t0 = time.perf_counter()
        q, info = product(qa, qb, max_components=50, return_info=True)
        add("product with q_B fitted alone", q, time.perf_counter() - t0 + t_qb, fit_b.evaluations, info,
            f"; includes fitting q_B ({t_qb:.1f} s)")
        t0 = time.perf_counter()
        lp = LinearisedProduct(qa, full.target, "gripper", std)
        q, info = lp.at(y, return_info=True)
        add("product, gripper linearised (closed form)", q, time.perf_counter() - t0, K, info)
        t0 = time.perf_counter()
        lp = LinearisedProduct(qa, full.target, "gripper", std)
        q, info = lp.at(y, iterations=3, return_info=True)
        t_it = time.perf_counter() - t0
        add("product, gripper linearised, iterated ×3", q, t_it, 4 * K, info)
        if K > 50:
            t0 = time.perf_counter()
            lp = LinearisedProduct(qa, full.target, "gripper", std)
            q, info = lp.at(y, iterations=3, max_components=50, return_info=True)
            t_it = time.perf_counter() - t0
            add("  pruned to 50 components", q, t_it, 4 * K, info)
        t0 = time.perf_counter()
        qs, c = scale_components(q, full.target, n=64, rounds=2, rng=np.random.default_rng([args.seed, 5]))
        t_sc = t_it + time.perf_counter() - t0
        ev_sc = 4 * K + 2 * 64 * q.n_components
        add("  + per-component covariance scale", qs, t_sc, ev_sc, info,
            f"; scales c_k: median {np.median(c):.2f}, 10–90 % {np.percentile(c, 10):.2f}–{np.percentile(c, 90):.2f}")
        t0 = time.perf_counter()
        qw = reweight_components(qs, full.target, n=64, rounds=1, rng=np.random.default_rng([args.seed, 6]))
        t_w, ev_w = t_sc + time.perf_counter() - t0, ev_sc + 64 * qs.n_components
        add("  + weights re-estimated", qw, t_w, ev_w, info)
        t0 = time.perf_counter()
        steps = 2_000 if args.quick else 60_000
        refined = solve(full, start=GivenStart(model=qw, evaluations=ev_w), rule=IBLR(samples=20, beta=0.3),
                        evaluations=ev_w + steps, weight_freeze=0.0, seed=args.seed, progress=False, evaluate=False)
        add(f"  + iBLR, {steps // 1000} k evaluations (β 0.3, weights free)", refined.model,
            t_w + time.perf_counter() - t0, refined.evaluations, info,
            f"; {refined.model.n_components} components after the recipe's final splits")
        for keep in (None, 50) if K > 50 else (None,):
            t0 = time.perf_counter()
            lp = LinearisedProduct(qa, full.target, "gripper", std)
            qv, info_v = lp.variational(y, rounds=5, n=16, beta=0.7, iterations=3, max_components=keep,
                                        rng=np.random.default_rng([args.seed, 8]), return_info=True)
            t_v, ev_v = time.perf_counter() - t0, K + info_v.evaluations
            if keep is None:
                add("product, gripper fitted per component (expected Gauss–Newton ×5)", qv, t_v, ev_v, info_v,
                    f"; log-normaliser bound {info_v.log_normaliser:.2f}")
            t0 = time.perf_counter()
            qvw = reweight_components(qv, full.target, n=32, rounds=1, rng=np.random.default_rng([args.seed, 9]))
            add("  + weights re-estimated" if keep is None else "  pruned to 50, + weights re-estimated", qvw,
                t_v + time.perf_counter() - t0, ev_v + 32 * qv.n_components, info_v)
    for r in rows:
        r["seconds_vs_direct"] = r["seconds"] / t_direct
        r["evaluations_vs_direct"] = r["evaluations"] / rows[0]["evaluations"]
        r["gap_nats"] = r["neg_elbo"] - rows[0]["neg_elbo"]
    cols = ["method", "K_A", "components", "neg_elbo", "neg_elbo_stderr", "gap_nats", "success", "spread", "seconds",
            "seconds_vs_direct", "evaluations", "evaluations_vs_direct", "mass_dropped", "note"]
    heads = ["method", "K_A", "K", "−ELBO", "±", "gap (nats)", "success", "spread", "seconds", "÷ direct",
             "evaluations", "evaluations ÷ direct", "mass dropped", "note"]
    write_table(out, "product", rows, cols, "Product of mixtures: q_A (talos34 without its gripper) ∩ the left "
                "gripper, against a direct fit of A ∩ B (talos34)",
                notes=[f"Command: `{command_line('warm_start.py', sys.argv[1:])}`",
                       load_note(load_start),
                       f"−ELBO against the A ∩ B target (talos34, T = 1) from {n_eval} fresh samples, seed {args.seed}.",
                       "gap: −ELBO minus the direct fit's (acceptance: within 2 nats at ≤ 1/10 of its seconds); "
                       "seconds and evaluations are those of the work for this objective (q_A's fit not included)."],
                headers=heads)
    return rows


def polish_study(args, out):
    rows = []
    load_start = os.getloadavg()
    n_y = 3 if args.quick else args.heldout
    n = 200 if args.quick else args.samples
    for name in args.problems.split(","):
        problem = make_problem(name)
        model, _ = timed_model(problem, args.models, name, args.quick)
        Y = problem.sampler(n_y, np.random.default_rng([args.seed, 2024]))
        joints = problem.robot.actuated
        per = {k: [] for k in (0, 1, 2, 3)}
        for i, y in enumerate(Y):
            rng = np.random.default_rng([args.seed, 11, i])
            t0 = time.perf_counter()
            raw = model.sample(y, n, rng)
            t_sample = time.perf_counter() - t0
            ok, _ = problem.success(raw, y)
            sp_all = metrics.spread(raw)["per_coordinate"][joints].mean()
            sp_ok = metrics.spread(raw, ok)["per_coordinate"][joints].mean() if ok.sum() > 1 else np.nan
            per[0].append((ok.mean(), sp_all, sp_ok, sp_ok, 1e3 * t_sample, 0.0))
            for iters in (1, 2, 3):
                t0 = time.perf_counter()
                res = solve_ik(problem, raw, y, max_iters=iters)
                t_ik = time.perf_counter() - t0
                sp = metrics.spread(res.X, res.converged)["per_coordinate"][joints].mean() \
                    if res.converged.sum() > 1 else np.nan
                per[iters].append((res.success_rate, sp_all, sp_ok, sp, 1e3 * (t_sample + t_ik),
                                   float(np.mean(res.iterations))))
        for iters, vals in per.items():
            v = np.array(vals, float)
            rows.append({"problem": name, "ik_steps": iters, "targets": n_y, "samples": n,
                         "success": float(v[:, 0].mean()), "success_min": float(v[:, 0].min()),
                         "spread_raw": float(np.nanmean(v[:, 1])), "spread_raw_valid": float(np.nanmean(v[:, 2])),
                         "spread": float(np.nanmean(v[:, 3])),
                         "spread_ratio": float(np.nanmedian(v[:, 3] / v[:, 1])),
                         "ms": float(np.median(v[:, 4])), "mean_steps": float(v[:, 5].mean())})
            r = rows[-1]
            log(f"[polish] {name} ≤{iters} steps: success {r['success']:.4f} (min {r['success_min']:.3f}), spread "
                f"{r['spread']:.3f} vs raw {r['spread_raw']:.3f} (ratio {r['spread_ratio']:.3f}), {r['ms']:.1f} ms")
    cols = ["problem", "ik_steps", "targets", "samples", "success", "success_min", "spread_raw", "spread_raw_valid",
            "spread", "spread_ratio", "ms", "mean_steps"]
    heads = ["problem", "IK steps (at most)", "held-out y", "samples per y", "success (mean)", "success (worst y)",
             "spread, raw", "spread, raw valid", "spread, valid after", "spread ratio (median)",
             "ms per y (sample + polish)", "mean steps"]
    write_table(out, "polish", rows, cols, "Polished conditional samples: q(x | y) then a few IK steps",
                notes=[f"Command: `{command_line('warm_start.py', sys.argv[1:])}`",
                       load_note(load_start),
                       "Held-out task parameters: `problem.sampler(n, default_rng([seed, 2024]))` (never drawn in "
                       "training); the same raw samples are polished with at most 1, 2, 3 steps (0: raw).",
                       "Spread: per-joint standard deviation over the 1-DoF joints, mean; ratio = after / all raw."],
                headers=heads)
    return rows


def main():
    args = parser().parse_args()
    out = out_dir(args.out)
    studies = args.study.split(",")
    unknown = sorted(set(studies) - {"product", "polish"})
    if unknown:
        raise SystemExit(f"unknown studies {unknown}; choose among product, polish")
    if "polish" in studies:
        polish_study(args, out)
    if "product" in studies:
        product_study(args, out)
    log(f"wrote {out}")


if __name__ == "__main__":
    main()
