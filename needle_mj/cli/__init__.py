"""The `needle-mj` command line, the top layer: the app (`app`: typer + rich, `main`), the
helpers every command shares (`support`), and one module per group of commands (`core`,
`generate`, `estimators`, `evaluate`, `recordings`, `replay`, `ecosystem`, `learning`).

The app imports its command modules directly; the entry-point group "needle_mj.commands"
is only for commands of other installed packages. Command modules import their helpers
from `support`, never from `app`, and nothing below this package imports it.
"""


def main() -> None:
    """The `needle-mj` entry point (`needle_mj.cli.app.main`), importable from the package
    without loading the commands first."""
    from needle_mj.cli.app import main as run

    run()
