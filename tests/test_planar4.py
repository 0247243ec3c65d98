"""scripts/planar4.py: the quick mode end to end (CI), and one full-budget seed (slow)."""

import csv
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "planar4.py"


def _script():
    spec = importlib.util.spec_from_file_location("planar4_script", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _check_outputs(out, rows, budget):
    for name in ("results.csv", "results.json", "summary.md", "planar4.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    data = json.loads((out / "results.json").read_text())
    with open(out / "results.csv") as f:
        csv_rows = list(csv.DictReader(f))
    assert len(csv_rows) == len(data["seeds"]) == len(rows)
    goals = ["(7, 0)", "(-7, 0)", "(0, 7)", "(0, -7)"]
    for r in data["seeds"]:
        assert np.isfinite(r["neg_elbo"]) and 0 < r["stderr"] < 0.1
        assert r["evaluations"] <= budget
        assert r["evaluations"] == r["climb_evaluations"] + r["fit_evaluations"]
        assert r["final_evaluations"] >= 10000
        assert r["modes_total"] >= 4
        assert sum(r[f"mass {g}"] for g in goals) == pytest.approx(1.0)
        assert (out / f"model_seed{r['seed']}.npz").is_file()
        with open(out / f"history_seed{r['seed']}.csv") as f:
            hist = list(csv.DictReader(f))
        ev = [float(h["evaluations"]) for h in hist]
        assert ev[-1] <= budget and np.all(np.diff(ev) > 0)
    return data


def test_quick_mode(tmp_path):
    mod = _script()
    rows = mod.main(["--quick", "--out", str(tmp_path)])
    data = _check_outputs(tmp_path, rows, mod.QUICK["budget"])
    r = data["seeds"][0]
    # 300 k evaluations: −ELBO about 12.2 (plain Adam from random means: hundreds)
    assert r["neg_elbo"] < 13.0
    assert "planar4" in (tmp_path / "summary.md").read_text()


@pytest.mark.slow
def test_full_budget_one_seed_meets_target(tmp_path):
    mod = _script()
    rows = mod.main(["--seeds", "0", "--out", str(tmp_path)])
    data = _check_outputs(tmp_path, rows, 1_000_000)
    r = data["seeds"][0]
    assert r["neg_elbo"] <= 12.3
    assert r["modes_total"] >= 7
