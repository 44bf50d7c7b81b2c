"""Run the tools/bench_*.py scripts on one core and write BENCHMARKS.md from what they print.

Each benchmark script prints a markdown table (machine | date | ... | figure). This script
runs them one after another pinned to one core (``taskset -c 0`` where available, one
thread for numba/BLAS), and writes each table under a heading named after the script, with
the machine description on top. Figures are ratios and real-time factors: the machines here
are shared and noisy, so absolute times would mislead.

    python tools/benchmarks.py                    # every self-contained bench_*.py script
    python tools/benchmarks.py bench_filter ...   # only these
    python tools/benchmarks.py baselines          # scripts that need a log simulate it first (RECIPES)

Sections of BENCHMARKS.md that a run does not touch are kept as they are, with their date.
"""

from __future__ import annotations

import datetime as dt
import os
import platform
import re
import shutil
import subprocess
import sys
from pathlib import Path
from benchmachine import cpu_model  # noqa: E402  (tools/ is on sys.path when run as a script)

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "BENCHMARKS.md"
HEADER = """# Benchmarks

Produced by `python tools/benchmarks.py` (each section by the script it names, run pinned to
one core with one numba/BLAS thread). Figures are real-time factors (log seconds processed per
wall second) and ratios, because the machines are shared and noisy. Accuracy figures (drift,
ATE) come from the same scripts on the simulator's ground truth.

Machine: {machine}
"""


def _machine() -> str:
    return (
        f"{cpu_model()}, {os.cpu_count()} cores, {platform.system()} "
        f"{platform.machine()}, Python {platform.python_version()}"
    )


def _sections(text: str) -> dict[str, str]:
    parts = re.split(r"^## ", text, flags=re.M)
    return {p.split("\n", 1)[0].strip(): "## " + p.rstrip() + "\n" for p in parts[1:]}


# scripts that take a run log: (scenario, duration_s or None for the whole mission, sensors, extra args),
# or a list of them (the script gets every log, in order)
MISSION = "imu,can,camera,lidar,gps"
RECIPES = {
    "ablation": [("elbows-12in", None, MISSION, []), ("gas-main-500ft", None, MISSION, [])],
    "baselines": ("elbows-12in", None, "imu,can,gps", []),
    "bench_pipeline": ("elbows-12in", 60.0, "imu,can,camera,lidar,gps", []),
    "bench_check": ("gas-main-500ft", 60.0, "imu,can,camera,gps", []),
}
SELF_CONTAINED = (
    "bench_filter",
    "bench_log_io",
    "bench_mapping",
    "bench_render",
    "bench_simulate",
    "bench_window",
    "nees_monte_carlo",
    "visual_speed_bias",
)


def _log_for(recipe, cache: Path) -> Path:
    scenario, duration, sensors, _ = recipe
    out = cache / f"{scenario}-{duration or 'all'}-{sensors.replace(',', '_')}"
    if not out.exists():
        cmd = [sys.executable, "-m", "pipeodo.app.cli", "simulate", scenario, "-o", str(out), "--sensors", sensors]
        if duration:
            cmd += ["--duration", str(duration)]
        subprocess.run(cmd, check=True, cwd=ROOT)
    return out


def run(name: str, cache: Path) -> str:
    script = ROOT / "tools" / f"{name}.py"
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, str(script)]
    shown = f"python tools/{name}.py"
    if name in RECIPES:
        recipes = RECIPES[name] if isinstance(RECIPES[name], list) else [RECIPES[name]]
        logs = []
        for k, recipe in enumerate(recipes):
            cmd += [str(_log_for(recipe, cache)), *recipe[3]]
            scenario, duration, sensors, _ = recipe
            logs.append(
                f"LOG{k + 1 if len(recipes) > 1 else ''} = pipeodo simulate "
                f"{scenario}{f' --duration {duration:g}' if duration else ''} --sensors "
                f"{sensors}"
            )
        shown += (
            " "
            + " ".join(f"LOG{k + 1}" if len(recipes) > 1 else "LOG" for k in range(len(recipes)))
            + f"  ({'; '.join(logs)})"
        )
    if shutil.which("taskset"):
        cmd = ["taskset", "-c", "0", *cmd]
    print(f"running {name} ...", file=sys.stderr)
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    body = re.sub(r"^#+ ", "", proc.stdout.strip(), flags=re.M) or "(no output)"  # script notes as plain lines
    if proc.returncode != 0:
        body += (
            f"\n\n(exit status {proc.returncode}: "
            f"{proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else ''})"
        )
    return f"## {name}\n\n`{shown}`, {dt.date.today().isoformat()}\n\n{body}\n"


def main(argv: list[str]) -> int:
    names = argv or list(SELF_CONTAINED)
    sections = _sections(OUT.read_text()) if OUT.exists() else {}
    cache = Path(os.environ.get("PIPEODO_BENCH_LOGS", "/tmp/pipeodo-bench-logs"))
    cache.mkdir(parents=True, exist_ok=True)
    for name in names:
        sections[name] = run(name, cache)
    OUT.write_text(HEADER.format(machine=_machine()) + "\n" + "\n".join(sections[k] for k in sorted(sections)))
    print(f"wrote {OUT}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
