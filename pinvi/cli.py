"""The `pinvi` command.

    pinvi fit [PROBLEM] [options]     fit PROBLEM with its tested recipe (`pinvi.solve`); write the results
    pinvi problems                    the problems: dimension, what they are, their recipe
    pinvi --version

Output folder of `pinvi fit` (default pinvi-out/PROBLEM): model.npz (the mixture, see the README), metrics.json
(the figures, the recipe as run, how the fit ended), history.csv (one row per step), figure.png (unconditional
problems) and checkpoint.npz (`--resume` continues from it). Exit codes: 0 done (also when a time budget ends the
fit), 2 bad arguments or files, 3 the fit stopped on a non-finite number (results still written), 130
interrupted (rerun with --resume).
"""

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np


class UsageError(Exception):
    pass


def _number(name, kind, low, strict):
    """An argparse type: a finite `kind` (int or float) ≥ low (> low when strict), with a message naming `name`."""
    what = {(int, 1, False): "at least 1", (int, 0, False): "a non-negative integer",
            (float, 0, True): "a positive finite number"}[(kind, low, strict)]

    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be {what}, got {text!r}") from None
        if not math.isfinite(v) or v < low or (strict and v == low):
            raise argparse.ArgumentTypeError(f"{name} must be {what}, got {text!r}")
        return v
    return parse


def _positive_int(name):
    return _number(name, int, 1, False)


def _positive_float(name):
    return _number(name, float, 0, True)


_seed = _number("--seed", int, 0, False)


def _setting(text):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set takes KEY=VALUE (VALUE as JSON, e.g. lr='{{\"means\": 0.01}}'), "
                                         f"got {text!r}")
    key, value = text.split("=", 1)
    try:
        v = json.loads(value)
    except ValueError:
        v = value
    if isinstance(v, list):
        v = tuple(v)
    return key.strip(), v


def _problem_lines():
    from pinvi.problems import PROBLEMS, describe, make_problem
    lines = []
    for name in PROBLEMS:
        recipe = make_problem(name).recipe
        lines.append(f"  {describe(name)}\n      recipe: {recipe.summary()}")
    return "\n".join(lines)


def parser(with_problems=False):
    from pinvi import __version__
    ap = argparse.ArgumentParser(prog="pinvi", description="Distributions of robot configurations by variational "
                                 "inference with mixture models, on Pinocchio.")
    ap.add_argument("--version", action="version", version=f"pinvi {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    epilog = ("Each problem's defaults are its tested recipe (the cost is its budget of target evaluations or "
              "steps; a Talos evaluation costs about 0.1 ms):\n" + _problem_lines()) if with_problems else \
        "`pinvi problems` lists the problems with their recipes."
    f = sub.add_parser("fit", help="fit a problem with its tested recipe; write model, metrics, history, figure",
                       description="Fit PROBLEM with its tested recipe (start, update rule, schedule, budget); every "
                       "option overrides one setting of the recipe.", epilog=epilog,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    f.add_argument("problem", nargs="?", default="line2d", help="problem name (default: line2d)")
    f.add_argument("--components", "-K", type=_positive_int("--components"), help="mixture components")
    f.add_argument("--family", choices=["gaussian", "banana"], help="component family")
    f.add_argument("--steps", type=_positive_int("--steps"), help="optimiser steps (replaces the recipe's budget)")
    f.add_argument("--evaluations", type=_positive_int("--evaluations"),
                   help="target evaluations of the whole fit, the start's included (replaces the recipe's budget)")
    f.add_argument("--samples", type=_positive_float("--samples"), help="samples per component and step")
    f.add_argument("--temperature", "-T", type=_positive_float("--temperature"),
                   help="fit p̃^(1/T) (T < 1 sharpens the target: fewer failures, less spread; default 1)")
    f.add_argument("--seed", type=_seed, default=0, help="seed of the start and the fit (default 0)")
    f.add_argument("--start", choices=["box", "em", "climbed", "seeded"], help="the start instead of the recipe's")
    f.add_argument("--rule", choices=["adam", "whitened", "iblr"], help="the update rule instead of the recipe's")
    f.add_argument("--set", type=_setting, action="append", default=[], metavar="KEY=VALUE",
                   help="any other recipe setting (VALUE as JSON), e.g. --set lr='{\"means\": 0.01}' --set "
                        "splits='[0.3, 0.6]'; an unknown KEY lists the valid ones")
    f.add_argument("--out", help="output folder (default: pinvi-out/PROBLEM)")
    f.add_argument("--time-budget", type=_positive_float("--time-budget"),
                   help="stop the fit after this many seconds (the start included); a normal end")
    f.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.npz (it must belong to "
                   "the same problem, recipe and seed)")
    f.add_argument("--quiet", action="store_true", help="no progress lines")
    sub.add_parser("problems", help="list the problems with their dimension, description and recipe")
    return ap


def _writable(folder):
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".pinvi-write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"cannot write to output folder {str(folder)!r}: {exc.strerror or exc}") from None
    return folder


def _overrides(args):
    settings = dict(args.set)
    for key in ("steps", "evaluations", "samples", "start", "rule"):
        v = getattr(args, key)
        if v is not None:
            if key in settings:
                raise UsageError(f"--{key} and --set {key}=... both given")
            settings[key] = v
    if args.samples is not None and float(args.samples).is_integer():
        settings["samples"] = int(args.samples)
    if args.time_budget is not None:
        settings["seconds"] = args.time_budget
    return settings


def _summary(report):
    keys = ("neg_elbo", "success_rate", "spread", "bc", "ovl", "gripper_error_mm", "neg_elbo_median")
    text = ", ".join(f"{k} {report[k]:.4g}" for k in keys if isinstance(report.get(k), (int, float)))
    if report.get("unmet"):
        text += f"; WARNING: no sample meets {', '.join(report['unmet'])}"
    if report.get("error"):
        text += f"; {report['error']}"
    return text


def run_fit(args, out=None):
    from pinvi.files import FolderLock, FolderLockedError, FileFormatError, atomic_write_text
    from pinvi.inference.solver import plan, solve
    from pinvi.problems import PROBLEMS, make_problem

    out = out or sys.stderr
    if args.problem not in PROBLEMS:
        raise UsageError(f"unknown problem {args.problem!r}; problems: {', '.join(PROBLEMS)}")
    problem = make_problem(args.problem)
    conditional = hasattr(problem, "sampler")
    if conditional and args.family is not None:
        raise UsageError("a conditional problem's components are Gaussian: it takes no --family")
    try:
        recipe = plan(problem, components=args.components, family=args.family, temperature=args.temperature,
                      **_overrides(args))
    except (ValueError, KeyError) as exc:
        raise UsageError(str(exc)) from None
    folder = _writable(args.out or os.path.join("pinvi-out", args.problem))
    try:
        lock = FolderLock(folder).acquire()
    except FolderLockedError as exc:
        raise UsageError(str(exc)) from None
    try:
        t0 = time.perf_counter()
        try:
            result = solve(problem, recipe=recipe, seed=args.seed, progress=not args.quiet, out=out,
                           checkpoint=folder / "checkpoint.npz", resume=args.resume)
        except FileFormatError as exc:
            raise UsageError(str(exc)) from None
        model = result.model
        report = {"problem": args.problem, "family": model.family, "components": model.n_components,
                  "seed": args.seed, "status": result.status, "stopped": result.stopped, "steps": result.steps,
                  "evaluations": result.evaluations, "start_evaluations": result.start_evaluations,
                  "fit_seconds": result.seconds, "seconds": time.perf_counter() - t0, "recipe": result.settings["recipe"]}
        report.update(result.metrics)
        meta = {"problem": args.problem, "seed": args.seed, "q_ref": problem.robot.q_ref}
        model.save(folder / "model.npz", metadata=meta)
        result.save_history(folder / "history.csv")
        atomic_write_text(folder / "metrics.json", json.dumps(report, indent=2, default=_json_default) + "\n")
        written = ["model.npz", "metrics.json", "history.csv"]
        if not conditional:
            from pinvi.errors import NonFiniteError
            from pinvi.figures import fit_figure
            try:
                with np.errstate(all="ignore"):
                    fit_figure(problem, model, result.history, folder / "figure.png", seed=args.seed)
                written.append("figure.png")
            except (NonFiniteError, ValueError, np.linalg.LinAlgError) as exc:
                print(f"pinvi fit: figure.png not written: {exc}", file=out)
        print(f"pinvi fit {args.problem}: done in {report['seconds']:.1f} s ({result.evaluations} evaluations): "
              f"{_summary(report)}; wrote {', '.join(written)} to {folder}", file=out, flush=True)
        if result.stopped:
            print(f"pinvi fit: {result.stopped}", file=out, flush=True)
        return 3 if result.status == "non-finite" else 0
    finally:
        lock.release()


def _json_default(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    return str(v)


def list_problems():
    print(_problem_lines())
    return 0


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        wants_help = "fit" in argv and ("-h" in argv or "--help" in argv)
        args = parser(with_problems=wants_help).parse_args(argv)
        if args.command == "problems":
            return list_problems()
        return run_fit(args)
    except UsageError as exc:
        print(f"pinvi: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pinvi: interrupted (rerun with --resume to continue from the last checkpoint)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
