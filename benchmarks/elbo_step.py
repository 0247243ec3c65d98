"""Seconds per optimiser step, split into target evaluation and mixture work, and how a step grows.

For line2d K = 20, panda7 K = 100 and talos34 K = 50 (Gaussian and banana), a step is one
`neg_elbo_and_grad` (K·S samples, one batched target call) plus one Adam update. The target's share is
the time spent inside the target call (reported by the ELBO); the rest is mixture work (sampling,
log q and its gradients, the hand-derived parameter gradients) and Adam. A second table shows the mixture
work alone (an analytic Gaussian target of negligible cost) as K, D and S grow.

    python benchmarks/elbo_step.py [--repeats 5] [--json out.json]
"""

import argparse
import json
import time

import numpy as np

from pinvi.inference.adam import Adam
from pinvi.inference.objectives import neg_elbo_and_grad
from pinvi.inference.starts import box_mixture
from pinvi.distributions import BananaMixture, GaussianMixture
from pinvi.problems import make_problem


class CheapTarget:
    """Standard normal target: isolates the mixture's own cost."""

    exact_gradient = True

    def __init__(self, dim):
        self.dim = dim

    def log_prob_and_grad(self, X):
        return -0.5 * np.sum(X * X, axis=1), -X

    def log_prob(self, X):
        return -0.5 * np.sum(X * X, axis=1)


def time_steps(mixture, target, S, repeats, rng):
    opt = Adam(lr=1e-3)
    best = None
    for _ in range(repeats):
        t = time.perf_counter()
        _, grads, info = neg_elbo_and_grad(mixture, target, S, rng=rng)
        opt.step(mixture.params, grads)
        total = time.perf_counter() - t
        if best is None or total < best[0]:
            best = (total, info["target_seconds"])
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    print(f"{'problem':9s} {'family':8s} {'K':>4s} {'D':>3s} {'S':>4s} {'step ms':>9s} {'target ms':>10s} "
          f"{'mixture ms':>11s} {'target %':>9s}")
    for name, K, S in (("line2d", 20, 100), ("panda7", 100, 20), ("talos34", 50, 20)):
        p = make_problem(name)
        for family in ("gaussian", "banana"):
            q, _ = box_mixture(p.target, p.lower, p.upper, K, family, seed=0, scale=0.02)
            total, tt = time_steps(q, p.target, S, args.repeats, rng)
            r = dict(problem=name, family=family, K=K, D=p.dim, S=S, step_ms=total * 1e3, target_ms=tt * 1e3,
                     mixture_ms=(total - tt) * 1e3)
            rows.append(r)
            print(f"{name:9s} {family:8s} {K:4d} {p.dim:3d} {S:4d} {r['step_ms']:9.2f} {r['target_ms']:10.2f} "
                  f"{r['mixture_ms']:11.2f} {100 * tt / total:8.0f}%")
    print("\nmixture work alone (standard normal target), ms per step:")
    print(f"{'family':8s} {'K':>4s} {'D':>3s} {'S':>4s} {'ms':>8s} {'µs per sample':>14s}")
    scaling = []
    for family, cls in (("gaussian", GaussianMixture), ("banana", BananaMixture)):
        for K, D, S in ((10, 7, 20), (50, 7, 20), (100, 7, 20), (50, 2, 20), (50, 34, 20), (50, 7, 5), (50, 7, 80)):
            q = cls(rng.normal(size=(K, D)))
            total, tt = time_steps(q, CheapTarget(D), S, args.repeats, rng)
            scaling.append(dict(family=family, K=K, D=D, S=S, ms=(total - tt) * 1e3))
            print(f"{family:8s} {K:4d} {D:3d} {S:4d} {(total - tt) * 1e3:8.2f} {(total - tt) / (K * S) * 1e6:14.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"steps": rows, "scaling": scaling}, f, indent=2)


if __name__ == "__main__":
    main()
