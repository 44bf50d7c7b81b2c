"""``pipeodo record``: what ``pipeodo live`` does, without the estimator."""

from __future__ import annotations

from pipeodo.app.commands.live import make_command

command = make_command(
    estimate=False,
    output_help="Output directory (log/, summary.json).",
    doc="Record every sensor into a run log without estimating (crash-safe: a power cut loses < 1 s).",
)
