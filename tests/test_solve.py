"""`pinvi.solve` and the recipes: a problem's recipe with overrides, automatic recipes for targets of one's own, the
checks before anything is computed, reproducibility, objectives nobody meets."""

import numpy as np
import pytest
from analytic import two_bumps

import pinvi
from pinvi import solve
from pinvi.experts import Gaussian, SoftBox
from pinvi.inference.recipes import EMStart, Recipe, SeededStart, auto_recipe
from pinvi.inference.rules import Adam, WhitenedAdam
from pinvi.inference.solver import plan
from pinvi.problems import make_problem
from pinvi.robot import load_robot
from pinvi.target import Target, Term
from pinvi.transformations.frames import FramePosition
from pinvi.transformations.joints import JointCoordinates


def test_the_top_level_names_and_the_version():
    assert pinvi.solve is solve and pinvi.make_problem is make_problem
    assert isinstance(pinvi.__version__, str) and pinvi.__version__.count(".") == 2
    with pytest.raises(AttributeError):
        pinvi.fit


def test_solve_runs_the_problem_s_recipe_and_reports_its_figures():
    p = make_problem("line2d")
    r = solve(p, steps=60, progress=False)
    assert r.settings["recipe"]["start"] == "em" and r.settings["recipe"]["rule"] == "adam"
    assert r.model.family == "banana" and r.model.n_components == 20 and r.steps == 60
    assert r.evaluations == 2 ** 16 + 60 * 20 * 100 and r.start_evaluations == 2 ** 16
    m = r.metrics
    assert m["bc"] > 0.99 and m["ovl"] > 0.9 and m["success_rate"] > 0.95 and m["unmet"] == []
    assert np.isfinite(m["neg_elbo"]) and m["n_eval"] == 10000


def test_every_recipe_setting_can_be_overridden_and_unknown_ones_are_named():
    p = make_problem("panda7")
    r = plan(p, components=3, family="banana", steps=7, samples=2, lr={"means": 0.01}, temperature=0.5,
             start="box", rule="whitened", weight_freeze=0.5)
    assert (r.components, r.family, r.steps, r.temperature, r.weight_freeze) == (3, "banana", 7, 0.5, 0.5)
    assert isinstance(r.rule, WhitenedAdam) and r.rule.samples == 2 and r.rule.lr == {"means": 0.01}
    assert r.start.name == "box" and r.evaluations is None
    assert plan(p, components=100).steps == 1000 and plan(p, components=100).rule.samples == 20   # sizes
    assert plan(p, components=1).rule.samples == 100 and plan(p, components=30).steps == 2000
    assert plan(p, budget=10 ** 6).evaluations == 10 ** 6 and plan(p, budget=10 ** 6).steps is None
    with pytest.raises(ValueError, match="unknown setting 'sample'.*samples"):
        plan(p, sample=3)
    with pytest.raises(ValueError, match=r"unknown step-size key\(s\) \['mu'\]"):
        plan(p, lr={"mu": 0.1})
    with pytest.raises(ValueError, match="unknown update rule 'sgd'"):
        plan(p, rule="sgd")
    with pytest.raises(ValueError, match="temperature"):
        plan(p, temperature=-1.0)
    with pytest.raises(ValueError, match="components"):
        plan(p, components=0)
    with pytest.raises(ValueError, match="seed"):
        solve(p, seed=-1)
    with pytest.raises(ValueError, match="needs an unconditional full-covariance Gaussian"):
        plan(make_problem("panda7c"), rule="iblr")


def test_same_seed_same_bits_and_the_target_temperature_is_left_as_it_was():
    p = make_problem("talos34")
    p.target.temperature = 1.0
    a = solve(p, components=4, steps=5, temperature=0.3, progress=False, evaluate=False)
    b = solve(p, components=4, steps=5, temperature=0.3, progress=False, evaluate=False)
    assert p.target.temperature == 1.0
    for k in a.model.params:
        np.testing.assert_array_equal(a.model.params[k], b.model.params[k])
    c = solve(p, components=4, steps=5, temperature=0.3, seed=1, progress=False, evaluate=False)
    assert not np.allclose(c.model.means, a.model.means)


def test_a_bare_analytic_target_gets_climbed_starts_and_natural_gradient_steps():
    t = two_bumps()
    r = auto_recipe(pinvi.inference.solver.TargetProblem(t))
    assert r.start.name == "climbed" and r.rule.name == "iblr"
    res = solve(t, components=8, budget=30000, starts=64, climb_steps=50, progress=False)
    assert res.evaluations <= 30000 and res.model.n_components == 32       # split twice
    assert res.metrics["neg_elbo"] == pytest.approx(-2.0, abs=0.05)         # log Z = 2


def test_a_low_dimensional_target_gets_an_em_start_and_a_robot_target_projected_seeding():
    panda = load_robot("panda")
    target = Target(panda, [Term(FramePosition("panda_hand_tcp"), Gaussian([0.5, 0.0, 0.4], std=0.05), name="grip"),
                            Term(JointCoordinates(), SoftBox(panda.lower, panda.upper, 0.05), name="limits")])
    r = solve(target, components=4, steps=30, progress=False)
    assert r.settings["recipe"]["start"] == "seeded" and r.settings["recipe"]["rule"] == "whitened"
    assert np.isfinite(r.metrics["neg_elbo"])
    planar = load_robot("planar2")
    t2 = Target(planar, [Term(FramePosition("ee", rows=[1]), Gaussian([1.2], std=0.05), name="y")])
    r2 = plan(pinvi.inference.solver.TargetProblem(t2, bounds=(-np.pi, np.pi)))
    assert isinstance(r2.start, EMStart) and r2.family == "banana"
    with pytest.raises(ValueError, match="bounds"):
        solve(make_problem("line2d"), bounds=(-1, 1))


def test_an_objective_no_sample_meets_is_flagged():
    from pinvi.problems import Problem, gaussian_check
    p7 = make_problem("panda7")
    far = np.array([3.0, 0.0, 0.4])                             # 3 m away: out of the Panda's reach
    terms = [Term(FramePosition("panda_hand_tcp"), Gaussian(far, std=0.05), name="gripper"), p7.target.terms[1]]
    p = Problem("panda7-far", p7.robot, Target(p7.robot, terms), p7.lower, p7.upper,
                {"gripper": gaussian_check(far, 0.05), "joint_limits": p7.checks["joint_limits"]},
                recipe=p7.recipe)
    r = solve(p, components=3, steps=20, progress=False)
    assert r.metrics["unmet"] == ["gripper"] and r.metrics["success_rate"] == 0.0
    from pinvi.commands.fit import _summary
    assert "WARNING: no sample meets gripper" in _summary(r.metrics)


def test_recipes_validate_their_settings():
    with pytest.raises(ValueError, match="budget"):
        Recipe(steps=None, evaluations=None)
    with pytest.raises(ValueError, match="split fractions"):
        Recipe(steps=3, splits=(1.2,))
    with pytest.raises(ValueError, match="rule must be"):
        Recipe(steps=3, rule="adam")
    r = Recipe(steps=3, rule=Adam(samples=4), start=SeededStart())
    assert "seeded start" in r.summary() and "adam steps" in r.summary()
    with pytest.raises(ValueError, match="unknown option"):
        r.start.replace(n_candidate=3)
