"""The `pinvi` command: `pinvi fit [PROBLEM] ...` fits a mixture to a named problem and writes its results.

    pinvi fit                                  # line2d, banana K = 20, EM start, into ./pinvi-out/line2d
    pinvi fit planar4 --family gaussian --components 50 --seed 1 --steps 3000 --out results/p4
    pinvi problems                             # the problem names

Output folder: model.npz (the mixture, see README), metrics.json, history.csv, figure.png.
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

    if args.problem not in PROBLEMS:
        raise UsageError(f"unknown problem {args.problem!r}; problems: {', '.join(PROBLEMS)}")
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
    if result.stopped:
        print(f"pinvi fit: {result.stopped}", file=out)
        return 3
    return 0


def main(argv=None):
    try:
        args = parser().parse_args(argv)
        if args.command == "problems":
            from pinvi.problems import PROBLEMS
            print("\n".join(PROBLEMS))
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
