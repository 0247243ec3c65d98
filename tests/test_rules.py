"""The update rules and the hooks: the whitened coordinates' chain rule against central finite differences
(unconditional and conditional models, at a reference other than the current factor), the whitened step's
scale, convergence and re-whitening, the natural-gradient pieces, splitting, re-seeding."""

import numpy as np
import pytest
from analytic import GaussianTarget, two_bumps
from conftest import central_jacobian

from pinvi.distributions import BananaMixture, ConditionalGaussianMixture, GaussianMixture
from pinvi.inference.hooks import Reseed, Split
from pinvi.inference.loop import Budget, run
from pinvi.inference.objectives import ELBO, ConditionalELBO, draw_eta, draw_eta_conditional
from pinvi.inference.rules import (IBLR, Adam, StepContext, WhitenedAdam, allocate_samples, iblr_step, stein_hessian,
                                   weight_step)
from pinvi.tasks import BoxSampler


class Curved:
    """log p̃(x) = −(x1 − x0²)²/0.5 − ½‖x‖² (non-Gaussian), optionally with a task parameter shifting it."""

    exact_gradient = True

    def __init__(self, dim=3, task_dim=None):
        self.dim, self.task_dim, self.temperature = dim, task_dim, 1.0

    def log_prob_and_grad(self, X, y=None):
        shift = 0.0 if y is None else np.broadcast_to(np.asarray(y, float), (len(X), self.task_dim))[:, :1]
        r = X[:, 1] - X[:, 0] ** 2 - (0.0 if y is None else shift[:, 0])
        d = X - 0.3 * (0.0 if y is None else shift)
        lp = -r ** 2 / 0.5 - 0.5 * np.sum(d ** 2, 1)
        g = -d
        g[:, 0] += 4 * r * X[:, 0] / 0.5
        g[:, 1] -= 2 * r / 0.5
        return lp, g

    def log_prob(self, X, y=None):
        return self.log_prob_and_grad(X, y)[0]


def _random_factor(rng, K, D):
    L = np.tril(rng.normal(size=(K, D, D)) * 0.3, -1)
    L[:, np.arange(D), np.arange(D)] = np.exp(rng.normal(size=(K, D)) * 0.3 - 0.5)
    return L


def _models(rng):
    K, D = 3, 3
    yield "gaussian", GaussianMixture(rng.normal(size=(K, D)), chol=_random_factor(rng, K, D),
                                      logits=rng.normal(size=K)), None
    yield "banana", BananaMixture(rng.normal(size=(K, D)), chol=_random_factor(rng, K, D), logits=rng.normal(size=K),
                                  kappa=rng.normal(size=(K, D - 1)) * 0.2), None
    yield "conditional", ConditionalGaussianMixture(rng.normal(size=(K, D)), W=rng.normal(size=(K, D, 2)) * 0.5,
                                                    chol=_random_factor(rng, K, D), gate_A=rng.normal(size=(K, 2)),
                                                    gate_b=rng.normal(size=K)), rng.normal(size=(3, 2))


@pytest.mark.parametrize("which", ["gaussian", "banana", "conditional"])
def test_whitened_gradient_is_the_chain_rule_of_its_coordinates(which):
    """∂L̂/∂(m, a) of location = location₀ + L₀ m, L = L₀ A(a), at a point where the reference (L₀, location₀)
    is not the current factor (A ≠ I, m ≠ 0), by central finite differences with the noise held fixed."""
    rng = np.random.default_rng(11)
    name, model, Y = next((n, m, y) for n, m, y in _models(rng) if n == which)
    if Y is None:
        objective = ELBO(Curved())
        eta = draw_eta(model, 4, rng)

        def value_and_grads():
            from pinvi.inference.objectives import neg_elbo_and_grad
            return neg_elbo_and_grad(model, objective.target, eta=eta)[:2]
    else:
        objective = ConditionalELBO(Curved(3, 2), BoxSampler([-1, -1], [1, 1]))
        eta = draw_eta_conditional(model, len(Y), 4, rng)

        def value_and_grads():
            from pinvi.inference.objectives import conditional_neg_elbo_and_grad
            return conditional_neg_elbo_and_grad(model, objective.target, Y, eta=eta)[:2]
    rule = WhitenedAdam(samples=4, rewhiten_every=0)
    rule.prepare(model, objective)
    for key in rule.w:                                         # move away from the reference: A ≠ I, m ≠ 0
        rule.w[key][...] = rng.normal(size=rule.w[key].shape) * 0.2
    rule.w["chol_raw"][...] = np.tril(rule.w["chol_raw"])
    rule._apply(model)
    _, grads = value_and_grads()
    g = rule._whitened_grads(model, grads)
    base = {k: v.copy() for k, v in rule.w.items()}
    for key in base:
        shape = base[key].shape
        mask = np.tril(np.ones(shape[1:])) if key == "chol_raw" else np.ones(shape[1:])

        def f(z):
            rule.w[key][...] = base[key] + z.reshape(shape) * mask
            rule._apply(model)
            return value_and_grads()[0]
        fd = central_jacobian(f, np.zeros(int(np.prod(shape))), eps=1e-6).reshape(shape) * mask
        rule.w[key][...] = base[key]
        rule._apply(model)
        err = np.max(np.abs(g[key] * mask - fd))
        assert err <= 2e-6 * max(1.0, np.max(np.abs(fd))), f"{which} {key}: max error {err:.3e}"
        assert np.max(np.abs(g[key])) > 1e-3                    # a real gradient, not zeros
    for key in set(model.params) - set(base):
        assert g[key] is grads[key]                             # the other parameters take plain steps


def test_whitened_step_equals_a_plain_step_at_unit_factors_and_scales_with_the_factor():
    """With L_k = I the whitened and the plain Adam steps coincide; with L_k = s·I the mean moves s times as far."""
    t = Curved()
    moves = {}
    for s in (1.0, 0.01):
        rng = np.random.default_rng(2)
        base = GaussianMixture(rng.normal(size=(2, 3)), chol=np.broadcast_to(s * np.eye(3), (2, 3, 3)).copy())
        plain, white = base.copy(), base.copy()
        lr = {"means": 0.05, "chol_raw": 0.05, "logits": 0.05}
        for model, rule in ((plain, Adam(samples=4, lr=lr)), (white, WhitenedAdam(samples=4, lr=lr))):
            rule.prepare(model, ELBO(t))
            rule.step(model, ELBO(t), StepContext(step=0, fraction=0.0, lr_scale=1.0, rng=np.random.default_rng(0)))
        if s == 1.0:
            for key in plain.params:
                np.testing.assert_allclose(white.params[key], plain.params[key], atol=1e-12, err_msg=key)
        moves[s] = (np.abs(white.means - base.means).max(), np.abs(plain.means - base.means).max())
    assert moves[0.01][1] == pytest.approx(moves[1.0][1], rel=0.05)      # plain: ≈ lr whatever the scale
    assert moves[0.01][0] == pytest.approx(0.01 * moves[1.0][0], rel=0.05)   # whitened: ≈ lr · s


def test_whitened_steps_converge_across_scales_and_rewhitening_fixes_a_badly_scaled_start():
    target = GaussianTarget([0.3, -0.2], np.diag([1.0, 1e-4]))
    q = GaussianMixture(np.array([[0.0, -0.19]]), chol=np.diag([0.5, 0.02])[None])   # about the right scales
    r = run(ELBO(target), q, WhitenedAdam(samples=20, rewhiten_every=0, lr={"means": 0.05, "chol_raw": 0.05}),
            Budget(steps=800), decay=0.05, progress=False)
    assert r.evaluations == 800 * 20 == target.evaluations
    np.testing.assert_allclose(np.sqrt(np.diag(q.covariances[0])), [1.0, 0.01], rtol=0.1)
    assert abs(q.means[0, 0] - 0.3) < 0.1 and abs(q.means[0, 1] + 0.2) < 0.002
    for every, ok in ((0, False), (50, True)):               # widths 0.01 and 1 against 1 and 0.01
        target = GaussianTarget([0.3, -0.2], np.diag([1.0, 1e-4]))
        q = GaussianMixture(np.zeros((1, 2)), chol=np.diag([0.01, 1.0])[None])
        run(ELBO(target), q, WhitenedAdam(samples=20, rewhiten_every=every, lr={"means": 0.05, "chol_raw": 0.05}),
            Budget(steps=1500), decay=0.05, progress=False)
        close = np.allclose(np.sqrt(np.diag(q.covariances[0])), [1.0, 0.01], rtol=0.1) and \
            np.allclose(q.means[0], [0.3, -0.2], atol=0.05)
        assert close == ok, (every, q.means[0], np.diag(q.covariances[0]))


def test_a_zero_step_size_freezes_its_group():
    q = GaussianMixture(np.array([[0.1, 0.0], [2.0, 1.0]]), chol=np.broadcast_to(np.eye(2) * 0.5, (2, 2, 2)).copy())
    before = q.get_params()
    run(ELBO(GaussianTarget([0.0, 0.0], np.eye(2))), q, WhitenedAdam(samples=4, lr={"means": 0.0, "logits": 0.0}),
        Budget(steps=5), progress=False)
    np.testing.assert_array_equal(q.means, before["means"])
    np.testing.assert_array_equal(q.params["logits"], before["logits"])
    assert not np.allclose(q.params["chol_raw"], before["chol_raw"])


# ------------------------------------------------------------------------------------------ natural gradient
def test_allocate_samples():
    w = np.array([0.7, 0.1, 0.1, 0.1])
    S = allocate_samples(w, 40, minimum=2, share=0.5)
    assert S.sum() <= 40 and S.sum() >= 37 and np.all(S >= 2)
    assert S[0] > S[1] == S[2] == S[3]
    np.testing.assert_array_equal(allocate_samples(w, 40, minimum=2, share=0.0), [10, 10, 10, 10])
    np.testing.assert_array_equal(allocate_samples(w, 8, minimum=2, share=1.0), [2, 2, 2, 2])
    with pytest.raises(ValueError):
        allocate_samples(w, 7, minimum=2)


def test_stein_hessian_recovers_a_quadratic():
    rng = np.random.default_rng(1)
    D, K, S = 3, 2, 40000
    H = np.array([[[-2.0, 0.5, 0], [0.5, -1.0, 0.2], [0, 0.2, -3.0]], [[-1.0, 0, 0], [0, -5.0, 1.0], [0, 1.0, -2.0]]])
    b = np.array([[1.0, 0, -1], [0.5, 2, 0]])
    L = np.array([np.diag([0.5, 1.0, 0.2]), [[1.0, 0, 0], [0.3, 0.5, 0], [0.1, -0.2, 0.4]]])
    eta = rng.standard_normal((K * S, D))
    comp = np.repeat(np.arange(K), S)
    h = b[comp] + np.einsum("nij,nj->ni", H[comp], np.einsum("nij,nj->ni", L[comp], eta))
    est = stein_hessian(h, eta, np.linalg.inv(L), np.full(K, S))
    np.testing.assert_allclose(est, H, atol=0.1)
    np.testing.assert_allclose(est, est.transpose(0, 2, 1))
    with pytest.raises(ValueError):
        stein_hessian(h[:3], eta[:3], np.linalg.inv(L)[:1], np.array([3]) - 2)


def test_iblr_step_converges_to_a_gaussian_target_and_beta_means_moves_the_means_only():
    m = np.array([1.0, -2.0])
    P = np.array([[4.0, 1.0], [1.0, 2.0]])
    mu, L = np.zeros((1, 2)), np.eye(2)[None] * 3.0
    for _ in range(60):
        Lam = np.linalg.inv(L[0] @ L[0].T)
        mu, L = iblr_step(mu, L, (-P @ (mu[0] - m))[None], (-P + Lam)[None], 0.5)
    np.testing.assert_allclose(mu[0], m, atol=1e-6)
    np.testing.assert_allclose(L[0] @ L[0].T, np.linalg.inv(P), atol=1e-6)
    g, hess = np.array([[1.0, 0.0]]), np.array([[[-1.0, 0.0], [0.0, -1.0]]])
    mu_a, L_a = iblr_step(np.zeros((1, 2)), np.eye(2)[None], g, hess, 0.5)
    mu_b, L_b = iblr_step(np.zeros((1, 2)), np.eye(2)[None], g, hess, 0.5, beta_means=0.0)
    np.testing.assert_array_equal(L_a, L_b)
    assert np.abs(mu_a).max() > 0.1 and np.all(mu_b == 0)


def test_iblr_step_stays_positive_definite_and_clips():
    L = np.eye(2)[None]
    hess = np.array([[[50.0, 0.0], [0.0, -50.0]]])
    for beta in (0.1, 1.0, 10.0):
        _, L2 = iblr_step(np.zeros((1, 2)), L, np.zeros((1, 2)), hess, beta)
        ev = np.linalg.eigvalsh(L2[0] @ L2[0].T)
        assert np.all(ev > 0) and np.all(ev <= 2.0 + 1e-12)
    _, L3 = iblr_step(np.zeros((1, 2)), L, np.zeros((1, 2)), hess, 1.0, max_step=0.1)
    ev = np.sort(np.linalg.eigvalsh(L3[0] @ L3[0].T))
    np.testing.assert_allclose(ev, np.sort(1 / np.array([1 - 0.1 + 0.005, 1 + 0.1 + 0.005])), rtol=1e-9)


def test_weight_step_fixed_point():
    e = np.array([-1.0, -3.0, 0.5])
    lw = np.log(np.full(3, 1 / 3))
    for _ in range(200):
        lw = weight_step(lw, lw - e, 0.2)
    np.testing.assert_allclose(np.exp(lw), np.exp(e) / np.exp(e).sum(), rtol=1e-6)


# ------------------------------------------------------------------------------------------ hooks
def test_split_preserves_every_pair_s_moments_and_doubles_the_optimiser_rows():
    from pinvi.inference.hooks import split_components
    rng = np.random.default_rng(2)
    means = rng.normal(size=(3, 4))
    chol = _random_factor(rng, 3, 4) + np.eye(4)
    lw = np.log([0.5, 0.3, 0.2])
    m2, c2, l2, parent = split_components(means, chol, lw, which=[0, 2], offset=0.6)
    np.testing.assert_array_equal(parent, [0, 1, 2, 0, 2])
    assert np.exp(l2).sum() == pytest.approx(1.0)
    for k, child in ((0, 3), (2, 4)):
        pair_mean = 0.5 * (m2[k] + m2[child])
        d = m2[k] - pair_mean
        pair_cov = 0.5 * (c2[k] @ c2[k].T + c2[child] @ c2[child].T) + np.outer(d, d)
        np.testing.assert_allclose(pair_mean, means[k], atol=1e-12)
        np.testing.assert_allclose(pair_cov, chol[k] @ chol[k].T, atol=1e-10)
    q = GaussianMixture(means, chol=chol, weights=[0.5, 0.3, 0.2])
    rule = Adam(samples=2)
    objective = ELBO(GaussianTarget(np.zeros(4), np.eye(4)))
    rule.prepare(q, objective)
    rule.step(q, objective, StepContext(step=0, fraction=0.0, lr_scale=1.0, rng=rng))
    mean_before = q.sample(200000, np.random.default_rng(0)).mean(0)
    assert Split(at=(0.5,)).before_step(StepContext(step=1, fraction=0.6, lr_scale=1.0, rng=rng), q, objective,
                                        rule) == 3
    assert q.n_components == 6 and rule.opt.m["means"].shape == (6, 4)
    np.testing.assert_allclose(q.sample(200000, np.random.default_rng(0)).mean(0), mean_before, atol=0.02)
    with pytest.raises(ValueError, match="Gaussian"):
        Split(at=(0.5,)).before_step(StepContext(step=1, fraction=0.6, lr_scale=1.0, rng=rng),
                                     BananaMixture(np.zeros((2, 4))), objective, rule)


def test_reseed_moves_a_light_component_to_the_best_sample_with_its_source_factor_and_half_its_weight():
    q = GaussianMixture(np.zeros((3, 2)), chol=np.stack([np.eye(2), 2 * np.eye(2), 3 * np.eye(2)]),
                        weights=[0.6, 0.399, 0.001])
    objective = ELBO(GaussianTarget(np.zeros(2), np.eye(2)))
    rule = Adam(samples=1)
    rule.prepare(q, objective)
    info = {"X": np.array([[1.0, 1], [5, 5], [2, 2]]), "log_p": np.array([0.0, 3.0, 1.0]), "log_q": np.zeros(3),
            "component": np.array([0, 1, 0])}
    ctx = StepContext(step=9, fraction=0.5, lr_scale=1.0, rng=np.random.default_rng(0))
    assert Reseed(every=10, threshold=0.05).after_step(ctx, q, objective, rule, info) == 1
    np.testing.assert_array_equal(q.means[2], [5, 5])
    np.testing.assert_allclose(q.chol[2], 2 * np.eye(2))       # the factor of the component that drew the sample
    np.testing.assert_allclose(q.weights, np.array([0.6, 0.1995, 0.1995]) / 0.999, rtol=1e-9)   # its own mass goes
    ctx.step = 10                                              # not a re-seeding step
    assert Reseed(every=10, threshold=0.5).after_step(ctx, q, objective, rule, info) == 0


def test_iblr_fits_within_its_budget_and_splitting_keeps_the_fit():
    t = two_bumps()
    q = GaussianMixture(np.array([[2.5, 0.3], [-2.5, 0.5]]), chol=np.broadcast_to(np.eye(2), (2, 2, 2)).copy())
    r = run(ELBO(t), q, IBLR(samples=4), Budget(evaluations=6000), hooks=[Split((0.5,))], seed=7, progress=False)
    assert q.n_components == 4 and r.evaluations <= 6000
    assert np.all(np.diff(r.history["evaluations"]) > 0) and r.history["components"][-1] == 4


# ------------------------------------------------------------------------------------------ the talos pieces
def test_the_spread_bonus_gradient_is_the_derivative_of_the_mixture_s_mean_joint_spread():
    """∂(λ R)/∂μ_k · π_k with R = mean_j sd_j(q) from the mixture's moments, against central differences."""
    rng = np.random.default_rng(4)
    K, D = 4, 5
    q = GaussianMixture(rng.normal(size=(K, D)), chol=_random_factor(rng, K, D), logits=rng.normal(size=K))
    idx = np.array([0, 2, 3])
    objective = ELBO(Curved(D), spread_bonus=3.0, spread_index=idx)

    def R(flat):
        m = flat.reshape(K, D)
        w = q.weights
        var = np.einsum("kii->ki", q.covariances)
        mbar = w @ m
        sd = np.sqrt(w @ (var + m ** 2) - mbar ** 2)
        return 3.0 * np.mean(sd[idx])
    fd = central_jacobian(R, q.means.ravel()).reshape(K, D)
    analytic = q.weights[:, None] * objective.spread_gradient(q)
    np.testing.assert_allclose(analytic, fd, rtol=1e-6, atol=1e-9)
    assert np.all(analytic[:, [1, 4]] == 0) and np.abs(analytic).max() > 0.01
    with pytest.raises(ValueError, match="spread_bonus"):
        ELBO(Curved(D), spread_bonus=-1.0)


def test_free_splits_shrink_the_freest_joint_and_keep_the_rest_of_each_component():
    from pinvi.inference.hooks import split_free
    rng = np.random.default_rng(5)
    K, D = 3, 4
    means = rng.normal(size=(K, D))
    chol = _random_factor(rng, K, D)
    chol[:, 2, 2] = 3.0                                      # coordinate 2 is the widest, given the others
    m2, c2, lw2, parent = split_free(means, chol, np.log(np.full(K, 1 / K)), offset=1.15, shrink=0.67)
    np.testing.assert_array_equal(parent, np.r_[np.arange(K), np.arange(K)])
    np.testing.assert_allclose(np.exp(lw2).sum(), 1.0)
    S = chol @ chol.transpose(0, 2, 1)
    S2 = c2 @ c2.transpose(0, 2, 1)
    for k in range(K):
        s = np.sqrt(S[k, 2, 2])
        np.testing.assert_allclose(m2[k] - means[k], 1.15 * S[k, :, 2] / s, atol=1e-12)     # along Σ e_j
        np.testing.assert_allclose(m2[K + k], 2 * means[k] - m2[k], atol=1e-12)
        np.testing.assert_allclose(np.sqrt(S2[k, 2, 2]), 0.67 * s, rtol=1e-10)            # its std shrinks
        # the conditional structure of the others given x_j is kept: Σ_2 = Σ − (1 − shrink²) v vᵀ
        v = S[k, :, 2] / s
        np.testing.assert_allclose(S2[k], S[k] - (1 - 0.67 ** 2) * np.outer(v, v), atol=1e-10)


def test_the_final_splits_run_once_after_the_budget_and_not_again_on_resume(tmp_path):
    from pinvi.inference.hooks import FinalSplit
    t = two_bumps()
    ck = tmp_path / "ck.npz"

    def fresh():
        return GaussianMixture(np.array([[2.5, 0.3], [-2.5, 0.5]]), chol=np.broadcast_to(np.eye(2), (2, 2, 2)).copy())
    q = fresh()
    r = run(ELBO(t), q, IBLR(samples=4), Budget(steps=10), hooks=[FinalSplit(2)], progress=False, checkpoint=ck)
    assert q.n_components == 8 and r.history["components"][-1] == 2 and r.evaluations == t.evaluations
    q2 = fresh()
    run(ELBO(t), q2, IBLR(samples=4), Budget(steps=10), hooks=[FinalSplit(2)], progress=False, checkpoint=ck,
        resume=True)
    assert q2.n_components == 8
    np.testing.assert_array_equal(q2.means, q.means)
    q3 = fresh()
    run(ELBO(t), q3, IBLR(samples=4), Budget(steps=100, seconds=1e-9), hooks=[FinalSplit(2)], progress=False)
    assert q3.n_components == 2                               # a time budget is not the end of the recipe


def test_the_geometric_schedule_holds_then_decays_and_bad_schedules_are_refused():
    from pinvi.inference.hooks import step_schedule
    f = step_schedule({"kind": "geometric", "final": 0.01, "hold": 0.2})
    assert f(0.0) == 1.0 and f(0.2) == 1.0 and f(1.0) == pytest.approx(0.01)
    assert f(0.6) == pytest.approx(0.1)                      # halfway through the decay: √0.01
    assert step_schedule(None)(0.7) == 1.0 and step_schedule(0.5)(1.0) == pytest.approx(0.5)
    for bad in (0.0, 2.0, {"kind": "stairs", "final": 0.1}, {"final": 0.1, "hold": 1.0}, "cosine"):
        with pytest.raises(ValueError, match="decay"):
            step_schedule(bad)
