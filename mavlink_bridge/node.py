"""The controller companion process (``tailsitter controller``): the loop a ground station talks to.

One process, one thread, one ``select`` loop over the HIL link (from the plant) and the ground
links. The HIL link is served first and at once (one HIL_ACTUATOR_CONTROLS per state,
``mavlink_bridge.hil``); ground-station messages are dispatched to their microservice (command,
mission, parameter, FTP); the services that pace themselves by the wall clock (heartbeat, telemetry,
mission timeouts) run from a 100 Hz tick. System 1, component 1.

What is flown, and when, is the navigator's (``mavlink_bridge.navigator``): this node is its port,
turning what it says into MAVLink (STATUSTEXT, MISSION_CURRENT, MISSION_ITEM_REACHED) and its
heading rebranch into the HIL decoder's. The flight log is injected (``FlightLogSink``; the
application passes ``tailsitter.flightlog.FlightLog``).
"""

from __future__ import annotations

import gc
import json
import logging
import select
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from tailsitter_sitl.mavlink_bridge import params as P
from tailsitter_sitl.mavlink_bridge import wire
from tailsitter_sitl.mavlink_bridge.command import CommandService
from tailsitter_sitl.mavlink_bridge.component_info import ComponentInfoService
from tailsitter_sitl.mavlink_bridge.frames import HIL_TYPES, FrameReader
from tailsitter_sitl.mavlink_bridge.ftp import FtpService
from tailsitter_sitl.mavlink_bridge.heartbeat import HeartbeatService
from tailsitter_sitl.mavlink_bridge.hil import HilService, is_plant
from tailsitter_sitl.mavlink_bridge.link import Link
from tailsitter_sitl.mavlink_bridge.mission import DEFAULT_RETRIES, DEFAULT_TIMEOUT, MissionService
from tailsitter_sitl.mavlink_bridge.navigator import FlightLogSink, Navigator
from tailsitter_sitl.mavlink_bridge.parameter import ParameterService
from tailsitter_sitl.mavlink_bridge.signing import SigningService
from tailsitter_sitl.mavlink_bridge.statustext import chunks
from tailsitter_sitl.mavlink_bridge.telemetry import TelemetryService
from tailsitter_sitl.vehicle.airframe import Airframe
from tailsitter_sitl.vehicle.conventions import DEFAULT_CONTROL_RATE
from tailsitter_sitl.vehicle.geodesy import Home

SYSID = 1
COMPID = 1
DEFAULT_HIL_URL = "udpin:127.0.0.1:4560"
DEFAULT_GCS_URLS = ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540")
TICK = 0.01  # s of wall time between service ticks
TICK_GRACE = 0.005  # s a due tick may wait for the plant's next state, to run right after its answer
logger = logging.getLogger("tailsitter controller")
LOG_SEVERITY = {  # MAV_SEVERITY -> the logging level of the line the controller writes on stderr
    mavlink.MAV_SEVERITY_EMERGENCY: logging.CRITICAL, mavlink.MAV_SEVERITY_ALERT: logging.CRITICAL,
    mavlink.MAV_SEVERITY_CRITICAL: logging.CRITICAL, mavlink.MAV_SEVERITY_ERROR: logging.ERROR,
    mavlink.MAV_SEVERITY_WARNING: logging.WARNING, mavlink.MAV_SEVERITY_NOTICE: logging.INFO,
    mavlink.MAV_SEVERITY_INFO: logging.INFO, mavlink.MAV_SEVERITY_DEBUG: logging.DEBUG,
}
# MAV_SEVERITY 0..7 -> foxglove.Log level FATAL (5) .. DEBUG (1)
LOG_LEVEL = {mavlink.MAV_SEVERITY_EMERGENCY: 5, mavlink.MAV_SEVERITY_ALERT: 5,
             mavlink.MAV_SEVERITY_CRITICAL: 5, mavlink.MAV_SEVERITY_ERROR: 4, mavlink.MAV_SEVERITY_WARNING: 3,
             mavlink.MAV_SEVERITY_NOTICE: 2, mavlink.MAV_SEVERITY_INFO: 2}


@dataclass
class AutopilotConfig:
    airframe: Airframe
    controller: str = "open-loop"
    path: str | None = None  # fly this analytic path instead of the mission's reference
    control_rate: float = DEFAULT_CONTROL_RATE
    home: Home = field(default_factory=Home)
    hil_url: str = DEFAULT_HIL_URL
    hil_peer: tuple[str, int] | None = None  # the plant's address, pinned (None: the first plant locks)
    gcs_urls: tuple[str, ...] = DEFAULT_GCS_URLS
    realtime: bool = False
    duration: float | None = None  # flight length (s); default: the reference's
    mission_timeout: float = DEFAULT_TIMEOUT
    mission_retries: int = DEFAULT_RETRIES
    tlog: Path | None = None  # MAVLink telemetry log of the ground-station link
    signing_key: bytes | None = None  # MAVLink 2 signing of the ground-station links (None: off)


class Autopilot:
    def __init__(self, cfg: AutopilotConfig, log: FlightLogSink | None = None) -> None:
        self.cfg = cfg
        self.home = cfg.home
        self.controller_airframe = cfg.airframe
        self.realtime = cfg.realtime
        self.hil_link = Link(cfg.hil_url, SYSID, COMPID, accept=is_plant,  # locked onto one plant
                             frames=FrameReader(HIL_TYPES), peer=cfg.hil_peer)
        self.gcs_links = [Link(u, SYSID, COMPID, sign=cfg.signing_key) for u in cfg.gcs_urls]
        self.mav = self.hil_link.mav  # encoder only: each link packs with its own sequence
        self.wall0 = time.monotonic()
        self.stats: dict[str, Any] = {"statustext": 0, "ignored": 0}
        self._text_id = 0  # id of the last chunked STATUSTEXT
        self.stop_requested = False
        self.log = log
        self.hil = HilService(self)
        self.heartbeat = HeartbeatService(self)
        self.telemetry = TelemetryService(self)
        self.mission = MissionService(self, cfg.mission_timeout, cfg.mission_retries)
        self.commands = CommandService(self)
        self.signing = SigningService(self)
        self.params = ParameterService(self, P.param_table(cfg.airframe, cfg.control_rate, cfg.controller,
                                                           cfg.path, cfg.duration))
        self.component_info = ComponentInfoService(self, [self.params.params[n] for n in self.params.order])
        self.ftp = FtpService(self, self.component_info.files)
        self.navigator = Navigator(cfg.airframe, cfg.control_rate, cfg.home, self.mission, self.params,
                                   self, log)
        self.navigator.realtime = cfg.realtime
        if cfg.tlog is not None and self.gcs_links:
            self.gcs_links[0].open_tlog(cfg.tlog)

    # -- what the services ask ------------------------------------------------------------------
    def param_changed(self, name: str) -> None:
        self.navigator.params_changed()
        if name.startswith("SR_"):
            self.telemetry.rate_param_changed(name)

    def setpoint(self) -> dict | None:
        sigma = self.navigator.setpoint()
        return None if sigma is None else wire.reference_to_ned(sigma)

    def boot_ms(self, now: float) -> int:
        return int((now - self.wall0) * 1000) & 0xFFFFFFFF

    def sim_usec(self) -> int:
        return self.hil.last_usec or 0

    def bad_packets(self) -> int:
        """Datagrams dropped: malformed, badly signed, or from an address not the link's peer."""
        return sum(link.bad_packets + link.foreign for link in [self.hil_link, *self.gcs_links])

    # -- the navigator's port ---------------------------------------------------------------------
    def mission_current(self, seq: int, total: int, state: int, mode: int) -> None:
        self.broadcast(self.mav.mission_current_encode(seq, total, state, mode))

    def item_reached(self, seq: int) -> None:
        self.broadcast(self.mav.mission_item_reached_encode(seq))

    def rebranch(self, target_psi: float) -> float:
        return self.hil.rebranch(target_psi)

    def statustext(self, severity: int, text: str) -> None:
        self.stats["statustext"] += 1
        logger.log(LOG_SEVERITY.get(severity, logging.INFO), text)
        self._text_id = self._text_id % 0xFFFF + 1
        for data, msg_id, seq in chunks(text, self._text_id):  # long texts in MAVLink 2 chunks
            self.broadcast(self.mav.statustext_encode(severity, data, msg_id, seq))
        if self.log is not None:
            self.log.event(self._flight_t(), text, LOG_LEVEL.get(severity, 1), "tailsitter controller")

    def _flight_t(self) -> float:
        f = self.navigator.flight
        return f.t if f else 0.0

    # -- i/o --------------------------------------------------------------------------------------
    def broadcast(self, msg) -> None:
        for link in self.gcs_links:
            link.send(msg)

    def dispatch(self, link: Link, msg, now: float) -> None:
        target = getattr(msg, "target_system", 0)
        if target not in (0, SYSID):
            self.stats["ignored"] += 1
            return
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if getattr(msg, "target_component", 0) in (0, COMPID):
                self.commands.handle(link, msg, now)
        elif kind.startswith("MISSION_"):
            self.mission.handle(link, msg, now)
        elif kind.startswith("PARAM_"):
            self.params.handle(link, msg, now)
        elif kind == "SETUP_SIGNING" and getattr(msg, "target_component", 0) in (0, COMPID):
            self.signing.handle(link, msg, now)
        elif kind == "FILE_TRANSFER_PROTOCOL" and msg.target_component in (0, COMPID):
            self.ftp.handle(link, msg, now)

    def _serve_gcs(self, link: Link, now: float) -> None:
        for msg in link.recv():
            try:
                self.dispatch(link, msg, now)
            except Exception as exc:  # noqa: BLE001 - bad input must not stop the autopilot
                self.stats["handler_errors"] = self.stats.get("handler_errors", 0) + 1
                self.statustext(mavlink.MAV_SEVERITY_ERROR,
                                f"{msg.get_type()} ignored: {type(exc).__name__}: {exc}"[:200])

    def plant_caught_up(self, now: float) -> None:
        """Serve all that is queued on the HIL port now (a decision about the plant, e.g. arming, is
        taken on everything it sent: its HEARTBEAT may wait behind resent states in lockstep)."""
        self._serve_hil(now, drain=True)

    def _serve_hil(self, now: float, drain: bool = False) -> None:
        # lockstep: one datagram per wake-up (the loop's next select comes back at once for another);
        # real time: all that is queued, so that only the newest state is flown
        msgs = self.hil_link.recv(None if self.realtime or drain else 1)
        if self.realtime and len(msgs) > 1:  # behind a real-time plant: only its newest state is flown
            msgs = self.hil.newest(msgs)
        for msg in msgs:
            kind = msg.get_type()
            try:
                if kind == "HIL_STATE_QUATERNION":
                    self.hil.handle(msg, now)
                elif kind == "HEARTBEAT":
                    self.hil.heartbeat(msg)
            except Exception as exc:  # noqa: BLE001 - a bad state must not stop the autopilot
                self._service_error("HilService", exc)

    def tick(self, now: float) -> None:
        for service in (self.heartbeat, self.telemetry, self.mission, self.hil):
            try:
                service.tick(now)
            except Exception as exc:  # noqa: BLE001 - a service's fault must not stop the autopilot
                self._service_error(type(service).__name__, exc)

    def _service_error(self, where: str, exc: Exception) -> None:
        """Count and report a fault of a service (once per kind: it would repeat every tick)."""
        key = f"{where}: {type(exc).__name__}"
        errors = self.stats.setdefault("service_errors", {})
        errors[key] = errors.get(key, 0) + 1
        if errors[key] == 1:
            self.statustext(mavlink.MAV_SEVERITY_ERROR, f"{key}: {exc}")

    def run(self) -> None:
        # Everything loaded so far (numba, scipy, the reference) is permanent: the cyclic GC's full
        # collections then walk only what the flight allocates, not the whole heap (a stall of tens
        # of ms in the middle of a lockstep step otherwise).
        gc.collect()
        gc.freeze()
        start_log = getattr(self.log, "start", None)  # (tailsitter.flightlog.FlightLog.start)
        if callable(start_log):  # its writer process forks only while this process has one thread:
            start_log()  # now, before the check worker's result reader thread starts
        self.mission.start_worker()  # forked now, before any flight (mavlink_bridge.check_worker)
        hil_sock = self.hil_link.sock
        socks = [hil_sock] + [link.sock for link in self.gcs_links]
        by_fd = {link.sock.fileno(): link for link in self.gcs_links}
        next_tick = time.monotonic() - TICK_GRACE
        while not self.stop_requested:
            now = time.monotonic()
            ready, _, _ = select.select(socks, [], [], max(0.0, next_tick + TICK_GRACE - now))
            now = time.monotonic()
            served_plant = False
            for sock in ready:  # the plant's state first (select keeps the order of socks)
                if sock is hil_sock:
                    self._serve_hil(now)
                    served_plant = True
                else:
                    self._serve_gcs(by_fd[sock.fileno()], now)
            # The services' tick right after an answer to the plant, in the time before its next
            # state, never while one waits: a due tick waits up to TICK_GRACE for the next state.
            if now >= next_tick and (served_plant or now >= next_tick + TICK_GRACE):
                now = time.monotonic()
                self.tick(now)
                next_tick = now + TICK

    def summary(self) -> dict:
        nav = self.navigator
        f = nav.flight
        return {
            "hil": self.hil.stats.as_dict(),
            "hil_bad_packets": self.hil_link.bad_packets,
            "hil_foreign": self.hil_link.foreign,
            "gcs_bad_packets": sum(link.bad_packets for link in self.gcs_links),
            "gcs_foreign": sum(link.foreign for link in self.gcs_links),
            "gcs_signing_rejects": sum(link.signing_rejects for link in self.gcs_links),
            "mission": dict(self.mission.stats, items=len(self.mission.items)),
            "check_worker": self.mission.worker_stats(),
            "controller": nav.controller_name,
            "released": f is not None,
            "flight_t": f.t if f else None,
            "release_usec": f.release_usec if f else None,  # the state the flight's t = 0 is
            "complete": bool(f and f.complete),
            "phase": f.phase if f else None,
            "switches": f.switches if f else [],
            "controller_params": nav.controller_params,
            "params": {n: self.params.get(n) for n in self.params.order},
            "controller_errors": nav.controller_errors,
            "ftp": dict(self.ftp.stats),
            **self.stats,
        }

    def close(self) -> None:
        if self.log is not None:
            self.log.event(self._flight_t(), "controller stopped")
            self.log.close()
        self.mission.close()
        for link in [self.hil_link] + self.gcs_links:
            link.close()


def run_autopilot(ap: Autopilot, stats_path: Path | None = None) -> int:
    def request_stop(signum: int, frame: object) -> None:
        # Only a flag: the loop stops between two messages, never inside a log write (an
        # exception raised there would leave half an MCAP record before the footer).
        ap.stop_requested = True

    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGINT, request_stop)
    try:
        ap.run()
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        summary = ap.summary()
        if stats_path is not None:
            stats_path.write_text(json.dumps(summary))
        ap.close()
    return 0
