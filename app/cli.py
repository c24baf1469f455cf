"""The ``atdn`` launcher: one typer app, with the command groups of each package mounted on it.

Known errors (the ``AtdnError`` tree of ``models`` and the service's own) become one clear
line on stderr and exit code 1, the way evo's launcher does it.
"""

from __future__ import annotations

import sys

import typer

from models.cli import register as register_models

cli = typer.Typer(
    name="atdn",
    help="ATDN keyframe map database: synthetic data, networks, evaluation and the map service.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
register_models(cli)


def main() -> None:
    from models.errors import AtdnError

    try:
        cli()
    except AtdnError as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        sys.exit(1)


if __name__ == "__main__":
    main()
