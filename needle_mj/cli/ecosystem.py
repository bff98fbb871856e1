"""`needle-mj export` and `needle-mj benchmark` (registered on the main app by `register(app)`).

    needle-mj export MODEL --format onnx --out FILE
    needle-mj benchmark ESTIMATOR... --out DIR [--model MODEL] [--real DATASET]
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from needle_mj.cli.support import UserError, console, guarded

EXPORT_FORMATS = ("onnx",)


@guarded
def export(
    model: Annotated[Path, typer.Argument(help="A trained LSTM model directory.")],
    out: Annotated[Path, typer.Option("--out", help="Graph file to write (its JSON sidecar goes beside it, suffix .json).")],
    fmt: Annotated[str, typer.Option("--format", help="Export format: onnx.")] = "onnx",
) -> None:
    """A learned estimator as a single-step graph (features, h, c → (sin θ, cos θ), h', c')."""
    if fmt not in EXPORT_FORMATS:
        raise UserError(f"unknown --format {fmt!r}: choose from {', '.join(EXPORT_FORMATS)}")
    from estimation.onnx_export import export_onnx

    graph, js = export_onnx(model, out)
    console.print(f"wrote {graph} ({graph.stat().st_size} bytes) and {js}", highlight=False, soft_wrap=True)

@guarded
def benchmark(
    estimators: Annotated[list[str], typer.Argument(help="Estimator names (built-in or plugin), e.g. rigid ekf lstm.")],
    out: Annotated[Path, typer.Option("--out", help="Output directory: benchmark.json and benchmark.md.")],
    model: Annotated[Path | None, typer.Option("--model", help="Model directory for lstm (and the EKF's tuned Q).")] = None,
    real: Annotated[Path | None, typer.Option("--real", help="A dataset of real recordings to score offline too.")] = None,
    workers: Annotated[int, typer.Option(min=1, max=64, help="Processes generating the offline test sets.")] = 2,
) -> None:
    """The versioned estimator benchmark protocol (offline score and closed loop in gelatin, brain, lung)."""
    from needle_mj.experiments.benchmark import PROTOCOL, run_benchmark

    res = run_benchmark(estimators, out, model_dir=model, real=real, threads=workers,
                        progress=lambda msg: console.print(msg, highlight=False))
    console.print(f"protocol {PROTOCOL.version}: wrote {res.json_path} and {res.md_path}", highlight=False)
    console.print(res.markdown, highlight=False, markup=False, soft_wrap=True)


def register(app: typer.Typer) -> None:
    """Add this module's commands to `app` (in the order --help lists them)."""
    app.command()(export)
    app.command()(benchmark)
