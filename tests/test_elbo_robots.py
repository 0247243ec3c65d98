"""The hand-derived ELBO gradient on robot targets (planar arm, Talos with its free-flyer), noise held fixed."""

import numpy as np
import pytest

from pinvi.inference.objectives import draw_eta, neg_elbo_and_grad
from pinvi.distributions import BananaMixture, GaussianMixture
from pinvi.problems import make_problem


def random_mixture(family, K, D, rng, scale):
    means = rng.normal(size=(K, D)) * scale
    L = np.tril(rng.normal(size=(K, D, D)) * 0.2 * scale, -1)
    L[:, np.arange(D), np.arange(D)] = scale * np.exp(rng.normal(size=(K, D)) * 0.2)
    kw = dict(chol=L, logits=rng.normal(size=K))
    if family == "banana":
        kw.update(kappa=rng.normal(size=(K, D - 1)) * 0.3, bend_axis=rng.normal(size=(K, D)))
        return BananaMixture(means, **kw)
    return GaussianMixture(means, **kw)


@pytest.mark.parametrize("family", ["gaussian", "banana"])
@pytest.mark.parametrize("problem,scale,entries", [("line2d", 0.3, None), ("talos34", 0.05, 25)])
def test_elbo_gradient_matches_finite_differences_on_robot_targets(family, problem, scale, entries):
    p = make_problem(problem)
    rng = np.random.default_rng(11)
    q = random_mixture(family, 3, p.dim, rng, scale)
    eta = draw_eta(q, 4, rng)
    _, grads, _ = neg_elbo_and_grad(q, p.target, eta=eta)
    eps = 1e-6
    for key, value in q.params.items():
        flat = value.reshape(-1)
        idx = np.arange(flat.size) if entries is None else rng.choice(flat.size, size=min(entries, flat.size),
                                                                        replace=False)
        if key == "chol_raw":                       # only the lower triangle is a parameter
            tri = np.flatnonzero(np.tril(np.ones(value.shape[1:])).reshape(-1) > 0)
            pool = (np.arange(value.shape[0])[:, None] * value[0].size + tri[None]).reshape(-1)
            idx = pool if entries is None else rng.choice(pool, size=min(entries, pool.size), replace=False)
        num = np.empty(len(idx))
        for j, i in enumerate(idx):
            old = flat[i]
            flat[i] = old + eps
            up = neg_elbo_and_grad(q, p.target, eta=eta)[0]
            flat[i] = old - eps
            down = neg_elbo_and_grad(q, p.target, eta=eta)[0]
            flat[i] = old
            num[j] = (up - down) / (2 * eps)
        ana = grads[key].reshape(-1)[idx]
        err = np.max(np.abs(ana - num))
        assert err <= 1e-5 * max(1.0, np.max(np.abs(num))), f"{problem} {family} {key}: {err:.2e}"
