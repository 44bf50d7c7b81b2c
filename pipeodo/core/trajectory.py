"""Stamped trajectories T_WB(t): the :class:`Trajectory` container and its file formats.

* TUM (the format evo reads): one pose per line, ``t tx ty tz qx qy qz qw``, time in seconds,
  ``#`` comments. :func:`read_tum`, :func:`write_tum` (9 decimals for time, so ns survive).
* KITTI (export): one 3x4 matrix [R_WB | p_WB] per line, row-major, no times; times go to an
  optional side file with one time in seconds per line. :func:`write_kitti`, :func:`read_kitti`.
* Ground truth of a simulated run log: :func:`pipeodo.services.io.ground_truth.ground_truth_from_log`.

Times are float64 seconds inside (``t_s``); :func:`from_poses` converts the int64 ns stamps
of :class:`pipeodo.core.types.Pose`. A trajectory's stamps are strictly increasing, its
quaternions are unit (Hamilton, ``quat_wxyz``) and nothing in it is NaN or infinite.
"""

from __future__ import annotations

import io
import logging
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeodo.core import lie
from pipeodo.core.errors import TrajectoryError

logger = logging.getLogger(__name__)

#: |norm - 1| allowed for a quaternion read from a text file (rounded digits); it is renormalised.
QUAT_FILE_TOL = 1e-3
#: |norm - 1| allowed for a quaternion handed to :class:`Trajectory` directly.
QUAT_TOL = 1e-6

GROUND_TRUTH_TOPIC = "/ground_truth/pose"


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A stamped sequence of poses T_WB.

    t_s: (N,) float64 seconds, strictly increasing.
    p_WB: (N, 3) float64 position of B in W, metres.
    quat_wxyz: (N, 4) float64 unit quaternions of R_WB (w, x, y, z).
    name: where the trajectory came from (file name), used in error messages.

    The arrays are copied to float64 and made read-only on construction. Equality is identity
    (compare arrays with numpy).
    """

    t_s: np.ndarray
    p_WB: np.ndarray
    quat_wxyz: np.ndarray
    name: str = field(default="trajectory", compare=False)

    def __post_init__(self) -> None:
        src = self.name
        try:
            t_s = np.array(self.t_s, dtype=np.float64)
            p_WB = np.array(self.p_WB, dtype=np.float64)
            quat = np.array(self.quat_wxyz, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise TrajectoryError(f"{src}: t_s, p_WB and quat_wxyz must be numeric arrays ({exc})") from None
        if t_s.ndim != 1:
            raise TrajectoryError(f"{src}: t_s must have shape (N,), got {t_s.shape}")
        n = t_s.shape[0]
        if p_WB.shape != (n, 3):
            raise TrajectoryError(f"{src}: p_WB must have shape ({n}, 3), got {p_WB.shape}")
        if quat.shape != (n, 4):
            raise TrajectoryError(f"{src}: quat_wxyz must have shape ({n}, 4), got {quat.shape}")
        for label, arr in (("t_s", t_s), ("p_WB", p_WB), ("quat_wxyz", quat)):
            bad = ~np.isfinite(arr.reshape(n, -1)).all(axis=1)
            if bad.any():
                i = int(np.argmax(bad))
                raise TrajectoryError(f"{src}: pose {i} has a NaN or infinite {label} (expected finite numbers)")
        norm = np.linalg.norm(quat, axis=1)
        bad = np.abs(norm - 1.0) > QUAT_TOL
        if bad.any():
            i = int(np.argmax(bad))
            raise TrajectoryError(f"{src}: pose {i} quat_wxyz has norm {norm[i]:.9g}, expected a unit quaternion")
        if n > 1:
            dt = np.diff(t_s)
            bad = dt <= 0.0
            if bad.any():
                i = int(np.argmax(bad)) + 1
                raise TrajectoryError(
                    f"{src}: pose {i} time {t_s[i]:.9f} s is not after the previous one "
                    f"({t_s[i - 1]:.9f} s); expected strictly increasing times"
                )
        for arr in (t_s, p_WB, quat):
            arr.setflags(write=False)
        object.__setattr__(self, "t_s", t_s)
        object.__setattr__(self, "p_WB", p_WB)
        object.__setattr__(self, "quat_wxyz", quat)

    # ------------------------------------------------------------------ basic views
    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def R_WB(self) -> np.ndarray:
        """(N, 3, 3) rotation matrices."""
        return lie.quat_wxyz_to_R(self.quat_wxyz)

    @property
    def T_WB(self) -> np.ndarray:
        """(N, 4, 4) homogeneous transforms."""
        return lie.se3_from_Rp(self.R_WB, self.p_WB)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if len(self) else 0.0

    @classmethod
    def from_T(cls, t_s, T_WB, name: str = "trajectory") -> Trajectory:
        """Build from (N,) times and (N, 4, 4) transforms."""
        T_WB = np.asarray(T_WB, dtype=np.float64)
        quat, p = lie.se3_to_pose_arrays(T_WB)
        return cls(t_s, p, quat, name=name)

    def subset(self, idx) -> Trajectory:
        """The poses at integer indices or a boolean mask ``idx`` (kept in order)."""
        return Trajectory(self.t_s[idx], self.p_WB[idx], self.quat_wxyz[idx], name=self.name)

    def transformed(self, T_AW) -> Trajectory:
        """Left-multiply every pose by a fixed (4, 4) transform: T_AB = T_AW @ T_WB."""
        T_AW = np.asarray(T_AW, dtype=np.float64)
        return Trajectory.from_T(self.t_s, T_AW @ self.T_WB, name=self.name)

    def shifted(self, offset_s: float) -> Trajectory:
        """The same poses with ``offset_s`` added to every stamp."""
        return Trajectory(self.t_s + float(offset_s), self.p_WB, self.quat_wxyz, name=self.name)

    def path_length_m(self) -> float:
        return path_length_m(self)

    def distance_travelled(self) -> np.ndarray:
        return distance_travelled(self)

    def interpolate(self, t_s) -> Trajectory:
        return interpolate(self, t_s)


# ---------------------------------------------------------------------------------- geometry
def distance_travelled(traj: Trajectory) -> np.ndarray:
    """(N,) cumulative path length in metres along the positions, starting at 0."""
    out = np.zeros(len(traj))
    if len(traj) > 1:
        np.cumsum(np.linalg.norm(np.diff(traj.p_WB, axis=0), axis=1), out=out[1:])
    return out


def path_length_m(traj: Trajectory) -> float:
    """Total path length in metres (sum of the distances between consecutive positions)."""
    if len(traj) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(traj.p_WB, axis=0), axis=1)))


def _slerp_wxyz(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Row-wise slerp between unit quaternions (shortest arc), u in [0, 1]."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where((dot < 0.0)[..., None], -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-9
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    w1 = np.where(near, u, np.sin(u * theta) / safe)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate(traj: Trajectory, t_s) -> Trajectory:
    """Poses at the (M,) increasing times ``t_s``: positions linear, rotations slerp.

    Every time must lie within [t_s[0], t_s[-1]] of the trajectory.
    """
    t_q = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    if len(traj) == 0:
        raise TrajectoryError(f"{traj.name}: cannot interpolate an empty trajectory")
    if t_q.size and (t_q.min() < traj.t_s[0] or t_q.max() > traj.t_s[-1]):
        raise TrajectoryError(
            f"{traj.name}: interpolation times [{t_q.min():.9f}, {t_q.max():.9f}] s leave the "
            f"trajectory's span [{traj.t_s[0]:.9f}, {traj.t_s[-1]:.9f}] s"
        )
    if len(traj) == 1:
        n = t_q.size
        return Trajectory(t_q, np.repeat(traj.p_WB, n, axis=0), np.repeat(traj.quat_wxyz, n, axis=0), name=traj.name)
    i1 = np.clip(np.searchsorted(traj.t_s, t_q, side="right"), 1, len(traj) - 1)
    i0 = i1 - 1
    t0, t1 = traj.t_s[i0], traj.t_s[i1]
    u = np.clip((t_q - t0) / (t1 - t0), 0.0, 1.0)
    p = traj.p_WB[i0] + u[:, None] * (traj.p_WB[i1] - traj.p_WB[i0])
    q = _slerp_wxyz(traj.quat_wxyz[i0], traj.quat_wxyz[i1], u)
    return Trajectory(t_q, p, q, name=traj.name)


# ---------------------------------------------------------------------------------- constructors
def from_poses(poses: Sequence, name: str = "poses") -> Trajectory:
    """Build from a sequence of :class:`pipeodo.core.types.Pose` (or anything with t_ns, quat_wxyz, p_WB)."""
    n = len(poses)
    t_ns = np.fromiter((int(p.t_ns) for p in poses), dtype=np.int64, count=n)
    p_WB = np.array([p.p_WB for p in poses], dtype=np.float64).reshape(n, 3)
    quat = np.array([p.quat_wxyz for p in poses], dtype=np.float64).reshape(n, 4)
    return Trajectory(t_ns.astype(np.float64) * 1e-9, p_WB, renormalise_quat(quat, name), name=name)


def renormalise_quat(quat: np.ndarray, src: str, lines: np.ndarray | None = None) -> np.ndarray:
    """Renormalise quaternions rounded in a file or message; reject ones that are not unit."""
    norm = np.linalg.norm(quat, axis=1)
    bad = ~(np.abs(norm - 1.0) <= QUAT_FILE_TOL)
    if bad.any():
        i = int(np.argmax(bad))
        where = f"line {int(lines[i])}" if lines is not None else f"pose {i}"
        raise TrajectoryError(f"{src}: {where}: quaternion norm {norm[i]:.6g}, expected a unit quaternion")
    return quat / norm[:, None]




# ---------------------------------------------------------------------------------- TUM
def _read_numeric_lines(path: Path, n_fields: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse a whitespace-separated numeric text file: (rows (M, n_fields), 1-based line numbers)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TrajectoryError(f"{path}: no such file (expected a {what} trajectory)") from None
    except IsADirectoryError:
        raise TrajectoryError(f"{path}: is a directory, expected a {what} trajectory file") from None
    except UnicodeDecodeError:
        raise TrajectoryError(f"{path}: not a text file, expected a {what} trajectory") from None
    except OSError as exc:
        raise TrajectoryError(f"{path}: cannot read ({exc.strerror})") from None
    lines_all = text.splitlines()
    data_lines = [i for i, raw in enumerate(lines_all, start=1) if (x := raw.strip()) and not x.startswith("#")]
    lines = np.array(data_lines, dtype=np.int64)
    try:  # fast path (C parser); any irregularity falls through to the line-by-line parser
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            arr = np.loadtxt(io.StringIO(text), comments="#", ndmin=2, dtype=np.float64)
        if arr.size == 0:
            arr = arr.reshape(0, n_fields)
        if arr.shape != (lines.size, n_fields):
            raise ValueError("shape")
    except ValueError:
        arr, lines = _parse_lines_slowly(path, lines_all, n_fields, what)
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise TrajectoryError(f"{path}: line {int(lines[i])}: NaN or infinite value, expected finite numbers")
    return arr, lines


def _parse_lines_slowly(path: Path, lines_all: list[str], n_fields: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Line-by-line parser that names the first bad line; also accepts commas as separators."""
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    for lineno, raw in enumerate(lines_all, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != n_fields:
            raise TrajectoryError(
                f"{path}: line {lineno}: {len(parts)} fields, expected {n_fields} ({what}): {line[:80]!r}"
            )
        try:
            vals = [float(x) for x in parts]
        except ValueError:
            raise TrajectoryError(f"{path}: line {lineno}: not a number in {line[:80]!r} ({what})") from None
        rows.append(vals)
        line_numbers.append(lineno)
    return np.array(rows, dtype=np.float64).reshape(-1, n_fields), np.array(line_numbers, dtype=np.int64)


def _check_times(path: Path, t_s: np.ndarray, lines: np.ndarray) -> None:
    if t_s.size > 1:
        bad = np.diff(t_s) <= 0.0
        if bad.any():
            i = int(np.argmax(bad)) + 1
            raise TrajectoryError(
                f"{path}: line {int(lines[i])}: time {t_s[i]:.9f} s is not after the previous pose's "
                f"{t_s[i - 1]:.9f} s; expected strictly increasing times"
            )


def read_tum(path) -> Trajectory:
    """Read a TUM file (``t tx ty tz qx qy qz qw`` per line, seconds; ``#`` comments)."""
    path = Path(path)
    arr, lines = _read_numeric_lines(path, 8, "TUM 't tx ty tz qx qy qz qw'")
    if arr.shape[0] == 0:
        raise TrajectoryError(f"{path}: no poses, expected TUM lines 't tx ty tz qx qy qz qw'")
    t_s = arr[:, 0]
    _check_times(path, t_s, lines)
    quat = renormalise_quat(lie.quat_xyzw_to_wxyz(arr[:, 4:8]), str(path), lines)
    return Trajectory(t_s, arr[:, 1:4], quat, name=str(path))


TUM_HEADER = "# timestamp tx ty tz qx qy qz qw\n"


def write_tum(path, traj: Trajectory) -> None:
    """Write a TUM file: ``t tx ty tz qx qy qz qw``, 9 decimals for time, 9 for the rest."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(TUM_HEADER)
        write_tum_rows(fh, traj.t_s, traj.p_WB, traj.quat_wxyz)


def write_tum_rows(fh, t_s, p_WB, quat_wxyz) -> None:
    """Append TUM lines to an open text file (after :data:`TUM_HEADER`), as :func:`write_tum` writes them."""
    np.savetxt(fh, np.column_stack([t_s, p_WB, lie.quat_wxyz_to_xyzw(quat_wxyz)]), fmt="%.9f")


# ---------------------------------------------------------------------------------- KITTI
def write_kitti(path, traj: Trajectory, times_path=None) -> None:
    """Write KITTI poses (3x4 [R_WB | p_WB] row-major per line); times optionally to ``times_path``."""
    path = Path(path)
    M = traj.T_WB[:, :3, :].reshape(len(traj), 12)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, M, fmt="%.9e")
    if times_path is not None:
        np.savetxt(Path(times_path), traj.t_s, fmt="%.9f")


def read_kitti(path, times=None) -> Trajectory:
    """Read KITTI poses. ``times``: a times file (one second value per line), an (N,) array,
    or None for frame indices 0, 1, 2, ... used as seconds."""
    path = Path(path)
    arr, lines = _read_numeric_lines(path, 12, "KITTI 3x4 row-major")
    n = arr.shape[0]
    if n == 0:
        raise TrajectoryError(f"{path}: no poses, expected KITTI lines of 12 numbers")
    M = arr.reshape(n, 3, 4)
    R = M[:, :, :3]
    # rounded digits: project onto SO(3), but refuse matrices that are not rotations at all
    ortho = np.max(np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)), axis=(1, 2))
    det = np.linalg.det(R)
    bad = (ortho > 1e-3) | (np.abs(det - 1.0) > 1e-3)
    if bad.any():
        i = int(np.argmax(bad))
        raise TrajectoryError(f"{path}: line {int(lines[i])}: the 3x3 part is not a rotation matrix")
    R = lie.so3_normalize(R)
    if times is None:
        t_s = np.arange(n, dtype=np.float64)
    elif isinstance(times, (str, os.PathLike)):
        tpath = Path(times)
        tarr, tlines = _read_numeric_lines(tpath, 1, "KITTI times (seconds)")
        if tarr.shape[0] != n:
            raise TrajectoryError(f"{tpath}: {tarr.shape[0]} times, expected {n} (one per pose in {path})")
        t_s = tarr[:, 0]
        _check_times(tpath, t_s, tlines)
    else:
        t_s = np.asarray(times, dtype=np.float64)
        if t_s.shape != (n,):
            raise TrajectoryError(f"{path}: times have shape {t_s.shape}, expected ({n},)")
    return Trajectory(t_s, M[:, :, 3], lie.R_to_quat_wxyz(R), name=str(path))
