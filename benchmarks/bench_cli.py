"""How fast the command line answers ``--help`` and usage errors (aim: under 1 s warm).

Run:  python benchmarks/bench_cli.py [--repeat 7]    (prints a table, then one JSON line)

Each case runs the installed ``tailsitter`` entry point as a new process (what a user types), once
to warm the OS file cache, then ``--repeat`` times; the table gives the median and the worst wall
time. For scale, the same run also times a bare ``python -c pass`` and ``import numba`` (what a
``--help`` that loaded the compiled laws would pay at the least).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

CASES = {
    "tailsitter --help": ["--help"],
    "tailsitter launch --help": ["launch", "--help"],
    "usage error: sim --path nowhere": ["sim", "--path", "nowhere"],
    "usage error: regress --jobs x": ["regress", "--jobs", "x"],
}


def _time(argv: list[str], repeat: int) -> tuple[float, float, int]:
    subprocess.run(argv, capture_output=True)  # warm the file cache
    walls, code = [], 0
    for _ in range(repeat):
        t = time.perf_counter()
        code = subprocess.run(argv, capture_output=True).returncode
        walls.append(time.perf_counter() - t)
    return statistics.median(walls), max(walls), code


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    exe = shutil.which("tailsitter") or str(Path(sys.executable).with_name("tailsitter"))
    rows = {name: _time([exe, *argv], args.repeat) for name, argv in CASES.items()}
    rows["python -c pass (floor)"] = _time([sys.executable, "-c", "pass"], args.repeat)
    rows["python -c 'import numba' (for scale)"] = _time([sys.executable, "-c", "import numba"], args.repeat)
    print(f"{'command':44s} {'median s':>9s} {'worst s':>9s} {'exit':>5s}")
    for name, (med, worst, code) in rows.items():
        print(f"{name:44s} {med:9.3f} {worst:9.3f} {code:5d}")
    help_med = rows["tailsitter --help"][0]
    print(json.dumps({
        "benchmark": "cli",
        "help_median_s": help_med,
        "usage_error_median_s": max(rows[n][0] for n in CASES if n.startswith("usage")),
        "help_under_1s": help_med < 1.0,
        "help_over_python_floor": help_med / rows["python -c pass (floor)"][0],
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
