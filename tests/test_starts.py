"""The starts: quasi-random normal starts, climbs, selection with cluster quotas, the box, EM and climbed
mixtures, every target evaluation counted."""

import numpy as np
import pytest
from analytic import MixtureTarget, two_modes

from pinvi.distributions import BananaMixture, GaussianMixture
from pinvi.inference.starts import (box_mixture, box_points, climb, climbed_mixture, cluster_labels, em_mixture,
                                    normal_starts, select_starts)


# ------------------------------------------------------------------------------------------- starts
def test_normal_starts_moments_and_determinism():
    std = np.array([1.0, 0.2, 3.0])
    X = normal_starts(4096, std, seed=3, mean=[1.0, 0.0, -2.0])
    assert X.shape == (4096, 3)
    np.testing.assert_allclose(X.mean(0), [1.0, 0.0, -2.0], atol=0.02 * std.max())
    np.testing.assert_allclose(X.std(0), std, rtol=0.03)
    np.testing.assert_array_equal(X, normal_starts(4096, std, seed=3, mean=[1.0, 0.0, -2.0]))
    assert not np.array_equal(X, normal_starts(4096, std, seed=4, mean=[1.0, 0.0, -2.0]))
    with pytest.raises(ValueError):
        normal_starts(10, [1.0, -1.0])
    with pytest.raises(ValueError):
        normal_starts(0, [1.0])


def test_climb_reaches_the_modes_and_counts_evaluations():
    t = MixtureTarget([[2.0, 0.0], [-2.0, 0.0]], [0.1, 0.1], [0.5, 0.5])
    X0 = np.array([[1.5, 0.4], [-2.5, -0.3], [1.0, 0.0]])
    res = climb(t, X0, 200, lr=0.05, lr_final=1e-3)
    np.testing.assert_allclose(res.X, [[2, 0], [-2, 0], [2, 0]], atol=2e-3)
    assert res.evaluations == 3 * 201 == t.evaluations
    assert np.all(res.log_p > t.terms(X0)[0])
    with pytest.raises(ValueError):
        climb(t, np.zeros((2, 3)), 5)


# ------------------------------------------------------------------------------------------- selection
def test_select_starts_best_distance_and_quota():
    X = np.array([[0.0, 0], [0.01, 0], [1, 0], [2, 0], [5, 5]])
    lp = np.array([10.0, 9.0, 8.0, 7.0, -50.0])
    np.testing.assert_array_equal(select_starts(X, lp, 2), [0, 1])
    np.testing.assert_array_equal(select_starts(X, lp, 2, min_distance=0.5), [0, 2])
    groups = np.array([0, 0, 0, 0, 1])
    got = select_starts(X, lp, 2, groups=groups, min_per_group=1)
    assert set(got) == {0, 4}                                   # the poor group still gets its row
    # fill-up when the distance rule leaves too few
    assert len(select_starts(X, lp, 5, min_distance=100.0)) == 5
    assert len(set(select_starts(X, lp, 4, min_distance=100.0))) == 4


def test_cluster_labels_single_linkage_and_mask():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(20, 3)) * 0.05
    B = rng.normal(size=(15, 3)) * 0.05 + 3.0
    X = np.r_[A, B, [[10.0, 10, 10]]]
    mask = np.ones(len(X), bool)
    mask[-1] = False
    lab = cluster_labels(X, 0.5, mask=mask)
    assert lab[-1] == -1
    assert len(set(lab[:20])) == 1 and len(set(lab[20:35])) == 1 and lab[0] != lab[20]
    assert lab[0] == 0 and lab[20] == 1                          # numbered by first appearance
    assert len(set(cluster_labels(X, 100.0))) == 1


# ------------------------------------------------------------------------------------------- mixtures
def test_box_points_are_one_sobol_set_inside_the_box():
    P = box_points([0.0, -1.0], [1.0, 3.0], 100, seed=2)
    assert P.shape == (100, 2) and np.all(P >= [0, -1]) and np.all(P <= [1, 3])
    np.testing.assert_array_equal(P, box_points([0.0, -1.0], [1.0, 3.0], 100, seed=2))
    with pytest.raises(ValueError, match="finite"):
        box_points([0.0, -np.inf], [1.0, 3.0], 10, seed=0)


def test_box_mixture_counts_its_climb_and_builds_either_family():
    t = two_modes()
    q, ev = box_mixture(t, [-3, -3], [3, 3], 4, "banana", seed=0, climb_steps=20)
    assert isinstance(q, BananaMixture) and ev == 4 * 21 == t.evaluations
    q0, ev0 = box_mixture(t, [-3, -3], [3, 3], 4, "gaussian", seed=0)
    assert isinstance(q0, GaussianMixture) and ev0 == 0
    assert np.all(t.log_prob(q.means) > t.log_prob(q0.means) + 1.0)      # the climb went uphill from each
    np.testing.assert_allclose(q0.chol[0], 0.6 * np.eye(2))
    with pytest.raises(ValueError, match="family"):
        box_mixture(t, [-3, -3], [3, 3], 4, "student")
    with pytest.raises(ValueError, match="components"):
        box_mixture(t, [-3, -3], [3, 3], 0)


def test_em_start_recovers_a_two_mode_target_from_its_density():
    t = two_modes()
    q, ev = em_mixture(t, [-4, -4], [4, 4], 2, seed=0, n_points=2 ** 14)
    assert ev == 2 ** 14
    order = np.argsort(q.means[:, 0])
    np.testing.assert_allclose(q.means[order], t.m, atol=0.02)
    np.testing.assert_allclose(q.weights[order], t.w, atol=0.02)


def test_climbed_mixture_keeps_a_component_in_every_cluster_and_counts_the_climb():
    t = MixtureTarget([[2.0, 0.0], [-2.0, 0.0], [0.0, 3.0]], [0.05, 0.05, 0.05], [0.9, 0.09, 0.01])
    q, ev = climbed_mixture(t, 6, 2 * np.ones(2), seed=0, starts=64, climb_steps=150, lr=0.1, lr_final=1e-3,
                            per_cluster=1, cluster_distance=0.5, good_within=20.0)
    assert ev == 64 * 151 == t.evaluations and q.n_components == 6
    near = [np.min(np.linalg.norm(q.means - m, axis=1)) for m in t.m]
    assert max(near) < 0.05                                     # the rare mode keeps a component
