"""``tailsitter regress``: fly missions over MAVLink with each allocated controller, check the
tracking against stored bounds, print a table, write JUnit XML (tailsitter/regress.py, docs/regress.md).

Cheap to import (``tailsitter --help`` registers it): ``tailsitter.regress`` imports its heavy parts
(numpy, pymavlink, the flat maps, the references) where they are used."""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import shutil
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

from tailsitter_sitl import regress as rg
from tailsitter_sitl.cliutil import UsageError, positive, positive_int, seed_arg, wire_rate
from tailsitter_sitl.controller.catalog import CONTROLLER_NAMES
from tailsitter_sitl.vehicle.airframe import load_airframe
from tailsitter_sitl.vehicle.conventions import DEFAULT_CONTROL_RATE

logger = logging.getLogger("tailsitter regress")


def controllers_arg(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in CONTROLLER_NAMES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown controller {', '.join(bad) or repr(text)}; choose from "
                                         f"{', '.join(CONTROLLER_NAMES)} (comma-separated)")
    return names


def register(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("regress", help="scripted mission regressions: fly missions over MAVLink with each "
                       "allocated controller, check the tracking against stored bounds")
    r.add_argument("missions", nargs="*", metavar="MISSION",
                   help=".plan / .waypoints files, or names of shipped missions (default: every "
                   "missions/files/*.plan)")
    r.add_argument("--controllers", type=controllers_arg, action="extend", default=None, metavar="A,B",
                   help="only these controllers (default: those table III allocates to each mission's path)")
    r.add_argument("--bounds", type=Path, default=rg.DEFAULT_BOUNDS,
                   help="bounds file (default missions/files/bounds.toml)")
    r.add_argument("--update-bounds", action="store_true",
                   help="write bounds = measured x --margin (rounded up) for the cases flown, instead of "
                   "checking them")
    r.add_argument("--margin", type=positive("margin"), default=rg.DEFAULT_MARGIN,
                   help=f"--update-bounds: bound = measured x MARGIN (default {rg.DEFAULT_MARGIN:g})")
    noise = r.add_mutually_exclusive_group()
    noise.add_argument("--seed", type=seed_arg, default=0,
                       help="seed of the eq (28) uncertainties (default 0)")
    noise.add_argument("--no-noise", action="store_true", help="no initial bias, no input perturbation")
    r.add_argument("--airframe", default=None, help="airframe TOML of plant and controller (default ux5)")
    r.add_argument("--rate", type=wire_rate, default=DEFAULT_CONTROL_RATE,
                   help=f"control rate, Hz (default {DEFAULT_CONTROL_RATE:g})")
    r.add_argument("--start", choices=rg.START_COMMANDS, default="mission-start",
                   help="how the mission is started: MAV_CMD_MISSION_START (QGroundControl, default) or "
                   "DO_SET_MODE to PX4 Auto/Mission (MAVSDK)")
    r.add_argument("--timeout", type=positive("timeout"), default=rg.DEFAULT_TIMEOUT,
                   help="wall-time limit of one flight from its controller's ready heartbeat, s (default "
                   f"{rg.DEFAULT_TIMEOUT:g}; the start waits as long as the controller lives and boots)")
    r.add_argument("--jobs", type=positive_int("jobs"), default=1, help="flights in parallel (default 1)")
    r.add_argument("--log-dir", type=Path, default=None,
                   help="folder for each flight's logs (default runs/regress-TIME-PID)")
    r.add_argument("--mcap", action="store_true",
                   help="also keep the controller's MCAP flight log of each case (for tailsitter plot)")
    r.add_argument("--no-fork-server", action="store_true",
                   help="start every flight's plant and controller as fresh interpreters, not forked from a "
                   "warm fork server (docs/regress.md, \"Fork server\")")
    r.add_argument("--junit", type=Path, default=None, metavar="FILE", help="write a JUnit XML report here")
    r.add_argument("--json", action="store_true",
                   help="print one JSON object (every case and the totals) instead of the table")
    r.set_defaults(func=cmd_regress)


def cmd_regress(args: argparse.Namespace) -> int:
    with ExitStack() as stack:
        return _regress(args, stack)


def _regress(args: argparse.Namespace, stack: ExitStack) -> int:
    try:
        af = load_airframe(args.airframe)
        files = [rg.resolve_mission(m) for m in args.missions] or rg.shipped_missions()
    except rg.RegressError as exc:
        raise UsageError(str(exc)) from None
    for f in (args.junit,):
        if f is not None and not f.parent.exists():
            raise UsageError(f"--junit: folder {f.parent} does not exist")
    log_dir = args.log_dir or Path("runs") / f"{time.strftime('regress-%Y%m%d-%H%M%S')}-{os.getpid()}"
    created = not log_dir.exists()
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--log-dir {log_dir}: {exc}") from None
    # the fork server imports its modules while the missions load (closed with the stack)
    server = None if args.no_fork_server else rg.early_fork_server(log_dir)
    if server is not None:
        stack.enter_context(server)
    try:
        missions = [rg.load_mission(f, af) for f in files]
        bounds = rg.load_bounds(args.bounds, must_exist=not args.update_bounds)
        cases = rg.plan_cases(missions, args.controllers, bounds)
    except rg.RegressError as exc:
        stack.close()  # the server stopped, then its folder gone if this run made it: nothing flew
        if created:
            shutil.rmtree(log_dir, ignore_errors=True)
        raise UsageError(str(exc)) from None
    settings = rg.Settings(airframe=args.airframe, control_rate=args.rate,
                           seed=None if args.no_noise else args.seed, timeout=args.timeout,
                           start=args.start, log_dir=log_dir, mcap=args.mcap,
                           fork_server=not args.no_fork_server)
    check_bounds = None if args.update_bounds else bounds
    derived = {k: bounds.settings.get(k) for k in ("airframe", "control_rate", "noise", "seed")}
    if check_bounds is not None and bounds.settings and derived != {
            k: settings.as_dict().get(k) for k in derived}:
        logger.warning(f"note: the bounds in {args.bounds} were derived with {derived}, this "
                    f"run uses {settings.as_dict()}")

    def report(r: rg.Result) -> None:
        if check_bounds is not None:
            rg.check(r, check_bounds)
        logger.info(f"  {r.case.name}: {r.status}{'' if r.reason is None else ' - ' + r.reason} "
                 f"({r.wall_s:.1f} s)")

    logger.info(f"{len(cases)} flights ({args.jobs} at a time), logs in {log_dir}")
    t0 = time.monotonic()
    results = rg.run(cases, settings, args.jobs, on_result=report, server=server)
    wall = time.monotonic() - t0
    logger.info(f"{len(results)} flights in {wall:.1f} s of wall time ({args.jobs} at a time)")
    code = 0 if all(r.status == "passed" for r in results) else 1
    if args.update_bounds:
        flown = [r for r in results if r.metrics is not None]
        command = "tailsitter " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == [
            "regress"] else "tailsitter regress --update-bounds"
        new = rg.update_bounds(bounds, flown, args.margin, settings.as_dict())
        tmp = Path(tempfile.mkstemp(dir=args.bounds.parent, prefix=".bounds-", suffix=".toml")[1])
        tmp.write_text(rg.bounds_text(new, command))
        tmp.chmod(0o644)
        tmp.replace(args.bounds)
        logger.info(f"wrote bounds of {len(flown)} cases to {args.bounds} "
                 f"(measured x {args.margin:g}, rounded up)")
        bounds = new
    if args.json:  # one object: every case, and the totals
        print(json.dumps({"cases": [r.as_dict() for r in results], "flights": len(results),
                          "failed": sum(r.status != "passed" for r in results), "wall_s": wall}))
    else:
        print(rg.table(results, bounds))
    if args.junit is not None:
        rg.write_junit(results, args.junit)
    failed = [r for r in results if r.status != "passed"]
    if failed:
        logger.error(f"{len(failed)} of {len(results)} failed: "
                  + "; ".join(f"{r.case.name}: {r.reason}" for r in failed)[:2000])
    return code
