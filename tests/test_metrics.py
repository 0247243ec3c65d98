import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import least_squares
from scipy.stats import multivariate_normal, norm

from pinvi.evaluation import metrics
from pinvi.errors import NonFiniteError
from pinvi.inference.objectives import neg_elbo


class Gauss:
    """A Gaussian with sample(n, rng) and log_prob(X), optionally shifted by a log constant."""

    def __init__(self, mean, cov, log_const=0.0):
        self.mean = np.asarray(mean, float)
        self.cov = np.atleast_2d(np.asarray(cov, float))
        self.log_const = log_const
        self.dist = multivariate_normal(self.mean, self.cov)

    def sample(self, n, rng):
        return rng.multivariate_normal(self.mean, self.cov, size=n)

    def log_prob(self, X):
        X = np.asarray(X, float).reshape(len(X), -1)
        return np.atleast_1d(self.dist.logpdf(X)).reshape(-1) + self.log_const


def _random_cov(rng, d, scale):
    A = rng.standard_normal((d, d))
    return scale ** 2 * (A @ A.T / d + 0.5 * np.eye(d))


# ------------------------------------------------------------------------------------------- grid
def test_grid_points_are_cell_midpoints():
    X, vol = metrics.grid_points([-1.0, 0.0], [1.0, 4.0], n=4)
    assert X.shape == (16, 2)
    assert vol == pytest.approx(0.5 * 1.0)
    np.testing.assert_allclose(np.unique(X[:, 0]), [-0.75, -0.25, 0.25, 0.75])
    np.testing.assert_allclose(np.unique(X[:, 1]), [0.5, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(X[:4, 0], -0.75)            # last coordinate varies fastest
    X512, vol512 = metrics.grid_points([-np.pi, -np.pi], [np.pi, np.pi])
    assert X512.shape == (512 * 512, 2) and vol512 == pytest.approx((2 * np.pi / 512) ** 2)
    assert X512.min() == pytest.approx(-np.pi + np.pi / 512)


def test_grid_identical_densities():
    def banana(X):
        return -0.5 * ((X[:, 1] - np.sin(2 * X[:, 0])) / 0.1) ** 2 - 0.5 * X[:, 0] ** 2 + 3.0

    r = metrics.grid_metrics(banana, lambda X: banana(X) - 123.4, [-np.pi, -np.pi], [np.pi, np.pi])
    assert r["bc"] == pytest.approx(1.0, abs=1e-12)
    assert r["ovl"] == pytest.approx(1.0, abs=1e-12)
    assert r["d_half"] == pytest.approx(0.0, abs=1e-12)
    assert r["paper_d"] == pytest.approx(0.0, abs=1e-12)
    assert r["n_points"] == 512 * 512
    # arrays of log values give the same
    X, _ = metrics.grid_points([-np.pi, -np.pi], [np.pi, np.pi], n=64)
    r2 = metrics.grid_metrics(banana(X), banana(X) + 5.0)
    assert r2["bc"] == pytest.approx(1.0, abs=1e-12) and r2["ovl"] == pytest.approx(1.0, abs=1e-12)


def test_gaussian_bhattacharyya_matches_1d_formula():
    m1, s1, m2, s2 = 0.3, 0.7, -0.5, 1.3
    ref = np.sqrt(2 * s1 * s2 / (s1 ** 2 + s2 ** 2)) * np.exp(-(m1 - m2) ** 2 / (4 * (s1 ** 2 + s2 ** 2)))
    assert metrics.gaussian_bhattacharyya([m1], [[s1 ** 2]], [m2], [[s2 ** 2]]) == pytest.approx(ref, rel=1e-12)
    num, _ = quad(lambda x: np.sqrt(norm.pdf(x, m1, s1) * norm.pdf(x, m2, s2)), -20, 20)
    assert ref == pytest.approx(num, rel=1e-8)


def test_grid_two_gaussians_closed_form_2d():
    rng = np.random.default_rng(3)
    p = Gauss([0.3, -0.4], _random_cov(rng, 2, 0.5))
    q = Gauss([-0.2, 0.5], _random_cov(rng, 2, 0.4))
    r = metrics.grid_metrics(p, q, [-6, -6], [6, 6])
    bc = metrics.gaussian_bhattacharyya(p.mean, p.cov, q.mean, q.cov)
    assert 0.2 < bc < 0.9
    assert r["bc"] == pytest.approx(bc, abs=1e-3)
    assert r["d_half"] == pytest.approx(-2 * np.log(bc), abs=5e-3)
    assert r["paper_d"] == pytest.approx(2 * (1 - bc), abs=2e-3)
    assert r["d_half"] == pytest.approx(-2 * np.log(r["bc"]), rel=1e-12)


def test_grid_ovl_closed_form_equal_covariances():
    # equal covariances: OVL = 2 Φ(−δ/2), BC = exp(−δ²/8), δ the Mahalanobis distance of the means
    cov = np.array([[0.5, 0.2], [0.2, 0.3]])
    p, q = Gauss([0.0, 0.0], cov), Gauss([0.6, -0.3], cov)
    d = p.mean - q.mean
    delta = np.sqrt(d @ np.linalg.solve(cov, d))
    r = metrics.grid_metrics(p, q, [-5, -5], [5, 5], n=256)
    assert r["ovl"] == pytest.approx(2 * norm.cdf(-delta / 2), abs=1e-3)
    assert r["bc"] == pytest.approx(np.exp(-delta ** 2 / 8), abs=1e-3)
    # 1-D grid, other resolution
    r1 = metrics.grid_metrics(Gauss([0.0], [[1.0]]), Gauss([1.0], [[1.0]]), [-10], [10], n=2000)
    assert r1["ovl"] == pytest.approx(2 * norm.cdf(-0.5), abs=1e-4)
    assert r1["bc"] == pytest.approx(np.exp(-1 / 8), abs=1e-4)


def test_grid_bad_input():
    with pytest.raises(NonFiniteError):
        metrics.grid_metrics(np.array([0.0, np.nan]), np.zeros(2))
    with pytest.raises(ValueError, match="number of values"):
        metrics.grid_metrics(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="lo and hi"):
        metrics.grid_metrics(lambda X: X[:, 0], np.zeros(4))
    with pytest.raises(ValueError, match="−inf"):
        metrics.grid_metrics(np.full(3, -np.inf), np.zeros(3))


# ------------------------------------------------------------------------------------------- defensive IS
def test_defensive_is_matches_closed_form_4d():
    rng = np.random.default_rng(7)
    D = 4
    cov = _random_cov(rng, D, 0.4)
    p = Gauss(np.zeros(D), cov, log_const=2.5)                # unnormalised: Z = e^2.5
    q = Gauss(np.array([0.3, -0.2, 0.1, 0.2]), cov)
    d = q.mean
    delta = np.sqrt(d @ np.linalg.solve(cov, d))
    lo, hi = -np.full(D, 5.0), np.full(D, 5.0)
    r = metrics.defensive_is(p, q, lo, hi, n=2 ** 16, seed=1)
    assert r["bc"] == pytest.approx(np.exp(-delta ** 2 / 8), abs=0.01)
    assert r["ovl"] == pytest.approx(2 * norm.cdf(-delta / 2), abs=0.02)
    assert r["log_zp"] == pytest.approx(2.5, abs=0.05)
    assert r["log_q_box"] == pytest.approx(0.0, abs=0.01)
    assert r["paper_d"] == pytest.approx(2 * (1 - r["bc"]), rel=1e-12)
    assert r["n_uniform"] == 2 ** 15 and r["n_q"] == 2 ** 15 and r["n_q_inside"] <= 2 ** 15
    assert r["n_points"] == 2 ** 15 + r["n_q_inside"]

    # different covariances; several seeds
    q2 = Gauss(np.array([0.2, 0.0, -0.3, 0.1]), _random_cov(rng, D, 0.5))
    bc2 = metrics.gaussian_bhattacharyya(p.mean, p.cov, q2.mean, q2.cov)
    s = metrics.defensive_is_seeds(p, q2, lo, hi, seeds=(0, 1, 2), n=2 ** 15, chunk=5000)
    assert len(s["runs"]) == 3 and s["bc_values"].shape == (3,)
    assert s["bc_mean"] == pytest.approx(bc2, abs=0.015)
    assert 0 < s["bc_std"] < 0.02
    assert s["bc_std"] == pytest.approx(np.std(s["bc_values"], ddof=1))
    # reproducible, chunk size does not change the result
    a = metrics.defensive_is(p, q2, lo, hi, n=2 ** 12, seed=5, chunk=2 ** 12)
    b = metrics.defensive_is(p, q2, lo, hi, n=2 ** 12, seed=5, chunk=2 ** 12)
    assert a["bc"] == b["bc"]


def test_defensive_is_drops_q_samples_outside_box():
    # q mostly outside the box: the estimate is of BC between p and q restricted to B
    q = Gauss([1.0], [[1.0]])
    p = Gauss([0.0], [[0.04]])
    r = metrics.defensive_is(p, q, [-1.0], [1.0], n=2 ** 14, seed=0)
    assert r["n_q_inside"] < 0.6 * 2 ** 13
    assert r["log_q_box"] == pytest.approx(np.log(norm.cdf(0.0) - norm.cdf(-2.0)), abs=0.02)
    # reference by quadrature on [-1, 1] with q normalised over B
    qb = norm.cdf(0.0) - norm.cdf(-2.0)
    zp = norm.cdf(1, 0, 0.2) - norm.cdf(-1, 0, 0.2)
    ref, _ = quad(lambda x: np.sqrt(norm.pdf(x, 0, 0.2) / zp * norm.pdf(x, 1, 1) / qb), -1, 1)
    assert r["bc"] == pytest.approx(ref, abs=0.01)


def test_defensive_is_extreme_log_values():
    D = 3
    cov = np.diag([0.3, 0.2, 0.4]) ** 2
    q = Gauss(np.full(D, 0.1), cov)
    lo, hi = -np.full(D, 3.0), np.full(D, 3.0)
    base = metrics.defensive_is(Gauss(np.zeros(D), cov), q, lo, hi, n=2 ** 14, seed=2)
    ext = metrics.defensive_is(Gauss(np.zeros(D), cov, log_const=-40000.0), q, lo, hi, n=2 ** 14, seed=2)
    assert np.exp(-40000.0) == 0.0                 # the values underflow in linear space
    assert np.isfinite(ext["bc"]) and np.isfinite(ext["ovl"])
    assert ext["bc"] == pytest.approx(base["bc"], rel=1e-9)
    assert ext["ovl"] == pytest.approx(base["ovl"], rel=1e-9)
    assert ext["log_zp"] == pytest.approx(base["log_zp"] - 40000.0, rel=1e-12)
    # a sharp target: log p̃ ranges over tens of thousands, like planar4 / panda7
    sharp = lambda X: -40000.0 - 0.5 * np.sum((X / 0.01) ** 2, axis=1)
    r = metrics.defensive_is(sharp, q, lo, hi, n=2 ** 14, seed=3)
    assert np.isfinite(r["bc"]) and 0.0 < r["bc"] < 0.2


# ------------------------------------------------------------------------------------------- −ELBO
def test_neg_elbo_gaussians_closed_form():
    rng = np.random.default_rng(11)
    D = 3
    Sq, Sp = _random_cov(rng, D, 0.5), _random_cov(rng, D, 0.8)
    mq, mp = rng.standard_normal(D) * 0.5, rng.standard_normal(D) * 0.5
    log_z = 4.2
    q, target = Gauss(mq, Sq), Gauss(mp, Sp, log_const=log_z)
    Spi = np.linalg.inv(Sp)
    kl = 0.5 * (np.trace(Spi @ Sq) + (mp - mq) @ Spi @ (mp - mq) - D
                + np.linalg.slogdet(Sp)[1] - np.linalg.slogdet(Sq)[1])
    entropy = 0.5 * np.linalg.slogdet(2 * np.pi * np.e * Sq)[1]
    r = neg_elbo(q, target, n=10000, rng=np.random.default_rng(0))
    assert r.n == 10000
    assert 0 < r.stderr < 0.1 and 0 < r.entropy_stderr < 0.1
    assert abs(r.value - (kl - log_z)) < 4 * r.stderr
    assert abs(r.entropy - entropy) < 4 * r.entropy_stderr
    value, stderr = r[:2]
    assert value == r.value and stderr == r.stderr
    # q = p exactly: −ELBO = −log Z with zero variance
    r0 = neg_elbo(Gauss(mp, Sp), target, n=1000, rng=1)
    assert r0.value == pytest.approx(-log_z, abs=1e-9) and r0.stderr < 1e-9


def test_neg_elbo_rejects_zero_target_density():
    q = Gauss([0.0], [[1.0]])
    with pytest.raises(NonFiniteError, match="target"):
        neg_elbo(q, lambda X: np.where(X[:, 0] > 0, 0.0, -np.inf), n=100, rng=0)


# ------------------------------------------------------------------------------------------- planar4
SIG = np.array([1.0] + [0.2] * 9)


def planar_ee(X):
    c = np.cumsum(np.atleast_2d(X), axis=1)
    return np.stack([np.cos(c).sum(1), np.sin(c).sum(1)], axis=1)


def planar4_log_p(X):
    X = np.atleast_2d(X)
    prior = -0.5 * np.sum((X / SIG) ** 2, 1) - 5 * np.log(2 * np.pi) - np.sum(np.log(SIG))
    E = planar_ee(X)
    ll = -0.5 * np.sum((E[:, None, :] - metrics.PLANAR4_GOALS[None]) ** 2, 2) / 1e-4 - np.log(2 * np.pi * 1e-4)
    return prior + ll.max(1)


def _ik_mode(goal, x0):
    res = lambda x: np.concatenate([(planar_ee(x)[0] - goal) / 0.01, x / SIG])
    return least_squares(res, x0, xtol=1e-12, ftol=1e-12).x


def test_planar4_target_constants():
    assert planar4_log_p(np.zeros(10))[0] == pytest.approx(-44987.332, abs=1e-3)


def test_planar4_modes_counts_and_masses():
    goals = metrics.PLANAR4_GOALS
    modes = []                                   # (goal index, mean) for the 8 true modes
    for g, goal in enumerate(goals):
        for s in (1.0, -1.0):
            if g == 1:                           # (−7, 0): curl round from θ1 ≈ ±1.9
                x0 = s * np.full(10, 0.15)
                x0[0] = s * 1.9
            else:
                x0 = np.full(10, -s * 0.15)
                x0[0] = np.arctan2(goal[1], goal[0]) + s * 0.8
            modes.append((g, _ik_mode(goal, x0)))
    for g, x in modes:
        assert np.linalg.norm(planar_ee(x)[0] - goals[g]) < 0.01 and planar4_log_p(x)[0] > 0.0
    # the two solutions of each goal are distinct modes (first angles > 0.4 apart)
    for g in range(4):
        a = [x[0] for gg, x in modes if gg == g]
        assert abs(a[0] - a[1]) > 0.4

    rng = np.random.default_rng(0)
    means, weights, goal_of = [], [], []
    for i, (g, x) in enumerate(modes):
        means.append(x)
        weights.append(0.1)
        goal_of.append(g)
    # duplicates of mode 0 (goal (7, 0)), slightly perturbed: still one cluster
    for _ in range(3):
        means.append(modes[0][1] + 1e-4 * rng.standard_normal(10))
        weights.append(0.02)
        goal_of.append(0)
    # junk 1: a far-away posture (nearest goal (7, 0) since it points along +x)
    means.append(np.zeros(10))
    weights.append(0.05)
    goal_of.append(0)
    # junk 2: reaches (0, 7) exactly but with a huge first-joint angle (θ1 + 2π): log p̃ ≪ −7
    x = modes[4][1].copy()
    x[0] += 2 * np.pi
    assert np.linalg.norm(planar_ee(x)[0] - goals[2]) < 0.01 and planar4_log_p(x)[0] < -7
    means.append(x)
    weights.append(0.04)
    goal_of.append(2)
    # junk 3: near (0, −7) but 0.1 away (outside the 0.05 radius), otherwise plausible
    x = _ik_mode(goals[3] + np.array([0.1, 0.0]), modes[6][1])
    assert 0.05 < np.linalg.norm(planar_ee(x)[0] - goals[3]) < 0.2
    means.append(x)
    weights.append(0.05)
    goal_of.append(3)
    means, weights, goal_of = np.array(means), np.array(weights), np.array(goal_of)
    weights_unnorm = 3.0 * weights                     # normalisation is done by planar4_modes
    total_w = weights.sum()

    r = metrics.planar4_modes(means, weights_unnorm, planar_ee, planar4_log_p, goals)
    assert r["counts"].tolist() == [2, 2, 2, 2]
    assert r["total"] == 8
    expected_mass = np.array([weights[goal_of == g].sum() for g in range(4)]) / total_w
    np.testing.assert_allclose(r["masses"], expected_mass, rtol=1e-12)
    assert r["masses"].sum() == pytest.approx(1.0)
    found = np.array([0.2 + 0.06, 0.2, 0.2, 0.2]) / total_w
    np.testing.assert_allclose(r["masses_found"], found, rtol=1e-12)
    assert r["unassigned"] == pytest.approx((0.05 + 0.04 + 0.05) / total_w)
    assert sorted(r["candidates"][0].tolist()) == [0, 1, 8, 9, 10]
    masses0 = sorted(r["cluster_masses"][0].tolist())
    np.testing.assert_allclose(masses0, np.array([0.1, 0.16]) / total_w, rtol=1e-12)

    # stricter thresholds remove modes: min_log_p above the (0, 7) modes' values
    lp = planar4_log_p(means[:8])
    thr = (lp[4] + lp[5]) / 2
    r2 = metrics.planar4_modes(means, weights, planar_ee, planar4_log_p, goals, min_log_p=thr)
    assert r2["counts"][2] == 1
    # a large gap merges the two modes of a goal into one cluster
    r3 = metrics.planar4_modes(means, weights, planar_ee, planar4_log_p, goals, gap=10.0)
    assert r3["counts"].tolist() == [1, 1, 1, 1]
    # only junk: nothing found
    r4 = metrics.planar4_modes(means[-3:], weights[-3:], planar_ee, planar4_log_p, goals)
    assert r4["total"] == 0 and r4["masses_found"].sum() == 0.0


# ------------------------------------------------------------------------------------------- success, spread
def test_mahalanobis_radii_and_cdf_margin():
    assert round(metrics.mahalanobis_radius(1), 2) == 2.58
    assert round(metrics.mahalanobis_radius(2), 2) == 3.03
    assert round(metrics.mahalanobis_radius(3), 2) == 3.37
    np.testing.assert_allclose(metrics.mahalanobis_radius([1, 2, 3]), [2.5758, 3.0349, 3.3682], atol=1e-4)
    assert round(metrics.normal_cdf_margin(), 2) == 2.33
    assert metrics.rotation_angle_radius(0.05) == pytest.approx(3.3682 * 0.05 / np.sqrt(2), abs=1e-4)
    assert round(metrics.rotation_angle_radius(0.05), 2) == 0.12            # talos34: 0.12 rad


def test_success_rate():
    a = np.array([True, True, False, True])
    b = np.array([True, False, True, True])
    assert metrics.success_rate({"hand": a, "box": b}) == 0.5
    assert metrics.success_rate([a, b, a]) == 0.5
    assert metrics.success_rate(np.stack([a, b])) == 0.5
    np.testing.assert_array_equal(metrics.success_mask([a, b]), [True, False, False, True])
    assert metrics.success_rates({"hand": a, "box": b}) == {"hand": 0.75, "box": 0.75, "all": 0.5}
    with pytest.raises(ValueError, match="boolean"):
        metrics.success_rate([a, a.astype(int)])
    with pytest.raises(ValueError):
        metrics.success_rate([a, b[:3]])


def test_spread():
    X = np.array([[0.0, 0.0, 5.0], [2.0, 1.0, 5.0], [4.0, 2.0, 5.0], [100.0, 100.0, 100.0]])
    ok = np.array([True, True, True, False])
    s = metrics.spread(X, success=ok, subset=[1, 2])
    np.testing.assert_allclose(s["per_coordinate"], [2.0, 1.0, 0.0])
    assert s["mean"] == pytest.approx(1.0) and s["subset_mean"] == pytest.approx(0.5) and s["n"] == 3
    s0 = metrics.spread(X, ddof=0)
    np.testing.assert_allclose(s0["per_coordinate"], np.std(X, axis=0))
    assert s0["subset_mean"] is None
    s1 = metrics.spread(X, success=np.array([True, False, False, False]))
    assert s1["n"] == 1 and np.isnan(s1["mean"])


# ------------------------------------------------------------------------------------------- overlap
def test_overlap_1d_against_quadrature():
    means = np.array([[0.0], [1.5], [-0.7]])
    sig = np.array([0.5, 1.2, 0.3])
    A = metrics.gaussian_overlap(means, sig[:, None, None] ** 2)
    for k in range(3):
        for l in range(3):
            num, _ = quad(lambda x: norm.pdf(x, means[k, 0], sig[k]) * norm.pdf(x, means[l, 0], sig[l]),
                          -15, 15, points=[means[k, 0], means[l, 0]])
            assert A[k, l] == pytest.approx(num, rel=1e-7)


def test_overlap_2d_against_grid_and_chol():
    rng = np.random.default_rng(5)
    K = 4
    means = rng.standard_normal((K, 2)) * 0.7
    covs = np.stack([_random_cov(rng, 2, 0.4) for _ in range(K)])
    A = metrics.gaussian_overlap(means, covs)
    X, vol = metrics.grid_points([-6, -6], [6, 6], n=600)
    dens = np.stack([multivariate_normal(means[k], covs[k]).pdf(X) for k in range(K)])
    num = dens @ dens.T * vol
    np.testing.assert_allclose(A, num, rtol=1e-5)
    np.testing.assert_array_equal(A, A.T)
    L = np.linalg.cholesky(covs)
    np.testing.assert_allclose(metrics.log_gaussian_overlap(means, chols=L), np.log(A), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="exactly one"):
        metrics.gaussian_overlap(means)
    with pytest.raises(ValueError, match="positive definite"):
        metrics.gaussian_overlap(means, -covs)
