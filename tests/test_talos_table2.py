"""scripts/talos.py and scripts/table2.py in --quick mode: files, rows, finite numbers, success and BC bounds,
determinism; plus the skeleton renderer."""

import csv
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def talos_quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("talos") / "q"
    assert _load("talos").main(["--quick", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def table2_quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("table2") / "q"
    assert _load("table2").main(["--quick", "--out", str(out)]) == 0
    return out


# ------------------------------------------------------------------------------------------------ talos
def test_talos_quick_outputs(talos_quick):
    for name in ("runs.csv", "table.md", "figure.png", "models/vi_T0.3_seed0.npz"):
        assert (talos_quick / name).stat().st_size > 0, name
    rows = _rows(talos_quick / "runs.csv")
    assert [r["method"] for r in rows] == ["vi-T0.3", "hmc-4", "hmc-50", "hmc-seeded"]
    for r in rows:
        for k in ("success", "spread", "spread_right_arm", "expected_log_p", "seconds"):
            assert math.isfinite(float(r[k])), (r["method"], k)
        assert 0 <= float(r["success"]) <= 1 and int(r["evaluations"]) > 0 and int(r["steps"]) > 0
    vi = rows[0]
    assert math.isfinite(float(vi["neg_elbo"])) and float(vi["neg_elbo_stderr"]) > 0
    assert int(vi["components"]) == 10 and int(vi["steps"]) == 40
    # the quick VI (K = 10, 40 steps at T = 0.3) reliably reaches ≥ 0.85 success (seen: 0.94) and a wide spread,
    # wider than HMC's from half_sitting in the same few iterations
    assert float(vi["success"]) >= 0.85
    assert float(vi["spread"]) >= 0.55 and float(vi["spread"]) > float(rows[1]["spread"])
    # evaluations: the recipe's seeding (2K starts × 11 evaluations) + 40 steps × K × S
    assert int(vi["evaluations"]) == 20 * 11 + 40 * 10 * 10
    # the table holds the measured figures of the runs (medians over one seed = the run's own)
    text = (talos_quick / "table.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| 0.3 | vi-T0.3 |"))
    assert f"{float(vi['success']):.3f}" in row and f"{float(vi['spread']):.3f}" in row
    assert "whitened steps" in text                             # the recipe as run is stated


def test_talos_vi_is_deterministic(tmp_path):
    talos = _load("talos")
    out = []
    for i in range(2):
        d = tmp_path / f"r{i}"
        assert talos.main(["--quick", "--methods", "vi", "--out", str(d)]) == 0
        out.append(_rows(d / "runs.csv")[0])
    for k in ("success", "spread", "neg_elbo", "entropy", "evaluations"):
        assert out[0][k] == out[1][k], k


def test_skeleton_segments_follow_the_kinematic_tree():
    from pinvi.problems import make_problem

    from pinvi.figures import skeleton_segments

    p = make_problem("panda7")
    segs = skeleton_segments(p.robot, p.robot.to_q(np.zeros((2, 7))), ("panda_hand_tcp",))
    assert segs.shape == (2, 8, 2, 3)                      # 7 joints (first from the origin) + the TCP
    np.testing.assert_allclose(segs[:, 0, 0], 0.0)
    np.testing.assert_allclose(segs[:, 1:, 0], segs[:, :-1, 1], atol=1e-12)   # a chain: each starts where
    tcp = p.target.evaluate_terms(np.zeros((1, 7)), grad=False)["gripper"][0][0]   # the last one ended
    np.testing.assert_allclose(segs[0, -1, 1], tcp, atol=1e-12)


def test_talos_rejects_bad_arguments(tmp_path):
    assert _load("talos").main(["--quick", "--components", "0", "--out", str(tmp_path)]) == 2


# ------------------------------------------------------------------------------------------------ table2
def test_table2_quick_outputs(table2_quick):
    for name in ("fits.csv", "table.md", "figure.png", "models/gaussian_K10_seed0.npz"):
        assert (table2_quick / name).stat().st_size > 0, name
    rows = _rows(table2_quick / "fits.csv")
    assert sorted((r["family"], int(r["components"])) for r in rows) == \
        [("banana", 1), ("banana", 10), ("gaussian", 1), ("gaussian", 10)]
    for r in rows:
        bc = float(r["bc"])
        assert 0 < bc < 1 and float(r["bc_std"]) >= 0
        assert float(r["paper_d"]) == pytest.approx(2 * (1 - bc), abs=1e-5)
        assert math.isfinite(float(r["neg_elbo"])) and float(r["success"]) > 0.8
        assert all(float(r[f"spread_joint{i}"]) > 0 for i in range(1, 8))
        assert int(r["evaluations"]) > int(r["init_evaluations"]) > 0   # the seeding's evaluations are counted
    by = {(r["family"], int(r["components"])): r for r in rows}
    # single components beat the paper's K = 1 cells (0.091 / 0.085) even in quick mode (seen 0.135 / 0.118)
    assert float(by[("banana", 1)]["bc"]) > 0.091 and float(by[("gaussian", 1)]["bc"]) > 0.085
    assert float(by[("gaussian", 10)]["bc"]) > float(by[("gaussian", 1)]["bc"])
    # the wrist (joint 7) stays wide in the single Gaussian: wider than every other joint
    g1 = [float(by[("gaussian", 1)][f"spread_joint{i}"]) for i in range(1, 8)]
    assert g1[6] == max(g1)
    text = (table2_quick / "table.md").read_text()
    assert "0.091" in text and "0.225" in text and "joint7" in text and "Cells beating the paper" in text


def test_table2_cache_gives_identical_numbers():
    from pinvi.evaluation.metrics import defensive_is
    from pinvi.distributions import GaussianMixture
    from pinvi.problems import make_problem

    t2 = _load("table2")
    p = make_problem("panda7")
    q = GaussianMixture(np.zeros((1, 7)) + 0.1, chol=np.eye(7)[None] * 0.5)
    cached = t2.CachedLogTarget(p.target)
    a = defensive_is(cached, q, p.lower, p.upper, n=4096, seed=3, chunk=1024)
    cached.store = False
    b = defensive_is(cached, q, p.lower, p.upper, n=4096, seed=3, chunk=1024)
    c = defensive_is(p.target, q, p.lower, p.upper, n=4096, seed=3, chunk=1024)
    assert cached.hits >= 2048 and a["bc"] == b["bc"] == c["bc"]
