"""One module per CLI verb; each exposes ``command`` with typer annotations.

Modules here import only typer and the standard library at module level; heavy imports
go inside the command function. Register a verb by adding one import and one tuple in
:func:`_register` (order = order in ``pipeodo --help``).
"""

from __future__ import annotations

from collections.abc import Callable

COMMANDS: list[tuple[str, Callable]] = []


def _register() -> None:
    # the order of a field day: try it, simulate, estimate, evaluate, check, inspect, on the crawler
    from pipeodo.app.commands import check, demo, eval_cmd, info, live, record, run, simulate

    COMMANDS.extend(
        [
            ("demo", demo.command),
            ("simulate", simulate.command),
            ("run", run.command),
            ("eval", eval_cmd.command),
            ("check", check.command),
            ("info", info.command),
            ("live", live.command),
            ("record", record.command),
        ]
    )


_register()
