"""Shared helpers of the robot study scripts (ik_projection, nullspace, hierarchy, obstacles).

Output folders and tables (CSV + markdown), progress lines on stderr, `fit` (`pinvi.solve` with the study's
overrides and a log line), one-pass sample evaluation (log p̃, per-expert success and
the −ELBO / importance-sampling log Z from the same samples), forward kinematics of batches, and robot
drawings: planar chains (2-D) and skeletons from Pinocchio joint placements (3-D).
"""

import csv
import os
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

# ------------------------------------------------------------------------------------------ output


def log(msg):
    """A progress line on stderr."""
    print(msg, file=sys.stderr, flush=True)


def settings(args, quick, full):
    """The study's settings: `quick` or `full`, overridden by every command-line option of the same name
    that was given."""
    cfg = dict(quick if args.quick else full)
    for k in cfg:
        if getattr(args, k, None) is not None:
            cfg[k] = getattr(args, k)
    return cfg


def out_dir(path):
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    return p


def fmt(v, digits=4):
    """A table cell: floats to `digits` significant digits, others as str."""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if not np.isfinite(v):
            return str(v)
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.{digits - 1}e}"
        return f"{v:.{digits}g}"
    return str(v)


def write_csv(path, rows, columns):
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(float(r[k])) if isinstance(r.get(k), (float, np.floating)) else r.get(k, ""))
                        for k in columns})


def markdown_table(rows, columns, headers=None):
    headers = headers or list(columns)
    lines = ["| " + " | ".join(headers) + " |", "| " + " | ".join("---" for _ in headers) + " |"]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r.get(k, "")) for k in columns) + " |")
    return "\n".join(lines)


def write_table(out, name, rows, columns, title, notes=(), headers=None, extra=""):
    """`name`.csv (full precision) and `name`.md (title, table, notes, extra markdown) in folder `out`."""
    out = Path(out)
    write_csv(out / f"{name}.csv", rows, columns)
    md = [f"# {title}", "", markdown_table(rows, columns, headers), ""]
    md += [f"- {n}" for n in notes]
    if extra:
        md += ["", extra]
    (out / f"{name}.md").write_text("\n".join(md) + "\n")


def load_note(start):
    """A table note with the load average at the start of a study (`os.getloadavg()` then) and now."""
    fmt3 = lambda v: ", ".join(f"{x:.2f}" for x in v)   # noqa: E731
    return (f"Load average (1, 5, 15 min) at the start of the study: {fmt3(start)}; at its end: "
            f"{fmt3(os.getloadavg())} ({os.cpu_count()} cores).")


def machine():
    """This machine and the numerical stack, for a table's footer."""
    import platform
    return f"{platform.machine()}, Python {platform.python_version()}, NumPy {np.__version__}"


def command_line(script, argv):
    return "python scripts/" + script + (" " + " ".join(argv) if argv else "")


# ------------------------------------------------------------------------------------------ fitting


def fit(problem, *, label="", verbose=False, **overrides):
    """`pinvi.solve` on the problem (its recipe, with the study's overrides; None values keep the recipe's) with
    one log line before and after; returns the Result (its seconds and evaluations include the start's)."""
    from pinvi import solve

    log(f"[{label}] fit: {problem.name}" + "".join(f", {k} {v}" for k, v in overrides.items() if v is not None))
    res = solve(problem, progress=verbose, evaluate=False, **overrides)
    h = res.history["neg_elbo"]
    log(f"[{label}] done in {res.seconds:.1f} s, {res.evaluations} evaluations, final batch −ELBO "
        f"{h[-1] if h else float('nan'):.3f}" + (f" ({res.stopped})" if res.stopped else ""))
    return res


def evaluate_samples(problem, X, chunk=2000):
    """One pass over the samples: (log p̃ (N,) unfiltered, {check name: (N,) bool})."""
    target = problem.target
    lps, per = [], {k: [] for k in problem.checks}
    for s in range(0, len(X), chunk):
        terms = target.evaluate_terms(X[s:s + chunk], grad=False)
        lps.append(sum(v[1] for v in terms.values()) / target.temperature)
        for k, check in problem.checks.items():
            per[k].append(check(terms[k][0]))
    return np.concatenate(lps), {k: np.concatenate(v) for k, v in per.items()}


def sample_report(problem, q, n, seed, chunk=2000):
    """Samples of q and, from the same samples: −ELBO ± stderr (unfiltered log p̃), entropy, the
    importance-sampling estimate log Z ≈ log mean exp(log p̃ − log q), and the per-expert checks.

    Returns (X, dict(neg_elbo, neg_elbo_stderr, entropy, log_z_is, ess, lp, lq, per))."""
    rng = np.random.default_rng(seed)
    X = q.sample(n, rng)
    lq = q.log_prob(X)
    lp, per = evaluate_samples(problem, X, chunk)
    d = lq - lp
    w = lp - lq
    m = np.max(w)
    ww = np.exp(w - m)
    return X, {"neg_elbo": float(np.mean(d)), "neg_elbo_stderr": float(np.std(d, ddof=1) / np.sqrt(n)),
               "entropy": float(-np.mean(lq)), "log_z_is": float(m + np.log(np.mean(ww))),
               "ess": float(ww.sum() ** 2 / np.sum(ww ** 2)), "lp": lp, "lq": lq, "per": per}


# ------------------------------------------------------------------------------------------ kinematics


def forward(robot, Q, frames=()):
    """Joint positions (N, njoints, 3) from data.oMi and frame positions (N, F, 3) for configurations Q."""
    m = robot.model
    d = m.createData()
    ids = [robot.frame_id(f) for f in frames]
    J = np.empty((len(Q), m.njoints, 3))
    F = np.empty((len(Q), len(ids), 3))
    for n, q in enumerate(np.asarray(Q, float)):
        pin.forwardKinematics(m, d, q)
        if ids:
            pin.updateFramePlacements(m, d)
        J[n] = [d.oMi[j].translation for j in range(m.njoints)]
        F[n] = [d.oMf[i].translation for i in ids] if ids else np.zeros((0, 3))
    return J, F


def frame_positions(robot, Q, frame):
    """Positions (N, 3) of one frame at configurations Q."""
    return forward(robot, Q, [frame])[1][:, 0]


from pinvi.figures import draw_skeletons, skeleton_segments  # noqa: E402,F401  (used by the scripts as C.*)


def set_equal_3d(ax, points, pad=0.05):
    P = np.asarray(points, float).reshape(-1, 3)
    lo, hi = P.min(axis=0), P.max(axis=0)
    c, r = 0.5 * (lo + hi), 0.5 * np.max(hi - lo) + pad
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    try:
        ax.set_box_aspect((1, 1, 1))
    except AttributeError:
        pass
    ax.set_xlabel("x", fontsize=7)
    ax.set_ylabel("y", fontsize=7)
    ax.set_zlabel("z", fontsize=7)
    ax.tick_params(labelsize=6)


def draw_sphere(ax, center, radius, color="0.4", alpha=0.35):
    u, v = np.mgrid[0:2 * np.pi:24j, 0:np.pi:12j]
    ax.plot_wireframe(center[0] + radius * np.cos(u) * np.sin(v), center[1] + radius * np.sin(u) * np.sin(v),
                      center[2] + radius * np.cos(v), color=color, alpha=alpha, linewidth=0.5)


def save_figure(fig, path, dpi=130):
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)


class Timer:
    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self):
        return time.perf_counter() - self.t0
