import numpy as np
import pytest

from pinvi.inference.adam import Adam
from pinvi.errors import NonFiniteError


def _quadratic_problem():
    """f = Σ_g ½ (x_g − c_g)ᵀ A_g (x_g − c_g), ill-conditioned, with the known minimum c."""
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    A_b = Q @ np.diag(np.logspace(-1.5, 1.5, 6)) @ Q.T          # condition number 1000, not diagonal
    A = {"a": np.diag([1e-2, 1.0, 1e2]), "b": A_b, "c": np.array([[50.0]])}
    c = {"a": np.array([1.0, -2.0, 3.0]), "b": rng.standard_normal((2, 3)), "c": np.array(0.7)}

    def grad(params):
        out = {}
        for k in params:
            r = (params[k] - c[k]).reshape(-1)
            out[k] = (A[k] @ r).reshape(params[k].shape)
        return out

    return c, grad


def test_minimises_ill_conditioned_quadratic_with_group_step_sizes():
    c, grad = _quadratic_problem()
    params = {"a": np.zeros(3), "b": np.zeros((2, 3)), "c": np.array(5.0)}
    opt = Adam(lr=0.05, group_lr={"b": 0.3, "c": 0.1})
    n = 5000
    for i in range(n):
        opt.step(params, grad(params), lr_scale=0.001 ** (i / n))      # exponential decay to 1e-3
    for k in c:
        np.testing.assert_allclose(params[k], c[k], rtol=0, atol=1e-6)
    assert opt.step_count == n


def test_group_step_sizes_are_used():
    # The very first Adam step has magnitude lr for every element (m̂ / √v̂ = sign g).
    params = {"x": np.zeros(2), "y": np.zeros(2)}
    opt = Adam(lr=0.1, group_lr={"y": 0.01}, eps=1e-14)
    opt.step(params, {"x": np.array([3.0, -0.2]), "y": np.array([-5.0, 1e-3])}, lr_scale={"x": 2.0})
    np.testing.assert_allclose(params["x"], [-0.2, 0.2], rtol=1e-12)
    np.testing.assert_allclose(params["y"], [0.01, -0.01], rtol=1e-10)


def test_bias_correction_first_two_steps_by_hand():
    lr, b1, b2, eps = 0.1, 0.9, 0.999, 1e-8
    x0 = np.array([1.0, -2.0])
    g1 = np.array([0.5, -3.0])
    g2 = np.array([-1.0, 2.0])
    params = {"x": x0.copy()}
    opt = Adam(lr=lr, beta1=b1, beta2=b2, eps=eps)
    opt.step(params, {"x": g1})
    # step 1: m = 0.1 g1, v = 0.001 g1², m̂ = g1, v̂ = g1²
    x1 = x0 - lr * g1 / (np.abs(g1) + eps)
    np.testing.assert_allclose(params["x"], x1, rtol=0, atol=1e-15)
    opt.step(params, {"x": g2}, lr_scale=0.5)
    m2 = 0.9 * 0.1 * g1 + 0.1 * g2
    v2 = 0.999 * 0.001 * g1 ** 2 + 0.001 * g2 ** 2
    m_hat = m2 / (1 - 0.9 ** 2)          # / 0.19
    v_hat = v2 / (1 - 0.999 ** 2)        # / 0.001999
    x2 = x1 - 0.5 * lr * m_hat / (np.sqrt(v_hat) + eps)
    np.testing.assert_allclose(params["x"], x2, rtol=0, atol=1e-14)
    np.testing.assert_allclose(opt.m["x"], m2, rtol=1e-14)
    np.testing.assert_allclose(opt.v["x"], v2, rtol=1e-14)
    # concrete numbers, computed by hand: x2[0] = 0.9 − 0.05 · (−0.055/0.19) / √(0.00124975/0.001999)
    assert params["x"][0] == pytest.approx(0.9 + 0.05 * (0.055 / 0.19) / np.sqrt(0.00124975 / 0.001999),
                                           abs=1e-8)
    assert params["x"][0] == pytest.approx(0.918305, abs=1e-6)


def _run(opt, params, grad_fn, steps, start):
    for i in range(start, start + steps):
        opt.step(params, grad_fn(params, i), lr_scale=1.0 / (1.0 + 0.01 * i))


def _noisy_grad(params, i):
    rng = np.random.default_rng(1000 + i)
    return {k: 2.0 * (v - 1.0) + rng.standard_normal(v.shape) for k, v in params.items()}


def test_state_dict_round_trip_continues_exactly(tmp_path):
    init = {"logits": np.zeros(4), "means": np.arange(8.0).reshape(4, 2), "log_diag": np.ones((4, 2))}
    kw = dict(lr=0.03, group_lr={"means": 0.1}, beta1=0.8, beta2=0.99, eps=1e-7, frozen={"logits"})

    ref = {k: v.copy() for k, v in init.items()}
    opt_ref = Adam(**kw)
    _run(opt_ref, ref, _noisy_grad, 10, 0)
    opt_ref.unfreeze("logits")
    _run(opt_ref, ref, _noisy_grad, 10, 10)

    p = {k: v.copy() for k, v in init.items()}
    opt = Adam(**kw)
    _run(opt, p, _noisy_grad, 10, 0)
    path = tmp_path / "fit.npz"
    np.savez(path, **{f"param:{k}": v for k, v in p.items()}, **opt.state_dict(prefix="adam/"))
    del opt, p

    with np.load(path, allow_pickle=False) as f:
        p2 = {k[len("param:"):]: f[k].copy() for k in f.files if k.startswith("param:")}
        opt2 = Adam.from_state_dict(f, prefix="adam/")
    assert opt2.frozen == {"logits"} and opt2.group_lr == {"means": 0.1} and opt2.beta1 == 0.8
    assert opt2.step_count == 10
    opt2.unfreeze("logits")
    _run(opt2, p2, _noisy_grad, 10, 10)
    for k in ref:
        np.testing.assert_array_equal(p2[k], ref[k])
        np.testing.assert_array_equal(opt2.m[k], opt_ref.m[k])
        np.testing.assert_array_equal(opt2.v[k], opt_ref.v[k])
        np.testing.assert_array_equal(opt2.t[k], opt_ref.t[k])
    assert opt2.step_count == opt_ref.step_count == 20


def test_frozen_groups_do_not_move_and_start_fresh():
    params = {"logits": np.array([0.3, -0.1]), "means": np.zeros((2, 3))}
    opt = Adam(lr=0.1, frozen=["logits"])
    for _ in range(5):
        opt.step(params, {"means": np.ones((2, 3))})          # no gradient needed for a frozen group
    np.testing.assert_array_equal(params["logits"], [0.3, -0.1])
    np.testing.assert_allclose(params["means"], -0.5, rtol=1e-7)
    # release the logits; freeze the means for one step only, via the step argument
    opt.unfreeze("logits")
    assert opt.frozen == set()
    opt.step(params, {"logits": np.ones(2), "means": np.ones((2, 3))}, frozen={"means"})
    np.testing.assert_allclose(params["means"], -0.5, rtol=1e-7)
    # logits were frozen before: their first step is a full fresh Adam step of size lr
    np.testing.assert_allclose(params["logits"], [0.2, -0.2], rtol=1e-7)
    assert opt.t["logits"].tolist() == [1, 1] and np.all(opt.t["means"] == 5)
    # an unfrozen group without a gradient is an error
    opt.unfreeze()
    with pytest.raises(KeyError, match="means"):
        opt.step(params, {"logits": np.ones(2)})


def test_masks_freeze_elements():
    params = {"means": np.zeros((3, 2))}
    opt = Adam(lr=0.1)
    mask = np.array([True, False, True])[:, None]
    for _ in range(3):
        opt.step(params, {"means": np.ones((3, 2))}, masks={"means": mask})
    np.testing.assert_array_equal(params["means"][1], 0.0)
    np.testing.assert_allclose(params["means"][[0, 2]], -0.3, rtol=1e-7)
    assert opt.t["means"][:, 0].tolist() == [3, 0, 3]


def test_reset_rows_resets_every_group_with_first_axis_k():
    K = 3
    params = {"logits": np.zeros(K), "means": np.zeros((K, 2)), "chol": np.zeros((K, 2, 2)),
              "scale": np.zeros(2)}
    opt = Adam(lr=0.1)
    rng = np.random.default_rng(0)
    for _ in range(4):
        opt.step(params, {k: rng.standard_normal(v.shape) for k, v in params.items()})
    before = {k: (opt.m[k].copy(), opt.v[k].copy()) for k in params}
    reset = opt.reset_rows([1], n_rows=K)
    assert sorted(reset) == ["chol", "logits", "means"]
    for k in reset:
        assert np.all(opt.m[k][1] == 0) and np.all(opt.v[k][1] == 0) and np.all(opt.t[k][1] == 0)
        np.testing.assert_array_equal(opt.m[k][[0, 2]], before[k][0][[0, 2]])
        np.testing.assert_array_equal(opt.v[k][[0, 2]], before[k][1][[0, 2]])
    np.testing.assert_array_equal(opt.m["scale"], before["scale"][0])
    # the reset row takes a fresh first step (size lr), the others continue their moments
    g = {k: np.ones(v.shape) for k, v in params.items()}
    old = params["means"].copy()
    opt.step(params, g)
    np.testing.assert_allclose(old[1] - params["means"][1], 0.1, rtol=1e-7)
    assert not np.allclose(old[0] - params["means"][0], 0.1, rtol=1e-3)
    # explicit groups
    opt.reset_rows(np.array([True, False, False]), groups=["means"])
    assert np.all(opt.m["means"][0] == 0) and not np.all(opt.m["logits"][0] == 0)


def test_take_rows_reindexes_state():
    params = {"means": np.zeros((3, 2))}
    opt = Adam(lr=0.1)
    opt.step(params, {"means": np.arange(6.0).reshape(3, 2) + 1})
    m = opt.m["means"].copy()
    opt.take_rows([2, 0, -1, 1], n_rows=3)
    np.testing.assert_array_equal(opt.m["means"], np.vstack([m[2], m[0], [0, 0], m[1]]))
    assert opt.t["means"][:, 0].tolist() == [1, 1, 0, 1]
    with pytest.raises(ValueError, match="shape"):
        opt.step(params, {"means": np.ones((3, 2))})       # params still K = 3: mismatch is caught


def test_bad_input():
    params = {"x": np.zeros(2)}
    with pytest.raises(NonFiniteError):
        Adam().step(params, {"x": np.array([np.nan, 0.0])})
    with pytest.raises(KeyError, match="typo"):
        Adam(group_lr={"typo": 0.1}).step(params, {"x": np.ones(2)})
    with pytest.raises(KeyError, match="z"):
        Adam().step(params, {"x": np.ones(2), "z": np.ones(2)})
    with pytest.raises(ValueError, match="shape"):
        Adam().step(params, {"x": np.ones(3)})
    with pytest.raises(ValueError, match="beta1"):
        Adam(beta1=1.0)
    with pytest.raises(ValueError, match="float ndarray"):
        Adam().step({"x": np.zeros(2, dtype=int)}, {"x": np.ones(2)})
