"""Argument parsers shared by the command-line apps."""

from __future__ import annotations

import typer


def parse_size(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` -> (width, height), both positive."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected WIDTHxHEIGHT, e.g. 320x240; got {text!r}") from None
    if width < 1 or height < 1:
        raise typer.BadParameter(f"width and height must be positive; got {text!r}")
    return width, height


def run_app(app: typer.Typer) -> None:
    """Run a Typer app as a console script: our known errors print as one clear line (no traceback), exit 2."""
    import sys

    from g3dlf_data.errors import G3dlfError

    try:
        app()
    except G3dlfError as err:
        typer.echo(f"error: {err}", err=True)
        sys.exit(2)
