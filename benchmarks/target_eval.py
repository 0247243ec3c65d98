"""Seconds per configuration of value + gradient of a whole target, against the bare Pinocchio calls it needs.

For talos34 and panda7 at N = 1000 configurations (x ~ N(0, 0.1²) in the chart): the target's
log_prob_and_grad, and a plain loop over the same configurations making exactly the Pinocchio calls the
target needs (computeJointJacobians, getFrameJacobian and the placement of every frame its terms use,
jacobianCenterOfMass and the CoM), with outputs copied into preallocated arrays. Both are timed in the same
run, interleaved, best of `--repeats` each; the ratio is target / bare (goal ≤ 1.5).

    python benchmarks/target_eval.py [--n 1000] [--repeats 7] [--problems talos34 panda7] [--json out.json]
"""

import argparse
import json
import time

import numpy as np
import pinocchio as pin

from pinvi.problems import make_problem

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def bare_loop(robot, Q, fids, com):
    m = robot.model
    d = m.createData()
    N = Q.shape[0]
    J = np.empty((N, len(fids), 6, m.nv))
    M = np.empty((N, len(fids), 4, 4))
    Jc = np.empty((N, 3, m.nv))
    c = np.empty((N, 3))
    for n in range(N):
        pin.computeJointJacobians(m, d, Q[n])
        for i, fid in enumerate(fids):
            J[n, i] = pin.getFrameJacobian(m, d, fid, LWA)
            M[n, i] = d.oMf[fid].homogeneous
        if com:
            Jc[n] = pin.jacobianCenterOfMass(m, d, False)
            c[n] = d.com[0]
    return J, M, Jc, c


def best(f, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return min(times)


def measure(name, n, repeats, seed=0):
    p = make_problem(name)
    target, robot = p.target, p.robot
    X = np.random.default_rng(seed).normal(size=(n, robot.nv)) * 0.1
    needs = None
    for t in target.terms:
        nd = t.transformation.needs(robot)
        needs = nd if needs is None else needs | nd
    fids = [robot.frame_id(f) for f in sorted(needs.frames)]
    Q = robot.to_q(X)
    target.log_prob_and_grad(X)                     # warm-up
    t_target, t_bare = np.inf, np.inf
    for _ in range(repeats):                        # interleaved, so that both see the same machine load
        t_target = min(t_target, best(lambda: target.log_prob_and_grad(X), 1) / n)
        t_bare = min(t_bare, best(lambda: bare_loop(robot, Q, fids, needs.com), 1) / n)
    return {"problem": name, "n": n, "nv": robot.nv, "frames": len(fids), "com": needs.com,
            "target_us": t_target * 1e6, "bare_us": t_bare * 1e6, "ratio": t_target / t_bare}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--problems", nargs="+", default=["talos34", "panda7"])
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    rows = [measure(name, args.n, args.repeats) for name in args.problems]
    print(f"{'problem':10s} {'N':>6s} {'nv':>3s} {'target µs/config':>17s} {'bare µs/config':>15s} {'ratio':>6s}")
    for r in rows:
        print(f"{r['problem']:10s} {r['n']:6d} {r['nv']:3d} {r['target_us']:17.2f} {r['bare_us']:15.2f} {r['ratio']:6.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return rows


if __name__ == "__main__":
    main()
