"""`needle-mj evaluate` and `needle-mj reproduce` (registered on the main app by `register(app)`).

    needle-mj evaluate --model MODEL --tissue T --trials N --estimators lstm,ekf,rigid,oracle
                       --seed S --out DIR [--no-recordings] [--no-figures] [--record-hz H]
    needle-mj reproduce --out DIR [--quick] [--force] [--workers K]

Numbers are taken as text and parsed here, so that every bad value is reported as one line
(as all commands do) rather than as click's multi-line usage panel.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from needle_mj.cli.support import guarded, int_option


def _estimator_list(text: str) -> tuple[str, ...]:
    from needle_mj.cli.support import UserError

    names = tuple(n.strip() for n in text.split(","))
    if not text.strip() or any(not n for n in names):
        raise UserError(f"--estimators must be a comma-separated list of names, e.g. lstm,ekf,rigid,oracle; got {text!r}")
    return names


def _summary_table(results: dict, title: str):
    from rich.table import Table

    lung = results.get("registration") is not None
    table = Table(title=title)
    cols = ["estimator", "targeting error (mm)\nmean / median / max"]
    if lung:
        cols.append("tracker frame\nmean (mm)")
    cols += ["mean Ω\n(deg)", "collided\nsteers", "reversals\nper trial"]
    for i, c in enumerate(cols):
        table.add_column(c, justify="right", no_wrap=i < 2)
    for name, s in results["summary"].items():
        te = s["targeting_error_m"]
        fmt = lambda x: "–" if x is None else f"{x * 1e3:.2f}"  # noqa: E731
        row = [name, f"{fmt(te['mean'])} / {fmt(te['median'])} / {fmt(te['max'])}"]
        if lung:
            row.append(fmt(s["tracker_frame_error_m"]["mean"]))
        om = s["mean_angular_error_rad"]
        row += ["–" if om is None else f"{math.degrees(om):.1f}", f"{s['trials_with_collisions']} of {s['n_trials']}",
                f"{s['reversals_per_trial']:.0f}"]
        table.add_row(*row)
    return table


class _RichReporter:
    """Draws `needle_mj.experiments.pipeline.reproduce.Reporter` events as rich progress bars, one per stage."""

    def __init__(self, progress, console):
        self.progress = progress
        self.console = console
        self.tasks: dict[str, int] = {}

    def stage(self, key: str, description: str, total: int | None = None) -> None:
        if key not in self.tasks:
            self.tasks[key] = self.progress.add_task(description, total=total, info="")

    def update(self, key: str, completed: int, total: int | None = None, info: str = "") -> None:
        if key in self.tasks:
            kw = {"total": total} if total is not None else {}
            self.progress.update(self.tasks[key], completed=completed, info=info, **kw)

    def done(self, key: str, note: str) -> None:
        if key in self.tasks:
            t = next(x for x in self.progress.tasks if x.id == self.tasks[key])
            total = t.total if t.total is not None else 1
            self.progress.update(self.tasks[key], total=total, completed=total, info=note)
            desc = t.description
        else:
            desc = key
        # a line per finished stage: above the live bars on a terminal, and in a log file
        # (where rich draws the bars only when they stop)
        self.progress.console.print(f"[green]done[/] {desc}: {note}", highlight=False)


def _record_hz(text: str) -> float:
    """--record-hz: the rate of the recordings' 3-D entities, in (0, 40] Hz."""
    from needle_mj.cli.support import UserError

    try:
        hz = float(text)
    except ValueError:
        raise UserError(f"--record-hz must be a number, got {text!r}") from None
    if not math.isfinite(hz) or not 0 < hz <= 40:
        raise UserError(f"--record-hz must be in (0, 40], got {text}")
    return hz


@guarded
def evaluate(
    model: Annotated[Path | None, typer.Option(help="Model directory (LSTM weights; the EKF's tuned Q if it has ekf.json).", metavar="MODEL")] = None,
    tissue: Annotated[str, typer.Option(help="Preset name (gelatin, brain, lung) or a preset .toml.", metavar="T")] = "gelatin",
    trials: Annotated[str, typer.Option(help="Paired trials N (≥ 1); trial k uses child(S, k).", metavar="N")] = "10",
    estimators: Annotated[str, typer.Option(help="Comma-separated estimator names, run in every trial.", metavar="LIST")] = "lstm,ekf,rigid,oracle",
    seed: Annotated[str, typer.Option(help="Root seed S (≥ 0).", metavar="S")] = "0",
    out: Annotated[Path | None, typer.Option(help="Output directory (results.json, figures, .rrd); an earlier evaluation there is replaced.", metavar="DIR")] = None,
    recordings: Annotated[bool, typer.Option("--recordings/--no-recordings", help="Write one rerun recording per trial.")] = True,
    figures: Annotated[bool, typer.Option("--figures/--no-figures", help="Write the PNG figures.")] = True,
    record_hz: Annotated[str, typer.Option("--record-hz", help="Rate of the 3-D entities in the recordings (Hz, ≤ 40).", metavar="H")] = "10",
    randomize: Annotated[bool, typer.Option("--randomize/--no-randomize", help="Start each trial as a real insertion does: draw the pre-wind, the coil's mount, latency, friction and noise scales from the preset's [randomize] table.")] = True,
    workers: Annotated[str, typer.Option(help="Processes running trials side by side (the result is the same for any K).", metavar="K")] = "1",
) -> None:
    """Closed-loop paired trials (same tissue, target and noise for each estimator):
    results.json, figures (PNG) and one rerun recording per trial."""
    from needle_mj.cli.support import UserError, console, fail, progress_bar
    from needle_mj.experiments.pipeline.evaluate import EvaluateSpec, check_out
    from needle_mj.experiments.pipeline.evaluate import evaluate as run_evaluate

    n = int_option("--trials", trials, 1)
    s = int_option("--seed", seed, 0)
    k = int_option("--workers", workers, 1)
    if out is None:
        raise UserError("--out is required")
    hz = _record_hz(record_hz)
    names = _estimator_list(estimators)
    check_out(out)
    spec = EvaluateSpec.create(tissue, seed=s, n_trials=n, estimators=names, model_dir=model,
                               recordings=recordings, figures=figures, record_3d_hz=hz, randomize=randomize)
    progress = progress_bar("evaluate", info=True, eta=False)
    task = progress.add_task(f"{spec.tissue.name}: {n} paired trial(s) × {len(names)} estimator(s)", total=n, info="")

    def on_progress(done: int, total: int, last) -> None:
        info = ""
        if last:
            info = "  ".join(f"{k} {v['targeting_error_m'] * 1e3:.2f} mm" for k, v in last.items())
        progress.update(task, completed=done, info=info)

    try:
        with progress:
            report = run_evaluate(spec, out, workers=k, on_progress=on_progress)
    except KeyboardInterrupt:
        fail(f"interrupted; {out} was left as it was", code=130)
    console.print(_summary_table(report.results, f"{out}: {spec.tissue.name}, seed {s}, {n} paired trial(s)"))
    reg = report.results.get("registration")
    if reg:
        console.print(
            f"registration: TRE mean {reg['tre_m']['mean'] * 1e3:.2f} mm, FRE mean {reg['fre_m']['mean'] * 1e3:.2f} mm "
            f"({reg['n_fiducials']} fiducials); targeting error is to the true target, tracker-frame error to the commanded one",
            highlight=False,
        )
    console.print(
        f"wrote {out / 'results.json'}, {len(report.figures)} figure(s), {len(report.recordings)} recording(s) "
        f"in {report.wall_s:.1f} s" + (f"  (view one: needle-mj view {report.recordings[0]})" if report.recordings else ""),
        highlight=False,
    )

@guarded
def reproduce(
    out: Annotated[Path | None, typer.Option(help="Output directory; a rerun reuses its finished stages.", metavar="DIR")] = None,
    quick: Annotated[bool, typer.Option("--quick", help="The same pipeline at small sizes (about a minute on 2 cores).")] = False,
    force: Annotated[bool, typer.Option("--force", help="Redo every stage (deletes the files an earlier run wrote in DIR: dataset, model, evaluations; nothing else).")] = False,
    workers: Annotated[str, typer.Option(help="Processes for dataset generation (the dataset is the same for any count).", metavar="K")] = "2",
) -> None:
    """The paper end to end: generate the gelatin dataset, train the LSTM, evaluate
    lstm/ekf/rigid/oracle in gelatin, brain and lung, and write DIR/report.md."""
    from rich.table import Table

    from needle_mj.cli.support import UserError, console, fail, progress_bar
    from needle_mj.experiments.pipeline.reproduce import ReproducePlan, inspect_out, table_columns
    from needle_mj.experiments.pipeline.reproduce import reproduce as run_reproduce

    if out is None:
        raise UserError("--out is required")
    k = int_option("--workers", workers, 1)
    plan = ReproducePlan.quick_sizes() if quick else ReproducePlan.paper_sizes()
    inspect_out(out, plan, force)  # refuse an unusable DIR before drawing anything
    progress = progress_bar("reproduce", info=True, eta=False)
    try:
        with progress:
            result = run_reproduce(plan, out, force=force, workers=k, reporter=_RichReporter(progress, console))
    except KeyboardInterrupt:
        fail(f"interrupted; finished stages are kept in {out}: rerun the same command to resume", code=130)
    from rich import box

    title = f"side by side with the paper (full table: {out / 'report.md'})"
    if quick:
        title += "; --quick sizes are too small to compare"
    table = Table(title=title, box=box.SIMPLE_HEAD, padding=(0, 1), pad_edge=False, collapse_padding=True)
    cols = table_columns(plan)
    rows = [[r["short"], *[r[src].get(n, "–") for _k, src, n in cols]] for r in result.table]
    table.add_column("measure", no_wrap=True, min_width=max(len(r[0]) for r in rows))
    for j, (key, _src, _n) in enumerate(cols, start=1):
        width = max([len(r[j]) for r in rows] + [len(w) for w in key.split()])
        table.add_column(key.replace(" ", "\n"), justify="right", no_wrap=True, min_width=width)
    for r in rows:
        table.add_row(*r)
    console.print(table)
    console.print(
        "stages: " + "; ".join(f"{s.name} {s.status} {s.wall_s:.1f} s" for s in result.stages)
        + f"; total {result.wall_s:.1f} s",
        highlight=False,
    )
    console.print(f"report: {out / 'report.md'}", highlight=False)


def register(app: typer.Typer) -> None:
    """Add this module's commands to `app` (in the order --help lists them)."""
    app.command()(evaluate)
    app.command()(reproduce)
