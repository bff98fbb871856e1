"""Fault injection (issue 14): make os.replace, os.rename, mkdir or an open-for-writing raise
at a chosen call, or kill a pool worker at random points, and check that each output is then either its old
complete state or its new complete state, never a mix; and that the command line reports
every such OSError as one line naming the path, exit 2.

No root or special mounts: the faults are monkeypatched into this process (the calls are
counted in a first clean run, then each one is made to fail in turn).
"""

from __future__ import annotations

import builtins
import contextlib
import errno
import io
import os
import random
import re
import shutil
import signal
import threading

import pytest
from typer.testing import CliRunner

from control.targets import Workspace
from needle_mj import proctable
from needle_mj.experiments.pipeline.evaluate import EvaluateSpec, evaluate
from needle_mj.dataset import read_shard, shard_name
from needle_mj.experiments.pipeline.generate import GenerateError, GenerateSpec, generate
from needle_mj.io import OutputError, Writer, publishing
from needle_mj.proctable import child_pids, is_alive, pool_worker_pids

KINDS = ("replace", "rename", "mkdir", "open-write")
SHALLOW = Workspace(depth_min_m=0.005, depth_max_m=0.01)
"""Targets 5–10 mm deep: the faults hit the writes, whose sequence does not depend on how long
each insertion runs, so the insertions are kept short."""
GEN = GenerateSpec.create("gelatin", seed=3, n_insertions=3, workspace=SHALLOW)


@pytest.fixture(scope="module", autouse=True)
def compiled_kernels():
    """The period's kernels compiled once into numba's cache before any subprocess runs under a
    file-size limit or on a full disk: the cache is written on a package's first use, and a
    command run under such a limit would fail writing it instead of the file the test names."""
    import numpy as np

    from needle_mj.simulator import Simulator

    sim = Simulator("gelatin")
    sim.reset(0, target=np.array([0.0, 0.0, 0.05]))
    sim.step(0.005, 1.0)


class Faults:
    """Counts the calls of one kind and makes the `at`-th raise an OSError (ENOSPC, naming
    the path). at=None only counts."""

    def __init__(self, monkeypatch, kind: str, at: int | None = None, err: int = errno.ENOSPC):
        self.kind, self.at, self.err, self.calls = kind, at, err, 0
        if kind in ("replace", "rename"):
            real = getattr(os, kind)

            def fake(src, dst, *a, **k):
                self._tick(src, dst)
                return real(src, dst, *a, **k)

            monkeypatch.setattr(os, kind, fake)
        elif kind == "mkdir":
            real_mkdir = os.mkdir

            def fake_mkdir(path, *a, **k):
                self._tick(path)
                return real_mkdir(path, *a, **k)

            monkeypatch.setattr(os, "mkdir", fake_mkdir)
        elif kind == "open-write":
            real_open = io.open

            def fake_open(file, mode="r", *a, **k):
                if any(c in mode for c in "wax+"):
                    self._tick(file)
                return real_open(file, mode, *a, **k)

            monkeypatch.setattr(io, "open", fake_open)  # pathlib writes through io.open
            monkeypatch.setattr(builtins, "open", fake_open)
        else:
            raise ValueError(kind)

    def _tick(self, path, path2=None) -> None:
        self.calls += 1
        if self.calls == self.at:
            raise OSError(self.err, os.strerror(self.err), os.fspath(path), None, None if path2 is None else os.fspath(path2))


def snapshot(d):
    if not d.exists():
        return None
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def count_calls(monkeypatch, kind, fn) -> int:
    with monkeypatch.context() as m:
        f = Faults(m, kind)
        fn()
    return f.calls


def each_fault(monkeypatch, kind, prepare, act, check) -> int:
    """Count `act`'s calls of `kind` on a clean run, then for each call k: `prepare()`,
    run `act` with call k failing (it may raise, as an OSError or our one-line ValueError
    family, nothing else), and `check()` the output. Returns the number of calls."""
    prepare()
    n = count_calls(monkeypatch, kind, act)
    for k in range(1, n + 1):
        prepare()
        with monkeypatch.context() as m:
            Faults(m, kind, at=k)
            try:
                act()
            except (OSError, ValueError):
                pass  # a failure that is handled (e.g. mkdir of an existing parent) need not surface
        check(k)
    return n


# ------------------------------------------------------------------------------ the publisher
WRITER = Writer("fault-test", "a fault-test output", may_write=lambda n: n.endswith(".txt"))


def _publish(out, files):
    with publishing(out, WRITER) as tmp:
        for name, text in files.items():
            (tmp / name).write_text(text)


@pytest.mark.parametrize("kind", KINDS)
def test_publisher_leaves_the_old_or_the_new_output(tmp_path, monkeypatch, kind):
    out = tmp_path / "out"
    old, new = {"a.txt": "old a", "b.txt": "old b"}, {"a.txt": "new a", "c.txt": "new c"}
    _publish(out, new)
    new_state = snapshot(out)
    shutil.rmtree(out)
    _publish(out, old)
    old_state = snapshot(out)

    def prepare():
        if out.exists():
            shutil.rmtree(out)
        _publish(out, old)

    def check(k):
        assert snapshot(out) in (old_state, new_state), f"{kind} call {k} left a mix"
        assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp")]

    n = each_fault(monkeypatch, kind, prepare, lambda: _publish(out, new), check)
    assert n >= 1 or kind == "mkdir"
    _publish(out, new)  # and the next run completes
    assert snapshot(out) == new_state


# ------------------------------------------------------------------------------ generate
@pytest.fixture(scope="module")
def gen_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults") / "reference"
    generate(GEN, out)
    return out, snapshot(out)


def _dataset_is_a_valid_prefix(out, reference) -> None:
    """Whatever a failed run left is part of the uninterrupted dataset: the manifest whole
    or absent, each shard whole and byte-identical to the reference, nothing else but the
    data directory."""
    state = snapshot(out) or {}
    for name, data in state.items():
        assert name in reference and reference[name] == data, f"{name} is not the uninterrupted run's"
    if (out / "data").is_dir():
        for shard in (out / "data").iterdir():
            read_shard(shard)


@pytest.mark.slow  # several generate runs per fault kind
@pytest.mark.parametrize("kind", KINDS)
def test_generate_keeps_whole_shards_and_resumes_to_the_same_bytes(gen_reference, tmp_path, monkeypatch, kind):
    ref_dir, reference = gen_reference
    out = tmp_path / "ds"

    def prepare():
        if out.exists():
            shutil.rmtree(out)

    def check(k):
        _dataset_is_a_valid_prefix(out, reference)
        generate(GEN, out)  # rerunning resumes to the uninterrupted dataset
        assert snapshot(out) == reference, f"{kind} call {k}"

    each_fault(monkeypatch, kind, prepare, lambda: generate(GEN, out), check)


def test_generate_resume_with_a_fault_keeps_the_shards_already_there(gen_reference, tmp_path, monkeypatch):
    ref_dir, reference = gen_reference
    out = tmp_path / "ds"

    def prepare():
        if out.exists():
            shutil.rmtree(out)
        shutil.copytree(ref_dir, out)
        (out / "data" / shard_name(1)).unlink()

    def check(k):
        state = snapshot(out)
        assert state == {k2: v for k2, v in reference.items() if k2 != f"data/{shard_name(1)}"} or state == reference

    each_fault(monkeypatch, "replace", prepare, lambda: generate(GEN, out), check)


KILL_SPEC = GenerateSpec.create("gelatin", seed=3, n_insertions=8, workspace=SHALLOW)
"""Eight short insertions (5–10 mm deep): four batches of two on two workers, so that a run
is mostly the workers' start-up and kills land in every phase."""
KILLS = 50
RUN_TIMEOUT_S = 60.0
DIED = re.compile(r"a worker died \(SIGKILL, signal 9\) while running insertion\(s\) (\d+(?:, \d+)*); .*rerun to resume")


class Hang(BaseException):
    """A run that outlived RUN_TIMEOUT_S (raised in the main thread by SIGALRM)."""


@contextlib.contextmanager
def hard_timeout(seconds: float):
    def alarm(*_):
        raise Hang(f"generate did not return within {seconds:g} s of a worker's kill")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def pool_workers() -> list[int]:
    return pool_worker_pids(os.getpid())


def leftovers(before: set[int]) -> list[int]:
    """This process's children that are pool workers still alive, or zombies that were not
    there `before` (another test's helper processes are not this run's)."""
    return pool_worker_pids(os.getpid()) + [k for k in child_pids(os.getpid()) if k not in before and not is_alive(k)]


class Killer:
    """SIGKILLs one pool worker of this process, once, at one point: `after_start_s` after the
    first worker appears (its start-up, before any result), `after_shard_s` after the first
    shard is written (mostly mid-batch), or in the driver's progress callback once shard
    number `at_shard` is written (between results; the last one: the pool's shutdown)."""

    def __init__(self, rng: random.Random, *, after_start_s=None, after_shard_s=None, at_shard=None):
        self.rng, self.after_start_s, self.after_shard_s, self.at_shard = rng, after_start_s, after_shard_s, at_shard
        self.killed: int | None = None
        self.done, self.first_shard = threading.Event(), threading.Event()
        timed = after_start_s is not None or after_shard_s is not None
        self.thread = threading.Thread(target=self._timed, daemon=True) if timed else None

    def kill(self) -> None:
        victims = pool_workers()
        if victims and self.killed is None and not self.done.is_set():
            self.killed = self.rng.choice(victims)
            os.kill(self.killed, signal.SIGKILL)

    def _timed(self) -> None:
        if self.after_start_s is not None:
            while not pool_workers():
                if self.done.wait(0.002):
                    return
            delay = self.after_start_s
        else:
            self.first_shard.wait()
            delay = self.after_shard_s
        if not self.done.wait(delay):
            self.kill()

    def on_progress(self, done, total, index) -> None:
        if index is not None:
            self.first_shard.set()
            if done == self.at_shard:
                self.kill()

    def __enter__(self):
        if self.thread:
            self.thread.start()
        return self

    def __exit__(self, *exc):
        self.done.set()
        self.first_shard.set()
        if self.thread:
            self.thread.join()


@pytest.fixture(scope="module")
def kill_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("kills") / "reference"
    generate(KILL_SPEC, out)
    return snapshot(out)


@pytest.mark.slow  # 50 worker pools
@pytest.mark.skipif(not proctable.available(), reason="reads the process table from /proc")
def test_a_worker_killed_at_any_point_stops_the_run_with_one_line_and_the_rerun_completes(kill_reference, tmp_path):
    """Issue 24: a dead pool worker hung ProcessPoolExecutor in 2 of 9 runs. Here a worker is
    SIGKILLed 50 times, at random points: in its start-up (before the first result), mid-batch,
    between results, and after the last one (the pool's shutdown). Each run must end within
    RUN_TIMEOUT_S, either complete and byte-identical, or with one line naming insertions whose
    shards are not on disk; no worker or zombie may be left; what is on disk is a valid prefix;
    and a rerun (every seventh failure, from the first) resumes to the reference bytes."""
    rng = random.Random(24)
    out = tmp_path / "ds"
    n = KILL_SPEC.n_insertions
    outcomes = {"died": 0, "completed": 0, "reruns": 0}
    kills = 0
    for run in range(3 * KILLS):
        if kills == KILLS:
            break
        phase = "shutdown" if run % 10 == 9 else ("start-up", "mid-batch", "between")[run % 3]
        killer = {
            "start-up": lambda: Killer(rng, after_start_s=rng.uniform(0, 0.8)),
            "mid-batch": lambda: Killer(rng, after_shard_s=rng.uniform(0, 0.25)),
            "between": lambda: Killer(rng, at_shard=rng.randint(1, n - 1)),
            "shutdown": lambda: Killer(rng, at_shard=n),
        }[phase]()
        if out.exists():
            shutil.rmtree(out)
        err, before = None, set(child_pids(os.getpid()))
        with killer, hard_timeout(RUN_TIMEOUT_S):
            try:
                generate(KILL_SPEC, out, workers=2, on_progress=killer.on_progress)
            except GenerateError as e:
                err = e
        left = leftovers(before)
        for k in left:  # never leave them running, whatever the outcome
            os.kill(k, signal.SIGKILL)
        where = f"run {run} ({phase}, killed {killer.killed})"
        assert not left, f"{where}: processes left: {left}"
        kills += killer.killed is not None
        if err is None:
            assert snapshot(out) == kill_reference, f"{where}: completed with other bytes"
            outcomes["completed"] += 1
            continue
        assert killer.killed is not None, f"{where}: failed without a kill: {err}"
        m = DIED.fullmatch(str(err))
        assert m, f"{where}: {err}"
        _dataset_is_a_valid_prefix(out, kill_reference)
        named = [int(i) for i in m.group(1).split(", ")]
        assert not [i for i in named if (out / "data" / shard_name(i)).exists()], f"{where}: {err}"
        outcomes["died"] += 1
        if outcomes["died"] % 7 == 1:  # the 1st, 8th, 15th, ... failure: at least 3 reruns from 15 on
            with hard_timeout(RUN_TIMEOUT_S):
                generate(KILL_SPEC, out, workers=2)
            assert snapshot(out) == kill_reference, f"{where}: the rerun did not resume to the reference"
            outcomes["reruns"] += 1
    assert kills == KILLS, outcomes
    # not vacuous: many kills must hit a worker holding a batch (how many depends on the load: 27 of
    # 50 in one fresh-clone CI run, so half was too tight a guard), and the rerun must be checked
    assert outcomes["died"] >= 15 and outcomes["reruns"] >= 3, outcomes


# ------------------------------------------------------------------------------ train (the model writer)
@pytest.fixture(scope="module")
def two_models(tmp_path_factory):
    from estimation.lstm import Architecture
    from estimation.training import TrainSettings, load, train
    from tests.estimation.helpers import synthetic_dataset

    ds_dir = synthetic_dataset(tmp_path_factory.mktemp("faults") / "syn", n_insertions=3, n_steps=30)
    ds, ins = load(ds_dir)
    arch = Architecture(hidden_size=4, fc_size=4)
    return [train(ds, ins, arch, TrainSettings(seed=s, max_epochs=1, patience=1, tune_ekf=False, threads=1)) for s in (0, 1)]


@pytest.mark.parametrize("kind", KINDS)
def test_train_leaves_the_old_model_or_the_new_one(two_models, tmp_path, monkeypatch, kind):
    from estimation.modeldir import load_model_dir
    from estimation.training import write_model

    old, new = two_models
    out = tmp_path / "model"
    write_model(out, new)
    new_state = snapshot(out)
    shutil.rmtree(out)

    def prepare():
        if out.exists():
            shutil.rmtree(out)
        write_model(out, old)

    old_state = (prepare(), snapshot(out))[1]

    def check(k):
        assert snapshot(out) in (old_state, new_state), f"{kind} call {k} left a mix"
        load_model_dir(out)

    each_fault(monkeypatch, kind, prepare, lambda: write_model(out, new), check)


# ------------------------------------------------------------------------------ evaluate
@pytest.mark.parametrize("kind", KINDS)
def test_evaluate_leaves_the_old_evaluation_or_the_new_one(tmp_path, monkeypatch, kind):
    # without recordings: a .rrd's bytes differ between identical runs (rerun stamps them)
    spec_old, spec_new = (EvaluateSpec.create("gelatin", seed=s, n_trials=1, estimators=("rigid",), figures=False,
                                              recordings=False, workspace=SHALLOW) for s in (0, 1))
    out = tmp_path / "eval"

    def state():
        s = snapshot(out)
        if s and "results.json" in s:  # wall_s differs between runs: compare what was computed
            import json

            r = json.loads(s["results.json"])
            r.pop("wall_s")
            s["results.json"] = r
        return s

    evaluate(spec_new, out)
    new_state = state()
    shutil.rmtree(out)

    def prepare():
        if out.exists():
            shutil.rmtree(out)
        evaluate(spec_old, out)

    old_state = (prepare(), state())[1]

    def check(k):
        now = state()
        assert now in (old_state, new_state), f"{kind} call {k} left a mix"

    each_fault(monkeypatch, kind, prepare, lambda: evaluate(spec_new, out), check)


# ------------------------------------------------------------------------------ the command line
def _cli(*args):
    from needle_mj.cli.app import app

    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.mark.parametrize("err,reason", [(errno.ENOSPC, "No space left on device"), (errno.EROFS, "Read-only file system")])
def test_write_failures_are_one_line_naming_the_path(tmp_path, monkeypatch, err, reason):
    """Issue 14, defect 4: a full disk or a read-only file system gave a traceback."""
    import tests.estimation.helpers as h

    syn = h.synthetic_dataset(tmp_path / "syn", n_insertions=3, n_steps=30)
    partial = tmp_path / "partial"
    generate(GenerateSpec.create("gelatin", seed=0, n_insertions=2), partial)
    (partial / "data" / shard_name(1)).unlink()
    cases = {
        "generate": ["generate", "--tissue", "gelatin", "--insertions", "1", "--seed", "0", "--out", tmp_path / "g"],
        "generate resume": ["generate", "--tissue", "gelatin", "--insertions", "2", "--seed", "0", "--out", partial],
        "reproduce": ["reproduce", "--quick", "--out", tmp_path / "r"],
        "train": ["train", syn, "--out", tmp_path / "m", "--epochs", "1", "--no-tune-ekf", "--threads", "1",
                  "--hidden-size", "4"],
        "evaluate": ["evaluate", "--tissue", "gelatin", "--trials", "1", "--estimators", "rigid", "--no-recordings",
                     "--no-figures", "--out", tmp_path / "e"],
        "demo": ["demo", "--insertions", "1", "--depth-mm", "10", "--out", tmp_path / "d"],
    }
    for name, args in cases.items():
        with monkeypatch.context() as m:
            Faults(m, "replace", at=1, err=err)
            res = _cli(*args)
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.exit_code == 2, (name, res.stderr, res.exception)
        assert len(lines) == 1 and lines[0].startswith("error:") and reason in lines[0] and str(tmp_path) in lines[0], \
            (name, res.stderr)


def test_an_os_error_before_the_run_is_an_output_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="is a file"):
        with publishing(blocker / "out", WRITER):
            pass
    assert blocker.read_text() == "x"


# ------------------------------------------------------------------------------ issue 24: write faults, from the command line
_FULL_DISK = '''
import builtins, errno, io, os, sys
under = os.path.abspath(sys.argv.pop(1))
real_open = io.open

class Full:
    """A file on a full disk: it opens, and its first write fails as write(2) does (ENOSPC, no name)."""
    def __init__(self, f):
        self._f = f
    def write(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")
    def __enter__(self):
        return self
    def __exit__(self, *exc):
        self._f.close()
    def __getattr__(self, name):
        return getattr(self._f, name)

def fake_open(file, mode="r", *a, **k):
    f = real_open(file, mode, *a, **k)
    inside = isinstance(file, (str, os.PathLike)) and os.path.abspath(file).startswith(under + os.sep)
    return Full(f) if inside and any(c in mode for c in "wax+") else f

io.open = builtins.open = fake_open  # pathlib writes through io.open
from needle_mj.cli import main
sys.argv = ["needle-mj", *sys.argv[1:]]
main()
'''


def _needle_mj(*args, fsize=None, full_disk_under=None):
    """`needle-mj ARGS` in a subprocess, under a file-size limit in bytes (as `ulimit -f`: writes
    past it fail with EFBIG; Python ignores SIGXFSZ) or with a full disk under a directory."""
    import resource
    import subprocess
    import sys

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    cmd = [sys.executable, "-c", _FULL_DISK, str(full_disk_under)] if full_disk_under else [sys.executable, "-m", "needle_mj.cli"]
    return subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True, timeout=180,
                          preexec_fn=limit if fsize else None)


def _one_line_naming(res, path, reason):
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0] == f"error: cannot write {path}: {reason}", lines[0]


def test_evaluate_under_a_file_size_limit_ends_with_one_line_and_leaves_nothing(tmp_path):
    """Defect 4: `(ulimit -f 20; needle-mj evaluate ... --out x/ev)` hung in rerun's flush (2 of 7
    runs), deaf to SIGINT, and left a .tmp directory and the lock. Defect 7: on a full disk the
    rerun encoder's RuntimeError came out as a traceback."""
    x = tmp_path / "x"
    args = ["evaluate", "--trials", "1", "--estimators", "rigid", "--no-figures", "--out", x / "ev"]
    # numba's compiled kernels must be in its cache first: under the limit its cache files cannot be
    # written, and the first failed write would be the one reported (it names the run's directory)
    from tests.cli import invoke
    assert invoke(*args[:-1], tmp_path / "warm").returncode == 0
    _one_line_naming(_needle_mj(*args, fsize=20 * 1024), x / "ev" / "trial_000.rrd", "File too large")
    assert not x.exists() or list(x.iterdir()) == []  # no temporary directory, no lock file
    _one_line_naming(_needle_mj(*args, full_disk_under=tmp_path), x / "ev" / "trial_000.rrd", "No space left on device")
    assert not x.exists() or list(x.iterdir()) == []


@pytest.fixture(scope="module")
def small_inputs(tmp_path_factory):
    """A 3-insertion dataset and a model trained on it (1 epoch, the paper's layer sizes)."""
    from estimation.training import write_model
    from tests.estimation.helpers import synthetic_dataset

    d = tmp_path_factory.mktemp("write_faults")
    ds = synthetic_dataset(d / "syn", n_insertions=3, n_steps=30)
    from estimation.lstm import Architecture
    from estimation.training import TrainSettings, load, train

    write_model(d / "model", train(*load(ds), Architecture(), TrainSettings(max_epochs=1, patience=1, tune_ekf=False, threads=1)))
    return ds, d / "model"


def test_train_whose_weights_cannot_be_written_says_so_in_one_line(small_inputs, tmp_path):
    """Defect 8: a failed weights write (`ulimit -f`, a small tmpfs) was a SafetensorError traceback.
    Defect 18: a full disk said "cannot write: No space left on device", naming no file."""
    ds, _ = small_inputs
    args = ["train", ds, "--epochs", "1", "--no-tune-ekf", "--threads", "1"]
    # the paper's network: about 23 KiB of weights, past a 16 KiB limit (config.json is smaller)
    _one_line_naming(_needle_mj(*args, "--out", tmp_path / "m", fsize=16 * 1024), tmp_path / "m" / "weights.safetensors",
                     "File too large")
    _one_line_naming(_needle_mj(*args, "--out", tmp_path / "m", full_disk_under=tmp_path), tmp_path / "m" / "weights.safetensors",
                     "No space left on device")
    assert list(tmp_path.iterdir()) == []


def test_export_and_replay_on_a_full_disk_name_the_file(small_inputs, tmp_path):
    """Defect 18: `export` and `replay` on a full disk said "cannot write: No space left on device"."""
    ds, model = small_inputs
    _one_line_naming(_needle_mj("export", model, "--out", tmp_path / "roll.onnx", full_disk_under=tmp_path),
                     tmp_path / "roll.onnx", "No space left on device")
    _one_line_naming(_needle_mj("replay", ds, "--tissue", "gelatin", "--links", "8", "--play-width-rad", "1",
                                "--out", tmp_path / "rp", full_disk_under=tmp_path),
                     tmp_path / "rp" / "replay.json", "No space left on device")
    assert list(tmp_path.iterdir()) == []
