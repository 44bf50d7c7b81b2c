"""Extrinsics from a bag's /tf_static: the sensors' mountings that the robot TOML does not give.

ROS tf2 publishes each static transform as ``T_parent_child`` (``p_parent = R p_child + t``). The
transforms of a bag form a tree; the extrinsic of a sensor is the chain from the body frame to the
sensor's frame, composed along the tree (up and down: ``base_link -> mast -> imu_link``, or
``imu_link`` given as the parent of ``base_link``). Frame names come from ``robot.topics.frames``:

=====================  =====================  =========================
extrinsic              from frame             to frame
=====================  =====================  =========================
``imu.T_BI``           ``frames.body``        ``frames.imu``
``wheel_odometry.T_BO``  ``frames.body``      ``frames.wheel_odometry``
``camera.T_BC``        ``frames.body``        ``frames.camera``
``lidar.T_BL``         ``frames.body``        ``frames.lidar``
=====================  =====================  =========================

Rules. A value written in the TOML wins (pydantic's ``model_fields_set`` tells which were written;
:func:`pipeodo.core.config.apply_overrides` marks every key as written, so overrides go after this);
an empty frame name means "not in /tf_static". A frame name the TOML sets explicitly that /tf_static
does not connect to the body frame is a :class:`~pipeodo.core.errors.ConfigError` naming both frames
and the frames the bag has; a default name that is not there keeps the default extrinsic. The
extrinsics taken from /tf_static are logged at INFO.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from pipeodo.core.config import Extrinsic, RobotDescription
from pipeodo.core.errors import ConfigError
from pipeodo.core.lie import R_to_quat_wxyz, quat_wxyz_to_R, se3_from_Rp, se3_inverse
from pipeodo.core.types import StaticTransform

log = logging.getLogger(__name__)

__all__ = ["EXTRINSICS", "FilledExtrinsic", "TfTree", "describe", "fill_extrinsics", "robot_for_log"]

#: (robot section, extrinsic field, ``topics.frames`` key) of every sensor extrinsic
EXTRINSICS: tuple[tuple[str, str, str], ...] = (
    ("imu", "T_BI", "imu"),
    ("wheel_odometry", "T_BO", "wheel_odometry"),
    ("camera", "T_BC", "camera"),
    ("lidar", "T_BL", "lidar"),
)


class TfTree:
    """The static transforms of a bag as an undirected tree; :meth:`lookup` composes a chain."""

    def __init__(self, transforms: Iterable[StaticTransform]):
        self._edges: dict[str, dict[str, np.ndarray]] = {}
        for tf in transforms:  # a later transform of the same pair replaces an earlier one
            T = se3_from_Rp(quat_wxyz_to_R(np.asarray(tf.quat_wxyz, dtype=float)),
                            np.asarray(tf.translation, dtype=float))
            self._edges.setdefault(tf.parent, {})[tf.child] = T
            self._edges.setdefault(tf.child, {})[tf.parent] = se3_inverse(T)

    @property
    def frames(self) -> list[str]:
        return sorted(self._edges)

    def lookup(self, parent: str, child: str) -> np.ndarray | None:
        """T_parent_child (4x4) along the tree, or None if the two frames are not connected."""
        if parent == child:
            return np.eye(4) if parent in self._edges else None
        if parent not in self._edges or child not in self._edges:
            return None
        came: dict[str, tuple[str, np.ndarray]] = {parent: ("", np.eye(4))}
        todo = deque([parent])
        while todo:
            a = todo.popleft()
            T_pa = came[a][1]
            for b, T_ab in self._edges[a].items():
                if b not in came:
                    came[b] = (a, T_pa @ T_ab)
                    if b == child:
                        return came[b][1]
                    todo.append(b)
        return None


@dataclass(frozen=True)
class FilledExtrinsic:
    """One extrinsic taken from /tf_static: ``key`` (e.g. "imu.T_BI") and the frames of its chain."""

    key: str
    parent: str
    child: str
    extrinsic: Extrinsic


def _extrinsic(T: np.ndarray) -> Extrinsic:
    q = R_to_quat_wxyz(T[:3, :3])
    return Extrinsic(translation_m=tuple(float(v) for v in T[:3, 3]), quat_wxyz=tuple(float(v) for v in q))


def fill_extrinsics(robot: RobotDescription, transforms: Iterable[StaticTransform],
                    source: str = "/tf_static") -> tuple[RobotDescription, list[FilledExtrinsic]]:
    """The robot with the extrinsics its TOML did not give filled from ``transforms`` (see the module
    docstring), and the list of those filled. ``source`` names the bag in messages."""
    tree = TfTree(transforms)
    frames = robot.topics.frames
    named = frames.model_fields_set
    filled: list[FilledExtrinsic] = []
    updates: dict[str, dict[str, Extrinsic]] = {}
    for section, field, frame_key in EXTRINSICS:
        sec = getattr(robot, section)
        child = getattr(frames, frame_key)
        if field in sec.model_fields_set or not child:
            continue
        T = tree.lookup(frames.body, child)
        if T is None:
            if frame_key in named:
                have = ", ".join(tree.frames) if tree.frames else "none (no /tf_static)"
                raise ConfigError(
                    f"{source}: no transform chain from '{frames.body}' (topics.frames.body) to '{child}' "
                    f"(topics.frames.{frame_key}) for {section}.{field}; frames in /tf_static: {have}; "
                    f"give [{section}.{field}] in the robot TOML or name a frame that the bag has")
            log.debug("%s: %s.%s: '%s' -> '%s' not in /tf_static; default kept", source, section, field,
                      frames.body, child)
            continue
        ext = _extrinsic(T)
        updates.setdefault(section, {})[field] = ext
        filled.append(FilledExtrinsic(f"{section}.{field}", frames.body, child, ext))
    if not updates:
        return robot, filled
    new = robot.model_copy(update={s: getattr(robot, s).model_copy(update=u) for s, u in updates.items()})
    log.info("%s: extrinsics from /tf_static: %s", source, "; ".join(describe(f) for f in filled))
    return new, filled


def describe(f: FilledExtrinsic) -> str:
    """One line for the log and ``pipeodo info``: key, chain, translation and quaternion."""
    t = ", ".join(f"{v:.3f}" for v in f.extrinsic.translation_m)
    q = ", ".join(f"{v:.4f}" for v in f.extrinsic.quat_wxyz)
    return f"{f.key} ({f.parent} -> {f.child}: t = ({t}) m, q_wxyz = ({q}))"


def robot_for_log(runlog) -> RobotDescription:
    """The open log's robot (:class:`pipeodo.services.io.reader.RunLog`) with the extrinsics of its
    /tf_static filled in where the TOML gave none; ``runlog.robot`` is replaced by it."""
    robot = runlog.robot
    transforms = []
    if robot.topics.tf_static in runlog.topics:
        transforms = list(runlog.messages({StaticTransform}))
    robot, filled = fill_extrinsics(robot, transforms, f"{runlog.path}")
    runlog.robot = robot
    runlog.extrinsics_from_tf = filled
    return robot
