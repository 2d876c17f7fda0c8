"""Benchmark: held inputs before a 1,000-item upload in flight against during it, paired by run.

One command, N runs (default 10):

    .venv/bin/python benchmarks/bench_upload_holds.py [--runs N]

Each run is ``tests/test_upload_realtime.py`` once (real time, real processes: its module docstring),
with ``-s --runxfail``; the test prints its statistics line before its last assertion and its skip
message gives both windows, so every run yields, for the steps before the upload's MISSION_COUNT
and for those from a second before it on: steps, steps flown on a held input, the longest run of
them. A run is "bad" in a window where two or more inputs were held in a row (a gap longer than two
control periods, the issue's criterion). Prints a table, the paired counts and an exact two-sided
sign test on the runs where the windows differ (does the upload make the loop miss ticks more often
than the machine does without one?), and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

from scipy.stats import binomtest

ROOT = Path(__file__).resolve().parents[1]
TEST = "tests/test_upload_realtime.py"
PASS = re.compile(r"MISSION_COUNT to MISSION_ACK ([\d.]+) s; (\d+) steps from the upload on, (\d+) on a "
                  r"held input, longest hold (\d+) step\(s\); whole flight: (\d+) steps, (\d+) held, "
                  r"longest (\d+)")
SKIP = re.compile(r"(\d+) of (\d+) steps before the upload on a held input \(longest (\d+); from the upload "
                  r"on: (\d+) of (\d+), longest (\d+)[;)]")
RUNS = re.compile(r"runs of 2\+ (?:before it|held in the window) at t = (\[.*?\]) s")
LATE = re.compile(r"plant's latest send in ms\) (\[.*?\]);")  # the runs again, with the plant's own lateness
RETRIES = re.compile(r"check retries (\d+)")  # checks of the upload the flight outran (built again)
RESULT = re.compile(r"\b1 (passed|failed|skipped|xfailed|xpassed)\b")


def one() -> dict:
    cmd = [sys.executable, "-m", "pytest", "-q", "-s", "--runxfail", "-rs", "-p", "no:cacheprovider", TEST]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    out = r.stdout + r.stderr
    res = RESULT.findall(out)
    row: dict = {"result": res[-1] if res else f"exit {r.returncode}", "ack_s": None}
    runs = RUNS.search(out)  # (t, length) of the runs of 2+ held inputs the test names
    if runs and runs.group(1) != "[]":
        row["runs_2plus"] = runs.group(1)
        late = LATE.search(out)
        if late:
            row["runs_2plus"] = late.group(1)  # (t, n, the latest the plant's states of the run left, ms)
    retries = RETRIES.search(out)
    row["retries"] = int(retries.group(1)) if retries else None
    m = PASS.search(out)
    if m:
        ack, w_n, w_held, w_long, all_n, all_held, all_long = m.groups()
        row.update(ack_s=float(ack), window=(int(w_n), int(w_held), int(w_long)),
                   # before = the whole flight less the window; its longest run <= 1 (else the test skips)
                   before=(int(all_n) - int(w_n), int(all_held) - int(w_held),
                           min(int(all_long), 1) if int(all_held) > int(w_held) else 0))
        return row
    m = SKIP.search(out)
    if m:
        b_held, b_n, b_long, w_held, w_n, w_long = (int(g) for g in m.groups())
        row.update(before=(b_n, b_held, b_long), window=(w_n, w_held, w_long))
        return row
    row["tail"] = out.strip().splitlines()[-3:]  # no statistics: e.g. a refused upload
    return row


def _cells(x: tuple[int, int, int] | None) -> str:
    return f"{x[0]:>10d} {x[1]:>6d} {x[2]:>10d}" if x else f"{'-':>28s}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=10, help="runs of the test (default 10)")
    args = ap.parse_args()
    rows = []
    print(f"{'run':>4s} {'result':>8s} {'before: steps held longest':>28s} "
          f"{'window: steps held longest':>28s} {'ACK s':>6s} {'retries':>7s}")
    for k in range(1, args.runs + 1):
        row = one()
        rows.append(row)
        b, w = row.get("before"), row.get("window")
        ack = f"{row['ack_s']:6.2f}" if row["ack_s"] is not None else f"{'-':>6s}"
        tail = f"  {row['tail']}" if "tail" in row else ""
        tail += f"  runs of 2+ at (t, n[, plant late ms]): {row['runs_2plus']}" if "runs_2plus" in row else ""
        retried = f"{row['retries']:7d}" if row["retries"] is not None else f"{'-':>7s}"
        print(f"{k:4d} {row['result']:>8s} {_cells(b)} {_cells(w)} {ack} {retried}{tail}", flush=True)
    paired = [r for r in rows if r.get("before") and r.get("window")]
    bad_before = sum(r["before"][2] >= 2 for r in paired)
    bad_window = sum(r["window"][2] >= 2 for r in paired)
    only_before = sum(r["before"][2] >= 2 > r["window"][2] for r in paired)
    only_window = sum(r["window"][2] >= 2 > r["before"][2] for r in paired)
    n = only_before + only_window
    p = binomtest(only_window, n, 0.5).pvalue if n else 1.0
    print(f"{len(paired)} runs with both windows: 2+ held in a row before the upload in {bad_before}, in "
          f"its window in {bad_window}; differing runs {n} (window only {only_window}, before only "
          f"{only_before}): two-sided sign test p = {p:.2f}")
    print(json.dumps({"bench": "upload_holds", "runs": rows, "paired": len(paired), "bad_before": bad_before,
                      "bad_window": bad_window, "only_window": only_window, "only_before": only_before,
                      "sign_test_p": p}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
