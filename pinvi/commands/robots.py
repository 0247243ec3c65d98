"""`pinvi robots`: the built-in robots (their spec files), with their dimensions and, where their spec holds
experts, the problem `pinvi fit NAME` runs."""

import argparse

NAMES = ("robots",)


def add_parsers(sub, with_help=False):
    sub.add_parser("robots", help="list the built-in robots (nq, nv, free-flyer, spec file) and which have a problem",
                   description="List the robots shipped with pinvi: for each its name (for "
                   "pinvi.robot.load_robot), configuration and chart dimensions nq / nv, whether it has a free-flyer "
                   "root, its spec file and what it is. A robot whose spec also lists experts is a problem: "
                   "`pinvi fit NAME` (or `pinvi fit SPEC.json` for a spec file of your own, same keys: see "
                   "pinvi.problems.spec) fits it with an automatic recipe. Loading each robot's kinematics takes "
                   "about a second in all (no meshes are read).",
                   epilog="A new robot needs no Python: copy robots/ur5.json (fixed base) or robots/g1.json "
                   "(free-flyer, no SRDF), point 'urdf' at your URDF (meshes are found from its package:// "
                   "names, or give 'package_dirs'), then `pinvi fit your_robot.json`.",
                   formatter_class=argparse.RawDescriptionHelpFormatter)


def run(args):
    from pinvi.problems.spec import builtin_spec_path
    from pinvi.robot.robot import builtin_robots, builtin_spec, load_robot

    for name in builtin_robots():
        spec = builtin_spec(name)
        r = load_robot(name)
        problem = " — a problem: `pinvi fit " + name + "`" if spec.get("experts") else ""
        print(f"  {name} (nq {r.nq}, nv {r.nv}{', free-flyer' if r.free_flyer else ''}; "
              f"{builtin_spec_path(name).name}): {spec.get('description', '')}{problem}")
    return 0
