"""The reference flown in one flight: a chain of segments switched in flight (no MAVLink here).

A flight starts at the release from the launcher with one segment (the analytic path, the
uploaded mission, or a loiter from the launch state) and grows a new segment at every switch:
pause (a loiter), resume (the remaining items), a new mission uploaded in flight. Each new segment
starts at the switch time ``t0`` from the current reference state sigma_d(t0), matched up to p''''
and psi'' (``missions.reference.build_reference(start=...)`` / ``loiter_reference(start=...)``), so
the flat input Upsilon[sigma_d] -- and the controller's output -- has no jump at the switch. The
controller is built once, at the release, with this object as its reference; it keeps its own
state (the DFL's dynamic extension, the RIM iterate) across switches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tailsitter_sitl.controller.flat import FlatOutput
from tailsitter_sitl.missions.geometry import item_position
from tailsitter_sitl.missions.items import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_LOITER_TURNS,
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_WAYPOINT,
    MissionError,
    MissionItem,
)
from tailsitter_sitl.missions.reference import (
    DEFAULT_CRUISE_SPEED,
    DEFAULT_LOITER_RADIUS,
    build_reference,
    loiter_reference,
)
from tailsitter_sitl.vehicle.airframe import Airframe
from tailsitter_sitl.vehicle.geodesy import Home

PATH, MISSION, LOITER = "path", "mission", "loiter"
BLOCK = 32  # steps of sigma_d evaluated at once (FlightReference: 4.8-5.3 us a step in-process, not 8.7-11.9)
POSITION_ITEMS = (MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_TURNS, MAV_CMD_NAV_LOITER_UNLIM)


@dataclass
class Segment:
    t0: float
    ref: object  # anything with sigma(t)
    kind: str  # PATH, MISSION or LOITER


class FlightReference:
    """sigma_d(t) of the segment active at t (the last one that starts at or before t)."""

    def __init__(self, ref: object, kind: str, t0: float = 0.0, dt: float | None = None) -> None:
        self.segments = [Segment(t0, ref, kind)]
        self._memo: dict[float, FlatOutput] = {}  # the last few sigma(t): a step asks for one t 2-4 times
        self.dt = dt  # the control period: sigma_d on its grid k dt goes BLOCK steps at a time
        self._block: tuple | None = None  # (k0, p (n, 5, 3), psi (n, 3), FlatOutputs made so far)
        self._skip = (0, 0)  # steps [a, b) where the last attempt gave no block

    @property
    def current(self) -> Segment:
        return self.segments[-1]

    def segment_at(self, t: float) -> Segment:
        for seg in reversed(self.segments):
            if t >= seg.t0 - 1e-9:
                return seg
        return self.segments[0]

    def sigma(self, t: float) -> FlatOutput:
        """sigma_d(t) (the same object for the same t until the next switch: do not modify it)."""
        memo = self._memo
        s = memo.get(t)
        if s is None:
            if len(memo) >= 4:  # the oldest out (dicts keep their insertion order)
                del memo[next(iter(memo))]
            s = self._from_block(t)
            if s is None:
                s = self.segment_at(t).ref.sigma(t)  # type: ignore[attr-defined]
            memo[t] = s
        return s

    def _from_block(self, t: float) -> FlatOutput | None:
        """sigma_d(t) from the block of BLOCK steps evaluated at once (``sigma_many`` of the current
        segment's reference), for t = k dt on the control grid; None off the grid (a non-finite t
        too), before the current segment, or where the reference gives no block (then: one at a
        time)."""
        dt = self.dt
        if dt is None or not math.isfinite(t):
            return None
        k = round(t / dt)
        if k * dt != t:
            return None
        b = self._block
        if b is None or not b[0] <= k < b[0] + len(b[3]):
            if self._skip[0] <= k < self._skip[1]:  # no block here (an end, a phase boundary)
                return None
            b = self._new_block(k)
            if b is None:
                self._skip = (k, k + BLOCK)  # tried again a block later
                return None
        j = k - b[0]
        s = b[3][j]
        if s is None:
            s = b[3][j] = FlatOutput(b[1][j], b[2][j])
        return s

    def _new_block(self, k: int) -> tuple | None:
        seg = self.segments[-1]
        many = getattr(seg.ref, "sigma_many", None)
        assert self.dt is not None
        ts = (k + np.arange(BLOCK)) * self.dt  # the same floats as k dt in Python
        if many is None or ts[0] < seg.t0 - 1e-9:
            return None
        got = many(ts)
        if got is None:
            return None
        p, psi = got
        self._block = (k, p, psi, [None] * len(ts))
        return self._block

    def switch(self, t0: float, ref: object, kind: str) -> None:
        """From ``t0`` on, fly ``ref`` (replaces any segment that would start at or after ``t0``)."""
        while len(self.segments) > 1 and self.segments[-1].t0 >= t0 - 1e-9:
            self.segments.pop()
        self.segments.append(Segment(t0, ref, kind))
        self._memo.clear()
        self._block, self._skip = None, (0, 0)


def loiter_from(start: FlatOutput, t0: float, airframe: Airframe,
                radius: float = DEFAULT_LOITER_RADIUS) -> object:
    """A counter-clockwise level loiter entered smoothly from the flat state ``start`` at ``t0``.

    The circle is tangent to the start's horizontal velocity (its center ``radius`` to the left),
    at the start's altitude, flown at the start's speed (else 1.1, 1.25 times it, else the default
    cruise speed: the first one whose join is feasible). ``MissionError`` if none is.
    """
    p = np.asarray(start.p, dtype=float)
    vh = p[1, :2]
    if np.linalg.norm(vh) > 0.5:
        heading = math.atan2(vh[1], vh[0])
    else:
        heading = float(start.psi[0])
    center = p[0, :2] + radius * np.array([-math.sin(heading), math.cos(heading)])
    speed = max(float(np.linalg.norm(p[1])), 0.25 * DEFAULT_CRUISE_SPEED)
    first: MissionError | None = None
    for v in (speed, 1.1 * speed, 1.25 * speed, DEFAULT_CRUISE_SPEED):
        try:
            return loiter_reference(center, radius, v, float(p[0, 2]), airframe, start=start, t0=t0)
        except MissionError as exc:
            first = first or exc
    assert first is not None
    raise first


def speed_before(items: tuple[MissionItem, ...] | list[MissionItem], index: int) -> float:
    """The speed in effect when item ``index`` starts: the last DO_CHANGE_SPEED before it."""
    speed = DEFAULT_CRUISE_SPEED
    for it in items[:index]:
        if it.command == MAV_CMD_DO_CHANGE_SPEED and it.param2 > 0 and math.isfinite(it.param2):
            speed = float(it.param2)
    return speed


def mission_from(items: tuple[MissionItem, ...] | list[MissionItem], index: int, home: Home,
                 airframe: Airframe, start: FlatOutput, t0: float) -> object:
    """The reference that flies ``items[index:]`` from the flat state ``start`` at ``t0``: the spline's
    own first leg from ``start``; where that cannot be flown, the first waypoint joined along a turn
    and a line, a knot every JOIN_DT s (``build_reference(join=True)``, as a launch's join): a long
    first leg is one 9th-order polynomial, which carries the start's jerk and snap (a join from a
    loiter not yet settled) for seconds, into thrust beyond the limits; knots along the way let the
    spline settle them. MissionError (the first one's) if neither can be flown (docs/missions.md)."""
    if not 0 <= index < len(items):
        raise MissionError(None, f"no item {index} to fly (the mission has {len(items)})")
    def build(join: bool) -> object:
        return build_reference(list(items[index:]), home, airframe, start=start, t0=t0,
                               cruise_speed=speed_before(items, index), join=join)

    try:
        return build(False)
    except MissionError as exc:
        first = first_position(items, home, index)
        if first is None or exc.seq != first[0]:  # not the first leg's: a join cannot help
            raise
        try:
            return build(True)
        except MissionError:
            raise exc from None


def jet_of_state(xi: np.ndarray) -> FlatOutput:
    """A flat state from a measured state alone: position, velocity, heading; no acceleration."""
    p = np.zeros((5, 3))
    p[0] = xi[0:3]
    p[1] = xi[6:9]
    vh = xi[6:8]
    psi = math.atan2(vh[1], vh[0]) if np.linalg.norm(vh) > 0.5 else float(xi[3])
    return FlatOutput(p, np.array([psi, 0.0, 0.0]))


def first_position(items: tuple[MissionItem, ...] | list[MissionItem], home: Home,
                   first: int = 0) -> tuple[int, np.ndarray] | None:
    """(seq, world position) of the first item from ``first`` on that has a position, or None."""
    for it in items[first:]:
        if it.command in POSITION_ITEMS:
            return it.seq, item_position(it, home)
    return None


def start_offset(ref: object, xi: np.ndarray) -> tuple[float, float]:
    """(|p - p_d(0)|, |v - v_d(0)|) of the measured state ``xi`` against the reference's start."""
    s0 = ref.sigma(float(getattr(ref, "t0", 0.0)))  # type: ignore[attr-defined]
    p = np.asarray(s0.p, dtype=float)
    return float(np.linalg.norm(xi[0:3] - p[0])), float(np.linalg.norm(xi[6:9] - p[1]))


FRAME_SPEED = 3.0  # m/s: below this speed the attitude is not tied to the velocity
FRAME_NOSE = math.radians(45.0)  # the nose this far from steady flight's: not a flying wing's state
FRAME_UP = math.radians(60.0)  # the body z axis this far (a bank of 60 deg; the shipped turns: 24)


def frame_disagreement(xi: np.ndarray, airframe: Airframe) -> tuple[str, float] | None:
    """(axis, angle in rad) when the measured attitude is far from the one steady, unaccelerated
    flight at the measured velocity has (the flat maps of ``jet_of_state(xi)``): the nose (body x)
    more than FRAME_NOSE, or the body z axis more than FRAME_UP, apart; None otherwise, and below
    FRAME_SPEED. A plant in another world frame than the controller's sends such states: NED read
    as ENU puts the nose 90 deg from the velocity, a flipped z turns the vehicle upside down.
    (The shipped paths' launch states: nose within 6.4 deg, z axis within 24 deg.)"""
    from tailsitter_sitl.controller.flat import SingularFlatMapError, flat_state
    from tailsitter_sitl.vehicle.frames import rotation

    if float(np.linalg.norm(xi[6:9])) < FRAME_SPEED:
        return None
    try:
        steady = flat_state(jet_of_state(xi), airframe)
    except SingularFlatMapError:
        return None
    r_m, r_s = rotation(*xi[3:6]), rotation(*steady[3:6])
    for axis, col, limit in (("nose", 0, FRAME_NOSE), ("up", 2, FRAME_UP)):
        ang = math.acos(max(-1.0, min(1.0, float(np.dot(r_m[:, col], r_s[:, col])))))
        if ang > limit:
            return axis, ang
    return None
