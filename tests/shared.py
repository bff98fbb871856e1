"""Expensive read-only fixtures built once per test run, whatever the number of xdist workers.

Under `pytest -n N` every worker is its own process with its own session, so a session-scoped
fixture would be built N times. `build_once` builds it in the run's common temporary root (the
parent of every worker's basetemp, fresh for each run) under a file lock: the first worker
builds, the others wait and reuse it. Without xdist it is a plain `mktemp`. What is shared must
not be written by the tests that use it (they copy it first).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

from filelock import FileLock

COMPLETE = ".built"


def build_once(tmp_path_factory, name: str, build: Callable[[Path], Path]) -> Path:
    """`build(directory)` writes into the empty `directory` and returns the fixture's path;
    return that path, built by this process or by another worker of the same run."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        return build(tmp_path_factory.mktemp(name))
    root = tmp_path_factory.getbasetemp().parent / "shared"
    root.mkdir(exist_ok=True)
    where, done = root / name, root / f"{name}{COMPLETE}"
    with FileLock(str(root / f"{name}.lock")):
        if not done.exists():
            # a worker that crashed mid-build left no marker: its half-made directory is ours
            # (inside this run's temporary root) to remove
            if where.exists():
                shutil.rmtree(where)
            where.mkdir()
            # the built path is recorded so that a builder returning a sub-path is honoured
            done.write_text(str(build(where)))
        return Path(done.read_text())
