"""Keyframe window refinement: IMU preintegration, factors, sparse LM, window, scheduler.

Public API (see docs/window.md):
:class:`KeyframeWindow` (``add_imu``, ``add_encoder``, ``add_body_velocity``,
``add_relative_pose``, ``add_cylinder``, ``offer_keyframe``, ``refine() -> Refinement``),
:func:`apply_to_filter` (the refined last keyframe replaces the filter's core state),
:class:`RefinementScheduler` (budget and real-time margin), :func:`preintegrate`.
"""

from fusion.window.preintegration import Preintegrated, preintegrate
from fusion.window.scheduler import Decision, RefinementScheduler
from fusion.window.window import KeyframeWindow, Refinement, apply_to_filter

__all__ = ["Decision", "KeyframeWindow", "Preintegrated", "Refinement", "RefinementScheduler", "apply_to_filter",
           "preintegrate"]
