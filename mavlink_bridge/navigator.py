"""The navigator: the flight state machine of the controller companion (no sockets, no encoding).

As PX4 keeps its navigator apart from its mavlink module, this module decides *what* is flown and
says so through a small port (``NavigatorPort``: a status text, MISSION_CURRENT's fields, an item
reached, a branch shift of the heading decoder); ``mavlink_bridge.node`` turns those into MAVLink
messages. It is driven by ``control`` (one call per plant state) and by the services' requests
(arm, mode, takeoff, set current item, mission stored).

* Armed and mode: the vehicle sits on the plant's launcher until it is armed *and* in Mission
  mode with a mission (or an analytic path, MIS_PATH) to fly, or armed and told to take off
  (MAV_CMD_NAV_TAKEOFF: released into a loiter). The first state answered then is the release,
  t = 0 of the reference (docs/conventions.md, "Reference clock").
* The flight: the controller is built once, at the release, on a ``FlightReference``
  (missions/flight.py) whose segments are switched in flight, each from the current reference
  state: pause (Hold) = a loiter, resume (Mission) = the remaining items, a jump
  (MISSION_SET_CURRENT) = the items from there, a new upload = the new mission. A join from a
  loiter that is not feasible yet is retried every ``RETRY_DT`` s of flight for one turn.
* Heading branch: the HIL decoder (``HilService``) unwraps psi along the state stream alone, the
  first state on the principal branch. At the release, when the measured psi is more than half
  a turn from the reference's psi_d(0), the navigator asks the port to shift the decoder's
  branch by whole turns, once (``NavigatorPort.rebranch``), so the controller's psi is
  consistent with its reference from the first step on.
* Progress: the times at which each item is reached (the mission reference's waypoint times, or
  the items spread evenly over an analytic path), MISSION_ITEM_REACHED in order, MISSION_CURRENT's
  state (no mission, not started, active, paused, complete).
* Mission checks: an upload is refused (MissionError) when it cannot be flown: no reference can
  be built, or the selected DFL's inverse is singular along it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

# Loaded at start: controller.dfl loads scipy and its compiled kernels (~2.5 s measured here): too
# long to happen inside a ground station's mission upload (the first DFL singularity check,
# ``check_mission``, would pay it).
import tailsitter_sitl.controller.csfl  # noqa: F401 (imported at a release: 3 ms in its step)
import tailsitter_sitl.controller.dfl  # noqa: F401
from tailsitter_sitl.controller.catalog import allocation_error
from tailsitter_sitl.controller.flat import FlatOutput, SingularFlatMapError, flat_input, flat_state
from tailsitter_sitl.controller.registry import design_gains, make_controller, singular_point
from tailsitter_sitl.mavlink_bridge import params as P
from tailsitter_sitl.mavlink_bridge.heartbeat import MODE_HOLD, MODE_MISSION
from tailsitter_sitl.mavlink_bridge.vtol_state import LandDetector, VtolFlight
from tailsitter_sitl.missions.far import (
    DEFAULT_DIST_1WP,
    DEFAULT_JOIN_DIST,
    build_join,
    check_first_distance,
    needs_join,
)
from tailsitter_sitl.missions.flight import (
    LOITER,
    MISSION,
    PATH,
    FlightReference,
    frame_disagreement,
    jet_of_state,
    loiter_from,
    mission_from,
    start_offset,
)
from tailsitter_sitl.missions.items import MAV_CMD_NAV_WAYPOINT, MissionError, MissionItem
from tailsitter_sitl.missions.paths import get_path
from tailsitter_sitl.missions.progress import DEFAULT_ACCEPTANCE_RADIUS, Event, Progress, targets_of
from tailsitter_sitl.missions.reference import build_reference
from tailsitter_sitl.missions.vtol import VtolReference
from tailsitter_sitl.vehicle.airframe import Airframe
from tailsitter_sitl.vehicle.conventions import period_usec
from tailsitter_sitl.vehicle.geodesy import Home, geodetic_to_ned
from tailsitter_sitl.vehicle.kernels import all_finite

RETRY_DT = 0.5  # s of flight between tries to join a mission from the loiter
BUILD_S0, BUILD_PER_ITEM = 0.3, 0.01  # s of wall time a mission check is first expected to take
LAUNCH_RADIUS = 10.0  # m: a takeoff this near the planned start loiters from the plan's start
# Parameters read here (mavlink_bridge/params.py), with the defaults used when a table lacks them:
# MIS_DIST_1WP, MIS_JOIN_DIST: missions/far.py (DEFAULT_DIST_1WP, DEFAULT_JOIN_DIST)
RATE_TOLERANCE = 0.01  # relative: the plant's measured step may differ from 1 / CTRL_RATE by this


class NavigatorPort(Protocol):
    """What the navigator says to the outside (the node turns it into MAVLink)."""

    def statustext(self, severity: int, text: str) -> None: ...

    def mission_current(self, seq: int, total: int, state: int, mode: int) -> None: ...

    def item_reached(self, seq: int) -> None: ...

    def rebranch(self, target_psi: float) -> float:
        """Shift the heading decoder by whole turns to within half a turn of ``target_psi``;
        the measured psi after the shift."""
        ...


class FlightLogSink(Protocol):
    """The flight log (``tailsitter.flightlog.FlightLog`` in the application), injected."""

    def step(self, t: float, xi, u, xi_d, u_ff, internals: dict | None) -> None: ...

    def event(self, t: float, message: str, level: int = 2, name: str = "tailsitter") -> None: ...

    def reference_path(self, t: float, points: np.ndarray, entity_id: str = "reference") -> None: ...

    def close(self) -> None: ...


class MissionStore(Protocol):
    """The stored mission (``MissionService``): its items and the current item."""

    items: tuple[MissionItem, ...]
    current: int


@dataclass
class MissionCheck:
    """An uploaded mission's check (``Navigator.prepare_check``): built and checked off the loop."""

    items: tuple[MissionItem, ...]
    controller: str
    path: str | None
    home_item: bool
    in_flight: bool = False  # replaces the mission flown, from sigma_d(t0) of the flight
    hold: bool = False  # lockstep: the plant is held (not answered) until the check is done
    t0: float = 0.0
    start: FlatOutput | None = None
    generation: tuple = ()  # (flight, its switch count) the start state was taken from
    ref: object | None = None
    error: Exception | None = None
    wall: float = 0.0  # s the build and check took
    path_points: tuple | None = None  # (t0, t1, positions) of its /paths line in the flight log
    state: np.ndarray | None = None  # the measured state on the launcher when it was prepared
    limits: tuple[float, float] = (DEFAULT_DIST_1WP, DEFAULT_JOIN_DIST)  # MIS_DIST_1WP, MIS_JOIN_DIST
    join: object | None = None  # the reference from the measured state (far from the mission's start)
    radius: float = DEFAULT_ACCEPTANCE_RADIUS  # NAV_ACC_RAD when it was prepared
    targets: list | None = None  # in flight: the new segment's progress targets, found off the loop
    reach: list | None = None  # in flight: its (seq, t) in order (``_reach_times``, off the loop too)
    done: bool = False  # set last, by run_check


@dataclass
class SwitchBuild:
    """A switch in flight to ``items[index:]`` (MISSION_START / resume from a loiter, a jump) whose
    reference is built off the loop (``Navigator.run_check`` in the check worker): the vehicle flies
    its current segment until it is ready; ``Navigator.poll_switch`` then switches at ``t0``."""

    items: tuple[MissionItem, ...]
    index: int
    why: str  # "start", "resume" or "jump"
    t0: float
    start: FlatOutput
    generation: tuple  # (flight, its switch count) the start state was taken from
    hold: bool = False  # lockstep: the plant is held (not answered) until it is built
    before: int = 0  # the current item before a jump (restored if the jump is refused)
    until: float | None = None  # a retry from a loiter: the flight time it gives up at (_retry)
    tries: int = 1
    ref: object | None = None
    join: object | None = None  # (unused: the worker's result fields)
    error: Exception | None = None
    wall: float = 0.0
    path_points: tuple | None = None
    radius: float = DEFAULT_ACCEPTANCE_RADIUS  # NAV_ACC_RAD when it was submitted
    targets: list | None = None  # the segment's progress targets, found off the loop
    reach: list | None = None  # its (seq, t) in order
    done: bool = False


@dataclass
class LoiterBuild:
    """The loiter a takeoff from the launch jet ``jet`` would fly, built off the loop (the check
    worker: ``loiter_from`` took 10 ms of the loop at the arming, two held inputs in real time);
    ``Navigator.prepare_release`` submits it and keeps the result. ``key``: the jet's floats."""

    key: np.ndarray
    jet: FlatOutput
    submitted: float = 0.0  # time.monotonic() when it went to the worker
    ref: object | None = None  # the loiter (the worker's result fields, as MissionCheck's)
    join: object | None = None
    error: Exception | None = None
    wall: float = 0.0
    path_points: tuple | None = None
    targets: list | None = None
    reach: list | None = None
    done: bool = False


LOITER_WAIT_S = 2.0  # s of wall time a takeoff waits on the launcher for the worker's loiter (then: here)
SWITCH_TRIES = 4  # real time: builds of one switch that may fall behind the flight before it is given up


@dataclass
class Flight:
    reference: FlightReference
    controller: Any  # a controller.base.Controller
    release_usec: int
    duration: float  # flight time (s) at which the active mission (or path) ends
    reach_times: list[tuple[int, float]]  # (seq, t) in order
    reached: int = 0  # how many of reach_times are resolved (reached by position, or missed)
    progress: Progress = field(default_factory=lambda: Progress([]))
    forced: bool = False  # FLT_DURATION set: the flight ends at ``duration`` by time
    complete: bool = False
    t: float = 0.0
    u: np.ndarray = field(default_factory=lambda: np.zeros(4))
    started: bool = True  # a mission (or the path) was started in this flight
    switches: list[dict] = field(default_factory=list)
    paths_logged: int = 0
    release_wall: float = field(default_factory=time.monotonic)  # time.monotonic() at the release

    @property
    def phase(self) -> str:
        return self.reference.current.kind


def _reach_times(wt: dict) -> list[tuple[int, float]]:
    return sorted(((s, float(t)) for s, t in wt.items()), key=lambda st: (st[1], st[0]))


def _path_points(ref: object, t0: float, t1: float) -> np.ndarray:
    """The reference's positions every 0.1 s from t0 to t1 (for the log's /paths)."""
    ts = np.append(np.arange(t0, t1, 0.1), t1)
    return np.array([ref.sigma(float(t)).p[0] for t in ts])  # type: ignore[attr-defined]


def _sampled_path(ref: object, t0: float) -> tuple[float, float, np.ndarray]:
    """(t0, t1, positions) of a mission segment's /paths line from t0, as ``_log_path`` draws it."""
    t_end = float(getattr(ref, "t_end", math.inf))
    t1 = t0 + min(t_end - t0 if math.isfinite(t_end) else 60.0, 600.0)
    return t0, t1, _path_points(ref, t0, t1)


def _loiter_turn(ref: object) -> float:
    """The time (s) of one turn of a loiter reference."""
    return 2 * math.pi * float(getattr(ref, "radius", 50.0)) / float(getattr(ref, "speed", 16.0))


class Navigator:
    def __init__(self, airframe: Airframe, control_rate: float, home: Home, mission: MissionStore,
                 params: P.ParamSource, port: NavigatorPort, log: FlightLogSink | None = None) -> None:
        self.airframe = airframe
        self.control_rate = control_rate
        self.dt = 1.0 / control_rate
        self.period_us = period_usec(control_rate)
        self.home = home
        self.mission = mission
        self.params = params
        self.port = port
        self.log = log
        self.armed = False
        self.mode = MODE_HOLD
        self.flight: Flight | None = None
        self.takeoff_requested = False
        self.controller_params: dict[str, float] | None = None
        self.controller_errors = 0
        self._ref_cache: tuple | None = None
        self._inflight: tuple | None = None  # (items, ref, t0, targets, reach): an upload checked in flight
        self._deferred: dict | None = None  # a start/resume waiting on the loiter for a feasible join
        self._retrying = False
        self._unfinished: tuple | None = None  # (flight, xi) of a computed step not yet finished
        self._next_t = 0.0  # the flight time of the step after the last computed one
        self._checked: tuple | None = None  # (items, reference) of the last check off the flight
        self._build_per_item = BUILD_PER_ITEM  # s of wall time per item, as last measured
        self._paths: dict[int, tuple] = {}  # id(ref) -> (ref, t0, t1, points) sampled off the loop
        self.realtime = False  # the plant runs by the wall clock (set by the node)
        self.last_xi: np.ndarray | None = None  # the last measured state (on the launcher too)
        self._join_cache: tuple | None = None  # (items, state, reference) of a join from the launcher
        self.land = LandDetector()  # on the ground or not, from the measured states (vtol_state.py)
        self.vtol: VtolFlight | None = None  # the flight of a VTOL mission (docs/vtol.md)
        # Set by the mission service once its check worker runs (MissionService.start_worker): a
        # switch's reference is then built there (SwitchBuild); None: built here, on the spot.
        self.submit_build: Any = None
        self._switch_build: SwitchBuild | None = None  # the one in the worker (the newest request)
        self._release_news: tuple | None = None  # (text, reference, kind) of a release not yet said
        self._release_path: tuple | None = None  # (reference, t0, kind): its /paths line, the next step
        self._loiter_cache: tuple | None = None  # (launch jet, loiter) of a takeoff (_launch_loiter)
        self._loiter_build: LoiterBuild | None = None  # the one in the worker (prepare_release)
        self.params_changed()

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

    @property
    def controller_name(self) -> str:
        return P.controller_name(self.params)

    def path_name(self) -> str | None:
        return P.path_name(self.params)

    def params_changed(self) -> None:
        """The controller's gains designed now for its parameters (not at the release: the step that
        releases the vehicle must answer within a control period). The reference cache is keyed by
        MIS_PATH and the items: nothing else changes it."""
        name = self.controller_name
        design_gains(name, self.control_rate, P.controller_options(self.params, name)["params"])

    # -- reference and mission checks -------------------------------------------------------------
    def home_item(self, items: tuple[MissionItem, ...] | list[MissionItem]) -> bool:
        """Whether ``items[0]`` is the home position (ArduPilot convention: MAVProxy's ``wp load``
        sends row 0 of a .waypoints file, the home, as seq 0): a NAV_WAYPOINT in frame GLOBAL
        within 1 m of home and 1 m of its altitude, followed by more items. It is then not flown."""
        if len(items) < 2:
            return False
        it = items[0]
        if it.command != MAV_CMD_NAV_WAYPOINT or it.frame not in (
                mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            return False
        north, east, down = geodetic_to_ned(it.lat, it.lon, it.z, self.home)
        return math.hypot(north, east) < 1.0 and abs(down) < 1.0

    def reference(self) -> object | None:
        """The reference to fly: the analytic path (MIS_PATH > 0) or the mission's."""
        key = (self.path_name(), self.mission.items)
        if self._ref_cache is not None and self._ref_cache[0] == key:
            return self._ref_cache[1]
        ref: object | None = None
        if key[0] is not None:
            ref = get_path(key[0])
        elif self.mission.items:
            try:
                ref = build_reference(self.mission.items, self.home, self.airframe,
                                      home_item=self.home_item(self.mission.items))
            except MissionError:
                ref = None
        self._ref_cache = (key, ref)
        return ref

    def setpoint(self) -> FlatOutput | None:
        """sigma_d now: of the flight, or at t = 0 of the reference it would fly."""
        ref = self.flight.reference if self.flight else self.reference()
        if ref is None:
            return None
        return ref.sigma(self.flight.t if self.flight else 0.0)  # type: ignore[attr-defined]

    def check_mission(self, items: tuple[MissionItem, ...]) -> None:
        """Raise MissionError when ``items`` cannot be flown (the upload is then rejected); the
        check of ``prepare_check`` / ``run_check`` / ``accept_check`` in one go, on this thread."""
        check = self.prepare_check(items)
        self.run_check(check)
        if not self.accept_check(check):  # (only a real-time flight moves on meanwhile)
            raise MissionError(None, "the flight passed the mission's start point during its check")

    def _flying_mission(self) -> bool:
        f = self.flight
        return f is not None and self.armed and self.in_mission and f.phase == MISSION

    def prepare_check(self, items: tuple[MissionItem, ...], lead_scale: float = 1.0) -> MissionCheck:
        """The check of an uploaded mission, to ``run_check`` off the loop (it builds the reference).

        Flying a mission in Mission mode, the new mission replaces it from t0, built from the
        current reference's state sigma_d(t0): in lockstep t0 is the next step (the HIL service holds
        the plant until the check is done, so flight time stands still: ``MissionCheck.hold``); in
        real time the flight goes on, so t0 is where it is expected to be when the check is done
        (the build time per item measured so far, times the flight's pace, times ``lead_scale``).
        Elsewhere the reference is built from the plan's start, as the release will fly it."""
        self._inflight = None
        check = MissionCheck(tuple(items), self.controller_name, self.path_name(), self.home_item(items))
        f = self.flight
        if self._flying_mission():
            assert f is not None
            lead = self._lead(len(items), f) * lead_scale if self.realtime else 0.0
            check.t0 = f.t + self.dt * max(1, math.ceil(lead / self.dt))
            check.start = f.reference.sigma(check.t0)
            check.generation = (id(f), len(f.switches))
            check.in_flight, check.hold = True, not self.realtime
        elif f is None:
            check.state = None if self.last_xi is None else self.last_xi.copy()
        check.limits = (self._param("MIS_DIST_1WP", DEFAULT_DIST_1WP),
                        self._param("MIS_JOIN_DIST", DEFAULT_JOIN_DIST))
        check.radius = self._param("NAV_ACC_RAD", DEFAULT_ACCEPTANCE_RADIUS)
        return check

    def _param(self, name: str, default: float) -> float:
        try:
            return float(self.params.get(name))
        except KeyError:  # a table without it (an older parameter set)
            return default

    def _lead(self, n_items: int, f: Flight) -> float:
        """Flight seconds expected to pass while ``n_items`` items are checked (real time)."""
        elapsed = time.monotonic() - f.release_wall
        pace = f.t / elapsed if elapsed > 1.0 and f.t > 0 else 1.0
        return 1.5 * (BUILD_S0 + self._build_per_item * n_items) * pace + 0.25

    def run_check(self, check: MissionCheck | SwitchBuild | LoiterBuild) -> None:
        """Build and check (any thread: it reads only ``check``, the airframe and home)."""
        if isinstance(check, SwitchBuild):
            self._run_switch_build(check)
            return
        if isinstance(check, LoiterBuild):
            self._run_loiter_build(check)
            return
        wall = time.monotonic()
        try:
            if check.in_flight:
                items = check.items
                check.ref = mission_from(items, max(0, int(check.home_item)), self.home, self.airframe,
                                         check.start, check.t0)  # type: ignore[arg-type]
                self._check_inverse(check.controller, check.ref, check.t0)
                check.reach, check.targets = self._targets(check.items, check.ref, check.radius)
            elif check.path is None:
                self._check_distance(check.items, check.home_item, check.state, check.limits[0])
                check.ref = build_reference(check.items, self.home, self.airframe, home_item=check.home_item)
                check.join = self._build_join(check.items, check.home_item, check.ref, check.state,
                                              check.limits[1])
                flown = check.join if check.join is not None else check.ref
                self._check_inverse(check.controller, flown, flown.t0)  # type: ignore[attr-defined]
            if check.ref is not None and self.log is not None:  # its /paths line, as _log_path draws it
                check.path_points = _sampled_path(check.ref, check.t0 if check.in_flight else 0.0)
        except Exception as exc:  # noqa: BLE001 - reported by accept_check, on the loop
            check.error = exc
        check.wall = time.monotonic() - wall
        check.done = True

    def accept_check(self, check: MissionCheck) -> bool:
        """On the loop, once ``check.done``: MissionError if the mission cannot be flown; False if the
        flight moved on meanwhile (a switch, a mode change, or past t0 in real time: prepare again);
        True: ``mission_changed`` flies (or stores) it."""
        if check.error is not None:
            if isinstance(check.error, MissionError):
                raise check.error
            raise MissionError(None, f"check failed: {type(check.error).__name__}: {check.error}",
                               mavlink.MAV_MISSION_ERROR)
        if len(check.items) >= 100 and check.ref is not None:  # (a short mission's cost is its fixed part)
            self._build_per_item = max(0.001, (check.wall - BUILD_S0) / len(check.items))
        if check.path_points is not None:
            self._keep_path(check.ref, check.path_points)
        f = self.flight
        if check.in_flight:
            if f is None or not self._flying_mission() or (id(f), len(f.switches)) != check.generation:
                return False
            if f.t + self.dt > check.t0 + 1e-9:
                return False
            self._inflight = (check.items, check.ref, check.t0, check.targets, check.reach)
        elif self._flying_mission():
            return False
        else:
            self._checked = (check.items, check.ref, check.state, check.join)
        return True

    # -- far missions: the first item's distance, the join from the launcher ------------------------
    def _check_distance(self, items: tuple[MissionItem, ...], home_item: bool, state: np.ndarray | None,
                        limit: float) -> None:
        check_first_distance(items, self.home, home_item, state, limit)

    def _build_join(self, items: tuple[MissionItem, ...], home_item: bool, ref: object,
                    xi: np.ndarray | None, join_dist: float) -> object | None:
        return build_join(items, self.home, self.airframe, home_item, ref, xi, join_dist)

    def _joined(self, ref: object, xi: np.ndarray) -> object:
        """What the release flies from ``xi``: the mission's reference, or its join from ``xi``
        (the one checked at the upload when the launch state is the same, else built now)."""
        items = self.mission.items
        if not needs_join(ref, xi, self._param("MIS_JOIN_DIST", DEFAULT_JOIN_DIST)):
            return ref
        c = self._join_cache
        if c is not None and c[0] == items and start_offset(c[2], xi)[0] < 0.5 and \
                start_offset(c[2], xi)[1] < 0.5:
            return c[2]
        join = self._build_join(items, self.home_item(items), ref, xi, -1.0)
        self._check_inverse(self.controller_name, join, 0.0)
        self._join_cache = (items, xi.copy(), join)
        return join

    def _check_inverse(self, controller: str, ref, t0: float) -> None:
        """MissionError when the controller's inverse is singular along the mission."""
        hit = singular_point(controller, ref, self.airframe, t0, ref.t_end)
        if hit is not None:
            t, why = hit
            seq = ref.item_at(t) if hasattr(ref, "item_at") else None
            raise MissionError(seq, f"{controller} cannot fly it: {why} at "
                               f"t = {t - t0:.2f} s; choose csfl or the other DFL")

    def _first_flown(self, items: tuple[MissionItem, ...] | list[MissionItem], index: int) -> int:
        return max(index, 1) if self.home_item(items) else index

    # -- requests: arm, mode, takeoff ---------------------------------------------------------------
    def arm_refusal(self, link_alive: bool, has_state: bool, step_usec: float | None = None) -> str | None:
        """Why arming is refused now (None: it is not); ``link_alive``: plant states arrive,
        ``has_state``: one was received; ``step_usec``: the plant's step measured from time_usec
        (``HilService.step_usec``, None while not measured)."""
        if not link_alive:
            return "no plant state on the HIL link"
        if self.flight is None and self.reference() is None and not has_state:
            return "no mission to fly (upload one first)"
        if self.flight is not None:
            return None
        why = self._rate_refusal(step_usec) or self._launch_refusal()
        if why is not None:
            return why
        path = self.path_name()
        if path is not None:
            why = allocation_error(self.controller_name, path)
            if why is not None:  # table III: the controller's inverse is singular on this path
                return why.split(";")[0]
        return None

    def _rate_refusal(self, step_usec: float | None) -> str | None:
        """The plant's step against CTRL_RATE (both must be the same: the controller's gains and
        the reference clock assume it)."""
        want = 1e6 / self.control_rate
        if step_usec is None:  # fewer than 8 agreeing states yet (the launcher streams at its rate)
            return None
        if abs(step_usec - want) > RATE_TOLERANCE * want:
            return (f"the plant steps every {step_usec:.0f} us ({1e6 / step_usec:.4g} Hz), the controller "
                    f"runs at CTRL_RATE = {self.control_rate:g} Hz ({want:.0f} us): start both at one "
                    "rate (tailsitter sitl --rate / tailsitter controller --rate)")
        return None

    def _launch_refusal(self) -> str | None:
        """The measured launch state against the mission: the frame check, the first item's
        distance (MIS_DIST_1WP) and the join from the launcher (built and checked now)."""
        xi = self.last_xi
        if xi is None:
            return None
        bad = frame_disagreement(xi, self.airframe)
        if bad is not None:
            what = "nose (body x)" if bad[0] == "nose" else "body z axis"
            return (f"the plant's state disagrees with itself: its {what} is {math.degrees(bad[1]):.0f} deg "
                    "from where steady flight at its velocity puts it; the plant and the controller do not "
                    "share a world frame (docs/conventions.md: ENU/NED, FLU/FRD on the wire)")
        if self.path_name() is not None or not self.mission.items:
            return None
        items = self.mission.items
        ref = self.reference()
        try:
            limit = self._param("MIS_DIST_1WP", DEFAULT_DIST_1WP)
            self._check_distance(items, self.home_item(items), xi, limit)
            if ref is not None:
                self._joined(ref, xi)
        except MissionError as exc:
            return str(exc)
        return None

    def set_armed(self, armed: bool) -> None:
        if armed == self.armed:
            return
        self.armed = armed
        if armed:
            self.port.statustext(mavlink.MAV_SEVERITY_INFO, "Armed" + (
                "" if self.in_mission or self.flight else ": on the launcher until Mission starts"))
            self.prepare_release()  # (a takeoff may follow at once: before any tick)
        else:
            self.takeoff_requested = False
            self.port.statustext(mavlink.MAV_SEVERITY_WARNING if self.flight else mavlink.MAV_SEVERITY_INFO,
                                 "Disarmed" + (" in flight: motors off" if self.flight else ""))

    def set_mode(self, mode: str) -> bool:
        f = self.flight
        if mode == self.mode:
            return True
        if mode == MODE_MISSION and f is None and self.reference() is None:
            self.port.statustext(mavlink.MAV_SEVERITY_ERROR, "Mission start denied: no mission uploaded")
            return False
        flying = f is not None and self.armed
        if mode == MODE_MISSION and f is not None and flying and f.phase == LOITER and not self.resume():
            return False
        if mode == MODE_HOLD and f is not None and flying and f.phase != LOITER and not self.pause():
            return False
        self.mode = mode
        self.port.statustext(mavlink.MAV_SEVERITY_INFO, f"Mode {mode.capitalize()}")
        return True

    def takeoff(self, link_alive: bool) -> str | None:
        """MAV_CMD_NAV_TAKEOFF: release from the launcher into a loiter; the refusal, or None."""
        if self.flight is not None:
            return "already in flight"
        if not self.armed:
            return "arm first"
        if not link_alive:
            return "no plant state on the HIL link"
        self.takeoff_requested = True
        return None

    # -- switches in flight (missions/flight.py) --------------------------------------------
    def _switch(self, ref: object, kind: str, t0: float, why: str, targets: list | None = None,
                reach: list | None = None) -> None:
        """Fly ``ref`` from ``t0``; ``targets`` and ``reach``: its progress, found off the loop (1,000
        items' sort and positions are milliseconds the loop need not spend), else found here."""
        f = self.flight
        assert f is not None
        f.reference.switch(t0, ref, kind)
        if kind == MISSION:
            f.reach_times = reach if reach is not None else _reach_times(getattr(ref, "waypoint_times", {}))
            f.reached = 0
            f.progress = (Progress(targets) if targets is not None  # (found off the loop)
                          else self._progress_of(f.reach_times, ref, kind))
            f.duration = float(getattr(ref, "t_end", math.inf))
            f.forced = False
            f.complete = False
            f.started = True
        else:
            f.reach_times, f.reached = [], 0
            f.progress = Progress([])
        u = None
        try:
            u = flat_input(ref.sigma(t0), self.airframe)  # type: ignore[attr-defined]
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
        if self.vtol is not None:  # a VTOL mission has no hold reference yet (docs/vtol.md)
            self.port.statustext(mavlink.MAV_SEVERITY_ERROR, "Pause denied: hold is not supported during a "
                                 "VTOL mission (it flies on to its landing)")
            return False
        self._deferred = None
        if f.complete:  # already on the mission's terminal loiter
            return True
        t0 = f.t + self.dt
        try:
            ref = loiter_from(f.reference.sigma(t0), t0, self.airframe)
        except MissionError as exc:
            self.port.statustext(mavlink.MAV_SEVERITY_ERROR, f"Pause denied: {exc}")
            return False
        self._switch(ref, LOITER, t0, "pause")
        self.port.statustext(mavlink.MAV_SEVERITY_INFO, f"Paused at item {self.mission.current}: loitering")
        return True

    def resume(self) -> bool:
        """Fly the remaining items from the current reference state (Mission / DO_PAUSE_CONTINUE 1)."""
        f = self.flight
        assert f is not None
        items = self.mission.items
        if not items:
            self.port.statustext(mavlink.MAV_SEVERITY_ERROR, "Mission start denied: no mission uploaded")
            return False
        if f.complete:  # nothing left: keep loitering (MISSION_SET_CURRENT flies it again)
            return True
        return self._fly_items(items, self.mission.current, "resume" if f.started else "start")

    def _fly_items(self, items: tuple[MissionItem, ...], index: int, why: str,
                   until: float | None = None) -> bool:
        """Switch to ``items[index:]`` from the current reference state. From a loiter, a join that
        is not feasible now (the item behind, a sharp turn) is retried every RETRY_DT s of flight
        while the loiter goes on, for one turn at most (``_retry``); elsewhere it is refused.

        With a check worker (``submit_build``) the reference is built there (``SwitchBuild``): the
        vehicle flies its current segment until ``poll_switch`` switches to it (lockstep: the plant
        is held meanwhile, so t0 is the next step as on the spot; real time: t0 ahead by the build
        time expected); the answer (accepted) comes at once and a refusal follows as a text."""
        f = self.flight
        assert f is not None
        index = self._first_flown(items, index)
        if self.submit_build is not None and 0 <= index < len(items):
            self._submit_switch(SwitchBuild(items, index, why, 0.0, f.reference.sigma(f.t), (),
                                            before=self.mission.current, until=until))
            return True
        t0 = f.t + self.dt
        try:
            ref = mission_from(items, index, self.home, self.airframe, f.reference.sigma(t0), t0)
        except MissionError as exc:
            return self._switch_refused(items, index, why, t0, str(exc), until)
        self._switched(index, why, ref, t0)
        return True

    def _switch_refused(self, items: tuple[MissionItem, ...], index: int, why: str, t0: float, error: str,
                        until: float | None) -> bool:
        """A switch whose reference cannot be built: deferred on a loiter (start, resume), else refused."""
        f = self.flight
        assert f is not None
        if f.phase == LOITER and why in ("start", "resume"):
            first = until is None
            self._deferred = {"items": items, "index": index, "why": why, "next": t0 + RETRY_DT,
                              "until": t0 + _loiter_turn(f.reference.current.ref) if first else until,
                              "error": error}
            if first and not self._retrying:
                self.port.statustext(mavlink.MAV_SEVERITY_INFO, f"Mission {why}: loitering until "
                                     f"item {index} can be joined smoothly")
            return True
        self.port.statustext(mavlink.MAV_SEVERITY_ERROR, f"Mission {why} denied: {error}")
        return False

    def _switched(self, index: int, why: str, ref: object, t0: float, targets: list | None = None,
                  reach: list | None = None) -> None:
        self._deferred = None
        self.mission.current = index
        self._switch(ref, MISSION, t0, why, targets, reach)
        self.port.statustext(mavlink.MAV_SEVERITY_INFO, f"Mission {why} at item {index}, t = {t0:.3f} s")

    # -- switches built off the loop (SwitchBuild) -------------------------------------------------
    def _submit_switch(self, job: SwitchBuild) -> None:
        f = self.flight
        assert f is not None
        lead = 0.0
        if self.realtime:
            lead = self._lead(len(job.items) - job.index, f) * 2.0 ** (job.tries - 1)
        job.t0 = f.t + self.dt * max(1, math.ceil(lead / self.dt))
        job.start = f.reference.sigma(job.t0)
        job.generation = (id(f), len(f.switches))
        job.hold = not self.realtime
        job.radius = self._param("NAV_ACC_RAD", DEFAULT_ACCEPTANCE_RADIUS)
        self._switch_build = job
        self.submit_build(job)

    def _run_switch_build(self, job: SwitchBuild) -> None:
        """In the worker: the switch's reference and its /paths line."""
        wall = time.monotonic()
        try:
            job.ref = mission_from(job.items, job.index, self.home, self.airframe, job.start, job.t0)
            job.reach, job.targets = self._targets(job.items, job.ref, job.radius)
            if self.log is not None:
                job.path_points = _sampled_path(job.ref, job.t0)
        except Exception as exc:  # noqa: BLE001 - reported by poll_switch, on the loop
            job.error = exc
        job.wall = time.monotonic() - wall
        job.done = True

    def holds_plant(self) -> bool:
        """Whether a lockstep plant is held while a switch's reference is built."""
        job = self._switch_build
        return job is not None and job.hold

    def poll_switch(self) -> None:
        """On the loop (the mission service's tick, after the worker's poll): fly a switch built, or
        build it again further ahead (real time, the flight got there first), or say it is refused."""
        job = self._switch_build
        if job is None or not job.done:
            return
        self._switch_build = None
        f = self.flight
        if (f is None or (id(f), len(f.switches)) != job.generation or job.items != self.mission.items
                or not (self.armed and self.in_mission)):
            return  # the flight moved on meanwhile (a switch, Hold, a new mission): not flown
        error = None if job.error is None else str(job.error)
        if error is None and f.t + self.dt > job.t0 + 1e-9:  # (real time only: lockstep held the plant)
            if job.tries < SWITCH_TRIES:
                job.tries, job.done, job.ref = job.tries + 1, False, None
                self._submit_switch(job)
                return
            error = f"its reference was not built before the flight got there ({job.tries} tries)"
        if error is not None:
            if job.why == "jump":
                self.mission.current = job.before
            ok = self._switch_refused(job.items, job.index, job.why, job.t0, error, job.until)
            if not ok and job.why != "jump":
                self.mode = MODE_HOLD
            self.send_mission_current()
            return
        if job.path_points is not None:
            self._keep_path(job.ref, job.path_points)
        self._switched(job.index, job.why, job.ref, job.t0, job.targets, job.reach)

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
            self.port.statustext(mavlink.MAV_SEVERITY_ERROR, f"Mission {d['why']} failed after a loiter "
                                 f"turn: {d['error']}")
            self.send_mission_current()
            return
        d["next"] = f.t + RETRY_DT
        self._deferred = None
        self._retrying = True
        try:
            ok = self._fly_items(d["items"], d["index"], d["why"], until=d["until"])
        finally:
            self._retrying = False
        if not ok and self._deferred is None:
            self.mode = MODE_HOLD
        elif self._deferred is not None:  # still not feasible: keep the first give-up time
            self._deferred["until"] = d["until"]

    # -- events from the mission service and the HIL link ---------------------------------------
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
        self.vtol = None
        self.land = LandDetector()
        self.armed = False
        self.takeoff_requested = False
        self.mode = MODE_HOLD
        self.port.statustext(mavlink.MAV_SEVERITY_WARNING, "Plant restarted: on the launcher, disarmed"
                             + (" (flight ended)" if was_flying else ""))
        self.send_mission_current()

    def mission_changed(self) -> None:
        """A mission was stored (or cleared): in flight, fly it now (checked in ``check_mission``)."""
        self._ref_cache = None
        self._join_cache = None
        checked, self._checked = self._checked, None
        if checked is not None and checked[0] == self.mission.items and self.path_name() is None:
            self._ref_cache = ((None, self.mission.items), checked[1])  # built off the loop: not again
            if checked[3] is not None:
                self._join_cache = (checked[0], checked[2], checked[3])
        f = self.flight
        pending, self._inflight = self._inflight, None
        if f is not None and pending is not None and pending[0] == self.mission.items:
            _, ref, t0, targets, reach = pending  # a new mission uploaded in flight: flown now, from item 0
            self.mission.current = self._first_flown(self.mission.items, 0)
            self._switch(ref, MISSION, t0, "upload", targets, reach)
            self.port.statustext(mavlink.MAV_SEVERITY_INFO, f"New mission flown from item "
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
        self.port.mission_current(*self.mission_progress())

    # -- the control step (one per plant state) ----------------------------------------------------
    def control(self, usec: int, xi: np.ndarray) -> np.ndarray | None:
        """The input for the state at ``usec``; None while the actuators are not live (``compute``
        then ``finish_step``)."""
        u = self.compute(usec, xi)
        self.finish_step()
        return u

    def compute(self, usec: int, xi: np.ndarray) -> np.ndarray | None:
        """The input for the state at ``usec`` and nothing else: the HIL service sends it, then calls
        ``finish_step`` (the log, the mission progress, a join retry) off the critical path."""
        self._unfinished = None
        self.last_xi = xi
        self.land.update(usec * 1e-6, xi)
        if not self.live:
            return None
        f = self.flight
        if f is None:
            f = self._start_flight(usec, xi)
            if f is None:
                return None
            xi = self._rebranch(f, xi)
        f.t = self._flight_time(f, usec)
        self._next_t = self._flight_time(f, usec + self.period_us)
        if self.vtol is not None and self.vtol.landed_at is not None:  # landed: idle, the law is not run
            self._unfinished = (f, xi)
            return self.vtol.output(f.t, xi, True, f.u)
        try:
            u = np.ascontiguousarray(f.controller.step(f.t, xi), dtype=np.float64)
            if u.shape != (4,) or not all_finite(u):
                raise ValueError(f"controller output {u!r} is not 4 finite numbers")
            f.u = u
        except (ValueError, ArithmeticError) as exc:  # hold the last input, say so once
            self.controller_errors += 1
            if self.controller_errors == 1:
                self.port.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Controller error: {exc}")
        self._unfinished = (f, xi)
        return f.u if self.vtol is None else self.vtol.output(f.t, xi, self.land.landed, f.u)

    def _flight_time(self, f: Flight, usec: int) -> float:
        """The flight time of the state at ``usec``: a whole number of control periods after the
        release (k * dt, the same float at every call), else as stamped."""
        k, rest = divmod(usec - f.release_usec, self.period_us)
        return k * self.dt if rest == 0 else (usec - f.release_usec) * 1e-6

    def finish_step(self) -> None:
        """After the input of the last ``compute`` was sent: prepare the next step's reference
        (``HoldCompensation.prepare``, sigma_d(t + dt) in the reference's memo), log the step, report
        progress, retry a deferred join (from the next step on)."""
        self._announce_release()
        if self._unfinished is None:
            return
        f, xi = self._unfinished
        self._unfinished = None
        try:  # (an error here is the next step's to raise and report: it computes them itself then)
            prepare = getattr(f.controller, "prepare", None)
            if prepare is not None:
                prepare(self._next_t)
            f.reference.sigma(self._next_t)  # the law's sigma_d at the next step (lockstep: the next state)
        except (ValueError, ArithmeticError):
            pass
        if self.log is not None:
            self._log_step(f, xi)
        self._vtol_finish(f)  # (first: the disarm after a landing completes the mission in _progress)
        self._progress(f, xi)
        self._retry(f)

    def _rebranch(self, f: Flight, xi: np.ndarray) -> np.ndarray:
        """At the release: psi on the branch of the reference's psi_d(0) (whole turns, once)."""
        target = float(f.reference.sigma(0.0).psi[0])
        if abs(float(xi[3]) - target) <= math.pi:
            return xi
        xi = np.array(xi, dtype=float)
        xi[3] = self.port.rebranch(target)
        return xi

    def _launch_jet(self, xi: np.ndarray) -> FlatOutput:
        """The flat state the loiter after a takeoff starts from: the start of the path or mission
        the launcher was set up for, when the vehicle is there; else the measured state's jet."""
        ref = self.reference()
        if ref is not None:
            s0 = ref.sigma(0.0)  # type: ignore[attr-defined]
            if float(np.linalg.norm(np.asarray(s0.p[0]) - xi[0:3])) < LAUNCH_RADIUS:
                return s0
        return jet_of_state(xi)

    @staticmethod
    def _jet_key(jet: FlatOutput) -> np.ndarray:
        return np.concatenate([np.ravel(np.asarray(jet.p, dtype=float)),
                               np.ravel(np.asarray(jet.psi, dtype=float))])

    def _launch_loiter(self, xi: np.ndarray) -> object:
        """The loiter a takeoff from ``xi`` flies: ``loiter_from`` the launch jet, kept for the next
        release from the same jet (the same floats: built from the same numbers): the one the check
        worker built when it is back (``prepare_release``), else built here."""
        jet = self._launch_jet(xi)
        key = self._jet_key(jet)
        self._take_loiter_build()
        c = self._loiter_cache
        if c is not None and np.array_equal(c[0], key):
            return c[1]
        loiter = loiter_from(jet, 0.0, self.airframe)
        self._loiter_cache = (key, loiter)
        return loiter

    def _loiter_pending(self, xi: np.ndarray) -> bool:
        """Whether the check worker is still building the loiter of this launch state (for at most
        LOITER_WAIT_S): the takeoff then waits on the launcher for it (the plant's states answered,
        idle, no flight step lost) rather than build it in the release step, 6 ms before its answer
        (a held input in flight, real time)."""
        self._take_loiter_build()
        job = self._loiter_build
        if job is None or time.monotonic() > job.submitted + LOITER_WAIT_S:
            return False
        try:
            return bool(np.array_equal(job.key, self._jet_key(self._launch_jet(xi))))
        except (ValueError, ArithmeticError):
            return False

    def _take_loiter_build(self) -> None:
        """Keep the worker's loiter once it is back (an error: the takeoff builds it, and says why)."""
        job = self._loiter_build
        if job is None or not job.done:
            return
        self._loiter_build = None
        if job.error is None and job.ref is not None:
            self._loiter_cache = (job.key, job.ref)
            if job.path_points is not None:
                self._keep_path(job.ref, job.path_points)

    def _run_loiter_build(self, job: LoiterBuild) -> None:
        """In the worker: the takeoff's loiter from the launch jet."""
        wall = time.monotonic()
        try:
            job.ref = loiter_from(job.jet, 0.0, self.airframe)
            if self.log is not None:  # its /paths line, as _log_path draws it (one turn: 3.5 ms of the loop)
                t1 = float(getattr(job.ref, "t_entry", 0.0)) + _loiter_turn(job.ref)
                job.path_points = (0.0, t1, _path_points(job.ref, 0.0, t1))
        except Exception as exc:  # noqa: BLE001 - the takeoff builds it again and reports it
            job.error = exc
        job.wall = time.monotonic() - wall
        job.done = True

    def prepare_release(self) -> None:
        """Armed on the launcher in Hold: have the loiter a takeoff would fly built before the
        takeoff (at the arming, and from the tick after a new launch state), not in the step that
        releases the vehicle (4.5-10 ms of its answer). With a check worker it is built there, the
        loop answering the plant meanwhile; without one, here (the vehicle is not live yet)."""
        self._take_loiter_build()
        if self.flight is not None or not self.armed or self.in_mission or self.last_xi is None:
            return
        try:
            if self.submit_build is None:
                self._launch_loiter(self.last_xi)
                return
            jet = self._launch_jet(self.last_xi)
            key = self._jet_key(jet)
            c, job = self._loiter_cache, self._loiter_build
            built = c is not None and np.array_equal(c[0], key)
            building = job is not None and np.array_equal(job.key, key)
            if built or building:
                return  # for this launch state
            self._loiter_build = LoiterBuild(key, jet, submitted=time.monotonic())
            self.submit_build(self._loiter_build)
        except (MissionError, ValueError, ArithmeticError):
            pass  # the takeoff's to report, if one comes

    def _release_reference(self, xi: np.ndarray) -> tuple[object, str] | None:
        """What the release flies: the mission (or path) in Mission mode, else a loiter."""
        if self.in_mission:
            ref = self.reference()
            if ref is None:
                return None
            if self.path_name() is not None:
                return ref, PATH
            try:  # from the measured launch state when the vehicle is not at the mission's start
                joined = self._joined(ref, xi)
            except MissionError as exc:
                self.port.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Release denied: {exc}")
                self.set_armed(False)
                return None
            if joined is not ref:
                dp, dv = start_offset(ref, xi)
                self.port.statustext(mavlink.MAV_SEVERITY_INFO, f"Joining the mission from the launch state "
                                     f"({dp:.1f} m, {dv:.1f} m/s from its start)")
            return joined, MISSION
        if self._loiter_pending(xi):
            return None  # on the launcher a moment more (a takeoff right after the arming)
        try:
            return self._launch_loiter(xi), LOITER
        except MissionError as exc:
            self.port.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Takeoff: {exc}")
            self.set_armed(False)
            return None

    def _start_flight(self, usec: int, xi: np.ndarray) -> Flight | None:
        name = self.controller_name
        released = self._release_reference(xi)
        if released is None:
            return None
        ref, kind = released
        fref = FlightReference(ref, kind, dt=self.dt)
        opts = P.controller_options(self.params, name)
        try:
            ctrl = make_controller(name, fref, self.airframe, self.control_rate, **opts)
        except (NotImplementedError, KeyError, ValueError) as exc:
            self.port.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Controller {name}: {exc}")
            self.set_armed(False)
            return None
        self.controller_params = dict(opts.get("params", {}))
        self.takeoff_requested = False
        self.vtol = VtolFlight(ref) if isinstance(ref, VtolReference) else None
        if kind == LOITER:
            self.flight = Flight(fref, ctrl, usec, math.inf, [], started=False)
            text = f"Released from the launcher into a loiter: {name}"
        else:
            forced = float(self.params.get("FLT_DURATION"))
            duration = forced or float(getattr(ref, "duration", 10.0))
            reach = self._planned_reach_times(ref, kind, duration)
            self.flight = Flight(fref, ctrl, usec, duration, reach, forced=forced > 0)
            self.flight.progress = self._progress_of(reach, ref, kind)
            self.mission.current = reach[0][0] if reach else 0
            text = f"Released from the launcher: {name}, {duration:g} s"
        self._release_news = (text, ref, kind)  # said by finish_step, after the first answer
        return self.flight

    def _announce_release(self) -> None:
        """The release's STATUSTEXT and MISSION_CURRENT once the release step's input has left
        (``finish_step``), and its path on /paths one step later (sampled here when the check did
        not: 2 ms, which after the release step's own 5.8 ms delayed the next answer past its tick)."""
        path, self._release_path = self._release_path, None
        if path is not None:
            self._log_path(*path)
        news, self._release_news = self._release_news, None
        if news is None:
            return
        text, ref, kind = news
        self.port.statustext(mavlink.MAV_SEVERITY_INFO, text)
        self.send_mission_current()
        self._release_path = (ref, 0.0, kind)

    def _planned_reach_times(self, ref: object, kind: str, duration: float) -> list[tuple[int, float]]:
        """(seq, t) of each item: the mission reference's waypoint times, or for an analytic path
        the items spread evenly over the flight; none after ``duration``."""
        wt = getattr(ref, "waypoint_times", None)
        if isinstance(wt, dict) and kind == MISSION:
            reach = _reach_times(wt)
        else:
            n = len(self.mission.items)
            reach = [(i, duration * (i + 1) / n) for i in range(n)]
        return [(s, min(t, duration)) for s, t in reach]

    def _targets(self, items: tuple[MissionItem, ...], ref: object, radius: float) -> tuple[list, list]:
        """A mission segment's (seq, t) in order and its progress targets (as ``_progress_of``; any
        process: the check worker finds them, 1,000 item positions are milliseconds the loop need
        not spend)."""
        home_seq = items[0].seq if self.home_item(items) else None
        reach = _reach_times(getattr(ref, "waypoint_times", {}))
        return reach, targets_of(reach, items, self.home, ref, radius, home_seq=home_seq)

    def _progress_of(self, reach: list[tuple[int, float]], ref: object, kind: str) -> Progress:
        """The position targets of a segment's items (missions/progress.py)."""
        items = self.mission.items
        home_seq = items[0].seq if self.home_item(items) else None
        radius = self._param("NAV_ACC_RAD", DEFAULT_ACCEPTANCE_RADIUS)
        return Progress(targets_of(reach, items, self.home, ref, radius, on_path=kind == PATH,
                                   home_seq=home_seq))

    def _progress(self, f: Flight, xi: np.ndarray) -> None:
        """Items reached by the measured position (MISSION_ITEM_REACHED, MISSION_CURRENT), and the
        mission's end: its last item reached; an analytic path's end with the vehicle within the
        radius of its end point; or FLT_DURATION passed (a flight of a set length)."""
        if f.phase == LOITER:
            return
        events = f.progress.update(f.t, np.asarray(xi[0:3], dtype=float))
        for ev in events:
            self._report(ev)
        f.reached = f.progress.index
        nxt = f.progress.current_seq()
        if nxt is not None:
            self.mission.current = nxt
        changed = bool(events)
        if not f.complete:
            why = self._end_reason(f, xi)
            if why is not None:
                f.complete = changed = True
                self.port.statustext(mavlink.MAV_SEVERITY_INFO, f"Mission complete at t = {f.t:.3f} s: {why}")
        if changed:
            self.send_mission_current()

    def _report(self, ev: Event) -> None:
        if ev.kind == "reached":
            self.port.item_reached(ev.seq)
        elif ev.kind == "missed":
            self.port.statustext(mavlink.MAV_SEVERITY_WARNING, f"Mission: item {ev.seq} missed: the vehicle "
                                 f"reached item {ev.by} {ev.distance:.1f} m from it (acceptance radius "
                                 f"{ev.radius:g} m)")
        elif ev.kind == "late":
            self.port.statustext(mavlink.MAV_SEVERITY_WARNING, f"Mission: item {ev.seq} not reached at "
                                 f"t = {ev.t:.2f} s: the vehicle is {ev.distance:,.1f} m from it "
                                 f"(acceptance radius {ev.radius:g} m)")

    def _end_reason(self, f: Flight, xi: np.ndarray) -> str | None:
        """Why the mission is complete now, or None."""
        if self.vtol is not None:
            return self._vtol_end_reason()
        if f.forced:
            if f.t < f.duration - 1e-9:
                return None
            return f"the flight length FLT_DURATION = {f.duration:g} s passed"
        if f.phase == PATH:
            if f.t < f.duration - 1e-9:
                return None
            end = np.asarray(f.reference.sigma(f.duration).p[0], dtype=float)
            d = float(np.linalg.norm(xi[0:3] - end))
            radius = self._param("NAV_ACC_RAD", DEFAULT_ACCEPTANCE_RADIUS)
            if d > radius:
                return None
            return f"the path's reference ended with the vehicle {d:.2f} m from its end (radius {radius:g} m)"
        if f.progress.last_reached:
            last = f.progress.targets[-1]
            return f"the last item {last.seq} was reached"
        return None

    # -- the flight log ---------------------------------------------------------------------------
    def _log_step(self, f: Flight, xi: np.ndarray) -> None:
        sigma = f.reference.sigma(f.t)
        try:
            xi_d = flat_state(sigma, self.airframe)
            u_ff = flat_input(sigma, self.airframe)
        except SingularFlatMapError:
            xi_d, u_ff = None, None
        value = getattr(f.controller, "internals", None)
        internals = value() if callable(value) else value
        if self.log is not None:
            self.log.step(f.t, xi, f.u, xi_d, u_ff, internals if isinstance(internals, dict) else None)

    def _keep_path(self, ref: object, points: tuple) -> None:
        """Keep a reference's /paths line sampled off the loop, (t0, t1, positions), for ``_log_path``
        (the last few: a loiter kept for the release, a check's, a switch's)."""
        if len(self._paths) >= 4:
            del self._paths[next(iter(self._paths))]
        self._paths[id(ref)] = (ref, *points)

    def _log_path(self, ref: object, t0: float, kind: str) -> None:
        """The new segment's path on /paths (entity ``reference``, then ``reference/N``)."""
        f = self.flight
        if self.log is None or f is None:
            return
        if kind == LOITER:
            t1 = float(getattr(ref, "t_entry", t0)) + _loiter_turn(ref)
        else:
            t1 = t0 + min(f.duration - t0 if math.isfinite(f.duration) else 60.0, 600.0)
        ready = self._paths.get(id(ref))  # sampled off the loop (by the check worker)
        pts = ready[3] if ready is not None and ready[1:3] == (t0, t1) else _path_points(ref, t0, t1)
        self.log.reference_path(t0, pts, f"reference/{f.paths_logged}" if f.paths_logged else "reference")
        f.paths_logged += 1

    # -- VTOL missions (mavlink_bridge/vtol_state.py, docs/vtol.md) ---------------------------------
    def vtol_states(self) -> tuple[int, int] | None:
        """EXTENDED_SYS_STATE's (vtol_state, landed_state) on a model that can hover; None on the
        paper's (the telemetry then reports the launcher's states)."""
        if self.airframe.model != "propwash":
            return None
        f = self.flight
        if self.vtol is not None and f is not None:
            return self.vtol.states(f.t, self.land.landed)
        landed = mavlink.MAV_LANDED_STATE_ON_GROUND if self.land.landed else mavlink.MAV_LANDED_STATE_IN_AIR
        return mavlink.MAV_VTOL_STATE_MC, landed

    def _vtol_finish(self, f: Flight) -> None:
        """After a step of a VTOL flight: disarm LAND_DISARM_S after the landing, then complete."""
        v = self.vtol
        if v is None or not v.disarm_due(f.t):
            return
        v.disarmed = True
        self.armed = False
        self.port.statustext(mavlink.MAV_SEVERITY_INFO, f"Landed at t = {v.landed_at:.2f} s, "
                             f"{v.land_error:.2f} m from the land point: motors idle, disarmed")

    def _vtol_end_reason(self) -> str | None:
        v = self.vtol
        if v is None or not v.disarmed:
            return None
        return f"landed {v.land_error:.2f} m from the land point and disarmed"
