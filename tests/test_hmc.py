"""HMC: correctness on analytic targets, adaptation, reproducibility, accounting, budget, bad input, talos34."""

import time

import numpy as np
import pytest

from pinvi.errors import NonFiniteError
from pinvi.evaluation.hmc import HMC, ess, hmc, split_rhat, warmup_windows


# ---------------------------------------------------------------------------------------------- test targets
class Gaussian:
    """N(mean, cov) with an analytic gradient; counts the rows it evaluates."""

    exact_gradient = True

    def __init__(self, mean, cov):
        self.mean, self.cov = np.asarray(mean, float), np.asarray(cov, float)
        self.prec = np.linalg.inv(self.cov)
        self.dim = self.mean.size
        self.evaluations = 0

    def log_prob(self, X):
        d = np.atleast_2d(X) - self.mean
        return -0.5 * np.einsum("ni,ij,nj->n", d, self.prec, d)

    def log_prob_and_grad(self, X):
        X = np.atleast_2d(X)
        self.evaluations += X.shape[0]
        d = X - self.mean
        return -0.5 * np.einsum("ni,ij,nj->n", d, self.prec, d), -d @ self.prec


class TwoBump:
    """½ N(−1.5, 0.5²) + ½ N(1.5, 0.5²) in 1-D."""

    dim, exact_gradient = 1, True

    def log_prob_and_grad(self, X):
        x = X[:, 0]
        a, b = -2.0 * (x + 1.5) ** 2, -2.0 * (x - 1.5) ** 2
        lp = np.logaddexp(a, b)
        wa = np.exp(a - lp)
        return lp, (wa * -4.0 * (x + 1.5) + (1 - wa) * -4.0 * (x - 1.5))[:, None]


class Wall:
    """N(0, 1) on x < 1; beyond the wall NaN (mode 'nan') or a NonFiniteError for the batch ('raise')."""

    dim, exact_gradient = 1, True

    def __init__(self, mode):
        self.mode, self.evaluations = mode, 0

    def log_prob_and_grad(self, X):
        bad = X[:, 0] >= 1.0
        if self.mode == "raise" and np.any(bad):
            raise NonFiniteError("x beyond the wall")
        self.evaluations += X.shape[0]
        lp = np.where(bad, np.nan, -0.5 * X[:, 0] ** 2)
        return lp, -X.copy()


def correlated_gaussian():
    std = np.array([0.1, 0.5, 1.0, 2.0, 3.0])
    R = np.eye(5)
    R[0, 1] = R[1, 0] = 0.8
    R[2, 3] = R[3, 2] = -0.6
    R[1, 4] = R[4, 1] = 0.3
    return Gaussian([1.0, -2.0, 0.5, 3.0, 0.0], R * np.outer(std, std))


# ---------------------------------------------------------------------------------------------- correctness
def test_correlated_gaussian_mean_and_covariance():
    """Mean and covariance recovered within 4 Monte-Carlo standard errors, each from its own ESS."""
    t = correlated_gaussian()
    res = HMC(t, n_chains=4, n_leapfrog=8, step_size=0.05, jitter=0.5, seed=1).run(np.zeros(5), n_draws=1000,
                                                                                  n_warmup=500)
    S = res.samples
    assert S.shape == (4, 1000, 5) and res.log_prob.shape == (4, 1000)
    assert np.allclose(res.log_prob, t.log_prob(S.reshape(-1, 5)).reshape(4, 1000))
    assert np.max(res.rhat()) < 1.01
    e = res.ess()
    assert np.min(e) > 1000                                  # enough for the tolerances below to be tight
    sd = np.sqrt(np.diag(t.cov))
    z_mean = (S.reshape(-1, 5).mean(0) - t.mean) / (sd / np.sqrt(e))
    assert np.all(np.abs(z_mean) < 4), z_mean
    # covariance entry (i, j) = E[(x_i − μ_i)(x_j − μ_j)]: a mean of products, with its own ESS
    d = S - t.mean
    for i in range(5):
        for j in range(i, 5):
            prod = d[..., i] * d[..., j]
            e_prod = ess(prod)
            assert e_prod > 500, (i, j, e_prod)        # a variance is then known to ±4·sqrt(2/500) = ±25 %
            se = prod.std() / np.sqrt(e_prod)
            assert abs(prod.mean() - t.cov[i, j]) < 4 * se, (i, j, prod.mean(), t.cov[i, j], se)
    # the adapted inverse mass is the marginal variance
    assert np.all(np.abs(res.inv_mass / np.diag(t.cov) - 1) < 0.25), res.inv_mass / np.diag(t.cov)
    assert 0.65 < np.mean(res.acceptance_rate) < 0.95 and res.divergences.sum() == 0


def test_wall_divergences_rejected_and_counted():
    """Non-finite log p̃ (returned, or raised by the batch) is a divergence: rejected, counted, chain finite;
    the draws are then the N(0, 1) truncated to x < 1 (mean −φ(1)/Φ(1) = −0.288)."""
    for mode in ("nan", "raise"):
        t = Wall(mode)
        res = HMC(t, n_chains=4, n_leapfrog=6, step_size=0.5, seed=3).run(np.zeros(1), 1000, 200)
        assert res.divergences.sum() > 20
        assert np.all(np.isfinite(res.samples)) and np.all(res.samples < 1.0)
        assert np.all(np.isfinite(res.log_prob))
        x = res.samples.ravel()
        assert abs(x.mean() + 0.2876) < 4 * x.std() / np.sqrt(ess(res.samples[..., 0]))
        if mode == "nan":
            assert res.evaluations == t.evaluations
        else:                       # raised batches are counted by the sampler, not by the target
            assert res.evaluations > t.evaluations


def test_acceptance_after_adaptation_near_goal():
    """After the warm-up the mean acceptance is within 0.1 of goals 0.8 and 0.9 and follows the goal; at a
    low goal (0.6) the averaged step size of dual averaging overshoots a little (seeds 0-9: 0.61-0.73,
    against 0.80-0.86 for 0.8 and 0.87-0.92 for 0.9; see pinvi.evaluation.hmc.DUAL_AVERAGING)."""
    got = {}
    for goal, tol in ((0.6, 0.15), (0.8, 0.1), (0.9, 0.1)):
        res = HMC(TwoBump(), n_chains=4, n_leapfrog=8, step_size=0.05, target_accept=goal, seed=0).run(
            np.zeros(1), n_draws=500, n_warmup=500)
        got[goal] = np.mean(res.mean_accept_stat)
        assert abs(got[goal] - goal) < tol, (goal, res.mean_accept_stat)
        assert abs(np.mean(res.acceptance_rate) - goal) < tol, (goal, res.acceptance_rate)
    assert got[0.6] < got[0.8] - 0.05 and got[0.8] < got[0.9], got


def test_shared_step_size():
    res = HMC(TwoBump(), n_chains=3, n_leapfrog=8, step_size=0.05, shared_step=True, seed=0).run(
        np.zeros(1), 300, 300)
    assert np.all(res.step_size == res.step_size[0])
    assert abs(np.mean(res.mean_accept_stat) - 0.8) < 0.1


# ---------------------------------------------------------------------------------------------- reproducibility
def test_same_seed_same_draws():
    t = correlated_gaussian()
    run = lambda seed, **kw: HMC(t, n_chains=3, n_leapfrog=5, step_size=0.05, jitter=0.3, seed=seed, **kw).run(
        np.zeros(5), 100, 100)
    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a.samples, b.samples) and np.array_equal(a.warmup_samples, b.warmup_samples)
    assert np.array_equal(a.step_size, b.step_size) and np.array_equal(a.inv_mass, b.inv_mass)
    assert a.evaluations == b.evaluations and np.array_equal(a.leapfrog_steps, b.leapfrog_steps)
    assert not np.allclose(a.samples, c.samples)
    # a budget only cuts the same sequence short
    d = HMC(t, n_chains=3, n_leapfrog=5, step_size=0.05, jitter=0.3, seed=7).run(np.zeros(5), 100000, 100, budget=0.3)
    assert d.stopped_by_budget and np.array_equal(d.samples[:, :100], a.samples)


# ---------------------------------------------------------------------------------------------- accounting
def test_evaluations_counted_exactly():
    t = Gaussian(np.zeros(5), np.eye(5))
    # (no energy-error divergences: a divergence ends a trajectory early and saves its remaining steps)
    res = HMC(t, n_chains=3, n_leapfrog=5, step_size=0.05, jitter=0.0, max_energy_error=np.inf, seed=0).run(
        np.zeros(5), n_draws=20, n_warmup=30)
    assert res.divergences.sum() == 0 and res.warmup_divergent.sum() == 0
    assert res.evaluations == 3 * 5 * (30 + 20) + 3 == t.evaluations
    assert res.n_warmup == 30 and res.warmup_samples.shape == (3, 30, 5) and res.samples.shape == (3, 20, 5)
    t.evaluations = 0
    res = HMC(t, n_chains=3, n_leapfrog=6, step_size=0.05, jitter=0.5, max_energy_error=np.inf, seed=0).run(
        np.zeros(5), 20, 30)
    assert res.divergences.sum() == 0 and res.warmup_divergent.sum() == 0
    assert len(set(res.leapfrog_steps)) > 1 and res.leapfrog_steps.min() >= 3 and res.leapfrog_steps.max() <= 9
    assert res.evaluations == 3 * res.leapfrog_steps.sum() + 3 == t.evaluations


class Slow(Gaussian):
    def log_prob_and_grad(self, X):
        time.sleep(0.002)
        return super().log_prob_and_grad(X)


def test_time_budget_respected():
    t = Slow(np.zeros(2), np.eye(2))
    res = HMC(t, n_chains=2, n_leapfrog=4, step_size=0.3, jitter=0.0, max_energy_error=np.inf, seed=0).run(
        np.zeros(2), 100000, 10, budget=0.4)
    per_iteration = 4 * 0.002
    assert res.stopped_by_budget
    assert 0.4 <= res.seconds < 0.4 + 0.25 + 3 * per_iteration
    assert 0 < res.n_draws < 100000 and res.n_warmup == 10
    assert res.samples.shape == (2, res.n_draws, 2) and np.all(np.isfinite(res.samples))
    assert res.evaluations == 2 * 4 * (10 + res.n_draws) + 2 == t.evaluations
    # a budget exhausted during the warm-up: no draws, the warm-up kept
    res = HMC(t, n_chains=2, n_leapfrog=4, step_size=0.3, seed=0).run(np.zeros(2), 10, 100000, budget=0.1)
    assert res.stopped_by_budget and res.n_draws == 0 and 0 < res.n_warmup < 100000
    assert res.samples.shape == (2, 0, 2)


# ---------------------------------------------------------------------------------------------- bad input
def test_bad_input_errors():
    t = Gaussian(np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="x0"):
        HMC(t, n_chains=2).run(np.zeros(4), 5, 5)
    with pytest.raises(ValueError, match="x0"):
        HMC(t, n_chains=2).run(np.zeros((3, 3)), 5, 5)
    with pytest.raises(ValueError, match="x0"):
        HMC(t, n_chains=2).run(np.array([0.0, np.nan, 0.0]), 5, 5)
    with pytest.raises(ValueError, match="n_chains"):
        HMC(t, n_chains=0)
    for eps in (0.0, -0.1, np.nan):
        with pytest.raises(ValueError, match="step_size"):
            HMC(t, step_size=eps)
    with pytest.raises(ValueError, match="n_leapfrog"):
        HMC(t, n_leapfrog=0)
    with pytest.raises(ValueError, match="target_accept"):
        HMC(t, target_accept=1.0)
    with pytest.raises(ValueError, match="jitter"):
        HMC(t, jitter=1.0)
    with pytest.raises(ValueError, match="inv_mass"):
        HMC(t, inv_mass=np.array([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="budget"):
        HMC(t).run(np.zeros(3), 5, 5, budget=0)
    with pytest.raises(ValueError, match="n_draws"):
        HMC(t).run(np.zeros(3), -1, 5)
    with pytest.raises(ValueError, match="x0"):              # a start where log p̃ is not finite
        HMC(Wall("nan"), n_chains=1).run(np.array([2.0]), 5, 5)
    with pytest.raises(ValueError, match="x0"):
        HMC(Wall("raise"), n_chains=1).run(np.array([2.0]), 5, 5)


def test_refuses_filtered_gradient_target():
    class Filtered(Gaussian):
        exact_gradient = False

    with pytest.raises(ValueError, match="exact_gradient"):
        HMC(Filtered(np.zeros(2), np.eye(2)))
    from pinvi.problems import make_problem
    target = make_problem("bimanual5", priority=True).target
    assert target.exact_gradient is False
    with pytest.raises(ValueError, match="exact_gradient"):
        hmc(target, np.zeros(5), 10)


# ---------------------------------------------------------------------------------------------- diagnostics
def test_rhat_and_ess_helpers():
    rng = np.random.default_rng(0)
    iid = rng.standard_normal((4, 1000, 20))
    assert np.all(np.abs(split_rhat(iid) - 1) < 0.01)
    ratio = ess(iid) / 4000                      # the estimator's own spread here is ≈ 0.04
    assert abs(np.mean(ratio) - 1) < 0.04 and np.all(np.abs(ratio - 1) < 0.25), ratio
    rho, x = 0.9, np.zeros((4, 4000))
    x[:, 0] = rng.standard_normal(4) / np.sqrt(1 - rho ** 2)
    for n in range(1, 4000):
        x[:, n] = rho * x[:, n - 1] + rng.standard_normal(4)
    assert abs(ess(x) / (16000 * (1 - rho) / (1 + rho)) - 1) < 0.25
    shifted = iid[..., :2] + np.array([0.0, 0.0, 0.0, 1.0])[:, None, None]
    assert np.all(split_rhat(shifted) > 1.1)
    drifting = np.cumsum(rng.standard_normal((4, 1000)), axis=1)       # random walks: split R̂ sees drift
    assert split_rhat(drifting) > 1.1 and ess(drifting) < 100
    assert warmup_windows(1000) == [(75, 100), (100, 150), (150, 250), (250, 450), (450, 950)]
    assert warmup_windows(100) == [(15, 90)] and warmup_windows(10) == []


# ---------------------------------------------------------------------------------------------- talos34
def test_talos34_smoke():
    from pinvi.problems import make_problem
    p = make_problem("talos34")
    before = p.target.evaluations
    res = HMC(p.target, n_chains=2, n_leapfrog=8, step_size=0.01, seed=0).run(np.zeros(34), n_draws=10, n_warmup=20)
    assert res.samples.shape == (2, 10, 34)
    assert np.all(np.isfinite(res.samples)) and np.all(np.isfinite(res.log_prob))
    assert np.all(np.isfinite(res.step_size)) and np.all(res.inv_mass > 0)
    assert np.max(np.abs(res.samples[:, -1])) > 0.05                         # it moved away from x = 0
    assert np.all(np.any(res.samples[:, 1:] != res.samples[:, :-1], axis=(1, 2)))   # and keeps moving
    assert res.evaluations >= p.target.evaluations - before > 0
