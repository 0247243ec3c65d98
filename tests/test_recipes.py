"""The front door cannot regress silently: every problem's recipe through `pinvi fit` (its defaults, a shortened
budget where the full one takes long), its figures read back from metrics.json and asserted. The old defaults
(a box start and plain Adam for every problem) fail these: talos34 success 0.51, planar4 −ELBO 60.8, hierarchy
−ELBO 7·10⁵."""

import json

import pytest

from pinvi.cli import main

CASES = {
    # name: (problem, extra arguments, {figure: (lower bound or None, upper bound or None)})
    "line2d": ("line2d", ["--steps", "150"], {"bc": (0.995, None), "ovl": (0.95, None)}),
    "planar4": ("planar4", ["--evaluations", "300000", "-K", "64", "--set", "starts=512", "--set", "climb_steps=100"],
                {"neg_elbo": (None, 13.0), "modes_total": (6, None)}),
    "talos34-T0.3": ("talos34", ["--temperature", "0.3"], {"success_rate": (0.95, None), "spread": (0.60, None)}),
    # the full T = 1 recipe (about 45 s here): the acceptance figures of the one-solver issue
    "talos34": ("talos34", [], {"neg_elbo": (None, -30.0), "success_rate": (0.80, None), "spread": (0.55, None)}),
    "panda7": ("panda7", ["--steps", "300"], {"success_rate": (0.9, None), "bc": (0.225, None)}),
    "bimanual5": ("bimanual5", ["--steps", "300"], {"success_rate": (0.85, None)}),
    "ik_projection": ("ik_projection", ["--steps", "300"], {"success_rate": (0.9, None)}),
    "hierarchy": ("hierarchy", ["--steps", "100"], {"share_primary": (0.85, None), "neg_elbo": (None, -80.0)}),
    "obstacles": ("obstacles", ["--steps", "200"], {"success_rate": (0.9, None)}),
    "panda7c": ("panda7c", ["--steps", "150"], {"success_rate": (0.5, None)}),
    "talos34c": ("talos34c", ["--steps", "150"], {"success_rate": (0.6, None)}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_each_problem_s_recipe_through_pinvi_fit_reaches_its_figures(tmp_path, case):
    problem, extra, bounds = CASES[case]
    out = tmp_path / case
    assert main(["fit", problem, *extra, "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "completed" and m["unmet"] == []
    for key, (lo, hi) in bounds.items():
        assert lo is None or m[key] >= lo, (key, m[key])
        assert hi is None or m[key] <= hi, (key, m[key])
