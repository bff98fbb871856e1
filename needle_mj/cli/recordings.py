"""`needle-mj import` and `needle-mj subset` (registered on the main app by `register(app)`).

    needle-mj import emerson-mat pts1to60_v2.mat --out data/pts1to60
    needle-mj import ndi-csv tip1.csv act1.csv tip2.csv act2.csv --out data/mine [--frame-rate-hz R]
    needle-mj import needle-mj runs/gel270 --out runs/gel270_as_recorded
    needle-mj subset data/pts1to60 --part heldout --holdout 0.3 --seed 0 --out data/pts1to60_heldout

Formats, columns and checks: needle_mj.experiments.realdata.importing.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from needle_mj.cli.support import UserError, console, guarded


@guarded
def import_(
    fmt: Annotated[str, typer.Argument(metavar="FORMAT", help="emerson-mat, ndi-csv, or needle-mj (a simulated dataset seen as its recordings would be).")],
    sources: Annotated[list[Path], typer.Argument(metavar="SRC...", help="emerson-mat: .mat files; ndi-csv: pairs TRACKER.csv ACTUATOR.csv; needle-mj: one dataset directory.")],
    out: Annotated[Path, typer.Option("--out", help="Dataset directory to write (resumed if it is an import of the same sources).")],
    frame_rate_hz: Annotated[float | None, typer.Option("--frame-rate-hz", help="ndi-csv: time a tracker export that has only a Frame column by this rate (Hz).")] = None,
    tissue: Annotated[str, typer.Option(help="The manifest's tissue label.")] = "recorded",
) -> None:
    """Real recordings into the dataset schema; the recorded 6-DOF tip pose is the truth."""
    from needle_mj.experiments.realdata.importing import import_recordings

    if frame_rate_hz is not None and (not math.isfinite(frame_rate_hz) or frame_rate_hz <= 0):
        raise UserError(f"--frame-rate-hz must be a positive finite number, got {frame_rate_hz}")
    rep = import_recordings(fmt, sources, out, frame_rate_hz=frame_rate_hz, tissue=tissue)
    skipped = f"; {len(rep.skipped_sources)} empty recording(s) skipped" if rep.skipped_sources else ""
    kept = f" ({rep.n_skipped_existing} already there)" if rep.n_skipped_existing else ""
    console.print(f"{rep.n_insertions} insertions in {out}: {rep.n_written} written{kept}{skipped}", highlight=False, soft_wrap=True)

@guarded
def subset(
    dataset: Annotated[Path, typer.Argument(help="Dataset directory (contract schema, one shard per insertion).")],
    out: Annotated[Path, typer.Option("--out", help="Dataset directory to write.")],
    part: Annotated[str, typer.Option(help="fit or heldout.")] = "heldout",
    holdout: Annotated[float, typer.Option(help="Held-out fraction of the insertions, in (0, 1).")] = 0.3,
    seed: Annotated[int, typer.Option(min=0, help="Split seed.")] = 0,
) -> None:
    """Write the fit or held-out part of a dataset (the project's one seeded holdout split) as a dataset."""
    from needle_mj.experiments.realdata.importing import write_subset

    if not (0.0 < holdout < 1.0):
        raise UserError(f"--holdout must lie strictly between 0 and 1, got {holdout}")
    ids, written = write_subset(dataset, out, part=part, seed=seed, fraction=holdout)
    console.print(f"{part} part ({len(ids)} insertions, seed {seed}, holdout {holdout:g}) in {out}: {written} written", highlight=False, soft_wrap=True)


def register(app: typer.Typer) -> None:
    """Add this module's commands to `app` (in the order --help lists them)."""
    app.command(name="import")(import_)
    app.command()(subset)
