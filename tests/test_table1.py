"""scripts/table1.py --quick: files, CSV rows, metric ranges, the paper's figures in the table, determinism."""

import csv
import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "table1.py"


def _load():
    spec = importlib.util.spec_from_file_location("table1", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("table1") / "tmp"
    assert _load().main(["--quick", "--out", str(out)]) == 0
    return out


def _rows(folder):
    with open(folder / "fits.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_quick_writes_csv_table_figure_and_models(quick):
    for name in ("fits.csv", "table.md", "figure.png"):
        assert (quick / name).stat().st_size > 0, name
    rows = _rows(quick)
    assert sorted((r["family"], int(r["components"]), int(r["seed"])) for r in rows) == \
        [("banana", 1, 0), ("banana", 5, 0), ("gaussian", 1, 0), ("gaussian", 5, 0)]
    for r in rows:
        assert 0 < float(r["bc"]) <= 1 and 0 < float(r["ovl"]) <= 1
        assert float(r["paper_d"]) == pytest.approx(2 * (1 - float(r["bc"])), abs=1e-5)
        assert float(r["neg_elbo_stderr"]) > 0 and int(r["steps"]) == 150
        # the initialisation's evaluations are counted: 2^16 Sobol points, then K · S per step
        assert int(r["evaluations"]) == 2 ** 16 + 150 * int(r["components"]) * 50
        assert float(r["seconds"]) < 30 and r["stopped"] == ""
        assert (quick / "models" / f"{r['family']}_K{r['components']}_seed0.npz").exists()
    cell = {(r["family"], int(r["components"])): r for r in rows}
    assert float(cell["banana", 5]["bc"]) > 0.9 and float(cell["banana", 5]["ovl"]) > 0.7
    assert float(cell["gaussian", 5]["bc"]) > 0.72 and float(cell["banana", 1]["bc"]) > 0.45


def test_table_shows_the_papers_figures(quick):
    md = (quick / "table.md").read_text()
    for figures in ("0.452 / 0.211 / 1.096", "0.313 / 0.110 / 1.374", "0.793 / 0.561 / 0.414",
                    "0.680 / 0.439 / 0.640"):
        assert figures in md
    assert "Cells beating the paper: 4 of 4" in md


def test_same_seed_same_numbers(quick, tmp_path):
    out = tmp_path / "again"
    assert _load().main(["--quick", "--out", str(out), "--components", "5", "--families", "banana",
                         "--figure-components", "5"]) == 0
    again = _rows(out)[0]
    first = next(r for r in _rows(quick) if r["family"] == "banana" and r["components"] == "5")
    for k in ("bc", "ovl", "neg_elbo", "evaluations"):
        assert again[k] == first[k]


@pytest.mark.slow
def test_full_study_k20_beats_the_paper(tmp_path):
    out = tmp_path / "k20"
    assert _load().main(["--components", "20", "--seeds", "0", "--out", str(out)]) == 0
    md = (out / "table.md").read_text()
    assert "Cells beating the paper: 2 of 2 (all)." in md
    assert all(float(r["seconds"]) < 60 for r in _rows(out))


def test_weighted_em_recovers_a_two_component_mixture():
    import numpy as np

    from pinvi.inference.starts import weighted_em
    rng = np.random.default_rng(0)
    X = np.r_[rng.normal([-2.0, 0.0], 0.3, (3000, 2)), rng.normal([2.0, 1.0], 0.5, (1000, 2))]
    w = np.r_[np.full(3000, 1.0), np.full(1000, 3.0)]          # weights make the two halves equal
    pi, mu, C = weighted_em(X, w, 2, seed=0)
    order = np.argsort(mu[:, 0])
    np.testing.assert_allclose(pi[order], [0.5, 0.5], atol=0.02)
    np.testing.assert_allclose(mu[order], [[-2.0, 0.0], [2.0, 1.0]], atol=0.05)
    np.testing.assert_allclose(C[order[1]], 0.25 * np.eye(2), atol=0.05)


def test_the_em_start_counts_its_evaluations_and_unknown_starts_are_refused():
    from pinvi import solve
    from pinvi.inference.recipes import EMStart
    from pinvi.problems import make_problem
    p = make_problem("line2d")
    q, evals = EMStart(n_points=2 ** 12).build(p, 3, "banana", seed=1)
    assert evals == 2 ** 12 and q.family == "banana" and q.n_components == 3
    with pytest.raises(ValueError, match="unknown start 'kmeans'"):
        solve(p, start="kmeans")
