"""Real-robot nuisances, one at a time and all together, against the same log without them (issue #13).

    python tools/nuisances.py [--scenario elbows-12in] [--duration 120] [--seeds 1,2,3]
                              [--variants all] [--jobs 2] [--out DIR] [--json FILE]

For each seed, the base scenario is simulated once plainly and once per variant; a variant is a small
overlay merged into the scenario TOML (robot description, mission, crawler: :data:`VARIANTS`). Every
log is replayed with ``pipeodo.app.pipeline.run_log`` (default sensors of the log) and evaluated
against its ground truth (drift with the 10-m yaw + translation alignment, ATE after an SE(3)
alignment). The table gives each variant's drift and ATE, the mean over seeds, and the ratio of the
means to the plain log's; the goal of #13 is a ratio <= 1.2 for each nuisance alone and all together,
and a moving start within +0.1 % drift of a still one.

A variant changes the random draws of the simulation as well as the nuisance (another IMU rate gives
other noise samples), so a single seed's ratio is an anecdote: read the mean over seeds.
"""

from __future__ import annotations

import argparse
import copy
import datetime
import json
import math
import os
import platform
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

ROTATED_IMU = {"quat_wxyz": [0.5, 0.5, -0.5, -0.5], "translation_m": [0.0, 0.3, 0.52]}  # R_BI = Rz(-90 deg) Rx(+90 deg)

#: name -> (overlay merged into the scenario TOML, sensors to simulate or None for the base ones)
VARIANTS: dict[str, tuple[dict, str | None]] = {
    "rotated-imu": ({"robot": {"imu": {"T_BI": ROTATED_IMU}}}, None),
    "imu-30hz": ({"robot": {"imu": {"rate_hz": 30.0}}}, None),
    "imu-100hz": ({"robot": {"imu": {"rate_hz": 100.0}}}, None),
    "imu-400hz": ({"robot": {"imu": {"rate_hz": 400.0}}}, None),
    "adc-10bit": ({"robot": {"imu": {"resolution_bits": 10}}}, None),
    "adc-12bit": ({"robot": {"imu": {"resolution_bits": 12}}}, None),
    "moving-start": ({"mission": {"start_rest_s": 0.0, "start_speed_m_s": 0.2}}, None),
    "gyro-freezes": ({"robot": {"imu": {"sim": {"freezes": [
        {"t_start_s": 30.0, "duration_s": 2.0, "channels": "gyro"},
        {"t_start_s": 70.0, "duration_s": 1.5, "channels": "gyro"}]}}}}, None),
    "vibration": ({"crawler": {"vibration_m": 3e-4, "vibration_rad": 6e-3}}, None),
    "wheel-odometry": ({"robot": {"encoders": []}}, "imu,wheel_odometry"),
}
COMBINED = ("rotated-imu", "imu-30hz", "adc-12bit", "moving-start", "gyro-freezes", "vibration")


def merge(base, over):
    """Deep-merge ``over`` into ``base`` (dicts by key; anything else replaced)."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = merge(base[k], v) if k in base else copy.deepcopy(v)
        return out
    return copy.deepcopy(over)


def variant_overlay(name: str) -> tuple[dict, str | None]:
    if name == "all-together":
        overlay: dict = {}
        for n in COMBINED:
            overlay = merge(overlay, VARIANTS[n][0])
        return overlay, None
    return VARIANTS[name]


def scenario_text(base: str, overlay: dict) -> str:
    from pipeodo.core import tomlio
    from pipeodo.services.sim.scenario import load_scenario

    sc = load_scenario(base)
    data = tomlio.loads(sc.source_toml, sc.source)
    return tomlio.dumps(merge(data, overlay))


def one(job: tuple) -> dict:
    """Simulate, run and evaluate one (variant, seed)."""
    from pipeodo.app.pipeline import run_log
    from pipeodo.core.trajectory import read_tum
    from pipeodo.services.eval import evaluate
    from pipeodo.services.io.ground_truth import ground_truth_from_log
    from pipeodo.services.sim.scenario import scenario_from_toml
    from pipeodo.services.sim.simulate import simulate

    base, variant, seed, duration, sensors, root = job
    overlay, v_sensors = ({}, None) if variant == "plain" else variant_overlay(variant)
    text = scenario_text(base, overlay)
    sc = scenario_from_toml(text, f"{base}+{variant}")
    d = Path(root) / f"{variant}-s{seed}"
    log = d / "log"
    if not log.exists():
        simulate(sc, log, duration_s=duration, sensors=v_sensors or sensors, seed=seed, progress=False)
    s = run_log(log, d / "run", progress=False, write_bag=False)
    try:
        ev = evaluate(read_tum(d / "run" / "trajectory.tum"), ground_truth_from_log(log))
    except Exception as exc:  # noqa: BLE001  (a diverged estimate is a row, not a crash of the table)
        ev = {"drift_pct": math.nan, "ate_rmse_m": math.nan, "error": str(exc)}
    return {"variant": variant, "seed": seed, "drift_pct": ev.get("drift_pct"), "ate_rmse_m": ev.get("ate_rmse_m"),
            "path_length_m": ev.get("path_length_m"), "start": (s.get("estimator") or {}).get("start"),
            "fused": s.get("fused"), "error": ev.get("error")}


def _mean(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return sum(xs) / len(xs) if xs else math.nan


def table(rows: list[dict], seeds: list[int]) -> list[str]:
    by = {}
    for r in rows:
        by.setdefault(r["variant"], {})[r["seed"]] = r
    plain = by.get("plain", {})
    d0 = _mean([plain[s]["drift_pct"] for s in seeds if s in plain])
    a0 = _mean([plain[s]["ate_rmse_m"] for s in seeds if s in plain])
    head = " | ".join(f"seed {s} drift % / ATE m" for s in seeds)
    out = [f"| variant | {head} | mean drift % | mean ATE m | drift ratio | ATE ratio |",
           "|---" * (5 + len(seeds)) + "|"]
    for v, per in by.items():
        cells = " | ".join(
            f"{per[s]['drift_pct']:.2f} / {per[s]['ate_rmse_m']:.3f}" if s in per else "-" for s in seeds)
        dm = _mean([per[s]["drift_pct"] for s in seeds if s in per])
        am = _mean([per[s]["ate_rmse_m"] for s in seeds if s in per])
        out.append(f"| {v} | {cells} | {dm:.2f} | {am:.3f} | {dm / d0:.2f} | {am / a0:.2f} |")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="elbows-12in")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--sensors", default="imu,can", help="simulated sensors of the plain log")
    ap.add_argument("--variants", default="all", help=f"comma list of {', '.join(VARIANTS)}, all-together")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", default=None, help="keep logs and runs here (reused when present)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    names = list(VARIANTS) + ["all-together"] if a.variants == "all" else a.variants.split(",")
    bad = [n for n in names if n not in VARIANTS and n != "all-together"]
    if bad:
        print(f"unknown variant(s) {bad}; valid: {', '.join(VARIANTS)}, all-together", file=sys.stderr)
        return 2
    seeds = [int(s) for s in a.seeds.split(",")]
    root = a.out or tempfile.mkdtemp(prefix="pipeodo_nuisances_")
    jobs = [(a.scenario, v, s, a.duration, a.sensors, root) for v in ["plain", *names] for s in seeds]
    if a.jobs > 1:
        with ProcessPoolExecutor(a.jobs) as ex:
            rows = list(ex.map(one, jobs))
    else:
        rows = [one(j) for j in jobs]
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1, default=str))
    print(f"{platform.machine()} {platform.system()}, {datetime.date.today().isoformat()}: {a.scenario}, "
          f"{a.duration:.0f} s, sensors {a.sensors}, seeds {a.seeds}; logs in {root}")
    print("\n".join(table(rows, seeds)))
    for r in rows:
        if r.get("error"):
            print(f"  {r['variant']} seed {r['seed']}: {r['error']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
