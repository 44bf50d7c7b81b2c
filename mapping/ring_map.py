"""Ring map: every laser ring registered into W, voxel-downsampled, streamed to a binary PLY.

Vertices are ``x, y, z`` (float32, metres in W), ``red, green, blue`` (uint8, the colour of the
adjacent visual frame's pixel, sampled by the caller), ``chainage`` (float32, metres) and
``deviation_mm`` (float32, wall radius minus the nominal radius, positive outward), binary
little-endian. The vertex count in the header is a fixed-width zero-padded field patched at
:meth:`RingMapWriter.close`, so the file is written front to back in one pass.

Bounded memory: a voxel (edge ``voxel_m``) accumulates the sums of its points until the crawler
is ``flush_distance_m`` of chainage past it (or the active set exceeds ``max_active`` voxels);
then its mean is written and it is forgotten. A stop, which repeats rings in one place, merges
into the same voxels. The writer never keeps the points themselves.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from pipeodo.core.errors import PipeodoError

logger = logging.getLogger(__name__)

PLY_DTYPE = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
        ("chainage", "<f4"),
        ("deviation_mm", "<f4"),
    ]
)
_PLY_TYPES = {"float": "<f4", "float32": "<f4", "uchar": "u1", "uint8": "u1", "double": "<f8", "float64": "<f8"}
_COUNT_WIDTH = 12
_BITS = 21
_HALF = 1 << (_BITS - 1)
_DEFAULT_RGB = (200, 200, 200)


class RingMapError(PipeodoError):
    """A ring-map PLY cannot be written or read (bad input, not a pipeodo PLY, truncated)."""


def _header(count: int, comment: str) -> bytes:
    lines = [
        "ply",
        "format binary_little_endian 1.0",
        f"comment {comment}",
        f"element vertex {count:0{_COUNT_WIDTH}d}",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "property float chainage",
        "property float deviation_mm",
        "end_header",
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


class RingMapWriter:
    """Stream rings into a voxel-downsampled PLY. Use as a context manager or call :meth:`close`."""

    def __init__(
        self,
        path,
        voxel_m: float = 0.005,
        flush_distance_m: float = 0.5,
        max_active: int = 500_000,
        batch_points: int = 8192,
        comment: str = "pipeodo ring map; W frame, metres; chainage m; deviation_mm = radius - nominal radius",
    ):
        if not voxel_m > 0:
            raise RingMapError(f"ring map {path}: voxel_m must be positive (got {voxel_m})")
        self.path = Path(path)
        self.voxel_m = float(voxel_m)
        self.flush_distance_m = float(flush_distance_m)
        self.max_active = int(max_active)
        self.batch_points = max(1, int(batch_points))
        self._pending: list[tuple] = []  # rings waiting to be merged into the voxels
        self._n_pending = 0
        try:
            self._f = open(self.path, "wb")
        except OSError as exc:
            raise RingMapError(f"ring map {self.path}: cannot open for writing ({exc.strerror})") from None
        head = _header(0, comment)
        self._count_offset = head.index(b"element vertex ") + len(b"element vertex ")
        self._f.write(head)
        self.count = 0
        self.points_in = 0
        self.peak_active = 0
        self._keys = np.zeros(0, dtype=np.int64)
        self._acc = np.zeros((0, 8))  # sums: x y z r g b chainage deviation_mm
        self._n = np.zeros(0)
        self._last = np.zeros(0)  # chainage at the voxel's last update
        self._front = -np.inf

    # ------------------------------------------------------------------ input
    def _voxel_keys(self, p: np.ndarray) -> np.ndarray:
        ijk = np.floor(p / self.voxel_m).astype(np.int64) + _HALF
        if ijk.size and (ijk.min() < 0 or ijk.max() >= (1 << _BITS)):
            raise RingMapError(
                f"ring map {self.path}: a point lies more than {_HALF * self.voxel_m:.0f} m from the origin of W "
                f"(expected a local frame; voxel {self.voxel_m} m)"
            )
        return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]

    def add(self, points_W, chainage_m, rgb=None, deviation_m=None) -> None:
        """Add one ring: points (N, 3) in W, chainage (scalar or (N,)), colours (N, 3) uint8 or None,
        deviation from the nominal radius (N,) metres or None (written as NaN)."""
        p = np.asarray(points_W, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise RingMapError(f"ring map {self.path}: points_W must be (N, 3), got {p.shape}")
        n = p.shape[0]
        if n == 0:
            return
        ch = np.broadcast_to(np.asarray(chainage_m, dtype=np.float64), (n,))
        if rgb is None:
            col = np.broadcast_to(np.array(_DEFAULT_RGB, dtype=np.float64), (n, 3))
        else:
            col = np.asarray(rgb, dtype=np.float64)
            if col.shape != (n, 3):
                raise RingMapError(f"ring map {self.path}: rgb must be (N, 3) = ({n}, 3), got {col.shape}")
        dev = (
            np.full(n, np.nan)
            if deviation_m is None
            else np.broadcast_to(np.asarray(deviation_m, dtype=np.float64) * 1e3, (n,))
        )
        ok = np.isfinite(p).all(axis=1) & np.isfinite(ch)
        if not ok.all():
            p, ch, col, dev = p[ok], ch[ok], col[ok], dev[ok]
            n = p.shape[0]
            if n == 0:
                return
        self.points_in += n
        keys = self._voxel_keys(p)  # validates now, so the error names the ring that is off
        self._pending.append((keys, np.column_stack([p, col, ch, dev]), ch))
        self._n_pending += n
        if self._n_pending >= self.batch_points:
            self._merge()

    def _merge(self) -> None:
        """Merge the pending rings into the active voxels (one sort per batch of rings, not per
        ring: a ring map of 720-point rings merges ~11 rings at once), then write the voxels the
        crawler has left ``flush_distance_m`` behind."""
        if not self._pending:
            return
        keys = np.concatenate([k for k, _, _ in self._pending])
        vals = np.concatenate([v for _, v, _ in self._pending])
        ch = np.concatenate([c for _, _, c in self._pending])
        n = keys.size
        self._pending, self._n_pending = [], 0
        allk = np.concatenate([self._keys, keys])
        uk, inv = np.unique(allk, return_inverse=True)
        U = uk.size
        acc = np.empty((U, 8))
        old = np.concatenate([self._acc, vals])
        for c in range(8):
            acc[:, c] = np.bincount(inv, weights=old[:, c], minlength=U)
        cnt = np.bincount(inv, weights=np.concatenate([self._n, np.ones(n)]), minlength=U)
        last = np.full(U, -np.inf)
        last[inv[: self._keys.size]] = self._last
        np.maximum.at(last, inv[self._keys.size :], ch)
        self._keys, self._acc, self._n, self._last = uk, acc, cnt, last
        self._front = max(self._front, float(ch.max()))
        self.peak_active = max(self.peak_active, U)
        self._flush(self._last < self._front - self.flush_distance_m)
        if self._keys.size > self.max_active:  # e.g. a long stop with a drifting estimate
            order = np.argsort(self._last, kind="stable")
            mask = np.zeros(self._keys.size, dtype=bool)
            mask[order[: self._keys.size - self.max_active // 2]] = True
            self._flush(mask)

    # ------------------------------------------------------------------ output
    def _flush(self, mask: np.ndarray) -> None:
        if not mask.any():
            return
        acc, n = self._acc[mask], self._n[mask][:, None]
        mean = acc / n
        out = np.empty(mean.shape[0], dtype=PLY_DTYPE)
        out["x"], out["y"], out["z"] = mean[:, 0], mean[:, 1], mean[:, 2]
        rgb = np.clip(np.rint(mean[:, 3:6]), 0, 255).astype(np.uint8)
        out["red"], out["green"], out["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        out["chainage"] = mean[:, 6]
        out["deviation_mm"] = mean[:, 7]
        self._f.write(out.tobytes())
        self.count += out.shape[0]
        keep = ~mask
        self._keys, self._acc, self._n, self._last = self._keys[keep], self._acc[keep], self._n[keep], self._last[keep]

    @property
    def active_voxels(self) -> int:
        return int(self._keys.size)

    def close(self) -> int:
        """Flush every voxel, patch the vertex count, close; returns the number of vertices."""
        if self._f.closed:
            return self.count
        self._merge()
        self._flush(np.ones(self._keys.size, dtype=bool))
        self._f.seek(self._count_offset)
        self._f.write(f"{self.count:0{_COUNT_WIDTH}d}".encode("ascii"))
        self._f.close()
        logger.info(
            "ring map %s: %d points in, %d voxels written (peak %d active)",
            self.path,
            self.points_in,
            self.count,
            self.peak_active,
        )
        return self.count

    def __enter__(self) -> RingMapWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _ply_layout(path: Path) -> tuple[np.dtype, int, int]:
    """(vertex dtype, vertex count, byte offset of the vertices) of a binary little-endian PLY."""
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise RingMapError(f"PLY {path}: cannot open ({exc.strerror})") from None
    with f:
        if f.readline().strip() != b"ply":
            raise RingMapError(f"PLY {path}: not a PLY file (expected 'ply' on the first line)")
        count, fields, fmt = None, [], None
        while True:
            line = f.readline()
            if not line:
                raise RingMapError(f"PLY {path}: header has no 'end_header' line")
            words = line.decode("ascii", "replace").split()
            if not words or words[0] == "comment":
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                if words[1] != "vertex" or count is not None:
                    raise RingMapError(f"PLY {path}: expected one 'element vertex', got {' '.join(words)}")
                count = int(words[2])
            elif words[0] == "property":
                if words[1] not in _PLY_TYPES:
                    raise RingMapError(
                        f"PLY {path}: property type {words[1]!r} not supported (expected float/uchar/double)"
                    )
                fields.append((words[2], _PLY_TYPES[words[1]]))
            elif words[0] == "end_header":
                break
        if fmt != "binary_little_endian":
            raise RingMapError(f"PLY {path}: format {fmt!r}, expected binary_little_endian")
        if count is None:
            raise RingMapError(f"PLY {path}: no 'element vertex' in the header")
        dt = np.dtype(fields)
        offset = f.tell()
    size = os.path.getsize(path) - offset
    if size < count * dt.itemsize:
        raise RingMapError(
            f"PLY {path}: truncated: header says {count} vertices ({count * dt.itemsize} bytes), {size} bytes follow"
        )
    return dt, count, offset


def read_ply(path) -> np.ndarray:
    """Read a binary little-endian PLY with one vertex element into a structured array."""
    path = Path(path)
    dt, count, offset = _ply_layout(path)
    return np.fromfile(path, dtype=dt, count=count, offset=offset)


def shift_ply(path, shift_at, chunk: int = 1 << 18) -> int:
    """Move every vertex of a written ring map by ``shift_at(chainage) -> (n, 3)`` metres, in
    place and in chunks (memory bounded by ``chunk`` vertices). Needs ``x, y, z`` and
    ``chainage`` properties; returns the number of vertices moved."""
    path = Path(path)
    dt, count, offset = _ply_layout(path)
    missing = [k for k in ("x", "y", "z", "chainage") if k not in dt.names]
    if missing:
        raise RingMapError(
            f"PLY {path}: no {', '.join(missing)} propert{'y' if len(missing) == 1 else 'ies'} to shift by chainage"
        )
    if count == 0:
        return 0
    mm = np.memmap(path, dtype=dt, mode="r+", offset=offset, shape=(count,))
    for a in range(0, count, chunk):
        block = mm[a : a + chunk]
        d = np.asarray(shift_at(block["chainage"].astype(np.float64)), dtype=np.float64)
        if d.shape != (block.shape[0], 3):
            raise RingMapError(f"PLY {path}: shift_at returned {d.shape}, expected ({block.shape[0]}, 3)")
        for k, name in enumerate(("x", "y", "z")):
            block[name] = (block[name].astype(np.float64) + d[:, k]).astype(block[name].dtype)
    mm.flush()
    del mm
    return count
