"""`needle-mj` command line (typer + rich): the app, its own commands, and other packages'.

Every command validates its input and fails with one line on stderr and a non-zero exit;
nothing half-written is left where a good output was.

needle-mj's own commands live in this package, one module per group, each with a
`register(app)`; the app imports them directly, in the order --help lists them. Another
installed package adds commands by declaring an entry point of the group
"needle_mj.commands" that names its `register(app)`; those follow, in name order. Command
modules import their helpers from `needle_mj.cli.support`, never this module.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from types import ModuleType

import typer

from needle_mj.cli import core, ecosystem, estimators, evaluate, generate, learning, recordings, replay
from needle_mj.cli.support import err_console

ENTRY_POINT_GROUP = "needle_mj.commands"

OWN_COMMANDS: tuple[ModuleType, ...] = (core, generate, estimators, evaluate, recordings, replay, ecosystem, learning)
"""needle-mj's command modules, in the order --help lists their commands (tissues, demo, view,
generate, train, score, evaluate, reproduce, import, ...)."""

app = typer.Typer(
    name="needle-mj",
    help="MuJoCo testbed for steering long, torsionally compliant bevel-tip needles.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def command_entry_points() -> list:
    """The installed entry points of ENTRY_POINT_GROUP (other packages' commands), one per
    name, in name order."""
    from importlib.metadata import entry_points

    found = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    return [found[name] for name in sorted(found)]


def register_commands(target: typer.Typer, own: tuple[ModuleType, ...] = OWN_COMMANDS) -> list[str]:
    """Register needle-mj's own commands, then every plugin entry point's `register(target)`.
    Returns one line per plugin that could not be loaded or registered (the others are
    registered). An error in needle-mj's own commands is a bug and is raised."""
    for module in own:
        module.register(target)
    problems = []
    for ep in command_entry_points():
        try:
            register: Callable[[typer.Typer], None] = ep.load()
            register(target)
        except Exception as err:  # a broken plugin: any error of its import or its register()
            reason = str(err).splitlines()[0] if str(err) else ""
            problems.append(
                f"the command plugin {ep.name!r} ({ep.value}) cannot be loaded: {type(err).__name__}"
                f"{': ' + reason if reason else ''} (reinstall the package that provides it)"
            )
    return problems


LOAD_PROBLEMS = register_commands(app)
"""Why entry points failed to load; `main` refuses to run while there is any."""


def _show_warning_one_line(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings (e.g. a plausibility warning on an unusual parameter) as one "warning:" line."""
    text = str(message).splitlines()[0] if str(message) else category.__name__
    err_console.print(f"[bold yellow]warning:[/] {text}", highlight=False, soft_wrap=True)


def main() -> None:
    """Entry point. The argument parser's own usage errors (a bad option value, an unknown
    option, a missing argument) are reported as one line too, instead of a usage box."""
    import warnings

    if LOAD_PROBLEMS:
        # a command that silently went missing would look like a typo; name the broken plugin
        more = f" (and {len(LOAD_PROBLEMS) - 1} more)" if len(LOAD_PROBLEMS) > 1 else ""
        err_console.print(f"[bold red]error:[/] {LOAD_PROBLEMS[0]}{more}", highlight=False, soft_wrap=True)
        sys.exit(2)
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
