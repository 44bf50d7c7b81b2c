"""Stimuli for the IMU models: true angular rate and specific force in B over time.

A stimulus is a function ``f(t_s) -> (gyro_B, accel_B)`` with ``t_s`` an (N,) float array
of seconds since the :class:`~drivers.devicemodels.base.SimClock` epoch, returning (N, 3)
arrays in rad/s and m/s^2 (specific force: at rest, z up, about (0, 0, +9.81)).
"""

from __future__ import annotations

import numpy as np

G = 9.80665


def constant(gyro_B=(0.0, 0.0, 0.0), accel_B=(0.0, 0.0, G)):
    """A body at rest (or turning steadily): the same rate and specific force at every time."""
    g = np.asarray(gyro_B, dtype=np.float64)
    a = np.asarray(accel_B, dtype=np.float64)

    def f(t_s: np.ndarray):
        n = np.asarray(t_s).shape[0]
        return np.broadcast_to(g, (n, 3)).copy(), np.broadcast_to(a, (n, 3)).copy()

    return f


def sinusoid(gyro_amp=(0.5, 0.3, 1.0), accel_amp=(1.0, 0.5, 0.2), freq_hz=(0.7, 1.1, 1.7), accel_offset=(0.0, 0.0, G)):
    """Per-axis sinusoids (distinct frequencies per axis) on top of gravity: a wobbling crawler."""
    ga = np.asarray(gyro_amp, dtype=np.float64)
    aa = np.asarray(accel_amp, dtype=np.float64)
    fr = np.asarray(freq_hz, dtype=np.float64)
    off = np.asarray(accel_offset, dtype=np.float64)

    def f(t_s: np.ndarray):
        ph = 2.0 * np.pi * np.asarray(t_s, dtype=np.float64)[:, None] * fr[None, :]
        return ga * np.sin(ph), off + aa * np.cos(ph)

    return f


def from_arrays(t_s: np.ndarray, gyro_B: np.ndarray, accel_B: np.ndarray):
    """Linear interpolation of sampled arrays (e.g. the simulator's true IMU signals).

    ``t_s`` must be increasing. Outside ``[t_s[0], t_s[-1]]`` the end values hold (as
    ``np.interp``), and at a sample time the sample is returned exactly. The tables are
    copied once, here; a call costs O(queries x log(table)) -- a binary search, no pass over
    the table -- so a 30-minute table at 200 Hz is read in microseconds per FIFO burst.
    """
    t = np.ascontiguousarray(t_s, dtype=np.float64)
    g = np.ascontiguousarray(gyro_B, dtype=np.float64)
    a = np.ascontiguousarray(accel_B, dtype=np.float64)
    if t.ndim != 1 or g.shape != (t.size, 3) or a.shape != (t.size, 3):
        raise ValueError(f"from_arrays needs t (N,), gyro (N, 3), accel (N, 3); got {t.shape}, {g.shape}, {a.shape}")
    n = t.size
    if n == 0:
        raise ValueError("from_arrays needs at least one sample; got an empty table")
    if n == 1:
        return constant(g[0], a[0])
    ga = np.concatenate([g, a], axis=1)  # one gather for both signals
    dt = np.diff(t)
    slope = np.diff(ga, axis=0) / np.where(dt > 0, dt, np.inf)[:, None]  # repeated times: step, no NaN

    def f(ts: np.ndarray):
        x = np.asarray(ts, dtype=np.float64)
        j = np.clip(np.searchsorted(t, x, side="right") - 1, 0, n - 2)
        out = ga[j] + (np.clip(x, t[0], t[-1]) - t[j])[:, None] * slope[j]
        out[x >= t[-1]] = ga[-1]
        return out[:, :3], out[:, 3:]

    return f
