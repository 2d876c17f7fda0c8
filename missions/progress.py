"""Mission progress by position: which items the vehicle has reached, from its measured position.

An autopilot reports an item reached when the vehicle is there, not when the reference is
(docs/missions.md, "Progress"). Each item of a flown segment is a ``Target``: its seq, the time the
reference reaches it (``waypoint_times``), and the point and radius that count as "there":

* ``MAV_CMD_NAV_WAYPOINT``: the item's position and its acceptance radius (param2 when it is a
  positive number, else the default, the NAV_ACC_RAD parameter);
* a loiter (``LOITER_TURNS`` / ``LOITER_UNLIM``): the reference's position when it leaves
  (enters) the circle, with the default radius;
* an item of an analytic path (MIS_PATH, items spread over the flight): the path's position at
  the item's time, with the default radius;
* a DO item and a home item (no position): reached once every item before it is resolved and
  its time has come.

``Progress.update(t, p)`` resolves targets in order. The current target, or a later one, whose
time is within ``LOOKAHEAD`` s of t (or past) is reached when ``|p - point| <= radius``; reaching a later one
first marks those before it missed (they are not reported reached). A vehicle that is off its
path reaches nothing; the current target, ``LOOKAHEAD`` s past its time and not reached, is
reported late once (with the distance). No MAVLink here: the navigator turns the events into
MISSION_ITEM_REACHED, MISSION_CURRENT and STATUSTEXT.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tailsitter_sitl.missions.geometry import item_position
from tailsitter_sitl.missions.items import (
    MAV_CMD_NAV_LOITER_TURNS,
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_WAYPOINT,
    MissionItem,
)
from tailsitter_sitl.missions.vtol import VTOL_COMMANDS
from tailsitter_sitl.vehicle.geodesy import Home

DEFAULT_ACCEPTANCE_RADIUS = 10.0  # m: PX4's NAV_ACC_RAD default
LOOKAHEAD = 2.0  # s: a target this far ahead of the reference's time may be reached already


@dataclass
class Target:
    seq: int
    t: float  # when the reference reaches it (s of flight)
    point: tuple[float, ...] | None  # x, y, z as Python floats (given as any 3-vector); None: no position
    radius: float

    def __post_init__(self) -> None:
        if self.point is not None and type(self.point) is not tuple:  # (targets_of gives float tuples)
            self.point = tuple(float(v) for v in self.point)

    def distance(self, p: tuple[float, ...] | np.ndarray) -> float:
        """|p - point| (inf without a point): Python floats, a step's few targets in microseconds."""
        return math.inf if self.point is None else math.dist(tuple(p), self.point)

    def __reduce__(self) -> tuple:
        """Pickled as its four values, restored without ``__post_init__`` (the check worker sends
        1,000 targets back to the loop: 3.1 ms to load as numpy points, measured)."""
        return (_restore_target, (self.seq, self.t, self.point, self.radius))


def _restore_target(seq: int, t: float, point: tuple[float, ...] | None, radius: float) -> Target:
    tg = object.__new__(Target)
    tg.__dict__.update(seq=seq, t=t, point=point, radius=radius)
    return tg


def acceptance_radius(item: MissionItem, default: float) -> float:
    """A waypoint's acceptance radius: param2 when a positive number, else ``default``."""
    r = item.param2
    return float(r) if math.isfinite(r) and r > 0 else float(default)


def targets_of(reach_times: list[tuple[int, float]], items: tuple[MissionItem, ...] | list[MissionItem],
               home: Home, ref: object, default_radius: float, on_path: bool = False,
               home_seq: int | None = None) -> list[Target]:
    """The targets of a flown segment, in the order of ``reach_times`` ((seq, t) of the reference).
    ``on_path``: an analytic path's items (the path's position at the item's time); ``home_seq``:
    the home item (no position flown)."""
    by_seq = {it.seq: it for it in items}
    out = []
    for seq, t in reach_times:
        it = by_seq.get(seq)
        point: np.ndarray | tuple[float, ...] | None = None
        radius = float(default_radius)
        if on_path:
            point = np.asarray(ref.sigma(t).p[0], dtype=float)  # type: ignore[attr-defined]
        elif it is None or seq == home_seq:
            point = None
        elif it.command == MAV_CMD_NAV_WAYPOINT:
            point, radius = item_position(it, home), acceptance_radius(it, default_radius)
        elif it.command in (MAV_CMD_NAV_LOITER_TURNS, MAV_CMD_NAV_LOITER_UNLIM) + VTOL_COMMANDS:
            point = np.asarray(ref.sigma(t).p[0], dtype=float)  # type: ignore[attr-defined]
        out.append(Target(seq, float(t), None if point is None else tuple(float(v) for v in point), radius))
    return out


@dataclass
class Event:
    kind: str  # "reached", "missed", "late"
    seq: int
    distance: float = math.nan
    radius: float = math.nan
    t: float = math.nan
    by: int | None = None  # "missed": the later item whose reach passed over it


@dataclass
class Progress:
    """The targets of one segment and how far the vehicle has got along them."""

    targets: list[Target]
    lookahead: float = LOOKAHEAD
    index: int = 0  # targets resolved (reached or missed)
    reached: list[int] = field(default_factory=list)
    missed: list[int] = field(default_factory=list)
    _late_told: int = -1  # the index of the last target reported late

    @property
    def done(self) -> bool:
        return self.index >= len(self.targets)

    @property
    def last_reached(self) -> bool:
        """Whether the last target was reached (not missed)."""
        return self.done and bool(self.targets) and bool(self.reached) and \
            self.reached[-1] == self.targets[-1].seq

    def current_seq(self) -> int | None:
        """The seq of the first target not resolved (None when all are)."""
        return None if self.done else self.targets[self.index].seq

    def update(self, t: float, p: np.ndarray) -> list[Event]:
        """Resolve what the measured position ``p`` at flight time ``t`` reaches; the events."""
        events: list[Event] = []
        q = tuple(np.asarray(p, dtype=float).tolist())
        while not self.done:
            tg = self.targets[self.index]
            if tg.point is None:
                if t + 1e-9 < tg.t:
                    break
                events.append(self._reach(tg, math.nan, t))
                continue
            hit = self._first_within(t, q)
            if hit is None:
                if t > tg.t + self.lookahead and self._late_told != self.index:
                    self._late_told = self.index
                    events.append(Event("late", tg.seq, tg.distance(q), tg.radius, t))
                break
            while self.index < hit:  # passed over: a position missed, a DO item done on the way
                skip = self.targets[self.index]
                if skip.point is None:
                    events.append(self._reach(skip, math.nan, t))
                    continue
                self.missed.append(skip.seq)
                self.index += 1
                events.append(Event("missed", skip.seq, skip.distance(q), skip.radius, t,
                                    self.targets[hit].seq))
            events.append(self._reach(self.targets[hit], self.targets[hit].distance(q), t))
        return events

    def _reach(self, tg: Target, d: float, t: float) -> Event:
        self.index += 1
        self.reached.append(tg.seq)
        return Event("reached", tg.seq, d, tg.radius, t)

    def _first_within(self, t: float, p: tuple[float, ...]) -> int | None:
        """The first target from the current one on, among those whose time is within
        ``lookahead`` s of t (a loiter's exit point is passed on every turn before its time), whose
        radius holds ``p``."""
        for k in range(self.index, len(self.targets)):
            tg = self.targets[k]
            if tg.t > t + self.lookahead:
                break
            if tg.point is not None and tg.distance(p) <= tg.radius:
                return k
        return None
