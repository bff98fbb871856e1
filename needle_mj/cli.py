"""`needle-mj` command line (typer + rich): the app, and the commands it finds.

Every command validates its input and fails with one line on stderr and a non-zero exit;
nothing half-written is left where a good output was.

Commands are plugins. Each module that provides some has a `register(app)` function and is
listed as an entry point of the group "needle_mj.commands" (pyproject.toml
`[project.entry-points."needle_mj.commands"]`); another installed package adds its commands
the same way. The app imports them; they import their helpers from
`needle_mj.experiments.cli_support`, never this module, so there is no import cycle.
"""

from __future__ import annotations

import sys

import typer

from needle_mj.experiments.cli_support import err_console

ENTRY_POINT_GROUP = "needle_mj.commands"

COMMAND_ORDER: tuple[str, ...] = ("core", "generate", "estimation", "evaluate", "import", "replay", "ecosystem", "learning")
"""This package's own entry points, in the order their commands are listed by --help
(tissues, demo, view, generate, train, score, evaluate, reproduce, import, ...); another
package's follow, in name order."""

app = typer.Typer(
    name="needle-mj",
    help="MuJoCo testbed for steering long, torsionally compliant bevel-tip needles.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def command_entry_points() -> list:
    """The installed entry points of ENTRY_POINT_GROUP in listing order (one per name)."""
    from importlib.metadata import entry_points

    found = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    rank = {name: k for k, name in enumerate(COMMAND_ORDER)}
    return sorted(found.values(), key=lambda ep: (rank.get(ep.name, len(rank)), ep.name))


def register_commands(target: typer.Typer) -> list[str]:
    """Load every command entry point and call its `register(target)`. Returns one line per
    entry point that could not be loaded or registered (the others are registered)."""
    eps = command_entry_points()
    # this package's own commands missing: its installed metadata predates them (e.g. a stale
    # needle_mj.egg-info that shadows the installed one)
    problems = [
        f"the installed metadata of needle-mj lists no command plugin {name!r} (entry-point group "
        f"{ENTRY_POINT_GROUP}); it is stale: reinstall, e.g. pip install -e ."
        for name in COMMAND_ORDER if name not in {ep.name for ep in eps}
    ]
    for ep in eps:
        try:
            ep.load()(target)
        except Exception as err:  # a broken plugin: any error of its import or its register()
            reason = str(err).splitlines()[0] if str(err) else ""
            problems.append(
                f"the command plugin {ep.name!r} ({ep.value}) cannot be loaded: {type(err).__name__}"
                f"{': ' + reason if reason else ''} (reinstall the package that provides it, e.g. pip install -e .)"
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


if __name__ == "__main__":
    main()
