"""Data flows one way: robot → transformations, experts → target → tasks, ik → distributions → inference →
evaluation → learning → problems → planning, sweep, figures → viewer → commands → cli. No module imports one further downstream, and no module imports an
underscored (private) name of another module."""

import ast
from pathlib import Path

import pinvi

RANK = {
    "errors": 0, "linalg": 0, "files": 0, "robot_files": 0,
    "robot": 1,
    "transformations": 2, "experts": 2,
    "target": 3, "tasks": 3,
    "ik": 4,
    "distributions": 5,
    "inference": 6,
    "evaluation": 7,
    "learning": 7.5,
    "problems": 8,
    "planning": 9,
    "sweep": 9,
    "figures": 9,
    "viewer": 10,
    "commands": 11,
    "cli": 12,
}
# what may not import the robot layer at all: an expert is a density on a vector, a mixture a density on a chart
ROBOT_FREE = {"experts", "distributions", "tasks"}


def _modules():
    root = Path(pinvi.__file__).parent
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).with_suffix("").parts
        yield path, rel


def _imports(path, rel):
    """(target module parts, imported names or None) for every pinvi import of the file."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:                                   # relative: resolve against the package
                base = list(rel[:-1])[: len(rel) - node.level]
                target = base + (node.module.split(".") if node.module else [])
            elif node.module and node.module.split(".")[0] == "pinvi":
                target = node.module.split(".")[1:]
            else:
                continue
            yield target, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "pinvi":
                    yield a.name.split(".")[1:], None


def test_no_module_imports_downstream():
    bad, seen = [], set()
    for path, rel in _modules():
        if rel == ("__init__",):
            continue
        me = rel[0]
        seen.add(me)
        assert me in RANK, f"module {'.'.join(rel)} has no layer in this test: add it to RANK"
        for target, names in _imports(path, rel):
            layers = [target[:1]] if target else [[n] for n in names]
            for t in layers:
                other = t[0] if t else None
                if other is None or other == me or other not in RANK:
                    continue
                if RANK[other] > RANK[me]:
                    bad.append(f"{'.'.join(rel)} imports {other}")
                if me in ROBOT_FREE and other == "robot":
                    bad.append(f"{'.'.join(rel)} imports the robot layer")
    assert not bad, "downstream imports: " + "; ".join(bad)
    assert {"robot", "transformations", "experts", "target", "distributions", "inference", "evaluation",
            "problems", "cli"} <= seen


def test_no_module_imports_a_private_name_of_another():
    bad = []
    for path, rel in _modules():
        for target, names in _imports(path, rel):
            if tuple(target) == tuple(rel):
                continue
            for n in names or ():
                if n.startswith("_") and not n.startswith("__"):
                    bad.append(f"{'.'.join(rel)} imports {n} from pinvi.{'.'.join(target)}")
    assert not bad, "private imports: " + "; ".join(bad)


def test_the_layering_test_catches_a_downstream_import(tmp_path):
    # the checker itself must be able to fail: a robot-layer file importing pinvi.inference
    f = tmp_path / "x.py"
    f.write_text("from pinvi.inference.loop import run\nfrom pinvi.distributions.base import _private\n")
    found = list(_imports(f, ("robot", "x")))
    assert (["inference", "loop"], ["run"]) in found
    assert any(names and names[0].startswith("_") for _, names in found)


def test_every_sub_package_is_in_the_distribution():
    """setup.cfg lists every sub-package (a non-editable install would miss one that it does not)."""
    import configparser
    checkout = Path(__file__).resolve().parents[1]              # the source tree (pinvi may be installed elsewhere)
    root = checkout / "pinvi"
    cfg = configparser.ConfigParser()
    assert cfg.read(checkout / "setup.cfg"), "setup.cfg not found beside tests/"
    listed = set(cfg["options"]["packages"].split())
    found = {".".join(("pinvi",) + p.parent.relative_to(root).parts) for p in root.rglob("__init__.py")}
    assert "pinvi.inference" in found and found <= listed, sorted(found - listed)
