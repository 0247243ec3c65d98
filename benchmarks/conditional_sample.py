"""Time to draw 1000 samples of q(· | y) for a new task parameter y (benchmarks.md, "conditional": ≤ 2 ms).

    python benchmarks/conditional_sample.py                       # random models of the panda and talos sizes
    python benchmarks/conditional_sample.py --model results/.../model.npz [--model ...]
    OPENBLAS_NUM_THREADS=1 python benchmarks/conditional_sample.py   # single-threaded BLAS

Per model: `ConditionalGaussianMixture.sample(y, 1000)` at --calls fresh y (uniform in the model's normalised
task box, i.e. y_shift ± y_scale), interleaved with `model.at(y)` alone (gates and means: the part of the cost
that does not depend on the number of samples), on the same y: median, 90th percentile and max in ms, and the
share of calls within 2 ms, all from one run.

(A variant that draws all components in one batched, padded product was 1.7–5x slower here than the library's
per-active-component loop: numpy's stacked matmul does not batch small products well.)
"""

import argparse
import time

import numpy as np

from pinvi.distributions.conditional import ConditionalGaussianMixture


def random_model(K, D, dy, rng):
    L = np.tril(0.02 * rng.normal(size=(K, D, D)), -1) + np.eye(D) * 0.1
    return ConditionalGaussianMixture(rng.normal(size=(K, D)), W=rng.normal(size=(K, D, dy)), chol=L,
                                      gate_A=3 * rng.normal(size=(K, dy)), gate_b=rng.normal(size=K))


def measure(model, calls, rng):
    t_sample, t_at = [], []
    for _ in range(calls):
        y = model.y_shift + model.y_scale * (2 * rng.random(model.task_dim) - 1)
        t = time.perf_counter()
        model.sample(y, 1000, rng)
        t_sample.append(time.perf_counter() - t)
        t = time.perf_counter()
        model.at(y)
        t_at.append(time.perf_counter() - t)
    return 1e3 * np.array(t_sample), 1e3 * np.array(t_at)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", action="append", help="a saved ConditionalGaussianMixture (.npz); repeatable")
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    models = [(p, ConditionalGaussianMixture.load(p)) for p in args.model] if args.model else \
        [("random K=50 D=7 dy=3 (panda7c)", random_model(50, 7, 3, rng)),
         ("random K=50 D=34 dy=3 (talos34c/f)", random_model(50, 34, 3, rng))]
    print(f"{'model':45s} {'method':10s} {'median':>8s} {'p90':>8s} {'max':>8s}   (ms for 1000 samples at a new y)")
    for name, model in models:
        model.sample(model.y_shift, 1000, rng)                      # warm-up
        t_sample, t_at = measure(model, args.calls, rng)
        for label, t in (("sample", t_sample), ("at(y)", t_at)):
            print(f"{name:45s} {label:10s} {np.median(t):8.3f} {np.percentile(t, 90):8.3f} {t.max():8.3f}")
        print(f"{'':45s} share of sample calls <= 2 ms: {np.mean(t_sample <= 2.0):.3f}")


if __name__ == "__main__":
    main()
