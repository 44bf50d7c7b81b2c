"""The estimator: an error-state unscented Kalman filter (ES-UKF) for in-pipe crawlers.

One job per module: :mod:`fusion.state` (nominal state and error-state layout),
:mod:`fusion.sigma_points`, :mod:`fusion.propagation` (IMU integration, numba),
:mod:`fusion.update` (the one shared unscented update), :mod:`fusion.models` (one file per
measurement model), :mod:`fusion.queue` (time-ordered queue with rewind/replay),
:mod:`fusion.init`, :mod:`fusion.health` and :mod:`fusion.estimator` (the library API).
Imports only :mod:`pipeodo` core modules (types, lie, config, errors).
"""
