"""What every `needle-mj` command module shares (the CLI layer): the consoles, the one-line
failure, the `guarded` decorator that turns expected errors into that line, the parsers
of options given as text, and the one progress bar.

Command modules import this, never the app (`needle_mj.cli.app`), so the app imports its
commands and nothing imports the app back.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Callable

import typer
from rich.console import Console

console = Console()
err_console = Console(stderr=True)


class UserError(Exception):
    """A problem with the user's input; reported as one line."""


def fail(message: str, code: int = 2) -> None:
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def guarded(fn: Callable) -> Callable:
    """Turn expected failures into one clear line and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        # imported when a command runs, not when the app registers it: pydantic and the
        # configuration models are most of what `needle-mj --help` would otherwise load
        from pydantic import ValidationError

        from needle_mj.config import ConfigError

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


def finite_positive(name: str, value: float) -> float:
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


def progress_bar(label: str, *, info: bool = False, eta: bool = True):
    """The progress bar of every long command (rich): "label description", the bar, done/total,
    the elapsed time, optionally the ETA and a free-text field `info` (task.fields["info"]).
    Not transient: the last state stays on screen as a record of the run."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    columns = [TextColumn(f"[bold]{label}[/] " + "{task.description}"), BarColumn(bar_width=24), MofNCompleteColumn(),
               TimeElapsedColumn()]
    if eta:
        columns += [TextColumn("eta"), TimeRemainingColumn()]
    if info:
        columns.append(TextColumn("{task.fields[info]}"))
    return Progress(*columns, console=console, transient=False)


def duration_text(seconds: float) -> str:
    """A duration for a progress line: "42 s", "3 min 05 s", "1 h 02 min"."""
    s = max(0, int(round(seconds)))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


class ProgressLines:
    """Progress as plain lines, for an output that is not a terminal (a log file, a pipe), where
    a rich bar shows nothing until it ends. `update(done, total, info)` prints
    `LABEL done/total  info  elapsed …, ETA …` on the first step, every `every`-th step, at the
    end, and whenever `min_interval_s` has passed since the last line. The ETA is the mean time
    per step since the first update times the steps left (the work before the first step, such
    as loading, does not count); `upper_bound` says "at most" where a run may stop early."""

    def __init__(self, label: str, *, every: int = 10, min_interval_s: float = 30.0, upper_bound: bool = False,
                 out: Console | None = None, clock: Callable[[], float] | None = None):
        import time

        self.label, self.every, self.min_interval_s, self.upper_bound = label, max(1, int(every)), min_interval_s, upper_bound
        self.out = out or console
        self.clock = clock or time.perf_counter
        self.t0 = self.clock()
        self.first: tuple[float, int] | None = None
        self.last = -math.inf
        self.lines = 0

    def update(self, done: int, total: int, info: str = "") -> None:
        now = self.clock()
        if self.first is None:
            self.first = (now, done)
        if not (done <= 1 or done >= total or done % self.every == 0 or now - self.last >= self.min_interval_s):
            return
        elapsed = now - self.t0
        t1, d1 = self.first
        if done >= total:
            when = ", done"
        elif done > d1:
            eta = (now - t1) / (done - d1) * (total - done)
            when = f", ETA {'at most ' if self.upper_bound else ''}{duration_text(eta)}"
        else:
            when = ""
        self.out.print(f"{self.label} {done}/{total}  {info + '  ' if info else ''}elapsed {duration_text(elapsed)}{when}",
                       highlight=False, soft_wrap=True)
        self.last = now
        self.lines += 1


def check_prewind_option(value: float | None) -> None:
    """--prewind-rad: finite and within the needle's plausible wind-up (it sizes the wind-up
    drive, and the needle's elastic limit bounds it); one line otherwise."""
    if value is None:
        return
    from needle_mj import constants as C
    from needle_mj.config import check_plausible

    if not math.isfinite(value):
        raise UserError(f"--prewind-rad must be finite, got {value}")
    try:
        check_plausible(value, C.PREWIND_BOUNDS, "--prewind-rad")
    except ValueError as err:
        raise UserError(f"--prewind-rad: {err}") from None
