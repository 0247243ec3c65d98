#!/usr/bin/env python3
"""The obstacles problem: panda7 with a sphere (r 0.10 at (0.35, 0, 0.65)), with and without the obstacle expert.

    python scripts/obstacles.py                        # full study into results/obstacles
    python scripts/obstacles.py --quick --out tmp      # CI-sized

Two Gaussian mixtures: one fitted to panda7 + the obstacle expert log Φ((d_min(x) − 0.02)/0.01)
(make_problem("obstacles"); d_min from coal on panda_collision.urdf's capsules), one to panda7 alone
(make_problem("obstacles", obstacle=False)). Fits: `pinvi.solve` with the obstacles recipe (projected Sobol starts,
Laplace covariances, counted; plain Adam).

Collision-free rate: an independent check, not the fitted expert: a fresh Pinocchio GeometryModel from the
*meshes* of panda.urdf (coal BVH triangle meshes, not convex hulls or capsules) plus the sphere, every link
against the sphere with coal collision queries (and the smallest mesh–sphere distance). Success rate: the
benchmark checks of make_problem("obstacles") (gripper within 3.37 σ, joint limits, obstacle expert's
Φ ≥ 0.01) and panda7's own checks (gripper and joint limits).

Table (table.csv / table.md): per fit the collision-free rate, success rates, −ELBO ± standard error on its
own target, evaluations, seconds. Figure: Panda skeletons (joint placements) for samples of each fit around
the sphere (red: the mesh check finds a collision). Same arguments, same numbers.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

FULL = dict(components=None, steps=None, samples=None, eval_samples=10000, n_draw=25)
QUICK = dict(components=6, steps=120, samples=20, eval_samples=2000, n_draw=12)
COLUMNS = ["case", "collision_free_mesh", "success_rate", "success_panda7", "gripper", "obstacle_expert_ok",
           "check_agreement", "mesh_distance_median", "neg_elbo", "neg_elbo_stderr", "components", "steps",
           "samples_per_component", "evaluations", "init_evaluations", "seconds", "eval_samples", "seed",
           "stopped"]


def parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/obstacles")
    ap.add_argument("--quick", action="store_true", help="CI-sized study (K = 6, 120 steps)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--components", "-K", type=int)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--samples", type=int, help="samples per component and step")
    ap.add_argument("--eval-samples", type=int, help="samples of q for the table (default 10 000)")
    ap.add_argument("--verbose", action="store_true", help="also the fit loop's progress lines")
    return ap


class MeshCheck:
    """Independent collision check: panda.urdf's collision meshes (coal BVH) against the sphere."""

    def __init__(self, robot, center, radius):
        import coal
        import pinocchio as pin

        self.pin, self.model = pin, robot.model
        gm = robot.geometry_model("collision", urdf=robot.urdf)          # panda.urdf: meshes, not capsules
        n = len(gm.geometryObjects)
        sid = gm.addGeometryObject(pin.GeometryObject("sphere_obstacle", 0, 0, pin.SE3(np.eye(3), np.asarray(center)),
                                                      coal.Sphere(float(radius))))
        for i in range(n):
            gm.addCollisionPair(pin.CollisionPair(i, sid))
        self.gm, self.gd, self.data = gm, pin.GeometryData(gm), robot.model.createData()
        self.kinds = sorted({type(o.geometry).__name__ for o in gm.geometryObjects[:n]})

    def __call__(self, Q):
        """(collides (N,) bool, smallest mesh–sphere distance (N,); ≤ 0 when colliding)."""
        pin = self.pin
        hit, dist = np.empty(len(Q), bool), np.empty(len(Q))
        for n, q in enumerate(np.asarray(Q, float)):
            pin.updateGeometryPlacements(self.model, self.data, self.gm, self.gd, q)
            hit[n] = pin.computeCollisions(self.gm, self.gd, False)
            pin.computeDistances(self.gm, self.gd)
            dist[n] = min(r.min_distance for r in self.gd.distanceResults)
        return hit, np.where(hit, np.minimum(dist, 0.0), dist)


def run(key, title, problem, p_obs, checker, cfg, args):
    res = C.fit(problem, label=key, verbose=args.verbose, components=cfg["components"], steps=cfg["steps"],
                samples=cfg["samples"], seed=args.seed)
    q, secs, evals, init_ev = res.model, res.seconds, res.evaluations, res.start_evaluations
    t = C.Timer()
    X, rep = C.sample_report(problem, q, cfg["eval_samples"], args.seed + 1)
    _, per = C.evaluate_samples(p_obs, X)                  # the obstacles problem's checks, for both fits
    hit, dist = checker(problem.robot.to_q(X))
    ok_all = np.logical_and.reduce(list(per.values()))
    ok_p7 = per["gripper"] & per["joint_limits"]
    capsule_free = per["obstacle"]                          # expert's check (≥ −0.0033 m on capsules)
    row = {"case": title, "collision_free_mesh": float(np.mean(~hit)), "success_rate": float(np.mean(ok_all)),
           "success_panda7": float(np.mean(ok_p7)), "gripper": float(np.mean(per["gripper"])),
           "obstacle_expert_ok": float(np.mean(capsule_free)),
           "check_agreement": float(np.mean(capsule_free == ~hit)),
           "mesh_distance_median": float(np.median(dist)), "neg_elbo": rep["neg_elbo"],
           "neg_elbo_stderr": rep["neg_elbo_stderr"], "components": res.model.n_components, "steps": res.steps,
           "samples_per_component": res.settings["recipe"]["samples"], "evaluations": evals, "init_evaluations": init_ev,
           "seconds": secs, "eval_samples": cfg["eval_samples"], "seed": args.seed, "stopped": res.stopped or ""}
    C.log(f"[{key}] collision-free (meshes) {row['collision_free_mesh']:.3f}, success {row['success_rate']:.3f}, "
          f"panda7 success {row['success_panda7']:.3f}, −ELBO {rep['neg_elbo']:.3f} (evaluation {t():.1f} s)")
    return q, X, hit, row


def figure(path, runs, n_draw, center, radius, gripper):
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(5.4 * len(runs), 5.4))
    for i, (title, robot, X, hit) in enumerate(runs):
        ax = fig.add_subplot(1, len(runs), i + 1, projection="3d")
        segs = C.skeleton_segments(robot, robot.to_q(X[:n_draw]), ["panda_hand_tcp"])
        h = hit[:n_draw]
        C.draw_skeletons(ax, segs[~h], color="C0", alpha=0.45)
        C.draw_skeletons(ax, segs[h], color="C3", alpha=0.7)
        C.draw_sphere(ax, center, radius)
        ax.scatter([gripper[0]], [gripper[1]], [gripper[2]], marker="*", s=120, color="C2")
        C.set_equal_3d(ax, np.vstack([segs.reshape(-1, 3), center[None] + radius, center[None] - radius]))
        ax.view_init(elev=12, azim=-70)
        ax.set_title(f"{title}\n{int(h.sum())}/{len(h)} drawn collide with the sphere (red, mesh check)", fontsize=8)
    C.save_figure(fig, path)


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(argv)
    from pinvi.problems import make_problem

    cfg = C.settings(args, QUICK, FULL)
    out = C.out_dir(args.out)
    total = C.Timer()
    p_obs = make_problem("obstacles")
    p_free = make_problem("obstacles", obstacle=False)
    center, radius = p_obs.info["center"], p_obs.info["radius"]
    checker = MeshCheck(p_obs.robot, center, radius)
    runs, rows = [], []
    for key, title, problem in (("free", "without the obstacle expert (panda7)", p_free),
                                ("obstacle", "with the obstacle expert", p_obs)):
        q, X, hit, row = run(key, title, problem, p_obs, checker, cfg, args)
        rows.append(row)
        runs.append((title, problem.robot, X, hit))
        q.save(out / f"model_{key}.npz", metadata={"problem": problem.name, "seed": args.seed})
    notes = [f"Rates over {cfg['eval_samples']} samples of each q (seed {args.seed + 1}).",
             "collision_free_mesh: no coal collision between the sphere and panda.urdf's collision geometry ("
             + ", ".join(checker.kinds) + ": link meshes as triangle BVHs, finger boxes); mesh_distance_median: "
             "the median smallest mesh–sphere distance (≤ 0 when colliding).",
             "success_rate: every check of make_problem('obstacles') (gripper ‖p − target‖ ≤ 3.37 · 0.05, joint "
             "limits, obstacle expert d_min ≥ 0.02 − 2.33 · 0.01 on the capsules of panda_collision.urdf); "
             "success_panda7: gripper and joint limits only; check_agreement: share where the expert's obstacle "
             "check and the mesh check agree.",
             "−ELBO ± standard error: on the fit's own target (with / without the obstacle expert).",
             f"Command: {C.command_line('obstacles.py', argv)}; total {total():.1f} s."]
    C.write_table(out, "table", rows, COLUMNS, "obstacles: collision-free and success rates with and without the "
                  "obstacle expert", notes)
    figure(out / "figure.png", runs, cfg["n_draw"], center, radius, p_obs.info.get("gripper_target",
                                                                                   np.array([0.5, 0.0, 0.4])))
    C.log(f"obstacles: collision-free {rows[0]['collision_free_mesh']:.3f} without, {rows[1]['collision_free_mesh']:.3f} "
          f"with the expert; wrote {out} in {total():.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
