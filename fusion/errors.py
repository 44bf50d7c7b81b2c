"""The estimator's error."""

from __future__ import annotations

from pipeodo.core.errors import PipeodoError


class EstimatorError(PipeodoError):
    """The estimator was asked for something it cannot give (no state yet, time out of range)."""
