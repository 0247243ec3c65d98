"""The seeded start of a conditional mixture of experts (pinvi.inference.seeding.seed_conditional) and the fixed-task
views that the seeding uses."""

import numpy as np
import pytest

from pinvi.inference.seeding import anchors, seed_conditional, seed_mixture
from pinvi.problems import make_problem
from pinvi.tasks import BoxSampler, FixedTask


@pytest.fixture(scope="module")
def panda7c():
    return make_problem("panda7c")


def test_fixed_view_of_a_conditional_problem_seeds_like_an_unconditional_problem(panda7c):
    y = np.array([0.5, 0.1, 0.4])
    fixed = panda7c.fixed(y)
    q, ev = seed_mixture(fixed, 6, seed=1)
    X = q.means
    ok_fixed, _ = fixed.success(X)
    ok_cond, _ = panda7c.success(X, y)
    np.testing.assert_array_equal(ok_fixed, ok_cond)
    assert ok_fixed.mean() >= 0.5                                    # the projection reaches the moved target
    np.testing.assert_allclose(fixed.target.log_prob(X), panda7c.target.log_prob(X, y=y[None]))


def test_fixed_task_rows_bind_one_task_per_row_and_refuse_other_batch_sizes(panda7c):
    Y = np.array([[0.4, 0.0, 0.3], [0.6, -0.2, 0.5]])
    rows = FixedTask(panda7c.target, Y)
    X = np.zeros((2, panda7c.dim))
    np.testing.assert_allclose(rows.log_prob(X), [panda7c.target.log_prob(X[:1], y=Y[i:i + 1])[0] for i in range(2)])
    rows.prepare(2)
    with pytest.raises(ValueError, match="2 task rows"):
        rows.prepare(3)


def test_task_response_predicts_how_the_projected_solution_moves_with_y(panda7c):
    """Gripper at x_k + W_k δ tracks the target y_k + δ to first order: the error is far below |δ| (a wrong sign
    or a missing factor would leave it at |δ| or more)."""
    model, ev, info = seed_conditional(panda7c, 8, seed=0, return_info=True)
    pick = info["picked"]
    Xk, Yk = info["X"][pick], info["Y"][pick]
    rng = np.random.default_rng(0)
    delta = rng.normal(size=Yk.shape)
    delta *= 0.02 / np.linalg.norm(delta, axis=1, keepdims=True)   # 2 cm moves
    W = model.W
    moved = Xk + np.einsum("kde,ke->kd", W, delta)
    err_moved = panda7c.gripper_error(moved, Yk + delta)
    err_static = panda7c.gripper_error(Xk, Yk + delta)
    ok = info["success"][pick]
    assert ok.sum() >= 6
    assert np.median(err_moved[ok]) < 0.25 * np.median(err_static[ok]), (err_moved, err_static)
    # the component means are the anchors at their own task parameters
    np.testing.assert_allclose(np.einsum("kkd->kd", model.component_means(Yk)), Xk, atol=1e-9)


def test_seeded_gates_are_local_and_evaluations_are_counted(panda7c):
    before = panda7c.target.evaluations
    model, ev, info = seed_conditional(panda7c, 8, seed=0, gate_width=0.3, return_info=True)
    assert panda7c.target.evaluations - before == ev == 16 * 11 + 2 * 3 * 8   # projection + response
    Yk = info["Y"][info["picked"]]
    H = model.gates(Yk)
    assert np.all(np.argmax(H, axis=1) == np.arange(8))              # each anchor's own component leads there
    gm, _ = seed_conditional(panda7c, 8, seed=0, gate="gaussian", gate_width=0.3)
    assert np.all(np.argmax(gm.gates(Yk), axis=1) == np.arange(8))
    again, _ = seed_conditional(panda7c, 8, seed=0, gate_width=0.3)  # same seed, same start
    for key in model.params:
        np.testing.assert_array_equal(again.params[key], model.params[key])


def test_seed_conditional_rejects_bad_input(panda7c):
    with pytest.raises(ValueError, match="positive integer"):
        seed_conditional(panda7c, 0)
    with pytest.raises(ValueError, match="gate_width"):
        seed_conditional(panda7c, 4, gate_width=0.0)
    with pytest.raises(ValueError, match="n_candidates"):
        seed_conditional(panda7c, 4, n_candidates=2)
    with pytest.raises(ValueError, match="gate must be"):
        seed_conditional(panda7c, 4, gate="tanh")


def test_anchors_cover_the_box_and_other_samplers_are_drawn():
    box = BoxSampler([0, -1], [1, 1])
    A = anchors(box, 64, seed=0)
    assert A.shape == (64, 2) and np.all(A >= box.lower) and np.all(A <= box.upper)
    counts = np.histogram2d(A[:, 0], A[:, 1], bins=4, range=[[0, 1], [-1, 1]])[0]
    assert counts.min() >= 2                                          # Sobol: every cell of a 4x4 grid visited
    B = anchors(lambda n, rng: rng.normal(size=(n, 3)), 5, seed=0, dy=3)
    assert B.shape == (5, 3)

