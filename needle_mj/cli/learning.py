"""`needle-mj learning-curve` (registered on the main app by `register(app)`).

    needle-mj learning-curve REAL --sim SIM --out DIR [--sizes 5,10,20,40] [--draws 3] [--workers 2] ...

See needle_mj.experiments.realdata.learning_curve.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from needle_mj import constants as C
from needle_mj.cli.support import guarded


@guarded
def learning_curve_cmd(
    real: Annotated[Path, typer.Argument(help="Real recordings (dataset dir): a full dataset, or the fitting part of a split.")],
    sim: Annotated[str, typer.Option("--sim", help="Pretrained model dir, simulated dataset dir, or preset name/.toml.")],
    out: Annotated[Path, typer.Option("--out", help="Output directory (rerun the same command to resume).")],
    sizes: Annotated[str | None, typer.Option("--sizes", help="Real training sizes n, comma-separated; 'all' = the whole fitting part. Default: 5,10,20,40 (those the fitting part holds, else 'all').")] = None,
    draws: Annotated[int, typer.Option("--draws", min=1, max=100, help="Seeded draws of n insertions per size.")] = 3,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Root seed of the draws and the training runs.")] = 0,
    workers: Annotated[int, typer.Option("--workers", min=1, max=64, help="Worker processes (one torch thread each).")] = 2,
    ensemble: Annotated[int, typer.Option("--ensemble", min=1, max=16, help="Members per network (their spread is a confidence).")] = 1,
    heldout: Annotated[Path | None, typer.Option("--heldout", help="The held-out part, when REAL is the fitting part of a split.")] = None,
    freeze: Annotated[str | None, typer.Option("--freeze", help="Fine-tuned arm: frozen layer groups (lstm, fc, out).")] = None,
    finetune_lr: Annotated[float, typer.Option("--finetune-lr", help="Fine-tuned arm: Adam learning rate.")] = C.DEFAULT_FINETUNE_LR,
    epochs: Annotated[int, typer.Option("--epochs", min=1, help="Maximum epochs per run (early stopping on the validation insertions).")] = 300,
    patience: Annotated[int, typer.Option("--patience", min=1, help="Epochs without a better validation RMSE before stopping.")] = 40,
    sim_insertions: Annotated[int, typer.Option("--sim-insertions", min=2, help="Preset --sim: insertions to generate.")] = 270,
    sim_seed: Annotated[int, typer.Option("--sim-seed", min=0, help="Preset or dataset --sim: generation and pretraining seed.")] = 0,
) -> None:
    """Held-out RMSE against the number of real training insertions: from scratch vs
    sim-pretrained then fine-tuned (curve.json, curve.png)."""
    from estimation.finetune import parse_freeze
    from needle_mj.cli.support import UserError, console, progress_bar
    from needle_mj.config import validated
    from needle_mj.experiments.realdata.learning_curve import CurveSettings, learning_curve

    if not math.isfinite(finetune_lr) or finetune_lr <= 0:
        raise UserError(f"--finetune-lr must be a positive finite number, got {finetune_lr}")
    settings = validated(CurveSettings, "learning-curve settings", seed=seed, ensemble=ensemble, max_epochs=epochs,
                         patience=patience, finetune_lr=finetune_lr, freeze=parse_freeze(freeze))
    with progress_bar("learning curve", info=True) as bar:
        task: list[int] = []

        def on_progress(done: int, total: int, info: str) -> None:
            if not task:
                task.append(bar.add_task("runs", total=total, info=""))
            bar.update(task[0], completed=done, info=info)

        pre: list[int] = []

        def on_pretrain_epoch(ev: dict) -> None:
            if not pre:
                pre.append(bar.add_task("pretraining", total=ev["max_epochs"], info=""))
            bar.update(pre[0], completed=ev["epoch"], info=f"pretraining: val {ev['val_rmse']:.4f}, best {ev['best_val_rmse']:.4f}")

        curve = learning_curve(real, sim, out, sizes=sizes, draws=draws, settings=settings, heldout=heldout,
                               sim_insertions=sim_insertions, sim_seed=sim_seed, workers=workers,
                               progress=on_progress, note=lambda m: console.print(m, highlight=False),
                               pretrain_progress=on_pretrain_epoch)
    _print_curve(console, curve)
    console.print(f"wrote {out / 'curve.json'} and {out / 'curve.png'}", highlight=False)


def register(app: typer.Typer) -> None:
    """Add this module's commands to `app` (in the order --help lists them)."""
    app.command("learning-curve")(learning_curve_cmd)


def _print_curve(console, curve: dict) -> None:
    """The held-out RMSE table of both arms, the baselines, the match and the spread's calibration."""
    from rich.markup import escape
    from rich.table import Table

    b = curve["baselines"]
    table = Table(title=escape(f"held-out RMSE on {curve['n_heldout']} real insertions ({curve['draws']} draw(s); mean [min–max])"))
    for col in ("n", "from scratch", "sim-pretrained + fine-tuned"):
        table.add_column(col, justify="right")
    rows = {arm: {r["n"]: r for r in curve["arms"][arm]} for arm in curve["arms"]}
    for n in curve["sizes"]:
        cells = [f"{r['rmse_mean']:.4f} [{r['rmse_min']:.4f}–{r['rmse_max']:.4f}]" if (r := rows[arm].get(n)) else "–"
                 for arm in ("scratch", "finetuned")]
        table.add_row(str(n), *cells)
    console.print(table)
    m = curve["match"]
    console.print(f"θ̃ = α: {b['rigid']:.4f}; sim-only model: {b['sim_only']:.4f}", highlight=False)
    if m:
        hit = m["finetuned_n_to_match"]
        console.print(
            f"from scratch on n = {m['reference_n']}: {m['scratch_rmse_at_reference']:.4f}; the fine-tuned arm matches it "
            + (f"from n = {hit}" if hit is not None else "at no size in the grid"), highlight=False)
    for arm, c in curve["spread_calibration"].items():
        console.print(f"ensemble spread vs held-out error ({arm}): Spearman ρ {c['spearman_mean']:.2f} "
                      f"[{c['spearman_min']:.2f}, {c['spearman_max']:.2f}] over {c['runs']} runs", highlight=False)
