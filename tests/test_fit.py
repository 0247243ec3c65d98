"""The fit loop on analytic targets: recovery, determinism, resume, non-finite stops, bad input."""

import numpy as np
import pytest

from pinvi.fit import anneal, fit
from pinvi.mixtures import GaussianMixture


class GaussianTarget:
    """log N(x | m, C) with its gradient (normalised, so −ELBO → 0 at the optimum)."""

    exact_gradient = True

    def __init__(self, mean, cov):
        self.mean, self.P = np.asarray(mean, float), np.linalg.inv(cov)
        self.dim = len(mean)
        self.logdet = np.linalg.slogdet(cov)[1]
        self.temperature = 1.0

    def log_prob_and_grad(self, X):
        d = X - self.mean
        lp = -0.5 * np.einsum("ni,ij,nj->n", d, self.P, d) - 0.5 * self.logdet - 0.5 * self.dim * np.log(2 * np.pi)
        return lp / self.temperature, -(d @ self.P) / self.temperature

    def log_prob(self, X):
        return self.log_prob_and_grad(X)[0]


class TwoModes:
    """0.3 N(a, 0.2² I) + 0.7 N(b, 0.2² I) in 2-D."""

    exact_gradient = True
    dim = 2
    a, b, w, s = np.array([-2.0, 0.0]), np.array([2.0, 1.0]), np.array([0.3, 0.7]), 0.2

    def log_prob_and_grad(self, X):
        comps = []
        for m in (self.a, self.b):
            d = X - m
            comps.append((-0.5 * np.sum(d * d, 1) / self.s**2 - np.log(2 * np.pi * self.s**2), -d / self.s**2))
        L = np.stack([np.log(self.w[i]) + comps[i][0] for i in range(2)], 1)
        lp = np.logaddexp(L[:, 0], L[:, 1])
        r = np.exp(L - lp[:, None])
        return lp, r[:, :1] * comps[0][1] + r[:, 1:] * comps[1][1]

    def log_prob(self, X):
        return self.log_prob_and_grad(X)[0]


def test_single_gaussian_recovers_mean_and_covariance():
    C = np.array([[0.5, 0.3, 0.0], [0.3, 0.4, -0.1], [0.0, -0.1, 0.2]])
    t = GaussianTarget([1.0, -2.0, 0.5], C)
    q = GaussianMixture(np.zeros((1, 3)))
    r = fit(t, q, steps=1500, samples=64, seed=0, progress=False)
    np.testing.assert_allclose(q.means[0], t.mean, atol=0.05)
    np.testing.assert_allclose(q.covariances[0], C, atol=0.05)
    assert abs(np.mean(r.history["neg_elbo"][-100:])) < 0.02       # KL → 0 for a normalised target


def test_two_components_recover_both_modes_and_weights():
    t = TwoModes()
    q = GaussianMixture(np.array([[-1.0, 0.5], [1.0, 0.5]]), chol=np.broadcast_to(np.eye(2) * 0.5, (2, 2, 2)).copy())
    fit(t, q, steps=1500, samples=64, seed=1, progress=False, reseed_every=0)
    order = np.argsort(q.means[:, 0])
    np.testing.assert_allclose(q.means[order], [t.a, t.b], atol=0.05)
    np.testing.assert_allclose(q.weights[order], t.w, atol=0.05)


def test_same_seed_same_result_and_other_seed_differs():
    t = TwoModes()
    runs = []
    for seed in (3, 3, 4):
        q = GaussianMixture(np.array([[-1.0, 0.0], [1.0, 0.0]]))
        fit(t, q, steps=50, samples=8, seed=seed, progress=False)
        runs.append(q.get_params())
    for k in runs[0]:
        np.testing.assert_array_equal(runs[0][k], runs[1][k])
    assert not np.allclose(runs[0]["means"], runs[2]["means"])


def test_resume_from_checkpoint_equals_uninterrupted_run(tmp_path):
    t = TwoModes()
    def fresh():
        return GaussianMixture(np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    q_full = fresh()
    fit(t, q_full, steps=60, samples=8, seed=5, progress=False, reseed_every=10)
    ck = tmp_path / "ck.npz"
    q_a = fresh()
    r = fit(t, q_a, steps=60, samples=8, seed=5, progress=False, reseed_every=10, checkpoint=ck,
            checkpoint_every=20, time_budget=0.0)       # stops after its first step, checkpoint written
    assert r.steps == 1 and r.stopped and "time budget" in r.stopped
    q_b = fresh()
    r2 = fit(t, q_b, steps=60, samples=8, seed=5, progress=False, reseed_every=10, checkpoint=ck, resume=True)
    assert r2.steps == 60 and len(r2.history["neg_elbo"]) == 60
    for k, v in q_full.get_params().items():
        np.testing.assert_allclose(q_b.params[k], v, rtol=0, atol=1e-12)


def test_nan_in_target_stops_cleanly_and_keeps_last_good_parameters():
    class Breaks(TwoModes):
        calls = 0

        def log_prob_and_grad(self, X):
            Breaks.calls += 1
            lp, g = super().log_prob_and_grad(X)
            if Breaks.calls > 5:
                lp[3] = np.nan
            return lp, g
    q = GaussianMixture(np.array([[-1.0, 0.0], [1.0, 0.0]]))
    r = fit(Breaks(), q, steps=20, samples=8, seed=0, progress=False)
    assert r.steps == 5 and "stopped at step 5" in r.stopped and "target" in r.stopped
    assert all(np.all(np.isfinite(v)) for v in q.params.values())
    assert len(r.history["neg_elbo"]) == 5


def test_annealing_schedule_sets_temperature_and_history_reports_untempered_elbo():
    t = GaussianTarget([0.0, 0.0], np.eye(2))
    q = GaussianMixture(np.zeros((1, 2)))
    r = fit(t, q, steps=100, samples=16, seed=0, progress=False, schedule=anneal(10.0, 1.0, 0.5))
    T = np.array(r.history["temperature"])
    assert T[0] == pytest.approx(10.0) and T[-1] == pytest.approx(1.0) and np.all(np.diff(T) <= 1e-12)
    assert t.temperature == pytest.approx(1.0)
    assert abs(r.history["neg_elbo"][-1]) < 0.3


def test_bad_fit_input_is_rejected():
    t = TwoModes()
    q = GaussianMixture(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="steps"):
        fit(t, q, steps=-1)
    with pytest.raises(ValueError, match="samples"):
        fit(t, q, samples=0)
    with pytest.raises(ValueError, match="dimension"):
        fit(GaussianTarget(np.zeros(3), np.eye(3)), q, steps=1)
    with pytest.raises(ValueError, match="n_components|K >= 1"):
        GaussianMixture(np.zeros((0, 2)))
