"""The ``pipeodo`` command line (typer).

Each verb lives in its own module under :mod:`pipeodo.app.commands` and imports its heavy
dependencies (numpy, rosbags, the estimator) inside the command function, so that
``pipeodo --help`` stays fast. A :class:`~pipeodo.core.errors.PipeodoError` is printed as a
one-line message (no traceback) and exits with status 2.
"""

from __future__ import annotations

import logging
import sys

import typer

from pipeodo.app.commands import COMMANDS

app = typer.Typer(
    name="pipeodo",
    help="Fallback odometry and field checks for in-pipe inspection crawlers.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages."),
) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )


for _name, _func in COMMANDS:
    app.command(_name)(_func)


def main(argv: list[str] | None = None) -> int:
    """Entry point: typer handles usage errors (exit 2, with its own message); a
    PipeodoError is a user error printed as one line (exit 2), never a traceback."""
    from pipeodo.core.errors import PipeodoError

    try:
        app(args=argv, prog_name="pipeodo")
    except PipeodoError as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        return 2
    except KeyboardInterrupt:
        typer.secho("interrupted", err=True)
        return 130
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
