"""The base speed profile along the path: rest, legs between stops, rest (analytic, no noise).

A leg from speed v0 to rest is a cosine acceleration ramp from v0 up to the peak speed vp (peak
acceleration pi/4 * accel_limit), a cruise and a mirrored cosine ramp down to 0. The first leg starts
at ``mission.start_speed_m_s`` (a start while moving, ``start_rest_s`` = 0); every later leg starts
from a stop. Phases are (kind, duration, v_from, v_to) with kind in rest / cruise / ramp.
"""

from __future__ import annotations

import math

import numpy as np

from pipeodo.core.errors import ConfigError

Phase = tuple[str, float, float, float]


def leg_phases(dist: float, vc: float, amax: float, v0: float = 0.0) -> list[Phase]:
    """Phases of one leg of ``dist`` m from speed ``v0`` to rest, cruising at ``vc`` if there is room."""
    vp = vc
    # distance of the two ramps: (vp^2 - v0^2) / amax + vp^2 / amax
    if (2.0 * vc * vc - v0 * v0) / amax > dist:
        vp = math.sqrt((dist * amax + v0 * v0) / 2.0)
    if vp < v0:
        raise ConfigError(
            f"mission: a leg of {dist:.3f} m is too short to stop from {v0} m/s at accel_limit_m_s2 = {amax}"
        )
    t_up = 2.0 * (vp - v0) / amax
    t_down = 2.0 * vp / amax
    ramps = vp * t_down if v0 == 0.0 else 0.5 * (v0 + vp) * t_up + 0.5 * vp * t_down  # (v0 = 0: as before)
    cruise = (dist - ramps) / vp
    return [("ramp", t_up, v0, vp), ("cruise", max(cruise, 0.0), vp, vp), ("ramp", t_down, vp, 0.0)]


def profile(t: np.ndarray, phases: list[Phase]) -> tuple[np.ndarray, np.ndarray]:
    """Travel u(t) and speed du/dt of a list of phases (analytic)."""
    u = np.zeros_like(t)
    v = np.zeros_like(t)
    t0, u0 = 0.0, 0.0
    for kind, dur, va, vb in phases:
        m = (t >= t0) & (t < t0 + dur)
        tau = t[m] - t0
        if kind == "rest" or dur <= 0.0:
            u[m], v[m] = u0, va
            du = 0.0
        elif kind == "cruise":
            u[m], v[m] = u0 + va * tau, va
            du = va * dur
        elif vb >= va:  # ramp up: v = va + (vb - va) (1 - cos(w tau)) / 2
            w = math.pi / dur
            dv = vb - va
            u[m] = u0 + va * tau + 0.5 * dv * (tau - np.sin(w * tau) / w)
            v[m] = va + 0.5 * dv * (1.0 - np.cos(w * tau))
            du = va * dur + 0.5 * dv * dur
        else:  # ramp down: v = vb + (va - vb) (1 + cos(w tau)) / 2
            w = math.pi / dur
            dv = va - vb
            u[m] = u0 + vb * tau + 0.5 * dv * (tau + np.sin(w * tau) / w)
            v[m] = vb + 0.5 * dv * (1.0 + np.cos(w * tau))
            du = vb * dur + 0.5 * dv * dur
        t0 += dur
        u0 += du
    m = t >= t0
    u[m], v[m] = u0, 0.0
    return u, v


def mission_phases(scenario, length_m: float) -> tuple[list[Phase], float, float]:
    """(phases, start chainage, direction sign) of the scenario's [mission] on a path of ``length_m``."""
    m = scenario.mission
    s0 = m.start_chainage_m
    sign = 1.0 if m.direction == "forward" else -1.0
    if m.distance_m is not None:
        dist = m.distance_m
    else:
        dist = (length_m - 1.0 - s0) if sign > 0 else (s0 - 1.0)
    s_end = s0 + sign * dist
    if not (0.0 <= s_end <= length_m) or not (0.0 <= s0 <= length_m):
        raise ConfigError(
            f"{scenario.source}: mission from chainage {s0} m over {dist} m ({m.direction}) leaves the "
            f"network [0, {length_m:.3f}] m; check mission.distance_m and mission.start_chainage_m"
        )
    stops = sorted((abs(st.at_m - s0), st.duration_s) for st in m.stops)
    v0 = float(m.start_speed_m_s)
    phases: list[Phase] = [] if v0 > 0 else [("rest", m.start_rest_s, 0.0, 0.0)]
    done = 0.0
    for d, dur in stops:
        if d <= done + 1e-6 or d >= dist - 1e-6:
            raise ConfigError(f"{scenario.source}: mission stop at {s0 + sign * d} m is outside the driven range")
        phases += leg_phases(d - done, m.cruise_speed_m_s, m.accel_limit_m_s2, v0)
        phases.append(("rest", dur, 0.0, 0.0))
        done, v0 = d, 0.0
    phases += leg_phases(dist - done, m.cruise_speed_m_s, m.accel_limit_m_s2, v0)
    phases.append(("rest", m.end_rest_s, 0.0, 0.0))
    return phases, s0, sign
