"""Monte Carlo NEES with the real-robot nuisances of issue #13 (tools script, prints a BENCHMARKS.md row).

Like tools/nees_monte_carlo.py (analytic crawler path, IMU + 50-Hz encoder, fusion.synthetic), with:

* ``--start moving``: the log begins while the crawler already drives (and turns) at speed;
* ``--rate``: the IMU rate (30 Hz for the issue's ground robot);
* ``--bits``: ADC quantisation of gyro and accelerometer over their ranges (robot.imu.resolution_bits
  says it to the filter too).

The filter's state (pose, velocity, gyro bias) is sampled every ``--every`` s of fed data at the
filter time; the truth is brought into the estimator's world frame (W is defined by the pose at the
start: yaw and position of the truth there removed). Over M runs the mean NEES at a sample time is
chi2(d M) / M when the filter is consistent; printed: its time average, the two-sided 95 % band and the
fraction of sample times inside it, per state.

    python tools/nees_sim.py --runs 8 --duration 30 --start moving --rate 30 --bits 10
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from scipy.stats import chi2

from fusion.estimator import Estimator
from fusion.init import ACCEL_BIAS_PRIOR_M_S2
from fusion.state import Layout
from fusion.synthetic import make_run
from pipeodo.core.config import RobotDescription, apply_overrides
from pipeodo.core.lie import so3_exp, so3_log
from pipeodo.core.types import EncoderReading, ImuSample

SENSORS = ("imu", "encoder", "zupt", "nonholonomic", "gravity")


def nuisance_robot(rate_hz: float, bits: int, extra=()) -> RobotDescription:
    r = RobotDescription()
    q = r.encoders[0].metres_per_tick / np.sqrt(12.0)
    return apply_overrides(r, [f"imu.rate_hz={rate_hz}", f"imu.resolution_bits={bits}",
                               f"encoders.0.distance_noise_m={q * 1.5:.3e}", "filter.nonholonomic_sigma_m_s=0.005",
                               *extra])


def _quantise(x: np.ndarray, lsb: float) -> np.ndarray:
    return x if lsb <= 0 else np.round(x / lsb) * lsb


def _yaw_frame(R0: np.ndarray) -> np.ndarray:
    yaw = np.arctan2(R0[1, 0], R0[0, 0])
    c, s = np.cos(-yaw), np.sin(-yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def nees_run(robot, seed: int, duration_s: float, start: str, every_s: float, sensors=SENSORS):
    """(times, NEES pose (6), velocity (3), gyro bias (3)) of one run."""
    rng = np.random.default_rng(2000 + seed)
    t_static = 2.0 if start == "still" else -8.0  # -8: at speed and turning from the first sample
    run = make_run(robot, duration_s, seed=seed, t_static_s=t_static,
                   accel_bias_B=rng.normal(0, ACCEL_BIAS_PRIOR_M_S2, 3),
                   encoder_scale_error=rng.normal(0, robot.encoders[0].scale_prior_sigma))
    g = _quantise(run.gyro_B, robot.imu.gyro_lsb_rad_s)
    a = _quantise(run.accel_B, robot.imu.accel_lsb_m_s2)
    ms = [ImuSample(int(t), g[i], a[i]) for i, t in enumerate(run.t_ns)]
    ms += [EncoderReading(int(t), int(k), bits=32, source="wheel") for t, k in zip(run.enc_t_ns, run.enc_ticks)]
    ms.sort(key=lambda m: (m.t_ns, isinstance(m, EncoderReading)))
    est = Estimator(robot, sensors=set(sensors), record=False)
    tt = (run.t_ns - run.t_ns[0]) * 1e-9
    dt = tt[1] - tt[0]
    out = []
    next_s = every_s
    frame = None
    for m in ms:
        est.feed(m)
        if not est.initialised or (m.t_ns - run.t_ns[0]) * 1e-9 < next_s:
            continue
        next_s += every_s
        offset = (est.t0_ns - run.t_ns[0]) * 1e-9  # estimator seconds -> run seconds
        if frame is None:  # W of the estimator: the truth's yaw and position at the start removed
            j0 = int(np.clip(round((est.initialiser.start["t_s"] + offset) / dt), 0, tt.size - 1))
            frame = (_yaw_frame(run.R_WB[j0]), run.p_WB[j0].copy())
        Ry, p0 = frame
        t = est.t_s + offset
        j = int(np.clip(np.floor(t / dt), 0, tt.size - 1))
        R_true = Ry @ run.R_WB[j] @ so3_exp(_rate(run, j) * (t - tt[j]))
        p_true = Ry @ (np.array([np.interp(t, tt, run.p_WB[:, k]) for k in range(3)]) - p0)
        v_true = Ry @ np.array([np.interp(t, tt, run.v_W[:, k]) for k in range(3)])
        bg_true = np.array([np.interp(t, tt, run.b_g[:, k]) for k in range(3)])
        x, P = est.x, est.P
        R_est = x[Layout.nominal_R].reshape(3, 3)
        e_pose = np.concatenate([so3_log(R_est.T @ R_true), p_true - x[Layout.nominal_p]])
        e_v = v_true - x[Layout.nominal_v]
        e_bg = bg_true - x[Layout.nominal_b_g]
        out.append((est.t_s, _nees(e_pose, P[Layout.pose, Layout.pose]), _nees(e_v, P[Layout.v, Layout.v]),
                    _nees(e_bg, P[Layout.b_g, Layout.b_g])))
    return np.array(out), est


def _rate(run, j: int) -> np.ndarray:
    """Mean true body rate from sample j to j + 1 (from the true rotations)."""
    k = min(j + 1, run.R_WB.shape[0] - 1)
    if k == j:
        return np.zeros(3)
    dt = (run.t_ns[k] - run.t_ns[j]) * 1e-9
    return so3_log(run.R_WB[j].T @ run.R_WB[k]) / dt


def _nees(e: np.ndarray, P: np.ndarray) -> float:
    return float(e @ np.linalg.solve(0.5 * (P + P.T), e))


def summarise(rows: list[np.ndarray], M: int) -> list[tuple]:
    n = min(r.shape[0] for r in rows)
    A = np.stack([r[:n] for r in rows])  # (M, n, 4)
    out = []
    for col, name, d in ((1, "pose", 6), (2, "velocity", 3), (3, "gyro bias", 3)):
        mean_t = A[:, :, col].mean(axis=0)
        lo, hi = chi2.ppf(0.025, d * M) / M, chi2.ppf(0.975, d * M) / M
        out.append((name, d, float(mean_t.mean()), lo, hi, float(np.mean((mean_t >= lo) & (mean_t <= hi)))))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--start", choices=["still", "moving"], default="moving")
    ap.add_argument("--rate", type=float, default=30.0)
    ap.add_argument("--bits", type=int, default=10)
    ap.add_argument("--every", type=float, default=0.5, help="sample the filter every this many s")
    ap.add_argument("--set", action="append", default=[], help="robot override key=value (repeatable)")
    a = ap.parse_args(argv)
    robot = nuisance_robot(a.rate, a.bits, a.set)
    rows = [nees_run(robot, s, a.duration, a.start, a.every)[0] for s in range(a.runs)]
    print(f"# NEES with nuisances: {a.runs} runs x {a.duration:.0f} s, start {a.start}, IMU {a.rate:g} Hz "
          f"{a.bits}-bit, encoder 50 Hz, overrides {a.set or 'none'}")
    print("| state | dof | mean NEES | 95% band of the run-mean | fraction of times in band |")
    print("|---|---|---|---|---|")
    for name, d, m, lo, hi, frac in summarise(rows, a.runs):
        print(f"| {name} | {d} | {m:.2f} | [{lo:.2f}, {hi:.2f}] | {frac:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
