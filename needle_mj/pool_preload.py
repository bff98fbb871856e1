"""Imported once by the worker pool's fork server (`needle_mj.workers.PRELOAD`) so that every
worker forked from it starts with the simulation core loaded.

A spawned worker spent about 2 s of CPU before its first job: ~1.5 s importing numpy, MuJoCo,
numba and the core, and ~0.6 s in numba's first compile-or-load, which imports its typing and
lowering tables (`load_additional_registries`) once per process. Both happen here, once; a
forked worker shares the pages. Nothing here starts a thread: the server must be
single-threaded to fork safely.
"""

from __future__ import annotations

import mujoco  # noqa: F401
import numpy  # noqa: F401
from numba.core.registry import cpu_target

import needle_mj.batch  # noqa: F401
import needle_mj.dataset  # noqa: F401
import needle_mj.kernels  # noqa: F401
import needle_mj.simulator  # noqa: F401

cpu_target.target_context.refresh()  # numba's once-per-process table import (see above)
