"""The README's Python examples run as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_examples_run(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert len(blocks) >= 3
    monkeypatch.chdir(tmp_path)
    env = {}
    for code in blocks:
        exec(compile(code, "README.md", "exec"), env)
    assert env["log_p"].shape == (1000,) and env["grad"].shape == (1000, 7)
    assert env["X"].shape == (1000, 2) and (tmp_path / "line2d.npz").exists()
    assert env["samples"].shape == (1000, 7) and env["result"].stopped is None
    print("README conditional example: success", env["ok"].mean())
    assert env["ok"].mean() > 0.25                       # the seeded, briefly trained q(x | y) reaches new targets
    assert set(env["per_expert"]) >= {"gripper", "balance"}
