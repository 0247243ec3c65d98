"""`pinvi ik`: queries from the command line and from files, solutions as .npz and .csv, every bad input a clear
message with exit code 2, unreachable queries reported."""

import csv

import numpy as np
import pytest

from pinvi.cli import main
from pinvi.files import read_npz
from pinvi.inference.seeding import seed_conditional, seed_mixture
from pinvi.problems import make_problem


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ik-models")
    pc = make_problem("panda7c")
    cond, _ = seed_conditional(pc, 8, seed=0)
    cond.save(folder / "panda7c.npz", metadata={"problem": "panda7c", "seed": 0})
    p = make_problem("panda7")
    q, _ = seed_mixture(p, 4, seed=0)
    q.save(folder / "panda7.npz", metadata={"problem": "panda7"})
    q.save(folder / "anonymous.npz")
    return folder, pc


def test_queries_on_the_command_line_written_as_npz(models, tmp_path, capsys):
    folder, pc = models
    out = tmp_path / "sol.npz"
    Y = [[0.5, 0.1, 0.4], [0.4, -0.2, 0.3]]
    assert main(["ik", str(folder / "panda7c.npz"), "--y", *map(str, Y[0]), "--y", *map(str, Y[1]),
                 "--solutions", "6", "--out", str(out)]) == 0
    d = read_npz(out)
    assert d["x"].shape == (2, 6, 7) and d["q"].shape == (2, 6, 7) and d["converged"].shape == (2, 6)
    np.testing.assert_allclose(d["y"], Y)
    assert str(d["problem"]) == "panda7c" and list(d["joint_names"])[0] == "panda_joint1"
    for m in range(2):                                               # the flags are the problem's own checks
        ok, _ = pc.success(d["x"][m], np.array(Y[m]))
        np.testing.assert_array_equal(ok, d["converged"][m])
    assert d["converged"].mean() >= 0.9
    assert np.all((d["x"] >= pc.robot.lower) & (d["x"] <= pc.robot.upper))
    assert "2 of 2 queries solved" in capsys.readouterr().err


def test_queries_from_a_csv_file_written_as_csv(models, tmp_path):
    folder, pc = models
    queries = tmp_path / "queries.csv"
    queries.write_text("x,y,z\n0.5,0.0,0.4\n0.45,0.2,0.5\n0.6,-0.1,0.3\n")
    out = tmp_path / "sol.csv"
    assert main(["ik", str(folder / "panda7c.npz"), "--targets", str(queries), "--solutions", "2", "--out",
                 str(out), "--quiet"]) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 6 and rows[0]["y_x"] == "0.5" and rows[5]["query"] == "2"
    x = np.array([[float(r[f"panda_joint{i}"]) for i in range(1, 8)] for r in rows])
    Y = np.array([[float(r[k]) for k in ("y_x", "y_y", "y_z")] for r in rows])
    ok, _ = pc.success(x, Y)
    np.testing.assert_array_equal(ok, [r["converged"] == "1" for r in rows])
    np.save(tmp_path / "q.npy", np.array([[0.5, 0.0, 0.4]]))
    assert main(["ik", str(folder / "panda7c.npz"), "--targets", str(tmp_path / "q.npy"), "--out",
                 str(tmp_path / "b.npz"), "--quiet"]) == 0


def test_an_unconditional_model_answers_its_problem(models, tmp_path):
    folder, _ = models
    out = tmp_path / "p.npz"
    assert main(["ik", str(folder / "panda7.npz"), "--solutions", "20", "--out", str(out), "--quiet"]) == 0
    d = read_npz(out)
    assert d["x"].shape == (1, 20, 7) and d["converged"].mean() >= 0.9
    assert main(["ik", str(folder / "anonymous.npz"), "--problem", "panda7", "--out", str(out), "--quiet"]) == 0


def test_unreachable_query_is_reported(models, tmp_path, capsys):
    folder, _ = models
    out = tmp_path / "u.npz"
    assert main(["ik", str(folder / "panda7c.npz"), "--y", "3", "0", "0.4", "--iters", "5", "--out", str(out)]) == 0
    d = read_npz(out)
    assert not d["converged"].any() and np.all(d["iterations"] == 5)
    err = capsys.readouterr().err
    assert "0 of 1 queries solved" in err and "no solution within 5 steps for queries [0]" in err


@pytest.mark.parametrize("argv, message", [
    (["--y", "0.5", "0.1"], "query 0 has 2 numbers; problem panda7c takes 3"),
    (["--y", "0.5", "nan", "0.4"], "non-finite"),
    (["--y", "a", "b", "c"], "--y must be numbers"),
    ([], "give the queries"),
    (["--y", "0.5", "0", "0.4", "--out", "sol.txt"], "--out must end in .npz or .csv"),
    (["--targets", "missing.csv"], "does not exist"),
    (["--y", "0.5", "0", "0.4", "--problem", "nope"], "unknown problem 'nope'"),
    (["--y", "0.5", "0", "0.4", "--problem", "talos34c"], "on 7 dimensions, problem talos34c has 34"),
    (["--y", "0.5", "0", "0.4", "--problem", "panda7"], "needs a mixture q(x)"),
])
def test_bad_input_exits_2_with_a_clear_message(models, tmp_path, monkeypatch, capsys, argv, message):
    folder, _ = models
    monkeypatch.chdir(tmp_path)
    assert main(["ik", str(folder / "panda7c.npz"), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_bad_files_exit_2(models, tmp_path, capsys):
    folder, _ = models
    (tmp_path / "empty.npz").write_bytes(b"")
    assert main(["ik", str(tmp_path / "empty.npz"), "--y", "0.5", "0", "0.4"]) == 2
    assert "is empty" in capsys.readouterr().err
    assert main(["ik", str(folder / "anonymous.npz")]) == 2
    assert "give --problem" in capsys.readouterr().err
    assert main(["ik", str(folder / "panda7.npz"), "--y", "0.5", "0", "0.4"]) == 2
    assert "no task parameter" in capsys.readouterr().err
    (tmp_path / "ragged.csv").write_text("0.5 0 0.4\n0.5 0\n")
    assert main(["ik", str(folder / "panda7c.npz"), "--targets", str(tmp_path / "ragged.csv")]) == 2
    assert "different lengths" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["ik", str(folder / "panda7c.npz"), "--iters", "-1"])
    assert exc.value.code == 2
