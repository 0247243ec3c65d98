"""The robot study scripts in --quick mode: output files, table rows, finite numbers, and each study's point.

scripts/ik_projection.py, nullspace.py, hierarchy.py, obstacles.py are run in-process (their `main(argv)`)
into temporary folders; every assertion reads the script's own outputs (CSV / markdown / PNG / npz).
"""

import csv
import importlib.util
import math
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"robot_script_{name}", SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(name, out, *extra):
    assert _load(name).main(["--quick", "--out", str(out), *extra]) == 0
    return out


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _files(folder, names):
    for n in names:
        p = folder / n
        assert p.exists() and p.stat().st_size > 0, n
    assert (folder / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _finite(row, keys):
    for k in keys:
        v = float(row[k])
        assert math.isfinite(v), (k, row[k])


# ------------------------------------------------------------------------------------------ ik_projection
@pytest.fixture(scope="module")
def ik(tmp_path_factory):
    return _run("ik_projection", tmp_path_factory.mktemp("ik") / "out")


def test_ik_projection_outputs(ik):
    _files(ik, ["table.csv", "table.md", "fits.csv", "figure.png", "model_ik_projection.npz"])
    rows = {r["points"]: r for r in _rows(ik / "table.csv")}
    assert set(rows) == {"ik_projection q: x", "ik_projection q: P₂(x)", "line2d q: x (reference)"}
    for r in rows.values():
        qs = [float(r[f"q{p}"]) for p in (5, 25, 50, 75, 95)]
        _finite(r, ["q5", "q50", "q95", "mean", "within_success_radius"])
        assert all(a <= b for a, b in zip(qs, qs[1:])) and qs[0] >= 0, qs
        assert int(r["n"]) >= 1000
    x, px = rows["ik_projection q: x"], rows["ik_projection q: P₂(x)"]
    # the point of the figure: q's samples are off the line, their two-step projections are on it
    assert float(px["q50"]) < float(x["q50"]) / 10
    assert float(px["q50"]) < 0.01 and float(px["within_success_radius"]) > 0.7
    fits = _rows(ik / "fits.csv")
    assert [f["problem"] for f in fits] == ["ik_projection", "line2d"]
    for f in fits:
        _finite(f, ["neg_elbo", "neg_elbo_stderr", "bc", "ovl", "seconds"])
        assert 0 < float(f["bc"]) <= 1 and int(f["evaluations"]) > int(f["init_evaluations"]) > 0
    md = (ik / "table.md").read_text()
    assert "P₂(x)" in md and "## Fits" in md


def test_ik_projection_same_seed_same_numbers(tmp_path):
    a = _run("ik_projection", tmp_path / "a", "--steps", "20", "--components", "3")
    b = _run("ik_projection", tmp_path / "b", "--steps", "20", "--components", "3")
    assert _rows(a / "table.csv") == _rows(b / "table.csv")
    c = _run("ik_projection", tmp_path / "c", "--steps", "20", "--components", "3", "--seed", "1")
    assert _rows(a / "table.csv") != _rows(c / "table.csv")


# ------------------------------------------------------------------------------------------ nullspace
def test_nullspace_quick(tmp_path):
    out = _run("nullspace", tmp_path / "ns")
    _files(out, ["table.csv", "table.md", "figure.png", "requirement.txt", "model_c.npz"])
    rows = _rows(out / "table.csv")
    assert len(rows) == 4
    for r in rows:
        _finite(r, ["left_error_median", "right_error_median", "neg_elbo", "neg_elbo_stderr", "seconds"])
    a, b, c, p = rows
    assert (a["targets"], b["priority"], c["priority"], p["arms"]) == ("compatible", "False", "True", "left")
    la, lb, lc, lp = (float(r["left_error_median"]) for r in rows)
    # the requirement: (c)'s primary error within 10 % of the primary-only fit's and below (b)'s
    assert lc <= 1.1 * lp, (lc, lp)
    assert lc < lb, (lc, lb)
    assert lc < 0.09                                 # σ = 0.05: an exact sample's median error is 0.059
    assert float(a["right_error_median"]) < 0.1      # compatible: both arms reach
    assert float(c["right_error_median"]) > float(b["right_error_median"])   # (c) gives way on the right arm
    assert (out / "requirement.txt").read_text().splitlines()[-1] == "met True"


# ------------------------------------------------------------------------------------------ hierarchy
def test_hierarchy_quick(tmp_path):
    out = _run("hierarchy", tmp_path / "h")
    _files(out, ["table.csv", "table.md", "figure.png", "model_selection.csv", "model_selection.md", "model_b.npz"])
    rows = _rows(out / "table.csv")
    assert len(rows) == 3 and rows[1]["case"].startswith("(b)")
    for r in rows:
        _finite(r, ["share_primary", "share_all", "neg_elbo", "neg_elbo_stderr", "log_z_is", "seconds"])
        assert 0 <= float(r["share_all"]) <= float(r["share_primary"]) <= 1
    a, b, w = rows
    assert float(a["share_primary"]) > 0.3 and float(b["share_primary"]) > 0.3
    assert float(a["share_gripper"]) > float(w["share_gripper"])      # the gripper expert does pull
    ms = _rows(out / "model_selection.csv")
    assert len(ms) == 5
    masses = [float(m["mass_elbo"]) for m in ms[:2]]
    assert all(0 <= m <= 1 for m in masses) and sum(masses) == pytest.approx(1.0)
    assert 0 <= float(ms[2]["share_all_of_fit"]) <= 1


# ------------------------------------------------------------------------------------------ obstacles
def test_obstacles_quick(tmp_path):
    out = _run("obstacles", tmp_path / "o")
    _files(out, ["table.csv", "table.md", "figure.png", "model_obstacle.npz"])
    rows = _rows(out / "table.csv")
    assert [r["case"] for r in rows] == ["without the obstacle expert (panda7)", "with the obstacle expert"]
    for r in rows:
        _finite(r, ["collision_free_mesh", "success_rate", "success_panda7", "neg_elbo", "mesh_distance_median"])
        assert 0 <= float(r["success_rate"]) <= float(r["success_panda7"]) <= 1
    free, obst = rows
    assert float(obst["collision_free_mesh"]) > 0.95
    assert float(obst["collision_free_mesh"]) > float(free["collision_free_mesh"]) + 0.1
    assert float(obst["success_rate"]) > 0.8 and float(obst["check_agreement"]) > 0.9


def test_front_door_study_runs_the_console_command_and_tabulates_its_figures(tmp_path):
    import json
    import importlib.util
    spec = importlib.util.spec_from_file_location("front_door", SCRIPTS / "front_door.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--quick", "--out", str(tmp_path)]) == 0
    m = json.loads((tmp_path / "talos34-T0.3-s0" / "metrics.json").read_text())
    table = (tmp_path / "table.md").read_text()
    assert f"success_rate {m['success_rate']:.4g}" in table and "| line2d | 0 |" in table
