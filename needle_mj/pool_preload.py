"""Imported once by the worker pool's fork server (`needle_mj.workers.PRELOAD`) so that every
worker forked from it starts with the simulation core loaded.

A spawned worker spent about 2 s of CPU before its first job: ~1.5 s importing numpy, MuJoCo,
numba and the core, and ~0.6 s in numba's first compile-or-load, which imports its typing and
lowering tables (`load_additional_registries`) once per process. Both happen here, once; a
forked worker shares the pages.

The workers' environment is set here, before numpy and MuJoCo load, rather than by the driver
around the server's start: so a server that multiprocessing restarts on its own gets it too.
(The driver sets only the server's path, once per process: `workers.worker_context`.) Ctrl-C is ignored from
the first line (the server ignores it anyway once its imports are done; the driver handles it).
Nothing here may fail the server: whatever cannot be imported, the workers import themselves.
"""

from __future__ import annotations

import os
import signal

signal.signal(signal.SIGINT, signal.SIG_IGN)


def _set_worker_environment() -> None:
    from needle_mj.workers import WORKER_ENV  # stdlib only: cheap, and the one place the values live

    for key, value in WORKER_ENV.items():
        os.environ.setdefault(key, value)
    os.environ["MUJOCO_GL"] = "disable"


def _preload() -> None:
    import mujoco  # noqa: F401
    import numpy  # noqa: F401
    from numba.core.registry import cpu_target

    import needle_mj.batch  # noqa: F401
    import needle_mj.dataset  # noqa: F401
    import needle_mj.kernels  # noqa: F401
    import needle_mj.simulator  # noqa: F401

    cpu_target.target_context.refresh()  # numba's once-per-process table import (see above)


try:
    _set_worker_environment()
    _preload()
except Exception:  # noqa: BLE001 (a failed preload only costs the workers their own imports)
    pass
