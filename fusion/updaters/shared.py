"""The one shared update every updater calls, with its health bookkeeping, and the view of the
filter that updaters read and correct."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from fusion.imu_buffer import ImuBuffer
from fusion.models.measurement import Measurement
from fusion.sigma_points import merwe_weights
from fusion.state import Layout
from fusion.update import UpdateResult, gate_threshold, stacked_update, unscented_update


class FilterView(Protocol):
    """The filter as updaters see it (the :class:`fusion.estimator.Estimator` is one)."""

    x: np.ndarray  # nominal state (corrected in place)
    P: np.ndarray  # error-state covariance (corrected in place)
    t_s: float  # filter time (s)
    k: int  # index of the last IMU sample integrated
    imu: ImuBuffer
    health: object  # fusion.health.Health
    layout: Layout


class SharedUpdate:
    """Gate, apply and record one measurement (or a joint one) through :mod:`fusion.update`."""

    def __init__(self, f: FilterView, gate_probability: float):
        self.f = f
        self.weights = merwe_weights(f.layout.dim)
        self.n_enc = f.layout.n_scales  # every scale state (encoders, wheel odometry)
        self.n_clones = f.layout.n_clones
        self.gate_p = gate_probability

    def __call__(self, name: str, m: Measurement) -> UpdateResult:
        """Update with ``m`` under model ``name`` unless the model is switched off."""
        f = self.f
        h = f.health
        if not h.enabled(name, f.t_s):
            h.reject(name, "switched_off")
            return UpdateResult(float("nan"), False, m.dim)
        res = unscented_update(f.x, f.P, self.weights, self.n_enc, self.n_clones, m.residual, m.z, m.R,
                               gate_threshold(m.dim, self.gate_p), m.params, m.force)
        h.nis_record(name, m.dim, res.nis, res.accepted, f.t_s)
        if res.spd_repaired:
            h.spd_repairs += 1
        return res

    def joint(self, parts: list[Measurement]) -> list[float] | None:
        """One joint update of several measurements, each gated on its marginal NIS: the NIS
        per part if applied, None (nothing changed) if any part failed its gate."""
        f = self.f
        return stacked_update(f.x, f.P, self.weights, self.n_enc, self.n_clones,
                              [(m.residual, m.z, m.R, m.params) for m in parts], self.gate_p)
