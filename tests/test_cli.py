import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from pinvi.cli import main
from pinvi.distributions import load


def test_fit_writes_model_metrics_history_and_figure(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["fit", "line2d", "--steps", "40", "--components", "3", "--samples", "10", "--out", str(out)])
    assert code == 0
    for f in ("model.npz", "metrics.json", "history.csv", "figure.png"):
        assert (out / f).stat().st_size > 0, f
    m = json.loads((out / "metrics.json").read_text())
    assert m["problem"] == "line2d" and m["components"] == 3 and m["steps"] == 40
    assert 0 < m["bc"] <= 1 and 0 < m["ovl"] <= 1 and np.isfinite(m["neg_elbo"])
    assert m["evaluations"] == 40 * 3 * 10 + (2**16 if m["init"] == "em" else 0)
    q = load(out / "model.npz")
    assert q.n_components == 3 and q.metadata["problem"] == "line2d"
    hist = np.loadtxt(out / "history.csv", delimiter=",", skiprows=1)
    assert hist.shape[0] == 40
    err = capsys.readouterr().err
    assert "step" in err and "-ELBO" in err and "wrote" in err


def test_same_seed_same_model(tmp_path):
    for name in ("a", "b"):
        assert main(["fit", "line2d", "--steps", "15", "-K", "2", "--samples", "5", "--seed", "7",
                     "--out", str(tmp_path / name), "--quiet"]) == 0
    a, b = load(tmp_path / "a" / "model.npz"), load(tmp_path / "b" / "model.npz")
    np.testing.assert_array_equal(a.means, b.means)


def test_bad_arguments_get_a_message_and_exit_code_2(tmp_path, capsys):
    assert main(["fit", "line3d", "--out", str(tmp_path)]) == 2
    assert "unknown problem 'line3d'; problems: line2d" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["fit", "line2d", "--components", "0"])
    assert e.value.code == 2
    assert "--components must be at least 1" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["fit", "line2d", "--steps", "1", "--out", str(blocker / "sub")]) == 2
    assert "cannot write to output folder" in capsys.readouterr().err


def test_console_command_is_installed():
    exe = shutil.which("pinvi")
    cmd = [exe] if exe else [sys.executable, "-m", "pinvi.cli"]
    res = subprocess.run(cmd + ["problems"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "talos34" in res.stdout.split()


def test_time_budget_is_a_normal_end(tmp_path, capsys):
    code = main(["fit", "line2d", "--steps", "100000", "-K", "2", "--samples", "5", "--time-budget", "0.5",
                 "--init", "box", "--out", str(tmp_path), "--quiet"])
    assert code == 0
    assert "time budget of 0.5 s reached" in capsys.readouterr().err
    assert json.loads((tmp_path / "metrics.json").read_text())["steps"] < 100000


def test_fit_a_conditional_problem_writes_a_conditional_model_and_held_out_figures(tmp_path, capsys):
    from pinvi.distributions.conditional import ConditionalGaussianMixture
    out = tmp_path / "c"
    assert main(["fit", "panda7c", "--steps", "20", "-K", "4", "--samples", "1", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["family"] == "conditional_gaussian" and m["steps"] == 20 and m["init"] == "seeded"
    h = m["heldout"]
    assert len(h["targets"]) == 10 and 0.0 < h["success"] <= 1.0 and np.isfinite(h["neg_elbo_median"])
    q = ConditionalGaussianMixture.load(out / "model.npz")
    assert q.n_components == 4 and q.metadata["problem"] == "panda7c"
    assert "held-out targets success" in capsys.readouterr().err
    assert main(["fit", "panda7c", "--family", "banana", "--out", str(out)]) == 2
    assert "conditional problems take neither" in capsys.readouterr().err


def test_problems_lists_the_conditional_problems(capsys):
    assert main(["problems"]) == 0
    assert "talos34f (conditional)" in capsys.readouterr().out
