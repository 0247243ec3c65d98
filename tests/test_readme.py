"""The README's Python examples run as written (in a fresh folder)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_examples_run(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert len(blocks) >= 3
    monkeypatch.chdir(tmp_path)
    env = {}
    fast = [b for b in blocks if not b.startswith("# slow")]
    assert len(fast) >= 3
    for i, code in enumerate(fast):
        exec(compile(code, "README.md", "exec"), env)
        if i == 0:                                      # talos34 at T = 0.3 with its recipe
            assert env["result"].status == "completed" and env["result"].metrics["success_rate"] > 0.9
    assert env["q"].dim == 34 and (tmp_path / "talos34.npz").exists()
    assert env["log_p"].shape == (1000,) and env["grad"].shape == (1000, 7)
    assert env["samples"].shape == (1000, 7)
    print("README conditional example: success", env["ok"].mean())
    assert env["ok"].mean() > 0.25                       # the seeded, briefly trained q(x | y) reaches new targets
    assert set(env["per_expert"]) >= {"gripper", "joint_limits"}


def test_the_slow_readme_examples_compile_and_their_imports_resolve():
    import ast
    import importlib
    slow = [b for b in re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S) if b.startswith("# slow")]
    assert len(slow) >= 2
    for code in slow:
        tree = ast.parse(code)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                module = importlib.import_module(node.module)
                for a in node.names:
                    assert hasattr(module, a.name), f"{node.module}.{a.name} (README)"


def test_the_readme_shows_solve_first_and_no_removed_name():
    text = README.read_text()
    assert text.index("pinvi.solve(") < text.index("Your own robot")
    for gone in ("initial_mixture", "fit_ngvi", "refine(", "fit_conditional", "pinvi.mixtures", "pinvi.seeding"):
        assert gone not in text, gone
