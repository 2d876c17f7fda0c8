"""Mission items -> a smooth flat reference sigma_d(t) the flat inverse can fly (docs/missions.md).

The position is a minimum-crackle spline: one 9th-order polynomial per leg, continuous up to the
4th derivative at the knots, through every waypoint at the time the mission's speeds allocate; the
yaw is a minimum-jerk spline (5th order, continuous up to the 4th derivative). Both are quadratic
programs solved as their KKT systems (``missions.spline``). Free ends take the natural boundary
conditions, so a mission drawn from a smooth path (the paper's) starts at that path's speed; a given
``start`` state is matched up to p'''' and psi''. Where legs are long (>= VEL_FREE_LEG, a hand-drawn
sparse mission) the waypoint velocities are constrained: along the bisector of the legs at
intermediate waypoints, onto the end loiter at the last one.

``build_reference`` runs these steps:

1. ``_check_mission``: the items' numbering, the cruise speed and the start state;
2. ``_KnotPlanner``: each item resolved to its position and speed, and the knots with their times
   (straight-line length / speed, the loiter circles, the reach times): a ``_KnotPlan``;
3. ``_strategies``: the variants tried, in order (the plan as is, the first waypoint after a start
   left free, the velocity constraints at every waypoint, the legs flown slower);
4. ``_compile``, for each strategy until one is feasible: ``_stretched`` knots,
   ``_end_conditions`` / ``_start_conditions`` and ``_waypoint_velocities`` -> the position spline,
   ``_yaw_knots`` -> the yaw spline, ``_reach_times``, ``_end_loiter``, the ``MissionReference``,
   and ``check_feasible``.

Every reference is checked at build time against the flat maps: a leg where Upsilon[sigma] is
undefined (``SingularFlatMapError``) or leaves the airframe's input limits raises ``MissionError``
naming the item whose leg it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from tailsitter_sitl.controller.flat import FlatOutput
from tailsitter_sitl.missions.feasibility import check_feasible
from tailsitter_sitl.missions.geometry import (
    circle_direction,
    circle_jet,
    circle_tangents,
    enu_to_latlon_e7,
    item_position,
    psi_to_yaw_deg,
    yaw_deg_to_psi,
)
from tailsitter_sitl.missions.item_order import ItemOrder
from tailsitter_sitl.missions.items import (
    MissionError,
    MissionItem,
    check_sequence,
    command_name,
)
from tailsitter_sitl.missions.join import join_points
from tailsitter_sitl.missions.loiter import LoiterReference, loiter_reference
from tailsitter_sitl.missions.spline import TAU_C, PiecewisePoly, solve_qp_spline, solve_spline
from tailsitter_sitl.missions.vtol import build_vtol_reference, is_vtol_mission
from tailsitter_sitl.vehicle.airframe import Airframe
from tailsitter_sitl.vehicle.frames import wrap_angle
from tailsitter_sitl.vehicle.geodesy import Home

__all__ = [  # the compiler, and the names the rest of the code imports from here
    "DEFAULT_CRUISE_SPEED", "DEFAULT_LOITER_RADIUS", "LoiterReference", "MissionReference",
    "PiecewisePoly", "build_reference", "enu_to_latlon_e7", "item_position", "loiter_reference",
    "psi_to_yaw_deg", "solve_qp_spline", "solve_spline", "yaw_deg_to_psi",
]

DEFAULT_CRUISE_SPEED = 16.0  # m/s, the speed before any DO_CHANGE_SPEED (paper's turns: 15.7 m/s)
DEFAULT_LOITER_RADIUS = 50.0  # m, the paper's R; a loiter item with param3 = 0 uses it
LOITER_KNOTS_PER_TURN = 12  # spline knots per loiter turn (the circle is met to < 1 cm)
STRETCH_FACTORS = (1.25, 1.5)  # leg-time factors tried when the mission at its speeds is infeasible
VEL_FREE_LEG = TAU_C  # s: a waypoint next to a leg this short keeps the spline's free velocity
PSI_SAMPLE_DT = 1.0  # s: yaw knots inside a leg flown with heading along the path (NaN yaw)

SUPPORTED_COMMANDS = (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_UNLIM,
                      mavlink.MAV_CMD_NAV_LOITER_TURNS, mavlink.MAV_CMD_DO_CHANGE_SPEED)


# ---- the reference ------------------------------------------------------------------------------


class MissionReference(ItemOrder):
    """The flat reference of a mission: ``sigma(t)`` on [t0, t0 + duration] along the items, then
    the terminal loiter (``end_loiter``) for ever after."""

    def __init__(self, items: list[MissionItem], pos: PiecewisePoly, psi: PiecewisePoly,
                 waypoint_times: dict[int, float], end_loiter: LoiterReference, t0: float,
                 knot_seqs: list[int | None]) -> None:
        self.items = items
        self._pos = pos
        self._psi = psi
        self.waypoint_times = waypoint_times
        self.end_loiter = end_loiter
        self.t0 = t0
        self.t_end = pos.t_end
        self.duration = self.t_end - t0
        self.knot_times = pos.knots.copy()
        self.knot_seqs = knot_seqs
        self._set_order(waypoint_times)

    def sigma(self, t: float) -> FlatOutput:
        """sigma_d(t): p and its first 4 derivatives, psi and its first 2 (the world frame)."""
        if t > self.t_end:
            return self.end_loiter.sigma(t)
        return FlatOutput(self._pos.derivs(t, 4), self._psi.derivs(t, 2)[:, 0])

    def sigma_many(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """sigma_d at every time of ``ts`` (increasing) at once: p and its first 4 derivatives
        (n, 5, 3), psi and its first 2 (n, 3); None past the end (the loiter: one at a time)."""
        if ts[-1] > self.t_end:
            return None
        return self._pos.derivs_many(ts, 4), self._psi.derivs_many(ts, 2)[:, :, 0]

    def positions(self, dt: float = 0.1) -> np.ndarray:
        """The reference path sampled every ``dt`` s over [t0, t_end], shape (n, 3)."""
        ts = np.append(np.arange(self.t0, self.t_end, dt), self.t_end)
        return np.array([self._pos.derivs(t, 0)[0] for t in ts])


# ---- step 1 and 2: the items -> knots with their times ------------------------------------------


@dataclass
class _Knot:
    t: float
    p: np.ndarray
    psi: float  # NaN: heading along the path
    seq: int | None  # the item this knot reaches (None: an intermediate loiter knot / the start)
    speed: float = math.nan  # the speed of the leg into this knot (m/s)
    waypoint: bool = False  # a MAV_CMD_NAV_WAYPOINT's position (its velocity may be constrained)
    tangent: np.ndarray | None = None  # a loiter entry: the circle's velocity there


@dataclass(frozen=True)
class _EndCircle:
    """A circle the mission ends on: a LOITER_UNLIM's, or the end loiter a sparse mission enters."""

    center: np.ndarray
    radius: float
    direction: int  # +1 counter-clockwise, -1 clockwise
    seq: int | None  # the item that ends on it
    phase: float  # where the circle is entered (rad, from east)
    speed: float


@dataclass(frozen=True)
class _OpenLoiter:
    """A LOITER_TURNS whose exit depends on the next position."""

    center: np.ndarray
    radius: float
    direction: int
    z: float
    phase: float  # where the turns end
    heading: float  # the yaw there
    seq: int
    speed: float


@dataclass
class _KnotPlan:
    """The knots and reach times at the mission's speeds (before any strategy)."""

    knots: list[_Knot]
    reached: dict[int, float]  # seq -> reach time
    accept: dict[int, tuple[int, float]]  # waypoint seq -> (knot index, acceptance radius)
    end_circle: _EndCircle | None


def _check_mission(items: list[MissionItem], cruise_speed: float, start: FlatOutput | None) -> None:
    """``MissionError`` unless the items are a numbered mission, the speed positive, the start sound."""
    if not items:
        raise MissionError(None, "the mission has no items")
    check_sequence(items)
    if not (cruise_speed > 0 and math.isfinite(cruise_speed)):
        raise MissionError(None, f"cruise speed must be positive, got {cruise_speed}")
    if start is not None:
        sp0 = np.asarray(start.p, dtype=float)
        if sp0.shape != (5, 3) or np.asarray(start.psi).shape != (3,) or not (
                np.all(np.isfinite(sp0)) and np.all(np.isfinite(start.psi))):
            raise MissionError(None, "start must be a finite FlatOutput with p of shape (5, 3), psi (3,)")


def _check_supported(it: MissionItem, end_circle: _EndCircle | None) -> None:
    if end_circle is not None:
        raise MissionError(it.seq, f"{it.describe()} follows the MAV_CMD_NAV_LOITER_UNLIM of seq "
                           f"{end_circle.seq} and would never be reached")
    if it.command not in SUPPORTED_COMMANDS:
        names = ", ".join(f"{command_name(c)} ({c})" for c in SUPPORTED_COMMANDS)
        raise MissionError(it.seq, f"{it.describe()} is not supported; supported commands: {names}",
                           mavlink.MAV_MISSION_UNSUPPORTED)


def _speed_of(it: MissionItem, speed: float) -> float:
    """The speed after a DO_CHANGE_SPEED (``speed`` if it says no change)."""
    kind = it.param1
    if kind not in (0.0, 1.0):
        raise MissionError(it.seq, f"{it.describe()}: speed type param1 = {kind:g} is not "
                           "supported (0 airspeed or 1 ground speed; no wind: the same)",
                           mavlink.MAV_MISSION_INVALID_PARAM1)
    if math.isnan(it.param2) or it.param2 == -1.0:
        return speed  # "no change"
    if it.param2 > 0 and math.isfinite(it.param2):
        return float(it.param2)
    raise MissionError(it.seq, f"{it.describe()}: speed param2 = {it.param2:g} m/s must be "
                       "positive (or -1 for no change)", mavlink.MAV_MISSION_INVALID_PARAM2)


def _waypoint_params(it: MissionItem) -> tuple[float, float]:
    """(psi or NaN, acceptance radius) of a MAV_CMD_NAV_WAYPOINT; ``MissionError`` if not flyable."""
    if not (math.isnan(it.param1) or it.param1 == 0.0):
        raise MissionError(it.seq, f"{it.describe()}: hold time param1 = {it.param1:g} s is not "
                           "supported (a flying wing cannot hold a point; use a loiter)",
                           mavlink.MAV_MISSION_INVALID_PARAM1)
    acc = 0.0 if math.isnan(it.param2) else it.param2
    if acc < 0:
        raise MissionError(it.seq, f"{it.describe()}: acceptance radius param2 = {acc:g} m "
                           "must not be negative", mavlink.MAV_MISSION_INVALID_PARAM2)
    return waypoint_psi(it), acc


def waypoint_psi(it: MissionItem) -> float:
    """The yaw a NAV_WAYPOINT asks for, as the paper's psi; NaN: none (heading along the path).

    Fixed-wing semantics (docs/missions.md, "Yaw"): param4 = 0 and NaN both mean "no yaw request",
    as ArduPlane and PX4 in forward flight read them and as Mission Planner, MAVProxy (0) and
    QGroundControl (NaN) write them by default. Any other finite param4 is an explicit yaw in
    MAVLink degrees and is honoured (north itself is written 360)."""
    yaw = it.param4
    return math.nan if math.isnan(yaw) or yaw == 0.0 else yaw_deg_to_psi(yaw)


def _loiter_entry_phase(it: MissionItem, prev: np.ndarray, center: np.ndarray, radius: float,
                        direction: int) -> float:
    """Where a straight line from ``prev`` meets the circle tangentially in its direction (from
    inside: the nearest point of the circle)."""
    rel = prev[:2] - center
    dist = float(np.hypot(*rel))
    if dist > radius:
        ph_in = None
        for ph, tp in circle_tangents(center, radius, rel, dist):
            if float(np.dot(tp - prev[:2], circle_direction(ph, direction))) >= 0:
                ph_in = ph
        assert ph_in is not None
        return ph_in
    if dist > 1e-6:
        return math.atan2(rel[1], rel[0])
    raise MissionError(it.seq, f"{it.describe()}: the previous position is the loiter center")


def _loiter_exit_phase(lo: _OpenLoiter, target: np.ndarray) -> float | None:
    """The tangent point of the loiter's circle from which ``target`` lies straight ahead (None:
    the target is on or inside the circle)."""
    rel = target[:2] - lo.center
    dist = float(np.hypot(*rel))
    if dist <= lo.radius * 1.001:
        return None
    ph_x = None
    for ph, tp in circle_tangents(lo.center, lo.radius, rel, dist):
        if float(np.dot(target[:2] - tp, circle_direction(ph, lo.direction))) > 0:
            ph_x = ph
    assert ph_x is not None
    return ph_x


class _KnotPlanner:
    """Steps 2: the flown items, one by one, into knots timed by the mission's speeds.

    A waypoint is a knot at the previous knot's time + the leg's straight-line length / speed (the
    first leg from a start state gets a turn allowance); a loiter a tangential entry knot and
    LOITER_KNOTS_PER_TURN knots a turn, continued to the exit tangent once the next position is
    known; a DO_CHANGE_SPEED sets the speed of the legs after it. ``plan()`` gives the ``_KnotPlan``.
    """

    def __init__(self, home: Home, start: FlatOutput | None, t0: float, cruise_speed: float,
                 loiter_radius: float, reached: dict[int, float], join: bool = False) -> None:
        self.home, self.start, self.t0, self.loiter_radius = home, start, t0, loiter_radius
        self.join = join and start is not None  # the first waypoint is joined along a turn and a line
        self.speed = cruise_speed
        self.knots: list[_Knot] = []
        self.reached = reached
        self.accept: dict[int, tuple[int, float]] = {}
        self.pending: list[int] = []  # DO items executed when the next position is reached... or now
        self.end_circle: _EndCircle | None = None  # a LOITER_UNLIM's circle
        self.open_loiter: _OpenLoiter | None = None
        self.first_leg = True
        if start is not None:
            self.knots.append(_Knot(t0, np.asarray(start.p, dtype=float)[0].copy(), float(start.psi[0]),
                                    None))

    def plan(self, fly: list[MissionItem]) -> _KnotPlan:
        for it in fly:
            _check_supported(it, self.end_circle)
            if it.command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
                self.change_speed(it)
                continue
            if it.autocontinue == 0:
                raise MissionError(it.seq, f"{it.describe()}: autocontinue = 0 (stop and wait) is not "
                                   "supported: the reference flies through at speed")
            pos = item_position(it, self.home)
            if self.open_loiter is not None:
                self.leave_loiter(self.open_loiter, pos)
                self.open_loiter = None
            if it.command == mavlink.MAV_CMD_NAV_WAYPOINT:
                if self.join and len(self.knots) == 1:
                    self.join_knots(pos)
                self.waypoint(it, pos)
            else:
                self.loiter(it, pos)
        if not self.knots:
            raise MissionError(None, "the mission has no navigation item (no position to fly to)")
        for s in self.pending:
            self.reached[s] = self.t0
        if len(self.knots) < 2:
            raise MissionError(self.knots[0].seq, "the mission has a single position and no start state: "
                               "nothing to fly (give a start state or a second waypoint)")
        return _KnotPlan(self.knots, self.reached, self.accept, self.end_circle)

    def leg_time(self, p_to: np.ndarray, item: MissionItem) -> float:
        """The time of the leg from the last knot to ``p_to``: length / speed (+ the first leg's turn)."""
        prev = self.knots[-1].p
        dist = float(np.linalg.norm(p_to - prev))
        if dist < 1e-3:
            raise MissionError(item.seq, f"{item.describe()} is at the previous position "
                               f"({dist:.3g} m away): a leg needs length")
        extra = 0.0
        if self.first_leg and self.start is not None:
            v = np.asarray(self.start.p[1], dtype=float)
            if np.linalg.norm(v) > 1e-6:
                c = float(np.dot(v, p_to - prev)) / (float(np.linalg.norm(v)) * dist)
                ang = math.acos(max(-1.0, min(1.0, c)))
                extra = self.loiter_radius * (ang - math.sin(ang))  # an arc then a line, vs the chord
        self.first_leg = False
        return (dist + extra) / self.speed

    def join_knots(self, target: np.ndarray) -> None:
        """Knots along the turn and line from the start state to the first waypoint (missions/join.py)."""
        a = self.knots[-1]
        assert self.start is not None
        for dt, pos, vel in join_points(a.p, np.asarray(self.start.p[1], dtype=float), target,
                                        self.loiter_radius, self.speed, clear=VEL_FREE_LEG):
            self.knots.append(_Knot(a.t + dt, pos, math.nan, None, self.speed, False, vel))
        self.first_leg = False  # the turn is flown: the leg into the waypoint is straight

    def change_speed(self, it: MissionItem) -> None:
        self.speed = _speed_of(it, self.speed)
        if self.knots:
            self.reached[it.seq] = self.knots[-1].t
        else:
            self.pending.append(it.seq)

    def waypoint(self, it: MissionItem, pos: np.ndarray) -> None:
        psi, acc = _waypoint_params(it)
        if not self.knots:
            self.knots.append(_Knot(self.t0, pos, psi, it.seq))
            self.reached[it.seq] = self.t0
        else:
            t = self.knots[-1].t + self.leg_time(pos, it)
            self.knots.append(_Knot(t, pos, psi, it.seq, self.speed, True))
            self.reached[it.seq] = t
            self.accept[it.seq] = (len(self.knots) - 1, acc)
        for s in self.pending:
            self.reached[s] = self.t0
        self.pending.clear()

    def loiter(self, it: MissionItem, pos: np.ndarray) -> None:
        """A loiter's entry knot (param3 radius: > 0 clockwise, < 0 counter-clockwise, 0 default),
        then its turns or, unlimited, the end circle."""
        if not self.knots:
            raise MissionError(it.seq, f"{it.describe()}: a mission flown without a start state must "
                               "begin with a MAV_CMD_NAV_WAYPOINT")
        rad = 0.0 if math.isnan(it.param3) else it.param3
        direction = -1 if rad > 0 else 1
        radius = abs(rad) if rad != 0 else self.loiter_radius
        center = pos[:2]
        ph_in = _loiter_entry_phase(it, self.knots[-1].p, center, radius, direction)
        entry = np.array([center[0] + radius * math.cos(ph_in), center[1] + radius * math.sin(ph_in),
                          pos[2]])
        heading = ph_in + direction * math.pi / 2
        t_in = self.knots[-1].t + self.leg_time(entry, it)
        self.knots.append(_Knot(t_in, entry, heading, None, self.speed, False,
                                self.speed * np.array([math.cos(heading), math.sin(heading), 0.0])))
        if it.command == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            self.knots[-1].seq = it.seq
            self.reached[it.seq] = t_in
            self.end_circle = _EndCircle(center, radius, direction, it.seq, ph_in, self.speed)
            return
        self.loiter_turns(it, center, radius, direction, pos[2], ph_in, heading)

    def loiter_turns(self, it: MissionItem, center: np.ndarray, radius: float, direction: int,
                     z: float, ph_in: float, heading: float) -> None:
        turns = it.param1
        if not (turns > 0 and math.isfinite(turns)):
            raise MissionError(it.seq, f"{it.describe()}: turns param1 = {turns:g} must be positive",
                               mavlink.MAV_MISSION_INVALID_PARAM1)
        n = max(2, int(math.ceil(turns * LOITER_KNOTS_PER_TURN)))
        dphi = 2.0 * math.pi * turns / n
        for k in range(1, n + 1):
            ph = ph_in + direction * k * dphi
            p = np.array([center[0] + radius * math.cos(ph), center[1] + radius * math.sin(ph), z])
            self.knots.append(_Knot(self.knots[-1].t + radius * dphi / self.speed, p,
                                    heading + direction * k * dphi, it.seq if k == n else None, self.speed))
        self.reached[it.seq] = self.knots[-1].t
        self.open_loiter = _OpenLoiter(center, radius, direction, z, ph_in + direction * n * dphi,
                                       heading + direction * n * dphi, it.seq, self.speed)

    def leave_loiter(self, lo: _OpenLoiter, target: np.ndarray) -> None:
        """Continue the finished loiter to the tangent point that faces ``target`` (the exit)."""
        ph_x = _loiter_exit_phase(lo, target)
        if ph_x is None:
            return  # the next position is on or inside the circle: leave where the turns end
        extra = (lo.direction * (ph_x - lo.phase)) % (2.0 * math.pi)
        n_x = int(math.ceil(extra / (2.0 * math.pi / LOITER_KNOTS_PER_TURN) - 1e-9))
        if n_x == 0:
            return
        self.knots[-1].seq = None
        dphi = extra / n_x
        for k in range(1, n_x + 1):
            ph = lo.phase + lo.direction * k * dphi
            p = np.array([lo.center[0] + lo.radius * math.cos(ph), lo.center[1] + lo.radius * math.sin(ph),
                          lo.z])
            self.knots.append(_Knot(self.knots[-1].t + lo.radius * dphi / lo.speed, p,
                                    lo.heading + lo.direction * k * dphi, lo.seq if k == n_x else None,
                                    lo.speed))
        self.reached[lo.seq] = self.knots[-1].t


# ---- step 3: the strategies ---------------------------------------------------------------------


@dataclass(frozen=True)
class _Strategy:
    """One way of turning the knot plan into a reference (docs/missions.md, "Sparse missions")."""

    stretch: float  # every leg flown this many times slower
    free_first: bool  # the first waypoint after a start state keeps its free velocity
    min_leg: float  # s: the velocity constraints apply next to legs at least this long


def _strategies(plan: _KnotPlan, has_start: bool) -> list[_Strategy]:
    """In order: the spline as documented; with a start state, the first waypoint after it left
    free; both with the velocity constraints at every waypoint however short its legs; then, for a
    mission of waypoints only, every leg flown slower (STRETCH_FACTORS)."""
    firsts = [False, True] if has_start else [False]
    out = [_Strategy(1.0, ff, VEL_FREE_LEG) for ff in firsts] + [_Strategy(1.0, ff, 0.0) for ff in firsts]
    # (Without a start state knots[0] is the first waypoint, whose ``waypoint`` flag is False: so
    # the slower legs are tried from a start state only.)
    if plan.end_circle is None and all(k.waypoint for k in plan.knots[1 if has_start else 0:]):
        out += [_Strategy(f, ff, VEL_FREE_LEG) for f in STRETCH_FACTORS for ff in firsts]
    return out


# ---- step 4: a strategy -> the reference ------------------------------------------------------


@dataclass(frozen=True)
class _Mission:
    """What ``build_reference`` was asked for, as the compile steps need it."""

    items: list[MissionItem]
    airframe: Airframe
    start: FlatOutput | None
    t0: float
    cruise_speed: float
    loiter_radius: float
    check: bool
    by_seq: dict[int, MissionItem] = field(default_factory=dict)


def _stretched(plan: _KnotPlan, stretch: float, t0: float) -> tuple[list[_Knot], dict[int, float]]:
    """The plan's knots and reach times with every leg ``stretch`` times longer (and slower)."""
    knots = [_Knot(t0 + stretch * (k.t - t0), k.p, k.psi, k.seq, k.speed / stretch, k.waypoint,
                   None if k.tangent is None else k.tangent / stretch) for k in plan.knots]
    reached = {s: t0 + stretch * (t - t0) for s, t in plan.reached.items()}
    return knots, reached


def _straight_jet(a: _Knot, b: _Knot, speed: float) -> np.ndarray:
    """p'..p'''' of straight flight from ``a`` to ``b`` at ``speed``: (v u, 0, 0, 0)."""
    d = b.p - a.p
    jet = np.zeros((4, 3))
    jet[0] = speed * d / np.linalg.norm(d)
    return jet


def _end_conditions(knots: list[_Knot], times: np.ndarray, P: np.ndarray, end_circle: _EndCircle | None,
                    loiter_radius: float, min_leg: float
                    ) -> tuple[_EndCircle | None, np.ndarray | None, np.ndarray | None]:
    """(the circle the spline ends on, p'..p'''' and psi', psi'' at the end, None: free).

    After a LOITER_UNLIM: its circle. A sparse mission (last leg >= ``min_leg``) with NaN yaw ends
    on the end loiter (counter-clockwise, tangent to the last leg's horizontal direction, at its
    speed): the last waypoint is that circle's entry, with the circle's jet, no join after it.
    With an explicit yaw it ends in straight flight along the last leg (then the join)."""
    end_p = end_psi_d = None
    circle = end_circle
    if circle is None and knots[-1].waypoint and times[-1] - times[-2] >= min_leg:
        d_last = knots[-1].p[:2] - knots[-2].p[:2]
        if math.isnan(knots[-1].psi) and np.linalg.norm(d_last) > 1e-3:
            hd = math.atan2(d_last[1], d_last[0])
            c_end = knots[-1].p[:2] + loiter_radius * np.array([-math.sin(hd), math.cos(hd)])
            circle = _EndCircle(c_end, loiter_radius, 1, knots[-1].seq, hd - math.pi / 2, knots[-1].speed)
        else:
            end_p, end_psi_d = _straight_jet(knots[-2], knots[-1], knots[-1].speed), np.zeros((2, 1))
    if circle is not None:
        pe, psie = circle_jet(circle.center, circle.radius, circle.direction, circle.speed, P[-1, 2],
                              circle.phase, 0.0)
        end_p, end_psi_d = pe[1:5], psie[1:3].reshape(2, 1)
    return circle, end_p, end_psi_d


def _start_conditions(knots: list[_Knot], times: np.ndarray, start: FlatOutput | None,
                      min_leg: float) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(p'..p'''' , psi', psi'') fixed at the start, None: free. A start state is matched; a sparse
    mission without one starts at its first leg's speed along that leg."""
    if start is not None:
        return np.asarray(start.p)[1:5], np.asarray(start.psi)[1:3].reshape(2, 1)
    if times[1] - times[0] >= min_leg and knots[1].waypoint:
        return _straight_jet(knots[0], knots[1], knots[1].speed)[:1], None
    return None, None


def _waypoint_velocities(knots: list[_Knot], free_first: bool,
                         min_leg: float = VEL_FREE_LEG) -> dict[int, np.ndarray]:
    """Velocity constraints at the intermediate waypoint knots of a sparse mission.

    An intermediate waypoint whose legs both last at least ``min_leg`` is passed at the mean
    of their speeds along the bisector of the incoming and outgoing leg directions (docs/missions.md);
    a loiter's entry knot after such a leg at the circle's velocity.
    Waypoints next to a shorter leg (a densely sampled path, the shipped missions) keep the spline's
    free velocity, and so does a turn back of more than about 170 degrees (no bisector).
    ``free_first``: leave knot 1 (the first waypoint after a start state) free.
    """
    out: dict[int, np.ndarray] = {}
    for i in range(1, len(knots) - 1):
        k = knots[i]
        if (i == 1 and free_first) or k.t - knots[i - 1].t < min_leg:
            continue
        if k.tangent is not None:  # a loiter entered along its circle after a long leg
            out[i] = k.tangent
            continue
        if not k.waypoint:
            continue
        d_in = k.p - knots[i - 1].p
        u_in = d_in / np.linalg.norm(d_in)
        nxt = knots[i + 1]
        if nxt.t - k.t < min_leg:
            continue
        d_out = nxt.p - k.p
        bis = u_in + d_out / np.linalg.norm(d_out)
        nb = float(np.linalg.norm(bis))
        if nb < 0.1:
            continue
        out[i] = 0.5 * (k.speed + nxt.speed) * bis / nb
    return out


def _heading_at(pos: PiecewisePoly, t: float, fallback: float | None) -> float:
    """The heading of the path's horizontal velocity at t (``fallback``, else 0, when slow)."""
    v = pos.derivs(t, 1)[1]
    if math.hypot(v[0], v[1]) > 0.5:
        return math.atan2(v[1], v[0])
    return fallback if fallback is not None else 0.0


def _yaw_knots(knots: list[_Knot], pos: PiecewisePoly, has_start: bool) -> tuple[np.ndarray, np.ndarray]:
    """(times, psi) the yaw spline passes: explicit yaws as given; NaN ones along the path's
    horizontal velocity, at the knot and every PSI_SAMPLE_DT inside the leg into it (so the yaw
    follows the heading between waypoints too). Each is unwrapped onto the shortest turn from the
    previous one (not the first one, from a start state: that is the start's psi)."""
    psi_t: list[float] = []
    psi_v: list[float] = []
    prev_psi: float | None = None
    for i, k in enumerate(knots):
        if math.isnan(k.psi) and i > 0:
            n_in = int(math.floor((k.t - knots[i - 1].t) / PSI_SAMPLE_DT - 1e-9))
            for m in range(1, n_in + 1):
                t_m = knots[i - 1].t + m * (k.t - knots[i - 1].t) / (n_in + 1)
                val = _heading_at(pos, t_m, prev_psi)
                val = val if prev_psi is None else prev_psi + wrap_angle(val - prev_psi)
                psi_t.append(t_m)
                psi_v.append(val)
                prev_psi = val
        val = _heading_at(pos, k.t, prev_psi) if math.isnan(k.psi) else k.psi
        if prev_psi is not None and not (i == 0 and has_start):
            val = prev_psi + wrap_angle(val - prev_psi)
        psi_t.append(k.t)
        psi_v.append(val)
        prev_psi = val
    return np.array(psi_t), np.array(psi_v)


def _reach_time(pos: PiecewisePoly, t_a: float, t_b: float, target: np.ndarray, radius: float) -> float:
    """First t in [t_a, t_b] with |p(t) - target| <= radius (t_b, where p passes the target)."""
    if radius <= 0 or t_b <= t_a:
        return t_b
    ts = np.linspace(t_a, t_b, 65)
    d = np.array([np.linalg.norm(pos.derivs(t, 0)[0] - target) for t in ts])
    inside = np.nonzero(d <= radius)[0]
    j = int(inside[0])
    if j == 0:
        return float(ts[0])
    lo, hi = ts[j - 1], ts[j]
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if np.linalg.norm(pos.derivs(mid, 0)[0] - target) <= radius:
            hi = mid
        else:
            lo = mid
    return float(hi)


def _reach_times(reached: dict[int, float], accept: dict[int, tuple[int, float]], pos: PiecewisePoly,
                 times: np.ndarray, P: np.ndarray) -> dict[int, float]:
    """The reach times by seq, a waypoint's moved earlier by its acceptance radius on the leg into it."""
    for seq, (i, acc) in accept.items():
        reached[seq] = _reach_time(pos, float(times[i - 1]), float(times[i]), P[i], acc)
    return dict(sorted(reached.items()))


def _end_loiter(mission: _Mission, circle: _EndCircle | None, pos: PiecewisePoly, psi: PiecewisePoly,
                z_end: float, psi_end: float) -> LoiterReference:
    """What is flown after the mission: the circle it ends on, or a counter-clockwise loiter tangent
    to the last leg, joined at the speed the mission ends with (no speed change in the join; at
    least a quarter of the cruise speed), else a little faster: speeding up needs thrust, slowing
    down in level flight needs reverse thrust."""
    t_end = pos.t_end
    if circle is not None:
        return LoiterReference(np.asarray(circle.center, dtype=float), circle.radius, circle.speed, z_end,
                               circle.direction, t_end, t_end, circle.phase, psi_end)
    jet_p = pos.derivs(t_end, 4)
    jet_psi = psi.derivs(t_end, 2)[:, 0]
    vh = jet_p[1, :2]
    heading = math.atan2(vh[1], vh[0]) if np.linalg.norm(vh) > 0.5 else float(jet_psi[0])
    radius = mission.loiter_radius
    center = jet_p[0, :2] + radius * np.array([-math.sin(heading), math.cos(heading)])
    v_end = max(float(np.linalg.norm(jet_p[1])), 0.25 * mission.cruise_speed)
    last_seq = mission.items[-1].seq
    first_exc: MissionError | None = None
    for v_loiter in (v_end, 1.1 * v_end, 1.25 * v_end):
        try:
            return loiter_reference(center, radius, v_loiter, float(jet_p[0, 2]), mission.airframe,
                                    start=FlatOutput(jet_p, jet_psi), t0=t_end, seq=last_seq)
        except MissionError as exc:
            first_exc = first_exc or exc
    assert first_exc is not None
    raise MissionError(last_seq, f"after the mission's end: {first_exc.message}")


def _leg_error(items_by_seq: dict[int, MissionItem], knots: list[_Knot]):
    """t -> (seq, "the leg to ...") of the first item reached at or after t, for the check's errors."""
    times = np.array([k.t for k in knots])

    def name_of(t: float) -> tuple[int | None, str]:
        i = int(np.searchsorted(times, t, side="left"))
        i = min(max(i, 1), len(knots) - 1)
        for k in knots[i:]:
            if k.seq is not None:
                return k.seq, f"the leg to {items_by_seq[k.seq].describe()}"
        return None, "the mission's last leg"

    return name_of


@dataclass
class _Legs:
    """The legs of a plan under one strategy: sigma_d(t) on them (no terminal loiter yet)."""

    knots: list[_Knot]
    reached: dict[int, float]
    times: np.ndarray
    P: np.ndarray
    circle: _EndCircle | None
    pos: PiecewisePoly
    psi: PiecewisePoly
    psis: np.ndarray

    def sigma(self, t: float) -> FlatOutput:
        return FlatOutput(self.pos.derivs(t, 4), self.psi.derivs(t, 2)[:, 0])

    def check(self, mission: _Mission) -> None:
        """``MissionError`` naming the item of the first leg that cannot be flown."""
        check_feasible(self, mission.t0, float(self.times[-1]), mission.airframe, self.times,
                       _leg_error(mission.by_seq, self.knots))


class _AfterTheEnd(MissionError):
    """The terminal loiter cannot be joined (``build_reference`` then looks for a leg to name)."""


def _legs(mission: _Mission, plan: _KnotPlan, strategy: _Strategy) -> _Legs:
    knots, reached = _stretched(plan, strategy.stretch, mission.t0)
    times = np.array([k.t for k in knots])
    P = np.array([k.p for k in knots])
    circle, end_p, end_psi_d = _end_conditions(knots, times, P, plan.end_circle, mission.loiter_radius,
                                               strategy.min_leg)
    start_p, start_psi_d = _start_conditions(knots, times, mission.start, strategy.min_leg)
    pos_poly = solve_qp_spline(times, P, start=start_p, end=end_p,
                               velocities=_waypoint_velocities(knots, strategy.free_first, strategy.min_leg))
    psi_t, psis = _yaw_knots(knots, pos_poly, mission.start is not None)
    psi_poly = solve_qp_spline(psi_t, psis.reshape(-1, 1), degree=5, continuity=4,
                               weights={2: TAU_C**-2, 3: 1.0}, start=start_psi_d, end=end_psi_d)
    return _Legs(knots, reached, times, P, circle, pos_poly, psi_poly, psis)


def _compile(mission: _Mission, plan: _KnotPlan, strategy: _Strategy) -> MissionReference:
    """The reference of ``plan`` under ``strategy``; ``MissionError`` if it is not feasible."""
    legs = _legs(mission, plan, strategy)
    reached = _reach_times(legs.reached, plan.accept, legs.pos, legs.times, legs.P)
    try:  # the terminal loiter first: it is quick, the legs' check samples the whole mission
        end_loiter = _end_loiter(mission, legs.circle, legs.pos, legs.psi, float(legs.P[-1, 2]),
                                 float(legs.psis[-1]))
    except MissionError as exc:
        raise _AfterTheEnd(exc.seq, exc.message, exc.result) from None
    if mission.check:
        legs.check(mission)
    return MissionReference(mission.items, legs.pos, legs.psi, reached, end_loiter, mission.t0,
                            [k.seq for k in legs.knots])


def build_reference(
    items: list[MissionItem] | tuple[MissionItem, ...],
    home: Home,
    airframe: Airframe,
    start: FlatOutput | None = None,
    t0: float = 0.0,
    *,
    cruise_speed: float = DEFAULT_CRUISE_SPEED,
    loiter_radius: float = DEFAULT_LOITER_RADIUS,
    home_item: bool = False,
    check: bool = True,
    join: bool = False,
) -> MissionReference:
    """The flat reference that flies ``items`` (docs/missions.md), starting at ``t0``.

    Without ``start`` the reference starts at the first waypoint with the derivatives the spline
    chooses (natural end conditions); with ``start`` it starts from that flat state, continuous up
    to p'''' and psi''. ``home_item``: ``items[0]`` is the home position (ArduPilot/MAVProxy
    convention) and is not flown. Raises ``MissionError`` naming the item that cannot be flown: the
    first strategy's error if none gives a feasible reference.
    """
    items = list(items)
    if is_vtol_mission(items):  # from the ground to the ground: missions/vtol.py (docs/vtol.md)
        if start is not None or home_item or join:
            raise MissionError(None, "a VTOL mission is flown from the ground from its first item; it "
                               "cannot be joined or resumed in flight (docs/vtol.md)")
        return build_vtol_reference(items, home, airframe, check)  # type: ignore[return-value]
    _check_mission(items, cruise_speed, start)
    fly, reached = (items[1:], {items[0].seq: t0}) if home_item else (items, {})
    plan = _KnotPlanner(home, start, t0, cruise_speed, loiter_radius, reached, join).plan(fly)
    mission = _Mission(items, airframe, start, t0, cruise_speed, loiter_radius, check,
                       {it.seq: it for it in items})
    failure: MissionError | None = None
    strategies = _strategies(plan, start is not None)
    for strategy in strategies:
        try:
            return _compile(mission, plan, strategy)
        except MissionError as exc:
            failure = failure or exc
    assert failure is not None
    if isinstance(failure, _AfterTheEnd):
        if check:  # a leg that cannot be flown is what to name, not the loiter after it (raises)
            _legs(mission, plan, strategies[0]).check(mission)
        raise MissionError(failure.seq, failure.message, failure.result)
    raise failure
