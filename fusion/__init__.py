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
    """numba's on-disk cache of a function is keyed by its own file only: a caller in update.py
    or propagation.py keeps the compiled code of a callee in _so3.py / state.py /
    models/_kinematics.py after the callee changes. Purge this package's caches when those
    sources change (a hash is kept beside the caches)."""
    import hashlib
    from pathlib import Path

    here = Path(__file__).parent
    deps = [here / "_so3.py", here / "state.py", here / "models" / "_kinematics.py"]
    try:
        h = hashlib.sha1(b"".join(p.read_bytes() for p in deps)).hexdigest()
        stamp = here / "__pycache__" / "numba-deps.sha1"
        if stamp.exists() and stamp.read_text() == h:
            return
        for d in (here / "__pycache__", here / "models" / "__pycache__"):
            for f in list(d.glob("*.nbi")) + list(d.glob("*.nbc")) if d.is_dir() else []:
                f.unlink(missing_ok=True)
        stamp.parent.mkdir(exist_ok=True)
        stamp.write_text(h)
    except OSError:  # read-only install: numba then compiles in memory or uses its own cache dir
        pass


_purge_stale_numba_caches()
