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


def save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=120)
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
