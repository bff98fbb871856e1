"""`needle-mj generate`: steer N insertions with the oracle estimator and write a dataset.

    needle-mj generate --tissue T --insertions N --seed S --out DIR
                       [--workers K] [--backend local|ray] [--address ADDR] [--randomize]

Numbers are taken as text and parsed here, so that every bad value is reported as one line
(as all commands do) rather than as click's multi-line usage panel.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from needle_mj.cli.support import guarded, int_option


@guarded
def generate(
    tissue: Annotated[str | None, typer.Option(help="Preset name (gelatin, brain, lung) or a preset .toml.", metavar="T")] = None,
    insertions: Annotated[str | None, typer.Option(help="Number of insertions N (≥ 1).", metavar="N")] = None,
    seed: Annotated[str | None, typer.Option(help="Root seed S (≥ 0); insertion i uses child(S, i).", metavar="S")] = None,
    out: Annotated[Path | None, typer.Option(help="Dataset directory (created; rerun the same command to resume).", metavar="DIR")] = None,
    workers: Annotated[
        str | None, typer.Option(help="Parallel workers K (local default 1; Ray default: the cluster's CPUs).", metavar="K")
    ] = None,
    backend: Annotated[str, typer.Option(help="local (processes) or ray.", metavar="local|ray")] = "local",
    address: Annotated[
        str | None, typer.Option(help="Ray cluster to join (e.g. auto, host:6379, ray://host:10001); default: start a local one.", metavar="ADDR")
    ] = None,
    randomize: Annotated[
        bool, typer.Option("--randomize", help="Draw each insertion's friction, sensor noise, coil setback, "
                           "actuator latency, pre-wind and coil roll offset from the preset's randomize "
                           "table (its own seeded stream).")
    ] = False,
) -> None:
    """Steer N insertions with the oracle estimator in the loop and write a dataset
    (manifest.json + data/*.parquet); resumable, identical for any worker count or backend."""
    from needle_mj.cli.support import UserError, console, fail, progress_bar

    if tissue is None:
        raise UserError("--tissue is required")
    n = int_option("--insertions", insertions, 1)
    s = int_option("--seed", seed, 0)
    k = int_option("--workers", workers, 1, required=False)
    if out is None:
        raise UserError("--out is required")
    _start_pool_early(backend, k)  # before the pipeline's imports, which it then overlaps
    from needle_mj.experiments.pipeline.generate import BACKENDS, GenerateSpec, generate as run_generate
    if backend not in BACKENDS:
        raise UserError(f"--backend must be local or ray, got {backend!r}")
    if address is not None and backend != "ray":
        raise UserError("--address needs --backend ray")
    spec = GenerateSpec.create(tissue, seed=s, n_insertions=n, randomize=randomize)

    # the bar starts with the first progress call, after the request and the output
    # directory have been checked: a refused request prints only its error line
    progress = progress_bar("generate")
    task = progress.add_task(f"{spec.tissue.name} seed {s}{' randomized' if randomize else ''}", total=n)

    started = []

    def on_progress(done: int, total: int, index: int | None) -> None:
        if not started:
            progress.start()
            started.append(True)
        progress.update(task, completed=done)

    try:
        report = run_generate(spec, out, workers=k, backend=backend, address=address, on_progress=on_progress)
    except KeyboardInterrupt:
        if started:
            progress.stop()
        fail(f"interrupted; the finished insertions are kept in {out}: rerun the same command to resume", code=130)
    finally:
        if started:
            progress.stop()
    _print_summary(console, out, spec, report)


def _start_pool_early(backend: str, workers: int | None) -> None:
    """Start the pool's fork server now, for a local run on several workers: it imports the
    core on the other CPU while this process imports the pipeline (about 1 s of a 2-worker
    run's start; benchmarks/RESULTS.md 2026-12-22 session 4)."""
    if backend == "local" and (workers or 1) > 1:
        from needle_mj.workers import worker_context

        worker_context()


def register(app: typer.Typer) -> None:
    """Add this module's commands to `app` (in the order --help lists them)."""
    app.command()(generate)


def _print_summary(console, out: Path, spec, report) -> None:
    """The written dataset's figures (oracle in the loop) and what this run did."""
    import math

    from rich.table import Table

    from needle_mj.dataset import read_dataset
    from needle_mj.experiments.pipeline.generate import dataset_stats

    ds = read_dataset(out)
    stats = dataset_stats(ds).as_dict()
    te, lag = stats["targeting_error_m"], stats["abs_roll_lag_rad"]
    table = Table(title=f"{out}: {stats['n_insertions']} insertions in {spec.tissue.name} (oracle in the loop)")
    for col in ("targeting error mean / median / max (mm)", "|θ−α| mean / p95 / max (deg)", "reversals / insertion"):
        table.add_column(col, justify="right")
    table.add_row(
        f"{te['mean'] * 1e3:.3f} / {te['median'] * 1e3:.3f} / {te['max'] * 1e3:.3f}",
        " / ".join(f"{math.degrees(lag[q]):.1f}" for q in ("mean", "p95", "max")),
        f"{stats['reversals_per_insertion']:.1f}",
    )
    console.print(table)
    how = f"{report.backend}, {report.workers} worker{'s' if report.workers != 1 else ''}" if report.n_written else "nothing to do"
    console.print(
        f"wrote {report.n_written} insertion(s), kept {report.n_skipped} already present, in {report.wall_s:.1f} s ({how})",
        highlight=False,
    )
