"""Sweeps: a grid of independent fits run in process or on Dask (`dask.distributed`), resumable.

    from pinvi.sweep import sweep, cached
    def fit(task):                                    # a pure function of its task's settings (the seed included)
        problem = cached(("problem", "line2d"), lambda: make_problem("line2d"))   # once per worker process
        return solve(problem, components=task["K"], seed=task["seed"], progress=False).metrics
    done = sweep(fit, [{"K": K, "seed": s} for K in (1, 5) for s in range(5)], store="out/sweep.jsonl",
                 mode="dask")                         # or mode="serial", or scheduler="tcp://host:8786"

* **Where.** `mode="serial"` runs the tasks one after the other in this process; `mode="dask"` starts a
  `distributed.LocalCluster` with one single-threaded worker process per core (`workers=` to choose; processes,
  not threads: Pinocchio holds the GIL), and `scheduler="tcp://HOST:8786"` uses an existing cluster (started e.g.
  with `dask scheduler` and `dask worker tcp://HOST:8786 --nthreads 1` on each machine, every machine with
  pinvi installed). The local workers start without Dask's `MALLOC_TRIM_THRESHOLD_=65536` (it makes glibc trim
  on nearly every free and slows a fit 1.6-1.8x); for workers of your own, start them with a large value, e.g.
  `MALLOC_TRIM_THRESHOLD_=1073741824 dask worker ...` (the environment wins over Dask's setting).
* **Same results.** Each task carries its own settings and seed, and the function must be a pure function of
  them: a task gives the same result wherever and in whichever order it runs, so a Dask sweep gives the same
  table as the serial one. `cached(key, build)` keeps objects that are expensive to build (a problem, a target
  cache) once per process; it must not change results.
* **Failures.** A task that raises is reported with its settings and its error (`SweepResult.failed`) while the
  others finish; it is retried by the next run.
* **Resume.** With `store=` (a JSON-lines file), every result is appended as it arrives (one line per task, keyed
  by its settings; flushed and synced), and a later run with the same store skips the tasks already done: an
  interrupted sweep resumes where it stopped. `record(task, result)` turns a result into what is stored (it runs
  in this process, as results arrive: e.g. write the task's model file there, and store only the table row);
  the stored records are what `SweepResult.records` returns for every task, run now or before.
* **Progress.** One line per finished task on stderr: count, bar, elapsed time and an estimate of what is left.

The function is sent to the workers with cloudpickle: a function of a module the workers cannot import (a script
run as `__main__` or loaded from its file) travels by value. The local workers are spawned processes that import
the main module: a script that starts a Dask sweep runs it under `if __name__ == "__main__":`.
"""

import importlib.util
import json
import os
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["sweep", "cached", "task_key", "SweepResult", "read_store", "MODES", "add_arguments", "options"]

MODES = ("serial", "dask")
_CACHE = {}


def cached(key, build):
    """`build()` once per process (per worker in a Dask sweep), keyed by `key` (hashable)."""
    if key not in _CACHE:
        _CACHE[key] = build()
    return _CACHE[key]


def task_key(task):
    """The canonical key of a task: its settings as sorted, compact JSON (tasks must be JSON-able dicts)."""
    if not isinstance(task, dict):
        raise ValueError(f"a sweep task must be a dict of settings, got {type(task).__name__}")
    try:
        return json.dumps(task, sort_keys=True, separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"a sweep task's settings must be plain JSON values (numbers, strings, lists): {exc}") \
            from None


def read_store(path):
    """{task key: record} of the tasks a store holds as done (a damaged last line, from a kill, is skipped)."""
    done = {}
    path = Path(path)
    if not path.exists():
        return done
    with open(path) as fh:
        for line in fh:
            try:
                entry = json.loads(line)
            except ValueError:
                continue
            if isinstance(entry, dict) and entry.get("status") == "done" and "key" in entry:
                done[entry["key"]] = entry.get("record")
    return done


def _append(path, entry):
    with open(path, "a") as fh:
        fh.write(json.dumps(entry, allow_nan=True, default=_plain) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def _plain(v):
    import numpy as np
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    raise TypeError(f"a sweep record must be JSON-able, got {type(v).__name__}")


def _call(fn, task):
    """Run one task where it is scheduled: ("done", result) or ("failed", error text)."""
    try:
        return "done", fn(task)
    except Exception as exc:                          # reported with the task's settings; the sweep goes on
        return "failed", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}"


@dataclass
class SweepResult:
    """records: a record per task in task order (None for a failed task); failed: [(task, error)]; ran: tasks run
    now; reused: tasks read from the store; seconds: wall-clock of this run; workers: Dask workers (0 serial)."""

    tasks: list
    records: list
    failed: list = field(default_factory=list)
    ran: int = 0
    reused: int = 0
    seconds: float = 0.0
    workers: int = 0

    @property
    def complete(self):
        return not self.failed


class _Progress:
    def __init__(self, label, total, done, out):
        self.label, self.total, self.count, self.failed, self.out = label, total, done, 0, out
        self.start, self.first = time.perf_counter(), done

    def step(self, failed=False):
        self.count += 1
        self.failed += bool(failed)
        elapsed = time.perf_counter() - self.start
        ran = self.count - self.first
        left = (self.total - self.count) * elapsed / ran if ran else 0.0
        width = 24
        filled = int(round(width * self.count / max(self.total, 1)))
        bar = "#" * filled + "-" * (width - filled)
        fail = f", {self.failed} failed" if self.failed else ""
        print(f"{self.label} [{bar}] {self.count}/{self.total} tasks{fail}, {_clock(elapsed)} elapsed, "
              f"~{_clock(left)} left", file=self.out, flush=True)


def _clock(s):
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def _by_value(fn):
    """Let cloudpickle send `fn` by value when the workers cannot import its module (a script)."""
    module = getattr(fn, "__module__", None)
    if module in (None, "__main__") or module.startswith("pinvi."):
        return
    try:
        importable = importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        importable = False
    if not importable and module in sys.modules:
        import cloudpickle
        cloudpickle.register_pickle_by_value(sys.modules[module])


def _client(scheduler, workers, out, timeout=20):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise RuntimeError("a Dask sweep needs dask.distributed: pip install 'dask[distributed]'") from None
    import logging
    if scheduler:
        try:
            client = Client(scheduler, timeout=f"{timeout}s")
        except (OSError, TimeoutError) as exc:
            raise RuntimeError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from None
        return client, None
    import dask
    n = workers or os.cpu_count() or 1
    # Dask's nannies start their workers with MALLOC_TRIM_THRESHOLD_=65536 (to hand freed memory back to the OS):
    # glibc then trims on nearly every free of a batch array, and a fit spends a third of its time in the kernel
    # (measured: each line2d fit 1.6-1.8x slower on a worker than in process). The workers keep glibc's default.
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR)
    return Client(cluster), cluster


def sweep(fn, tasks, *, store=None, mode="serial", scheduler=None, workers=None, record=None, cost=None,
          label="sweep", progress=True, out=None, connect_timeout=20):
    """Run fn(task) for every task (dicts of JSON settings, each with its own seed); see the module docstring.

    store: JSON-lines file of finished tasks (resume); mode: "serial" or "dask" (a LocalCluster, `workers`
    processes, default one per core); scheduler: the address of an existing Dask scheduler (implies Dask);
    record(task, result) -> the JSON-able record to keep (default: the result itself); cost(task) -> a number:
    tasks are started by decreasing cost on Dask (long fits first, so that no worker idles at the end); label and
    progress: the progress lines (on `out`, default stderr); connect_timeout: seconds to reach `scheduler`.
    Returns a `SweepResult`.
    """
    out = out or sys.stderr
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    tasks = list(tasks)
    keys = [task_key(t) for t in tasks]
    if len(set(keys)) != len(keys):
        raise ValueError("two sweep tasks have the same settings (each task must differ, e.g. by its seed)")
    record = record or (lambda task, result: result)
    done = read_store(store) if store is not None else {}
    if store is not None:
        Path(store).parent.mkdir(parents=True, exist_ok=True)
    todo = [i for i, k in enumerate(keys) if k not in done]
    t0 = time.perf_counter()
    result = SweepResult(tasks, [done.get(k) for k in keys], reused=len(tasks) - len(todo))
    bar = _Progress(label, len(tasks), result.reused, out)
    if progress and result.reused:
        print(f"{label}: {result.reused} of {len(tasks)} tasks already done in {store}; running the other "
              f"{len(todo)}", file=out, flush=True)

    def finish(i, status, value):
        task = tasks[i]
        if status == "done":
            try:
                rec = record(task, value)
                if store is not None:
                    _append(store, {"key": keys[i], "status": "done", "task": task, "record": rec})
                result.records[i] = rec
            except Exception as exc:                       # the record step failed (e.g. a disk error)
                status, value = "failed", f"{type(exc).__name__} while recording: {exc}"
        if status == "failed":
            result.failed.append((task, value))
            if store is not None:
                _append(store, {"key": keys[i], "status": "failed", "task": task, "error": value})
            print(f"{label}: task {json.dumps(task, sort_keys=True)} failed: {value.strip().splitlines()[0]}",
                  file=out, flush=True)
        result.ran += 1
        if progress:
            bar.step(status == "failed")

    if mode == "serial" and scheduler is None:
        for i in todo:
            finish(i, *_call(fn, tasks[i]))
    elif todo:
        from distributed import as_completed
        _by_value(fn)
        client, cluster = _client(scheduler, workers, out, connect_timeout)
        try:
            result.workers = len(client.scheduler_info().get("workers", {}))
            if progress:
                where = scheduler or f"a local cluster of {result.workers} worker processes"
                print(f"{label}: {len(todo)} tasks on Dask ({where})", file=out, flush=True)
            order = sorted(todo, key=lambda i: -float(cost(tasks[i]))) if cost else todo
            futures = {}
            for rank, i in enumerate(order):
                f = client.submit(_call, fn, tasks[i], key=f"{label}-{i}-{keys[i][:40]}-{os.getpid()}",
                                  pure=False, priority=len(order) - rank)
                futures[f] = i
            for f in as_completed(futures):
                i = futures[f]
                try:
                    status, value = f.result()
                except Exception as exc:                   # the worker died (e.g. out of memory)
                    status, value = "failed", f"{type(exc).__name__}: {exc}"
                finish(i, status, value)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    result.seconds = time.perf_counter() - t0
    return result


# ------------------------------------------------------------------------------------------ scripts
def add_arguments(parser):
    """The sweep options of a study script: --dask, --scheduler ADDRESS, --workers N, --serial."""
    g = parser.add_argument_group("where the fits run (pinvi.sweep)")
    x = g.add_mutually_exclusive_group()
    x.add_argument("--serial", action="store_true", help="run the fits one after the other in this process "
                   "(the default)")
    x.add_argument("--dask", action="store_true", help="run the fits on a Dask LocalCluster: one worker process "
                   "per core (--workers N to choose); same results as --serial")
    x.add_argument("--scheduler", metavar="ADDRESS", help="run the fits on an existing Dask cluster, e.g. "
                   "tcp://10.0.0.5:8786 (every worker with pinvi installed)")
    g.add_argument("--workers", type=int, help="worker processes of --dask (default: one per core)")
    return parser


def options(args):
    """{mode, scheduler, workers} for `sweep` from the parsed --serial / --dask / --scheduler / --workers."""
    if getattr(args, "workers", None) is not None and args.workers < 1:
        raise ValueError("--workers must be at least 1")
    mode = "dask" if (getattr(args, "dask", False) or getattr(args, "scheduler", None)) else "serial"
    return {"mode": mode, "scheduler": getattr(args, "scheduler", None), "workers": getattr(args, "workers", None)}
