import os

# dm_control and MuJoCo rendering must not try to open a display in CI.
os.environ.setdefault("MUJOCO_GL", "egl")

# Under pytest-xdist (the README's `-n auto`) every core already runs a worker: BLAS and torch
# thread pools in them (torch defaults to one thread per core) would only oversubscribe the
# cores. The variables are read when numpy, torch or a child process starts. No test result
# depends on them: training sets its own torch thread count (TrainSettings.threads) and
# the worker pools' fork server sets the same variables for its workers (needle_mj.workers).
if os.environ.get("PYTEST_XDIST_WORKER") is not None:
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")


# ------------------------------------------------------------------------------ shared data
# Made once per run through the public API; under xdist one worker builds each and the others
# reuse it (tests.shared.build_once). Tests only read them (those that change one copy it).
# The estimator, evaluation, reproduce and command-line tests all use them, so they live here.
import pytest  # noqa: E402

from tests.estimation.helpers import open_loop_dataset, synthetic_dataset  # noqa: E402
from tests.shared import build_once  # noqa: E402


@pytest.fixture(scope="session")
def gel24(tmp_path_factory):
    """24 open-loop gelatin insertions (seed 0): the tiny training set."""
    return build_once(tmp_path_factory, "gel24", lambda d: open_loop_dataset(d, 24, seed=0))


@pytest.fixture(scope="session")
def gel_test(tmp_path_factory):
    """8 unseen open-loop gelatin insertions (seed 99)."""
    return build_once(tmp_path_factory, "gel_test", lambda d: open_loop_dataset(d, 8, seed=99))


@pytest.fixture(scope="session")
def gel6(tmp_path_factory):
    """6 short insertions, for CLI plumbing."""
    return build_once(tmp_path_factory, "gel6", lambda d: open_loop_dataset(d, 6, seed=5, depth_range_m=(0.02, 0.03)))


@pytest.fixture(scope="session")
def synthetic(tmp_path_factory):
    """Hand-made: true roll = α, orientation exactly S(η)·Rz(α)."""
    return build_once(tmp_path_factory, "syn", lambda d: synthetic_dataset(d, n_insertions=3, n_steps=200))


# A tiny trained model for the evaluation, reproduce and command-line tests: 5 closed-loop
# gelatin insertions, a small LSTM, two epochs. It is not a good estimator; these tests check
# plumbing and contracts.
def _build_tiny_model(root):
    from estimation.lstm import Architecture
    from estimation.training import TrainSettings, load, train, write_model
    from needle_mj.experiments.pipeline.generate import GenerateSpec, generate

    generate(GenerateSpec.create("gelatin", seed=7, n_insertions=5), root / "data")
    ds, insertions = load(root / "data")
    result = train(
        ds, insertions, Architecture(hidden_size=8, fc_size=8),
        TrainSettings(seed=0, max_epochs=2, patience=2, tune_ekf=False, threads=1),
    )
    return write_model(root / "model", result)


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    return build_once(tmp_path_factory, "tiny_model", _build_tiny_model)


# ------------------------------------------------------------------------------ xdist: slowest first
# Under `--dist worksteal` (the README's command) xdist hands worker i the i-th contiguous slice
# of the collected items (by count: N // k each), and a worker that runs dry steals from the
# *end* of another's queue. A long test therefore ends the run late if it sits in the middle of
# a slice: the 50-kill test took 584 s on its worker in the fresh-clone run before this hook,
# where the whole run took 1649 s (benchmarks/RESULTS.md, 2026-12-22 session 3). So the known
# long tests go to the front of the slices, each to the slice with the least expected time so
# far (longest first, LPT), and the rest fill the slices in their collected order.
#
# The weights are per-test times in seconds (setup + call), from the warm run of
# benchmarks/RESULTS.md 2026-12-22 session 4 (fork-server workers, AMD EPYC): only their order
# matters. A group runs back to back on one worker because its tests share a module fixture,
# built once per worker: the Ray tests' local cluster (`ray_local`, ~9 s to start) was started on
# both workers when its tests were split. A renamed test only loses its place; nothing is skipped
# or deselected, and without xdist (or with another --dist) the order is pytest's own.
KNOWN_SLOW: tuple[tuple[float, tuple[str, ...]], ...] = (
    (46, ("tests/needle_mj/test_faults.py::test_a_worker_killed_at_any_point_stops_the_run_with_one_line_and_the_rerun_completes",)),
    (46, ("tests/needle_mj/experiments/realdata/test_calibrate.py::test_calibration_recovers_the_identifiable_parameters_within_10_percent",
          "tests/needle_mj/experiments/realdata/test_calibrate.py::test_written_preset_loads_and_replays_with_its_calibration_record")),
    (40, ("tests/needle_mj/experiments/pipeline/test_generate.py::test_ray_backend_writes_identical_bytes",
          "tests/needle_mj/experiments/pipeline/test_generate.py::test_cli_joins_an_existing_ray_cluster",
          "tests/needle_mj/experiments/pipeline/test_generate.py::test_the_ray_probe_accepts_a_gcs_and_refuses_a_closed_connection",
          "tests/needle_mj/experiments/pipeline/test_generate.py::test_a_dead_ray_actor_stops_the_run_with_one_line")),
    (30, ("tests/needle_mj/experiments/realdata/test_calibrate.py::test_calibration_recovers_the_presliding_angle",)),
    (18, ("tests/needle_mj/experiments/realdata/test_learning_curve.py::test_cli_with_workers_and_an_ensemble_and_its_refusals",
          "tests/needle_mj/experiments/realdata/test_learning_curve.py::test_a_sim_dataset_is_pretrained_into_the_output_directory")),
    (16, ("tests/needle_mj/experiments/pipeline/test_reproduce.py::test_a_stale_tissue_result_is_redone",)),
    (14, ("tests/needle_mj/test_faults.py::test_train_whose_weights_cannot_be_written_says_so_in_one_line",)),
    (12, ("tests/needle_mj/experiments/pipeline/test_generate.py::test_a_ray_address_that_answers_nothing_or_http_fails_within_seconds_in_one_line",)),
    (11, ("tests/needle_mj/experiments/pipeline/test_reproduce.py::test_every_stage_runs_and_writes_its_outputs",)),
)


def slowest_first(items: list, n_workers: int) -> list:
    """`items` reordered so that xdist's worksteal slices (N // n_workers each, in order) each
    start with their share of KNOWN_SLOW (see above)."""
    where = {item.nodeid: i for i, item in enumerate(items)}
    slices: list[list[int]] = [[] for _ in range(n_workers)]
    load = [0.0] * n_workers
    for seconds, group in sorted(KNOWN_SLOW, key=lambda g: -g[0]):
        found = [where[nodeid] for nodeid in group if nodeid in where]
        if found:
            w = min(range(n_workers), key=lambda j: (load[j], j))
            slices[w] += found
            load[w] += seconds
    moved = {i for s in slices for i in s}
    rest = iter(i for i in range(len(items)) if i not in moved)
    order: list[int] = []
    remaining = len(items)
    for w, front in enumerate(slices):
        size = remaining // (n_workers - w)  # xdist's split (WorkStealingScheduling.check_schedule)
        remaining -= size
        order += front
        order += [next(rest) for _ in range(max(0, size - len(front)))]
    order += list(rest)  # (only if the fronts outgrew their slices)
    return [items[i] for i in order]


def pytest_collection_modifyitems(config, items):
    # Collection runs on the workers, and each must hold the same order (xdist compares them):
    # slowest_first is a pure function of the items. A worker sees `--dist` as "no" (xdist
    # resets it there), so the order is changed under any --dist; only worksteal's slices are
    # what it is made for, and any order runs the same tests.
    n_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if os.environ.get("PYTEST_XDIST_WORKER") is not None and n_workers > 1:
        items[:] = slowest_first(items, n_workers)
