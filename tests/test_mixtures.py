"""Gaussian and banana mixtures: sampling vs density, gradients, the banana change of variables, files."""

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from pinvi.errors import NonFiniteError
from pinvi.files import FileFormatError
from pinvi.distributions import BananaMixture, GaussianMixture, Mixture, load


def random_chol(rng, K, D, diag=False, off=0.4, logd=0.3):
    L = np.zeros((K, D, D)) if diag else np.tril(rng.normal(size=(K, D, D)) * off, -1)
    L[:, np.arange(D), np.arange(D)] = np.exp(rng.normal(size=(K, D)) * logd - 0.3)
    return L


def random_mixture(family, rng, K=3, D=3, covariance_type="full", kappa_scale=0.6):
    L = random_chol(rng, K, D, diag=covariance_type == "diag")
    kw = dict(means=rng.normal(size=(K, D)) * 1.5, chol=L, logits=rng.normal(size=K),
              covariance_type=covariance_type)
    if family == "banana":
        return BananaMixture(kappa=rng.normal(size=(K, D - 1)) * kappa_scale,
                             bend_axis=rng.normal(size=(K, D)), **kw)
    return GaussianMixture(**kw)


def fd_grad_x(f, X, h=1e-6):
    out = np.empty_like(X)
    for i in range(X.shape[1]):
        e = np.zeros(X.shape[1])
        e[i] = h
        out[:, i] = (f(X + e) - f(X - e)) / (2 * h)
    return out


# ------------------------------------------------------------------ Gaussian mixture
def test_gaussian_log_prob_matches_scipy():
    rng = np.random.default_rng(0)
    m = random_mixture("gaussian", rng, K=4, D=3)
    X = rng.normal(size=(50, 3)) * 2
    ref = np.stack([multivariate_normal(m.means[k], m.covariances[k]).logpdf(X) for k in range(4)], axis=1)
    np.testing.assert_allclose(m.component_log_prob(X), ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(m.log_prob(X), logsumexp(ref + np.log(m.weights), axis=1), rtol=1e-12)
    R = m.predict_proba(X)
    np.testing.assert_allclose(R.sum(1), 1.0, rtol=1e-12)


def test_from_covariances():
    rng = np.random.default_rng(14)
    m = random_mixture("gaussian", rng, K=2, D=3)
    m2 = GaussianMixture.from_covariances(m.means, m.covariances, weights=m.weights)
    np.testing.assert_allclose(m2.chol, m.chol, rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="positive definite"):
        GaussianMixture.from_covariances(m.means, -m.covariances)


@pytest.mark.parametrize("D", [3, 6])
def test_gaussian_sample_moments_and_labels(D):
    rng = np.random.default_rng(1)
    m = random_mixture("gaussian", rng, K=3, D=D)
    n = 200_000
    X, lab = m.sample(n, rng, return_labels=True)
    assert X.shape == (n, D) and lab.shape == (n,)
    w, mu, cov = m.weights, m.means, m.covariances
    mean = w @ mu
    second = np.einsum("k,kab->ab", w, cov + mu[:, :, None] * mu[:, None, :])
    full_cov = second - np.outer(mean, mean)
    se = np.sqrt(np.diag(full_cov) / n)
    assert np.all(np.abs(X.mean(0) - mean) < 5 * se)
    np.testing.assert_allclose(np.cov(X.T), full_cov, atol=0.03 * np.abs(full_cov).max())
    freq = np.bincount(lab, minlength=3) / n
    assert np.all(np.abs(freq - w) < 5 * np.sqrt(w * (1 - w) / n))
    # each label's samples come from its own component
    for k in range(3):
        Xk = X[lab == k]
        np.testing.assert_allclose(Xk.mean(0), mu[k], atol=5 * np.sqrt(np.diag(cov[k]).max() / len(Xk)))


def test_reparameterize_is_mu_plus_L_eta():
    rng = np.random.default_rng(2)
    m = random_mixture("gaussian", rng, K=3, D=4)
    eta = rng.standard_normal((3, 5, 4))
    X = m.reparameterize(eta)
    np.testing.assert_allclose(X, m.means[:, None, :] + np.einsum("kab,ksb->ksa", m.chol, eta), rtol=1e-13)


@pytest.mark.parametrize("family", ["gaussian", "banana"])
@pytest.mark.parametrize("cov", ["full", "diag"])
def test_log_prob_and_grad_against_fd(family, cov):
    rng = np.random.default_rng(3)
    m = random_mixture(family, rng, K=4, D=3, covariance_type=cov)
    X = np.concatenate([m.sample(20, rng), rng.normal(size=(5, 3))])
    v, g = m.log_prob_and_grad(X)
    np.testing.assert_allclose(v, m.log_prob(X), rtol=1e-13)
    fd = fd_grad_x(m.log_prob, X)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-7 * np.abs(fd).max())


def test_long_batches_are_chunked_consistently():
    rng = np.random.default_rng(4)
    m = random_mixture("banana", rng, K=30, D=5)
    X = rng.normal(size=(3000, 5))
    v, g = m.log_prob_and_grad(X)
    v2, g2 = m.log_prob_and_grad(X[1234:1240])
    np.testing.assert_allclose(v[1234:1240], v2, rtol=1e-13)
    np.testing.assert_allclose(g[1234:1240], g2, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(m.component_log_prob(X)[1234:1240], m.component_log_prob(X[1234:1240]))


# ------------------------------------------------------------------ banana
def single_banana_2d(kappa=1.5, axis=(0.3, 1.0)):
    L = np.array([[[0.6, 0.0], [0.2, 0.5]]])
    return BananaMixture(means=[[0.3, -0.2]], chol=L, kappa=[[kappa]], bend_axis=[axis])


def grid(lo, hi, n):
    edges = np.linspace(lo, hi, n + 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    XX, YY = np.meshgrid(mid, mid, indexing="ij")
    return edges, np.stack([XX.ravel(), YY.ravel()], axis=1), (edges[1] - edges[0]) ** 2


def test_banana_density_integrates_to_one_on_grid():
    for kappa, axis in [(1.5, (0.3, 1.0)), (-0.8, (1.0, 0.0)), (2.5, (1.0, -2.0))]:
        m = single_banana_2d(kappa, axis)
        _, P, dA = grid(-9, 9, 900)
        total = np.exp(m.log_prob(P)).sum() * dA
        assert abs(total - 1.0) < 2e-3, (kappa, axis, total)


def test_banana_histogram_matches_density():
    rng = np.random.default_rng(5)
    m = single_banana_2d()
    n = 400_000
    X = m.sample(n, rng)
    edges, _, _ = grid(-5, 5, 40)
    H, _, _ = np.histogram2d(X[:, 0], X[:, 1], bins=[edges, edges])
    # probability of each bin: midpoint rule on a 10x finer grid
    _, Pf, dAf = grid(-5, 5, 400)
    pf = np.exp(m.log_prob(Pf)).reshape(400, 400) * dAf
    pbin = pf.reshape(40, 10, 40, 10).sum(axis=(1, 3))
    expected = n * pbin
    mask = expected > 50
    z = (H[mask] - expected[mask]) / np.sqrt(expected[mask])
    assert np.mean(z ** 2) < 1.5, np.mean(z ** 2)         # chi²/dof ≈ 1 if sampler and density agree
    assert abs(H.sum() / n - pbin.sum()) < 0.01
    assert 0.5 * np.abs(H / n - pbin).sum() < 0.02       # total variation on the histogram


def test_banana_samples_are_the_reparameterised_map():
    """sample() (per-sample gathered parameters) and reparameterize() (per component) agree."""
    rng = np.random.default_rng(15)
    for D in (3, 6):
        m = random_mixture("banana", rng, K=3, D=D)
        X, lab = m.sample(50, np.random.default_rng(0), return_labels=True)
        r = np.random.default_rng(0)
        r.choice(3, size=50, p=m.weights)
        eta = r.standard_normal((50, D))
        for k in range(3):
            sel = lab == k
            np.testing.assert_allclose(X[sel], m.reparameterize(np.broadcast_to(eta[sel], (3,) + eta[sel].shape))[k],
                                       rtol=1e-12, atol=1e-12)


def test_banana_change_of_variables():
    """x = T(Lη) has density N(η | 0, I) / |det L|: T is volume-preserving."""
    rng = np.random.default_rng(6)
    D = 4
    m = random_mixture("banana", rng, K=1, D=D, kappa_scale=1.0)
    eta = rng.standard_normal((1, 30, D))
    X = m.reparameterize(eta)[0]
    expected = -0.5 * np.sum(eta[0] ** 2, 1) - 0.5 * D * np.log(2 * np.pi) - np.log(np.diag(m.chol[0])).sum()
    np.testing.assert_allclose(m.log_prob(X), expected, rtol=1e-11, atol=1e-11)
    # numerical Jacobian of η ↦ x has determinant det L
    h = 1e-6
    J = np.empty((D, D))
    for i in range(D):
        e = np.zeros((1, 1, D))
        e[0, 0, i] = h
        J[:, i] = (m.reparameterize(eta[:, :1] + e) - m.reparameterize(eta[:, :1] - e))[0, 0] / (2 * h)
    np.testing.assert_allclose(np.linalg.det(J), np.prod(np.diag(m.chol[0])), rtol=1e-7)


def test_banana_matches_the_formula():
    """x = μ + U f_κ(U L η) written out directly."""
    rng = np.random.default_rng(7)
    K, D = 3, 4
    m = random_mixture("banana", rng, K=K, D=D)
    eta = rng.standard_normal((K, 6, D))
    X = m.reparameterize(eta)
    U = m.reflections
    for k in range(K):
        for s in range(6):
            z = U[k] @ m.chol[k] @ eta[k, s]
            f = z.copy()
            f[0] += np.sum(m.kappa[k] * z[1:] ** 2)
            np.testing.assert_allclose(X[k, s], m.means[k] + U[k] @ f, rtol=1e-12, atol=1e-12)
            # and the inverse: log q_k(x) = log N(U f⁻¹(U (x − μ)) | 0, L Lᵀ)
            w = U[k] @ (X[k, s] - m.means[k])
            w[0] -= np.sum(m.kappa[k] * w[1:] ** 2)
            y = U[k] @ w
            ref = multivariate_normal(np.zeros(D), m.covariances[k]).logpdf(y)
            np.testing.assert_allclose(m.component_log_prob(X[k, s])[0, k], ref, rtol=1e-11)


def test_banana_with_zero_kappa_is_the_gaussian():
    rng = np.random.default_rng(8)
    K, D = 4, 3
    g = random_mixture("gaussian", rng, K=K, D=D)
    for _ in range(3):
        b = BananaMixture(g.means, g.chol, logits=g.logits, kappa=np.zeros((K, D - 1)),
                          bend_axis=rng.normal(size=(K, D)))
        X = rng.normal(size=(40, D)) * 2
        np.testing.assert_allclose(b.log_prob(X), g.log_prob(X), rtol=1e-12)
        np.testing.assert_allclose(b.log_prob_and_grad(X)[1], g.log_prob_and_grad(X)[1], rtol=1e-10, atol=1e-12)
        eta = rng.standard_normal((K, 5, D))
        np.testing.assert_allclose(b.reparameterize(eta), g.reparameterize(eta), rtol=1e-12, atol=1e-12)


def test_reflection_is_its_own_inverse_and_bend_direction():
    rng = np.random.default_rng(9)
    b = random_mixture("banana", rng, K=5, D=4)
    U = b.reflections
    eye = np.broadcast_to(np.eye(4), U.shape)
    np.testing.assert_allclose(U @ U, eye, atol=1e-14)
    np.testing.assert_allclose(U, U.transpose(0, 2, 1), atol=0)
    np.testing.assert_allclose(b.bend_direction, U[:, :, 0], atol=1e-15)
    # scale invariance of the bend axis
    X = rng.normal(size=(10, 4))
    lp = b.log_prob(X)
    b.params["bend_axis"] *= -7.3
    np.testing.assert_allclose(b.log_prob(X), lp, rtol=1e-12)
    # axis_for_direction: U e₀ = d
    d = rng.normal(size=(3, 4))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    u = BananaMixture.axis_for_direction(d)
    uh = u / np.linalg.norm(u, axis=1, keepdims=True)
    np.testing.assert_allclose(np.eye(4)[0] - 2 * uh[:, :1] * uh, d, atol=1e-14)


def test_degenerate_bend_axis_is_guarded():
    rng = np.random.default_rng(10)
    b = random_mixture("banana", rng, K=2, D=3)
    b.params["bend_axis"][0] = 0.0              # an optimiser drove it to zero
    X = rng.normal(size=(5, 3))
    v, g = b.log_prob_and_grad(X)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(g))
    np.testing.assert_allclose(b.reflections[0], np.diag([-1.0, 1.0, 1.0]))


# ------------------------------------------------------------------ parameters
def test_params_keys_shapes_and_in_place_updates():
    rng = np.random.default_rng(11)
    K, D = 3, 4
    g = random_mixture("gaussian", rng, K=K, D=D)
    assert {k: v.shape for k, v in g.params.items()} == {"logits": (K,), "means": (K, D), "chol_raw": (K, D, D)}
    gd = random_mixture("gaussian", rng, K=K, D=D, covariance_type="diag")
    assert {k: v.shape for k, v in gd.params.items()} == {"logits": (K,), "means": (K, D), "log_std": (K, D)}
    b = random_mixture("banana", rng, K=K, D=D)
    assert {k: v.shape for k, v in b.params.items()} == {
        "logits": (K,), "means": (K, D), "chol_raw": (K, D, D), "kappa": (K, D - 1), "bend_axis": (K, D)}
    # chol_raw: strict lower = off-diagonal of L, diagonal = log diag L
    L = g.chol
    np.testing.assert_allclose(np.diagonal(g.params["chol_raw"], axis1=1, axis2=2),
                               np.log(np.diagonal(L, axis1=1, axis2=2)))
    np.testing.assert_array_equal(np.tril(g.params["chol_raw"], -1), np.tril(L, -1))
    # in-place update of the live arrays takes effect
    X = rng.normal(size=(5, D))
    p = g.params
    p["means"] += 1.0
    shifted = GaussianMixture(g.means, g.chol, logits=g.logits)
    np.testing.assert_allclose(g.log_prob(X), shifted.log_prob(X))
    p["chol_raw"][:, np.arange(D), np.arange(D)] = -50.0        # any real value keeps the diagonal > 0
    assert np.all(np.diagonal(g.chol, axis1=1, axis2=2) > 0)
    # set_params copies into the same arrays
    new = g.get_params()
    new["logits"] = np.array([0.0, 1.0, 2.0])
    arr = g.params["logits"]
    g.set_params(new)
    assert g.params["logits"] is arr
    np.testing.assert_allclose(g.weights, np.exp([0, 1, 2]) / np.exp([0, 1, 2]).sum())
    with pytest.raises(ValueError, match="shape"):
        g.set_params({"means": np.zeros((2, D))})
    with pytest.raises(KeyError):
        g.set_params({"kappa": np.zeros((K, D - 1))})
    c = b.copy()
    c.params["kappa"] += 1
    assert not np.allclose(c.kappa, b.kappa)


# ------------------------------------------------------------------ files
@pytest.mark.parametrize("family,cov", [("gaussian", "full"), ("gaussian", "diag"), ("banana", "full"),
                                        ("banana", "diag")])
def test_save_load_round_trip(tmp_path, family, cov):
    rng = np.random.default_rng(12)
    m = random_mixture(family, rng, K=3, D=4, covariance_type=cov)
    q_ref = rng.normal(size=6)
    path = tmp_path / "q.npz"
    m.save(path, metadata={"problem": "talos34", "seed": 7, "q_ref": q_ref})
    with np.load(path, allow_pickle=False) as f:
        fields = set(f.files)
        expected = {"family", "weights", "means", "chol", "problem", "seed", "q_ref"}
        if family == "banana":
            expected |= {"kappa", "bend_axis"}
        if cov == "diag":
            expected |= {"covariance_type"}
        assert fields == expected
        assert str(f["family"]) == family
        assert f["weights"].shape == (3,) and f["means"].shape == (3, 4) and f["chol"].shape == (3, 4, 4)
        np.testing.assert_array_equal(f["chol"], np.tril(f["chol"]))
        np.testing.assert_allclose(f["chol"] @ f["chol"].transpose(0, 2, 1), m.covariances)
        if family == "banana":
            assert f["kappa"].shape == (3, 3) and f["bend_axis"].shape == (3, 4)
    for loader in (load, Mixture.load, type(m).load):
        m2 = loader(path)
        assert type(m2) is type(m) and m2.covariance_type == cov
        assert m2.metadata["problem"] == "talos34" and m2.metadata["seed"] == 7
        assert isinstance(m2.metadata["seed"], int)
        np.testing.assert_array_equal(m2.metadata["q_ref"], q_ref)
        np.testing.assert_array_equal(m2.means, m.means)
        np.testing.assert_allclose(m2.weights, m.weights, rtol=1e-15)
        np.testing.assert_allclose(m2.chol, m.chol, rtol=1e-15, atol=0)
        for key in m.params:
            if key != "logits":
                np.testing.assert_array_equal(m2.params[key], m.params[key])
        X = rng.normal(size=(10, 4))
        np.testing.assert_allclose(m2.log_prob(X), m.log_prob(X), rtol=1e-14)
    other = GaussianMixture if family == "banana" else BananaMixture
    with pytest.raises(ValueError, match=family):
        other.load(path)
    # metadata given at construction is saved too; no metadata means no metadata fields
    m.metadata = {"seed": 3}
    m.save(tmp_path / "r.npz")
    assert load(tmp_path / "r.npz").metadata == {"seed": 3}
    m.metadata = {}
    m.save(tmp_path / "s.npz")
    assert load(tmp_path / "s.npz").metadata == {}


# ------------------------------------------------------------------ bad input
def test_bad_input_raises_clear_value_errors():
    rng = np.random.default_rng(13)
    with pytest.raises(ValueError, match="K >= 1"):
        GaussianMixture(np.zeros((0, 2)))
    with pytest.raises(ValueError, match="means"):
        GaussianMixture(np.zeros(3))
    with pytest.raises(ValueError, match="chol"):
        GaussianMixture(np.zeros((2, 3)), chol=np.broadcast_to(np.eye(2), (2, 2, 2)))
    with pytest.raises(ValueError, match="weights"):
        GaussianMixture(np.zeros((2, 3)), weights=[0.2, 0.3, 0.5])
    with pytest.raises(ValueError, match="weights"):
        GaussianMixture(np.zeros((2, 3)), weights=[0.2, 0.3])
    with pytest.raises(ValueError, match="logits"):
        GaussianMixture(np.zeros((2, 3)), logits=[0.0])
    bad = np.broadcast_to(np.eye(3), (2, 3, 3)).copy()
    bad[1, 2, 2] = -0.1
    with pytest.raises(ValueError, match="non-positive diagonal"):
        GaussianMixture(np.zeros((2, 3)), chol=bad)
    bad[1, 2, 2] = 0.0
    with pytest.raises(ValueError, match="non-positive diagonal"):
        BananaMixture(np.zeros((2, 3)), chol=bad)
    upper = np.broadcast_to(np.eye(3), (2, 3, 3)).copy()
    upper[0, 0, 2] = 0.5
    with pytest.raises(ValueError, match="lower-triangular"):
        GaussianMixture(np.zeros((2, 3)), chol=upper)
    with pytest.raises(ValueError, match="diag"):
        GaussianMixture(np.zeros((2, 3)), chol=random_chol(rng, 2, 3), covariance_type="diag")
    with pytest.raises(ValueError, match="means"):
        GaussianMixture([[0.0, np.nan]])
    with pytest.raises(ValueError, match="kappa"):
        BananaMixture(np.zeros((2, 3)), kappa=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="bend_axis"):
        BananaMixture(np.zeros((2, 3)), bend_axis=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="bend_axis"):
        BananaMixture(np.zeros((2, 3)), bend_axis=np.ones((2, 2)))
    with pytest.raises(ValueError, match="metadata"):
        GaussianMixture(np.zeros((2, 3)), metadata={"colour": "red"})
    with pytest.raises(ValueError, match="seed"):
        GaussianMixture(np.zeros((2, 3)), metadata={"seed": 1.5})
    m = random_mixture("banana", rng, K=2, D=3)
    with pytest.raises(ValueError, match=r"X must have shape \(N, 3\)"):
        m.log_prob(np.zeros((4, 2)))
    with pytest.raises(NonFiniteError, match="X"):
        m.log_prob(np.array([[0.0, np.nan, 1.0]]))
    with pytest.raises(ValueError, match="X"):
        m.log_prob_and_grad(np.array([[0.0, np.inf, 1.0]]))
    with pytest.raises(ValueError, match="eta"):
        m.reparameterize(np.zeros((3, 4, 3)))
    with pytest.raises(ValueError, match="n must be"):
        m.sample(-1)
    # a single vector is a batch of one
    assert m.log_prob(np.zeros(3)).shape == (1,)


# ------------------------------------------------------------------------------------------ damaged files
@pytest.mark.parametrize("damage, message", [
    ("missing", "does not exist"),
    ("empty", "is empty"),
    ("truncated", "truncated or corrupt"),
    ("text", "truncated or corrupt"),
    ("other-npz", "no 'family' field"),
    ("unknown-family", "unknown model family 'student'"),
    ("no-chol", r"lacks the field\(s\) \['chol'\] of a gaussian model"),
    ("bad-shapes", "do not fit together"),
    ("no-gates", "lacks the field"),
])
def test_load_names_the_file_and_what_is_wrong(tmp_path, damage, message):
    from pinvi.distributions import ConditionalGaussianMixture, load
    from pinvi.files import FileFormatError
    path = tmp_path / "model.npz"
    q = GaussianMixture(np.zeros((2, 3)))
    q.save(path)
    data = dict(np.load(path))
    if damage == "missing":
        path = tmp_path / "nothing.npz"
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:100])
    elif damage == "text":
        path.write_text("family = gaussian\n")
    elif damage == "other-npz":
        np.savez(path, x=np.zeros(3))
    elif damage == "unknown-family":
        np.savez(path, **{**data, "family": np.array("student")})
    elif damage == "no-chol":
        np.savez(path, **{k: v for k, v in data.items() if k != "chol"})
    elif damage == "bad-shapes":
        np.savez(path, **{**data, "means": np.zeros((3, 3))})
    else:
        ConditionalGaussianMixture(np.zeros((2, 3)), task_dim=1).save(path)
        data = dict(np.load(path))
        np.savez(path, **{k: v for k, v in data.items() if k != "gate_A"})
    with pytest.raises(FileFormatError, match=message) as e:
        load(path)
    assert path.name in str(e.value)


def test_save_is_atomic_and_keeps_the_name(tmp_path):
    q = GaussianMixture(np.zeros((2, 3)))
    q.save(tmp_path / "model")                        # no suffix: kept as given
    assert (tmp_path / "model").exists() and not (tmp_path / "model.npz").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["model"]      # no temporary file left behind
    from pinvi.distributions import load
    np.testing.assert_array_equal(load(tmp_path / "model").means, q.means)


def test_model_state_round_trip_is_bit_exact_for_every_family():
    from pinvi.distributions import ConditionalGaussianMixture, model_from_state, model_state
    rng = np.random.default_rng(3)
    L = np.tril(rng.normal(size=(2, 3, 3)) * 0.3, -1) + np.diag(np.exp(rng.normal(size=3)))
    for m in (GaussianMixture(rng.normal(size=(2, 3)), chol=L),
              BananaMixture(rng.normal(size=(2, 3)), chol=L, kappa=rng.normal(size=(2, 2))),
              ConditionalGaussianMixture(rng.normal(size=(2, 3)), W=rng.normal(size=(2, 3, 2)), chol=L,
                                         gate="gaussian", y_shift=[0.1, 0.2], y_scale=[2.0, 3.0])):
        back = model_from_state(model_state(m))
        assert type(back) is type(m)
        for k, v in m.params.items():
            np.testing.assert_array_equal(back.params[k], v)
        # with a prefix, among other arrays of one file (a checkpoint, a cache): the other keys are ignored
        fields = {**model_state(m, "q/"), "family": np.array("banana"), "X": np.zeros(3)}
        assert set(model_state(m)) == {k[2:] for k in fields if k.startswith("q/")}
        back = model_from_state(fields, "a cache", "q/")
        assert type(back) is type(m) and all(np.array_equal(back.params[k], v) for k, v in m.params.items())
    with pytest.raises(FileFormatError, match="a cache holds no model"):
        model_from_state({"X": np.zeros(3)}, "a cache", "q/")
