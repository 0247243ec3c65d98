"""pinvi.sweep: the same results serially and on a Dask LocalCluster, failures reported with their settings while
the others finish, resumable stores (also after a SIGKILL), the scripts' --dask / --serial / --scheduler."""

import importlib.util
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from pinvi.sweep import cached, read_store, sweep, task_key

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def fit_line2d(task):
    """A real (short) pinvi fit: the model's arrays, a pure function of the task's settings."""
    from pinvi import make_problem, solve
    problem = cached(("test-problem", "line2d"), lambda: make_problem("line2d"))
    r = solve(problem, components=task["K"], family=task["family"], seed=task["seed"], steps=15, samples=10,
              start="box", progress=False, evaluate=False)
    return {"means": r.model.means.tolist(), "chol": r.model.chol.tolist(), "weights": r.model.weights.tolist()}


def square_or_fail(task):
    if task["x"] == 3:
        raise ValueError("three is not allowed")
    return task["x"] ** 2


TASKS = [{"K": K, "family": f, "seed": s} for K in (1, 3) for f in ("gaussian", "banana") for s in (0, 1)]


@pytest.fixture(scope="module")
def serial_and_dask():
    serial = sweep(fit_line2d, TASKS, mode="serial", progress=False)
    dask = sweep(fit_line2d, TASKS, mode="dask", workers=2, progress=False)
    return serial, dask


def test_dask_gives_the_serial_results_bit_for_bit(serial_and_dask):
    serial, dask = serial_and_dask
    assert dask.workers == 2 and serial.workers == 0 and serial.complete and dask.complete
    assert serial.records == dask.records                              # floats compared exactly
    # and the tasks really differ: another seed, another model
    assert serial.records[0] != serial.records[1]


def worker_environment(task):
    return os.environ.get(task["name"])


def test_local_workers_start_without_dasks_malloc_trim_threshold(monkeypatch):
    """Dask's nannies set MALLOC_TRIM_THRESHOLD_=65536, which slows a batched fit 1.6-1.8x (benchmarks/
    sweep_speedup.py); pinvi's LocalCluster leaves glibc's default, and keeps Dask's other settings."""
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    r = sweep(worker_environment, [{"name": "MALLOC_TRIM_THRESHOLD_"}, {"name": "OMP_NUM_THREADS"}], mode="dask",
              workers=1, progress=False)
    assert r.complete and r.records == [None, "1"]


def test_a_failing_task_is_reported_with_its_settings_and_the_others_finish(capsys):
    tasks = [{"x": x} for x in range(6)]
    for mode in ("serial", "dask"):
        r = sweep(square_or_fail, tasks, mode=mode, workers=2)
        assert [t for t, _ in r.failed] == [{"x": 3}] and "three is not allowed" in r.failed[0][1]
        assert r.records == [0, 1, 4, None, 16, 25] and not r.complete
        err = capsys.readouterr().err
        assert 'task {"x": 3} failed: ValueError: three is not allowed' in err and "6/6 tasks, 1 failed" in err


def test_the_store_resumes_without_redoing_finished_tasks(tmp_path):
    store = tmp_path / "s.jsonl"
    calls = tmp_path / "calls"

    def counted(task):
        with open(calls, "a") as fh:
            fh.write(f"{task['x']}\n")
        if task["x"] == 4 and not (tmp_path / "go").exists():
            raise KeyboardInterrupt                                   # the run is interrupted here
        return task["x"] + 0.5

    tasks = [{"x": x} for x in range(7)]
    with pytest.raises(KeyboardInterrupt):
        sweep(counted, tasks, store=store, progress=False)
    assert sorted(read_store(store)) == sorted(task_key(t) for t in tasks[:4])
    (tmp_path / "go").write_text("")
    r = sweep(counted, tasks, store=store, progress=False)
    assert r.records == [x + 0.5 for x in range(7)] and r.reused == 4 and r.ran == 3
    assert calls.read_text().split() == ["0", "1", "2", "3", "4", "4", "5", "6"]
    again = sweep(counted, tasks, store=store, progress=False)           # nothing left to do
    assert again.ran == 0 and again.records == r.records


def test_a_killed_sweep_resumes_where_it_stopped(tmp_path):
    """SIGKILL a Dask sweep after two tasks; the rerun runs only the others (and gives all the results)."""
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent("""
        import sys, time
        from pinvi.sweep import sweep
        def slow(task):
            if task["x"] >= 2:
                time.sleep(float(sys.argv[2]))
            return task["x"] * 10
        if __name__ == "__main__":          # the workers are spawned: they import this file
            r = sweep(slow, [{"x": x} for x in range(5)], store=sys.argv[1], mode="dask", workers=2,
                      cost=lambda t: -t["x"], progress=True)
            print("ran", r.ran, "reused", r.reused, "records", r.records)
    """))
    store = tmp_path / "store.jsonl"
    p = subprocess.Popen([sys.executable, str(script), str(store), "120"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.time() + 240
        while len(read_store(store)) < 2 and time.time() < deadline and p.poll() is None:
            time.sleep(0.5)
        assert len(read_store(store)) == 2, p.stderr.read() if p.poll() is not None else "no tasks done in time"
    finally:
        os.killpg(p.pid, signal.SIGKILL)                    # the client and its local cluster, all at once
        p.wait()
    res = subprocess.run([sys.executable, str(script), str(store), "0"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "ran 3 reused 2 records [0, 10, 20, 30, 40]" in res.stdout
    assert "2 of 5 tasks already done" in res.stderr


def test_bad_arguments():
    with pytest.raises(ValueError, match="mode must be one of serial, dask"):
        sweep(square_or_fail, [{"x": 1}], mode="threads")
    with pytest.raises(ValueError, match="same settings"):
        sweep(square_or_fail, [{"x": 1}, {"x": 1}])
    with pytest.raises(ValueError, match="plain JSON values"):
        sweep(square_or_fail, [{"x": object()}])
    with pytest.raises(RuntimeError, match="cannot reach the Dask scheduler"):
        sweep(square_or_fail, [{"x": 1}], scheduler="tcp://127.0.0.1:1", connect_timeout=2)


def _script(name):
    spec = importlib.util.spec_from_file_location(f"sweep_{name}", SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_table1_on_dask_gives_the_serial_table_and_resumes(tmp_path):
    t1 = _script("table1")
    args = ["--quick", "--components", "1", "--families", "gaussian", "banana", "--figure-components", "1"]
    assert t1.main(args + ["--serial", "--out", str(tmp_path / "s")]) == 0
    assert t1.main(args + ["--dask", "--workers", "2", "--out", str(tmp_path / "d")]) == 0
    cols = ("family", "components", "seed", "bc", "ovl", "d_half", "neg_elbo", "neg_elbo_stderr", "evaluations")

    def rows(folder):
        lines = (folder / "fits.csv").read_text().splitlines()
        head = lines[0].split(",")
        return [tuple(dict(zip(head, line.split(",")))[c] for c in cols) for line in lines[1:]]
    assert rows(tmp_path / "s") == rows(tmp_path / "d") and len(rows(tmp_path / "s")) == 2
    # a resumed run reuses the stored fits (and rewrites the same table)
    assert t1.main(args + ["--resume", "--out", str(tmp_path / "d")]) == 0
    assert rows(tmp_path / "d") == rows(tmp_path / "s")
    assert len(read_store(tmp_path / "d" / "sweep.jsonl")) == 2
