"""`needle-mj tissues`, `needle-mj demo` and `needle-mj view`: the simulation core's own
commands (the preset table, open-loop steering-like insertions, the rerun viewer), registered
on the app by `register(app)` (entry point "core").
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from needle_mj.cli.support import UserError, console, finite_positive, guarded, load_needle


# ---------------------------------------------------------------------------- tissues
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

    from needle_mj import constants as C
    from needle_mj.experiments.pipeline.demo import DEMO_WRITER, lag_statistics, record_demo, recording_name
    from needle_mj.io import check_output_path, owned_file
    from needle_mj.world import World

    depth_m = finite_positive("--depth-mm", depth_mm) / 1e3
    if depth_m > 0.2:
        raise UserError(f"--depth-mm must be at most 200 mm, got {depth_mm}")
    needle = load_needle(needle_file, links)
    check_output_path(out, ours=DEMO_WRITER)  # an unusable --out fails now, not after the simulation
    sim = World.of_tissue(tissue, needle=needle).simulator()
    t0 = time.perf_counter()
    stats = lag_statistics(sim, [seed + i for i in range(insertions)], depth_m)
    wall = time.perf_counter() - t0
    sim_s = stats.n_samples * C.CONTROL_PERIOD_S
    table = Table(title=f"roll lag |θ − α| in {sim.preset.name}: {insertions} steering-like insertions to {depth_mm:g} mm")
    for col in ("mean (deg)", "p95 (deg)", "max (deg)", "reversals / insertion", "real-time factor"):
        table.add_column(col, justify="right")
    table.add_row(
        f"{np.degrees(stats.mean_rad):.1f}", f"{np.degrees(stats.p95_rad):.1f}", f"{np.degrees(stats.max_rad):.1f}",
        f"{stats.reversals_per_insertion:.1f}", f"{sim_s / wall:.0f}×",
    )
    console.print(table)
    rrd = out / recording_name(sim.preset.name, seed)
    with owned_file(out, rrd.name, DEMO_WRITER) as tmp:  # only ever replaces a recording demo wrote
        record_demo(sim, seed, tmp, depth_m)
    warnings = sim.mujoco_warnings()
    console.print(f"MuJoCo warnings: {warnings or 'none'}")
    console.print(f"rerun recording: {rrd}  (open with: needle-mj view {rrd})", highlight=False)


# ---------------------------------------------------------------------------- view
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


def register(app: typer.Typer) -> None:
    """Add this module's commands to `app` (in the order --help lists them)."""
    app.command()(tissues)
    app.command()(demo)
    app.command()(view)
