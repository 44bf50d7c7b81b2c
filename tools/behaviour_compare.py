"""Behaviour preserved? Snapshot every ablation configuration and the check on some logs, then
compare two snapshots (before and after a refactoring).

    python tools/behaviour_compare.py snapshot LOG [LOG ...] --out DIR [--configs all,imu+can] [--no-check]
    python tools/behaviour_compare.py compare DIR_BEFORE DIR_AFTER [--tol-m 1e-9]

``snapshot`` replays each LOG once per configuration of ``tools/ablation.py`` (the same
``run_log`` call, fog filter included) into DIR/<log>_<config>/trajectory.tum and runs
``pipeodo check LOG`` with its defaults into DIR/<log>_check/. ``compare`` reports, per run, the
maximum position difference of the two trajectories (same stamps required) and every field of the
check's summary.json that differs (timing fields left out). Exit status 1 when anything differs
beyond the tolerance.

The script runs in a checkout from before and after the package layout moved
(``pipeodo.app.pipeline`` -> ``pipeodo.app.pipeline``), so it imports through whichever exists.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ablation  # noqa: E402

# summary.json fields that measure time or machine, not behaviour
VOLATILE = {"cpu_s", "wall_s", "cpu", "cpu_realtime_factor", "realtime_factor", "wall_realtime_factor", "elapsed_s",
            "created", "date", "version", "out_dir", "report", "outputs_dir", "path", "log"}


def _first(*names: str):
    for name in names:
        mod, _, attr = name.rpartition(".")
        try:
            return getattr(importlib.import_module(mod), attr)
        except (ImportError, AttributeError):
            continue
    raise ImportError(f"none of {names}")


def snapshot(logs: list[str], out: Path, configs: list[str], check: bool) -> None:
    run_log = _first("pipeodo.app.pipeline.run_log", "pipeodo.pipeline.run_log")  # after, before the layout moved
    labels = ablation.log_labels(logs)
    out.mkdir(parents=True, exist_ok=True)
    for lg in logs:
        for cfg in configs:
            d = out / f"{labels[lg]}_{cfg}"
            run_log(lg, d, sensors=ablation.CONFIGS[cfg], progress=False, write_bag=False,
                    image_filter=ablation.fog if cfg == "fog" else None)
            print(f"{labels[lg]} {cfg}: done", flush=True)
        if check:
            d = out / f"{labels[lg]}_check"
            exe = Path(sys.executable).with_name("pipeodo")
            subprocess.run([str(exe), "check", lg, "-o", str(d)], check=True, stdout=subprocess.DEVNULL)
            print(f"{labels[lg]} check: done", flush=True)


def _tum(path: Path) -> np.ndarray:
    return np.loadtxt(path, ndmin=2)


def _diff(a, b, where: str, out: list, tol: float) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k in VOLATILE or k.endswith("_cpu_s") or k.endswith("_wall_s"):
                continue
            if k not in a or k not in b:
                out.append(f"{where}.{k}: only in {'after' if k not in a else 'before'}")
                continue
            _diff(a[k], b[k], f"{where}.{k}", out, tol)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{where}: {len(a)} items before, {len(b)} after")
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{where}[{i}]", out, tol)
    elif isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        if not (a == b or (np.isnan(a) and np.isnan(b)) or abs(a - b) <= tol * max(1.0, abs(a))):
            out.append(f"{where}: {a!r} -> {b!r}")
    elif a != b:
        out.append(f"{where}: {a!r} -> {b!r}")


def compare(before: Path, after: Path, tol_m: float) -> int:
    bad = 0
    for d in sorted(p for p in before.iterdir() if p.is_dir()):
        other = after / d.name
        if (d / "trajectory.tum").exists():
            if not (other / "trajectory.tum").exists():
                print(f"{d.name}: missing after")
                bad += 1
                continue
            a, b = _tum(d / "trajectory.tum"), _tum(other / "trajectory.tum")
            if a.shape != b.shape or not np.array_equal(a[:, 0], b[:, 0]):
                print(f"{d.name}: {a.shape[0]} poses before, {b.shape[0]} after (stamps differ)")
                bad += 1
                continue
            dp = float(np.max(np.linalg.norm(a[:, 1:4] - b[:, 1:4], axis=1)))
            flag = "ok" if dp <= tol_m else "DIFFERS"
            bad += dp > tol_m
            print(f"{d.name}: {a.shape[0]} poses, max position difference {dp:.3e} m {flag}")
        if (d / "summary.json").exists() and d.name.endswith("_check"):
            # output paths name the snapshot directory: compared with it taken out
            sa = json.loads((d / "summary.json").read_text().replace(str(before.resolve()), "<snapshot>"))
            text_b = (other / "summary.json").read_text() if (other / "summary.json").exists() else "{}"
            sb = json.loads(text_b.replace(str(after.resolve()), "<snapshot>"))
            diffs: list[str] = []
            _diff(sa, sb, "summary", diffs, 1e-9)
            print(f"{d.name}: summary.json {len(diffs)} differing fields")
            for line in diffs[:40]:
                print("   ", line)
            bad += bool(diffs)
    return 1 if bad else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("snapshot")
    s.add_argument("logs", nargs="+")
    s.add_argument("--out", required=True, type=Path)
    s.add_argument("--configs", default=",".join(ablation.CONFIGS))
    s.add_argument("--no-check", action="store_true")
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    c.add_argument("--tol-m", type=float, default=1e-9)
    a = ap.parse_args(argv)
    if a.cmd == "snapshot":
        snapshot(a.logs, a.out, [x for x in a.configs.split(",") if x], not a.no_check)
        return 0
    return compare(a.before, a.after, a.tol_m)


if __name__ == "__main__":
    raise SystemExit(main())
