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
