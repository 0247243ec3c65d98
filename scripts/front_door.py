#!/usr/bin/env python3
"""Every problem through `pinvi fit PROBLEM` with its defaults, as a new user gets it: the README's problem table.

    python scripts/front_door.py                          # all problems, seed 0, into results/front_door
    python scripts/front_door.py --problems talos34 planar4 --seeds 0 1 2
    python scripts/front_door.py --quick --out /tmp/fd    # CI size: line2d and talos34 at T = 0.3 only

Each run is the console command itself (`pinvi fit PROBLEM --seed S --out OUT/PROBLEM-sS --quiet`, a subprocess, so
that the measured seconds are a user's) and its figures are read back from the metrics.json it wrote. The table
(table.md, table.csv) has per problem and seed: the recipe, the problem's headline figures, target evaluations (the
start's included) and seconds (start + fit; the figures' own evaluation not included).
"""

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

# problem -> (extra arguments, the headline figures of metrics.json shown in the table)
RUNS = {
    "line2d": ([], ["bc", "ovl", "neg_elbo", "success_rate"]),
    "planar4": ([], ["neg_elbo", "modes_total", "success_rate"]),
    "panda7": ([], ["bc", "neg_elbo", "success_rate"]),
    "panda7-K100-banana": (["-K", "100", "--family", "banana"], ["bc", "neg_elbo", "success_rate"]),
    "panda7-K100-gaussian": (["-K", "100", "--family", "gaussian"], ["bc", "neg_elbo", "success_rate"]),
    "talos34": ([], ["neg_elbo", "success_rate", "spread", "spread_right_arm"]),
    "talos34-T0.3": (["--temperature", "0.3"], ["neg_elbo", "success_rate", "spread", "spread_right_arm"]),
    "bimanual5": ([], ["neg_elbo", "success_rate"]),
    "ik_projection": ([], ["neg_elbo", "success_rate"]),
    "hierarchy": ([], ["neg_elbo", "share_primary", "share_all"]),
    "obstacles": ([], ["neg_elbo", "success_rate"]),
    "panda7c": ([], ["success_rate", "gripper_error_mm", "neg_elbo_median"]),
    "talos34c": ([], ["success_rate", "gripper_error_mm", "neg_elbo_median"]),
    "talos34f": ([], ["success_rate", "gripper_error_mm", "neg_elbo_median"]),
}
QUICK = ["line2d", "talos34-T0.3"]


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", nargs="+", choices=list(RUNS), help="runs (default: all)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--out", default="results/front_door")
    ap.add_argument("--quick", action="store_true", help="CI size: line2d and talos34 at T = 0.3")
    args = ap.parse_args(argv)
    names = args.problems or (QUICK if args.quick else list(RUNS))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in names:
        extra, keys = RUNS[name]
        problem = name.split("-")[0]
        for seed in args.seeds:
            folder = out / f"{name}-s{seed}"
            cmd = ["pinvi", "fit", problem, *extra, "--seed", str(seed), "--out", str(folder), "--quiet"]
            t = time.perf_counter()
            res = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.perf_counter() - t
            if res.returncode != 0:
                log(f"{name} seed {seed}: exit {res.returncode}\n{res.stderr[-2000:]}")
                return res.returncode
            m = json.loads((folder / "metrics.json").read_text())
            row = {"run": name, "seed": seed, "command": " ".join(cmd[:-3]), "components": m["components"],
                   "evaluations": m["evaluations"], "seconds": m["fit_seconds"], "wall_seconds": wall,
                   "status": m["status"], "unmet": ",".join(m.get("unmet", [])),
                   "recipe": m.get("recipe", {}).get("rule", "")}
            row.update({k: m.get(k) for k in keys})
            rows.append(row)
            log(f"{name} seed {seed}: " + ", ".join(f"{k} {m.get(k):.4g}" if isinstance(m.get(k), (int, float))
                                                    else f"{k} {m.get(k)}" for k in keys)
                + f", {m['evaluations']} evaluations, {m['fit_seconds']:.1f} s")
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(out / "table.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    lines = ["# Every problem through `pinvi fit` with its defaults", "",
             f"Command: `python scripts/front_door.py {' '.join(sys.argv[1:] if argv is None else argv)}`", "",
             "| run | seed | figures | K | evaluations | seconds |", "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        figs = ", ".join(f"{k} {r[k]:.4g}" if isinstance(r[k], float) else f"{k} {r[k]}"
                         for k in RUNS[r["run"]][1] if r.get(k) is not None)
        lines.append(f"| {r['run']} | {r['seed']} | {figs} | {r['components']} | {r['evaluations']} | "
                     f"{r['seconds']:.1f} |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    log(f"wrote {out / 'table.md'}, {out / 'table.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
