"""Attitude benchmark: pipeodo IMU-only as an AHRS against Madgwick, Mahony, the ``ahrs`` EKF and
imufusion (x-io Fusion), on the simulated hand-held sets of tools/handheld_sets.py.

    python tools/bench_attitude.py                      # H1-H9 (100 Hz, 10 bit) and L1-L3 (30 Hz, 12 bit)
    python tools/bench_attitude.py --sets H1,H4 --json out.json
    python tools/bench_attitude.py --write-benchmarks   # also replace the section in BENCHMARKS.md

Needs the ``bench`` extra (``pip install ahrs imufusion``); a peer whose package is missing is
left out of the table with a note.

Metrics, in degrees, over the samples where every method has an estimate (pipeodo starts after
its static interval, ``robot.filter.static_init_s``):

* full: RMS of the rotation angle of R_true^T Rz(psi) R_est after the best constant yaw offset
  psi (closed form, :func:`yaw_alignment`): each filter defines its own heading at the start;
* tilt: RMS of the angle between the true and the estimated gravity direction in the body
  (R^T e_z), which no yaw offset changes.

One configuration for all sets, nobody tuned (the tuning seed T0 of tools/handheld_sets.py is
there for whoever tunes once): the peers with their packages' default gains at the IMU rate
(Madgwick gain 0.033; Mahony k_P 1.0, k_I 0.3; ahrs EKF default noises, frame default),
imufusion with the settings of its advanced example (NWU, gain 0.5, gyroscope range = the
sensor's, acceleration rejection 10 deg, rejection timeout 5 s) and its gyro-offset (Bias) corrector;
pipeodo with the robot description of the sensor (its datasheet noise figures and ADC word, the
same for all sets of one rate), sensors ``imu`` plus ``gravity`` when this tree's estimator has
that constraint. "gyro" integrates the raw gyro from the true start attitude (a floor that shows
what the freezes cost without any gravity aiding).
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import platform
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import handheld_sets as hs  # noqa: E402  (tools/ is not a package)

from pipeodo.core.lie import quat_wxyz_to_R, so3_exp  # noqa: E402

log = logging.getLogger(__name__)
ROOT = Path(__file__).resolve().parents[1]
SECTION = "Attitude (IMU-only) against AHRS peers"
G = 9.80665
E_Z = np.array([0.0, 0.0, 1.0])


# ------------------------------------------------------------------ metrics
def yaw_alignment(R_true: np.ndarray, R_est: np.ndarray) -> np.ndarray:
    """The rotation Rz(psi) about W's z that minimises sum ||R_true - Rz R_est||_F^2 (closed form).

    With M = sum R_est R_true^T, trace(Rz M) = cos psi (M00 + M11) + sin psi (M01 - M10) + M22,
    largest at psi = atan2(M01 - M10, M00 + M11).
    """
    M = np.einsum("nij,nkj->ik", R_est, R_true)
    psi = np.arctan2(M[0, 1] - M[1, 0], M[0, 0] + M[1, 1])
    return so3_exp(np.array([0.0, 0.0, psi]))


def rotation_angles_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """(N,) angle of R_a^T R_b in degrees (from the trace, clipped)."""
    tr = np.einsum("nji,nji->n", R_a, R_b)
    return np.degrees(np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0)))


def attitude_errors_deg(R_true: np.ndarray, R_est: np.ndarray) -> np.ndarray:
    """(N,) full attitude error after the best constant yaw offset, degrees."""
    return rotation_angles_deg(R_true, yaw_alignment(R_true, R_est) @ R_est)


def tilt_errors_deg(R_true: np.ndarray, R_est: np.ndarray) -> np.ndarray:
    """(N,) angle between the true and estimated gravity directions in the body (R^T e_z), degrees."""
    up_true = np.einsum("nji,j->ni", R_true, E_Z)
    up_est = np.einsum("nji,j->ni", R_est, E_Z)
    cos = np.einsum("ni,ni->n", up_true, up_est) / np.linalg.norm(up_est, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


# ------------------------------------------------------------------ the filters
def _quats_to_R(Q) -> np.ndarray:
    Q = np.asarray(Q, dtype=np.float64)
    return quat_wxyz_to_R(Q / np.linalg.norm(Q, axis=1, keepdims=True))


def run_madgwick(s: hs.HandheldSet) -> np.ndarray:
    from ahrs.filters import Madgwick

    return _quats_to_R(Madgwick(gyr=s.gyro_I, acc=s.accel_I, frequency=s.spec.rate_hz).Q)


def run_mahony(s: hs.HandheldSet) -> np.ndarray:
    from ahrs.filters import Mahony

    return _quats_to_R(Mahony(gyr=s.gyro_I, acc=s.accel_I, frequency=s.spec.rate_hz).Q)


def run_ahrs_ekf(s: hs.HandheldSet) -> np.ndarray:
    from ahrs.filters import EKF

    return _quats_to_R(EKF(gyr=s.gyro_I, acc=s.accel_I, frequency=s.spec.rate_hz).Q)


def run_imufusion(s: hs.HandheldSet) -> np.ndarray:
    import imufusion

    rate = s.spec.rate_hz
    ahrs = imufusion.Ahrs()
    ahrs.set_settings(imufusion.AhrsSettings(
        sample_rate=rate, convention=imufusion.CONVENTION_NWU, gain=0.5,
        gyroscope_range=float(np.degrees(s.imu.gyro_range_rad_s)), acceleration_rejection=10.0,
        magnetic_rejection=10.0, rejection_timeout=5.0))
    bias = imufusion.Bias()
    bias.set_settings(imufusion.BiasSettings(sample_rate=rate))
    gyro_deg = np.degrees(s.gyro_I)
    acc_g = s.accel_I / G
    Q = np.empty((gyro_deg.shape[0], 4))
    for i in range(gyro_deg.shape[0]):
        ahrs.update_no_magnetometer(bias.update(gyro_deg[i]), acc_g[i])
        Q[i] = ahrs.get_quaternion()
    return _quats_to_R(Q)


def run_gyro(s: hs.HandheldSet) -> np.ndarray:
    """Raw gyro integrated from the true first attitude (trapezoidal rate, exact exponential)."""
    R = np.empty((s.gyro_I.shape[0], 3, 3))
    R[0] = s.R_WB[0]
    R[1:] = so3_exp(0.5 * (s.gyro_I[:-1] + s.gyro_I[1:]) / s.spec.rate_hz)
    shift = 1
    while shift < R.shape[0]:  # prefix product by doubling
        R[shift:] = R[:-shift] @ R[shift:]
        shift *= 2
    return R


def pipeodo_sensors() -> set[str]:
    """``imu``, plus ``gravity`` when this tree's estimator knows that constraint."""
    from fusion.estimator import ALL_SENSORS

    return {"imu"} | ({"gravity"} & set(ALL_SENSORS))


def run_pipeodo(s: hs.HandheldSet) -> np.ndarray:
    """pipeodo's Estimator fed the set's ImuSamples; NaN rows before its start."""
    from fusion.estimator import Estimator
    from pipeodo.core.config import RobotDescription
    from pipeodo.core.types import ImuSample

    est = Estimator(RobotDescription(imu=s.imu), sensors=pipeodo_sensors())
    for t, g, a in zip(s.t_ns.tolist(), s.gyro_I, s.accel_I):
        est.feed(ImuSample(t, g, a))
    est.flush()
    out = np.full((s.t_ns.shape[0], 3, 3), np.nan)
    if not est.initialised:
        log.warning("pipeodo did not start on set %s", s.name)
        return out
    t_ns, _, quat = est.trajectory_arrays()
    idx = np.searchsorted(s.t_ns, t_ns)
    ok = (idx < s.t_ns.shape[0]) & (s.t_ns[np.minimum(idx, s.t_ns.shape[0] - 1)] == t_ns)
    out[idx[ok]] = quat_wxyz_to_R(quat[ok])
    return out


PEERS = {"Madgwick": run_madgwick, "Mahony": run_mahony, "ahrs EKF": run_ahrs_ekf, "imufusion": run_imufusion}
OURS = {"gyro": run_gyro, "pipeodo": run_pipeodo}
PEER_PACKAGES = {"Madgwick": "ahrs", "Mahony": "ahrs", "ahrs EKF": "ahrs", "imufusion": "imufusion"}


def available_methods() -> dict:
    """The runners whose packages import here, peers first."""
    import importlib.util

    peers = {k: f for k, f in PEERS.items() if importlib.util.find_spec(PEER_PACKAGES[k]) is not None}
    return {**peers, **OURS}


def evaluate(s: hs.HandheldSet, methods: dict) -> dict:
    """{method: (full RMS deg, tilt RMS deg)} over the samples where every method has an estimate."""
    est = {name: f(s) for name, f in methods.items()}
    valid = np.ones(s.t_ns.shape[0], dtype=bool)
    for R in est.values():
        valid &= np.all(np.isfinite(R), axis=(1, 2))
    if not valid.any():
        raise ValueError(f"set {s.name}: no sample where every method has an estimate")
    Rt = s.R_WB[valid]
    return {name: (rms(attitude_errors_deg(Rt, R[valid])), rms(tilt_errors_deg(Rt, R[valid])))
            for name, R in est.items()}


# ------------------------------------------------------------------ output
def table(rows: list[dict], names: list[str]) -> str:
    """Markdown table: one row per set, 'full / tilt' per method, the best peer and whether pipeodo beats it."""
    peers = [n for n in names if n in PEERS]
    head = ["set", "seed", "IMU", "s", "gyro frozen s", *names, "best peer", "pipeodo below best peer"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        res = r["results"]
        cells = [r["set"], str(r["seed"]), r["imu"], f"{r['duration_s']:.0f}", f"{r['frozen_s']:.1f}"]
        cells += [f"{res[n][0]:.1f} / {res[n][1]:.1f}" for n in names]
        if peers:
            bf, bt = min(res[n][0] for n in peers), min(res[n][1] for n in peers)
            ours = res.get("pipeodo")
            verdict = ("-" if ours is None else
                       f"{'yes' if ours[0] < bf else 'no'} / {'yes' if ours[1] < bt else 'no'}")
            cells += [f"{bf:.1f} / {bt:.1f}", verdict]
        else:
            cells += ["-", "-"]
        lines.append("| " + " | ".join(cells) + " |")
    for label, group in (("mean H", [r for r in rows if r["set"].startswith("H")]),
                         ("mean L", [r for r in rows if r["set"].startswith("L")])):
        if group:
            cells = [label, "", "", "", ""] + [
                f"{np.mean([r['results'][n][0] for r in group]):.1f} / "
                f"{np.mean([r['results'][n][1] for r in group]):.1f}" for n in names] + ["", ""]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def section(rows, names, argv) -> str:
    from benchmachine import cpu_model

    import importlib.metadata as md

    def version(pkg):
        try:
            return md.version(pkg)
        except md.PackageNotFoundError:
            return "missing"

    machine = f"{cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}"
    cmd = "python tools/bench_attitude.py" + (" " + " ".join(argv) if argv else "")
    return (
        f"## {SECTION}\n\n`{cmd}`, {datetime.date.today().isoformat()}, {machine}, Python "
        f"{platform.python_version()}, ahrs {version('ahrs')}, imufusion {version('imufusion')}; pipeodo sensors "
        f"{', '.join(sorted(pipeodo_sensors()))}.\n\n"
        "Simulated hand-held sets (tools/handheld_sets.py, seeds fixed there): H1-H9 at 100 Hz with a 10-bit "
        "ADC, L1-L3 at 30 Hz with 12 bits; in H1, H2, H4, H5, H7, H8, L1, L2 the gyros alone freeze for "
        "1.3-2.8 s while the rig turns. Cells are full attitude RMS after the best constant yaw offset / "
        "tilt RMS, degrees, over the samples where every method has an estimate. One configuration for "
        "all sets, nobody tuned (see the script's docstring); 'gyro' integrates the raw gyro from the true "
        "start.\n\n" + table(rows, names) + "\n"
    )


def write_benchmarks(text: str, path: Path = ROOT / "BENCHMARKS.md") -> None:
    """Replace (or append) this script's section of BENCHMARKS.md, keeping the others as they are."""
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    parts = re.split(r"(?m)^(?=## )", old)
    kept = [p for p in parts if not p.startswith(f"## {SECTION}")]
    body = "".join(kept).rstrip() + "\n\n" + text
    path.write_text(body)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default=None, help="comma-separated set names (default: H1-H9 and L1-L3)")
    ap.add_argument("--json", default=None, help="also write the results to this JSON file")
    ap.add_argument("--write-benchmarks", action="store_true", help="replace the section in BENCHMARKS.md")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    specs = {s.name: s for s in (*hs.MAIN_SETS, *hs.LOWRATE_SETS, hs.TUNING_SET)}
    names = a.sets.split(",") if a.sets else [s.name for s in (*hs.MAIN_SETS, *hs.LOWRATE_SETS)]
    unknown = [n for n in names if n not in specs]
    if unknown:
        ap.error(f"unknown set(s) {unknown}; expected some of {sorted(specs)}")
    methods = available_methods()
    missing = [n for n in PEERS if n not in methods]
    if missing:
        print(f"(left out, package missing: {', '.join(missing)}; pip install ahrs imufusion)", file=sys.stderr)
    rows = []
    for n in names:
        s = hs.make_set(specs[n])
        res = evaluate(s, methods)
        rows.append({"set": n, "seed": s.spec.seed, "imu": f"{s.spec.rate_hz:g} Hz {s.spec.bits} bit",
                     "duration_s": s.duration_s, "frozen_s": sum(b - a for a, b in s.freezes), "results": res})
        print(f"{n}: " + ", ".join(f"{k} {v[0]:.1f}/{v[1]:.1f}" for k, v in res.items()), file=sys.stderr)
    shown = ["--sets", a.sets] if a.sets else []  # the command as it reproduces the table
    text = section(rows, list(methods), shown)
    print(text)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    if a.write_benchmarks:
        write_benchmarks(text)
        print("wrote BENCHMARKS.md", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
