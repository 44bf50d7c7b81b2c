"""Outputs of a live session: TUM poses, JSON lines, the UDP/JSON status stream, and their JSON helpers.
"""

from __future__ import annotations

import json
import logging
import math
import socket
from pathlib import Path

import numpy as np

from pipeodo.core.jsonio import json_default_finite

log = logging.getLogger(__name__)


def quat_wxyz_to_rpy_deg(q: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (ZYX Tait-Bryan, degrees) of R_WB: for the operator display only."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


class TumWriter:
    """Append poses to a TUM file (``t tx ty tz qx qy qz qw``), flushed in small batches."""

    def __init__(self, path: str | Path, flush_every: int = 10) -> None:
        self.path = Path(path)
        self._f = open(self.path, "w", encoding="utf-8")  # noqa: SIM115
        self._n = 0
        self.flush_every = flush_every
        self.count = 0

    def write(self, t_ns: int, p_WB, quat_wxyz) -> None:
        w, x, y, z = (float(v) for v in quat_wxyz)
        px, py, pz = (float(v) for v in p_WB)
        self._f.write(f"{t_ns / 1e9:.9f} {px:.6f} {py:.6f} {pz:.6f} {x:.9f} {y:.9f} {z:.9f} {w:.9f}\n")
        self._n += 1
        self.count += 1
        if self._n >= self.flush_every:
            self._f.flush()
            self._n = 0

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


class JsonlWriter:
    """One JSON object per line, appended; the file is created at the first record (a session
    that never needs it has none). Used for the estimator's intervals once they are retired
    from memory (:class:`fusion.health.Health` keeps a bounded number)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._f = None
        self.count = 0

    def __call__(self, record: dict) -> None:
        if self._f is None or self._f.closed:
            self._f = open(self.path, "a", encoding="utf-8")  # noqa: SIM115
        self._f.write(json.dumps(_finite(record), default=json_default_finite, allow_nan=False) + "\n")
        self.count += 1

    @property
    def opened(self) -> bool:
        return self._f is not None

    def close(self) -> None:
        if self._f is not None and not self._f.closed:
            self._f.close()


class StatusPublisher:
    """UDP/JSON datagrams for the operator display (one JSON object per datagram)."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.address = address
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = 0
        self.errors = 0

    def send(self, status: dict) -> None:
        data = json.dumps(status, separators=(",", ":"), allow_nan=False, default=json_default_finite).encode()
        try:
            self._sock.sendto(data, self.address)
            self.sent += 1
        except OSError:
            self.errors += 1  # no listener / network down: the display is optional

    def close(self) -> None:
        self._sock.close()


def _finite(d):
    """Replace NaN/inf (not valid JSON) by None, recursively."""
    if isinstance(d, dict):
        return {k: _finite(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_finite(v) for v in d]
    if isinstance(d, float) and not math.isfinite(d):
        return None
    return d


def parse_address(text: str) -> tuple[str, int]:
    from pipeodo.core.errors import ConfigError

    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not (0 < int(port) < 65536):
        raise ConfigError(f"--udp {text!r}: expected HOST:PORT, e.g. 127.0.0.1:9870")
    return host or "127.0.0.1", int(port)
