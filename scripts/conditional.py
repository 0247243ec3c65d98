"""Conditional experiments (benchmarks.md, "conditional"): one mixture of experts q(x | y) per problem, trained over
p(y), evaluated on held-out task parameters never used in training, against per-target Gaussian mixtures.

    python scripts/conditional.py                         # full: panda7c, talos34c, talos34f, K = 50
    python scripts/conditional.py --quick --out /tmp/cq   # CI smoke run (small K, few steps, 3 targets)
    python scripts/conditional.py --problems panda7c --steps 4000 --reference 50 --out results/conditional
    python scripts/conditional.py --references-only --dask   # the 150 per-target references on Dask (all cores)

Per problem, into OUT/PROBLEM/: model.npz (`ConditionalGaussianMixture.save`), history.csv, checkpoint.npz
(--resume continues from it), heldout.csv (one row per held-out target), figure.png (samples for three
held-out targets); into OUT/: results.csv (one row per problem) and results.md (the table, settings, commands).

Metrics per held-out y (1000 samples of q(· | y) unless said): success rate (the benchmark's per-sample check),
mean gripper position error, −ELBO at y (n fresh samples, ± standard error), spread (mean per-coordinate std of
the successful samples, `pinvi.evaluation.metrics.spread`), the time to draw 1000 samples for that new y; and for the first
--reference targets the same for a Gaussian mixture with the same K fitted to that single target. The reference
fits are independent `pinvi.sweep` tasks (in process by default, `--dask` / `--scheduler ADDRESS` on Dask, each
with its own seed: the same numbers in every mode), kept as they finish in OUT/PROBLEM/reference-sweep.jsonl and
reference.csv, so that an interrupted run fits only the missing ones.
"""

import argparse
import csv
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from pinvi import solve
from pinvi.distributions.conditional import ConditionalGaussianMixture
from pinvi.evaluation import metrics
from pinvi.inference.objectives import neg_elbo
from pinvi.problems import make_problem
from pinvi.sweep import add_arguments, cached, options, sweep

# the training and the per-target references are the problems' recipes (`problem.recipe`, and
# `problem.fixed(y).recipe`); the full study runs them as they are, the CI-sized quick run shortens them
FULL = {"components": None, "steps": None, "tasks": None, "samples": None, "score": None, "ref_steps": None,
        "ref_samples": None}
QUICK = dict(components=8, steps=40, tasks=2, samples=1, score=1.0, ref_steps=30, ref_samples=2)


def parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="conditional-out", help="output folder (default: conditional-out)")
    ap.add_argument("--quick", action="store_true", help="CI smoke run: K = 8, few steps, 3 held-out targets")
    ap.add_argument("--problems", default="panda7c,talos34c,talos34f", help="comma-separated problem names")
    ap.add_argument("--components", "-K", type=int, help="K (default: the recipe's 50; 8 with --quick)")
    ap.add_argument("--steps", type=int, help="conditional training steps (default: the recipe's)")
    ap.add_argument("--tasks", type=int, help="task parameters drawn per step (default: the recipe's)")
    ap.add_argument("--samples", type=int, help="samples per task and component (default: the recipe's)")
    ap.add_argument("--score", type=float, help="fraction of the steps with the score term (default: the recipe's)")
    ap.add_argument("--gate", choices=["softmax", "gaussian"], help="the gates (default: the recipe's softmax)")
    ap.add_argument("--init", choices=["seeded", "box"],
                    help="box: Sobol offsets, zero slopes, uniform gates and plain Adam steps with re-seeding (the "
                         "first version) instead of the recipe's seeded start and whitened steps")
    ap.add_argument("--heldout", type=int, help="held-out targets (default 50; 3 with --quick)")
    ap.add_argument("--reference", type=int, help="held-out targets that also get a per-target Gaussian mixture "
                    "(default: all held-out targets; 1 with --quick)")
    ap.add_argument("--ref-steps", type=int, help="steps of each per-target reference fit (default per problem)")
    ap.add_argument("--ref-samples", type=int, help="samples per component and step of the reference fits")
    ap.add_argument("--no-train", action="store_true", help="evaluate OUT/PROBLEM/model.npz instead of training")
    ap.add_argument("--references-only", action="store_true",
                    help="only fit the per-target references (into OUT/PROBLEM/reference.csv, reused by later runs)")
    ap.add_argument("--elbo-samples", type=int, help="samples per −ELBO estimate (default 10000; 1000 with --quick)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", action="store_true", help="continue the conditional fits from their checkpoints")
    ap.add_argument("--quiet", action="store_true")
    add_arguments(ap)
    return ap


def sample_timing(model, y, rng, repeats=5):
    """Seconds to draw 1000 samples at a new y (best of `repeats` calls, the first one included as 'first')."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        model.sample(y, 1000, rng)
        times.append(time.perf_counter() - t)
    return times[0], min(times)


def evaluate(problem, sampler_of, y, rng, n_elbo):
    """Metrics of a sampler/density at task y: `sampler_of` is q(· | y) as an unconditional mixture."""
    q = sampler_of
    X = q.sample(1000, rng)
    ok, per = problem.success(X, y)
    err = problem.gripper_error(X, y)
    try:
        ne = neg_elbo(q, problem.at(y), n=n_elbo, rng=rng)
        ne_value, ne_se = ne.value, ne.stderr
    except (ValueError, np.linalg.LinAlgError) as exc:          # reported as NaN, the run goes on
        print(f"   −ELBO at y = {np.round(y, 3).tolist()} failed: {exc}", file=sys.stderr)
        ne_value = ne_se = float("nan")
    sp = metrics.spread(X, success=ok) if ok.sum() > 1 else {"mean": float("nan")}
    return {"success": float(ok.mean()), "gripper_error": float(err.mean()), "neg_elbo": ne_value,
            "neg_elbo_se": ne_se, "spread": sp["mean"],
            **{f"success_{k}": float(v.mean()) for k, v in per.items()}}


def reference_fit(problem, y, K, steps, samples, seed):
    """A Gaussian mixture with K components fitted to the single target y with the reference recipe of the problem
    (`problem.fixed(y).recipe`: projected seeding, whitened Adam at T = 1). Returns (mixture, seconds, evaluations)."""
    r = solve(problem.fixed(y), components=K, steps=steps, samples=samples, seed=seed, progress=False,
              evaluate=False)
    return r.model, r.seconds, r.evaluations


def reference_task(task):
    """One per-target reference fit as a sweep task (its own fit seed and evaluation stream): the row of metrics.
    The problem is built once per process (`pinvi.sweep.cached`)."""
    problem = cached(("problem", task["problem"]), lambda: make_problem(task["problem"]))
    y = np.array(task["y"])
    rng = np.random.default_rng(task["rng"])
    q, secs, evals = reference_fit(problem, y, task["K"], task["ref_steps"], task["ref_samples"], task["seed"])
    row = {"target": task["target"], **{f"y_{k}": float(v) for k, v in zip(problem.task_names, y)}}
    row.update({f"ref_{k}": v for k, v in evaluate(problem, q, y, rng, task["elbo_samples"]).items()})
    row.update(ref_seconds=secs, ref_evaluations=evals)
    return row


def references(problem, Yh, n_ref, K, settings, args, folder, log):
    """Reference rows (one dict per held-out target, the first n_ref of Yh) from OUT/PROBLEM/reference.csv when
    it holds them for the same targets and settings; otherwise fitted (and the file written)."""
    if n_ref == 0:
        return []
    path, meta_path = folder / "reference.csv", folder / "reference.json"
    meta = {"K": K, "seed": args.seed, "recipe": problem.fixed(Yh[0]).recipe.override(
                components=K, steps=settings["ref_steps"], samples=settings["ref_samples"]).describe(),
            "elbo_samples": args.elbo_samples or (1000 if args.quick else 10000)}
    meta = json.loads(json.dumps(meta))
    rows = []
    if path.exists() and meta_path.exists() and json.loads(meta_path.read_text()) == meta:
        with open(path) as f:
            rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
        n_same = 0                                    # the prefix of rows fitted at these same targets
        for row, y in zip(rows, Yh):
            if not np.allclose([row[f"y_{k}"] for k in problem.task_names], y, atol=1e-12, rtol=0):
                break
            n_same += 1
        rows = rows[:n_same]
    if len(rows) >= n_ref:
        print(f"   {n_ref} reference fits read from {path}", file=log, flush=True)
        return rows[:n_ref]
    tasks = [{"problem": problem.name, "target": i, "y": [float(v) for v in Yh[i]], "K": K,
              "ref_steps": settings["ref_steps"], "ref_samples": settings["ref_samples"], "seed": args.seed + 1 + i,
              "rng": [args.seed, 11, i], "elbo_samples": meta["elbo_samples"], "recipe": meta["recipe"]}
             for i in range(len(rows), n_ref)]
    found = {int(r["target"]): r for r in rows}

    def write_prefix():
        """reference.csv with the rows of targets 0, 1, ... done so far (a later run reads this prefix)."""
        prefix = []
        while len(prefix) in found:
            prefix.append(found[len(prefix)])
        if prefix:
            with open(path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(prefix[0]))
                w.writeheader()
                w.writerows(prefix)
            meta_path.write_text(json.dumps(meta))

    def record(task, row):
        found[task["target"]] = row
        if not args.quiet:
            print(f"   reference {task['target'] + 1:2d}/{n_ref}: success {row['ref_success']:.2f}  error "
                  f"{1e3 * row['ref_gripper_error']:.1f} mm  −ELBO {row['ref_neg_elbo']:.2f}  "
                  f"{row['ref_seconds']:.1f} s", file=log, flush=True)
        write_prefix()                   # after every fit: an interrupted run keeps what it did
        return row

    if tasks:
        done = sweep(reference_task, tasks, store=folder / "reference-sweep.jsonl", record=record,
                     label=f"{problem.name} references", progress=not args.quiet, out=log, **options(args))
        for task, error in done.failed:
            print(f"   reference {task['target'] + 1} failed: {error}", file=log, flush=True)
        if done.failed:
            raise RuntimeError(f"{len(done.failed)} reference fits of {problem.name} failed (see above); the "
                               "others are kept: rerun to fit only the missing ones")
        for task, row in zip(tasks, done.records):       # also the rows an interrupted earlier run stored
            found[task["target"]] = row
        write_prefix()
    rows = [found[i] for i in range(n_ref)]
    return rows


# ------------------------------------------------------------------------------------------ figure
def _tree_points(robot, q, frame):
    """Joint origins (njoints + 1, 3) with the gripper frame last, the parent-child segments, and the CoM."""
    import pinocchio as pin
    m = robot.model
    d = m.createData()
    pin.forwardKinematics(m, d, q)
    fid = m.getFrameId(frame)
    tip = pin.updateFramePlacement(m, d, fid).translation
    P = np.array([d.oMi[j].translation for j in range(m.njoints)] + [tip])
    first = 2 if robot.free_flyer else 1
    segs = [(m.parents[j], j) for j in range(first, m.njoints) if m.parents[j] >= first - 1]
    segs.append((m.frames[fid].parentJoint, m.njoints))
    return P, segs, pin.centerOfMass(m, d, q)


def _hull(P):
    from scipy.spatial import ConvexHull
    return P[ConvexHull(P).vertices]


def _mean(a):
    a = np.asarray(a, float)
    return float(np.mean(a[np.isfinite(a)])) if np.any(np.isfinite(a)) else float("nan")


def figure(problem, model, Ys, path, seed=0, n=25):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon
    from pinvi.problems.conditional import foot_targets, sole_corners
    from pinvi.problems import RIGHT_SOLE
    rng = np.random.default_rng(seed)
    robot = problem.robot
    talos = robot.free_flyer
    frame = next(t for t in problem.target.terms if t.name == "gripper").transformation.frame
    views = [(1, 2, "y", "z"), (0, 1, "x", "y")] if talos else [(0, 2, "x", "z"), (0, 1, "x", "y")]
    fig, axes = plt.subplots(2, len(Ys), figsize=(4.2 * len(Ys), 7.5), squeeze=False)
    for col, y in enumerate(Ys):
        X = model.sample(y, n, rng)
        ok, _ = problem.success(X, y)
        Q = robot.to_q(X)
        g = problem.gripper_target(np.asarray(y)[None])[0]
        for row, (a, b, la, lb) in enumerate(views):
            ax = axes[row, col]
            for i, q in enumerate(Q):
                P, segs, com = _tree_points(robot, q, frame)
                colour = "tab:blue" if ok[i] else "tab:red"
                for p0, p1 in segs:
                    ax.plot(P[[p0, p1], a], P[[p0, p1], b], "-", color=colour, lw=0.6, alpha=0.35)
                if talos and row == 1:
                    ax.plot(com[0], com[1], ".", color="k", ms=3)
            ax.plot(g[a], g[b], "*", color="tab:orange", ms=12, mec="k", label="gripper target")
            if talos and row == 1:
                Y1 = np.asarray(y)[None] if problem.name == "talos34f" else np.zeros((1, 3))
                pos, _ = foot_targets(Y1)
                for c in (sole_corners(pos[:, :2], Y1[:, 2])[0], sole_corners(RIGHT_SOLE[None, :2], np.zeros(1))[0]):
                    ax.add_patch(Polygon(c, closed=True, fill=False, ec="tab:green", lw=1.2))
                corners = np.concatenate([sole_corners(pos[:, :2], Y1[:, 2])[0],
                                          sole_corners(RIGHT_SOLE[None, :2], np.zeros(1))[0]])
                ax.add_patch(Polygon(_hull(corners), closed=True, fill=False, ec="tab:green", lw=0.8, ls="--"))
            ax.set_xlabel(la)
            ax.set_ylabel(lb)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
            if row == 0:
                ax.set_title(f"{problem.name}: y = {np.array2string(np.asarray(y), precision=2)}\n"
                             f"{n} samples, {ok.mean():.0%} succeed (red: fail)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------ one problem
def run_problem(name, args, out, log):
    settings = dict(QUICK if args.quick else FULL)
    for key in ("steps", "tasks", "samples", "score", "ref_steps", "ref_samples"):
        if getattr(args, key) is not None:
            settings[key] = getattr(args, key)
    problem = make_problem(name)
    K = args.components or settings["components"] or problem.recipe.components
    n_held = args.heldout or (3 if args.quick else 50)
    n_ref = n_held if args.reference is None and not args.quick else (args.reference if args.reference is not None
                                                                      else 1)
    n_ref = min(n_ref, n_held)
    n_elbo = args.elbo_samples or (1000 if args.quick else 10000)
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    print(f"== {name}: K = {K}, recipe {problem.recipe.summary()}; overrides "
          f"{ {k: v for k, v in settings.items() if v is not None} }, seed {args.seed}", file=log, flush=True)

    rng_held = np.random.default_rng([args.seed, 2024])    # held-out targets: a stream never drawn in training
    Yh = problem.sampler(n_held, rng_held)
    refs = references(problem, Yh, n_ref, K, settings, args, folder, log)
    if args.references_only:
        return None
    if args.no_train:                    # evaluate a trained model again (e.g. against other reference fits)
        model = ConditionalGaussianMixture.load(folder / "model.npz")
        K = model.n_components
        hist = np.genfromtxt(folder / "history.csv", delimiter=",", names=True)
        r = SimpleNamespace(steps=int(hist["step"][-1]), evaluations=int(hist["evaluations"][-1]),
                            seconds=float(hist["seconds"][-1]), stopped=None, settings={"recipe": {}},
                            history={"changed": hist["changed"] if "changed" in hist.dtype.names else []})
    else:
        over = {"components": K, "steps": settings["steps"], "tasks": settings["tasks"], "samples": settings["samples"],
                "score": settings["score"], "gate": args.gate}
        if args.init == "box":                            # the first version: a box start and plain Adam steps
            over.update(start="box", rule="adam", reseed_every=50)
            over["samples"] = over["samples"] or problem.recipe.rule.samples
        r = solve(problem, seed=args.seed, progress=not args.quiet, out=log, checkpoint=folder / "checkpoint.npz",
                  resume=args.resume, evaluate=False, **over)
        model = r.model
        model.save(folder / "model.npz", metadata={"problem": name, "seed": args.seed, "q_ref": problem.robot.q_ref})
        r.save_history(folder / "history.csv")
    train_seconds = r.seconds
    print(f"   trained in {train_seconds:.1f} s ({r.evaluations} target evaluations)"
          + (f"; {r.stopped}" if r.stopped else ""), file=log, flush=True)

    rows = []
    rng = np.random.default_rng([args.seed, 7])
    for i, y in enumerate(Yh):
        first, best = sample_timing(model, y, rng)
        row = {"target": i, **{f"y_{k}": float(v) for k, v in zip(problem.task_names, y)},
               "sample_ms_first": 1e3 * first, "sample_ms_best": 1e3 * best}
        row.update({f"cond_{k}": v for k, v in evaluate(problem, model.at(y), y, rng, n_elbo).items()})
        if i < n_ref:
            row.update({k: v for k, v in refs[i].items() if k.startswith("ref_")})
        rows.append(row)
        if not args.quiet:
            ref = f"  ref −ELBO {row['ref_neg_elbo']:.2f} succ {row['ref_success']:.2f}" if i < n_ref else ""
            print(f"   held-out {i + 1:2d}/{n_held}: success {row['cond_success']:.2f}  error "
                  f"{1e3 * row['cond_gripper_error']:.1f} mm  −ELBO {row['cond_neg_elbo']:.2f}{ref}", file=log,
                  flush=True)
    keys = list(dict.fromkeys(k for row in rows for k in row))
    with open(folder / "heldout.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    if not args.no_train:
        figure(problem, model, Yh[:3], folder / "figure.png", seed=args.seed)

    col = lambda k, sub=None: np.array([row[k] for row in (rows if sub is None else rows[:sub]) if k in row], float)
    recipe = r.settings["recipe"]
    summary = {
        "problem": name, "K": K, "gate": recipe.get("gate"), "seed": args.seed, "steps": r.steps,
        "tasks_per_step": recipe.get("tasks"), "samples_per_component": recipe.get("samples"),
        "score_fraction": recipe.get("score"), "init": recipe.get("start"), "rule": recipe.get("rule"),
        "lr": json.dumps(recipe.get("lr")),
        "train_evaluations": r.evaluations, "train_seconds": train_seconds, "stopped": r.stopped or "",
        "repaired_factors": int(np.sum(r.history.get("changed", []))),
        "heldout": n_held, "success": float(np.mean(col("cond_success"))),
        "gripper_error_mm": 1e3 * float(np.mean(col("cond_gripper_error"))),
        "neg_elbo_median": float(np.nanmedian(col("cond_neg_elbo"))),
        "neg_elbo_mean": _mean(col("cond_neg_elbo")),
        "spread": _mean(col("cond_spread")),
        "sample_ms_median": float(np.median(col("sample_ms_first"))),
        "sample_ms_best": float(np.min(col("sample_ms_best"))), "sample_ms_max": float(np.max(col("sample_ms_first"))),
        "reference_targets": n_ref,
    }
    if n_ref:
        summary.update({
            "cond_neg_elbo_median_on_ref": float(np.nanmedian(col("cond_neg_elbo", n_ref))),
            "ref_neg_elbo_median": float(np.nanmedian(col("ref_neg_elbo"))),
            "neg_elbo_gap_median": float(np.nanmedian(col("cond_neg_elbo", n_ref) - col("ref_neg_elbo"))),
            "ref_success": float(np.mean(col("ref_success"))),
            "ref_gripper_error_mm": 1e3 * float(np.mean(col("ref_gripper_error"))),
            "ref_spread": _mean(col("ref_spread")),
            "ref_seconds_per_target": float(np.mean(col("ref_seconds"))),
            "ref_evaluations_per_target": float(np.mean(col("ref_evaluations"))),
            "ref_steps": settings["ref_steps"] or problem.fixed(Yh[0]).recipe.steps,
            "ref_samples": settings["ref_samples"] or problem.fixed(Yh[0]).recipe.rule.samples,
        })
    (folder / "summary.json").write_text(json.dumps(summary, indent=2))
    print("   " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in summary.items()),
          file=log, flush=True)
    return summary


def write_tables(summaries, out, argv):
    keys = list(dict.fromkeys(k for s in summaries for k in s))
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(summaries)
    fmt = lambda v, p=3: "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else \
        (f"{v:.{p}g}" if isinstance(v, float) else str(v))
    lines = ["# Conditional mixtures of experts (benchmarks.md, \"conditional\")", "",
             f"Command: `python scripts/conditional.py {' '.join(argv)}`", "",
             "Held-out targets: drawn from p(y) with a separate random stream, never used in training. Per target, "
             "1000 samples of q(· | y) for the success rate, the gripper error and the spread (mean per-coordinate "
             "std of the successful samples); −ELBO from fresh samples. Reference: a Gaussian mixture with the same K "
             "fitted to that single target (`pinvi.inference.seeding.seed_mixture`, then `refine`: whitened VI at T = 1; "
             "steps and samples per component in summary.json). Training: `seed_conditional` start and whitened "
             "steps (init seeded), or box start and plain Adam steps (init box).", "",
             "| problem | init | K | steps | train evals | train s | success | gripper err (mm) | −ELBO median | spread | "
             "1000 samples (ms, median) | ref targets | ref −ELBO median | gap median (cond − ref) | ref success | "
             "ref err (mm) | ref spread | ref s per target |",
             "|" + " --- |" * 18]
    for s in summaries:
        lines.append("| " + " | ".join(fmt(s.get(k)) for k in (
            "problem", "init", "K", "steps", "train_evaluations", "train_seconds", "success", "gripper_error_mm",
            "neg_elbo_median", "spread", "sample_ms_median", "reference_targets", "ref_neg_elbo_median",
            "neg_elbo_gap_median", "ref_success", "ref_gripper_error_mm", "ref_spread", "ref_seconds_per_target")) + " |")
    lines += ["", "Files per problem: model.npz, history.csv, heldout.csv, summary.json, figure.png (samples for three "
              "held-out targets: blue succeed, red fail)."]
    (out / "results.md").write_text("\n".join(lines) + "\n")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    args = parser().parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = [n.strip() for n in args.problems.split(",") if n.strip()]
    from pinvi.problems import CONDITIONAL
    for n in names:
        if n not in CONDITIONAL:
            print(f"conditional.py: unknown problem {n!r}; problems: {', '.join(CONDITIONAL)}", file=sys.stderr)
            return 2
    summaries = []
    for n in names:
        summaries.append(run_problem(n, args, out, sys.stderr))
        if args.references_only:
            summaries.pop()
            continue
        write_tables(summaries, out, argv)
    print(f"wrote {out / 'results.csv'}, {out / 'results.md'} and per-problem folders", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
