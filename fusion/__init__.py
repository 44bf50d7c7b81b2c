"""The estimator: an error-state unscented Kalman filter (ES-UKF) for in-pipe crawlers.

One job per module: :mod:`fusion.state` (nominal state and error-state layout),
:mod:`fusion.sigma_points`, :mod:`fusion.imu_buffer` and :mod:`fusion.propagator` (IMU buffer and
integration; the numba kernel in :mod:`fusion.propagation`), :mod:`fusion.input_checks`,
:mod:`fusion.update` (the one shared unscented update), :mod:`fusion.models` (one file per
measurement model), :mod:`fusion.updaters` (detector and update per measurement family),
:mod:`fusion.queue` and :mod:`fusion.snapshot` (time-ordered queue with rewind/replay),
:mod:`fusion.init`, :mod:`fusion.records` and :mod:`fusion.queries`, :mod:`fusion.health`,
:mod:`fusion.window_link` (to the keyframe window, :mod:`fusion.window`) and
:mod:`fusion.estimator` (the library API, which routes data between them).
Imports only :mod:`pipeodo` core modules (types, lie, config, errors).
"""


def _purge_stale_numba_caches() -> None:
    """Kernels in update.py and propagation.py inline _so3.py, state.py and models/_kinematics.py:
    purge the package's numba caches when those change (see :mod:`pipeodo.core.numba_cache`)."""
    from pathlib import Path

    from pipeodo.core.numba_cache import purge_stale_caches

    here = Path(__file__).parent
    purge_stale_caches(here, [here / "_so3.py", here / "state.py", here / "models" / "_kinematics.py"])


_purge_stale_numba_caches()
