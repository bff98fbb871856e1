"""Dataset generation: N closed-loop insertions with the oracle estimator in the loop.

This is how the paper collected its training data (Emerson et al. 2020): sliding-mode
steering to targets drawn uniformly in the reachable workspace, with the embedded 6-DOF EM
sensor as the estimate the controller acts on.

    spec = GenerateSpec.create("gelatin", seed=0, n_insertions=270)
    report = generate(spec, "runs/gel270", workers=2)           # or backend="ray"
    ds = read_dataset("runs/gel270")

Determinism. Insertion i depends only on the spec and on `child(seed, i)`: its tissue draw
and sensor noise come from that SeedSequence's streams (`Simulator.reset`), its target from
its "targets" stream. So the dataset is the same, byte for byte, whatever the worker count,
the backend or the order the insertions finish in, and a resumed run equals an
uninterrupted one.

Output (docs/design.md "Contract"): DIR/manifest.json, written first, with
the full parameters; then one shard per insertion, DIR/data/insertion_000042.parquet, each
written atomically by the driver process. A shard therefore either exists whole or not at
all, and resuming is skipping the shards that exist. A request whose manifest differs from
the one at DIR (another tissue, seed, count, parameter or generator version) is refused
before anything is touched.

Safety (issue 14). The whole run holds `needle_mj.io.output_lock(DIR)`: a second run into
the same DIR fails at once, naming the holder's pid. Every shard carries the spec's
fingerprint (`GenerateSpec.fingerprint`, a hash of the manifest) and its insertion index
in its Parquet metadata, and a resume refuses a shard whose fingerprint or index is not
this manifest's (a shard written before fingerprints existed is checked by its target).
The local pool (`needle_mj.workers`) stops the run with one line naming the insertions a
dead worker held, and its workers exit when the driver dies. A Ray address that does not
answer as a Ray cluster is refused within `RAY_PROBE_TIMEOUT_S`.

Domain randomization (`randomize=True`, `--randomize`). Insertion i also draws its own
friction scale, sensor-noise scale, coil setback, actuator latency and carried twist
(pre-wind) from the ranges of
the preset's `[randomize]` table (`RunSpec.draws`, the "randomize" stream of
`child(seed, i)`, so no other stream changes). The manifest then records the ranges and
each shard its draws (`SHARD_RANDOMIZE_KEY`); off, nothing changes, byte for byte. Each
randomized insertion builds its own Simulator and steps alone (its model differs).

Batches. Each worker steps a batch of up to `BATCH_INSERTIONS` insertions together
(`simulate_batch`: lockstep closed loop, MuJoCo batched in C, vectorised friction,
kinematics and sensors); the driver writes their shards as each batch comes back.

Backends. "local": one process (workers = 1) or a pool of worker processes
(`needle_mj.workers`), each holding Simulators that it resets per batch. "ray": one actor per worker on a Ray cluster (the
one at `address`, or a local one started with num_cpus = workers); workers send the columns
back, so the cluster needs no shared file system, but it needs this package installed at
the same version (checked).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import Field

from control.sliding_mode import SlidingModeConfig, SlidingModeController
from control.targets import Workspace
from estimation.base import OracleEstimator
from needle_mj import __version__
from needle_mj import constants as C
from needle_mj.config import NeedleParams, NumericsParams, SensorParams, SetupParams, TissuePreset
from needle_mj.dataset import (
    COLUMN_UNITS,
    Dataset,
    DatasetError,
    ResumePlan,
    is_stale_temporary,
    make_manifest,
    not_a_dataset,
    observations_to_columns,
    plan_resume,
    prepare_dataset_dir,
    read_manifest,
    shard_index,
    shard_name,
)
from needle_mj.experiments.pipeline.runner import InsertionSummary, count_reversals, run_batch
from needle_mj.experiments.pipeline.runspec import DEFAULT_CURVATURE_MARGIN_SIGMAS, RunSpec
from needle_mj.io import OutputError, atomic_path, check_output_path, os_error_line, output_lock
from needle_mj.simulator import Simulator
from needle_mj.workers import WorkerDied, WorkerFailed, run_jobs

ESTIMATOR = "oracle"
"""The estimator in the loop while generating: the 6-DOF sensor, as in the paper."""

MAX_INSERTIONS = 1_000_000
BACKENDS = ("local", "ray")


class GenerateError(ValueError):
    """A generation request that cannot be carried out; the message is one line."""


# ------------------------------------------------------------------------------ the request
class GenerateSpec(RunSpec):
    """Everything that determines a dataset's content (and nothing that does not: worker
    count and backend are not here): the shared run fields (`RunSpec`: tissue, seed, needle,
    setup, sensor, numerics, controller, workspace, curvature margin), the count and the
    randomization. Build it with `GenerateSpec.create`."""

    Error: ClassVar[type[ValueError]] = GenerateError

    n_insertions: Annotated[int, Field(ge=1, le=MAX_INSERTIONS)]

    @classmethod
    def create(
        cls,
        tissue: str | Path | TissuePreset,
        seed: int,
        n_insertions: int,
        *,
        needle: NeedleParams | None = None,
        setup: SetupParams | None = None,
        sensor: SensorParams | None = None,
        numerics: NumericsParams | None = None,
        controller: SlidingModeConfig | None = None,
        workspace: Workspace | None = None,
        curvature_margin_sigmas: float = DEFAULT_CURVATURE_MARGIN_SIGMAS,
        randomize: bool = False,
    ) -> "GenerateSpec":
        """Resolve the defaults (`RunSpec.shared_fields`). randomize: draw each insertion's
        parameters from the preset's `[randomize]` ranges. Raises ConfigError / ValueError
        with one line on a bad value."""
        preset = cls.load_preset(tissue)
        ranges = preset.randomize
        if randomize and ranges is None:
            raise GenerateError(f"tissue {preset.name!r} declares no randomize ranges; "
                                "add a randomize table to the preset or leave out --randomize")
        preset = preset.model_copy(update={"randomize": None})  # the ranges live in the spec
        seed = cls.checked_seed(seed)
        n_insertions = cls.checked_count(n_insertions, "insertions", MAX_INSERTIONS)
        shared = cls.shared_fields(preset, seed, needle=needle, setup=setup, sensor=sensor, numerics=numerics,
                                   controller=controller, workspace=workspace,
                                   curvature_margin_sigmas=curvature_margin_sigmas)
        return cls(**shared, n_insertions=n_insertions, randomize=ranges if randomize else None).checked_ranges()

    def manifest(self) -> dict[str, Any]:
        """The dataset manifest (docs/design.md), with the full parameters of this request."""
        params = {
            "needle": self.needle.model_dump(mode="json"),
            "setup": self.setup.model_dump(mode="json"),
            "sensor": self.sensor.model_dump(mode="json"),
            "tissue": self.tissue.model_dump(mode="json", by_alias=True),
            "numerics": self.numerics.model_dump(mode="json"),
            "controller": {"law": "sliding_mode_rucker2013", **self.controller.model_dump(mode="json")},
            "targets": {
                "workspace": self.workspace_record(),
                "distribution": "uniform in volume in the workspace, rejected unless reachable",
                "curvature_margin_sigmas": self.curvature_margin_sigmas,
                "curvature_floor_per_m": self.curvature_floor_per_m,
                "alignment_lead_m": self.alignment_lead_m,
            },
            "estimator": ESTIMATOR,
        }
        if self.randomize is not None:  # only when on, so that manifests without it still match
            rz = params["randomize"] = {
                "ranges": {k: list(v) for k, v in self.randomize.declared().items()},
                "distribution": "per insertion, from the 'randomize' stream of its SeedSequence: scales "
                "log-uniform, coil_setback_m uniform, actuator_latency_steps uniform integer (inclusive)",
                "applies": "friction_scale x tissue and channel Coulomb friction; sensor_noise_scale x every "
                "tracker RMS; coil_setback_m and actuator_latency_steps replace the sensor's and setup's",
            }
            if self.randomize.prewind_rad is not None:  # (only then: earlier randomized manifests still match)
                rz["distribution"] += "; prewind_rad uniform"
                rz["applies"] += "; prewind_rad replaces the setup's (the twist carried into the insertion)"
            if self.randomize.roll_offset_rad is not None:
                rz["distribution"] += "; roll_offset_rad uniform"
                rz["applies"] += "; roll_offset_rad replaces the sensor's (the coil's roll against the bending direction)"
            if self.randomize.curvature_scale is not None:
                rz["distribution"] += "; curvature_scale log-uniform"
                rz["applies"] += "; curvature_scale x the tissue's mean curvature (the spread between insertions on top)"
            if self.randomize.tissue_stiffness_scale is not None:
                rz["distribution"] += "; tissue_stiffness_scale log-uniform"
                rz["applies"] += "; tissue_stiffness_scale x the tissue's shear stiffness (its grip's presliding_rad divided by it)"
        return make_manifest(
            tissue=self.tissue.name,
            seed=self.seed,
            n_insertions=self.n_insertions,
            params=params,
            generator_version=__version__,
            rate_hz=C.CONTROL_RATE_HZ,
            extra={
                "seeding": "insertion i runs with numpy SeedSequence(entropy=seed, spawn_key=(i,)) "
                "(needle_mj.seeding.child); its target comes from that sequence's 'targets' stream"
            },
        )

    def fingerprint(self) -> str:
        """SHA-256 of the manifest (seed, count, every parameter, generator version): stored
        in each shard so that a resume can tell that the shard belongs to this dataset."""
        text = json.dumps(self.manifest(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


# ------------------------------------------------------------------------------ insertions
BATCH_INSERTIONS = 16
"""Insertions a worker steps together (`simulate_batch`). More amortise the batch's fixed
cost per period over more insertions; fewer lose less work to an interrupt and balance the
workers better. It never changes the dataset: an insertion's result does not depend on its
batch (needle_mj/batch.py)."""


def simulate_insertion(spec: GenerateSpec, index: int, sim: Simulator | None = None) -> tuple[dict[str, np.ndarray], InsertionSummary]:
    """Run insertion `index` of `spec` and return its shard columns and summary. `sim`, if
    given, must have been built from the same spec; it is reset here (a reused simulator
    gives the same result as a fresh one). A randomized spec builds the insertion's own."""
    return simulate_batch(spec, [index], None if sim is None else [sim])[0]


def simulate_batch(
    spec: GenerateSpec, indices: Sequence[int], sims: Sequence[Simulator] | None = None, threads: int = 1,
) -> list[tuple[dict[str, np.ndarray], InsertionSummary]]:
    """Run insertions `indices` of `spec` together (closed loop, lockstep, batched physics)
    and return each one's shard columns and summary, in the order of `indices`. `sims`, if
    given, holds at least len(indices) simulators built from the same spec; they are reset
    here. Each result equals `simulate_insertion(spec, index)`, whatever the batch."""
    indices = [int(i) for i in indices]
    for index in indices:
        if not 0 <= index < spec.n_insertions:
            raise IndexError(f"insertion {index} is outside 0–{spec.n_insertions - 1}")
    if spec.randomize is not None:
        # every insertion has its own parameters and so its own model: `run_batch` then steps
        # each Simulator alone (BatchSimulator needs equal parameters); the given ones are unused
        sims = [spec.simulator(i) for i in indices]
    elif sims is None:
        sims = [spec.simulator() for _ in indices]
    elif len(sims) < len(indices):
        raise ValueError(f"need {len(indices)} simulators, got {len(sims)}")
    targets = np.array([spec.target(i) for i in indices]).reshape(len(indices), 3)
    records = run_batch(  # the vectorised oracle: the same bits as one OracleEstimator per insertion
        list(sims[: len(indices)]), OracleEstimator().batch(len(indices)), targets, [spec.insertion_seed(i) for i in indices],
        SlidingModeController(spec.controller), threads=threads,
    )
    return [(observations_to_columns(i, r.observations, t, r.u_roll_command_rad_per_s), r.summary)
            for i, r, t in zip(indices, records, targets)]


def chunk_indices(pending: Sequence[int], workers: int, batch: int = BATCH_INSERTIONS) -> list[list[int]]:
    """Split the pending insertions into batches for `workers` workers: at most `batch` each,
    and at least two per worker while there are enough, so that the workers stay busy and
    an interrupt loses little."""
    pending = list(pending)
    size = max(1, min(batch, -(-len(pending) // (2 * max(workers, 1)))))
    return [pending[k:k + size] for k in range(0, len(pending), size)]


# workers: Simulators built once per process from the spec it was started with, reused
_WORKER: dict[str, Any] = {}


def _worker_init(spec: GenerateSpec) -> None:
    _WORKER["spec"] = spec
    _WORKER["sims"] = []


def _worker_run(indices: list[int]) -> list[tuple[int, dict[str, np.ndarray], InsertionSummary]]:
    spec, sims = _WORKER["spec"], _WORKER["sims"]
    while spec.randomize is None and len(sims) < len(indices):
        sims.append(spec.simulator())
    return [(i, cols, summary) for i, (cols, summary) in zip(indices, simulate_batch(spec, indices, sims))]


class _RayWorker:
    """Body of the Ray actor (wrapped with `ray.remote` at run time, so that importing this
    module does not import Ray)."""

    def __init__(self, spec: GenerateSpec):
        _worker_init(spec)

    def version(self) -> str:
        return __version__

    def run(self, indices: list[int]) -> list[tuple[int, dict[str, np.ndarray], InsertionSummary]]:
        return _worker_run(indices)


# ------------------------------------------------------------------------------ the output dir
@dataclass(frozen=True)
class OutputPlan:
    """What a request will do at its output directory: which insertions are still to run."""

    out: Path
    pending: list[int]
    n_existing: int
    resumed: bool


def plan_output(spec: GenerateSpec, out: str | Path) -> OutputPlan:
    """Check `out` against the request without touching it (`needle_mj.dataset.plan_resume`,
    the rule every dataset writer shares). Raises GenerateError (one line) for an output that
    is not a directory, a non-empty directory that holds no dataset, a different dataset, a
    corrupt manifest or shard, or a shard that does not belong to this request."""
    fingerprint = spec.fingerprint()

    def belongs(shard: Path, index: int, cols: dict[str, np.ndarray]) -> None:
        if not set(COLUMN_UNITS) <= set(cols):  # read_shard checks this too; kept explicit
            raise GenerateError(f"{shard} lacks contract columns; delete it and rerun")
        _check_shard_belongs(spec, fingerprint, shard, index, cols)

    try:
        plan = plan_resume(out, spec.manifest(), range(spec.n_insertions),
                           what=f"this dataset of {spec.n_insertions} insertions", check_shard=belongs)
    except DatasetError as err:
        raise GenerateError(str(err)) from None
    pending = [i for i in range(spec.n_insertions) if i not in plan.done]
    return OutputPlan(plan.out, pending, len(plan.done), plan.resumed)


SHARD_FINGERPRINT_KEY = b"needle_mj.fingerprint"
SHARD_INSERTION_KEY = b"needle_mj.insertion"
"""Parquet key-value metadata of every shard `generate` writes: the spec's fingerprint and
the insertion index, checked on resume."""
SHARD_RANDOMIZE_KEY = b"needle_mj.randomize"
"""Parquet metadata of a randomized shard only: its insertion's drawn parameters as JSON
(`RunSpec.draws`, SI units), checked on resume."""


def shard_draws(path: str | Path) -> dict[str, float | int]:
    """The randomized parameters a shard was generated with ({} for an unrandomized one)."""
    raw = shard_metadata(path).get(SHARD_RANDOMIZE_KEY)
    return {} if raw is None else json.loads(raw)


def shard_metadata(path: str | Path) -> dict[bytes, bytes]:
    """The key-value metadata of a Parquet shard (its footer only)."""
    import pyarrow.parquet as pq

    return dict(pq.read_schema(path).metadata or {})


def write_generated_shard(path: Path, cols: dict[str, np.ndarray], index: int, fingerprint: str,
                          draws: dict[str, float | int] | None = None) -> None:
    """Write one shard atomically, with the fingerprint of its spec and its insertion index
    (and, randomized, its drawn parameters) in the Parquet metadata. The bytes depend only on
    the columns and the spec, so they are the same for any worker count or backend."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({k: pa.array(np.asarray(v)) for k, v in cols.items()})
    table = table.replace_schema_metadata({
        **(table.schema.metadata or {}),
        SHARD_FINGERPRINT_KEY: fingerprint.encode(), SHARD_INSERTION_KEY: str(int(index)).encode(),
        **({SHARD_RANDOMIZE_KEY: json.dumps(draws, sort_keys=True).encode()} if draws else {}),
    })
    with atomic_path(path) as tmp:
        try:
            pq.write_table(table, tmp, compression="zstd")
        except OSError as err:  # pyarrow's errors name no file (e.g. a full disk)
            raise OSError(err.errno, (err.strerror or str(err)).splitlines()[0], str(path)) from None


def _check_shard_belongs(spec: GenerateSpec, fingerprint: str, shard: Path, index: int, cols: dict[str, np.ndarray]) -> None:
    """Refuse a shard written for another request: its stored fingerprint or index differs
    (or, for a shard written before shards carried them, its target is not this seed's)."""
    try:
        meta = shard_metadata(shard)
    except Exception as err:  # pyarrow raises several types for damaged files
        raise GenerateError(f"corrupt shard {shard}: {str(err).splitlines()[0] if str(err) else type(err).__name__}") from None
    hint = "refusing to resume: delete it and rerun to regenerate that insertion, or choose another --out"
    if SHARD_FINGERPRINT_KEY in meta:
        if meta[SHARD_FINGERPRINT_KEY] != fingerprint.encode():
            raise GenerateError(f"{shard} was written for another request (its fingerprint is not this manifest's); {hint}")
        if meta.get(SHARD_INSERTION_KEY) != str(index).encode():
            raise GenerateError(f"{shard} holds insertion {meta.get(SHARD_INSERTION_KEY, b'?').decode(errors='replace')}, "
                                f"not {index}; {hint}")
        want = json.dumps(spec.draws(index), sort_keys=True).encode() if spec.randomize is not None else None
        if meta.get(SHARD_RANDOMIZE_KEY) != want:
            raise GenerateError(f"{shard} was generated with other randomized parameters than insertion {index}'s; {hint}")
        return
    want = spec.target(index)
    got = np.array([cols["target_x"][0], cols["target_y"][0], cols["target_z"][0]])
    if not np.array_equal(got, want):
        raise GenerateError(f"{shard} has no fingerprint and its target is not insertion {index}'s for seed {spec.seed}; {hint}")


def remove_dataset(out: str | Path) -> list[str]:
    """Delete a dataset that `generate` wrote at `out`: only its manifest, its shards and
    their stale temporaries (by their names), then data/ and `out` if empty. Anything else
    stays. Returns what was left, relative to `out`. Caller holds `output_lock(out)`."""
    out = Path(out)
    if out.is_symlink() or not out.is_dir():
        return [out.name]
    try:
        if read_manifest(out)["generator"].get("name") != "needle-mj":
            return sorted(p.name for p in out.iterdir())
    except (DatasetError, AttributeError, TypeError):
        return sorted(p.name for p in out.iterdir())  # not a dataset of ours: nothing is deleted
    data = out / "data"
    if data.is_dir() and not data.is_symlink():
        for p in data.iterdir():
            ours = shard_index(p.name) is not None or is_stale_temporary(p.name)
            if ours and p.is_file() and not p.is_symlink():
                p.unlink()
        if not any(data.iterdir()):
            data.rmdir()
    mf = out / "manifest.json"
    if mf.is_file() and not mf.is_symlink():
        mf.unlink()
    left = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    if not left:
        out.rmdir()
    return left


def _prepare_output(spec: GenerateSpec, plan: OutputPlan) -> None:
    """The directory, the manifest (first, before any shard) and data/; on failure nothing
    this call created is left behind (`needle_mj.dataset.prepare_dataset_dir`)."""
    done = frozenset(range(spec.n_insertions)) - frozenset(plan.pending)
    try:
        prepare_dataset_dir(ResumePlan(plan.out, done, plan.resumed), spec.manifest())
    except OSError as err:
        msg = os_error_line(err) if err.filename else f"cannot write to --out {plan.out}: {err.strerror or err}"
        raise GenerateError(msg) from None


# ------------------------------------------------------------------------------ running
@dataclass(frozen=True)
class GenerateReport:
    """What a call to `generate` did. summaries: those of the insertions run by this call."""

    out: Path
    n_insertions: int
    n_skipped: int
    n_written: int
    wall_s: float
    backend: str
    workers: int
    summaries: dict[int, InsertionSummary]


ProgressCallback = Callable[[int, int, int | None], None]
"""on_progress(done, total, index): called once at the start (index None) and after each
written shard."""


def generate(
    spec: GenerateSpec,
    out: str | Path,
    *,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    on_progress: ProgressCallback | None = None,
) -> GenerateReport:
    """Generate (or resume) the dataset of `spec` at `out`. See the module docstring.

    workers: processes (local) or actors (ray); default 1 for local, the cluster's CPUs for
    Ray. address: an existing Ray cluster ("auto", "host:port" or "ray://host:port"); only
    with backend="ray". Raises GenerateError (one line) on a bad request; on an interrupt
    or a failure the shards written so far stay, and rerunning resumes.
    """
    if backend not in BACKENDS:
        raise GenerateError(f"unknown backend {backend!r}: choose local or ray")
    if address is not None and backend != "ray":
        raise GenerateError("--address needs --backend ray")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1):
        raise GenerateError(f"workers must be a positive integer, got {workers!r}")
    t0 = time.perf_counter()
    if address is not None:
        probe_ray_address(address)  # before --out is touched, and before Ray is imported
    try:
        check_output_path(out, ours=not_a_dataset)  # the whole path, before anything is made
        with output_lock(out):  # the whole run: a second writer fails at once, naming this pid
            return _generate_locked(spec, Path(out), workers, backend, address, on_progress, t0)
    except OutputError as err:
        raise GenerateError(str(err)) from None


def _generate_locked(spec: GenerateSpec, out: Path, workers: int | None, backend: str, address: str | None,
                     on_progress: ProgressCallback | None, t0: float) -> GenerateReport:
    plan = plan_output(spec, out)
    _prepare_output(spec, plan)
    total = spec.n_insertions
    done = plan.n_existing
    summaries: dict[int, InsertionSummary] = {}
    fingerprint = spec.fingerprint()
    if on_progress:
        on_progress(done, total, None)

    def emit(index: int, cols: dict[str, np.ndarray], summary: InsertionSummary) -> None:
        nonlocal done
        write_generated_shard(plan.out / "data" / shard_name(index), cols, index, fingerprint, spec.draws(index))
        summaries[index] = summary
        done += 1
        if on_progress:
            on_progress(done, total, index)

    used = 0
    if plan.pending:
        if backend == "local":
            used = min(workers or 1, len(plan.pending))
            _run_local(spec, plan.pending, used, emit)
        else:
            used = _run_ray(spec, plan.pending, workers, address, emit)
    return GenerateReport(
        out=plan.out, n_insertions=total, n_skipped=plan.n_existing, n_written=len(summaries),
        wall_s=time.perf_counter() - t0, backend=backend, workers=used, summaries=summaries,
    )


def _run_local(spec: GenerateSpec, pending: Sequence[int], workers: int, emit) -> None:
    if workers == 1:
        _worker_init(spec)
        try:
            for chunk in chunk_indices(pending, 1):
                for index, cols, summary in _worker_run(chunk):
                    emit(index, cols, summary)
        finally:
            _WORKER.clear()
        return

    def on_result(chunk, results) -> None:
        for result in results:
            emit(*result)

    try:  # the workers run single-threaded BLAS and no GL (needle_mj.workers.WORKER_ENV)
        run_jobs(_worker_run, chunk_indices(pending, workers), on_result, workers=workers,
                 initializer=_worker_init, initargs=(spec,), describe=_insertions)
    except WorkerDied as err:
        raise GenerateError(f"{err}; the shards written so far are kept: rerun to resume") from None
    except WorkerFailed as err:
        if isinstance(err.exception, GenerateError):
            raise err.exception from None
        raise GenerateError(f"an insertion failed in a worker: {err.type_name}: {err.line}") from None


def _insertions(chunk: Sequence[int]) -> str:
    return "insertion(s) " + ", ".join(str(i) for i in chunk)


RAY_PROBE_TIMEOUT_S = 10.0
"""How long a Ray cluster's address gets to accept a TCP connection and answer as a gRPC
server before it is refused: ray.init itself retries an unreachable address for many
minutes, waits forever on one that accepts and stays silent, and spends 20 s printing
errors on one that speaks another protocol."""

_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])  # + an empty SETTINGS frame
_HTTP2_SETTINGS = 4


def probe_ray_address(address: str, timeout_s: float = RAY_PROBE_TIMEOUT_S) -> None:
    """Refuse, within `timeout_s` in all, a Ray address (host:port or ray://host:port) that
    does not accept a TCP connection or does not answer as a gRPC server does: both Ray's GCS
    and its client server speak gRPC, i.e. HTTP/2, whose server opens with a SETTINGS frame
    after the client's preface. "auto" is resolved by Ray itself (from the local session
    file, failing at once when there is none). With RAY_USE_TLS set the peer expects TLS
    first, so only the TCP connection is checked."""
    import socket

    if address == "auto":
        return
    hostport = address[len("ray://"):] if address.startswith("ray://") else address
    host, sep, port = hostport.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise GenerateError(f"--address must be auto, HOST:PORT or ray://HOST:PORT, got {address!r}")
    deadline = time.monotonic() + timeout_s
    stage = "connect"
    head = b""
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s) as sock:
            if os.environ.get("RAY_USE_TLS", "0").lower() in ("1", "true"):
                return
            stage = "answer"
            sock.settimeout(max(0.1, deadline - time.monotonic()))
            sock.sendall(_HTTP2_PREFACE)
            while len(head) < 9:  # a frame header: length (3), type (1), flags (1), stream id (4)
                sock.settimeout(max(0.01, deadline - time.monotonic()))
                got = sock.recv(9 - len(head))
                if not got:
                    break
                head += got
            if head and not _is_settings(head):  # the rest of its first line, for the message
                with contextlib.suppress(OSError):
                    sock.settimeout(0.2)
                    while b"\n" not in head and len(head) < 80 and (got := sock.recv(80 - len(head))):
                        head += got
    except OSError as err:
        if stage == "answer" and isinstance(err, TimeoutError):
            reason = "it accepted the connection but did not answer"
        else:
            reason = "timed out" if isinstance(err, TimeoutError) else (err.strerror or type(err).__name__)
        raise GenerateError(f"cannot reach the Ray cluster at {address} ({reason} after at most {timeout_s:g} s)") from None
    if not _is_settings(head):
        said = head.split(b"\n")[0].decode("ascii", "replace").strip()
        what = ("it closed the connection without answering" if not head
                else f"it answered in another protocol ({said!r})" if said.isprintable() else "it answered in another protocol")
        raise GenerateError(f"{address} is not a Ray cluster: {what}, not as Ray's gRPC server does")


def _is_settings(head: bytes) -> bool:
    """Whether `head` starts with an HTTP/2 SETTINGS frame header on stream 0."""
    return len(head) >= 9 and head[3] == _HTTP2_SETTINGS and head[5:9] == bytes(4)


def _run_ray(spec: GenerateSpec, pending: Sequence[int], workers: int | None, address: str | None, emit) -> int:
    import logging

    import ray

    connected_here = False  # a connection this call made is this call's to close
    if not ray.is_initialized():
        kwargs: dict[str, Any] = dict(include_dashboard=False, logging_level=logging.ERROR, log_to_driver=False)
        try:
            if address is not None:
                ray.init(address=address, **kwargs)
            else:
                ray.init(num_cpus=workers or (os.cpu_count() or 1), **kwargs)
        except Exception as err:  # ConnectionError, RuntimeError, ValueError from Ray's start-up
            where = f"the Ray cluster at {address}" if address else "a local Ray instance"
            raise GenerateError(f"cannot start or join {where}: {str(err).splitlines()[0] if str(err) else type(err).__name__}") from None
        connected_here = True
    actors = []
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        n_actors = min(workers or max(cpus, 1), len(pending))
        Actor = ray.remote(num_cpus=1)(_RayWorker)
        actors = [Actor.remote(spec) for _ in range(n_actors)]
        try:
            versions = set(ray.get([a.version.remote() for a in actors]))
        except ray.exceptions.RayActorError as err:
            raise GenerateError(f"a Ray worker died while starting: {_ray_line(err)}") from None
        if versions != {__version__}:
            raise GenerateError(f"the Ray workers run needle-mj {', '.join(sorted(versions))}, this driver {__version__}")
        _ray_map(ray, actors, chunk_indices(pending, n_actors), emit)
        return n_actors
    finally:
        for a in actors:
            with contextlib.suppress(Exception):
                ray.kill(a)
        if connected_here:
            ray.shutdown()  # stops a local instance started here; only disconnects from a cluster


def _ray_map(ray, actors: list, chunks: list[list[int]], emit) -> None:
    """Each chunk on a free actor, one at a time per actor, results emitted as they come; a
    failed chunk or a dead actor (RayActorError: killed, OOM, its node lost) is one line
    naming the chunk's insertions."""
    queue, free, running = chunks[::-1], list(actors), {}
    while queue or running:
        while queue and free:
            actor, chunk = free.pop(), queue.pop()
            running[actor.run.remote(chunk)] = (actor, chunk)
        (ref,), _ = ray.wait(list(running), num_returns=1)
        actor, chunk = running.pop(ref)
        try:
            results = ray.get(ref)
        except ray.exceptions.RayTaskError as err:
            cause = err.cause if getattr(err, "cause", None) is not None else err
            raise GenerateError(f"an insertion failed on a Ray worker: {type(cause).__name__}: {_ray_line(cause)}") from None
        except ray.exceptions.RayActorError as err:
            raise GenerateError(f"a Ray worker died while running {_insertions(chunk)} ({_ray_line(err)}); "
                                "the shards written so far are kept: rerun to resume") from None
        free.append(actor)
        for index, cols, summary in results:
            emit(index, cols, summary)


def _ray_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


# ------------------------------------------------------------------------------ statistics
@dataclass(frozen=True)
class DatasetStats:
    """Closed-loop statistics of a dataset, from its columns alone (any dataset in the
    schema). Lengths in m, angles in rad; per-insertion arrays are in insertion order.

    targeting_error_m: ‖tip_pos(last sample) − target‖ per insertion.
    lag_abs_rad: |θ − α| over every sample of every insertion (mean, p95, max given).
    reversals: sign changes of the nonzero u_roll commands, per insertion.
    """

    n_insertions: int
    n_samples: int
    targeting_error_m: np.ndarray
    reversals: np.ndarray
    steps: np.ndarray
    lag_mean_rad: float
    lag_p95_rad: float
    lag_max_rad: float

    def as_dict(self) -> dict[str, Any]:
        te = self.targeting_error_m
        return {
            "n_insertions": self.n_insertions,
            "n_samples": self.n_samples,
            "targeting_error_m": {"mean": float(te.mean()), "median": float(np.median(te)), "max": float(te.max())},
            "abs_roll_lag_rad": {"mean": self.lag_mean_rad, "p95": self.lag_p95_rad, "max": self.lag_max_rad},
            "reversals_per_insertion": float(self.reversals.mean()),
            "steps_per_insertion": float(self.steps.mean()),
        }


def dataset_stats(ds: Dataset) -> DatasetStats:
    te, rev, steps, lags = [], [], [], []
    for ins in ds.insertions():
        tip = np.stack([ins["tip_pos_x"], ins["tip_pos_y"], ins["tip_pos_z"]], -1)
        tgt = np.stack([ins["target_x"], ins["target_y"], ins["target_z"]], -1)
        te.append(float(np.linalg.norm(tip[-1] - tgt[-1])))
        rev.append(count_reversals(ins["u_roll"][1:]))
        steps.append(int(ins["step"][-1]))
        lags.append(np.abs(ins["roll"] - ins["alpha"]))
    lag = np.concatenate(lags)
    return DatasetStats(
        n_insertions=len(te), n_samples=int(lag.size), targeting_error_m=np.array(te), reversals=np.array(rev),
        steps=np.array(steps), lag_mean_rad=float(lag.mean()), lag_p95_rad=float(np.percentile(lag, 95)),
        lag_max_rad=float(lag.max()),
    )


__all__ = [
    "BACKENDS", "BATCH_INSERTIONS", "DatasetStats", "ESTIMATOR", "GenerateError", "GenerateReport", "GenerateSpec",
    "OutputPlan", "chunk_indices", "dataset_stats", "generate", "plan_output", "shard_draws", "simulate_batch",
    "simulate_insertion",
]
