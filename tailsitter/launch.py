"""``tailsitter sitl``, ``tailsitter controller`` and ``tailsitter launch`` (see tailsitter/cliutil.py)."""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from controller.base import Reference
from controller.registry import CONTROLLER_NAMES, allocation_error
from mavlink_bridge.link import LinkError, parse_url
from missions.items import MissionError
from missions.missionfile import path_items, read_mission_file
from missions.paths import DEFAULT_PATH, PATH_NAMES, get_path
from missions.plan_io import Mission, MissionFileError, write_plan, write_waypoints
from sitl.plant import DEFAULT_PHYSICS_RATE
from tailsitter.cliutil import UsageError, positive, seed_arg
from tailsitter.simulate import DEFAULT_CONTROL_RATE, tracking_mse
from vehicle.airframe import Airframe, load_airframe
from vehicle.geodesy import Home
from vehicle.jit import warm

DEFAULT_HIL = "127.0.0.1:4560"
DEFAULT_GCS = "udpout:127.0.0.1:14550"
DEFAULT_API = "udpout:127.0.0.1:14540"


def home_arg(text: str) -> Home:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"home must be LAT,LON,ALT (deg, deg, m), got {text!r}") from None
    if not (-90 < lat < 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise argparse.ArgumentTypeError(f"home {text!r} is out of range")
    return Home(lat, lon, alt)


def url_arg(text: str) -> str:
    try:
        parse_url(text)
    except LinkError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def speed_arg(text: str) -> float:
    return positive("speed factor")(text)


def _common(p: argparse.ArgumentParser, reference: bool = True) -> None:
    if reference:
        ref = p.add_mutually_exclusive_group()
        ref.add_argument("--path", default=None, choices=PATH_NAMES, metavar="NAME",
                         help=f"fly this analytic path: {', '.join(PATH_NAMES)} (default {DEFAULT_PATH})")
        ref.add_argument("--mission", type=Path, default=None, metavar="FILE",
                         help="fly this mission: a QGroundControl .plan or a QGC WPL 110 .waypoints "
                         "file (row 0 = home); its home is used unless --home is given")
    p.add_argument("--airframe", default=None, help="airframe TOML (default ux5)")
    p.add_argument("--rate", type=positive("control rate"), default=DEFAULT_CONTROL_RATE,
                   help=f"control rate in Hz (default {DEFAULT_CONTROL_RATE:g})")
    p.add_argument("--home", type=home_arg, default=None,
                   help="home LAT,LON,ALT (default: the mission file's, else PX4's Zurich)")


def _noise(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--seed", type=seed_arg, default=0, help="seed of the eq (28) uncertainties (default 0)")
    g.add_argument("--no-noise", action="store_true", help="no initial bias, no input perturbation")


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("sitl", help="the plant process: HIL_STATE_QUATERNION out, actuators in")
    _common(s)
    _noise(s)
    s.add_argument("--url", type=url_arg, default=f"udpout:{DEFAULT_HIL}",
                   help=f"where the controller listens (default udpout:{DEFAULT_HIL})")
    s.add_argument("--physics-rate", type=positive("physics rate"), default=DEFAULT_PHYSICS_RATE)
    s.add_argument("--realtime", type=speed_arg, nargs="?", const=1.0, default=None, metavar="SPEED",
                   help="pace by the wall clock (optionally SPEED times real time); default lockstep")
    s.add_argument("--resend-timeout", type=positive("resend timeout"), default=0.05,
                   help="lockstep: resend a state unanswered after this many s (default 0.05)")
    s.add_argument("--steps", type=int, default=None, help="stop after this many released steps")
    s.add_argument("--log", type=Path, default=None, help="write the flight log (.npz) here at exit")
    s.add_argument("--json", action="store_true", help="print the link statistics as JSON at exit")
    s.set_defaults(func=cmd_sitl)

    c = sub.add_parser("controller", help="the autopilot companion: HIL link + ground-station links")
    _common(c, reference=False)
    c.add_argument("--controller", default="open-loop", choices=CONTROLLER_NAMES, metavar="NAME",
                   help=f"controller: {', '.join(CONTROLLER_NAMES)} (default open-loop)")
    c.add_argument("--path", default=None, choices=PATH_NAMES, metavar="NAME",
                   help="fly this analytic path (default: the reference built from the uploaded mission)")
    c.add_argument("--hil-url", type=url_arg, default=f"udpin:{DEFAULT_HIL}",
                   help=f"where the plant's states arrive (default udpin:{DEFAULT_HIL})")
    c.add_argument("--gcs-url", type=url_arg, default=DEFAULT_GCS, help=f"GCS link (default {DEFAULT_GCS})")
    c.add_argument("--api-url", type=url_arg, default=DEFAULT_API, help=f"API link (default {DEFAULT_API})")
    c.add_argument("--realtime", action="store_true", help="the plant runs in real time (no LOCKSTEP flag)")
    c.add_argument("--duration", type=positive("duration"), default=None,
                   help="flight length in s (default: the reference's)")
    c.add_argument("--mission-timeout", type=positive("mission timeout"), default=1.5,
                   help="mission upload: re-request an item after this many s (default 1.5)")
    c.add_argument("--stats", type=Path, default=None, help="write the link statistics (JSON) here at exit")
    c.add_argument("--log", type=Path, default=None, metavar="FILE.mcap",
                   help="MCAP flight log (docs/logs.md): state, reference, input, error, internals, events")
    c.add_argument("--tlog", type=Path, default=None, metavar="FILE.tlog",
                   help="MAVLink telemetry log of the ground-station link (pymavlink/MAVProxy .tlog)")
    c.set_defaults(func=cmd_controller)

    la = sub.add_parser("launch", help="start plant and controller, fly a mission, stop both, summarise")
    _common(la)
    _noise(la)
    la.add_argument("--controller", default="open-loop", choices=CONTROLLER_NAMES, metavar="NAME")
    la.add_argument("--duration", type=positive("duration"), default=None,
                    help="flight length in s (default: the reference's)")
    la.add_argument("--interactive", action="store_true",
                    help="real time; wait for a ground station to upload, arm and start; run until Ctrl-C")
    la.add_argument("--realtime", type=speed_arg, nargs="?", const=1.0, default=None, metavar="SPEED",
                    help="real time (optionally SPEED times) instead of lockstep")
    la.add_argument("--hil-port", type=int, default=4560, help="HIL UDP port on 127.0.0.1 (default 4560)")
    la.add_argument("--gcs-url", type=url_arg, default=DEFAULT_GCS)
    la.add_argument("--api-url", type=url_arg, default=DEFAULT_API)
    la.add_argument("--waypoints", type=int, default=5, help="waypoints of the default mission (default 5)")
    la.add_argument("--log-dir", type=Path, default=None, help="folder for logs (default runs/launch-TIME)")
    la.add_argument("--log", type=Path, default=None, metavar="FILE.mcap",
                    help="the flight's MCAP log (default LOG_DIR/flight.mcap); the ground-station link's "
                    "telemetry log goes beside it as FILE.tlog")
    la.add_argument("--timeout", type=positive("timeout"), default=None,
                    help="scripted flight: give up after this many s of wall time")
    la.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    la.set_defaults(func=cmd_launch)


# -- sitl --------------------------------------------------------------------------------------------
def _mission(args: argparse.Namespace) -> Mission | None:
    """The --mission file read (missions.plan_io), with --home (if given) as its home."""
    if getattr(args, "mission", None) is None:
        return None
    try:
        m = read_mission_file(args.mission, args.home)
    except MissionFileError as exc:
        raise UsageError(f"--mission: {exc}") from None
    if args.home is not None:
        m.home = args.home
    return m


def _reference(args: argparse.Namespace, airframe, mission: Mission | None):
    if mission is not None:
        from missions.reference import build_reference

        try:
            return build_reference(mission.items, mission.home, airframe)
        except MissionError as exc:
            raise UsageError(f"--mission {args.mission}: {exc}") from None
    return get_path(args.path or DEFAULT_PATH)


def cmd_sitl(args: argparse.Namespace) -> int:
    from tailsitter.plant_process import PlantProcess, launch_state_for, run_plant

    af = load_airframe(args.airframe)
    seed = None if args.no_noise else args.seed
    _check_rate(args.rate)
    mission = _mission(args)
    ref = _reference(args, af, mission)
    home = mission.home if mission is not None else (args.home or Home())
    try:
        proc = PlantProcess(af, launch_state_for(ref, af, seed), args.url, args.rate, args.physics_rate, seed,
                            home, args.realtime, args.resend_timeout, args.steps)
    except (ValueError, LinkError) as exc:
        raise UsageError(str(exc)) from None
    return run_plant(proc, args.log, args.json)


def _check_rate(rate: float) -> None:
    if abs(1e6 / rate - round(1e6 / rate)) > 1e-6:
        raise UsageError(f"--rate {rate:g}: the control period must be a whole number of µs")


# -- controller ----------------------------------------------------------------------------------
def cmd_controller(args: argparse.Namespace) -> int:
    from mavlink_bridge.node import Autopilot, AutopilotConfig, run_autopilot
    from tailsitter.flightlog import FlightLog

    cfg = AutopilotConfig(
        airframe=load_airframe(args.airframe), controller=args.controller, path=args.path,
        control_rate=args.rate, home=args.home or Home(), hil_url=args.hil_url,
        gcs_urls=(args.gcs_url, args.api_url), realtime=args.realtime, duration=args.duration,
        mission_timeout=args.mission_timeout, tlog=args.tlog,
    )
    for opt, path in (("--log", args.log), ("--tlog", args.tlog)):
        if path is not None and not path.parent.is_dir():
            raise UsageError(f"{opt} {path}: folder {path.parent} does not exist")
    _check_rate(args.rate)
    log = None
    if args.log is not None:
        log = FlightLog(args.log, metadata={"process": "tailsitter controller", "controller": cfg.controller,
                                            "path": cfg.path or ""})
    try:
        ap = Autopilot(cfg, log)
    except LinkError as exc:
        if log is not None:  # no flight: no log left behind
            log.close()
            args.log.unlink(missing_ok=True)
        raise UsageError(str(exc)) from None
    return run_autopilot(ap, args.stats)


# -- launch ----------------------------------------------------------------------------------------
def _pdeathsig() -> None:  # the child dies with launch, even if launch is killed outright
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _spawn(argv: list[str], err_path: Path) -> subprocess.Popen:
    env = dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1")
    err = err_path.open("w")
    return subprocess.Popen([sys.executable, "-m", "tailsitter.cli", *argv], stdout=subprocess.DEVNULL,
                            stderr=err, stdin=subprocess.DEVNULL, env=env, preexec_fn=_pdeathsig)


def stop_processes(procs: list[subprocess.Popen], timeout: float = 5.0) -> None:
    """SIGTERM each running process, wait up to ``timeout`` s in all, then kill what is left."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _tail(path: Path, n: int = 3) -> str:
    try:
        lines = path.read_text().strip().splitlines()
    except OSError:
        return ""
    return " | ".join(lines[-n:])


class ChildDied(RuntimeError):
    pass


def _check(procs: dict[str, subprocess.Popen], errs: dict[str, Path]) -> None:
    for name, p in procs.items():
        if p.poll() is not None:
            raise ChildDied(f"the {name} process exited with code {p.returncode}: {_tail(errs[name])}")


def summarize(log: Path, reference: Reference, airframe: Airframe, rate: float, duration: float | None,
              controller_stats: dict | None) -> dict:
    from controller.flat import flat_state

    data = np.load(log)
    plant = json.loads(str(data["summary"]))
    t, xi = data["t"], data["xi"]
    n = len(t) if duration is None else min(len(t), int(round(duration * rate)))
    out: dict = {"steps": int(n), "plant": plant, "controller": controller_stats, "log": str(log)}
    if n:
        xi_d = np.array([flat_state(reference.sigma(float(tk)), airframe) for tk in t[:n]])
        out["mse"] = tracking_mse(xi[:n].copy(), xi_d)
    return out


def _print_summary(s: dict) -> None:
    pl = s["plant"]
    print(f"flight: {s['steps']} control steps, {s.get('status', 'ok')}")
    if "mse" in s:
        print("MSE  " + "  ".join(f"{k}={v:.4g}" for k, v in s["mse"].items()))
    if pl.get("steps_per_s"):
        print(f"loop: {pl['steps_per_s']:.0f} steps/s ({pl['realtime_factor']:.1f}x real time), "
              f"HIL round trip median {pl['rtt_median_us']:.0f} µs, p99 {pl['rtt_p99_us']:.0f} µs")
    c = (s.get("controller") or {}).get("hil", {})
    print(f"link: resent {pl['resent']}, late answers {pl['late']}, steps past their tick {pl['missed']}, "
          f"duplicate answers {pl['duplicates']}, "
          f"duplicate states re-answered {c.get('duplicates', 0)}, stale states {c.get('stale', 0)}, "
          f"malformed {pl['bad_packets']}")
    print(f"log: {s['log']} (MCAP), {s.get('tlog')} (tlog), plant {s.get('plant_log')}")


def cmd_launch(args: argparse.Namespace) -> int:
    from mavlink_bridge.gcs import GcsError, GroundStation

    af = load_airframe(args.airframe)
    seed = None if args.no_noise else args.seed
    _check_rate(args.rate)
    if not 0 < args.hil_port < 65536:
        raise UsageError(f"--hil-port {args.hil_port} is out of range 1..65535")
    if args.mission is None:
        why = allocation_error(args.controller, args.path or DEFAULT_PATH)
        if why is not None:
            raise UsageError(why.split(";")[0])
    mission = _mission(args)
    home = mission.home if mission is not None else (args.home or Home())
    ref = _reference(args, af, mission)
    duration = args.duration or float(getattr(ref, "duration", 10.0))
    realtime = args.realtime if args.realtime is not None else (1.0 if args.interactive else None)
    log_dir = args.log_dir or Path("runs") / time.strftime("launch-%Y%m%d-%H%M%S")
    log_dir.mkdir(parents=True, exist_ok=True)
    if mission is not None:
        mission_file, items = args.mission, mission.items
    else:
        items = path_items(ref, home, args.waypoints, duration)
        mission_file = log_dir / "mission.waypoints"
        write_waypoints(mission_file, Mission(home, items))
        write_plan(log_dir / "mission.plan", Mission(home, items))
    flight_log = args.log or log_dir / "flight.mcap"
    if not flight_log.parent.is_dir():
        raise UsageError(f"--log {flight_log}: folder {flight_log.parent} does not exist")
    tlog = flight_log.with_suffix(".tlog")
    common = ["--rate", repr(args.rate), "--home", f"{home.lat!r},{home.lon!r},{home.alt!r}"]
    if args.airframe:
        common += ["--airframe", str(args.airframe)]
    hil = f"127.0.0.1:{args.hil_port}"
    ctrl_argv = ["controller", *common, "--controller", args.controller, "--hil-url", f"udpin:{hil}",
                 "--gcs-url", args.gcs_url, "--api-url", args.api_url,
                 "--stats", str(log_dir / "controller.json"), "--log", str(flight_log), "--tlog", str(tlog)]
    if args.mission is None:
        ctrl_argv += ["--path", args.path or DEFAULT_PATH]
    if args.duration:
        ctrl_argv += ["--duration", repr(args.duration)]
    if realtime is not None:
        ctrl_argv += ["--realtime"]
    plant_argv = ["sitl", *common, "--url", f"udpout:{hil}", "--log", str(log_dir / "plant.npz")]
    plant_argv += ["--mission", str(mission_file)] if args.mission else ["--path", args.path or DEFAULT_PATH]
    plant_argv += ["--no-noise"] if seed is None else ["--seed", str(seed)]
    if realtime is not None:
        plant_argv += ["--realtime", repr(realtime)]
    errs = {"controller": log_dir / "controller.err", "plant": log_dir / "plant.err"}
    gcs = None
    if not args.interactive:  # the scripted GCS listens where the API stream goes
        api = parse_url(args.api_url)
        try:
            gcs = GroundStation(f"udpin:{api.host}:{api.port}")
        except OSError as exc:
            raise UsageError(f"cannot listen on the API port {api.host}:{api.port} for the scripted "
                             f"flight ({exc}); is a ground station on it? pick another --api-url") from None
    # The numba kernels compile here, once, not in the two processes (which would each wait for
    # the other's compile and miss the heartbeat wait): docs/performance.md.
    warm(lambda m: print(f"tailsitter launch: {m}", file=sys.stderr, flush=True))
    procs: dict[str, subprocess.Popen] = {}
    status, code = "ok", 0
    interrupted = False
    # Ctrl-C and SIGTERM stop cleanly (even when started in the background, where SIGINT is ignored).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        procs["controller"] = _spawn(ctrl_argv, errs["controller"])
        procs["plant"] = _spawn(plant_argv, errs["plant"])
        if args.interactive:
            print(f"tailsitter launch: plant (pid {procs['plant'].pid}) and controller "
                  f"(pid {procs['controller'].pid}) running in real time (x{realtime:g}); "
                  f"ground stations: {args.gcs_url} (QGroundControl), {args.api_url} (MAVSDK). "
                  "Ctrl-C to stop.", flush=True)
            print(f"tailsitter launch: mission files for the ground station: {mission_file}"
                  + (f", {log_dir / 'mission.plan'}" if args.mission is None else ""), flush=True)
            while True:
                _check(procs, errs)
                time.sleep(0.2)
        assert gcs is not None
        wall_limit = args.timeout or max(60.0, 20.0 * duration)
        deadline = time.monotonic() + wall_limit
        gcs.wait_heartbeat(10.0)
        _check(procs, errs)
        ack = gcs.upload(items)
        if ack != 0:
            raise GcsError(f"mission upload refused (MISSION_ACK {ack}): {' | '.join(gcs.statustexts[-2:])}")
        while True:  # arming needs the plant's first states
            _check(procs, errs)
            if gcs.arm() == 0:
                break
            if time.monotonic() > deadline:
                raise GcsError("arming refused: " + " | ".join(gcs.statustexts[-2:]))
            time.sleep(0.2)
        if gcs.start_mission() != 0:
            raise GcsError("mission start refused: " + " | ".join(gcs.statustexts[-2:]))
        while True:
            _check(procs, errs)
            m = gcs.recv("MISSION_CURRENT", 0.5, cond=lambda m: m.mission_state == 5)
            if m is not None:
                break
            if time.monotonic() > deadline:
                raise GcsError(f"the mission did not finish within {wall_limit:g} s")
    except KeyboardInterrupt:
        interrupted = True
    except ChildDied as exc:
        status, code = str(exc), 1
    except GcsError as exc:
        status, code = f"ground station: {exc}", 1
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the cleanup short
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        stop_processes(list(procs.values()))
        if gcs is not None:
            gcs.close()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    for name in ("plant", "controller"):  # a child that failed on its own says why
        p = procs.get(name)
        if p is not None and p.returncode not in (0, -signal.SIGTERM, -signal.SIGINT) and code == 0:
            status, code = f"the {name} process exited with code {p.returncode}: {_tail(errs[name])}", 1
    log = log_dir / "plant.npz"
    if not log.exists():
        if interrupted and code == 0:
            print(f"tailsitter launch: stopped before the plant was up; nothing flown (see {log_dir})")
            return 0
        print(f"tailsitter launch: {status}; no flight log (see {log_dir})", file=sys.stderr)
        return code or 1
    ctrl_stats = None
    if (log_dir / "controller.json").exists():
        ctrl_stats = json.loads((log_dir / "controller.json").read_text())
    flown = None if args.interactive and interrupted else duration
    summary = summarize(log, ref, af, args.rate, flown, ctrl_stats)
    summary.update(log=str(flight_log) if flight_log.exists() else None, plant_log=str(log),
                   tlog=str(tlog) if tlog.exists() else None)
    summary.update(status=status, interrupted=interrupted,
                   path=None if args.mission else (args.path or DEFAULT_PATH),
                   mission=str(mission_file), controller_name=args.controller, seed=seed,
                   mode="realtime" if realtime is not None else "lockstep", log_dir=str(log_dir))
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    if code:
        print(f"tailsitter launch: {status}", file=sys.stderr)
    return code
