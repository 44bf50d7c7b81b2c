"""Ground truth of a simulated run log as a :class:`~pipeodo.core.trajectory.Trajectory`."""

from __future__ import annotations

import logging
import os

import numpy as np

from pipeodo.core.errors import TrajectoryError
from pipeodo.core.trajectory import GROUND_TRUTH_TOPIC, Trajectory, renormalise_quat
from pipeodo.core.types import Pose

logger = logging.getLogger(__name__)


def ground_truth_from_log(log, name: str | None = None) -> Trajectory:
    """The ``/ground_truth/pose`` trajectory of a run log (a path, or a log opened by ``pipeodo.services.io``).

    Poses are packed into arrays chunk by chunk, so a long log at IMU rate does not hold one
    Python object per pose.
    """
    if isinstance(log, (str, os.PathLike)):
        from pipeodo.services.io import open_log  # lazy: heavy (rosbags)

        with open_log(log) as opened:
            return ground_truth_from_log(opened, name=name or f"{log}:{GROUND_TRUTH_TOPIC}")
    src = name or f"{getattr(log, 'path', 'log')}:{GROUND_TRUTH_TOPIC}"
    chunk = 8192
    t_chunks: list[np.ndarray] = []
    x_chunks: list[np.ndarray] = []  # rows [qw qx qy qz px py pz]
    t_buf = np.empty(chunk, dtype=np.int64)
    x_buf = np.empty((chunk, 7))
    k = 0
    for m in log.messages(types={Pose}):
        if not isinstance(m, Pose):
            continue
        t_buf[k] = m.t_ns
        x_buf[k, :4] = m.quat_wxyz
        x_buf[k, 4:] = m.p_WB
        k += 1
        if k == chunk:
            t_chunks.append(t_buf.copy())
            x_chunks.append(x_buf.copy())
            k = 0
    t_chunks.append(t_buf[:k].copy())
    x_chunks.append(x_buf[:k].copy())
    t_ns = np.concatenate(t_chunks)
    x = np.concatenate(x_chunks)
    if t_ns.size == 0:
        raise TrajectoryError(f"{src}: no ground truth poses (simulated logs only carry {GROUND_TRUTH_TOPIC})")
    order = np.argsort(t_ns, kind="stable")
    t_ns, x = t_ns[order], x[order]
    dup = np.diff(t_ns) <= 0
    if dup.any():
        logger.warning("%s: %d ground truth poses repeat a stamp; keeping the first of each", src, int(dup.sum()))
        keep = np.concatenate([[True], ~dup])
        t_ns, x = t_ns[keep], x[keep]
    quat = renormalise_quat(x[:, :4], src)
    return Trajectory(t_ns.astype(np.float64) * 1e-9, x[:, 4:], quat, name=src)


#: name used in docs/architecture.md
from_log = ground_truth_from_log
