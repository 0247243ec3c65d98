"""`pinvi ik`: answer inverse-kinematics queries from a saved model (warm starts from q, polished by `pinvi.ik`).

    pinvi ik MODEL --y 0.5 0.1 0.4 [--y ...]          task parameters on the command line (a conditional model)
    pinvi ik MODEL --targets queries.csv             one task parameter per row (.csv/.txt, or .npy/.npz with 'y')
    pinvi ik MODEL --solutions 20 --out sol.npz      20 diverse solutions per query
    pinvi ik talos34.npz --solutions 100             an unconditional model: 100 valid configurations of its problem

MODEL is a `pinvi fit` model file (its problem is read from the file, or given by --problem). A conditional model
q(x | y) (panda7c, talos34c, talos34f) answers each query y with --solutions samples of q(x | y), each polished by at
most --iters damped Gauss–Newton steps on the problem's terms at y until the problem's success checks pass; a
mixture q(x) of an unconditional problem answers one query (its problem) the same way. Solutions are written to
--out (default ik-solutions.npz): `.npz` with y (M, dy), x (M, S, nv) chart points, q (M, S, nq) configurations,
converged (M, S), iterations (M, S), problem, joint names; or `.csv` with one row per solution (query, solution, the
task parameters, converged, iterations, the chart coordinates by joint name). Exit code 0 (also when some queries
were not solved: the summary and the file say which), 2 for bad arguments or files.
"""

import argparse
import csv
import io
import sys
import time
from pathlib import Path

import numpy as np

from pinvi.commands.common import UsageError, positive_int, seed

NAMES = ("ik",)


def add_parsers(sub, with_help=False):
    p = sub.add_parser("ik", help="answer IK queries from a saved model: warm starts from q, polished by IK",
                       description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n", 2)[2],
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", help="a model file written by `pinvi fit` (model.npz)")
    p.add_argument("--problem", help="the model's problem (default: the one stored in the file)")
    p.add_argument("--y", nargs="+", action="append", default=[], metavar="Y",
                   help="one query's task parameter (dy numbers); repeatable")
    p.add_argument("--targets", help="a file of queries: .csv/.txt (one row of dy numbers per query, an optional "
                   "header line), or .npy / .npz (array 'y' or 'targets', (M, dy))")
    p.add_argument("--solutions", type=positive_int("--solutions"), default=1, help="solutions per query (default 1)")
    p.add_argument("--iters", type=number_of_iterations, default=20,
                   help="IK steps per solution at most (default 20; 0: the model's samples clipped into the joint "
                        "box, checked)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the samples (default 0)")
    p.add_argument("--out", default="ik-solutions.npz", help="output file, .npz or .csv (default ik-solutions.npz)")
    p.add_argument("--quiet", action="store_true", help="no summary line")


def number_of_iterations(text):
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"--iters must be a non-negative integer, got {text!r}")
    return v


def _numbers(values, what):
    try:
        a = np.array([float(v) for v in values])
    except ValueError:
        raise UsageError(f"{what} must be numbers, got {' '.join(values)!r}") from None
    return a


def read_queries(path):
    """Task parameters (M, dy) from a .csv/.txt (an optional header line), .npy or .npz ('y' or 'targets') file."""
    from pinvi.files import FileFormatError, read_npz
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--targets: file {str(path)!r} does not exist")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npz":
            data = read_npz(path, what="--targets file")
            key = "y" if "y" in data else "targets" if "targets" in data else None
            if key is None:
                raise UsageError(f"--targets file {str(path)!r} has no array 'y' or 'targets' (fields: {sorted(data)})")
            Y = np.asarray(data[key], float)
        elif suffix == ".npy":
            Y = np.asarray(np.load(path, allow_pickle=False), float)
        else:
            text = path.read_text()
            lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
            if lines and not _is_numeric_row(lines[0]):
                lines = lines[1:]
            if not lines:
                raise UsageError(f"--targets file {str(path)!r} holds no query")
            rows = [[float(v) for v in ln.replace(",", " ").split()] for ln in lines]
            if len({len(r) for r in rows}) != 1:
                raise UsageError(f"--targets file {str(path)!r}: its rows have different lengths")
            Y = np.array(rows)
    except (FileFormatError, OSError) as exc:
        raise UsageError(str(exc)) from None
    except ValueError as exc:
        raise UsageError(f"--targets file {str(path)!r} is not a table of numbers: {exc}") from None
    return np.atleast_2d(Y) if Y.ndim == 1 else Y


def _is_numeric_row(line):
    try:
        [float(v) for v in line.replace(",", " ").split()]
        return True
    except ValueError:
        return False


def run(args, out=None):
    from pinvi.distributions import ConditionalGaussianMixture, load
    from pinvi.files import FileFormatError
    from pinvi.ik import solve_ik
    from pinvi.problems import PROBLEMS, make_problem

    out = out or sys.stderr
    try:
        model = load(args.model)
    except FileFormatError as exc:
        raise UsageError(str(exc)) from None
    name = args.problem or model.metadata.get("problem")
    if name is None:
        raise UsageError(f"{args.model} does not say its problem: give --problem")
    if name not in PROBLEMS:
        raise UsageError(f"unknown problem {name!r}; problems: {', '.join(PROBLEMS)}")
    problem = make_problem(name)
    conditional = hasattr(problem, "sampler")
    if conditional != isinstance(model, ConditionalGaussianMixture):
        kind = "a conditional model q(x | y)" if conditional else "a mixture q(x)"
        raise UsageError(f"problem {name} needs {kind}; {args.model} holds a {model.family} model")
    if model.dim != problem.dim:
        raise UsageError(f"{args.model} is a model on {model.dim} dimensions, problem {name} has {problem.dim}")
    Y = _queries(args, problem, conditional)
    suffix = Path(args.out).suffix.lower()
    if suffix not in (".npz", ".csv"):
        raise UsageError(f"--out must end in .npz or .csv, got {args.out!r}")
    rng = np.random.default_rng(args.seed)
    S = args.solutions
    t0 = time.perf_counter()
    if conditional:
        starts = model.sample(Y, S, rng) if len(Y) > 1 else model.sample(Y[0], S, rng)[None]
        X0 = starts.reshape(-1, problem.dim)
        rows_y = np.repeat(Y, S, axis=0)
        res = solve_ik(problem, X0, rows_y, max_iters=args.iters)
    else:
        X0 = model.sample(S, rng)
        res = solve_ik(problem, X0, max_iters=args.iters)
    seconds = time.perf_counter() - t0
    M = len(Y) if conditional else 1
    X = res.X.reshape(M, S, problem.dim)
    conv = res.converged.reshape(M, S)
    iters = res.iterations.reshape(M, S)
    robot = problem.robot
    _write(args.out, suffix, problem, Y if conditional else np.zeros((1, 0)), X, robot.to_q(res.X).reshape(M, S, -1),
           conv, iters)
    solved = conv.any(axis=1)
    if not args.quiet:
        print(f"pinvi ik {name}: {int(solved.sum())} of {M} queries solved ({conv.sum()} of {conv.size} solutions "
              f"pass the checks; median {np.median(iters):.0f} IK steps) in {1e3 * seconds:.1f} ms "
              f"({1e3 * seconds / conv.size:.3f} ms per solution); wrote {args.out}", file=out, flush=True)
        if not solved.all():
            bad = np.flatnonzero(~solved)
            print(f"pinvi ik: no solution within {args.iters} steps for queries {bad[:10].tolist()}"
                  + (" ..." if bad.size > 10 else "") + " (unreachable, or give more --iters / --solutions)",
                  file=out, flush=True)
    return 0


def _queries(args, problem, conditional):
    given = [_numbers(v, "--y") for v in args.y]
    if args.targets:
        given.extend(read_queries(args.targets))
    if not conditional:
        if given:
            raise UsageError(f"problem {problem.name} has no task parameter: it takes no --y or --targets")
        return np.zeros((1, 0))
    if not given:
        raise UsageError(f"give the queries: --y with {problem.task_dim} numbers ({', '.join(problem.task_names)}), "
                         "or --targets FILE")
    dy = problem.task_dim
    bad = [i for i, y in enumerate(given) if np.shape(y) != (dy,)]
    if bad:
        raise UsageError(f"query {bad[0]} has {np.size(given[bad[0]])} numbers; problem {problem.name} takes {dy} "
                         f"({', '.join(problem.task_names)})")
    Y = np.array(given, float)
    if not np.all(np.isfinite(Y)):
        raise UsageError(f"query {int(np.argwhere(~np.isfinite(Y))[0, 0])} has a non-finite number")
    return Y


def _write(path, suffix, problem, Y, X, Q, conv, iters):
    from pinvi.files import atomic_write_text, save_npz
    robot = problem.robot
    names = [n or f"x{i}" for i, n in enumerate(robot.tangent_names)]
    try:
        if suffix == ".npz":
            save_npz(path, {"y": Y, "x": X, "q": Q, "converged": conv, "iterations": iters,
                            "problem": np.array(problem.name), "joint_names": np.array(names),
                            "q_ref": robot.q_ref})
            return
        buf = io.StringIO()
        w = csv.writer(buf)
        task = [f"y_{n}" for n in getattr(problem, "task_names", ())] if Y.shape[1] else []
        w.writerow(["query", "solution", *task, "converged", "iterations", *names])
        for m in range(X.shape[0]):
            for s in range(X.shape[1]):
                w.writerow([m, s, *(f"{v:.9g}" for v in Y[m]), int(conv[m, s]), int(iters[m, s]),
                            *(f"{v:.9g}" for v in X[m, s])])
        atomic_write_text(path, buf.getvalue())
    except OSError as exc:
        raise UsageError(f"cannot write {path!r}: {exc.strerror or exc}") from None
