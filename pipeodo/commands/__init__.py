"""One module per CLI verb; each exposes ``command`` with typer annotations.

Modules here import only typer and the standard library at module level; heavy imports
go inside the command function. Register a verb by adding one import and one tuple in
:func:`_register` (order = order in ``pipeodo --help``).
"""

from __future__ import annotations

from collections.abc import Callable

COMMANDS: list[tuple[str, Callable]] = []


def _register() -> None:
    # one import and one tuple per verb, e.g.:
    #   from pipeodo.commands import info
    #   COMMANDS.append(("info", info.command))
    from pipeodo.commands import simulate

    COMMANDS.append(("simulate", simulate.command))
    from pipeodo.commands import eval_cmd

    COMMANDS.append(("eval", eval_cmd.command))
    from pipeodo.commands import info

    COMMANDS.append(("info", info.command))
    from pipeodo.commands import check

    COMMANDS.append(("check", check.command))
    from pipeodo.commands import live

    COMMANDS.append(("live", live.command))
    from pipeodo.commands import record

    COMMANDS.append(("record", record.command))
    from pipeodo.commands import run

    COMMANDS.append(("run", run.command))
    from pipeodo.commands import demo

    COMMANDS.append(("demo", demo.command))


_register()
