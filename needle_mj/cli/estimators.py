"""`needle-mj train` and `needle-mj score` (registered on the main app by `register(app)`).

    needle-mj train DATASET --out MODEL [--seed S] [--epochs E] [--target roll|tracker] [...]
    needle-mj score MODEL DATASET [--json] [--model-dir DIR] [--kappa-per-m K]
    needle-mj confidence MODEL DATASET [--coverage 0.9] [--condition spread_rad] [--bins 4]

`score`'s MODEL is a model directory (the LSTM) or the name of a registered estimator
("rigid", "ekf", "oracle", ...), so baselines are scored by the same command on the same
footing. A registered name wins over a directory of that name unless MODEL looks like a path
(holds a separator or starts with "."): `./rigid` is the directory. The EKF takes κ from `--kappa-per-m`, else the dataset manifest's nominal tissue
curvature, else its tuned/default value; its Q from `--model-dir DIR/ekf.json` when given
(tuned on that model's training split), else the module defaults; its R from the dataset's
sensor parameters when the manifest has them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from needle_mj.cli.support import UserError, console, guarded

PAPER_VAL_RMSE = 0.0457


def _looks_like_path(arg: str) -> bool:
    """`score`'s rule for MODEL: an argument that holds a path separator or starts with "."
    names a path; anything else that is a registered estimator name is that estimator."""
    import os

    seps = {"/", os.sep} | ({os.altsep} if os.altsep else set())
    return arg.startswith(".") or any(sep in arg for sep in seps)


def _check_learning_rate(value: float, option: str) -> None:
    """Refuse a learning rate that cannot train (constants.LEARNING_RATE_BOUNDS); warn on an unusual one."""
    from needle_mj import constants as C
    from needle_mj.cli.support import UserError
    from needle_mj.config import check_plausible

    try:
        check_plausible(value, C.LEARNING_RATE_BOUNDS, option)
    except ValueError as err:
        raise UserError(f"{option}: {str(err).replace('cannot be physical', 'cannot train')}") from None


@guarded
def train(
    dataset: Annotated[Path, typer.Argument(help="Dataset directory (contract schema).")],
    out: Annotated[Path, typer.Option("--out", help="Model directory to write (replaced if it is a model directory).")],
    seed: Annotated[int, typer.Option(min=0, help="Root seed: split, initialisation, mini-batch order.")] = 0,
    epochs: Annotated[int, typer.Option(min=1, help="Maximum epochs (early stopping may end sooner).")] = 300,
    patience: Annotated[int, typer.Option(min=1, help="Epochs without a better validation RMSE before stopping.")] = 40,
    hidden_size: Annotated[int, typer.Option(min=1, max=1024, help="LSTM units (paper: 30).")] = 30,
    ensemble: Annotated[int, typer.Option(min=1, max=64, help="Members trained on disjoint validation folds.")] = 1,
    batch_size: Annotated[int, typer.Option(min=1, help="Insertions per mini-batch.")] = 16,
    learning_rate: Annotated[float, typer.Option(help="Adam learning rate.")] = 5e-3,
    dropout: Annotated[float, typer.Option(help="Dropout between the fully connected layers.")] = 0.2,
    threads: Annotated[int, typer.Option(min=1, max=2, help="torch threads. The weights depend on it: bit-identical for the same seed and thread count, not across counts (it is recorded in config.json).")] = 2,
    tune_ekf: Annotated[bool, typer.Option("--tune-ekf/--no-tune-ekf", help="Also tune the EKF's Q on the training split (MODEL/ekf.json).")] = True,
    init: Annotated[Path | None, typer.Option("--init", help="Warm-start from this model directory and fine-tune (its lineage is recorded).")] = None,
    freeze: Annotated[str | None, typer.Option("--freeze", help="With --init: layer groups to keep frozen, comma-separated (lstm, fc, out).")] = None,
    finetune_lr: Annotated[float | None, typer.Option("--finetune-lr", help="With --init: Adam learning rate for fine-tuning (default 1e-3).")] = None,
    target: Annotated[str, typer.Option("--target", help=(
        "Training label: roll (the dataset's roll column) or tracker (the 6-DOF tracker's roll from sensor6_quat_*, "
        "relative to its first reading, as a real recording's roll is made). Recorded in config.json training.target."))] = "roll",
) -> None:
    """Train the paper's LSTM roll estimator (split by insertion, ~89/11, seeded); with
    --init, fine-tune a trained model on DATASET instead."""
    from estimation.training import check_out, load, train as run_train, write_model

    arch, warm, settings = _train_request(out, seed, epochs, patience, hidden_size, ensemble, batch_size, learning_rate,
                                          dropout, threads, tune_ekf, init, freeze, finetune_lr, target, check_out)
    ds, insertions = load(dataset)
    console.print(
        f"training on {dataset} ({len(insertions)} insertions, {sum(len(c['t']) for c in insertions)} samples), "
        f"seed {seed}, {ensemble} member(s), {threads} thread(s)" + (", target: the tracker's roll" if target == "tracker" else ""),
        highlight=False,
    )
    if console.is_terminal:
        result = _train_with_bar(run_train, ds, insertions, arch, settings, warm, ensemble)
    else:  # a log file or a pipe: a rich bar would show nothing until the end
        result = _train_with_lines(run_train, ds, insertions, arch, settings, warm, ensemble)
    write_model(out, result)
    _print_trained(result, threads)
    console.print(f"model written to {out}", highlight=False)

@guarded
def score(
    model: Annotated[str, typer.Argument(help=(
        "An estimator name (rigid, ekf, oracle, lstm, ...) or a model directory. A registered name wins over a "
        "directory of the same name unless the argument looks like a path (holds a / or starts with .): "
        "write ./rigid for a directory called rigid."))],
    dataset: Annotated[Path, typer.Argument(help="Dataset directory (contract schema).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object (the results contract).")] = False,
    model_dir: Annotated[Path | None, typer.Option("--model-dir", help="Model directory for a named estimator (lstm weights; the EKF's tuned ekf.json).")] = None,
    kappa_per_m: Annotated[float | None, typer.Option("--kappa-per-m", help="EKF: nominal curvature κ (1/m); default from the dataset manifest.")] = None,
    preset: Annotated[str | None, typer.Option("--preset", help="torsion: tissue preset (name or .toml) for its shaft model; default the dataset manifest's parameters.")] = None,
    calibration: Annotated[Path | None, typer.Option("--calibration", help="torsion: a `calibrate` record (.calibration.json): its channel friction and pre-wind; the estimate is then reported in the recording's coil frame and tracker latency (the preset's sensor roll_offset_rad, latency_steps).")] = None,
    prewind_rad: Annotated[float | None, typer.Option("--prewind-rad", help="torsion: the twist each insertion carries in (rad); default on a recording: the preset's [recording] prewind_rad, on a simulated dataset 0.")] = None,
    friction_scale_std: Annotated[float | None, typer.Option("--friction-scale-std", help="torsion: adapt the shaft's friction per insertion from the heading, with this prior std of its scale about the preset's (e.g. 0.3 for a preset whose friction may be off by ±30 %); default 0: the preset's friction as it is.")] = None,
) -> None:
    """Offline RMSE of (sin θ, cos θ) and mean angular error Ω, per insertion and overall."""
    from estimation.training import load, score_estimator

    _check_score_options(model, model_dir, kappa_per_m, preset, calibration, prewind_rad, friction_scale_std)
    ds, insertions = load(dataset)
    estimator, label = _scored_estimator(model, ds, model_dir, kappa_per_m, preset, calibration, prewind_rad,
                                         friction_scale_std)
    t0 = time.perf_counter()
    res = score_estimator(estimator, insertions)
    wall = time.perf_counter() - t0
    bad = [r["insertion"] for r in res.per_insertion
           if not (math.isfinite(r["rmse"]) and math.isfinite(r["mean_angular_error_rad"]))]
    if bad or not (math.isfinite(res.rmse) and math.isfinite(res.mean_angular_error_rad)):
        raise UserError(
            f"{label} gave non-finite estimates on {dataset}"
            + (f" (insertion {bad[0]}, {len(bad)} insertion(s) in all)" if bad else "")
        )
    conf = _confidence_of(model, insertions) if label.startswith("lstm (") else None
    if as_json:
        # the contract's keys unchanged; a calibrated model adds its interval's record
        sys.stdout.write(json.dumps({**res.to_json(), **({"confidence": conf} if conf else {})}, allow_nan=False) + "\n")
        return
    _print_scores(res, label, dataset, wall)
    if conf:
        _print_confidence(conf)

@guarded
def confidence(
    model: Annotated[Path, typer.Argument(help="Model directory (an LSTM; --condition spread_rad needs an ensemble).")],
    dataset: Annotated[Path, typer.Argument(help="Calibration insertions the model never trained on (e.g. the rest of your recordings: needle-mj subset).")],
    coverage: Annotated[float, typer.Option(help="Share of steps whose roll error the interval must cover.")] = 0.9,
    condition: Annotated[str, typer.Option(help="What the interval's width follows: spread_rad (the ensemble's spread), time_since_reversal_s, or none (one width).")] = "spread_rad",
    bins: Annotated[int, typer.Option(min=1, max=32, help="Bins of the condition (each at least 20 calibration samples).")] = 4,
) -> None:
    """Calibrate the model's confidence: split-conformal bounds on its roll error, written to
    MODEL/confidence.json (then `score` reports coverage and LSTMEstimator.interval_rad the bound)."""
    from estimation.confidence import ConfidenceError
    from estimation.confidence_run import calibrate_model, write
    from estimation.modeldir import ModelDirError

    if not (math.isfinite(coverage) and 0.5 <= coverage < 1.0):
        raise UserError(f"--coverage must be in [0.5, 1), got {coverage}")
    try:
        cal, stats = calibrate_model(model, dataset, coverage, condition, bins)
    except (ConfidenceError, ModelDirError) as err:
        raise UserError(str(err)) from None
    path = write(model, cal)
    widths = ", ".join(f"{math.degrees(b):.1f}°" for b in cal.bounds_rad)
    console.print(f"{cal.condition}: {len(cal.bounds_rad)} bin(s), bounds {widths} at {coverage:.0%} "
                  f"({stats['n_samples']} samples of {len(cal.source['insertions'])} insertions); written to {path}",
                  highlight=False)


def register(app: typer.Typer) -> None:
    """Add this module's commands to `app` (in the order --help lists them)."""
    app.command()(train)
    app.command()(score)
    app.command()(confidence)


def _train_request(out, seed, epochs, patience, hidden_size, ensemble, batch_size, learning_rate, dropout, threads,
                   tune_ekf, init, freeze, finetune_lr, target, check_out):
    """`train`'s options checked (one line each, before any work): (architecture, the warm
    start or None, the training settings)."""
    from estimation.lstm import Architecture
    from estimation.lstm_spec import TRAINING_TARGETS
    from estimation.training import TrainSettings
    from needle_mj.cli.support import UserError, console
    from needle_mj.config import validated

    if not math.isfinite(learning_rate) or learning_rate <= 0:
        raise UserError(f"--learning-rate must be a positive finite number, got {learning_rate}")
    _check_learning_rate(learning_rate, "--learning-rate")
    if not (0.0 <= dropout < 1.0):
        raise UserError(f"--dropout must be in [0, 1), got {dropout}")
    if target not in TRAINING_TARGETS:
        raise UserError(f"--target must be one of {', '.join(TRAINING_TARGETS)}, got {target!r}")
    check_out(out)  # fail before any work
    arch = validated(Architecture, "architecture", hidden_size=hidden_size, dropout=dropout, n_members=ensemble)
    warm = None
    if init is None and (freeze is not None or finetune_lr is not None):
        raise UserError("--freeze and --finetune-lr need --init MODEL")
    if init is not None:
        from estimation.finetune import DEFAULT_FINETUNE_LR, prepare_warm_start

        # every --init check before any training; the layer sizes this command cannot set come from the base
        warm = prepare_warm_start(init, arch, freeze, out, inherit=("fc_size", "fc_activation"))
        arch = warm.architecture
        if finetune_lr is not None:
            _check_learning_rate(finetune_lr, "--finetune-lr")
        learning_rate = DEFAULT_FINETUNE_LR if finetune_lr is None else finetune_lr
        console.print(f"fine-tuning {init} (frozen: {', '.join(warm.freeze) or 'none'}), learning rate {learning_rate:g}",
                      highlight=False)
    settings = validated(
        TrainSettings, "training settings", seed=seed, max_epochs=epochs, patience=patience, batch_size=batch_size,
        learning_rate=learning_rate, threads=threads, tune_ekf=tune_ekf, target=target,
    )
    return arch, warm, settings


def _print_trained(result, threads: int) -> None:
    """The trained model's figures and, when tuned, the EKF's two Q optima."""
    from needle_mj.cli.support import console

    m = result.metrics()
    console.print(
        f"validation RMSE {m['val_rmse']:.4f} (paper: {PAPER_VAL_RMSE}), training RMSE {m['train_rmse']:.4f}, "
        f"{m['epochs']} epochs (best {m['best_epoch']}), {m['n_train']} train / {m['n_val']} val insertions; "
        f"{m['lstm_wall_s']:.1f} s LSTM + {m['ekf_tuning_wall_s']:.1f} s EKF tuning on {threads} thread(s)",
        highlight=False,
    )
    if result.ekf_record is None:
        return
    rec = result.ekf_record

    def q(p) -> str:
        return (f"q_roll {p['q_roll_rad2_per_rad']:g} rad²/rad, q_bend {p['q_bend_rad2_per_m']:g} rad²/m, "
                f"q_pos {p['q_pos_m2_per_m']:g} m²/m")

    p = rec["params"]
    console.print(f"EKF tuned on the training split, κ {p['kappa_per_m']:g} /m:", highlight=False)
    if "params_likelihood" in rec:
        inputs = " on the commanded rates" if rec.get("likelihood_roll_input") == "commanded" else ""
        console.print(f"  ekf (ranked by its innovations' likelihood{inputs}): {q(rec['params_likelihood'])} "
                      f"(training RMSE {rec['likelihood_rmse']:.4f})", highlight=False)
    console.print(f"  ekf-informed (ranked by roll RMSE): {q(p)} (training RMSE {rec['best_rmse']:.4f})",
                  highlight=False)


def _check_score_options(model: str, model_dir, kappa_per_m, preset, calibration, prewind_rad,
                         friction_scale_std=None) -> None:
    """`score`'s options checked before the dataset is read (one line each)."""
    from needle_mj.cli.support import UserError, check_prewind_option

    if kappa_per_m is not None and (not math.isfinite(kappa_per_m) or kappa_per_m <= 0):
        raise UserError(f"--kappa-per-m must be a positive finite number, got {kappa_per_m}")
    if model_dir is not None and not model_dir.is_dir():
        raise UserError(f"--model-dir {model_dir} is not a directory")
    if model in ("ekf", "ekf-informed") and model_dir is not None and not (model_dir / "ekf.json").is_file():
        # refused rather than falling back: the user asked for that model's tuned Q
        raise UserError(
            f"--model-dir {model_dir} has no ekf.json (the EKF's Q tuned on that model's training split); "
            "leave out --model-dir for the default Q, or train the model with --tune-ekf"
        )
    if (preset is not None or calibration is not None or prewind_rad is not None
            or friction_scale_std is not None) and model != "torsion":
        raise UserError("--preset, --calibration, --prewind-rad and --friction-scale-std are options of the torsion estimator")
    if friction_scale_std is not None and not (math.isfinite(friction_scale_std) and 0.0 <= friction_scale_std <= 2.0):
        raise UserError(f"--friction-scale-std must be in [0, 2] (a std of the friction scale, 1 = the preset's), got {friction_scale_std}")
    check_prewind_option(prewind_rad)


def _scored_estimator(model: str, ds, model_dir, kappa_per_m, preset, calibration, prewind_rad, friction_scale_std=None):
    """The estimator `score` runs and its label: a model directory (the LSTM) or a registered
    name told what the registry's `estimator_options` tells it on the world the dataset's
    manifest records, with the command's overrides (--kappa-per-m; for torsion the preset, the
    calibration record and the pre-wind)."""
    from estimation.registry import available, estimator_options, make_estimator
    from needle_mj.cli.support import UserError
    from needle_mj.world import World

    path = Path(model)
    as_name = model in available() and not _looks_like_path(model)
    if path.is_dir() and not as_name:
        from estimation.lstm import LSTMEstimator

        if model_dir is not None:
            raise UserError("give the model directory either as MODEL or as --model-dir, not both")
        estimator, label = LSTMEstimator.from_model_dir(path), f"lstm ({path})"
    elif model in available():
        world = World.from_manifest(ds.manifest)
        if model == "torsion" and preset is not None:
            world = dataclasses.replace(world, tissue=_load_preset(preset), setup=None)  # the preset's own route then
        if calibration is not None:
            world = world.calibrated(_read_calibration(calibration))
        opts = estimator_options(model, world)
        if kappa_per_m is not None:
            opts["kappa_per_m"] = kappa_per_m
        if prewind_rad is not None:  # over the world's (a recording's or a record's)
            opts["prewind_rad"] = prewind_rad
        if friction_scale_std is not None:
            opts["scale_std"] = friction_scale_std
        estimator, label = make_estimator(model, model_dir=model_dir, **opts), model
    elif path.exists():
        raise UserError(f"MODEL {model} is a file, not a model directory")
    else:
        raise UserError(f"MODEL {model!r} is neither a model directory nor an estimator name ({', '.join(available())})")
    return estimator, label


def _load_preset(preset):
    from needle_mj.cli.support import UserError
    from needle_mj.config import ConfigError, load_tissue

    try:
        return load_tissue(preset)
    except ConfigError as err:
        raise UserError(str(err)) from None


def _read_calibration(calibration: Path):
    """The `calibrate` record at `calibration` (`read_calibration`), its problems one line."""
    from needle_mj.cli.support import UserError
    from needle_mj.experiments.realdata.calibrate import CalibrationError, read_calibration

    try:
        return read_calibration(calibration)
    except CalibrationError as err:
        raise UserError(str(err)) from None


def _confidence_of(model: str, insertions) -> dict | None:
    """The model directory's calibrated interval assessed on the scored insertions, or None."""
    from estimation.confidence_run import assess_model

    return assess_model(Path(model), insertions)


def _print_confidence(conf: dict) -> None:
    from needle_mj.cli.support import console

    def rho(v) -> str:
        return "n/a" if v is None else f"{v:.2f}"

    console.print(
        f"confidence ({conf['condition']}): {conf['coverage']:.1%} of samples inside the stated {conf['coverage_target']:.0%} "
        f"interval, mean width ±{math.degrees(conf['mean_interval_rad']):.1f}°; Spearman with the error: "
        f"spread {rho(conf['spearman_spread_error'])}, interval {rho(conf['spearman_interval_error'])}",
        highlight=False,
    )


def _print_scores(res, label: str, dataset, wall: float) -> None:
    from rich.table import Table

    from needle_mj.cli.support import console

    table = Table(title=f"{label} on {dataset}: {len(res.per_insertion)} insertions")
    for col in ("insertion", "RMSE (sin θ, cos θ)", "mean Ω (deg)"):
        table.add_column(col, justify="right")
    for r in res.per_insertion:
        table.add_row(str(r["insertion"]), f"{r['rmse']:.4f}", f"{math.degrees(r['mean_angular_error_rad']):.2f}")
    table.add_section()
    table.add_row("all", f"{res.rmse:.4f}", f"{math.degrees(res.mean_angular_error_rad):.2f}")
    console.print(table)
    console.print(
        f"overall: rmse {res.rmse:.4f}, mean angular error {res.mean_angular_error_rad:.4f} rad "
        f"({math.degrees(res.mean_angular_error_rad):.2f}°), pooled over all samples ({wall:.1f} s)",
        highlight=False,
    )


def _train_with_bar(run_train, ds, insertions, arch, settings, warm, ensemble: int):
    """`train` under a terminal: a rich bar per member (epochs, losses, elapsed, ETA) and one for the EKF grid."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from needle_mj.cli.support import console

    with Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False,
    ) as bar:
        tasks: dict[int, int] = {}

        def on_epoch(ev: dict) -> None:
            k = ev["member"]
            if k not in tasks:
                tasks[k] = bar.add_task(f"member {k}" if ensemble > 1 else "epochs", total=ev["max_epochs"], info="")
            bar.update(tasks[k], completed=ev["epoch"], info=_epoch_info(ev))

        ekf_task: list[int] = []

        def on_ekf(done: int, total: int) -> None:
            if not ekf_task:
                ekf_task.append(bar.add_task("EKF Q grid", total=total, info="training split only"))
            bar.update(ekf_task[0], completed=done)

        result = run_train(ds, insertions, arch, settings, progress=on_epoch, ekf_progress=on_ekf, warm=warm)
        for k, t in tasks.items():  # early stopping: show the bar as finished
            bar.update(t, total=result.members[k].epochs, completed=result.members[k].epochs)
    return result


def _train_with_lines(run_train, ds, insertions, arch, settings, warm, ensemble: int, every: int = 10):
    """`train` when stdout is not a terminal: a line every `every` epochs (and at least every 30 s)
    with the epoch, the losses and an ETA (at most: early stopping may end sooner)."""
    from needle_mj.cli.support import ProgressLines

    lines: dict[int, ProgressLines] = {}
    ekf: list[ProgressLines] = []

    def on_epoch(ev: dict) -> None:
        k = ev["member"]
        if k not in lines:
            lines[k] = ProgressLines(f"member {k} epoch" if ensemble > 1 else "epoch", every=every, upper_bound=True)
        lines[k].update(ev["epoch"], ev["max_epochs"], _epoch_info(ev))

    def on_ekf(done: int, total: int) -> None:
        if not ekf:
            ekf.append(ProgressLines("EKF Q grid points", every=max(1, total // 4)))
        ekf[0].update(done, total)

    return run_train(ds, insertions, arch, settings, progress=on_epoch, ekf_progress=on_ekf, warm=warm)


def _epoch_info(ev: dict) -> str:
    return f"train {ev['train_loss']:.4f}  val {ev['val_rmse']:.4f}  best {ev['best_val_rmse']:.4f} @ {ev['best_epoch']}"
