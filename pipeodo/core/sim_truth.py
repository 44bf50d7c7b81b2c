"""The simulator's truth sections of the robot description (``imu.sim``, ``wheel_odometry.sim``).

Part of :mod:`pipeodo.core.config` (re-exported there), kept in its own file: the true imperfections
the simulator gives a sensor; the estimator never reads them. Documented in docs/scenarios.md.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


IMU_CHANNELS = ("gx", "gy", "gz", "ax", "ay", "az")


class ImuFreeze(_Strict):
    """A freeze of some IMU channels: from ``t_start_s`` (log time from its start) for ``duration_s`` the
    ``channels`` ("gyro", "accel", "all" or axes such as "gx" or "gx,gz") repeat their last value."""

    t_start_s: NonNeg
    duration_s: Annotated[float, Field(gt=0)]
    channels: str = "gyro"

    @field_validator("channels")
    @classmethod
    def _channels(cls, v: str) -> str:
        bad = [c for c in v.replace(" ", "").split(",") if c not in ("gyro", "accel", "all") + IMU_CHANNELS]
        if bad or not v.strip():
            raise ValueError(f"unknown IMU channel(s) {bad}; give gyro, accel, all or axes of {','.join(IMU_CHANNELS)}")
        return v.replace(" ", "")


class ImuSimTruth(_Strict):
    """True imperfections of the simulated IMU (ignored by the estimator). Freezes: the listed ones
    and, at ``freezes_per_min`` (Poisson), random ones of a duration uniform in ``freeze_duration_s``
    on ``freeze_channels``."""

    gyro_scale_error_ppm: NonNeg = 3000.0
    accel_scale_error_ppm: NonNeg = 3000.0
    misalignment_rad: NonNeg = 1e-3
    gyro_initial_bias_rad_s: NonNeg = 2e-3
    accel_initial_bias_m_s2: NonNeg = 0.05
    freezes: list[ImuFreeze] = Field(default_factory=list)
    freezes_per_min: NonNeg = 0.0
    freeze_duration_s: tuple[Pos, Pos] = (1.3, 2.8)
    freeze_channels: str = "gyro"

    @model_validator(mode="after")
    def _random_freezes(self) -> "ImuSimTruth":
        ImuFreeze(t_start_s=0.0, duration_s=1.0, channels=self.freeze_channels)  # same channel check
        if self.freeze_duration_s[1] < self.freeze_duration_s[0]:
            raise ValueError(f"freeze_duration_s must be (shortest, longest); got {self.freeze_duration_s}")
        return self


class WheelOdometrySimTruth(_Strict):
    """True behaviour of a simulated wheel odometry (ignored by the estimator)."""

    scale_error: float = 0.01  # reported speed = true speed * (1 + scale_error), outside slip
    noise_m_s: NonNeg = 0.005  # white noise on each linear component
    angular_noise_rad_s: NonNeg = 0.01  # white noise on each angular component
    # the wheels' slip bursts when the robot has no encoders (else encoders[0].sim's)
    slip_bursts_per_100m: NonNeg = 2.0
    slip_burst_duration_s: NonNeg = 1.0
    slip_fraction: Annotated[float, Field(ge=0, le=1)] = 0.3
