"""pinvi.learning (expert parameters from demonstrations), the Gaussian-mixture expert, the learning problems and
scripts/learning.py.

The exact reference is a 2-D problem (planar2: joint prior N(0, I), a two-goal mixture expert on the end effector)
whose normaliser is a sum over a 301 × 301 grid of [−6, 6]² (the prior's mass outside is below 1e-7)."""

import copy
import importlib.util
import io
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.special import logsumexp

from conftest import assert_close_rel, central_jacobian, robot

from pinvi.distributions import GaussianMixture
from pinvi.experts import Gaussian
from pinvi.experts.mixture import GaussianMixtureExpert
from pinvi.files import FileFormatError
from pinvi.learning import (DirichletPrior, LogNormalPrior, NormalPrior, Parameters, Whitened, check_data,
                            contrastive_divergence, expected_scores, held_out_log_likelihood, hmc_draws, learn,
                            load_learned, log_likelihood_ratio, log_normaliser, save_learned, score_covariance,
                            standard_errors, theta_gradient, whitening)
from pinvi.target import Target, Term
from pinvi.transformations.frames import FramePosition
from pinvi.transformations.joints import JointCoordinates

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "learning.py"
TRUE = {"ee.means": np.array([[1.2, 0.9], [-0.6, 1.4]]), "ee.weights": np.array([0.7, 0.3]), "ee.std": np.array(0.25)}
SPEC = {"ee.means": "real", "ee.weights": "simplex", "ee.std": "positive"}


def small_target(values=TRUE):
    r = robot("planar2")
    terms = [Term(JointCoordinates(), Gaussian(np.zeros(2), std=1.0), name="prior"),
             Term(FramePosition("ee", rows=[0, 1]),
                  GaussianMixtureExpert(values["ee.means"], values["ee.weights"], values["ee.std"]), name="ee")]
    return Target(r, terms, name="two-goals")


GRID = np.linspace(-6.0, 6.0, 301)
CELL = (GRID[1] - GRID[0]) ** 2
POINTS = np.stack(np.meshgrid(GRID, GRID, indexing="ij"), axis=-1).reshape(-1, 2)


def grid_log_z(target):
    return float(logsumexp(target.log_prob(POINTS)) + np.log(CELL))


def exact_draws(target, n, seed):
    """n exact-on-the-grid draws: a grid cell ∝ p̃, then uniform within the cell."""
    rng = np.random.default_rng(seed)
    lp = target.log_prob(POINTS)
    p = np.exp(lp - logsumexp(lp))
    idx = rng.choice(len(POINTS), size=n, p=p)
    h = GRID[1] - GRID[0]
    return POINTS[idx] + rng.uniform(-h / 2, h / 2, size=(n, 2))


@pytest.fixture(scope="module")
def data():
    return exact_draws(small_target(), 400, seed=3)


# ------------------------------------------------------------------------------------------ the expert
def test_mixture_expert_gradients_against_finite_differences():
    rng = np.random.default_rng(0)
    for std in (0.7, np.array([0.4, 0.9, 0.6])):
        e = GaussianMixtureExpert(rng.normal(size=(3, 2)), [0.5, 0.3, 0.2], std)
        U = rng.normal(size=(6, 2))
        _, g = e.log_prob_and_grad(U)
        for n in range(len(U)):
            assert_close_rel(g[n], central_jacobian(lambda u: e.log_prob(u[None])[0], U[n]), 1e-6, 1e-9, "du")
        pg = e.param_grad(U)
        for key in ("means", "weights", "std"):
            v = e.params[key]

            def f(t):
                e2 = copy.deepcopy(e)
                e2._p = dict(e2._p)
                e2._p[key] = t.reshape(v.shape)
                return e2.log_prob(U)
            assert_close_rel(pg[key].reshape(len(U), -1), central_jacobian(f, v.ravel()), 1e-6, 1e-9, key)


def test_mixture_expert_is_normalised_and_checks_its_weights():
    e = GaussianMixtureExpert([[0.0, 0.0], [1.0, 0.5]], [0.6, 0.4], 0.3)
    g = np.linspace(-3, 4, 701)
    P = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    assert np.exp(e.log_prob(P)).sum() * (g[1] - g[0]) ** 2 == pytest.approx(1.0, rel=1e-6)
    with pytest.raises(ValueError, match="sum to 1"):
        GaussianMixtureExpert([[0.0, 0.0], [1.0, 0.5]], [0.6, 0.5], 0.3)
    with pytest.raises(ValueError, match="weights must be > 0"):
        GaussianMixtureExpert([[0.0, 0.0], [1.0, 0.5]], [1.2, -0.2], 0.3)
    with pytest.raises(ValueError, match="std"):
        GaussianMixtureExpert([[0.0, 0.0], [1.0, 0.5]], [0.6, 0.4], np.ones(3))


# ------------------------------------------------------------------------------------------ the θ-gradient
def exact_log_likelihood(params, data_cache, grid_cache, phi):
    """(1/N) Σ log p̃(x_n) − log Σ_grid p̃ · cell at θ(φ) (the caches evaluate only the learnable expert)."""
    params.set(params.from_free(phi))
    return float(np.mean(data_cache.log_prob()) - logsumexp(grid_cache.log_prob()) - np.log(CELL))


def test_theta_gradient_matches_finite_differences_of_the_exact_log_likelihood(data):
    target = small_target({"ee.means": np.array([[1.0, 1.0], [-0.4, 1.2]]), "ee.weights": np.array([0.55, 0.45]),
                           "ee.std": np.array(0.35)})
    params = Parameters(target, SPEC)
    values = params.values()
    lp, S = params.scores(POINTS)
    E, ess = expected_scores(S, lp)                 # a uniform q on the grid: exact expectations
    assert ess > 1000
    g = theta_gradient(params, data, E)
    g_phi = params.free_grad(values, g)
    phi0 = params.free()
    data_cache, grid_cache = params.cache(data), params.cache(POINTS)
    for name in params.names:
        def f(v, name=name):
            phi = {k: a.copy() for k, a in phi0.items()}
            phi[name] = v.reshape(phi0[name].shape)
            return exact_log_likelihood(params, data_cache, grid_cache, phi)
        num = central_jacobian(f, phi0[name].ravel(), eps=1e-5)
        assert_close_rel(np.ravel(g_phi[name]), num, 1e-5, 1e-8, name)
        params.set(values)
    # and in θ itself for the unconstrained means (θ = φ)
    assert_close_rel(g["ee.means"], g_phi["ee.means"], 1e-12, 0, "means")


def test_theta_gradient_with_priors_is_the_map_gradient(data):
    target = small_target()
    params = Parameters(target, SPEC)
    priors = {"ee.std": LogNormalPrior(0.3, 0.5), "ee.weights": DirichletPrior([2.0, 3.0]),
              "ee.means": NormalPrior(np.zeros((2, 2)), 2.0)}
    lp, S = params.scores(POINTS)
    E, _ = expected_scores(S, lp)
    g0 = theta_gradient(params, data, E)
    g = theta_gradient(params, data, E, priors)
    for name, prior in priors.items():
        v = params.values()[name]
        num = central_jacobian(lambda t: prior.log_prob_and_grad(t.reshape(v.shape))[0], v.ravel())
        assert_close_rel(np.ravel(g[name] - g0[name]) * len(data), num, 1e-6, 1e-9, name)


# ------------------------------------------------------------------------------------------ recovery
def exact_mle(target, params, data, phi0):
    """The maximum-likelihood θ on the grid (L-BFGS on the free coordinates with the exact gradient)."""
    from scipy.optimize import minimize
    data_cache, grid_cache = params.cache(data), params.cache(POINTS)
    shapes = {n: np.shape(phi0[n]) for n in params.names}

    def unpack(v):
        out, i = {}, 0
        for n in params.names:
            k = int(np.prod(shapes[n]))
            out[n] = v[i:i + k].reshape(shapes[n])
            i += k
        return out

    def f(v):
        phi = unpack(v)
        value = exact_log_likelihood(params, data_cache, grid_cache, phi)
        E, _ = expected_scores(grid_cache.scores(), grid_cache.log_prob())
        g = params.free_grad(params.values(), theta_gradient(params, data_cache, E))
        return -value, -np.concatenate([np.ravel(g[n]) for n in params.names])
    v0 = np.concatenate([np.ravel(phi0[n]) for n in params.names])
    res = minimize(f, v0, jac=True, method="L-BFGS-B")
    theta = params.from_free(unpack(res.x))
    params.set(theta)
    return theta


def fit_q(target, seed=0):
    import pinvi
    return pinvi.solve(target, bounds=(-4 * np.ones(2), 4 * np.ones(2)), components=8, family="gaussian", steps=100,
                       start="em", n_points=4096, rule="iblr", seed=seed, progress=False, evaluate=False).model


START = {"ee.means": np.array([[1.0, 1.1], [-0.3, 1.2]]), "ee.weights": np.array([0.5, 0.5]), "ee.std": np.array(0.5)}


def test_learn_recovers_the_maximum_likelihood_theta(data, tmp_path):
    target = small_target(START)
    params = Parameters(target, SPEC)
    mle = exact_mle(small_target(START), Parameters(small_target(START), SPEC), data, params.free())
    q = fit_q(target)
    out = io.StringIO()
    res = learn(target, data, params, q, iterations=150, lr=0.05, samples=1000, q_steps=2, seed=0, out=out,
                checkpoint=tmp_path / "ck.npz", checkpoint_every=50)
    assert res.status == "completed" and res.iterations == 150
    th = res.values
    # the exact MLE is where the IS-driven ascent ends (to the IS noise), and near the truth (400 draws)
    assert np.max(np.abs(th["ee.means"] - mle["ee.means"])) < 0.02
    assert np.max(np.abs(th["ee.weights"] - mle["ee.weights"])) < 0.02
    assert abs(float(th["ee.std"]) - float(mle["ee.std"])) < 0.01
    assert np.max(np.abs(mle["ee.means"] - TRUE["ee.means"])) < 0.1
    assert abs(float(mle["ee.std"]) - 0.25) < 0.03
    # the history: one row per iteration, the objective rises from θ₀, ESS reported
    h = res.history
    assert len(h["iteration"]) == 150 and h["iteration"][-1] == 150
    assert np.mean(h["objective"][-10:]) > h["objective"][0] + 0.1
    assert np.all(np.array(h["ess"]) > 0) and np.all(np.array(h["ess"]) <= 1000)
    assert "θ:ee.std" in h and "θ:ee.means[1][0]" in h
    # the objective estimate agrees with the exact log-likelihood at the end
    exact = float(np.mean(target.log_prob(data)) - grid_log_z(target))
    assert np.mean(h["objective"][-5:]) == pytest.approx(exact, abs=0.02)
    assert "iteration" in out.getvalue()


def test_resume_continues_bit_identically_and_refuses_another_run(data, tmp_path):
    q = fit_q(small_target(START))
    kw = dict(iterations=12, lr=0.05, samples=300, q_steps=1, seed=4, progress=False)
    full = learn(small_target(START), data[:100], SPEC, q, **kw)
    ck = tmp_path / "ck.npz"
    t = small_target(START)
    part = learn(t, data[:100], SPEC, q, checkpoint=ck, checkpoint_every=5, seconds=1e-9, **kw)
    assert part.status == "time budget" and part.iterations == 1
    t2 = small_target(START)
    rest = learn(t2, data[:100], SPEC, q, checkpoint=ck, resume=True, **kw)
    assert rest.iterations == 12
    for k in full.values:
        np.testing.assert_array_equal(rest.values[k], full.values[k])
    np.testing.assert_array_equal(rest.history["objective"], full.history["objective"])
    with pytest.raises(FileFormatError, match="another run"):
        learn(small_target(START), data[:100], SPEC, q, checkpoint=ck, resume=True, **{**kw, "seed": 5})


def test_refresh_replaces_q_on_schedule(data):
    q = fit_q(small_target(START))
    calls = []

    def refresh(target, it):
        calls.append(it)
        return fit_q(target, seed=it), 123
    res = learn(small_target(START), data[:100], SPEC, q, iterations=7, samples=200, q_steps=0, refresh=refresh,
                refresh_every=3, progress=False)
    assert calls == [3, 6]
    with pytest.raises(ValueError, match="refresh_every"):
        learn(small_target(START), data[:100], SPEC, q, iterations=2, refresh=refresh, progress=False)
    assert res.evaluations >= 100 + 7 * 200 + 2 * 123


def test_learned_parameters_save_and_load_with_the_target_description(tmp_path):
    t = small_target()
    params = Parameters(t, SPEC)
    path = tmp_path / "learned.npz"
    save_learned(path, params, metadata={"method": "pinvi"})
    other = small_target(START)
    _, values, meta = load_learned(path, other)
    assert meta["method"] == "pinvi"
    for k, v in TRUE.items():
        np.testing.assert_allclose(other.terms[1].expert.params[k.split(".")[1]], v)
        np.testing.assert_allclose(values[k], v)
    # a target of another shape (three goals) is refused, naming the term that differs
    r = robot("planar2")
    three = Target(r, [Term(JointCoordinates(), Gaussian(np.zeros(2), std=1.0), name="prior"),
                       Term(FramePosition("ee", rows=[0, 1]),
                            GaussianMixtureExpert(np.zeros((3, 2)), np.ones(3) / 3, 0.3), name="ee")])
    with pytest.raises(FileFormatError, match="'ee'"):
        load_learned(path, three)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(FileFormatError, match="bad.npz"):
        load_learned(tmp_path / "bad.npz", t)


def test_bad_input_gets_clear_errors(data):
    t = small_target()
    q = GaussianMixture(np.zeros((1, 2)), chol=np.eye(2)[None])
    with pytest.raises(ValueError, match="data is empty"):
        learn(t, np.zeros((0, 2)), SPEC, q)
    with pytest.raises(ValueError, match=r"data must have shape \(N, 2\)"):
        learn(t, np.zeros((5, 3)), SPEC, q)
    bad = data[:10].copy()
    bad[[2, 7], 1] = np.nan
    with pytest.raises(ValueError, match=r"2 row\(s\) with NaN or infinite entries: rows \[2, 7\]"):
        learn(t, bad, SPEC, q)
    with pytest.raises(ValueError, match="NaN"):
        contrastive_divergence(t, bad, SPEC)
    with pytest.raises(KeyError, match="no parameter 'mean'.*'means', 'std', 'weights'"):
        Parameters(t, ["ee.mean"])
    with pytest.raises(KeyError, match="unknown term 'goal'.*'ee', 'prior'"):
        Parameters(t, ["goal.std"])
    with pytest.raises(ValueError, match="'term.key'"):
        Parameters(t, ["std"])
    with pytest.raises(ValueError, match="unknown constraint"):
        Parameters(t, {"ee.std": "negative"})
    with pytest.raises(KeyError, match="not learned"):
        learn(t, data[:10], SPEC, q, priors={"prior.std": NormalPrior(1.0, 1.0)})
    with pytest.raises(ValueError, match="q must be a Gaussian or banana mixture on the target's 2-D chart"):
        learn(t, data[:10], SPEC, GaussianMixture(np.zeros((1, 3)), chol=np.eye(3)[None]))
    with pytest.raises(ValueError, match="simplex"):
        Parameters(t, SPEC).set({"ee.weights": np.array([0.9, 0.3])})
    assert check_data("X", data[:3], 2).shape == (3, 2)


def test_contrastive_divergence_runs_and_persistent_chains_move(data):
    t = small_target(START)
    cd = contrastive_divergence(t, data[:200], SPEC, k=1, iterations=30, lr=0.05, n_leapfrog=5, tune=60, seed=0,
                                progress=False)
    assert cd.method == "cd-1" and cd.iterations == 30 and cd.model is None
    assert 0.3 < np.nanmean(cd.history["accept"]) <= 1.0
    assert np.all(np.isnan(cd.history["objective"]))                # no normaliser without q
    # CD moves the width towards the data's from θ₀ (0.5 → the truth 0.25)
    assert float(cd.values["ee.std"]) < 0.45
    t2 = small_target(START)
    pcd = contrastive_divergence(t2, data[:200], SPEC, k=1, persistent=True, iterations=5, n_leapfrog=5, tune=60,
                                 seed=0, progress=False)
    assert pcd.method == "pcd" and pcd.evaluations > cd.evaluations / 30 * 5


def test_normaliser_and_standard_errors_on_the_grid_problem(data):
    t = small_target()
    q = fit_q(t)
    z = log_normaliser(t, q, n=20_000, rng=0)
    assert z.log_z == pytest.approx(grid_log_z(t), abs=4 * z.stderr + 0.01)
    ho = held_out_log_likelihood(t, data[:50], q, n=20_000, rng=1)
    exact = float(np.mean(t.log_prob(data[:50])) - grid_log_z(t))
    assert ho["mean"] == pytest.approx(exact, abs=4 * ho["log_z_stderr"] + 0.01)
    params = Parameters(t, {"ee.std": "positive", "ee.means": "real"})
    se, ess = standard_errors(params, q, n_data=400, n=20_000, rng=2)
    # the width's SE from the grid's exact Fisher information
    grid = params.cache(POINTS)
    w = np.exp(grid.log_prob() - logsumexp(grid.log_prob()))
    s = grid.scores()["ee.std"]
    F = np.concatenate([s[:, None], grid.scores()["ee.means"].reshape(len(s), -1)], axis=1)
    mu = w @ F
    I = (F - mu).T @ ((F - mu) * w[:, None])
    exact_se = np.sqrt(np.diag(np.linalg.inv(I)) / 400)
    np.testing.assert_allclose(se, exact_se, rtol=0.1)


# ------------------------------------------------------------------------------------------ expectation="hmc"
HMC_KW = dict(expectation="hmc", chains=32, hmc_steps=2, n_leapfrog=8, burn_in=20, rewhiten_every=10)


def test_learn_with_chains_recovers_the_mle_with_a_stale_q(data):
    """q fitted once at θ₀ (width 0.5, twice the MLE's) and never updated (q_steps 0): the chains (independence
    moves proposed by q, HMC in q-whitened coordinates) leave p(· | θ) invariant and find the exact MLE."""
    target = small_target(START)
    params = Parameters(target, SPEC)
    mle = exact_mle(small_target(START), Parameters(small_target(START), SPEC), data, params.free())
    q = fit_q(target)
    res = learn(target, data, params, q, iterations=150, lr=0.05, q_steps=0, seed=0, progress=False,
                **{**HMC_KW, "chains": 64})
    assert res.status == "completed" and res.iterations == 150
    th = res.values
    assert np.max(np.abs(th["ee.means"] - mle["ee.means"])) < 0.03
    assert np.max(np.abs(th["ee.weights"] - mle["ee.weights"])) < 0.03
    assert abs(float(th["ee.std"]) - float(mle["ee.std"])) < 0.01
    h = res.history
    assert 0.5 < np.mean(h["accept"]) <= 1.0                       # HMC acceptance near the goal 0.8
    assert 0.0 < np.mean(h["q_accept"]) < 1.0                      # q's independence moves are taken, not always
    assert res.chains.shape == (64, 2) and np.all(np.isfinite(res.chains))
    assert res.settings["expectation"] == "hmc" and res.settings["chains"] == 64


def test_chains_resume_bit_identically(data, tmp_path):
    q = fit_q(small_target(START))
    for every in (4, 1):        # stopped after iteration 1: a part-filled re-whitening buffer, or just re-whitened
        kw = dict(iterations=12, lr=0.05, q_steps=1, seed=4, progress=False,
                  **{**HMC_KW, "chains": 8, "burn_in": 5, "rewhiten_every": every})
        full = learn(small_target(START), data[:100], SPEC, q, **kw)
        ck = tmp_path / f"ck{every}.npz"
        part = learn(small_target(START), data[:100], SPEC, q, checkpoint=ck, seconds=1e-9, **kw)
        assert part.status == "time budget" and part.iterations == 1
        rest = learn(small_target(START), data[:100], SPEC, q, checkpoint=ck, resume=True, **kw)
        assert rest.iterations == 12
        for k in full.values:
            np.testing.assert_array_equal(rest.values[k], full.values[k])
        np.testing.assert_array_equal(rest.chains, full.chains)
        np.testing.assert_array_equal(rest.history["q_accept"], full.history["q_accept"])
    with pytest.raises(FileFormatError, match="another run"):
        learn(small_target(START), data[:100], SPEC, q, checkpoint=ck, resume=True, **{**kw, "chains": 9})


def test_theta_hat_is_the_tail_average_of_the_iterates(data):
    """θ̂ = the mean in free coordinates (log widths, centred log weights) of the last ⌈average · iterations⌉
    iterates: the history's θ rows (θ before each step) and the last θ; average=0 and a run stopped early give the
    last iterate."""
    q = fit_q(small_target(START))
    kw = dict(iterations=12, lr=0.05, q_steps=1, seed=4, progress=False, **{**HMC_KW, "chains": 8, "burn_in": 5})
    res = learn(small_target(START), data[:100], SPEC, q, average=0.25, **kw)
    assert res.settings["averaged_iterates"] == 3
    H = res.history
    iterates = [{"ee.means": np.array([[H[f"θ:ee.means[{i}][{j}]"][t] for j in range(2)] for i in range(2)]),
                 "ee.weights": np.array([H[f"θ:ee.weights[{i}]"][t] for i in range(2)]),
                 "ee.std": np.array(H["θ:ee.std"][t])} for t in (-2, -1)] + [res.last]
    np.testing.assert_allclose(res.values["ee.means"], np.mean([v["ee.means"] for v in iterates], axis=0), rtol=1e-12)
    np.testing.assert_allclose(res.values["ee.std"], np.exp(np.mean([np.log(v["ee.std"]) for v in iterates])),
                               rtol=1e-12)
    lw = np.mean([np.log(v["ee.weights"]) - np.log(v["ee.weights"]).mean() for v in iterates], axis=0)
    np.testing.assert_allclose(res.values["ee.weights"], np.exp(lw) / np.exp(lw).sum(), rtol=1e-12)
    assert not np.allclose(res.values["ee.std"], res.last["ee.std"])          # the average is not the last iterate
    # the target holds θ̂; the last iterate is the one the same run without averaging returns
    assert float(res.parameters.values()["ee.std"]) == float(res.values["ee.std"])
    plain = learn(small_target(START), data[:100], SPEC, q, average=0, **kw)
    for k in plain.values:
        np.testing.assert_array_equal(plain.values[k], res.last[k])
        np.testing.assert_array_equal(plain.values[k], plain.last[k])
    part = learn(small_target(START), data[:100], SPEC, q, average=0.25, seconds=1e-9, **kw)
    assert part.status == "time budget" and part.settings["averaged_iterates"] == 1
    for k in part.values:
        np.testing.assert_array_equal(part.values[k], part.last[k])
    for bad in (1.0, -0.1, True, "0.2"):
        with pytest.raises(ValueError, match="average must be a fraction"):
            learn(small_target(START), data[:100], SPEC, q, average=bad, **kw)


def test_chains_bad_input_gets_clear_errors(data):
    t = small_target()
    q = GaussianMixture(np.zeros((1, 2)), chol=np.eye(2)[None])
    with pytest.raises(ValueError, match="expectation must be 'importance' or 'hmc', got 'mcmc'"):
        learn(t, data[:10], SPEC, q, expectation="mcmc")
    with pytest.raises(ValueError, match="chains must be at least 2, got 1"):
        learn(t, data[:10], SPEC, q, expectation="hmc", chains=1)
    with pytest.raises(ValueError, match="chains must be a positive integer"):
        learn(t, data[:10], SPEC, q, expectation="hmc", chains=2.5)
    for key in ("hmc_steps", "n_leapfrog"):
        with pytest.raises(ValueError, match=f"{key} must be a positive integer, got 0"):
            learn(t, data[:10], SPEC, q, expectation="hmc", **{key: 0})
    for key in ("burn_in", "rewhiten_every"):
        with pytest.raises(ValueError, match=f"{key} must be a non-negative integer, got -1"):
            learn(t, data[:10], SPEC, q, expectation="hmc", **{key: -1})
    params = Parameters(t, {"ee.std": "positive"})
    with pytest.raises(ValueError, match="give q .* or draws"):
        score_covariance(params)
    with pytest.raises(ValueError, match="n_data must be the number of demonstrations"):
        standard_errors(params, q)
    with pytest.raises(ValueError, match=r"draws must have shape \(N, 2\)"):
        standard_errors(params, n_data=10, draws=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="at least two configurations"):
        whitening(t, data[:1])
    with pytest.raises(ValueError, match="mean and chol must have shapes"):
        Whitened(t, np.zeros(3), np.eye(2))


def test_whitened_target_gradient_against_finite_differences(data):
    t = small_target()
    W = whitening(t, data[:50])
    Z = W.to_z(data[50:55])
    np.testing.assert_allclose(W.to_x(Z), data[50:55], atol=1e-12)
    lp, g = W.log_prob_and_grad(Z)
    np.testing.assert_allclose(lp, t.log_prob(data[50:55]), rtol=1e-12)
    for n in range(len(Z)):
        assert_close_rel(g[n], central_jacobian(lambda z: W.log_prob_and_grad(z[None])[0][0], Z[n]), 1e-6, 1e-9, "dz")


def test_standard_errors_from_draws_match_the_exact_fisher_information(data):
    t = small_target()
    params = Parameters(t, {"ee.std": "positive", "ee.means": "real"})
    grid = params.cache(POINTS)
    w = np.exp(grid.log_prob() - logsumexp(grid.log_prob()))
    s = grid.scores()["ee.std"]
    F = np.concatenate([s[:, None], grid.scores()["ee.means"].reshape(len(s), -1)], axis=1)
    mu = w @ F
    exact_se = np.sqrt(np.diag(np.linalg.inv((F - mu).T @ ((F - mu) * w[:, None]))) / 400)
    # exact draws (independent: ESS = N): the SE's relative error ~ 1/√(2N) per entry
    se, e = standard_errors(params, n_data=400, draws=exact_draws(t, 20_000, seed=11))
    assert e == 20_000
    np.testing.assert_allclose(se, exact_se, rtol=0.05)
    # in free coordinates (log σ; the means are real): the delta method, SE(log σ̂) = SE(σ̂)/σ̂, the same draws
    se_free, _ = standard_errors(params, n_data=400, draws=exact_draws(t, 20_000, seed=11), free=True)
    np.testing.assert_allclose(se_free, se / np.r_[0.25, np.ones(4)], rtol=1e-10)
    # HMC draws (chains (C, N, dim): the ESS from the chains). HMC does not cross between the modes (the two goals):
    # the chains keep the mode shares of their starts, so they start at draws of p (here exact ones; in the study
    # the learned chains, which q's independence moves keep at p's shares)
    draws, res = hmc_draws(t, exact_draws(t, 128, seed=13), n_draws=150, n_warmup=100, n_leapfrog=8, seed=1)
    assert draws.shape == (128, 150, 2) and 0.5 < np.mean(res.accept_stat) <= 1.0
    se_h, e_h = standard_errors(params, n_data=400, draws=draws)
    assert 500 < e_h < 3 * 128 * 150
    np.testing.assert_allclose(se_h, exact_se, rtol=0.15)
    # the covariance is that of the draws: wrong draws (those of another θ) give another SE
    other = exact_draws(small_target(START), 20_000, seed=12)
    assert np.max(np.abs(standard_errors(params, n_data=400, draws=other)[0] / exact_se - 1)) > 0.2


def test_likelihood_ratio_matches_the_exact_one_on_the_grid(data):
    """2 [ℓ(θ_a) − ℓ(θ_b)] with the normalisers from the grid, against the estimate from draws of the wider p(·|θ_b)."""
    t = small_target()
    params = Parameters(t, SPEC)
    X = data[:100]

    def exact_ll(values):
        saved = params.values()
        params.set(values)
        try:
            return float(np.sum(t.log_prob(X)) - len(X) * grid_log_z(t))
        finally:
            params.set(saved)

    for change in ({"ee.std": np.array(0.32)}, {"ee.means": TRUE["ee.means"] + [[0.05, 0.0], [0.0, 0.0]]}):
        theta_b = {**TRUE, **change}
        exact = 2 * (exact_ll(TRUE) - exact_ll(theta_b))
        draws = exact_draws(small_target(theta_b), 20_000, seed=21)
        r = log_likelihood_ratio(params, X, TRUE, theta_b, draws)
        assert r["n"] == 100 and r["ess"] > 5_000 and 0 < r["stderr"] < 1.0
        assert r["statistic"] == pytest.approx(exact, abs=4 * r["stderr"] + 0.02)
        # flat vectors in the order of columns() give the same; the experts keep their values
        r2 = log_likelihood_ratio(params, X, params.flat(TRUE), params.flat(theta_b), draws)
        assert r2["statistic"] == r["statistic"]
        np.testing.assert_array_equal(params.values()["ee.std"], TRUE["ee.std"])
    # the data term alone differs from the statistic by the normalisers (not a plain log p̃ difference)
    assert abs(r["statistic"] - 2 * r["data_term"]) > 0.1
    with pytest.raises(ValueError, match="every learnable parameter"):
        log_likelihood_ratio(params, X, {"ee.std": np.array(0.3)}, TRUE, draws)
    with pytest.raises(ValueError, match="entries"):
        log_likelihood_ratio(params, X, np.zeros(3), TRUE, draws)
    np.testing.assert_array_equal(params.unflat(params.flat(TRUE))["ee.means"], TRUE["ee.means"])


# ------------------------------------------------------------------------------------------ the study script
def _script():
    spec = importlib.util.spec_from_file_location("learning_script", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_learning_script_quick_mode(tmp_path):
    mod = _script()
    rows = mod.main(["--quick", "--out", str(tmp_path)])
    for name in ("planar.csv", "planar.md", "talos.csv", "talos.md", "summary.md", "results.json", "learning.png",
                 "data/learn-planar.npz", "data/learn-talos.npz", "history_learn-planar_pinvi_n50.csv",
                 "learned_learn-talos_pinvi_n50.npz"):
        assert (tmp_path / name).is_file() and (tmp_path / name).stat().st_size > 0, name
    planar = {r["method"]: r for r in rows if r["problem"] == "learn-planar"}
    assert set(planar) == {"truth", "pinvi", "cd-1", "pcd"}
    # CD and PCD cannot move the weights from θ₀ (uniform): their chains never leave the data's modes
    for m in ("cd-1", "pcd"):
        assert planar[m]["weight_err_max"] == pytest.approx(max(abs(1 / 3 - w) for w in (0.5, 0.3, 0.2)), abs=0.02)
    # pinvi-learn moves the heavy goal's weight from θ₀ = 1/3 towards its 0.5 (seen 0.44 after the 30 quick
    # iterations), where CD and PCD stay at 1/3
    assert planar["pinvi"]["w0"] > 0.40 > max(planar["cd-1"]["w0"], planar["pcd"]["w0"])
    talos = [r for r in rows if r["problem"] == "learn-talos"]
    assert {r["method"] for r in talos} >= {"truth", "direct mixture (EM)", "pinvi"}
    # learn-talos's pinvi runs with the chains (expectation="hmc"), its SE from HMC draws of p(· | θ̂)
    pv = next(r for r in talos if r["method"] == "pinvi")
    assert 0.3 < pv["hmc_accept"] <= 1.0 and pv["se_ess"] > 0 and 0.3 < pv["se_hmc_accept"] <= 1.0
    se = [v for k, v in pv.items() if k.startswith("se θ:")]
    assert len(se) == 5 and np.all(np.isfinite(se)) and np.all(np.array(se) > 0)
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["planar"][0]["method"] == "truth" and "talos_data" in data
    # a run of one problem keeps the other's results (tables and results.json) from the last run
    mod.main(["--quick", "--problems", "learn-planar", "--methods", "pinvi", "--out", str(tmp_path)])
    again = json.loads((tmp_path / "results.json").read_text())
    assert again["talos"] == data["talos"] and again["from_the_last_run"]["talos"] == data["command"]
    assert {r["method"] for r in again["planar"]} == {"truth", "pinvi"}
    assert "## learn-talos (from the last run)" in (tmp_path / "summary.md").read_text()
    # --sampler-check: the cached demonstrations' mode offsets against HMC within each mode
    check = mod.main(["--quick", "--sampler-check", "--out", str(tmp_path)])
    assert [r["mode"] for r in check] == [0, 1, 2] and (tmp_path / "sampler-check.md").is_file()
    assert all(np.isfinite(r["z x"]) and np.isfinite(r["z y"]) and 0.3 < r["HMC accept"] <= 1.0 for r in check)
    # the sampler's deficit E_p[1 − c] (c = min(1, M q/p̃) ≤ 1) is at most the share of HMC draws above M
    assert all(0.0 <= r["p-mass above the envelope"] <= r["p-share of HMC draws above"] <= 1.0 for r in check)
    assert all(np.isfinite(r["sampler bias x cm"]) and np.isfinite(r["sampler bias y cm"]) for r in check)
    assert sum(r["demonstrations"] for r in check) == len(mod.read_npz(tmp_path / "data" / "learn-planar.npz")["X"])


def test_learning_script_coverage_quick(tmp_path):
    """--coverage: one JSON per replication (disjoint held-out rows), reused on a second run; the table once all are
    there; --replications selects a range, with clear errors for a bad one."""
    mod = _script()
    talos = ["--quick", "--coverage", "--problems", "learn-talos", "--out", str(tmp_path)]
    assert mod.main(talos + ["--replications", "1:2"]) == []
    assert sorted(p.name for p in (tmp_path / "coverage").glob("rep-*.json")) == ["rep-n20-1.json"]
    assert not (tmp_path / "coverage.md").exists()
    first = (tmp_path / "coverage" / "rep-n20-1.json").read_text()
    rows = mod.main(talos)
    assert (tmp_path / "coverage" / "rep-n20-1.json").read_text() == first          # reused, not re-run
    assert [(r["n"], r["replication"]) for r in rows] == [(20, 0), (20, 1)]
    for r in rows:
        z = [v for k, v in r.items() if k.startswith("z θ:")]
        se = [v for k, v in r.items() if k.startswith("se θ:")]
        est = [v for k, v in r.items() if k.startswith("θ:")]
        assert len(z) == len(se) == len(est) == 5 and np.all(np.array(se) > 0)
        truth = [0.1, 0.5, 1.0, 0.02, 0.01]
        np.testing.assert_allclose(z, (np.array(est) - truth) / np.array(se), rtol=1e-9)
        assert r["within_2se"] == bool(np.all(np.abs(z) <= 2))
    text = (tmp_path / "coverage-summary.md").read_text()
    assert "| 20 | 2 |" in text and "| all | 2 |" in text
    assert (tmp_path / "coverage.csv").is_file() and (tmp_path / "coverage.png").stat().st_size > 0
    specs = mod.coverage_specs({"coverage": {50: 2, 20: 1}, "held_out": 120})
    assert [(n, r, s.start, s.stop) for n, r, s in specs] == [(20, 0, 0, 20), (50, 0, 20, 70), (50, 1, 70, 120)]
    with pytest.raises(ValueError, match="need 170 held-out draws"):
        mod.coverage_specs({"coverage": {50: 3, 20: 1}, "held_out": 120})
    for bad in ("3:9", "a:b", "2:1"):
        with pytest.raises(SystemExit, match="--replications"):
            mod.parse_replications(bad, 3)
    assert list(mod.parse_replications("1:", 3)) == [1, 2] and list(mod.parse_replications("2", 3)) == [2]


def test_learning_script_planar_coverage_quick(tmp_path):
    """--coverage --problems learn-planar: the acceptance replicated on disjoint held-out sets; each row's goal
    errors, their z and the verdicts agree with one another, the summary counts them."""
    mod = _script()
    rows = mod.main(["--quick", "--coverage", "--problems", "learn-planar", "--out", str(tmp_path)])
    assert [(r["problem"], r["n"], r["replication"]) for r in rows] == [("learn-planar", 20, 0), ("learn-planar", 20, 1)]
    assert sorted(p.name for p in (tmp_path / "planar-coverage").glob("rep-*.json")) == ["rep-n20-0.json",
                                                                                         "rep-n20-1.json"]
    data = mod.read_npz(tmp_path / "data" / "learn-planar.npz")
    for r in rows:
        counts = np.bincount(np.asarray(data["labels"][50 + 20 * r["replication"]:][:20], int), minlength=3)
        assert [r[f"count{j}"] for j in range(3)] == counts.tolist()         # the replication's own rows
        for j in range(3):
            z = np.array([r[f"z goal{j} x"], r[f"z goal{j} y"]])
            assert np.linalg.norm(z) * r[f"goal{j}_se_cm"] == pytest.approx(r[f"goal{j}_err_cm"], rel=1e-9)
            assert r[f"goal{j}_se_cm"] == pytest.approx(5.0 / np.sqrt(max(counts[j], 1)), rel=1e-9)
        assert r["goals within"] == (r["goal_err_max_cm"] <= 1.0) and r["masses within"] == (r["mass_err_max"] <= 0.05)
        assert r["accepted"] == (r["goals within"] and r["masses within"])
        assert 0.0 <= r["chance of goals within (efficient)"] < 1.0
    text = (tmp_path / "planar-coverage-summary.md").read_text()
    assert "| all | 2 |" in text and (tmp_path / "planar-coverage.png").stat().st_size > 0


def test_envelope_deficit_matches_quadrature_and_the_rejection_sampler():
    """scripts/learning.py's envelope_deficit on p = N(0, 1), q = N(0, 0.8²) (p̃/q unbounded) with an envelope
    below the ratio's tails: its deficit and the bias of E[x²] from draws of p against quadrature, and the bias
    against an actual rejection sampler under that envelope."""
    from scipy.stats import norm
    mod = _script()
    x = np.linspace(-12, 12, 200_001)
    log_w_of = lambda v: norm.logpdf(v) - norm.logpdf(v, scale=0.8)  # noqa: E731
    log_M = float(log_w_of(2.0))                                          # p̃/q exceeds M beyond |x| = 2
    p, c = norm.pdf(x), np.exp(np.minimum(0.0, log_M - log_w_of(x)))
    dx = x[1] - x[0]
    deficit_exact = 1.0 - np.sum(p * c) * dx
    bias_exact = np.sum(x**2 * p * c) / np.sum(p * c) - 1.0
    rng = np.random.default_rng(8)
    X = rng.normal(size=400_000)
    deficit, bias, above = mod.envelope_deficit(log_w_of(X), log_M, (X**2)[:, None])
    assert 0.01 < deficit_exact < 0.1                                      # a real deficit
    assert deficit == pytest.approx(deficit_exact, abs=2e-3)
    assert bias[0] == pytest.approx(bias_exact, abs=0.01) and bias_exact < -0.05
    assert above == pytest.approx(2 * norm.sf(2.0), abs=2e-3)
    Y = rng.normal(scale=0.8, size=2_000_000)                               # rejection under M
    kept = Y[np.log(rng.random(len(Y))) < log_w_of(Y) - log_M]
    assert np.mean(kept**2) - 1.0 == pytest.approx(bias_exact, abs=0.01)


def test_acceptance_chance_matches_a_simulated_ideal_learner():
    """scripts/learning.py's acceptance_chance (enumerated counts) against a simulation of the ideal learner it
    describes: multinomial counts, masses the counts' fractions, goal errors normal with SE s/√n_j."""
    mod = _script()
    masses, n, std = np.array([0.5, 0.3, 0.2]), 60, 5.0
    p = mod.acceptance_chance(n, masses, std, goal_cm=1.5, mass_err=0.06)
    rng = np.random.default_rng(5)
    C = rng.multinomial(n, masses, size=40_000)
    err = rng.normal(size=(len(C), 3, 2)) * std / np.sqrt(np.maximum(C, 1))[:, :, None]
    goals = np.all((np.linalg.norm(err, axis=2) <= 1.5) & (C > 0), axis=1)
    within = np.all(np.abs(C / n - masses) <= 0.06, axis=1)
    for key, sim in (("goals", goals), ("masses", within), ("both", goals & within)):
        assert p[key] == pytest.approx(sim.mean(), abs=4 * np.sqrt(0.25 / len(C)) + 1e-3)
    assert 0.05 < p["both"] < p["goals"] < 0.9 and p["masses"] < 0.95          # not a trivial case
    assert mod.acceptance_chance(n, masses, std, goal_cm=1e3, mass_err=1.0)["both"] == pytest.approx(1.0, abs=1e-4)


def test_data_deviation_is_the_first_order_mle_on_the_grid(data):
    """scripts/learning.py's data_deviation (no learner): the one-step move from the truth by the data's scores is
    the exact MLE to a fraction of a standard error, its z that of the MLE; demonstrations of another θ are far."""
    mod = _script()
    spec = {"ee.means": "real", "ee.std": "positive"}
    truth = {k: TRUE[k] for k in spec}
    params = Parameters(small_target(), spec)
    ref = exact_draws(small_target(), 50_000, seed=103)
    one, z = mod.data_deviation(params, truth, data, ref)
    t2 = small_target()
    p2 = Parameters(t2, spec)
    mle = p2.flat(exact_mle(t2, p2, data, p2.free()))
    se = standard_errors(Parameters(small_target(), spec), n_data=len(data), draws=ref)[0]
    assert np.max(np.abs(one - mle) / se) < 0.3
    np.testing.assert_allclose(z, (mle - params.flat(truth)) / se, atol=0.35)
    assert float(params.values()["ee.std"]) == 0.25                       # the experts' values restored
    _, z_other = mod.data_deviation(params, truth, exact_draws(small_target(START), 400, seed=4), ref)
    assert np.max(np.abs(z_other)) > 10


def test_the_study_uses_the_problems_learning_settings():
    """scripts/learning.py holds a study, not a recipe: its full-size learn settings are the problems' own."""
    import importlib.util
    import sys
    from pathlib import Path
    from pinvi.problems import make_problem
    scripts = Path(__file__).resolve().parents[1] / "scripts"
    sys.path.insert(0, str(scripts))
    try:
        spec = importlib.util.spec_from_file_location("learning_study", scripts / "learning.py")
        study = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(study)
    finally:
        sys.path.remove(str(scripts))
    assert study.FULL["planar_learn"] == make_problem("learn-planar").info["learning"]
    assert study.FULL["talos_learn"] == make_problem("learn-talos").info["learning"]
    assert make_problem("learn-talos").info["learning"]["expectation"] == "hmc"
