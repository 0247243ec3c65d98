"""The one loop on analytic targets, with each update rule: recovery, determinism, exact resume (also across
splits and with whitened state), checkpoints that belong to another run, non-finite stops, temperature, budgets,
bad input."""

import numpy as np
import pytest
from analytic import GaussianTarget, two_bumps, two_modes

from pinvi.distributions import BananaMixture, GaussianMixture
from pinvi.files import FileFormatError
from pinvi.inference.hooks import Reseed, Split, TemperatureSchedule, WeightFreeze, anneal, cosine
from pinvi.inference.loop import HISTORY_KEYS, Budget, CheckpointError, run
from pinvi.inference.objectives import ELBO, neg_elbo
from pinvi.inference.rules import IBLR, Adam, WhitenedAdam


def _two(seed_means=((-1.0, 0.5), (1.0, 0.5)), s=0.5):
    return GaussianMixture(np.array(seed_means), chol=np.broadcast_to(np.eye(2) * s, (2, 2, 2)).copy())


def test_adam_recovers_a_gaussian_and_the_history_has_one_row_per_step():
    C = np.array([[0.5, 0.3, 0.0], [0.3, 0.4, -0.1], [0.0, -0.1, 0.2]])
    t = GaussianTarget([1.0, -2.0, 0.5], C)
    q = GaussianMixture(np.zeros((1, 3)))
    r = run(ELBO(t), q, Adam(samples=64), Budget(steps=1500), progress=False)
    np.testing.assert_allclose(q.means[0], t.mean, atol=0.05)
    np.testing.assert_allclose(q.covariances[0], C, atol=0.05)
    assert abs(np.mean(r.history["neg_elbo"][-100:])) < 0.02       # KL → 0 for a normalised target
    assert list(r.history) == list(HISTORY_KEYS) and r.history["step"] == list(range(1, 1501))
    assert r.evaluations == 1500 * 64 == t.evaluations and r.status == "completed" and r.stopped is None


@pytest.mark.parametrize("rule", [Adam(samples=64), WhitenedAdam(samples=64, lr={"means": 0.05, "chol_raw": 0.05}),
                                  IBLR(samples=16, beta=0.3)], ids=["adam", "whitened", "iblr"])
def test_every_rule_recovers_both_modes_and_their_weights(rule):
    t = two_modes()
    q = _two()
    run(ELBO(t), q, rule, Budget(steps=800), hooks=[WeightFreeze(0.2)], seed=1, progress=False)
    order = np.argsort(q.means[:, 0])
    np.testing.assert_allclose(q.means[order], t.m, atol=0.05)
    np.testing.assert_allclose(q.weights[order], t.w, atol=0.05)
    np.testing.assert_allclose(q.covariances[order], np.broadcast_to(0.04 * np.eye(2), (2, 2, 2)), atol=0.02)


def test_iblr_with_an_evaluation_budget_fits_a_mixture_target_and_never_exceeds_the_budget():
    t = two_bumps()
    q = GaussianMixture(np.array([[2.5, 0.3], [-2.5, 0.5]]), chol=np.broadcast_to(np.eye(2), (2, 2, 2)).copy())
    r = run(ELBO(t), q, IBLR(samples=8, beta=0.3), Budget(evaluations=20000), decay=0.02 / 0.3,
            hooks=[WeightFreeze(0.2)], seed=1, progress=False)
    assert r.evaluations <= 20000 and r.evaluations == t.evaluations and r.evaluations > 19000
    ne = neg_elbo(q, t, n=20000, rng=np.random.default_rng(0))
    assert ne.value == pytest.approx(-2.0, abs=0.02)             # −log Z = −2: q = p exactly possible
    order = np.argsort(q.means[:, 0])
    np.testing.assert_allclose(q.weights[order], [0.7, 0.3], atol=0.03)


def test_same_seed_same_bits_other_seed_differs():
    runs = []
    for seed in (3, 3, 4):
        q = _two()
        run(ELBO(two_modes()), q, WhitenedAdam(samples=8), Budget(steps=40), hooks=[Reseed(10, 0.2)], seed=seed,
            progress=False)
        runs.append(q.get_params())
    for k in runs[0]:
        np.testing.assert_array_equal(runs[0][k], runs[1][k])
    assert not np.allclose(runs[0]["means"], runs[2]["means"])


@pytest.mark.parametrize("case", ["adam-reseed", "whitened-start-reference", "iblr-split"])
def test_resume_from_checkpoint_is_bit_identical_to_an_uninterrupted_run(tmp_path, case):
    def setup():
        t = two_bumps()
        q = GaussianMixture(np.array([[2.5, 0.3], [-2.5, 0.5], [0.0, 0.0]]),
                            chol=np.broadcast_to(np.eye(2), (3, 2, 2)).copy())
        if case == "adam-reseed":
            return t, q, Adam(samples=8), Budget(steps=60), [WeightFreeze(0.2), Reseed(10, 0.3)]
        if case == "whitened-start-reference":
            return t, q, WhitenedAdam(samples=8, rewhiten_every=0), Budget(steps=60), [TemperatureSchedule(anneal(3.0))]
        return t, q, IBLR(samples=4), Budget(evaluations=3000), [WeightFreeze(0.2), Split((0.3, 0.6))]

    t, q_full, rule, budget, hooks = setup()
    full = run(ELBO(t), q_full, rule, budget, hooks=hooks, seed=5, progress=False)
    ck = tmp_path / "ck.npz"
    t, q_a, rule, budget, hooks = setup()
    budget.seconds = 1e-9                                        # stops after its first step, checkpoint written
    part = run(ELBO(t), q_a, rule, budget, hooks=hooks, seed=5, progress=False, checkpoint=ck, signature={"a": 1})
    assert part.steps == 1 and part.status == "time budget" and "time budget" in part.stopped
    t, q_b, rule, budget, hooks = setup()
    rest = run(ELBO(t), q_b, rule, budget, hooks=hooks, seed=5, progress=False, checkpoint=ck, resume=True,
               signature={"a": 1})
    assert rest.steps == full.steps and rest.history["step"] == full.history["step"]
    assert q_b.n_components == q_full.n_components
    for k, v in q_full.get_params().items():
        np.testing.assert_array_equal(q_b.params[k], v)
    np.testing.assert_array_equal(rest.history["neg_elbo"], full.history["neg_elbo"])


def test_a_checkpoint_of_another_run_is_refused_naming_what_differs(tmp_path):
    ck = tmp_path / "ck.npz"
    run(ELBO(two_modes()), _two(), Adam(samples=4), Budget(steps=3), seed=0, progress=False, checkpoint=ck,
        signature={"problem": "p", "seed": 0, "components": 2})
    with pytest.raises(CheckpointError, match=r"seed: 0 in the checkpoint, 1 in this run"):
        run(ELBO(two_modes()), _two(), Adam(samples=4), Budget(steps=6), seed=1, progress=False, checkpoint=ck,
            resume=True, signature={"problem": "p", "seed": 1, "components": 2})
    with pytest.raises(CheckpointError, match="holds a gaussian model, this run fits a banana one"):
        run(ELBO(two_modes()), BananaMixture(np.zeros((2, 2))), Adam(samples=4), Budget(steps=6), progress=False,
            checkpoint=ck, resume=True, signature={"problem": "p", "seed": 0, "components": 2})


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage", "other-format"])
def test_a_damaged_checkpoint_is_refused_with_its_name(tmp_path, damage):
    ck = tmp_path / "ck.npz"
    run(ELBO(two_modes()), _two(), Adam(samples=4), Budget(steps=3), progress=False, checkpoint=ck)
    data = ck.read_bytes()
    if damage == "empty":
        ck.write_bytes(b"")
    elif damage == "truncated":
        ck.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        ck.write_bytes(b"not a checkpoint at all")
    else:
        np.savez(ck, format=np.array("something else"), signature=np.array("{}"), progress=np.zeros(5),
                 rng_state=np.array("{}"))
    with pytest.raises(FileFormatError, match=str(ck.name)):
        run(ELBO(two_modes()), _two(), Adam(samples=4), Budget(steps=6), progress=False, checkpoint=ck, resume=True)


def test_a_nan_in_the_target_stops_cleanly_keeps_the_last_good_model_and_numbers_steps_consistently(capsys):
    class Breaks:
        dim, exact_gradient, temperature = 2, True, 1.0
        calls = 0

        def __init__(self):
            self.t = two_modes()

        def log_prob(self, X):
            return self.t.log_prob(X)

        def log_prob_and_grad(self, X):
            Breaks.calls += 1
            lp, g = self.t.log_prob_and_grad(X)
            if Breaks.calls > 5:
                lp[3] = np.nan
            return lp, g
    q = _two()
    r = run(ELBO(Breaks()), q, Adam(samples=8), Budget(steps=20), progress=True, progress_every=0.0)
    assert r.steps == 5 and r.status == "non-finite"
    assert "stopped in step 6" in r.stopped and "the model after step 5 is kept" in r.stopped and "target" in r.stopped
    assert all(np.all(np.isfinite(v)) for v in q.params.values()) and len(r.history["neg_elbo"]) == 5
    err = capsys.readouterr().err
    assert "step      5/20" in err and "stopped in step 6" in err


def test_annealing_sets_the_temperature_and_the_loop_restores_it_however_it_ends():
    t = GaussianTarget([0.0, 0.0], np.eye(2))
    t.temperature = 1.0
    q = GaussianMixture(np.zeros((1, 2)))
    r = run(ELBO(t), q, Adam(samples=16), Budget(steps=100), hooks=[TemperatureSchedule(anneal(10.0, 1.0, 0.5))],
            progress=False)
    T = np.array(r.history["temperature"])
    assert T[0] == pytest.approx(10.0) and T[-1] == pytest.approx(1.0) and np.all(np.diff(T) <= 1e-12)
    assert abs(r.history["neg_elbo"][-1]) < 0.3                  # reported against the untempered target
    t.temperature = 2.5
    run(ELBO(t), q, Adam(samples=4), Budget(steps=3), hooks=[TemperatureSchedule(0.3)], progress=False)
    assert t.temperature == 2.5

    class Raises(GaussianTarget):
        def log_prob_and_grad(self, X):
            raise KeyboardInterrupt
    t2 = Raises([0.0, 0.0], np.eye(2))
    with pytest.raises(KeyboardInterrupt):
        run(ELBO(t2), q, Adam(samples=4), Budget(steps=3), hooks=[TemperatureSchedule(0.3)], progress=False)
    assert t2.temperature == 1.0


def test_the_step_size_schedule_is_one_cosine():
    assert cosine(0.0, 0.1) == pytest.approx(1.0) and cosine(1.0, 0.1) == pytest.approx(0.1)
    assert cosine(0.5, 0.1) == pytest.approx(0.55) and cosine(2.0, 0.1) == pytest.approx(0.1)
    r = run(ELBO(two_modes()), _two(), Adam(samples=4), Budget(steps=11), decay=0.2, progress=False)
    np.testing.assert_allclose(r.history["lr_scale"], [cosine(i / 11, 0.2) for i in range(11)])


def test_bad_loop_input_is_rejected():
    t = two_modes()
    q = GaussianMixture(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="steps"):
        Budget(steps=-1)
    with pytest.raises(ValueError, match="steps or evaluations"):
        Budget(seconds=3.0)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="time budget"):
            Budget(steps=3, seconds=bad)
    with pytest.raises(ValueError, match="samples"):
        Adam(samples=0)
    with pytest.raises(ValueError, match="dimension"):
        run(ELBO(GaussianTarget(np.zeros(3), np.eye(3))), q, Adam(), Budget(steps=1), progress=False)
    with pytest.raises(ValueError, match=r"unknown step-size key\(s\) \['mean'\]"):
        run(ELBO(t), q, Adam(lr={"mean": 0.1}), Budget(steps=1), progress=False)
    with pytest.raises(ValueError, match="iblr"):
        run(ELBO(t), BananaMixture(np.zeros((2, 2))), IBLR(), Budget(steps=1), progress=False)
    with pytest.raises(ValueError, match="decay"):
        run(ELBO(t), q, Adam(), Budget(steps=1), decay=0.0, progress=False)
