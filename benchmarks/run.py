"""Run every benchmark of the project, one after the other, in one command.

    .venv/bin/python benchmarks/run.py

Each benchmark prints its own table and one JSON line; this script passes them through and ends
with one JSON line collecting the last JSON line of each. Timings are wall-clock on a shared
machine: compare the ratios measured within one run, not absolute numbers across runs.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHMARKS = ("bench_cli.py", "bench_model.py", "bench_controllers.py", "bench_mavlink.py", "bench_start.py",
              "bench_launch_load.py", "bench_memory.py", "bench_regress_jobs.py", "bench_fuzz.py",
              "bench_propwash.py", "bench_log_writer.py", "bench_upload_holds.py")


def main() -> int:
    collected: dict[str, object] = {}
    status = 0
    for name in BENCHMARKS:
        print(f"== {name}", flush=True)
        proc = subprocess.run([sys.executable, str(HERE / name)], capture_output=True, text=True)
        sys.stdout.write(proc.stdout)
        sys.stderr.write(proc.stderr)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
        if proc.returncode != 0 or not lines:
            status = 1
            collected[name] = {"error": f"exit code {proc.returncode}"}
            continue
        collected[name] = json.loads(lines[-1])
    print(json.dumps({"benchmarks": collected}))
    return status


if __name__ == "__main__":
    sys.exit(main())
