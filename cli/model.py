"""`g3dlf`: the model side (pretraining g3D-LF from g3dlf-data shards). Training lands in a later release."""

from __future__ import annotations

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.split("\n")[0])


@app.command()
def version() -> None:
    """Print the installed g3dlf-data version."""
    from importlib.metadata import version as installed

    typer.echo(installed("g3dlf-data"))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
