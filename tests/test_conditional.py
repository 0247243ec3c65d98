"""Conditional mixtures of experts q(x | y): densities, sampling, files, the objective's hand-derived gradient
(against finite differences with the noise and the tasks held fixed), the training loop, recovery of known
conditionals, the concentrated-p(y) limit against a plain Gaussian mixture, the conditional problems, bad input."""

import io
import time

import numpy as np
import pytest

from conftest import central_jacobian

from pinvi.distributions import GaussianMixture
from pinvi.distributions.conditional import ConditionalGaussianMixture
from pinvi.errors import NonFiniteError
from pinvi.inference.hooks import FactorRepair, Reseed, WeightFreeze
from pinvi.inference.loop import Budget, run
from pinvi.inference.objectives import ELBO, ConditionalELBO, neg_elbo
from pinvi.inference.objectives import conditional_neg_elbo_and_grad as neg_elbo_and_grad
from pinvi.inference.objectives import draw_eta_conditional as draw_eta
from pinvi.inference.rules import Adam, WhitenedAdam
from pinvi.inference.starts import conditional_box_mixture as initial_conditional
from pinvi.tasks import BoxSampler, DatasetSampler, FixedTask, ShellSampler


def neg_elbo_at(model, target, y, n=10000, rng=None):
    return neg_elbo(model.at(y), FixedTask(target, y), n=n, rng=rng)


def fit_conditional(target, model, sampler, *, steps, tasks=8, samples=4, seed=0, score=True, lr=None, whitened=True,
                    reseed_every=0, gate_fraction=0.2, max_condition=1e8, **kw):
    """The conditional training as the recipes run it: the one loop with the conditional −ELBO."""
    rule = WhitenedAdam(samples=samples, score=score, lr=lr) if whitened else Adam(samples=samples, score=score,
                                                                                   lr=lr)
    hooks = [WeightFreeze(gate_fraction), FactorRepair(max_condition)]
    if reseed_every:
        hooks.append(Reseed(reseed_every))
    kw.setdefault("progress", False)
    return run(ConditionalELBO(target, sampler, tasks), model, rule, Budget(steps=steps, seconds=kw.pop("seconds", None)),
               hooks=hooks, seed=seed, **kw)


# ------------------------------------------------------------------ analytic conditional targets
class CurvedTarget:
    """log p̃(x | y) = −(x1 − x0² − y0)²/0.5 − ½ ‖x − 0.3 y_last‖² (non-Gaussian, depends on y)."""

    exact_gradient = True

    def __init__(self, dim=3, task_dim=2):
        self.dim, self.task_dim, self.temperature = dim, task_dim, 1.0

    def log_prob_and_grad(self, X, y=None):
        Y = np.broadcast_to(np.asarray(y, float), (len(X), self.task_dim))
        r = X[:, 1] - X[:, 0] ** 2 - Y[:, 0]
        d = X - 0.3 * Y[:, -1:]
        lp = -r ** 2 / 0.5 - 0.5 * np.sum(d ** 2, 1)
        g = -d
        g[:, 0] += 4 * r * X[:, 0] / 0.5
        g[:, 1] -= 2 * r / 0.5
        return lp / self.temperature, g / self.temperature

    def log_prob(self, X, y=None):
        return self.log_prob_and_grad(X, y)[0]


class MoETarget:
    """An exact mixture of experts p(x | y) = Σ_k h_k(y) N(x | A_k y + b_k, C_k), softmax gates (normalised)."""

    exact_gradient = True

    def __init__(self, A, b, C, gate_A, gate_b):
        self.A, self.b, self.C = np.asarray(A, float), np.asarray(b, float), np.asarray(C, float)
        self.gA, self.gb = np.asarray(gate_A, float), np.asarray(gate_b, float)
        self.K, self.dim, self.task_dim = self.A.shape
        self.P = np.linalg.inv(self.C)
        self.logdet = np.linalg.slogdet(self.C)[1]

    def log_prob_and_grad(self, X, y=None):
        Y = np.broadcast_to(np.asarray(y, float), (len(X), self.task_dim))
        s = Y @ self.gA.T + self.gb
        logh = s - np.logaddexp.reduce(s, axis=1, keepdims=True)
        comps, grads = [], []
        for k in range(self.K):
            d = X - (Y @ self.A[k].T + self.b[k])
            comps.append(logh[:, k] - 0.5 * np.einsum("ni,ij,nj->n", d, self.P[k], d) - 0.5 * self.logdet[k]
                         - 0.5 * self.dim * np.log(2 * np.pi))
            grads.append(-d @ self.P[k])
        A = np.stack(comps, 1)
        lp = np.logaddexp.reduce(A, axis=1)
        r = np.exp(A - lp[:, None])
        return lp, sum(r[:, k:k + 1] * grads[k] for k in range(self.K))

    def log_prob(self, X, y=None):
        return self.log_prob_and_grad(X, y)[0]


def random_model(gate, rng, K=3, D=3, dy=2):
    L = np.tril(rng.normal(size=(K, D, D)) * 0.3, -1)
    L[:, np.arange(D), np.arange(D)] = np.exp(rng.normal(size=(K, D)) * 0.3 - 0.5)
    if gate == "softmax":
        kw = dict(gate_A=rng.normal(size=(K, dy)), gate_b=rng.normal(size=K))
    else:
        S = np.tril(rng.normal(size=(K, dy, dy)) * 0.3, -1)
        S[:, np.arange(dy), np.arange(dy)] = np.exp(rng.normal(size=(K, dy)) * 0.3)
        w = rng.random(K) + 0.2
        kw = dict(gate_weights=w / w.sum(), gate_means=rng.normal(size=(K, dy)), gate_chol=S)
    return ConditionalGaussianMixture(rng.normal(size=(K, D)) * 0.7, W=rng.normal(size=(K, D, dy)) * 0.5, chol=L,
                                      gate=gate, y_shift=rng.normal(size=dy), y_scale=rng.random(dy) + 0.5, **kw)


GATES = ["softmax", "gaussian"]


# ------------------------------------------------------------------ densities and sampling
@pytest.mark.parametrize("gate", GATES)
def test_log_prob_is_the_gaussian_mixture_at_y_and_its_x_gradient_matches_fd(gate):
    rng = np.random.default_rng(0)
    m = random_model(gate, rng)
    y = rng.normal(size=2)
    X = rng.normal(size=(7, 3))
    gm = m.at(y)
    np.testing.assert_allclose(m.log_prob(X, y), gm.log_prob(X), rtol=0, atol=1e-12)
    lp, g = m.log_prob_and_grad(X, y)
    np.testing.assert_allclose(lp, gm.log_prob(X), atol=1e-12)
    for n in range(3):
        fd = central_jacobian(lambda x: m.log_prob(x[None], y)[0], X[n])
        np.testing.assert_allclose(g[n], fd, rtol=1e-6, atol=1e-8)
    # one task parameter per row gives the same as row by row
    Y = rng.normal(size=(7, 2))
    per_row = m.log_prob(X, Y)
    np.testing.assert_allclose(per_row, [m.log_prob(X[i:i + 1], Y[i])[0] for i in range(7)], atol=1e-12)
    # component means are W y + c in plain units; gates sum to one
    np.testing.assert_allclose(m.component_means(y)[0], m.W @ y + m.c, atol=1e-12)
    np.testing.assert_allclose(m.gates(Y).sum(1), 1.0, atol=1e-12)
    R = m.predict_proba(X, Y)
    np.testing.assert_allclose(R.sum(1), 1.0, atol=1e-12)


@pytest.mark.parametrize("gate", GATES)
def test_many_task_rows_take_the_chunked_path_with_the_same_results(gate, monkeypatch):
    import pinvi.distributions.conditional as mc
    rng = np.random.default_rng(11)
    m = random_model(gate, rng)
    X, Y = rng.normal(size=(300, 3)), rng.normal(size=(300, 2))
    idx = np.arange(300)
    w = rng.random(300)
    args = (X, m.normalise(Y), idx, m.log_gates(Y), m.factors())
    ref = m.density_pass(*args, wn=w)
    monkeypatch.setattr(mc, "_CHUNK_ELEMENTS", 64)          # 300 tasks are now "many": means per chunk
    out = m.density_pass(*args, wn=w)
    np.testing.assert_allclose(out[0], ref[0], atol=1e-12)
    np.testing.assert_allclose(out[1], ref[1], atol=1e-12)
    for k in ref[2]:
        np.testing.assert_allclose(out[2][k], ref[2][k], atol=1e-12)


def test_gaussian_gates_are_normalised_weighted_densities_and_softmax_gates_are_affine():
    from scipy.stats import multivariate_normal
    rng = np.random.default_rng(1)
    m = random_model("gaussian", rng)
    raw = m.raw_gate_parameters()
    y = rng.normal(size=2)
    dens = np.array([raw["gate_weights"][k] * multivariate_normal(raw["gate_means"][k],
                     raw["gate_chol"][k] @ raw["gate_chol"][k].T).pdf(y) for k in range(3)])
    np.testing.assert_allclose(m.gates(y)[0], dens / dens.sum(), rtol=1e-10)
    s = random_model("softmax", rng)
    raw = s.raw_gate_parameters()
    a = raw["gate_A"] @ y + raw["gate_b"]
    np.testing.assert_allclose(s.gates(y)[0], np.exp(a - a.max()) / np.exp(a - a.max()).sum(), rtol=1e-12)


@pytest.mark.parametrize("gate", GATES)
def test_samples_follow_q_at_y(gate):
    rng = np.random.default_rng(2)
    m = random_model(gate, rng)
    y = np.array([0.3, -0.2])
    X, lab = m.sample(y, 40000, np.random.default_rng(3), return_labels=True)
    assert X.shape == (40000, 3) and lab.shape == (40000,)
    gm = m.at(y)
    w = gm.weights
    mean = w @ gm.means
    cov = sum(w[k] * (gm.covariances[k] + np.outer(gm.means[k] - mean, gm.means[k] - mean)) for k in range(3))
    np.testing.assert_allclose(X.mean(0), mean, atol=0.02)
    np.testing.assert_allclose(np.cov(X.T), cov, atol=0.03)
    np.testing.assert_allclose(np.bincount(lab, minlength=3) / 40000, w, atol=0.01)
    # labels and samples agree: each sample is its component's mean plus L η
    k = lab[0]
    assert np.isfinite(m.at(y).component_log_prob(X[:1])[0, k])
    # several task parameters at once
    Y = rng.normal(size=(4, 2))
    assert m.sample(Y, 5, rng).shape == (4, 5, 3)
    assert m.sample(y, 0, rng).shape == (0, 3)


def test_sampling_1000_for_a_new_y_is_fast():
    """K = 50, D = 34, dy = 3 (the talos sizes): 1000 samples for a new y in a few milliseconds."""
    rng = np.random.default_rng(0)
    K, D = 50, 34
    m = ConditionalGaussianMixture(rng.normal(size=(K, D)), W=rng.normal(size=(K, D, 3)),
                                   chol=np.broadcast_to(0.1 * np.eye(D), (K, D, D)).copy(),
                                   gate_A=rng.normal(size=(K, 3)), gate_b=rng.normal(size=K))
    m.sample(np.zeros(3), 1000, rng)
    best = np.inf
    for _ in range(20):
        y = rng.normal(size=3)
        t = time.perf_counter()
        m.sample(y, 1000, rng)
        best = min(best, time.perf_counter() - t)
    assert best < 0.01, f"1000 samples took {best * 1e3:.2f} ms"      # ≤ 2 ms on an idle core; slack for CI


@pytest.mark.parametrize("gate", GATES)
def test_save_load_round_trip_and_plain_units(gate, tmp_path):
    rng = np.random.default_rng(4)
    m = random_model(gate, rng)
    path = tmp_path / "cq.npz"
    m.save(path, metadata={"problem": "toy", "seed": 3, "q_ref": np.zeros(3)})
    with np.load(path) as f:
        fields = set(f.files)
        assert str(f["family"]) == "conditional_gaussian" and str(f["gate"]) == gate
        W, c, chol = f["W"], f["c"], f["chol"]
        assert W.shape == (3, 3, 2) and c.shape == (3, 3) and chol.shape == (3, 3, 3)
        y = np.array([0.7, -1.1])
        np.testing.assert_allclose(m.component_means(y)[0], W @ y + c, atol=1e-12)     # plain y units
        if gate == "softmax":
            a = f["gate_A"] @ y + f["gate_b"]
            np.testing.assert_allclose(m.gates(y)[0], np.exp(a) / np.exp(a).sum(), rtol=1e-10)
    assert {"y_shift", "y_scale", "problem", "seed", "q_ref"} <= fields
    m2 = ConditionalGaussianMixture.load(path)
    assert m2.gate == gate and m2.metadata["problem"] == "toy" and m2.metadata["seed"] == 3
    for k, v in m.params.items():
        np.testing.assert_allclose(m2.params[k], v, rtol=1e-12, atol=1e-12)
    X, Y = rng.normal(size=(5, 3)), rng.normal(size=(5, 2))
    np.testing.assert_allclose(m2.log_prob(X, Y), m.log_prob(X, Y), atol=1e-10)
    np.testing.assert_allclose(m2.sample(Y[0], 50, np.random.default_rng(1)),
                               m.sample(Y[0], 50, np.random.default_rng(1)), atol=1e-10)
    GaussianMixture(np.zeros((1, 2))).save(tmp_path / "plain.npz")
    with pytest.raises(ValueError, match="not a 'conditional_gaussian'"):
        ConditionalGaussianMixture.load(tmp_path / "plain.npz")


# ------------------------------------------------------------------ the objective's gradient
def fd_objective(model, target, Y, eta, h=1e-6, frozen_log_q=False):
    """Central differences of the estimate in every parameter entry; frozen_log_q: log q evaluated with the
    unperturbed parameters (what the score-free gradient differentiates)."""
    ref = model.copy()

    def value():
        if not frozen_log_q:
            return neg_elbo_and_grad(model, target, Y, eta=eta)[0]
        # Σ_n Σ_k h_nk(λ) mean_s [log q_λ0(x_nks(λ) | y_n) − log p̃]
        _, _, info = neg_elbo_and_grad(model, target, Y, eta=eta, score=False)
        idx = info["task_index"]
        lq0 = ref.log_prob(info["X"], Y[idx])
        d = (lq0 - info["log_p"]).reshape(eta.shape[:3]).mean(2)
        return float(np.mean(np.sum(info["gates"] * d, axis=1)))

    out = {}
    for key, p in model.params.items():
        g = np.zeros_like(p)
        for idx in np.ndindex(p.shape):
            if key.endswith("chol_raw") and idx[-1] > idx[-2]:
                continue                                   # the upper triangle is ignored
            old = p[idx]
            p[idx] = old + h
            vp = value()
            p[idx] = old - h
            vm = value()
            p[idx] = old
            g[idx] = (vp - vm) / (2 * h)
        out[key] = g
    return out


@pytest.mark.parametrize("gate", GATES)
@pytest.mark.parametrize("score", [True, False])
def test_objective_gradient_matches_finite_differences(gate, score):
    rng = np.random.default_rng(5)
    m = random_model(gate, rng)
    t = CurvedTarget()
    Y = rng.normal(size=(4, 2))
    eta = draw_eta(m, 4, 5, rng)
    v, grads, info = neg_elbo_and_grad(m, t, Y, eta=eta, score=score)
    assert set(grads) == set(m.params) and info["evaluations"] == 4 * 3 * 5
    fd = fd_objective(m, t, Y, eta, frozen_log_q=not score)
    for key in m.params:
        err = np.max(np.abs(grads[key] - fd[key]))
        assert err <= 1e-6 * max(1.0, np.max(np.abs(fd[key]))), f"{gate} {key}: max error {err:.3e}"
    # the value is the average over the tasks of Σ_k h_k mean_s (log q − log p̃)
    lq = m.log_prob(info["X"], Y[info["task_index"]])
    d = (lq - t.log_prob(info["X"], Y[info["task_index"]])).reshape(4, 3, 5).mean(2)
    assert np.isclose(v, np.mean(np.sum(m.gates(Y) * d, 1)))


def test_objective_with_one_task_is_the_unconditional_elbo():
    from pinvi.inference.objectives import neg_elbo_and_grad as plain
    rng = np.random.default_rng(6)
    m = random_model("softmax", rng)
    t = CurvedTarget()
    y = rng.normal(size=2)
    eta = draw_eta(m, 1, 6, rng)
    v, g, _ = neg_elbo_and_grad(m, t, y[None], eta=eta)
    gm = m.at(y)
    v2, g2, _ = plain(gm, FixedTask(t, y), eta=eta[0])
    assert np.isclose(v, v2, rtol=1e-12)
    np.testing.assert_allclose(g["logits"], g2["logits"], atol=1e-10)        # gates = softmax(b̃ + ã ỹ)
    np.testing.assert_allclose(g["c"], g2["means"], atol=1e-10)
    np.testing.assert_allclose(g["chol_raw"], g2["chol_raw"], atol=1e-10)


# ------------------------------------------------------------------ recovery of known conditionals
def test_linear_gaussian_conditional_is_recovered():
    A = np.array([[[1.0, -0.5], [0.3, 0.8]]])
    b = np.array([[0.5, -1.0]])
    C = np.array([[[0.2, 0.05], [0.05, 0.1]]])
    t = MoETarget(A, b, C, np.zeros((1, 2)), np.zeros(1))
    sampler = BoxSampler([-1.0, -1.0], [1.0, 2.0])
    m = initial_conditional([-2, -2], [2, 2], 1, sampler, seed=0)
    r = fit_conditional(t, m, sampler, steps=1500, tasks=8, samples=8, seed=0, progress=False, score=False)
    assert r.stopped is None
    np.testing.assert_allclose(m.W[0], A[0], atol=0.03)
    np.testing.assert_allclose(m.c[0], b[0], atol=0.03)
    np.testing.assert_allclose(m.covariances[0], C[0], atol=0.01)
    for y in ([0.0, 0.0], [-0.9, 1.8], [0.7, -0.8]):
        ne = neg_elbo_at(m, t, np.array(y), n=4000, rng=np.random.default_rng(1))
        assert abs(ne.value) < 0.01                     # KL(q(·|y) ‖ p(·|y)) at held-out tasks


@pytest.mark.parametrize("gate", GATES)
def test_gated_two_branch_conditional_is_recovered(gate):
    """p(x | y) switches between two linear branches along y: recovered by K = 2 (KL at held-out y small)."""
    A = np.array([[[1.0], [0.0]], [[-1.0], [0.5]]])
    b = np.array([[2.0, 0.0], [-2.0, 0.0]])
    C = np.array([0.1 * np.eye(2), 0.05 * np.eye(2)])
    t = MoETarget(A, b, C, np.array([[3.0], [-3.0]]), np.zeros(2))
    sampler = BoxSampler([-1.0], [1.0])
    m = initial_conditional([-3, -1], [3, 1], 2, sampler, seed=1, gate=gate)
    fit_conditional(t, m, sampler, steps=1500, tasks=16, samples=8, seed=1, progress=False)
    kl = [neg_elbo_at(m, t, np.array([y]), n=4000, rng=np.random.default_rng(2)).value
          for y in (-0.9, -0.3, 0.0, 0.4, 0.8)]
    assert max(kl) < 0.05, kl


def test_concentrated_task_distribution_matches_a_gaussian_mixture_fitted_at_that_task():
    """p(y) = δ(y₀): the conditional fit reaches the −ELBO of a Gaussian mixture fitted at y₀ (same K, steps, seed)."""
    t = CurvedTarget()
    y0 = np.array([0.5, -0.4])
    K, steps, S, seed = 4, 600, 16, 3
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(K, 3))
    chol = np.broadcast_to(0.5 * np.eye(3), (K, 3, 3)).copy()
    gm = GaussianMixture(means, chol=chol)
    run(ELBO(FixedTask(t, y0)), gm, WhitenedAdam(samples=S), Budget(steps=steps), hooks=[WeightFreeze(0.2)],
        seed=seed, progress=False)
    cm = ConditionalGaussianMixture(means, chol=chol, task_dim=2, y_shift=y0)
    fit_conditional(t, cm, DatasetSampler(y0[None]), steps=steps, tasks=1, samples=S, seed=seed)
    e_gm = neg_elbo(gm, FixedTask(t, y0), 40000, np.random.default_rng(0)).value
    e_cm = neg_elbo_at(cm, t, y0, n=40000, rng=np.random.default_rng(0)).value
    assert abs(e_cm - e_gm) < 0.5, (e_cm, e_gm)


# ------------------------------------------------------------------ the loop
def _small_fit(**kw):
    t = CurvedTarget()
    m = initial_conditional([-2, -2, -2], [2, 2, 2], 3, BoxSampler([-1, -1], [1, 1]), seed=0)
    args = dict(steps=40, tasks=3, samples=4, seed=7, reseed_every=10)
    args.update(kw)
    return m, fit_conditional(t, m, BoxSampler([-1, -1], [1, 1]), **args)


def test_same_seed_same_result_gates_frozen_first_and_progress_lines():
    m1, r1 = _small_fit()
    m2, r2 = _small_fit()
    for k in m1.params:
        np.testing.assert_array_equal(m1.params[k], m2.params[k])
    m3, _ = _small_fit(seed=8)
    assert not np.allclose(m3.params["c"], m1.params["c"])
    assert set(r1.history) >= {"step", "neg_elbo", "entropy", "expected_log_p", "evaluations", "seconds"}
    assert r1.history["evaluations"][-1] == 40 * 3 * 3 * 4 == r1.evaluations
    m4, _ = _small_fit(steps=10, gate_fraction=1.0)
    m0 = initial_conditional([-2, -2, -2], [2, 2, 2], 3, BoxSampler([-1, -1], [1, 1]), seed=0)
    for k in m4.gate_keys:
        np.testing.assert_array_equal(m4.params[k], m0.params[k])
    assert not np.allclose(m4.params["c"], m0.params["c"])
    buf = io.StringIO()
    _small_fit(steps=5, progress=True, out=buf)
    assert "step      5/5" in buf.getvalue() and "-ELBO" in buf.getvalue()


def test_reseeding_judges_components_over_p_y_not_over_one_batch_of_tasks():
    """Local gates: a component with no mass at this step's tasks but mass elsewhere in p(y) stays; a component
    without mass anywhere is moved to a sample of the batch."""
    from pinvi.inference.rules import StepContext
    t = CurvedTarget(dim=2, task_dim=1)
    sampler = BoxSampler([-1.0], [1.0])
    m = ConditionalGaussianMixture(np.array([[-1.0, 0.0], [0.0, 0.0], [1.0, 0.0]]), task_dim=1,
                                   gate_A=np.array([[-20.0], [0.0], [20.0]]), gate_b=np.zeros(3))
    objective = ConditionalELBO(t, sampler, tasks=4)
    rule = Adam(samples=3)
    rule.prepare(m, objective)
    Y = np.full((4, 1), -1.0)                                  # this step's tasks: all where component 0 rules
    _, grads, info = neg_elbo_and_grad(m, t, Y, n_samples=3, rng=np.random.default_rng(0))
    assert info["gates"].mean(0)[2] < 1e-12                     # invisible in the batch ...
    hook = Reseed(every=1, threshold=1e-3)
    ctx = StepContext(step=0, fraction=0.5, lr_scale=1.0, rng=np.random.default_rng(1))
    before = m.get_params()
    assert hook.after_step(ctx, m, objective, rule, info) == 0  # ... but alive over p(y): not moved
    for key in before:
        np.testing.assert_array_equal(m.params[key], before[key])
    m.params["logits"][1] = -60.0                               # component 1: no mass anywhere
    _, grads, info = neg_elbo_and_grad(m, t, Y, n_samples=3, rng=np.random.default_rng(0))
    rule.opt.step(m.params, grads)
    assert hook.after_step(ctx, m, objective, rule, info) == 1
    assert np.all(rule.opt.t["c"][1] == 0) and np.all(rule.opt.t["c"][0] == 1)   # its optimiser rows restart
    assert any(np.allclose(m.c[1] + m.W[1] @ Y[0], x) for x in info["X"])  # its mean now sits on a sample
    assert m.gates(np.array([[0.3]]))[0, 1] > 0.01                        # and it has mass again


def test_resume_from_checkpoint_equals_uninterrupted_run(tmp_path):
    m_full, _ = _small_fit()
    ck = tmp_path / "ck.npz"
    m_a, r = _small_fit(checkpoint=ck, checkpoint_every=20, seconds=1e-9)
    assert r.steps == 1 and "time budget" in r.stopped
    m_b, r2 = _small_fit(checkpoint=ck, resume=True)
    assert r2.steps == 40 and len(r2.history["neg_elbo"]) == 40
    for k, v in m_full.params.items():
        np.testing.assert_array_equal(m_b.params[k], v)


def test_nan_in_target_stops_cleanly_and_keeps_last_good_parameters():
    class Breaks(CurvedTarget):
        calls = 0

        def log_prob_and_grad(self, X, y=None):
            Breaks.calls += 1
            lp, g = super().log_prob_and_grad(X, y)
            if Breaks.calls > 5:
                lp = lp.copy()
                lp[3] = np.nan
            return lp, g
    m = initial_conditional([-2, -2, -2], [2, 2, 2], 3, BoxSampler([-1, -1], [1, 1]), seed=0)
    buf = io.StringIO()
    r = fit_conditional(Breaks(), m, BoxSampler([-1, -1], [1, 1]), steps=20, tasks=2, samples=3, seed=0, out=buf)
    assert r.steps == 5 and "stopped in step 6" in r.stopped and "target" in r.stopped and r.status == "non-finite"
    assert all(np.all(np.isfinite(v)) for v in m.params.values())
    assert len(r.history["neg_elbo"]) == 5 and "stopped" in buf.getvalue()


def test_ill_conditioned_factors_are_repaired_to_their_diagonal():
    from pinvi.inference.rules import StepContext
    from pinvi.linalg import chol_from_raw
    rng = np.random.default_rng(0)
    D = 12
    L = np.broadcast_to(np.eye(D), (2, D, D)).copy()
    L[1] = np.tril(np.full((D, D), 0.5), -1) + np.diag(np.full(D, 1e-3))      # cond ~ 500^(D−1)
    m = ConditionalGaussianMixture(np.zeros((2, D)), chol=L, task_dim=1)
    objective = ConditionalELBO(CurvedTarget(D, 1), BoxSampler([0.0], [1.0]))
    rule = Adam()
    rule.prepare(m, objective)
    rule.opt.step(m.params, {k: rng.normal(size=v.shape) for k, v in m.params.items()})
    before = m.get_params()
    ctx = StepContext(step=0, fraction=0.5, lr_scale=1.0, rng=rng)
    assert FactorRepair(1e8).after_step(ctx, m, objective, rule, {}) == 1
    np.testing.assert_array_equal(m.params["chol_raw"][0], before["chol_raw"][0])
    np.testing.assert_allclose(m.chol[1], np.diag(np.diagonal(m.chol[1])))
    np.testing.assert_allclose(np.diagonal(m.chol[1]), np.diagonal(chol_from_raw(before["chol_raw"][1:])[0]))
    opt = rule.opt
    assert np.all(opt.t["chol_raw"][1] == 0) and np.all(opt.t["chol_raw"][0] == 1) and np.all(opt.t["c"] == 1)
    X = rng.normal(size=(5, D))
    assert np.all(np.isfinite(m.log_prob(X, np.zeros(1))))


def test_samplers():
    rng = np.random.default_rng(0)
    Y = BoxSampler([0, 1], [1, 3])(1000, rng)
    assert Y.shape == (1000, 2) and Y[:, 0].min() >= 0 and Y[:, 1].max() <= 3
    sh = ShellSampler([1.0, 0.0, 0.0], 0.2, 0.5)
    Y = sh(5000, rng)
    r = np.linalg.norm(Y - [1, 0, 0], axis=1)
    assert r.min() >= 0.2 - 1e-12 and r.max() <= 0.5 + 1e-12
    # uniform in volume: P(r ≤ ρ) = (ρ³ − a³)/(b³ − a³)
    assert abs(np.mean(r <= 0.4) - (0.4 ** 3 - 0.2 ** 3) / (0.5 ** 3 - 0.2 ** 3)) < 0.03
    data = rng.normal(size=(7, 2))
    Y = DatasetSampler(data)(100, rng)
    assert all(any(np.array_equal(row, d) for d in data) for row in Y)


# ------------------------------------------------------------------ bad input
def test_bad_input_gets_clear_errors():
    rng = np.random.default_rng(0)
    m = random_model("softmax", rng)
    X = rng.normal(size=(4, 3))
    with pytest.raises(ValueError, match=r"y must have shape \(2,\) or \(N, 2\)"):
        m.log_prob(X, np.zeros(3))
    with pytest.raises(ValueError, match="y has 3 rows but x has 4"):
        m.log_prob(X, np.zeros((3, 2)))
    with pytest.raises(NonFiniteError, match="y has 1 non-finite"):
        m.log_prob(X, np.array([np.nan, 0.0]))
    with pytest.raises(NonFiniteError, match="x has"):
        m.log_prob(np.full((2, 3), np.nan), np.zeros(2))
    with pytest.raises(ValueError, match=r"x must have shape \(N, 3\)"):
        m.log_prob(np.zeros((2, 4)), np.zeros(2))
    with pytest.raises(ValueError, match="y must have shape"):
        m.sample(np.zeros(5), 10, rng)
    with pytest.raises(NonFiniteError, match="y has"):
        m.sample(np.array([0.0, np.inf]), 10, rng)
    with pytest.raises(ValueError, match="n must be a non-negative int"):
        m.sample(np.zeros(2), -1, rng)
    with pytest.raises(ValueError, match="gate must be one of"):
        ConditionalGaussianMixture(np.zeros((2, 3)), task_dim=2, gate="tree")
    with pytest.raises(ValueError, match="give W"):
        ConditionalGaussianMixture(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="y_scale must be positive"):
        ConditionalGaussianMixture(np.zeros((2, 3)), task_dim=1, y_scale=[0.0])
    with pytest.raises(ValueError, match="task_dim"):
        neg_elbo_and_grad(m, CurvedTarget(3, 4), np.zeros((2, 2)), 2)
    with pytest.raises(ValueError, match="task_dim"):
        neg_elbo_and_grad(m, lambda x: x, np.zeros((2, 2)), 2)
    t = CurvedTarget()
    with pytest.raises(ValueError, match="task sampler returned shape"):
        fit_conditional(t, m, lambda n, rng: np.zeros((n, 3)), steps=2)
    with pytest.raises(ValueError, match="non-finite task parameters"):
        fit_conditional(t, m, lambda n, rng: np.full((n, 2), np.nan), steps=2)
    with pytest.raises(ValueError, match="tasks .* must be a positive integer"):
        fit_conditional(t, m, BoxSampler([0, 0], [1, 1]), steps=2, tasks=0)
    with pytest.raises(ValueError, match=r"y must have shape \(2,\)"):
        FixedTask(t, np.zeros(3))


# ------------------------------------------------------------------ the conditional problems
def test_conditional_problems_reduce_to_their_unconditional_versions(panda, talos):
    from pinvi.problems import make_problem
    make_conditional = make_problem
    rng = np.random.default_rng(0)
    X = rng.normal(size=(30, 34)) * 0.05
    t34 = make_problem("talos34")
    ref, gref = t34.target.log_prob_and_grad(X)
    ok_ref, per_ref = t34.success(X)
    for name, y in (("talos34c", [0.1, 0.5, 1.0]), ("talos34f", [0.0, 0.0, 0.0])):
        p = make_conditional(name)
        lp, g = p.target.log_prob_and_grad(X, y=np.array(y))
        np.testing.assert_allclose(lp, ref, atol=1e-10)
        np.testing.assert_allclose(g, gref, atol=1e-9)
        ok, per = p.success(X, np.array(y))
        assert set(per) == set(per_ref) and all(np.array_equal(per[k], per_ref[k]) for k in per)
    p = make_conditional("panda7c")
    Xp = rng.normal(size=(5, 7)) * 0.3
    y = np.array([0.4, 0.1, 0.5])
    u = p.target.evaluate_terms(Xp, grad=False, y=y)["gripper"][0]
    np.testing.assert_allclose(p.gripper_error(Xp, y), np.linalg.norm(u - y, axis=1))
    with pytest.raises(ValueError, match="y must have shape"):
        p.target.log_prob(Xp, y=np.zeros(2))
    with pytest.raises(ValueError, match="y"):
        p.target.log_prob(Xp, y=np.array([np.nan, 0, 0]))


def test_talos34f_support_hull_and_per_sample_targets(talos):
    from scipy.spatial import ConvexHull
    from pinvi.problems import RIGHT_SOLE
    from pinvi.experts import HalfPlanes
    from pinvi.problems import make_problem
    from pinvi.problems.conditional import foot_targets, sole_corners, support_lines
    rng = np.random.default_rng(1)
    p = make_problem("talos34f")
    Y = p.sampler(200, rng)
    n, b, cnt = support_lines(Y)
    pos, R = foot_targets(Y)
    P = np.concatenate([sole_corners(pos[:, :2], Y[:, 2]),
                        sole_corners(np.broadcast_to(RIGHT_SOLE[:2], (200, 2)), np.zeros(200))], 1)
    for i in range(200):
        h = ConvexHull(P[i])
        assert len(h.vertices) == cnt[i]
        for e in h.equations:                          # scipy: nᵀu + d ≤ 0 inside
            assert np.min(np.linalg.norm(n[i, :cnt[i]] - e[:2], axis=1) + np.abs(b[i, :cnt[i]] + e[2])) < 1e-9
    # the per-sample soft hull: gradient against finite differences
    expert = HalfPlanes(n[:5], b[:5], 0.01)
    U = rng.normal(size=(5, 2)) * 0.1
    _, g = expert.log_prob_and_grad(U)
    for i in range(5):
        e1 = HalfPlanes(n[i], b[i], 0.01)
        np.testing.assert_allclose(g[i], central_jacobian(lambda u: e1.log_prob(u[None])[0], U[i]), rtol=1e-6,
                                   atol=1e-6)
    # the bound targets: left sole moved, rotated
    X = rng.normal(size=(3, 34)) * 0.02
    out = p.target.evaluate_terms(X, grad=False, y=Y[:3])
    assert np.allclose(p.target.terms[1].expert.mean, pos[:3])
    ok, per = p.success(X, Y[:3])
    assert ok.shape == (3,) and set(per) >= {"left_sole", "left_sole_rot", "balance"}
    # the conditional target's x-gradient at moved feet matches finite differences
    lp, gx = p.target.log_prob_and_grad(X[:1], y=Y[:1])
    fd = central_jacobian(lambda x: p.target.log_prob(x[None], y=Y[:1])[0], X[0])
    np.testing.assert_allclose(gx[0], fd, rtol=1e-5, atol=1e-4)
    assert out["balance"][0].shape == (3, 2)


def test_experiment_script_quick_mode_writes_its_outputs(tmp_path):
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "scripts" / "conditional.py"
    spec = importlib.util.spec_from_file_location("conditional_script", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.main(["--quick", "--quiet", "--problems", "panda7c", "--out", str(tmp_path)]) == 0
    for f in ("results.csv", "results.md", "panda7c/model.npz", "panda7c/heldout.csv", "panda7c/figure.png",
              "panda7c/history.csv", "panda7c/summary.json"):
        assert (tmp_path / f).exists(), f
    m = ConditionalGaussianMixture.load(tmp_path / "panda7c" / "model.npz")
    assert m.metadata["problem"] == "panda7c" and m.n_components == 8
    import csv
    import json
    summary = json.loads((tmp_path / "panda7c" / "summary.json").read_text())
    assert summary["init"] == "seeded" and summary["reference_targets"] == 1
    assert summary["success"] > 0.2                     # the seeded start already reaches some held-out targets
    refs = (tmp_path / "panda7c" / "reference.csv").read_text()
    # a second run reuses the cached reference fits (same targets and settings) and reports the same figures
    err = io.StringIO()
    import contextlib
    with contextlib.redirect_stderr(err):
        assert script.main(["--quick", "--problems", "panda7c", "--out", str(tmp_path), "--no-train"]) == 0
    assert "1 reference fits read from" in err.getvalue()
    assert (tmp_path / "panda7c" / "reference.csv").read_text() == refs
    again = json.loads((tmp_path / "panda7c" / "summary.json").read_text())
    assert again["ref_neg_elbo_median"] == summary["ref_neg_elbo_median"]
    with open(tmp_path / "panda7c" / "heldout.csv") as f:
        assert len(list(csv.DictReader(f))) == 3


def test_generic_load_dispatches_conditional_files(tmp_path):
    from pinvi.distributions import load
    from pinvi.distributions.conditional import ConditionalGaussianMixture
    rng = np.random.default_rng(0)
    m = ConditionalGaussianMixture(rng.normal(size=(3, 4)), W=rng.normal(size=(3, 4, 2)), task_dim=2)
    m.save(tmp_path / "c.npz")
    back = load(tmp_path / "c.npz")
    assert isinstance(back, ConditionalGaussianMixture)
    y = rng.normal(size=(5, 2))
    x = rng.normal(size=(5, 4))
    np.testing.assert_allclose(back.log_prob(x, y), m.log_prob(x, y))
