"""The one return type of every measurement model: a :class:`Measurement` for the shared update,
or a :class:`Rejection` that says why the input gives none.

A measurement carries its compiled residual (``residual(x, X, z, params) -> Y (2n+1, m)``) with
its inputs; its dimension ``m`` is that of its noise ``R`` (``dim``), never a literal at the call.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Measurement:
    """What the shared unscented update needs: residual function, z, R (m x m), params, force."""

    residual: Callable
    z: np.ndarray
    R: np.ndarray
    params: np.ndarray
    force: bool = False  # fuse regardless of the chi-square gate (encoder re-lock)

    @property
    def dim(self) -> int:
        return int(self.R.shape[0])


@dataclass(frozen=True, slots=True)
class Rejection:
    """No measurement from this input; ``reason`` names why (reported in the health stats)."""

    reason: str


ModelOutput = Measurement | Rejection
