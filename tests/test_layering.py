"""Data flows one way: robots → kinematics → transformations → experts → target → mixtures → elbo/adam/fit →
metrics/hmc/problems/figures → cli. No module imports one further downstream."""

import ast
from pathlib import Path

import pinvi

RANK = {
    "errors": 0, "lie": 0, "robot_files": 0, "robots": 1, "kinematics": 2, "transformations": 3, "experts": 3, "target": 4,
    "mixtures": 5, "elbo": 6, "adam": 6, "fit": 7, "initialise": 7, "seeding": 7, "strategies": 7,
    "conditional": 8, "conditional_seeding": 8, "metrics": 8, "hmc": 8, "problems": 8, "problems_conditional": 9, "figures": 8, "cli": 10,
}


def _layer(parts):
    """Layer of pinvi.<parts...>: its first component (a module or a sub-package)."""
    return parts[0] if parts else None


def test_no_module_imports_downstream():
    root = Path(pinvi.__file__).parent
    bad, seen = [], set()
    for path in root.rglob("*.py"):
        rel = path.relative_to(root).with_suffix("").parts
        if rel == ("__init__",):
            continue
        me = _layer(rel)
        seen.add(me)
        assert me in RANK, f"module {'.'.join(rel)} has no layer in this test: add it to RANK"
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:                                   # relative: resolve against the package
                    base = list(rel[:-1])[: len(rel) - node.level]
                    target = base + (node.module.split(".") if node.module else [])
                elif node.module and node.module.split(".")[0] == "pinvi":
                    target = node.module.split(".")[1:]
                else:
                    continue
                names = [target] if target else [[a.name] for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name.split(".")[1:] for a in node.names if a.name.split(".")[0] == "pinvi"]
            else:
                continue
            for t in names:
                other = _layer(t)
                if other is None or other == me or other not in RANK:
                    continue
                if RANK[other] > RANK[me]:
                    bad.append(f"{'.'.join(rel)} imports {other}")
    assert not bad, "downstream imports: " + "; ".join(bad)
    assert {"robots", "kinematics", "target", "fit", "cli"} <= seen
