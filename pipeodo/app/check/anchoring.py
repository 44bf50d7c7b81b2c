"""The ring map on the pipe: elbows of the estimate bridged by the encoder (or, without one, the
wheel odometry) before the rings are placed, and the written map registered on a locally fitted
pipe axis afterwards."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drivers.can.bank import DecoderBank, EncoderOdometer
from mapping.axis_anchor import fit_axis_anchor
from mapping.bend_bridge import bridge_bends
from mapping.profile import Profile, chainage_at
from mapping.profile_types import Defect, Elbow
from mapping.ring_map import shift_ply
from pipeodo.app.check.result import BendBridge
from pipeodo.app.check.thresholds import BRIDGE_MARGIN_M, CHAINAGE_STEP_M, confirmed_dislocation
from pipeodo.core.types import CanFrame, TwistMeasurement


def encoder_track(log, robot) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, signed distance m since its first reading) of the tether encoder (else the first) at
    increasing times, from the robot's decoder bank and odometer (:mod:`drivers.can.bank`)."""
    enc = next((e for e in robot.encoders if e.kind == "tether"), robot.encoders[0])
    bank, odometer = DecoderBank([enc]), EncoderOdometer([enc])
    t, d = [], []
    for m in log.messages(types={CanFrame}):
        if m.is_error:
            continue
        for r in bank.decode(m):
            dist = odometer.push(r)
            if t and m.t_ns * 1e-9 <= t[-1]:
                continue
            t.append(m.t_ns * 1e-9)
            d.append(dist)
    return np.asarray(t), np.asarray(d)


def twist_track(log, robot) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, signed distance m along x since the first message) from the wheel odometry: the
    forward speed ``v_B[0]`` integrated by trapezoids, at increasing times (non-finite skipped)."""
    t, v = [], []
    for m in log.messages(types={TwistMeasurement}):
        ts, vx = m.t_ns * 1e-9, float(m.v_B[0])
        if np.isfinite(vx) and (not t or ts > t[-1]):
            t.append(ts)
            v.append(vx)
    t_a, v_a = np.asarray(t), np.asarray(v)
    if t_a.size < 2:
        return t_a, np.zeros_like(t_a)
    return t_a, np.r_[0.0, np.cumsum(0.5 * (v_a[1:] + v_a[:-1]) * np.diff(t_a))]


def bridge_elbows(log, robot, traj, elbows: list[Elbow], start_chainage_m: float,
                  use_twist: bool = False) -> tuple[object, list[BendBridge]]:
    """The trajectory the rings are placed with: the estimate, with each elbow (its span widened
    by D + 0.3 m) bridged by dead reckoning on the encoder (``use_twist``: on the wheel odometry,
    :func:`twist_track`; :func:`mapping.bend_bridge.bridge_bends`: the filter corrects its
    vertical drift there in a second or two). Returns (trajectory, bridges)."""
    t, d = twist_track(log, robot) if use_twist else encoder_track(log, robot)
    if t.size < 2:
        return traj, []
    ch = chainage_at(traj, traj.t_s, start_chainage_m, CHAINAGE_STEP_M)
    D = robot.pipe.nominal_diameter_m
    spans = []
    for e in elbows:
        a, b = np.searchsorted(ch, [e.start_m - D - BRIDGE_MARGIN_M, e.end_m + D + BRIDGE_MARGIN_M])
        spans.append((traj.t_s[min(a, len(ch) - 1)], traj.t_s[min(b, len(ch) - 1)]))
    bridged, bridges = bridge_bends(traj, spans, t, d)
    out = []
    for br in bridges:
        s_mid = float(np.interp(0.5 * (br.t0_s + br.t1_s), traj.t_s, ch))
        e = min(elbows, key=lambda e: abs(s_mid - e.chainage_m))
        out.append(BendBridge(e.chainage_m, [1e3 * v for v in br.jump_W], br.distance_m))
    return bridged, out


def anchor_map(
    ply: Path, coarse: Profile, defects: list[Defect] | None, elbows: list[Elbow] | None, diameter_m: float
) -> dict:
    """Move the written ring map's rings across the pipe onto a locally fitted pipe axis
    (:func:`mapping.axis_anchor.fit_axis_anchor` on the coarse rings' centres and body positions):
    dislocations with a diameter step and the axis steps the fit finds itself are kept as steps,
    elbows (widened by D) as registered, the trajectory's own jumps are taken out; returns the
    anchor's summary for summary.json."""
    breaks = [d.chainage_m for d in defects or () if confirmed_dislocation(d, diameter_m)]
    spans = [(e.start_m - diameter_m, e.end_m + diameter_m) for e in elbows or ()]
    anchor = fit_axis_anchor(coarse.chainage_m, coarse.centre_W, coarse.axis_W, coarse.p_WB, breaks, spans)
    if anchor.rings_moved:
        shift_ply(ply, anchor.at)
    return anchor.summary()
