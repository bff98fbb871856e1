"""needle_mj.workers: every job's result comes back once, in the driver; an exception in a
worker is one line; a worker that dies (os._exit, SIGKILL) or an interrupt in the driver stops
the run within seconds, with every worker process joined (no zombies, no orphans)."""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from needle_mj import proctable
from needle_mj.workers import WorkerDied, WorkerFailed, exit_how, run_jobs

pytestmark = pytest.mark.skipif(not proctable.available(), reason="reads the process table from /proc")


# jobs (module level: the workers import this module to find them)
def square(x):
    return x * x, os.getpid()


def how_started(_x):
    """What a worker found at its first job: its parent, its environment, what was loaded."""
    return {"pid": os.getpid(), "ppid": os.getppid(), "gl": os.environ.get("MUJOCO_GL"),
            "omp": os.environ.get("OMP_NUM_THREADS"),
            "preloaded": [m for m in ("mujoco", "numba", "needle_mj.kernels", "needle_mj.pool_preload") if m in sys.modules],
            "torch": "torch" in sys.modules}


def job(x):
    """0: sleep long (a busy worker that must be stopped); 1: os._exit(3); 2: SIGKILL itself;
    3: raise a two-line ValueError; 4: raise an exception that cannot be rebuilt."""
    if x == 0:
        time.sleep(120)
    elif x == 1:
        os._exit(3)
    elif x == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    elif x == 3:
        raise ValueError("bad job 3\nsecond line")
    elif x == 4:
        raise TwoArgs("a", "b")
    return x


class TwoArgs(Exception):
    def __init__(self, a, b):  # pickles, but unpickling calls TwoArgs("ab"): TypeError
        super().__init__(a + b)


def failing_init(path):
    open(path)


def pool_children(before: set[int]) -> list[int]:
    """This process's pool workers (its fork server's children), or its children that are
    zombies not there `before` (multiprocessing's resource tracker and the fork server,
    long-lived helpers, are neither)."""
    return proctable.pool_worker_pids(os.getpid()) + [
        k for k in proctable.child_pids(os.getpid()) if k not in before and not proctable.is_alive(k)]


def run(fn, jobs, workers=2, **kw):
    got, before = [], set(proctable.child_pids(os.getpid()))
    try:
        run_jobs(fn, jobs, lambda j, r: got.append((j, r)), workers=workers, describe=lambda j: f"job {j}", **kw)
    finally:
        assert not pool_children(before), "a worker outlived the run"
    return got


def test_every_result_comes_back_once_in_the_driver():
    got = run(square, range(7))
    assert sorted(j for j, _ in got) == list(range(7))
    assert all(r[0] == j * j for j, r in got)
    pids = {r[1] for _, r in got}
    assert len(pids) == 2 and os.getpid() not in pids  # both workers ran jobs; on_result ran here


@pytest.mark.parametrize("jobs,how", [([1], "exit code 3"), ([0, 2], "SIGKILL, signal 9")])
def test_a_dying_worker_is_one_line_naming_its_job_and_the_busy_one_is_stopped(jobs, how):
    x = jobs[-1]
    t0 = time.monotonic()
    with pytest.raises(WorkerDied) as err:
        run(job, jobs, workers=len(jobs))  # job 0 keeps the other worker busy for two minutes
    assert time.monotonic() - t0 < 60  # not waiting for it: two start-ups on a busy machine
    assert str(err.value) == f"a worker died ({how}) while running job {x}"
    assert err.value.job == x and exit_how(err.value.exitcode) == how


def test_an_exception_in_a_worker_comes_back_as_one_line_with_the_exception():
    with pytest.raises(WorkerFailed) as err:
        run(job, [3], workers=1)
    e = err.value
    assert str(e) == "job 3 failed in a worker: ValueError: bad job 3"
    assert (e.job, e.type_name, e.line) == (3, "ValueError", "bad job 3")
    assert isinstance(e.exception, ValueError) and str(e.exception) == "bad job 3\nsecond line"


def test_an_exception_that_cannot_cross_still_gives_its_line():
    with pytest.raises(WorkerFailed) as err:
        run(job, [4], workers=1)
    assert str(err.value) == "job 4 failed in a worker: TwoArgs: ab" and err.value.exception is None


def test_a_failing_initializer_gives_its_own_exception(tmp_path):
    with pytest.raises(WorkerFailed) as err:
        run(square, [1, 2], workers=1, initializer=failing_init, initargs=(str(tmp_path / "missing"),))
    e = err.value
    assert e.job is None and str(e).startswith("the worker initializer failed in a worker: FileNotFoundError:")
    assert isinstance(e.exception, FileNotFoundError) and e.exception.filename == str(tmp_path / "missing")


def test_an_interrupt_in_the_driver_stops_the_workers():
    def interrupt(j, r):
        raise KeyboardInterrupt

    t0, before = time.monotonic(), set(proctable.child_pids(os.getpid()))
    with pytest.raises(KeyboardInterrupt):
        run_jobs(job, [0, 5], interrupt, workers=2)  # the other worker is busy for two minutes
    assert time.monotonic() - t0 < 60
    assert not pool_children(before)


# ------------------------------------------------------------ WorkerPool (issue 22: calibrate's generations)
def test_a_pool_keeps_its_workers_across_batches_and_joins_them_at_the_end():
    from needle_mj.workers import WorkerPool

    before = set(proctable.child_pids(os.getpid()))
    with WorkerPool(square, workers=2, describe=lambda j: f"job {j}") as pool:
        first = pool.map([1, 2, 3, 4, 5])
        second = pool.map([6, 7, 7])  # the same value twice: results by position
        assert [r for r, _ in first] == [1, 4, 9, 16, 25] and [r for r, _ in second] == [36, 49, 49]
        pids = {p for _, p in first + second}
        assert len(pids) <= 2 and os.getpid() not in pids
        assert pids <= set(pool_children(before))  # the same processes served both batches
    assert pool_children(before) == []


def test_a_failing_job_in_a_pool_is_one_line_and_stops_the_pool():
    from needle_mj.workers import WorkerPool

    before = set(proctable.child_pids(os.getpid()))
    with WorkerPool(job, workers=2, describe=lambda j: f"job {j}") as pool:
        assert pool.map([5, 6]) == [5, 6]
        with pytest.raises(WorkerFailed, match=r"^job 3 failed in a worker: ValueError: bad job 3$"):
            pool.map([5, 3])
        with pytest.raises(RuntimeError, match="outside its `with` block"):
            pool.map([5])
    assert pool_children(before) == []


@pytest.mark.skipif("forkserver" not in multiprocessing.get_all_start_methods(), reason="no fork server here")
def test_workers_are_forked_from_one_preloaded_single_threaded_fork_server(monkeypatch):
    """Workers are the fork server's children, not the driver's, and start with the simulation
    core imported (what made a spawned worker cost ~2 s of CPU) but not torch; they run
    single-threaded BLAS and no GL whatever the driver's environment says now; and every pool
    of this process shares the one server."""
    monkeypatch.setenv("MUJOCO_GL", "egl")  # the driver's environment at pool time does not reach them
    got = []
    for _ in range(2):
        batch = []
        run_jobs(how_started, range(2), lambda _j, r: batch.append(r), workers=2)
        got.append(batch)
    servers = {r["ppid"] for batch in got for r in batch}
    assert len(servers) == 1 and os.getpid() not in servers
    (server,) = servers
    assert server in proctable.child_pids(os.getpid()) and "multiprocessing.forkserver" in proctable.cmdline(server)
    for r in got[0] + got[1]:
        assert r["gl"] == "disable" and r["omp"] is not None, r
        assert r["preloaded"] == ["mujoco", "numba", "needle_mj.kernels", "needle_mj.pool_preload"], r
        assert not r["torch"], r
    assert len({r["pid"] for r in got[0] + got[1]}) == 4  # fresh workers for each pool


@pytest.mark.skipif("forkserver" not in multiprocessing.get_all_start_methods(), reason="no fork server here")
def test_a_killed_fork_server_stops_the_run_in_one_line_and_the_next_pool_starts_a_new_one():
    """The workers' exit status reaches the driver through the fork server. Killed mid-run,
    the server can report none: the run stops within seconds, one line naming a job, every
    worker it had forked is stopped (they are no longer anyone's children here), and the next
    pool starts a new server."""
    import threading

    seen: list[int] = []

    def kill_server():
        deadline = time.monotonic() + 30
        while len(seen) < 2 and time.monotonic() < deadline:
            seen[:] = proctable.pool_worker_pids(os.getpid())
            time.sleep(0.01)
        time.sleep(0.3)  # both hold a job: each sleeps two minutes
        (server,) = {proctable.parent_pid(k) for k in seen}
        os.kill(server, signal.SIGKILL)

    t0 = time.monotonic()
    killer = threading.Thread(target=kill_server, daemon=True)
    killer.start()
    with pytest.raises(WorkerDied) as err:
        run_jobs(job, [0, 0], lambda j, r: None, workers=2, describe=lambda j: f"job {j}")
    killer.join()
    assert time.monotonic() - t0 < 30 and str(err.value).startswith("a worker died (exit code 255) while running job 0"), str(err.value)
    assert len(seen) == 2
    deadline = time.monotonic() + 10
    while any(proctable.is_alive(k) for k in seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [k for k in seen if proctable.is_alive(k)]
    assert sorted(r for _, (r, _pid) in run(square, [1, 2, 3])) == [1, 4, 9]


DRIVER_SCRIPT = """
import json, sys
import needle_mj
from needle_mj.workers import run_jobs

def where(_job):
    import needle_mj, needle_mj.kernels
    return [needle_mj.__file__, needle_mj.kernels.__file__]

if __name__ == "__main__":
    got = []
    run_jobs(where, [0, 1], lambda _j, r: got.append(r), workers=2)
    print(json.dumps({"driver": needle_mj.__file__, "workers": got}))
"""


@pytest.mark.skipif("forkserver" not in multiprocessing.get_all_start_methods(), reason="no fork server here")
def test_workers_run_the_drivers_code_even_from_inside_another_checkout(tmp_path):
    """Started from a directory that holds another `needle_mj` (another checkout or worktree),
    the fork server once preloaded that one (CPython 3.11's server ignores the path it is sent),
    and the workers ran other code than the driver. They must import what the driver imports."""
    import json
    import subprocess

    other = tmp_path / "other_checkout"
    (other / "needle_mj").mkdir(parents=True)
    for name in ("__init__.py", "kernels.py", "pool_preload.py"):  # a package that imports fine, and is not ours
        (other / "needle_mj" / name).write_text("")
    script = tmp_path / "driver.py"
    script.write_text(DRIVER_SCRIPT)
    res = subprocess.run([sys.executable, str(script)], cwd=other, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert str(other) not in out["driver"]
    assert out["workers"] == [[out["driver"], str(Path(out["driver"]).with_name("kernels.py"))]] * 2
