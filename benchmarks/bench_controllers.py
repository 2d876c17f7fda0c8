"""Wall cost of one control step, and the in-process closed-loop real-time factor, per controller.

For every controller name of ``controller.registry`` that builds (one raising NotImplementedError
is listed as "not built") this flies ``--path`` from the eq (28) uncertainties of ``--seed``:

* step cost: each ``step(t, xi)`` call timed with ``perf_counter_ns`` inside a closed-loop flight
  (dynamic controllers must be called in sequence, so the steps are timed in flight); median and
  99th percentile over all steps of ``--repeat`` flights;
* real-time factor: simulated seconds / wall seconds of ``tailsitter.simulate.simulate`` (plant RK4 at
  1 kHz, controller at ``--rate``, reference evaluation), untimed controller, best of the repeats;
* RIM's speed-up over NIM: the ratio of the median steps, and of the median cost of the inverse
  alone (NIM's scipy solve against RIM's explicit solve and eq (21) update, on reference states).

The first run after a change to a kernel module compiles it (numba, ``vehicle.jit``);
the timings are of compiled code either way, as every kernel is compiled when imported.

Prints a table, then one JSON line. Run:  .venv/bin/python benchmarks/bench_controllers.py
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

import numpy as np

from controller.registry import ALLOCATION, CONTROLLER_NAMES, make_controller
from missions.paths import PATH_NAMES, get_path
from tailsitter.simulate import simulate
from vehicle.airframe import load_airframe
from vehicle.conventions import DEFAULT_CONTROL_RATE


class Timed:
    """A controller whose ``step`` calls are timed (ns)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.name = inner.name
        self.ns: list[int] = []

    def step(self, t: float, xi: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter_ns()
        u = self.inner.step(t, xi)
        self.ns.append(time.perf_counter_ns() - t0)
        return u


def bench(name: str, path: str, duration: float, seed: int, rate: float, repeat: int,
          hold: bool = True) -> dict:
    af = load_airframe()
    ref = get_path(path)
    try:
        make_controller(name, ref, af, rate, hold_compensation=hold)
    except NotImplementedError as exc:
        return {"controller": name, "path": path, "status": f"not built: {exc}"}
    steps: list[int] = []
    rtf: list[float] = []
    diverged = None
    for _ in range(repeat):
        timed = Timed(make_controller(name, ref, af, rate, hold_compensation=hold))
        res = simulate(ref, timed, af, duration, seed, rate)
        steps.extend(timed.ns)
        diverged = diverged or res.diverged
        res = simulate(ref, make_controller(name, ref, af, rate, hold_compensation=hold), af, duration,
                       seed, rate)
        rtf.append(res.steps / rate / res.wall_s)
    us = np.array(steps) / 1e3
    return {
        "controller": name,
        "path": path,
        "status": "diverged" if diverged else "ok",
        "steps_timed": len(steps),
        "step_median_us": float(np.median(us)),
        "step_p99_us": float(np.percentile(us, 99)),
        "step_max_us": float(us.max()),
        "realtime_factor": max(rtf),
        "realtime_factor_median": statistics.median(rtf),
        "budget_us": 1e6 / rate,
        "hold_compensation": hold,
    }


def inverse_only(inverse: str, path: str, rate: float, points: int = 400) -> dict[str, float]:
    """NIM's inverse (scipy root) against RIM's (explicit part, k'', and the eq (21) update), timed
    on the same reference states, interleaved so that machine load hits both alike: the median
    cost of each (us) and their ratio (medians: a preempted call does not count)."""
    from controller.dfl import DFL
    from controller.flat import flat_input, flat_state

    if f"{inverse}-dfl-nim" not in ALLOCATION[path]:
        path = next(p for p, cs in ALLOCATION.items() if f"{inverse}-dfl-nim" in cs)
    af = load_airframe()
    ref = get_path(path)
    nim, rim = DFL(ref, af, rate, inverse, "nim"), DFL(ref, af, rate, inverse, "rim")
    t_nim, t_rim = [], []
    for k in range(points):
        s = ref.sigma(k / rate)
        xi, u = flat_state(s, af), flat_input(s, af)
        w = nim._measured(xi)
        w[nim.inv.gamma_idx] = nim.gamma
        t0 = time.perf_counter_ns()
        nim._solve_nim(w)
        t1 = time.perf_counter_ns()
        w = rim._measured(xi)
        w[rim.inv.gamma_idx] = rim.gamma
        t1 = time.perf_counter_ns()
        k2, dk, J, Fa_inv = rim._solve_rim(w)
        rim._advance_lambda(xi, u, w, s.p[4], k2, dk, J, Fa_inv)
        t2 = time.perf_counter_ns()
        t_nim.append(t1 - t0)
        t_rim.append(t2 - t1)
    nim_us, rim_us = statistics.median(t_nim) / 1e3, statistics.median(t_rim) / 1e3
    return {"nim_median_us": nim_us, "rim_median_us": rim_us, "speedup": nim_us / rim_us}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--path", default="ascending-turn", choices=PATH_NAMES,
                    help="path to fly (default ascending-turn, allocated to every controller)")
    ap.add_argument("--controllers", default=",".join(CONTROLLER_NAMES),
                    help="comma-separated names (default: all registered)")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate", type=float, default=DEFAULT_CONTROL_RATE)
    ap.add_argument("--repeat", type=int, default=3, help="flights per controller (default 3)")
    ap.add_argument("--no-hold-compensation", action="store_true",
                    help="time the bare laws (default: as make_controller builds them, with the hold "
                    "compensation of the feed-forward, one extra flat-input evaluation per step)")
    args = ap.parse_args(argv)
    names = [n for n in args.controllers.split(",") if n]
    for n in names:
        if n not in CONTROLLER_NAMES:
            print(f"bench_controllers: unknown controller {n!r}; choose from {', '.join(CONTROLLER_NAMES)}",
                  file=sys.stderr)
            return 2
    if not (args.duration > 0 and args.rate > 0 and args.repeat >= 1):
        print("bench_controllers: --duration, --rate and --repeat must be positive", file=sys.stderr)
        return 2
    rows = []
    for n in names:
        path = args.path
        if n != "open-loop" and n not in ALLOCATION[path]:
            path = next(p for p, cs in ALLOCATION.items() if n in cs)
        rows.append(bench(n, path, args.duration, args.seed, args.rate, args.repeat,
                          not args.no_hold_compensation))
    print(f"{'controller':<16} {'path':<15} {'median us':>10} {'p99 us':>9} {'max us':>9} "
          f"{'RT factor':>10}  status")
    for r in rows:
        if "step_median_us" in r:
            print(f"{r['controller']:<16} {r['path']:<15} {r['step_median_us']:>10.1f} "
                  f"{r['step_p99_us']:>9.1f} {r['step_max_us']:>9.1f} {r['realtime_factor']:>9.1f}x  "
                  f"{r['status']}")
        else:
            dash = "-"
            print(f"{r['controller']:<16} {r['path']:<15} {dash:>10} {dash:>9} {dash:>9} {dash:>10}  "
                  f"{r['status']}")
    by_name = {r["controller"]: r for r in rows if "step_median_us" in r}
    speedups = {}
    for inverse in ("psi", "theta"):
        nim, rim = by_name.get(f"{inverse}-dfl-nim"), by_name.get(f"{inverse}-dfl-rim")
        if nim and rim:
            alone = inverse_only(inverse, args.path, args.rate)
            speedups[inverse] = {"step": nim["step_median_us"] / rim["step_median_us"],
                                 "inverse_only": alone["speedup"], "inverse_us": alone}
            print(f"RIM speed-up over NIM ({inverse}-DFL), median step: "
                  f"{speedups[inverse]['step']:.2f}x; the inverse alone: {alone['speedup']:.2f}x "
                  f"({alone['nim_median_us']:.1f} us against {alone['rim_median_us']:.1f} us)")
    print(json.dumps({"benchmark": "controllers", "python": platform.python_version(),
                      "machine": platform.machine(), "control_rate": args.rate,
                      "duration": args.duration, "seed": args.seed, "repeat": args.repeat,
                      "results": rows, "rim_speedup_over_nim": speedups}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
