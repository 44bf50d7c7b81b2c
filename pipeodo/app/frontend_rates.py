"""The front-ends' rates and the decimators that hold them (replay and the live frame admission share them)."""

from __future__ import annotations

from dataclasses import dataclass

from pipeodo.core.errors import ConfigError


@dataclass(frozen=True)
class FrontendRates:
    """Processing rates (Hz) of the front-ends; 0 switches one off. Defaults meet >= 10x real time
    on one core here with the reference sensor rates (tools/bench_pipeline.py)."""

    ring_hz: float = 1.0
    visual_hz: float = 2.0  # frame *pairs* per second (two consecutive visual frames each)
    lidar_hz: float = 2.0
    visual_scale: float = 0.5  # visual frames decoded at this scale (JPEG DCT scaling: 1, 0.5, 0.25)

    @classmethod
    def parse(cls, text: str | None) -> "FrontendRates":
        """'ring=2,visual=5,lidar=2' -> FrontendRates (unnamed keep their defaults)."""
        if not text:
            return cls()
        vals = {}
        for item in text.split(","):
            if not item.strip():
                continue
            k, _, v = item.partition("=")
            key = {"ring": "ring_hz", "visual": "visual_hz", "lidar": "lidar_hz", "visual_scale": "visual_scale"}.get(
                k.strip()
            )
            try:
                f = float(v)
            except ValueError:
                f = -1.0
            if key is None or f < 0:
                raise ConfigError(f"--rates: {item!r} must look like ring=2, visual=5 or lidar=2 (Hz, >= 0)")
            vals[key] = f
        return cls(**vals)


@dataclass
class Decimator:
    """Keeps a frame when at least ``1/rate`` (minus half a source period) has passed since the
    last one kept; a frame it does not keep leaves its state as it was."""

    rate_hz: float
    source_hz: float
    last_ns: int | None = None

    def keep(self, t_ns: int) -> bool:
        if self.rate_hz <= 0:
            return False
        if self.last_ns is None or t_ns - self.last_ns >= 1e9 / self.rate_hz - 0.5e9 / max(self.source_hz, 1e-9):
            self.last_ns = int(t_ns)
            return True
        return False


def make_decimators(robot, rates: FrontendRates, enabled) -> tuple[Decimator, Decimator, Decimator]:
    """(ring, visual, lidar): the front-ends' decimation (:class:`FrontEnds` and the live runner's
    admission of frames, :class:`pipeodo.app.live.estimator.FrameAdmission`, use the same)."""
    enabled = set(enabled)
    half = robot.camera.rate_hz  # visual and profile frames each at the camera rate, interleaved
    return (Decimator(rates.ring_hz if "ring" in enabled else 0.0, half),
            Decimator(rates.visual_hz if "visual_velocity" in enabled else 0.0, half),
            Decimator(rates.lidar_hz if ({"cylinder_axis", "icp"} & enabled) else 0.0, robot.lidar.rate_hz))
