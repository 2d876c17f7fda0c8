"""Benchmark: the flight log writer's CPU per control step (what the writer process spends beside the
lockstep loop), for a controller's log (state, input, pose, tf, reference, error, reference pose,
controller internals) and a plant's (no reference), in this process.

    .venv/bin/python benchmarks/bench_log_writer.py [--steps 5000] [--rounds 3]

``tailsitter.flightlog._McapLog.step`` as the writer process runs it, on random states, with each
compression; CPU time (``time.process_time``), the median of the rounds, and the file's bytes per
step. Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tailsitter_sitl.flightlog import Vehicle, _McapLog  # noqa: E402

INTERNALS = {"lambda_0": 0.1, "lambda_1": 0.2, "newton_iters": 3.0, "residual": 1e-12}


def _run(folder: Path, name: str, compression: str, steps: int, reference: bool, rng: np.random.Generator
         ) -> tuple[float, int]:
    xs, us, xds = (rng.normal(size=(steps, n)).tolist() for n in (12, 4, 12))
    path = folder / f"{name}.mcap"
    log = _McapLog(path, None, 0.5, 0.04, 0, compression, Vehicle())
    t0 = time.process_time()
    for k in range(steps):
        log.step(k / 250.0, xs[k], us[k], xds[k] if reference else None, us[k] if reference else None,
                 INTERNALS if reference else None)
    log.close()
    return (time.process_time() - t0) / steps * 1e6, path.stat().st_size // steps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    out: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for comp in ("zstd", "lz4", "none"):
            for kind, reference in (("controller", True), ("plant", False)):
                runs = [_run(Path(tmp), f"{comp}-{kind}-{r}", comp, args.steps, reference, rng)
                        for r in range(args.rounds)]
                out[f"{kind} log, {comp}"] = {"cpu_us_per_step": float(np.median([r[0] for r in runs])),
                                              "bytes_per_step": float(runs[0][1])}
    print(f"{'writer, per control step':28s} {'CPU µs':>8s} {'bytes':>7s}")
    for name, v in out.items():
        print(f"{name:28s} {v['cpu_us_per_step']:8.1f} {v['bytes_per_step']:7.0f}")
    print(json.dumps({"bench": "log_writer", "steps": args.steps, "rounds": args.rounds, "results": out}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
