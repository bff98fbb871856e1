import os

# dm_control and MuJoCo rendering must not try to open a display in CI.
os.environ.setdefault("MUJOCO_GL", "egl")

# Under pytest-xdist (the README's `-n auto`) every core already runs a worker: BLAS and torch
# thread pools in them (torch defaults to one thread per core) would only oversubscribe the
# cores. The variables are read when numpy, torch or a child process starts. No test result
# depends on them: training sets its own torch thread count (TrainSettings.threads) and
# generate's pool workers set the same variables for themselves.
if os.environ.get("PYTEST_XDIST_WORKER") is not None:
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")
