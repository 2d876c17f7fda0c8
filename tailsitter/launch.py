"""``tailsitter sitl``, ``tailsitter controller`` and ``tailsitter launch`` (see tailsitter/cliutil.py).

Cheap to import (``tailsitter --help`` imports it to register the subcommands): the compiled laws,
the flat maps, the missions' references and the plant are imported inside the command functions.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from tailsitter_sitl.cliutil import UsageError, integer, positive, positive_int, seed_arg, wire_rate
from tailsitter_sitl.controller.catalog import CONTROLLER_NAMES, allocation_error
from tailsitter_sitl.foxglove_live import DEFAULT_HOST, DEFAULT_PORT, address_arg, address_text
from tailsitter_sitl.mavlink_bridge.link import LinkError, parse_url
from tailsitter_sitl.missions.catalog import DEFAULT_PATH, PATH_NAMES
from tailsitter_sitl.supervisor import ChildDied, Supervisor, free_udp_ports
from tailsitter_sitl.vehicle.airframe import Airframe, load_airframe
from tailsitter_sitl.vehicle.conventions import (
    DEFAULT_CONTROL_RATE,
    DEFAULT_PHYSICS_RATE,
    STATE_NAMES,
    period_usec,
)
from tailsitter_sitl.vehicle.geodesy import Home

if TYPE_CHECKING:
    from tailsitter_sitl.boot import BootAnnouncer
    from tailsitter_sitl.controller.base import Reference
    from tailsitter_sitl.mavlink_bridge.gcs import GroundStation
    from tailsitter_sitl.mavlink_bridge.node import Autopilot
    from tailsitter_sitl.missions.items import MissionItem
    from tailsitter_sitl.missions.plan_io import Mission

DEFAULT_HIL = "127.0.0.1:4560"
BOOT_LINE = "tailsitter controller: booting"  # its first stderr line, once it holds the HIL port
# ``tailsitter launch`` without --controller: the first of these table III allows on the path (RIM,
# the cheaper inverse; the Psi family where it is not singular, else Theta; CSFL flies every path).
DEFAULT_CONTROLLERS = ("psi-dfl-rim", "theta-dfl-rim", "csfl")
logger = logging.getLogger("tailsitter launch")
DEFAULT_GCS = "udpout:127.0.0.1:14550"
DEFAULT_API = "udpout:127.0.0.1:14540"
# The spawn state of a bare ``tailsitter sitl``: the start of the default path (ascending turn),
# Xi[sigma_d(0)] for ux5, so that it matches ``tailsitter controller --path ascending-turn``:
# (x, y, z) = (0, -50, 0) m, (psi, phi, theta) = (0, -0.4202, -0.1970) rad, v = (5 pi, 0, 0) m/s,
# omega = (0.05615, -0.1971, 0.2813) rad/s (paper frame, docs/conventions.md).
DEFAULT_SPAWN = (0.0, -50.0, 0.0, 0.0, -0.42022560763967776, -0.19701827622915538,
                 15.707963267948966, 0.0, 0.0, 0.056145175932344867, -0.19712549783439604,
                 0.28127766963130602)


def home_arg(text: str) -> Home:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"home must be LAT,LON,ALT (deg, deg, m), got {text!r}") from None
    if not (-90 < lat < 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise argparse.ArgumentTypeError(f"home {text!r} is out of range")
    return Home(lat, lon, alt)


def spawn_arg(text: str) -> tuple[float, ...]:
    """``X,Y,Z,PSI,PHI,THETA[,VX,VY,VZ[,WX,WY,WZ]]`` (paper frame: ENU m, rad, m/s, rad/s): the 12
    states, those left out 0."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in (6, 9, 12) or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(
            "spawn must be 6, 9 or 12 finite numbers X,Y,Z,PSI,PHI,THETA[,VX,VY,VZ[,WX,WY,WZ]], "
            f"got {text!r}")
    return tuple(values + [0.0] * (len(STATE_NAMES) - len(values)))


def spawn_text(xi) -> str:
    """The ``--spawn`` value of a state (12 values, written exactly: repr round-trips)."""
    return ",".join(repr(float(v)) for v in xi)


def spawn_option(xi) -> str:
    """``--spawn=VALUES`` (one word: a first value like ``-2e-15`` is not taken for an option)."""
    return f"--spawn={spawn_text(xi)}"


def reference_spawn(reference: Reference, airframe: Airframe) -> tuple[float, ...]:
    """Where the launcher holds the vehicle for a reference: its start Xi[sigma_d(0)], no bias (the
    plant adds the eq (28) bias of its seed)."""
    from tailsitter_sitl.simulate import initial_state

    return tuple(float(v) for v in initial_state(reference, airframe, None))


VTOL_CONTROLLER = "theta-dfl-rim"  # the default for a VTOL mission: the Psi-inverse is singular in hover


def default_controller(path: str | None) -> str:
    """The controller ``launch`` flies when none is given: the first of DEFAULT_CONTROLLERS table III
    allows on ``path`` (csfl, allowed everywhere, for a mission whose path is not known)."""
    if path is None or path not in PATH_NAMES:
        return "csfl"
    return next(c for c in DEFAULT_CONTROLLERS if allocation_error(c, path) is None)


def check_hil_port(port: int) -> None:
    """``UsageError`` "HIL port N is in use: ..." if a controller (or anything) holds it now."""
    from tailsitter_sitl.boot import HilPortInUse, bind_hil

    try:
        sock = bind_hil(f"udpin:127.0.0.1:{port}")
    except HilPortInUse as exc:
        raise UsageError(str(exc)) from None
    except LinkError:
        return  # not "in use": the controller reports it
    if sock is not None:
        sock.close()


def url_arg(text: str) -> str:
    try:
        parse_url(text)
    except LinkError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def peer_arg(text: str) -> tuple[str, int]:
    """``--hil-peer HOST:PORT`` (argparse type): the plant's address, checked as a URL's host and port."""
    if text.count(":") != 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected HOST:PORT, the plant's address "
                                         "(e.g. 127.0.0.1:4561)")
    try:
        ep = parse_url(f"udpout:{text}")
    except LinkError as exc:  # "endpoint 'udpout:...': why": said of what was given
        raise argparse.ArgumentTypeError(f"{text!r}: {str(exc).split(': ', 1)[-1]}") from None
    return ep.host, ep.port


def port_arg(text: str) -> int:
    """``--source-port PORT`` (argparse type): 0..65535 (0: the system picks)."""
    port = integer("--source-port", 0)(text)
    if port > 65535:
        raise argparse.ArgumentTypeError(f"--source-port must be a UDP port 0..65535, got {text!r}")
    return port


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
    p.add_argument("--rate", type=wire_rate, default=DEFAULT_CONTROL_RATE,
                   help=f"control rate in Hz (default {DEFAULT_CONTROL_RATE:g})")
    p.add_argument("--home", type=home_arg, default=None,
                   help="home LAT,LON,ALT (default: " + ("the mission file's, else " if reference else "")
                   + "PX4's Zurich)")


def _noise(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--seed", type=seed_arg, default=0, help="seed of the eq (28) uncertainties (default 0)")
    g.add_argument("--no-noise", action="store_true", help="no initial bias, no input perturbation")


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("sitl", help="the plant process: HIL_STATE_QUATERNION out, actuators in")
    _common(s, reference=False)
    _noise(s)
    s.add_argument("--spawn", type=spawn_arg, default=DEFAULT_SPAWN, metavar="X,Y,Z,PSI,PHI,THETA[,VX,VY,VZ]",
                   help="the launcher's state (paper frame: ENU m, rad, m/s; optionally ,WX,WY,WZ in rad/s; "
                   "left-out values 0; write --spawn=-1,... for a negative X); the eq (28) bias of --seed is "
                   "added (default: the start of the "
                   f"ascending-turn path, {', '.join(f'{v:.4g}' for v in DEFAULT_SPAWN)})")
    s.add_argument("--url", type=url_arg, default=f"udpout:{DEFAULT_HIL}",
                   help=f"where the controller listens (default udpout:{DEFAULT_HIL})")
    s.add_argument("--source-port", type=port_arg, default=0, metavar="PORT",
                   help="send the states from this UDP port (launch gives one and pins its controller "
                   "to it with --hil-peer; default: one the system picks)")
    s.add_argument("--physics-rate", type=positive("physics rate"), default=DEFAULT_PHYSICS_RATE)
    s.add_argument("--realtime", type=speed_arg, nargs="?", const=1.0, default=None, metavar="SPEED",
                   help="pace by the wall clock (optionally SPEED times real time); default lockstep")
    s.add_argument("--resend-timeout", type=positive("resend timeout"), default=0.05,
                   help="lockstep: resend a state unanswered after this many s (default 0.05)")
    s.add_argument("--steps", type=integer("--steps", 0), default=None,
                   help="stop after this many released steps")
    s.add_argument("--log", type=Path, default=None, help="write the flight log (.npz) here at exit")
    s.add_argument("--mcap", type=Path, default=None, metavar="FILE.mcap",
                   help="also write the true state and the input as an MCAP log as it flies (kept by "
                   "a kill -9 up to its last 0.5 s; docs/logs.md)")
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
    c.add_argument("--hil-peer", type=peer_arg, default=None, metavar="HOST:PORT",
                   help="take HIL datagrams from this address only, from the start (launch gives its "
                   "plant's; default: the first plant to send locks the link, docs/hardening.md)")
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
    c.add_argument("--foxglove", type=address_arg, default=None, metavar="[HOST:]PORT",
                   help="serve the --log channels live over the Foxglove WebSocket protocol (docs/logs.md)")
    _signing(c)
    c.set_defaults(func=cmd_controller)

    la = sub.add_parser("launch", help="start plant and controller, fly a mission, stop both, summarise")
    _common(la)
    _noise(la)
    la.add_argument("--controller", default=None, choices=CONTROLLER_NAMES, metavar="NAME",
                    help=f"controller: {', '.join(CONTROLLER_NAMES)} (default: the first of "
                    f"{', '.join(DEFAULT_CONTROLLERS)} that table III allows on the path; csfl for a "
                    "mission of no known path)")
    la.add_argument("--duration", type=positive("duration"), default=None,
                    help="flight length in s (default: the reference's)")
    la.add_argument("--interactive", action="store_true",
                    help="real time; wait for a ground station to upload, arm and start; run until Ctrl-C")
    la.add_argument("--realtime", type=speed_arg, nargs="?", const=1.0, default=None, metavar="SPEED",
                    help="real time (optionally SPEED times) instead of lockstep")
    la.add_argument("--hil-port", type=int, default=4560, help="HIL UDP port on 127.0.0.1 (default 4560)")
    la.add_argument("--gcs-url", type=url_arg, default=DEFAULT_GCS)
    la.add_argument("--api-url", type=url_arg, default=DEFAULT_API)
    la.add_argument("--waypoints", type=positive_int("--waypoints"), default=5,
                    help="waypoints of the default mission (default 5)")
    la.add_argument("--log-dir", type=Path, default=None, help="folder for logs (default runs/launch-TIME)")
    la.add_argument("--log", type=Path, default=None, metavar="FILE.mcap",
                    help="the flight's MCAP log (default LOG_DIR/flight.mcap); the ground-station link's "
                    "telemetry log goes beside it as FILE.tlog")
    la.add_argument("--timeout", type=positive("timeout"), default=None,
                    help="scripted flight: give up after this many s of wall time from the controller's "
                    "ready heartbeat (default max(60, 20 x duration); the start itself waits as long as "
                    "the controller lives and says it is booting)")
    live = la.add_mutually_exclusive_group()
    live.add_argument("--foxglove", type=address_arg, nargs="?", const=(DEFAULT_HOST, DEFAULT_PORT),
                      default=None, metavar="[HOST:]PORT",
                      help="watch the flight live in Foxglove: serve the log's channels over the Foxglove "
                      f"WebSocket protocol (default {DEFAULT_HOST}:{DEFAULT_PORT}; on by default with "
                      "--interactive)")
    live.add_argument("--no-foxglove", action="store_true", help="--interactive without the live view")
    la.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    _signing(la)
    la.set_defaults(func=cmd_launch)


def _signing(p: argparse.ArgumentParser) -> None:
    p.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing on the ground-station links with the key in FILE (a passphrase, "
                   "as MAVProxy's 'signing key', or 64 hex digits); default off (docs/hardening.md)")


def signing_key(args: argparse.Namespace) -> bytes | None:
    """The key of --signing-key (None: signing off); a usage error when the file is bad."""
    if getattr(args, "signing_key", None) is None:
        return None
    from tailsitter_sitl.mavlink_bridge.link import read_key_file

    try:
        return read_key_file(args.signing_key)
    except LinkError as exc:
        raise UsageError(f"--signing-key: {exc}") from None


# -- sitl --------------------------------------------------------------------------------------------
def cmd_sitl(args: argparse.Namespace) -> int:
    from tailsitter_sitl.flightlog import Vehicle
    from tailsitter_sitl.plant_process import PlantProcess, run_plant

    af = load_airframe(args.airframe)
    seed = None if args.no_noise else args.seed
    _check_rate(args.rate)
    if args.mcap is not None and not args.mcap.parent.is_dir():
        raise UsageError(f"--mcap {args.mcap}: folder {args.mcap.parent} does not exist")
    spool = args.log.parent if args.log is not None and args.log.parent.is_dir() else None
    try:
        proc = PlantProcess(af, args.spawn, args.url, args.rate, args.physics_rate, seed, args.home or Home(),
                            args.realtime, args.resend_timeout, args.steps, spool_dir=spool,
                            source_port=args.source_port)
    except (ValueError, LinkError) as exc:
        raise UsageError(str(exc)) from None
    if args.mcap is not None:
        proc.log.mirror(args.mcap, {"process": "tailsitter sitl", "seed": str(seed)},
                        Vehicle.of(af, args.home or Home(), lean=True))
    return run_plant(proc, args.log, args.json)


def _check_rate(rate: float) -> None:  # --rate is checked by its type (wire_rate); kept for callers
    try:
        period_usec(rate)
    except ValueError:
        raise UsageError(f"--rate {rate:g}: the control period must be a whole number of µs") from None


# -- controller ----------------------------------------------------------------------------------
def cmd_controller(args: argparse.Namespace) -> int:
    # Its first act, before the compiled laws are imported: hold the HIL port (a port in use is
    # refused now) and send BOOT heartbeats while importing (tailsitter/boot.py, docs/launcher.md).
    from tailsitter_sitl.boot import BootAnnouncer, HilPortInUse, port_in_use_message

    if args.foxglove is not None and args.log is None:
        raise UsageError("--foxglove serves the --log channels: give --log FILE.mcap too")
    try:
        boot = BootAnnouncer(args.hil_url, (args.gcs_url, args.api_url), sign=signing_key(args)).start()
    except LinkError as exc:
        raise UsageError(str(exc)) from None
    try:
        ap = _autopilot(args, boot)
    except LinkError as exc:
        if "in use" in str(exc) and not isinstance(exc, HilPortInUse):  # lost the port in the hand-over
            exc = HilPortInUse(port_in_use_message(parse_url(args.hil_url).port, str(exc)))
        raise UsageError(str(exc)) from None
    finally:
        boot.stop()  # the node's loop sends STANDBY next
    if args.foxglove is not None and ap.log is not None:
        ap.log.start()  # type: ignore[attr-defined]  # (tailsitter.flightlog.FlightLog) the writer process and its live view now, before any ground station connects
    from tailsitter_sitl.mavlink_bridge.node import run_autopilot

    return run_autopilot(ap, args.stats)


def _autopilot(args: argparse.Namespace, boot: BootAnnouncer) -> Autopilot:
    """Import the node and the compiled laws (while ``boot`` announces), then build the Autopilot on
    the HIL port ``boot`` held."""
    for opt, path in (("--log", args.log), ("--tlog", args.tlog)):
        if path is not None and not path.parent.is_dir():
            raise UsageError(f"{opt} {path}: folder {path.parent} does not exist")
    _check_rate(args.rate)
    from tailsitter_sitl.flightlog import FlightLog, Vehicle
    from tailsitter_sitl.mavlink_bridge.node import Autopilot, AutopilotConfig

    cfg = AutopilotConfig(
        airframe=load_airframe(args.airframe), controller=args.controller, path=args.path,
        control_rate=args.rate, home=args.home or Home(), hil_url=args.hil_url, hil_peer=args.hil_peer,
        gcs_urls=(args.gcs_url, args.api_url), realtime=args.realtime, duration=args.duration,
        mission_timeout=args.mission_timeout, tlog=args.tlog, signing_key=signing_key(args),
    )
    log = None
    if args.log is not None:
        log = FlightLog(args.log, metadata={"process": "tailsitter controller", "controller": cfg.controller,
                                            "path": cfg.path or ""},
                        vehicle=Vehicle.of(cfg.airframe, cfg.home), live=args.foxglove)
    boot.release_hil()
    try:
        return Autopilot(cfg, log)
    except LinkError:
        if log is not None:  # no flight: no log left behind
            log.close()
            args.log.unlink(missing_ok=True)
        raise


# -- launch ----------------------------------------------------------------------------------------
def _mission(args: argparse.Namespace) -> Mission | None:
    """The --mission file read (missions.plan_io), with --home (if given) as its home."""
    if getattr(args, "mission", None) is None:
        return None
    from tailsitter_sitl.missions.missionfile import read_mission_file
    from tailsitter_sitl.missions.plan_io import MissionFileError

    try:
        m = read_mission_file(args.mission, args.home)
    except MissionFileError as exc:
        raise UsageError(f"--mission: {exc}") from None
    if args.home is not None:
        m.home = args.home
    return m


def _reference(args: argparse.Namespace, airframe: Airframe, mission: Mission | None) -> Reference:
    if mission is not None:
        from tailsitter_sitl.missions.items import MissionError
        from tailsitter_sitl.missions.reference import build_reference

        try:
            return build_reference(mission.items, mission.home, airframe)
        except MissionError as exc:
            raise UsageError(f"--mission {args.mission}: {exc}") from None
    from tailsitter_sitl.missions.paths import get_path

    return get_path(args.path or DEFAULT_PATH)


def summarize(log: Path, reference: Reference, airframe: Airframe, rate: float, duration: float | None,
              controller_stats: dict | None) -> dict:
    import numpy as np

    from tailsitter_sitl.controller.flat import flat_state
    from tailsitter_sitl.simulate import tracking_mse

    data = np.load(log)
    plant = json.loads(str(data["summary"]))
    t, xi = data["t"], data["xi"]
    n = len(t) if duration is None else min(len(t), int(round(duration * rate)))
    out: dict = {"steps": int(n), "plant": plant, "controller": controller_stats, "log": str(log)}
    if hasattr(reference, "land_point"):  # a VTOL mission: scored to its touch-down, as regress does
        out["scored_to_s"] = float(reference.t_end)  # type: ignore[attr-defined]
        n = min(n, int(round(out["scored_to_s"] * rate)))  # (then the ground holds it, not the law)
    if n:
        xi_d = np.array([flat_state(reference.sigma(float(tk)), airframe) for tk in t[:n]])
        out["mse"] = tracking_mse(xi[:n].copy(), xi_d)
    return out


def _print_summary(s: dict) -> None:
    pl = s["plant"]
    print(f"flight: {s['steps']} control steps, {s.get('status', 'ok')}")
    if "mse" in s:
        to = f"  (to the touch-down at t = {s['scored_to_s']:.3f} s)" if "scored_to_s" in s else ""
        print("MSE  " + "  ".join(f"{k}={v:.4g}" for k, v in s["mse"].items()) + to)
    if pl.get("steps_per_s"):
        print(f"loop: {pl['steps_per_s']:.0f} steps/s ({pl['realtime_factor']:.1f}x real time), "
              f"HIL round trip median {pl['rtt_median_us']:.0f} µs, p99 {pl['rtt_p99_us']:.0f} µs")
    c = (s.get("controller") or {}).get("hil", {})
    print(f"link: resent {pl['resent']}, late answers {pl['late']}, steps past their tick {pl['missed']} "
          f"({pl.get('missed_in_flight', 0)} in flight), "
          f"duplicate answers {pl['duplicates']}, "
          f"duplicate states re-answered {c.get('duplicates', 0)}, stale states {c.get('stale', 0)}, "
          f"malformed {pl['bad_packets']}")
    print(f"log: {s['log']} (MCAP), {s.get('tlog')} (tlog), plant {s.get('plant_log')}")


@dataclass
class LaunchPlan:
    """What one ``tailsitter launch`` flies, and where its files go."""

    airframe: Airframe
    seed: int | None
    home: Home
    reference: Reference
    duration: float
    realtime: float | None
    log_dir: Path
    mission_file: Path
    items: list[MissionItem]
    flight_log: Path

    @property
    def tlog(self) -> Path:
        return self.flight_log.with_suffix(".tlog")

    @property
    def plant_log(self) -> Path:
        return self.log_dir / "plant.npz"

    @property
    def plant_mcap(self) -> Path:
        return self.log_dir / "plant.mcap"


def _prepare(args: argparse.Namespace) -> LaunchPlan:
    """Check the options, build the reference and write the default mission (usage errors first)."""
    from tailsitter_sitl.missions.missionfile import path_items
    from tailsitter_sitl.missions.plan_io import Mission, write_plan, write_waypoints

    af = load_airframe(args.airframe)
    _check_rate(args.rate)
    if not 0 < args.hil_port < 65536:
        raise UsageError(f"--hil-port {args.hil_port} is out of range 1..65535")
    path = (args.path or DEFAULT_PATH) if args.mission is None else Path(args.mission).stem
    chosen = args.controller is None
    if chosen:
        args.controller = default_controller(path)
    if args.mission is None:
        why = allocation_error(args.controller, path)
        if why is not None:
            raise UsageError(why.split(";")[0])
    check_hil_port(args.hil_port)
    mission = _mission(args)
    if chosen and mission is not None:  # a VTOL mission hovers: the Theta-DFL (docs/vtol.md)
        from tailsitter_sitl.missions.vtol import is_vtol_mission

        args.controller = VTOL_CONTROLLER if is_vtol_mission(mission.items) else args.controller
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
    return LaunchPlan(af, None if args.no_noise else args.seed, home, ref, duration, realtime, log_dir,
                      mission_file, items, flight_log)


def _live_address(args: argparse.Namespace) -> tuple[str, int] | None:
    """Where the controller serves the live view: --foxglove, else the default with --interactive."""
    if args.foxglove is None and args.interactive and not args.no_foxglove:
        return DEFAULT_HOST, DEFAULT_PORT
    return args.foxglove


def _child_argvs(args: argparse.Namespace, plan: LaunchPlan) -> dict[str, list[str]]:
    """The controller's and the plant's command lines; the plant's launcher at the reference's start."""
    home = plan.home
    common = ["--rate", repr(args.rate), "--home", f"{home.lat!r},{home.lon!r},{home.alt!r}"]
    if args.airframe:
        common += ["--airframe", str(args.airframe)]
    hil = f"127.0.0.1:{args.hil_port}"
    # The plant sends from a port picked here and the controller takes HIL datagrams from that
    # address alone, from its first one: a stray sender with the plant's ids cannot lock the HIL
    # port before the plant does (docs/hardening.md, "Peers").
    source, = free_udp_ports(1)
    ctrl = ["controller", *common, "--controller", args.controller, "--hil-url", f"udpin:{hil}",
            "--hil-peer", f"127.0.0.1:{source}",
            "--gcs-url", args.gcs_url, "--api-url", args.api_url,
            "--stats", str(plan.log_dir / "controller.json"), "--log", str(plan.flight_log)]
    if args.interactive:  # the ground station's link (QGC's port); a scripted flight's GCS records its own
        ctrl += ["--tlog", str(plan.tlog)]
    if args.signing_key is not None:
        ctrl += ["--signing-key", str(args.signing_key)]
    live = _live_address(args)
    if live is not None:
        ctrl += ["--foxglove", address_text(live)]
    if args.mission is None:
        ctrl += ["--path", args.path or DEFAULT_PATH]
    if args.duration:
        ctrl += ["--duration", repr(args.duration)]
    if plan.realtime is not None:
        ctrl += ["--realtime"]
    plant = ["sitl", *common, "--url", f"udpout:{hil}", "--source-port", str(source),
             "--log", str(plan.plant_log), "--mcap", str(plan.plant_mcap),
             spawn_option(reference_spawn(plan.reference, plan.airframe))]
    plant += ["--no-noise"] if plan.seed is None else ["--seed", str(plan.seed)]
    if plan.realtime is not None:
        plant += ["--realtime", repr(plan.realtime)]
    elif not args.interactive:
        # A scripted lockstep flight has a known length: the plant stops by itself after the state
        # at t = duration (steps t = 0 .. duration), so nothing is flown past the mission's end
        # while the launcher notices it.
        plant += ["--steps", str(round(plan.duration * args.rate) + 1)]
    return {"controller": ctrl, "plant": plant}


def _scripted_gcs(args: argparse.Namespace, tlog: Path | None = None) -> GroundStation | None:
    """The scripted ground station, listening where the API stream goes (None: --interactive); it
    records its link, both directions, in ``tlog`` (simulated time stamps, docs/logs.md)."""
    if args.interactive:
        return None
    from tailsitter_sitl.mavlink_bridge.gcs import GroundStation

    api = parse_url(args.api_url)
    try:
        gcs = GroundStation(f"udpin:{api.host}:{api.port}", signing_key=signing_key(args))
    except OSError as exc:
        raise UsageError(f"cannot listen on the API port {api.host}:{api.port} for the scripted "
                         f"flight ({exc}); is a ground station on it? pick another --api-url") from None
    if tlog is not None:
        gcs.open_tlog(tlog)
    return gcs


def _warm() -> None:
    # The numba kernels compile here, once, not in the two processes (which would each wait for
    # the other's compile and miss the heartbeat wait): docs/performance.md.
    from tailsitter_sitl.warmup import warm

    warm(logger.info)


def _say(text: str) -> None:
    logger.info(text)


def _wait_interactive(args: argparse.Namespace, plan: LaunchPlan, sup: Supervisor,
                      argvs: dict[str, list[str]]) -> None:
    """Real time, for a ground station: the plant once the controller holds its HIL port, then
    until Ctrl-C / SIGTERM (KeyboardInterrupt) or a child dies."""
    sup.wait_line("controller", BOOT_LINE)
    sup.start("plant", argvs["plant"])
    ch = sup.children
    out = sys.stderr if args.json else sys.stdout  # with --json, stdout holds the summary only
    print(f"tailsitter launch: plant (pid {ch['plant'].pid}) and controller "
          f"(pid {ch['controller'].pid}) running in real time (x{plan.realtime:g}); "
          f"ground stations: {args.gcs_url} (QGroundControl), {args.api_url} (MAVSDK). "
          "Ctrl-C to stop.", file=out, flush=True)
    live = _live_address(args)
    if live is not None:
        print(f"tailsitter launch: live in Foxglove: Open connection -> Foxglove WebSocket "
              f"ws://{address_text(live)}, layout tools/foxglove/tailsitter.json (docs/logs.md)", file=out,
              flush=True)
    print(f"tailsitter launch: mission files for the ground station: {plan.mission_file}"
          + (f", {plan.log_dir / 'mission.plan'}" if args.mission is None else ""), file=out, flush=True)
    while True:
        sup.check()
        time.sleep(0.2)


class _StartPlant:
    """The start handshake's callbacks: the plant starts at the controller's first heartbeat (it
    holds the HIL port by then: no states sent to another pair's controller), a progress line while
    it boots, the start time when it is ready."""

    def __init__(self, sup: Supervisor, argv: list[str]) -> None:
        self.sup, self.argv, self.t0 = sup, argv, time.monotonic()
        self.ready_s: float | None = None

    def _plant(self) -> None:
        if "plant" not in self.sup.children:
            self.sup.start("plant", self.argv)

    def boot(self, hb: object) -> None:
        self._plant()
        _say(f"controller (pid {self.sup.children['controller'].pid}) is booting (MAV_STATE_BOOT, "
             f"{time.monotonic() - self.t0:.1f} s after its start): loading the compiled laws; waiting")

    def ready(self, hb: object) -> None:
        self._plant()
        self.ready_s = time.monotonic() - self.t0
        _say(f"controller ready ({self.ready_s:.1f} s after its start)")


def _fly_scripted(args: argparse.Namespace, plan: LaunchPlan, sup: Supervisor, gcs: GroundStation,
                  argvs: dict[str, list[str]]) -> None:
    """The start handshake (the plant starts at the controller's first heartbeat), then upload,
    arm, start, wait for the mission's end (mavlink_bridge.gcs.fly_mission)."""
    from tailsitter_sitl.mavlink_bridge.gcs import GcsError

    wall_limit = args.timeout or max(60.0, 20.0 * plan.duration)
    start = _StartPlant(sup, argvs["plant"])

    def alive() -> None:
        sup.check()
        if start.ready_s is not None and time.monotonic() > start.t0 + start.ready_s + wall_limit:
            raise GcsError(f"the mission did not finish within {wall_limit:g} s")

    gcs.alive = alive
    gcs.fly_mission(plan.items, wall_limit, on_boot=start.boot, on_ready=start.ready)
    if "--steps" in argvs["plant"]:  # COMPLETE (the last item reached by position) may come before
        try:  # the reference's end: the lockstep plant flies its --steps, then exits
            sup.children["plant"].wait(wall_limit)
        except subprocess.TimeoutExpired:
            pass


def _run(args: argparse.Namespace, plan: LaunchPlan, gcs: GroundStation | None,
         argvs: dict[str, list[str]]) -> tuple[Supervisor, str, int, bool]:
    """Start both children, fly (or wait for Ctrl-C), stop both: (children, status, code, interrupted)."""
    from tailsitter_sitl.mavlink_bridge.gcs import GcsError

    sup = Supervisor(plan.log_dir)
    status, code, interrupted = "ok", 0, False
    # Ctrl-C and SIGTERM stop cleanly (even when started in the background, where SIGINT is ignored).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        sup.start("controller", argvs["controller"])
        if gcs is None:
            _wait_interactive(args, plan, sup, argvs)
        else:
            _fly_scripted(args, plan, sup, gcs, argvs)
    except KeyboardInterrupt:
        interrupted = True
    except ChildDied as exc:
        status, code = str(exc), 1
    except GcsError as exc:
        status, code = f"ground station: {exc}", 1
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the cleanup short
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        sup.stop(["plant", "controller"])  # the plant first: it writes its log while the link is up
        if gcs is not None:
            gcs.close()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    failed = sup.failure(["plant", "controller"])  # a child that failed on its own says why
    if failed is not None and code == 0:
        status, code = failed, 1
    return sup, status, code, interrupted


def _summarise(args: argparse.Namespace, plan: LaunchPlan, status: str, code: int, interrupted: bool) -> int:
    """Measure the flight from the plant's log; print it (or JSON); the exit code."""
    log = plan.plant_log
    if not log.exists():
        if interrupted and code == 0:
            text = f"stopped before the plant was up; nothing flown (see {plan.log_dir})"
            print(json.dumps({"status": text, "steps": 0, "log_dir": str(plan.log_dir)}) if args.json
                  else f"tailsitter launch: {text}")
            return 0
        logger.error(f"{status}; no flight log (see {plan.log_dir})")
        return code or 1
    stats_file = plan.log_dir / "controller.json"
    ctrl_stats = json.loads(stats_file.read_text()) if stats_file.exists() else None
    flown = None if args.interactive and interrupted else plan.duration
    summary = summarize(log, plan.reference, plan.airframe, args.rate, flown, ctrl_stats)
    summary.update(log=str(plan.flight_log) if plan.flight_log.exists() else None, plant_log=str(log),
                   plant_mcap=str(plan.plant_mcap) if plan.plant_mcap.exists() else None,
                   tlog=str(plan.tlog) if plan.tlog.exists() else None)
    summary.update(status=status, interrupted=interrupted,
                   path=None if args.mission else (args.path or DEFAULT_PATH),
                   mission=str(plan.mission_file), controller_name=args.controller, seed=plan.seed,
                   mode="realtime" if plan.realtime is not None else "lockstep", log_dir=str(plan.log_dir))
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    if code:
        logger.error(status)
    return code


def cmd_launch(args: argparse.Namespace) -> int:
    plan = _prepare(args)
    gcs = _scripted_gcs(args, plan.tlog)
    try:
        _warm()
        argvs = _child_argvs(args, plan)
    except BaseException:
        if gcs is not None:
            gcs.close()
        raise
    _, status, code, interrupted = _run(args, plan, gcs, argvs)
    return _summarise(args, plan, status, code, interrupted)
