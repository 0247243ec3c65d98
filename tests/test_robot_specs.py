"""Problems from spec files (pinvi.problems.spec): the shipped G1 and UR5 specs build their experts, every
gradient matches central finite differences, they fit through `pinvi fit SPEC`, bad specs get messages naming the
file and the entry, `pinvi robots` lists the robots."""

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import assert_close_rel, central_jacobian
from pinvi.cli import main
from pinvi.distributions import load
from pinvi.problems.spec import builtin_spec_path, load_spec, problem_from_spec, resolve_problem, spec_problems
from pinvi.robot.kinematics import Kinematics
from pinvi.target import Target


@pytest.fixture(scope="module")
def g1():
    return load_spec(builtin_spec_path("g1"))


@pytest.fixture(scope="module")
def ur5():
    return load_spec(builtin_spec_path("ur5"))


def _points(problem, n, scale, seed):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, problem.dim)) * scale
    return X


def _check_gradients(target, X, what):
    _, G = target.log_prob_and_grad(X)
    for n, x in enumerate(X):
        fd = central_jacobian(lambda z: target.log_prob(z[None])[0], x)
        assert_close_rel(G[n], fd, rtol=1e-6, atol=1e-8, what=f"{what} point {n}")


def test_the_specs_build_the_documented_experts(g1, ur5):
    assert spec_problems().keys() >= {"g1", "ur5"}
    assert g1.dim == 35 and g1.robot.free_flyer and ur5.dim == 6
    assert [t.name for t in g1.target.terms] == ["left_sole", "right_sole", "left_sole_rot", "right_sole_rot",
                                                  "balance", "left_hand", "self_collision", "joint_limits"]
    # the soles' targets are where the soles are at the reference posture (on the ground), which passes them
    ok, per = g1.success(np.zeros((1, g1.dim)))
    assert per["left_sole"][0] and per["right_sole"][0] and per["balance"][0] and per["self_collision"][0]
    assert not per["left_hand"][0]
    u = g1.target.evaluate_terms(np.zeros((1, g1.dim)), grad=False)["left_sole"][0][0]
    assert abs(u[2]) < 1e-3
    # the self-collision pairs come without an SRDF: the robot's filter dropped adjacent and touching pairs
    d = next(t for t in g1.target.terms if t.name == "self_collision").transformation
    assert g1.robot.srdf is None and d.dropped_pairs["adjacent"] and d.n_pairs > 500
    assert [t.name for t in ur5.target.terms] == ["tool", "tool_down", "self_collision", "joint_limits"]
    assert ur5.recipe is None                                     # "auto": the automatic recipe


def test_g1_gradients_match_finite_differences(g1):
    X = _points(g1, 4, 0.05, 0)
    _check_gradients(g1.target, X, "g1")


def test_g1_self_collision_gradient_where_pairs_are_within_the_margin(g1):
    """The self-collision expert alone, at postures where some pair is closer than its 5 cm margin."""
    term = next(t for t in g1.target.terms if t.name == "self_collision")
    target = Target(g1.robot, [term])
    X = _points(g1, 60, 0.4, 1)
    kin = Kinematics(g1.robot, X, needs=term.transformation.needs(g1.robot))
    d = term.transformation.value(kin)[:, 0]
    close = X[(d < 0.04) & (d > -0.01)][:4]
    assert len(close) >= 2, d
    _check_gradients(target, close, "g1 self-collision")


def test_ur5_gradients_match_finite_differences(ur5):
    X = _points(ur5, 5, 1.0, 2)
    _check_gradients(ur5.target, X, "ur5")


def _quick_copy(name, tmp_path, samples):
    spec = json.loads(builtin_spec_path(name).read_text())
    spec["evaluation_samples"] = samples
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(spec))
    return path


@pytest.mark.parametrize("name, steps, samples", [("ur5", 30, 2000), ("g1", 8, 300)])
def test_the_specs_fit_through_pinvi_fit(tmp_path, capsys, name, steps, samples):
    spec = _quick_copy(name, tmp_path, samples)
    out = tmp_path / "out"
    assert main(["fit", str(spec), "--steps", str(steps), "-K", "4", "--quiet", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["steps"] == steps and m["status"] == "completed" and m["recipe"]["start"] == "seeded"
    assert m["n_eval"] == samples and np.isfinite(m["neg_elbo"]) and 0 < m["success_rate"] <= 1
    q = load(out / "model.npz")
    assert q.n_components == 4 and q.metadata["problem"] == str(spec.resolve())
    assert resolve_problem(q.metadata["problem"]).dim == q.dim        # `pinvi show` finds the problem again
    assert f"pinvi fit {name}: done" in capsys.readouterr().err


def test_a_spec_recipe_overrides_the_automatic_one(tmp_path):
    spec = json.loads(builtin_spec_path("ur5").read_text())
    spec["recipe"] = {"components": 3, "steps": 7, "lr": {"means": 0.02}}
    p = problem_from_spec(spec, name="ur5b")
    assert p.recipe.components == 3 and p.recipe.steps == 7 and p.recipe.rule.lr["means"] == 0.02


@pytest.mark.parametrize("change, message", [
    ({"experts": [{"type": "positon", "frame": "tool0"}]}, "experts[0]: type must be one of position"),
    ({"experts": [{"type": "position", "frame": "tool9", "target": [0, 0, 0], "std": 0.1}]}, "no frame 'tool9'"),
    ({"experts": [{"type": "position", "frame": "tool0", "target": [0, 0], "std": 0.1}]}, "target must be 3"),
    ({"experts": [{"type": "position", "frame": "tool0", "target": [0, 0, 0], "std": -1}]}, "std must be a positive"),
    ({"experts": [{"type": "joint_limits", "sdt": 0.1}]}, "unknown key(s) ['sdt']"),
    ({"recipe": {"stpes": 3}}, "unknown setting 'stpes'"),
    ({"urdf": "erd:nothing.urdf"}, "robot file not found"),
    ({"colour": 1}, "unknown spec key(s) ['colour']"),
])
def test_bad_specs_get_a_message_naming_the_file_and_exit_code_2(tmp_path, capsys, change, message):
    spec = json.loads(builtin_spec_path("ur5").read_text())
    spec.update(change)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(spec))
    assert main(["fit", str(path), "--steps", "2", "--quiet", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err and str(path) in err and "Traceback" not in err


def test_a_missing_or_broken_spec_file(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "none.json"), "--quiet"]) == 2
    assert "spec file not found" in capsys.readouterr().err
    (tmp_path / "broken.json").write_text("{ nope")
    assert main(["fit", str(tmp_path / "broken.json"), "--quiet"]) == 2
    assert "is not a valid spec file" in capsys.readouterr().err


def test_pinvi_robots_lists_the_builtin_robots():
    res = subprocess.run([sys.executable, "-m", "pinvi.cli", "robots"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    lines = {line.split()[0]: line for line in res.stdout.splitlines() if line.strip()}
    assert {"panda", "talos", "g1", "ur5", "planar2"} <= set(lines)
    assert "nv 35, free-flyer" in lines["g1"] and "pinvi fit g1" in lines["g1"] and "nv 7" in lines["panda"]
    assert "pinvi fit" not in lines["panda"]
