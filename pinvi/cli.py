"""The `pinvi` command: `pinvi fit [PROBLEM] ...` fits a mixture to a named problem and writes its results.

    pinvi fit                                  # line2d, banana K = 20, EM start, into ./pinvi-out/line2d
    pinvi fit planar4 --family gaussian --components 50 --seed 1 --steps 3000 --out results/p4
    pinvi fit talos34f --steps 2000            # a conditional problem: q(x | y) over its task parameters
    pinvi problems                             # the problem names

Output folder: model.npz (the mixture, see README), metrics.json, history.csv, figure.png (unconditional
problems). For a conditional problem (panda7c, talos34c, talos34f): `seed_conditional`, then `fit_conditional`
(whitened steps); metrics.json holds the figures at 10 held-out task parameters (success, gripper error, −ELBO,
ms for 1000 samples); `scripts/conditional.py` runs the full evaluation.
Exit codes: 0 done, 2 bad arguments, 3 the fit stopped on a non-finite number (results still written).
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

# per-problem defaults for the main job (overridden by the command-line options)
DEFAULTS = {
    "line2d": dict(family="banana", components=20, steps=500, samples=100, init="em"),
    "planar4": dict(family="gaussian", components=40, steps=3000, samples=40),
    "panda7": dict(family="gaussian", components=10, steps=1500, samples=40),
    "talos34": dict(family="gaussian", components=50, steps=300, samples=20),
    "bimanual5": dict(family="gaussian", components=10, steps=1500, samples=40),
    "ik_projection": dict(family="gaussian", components=10, steps=1000, samples=100, init="em"),
    "hierarchy": dict(family="gaussian", components=20, steps=300, samples=20),
    "obstacles": dict(family="gaussian", components=10, steps=800, samples=20),
}
class UsageError(Exception):
    pass


def _positive_int(name):
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"{name} must be at least 1, got {v}")
        return v
    return parse


def parser():
    ap = argparse.ArgumentParser(prog="pinvi", description="Distributions of robot configurations by "
                                 "variational inference with mixture models.")
    sub = ap.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fit", help="fit a mixture to a named problem and write model, metrics, history, figure")
    f.add_argument("problem", nargs="?", default="line2d", help="problem name (default: line2d)")
    f.add_argument("--family", choices=["gaussian", "banana"])
    f.add_argument("--components", "-K", type=_positive_int("--components"))
    f.add_argument("--steps", type=_positive_int("--steps"))
    f.add_argument("--samples", type=_positive_int("--samples"), help="samples per component and step")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--init", choices=["box", "em"], help="initial mixture: Sobol means in the box, or EM on p̃ "
                   "at 2^16 Sobol points (low-dimensional problems; default for line2d and ik_projection)")
    f.add_argument("--out", help="output folder (default: pinvi-out/PROBLEM)")
    f.add_argument("--time-budget", type=float, help="stop the fit after this many seconds")
    f.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.npz if present")
    f.add_argument("--quiet", action="store_true", help="no progress lines")
    sub.add_parser("problems", help="list the problem names")
    return ap


def _writable(folder):
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / ".pinvi-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"cannot write to output folder {str(folder)!r}: {exc.strerror or exc}") from None
    return folder


def run_fit(args, out=None):
    out = out or sys.stderr
    from pinvi import metrics
    from pinvi.figures import fit_figure
    from pinvi.fit import fit
    from pinvi.initialise import initial_mixture
    from pinvi.problems import PROBLEMS, make_problem

    from pinvi.problems_conditional import PROBLEMS as CONDITIONAL

    if args.problem in CONDITIONAL:                 # training settings: problem.info["training"]
        return run_fit_conditional(args, out)
    if args.problem not in PROBLEMS:
        raise UsageError(f"unknown problem {args.problem!r}; problems: {', '.join([*PROBLEMS, *CONDITIONAL])}")
    d = DEFAULTS[args.problem]
    family = args.family or d["family"]
    K = args.components or d["components"]
    steps = args.steps or d["steps"]
    samples = args.samples or d["samples"]
    folder = _writable(args.out or os.path.join("pinvi-out", args.problem))
    t0 = time.perf_counter()
    problem = make_problem(args.problem)
    init = args.init or d.get("init", "box")
    mixture, init_evals = initial_mixture(problem, K, family, seed=args.seed, method=init)
    if not args.quiet:
        print(f"pinvi fit {args.problem}: {family} K = {K}, {steps} steps, {samples} samples per component, "
              f"{init} initialisation ({init_evals} evaluations), seed {args.seed} -> {folder}", file=out)
    result = fit(problem.target, mixture, steps=steps, samples=samples, seed=args.seed,
                 time_budget=args.time_budget, progress=not args.quiet, evaluations_offset=init_evals,
                 checkpoint=folder / "checkpoint.npz", resume=args.resume, out=out)
    fit_seconds = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed + 1)
    report = {"problem": args.problem, "family": family, "components": K, "seed": args.seed, "init": init,
              "steps": result.steps, "samples_per_component": samples, "evaluations": result.evaluations,
              "fit_seconds": fit_seconds, "stopped": result.stopped}
    if result.stopped is None or result.steps > 0:
        ne = metrics.neg_elbo(mixture, problem.target, n=10000, rng=rng)
        report.update(neg_elbo=ne.value, neg_elbo_stderr=ne.stderr, entropy=ne.entropy)
        S = mixture.sample(10000, rng)
        ok, per = problem.success(S)
        report["success_rate"] = float(ok.mean())
        report["success_per_expert"] = {k: float(v.mean()) for k, v in per.items()}
        if args.problem == "line2d":
            g = metrics.grid_metrics(problem.target.log_prob, mixture.log_prob, problem.lower, problem.upper)
            report.update({k: g[k] for k in ("bc", "ovl", "d_half", "paper_d")})
    mixture.save(folder / "model.npz", metadata={"problem": args.problem, "seed": args.seed,
                                                  "q_ref": problem.robot.q_ref})
    result.save_history(folder / "history.csv")
    (folder / "metrics.json").write_text(json.dumps(report, indent=2, default=float))
    fit_figure(problem, mixture, result.history, folder / "figure.png", seed=args.seed)
    summary = ", ".join(f"{k} {report[k]:.4g}" for k in ("neg_elbo", "success_rate", "bc", "ovl") if k in report)
    print(f"done in {fit_seconds:.1f} s: {summary}; wrote model.npz, metrics.json, history.csv, figure.png "
          f"to {folder}", file=out)
    return _exit_code(result, out)


def _exit_code(result, out):
    """0, or 3 when the fit stopped on a non-finite number (a time budget is a normal end)."""
    if result.stopped:
        print(f"pinvi fit: {result.stopped}", file=out)
        return 0 if result.stopped.startswith("time budget") else 3
    return 0


def run_fit_conditional(args, out):
    from pinvi import metrics
    from pinvi.conditional import fit_conditional
    from pinvi.conditional_seeding import seed_conditional
    from pinvi.problems_conditional import make_problem

    if args.family not in (None, "gaussian") or args.init is not None:
        raise UsageError("conditional problems take neither --family (always Gaussian components) nor --init "
                         "(always seed_conditional)")
    folder = _writable(args.out or os.path.join("pinvi-out", args.problem))
    t0 = time.perf_counter()
    problem = make_problem(args.problem)
    d = problem.info["training"]
    K, steps = args.components or d["components"], args.steps or d["steps"]
    samples = args.samples or d["samples"]
    model, init_evals = seed_conditional(problem, K, seed=args.seed, gate_width=d["gate_width"],
                                         **problem.info.get("seeding", {}))
    if not args.quiet:
        print(f"pinvi fit {args.problem}: conditional K = {K}, {steps} steps, {d['tasks']} tasks x {samples} samples "
              f"per component a step, seeded start ({init_evals} evaluations), seed {args.seed} -> {folder}", file=out)
    lr = {"c": d["lr"], "W": d["lr"], "chol_raw": d["lr"]}
    result = fit_conditional(problem.target, model, problem.sampler, steps=steps, tasks=d["tasks"], samples=samples,
                             score=d["score"], lr=lr, reseed_every=0, seed=args.seed, time_budget=args.time_budget,
                             progress=not args.quiet, evaluations_offset=init_evals,
                             checkpoint=folder / "checkpoint.npz", resume=args.resume, out=out)
    fit_seconds = time.perf_counter() - t0
    report = {"problem": args.problem, "family": "conditional_gaussian", "components": K, "seed": args.seed,
              "init": "seeded", "steps": result.steps, "tasks_per_step": d["tasks"], "samples_per_component": samples,
              "evaluations": result.evaluations, "fit_seconds": fit_seconds, "stopped": result.stopped}
    rng = np.random.default_rng([args.seed, 2024])
    Yh = problem.sampler(10, rng)
    rows = []
    for y in Yh:
        t = time.perf_counter()
        X = model.sample(y, 1000, rng)
        ms = 1e3 * (time.perf_counter() - t)
        ne = metrics.neg_elbo(model.at(y), problem.at(y), n=2000, rng=rng)
        rows.append((problem.success(X, y)[0].mean(), problem.gripper_error(X, y).mean(), ne.value, ms))
    success, err, neg, ms = (np.array(c) for c in zip(*rows))
    report["heldout"] = {"targets": Yh.tolist(), "success": float(success.mean()),
                         "gripper_error_mm": 1e3 * float(err.mean()), "neg_elbo_median": float(np.median(neg)),
                         "sample_ms_median": float(np.median(ms))}
    model.save(folder / "model.npz", metadata={"problem": args.problem, "seed": args.seed,
                                              "q_ref": problem.robot.q_ref})
    result.save_history(folder / "history.csv")
    (folder / "metrics.json").write_text(json.dumps(report, indent=2, default=float))
    h = report["heldout"]
    print(f"done in {fit_seconds:.1f} s: at 10 held-out targets success {h['success']:.3g}, gripper error "
          f"{h['gripper_error_mm']:.3g} mm, -ELBO median {h['neg_elbo_median']:.4g}; wrote model.npz, metrics.json, "
          f"history.csv to {folder}", file=out)
    return _exit_code(result, out)


def main(argv=None):
    try:
        args = parser().parse_args(argv)
        if args.command == "problems":
            from pinvi.problems import PROBLEMS
            from pinvi.problems_conditional import PROBLEMS as CONDITIONAL
            print("\n".join([*PROBLEMS, *(f"{name} (conditional)" for name in CONDITIONAL)]))
            return 0
        return run_fit(args)
    except UsageError as exc:
        print(f"pinvi: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pinvi: interrupted (rerun with --resume to continue from the last checkpoint)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
