"""Commands registered on the main app by `register(app)` (filled in by the issue work)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    return None
