"""The controller companion process (``tailsitter controller``): the autopilot a ground station sees.

One process, one thread, one ``select`` loop over the HIL link (from the plant) and the ground
links. The HIL link is served first and at once (one HIL_ACTUATOR_CONTROLS per state); the
services that pace themselves by the wall clock (heartbeat, telemetry, mission timeouts) run
from a 100 Hz tick. System 1, component 1.

The flight: the vehicle sits on the plant's launcher until it is armed *and* in Mission mode with
a mission stored; the first state answered then is the release, t = 0 of the reference
(docs/conventions.md, "Reference clock"). The controller is built at the release.
"""

from __future__ import annotations

import inspect
import json
import select
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from controller.registry import CONTROLLER_NAMES, allocation_error, make_controller
from mavlink_bridge.command import CommandService
from mavlink_bridge.heartbeat import MODE_HOLD, MODE_MISSION, HeartbeatService
from mavlink_bridge.hil import HilService
from mavlink_bridge.link import Link
from mavlink_bridge.mission import DEFAULT_RETRIES, DEFAULT_TIMEOUT, MissionService
from mavlink_bridge.parameter import Param, ParameterService
from mavlink_bridge.telemetry import TelemetryService
from missions.items import MissionError, MissionItem
from missions.paths import PATH_NAMES, get_path
from sitl import wire
from sitl.airframe import Airframe
from sitl.geodesy import Home
from sitl.simulate import DEFAULT_CONTROL_RATE

SYSID = 1
COMPID = 1
DEFAULT_HIL_URL = "udpin:127.0.0.1:4560"
DEFAULT_GCS_URLS = ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540")
TICK = 0.01  # s of wall time between service ticks
HIL_TIMEOUT = 1.0  # s without a state: the plant link is down
STREAM_PARAMS = (  # name, default Hz
    ("SR_ATT_HZ", 10.0), ("SR_POS_HZ", 10.0), ("SR_GPS_HZ", 5.0), ("SR_SYS_HZ", 1.0),
    ("SR_HOME_HZ", 0.5), ("SR_EXT_HZ", 1.0), ("SR_TGT_HZ", 10.0), ("SR_MIS_HZ", 1.0),
)

_MAKE_CONTROLLER_ARGS = frozenset(inspect.signature(make_controller).parameters)

try:  # the mission -> reference builder (missions/reference.py)
    from missions.reference import build_reference
except ImportError:  # pragma: no cover - only before that module exists
    build_reference = None


@dataclass
class AutopilotConfig:
    airframe: Airframe
    controller: str = "open-loop"
    path: str | None = None  # fly this analytic path instead of the mission's reference
    control_rate: float = DEFAULT_CONTROL_RATE
    home: Home = field(default_factory=Home)
    hil_url: str = DEFAULT_HIL_URL
    gcs_urls: tuple[str, ...] = DEFAULT_GCS_URLS
    realtime: bool = False
    duration: float | None = None  # flight length (s); default: the reference's
    mission_timeout: float = DEFAULT_TIMEOUT
    mission_retries: int = DEFAULT_RETRIES


@dataclass
class Flight:
    reference: object
    controller: object
    release_usec: int
    duration: float
    reach_times: list[tuple[int, float]]  # (seq, t) in order
    reached: int = 0  # how many of reach_times are passed
    complete: bool = False
    t: float = 0.0
    u: np.ndarray = field(default_factory=lambda: np.zeros(4))


class Stop(Exception):
    pass


def _stop(signum: int, frame: object) -> None:
    raise Stop()


class Autopilot:
    def __init__(self, cfg: AutopilotConfig) -> None:
        self.cfg = cfg
        self.home = cfg.home
        self.controller_airframe = cfg.airframe
        self.realtime = cfg.realtime
        self.dt = 1.0 / cfg.control_rate
        self.period_us = round(1e6 / cfg.control_rate)
        self.hil_link = Link(cfg.hil_url, SYSID, COMPID)
        self.gcs_links = [Link(u, SYSID, COMPID) for u in cfg.gcs_urls]
        self.mav = self.hil_link.mav  # encoder only: each link packs with its own sequence
        self.armed = False
        self.mode = MODE_HOLD
        self.flight: Flight | None = None
        self.wall0 = time.monotonic()
        self.stats = {"statustext": 0, "controller_errors": 0, "ignored": 0}
        self.hil = HilService(self)
        self.heartbeat = HeartbeatService(self)
        self.telemetry = TelemetryService(self)
        self.mission = MissionService(self, cfg.mission_timeout, cfg.mission_retries)
        self.commands = CommandService(self)
        self.params = ParameterService(self, self._param_table())
        self._ref_cache: tuple | None = None

    # -- parameters -----------------------------------------------------------------------------
    def _param_table(self) -> list[Param]:
        def check_ctrl(v: float) -> str | None:
            name = CONTROLLER_NAMES[int(v)]
            try:
                make_controller(name, get_path(PATH_NAMES[0]), self.controller_airframe,
                                self.cfg.control_rate)
            except Exception as exc:  # noqa: BLE001 - any reason it cannot be built refuses the value
                return str(exc)
            return None

        rate = self.cfg.control_rate
        path_idx = PATH_NAMES.index(self.cfg.path) + 1 if self.cfg.path else 0
        return [
            Param("CTRL_TYPE", float(CONTROLLER_NAMES.index(self.cfg.controller)), 0,
                  len(CONTROLLER_NAMES) - 1, True,
                  "controller: " + ", ".join(f"{i} {n}" for i, n in enumerate(CONTROLLER_NAMES)),
                  check_ctrl),
            Param("CTRL_RATE", rate, rate, rate, False, "control rate, Hz (fixed by the plant link)"),
            Param("MIS_PATH", float(path_idx), 0, len(PATH_NAMES), True,
                  "reference: 0 the uploaded mission, " + ", ".join(
                      f"{i + 1} {n}" for i, n in enumerate(PATH_NAMES))),
            Param("FLT_DURATION", float(self.cfg.duration or 0.0), 0, 3600, False,
                  "flight length, s (0: the reference's own)"),
        ] + ([Param("CTRL_HOLDCOMP", 1.0, 0, 1, True, "feed-forward hold compensation (1 on, 0 off)")]
             if "hold_compensation" in _MAKE_CONTROLLER_ARGS else []) + [
            Param(n, v, 0, 50, False, "stream rate, Hz (0 off)") for n, v in STREAM_PARAMS]

    def _controller_options(self) -> dict:
        """Keyword options of make_controller that are parameters here (those it accepts)."""
        if "hold_compensation" in _MAKE_CONTROLLER_ARGS:
            return {"hold_compensation": bool(self.params.get("CTRL_HOLDCOMP"))}
        return {}

    @property
    def controller_name(self) -> str:
        return CONTROLLER_NAMES[int(self.params.get("CTRL_TYPE"))]

    def param_changed(self, name: str) -> None:
        self._ref_cache = None
        if name.startswith("SR_"):
            self.telemetry.next_due.clear()

    # -- reference ------------------------------------------------------------------------------
    def path_name(self) -> str | None:
        idx = int(self.params.get("MIS_PATH"))
        return PATH_NAMES[idx - 1] if idx > 0 else None

    def reference(self) -> object | None:
        """The reference to fly: the analytic path (MIS_PATH > 0) or the mission's."""
        key = (self.path_name(), self.mission.items)
        if self._ref_cache is not None and self._ref_cache[0] == key:
            return self._ref_cache[1]
        ref = None
        if key[0] is not None:
            ref = get_path(key[0])
        elif self.mission.items and build_reference is not None:
            try:
                ref = build_reference(self.mission.items, self.home, self.controller_airframe)
            except MissionError:
                ref = None
        self._ref_cache = (key, ref)
        return ref

    def check_mission(self, items: tuple[MissionItem, ...]) -> None:
        """Raise MissionError when ``items`` cannot be flown (the upload is then rejected)."""
        if self.path_name() is None and build_reference is not None:
            build_reference(items, self.home, self.controller_airframe)

    def psi_hint(self) -> float:
        ref = self.reference()
        return float(ref.sigma(0.0).psi[0]) if ref is not None else 0.0

    def setpoint(self) -> dict | None:
        ref = self.flight.reference if self.flight else self.reference()
        if ref is None:
            return None
        t = self.flight.t if self.flight else 0.0
        return wire.reference_to_ned(ref.sigma(t))

    # -- state ----------------------------------------------------------------------------------
    @property
    def in_mission(self) -> bool:
        return self.mode == MODE_MISSION

    @property
    def live(self) -> bool:
        return self.armed and self.mode == MODE_MISSION

    @property
    def released(self) -> bool:
        return self.flight is not None

    def boot_ms(self, now: float) -> int:
        return int((now - self.wall0) * 1000) & 0xFFFFFFFF

    def sim_usec(self) -> int:
        return self.hil.last_usec or 0

    def bad_packets(self) -> int:
        return self.hil_link.bad_packets + sum(link.bad_packets for link in self.gcs_links)

    def arm_refusal(self, now: float) -> str | None:
        if not self.hil.link_alive(now, HIL_TIMEOUT):
            return "no plant state on the HIL link"
        if self.flight is None and self.reference() is None:
            return "no mission to fly (upload one first)"
        path = self.path_name()
        if self.flight is None and path is not None:
            why = allocation_error(self.controller_name, path)
            if why is not None:  # table III: the controller's inverse is singular on this path
                return why.split(";")[0]
        return None

    def set_armed(self, armed: bool) -> None:
        if armed == self.armed:
            return
        self.armed = armed
        if armed:
            self.statustext(mavlink.MAV_SEVERITY_INFO, "Armed" + (
                "" if self.in_mission else ": on the launcher until Mission starts"))
        else:
            self.statustext(mavlink.MAV_SEVERITY_WARNING if self.flight else mavlink.MAV_SEVERITY_INFO,
                            "Disarmed" + (" in flight: motors off" if self.flight else ""))

    def set_mode(self, mode: str) -> bool:
        if mode == self.mode:
            return True
        if mode == MODE_MISSION and self.flight is None and self.reference() is None:
            self.statustext(mavlink.MAV_SEVERITY_ERROR, "Mission start denied: no mission uploaded")
            return False
        if mode == MODE_HOLD and self.flight is not None and self.armed:
            self.statustext(mavlink.MAV_SEVERITY_ERROR,
                            "Hold denied in flight: the model cannot hover or loiter on its own")
            return False
        self.mode = mode
        self.statustext(mavlink.MAV_SEVERITY_INFO, f"Mode {mode.capitalize()}")
        return True

    def plant_restarted(self) -> None:
        """The plant process was restarted: back on the launcher, disarmed, mission not started."""
        was_flying = self.flight is not None
        self.flight = None
        self.armed = False
        self.mode = MODE_HOLD
        self.statustext(mavlink.MAV_SEVERITY_WARNING, "Plant restarted: on the launcher, disarmed"
                        + (" (flight ended)" if was_flying else ""))
        self.send_mission_current()

    def mission_changed(self) -> None:
        self._ref_cache = None
        self.send_mission_current()

    def mission_progress(self) -> tuple[int, int, int, int]:
        """MISSION_CURRENT's (seq, total, mission_state, mission_mode)."""
        n = len(self.mission.items)
        if n == 0:
            return 0, 0, mavlink.MISSION_STATE_NO_MISSION, int(self.in_mission)
        f = self.flight
        if f is None:
            return self.mission.current, n, mavlink.MISSION_STATE_NOT_STARTED, int(self.in_mission)
        state = mavlink.MISSION_STATE_COMPLETE if f.complete else mavlink.MISSION_STATE_ACTIVE
        return min(self.mission.current, n - 1), n, state, int(self.in_mission)

    def send_mission_current(self) -> None:
        self.broadcast(self.mav.mission_current_encode(*self.mission_progress()))

    # -- the control step (called by the HIL service) --------------------------------------------
    def control(self, usec: int, xi: np.ndarray) -> np.ndarray | None:
        """The input for the state at ``usec``; None while the actuators are not live."""
        if not self.live:
            return None
        f = self.flight
        if f is None:
            f = self._start_flight(usec)
            if f is None:
                return None
        k = (usec - f.release_usec) // self.period_us
        f.t = k * self.dt if (usec - f.release_usec) % self.period_us == 0 else (usec - f.release_usec) * 1e-6
        try:
            u = np.asarray(f.controller.step(f.t, xi), dtype=float)
            if u.shape != (4,) or not np.all(np.isfinite(u)):
                raise ValueError(f"controller output {u!r} is not 4 finite numbers")
            f.u = u
        except (ValueError, ArithmeticError) as exc:  # hold the last input, say so once
            self.stats["controller_errors"] += 1
            if self.stats["controller_errors"] == 1:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Controller error: {exc}"[:200])
        self._progress(f)
        return f.u

    def _start_flight(self, usec: int) -> Flight | None:
        ref = self.reference()
        if ref is None:
            return None
        name = self.controller_name
        try:
            ctrl = make_controller(name, ref, self.controller_airframe, self.cfg.control_rate,
                                   **self._controller_options())
        except (NotImplementedError, KeyError, ValueError) as exc:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Controller {name}: {exc}"[:200])
            self.set_armed(False)
            return None
        duration = float(self.params.get("FLT_DURATION")) or float(getattr(ref, "duration", 10.0))
        n = len(self.mission.items)
        wt = getattr(ref, "waypoint_times", None)
        if isinstance(wt, dict) and self.path_name() is None:
            reach = sorted(((s, float(t)) for s, t in wt.items()), key=lambda st: (st[1], st[0]))
        else:  # an analytic path: the items are spread evenly over the flight
            reach = [(i, duration * (i + 1) / n) for i in range(n)]
        reach = [(s, min(t, duration)) for s, t in reach]
        self.flight = Flight(ref, ctrl, usec, duration, reach)
        self.mission.current = reach[0][0] if reach else 0
        self.statustext(mavlink.MAV_SEVERITY_INFO,
                        f"Released from the launcher: {name}, {duration:g} s")
        self.send_mission_current()
        return self.flight

    def _progress(self, f: Flight) -> None:
        changed = False
        while f.reached < len(f.reach_times) and f.t >= f.reach_times[f.reached][1] - 1e-9:
            seq = f.reach_times[f.reached][0]
            self.broadcast(self.mav.mission_item_reached_encode(seq))
            f.reached += 1
            if f.reached < len(f.reach_times):
                self.mission.current = f.reach_times[f.reached][0]
            changed = True
        if not f.complete and f.t >= f.duration - 1e-9:
            f.complete = True
            changed = True
            self.statustext(mavlink.MAV_SEVERITY_INFO, f"Mission complete at t = {f.t:.3f} s")
        if changed:
            self.send_mission_current()

    # -- i/o --------------------------------------------------------------------------------------
    def broadcast(self, msg) -> None:
        for link in self.gcs_links:
            link.send(msg)

    def statustext(self, severity: int, text: str) -> None:
        self.stats["statustext"] += 1
        print(f"tailsitter controller: {text}", file=sys.stderr, flush=True)
        data = text.encode()[:50]
        self.broadcast(self.mav.statustext_encode(severity, data))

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

    def tick(self, now: float) -> None:
        self.heartbeat.tick(now)
        self.telemetry.tick(now)
        self.mission.tick(now)

    def run(self) -> None:
        hil_sock = self.hil_link.sock
        socks = [hil_sock] + [link.sock for link in self.gcs_links]
        by_fd = {link.sock.fileno(): link for link in self.gcs_links}
        next_tick = time.monotonic()
        while True:
            now = time.monotonic()
            if now >= next_tick:
                self.tick(now)
                next_tick = now + TICK
            ready, _, _ = select.select(socks, [], [], max(0.0, next_tick - now))
            if not ready:
                continue
            now = time.monotonic()
            for sock in ready:
                if sock is hil_sock:
                    for msg in self.hil_link.recv():
                        if msg.get_type() == "HIL_STATE_QUATERNION":
                            self.hil.handle(msg, now)
                else:
                    link = by_fd[sock.fileno()]
                    for msg in link.recv():
                        try:
                            self.dispatch(link, msg, now)
                        except Exception as exc:  # noqa: BLE001 - bad input must not stop the autopilot
                            self.stats["handler_errors"] = self.stats.get("handler_errors", 0) + 1
                            self.statustext(mavlink.MAV_SEVERITY_ERROR,
                                            f"{msg.get_type()} ignored: {type(exc).__name__}: {exc}"[:200])

    def summary(self) -> dict:
        f = self.flight
        return {
            "hil": self.hil.stats.as_dict(),
            "hil_bad_packets": self.hil_link.bad_packets,
            "gcs_bad_packets": sum(link.bad_packets for link in self.gcs_links),
            "mission": dict(self.mission.stats, items=len(self.mission.items)),
            "controller": self.controller_name,
            "released": f is not None,
            "flight_t": f.t if f else None,
            "complete": bool(f and f.complete),
            **self.stats,
        }

    def close(self) -> None:
        for link in [self.hil_link] + self.gcs_links:
            link.close()


def run_autopilot(ap: Autopilot, stats_path: Path | None = None) -> int:
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        ap.run()
    except (Stop, KeyboardInterrupt):
        pass
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        summary = ap.summary()
        if stats_path is not None:
            stats_path.write_text(json.dumps(summary))
        ap.close()
    return 0

