"""Warm-started inverse kinematics on warmik-talos and warmik-panda (benchmarks.md, "warm-start IK").

    python benchmarks/warm_start_ik.py                          # both problems; fits the models it lacks
    python benchmarks/warm_start_ik.py --problems warmik-panda --models /work/models
    python benchmarks/warm_start_ik.py --model panda7c=/work/models/panda7c/model.npz --out results/warm_start

Queries: 200 task parameters `default_rng(0).uniform(lo, hi, (200, 3))` in talos34c's / panda7c's box; the problem
is talos34c / panda7c at the query's y (its terms and success checks). One iteration is one damped Gauss–Newton /
Levenberg–Marquardt step on all terms (`pinvi.ik.solve_ik`, at most --max-iters). Starts:

* random: uniform in the joint box (Talos's base in talos34's seeding box, `TALOS_START`);
* posture: the SRDF's `default` (Panda) / half_sitting, x = 0 (Talos);
* q(x | y): one sample of the conditional model at the query's y (`pinvi fit panda7c` / `talos34c`);
* product: one sample of the product q_A(x) · N(y | T(x), σ²): q_A a mixture fitted once to the general constraints
  (talos34 without its gripper: feet, sole rotations, balance, limits, K = 50; panda7 without its gripper: the joint
  box, K = 100),
  the gripper objective linearised at each of its components (`pinvi.inference.warmstart.LinearisedProduct`).

Per start: success rate, iterations (median, p90, max), milliseconds per solve for single queries (each query
alone: its start drawn and solved) and amortised over batches of 100 (two batches), and evaluations per solve. The
times include drawing the start and exclude start-up (the first queries of each start are solved once untimed).
Models missing under --models (default pinvi-out, where `pinvi fit NAME` writes NAME/model.npz) are fitted with
their recipes and saved there (panda7c about 1 min, talos34c 2–4 min, the q_A models under a minute each).
"""

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

from pinvi.ik import solve_ik
from pinvi.inference.warmstart import (ConditionalStarts, LinearisedProduct, drop_terms, fitted_model,
                                       posture_starts, uniform_starts)
from pinvi.problems import TALOS_START, make_problem

ANCHOR = {"warmik-talos": [("GAN (Lembono et al. 2021)", 1.000, 2.2, 3.7), ("random (Lembono et al. 2021)", 0.806,
                                                                            8.8, 38.4)]}
SETUP = {"warmik-talos": dict(conditional="talos34c", general="talos34", posture="zero", components=50),
         "warmik-panda": dict(conditional="panda7c", general="panda7", posture="default", components=100)}


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def queries(problem, n=200):
    lo, hi = problem.sampler.lower, problem.sampler.upper
    return np.random.default_rng(0).uniform(lo, hi, (n, 3))


def random_box(problem):
    r = problem.robot
    lo, hi = r.lower.copy(), r.upper.copy()
    if r.free_flyer:
        lo[:6], hi[:6] = TALOS_START["base_box"]
    return lo, hi


def starts_for(name, problem, models, args):
    """{start name: f(Y, rng) -> X0}."""
    cfg = SETUP[name]
    lo, hi = random_box(problem)
    out = {"random": lambda Y, rng: uniform_starts(lo, hi, len(Y), rng),
           "posture": lambda Y, rng: posture_starts(problem.robot, len(Y), cfg["posture"])}
    path = Path(args.models)
    given = dict(args.model)
    cond = fitted_model(problem, given.get(cfg["conditional"], path / cfg["conditional"] / "model.npz"), log=log)
    out["q(x | y)"] = ConditionalStarts(cond)
    full = make_problem(cfg["general"])
    general = drop_terms(full, ["gripper"])
    qa = fitted_model(general, given.get(general.name, path / general.name / "model.npz"), log=log,
                      components=cfg["components"])
    gripper = {t.name: t for t in problem.target.terms}["gripper"].expert
    lp = LinearisedProduct(qa, full.target, "gripper", float(gripper.std))
    out["product"] = lambda Y, rng: lp.sample(Y, rng)
    models.update({"conditional": cond, "qa": qa, "product_precompute_s": lp.seconds})
    return out


def run_start(problem, start, Y, args, rng):
    n = len(Y)
    warm = min(5, n)
    for i in range(warm):                                    # start-up: imports, caches, first calls
        solve_ik(problem, start(Y[i:i + 1], rng), Y[i:i + 1], max_iters=args.max_iters)
    single, iters, ok, evals = [], [], [], []
    for i in range(n):
        t = time.perf_counter()
        r = solve_ik(problem, start(Y[i:i + 1], rng), Y[i:i + 1], max_iters=args.max_iters)
        single.append(time.perf_counter() - t)
        iters.append(r.iterations[0])
        ok.append(r.converged[0])
        evals.append(r.evaluations)
    batch, iters_b, ok_b = [], [], []
    for b in range(0, n, args.batch):
        Yb = Y[b:b + args.batch]
        t = time.perf_counter()
        rb = solve_ik(problem, start(Yb, rng), Yb, max_iters=args.max_iters)
        batch.append((time.perf_counter() - t) / len(Yb))
        iters_b.extend(rb.iterations)
        ok_b.extend(rb.converged)
    it = np.array(iters)
    return {"success": float(np.mean(ok)), "iters_median": float(np.median(it)),
            "iters_p90": float(np.percentile(it, 90)), "iters_max": int(it.max()), "iters_mean": float(it.mean()),
            "ms_single": 1e3 * float(np.median(single)), "ms_single_mean": 1e3 * float(np.mean(single)),
            "ms_batch": 1e3 * float(np.median(batch)), "evaluations_per_solve": float(np.mean(evals)),
            "batch_success": float(np.mean(ok_b)), "batch_iters_median": float(np.median(iters_b))}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", nargs="+", default=["warmik-talos", "warmik-panda"], choices=list(SETUP))
    ap.add_argument("--models", default="pinvi-out", help="folder of NAME/model.npz (missing ones are fitted)")
    ap.add_argument("--model", action="append", default=[], type=lambda s: tuple(s.split("=", 1)),
                    metavar="NAME=PATH", help="a saved model for NAME (panda7c, talos34c, panda7-without-gripper, "
                    "talos34-without-gripper)")
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--max-iters", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1, help="seed of the starts' draws")
    ap.add_argument("--out", help="folder for warm_start_ik.csv / .md")
    args = ap.parse_args()
    rows = []
    for name in args.problems:
        problem = make_problem(SETUP[name]["conditional"])
        Y = queries(problem, args.queries)
        models = {}
        starts = starts_for(name, problem, models, args)
        log(f"{name}: product precomputation (Jacobians, gains, factors of {models['qa'].n_components} components) "
            f"{1e3 * models['product_precompute_s']:.1f} ms, done once")
        for label, start in starts.items():
            res = run_start(problem, start, Y, args, np.random.default_rng(args.seed))
            rows.append({"problem": name, "start": label, **res})
            log(f"{name} {label:9s} success {res['success']:.3f}  iterations median {res['iters_median']:.0f} p90 "
                f"{res['iters_p90']:.0f} max {res['iters_max']}  ms/solve single {res['ms_single']:.2f} batch "
                f"{res['ms_batch']:.3f}")
    header = ["problem", "start", "success", "iters median", "iters p90", "iters max", "iters mean",
              "ms single (median)", "ms batch of 100", "evaluations / solve"]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for r in rows:
        start = r["start"].replace("|", "\\|")
        lines.append(f"| {r['problem']} | {start} | {r['success']:.3f} | {r['iters_median']:.0f} | "
                     f"{r['iters_p90']:.0f} | {r['iters_max']} | {r['iters_mean']:.2f} | {r['ms_single']:.2f} | "
                     f"{r['ms_batch']:.3f} | {r['evaluations_per_solve']:.2f} |")
    for name in args.problems:
        for label, s, it, ms in ANCHOR.get(name, ()):
            lines.append(f"| {name} | {label} | {s:.3f} | | | | {it} | {ms} | | |")
    print("\n".join(lines))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        with open(out / "warm_start_ik.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        (out / "warm_start_ik.md").write_text("Command: `python benchmarks/warm_start_ik.py " + " ".join(sys.argv[1:])
                                             + "`\n\n" + "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
