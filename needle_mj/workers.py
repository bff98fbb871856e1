"""A small process pool that notices a dead worker and never hangs (issue 24).

    run_jobs(fn, jobs, on_result, workers=2, initializer=init, initargs=(spec,),
             describe=lambda job: f"insertion(s) {job}")

Each worker is a `multiprocessing` process with its own Pipe, forked from one fork server
(`worker_context`) that has already imported the simulation core and loaded numba's compiler
tables: a worker starts in milliseconds instead of the ~2 s of CPU a spawned interpreter spends
importing them (benchmarks/RESULTS.md, "session 4: worker start-up"). It runs
`initializer(*initargs)` once, then `fn(job)` for one job at a time, and sends the result
back; `on_result(job, result)` runs in the driver, so the driver alone writes files. The
driver waits with `multiprocessing.connection.wait` on every worker's result connection *and*
its process sentinel, with a timeout (`POLL_S`) after which it checks each process again, so:

- a worker that dies (SIGKILL, the OOM killer, os._exit) is noticed at once: the driver
  stops and joins the others and raises `WorkerDied`, one line naming the job the dead
  worker held (`describe(job)`) and its exit code or signal. A worker that dies holding no
  job loses nothing; the run goes on with the others;
- an exception in `fn` or in the initializer comes back as `WorkerFailed`: one line (its type
  and the first line of its message), and the exception itself where it can be pickled;
- any exception in the driver (KeyboardInterrupt, a failed write in `on_result`) stops the
  workers (SIGTERM, then SIGKILL) and joins them before it propagates.

Every process is joined before `run_jobs` returns or raises: no zombies, no orphans. A worker
also exits when the driver itself dies (`exit_with_parent`).

Why not `concurrent.futures.ProcessPoolExecutor`: on CPython 3.11 a worker killed at the wrong
moment can leave it waiting forever (the killed worker a zombie, the others idle; it hung
`generate` in 2 of 9 test runs), and a failing initializer surfaces as BrokenProcessPool
with no cause. Here the whole protocol is a few messages on one Pipe per worker, read in one
thread.

Each worker holds one job at a time, so at most `workers` jobs are in flight (an interrupt
loses at most those) and a death names exactly the job that was lost. The next job is sent
before `on_result` runs, so a worker does not wait for the driver's writes. Results do not
depend on which worker ran a job, so the output is the same for any worker count.
Workers ignore SIGINT: Ctrl-C reaches the whole process group, and the driver handles it.

The fork server is a single-threaded process started once per driver, fresh from the
interpreter (not forked from the driver, which may hold threads: torch, MuJoCo); its preload
sets WORKER_ENV, and every worker inherits the server's environment, not the driver's at the
time of the pool. It exits when the driver does. It also carries each worker's exit status to
the driver: killed, it can carry none, so every worker it forked reads as dead (exit code 255),
the run stops with one line, and those workers (now orphans) exit when the driver closes their
pipes (`exit_with_parent`); the next pool starts a new server.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from multiprocessing import forkserver
from multiprocessing.connection import Connection, wait
from typing import Any

POLL_S = 1.0
"""The longest the driver waits before looking at every worker process again (a sentinel
missed for any reason is then caught by the exit code)."""
STOP_GRACE_S = 2.0
"""How long a stopped worker gets to exit after SIGTERM (or, at the end, after its stop
message) before it is killed."""
PARENT_POLL_S = 0.5
"""How often a worker checks that its driver is still alive (where it has no parent sentinel)."""
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""Set by the fork server's preload (where the driver had not set them), so for every worker:
each worker runs small-matrix work, and BLAS thread pools in two workers on two cores only
oversubscribe them. MUJOCO_GL is always `disable`: no worker renders, and `import mujoco` then
skips loading a GL context (about 0.1 s of a start-up; RESULTS.md 2026-12-22 session 3)."""
PRELOAD = ("needle_mj.pool_preload",)
"""What the fork server imports before it forks the first worker."""


class WorkerError(Exception):
    """A pool run that could not complete; the message is one line. job: the job the worker
    held (None: none, e.g. in the initializer)."""

    def __init__(self, message: str, job: Any = None):
        super().__init__(message)
        self.job = job


class WorkerDied(WorkerError):
    """A worker process ended while it held a job. exitcode: as `Process.exitcode` (−N: killed
    by signal N)."""

    def __init__(self, message: str, job: Any, exitcode: int | None):
        super().__init__(message, job)
        self.exitcode = exitcode


class WorkerFailed(WorkerError):
    """`fn` or the initializer raised in a worker. type_name and line: the exception's type and
    the first line of its message; exception: the exception itself (None if it could not be
    pickled across)."""

    def __init__(self, message: str, job: Any, type_name: str, line: str, exception: BaseException | None):
        super().__init__(message, job)
        self.type_name, self.line, self.exception = type_name, line, exception


def exit_how(exitcode: int | None) -> str:
    """'SIGKILL, signal 9', 'exit code 3', or 'exit code unknown'."""
    if exitcode is None:
        return "exit code unknown"
    if exitcode < 0:
        try:
            return f"{signal.Signals(-exitcode).name}, signal {-exitcode}"
        except ValueError:
            return f"signal {-exitcode}"
    return f"exit code {exitcode}"


def first_line(err: BaseException) -> str:
    text = str(err)
    return text.splitlines()[0] if text.strip() else ""


# ------------------------------------------------------------------------------ the worker
def exit_with_parent(parent_pid: int) -> None:
    """Make this (worker) process exit when its driver `parent_pid` dies, e.g. by kill -9,
    instead of living on as an orphan. A daemon thread waits on multiprocessing's parent
    sentinel: a pipe whose only write end the driver holds, so it reads end-of-file the moment
    the driver is gone, whether the worker was spawned or forked by the fork server (whose
    child it then is; os.getppid() is no use there). Without a sentinel (a process started some
    other way) it polls os.getppid(), which changes when the parent dies. The exit happens once
    the worker's current Python step yields the GIL."""
    parent = multiprocessing.parent_process()
    if parent is not None and parent.pid == parent_pid and parent.sentinel is not None:
        sentinel = parent.sentinel

        def watch() -> None:
            wait([sentinel])
            os._exit(1)  # no clean-up to do: the driver writes every file
    else:
        if os.getppid() != parent_pid:
            os._exit(1)

        def watch() -> None:
            while True:
                time.sleep(PARENT_POLL_S)
                if os.getppid() != parent_pid:
                    os._exit(1)

    threading.Thread(target=watch, name="needle-mj-parent-watch", daemon=True).start()


_server_lock = threading.Lock()
_server_started = False


def worker_context() -> multiprocessing.context.BaseContext:
    """The context every pool starts its workers from: the fork server, started on first use
    (and restarted by multiprocessing if it died) with PRELOAD imported, which also sets the
    workers' environment (WORKER_ENV, MUJOCO_GL=disable). The server gets this process's
    `sys.path` (PYTHONPATH, with PYTHONSAFEPATH so that its own working directory is not put
    first), set in this process's environment only while the server is started: CPython
    3.11's server ignores the path it is sent, so a server run from inside another checkout
    would otherwise preload that checkout's modules, and its workers would run other code than
    the driver's. A server multiprocessing restarts by itself (it died between two pools) has
    the plain environment: its preload still sets the workers' variables. Where the platform
    has no fork server, plain spawn. A fork server some other code of this process started
    first is used as it is (then without the preload)."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    global _server_started
    ctx = multiprocessing.get_context("forkserver")
    with _server_lock:
        if _server_started:  # Process.start restarts a dead server (then with the plain environment)
            return ctx
        ctx.set_forkserver_preload(list(PRELOAD))
        env = {"PYTHONPATH": os.pathsep.join(p or os.getcwd() for p in sys.path), "PYTHONSAFEPATH": "1"}
        saved = {k: os.environ.get(k) for k in env}
        os.environ.update(env)  # once per process: the server's exec reads it, nothing is kept
        try:
            forkserver.ensure_running()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        _server_started = True
    return ctx


def _failure(key: int | None, err: BaseException) -> bytes:
    try:
        exc = pickle.dumps(err)
        pickle.loads(exc)  # some exceptions pickle but cannot be rebuilt; then send the text only
    except Exception:
        exc = None
    return pickle.dumps(("err", key, type(err).__name__, first_line(err), exc))


def _worker_main(conn: Connection, parent_pid: int, fn: Callable[[Any], Any]) -> None:
    # Ctrl-C reaches the whole process group: the driver handles it and stops the workers
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_with_parent(parent_pid)
    with contextlib.suppress(EOFError, OSError):  # the driver is gone or closed the Pipe: just exit
        init = conn.recv_bytes()
        if not init:
            return  # the driver's stop message
        try:
            initializer, initargs = pickle.loads(init)
            if initializer is not None:
                initializer(*initargs)
        except Exception as err:
            conn.send_bytes(_failure(None, err))
            _drain(conn)
            return
        while msg := conn.recv_bytes():  # b"": the driver's stop message
            key, job = pickle.loads(msg)
            try:
                out = pickle.dumps(("ok", key, fn(job)), protocol=pickle.HIGHEST_PROTOCOL)
            except Exception as err:  # also a result that cannot be pickled
                conn.send_bytes(_failure(key, err))
                _drain(conn)
                return
            conn.send_bytes(out)


def _drain(conn: Connection) -> None:
    # wait for the driver's stop before exiting: a socket closed with unread data resets the
    # driver's end, which could then lose the failure message just sent
    with contextlib.suppress(EOFError, OSError):
        while conn.recv_bytes():
            pass


# ------------------------------------------------------------------------------ the driver
class _Worker:
    def __init__(self, process: multiprocessing.process.BaseProcess, conn: Connection):
        self.process, self.conn = process, conn
        self.started = False
        self.key: int | None = None  # the job it holds
        self.dead = False


def run_jobs(
    fn: Callable[[Any], Any],
    jobs: Iterable[Any],
    on_result: Callable[[Any, Any], None],
    *,
    workers: int,
    initializer: Callable[..., None] | None = None,
    initargs: Sequence[Any] = (),
    describe: Callable[[Any], str] = repr,
) -> None:
    """Run `fn(job)` for every job on `workers` worker processes and call `on_result(job,
    result)` in this process as each finishes (in completion order). `fn`, `initializer` and
    the jobs must be picklable (module-level functions). Raises WorkerDied or WorkerFailed
    (one line, naming `describe(job)`), or whatever `on_result` raises; in every case all
    workers have been stopped and joined."""
    queue = list(enumerate(jobs))[::-1]  # popped from the end: in the given order
    if not queue:
        return
    by_key = dict(queue)
    ctx = worker_context()
    pool: list[_Worker] = []
    try:
        for _ in range(max(1, min(workers, len(queue)))):
            ours, theirs = ctx.Pipe(duplex=True)
            # only small arguments here: Process.start writes them into a pipe that a child
            # killed before reading would never drain; the initializer's go over the Pipe
            p = ctx.Process(target=_worker_main, args=(theirs, os.getpid(), fn), daemon=True, name="needle-mj-worker")
            w = _Worker(p, ours)
            pool.append(w)
            try:
                _start(p)
                w.started = True
            finally:
                theirs.close()  # else a dead worker's Pipe never reports end-of-file
        init = pickle.dumps((initializer, tuple(initargs)))
        for w in pool:
            _send(w, init, by_key, describe)
        _serve(pool, queue, by_key, on_result, describe)
    finally:
        _stop(pool)


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask, where the platform has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # (not Linux)
        return os.cpu_count() or 1


class WorkerPool:
    """`run_jobs`'s workers kept for several batches of jobs, for a driver whose next jobs depend
    on the last results (an optimizer's generations): the processes start and run their
    initializer once. Same protocol, failures and clean-up as `run_jobs`; any exception from
    `run` stops and joins every worker before it propagates, and so does leaving the block (a
    WorkerFailed/WorkerDied from a pool carries (position in the batch, job) as its `job`).

        with WorkerPool(fn, workers=2, initializer=init, initargs=(spec,)) as pool:
            for gen in range(n):
                results = pool.map(jobs)      # fn(job) for each, in the order of `jobs`
    """

    def __init__(self, fn: Callable[[Any], Any], *, workers: int, initializer: Callable[..., None] | None = None,
                 initargs: Sequence[Any] = (), describe: Callable[[Any], str] = repr):
        self.fn, self.n_workers, self.describe = fn, max(1, int(workers)), describe
        self._init = (initializer, tuple(initargs))
        self._pool: list[_Worker] = []
        self._next_key = 0
        self._open = False

    def __enter__(self) -> "WorkerPool":
        ctx = worker_context()
        try:
            for _ in range(self.n_workers):
                ours, theirs = ctx.Pipe(duplex=True)
                p = ctx.Process(target=_worker_main, args=(theirs, os.getpid(), self.fn), daemon=True, name="needle-mj-worker")
                w = _Worker(p, ours)
                self._pool.append(w)
                try:
                    _start(p)
                    w.started = True
                finally:
                    theirs.close()
            init = pickle.dumps(self._init)
            for w in self._pool:
                _send(w, init, {}, self.describe)
        except BaseException:
            self.close()
            raise
        self._open = True
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, jobs: Iterable[Any], on_result: Callable[[Any, Any], None]) -> None:
        """`fn(job)` for every job on the pool's workers, `on_result(job, result)` here as each
        finishes (completion order)."""
        self._run(jobs, lambda _i, job, res: on_result(job, res))

    def map(self, jobs: Iterable[Any]) -> list[Any]:
        """[fn(job) for job in jobs], computed on the workers."""
        jobs = list(jobs)
        out: list[Any] = [None] * len(jobs)
        self._run(jobs, lambda i, _job, res: out.__setitem__(i, res))
        return out

    def _run(self, jobs: Iterable[Any], on_result: Callable[[int, Any, Any], None]) -> None:
        if not self._open:
            raise RuntimeError("WorkerPool.run outside its `with` block")
        queue, by_key = [], {}
        for i, job in enumerate(jobs):
            queue.append((self._next_key, job))
            by_key[self._next_key] = (i, job)  # what _serve hands back: the job's position and the job
            self._next_key += 1
        queue.reverse()  # popped from the end: in the given order
        try:
            _serve(self._pool, queue, by_key, lambda ij, res: on_result(ij[0], ij[1], res),
                   lambda ij: self.describe(ij[1]))
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop and join every worker (idempotent)."""
        self._open = False
        if self._pool:
            pool, self._pool = self._pool, []
            _stop(pool)


def _start(p: multiprocessing.process.BaseProcess) -> None:
    try:
        p.start()
    except (OSError, EOFError) as err:  # the fork server died, or the system refused a process
        raise WorkerDied(f"a worker could not be started ({type(err).__name__}: {first_line(err) or 'no message'})",
                         None, None) from None


def _send(w: _Worker, data: bytes, by_key: dict[int, Any], describe: Callable[[Any], str]) -> None:
    try:
        w.conn.send_bytes(data)
    except OSError:  # the worker is gone: report why (a failed initializer says so first), or its death
        with contextlib.suppress(OSError, EOFError):
            if w.conn.poll(0):
                _failed(pickle.loads(_recv(w.conn)), by_key, describe)
        w.process.join(STOP_GRACE_S)
        _died(w, by_key, describe)


def _died(w: _Worker, by_key: dict[int, Any], describe: Callable[[Any], str]) -> None:
    w.dead = True
    if w.key is not None:
        job = by_key[w.key]
        code = w.process.exitcode
        raise WorkerDied(f"a worker died ({exit_how(code)}) while running {describe(job)}", job, code)
    # it held nothing (it had just sent its result): nothing is lost, the others go on


def _serve(pool: list[_Worker], queue: list[tuple[int, Any]], by_key: dict[int, Any],
           on_result: Callable[[Any, Any], None], describe: Callable[[Any], str]) -> None:
    def dispatch() -> None:
        for w in pool:
            if queue and w.key is None and not w.dead:
                w.key = queue[-1][0]
                _send(w, pickle.dumps(queue.pop(), protocol=pickle.HIGHEST_PROTOCOL), by_key, describe)

    dispatch()
    while queue or any(w.key is not None for w in pool):
        live = [w for w in pool if not w.dead]
        if not live:
            job = by_key[queue[-1][0]]
            raise WorkerDied(f"every worker died before running {describe(job)}", job, None)
        ready = set(wait([w.conn for w in live] + [w.process.sentinel for w in live], timeout=POLL_S))
        results = []
        for w in live:  # results first: a worker may send its result and then die
            if w.conn not in ready:
                continue
            try:
                msg = pickle.loads(_recv(w.conn))
            except (EOFError, OSError):  # it died, mid-send or with nothing sent
                w.process.join(STOP_GRACE_S)
                _died(w, by_key, describe)
                continue
            _failed(msg, by_key, describe)
            w.key = None
            results.append((by_key[msg[1]], msg[2]))
        for w in live:
            # the exit code too, not only the sentinel: the timeout makes sure a death is seen
            if not w.dead and (w.process.sentinel in ready or w.process.exitcode is not None):
                w.process.join(STOP_GRACE_S)
                _died(w, by_key, describe)
        dispatch()  # before the results are handled: the workers go on while the driver writes
        for job, result in results:
            on_result(job, result)


def _recv(conn: Connection) -> bytes:
    try:
        return conn.recv_bytes()
    except ConnectionResetError:  # reported once, ahead of data still queued (Linux AF_UNIX)
        return conn.recv_bytes()


def _failed(msg: tuple, by_key: dict[int, Any], describe: Callable[[Any], str]) -> None:
    """Raise WorkerFailed for an error message from a worker (nothing for a result)."""
    if msg[0] == "err":
        _, key, type_name, line, exc = msg
        job = None if key is None else by_key[key]
        where = "the worker initializer" if key is None else describe(job)
        raise WorkerFailed(f"{where} failed in a worker: {type_name}: {line}", job, type_name, line, _unpickled(exc))


def _unpickled(exc: bytes | None) -> BaseException | None:
    if exc is None:
        return None
    try:
        return pickle.loads(exc)
    except Exception:
        return None


def _stop(pool: list[_Worker]) -> None:
    """Stop every worker and join it: an idle one gets the stop message, a busy one SIGTERM
    (its job is abandoned); any still there after STOP_GRACE_S gets SIGKILL."""
    started = [w for w in pool if w.started]
    for w in started:
        if w.process.exitcode is None:
            try:
                if w.key is None:
                    w.conn.send_bytes(b"")
                else:
                    w.process.terminate()
            except OSError:
                pass
    deadline = time.monotonic() + STOP_GRACE_S
    for w in started:
        w.process.join(max(0.0, deadline - time.monotonic()))
        if w.process.exitcode is None:
            w.process.terminate()
            w.process.join(STOP_GRACE_S)
        if w.process.exitcode is None:
            w.process.kill()
            w.process.join()
    for w in pool:
        w.conn.close()
        if w.started:
            w.process.close()


__all__ = ["POLL_S", "WorkerDied", "WorkerError", "WorkerFailed", "WorkerPool", "exit_how", "exit_with_parent", "run_jobs", "usable_cpus", "worker_context"]
