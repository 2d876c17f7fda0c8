"""Mission items as MAVLink carries them (MISSION_ITEM_INT), validated, and the error naming one.

A ``MissionItem`` mirrors the fields of MISSION_ITEM_INT (message 73) minus the target ids:
``x``/``y`` are latitude/longitude in degE7 (int32) for the global frames, or metres * 1e4 for
the local frames; ``z`` is the altitude in metres (float32 on the wire). ``param1..param4`` are
float32 on the wire and may be NaN where MAVLink allows it (e.g. param4 yaw of a waypoint).
"""

from __future__ import annotations

import math
import operator
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from pymavlink.dialects.v20.common import (  # noqa: F401 - re-exported: the commands and frames used here
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_LOITER_TURNS,
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_GLOBAL,
    MAV_FRAME_GLOBAL_INT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    MAV_FRAME_LOCAL_ENU,
    MAV_FRAME_LOCAL_NED,
    MAV_FRAME_MISSION,
    MAV_MISSION_TYPE_MISSION,
)

GLOBAL_FRAMES = (MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_INT)  # z is altitude AMSL
RELATIVE_FRAMES = (MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)  # z above home
LOCAL_FRAMES = (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_ENU)  # x, y in metres * 1e4
POSITION_FRAMES = GLOBAL_FRAMES + RELATIVE_FRAMES + LOCAL_FRAMES

LOCAL_SCALE = 1e4  # MISSION_ITEM_INT local frames: x, y = metres * 1e4

_INT32 = (-(2**31), 2**31 - 1)
INV = mavlink.MAV_MISSION_INVALID


# MAV_MISSION_RESULT of a bad field (the code that finds a bad field names it; docs/missions.md)
FIELD_RESULT = {
    "seq": mavlink.MAV_MISSION_INVALID_SEQUENCE, "frame": mavlink.MAV_MISSION_UNSUPPORTED_FRAME,
    "command": mavlink.MAV_MISSION_UNSUPPORTED, "param1": mavlink.MAV_MISSION_INVALID_PARAM1,
    "param2": mavlink.MAV_MISSION_INVALID_PARAM2, "param3": mavlink.MAV_MISSION_INVALID_PARAM3,
    "param4": mavlink.MAV_MISSION_INVALID_PARAM4, "x": mavlink.MAV_MISSION_INVALID_PARAM5_X,
    "y": mavlink.MAV_MISSION_INVALID_PARAM6_Y, "z": mavlink.MAV_MISSION_INVALID_PARAM7,
    "mission_type": mavlink.MAV_MISSION_UNSUPPORTED,
}


class MissionError(ValueError):
    """A mission item that cannot be flown or parsed. ``seq`` names the item (None: the mission);
    ``result`` is the MAV_MISSION_RESULT the mission protocol answers it with, chosen where the
    problem is found (default MAV_MISSION_INVALID: the mission as a whole cannot be flown)."""

    def __init__(self, seq: int | None, message: str, result: int = mavlink.MAV_MISSION_INVALID) -> None:
        self.seq = seq
        self.message = message
        self.result = result
        where = "mission" if seq is None else f"mission item {seq}"
        super().__init__(f"{where}: {message}")

    def __reduce__(self) -> tuple:  # pickled whole (the mission check's worker process sends it back)
        return (type(self), (self.seq, self.message, self.result))


def command_name(command: int) -> str:
    """``MAV_CMD_...`` name of a command number from pymavlink's common dialect, or its number."""
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None and not entry.name.endswith("ENUM_END") else str(command)


def frame_name(frame: int) -> str:
    """``MAV_FRAME_...`` name of a frame number, or its number."""
    entry = mavlink.enums["MAV_FRAME"].get(frame)
    return entry.name if entry is not None and not entry.name.endswith("ENUM_END") else str(frame)


def _f32(value: float) -> float:
    return float(np.float32(value))


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT, without the target system/component. Validated on construction."""

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = MAV_MISSION_TYPE_MISSION

    def __post_init__(self) -> None:
        seq = self.seq if isinstance(self.seq, int) and not isinstance(self.seq, bool) else None
        for name, lo, hi in (("seq", 0, 65535), ("frame", 0, 255), ("command", 0, 65535),
                             ("current", 0, 255), ("autocontinue", 0, 255), ("mission_type", 0, 255),
                             ("x", *_INT32), ("y", *_INT32)):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)):
                raise MissionError(seq, f"{name} must be an integer, got {val!r}",
                                   FIELD_RESULT.get(name, INV))
            if not lo <= int(val) <= hi:
                raise MissionError(seq, f"{name} = {val} is outside [{lo}, {hi}]",
                                   FIELD_RESULT.get(name, INV))
            object.__setattr__(self, name, int(val))
        for name in ("param1", "param2", "param3", "param4", "z"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, float, np.floating, np.integer)):
                raise MissionError(seq, f"{name} must be a number, got {val!r}", FIELD_RESULT[name])
            val = float(val)
            if math.isinf(val):
                raise MissionError(seq, f"{name} must be finite or NaN, got {val}", FIELD_RESULT[name])
            object.__setattr__(self, name, val)
        if math.isnan(self.z):
            raise MissionError(seq, "z (altitude) must not be NaN", FIELD_RESULT["z"])

    def __reduce__(self) -> tuple:
        """Pickled as its field values (the mission check's worker process gets 1,000 items at a
        time, pickled on the loop: a quarter of the default's cost), restored without the checks
        it passed when it was built."""
        return (_restore_item, (_item_fields(self),))

    # ---- views --------------------------------------------------------------------------------
    @property
    def lat(self) -> float:
        """Latitude in degrees (global frames)."""
        return self.x * 1e-7

    @property
    def lon(self) -> float:
        """Longitude in degrees (global frames)."""
        return self.y * 1e-7

    @property
    def name(self) -> str:
        return command_name(self.command)

    def describe(self) -> str:
        """One line for messages: ``seq 3 MAV_CMD_NAV_WAYPOINT (16)``."""
        return f"seq {self.seq} {self.name} ({self.command})"

    def as_dict(self) -> dict[str, Any]:
        """The fields by MISSION_ITEM_INT name (for ``mission_item_int_encode(ts, tc, **d)``)."""
        return asdict(self)

    def float32(self) -> MissionItem:
        """This item with its float fields rounded to float32, as it reads back off the wire."""
        return MissionItem(**{**self.as_dict(), **{k: _f32(getattr(self, k))
                                                   for k in ("param1", "param2", "param3", "param4",
                                                             "z")}})

    @classmethod
    def from_msg(cls, msg: Any) -> MissionItem:
        """From a pymavlink MISSION_ITEM_INT (or anything with the same attribute names)."""
        kw = {}
        for f in fields(cls):
            if not hasattr(msg, f.name):
                seq = getattr(msg, "seq", None)
                raise MissionError(seq if isinstance(seq, int) else None,
                                   f"message has no field {f.name!r}")
            kw[f.name] = getattr(msg, f.name)
        return cls(**kw)

    # ---- validation helpers -------------------------------------------------------------------
    def require_position_frame(self) -> None:
        """Raise ``MissionError`` unless the frame is one whose x, y, z are a position."""
        if self.frame not in POSITION_FRAMES:
            names = ", ".join(f"{frame_name(f)} ({f})" for f in POSITION_FRAMES)
            raise MissionError(self.seq, f"{self.name}: frame {frame_name(self.frame)} ({self.frame}) "
                               f"is not supported for a position; use one of {names}", FIELD_RESULT["frame"])
        if self.frame in GLOBAL_FRAMES + RELATIVE_FRAMES:
            if not -900_000_000 <= self.x <= 900_000_000:
                raise MissionError(self.seq, f"latitude x = {self.x} degE7 is outside +-90 deg",
                                   FIELD_RESULT["x"])
            if not -1_800_000_000 <= self.y <= 1_800_000_000:
                raise MissionError(self.seq, f"longitude y = {self.y} degE7 is outside +-180 deg",
                                   FIELD_RESULT["y"])

    def require_finite(self, *names: str, what: dict[str, str] | None = None) -> None:
        """Raise ``MissionError`` if any of the named params is NaN."""
        for n in names:
            if math.isnan(getattr(self, n)):
                label = (what or {}).get(n, n)
                raise MissionError(self.seq, f"{self.name}: {n} ({label}) must not be NaN",
                                   FIELD_RESULT.get(n, INV))


def check_sequence(items: list[MissionItem] | tuple[MissionItem, ...]) -> None:
    """Raise ``MissionError`` unless ``items`` have consecutive seq numbers (from the first one's,
    0 for a whole mission) and are all of the flight-mission type."""
    first = None
    for i, it in enumerate(items):
        if not isinstance(it, MissionItem):
            raise MissionError(None, f"element {i} is not a MissionItem but {type(it).__name__}")
        if first is None:
            first = it.seq
        if it.seq != first + i:
            raise MissionError(it.seq, f"out of sequence: expected seq {first + i} at position {i}",
                               FIELD_RESULT["seq"])
        if it.mission_type != MAV_MISSION_TYPE_MISSION:
            raise MissionError(it.seq, f"mission_type {it.mission_type} is not a flight mission "
                               f"(MAV_MISSION_TYPE_MISSION = {MAV_MISSION_TYPE_MISSION})",
                               FIELD_RESULT["mission_type"])


_FIELD_NAMES = tuple(f.name for f in fields(MissionItem))
_item_fields = operator.attrgetter(*_FIELD_NAMES)


def _restore_item(values: tuple) -> MissionItem:
    """The item of ``MissionItem.__reduce__``'s values (they passed its checks once already)."""
    item = object.__new__(MissionItem)
    item.__dict__.update(zip(_FIELD_NAMES, values))
    return item
