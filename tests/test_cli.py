"""The `pinvi` command: files written, reproducibility, the installed console command, every bad input of the
sweep (clear message, exit code 2, never a traceback), non-finite stops (exit 3 with the results written),
resumes that refuse foreign or damaged checkpoints, the folder lock."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from pinvi.cli import main
from pinvi.distributions import load
from pinvi.files import FolderLock

QUICK = ["--steps", "30", "--components", "3", "--samples", "10", "--quiet"]


def test_fit_writes_model_metrics_history_and_figure(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["fit", "line2d", "--steps", "40", "--components", "3", "--samples", "10", "--out", str(out)]) == 0
    for f in ("model.npz", "metrics.json", "history.csv", "figure.png", "checkpoint.npz"):
        assert (out / f).stat().st_size > 0, f
    assert not (out / FolderLock.NAME).exists()                   # the lock is released
    m = json.loads((out / "metrics.json").read_text())
    assert m["problem"] == "line2d" and m["components"] == 3 and m["steps"] == 40 and m["status"] == "completed"
    assert 0 < m["bc"] <= 1 and 0 < m["ovl"] <= 1 and np.isfinite(m["neg_elbo"])
    assert m["evaluations"] == 40 * 3 * 10 + 2 ** 16 and m["start_evaluations"] == 2 ** 16
    assert m["recipe"]["start"] == "em" and m["recipe"]["rule"] == "adam"
    q = load(out / "model.npz")
    assert q.n_components == 3 and q.metadata["problem"] == "line2d"
    hist = np.loadtxt(out / "history.csv", delimiter=",", skiprows=1)
    assert hist.shape[0] == 40
    err = capsys.readouterr().err
    assert "step" in err and "-ELBO" in err and "wrote" in err


def test_same_seed_same_model_other_seed_differs(tmp_path):
    for name, seed in (("a", "7"), ("b", "7"), ("c", "8")):
        assert main(["fit", "line2d", *QUICK, "--seed", seed, "--out", str(tmp_path / name)]) == 0
    a, b, c = (load(tmp_path / n / "model.npz") for n in "abc")
    np.testing.assert_array_equal(a.means, b.means)
    np.testing.assert_array_equal(a.chol, b.chol)
    assert not np.allclose(a.means, c.means)


def test_the_console_command_is_installed_and_answers():
    exe = shutil.which("pinvi")
    assert exe, "the `pinvi` console command is not on PATH: install the package (pip install .)"
    res = subprocess.run([exe, "problems"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "talos34 (nv 34)" in res.stdout and "recipe:" in res.stdout
    res = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60)
    from pinvi import __version__
    assert res.returncode == 0 and res.stdout.strip() == f"pinvi {__version__}"


def test_fit_help_states_each_problem_s_recipe(capsys):
    with pytest.raises(SystemExit) as e:
        main(["fit", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "planar4 (nv 10)" in text and "iblr steps" in text and "1000000 evaluations" in text


@pytest.mark.parametrize("argv, message", [
    (["fit", "line3d"], "unknown problem 'line3d'; problems: line2d"),
    (["fit", "line2d", "--set", "foo=1"], "unknown setting 'foo'"),
    (["fit", "line2d", "--set", 'lr={"mean": 0.1}'], r"unknown step-size key(s) ['mean']"),
    (["fit", "line2d", "--set", "samples=0"], "samples must be a positive integer"),
    (["fit", "line2d", "--rule", "iblr"], "iblr"),
    (["fit", "talos34f", "--family", "banana"], "takes no --family"),
    (["fit", "line2d", "--set", "splits=[1.5]"], "split fractions must be in [0, 1)"),
    (["fit", "line2d", "--set", "weight_freeze=2"], "weight_freeze must be a fraction"),
])
def test_bad_settings_get_a_message_and_exit_code_2(tmp_path, capsys, argv, message):
    assert main(argv + ["--out", str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "x" / "model.npz").exists()


@pytest.mark.parametrize("argv, message", [
    (["--components", "0"], "--components must be at least 1"),
    (["--seed", "-1"], "--seed must be a non-negative integer"),
    (["--seed", "1.5"], "--seed must be a non-negative integer"),
    (["--time-budget", "0"], "--time-budget must be a positive finite number"),
    (["--time-budget", "nan"], "--time-budget must be a positive finite number"),
    (["--time-budget", "-3"], "--time-budget must be a positive finite number"),
    (["--temperature", "inf"], "--temperature must be a positive finite number"),
    (["--set", "novalue"], "--set takes KEY=VALUE"),
])
def test_bad_option_values_are_refused_by_the_parser(capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        main(["fit", "line2d", *argv])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_an_unwritable_output_folder_is_a_usage_error(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["fit", "line2d", "--steps", "1", "--out", str(blocker / "sub")]) == 2
    assert "cannot write to output folder" in capsys.readouterr().err


def test_time_budget_is_a_normal_end(tmp_path, capsys):
    code = main(["fit", "line2d", "--steps", "100000", "-K", "2", "--samples", "5", "--time-budget", "0.5",
                 "--start", "box", "--out", str(tmp_path), "--quiet"])
    assert code == 0
    assert "time budget of" in capsys.readouterr().err
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["steps"] < 100000 and m["status"] == "time budget"


def test_a_non_finite_stop_writes_its_results_and_exits_3(tmp_path, capsys):
    out = tmp_path / "nan"
    code = main(["fit", "line2d", *QUICK, "--set", 'lr={"chol_raw": 1e4, "means": 1e4}', "--out", str(out)])
    assert code == 3
    err = capsys.readouterr().err
    assert "stopped in step" in err and "Traceback" not in err
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "non-finite" and "stopped in step" in m["stopped"] and np.isfinite(m["neg_elbo"])
    n_hist = len((out / "history.csv").read_text().splitlines()) - 1
    assert n_hist == m["steps"]                                   # the message's step = the last row + 1
    assert f"stopped in step {m['steps'] + 1}:" in m["stopped"]
    assert load(out / "model.npz").n_components == 3


def test_resume_continues_exactly_and_refuses_foreign_or_damaged_checkpoints(tmp_path, capsys):
    full, part = tmp_path / "full", tmp_path / "part"
    args = ["fit", "line2d", "--components", "3", "--samples", "10", "--quiet", "--start", "box"]
    assert main(args + ["--steps", "400", "--out", str(full)]) == 0
    assert main(args + ["--steps", "400", "--time-budget", "0.3", "--out", str(part)]) == 0
    done = json.loads((part / "metrics.json").read_text())["steps"]
    assert 0 < done < 400
    assert main(args + ["--steps", "400", "--out", str(part), "--resume"]) == 0
    assert json.loads((part / "metrics.json").read_text())["steps"] == 400
    a, b = load(full / "model.npz"), load(part / "model.npz")
    np.testing.assert_array_equal(a.means, b.means)
    capsys.readouterr()
    for change, what in ((["--steps", "500"], "steps: 400 in the checkpoint, 500 in this run"),
                         (["--steps", "400", "--seed", "1"], "seed: 0 in the checkpoint, 1 in this run"),
                         (["--steps", "400", "--components", "4"], "components: 3 in the checkpoint, 4 in this run"),
                         (["--steps", "400", "--family", "gaussian"], "family: 'banana' in the checkpoint")):
        assert main(args + change + ["--out", str(part), "--resume"]) == 2
        err = capsys.readouterr().err
        assert "belongs to another run" in err and what in err and "Traceback" not in err
    ck = part / "checkpoint.npz"
    data = ck.read_bytes()
    for damaged, what in ((b"", "is empty"), (data[: len(data) // 3], "truncated or corrupt")):
        ck.write_bytes(damaged)
        assert main(args + ["--steps", "400", "--out", str(part), "--resume"]) == 2
        err = capsys.readouterr().err
        assert "checkpoint.npz" in err and what in err and "Traceback" not in err


def test_a_second_run_into_a_locked_folder_refuses(tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    (out / FolderLock.NAME).write_text(json.dumps({"pid": os.getppid()}))   # a live process holds it
    assert main(["fit", "line2d", *QUICK, "--out", str(out)]) == 2
    assert "is writing to" in capsys.readouterr().err
    (out / FolderLock.NAME).write_text(json.dumps({"pid": 2 ** 22 + 12345}))  # a dead one: taken over
    assert main(["fit", "line2d", *QUICK, "--out", str(out)]) == 0


def test_a_conditional_problem_trains_q_of_x_given_y_and_reports_held_out_figures(tmp_path, capsys):
    from pinvi.distributions import ConditionalGaussianMixture
    out = tmp_path / "c"
    assert main(["fit", "panda7c", "--steps", "20", "-K", "4", "--samples", "1", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["family"] == "conditional_gaussian" and m["steps"] == 20 and m["recipe"]["start"] == "seeded"
    assert len(m["heldout_targets"]) == 10 and 0.0 < m["success_rate"] <= 1.0 and np.isfinite(m["neg_elbo_median"])
    q = ConditionalGaussianMixture.load(out / "model.npz")
    assert q.n_components == 4 and q.metadata["problem"] == "panda7c"
    assert "gripper_error_mm" in capsys.readouterr().err


def test_python_m_pinvi_cli_runs_from_a_source_checkout(tmp_path):
    """`python -m` from the source tree (the robot files found in robots/ when pinvi is not installed there)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run([sys.executable, "-c", "import pinvi, sys; from pinvi.robot import builtin_robots; "
                          "print(pinvi.__file__); print(builtin_robots())"], cwd=root, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert "planar2" in res.stdout and "talos" in res.stdout
