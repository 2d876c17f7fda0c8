"""The controller companion process (``tailsitter controller``): the autopilot a ground station sees.

One process, one thread, one ``select`` loop over the HIL link (from the plant) and the ground
links. The HIL link is served first and at once (one HIL_ACTUATOR_CONTROLS per state); the
services that pace themselves by the wall clock (heartbeat, telemetry, mission timeouts) run
from a 100 Hz tick. System 1, component 1.

The flight: the vehicle sits on the plant's launcher until it is armed *and* in Mission mode with
a mission stored (or armed and told to take off, MAV_CMD_NAV_TAKEOFF: released into a loiter);
the first state answered then is the release, t = 0 of the reference (docs/conventions.md,
"Reference clock"). The controller is built once, at the release, on a ``FlightReference``
(missions/flight.py) whose segments are switched in flight: pause = a loiter, resume = the
remaining items, a new upload = the new mission, each from the current reference state.
"""

from __future__ import annotations

import importlib
import inspect
import json
import math
import select
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from controller.flat import SingularFlatMapError, flat_input, flat_state
from controller.registry import (
    CONTROLLER_NAMES,
    TUNABLES,
    allocation_error,
    make_controller,
    singular_point,
)
from mavlink_bridge import wire
from mavlink_bridge.command import CommandService
from mavlink_bridge.heartbeat import MODE_HOLD, MODE_MISSION, HeartbeatService
from mavlink_bridge.hil import HilService
from mavlink_bridge.link import Link
from mavlink_bridge.mission import DEFAULT_RETRIES, DEFAULT_TIMEOUT, MissionService
from mavlink_bridge.parameter import Param, ParameterService
from mavlink_bridge.statustext import chunks
from mavlink_bridge.telemetry import TelemetryService
from missions.flight import (
    LOITER,
    MISSION,
    PATH,
    FlightReference,
    jet_of_state,
    loiter_from,
    mission_from,
)
from missions.items import MAV_CMD_NAV_WAYPOINT, MissionError, MissionItem
from missions.paths import PATH_NAMES, get_path
from tailsitter.simulate import DEFAULT_CONTROL_RATE
from vehicle.airframe import Airframe
from vehicle.geodesy import Home, geodetic_to_ned

SYSID = 1
COMPID = 1
DEFAULT_HIL_URL = "udpin:127.0.0.1:4560"
DEFAULT_GCS_URLS = ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540")
TICK = 0.01  # s of wall time between service ticks
RETRY_DT = 0.5  # s of flight between tries to join a mission from the loiter
HIL_TIMEOUT = 1.0  # s without a state: the plant link is down
GAIN_PARAMS = (  # MAVLink parameter, controller.registry.TUNABLES key
    ("CTRL_T_P", "t_p"), ("CTRL_T_Q", "t_q"), ("DFL_Q_XY", "q_xy"), ("DFL_Q_Z", "q_z"),
    ("DFL_R", "r"), ("DFL_T_PSI", "t_psi"), ("RIM_ALPHA", "alpha"),
)
STREAM_PARAMS = (  # name, default Hz
    ("SR_ATT_HZ", 10.0), ("SR_POS_HZ", 10.0), ("SR_GPS_HZ", 5.0), ("SR_SYS_HZ", 1.0),
    ("SR_HOME_HZ", 0.5), ("SR_EXT_HZ", 1.0), ("SR_TGT_HZ", 10.0), ("SR_MIS_HZ", 1.0),
)

# Loaded at start: controller.dfl imports python-control, which takes ~2 s: too long to happen
# inside a ground station's mission upload (the first DFL singularity check).
importlib.import_module("controller.dfl")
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
    log: Path | None = None  # MCAP flight log (tailsitter/flightlog.py)
    tlog: Path | None = None  # MAVLink telemetry log of the ground-station link


@dataclass
class Flight:
    reference: FlightReference
    controller: object
    release_usec: int
    duration: float  # flight time (s) at which the active mission (or path) ends
    reach_times: list[tuple[int, float]]  # (seq, t) in order
    reached: int = 0  # how many of reach_times are passed
    complete: bool = False
    t: float = 0.0
    u: np.ndarray = field(default_factory=lambda: np.zeros(4))
    started: bool = True  # a mission (or the path) was started in this flight
    switches: list[dict] = field(default_factory=list)
    paths_logged: int = 0

    @property
    def phase(self) -> str:
        return self.reference.current.kind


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
        self._text_id = 0  # id of the last chunked STATUSTEXT
        self.hil = HilService(self)
        self.heartbeat = HeartbeatService(self)
        self.telemetry = TelemetryService(self)
        self.mission = MissionService(self, cfg.mission_timeout, cfg.mission_retries)
        self.commands = CommandService(self)
        self.params = ParameterService(self, self._param_table())
        self._ref_cache: tuple | None = None
        self._inflight: tuple | None = None  # (items, reference, t0) checked for an upload in flight
        self.takeoff_requested = False
        self.controller_params: dict[str, float] | None = None
        self._deferred: dict | None = None  # a start/resume waiting on the loiter for a feasible join
        self._retrying = False
        self.stop_requested = False
        self.log = None
        if cfg.log is not None:
            from tailsitter.flightlog import FlightLog

            self.log = FlightLog(cfg.log, metadata={"process": "tailsitter controller",
                                                    "controller": cfg.controller, "path": cfg.path or ""})
        if cfg.tlog is not None and self.gcs_links:
            self.gcs_links[0].open_tlog(cfg.tlog)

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
             if "hold_compensation" in _MAKE_CONTROLLER_ARGS else []) + (
            [Param("DFL_HANDOVER", 1.0, 0, 1, True,
                   "DFL hand-over between the Psi- and Theta-inverse near a singular set (1 on, 0 off)")]
            if "handover" in _MAKE_CONTROLLER_ARGS else []) + (
            [Param("DFL_PSI_PROJ", 1.0, 0, 1, True,
                   "Psi-inverse: thrust-axis acceleration kept on the chain (1 on, 0 off)")]
            if "project_gamma" in _MAKE_CONTROLLER_ARGS else []) + self._gain_params() + [
            Param(n, v, 0, 50, False, "stream rate, Hz (0 off)") for n, v in STREAM_PARAMS]

    def _gain_params(self) -> list[Param]:
        """The controllers' tunables (controller.registry.TUNABLES) as parameters, when supported."""
        if "params" not in _MAKE_CONTROLLER_ARGS:
            return []
        out = []
        for pname, key in GAIN_PARAMS:
            users = [n for n in CONTROLLER_NAMES if key in TUNABLES.get(n, {})]
            if not users:
                continue

            def check(v: float, key: str = key, users: list[str] = users) -> str | None:
                for n in users:  # every law that uses it must accept it
                    try:
                        make_controller(n, get_path(PATH_NAMES[0]), self.controller_airframe,
                                        self.cfg.control_rate, params={key: v})
                    except (ValueError, KeyError) as exc:
                        return str(exc)
                return None

            out.append(Param(pname, float(TUNABLES[users[0]][key]), 1e-9, 1e12, False,
                             f"{key} of {', '.join(users)} (controller.registry.TUNABLES)", check))
        return out

    def _controller_options(self, name: str | None = None) -> dict:
        """Keyword options of make_controller that are parameters here (those it accepts)."""
        opts: dict = {}
        if "hold_compensation" in _MAKE_CONTROLLER_ARGS:
            opts["hold_compensation"] = bool(self.params.get("CTRL_HOLDCOMP"))
        if "handover" in _MAKE_CONTROLLER_ARGS:
            opts["handover"] = bool(self.params.get("DFL_HANDOVER"))
        if "project_gamma" in _MAKE_CONTROLLER_ARGS:
            opts["project_gamma"] = bool(self.params.get("DFL_PSI_PROJ"))
        if "params" in _MAKE_CONTROLLER_ARGS:
            keys = TUNABLES.get(name or self.controller_name, {})
            opts["params"] = {key: float(self.params.get(pname)) for pname, key in GAIN_PARAMS
                              if key in keys and pname in self.params.params}
        return opts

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

    def home_item(self, items: tuple[MissionItem, ...] | list[MissionItem]) -> bool:
        """Whether ``items[0]`` is the home position (ArduPilot convention: MAVProxy's ``wp load``
        sends row 0 of a .waypoints file, the home, as seq 0): a NAV_WAYPOINT in frame GLOBAL
        within 1 m of home and 1 m of its altitude, followed by more items. It is then not flown."""
        if len(items) < 2:
            return False
        it = items[0]
        if it.command != MAV_CMD_NAV_WAYPOINT or it.frame not in (0, 5):
            return False
        north, east, down = geodetic_to_ned(it.lat, it.lon, it.z, self.home)
        return math.hypot(north, east) < 1.0 and abs(down) < 1.0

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
                ref = build_reference(self.mission.items, self.home, self.controller_airframe,
                                      home_item=self.home_item(self.mission.items))
            except MissionError:
                ref = None
        self._ref_cache = (key, ref)
        return ref

    def check_mission(self, items: tuple[MissionItem, ...]) -> None:
        """Raise MissionError when ``items`` cannot be flown (the upload is then rejected).

        In flight, flying a mission in Mission mode, the new mission replaces it at once: it is
        built here from the current reference state (and kept for ``mission_changed``)."""
        self._inflight = None
        f = self.flight
        if f is not None and self.armed and self.in_mission and f.phase == MISSION:
            t0 = f.t + self.dt
            ref = mission_from(items, self._first_flown(items, 0), self.home, self.controller_airframe,
                               f.reference.sigma(t0), t0)
            self._check_inverse(ref, t0)
            self._inflight = (items, ref, t0)
            return
        if self.path_name() is None and build_reference is not None:
            ref = build_reference(items, self.home, self.controller_airframe,
                                  home_item=self.home_item(items))
            self._check_inverse(ref, ref.t0)

    def _check_inverse(self, ref, t0: float) -> None:
        """MissionError when the selected controller's inverse is singular along the mission."""
        hit = singular_point(self.controller_name, ref, self.controller_airframe, t0, ref.t_end)
        if hit is not None:
            t, why = hit
            seq = ref.item_at(t) if hasattr(ref, "item_at") else None
            raise MissionError(seq, f"{self.controller_name} cannot fly it: {why} at "
                               f"t = {t - t0:.2f} s; choose csfl or the other DFL")

    def _first_flown(self, items: tuple[MissionItem, ...] | list[MissionItem], index: int) -> int:
        return max(index, 1) if self.home_item(items) else index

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
        """Whether the actuators are live: armed, and released or being released."""
        return self.armed and (self.mode == MODE_MISSION or self.flight is not None or self.takeoff_requested)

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
        if self.flight is None and self.reference() is None and self.hil.xi is None:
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
                "" if self.in_mission or self.flight else ": on the launcher until Mission starts"))
        else:
            self.takeoff_requested = False
            self.statustext(mavlink.MAV_SEVERITY_WARNING if self.flight else mavlink.MAV_SEVERITY_INFO,
                            "Disarmed" + (" in flight: motors off" if self.flight else ""))

    def set_mode(self, mode: str) -> bool:
        f = self.flight
        if mode == self.mode:
            return True
        if mode == MODE_MISSION and f is None and self.reference() is None:
            self.statustext(mavlink.MAV_SEVERITY_ERROR, "Mission start denied: no mission uploaded")
            return False
        flying = f is not None and self.armed
        if mode == MODE_MISSION and flying and f.phase == LOITER and not self.resume():
            return False
        if mode == MODE_HOLD and flying and f.phase != LOITER and not self.pause():
            return False
        self.mode = mode
        self.statustext(mavlink.MAV_SEVERITY_INFO, f"Mode {mode.capitalize()}")
        return True

    def takeoff(self, now: float) -> str | None:
        """MAV_CMD_NAV_TAKEOFF: release from the launcher into a loiter; the refusal, or None."""
        if self.flight is not None:
            return "already in flight"
        if not self.armed:
            return "arm first"
        if not self.hil.link_alive(now, HIL_TIMEOUT):
            return "no plant state on the HIL link"
        self.takeoff_requested = True
        return None

    # -- switches in flight (missions/flight.py) --------------------------------------------
    def _switch(self, ref: object, kind: str, t0: float, why: str) -> None:
        f = self.flight
        assert f is not None
        f.reference.switch(t0, ref, kind)
        if kind == MISSION:
            wt = getattr(ref, "waypoint_times", {})
            f.reach_times = sorted(((s, float(t)) for s, t in wt.items()), key=lambda st: (st[1], st[0]))
            f.reached = 0
            f.duration = float(getattr(ref, "t_end", math.inf))
            f.complete = False
            f.started = True
        else:
            f.reach_times, f.reached = [], 0
        u = None
        try:
            u = flat_input(ref.sigma(t0), self.controller_airframe)  # type: ignore[attr-defined]
        except SingularFlatMapError:
            pass
        f.switches.append({"t": t0, "kind": kind, "why": why, "seq": self.mission.current,
                           "u_ff": None if u is None else [float(v) for v in u]})
        self._log_path(ref, t0, kind)
        self.send_mission_current()

    def pause(self) -> bool:
        """Switch to a loiter from the current reference state (Hold / DO_PAUSE_CONTINUE 0)."""
        f = self.flight
        assert f is not None
        self._deferred = None
        if f.complete:  # already on the mission's terminal loiter
            return True
        t0 = f.t + self.dt
        try:
            ref = loiter_from(f.reference.sigma(t0), t0, self.controller_airframe)
        except MissionError as exc:
            self.statustext(mavlink.MAV_SEVERITY_ERROR, f"Pause denied: {exc}"[:200])
            return False
        self._switch(ref, LOITER, t0, "pause")
        self.statustext(mavlink.MAV_SEVERITY_INFO, f"Paused at item {self.mission.current}: loitering")
        return True

    def resume(self) -> bool:
        """Fly the remaining items from the current reference state (Mission / DO_PAUSE_CONTINUE 1)."""
        f = self.flight
        assert f is not None
        items = self.mission.items
        if not items:
            self.statustext(mavlink.MAV_SEVERITY_ERROR, "Mission start denied: no mission uploaded")
            return False
        if f.complete:  # nothing left: keep loitering (MISSION_SET_CURRENT flies it again)
            return True
        return self._fly_items(items, self.mission.current, "resume" if f.started else "start")

    def _fly_items(self, items: tuple[MissionItem, ...], index: int, why: str) -> bool:
        """Switch to ``items[index:]`` from the current reference state. From a loiter, a join that
        is not feasible now (the item behind, a sharp turn) is retried every RETRY_DT s of flight
        while the loiter goes on, for one turn at most (``_retry``); elsewhere it is refused."""
        f = self.flight
        assert f is not None
        t0 = f.t + self.dt
        index = self._first_flown(items, index)
        try:
            ref = mission_from(items, index, self.home, self.controller_airframe, f.reference.sigma(t0), t0)
        except MissionError as exc:
            seg = f.reference.current
            retrying = self._retrying
            if f.phase == LOITER and why in ("start", "resume"):
                radius = float(getattr(seg.ref, "radius", 50.0))
                speed = float(getattr(seg.ref, "speed", 16.0))
                turn = 2 * math.pi * radius / speed
                self._deferred = {"items": items, "index": index, "why": why, "next": t0 + RETRY_DT,
                                  "until": t0 + turn, "error": str(exc)}
                if not retrying:
                    self.statustext(mavlink.MAV_SEVERITY_INFO,
                                    f"Mission {why}: loitering until item {index} can be joined smoothly")
                return True
            self.statustext(mavlink.MAV_SEVERITY_ERROR, f"Mission {why} denied: {exc}"[:200])
            return False
        self._deferred = None
        self.mission.current = index
        self._switch(ref, MISSION, t0, why)
        self.statustext(mavlink.MAV_SEVERITY_INFO, f"Mission {why} at item {index}, t = {t0:.3f} s")
        return True

    def _retry(self, f: Flight) -> None:
        d = self._deferred
        if d is None or f.t + 1e-9 < d["next"]:
            return
        if not (self.armed and self.in_mission and f.phase == LOITER) or d["items"] != self.mission.items:
            self._deferred = None
            return
        if f.t > d["until"]:
            self._deferred = None
            self.mode = MODE_HOLD
            self.statustext(mavlink.MAV_SEVERITY_ERROR, f"Mission {d['why']} failed after a loiter turn: "
                            f"{d['error']}"[:200])
            self.send_mission_current()
            return
        d["next"] = f.t + RETRY_DT
        self._deferred = None
        self._retrying = True
        try:
            ok = self._fly_items(d["items"], d["index"], d["why"])
        finally:
            self._retrying = False
        if not ok and self._deferred is None:
            self.mode = MODE_HOLD
        elif self._deferred is not None:  # still not feasible: keep the first give-up time
            self._deferred["until"] = d["until"]

    def current_changed(self, seq: int) -> bool:
        """MISSION_SET_CURRENT: in flight, in Mission mode, fly to item ``seq`` now."""
        f = self.flight
        if f is None or not self.armed or not self.in_mission:
            if f is not None:
                f.complete = False
            return True
        f.complete = False
        return self._fly_items(self.mission.items, seq, "jump")

    def plant_restarted(self) -> None:
        """The plant process was restarted: back on the launcher, disarmed, mission not started."""
        was_flying = self.flight is not None
        self.flight = None
        self.armed = False
        self.takeoff_requested = False
        self.mode = MODE_HOLD
        self.statustext(mavlink.MAV_SEVERITY_WARNING, "Plant restarted: on the launcher, disarmed"
                        + (" (flight ended)" if was_flying else ""))
        self.send_mission_current()

    def mission_changed(self) -> None:
        self._ref_cache = None
        f = self.flight
        pending, self._inflight = self._inflight, None
        if f is not None and pending is not None and pending[0] == self.mission.items:
            _, ref, t0 = pending  # a new mission uploaded in flight: flown at once, from item 0
            self.mission.current = self._first_flown(self.mission.items, 0)
            self._switch(ref, MISSION, t0, "upload")
            self.statustext(mavlink.MAV_SEVERITY_INFO, f"New mission flown from item "
                            f"{self.mission.current}, t = {t0:.3f} s")
        elif f is not None and not self.mission.items and self.armed and f.phase == MISSION:
            self.pause()  # mission cleared in flight: loiter
            self.mode = MODE_HOLD
        elif f is not None and f.phase == LOITER:
            f.complete = False
            f.started = False if self.mission.items else f.started
        self.send_mission_current()

    def mission_progress(self) -> tuple[int, int, int, int]:
        """MISSION_CURRENT's (seq, total, mission_state, mission_mode)."""
        n = len(self.mission.items)
        if n == 0:
            return 0, 0, mavlink.MISSION_STATE_NO_MISSION, int(self.in_mission)
        f = self.flight
        seq = min(self.mission.current, n - 1)
        if f is None or not f.started:
            return seq, n, mavlink.MISSION_STATE_NOT_STARTED, int(self.in_mission)
        if f.complete:
            state = mavlink.MISSION_STATE_COMPLETE
        elif f.phase == LOITER:
            state = mavlink.MISSION_STATE_PAUSED
        else:
            state = mavlink.MISSION_STATE_ACTIVE
        return seq, n, state, int(self.in_mission)

    def send_mission_current(self) -> None:
        self.broadcast(self.mav.mission_current_encode(*self.mission_progress()))

    # -- the control step (called by the HIL service) --------------------------------------------
    def control(self, usec: int, xi: np.ndarray) -> np.ndarray | None:
        """The input for the state at ``usec``; None while the actuators are not live."""
        if not self.live:
            return None
        f = self.flight
        if f is None:
            f = self._start_flight(usec, xi)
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
        if self.log is not None:
            self._log_step(f, xi)
        self._progress(f)
        self._retry(f)
        return f.u

    def _launch_jet(self, xi: np.ndarray):
        """The flat state the loiter after a takeoff starts from: the start of the path or mission
        the launcher was set up for, when the vehicle is there; else the measured state's jet."""
        ref = self.reference()
        if ref is not None:
            s0 = ref.sigma(0.0)
            if float(np.linalg.norm(np.asarray(s0.p[0]) - xi[0:3])) < 10.0:
                return s0
        return jet_of_state(xi)

    def _start_flight(self, usec: int, xi: np.ndarray) -> Flight | None:
        name = self.controller_name
        if self.in_mission:
            ref = self.reference()
            if ref is None:
                return None
            kind = PATH if self.path_name() is not None else MISSION
        else:
            try:
                ref = loiter_from(self._launch_jet(xi), 0.0, self.controller_airframe)
            except MissionError as exc:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Takeoff: {exc}"[:200])
                self.set_armed(False)
                return None
            kind = LOITER
        fref = FlightReference(ref, kind)
        opts = self._controller_options(name)
        try:
            ctrl = make_controller(name, fref, self.controller_airframe, self.cfg.control_rate, **opts)
        except (NotImplementedError, KeyError, ValueError) as exc:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Controller {name}: {exc}"[:200])
            self.set_armed(False)
            return None
        self.controller_params = dict(opts.get("params", {}))
        self.takeoff_requested = False
        n = len(self.mission.items)
        if kind == LOITER:
            self.flight = Flight(fref, ctrl, usec, math.inf, [], started=False)
            self.statustext(mavlink.MAV_SEVERITY_INFO, f"Released from the launcher into a loiter: {name}")
        else:
            duration = float(self.params.get("FLT_DURATION")) or float(getattr(ref, "duration", 10.0))
            wt = getattr(ref, "waypoint_times", None)
            if isinstance(wt, dict) and kind == MISSION:
                reach = sorted(((s, float(t)) for s, t in wt.items()), key=lambda st: (st[1], st[0]))
            else:  # an analytic path: the items are spread evenly over the flight
                reach = [(i, duration * (i + 1) / n) for i in range(n)]
            reach = [(s, min(t, duration)) for s, t in reach]
            self.flight = Flight(fref, ctrl, usec, duration, reach)
            self.mission.current = reach[0][0] if reach else 0
            self.statustext(mavlink.MAV_SEVERITY_INFO,
                            f"Released from the launcher: {name}, {duration:g} s")
        self._log_path(ref, 0.0, kind)
        self.send_mission_current()
        return self.flight

    def _log_step(self, f: Flight, xi: np.ndarray) -> None:
        sigma = f.reference.sigma(f.t)
        try:
            xi_d = flat_state(sigma, self.controller_airframe)
            u_ff = flat_input(sigma, self.controller_airframe)
        except SingularFlatMapError:
            xi_d, u_ff = None, None
        value = getattr(f.controller, "internals", None)
        internals = value() if callable(value) else value
        self.log.step(f.t, xi, f.u, xi_d, u_ff, internals if isinstance(internals, dict) else None)

    def _log_path(self, ref: object, t0: float, kind: str) -> None:
        """The new segment's path on /paths (entity ``reference``, then ``reference/N``)."""
        f = self.flight
        if self.log is None or f is None:
            return
        if kind == LOITER:
            speed = float(getattr(ref, "speed", 16.0))
            turn = 2 * math.pi * float(getattr(ref, "radius", 50.0)) / speed
            t1 = float(getattr(ref, "t_entry", t0)) + turn
        else:
            t1 = t0 + min(f.duration - t0 if math.isfinite(f.duration) else 60.0, 600.0)
        ts = np.append(np.arange(t0, t1, 0.1), t1)
        pts = np.array([ref.sigma(float(t)).p[0] for t in ts])  # type: ignore[attr-defined]
        self.log.reference_path(t0, pts, f"reference/{f.paths_logged}" if f.paths_logged else "reference")
        f.paths_logged += 1

    def _progress(self, f: Flight) -> None:
        if f.phase == LOITER:
            return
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
        self._text_id = self._text_id % 0xFFFF + 1
        for data, msg_id, seq in chunks(text, self._text_id):  # long texts in MAVLink 2 chunks
            self.broadcast(self.mav.statustext_encode(severity, data, msg_id, seq))
        if self.log is not None:  # MAV_SEVERITY 0..7 -> foxglove.Log FATAL .. DEBUG
            level = {0: 5, 1: 5, 2: 5, 3: 4, 4: 3, 5: 2, 6: 2}.get(severity, 1)
            self.log.event(self.flight.t if self.flight else 0.0, text, level, "tailsitter controller")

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
        while not self.stop_requested:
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
            "phase": f.phase if f else None,
            "switches": f.switches if f else [],
            "controller_params": self.controller_params,
            "params": {n: self.params.get(n) for n in self.params.order},
            **self.stats,
        }

    def close(self) -> None:
        if self.log is not None:
            self.log.event(self.flight.t if self.flight else 0.0, "controller stopped")
            self.log.close()
        for link in [self.hil_link] + self.gcs_links:
            link.close()


def run_autopilot(ap: Autopilot, stats_path: Path | None = None) -> int:
    def request_stop(signum: int, frame: object) -> None:
        # Only a flag: the loop stops between two messages, never inside a log write (a Stop
        # raised there would leave half an MCAP record before the footer).
        ap.stop_requested = True

    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGINT, request_stop)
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

