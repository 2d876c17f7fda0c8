"""VTOL missions -> one smooth flat reference, from the ground to the ground (docs/vtol.md).

A VTOL mission is NAV_VTOL_TAKEOFF, optionally DO_VTOL_TRANSITION(FW), NAV_WAYPOINTs (and
DO_CHANGE_SPEED before the first), optionally DO_VTOL_TRANSITION(MC), then NAV_VTOL_LAND. It is
flown on the propwash model (the paper's model cannot hover) in these phases, one after the other,
each continuous with the next up to p'''' and psi'' (the Theta-DFL's order):

1. ``climb``: nose up on its tail at the take-off point (the centre of mass TAIL_SIT_HEIGHT above
   the ground) straight up to the take-off altitude, rest to rest (``missions.vtol_profile``);
2. ``transition-fw``: in a straight line towards the first waypoint, from hover to the cruise speed;
3. ``fw``: a minimum-crackle spline (``missions.spline.solve_qp_spline``) through the waypoints at
   the cruise speed, from the end of the transition to the start of the back-transition, with the
   heading along the velocity (psi = atan2(v_y, v_x), exact derivatives);
4. ``transition-mc``: in a straight line to the land point, from the cruise speed to hover above it;
5. ``descent``: straight down, at DESCENT_SPEED, then LAND_SPEED for the last LAND_SLOW_HEIGHT m to
   the touch-down height, and on at LAND_SPEED below it (the ground stops the vehicle; the
   navigator's land detector cuts the motors).

The reference is checked for the flat inverse and the input limits (``check_feasible``) over every
phase; the navigator checks the selected DFL's inverse for its singular sets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from tailsitter_sitl.controller.flat import FlatOutput
from tailsitter_sitl.missions.feasibility import check_feasible
from tailsitter_sitl.missions.geometry import item_position
from tailsitter_sitl.missions.item_order import ItemOrder
from tailsitter_sitl.missions.items import (
    FIELD_RESULT,
    GLOBAL_FRAMES,
    MissionError,
    MissionItem,
    check_sequence,
    command_name,
)
from tailsitter_sitl.missions.spline import PiecewisePoly, solve_qp_spline
from tailsitter_sitl.missions.vtol_profile import LineProfile, SpeedPhase, ramp, rest_to_rest
from tailsitter_sitl.vehicle.airframe import Airframe
from tailsitter_sitl.vehicle.conventions import TAIL_SIT_HEIGHT
from tailsitter_sitl.vehicle.frames import wrap_angle
from tailsitter_sitl.vehicle.geodesy import Home

TAKEOFF, TRANSITION, LAND = (mavlink.MAV_CMD_NAV_VTOL_TAKEOFF, mavlink.MAV_CMD_DO_VTOL_TRANSITION,
                             mavlink.MAV_CMD_NAV_VTOL_LAND)
VTOL_COMMANDS = (TAKEOFF, TRANSITION, LAND)
FW_COMMANDS = (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_DO_CHANGE_SPEED)

# Phases (their names are what the navigator and EXTENDED_SYS_STATE read)
CLIMB, TRANSITION_FW, FW, TRANSITION_MC, DESCENT = "climb", "transition-fw", "fw", "transition-mc", "descent"
PHASES = (CLIMB, TRANSITION_FW, FW, TRANSITION_MC, DESCENT)

CRUISE_SPEED = 16.0  # m/s, the forward-flight speed before any DO_CHANGE_SPEED (missions.reference's)
CLIMB_SPEED, CLIMB_ACCEL = 2.0, 0.5  # m/s, peak m/s^2 (PX4 MPC_TKO_SPEED is 1.5 m/s)
TRANSITION_ACCEL = 3.0  # m/s^2, peak, forward and back (16 m/s: 13.1 s, 105 m)
DESCENT_SPEED, LAND_SPEED, DESCENT_ACCEL = 1.5, 0.5, 0.5  # m/s, m/s, peak m/s^2 (PX4 MPC_LAND_SPEED 0.7)
LAND_SLOW_HEIGHT = 2.0  # m above the touch-down height flown at LAND_SPEED
MIN_FW_LEG = 20.0  # m: the forward-flight part must be at least this long
PSI_TABLE_DT = 0.05  # s: the unwrapped heading is tabulated this finely (its branch, not its value)
LANDED_MARGIN = 5.0  # s after the touch-down in the flight's length (land detector 0.5 s, disarm 2 s)
CHECK_AFTER = 3.0  # s of the descent below the touch-down height also checked (the land detector's time)


VTOL_AIRFRAME = "ux5-propwash"  # the shipped airframe that hovers


def airframe_for(items: list[MissionItem] | tuple[MissionItem, ...], airframe: Airframe) -> Airframe:
    """The airframe a mission is checked and flown with: ``airframe``, or for a VTOL mission on a
    model that cannot hover, VTOL_AIRFRAME (``tailsitter missions`` and ``regress``: docs/vtol.md)."""
    if is_vtol_mission(items) and airframe.model != "propwash":
        from tailsitter_sitl.vehicle.airframe import load_airframe

        return load_airframe(VTOL_AIRFRAME)
    return airframe


def is_vtol_mission(items: list[MissionItem] | tuple[MissionItem, ...]) -> bool:
    """Whether the mission has a VTOL item (then ``build_vtol_reference`` compiles it)."""
    return any(it.command in VTOL_COMMANDS for it in items)


@dataclass(frozen=True)
class Phase:
    name: str
    t0: float
    t1: float
    seq: int  # the item this phase flies


class CruiseSpline:
    """Forward flight through the waypoints: position spline, psi along the velocity."""

    def __init__(self, pos: PiecewisePoly, psi0: float) -> None:
        self.pos = pos
        self.t0, self.t_end = pos.t_start, pos.t_end
        ts = np.arange(self.t0, self.t_end + PSI_TABLE_DT, PSI_TABLE_DT)
        heads = np.array([self._heading(pos.derivs(t, 1)[1]) for t in ts])
        self._ts = ts
        self._psi = np.unwrap(np.concatenate([[psi0], heads]))[1:]

    @staticmethod
    def _heading(v: np.ndarray) -> float:
        return math.atan2(float(v[1]), float(v[0]))

    def sigma(self, t: float) -> FlatOutput:
        p = self.pos.derivs(t, 4)
        (vx, vy), (ax, ay), (jx, jy) = p[1:4, 0:2].tolist()  # (Python floats: a third of the time)
        n = vx * vx + vy * vy
        c = vx * ay - vy * ax
        dc = vx * jy - vy * jx
        dn = 2.0 * (vx * ax + vy * ay)
        i = min(max(int(round((t - self.t0) / PSI_TABLE_DT)), 0), len(self._ts) - 1)
        base = float(self._psi[i])
        psi = base + wrap_angle(math.atan2(vy, vx) - base)
        return FlatOutput(p, np.array([psi, c / n, (dc * n - c * dn) / (n * n)]))

    def sigma_many(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        p = self.pos.derivs_many(ts, 4)
        vx, vy, ax, ay, jx, jy = p[:, 1, 0], p[:, 1, 1], p[:, 2, 0], p[:, 2, 1], p[:, 3, 0], p[:, 3, 1]
        n = vx * vx + vy * vy
        c = vx * ay - vy * ax
        dc = vx * jy - vy * jx
        dn = 2.0 * (vx * ax + vy * ay)
        i = np.clip(np.rint((ts - self.t0) / PSI_TABLE_DT).astype(int), 0, len(self._ts) - 1)
        base = self._psi[i]
        psi = np.empty((len(ts), 3))
        psi[:, 0] = base + wrap_angle(np.arctan2(vy, vx) - base)
        psi[:, 1] = c / n
        psi[:, 2] = (dc * n - c * dn) / (n * n)
        return p, psi


class HeldLine:
    """A ``LineProfile`` with a fixed heading."""

    def __init__(self, line: LineProfile) -> None:
        self.line = line
        self.t0, self.t_end = line.t0, line.t_end

    def sigma(self, t: float) -> FlatOutput:
        return FlatOutput(self.line.p_derivs(t), np.array([self.line.psi, 0.0, 0.0]))

    def sigma_many(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        p = self.line.p_derivs_many(ts)
        if p is None:
            return None
        psi = np.zeros((len(ts), 3))
        psi[:, 0] = self.line.psi
        return p, psi


class VtolReference(ItemOrder):
    """sigma_d(t) of a VTOL mission from t = 0 (on the ground) on: the phases in order, the last
    (the descent) extended below the ground. Same interface as ``MissionReference`` where the
    navigator reads it (waypoint_times, item_at, finished, t0, t_end, duration, positions)."""

    def __init__(self, items: list[MissionItem], segments: list, phases: list[Phase],
                 waypoint_times: dict[int, float], land_point: np.ndarray, takeoff_point: np.ndarray) -> None:
        self.items = items
        self.segments = segments
        self.phases = phases
        self.waypoint_times = waypoint_times
        self.land_point = land_point  # the centre of mass at touch-down (ENU)
        self.takeoff_point = takeoff_point
        self.t0 = 0.0
        self.t_end = phases[-1].t1  # the touch-down in the reference
        # the planned flight: to the touch-down, then the land detector, the disarm and a margin
        self.duration = self.t_end + LANDED_MARGIN
        self.knot_times = np.array([ph.t0 for ph in phases] + [self.t_end])
        self._set_order(waypoint_times)

    def phase_at(self, t: float) -> Phase:
        for ph in self.phases:
            if t < ph.t1:
                return ph
        return self.phases[-1]

    def sigma(self, t: float) -> FlatOutput:
        t = max(t, 0.0)
        for seg, ph in zip(self.segments, self.phases):
            if t < ph.t1:
                return seg.sigma(t)
        return self.segments[-1].sigma(t)

    def sigma_many(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """``sigma`` at every time of ``ts`` (increasing) at once, when they are all in one phase
        (else None: one at a time)."""
        if ts[0] < 0.0:
            return None
        last = len(self.segments) - 1
        for k, (seg, ph) in enumerate(zip(self.segments, self.phases)):
            if ts[0] < ph.t1:
                return seg.sigma_many(ts) if ts[-1] < ph.t1 or k == last else None  # type: ignore[no-any-return]
        return self.segments[-1].sigma_many(ts)  # type: ignore[no-any-return]

    def positions(self, dt: float = 0.1) -> np.ndarray:
        ts = np.append(np.arange(0.0, self.t_end, dt), self.t_end)
        return np.array([self.sigma(float(t)).p[0] for t in ts])


@dataclass
class _Plan:
    """The items resolved: take-off point and altitude, forward-flight points, speeds, land point."""

    takeoff: MissionItem
    land: MissionItem
    start: np.ndarray  # the centre of mass on the ground at the take-off point
    altitude: float  # take-off altitude (m above home)
    waypoints: list[tuple[int, np.ndarray]]
    speed: float
    land_point: np.ndarray  # touch-down centre of mass
    fw_seq: int  # the item of the transition to FW (the DO_VTOL_TRANSITION, else the take-off)
    mc_seq: int  # the item of the transition back (the DO_VTOL_TRANSITION, else the land)


def _horizontal_point(it: MissionItem, home: Home, default: np.ndarray) -> np.ndarray:
    """An item's x, y (ENU), or ``default`` when they are 0 (QGroundControl's "here")."""
    if it.x == 0 and it.y == 0:
        return np.array(default[:2], dtype=float)
    return item_position(it, home)[:2]


def _altitude(it: MissionItem, home: Home) -> float:
    """An item's altitude above home (m), whatever its x, y."""
    if it.frame in GLOBAL_FRAMES:
        return it.z - home.alt
    return -it.z if it.frame == mavlink.MAV_FRAME_LOCAL_NED else it.z


def _plan(items: list[MissionItem], home: Home) -> _Plan:
    """``MissionError`` naming the item unless the items are a VTOL mission this compiler flies."""
    first, last = items[0], items[-1]
    if first.command != TAKEOFF:
        raise MissionError(first.seq, "a VTOL mission starts with MAV_CMD_NAV_VTOL_TAKEOFF, not "
                           f"{first.describe()}")
    if last.command != LAND:
        raise MissionError(last.seq, f"a VTOL mission ends with MAV_CMD_NAV_VTOL_LAND, not {last.describe()}")
    first.require_position_frame()
    last.require_position_frame()
    start_xy = _horizontal_point(first, home, np.zeros(2))
    altitude = _altitude(first, home)
    if not altitude >= TAIL_SIT_HEIGHT + 2.0:
        raise MissionError(first.seq, f"take-off altitude {altitude:.2f} m must be at least "
                           f"{TAIL_SIT_HEIGHT + 2.0:.1f} m above home", FIELD_RESULT["z"])
    land_pos = item_position(last, home)
    if abs(land_pos[2]) > 0.5:
        raise MissionError(last.seq, f"the land point's altitude is {land_pos[2]:.2f} m above home: the "
                           "ground "
                           "is at the home altitude (z = 0, docs/vtol.md)", FIELD_RESULT["z"])
    waypoints: list[tuple[int, np.ndarray]] = []
    speed, fw_seq, mc_seq = CRUISE_SPEED, first.seq, last.seq
    for it in items[1:-1]:
        if it.command == TRANSITION:
            state = int(it.param1)
            if state == mavlink.MAV_VTOL_STATE_FW and not waypoints and fw_seq == first.seq:
                fw_seq = it.seq
            elif state == mavlink.MAV_VTOL_STATE_MC and it is items[-2]:
                mc_seq = it.seq
            else:
                raise MissionError(it.seq, f"{it.describe()} with param1 = {it.param1:g}: supported are "
                                   "MAV_VTOL_STATE_FW (4) right after the take-off and MAV_VTOL_STATE_MC (3) "
                                   "right before the land item", FIELD_RESULT["param1"])
        elif it.command == mavlink.MAV_CMD_NAV_WAYPOINT:
            waypoints.append((it.seq, item_position(it, home)))
        elif it.command == mavlink.MAV_CMD_DO_CHANGE_SPEED and not waypoints:
            if it.param2 > 0 and math.isfinite(it.param2):
                speed = float(it.param2)
        else:
            raise MissionError(it.seq, f"{it.describe()} is not supported in a VTOL mission; supported: "
                               + ", ".join(command_name(c) for c in VTOL_COMMANDS + FW_COMMANDS)
                               + " (DO_CHANGE_SPEED before the first waypoint)",
                               mavlink.MAV_MISSION_UNSUPPORTED)
    start = np.array([start_xy[0], start_xy[1], TAIL_SIT_HEIGHT])
    land_point = np.array([land_pos[0], land_pos[1], TAIL_SIT_HEIGHT])
    return _Plan(first, last, start, altitude, waypoints, speed, land_point, fw_seq, mc_seq)


def _descent_phases(height: float) -> list[SpeedPhase]:
    """Speed phases (negative: down) over ``height`` m: DESCENT_SPEED, then LAND_SPEED for the last
    LAND_SLOW_HEIGHT m (ends at LAND_SPEED, the touch-down)."""
    up = ramp(0.0, DESCENT_SPEED, DESCENT_ACCEL)
    down = ramp(DESCENT_SPEED, LAND_SPEED, DESCENT_ACCEL)
    fast = height - LAND_SLOW_HEIGHT - up.distance - down.distance
    if fast < 0:  # too low for the fast part: to LAND_SPEED at once
        first = ramp(0.0, LAND_SPEED, DESCENT_ACCEL)
        phases = [first, SpeedPhase(max(height - first.distance, 0.0) / LAND_SPEED, LAND_SPEED, LAND_SPEED)]
    else:
        phases = [up, SpeedPhase(fast / DESCENT_SPEED, DESCENT_SPEED, DESCENT_SPEED), down,
                  SpeedPhase(LAND_SLOW_HEIGHT / LAND_SPEED, LAND_SPEED, LAND_SPEED)]
    return [ph for ph in phases if ph.duration > 0]


def build_vtol_reference(items: list[MissionItem] | tuple[MissionItem, ...], home: Home,
                         airframe: Airframe, check: bool = True) -> VtolReference:
    """The flat reference of a VTOL mission (module docstring); ``MissionError`` naming the item
    that cannot be flown (also when the airframe cannot hover: the paper's model)."""
    items = list(items)
    if not items:
        raise MissionError(None, "the mission has no items")
    check_sequence(items)
    if airframe.model != "propwash":
        raise MissionError(items[0].seq, f"VTOL items need a model that can hover; airframe "
                           f"{airframe.name!r} is the paper's model (use ux5-propwash, docs/vtol.md)")
    plan = _plan(items, home)
    ref = _assemble(plan, items)
    if check:
        def name_of(t: float) -> tuple[int | None, str]:
            ph = ref.phase_at(t)
            return ph.seq, f"{command_name(next(it.command for it in items if it.seq == ph.seq))} ({ph.name})"
        check_feasible(ref, 0.0, ref.t_end + CHECK_AFTER, airframe, ref.knot_times, name_of)
    return ref


def _assemble(plan: _Plan, items: list[MissionItem]) -> VtolReference:
    """The phases' segments, in time order (module docstring)."""
    alt, v = plan.altitude, plan.speed
    first_fw = plan.waypoints[0][1] if plan.waypoints else plan.land_point
    d0 = np.array([*(first_fw[:2] - plan.start[:2]), 0.0])
    if np.linalg.norm(d0) < 1.0:
        raise MissionError(plan.takeoff.seq, "the first waypoint (or the land point) is above the take-off "
                           "point: the transition needs a direction")
    psi0 = math.atan2(d0[1], d0[0])
    climb = LineProfile(plan.start, np.array([0.0, 0.0, 1.0]),
                        rest_to_rest(alt - plan.start[2], CLIMB_SPEED, CLIMB_ACCEL), 0.0, psi0)
    top = climb.end_point()
    accel = LineProfile(top, d0, [ramp(0.0, v, TRANSITION_ACCEL)], climb.t_end, psi0)
    p_fw0 = accel.end_point()
    z_back = plan.waypoints[-1][1][2] if plan.waypoints else alt
    last_fw = plan.waypoints[-1][1] if plan.waypoints else p_fw0
    d1 = np.array([*(plan.land_point[:2] - last_fw[:2]), 0.0])
    brake_phases = [ramp(v, 0.0, TRANSITION_ACCEL)]
    brake_len = brake_phases[0].distance
    if np.linalg.norm(d1) < brake_len + MIN_FW_LEG:
        raise MissionError(plan.land.seq, f"the land point is {np.linalg.norm(d1):.0f} m from the last "
                           f"waypoint: the back-transition from {v:g} m/s needs "
                           f"{brake_len + MIN_FW_LEG:.0f} m")
    d1 /= np.linalg.norm(d1)
    p_fw1 = np.array([*(plan.land_point[:2] - brake_len * d1[:2]), z_back])
    points = [p_fw0] + [p for _, p in plan.waypoints] + [p_fw1]
    seqs = [plan.fw_seq] + [s for s, _ in plan.waypoints] + [None]
    for a, b, seq in zip(points[:-1], points[1:], seqs[1:]):
        if np.linalg.norm(b - a) < MIN_FW_LEG:
            raise MissionError(seq if seq is not None else plan.land.seq, f"a forward-flight leg of "
                               f"{np.linalg.norm(b - a):.1f} m (from the transition's end at "
                               f"{accel.length:.0f} m from the take-off): at least {MIN_FW_LEG:g} m")
    knots = accel.t_end + np.concatenate([[0.0], np.cumsum([np.linalg.norm(b - a) / v
                                                            for a, b in zip(points[:-1], points[1:])])])
    ends = [np.array([v * d0 / np.linalg.norm(d0), *np.zeros((3, 3))]), np.array([v * d1, *np.zeros((3, 3))])]
    pos = solve_qp_spline(knots, np.array(points), start=ends[0], end=ends[1])
    cruise = CruiseSpline(pos, psi0)
    psi1 = float(cruise.sigma(cruise.t_end).psi[0])
    brake = LineProfile(p_fw1, d1, brake_phases, cruise.t_end, psi1)
    hover = brake.end_point()
    descent = LineProfile(hover, np.array([0.0, 0.0, -1.0]), _descent_phases(hover[2] - plan.land_point[2]),
                          brake.t_end, psi1)
    segs: list[HeldLine | CruiseSpline] = [HeldLine(climb), HeldLine(accel), cruise, HeldLine(brake),
                                           HeldLine(descent)]
    fw_first = plan.waypoints[0][0] if plan.waypoints else plan.land.seq
    names_seqs = [(CLIMB, plan.takeoff.seq), (TRANSITION_FW, plan.fw_seq), (FW, fw_first),
                  (TRANSITION_MC, plan.mc_seq), (DESCENT, plan.land.seq)]
    phases = [Phase(n, s.t0, s.t_end, q) for (n, q), s in zip(names_seqs, segs)]
    reached = {plan.takeoff.seq: climb.t_end, plan.fw_seq: accel.t_end}
    for (seq, _), t in zip(plan.waypoints, knots[1:-1]):
        reached[seq] = float(t)
    for it in items:  # the DO_CHANGE_SPEED items: reached at the transition's end
        reached.setdefault(it.seq, accel.t_end)
    reached[plan.mc_seq] = brake.t_end
    reached[plan.land.seq] = descent.t_end
    return VtolReference(items, segs, phases, reached, plan.land_point, plan.start)


# ---- the shipped VTOL mission (missions/files/vtol-hop.plan, written by tools/gen_missions.py) -----
SHIPPED_NAME = "vtol-hop"
SHIPPED_TAKEOFF_ALT = 20.0  # m above home
SHIPPED_WAYPOINTS = ((250.0, 0.0, 25.0), (300.0, 200.0, 25.0))  # ENU m from home
SHIPPED_LAND = (0.0, 200.0)  # ENU m from home


def shipped_items(home: Home) -> list[MissionItem]:
    """Take off at home to 20 m, transition, two waypoints at 25 m, back-transition, land 200 m
    north of home: the items of ``vtol-hop.plan`` (frame GLOBAL_RELATIVE_ALT, as QGroundControl)."""
    from tailsitter_sitl.missions.geometry import enu_to_latlon_e7

    frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT

    def at(seq: int, cmd: int, xy: tuple[float, float], z: float, p1: float = 0.0) -> MissionItem:
        lat, lon, _ = enu_to_latlon_e7((xy[0], xy[1], 0.0), home)
        return MissionItem(seq, frame, cmd, param1=p1, param4=math.nan, x=lat, y=lon, z=z)

    def transition(seq: int, state: int) -> MissionItem:
        return MissionItem(seq, mavlink.MAV_FRAME_MISSION, TRANSITION, param1=float(state))

    items = [at(0, TAKEOFF, (0.0, 0.0), SHIPPED_TAKEOFF_ALT), transition(1, mavlink.MAV_VTOL_STATE_FW)]
    items += [at(2 + i, mavlink.MAV_CMD_NAV_WAYPOINT, (p[0], p[1]), p[2])
              for i, p in enumerate(SHIPPED_WAYPOINTS)]
    n = len(items)
    items += [transition(n, mavlink.MAV_VTOL_STATE_MC), at(n + 1, LAND, SHIPPED_LAND, 0.0)]
    return items
