"""Figures (matplotlib, Agg backend): 2-D densities with iso-lines, mixtures and samples, fit histories."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def grid(lower, upper, n=200):
    """Cell midpoints of an n × n grid on a 2-D box: (xs, ys, points (n², 2))."""
    xs = lower[0] + (np.arange(n) + 0.5) * (upper[0] - lower[0]) / n
    ys = lower[1] + (np.arange(n) + 0.5) * (upper[1] - lower[1]) / n
    XX, YY = np.meshgrid(xs, ys)
    return xs, ys, np.c_[XX.ravel(), YY.ravel()]


def density_panel(ax, log_density, lower, upper, title="", n=200, isolines=True, samples=None):
    """exp(log density) as a colour map with iso-lines of log density, optional samples on top."""
    xs, ys, P = grid(lower, upper, n)
    L = log_density(P).reshape(n, n)
    ax.imshow(np.exp(L - L.max()), origin="lower", extent=(lower[0], upper[0], lower[1], upper[1]),
              cmap="viridis", aspect="auto")
    if isolines:
        finite = L[np.isfinite(L)]
        levels = np.unique(np.quantile(finite, [0.5, 0.7, 0.8, 0.9, 0.95, 0.99]))
        if len(levels) > 1:
            ax.contour(xs, ys, L, levels=levels, colors="w", linewidths=0.5, alpha=0.6)
    if samples is not None:
        ax.plot(samples[:, 0], samples[:, 1], ".", color="r", ms=1.5, alpha=0.5)
    ax.set_xlim(lower[0], upper[0])
    ax.set_ylim(lower[1], upper[1])
    ax.set_title(title, fontsize=9)


def history_panel(ax, history, x="evaluations", title="−ELBO"):
    h = np.asarray(history["neg_elbo"], float)
    ax.plot(np.asarray(history[x], float), h, lw=1)
    finite = h[np.isfinite(h)]
    if len(finite) > 10:
        lo, hi = np.quantile(finite, [0.0, 0.9])
        ax.set_ylim(lo - 0.05 * (hi - lo + 1e-9), hi + 0.05 * (hi - lo + 1e-9))
    ax.set_xlabel(x)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)


def save(fig, path, dpi=120):
    """Write the figure atomically (format from the file name's suffix, PNG by default) and close it."""
    from pathlib import Path

    from pinvi.files import atomic_write
    fmt = Path(path).suffix.lstrip(".") or "png"
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt), suffix="." + fmt)
    plt.close(fig)


def fit_figure(problem, mixture, history, path, seed=0):
    """Target and fitted q (2-D problems) or the −ELBO history and sample projections (others)."""
    rng = np.random.default_rng(seed)
    if problem.dim == 2:
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
        density_panel(axes[0], problem.target.log_prob, problem.lower, problem.upper, f"{problem.name}: p̃")
        density_panel(axes[1], mixture.log_prob, problem.lower, problem.upper,
                      f"q ({mixture.family}, K = {mixture.n_components})",
                      samples=mixture.sample(500, rng))
        history_panel(axes[2], history)
    else:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
        history_panel(axes[0], history)
        S = mixture.sample(1000, rng)
        sd = S.std(axis=0)
        i, j = np.argsort(-sd)[:2]
        axes[1].plot(S[:, i], S[:, j], ".", ms=1.5, alpha=0.5)
        axes[1].set_xlabel(f"x[{i}] {problem.robot.tangent_names[i]}", fontsize=8)
        axes[1].set_ylabel(f"x[{j}] {problem.robot.tangent_names[j]}", fontsize=8)
        axes[1].set_title("samples of q: the two widest coordinates", fontsize=9)
    save(fig, path)


# ------------------------------------------------------------------------------------------ robots in 3-D
def skeleton_segments(robot, Q, frames=()):
    """Line segments (N, S, 2, 3) of the kinematic tree at configurations Q (N, nq), from Pinocchio's
    placements: each joint to its parent joint (a free-flyer's link to the universe left out, the first
    joint of a fixed-base robot from the world origin), plus each listed frame's parent joint to the frame."""
    import pinocchio as pin

    m = robot.model
    d = m.createData()
    ids = [robot.frame_id(f) for f in frames]
    Q = np.atleast_2d(np.asarray(Q, float))
    J = np.empty((len(Q), m.njoints, 3))
    F = np.empty((len(Q), len(ids), 3))
    for n, q in enumerate(Q):
        pin.forwardKinematics(m, d, q)
        J[n] = [d.oMi[j].translation for j in range(m.njoints)]
        for i, f in enumerate(ids):
            F[n, i] = pin.updateFramePlacement(m, d, f).translation
    pairs = [(int(m.parents[j]), j) for j in range(1, m.njoints)
             if not (m.parents[j] == 0 and m.joints[j].shortname() == "JointModelFreeFlyer")]
    segs = [np.stack([J[:, a], J[:, b]], axis=1) for a, b in pairs]
    for i, f in enumerate(ids):
        segs.append(np.stack([J[:, int(m.frames[f].parentJoint)], F[:, i]], axis=1))
    return np.stack(segs, axis=1) if segs else np.zeros((len(Q), 0, 2, 3))


def draw_skeletons(ax, segments, color="C0", alpha=0.35, lw=0.8, view=None, limits=None):
    """Draw (N, S, 2, 3) segments on a 3-D axis; view 'front' (from +x) or 'side' (from +y) fixes the camera
    and box limits ((3, 2) or from the segments) and hides the ticks."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    if len(segments) == 0:
        return
    ax.add_collection3d(Line3DCollection(segments.reshape(-1, 2, 3), colors=color, linewidths=lw, alpha=alpha))
    if view is None:
        return
    if limits is None:
        pts = segments.reshape(-1, 3)
        limits = np.stack([pts.min(0), pts.max(0)], axis=1)
    for i, setter in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
        setter(*limits[i])
    ax.set_box_aspect(tuple(np.maximum(limits[:, 1] - limits[:, 0], 1e-3)))
    ax.view_init(elev=8, azim=0 if view == "front" else 90)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zticks([])
