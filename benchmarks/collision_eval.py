"""Timing of CollisionDistance on Talos: µs per configuration, distances + gradients.

N = 200 random chart configurations x ~ N(0, 0.2² I) around the chart origin (half_sitting). Each case is
run `--repeats` times after one warm-up; the best and the median are printed (no assertions on time).
Goal of the issue: obstacle distances for Talos within 500 µs per configuration.

    /tmp/venv/bin/python benchmarks/collision_eval.py [--n 200] [--repeats 5]
"""

import argparse
import time

import numpy as np
import pinocchio as pin

from pinvi.robot.kinematics import Kinematics, Needs
from pinvi.robot import load_robot
from pinvi.transformations.collision import Box, Capsule, CollisionDistance, Sphere, robot_geometry


def timed(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts), float(np.median(ts))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--margin", type=float, default=0.05)
    args = ap.parse_args()
    N = args.n

    t0 = time.perf_counter()
    robot = load_robot("talos")
    t1 = time.perf_counter()
    robot_geometry(robot)
    t2 = time.perf_counter()
    print(f"Talos: load {1e3 * (t1 - t0):.0f} ms, collision geometry + convex hulls {1e3 * (t2 - t1):.0f} ms "
          f"(once per robot, cached)")
    X = np.random.default_rng(0).normal(0.0, 0.2, (N, robot.nv))

    one = [Sphere([0.35, 0.25, 0.95], 0.10)]
    three = one + [Box([0.45, -0.3, 0.8], [0.1, 0.3, 0.4]),
                   Capsule([0.3, 0.0, 0.3], 0.05, 0.6, rotation=pin.utils.rotate("x", np.pi / 2))]
    cases = [
        ("obstacle 1 sphere, min", CollisionDistance(robot, one, mode="min")),
        ("obstacle 1 sphere, pairs", CollisionDistance(robot, one, mode="pairs")),
        ("obstacles sphere+box+capsule, min", CollisionDistance(robot, three, mode="min")),
        ("obstacles sphere+box+capsule, pairs", CollisionDistance(robot, three, mode="pairs")),
        (f"self, margin {args.margin}, min", CollisionDistance(robot, self_collision=True, margin=args.margin)),
        (f"self, margin {args.margin}, pairs", CollisionDistance(robot, self_collision=True, margin=args.margin,
                                                                 mode="pairs")),
        ("self, no margin (all pairs exact), min", CollisionDistance(robot, self_collision=True)),
    ]

    base_best, base_med = timed(lambda: Kinematics(robot, X, needs=Needs()), args.repeats)
    print(f"\nN = {N} chart configurations, std 0.2 around half_sitting; µs per configuration "
          f"(best / median of {args.repeats}), distances + gradients w.r.t. x")
    print(f"{'kinematics only (computeJointJacobians loop)':48s} {1e6 * base_best / N:8.1f} {1e6 * base_med / N:8.1f}")
    for label, t in cases:
        def run(t=t):
            kin = Kinematics(robot, X, needs=t.needs(robot))
            return t.evaluate(kin)
        best, med = timed(run, args.repeats)
        v, _ = run()
        info = (f"pairs={t.n_pairs:4d} dim={t.dim:4d} min d={v.min():+.3f} "
                f"configs with d<0: {np.mean(np.any(v < 0, axis=1)):4.0%}")
        if t.margin < np.inf and t.mode == "pairs":
            info += f" pairs within margin per config: {np.mean(np.sum(v < t.margin, axis=1)):.1f}"
        print(f"{label:48s} {1e6 * best / N:8.1f} {1e6 * med / N:8.1f}   {info}")

    # benchmarks.md "obstacles": panda7 with a sphere of radius 0.10 at (0.35, 0, 0.65)
    panda = load_robot("panda")
    Xp = np.random.default_rng(1).uniform(panda.lower, panda.upper, (N, panda.nv))
    t = CollisionDistance(panda, [Sphere([0.35, 0.0, 0.65], 0.10)])
    best, med = timed(lambda: t.evaluate(Kinematics(panda, Xp, needs=t.needs(panda))), args.repeats)
    v, _ = t(panda, Xp)
    print(f"\nPanda (13 capsules), sphere obstacle, min, uniform in the joint box: {1e6 * best / N:.1f} / "
          f"{1e6 * med / N:.1f} µs per configuration, pairs={t.n_pairs}, configs with d<0: {np.mean(v < 0):.0%}")


if __name__ == "__main__":
    main()
