"""`needle-mj` command line (typer + rich).

Every command validates its input and fails with one line on stderr and a non-zero exit;
nothing half-written is left where a good output was.
"""

from __future__ import annotations

import functools
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated, Callable

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(
    name="needle-mj",
    help="MuJoCo testbed for steering long, torsionally compliant bevel-tip needles.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)


class UserError(Exception):
    """A problem with the user's input; reported as one line."""


def fail(message: str, code: int = 2) -> None:
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def guarded(fn: Callable) -> Callable:
    """Turn expected failures into one clear line and exit code 2."""
    from pydantic import ValidationError

    from needle_mj.config import ConfigError

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except (UserError, ConfigError, ValueError, FileNotFoundError, PermissionError, IsADirectoryError) as err:
            msg = str(err).splitlines()[0] if str(err) else type(err).__name__
            if isinstance(err, ValidationError):
                from needle_mj.config import validation_error_line

                msg = validation_error_line(err, "parameter")
            fail(msg)
        except OSError as err:  # read-only file system, full disk, a path under a file, ...: one line naming the path
            from needle_mj.io import os_error_line

            fail(os_error_line(err))

    return wrapper


def int_option(name: str, text: str | None, minimum: int, required: bool = True) -> int | None:
    """An integer option given as text (so a bad value is one line, not click's usage panel):
    `None` when absent and not required; UserError when absent and required, not an integer, or
    below `minimum`."""
    if text is None:
        if required:
            raise UserError(f"{name} is required")
        return None
    try:
        value = int(text.strip())
    except ValueError:
        raise UserError(f"{name} must be an integer, got {text!r}") from None
    if value < minimum:
        raise UserError(f"{name} must be at least {minimum}, got {value}")
    return value


def _finite_positive(name: str, value: float) -> float:
    if not math.isfinite(value) or value <= 0:
        raise UserError(f"{name} must be a positive finite number, got {value}")
    return value


def load_needle(path: Path | None, n_links: int | None = None):
    """NeedleParams from an optional TOML file (its fields, SI units) and an N override."""
    import tomllib

    from needle_mj.config import NeedleParams, validated

    values: dict = {}
    what = "needle"
    if path is not None:
        if path.is_dir():
            raise UserError(f"needle file {path} is a directory, not a .toml file")
        if not path.is_file():
            raise UserError(f"needle file not found: {path}")
        try:
            values = tomllib.loads(path.read_bytes().decode("utf-8"))
        except UnicodeDecodeError as err:
            raise UserError(f"malformed needle file {path}: not UTF-8 text (byte {err.start}); TOML files are UTF-8") from None
        except tomllib.TOMLDecodeError as err:
            raise UserError(f"malformed needle file {path}: {str(err).splitlines()[0]}") from None
        if "needle" in values:
            if not isinstance(values["needle"], dict):
                raise UserError(
                    f"malformed needle file {path}: 'needle' must be a TOML table of NeedleParams fields, "
                    f"got {type(values['needle']).__name__}"
                )
            values = values["needle"]
        what = f"needle file {path}"
    if n_links is not None:
        values["n_links"] = n_links
    return validated(NeedleParams, what, **values)


# ---------------------------------------------------------------------------- tissues
@app.command()
@guarded
def tissues(
    preset: Annotated[list[Path] | None, typer.Argument(help="Extra user preset files to validate and list.")] = None,
) -> None:
    """List the tissue presets and their key parameters."""
    from needle_mj.config import load_tissue, preset_names

    rows = [load_tissue(n) for n in preset_names()] + [load_tissue(p) for p in preset or []]
    table = Table(title="tissue presets (SI units; Coulomb in N·m/m, viscous in N·m·s/m)")
    for col in ("name", "κ (1/m)", "Coulomb", "viscous", "stick–slip", "heterogeneity", "scenario"):
        table.add_column(col)
    for t in rows:
        c, f = t.curvature, t.friction
        scenario = []
        if t.route is not None:
            scenario.append(f"{len(t.route)}-segment route")
        if t.obstacles is not None:
            scenario.append(f"{t.obstacles.count} obstacles")
        if t.registration is not None:
            scenario.append(f"registration σ {t.registration.fiducial_noise_m * 1e3:.1f} mm")
        if t.sensor:
            scenario.append("sensor: " + ", ".join(t.sensor))
        table.add_row(
            t.name,
            f"{c.mean_per_m:.2f} ± {c.spread_per_m:.2f}",
            f"{f.coulomb_nm_per_m:.2e}",
            f"{f.viscous_nms_per_m:.1e}",
            f"{f.stick_slip_ratio:.2f}",
            f"LN σ {f.coulomb_spread:.2f}, depth {f.depth_variation:.2f}",
            "; ".join(scenario) or "clean field",
        )
    console.print(table)
    for t in rows:
        console.print(f"[bold]{t.name}[/]: {t.description}", highlight=False)


# ---------------------------------------------------------------------------- demo
@app.command()
@guarded
def demo(
    tissue: Annotated[str, typer.Option(help="Preset name or path to a preset .toml.")] = "gelatin",
    seed: Annotated[int, typer.Option(min=0, help="Root seed.")] = 0,
    insertions: Annotated[int, typer.Option(min=1, help="Insertions for the lag statistics.")] = 5,
    depth_mm: Annotated[float, typer.Option(help="Insertion depth (mm).")] = 60.0,
    links: Annotated[int | None, typer.Option(help="Number of links N (default: the model default).")] = None,
    needle_file: Annotated[
        Path | None, typer.Option("--needle", help="TOML file of needle parameters (NeedleParams fields, SI units).")
    ] = None,
    out: Annotated[Path, typer.Option(help="Output directory for the rerun recording.")] = Path("needle-mj-demo"),
) -> None:
    """Steering-like open-loop insertions: print the roll lag |θ−α| and write a .rrd."""
    import numpy as np

    from needle_mj.demo import lag_statistics, record_demo
    from needle_mj.simulator import Simulator

    depth_m = _finite_positive("--depth-mm", depth_mm) / 1e3
    if depth_m > 0.2:
        raise UserError(f"--depth-mm must be at most 200 mm, got {depth_mm}")
    needle = load_needle(needle_file, links)
    from needle_mj.io import check_output_path

    check_output_path(out)  # an unwritable --out fails now, not after the simulation
    sim = Simulator(tissue, needle=needle)
    t0 = time.perf_counter()
    stats = lag_statistics(sim, [seed + i for i in range(insertions)], depth_m)
    wall = time.perf_counter() - t0
    sim_s = stats.n_samples * 0.025
    table = Table(title=f"roll lag |θ − α| in {sim.preset.name}: {insertions} steering-like insertions to {depth_mm:g} mm")
    for col in ("mean (deg)", "p95 (deg)", "max (deg)", "reversals / insertion", "real-time factor"):
        table.add_column(col, justify="right")
    table.add_row(
        f"{np.degrees(stats.mean_rad):.1f}", f"{np.degrees(stats.p95_rad):.1f}", f"{np.degrees(stats.max_rad):.1f}",
        f"{stats.reversals_per_insertion:.1f}", f"{sim_s / wall:.0f}×",
    )
    console.print(table)
    rrd = out / f"demo_{sim.preset.name}_seed{seed}.rrd"
    record_demo(sim, seed, rrd, depth_m)
    warnings = sim.mujoco_warnings()
    console.print(f"MuJoCo warnings: {warnings or 'none'}")
    console.print(f"rerun recording: {rrd}  (open with: needle-mj view {rrd})", highlight=False)


# ---------------------------------------------------------------------------- view
@app.command()
@guarded
def view(rrd: Annotated[Path, typer.Argument(help="A .rrd recording.")]) -> None:
    """Open a recording in the rerun viewer (or say how, where no viewer can be shown)."""
    import os

    if rrd.is_dir():
        raise UserError(f"{rrd} is a directory, not a rerun recording (.rrd file)")
    if not rrd.is_file():
        raise UserError(f"recording not found: {rrd}")
    with rrd.open("rb") as fh:
        if fh.read(4) not in (b"RRF2", b"RRF3", b"RRIS"):
            raise UserError(f"not a rerun recording (.rrd): {rrd}")
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform in ("darwin", "win32")
    if not has_display or not Path(exe).exists():
        console.print(
            f"No display here. Copy {rrd} to a machine with rerun-sdk 0.41 and run:  rerun {rrd.name}\n"
            f"or serve it to a browser from here:  rerun --web-viewer {rrd}",
            highlight=False,
        )
        return
    subprocess.Popen([exe, str(rrd)])
    console.print(f"opened {rrd} in the rerun viewer")


# Commands that live beside their package register themselves on `app` through a
# `register(app)` function in these modules.
_COMMAND_MODULES: tuple[str, ...] = (
    "needle_mj.cli_generate",
    "estimation.cli",
    "control.cli",
    "needle_mj.experiments.cli_import",
    "needle_mj.experiments.cli_replay",
    "needle_mj.experiments.cli_ecosystem",
    "needle_mj.experiments.cli_learning",
)


def _register_commands() -> None:
    import importlib

    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(app)


_register_commands()


def _show_warning_one_line(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings (e.g. a plausibility warning on an unusual parameter) as one "warning:" line."""
    text = str(message).splitlines()[0] if str(message) else category.__name__
    err_console.print(f"[bold yellow]warning:[/] {text}", highlight=False, soft_wrap=True)


def main() -> None:
    """Entry point. The argument parser's own usage errors (a bad option value, an unknown
    option, a missing argument) are reported as one line too, instead of a usage box."""
    import warnings

    warnings.showwarning = _show_warning_one_line
    try:
        # without standalone mode click returns a raised Exit's code instead of exiting
        code = app(standalone_mode=False)
        if isinstance(code, int) and not isinstance(code, bool):
            sys.exit(code)
    except typer.Exit as err:
        sys.exit(err.exit_code)
    except typer.Abort:
        err_console.print("[bold red]error:[/] interrupted", highlight=False)
        sys.exit(130)
    except Exception as err:
        # typer vendors click; its ClickException family carries format_message/exit_code
        if not (hasattr(err, "format_message") and hasattr(err, "exit_code")):
            raise
        ctx = getattr(err, "ctx", None)
        hint = f" (see: needle-mj {ctx.info_name} --help)" if ctx is not None and ctx.parent is not None else ""
        err_console.print(f"[bold red]error:[/] {err.format_message()}{hint}", highlight=False, soft_wrap=True)
        sys.exit(err.exit_code or 2)


if __name__ == "__main__":
    main()
