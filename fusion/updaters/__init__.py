"""Updaters per measurement family, detector and update together (as OpenVINS's
UpdaterZeroVelocity): :mod:`~fusion.updaters.kinematics` (encoders, non-holonomic constraint,
ZUPT / ZARU, wheel odometry), :mod:`~fusion.updaters.perception` (visual velocity, cylinder axis,
ICP), :mod:`~fusion.updaters.straight_pipe`. Each goes through the one shared update,
:class:`~fusion.updaters.shared.SharedUpdate`.
"""
