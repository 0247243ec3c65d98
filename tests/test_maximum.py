import numpy as np
import pytest

from conftest import assert_close_rel, central_jacobian
from pinvi.experts import BestOf, Gaussian


def make():
    return BestOf([Gaussian([1.0, 0.0], std=0.3), Gaussian([-1.0, 0.5], std=0.5), Gaussian([0.0, 2.0], std=0.2)])


def test_best_of_is_the_maximum_with_the_attaining_gradient():
    e = make()
    U = np.random.default_rng(0).normal(size=(20, 2)) * 1.5
    lp, g = e.log_prob_and_grad(U)
    each = np.stack([x.log_prob(U) for x in e.experts], 1)
    np.testing.assert_allclose(lp, each.max(1))
    np.testing.assert_allclose(e.log_prob(U), lp)
    for n in range(5):
        assert_close_rel(g[n], central_jacobian(lambda u: e.log_prob(u[None])[0], U[n]), what="BestOf input")


def test_best_of_parameter_gradients_match_finite_differences():
    e = make()
    U = np.random.default_rng(1).normal(size=(6, 2)) * 1.5
    pg = e.param_grad(U)
    assert set(pg) == {f"g{i}.{k}" for i in range(3) for k in ("mean", "std")}
    for i, inner in enumerate(e.experts):
        m0 = inner.mean.copy()

        def lp_of_mean(m):
            inner.mean = m
            out = e.log_prob(U)
            inner.mean = m0
            return out
        num = central_jacobian(lp_of_mean, m0)          # (N, 2)
        assert_close_rel(pg[f"g{i}.mean"], num, what=f"mean of expert {i}")


def test_best_of_rejects_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        BestOf([])
    with pytest.raises(ValueError, match="one input dimension"):
        BestOf([Gaussian([0.0], std=1.0), Gaussian([0.0, 0.0], std=1.0)])
