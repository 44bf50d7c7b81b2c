"""The same benchmark in two checkouts, alternately, on one core: did a change make it slower?

    python tools/compare_trees.py BEFORE_DIR AFTER_DIR [--repeat 3] [--core 1] -- SCRIPT [ARGS ...]

SCRIPT (e.g. ``tools/bench_filter.py --duration 600``) runs in each checkout with that checkout's
``.venv/bin/python`` (or this interpreter with PYTHONPATH set to the checkout when it has none),
pinned to one core, alternately BEFORE, AFTER, BEFORE, ... so that the machine's drift hits both.
Every line of the script's output that holds ``real time`` is parsed for its first ``<x>x real time``
figure; the rows printed are the median per checkout, the ratio AFTER / BEFORE and the spread of
the repeats (the run-to-run noise the ratio is to be read against).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

FIGURE = re.compile(r"([0-9.]+)x real time")


def _run(tree: Path, script: list[str], core: int) -> dict[str, float]:
    py = tree / ".venv" / "bin" / "python"
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
    if not py.exists():
        py = Path(sys.executable)
        env["PYTHONPATH"] = str(tree)
    cmd = [str(py), *script]
    if shutil.which("taskset"):
        cmd = ["taskset", "-c", str(core), *cmd]
    out = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=True).stdout
    figures = {}
    for line in out.splitlines():
        m = FIGURE.search(line)
        if m and "|" in line:
            cells = [c.strip() for c in line.strip("|").split("|")]
            figures[cells[2] if len(cells) > 3 else line[:60]] = float(m.group(1))
    return figures


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        print("usage: compare_trees.py BEFORE AFTER [--repeat N] [--core C] -- SCRIPT [ARGS]", file=sys.stderr)
        return 2
    cut = argv.index("--")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--core", type=int, default=1)
    a = ap.parse_args(argv[:cut])
    script = argv[cut + 1:]
    runs: dict[str, dict[str, list[float]]] = {"before": {}, "after": {}}
    for _ in range(a.repeat):
        for name, tree in (("before", a.before), ("after", a.after)):
            for k, v in _run(tree.resolve(), script, a.core).items():
                runs[name].setdefault(k, []).append(v)
    machine = f"{platform.machine()} {platform.system()} (shared, 2 cores)"
    date = datetime.date.today().isoformat()
    print("| machine | date | benchmark | before | after | after / before | spread of repeats |")
    print("|---|---|---|---|---|---|---|")
    for k in runs["before"]:
        b, f = runs["before"][k], runs["after"].get(k, [])
        if not f:
            continue
        mb, mf = statistics.median(b), statistics.median(f)
        spread = max(max(b) / min(b), max(f) / min(f)) - 1.0
        print(f"| {machine} | {date} | {k} ({' '.join(script)}) | {mb:.1f}x | {mf:.1f}x | {mf / mb:.2f} | "
              f"+-{100 * spread:.0f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
