"""Timing of the edge checks behind pinvi's shortcut on planning-talos: states checked and seconds per edge when the
coarse-to-fine check evaluates 32 states at a time against 4 (the default of `roadmap._valid_in_order`).

Edges: the straight chart lines between the 50 query configurations (start i → goal i, start i → start i + 1), at
the problem's resolution (0.01); almost all of them collide, the case a shortcut meets most (the farthest candidates
fail first). Both settings give the same answer per edge (checked here); the ratio of the times is printed (no
assertions on time).

    python benchmarks/planning_checks.py [--repeats 3]
"""

import argparse
import time

import numpy as np

from pinvi.planning.roadmap import _valid_in_order, interpolate
from pinvi.problems.planning import planning_talos


def run(problem, edges, batch):
    answers, checked = [], 0
    t0 = time.perf_counter()
    for P in edges:
        ok, c = _valid_in_order(problem, P[1:-1], batch=batch)
        answers.append(ok)
        checked += c
    return time.perf_counter() - t0, checked, answers


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    problem = planning_talos()
    qs = problem.queries()
    edges = [interpolate(q["start"], q["goal"], problem.resolution) for q in qs]
    edges += [interpolate(a["start"], b["start"], problem.resolution) for a, b in zip(qs[:-1], qs[1:])]
    states = sum(len(P) - 2 for P in edges)
    print(f"planning-talos: {len(edges)} edges, {states} interior states at resolution {problem.resolution}")
    best = {}
    for batch in (32, 4):
        runs = [run(problem, edges, batch) for _ in range(args.repeats)]
        t = min(r[0] for r in runs)
        best[batch] = (t, runs[0][1], runs[0][2])
        print(f"  batch {batch:2d}: {t:.3f} s ({1e3 * t / len(edges):.2f} ms per edge), {runs[0][1]} states checked, "
              f"{sum(runs[0][2])} edges valid")
    assert best[32][2] == best[4][2], "the two settings disagree on an edge"
    print(f"  batch 32 / batch 4: {best[32][0] / best[4][0]:.2f}x the time, "
          f"{best[32][1] / best[4][1]:.2f}x the states checked")


if __name__ == "__main__":
    main()
