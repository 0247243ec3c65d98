#!/usr/bin/env python3
"""Speed-up of a study's sweep on Dask against the serial run, and that both give the same table.

    python benchmarks/sweep_speedup.py                       # Table I in full (50 fits): serial, then 2 workers
    python benchmarks/sweep_speedup.py --workers 2 -- --components 5 10 --seeds 0 1     # a subset of Table I
    python benchmarks/sweep_speedup.py --script table2 -- --quick                        # another study

Runs `scripts/SCRIPT.py ARGS --serial` and `scripts/SCRIPT.py ARGS --dask --workers N` (each in its own process,
into temporary folders), compares their fits.csv on every column but the timings, and prints the wall-clock
seconds of both runs and their ratio (the Dask run includes starting its LocalCluster). Speed-ups are only
meaningful on an otherwise idle machine: the load average before and after is printed.
"""

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TIMING = {"seconds", "init_seconds", "fit_seconds"}


def rows(folder):
    with open(folder / "fits.csv", newline="") as fh:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(fh)]


def run(script, args, out):
    cmd = [sys.executable, str(ROOT / "scripts" / f"{script}.py"), *args, "--out", str(out)]
    t = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - t
    if res.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return seconds


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--script", default="table1", choices=["table1", "table2"], help="the study (default table1)")
    ap.add_argument("--workers", type=int, default=os.cpu_count(), help="Dask workers (default: one per core)")
    ap.add_argument("args", nargs="*", help="arguments of the script (after --)")
    a = ap.parse_args(argv)
    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}; {os.cpu_count()} cores", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        serial = run(a.script, a.args + ["--serial"], tmp / "serial")
        print(f"serial: {serial:.1f} s", flush=True)
        dask = run(a.script, a.args + ["--dask", "--workers", str(a.workers)], tmp / "dask")
        print(f"dask ({a.workers} workers): {dask:.1f} s", flush=True)
        same = rows(tmp / "serial") == rows(tmp / "dask")
        n = len(rows(tmp / "serial"))
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(f"{a.script} {' '.join(a.args)}: {n} fits; serial {serial:.1f} s, Dask {a.workers} workers {dask:.1f} s: "
          f"speed-up {serial / dask:.2f}x; same table (every column but the timings): {'yes' if same else 'NO'}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
