"""`pinvi fit` (fit a problem with its tested recipe; write model, metrics, history, figure) and `pinvi problems`."""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from pinvi.commands.common import (UsageError, json_default, positive_float, positive_int, seed, setting,
                                   writable_folder)


# measured wall-clock seconds of the whole `pinvi fit PROBLEM` command with its defaults (seed 0: start-up, start,
# fit, figures, files) on this 2-core Xeon VM, otherwise idle (2026-12-16; `python scripts/front_door.py`, whose
# results/front_door/table.csv holds them as wall_seconds); talos34 re-measured 2026-12-21 with its 700 k
# budget on a slower VM (whole command 56-62 s)
MEASURED_SECONDS = {"line2d": 12, "planar4": 55, "panda7": 14, "talos34": 60, "bimanual5": 12, "ik_projection": 25,
                    "hierarchy": 50, "obstacles": 24, "panda7c": 31, "talos34c": 127, "talos34f": 117}
COSTS_NOTE = "wall-clock seconds of the whole command on an idle 2-core Xeon VM"


def cost(name):
    """'about N s' (or 'about N min') of a problem's default run, '' if not measured."""
    s = MEASURED_SECONDS.get(name)
    if s is None:
        return ""
    return f"about {s:.0f} s" if s < 100 else f"about {s / 60:.0f} min"


def _problem_lines():
    from pinvi.problems import PROBLEMS, describe, make_problem
    from pinvi.problems.spec import builtin_spec_path, spec_problems
    lines = []
    for name in PROBLEMS:
        recipe = make_problem(name).recipe
        c = cost(name)
        lines.append(f"  {describe(name)}\n      recipe: {recipe.summary()}" + (f"\n      cost: {c}" if c else ""))
    specs = spec_problems()
    if specs:
        lines.append("  robot specs (a robot and its experts in one file; `pinvi fit NAME` or `pinvi fit FILE.json`):")
        for name, text in specs.items():
            c = cost(name)
            lines.append(f"  {name} ({builtin_spec_path(name).name}): {text}\n      recipe: automatic (seeded start, "
                         "whitened steps; the spec's `recipe` overrides it)" + (f"\n      cost: {c}" if c else ""))
    return "\n".join(lines)


NAMES = ("fit", "problems")


def run(args):
    return list_problems() if args.command == "problems" else run_fit(args)


def add_parsers(sub, with_help=False):
    """The `fit` and `problems` sub-commands (`with_help`: list every problem's recipe in fit's --help)."""
    with_problems = with_help
    epilog = ("Each problem's defaults are its tested recipe; its cost is the measured time of `pinvi fit PROBLEM` "
              f"with the defaults ({COSTS_NOTE}):\n" + _problem_lines()) if with_problems else \
        "`pinvi problems` lists the problems with their recipes and costs."
    epilog += ("\n\nOutput folder (default pinvi-out/PROBLEM): model.npz, metrics.json, history.csv, figure.png, "
               "checkpoint.npz; `pinvi show OUT/model.npz` draws its samples in the browser.\nExit codes: 0 done (a "
               "time budget ending the fit included), 2 bad arguments or files, 3 the fit stopped on a non-finite "
               "number (results up to the last good step written), 130 interrupted (rerun with --resume).")
    f = sub.add_parser("fit", help="fit a problem (or a robot spec file) with its recipe; write model, metrics, "
                       f"history, figure (line2d {cost('line2d')}, the conditional Talos problems {cost('talos34c')}: see "
                       "`pinvi problems`)",
                       description="Fit PROBLEM with its tested recipe (start, update rule, schedule, budget); every "
                       "option overrides one setting of the recipe. PROBLEM may also be a robot spec file (a robot "
                       "and its experts, e.g. robots/g1.json: see pinvi.problems.spec), fitted with an automatic "
                       "recipe.", epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter)
    f.add_argument("problem", nargs="?", default="line2d", help="problem name, built-in robot spec (g1, ur5) or a spec "
                   "file (.json/.yaml) (default: line2d)")
    f.add_argument("--components", "-K", type=positive_int("--components"), help="mixture components")
    f.add_argument("--family", choices=["gaussian", "banana"], help="component family")
    f.add_argument("--steps", type=positive_int("--steps"), help="optimiser steps (replaces the recipe's budget)")
    f.add_argument("--evaluations", type=positive_int("--evaluations"),
                   help="target evaluations of the whole fit, the start's included (replaces the recipe's budget)")
    f.add_argument("--samples", type=positive_float("--samples"), help="samples per component and step")
    f.add_argument("--temperature", "-T", type=positive_float("--temperature"),
                   help="fit p̃^(1/T) (T < 1 sharpens the target: fewer failures, less spread; default 1)")
    f.add_argument("--seed", type=seed, default=0, help="seed of the start and the fit (default 0)")
    f.add_argument("--start", choices=["box", "em", "climbed", "seeded"], help="the start instead of the recipe's")
    f.add_argument("--rule", choices=["adam", "whitened", "iblr"], help="the update rule instead of the recipe's")
    f.add_argument("--set", type=setting, action="append", default=[], metavar="KEY=VALUE",
                   help="any other recipe setting (VALUE as JSON), e.g. --set lr='{\"means\": 0.01}' --set "
                        "splits='[0.3, 0.6]'; an unknown KEY lists the valid ones")
    f.add_argument("--out", help="output folder (default: pinvi-out/PROBLEM)")
    f.add_argument("--time-budget", type=positive_float("--time-budget"),
                   help="stop the fit after this many seconds (the start included); a normal end")
    f.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.npz (it must belong to "
                   "the same problem, recipe and seed)")
    f.add_argument("--quiet", action="store_true", help="no progress lines")
    sub.add_parser("problems", help="list the problems with their dimension, description, recipe and cost",
                   description="List every problem `pinvi fit` knows: its dimension nv, what it is, its recipe (start, "
                   "update rule, budget) and the measured cost of its default run, then the built-in robot specs "
                   "(`pinvi robots` lists every robot).")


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
    from pinvi.problems.spec import is_spec_path, resolve_problem

    out = out or sys.stderr
    spec = is_spec_path(args.problem)
    try:
        problem = resolve_problem(args.problem)
    except (KeyError, ValueError, FileNotFoundError) as exc:
        raise UsageError(exc.args[0] if exc.args else str(exc)) from None
    name = problem.name if spec else args.problem
    problem_meta = str(Path(args.problem).resolve()) if spec else args.problem
    conditional = hasattr(problem, "sampler")
    if conditional and args.family is not None:
        raise UsageError("a conditional problem's components are Gaussian: it takes no --family")
    try:
        recipe = plan(problem, components=args.components, family=args.family, temperature=args.temperature,
                      **_overrides(args))
    except (ValueError, KeyError) as exc:
        raise UsageError(str(exc)) from None
    folder = writable_folder(args.out or os.path.join("pinvi-out", name))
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
        report = {"problem": problem_meta, "family": model.family, "components": model.n_components,
                  "seed": args.seed, "status": result.status, "stopped": result.stopped, "steps": result.steps,
                  "evaluations": result.evaluations, "start_evaluations": result.start_evaluations,
                  "fit_seconds": result.seconds, "seconds": time.perf_counter() - t0, "recipe": result.settings["recipe"]}
        report.update(result.metrics)
        meta = {"problem": problem_meta, "seed": args.seed, "q_ref": problem.robot.q_ref}
        model.save(folder / "model.npz", metadata=meta)
        result.save_history(folder / "history.csv")
        atomic_write_text(folder / "metrics.json", json.dumps(report, indent=2, default=json_default) + "\n")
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
        print(f"pinvi fit {name}: done in {report['seconds']:.1f} s ({result.evaluations} evaluations): "
              f"{_summary(report)}; wrote {', '.join(written)} to {folder}", file=out, flush=True)
        if result.stopped:
            print(f"pinvi fit: {result.stopped}", file=out, flush=True)
        return 3 if result.status == "non-finite" else 0
    finally:
        lock.release()


def list_problems():
    print(_problem_lines())
    return 0
