"""Benchmark: ``tailsitter regress`` over the whole matrix, one flight at a time against two.

One command, one run:

    .venv/bin/python benchmarks/bench_regress_jobs.py [--jobs 1,2] [MISSIONS...]

Runs ``tailsitter regress --json`` (the 14 shipped (mission, controller) cases by default) once per
``--jobs`` value, one after the other, each with its own log folder and free ports per case, and
reads the wall time of all cases from its summary line. Prints a table (wall, cases passed, the
speed-up over the first) and one JSON line. Aim (issue 10): ``--jobs 2`` at least 1.6x faster than
``--jobs 1`` on an otherwise idle 2-core machine; the load average is printed beside each.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tailsitter_sitl.supervisor import tailsitter  # noqa: E402

AIM = 1.6
WALL = re.compile(r"(\d+) flights in ([\d.]+) s of wall time")


def one(jobs: int, missions: list[str]) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"bench-regress-j{jobs}-") as tmp:
        load0 = os.getloadavg()[0]
        t0 = time.monotonic()
        r = subprocess.run(tailsitter("regress", "--json", "--jobs", str(jobs), "--log-dir", tmp, *missions),
                           capture_output=True, text=True, timeout=7200)
        wall = time.monotonic() - t0
    # ``regress --json`` prints one object: {"cases": [...], "flights", "failed", "wall_s"}
    docs = [json.loads(ln) for ln in r.stdout.splitlines() if ln.startswith("{")]
    if not docs:
        raise SystemExit(f"regress --jobs {jobs} printed no JSON (exit {r.returncode}): {r.stderr[-2000:]}")
    cases = docs[-1]["cases"]
    m = WALL.search(r.stderr)
    return {"jobs": jobs, "code": r.returncode, "cases": len(cases),
            "passed": sum(c["status"] == "passed" for c in cases),
            "wall_s": float(docs[-1].get("wall_s") or (m.group(2) if m else wall)), "process_wall_s": wall,
            "start_s": [c["facts"].get("start_s") for c in cases],
            "load_before": load0, "load_after": os.getloadavg()[0]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("missions", nargs="*", help="missions to fly (default: all shipped)")
    ap.add_argument("--jobs", default="1,2", help="comma-separated --jobs values (default 1,2)")
    args = ap.parse_args()
    runs = [one(int(j), args.missions) for j in args.jobs.split(",")]
    base = runs[0]["wall_s"]
    print(f"tailsitter regress {' '.join(args.missions) or '(all shipped missions)'}")
    print(f"{'jobs':>5s} {'cases':>6s} {'passed':>7s} {'wall s':>8s} {'speed-up':>9s} "
          f"{'load before/after':>18s}")
    for r in runs:
        print(f"{r['jobs']:5d} {r['cases']:6d} {r['passed']:7d} {r['wall_s']:8.1f} "
              f"{base / r['wall_s']:8.2f}x {r['load_before']:8.1f} / {r['load_after']:.1f}")
    speedup = base / runs[-1]["wall_s"] if len(runs) > 1 else 1.0
    print(f"aim: --jobs 2 >= {AIM:g}x faster than --jobs 1 on an idle 2-core machine; measured "
          f"{speedup:.2f}x at a load average of {os.getloadavg()[0]:.1f}")
    print(json.dumps({"bench": "regress_jobs", "runs": runs, "speedup": speedup, "aim": AIM,
                      "aim_met": speedup >= AIM}))
    return 0 if all(r["code"] == 0 for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
