"""Mission files (QGC WPL 110 text, as MAVProxy's ``wp load`` reads) and the default mission.

Row ``i`` of the file is mission item ``seq = i`` (PX4/MAVSDK numbering: item 0 is the first
waypoint, not home). The default mission of ``tailsitter launch`` samples an analytic path.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from missions.items import MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MissionError, MissionItem
from sitl.geodesy import Home, ned_to_geodetic

HEADER = "QGC WPL 110"


def path_items(path: object, home: Home, n: int = 5, duration: float | None = None) -> list[MissionItem]:
    """``n`` waypoints on the reference ``path`` at t = T (i + 1) / n (relative altitudes)."""
    T = float(duration if duration is not None else getattr(path, "duration", 10.0))
    items = []
    for i in range(n):
        p = path.sigma(T * (i + 1) / n).p[0]  # type: ignore[attr-defined]
        lat, lon, _ = ned_to_geodetic(float(p[1]), float(p[0]), -float(p[2]), home)
        items.append(MissionItem(seq=i, frame=MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=MAV_CMD_NAV_WAYPOINT,
                                 current=int(i == 0), autocontinue=1, param2=1.0, param4=float("nan"),
                                 x=round(lat * 1e7), y=round(lon * 1e7), z=float(np.float32(p[2]))))
    return items


def write_wpl(path: Path, items: list[MissionItem]) -> None:
    lines = [HEADER]
    for it in items:
        lines.append("\t".join(str(v) for v in (
            it.seq, it.current, it.frame, it.command, repr(it.param1), repr(it.param2), repr(it.param3),
            repr(it.param4), f"{it.x * 1e-7:.7f}", f"{it.y * 1e-7:.7f}", repr(it.z), it.autocontinue)))
    path.write_text("\n".join(lines) + "\n")


def read_wpl(path: Path) -> list[MissionItem]:
    """Items of a QGC WPL 110 file; ``MissionError`` naming the line for a bad one."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise MissionError(None, f"cannot read {path}: {exc}") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines or not lines[0].startswith("QGC WPL"):
        raise MissionError(None, f"{path}: not a QGC WPL file (first line must be '{HEADER}')")
    items = []
    for lineno, ln in enumerate(lines[1:], start=2):
        f = ln.split()
        if len(f) != 12:
            raise MissionError(None, f"{path}:{lineno}: expected 12 fields, got {len(f)}")
        try:
            items.append(MissionItem(
                seq=int(f[0]), current=int(f[1]), frame=int(f[2]), command=int(f[3]),
                param1=float(f[4]), param2=float(f[5]), param3=float(f[6]), param4=float(f[7]),
                x=round(float(f[8]) * 1e7), y=round(float(f[9]) * 1e7), z=float(f[10]),
                autocontinue=int(f[11])))
        except ValueError as exc:
            raise MissionError(None, f"{path}:{lineno}: {exc}") from None
    return items


def write_plan(path: Path, items: list[MissionItem], home: Home, cruise_speed: float = 16.0) -> None:
    """The mission as a QGroundControl ``.plan`` (File -> Open in QGC's Plan view, then Upload)."""
    def num(v: float) -> float | None:
        return None if math.isnan(v) else v

    plan = {
        "fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
        "mission": {
            "version": 2, "firmwareType": 0, "vehicleType": 19, "cruiseSpeed": cruise_speed,
            "hoverSpeed": 5, "plannedHomePosition": [home.lat, home.lon, home.alt],
            "items": [{"type": "SimpleItem", "command": it.command, "frame": it.frame,
                       "params": [num(it.param1), num(it.param2), num(it.param3), num(it.param4),
                                  it.x * 1e-7, it.y * 1e-7, it.z],
                       "autoContinue": bool(it.autocontinue), "doJumpId": it.seq + 1} for it in items],
        },
        "geoFence": {"version": 2, "circles": [], "polygons": []},
        "rallyPoints": {"version": 2, "points": []},
    }
    path.write_text(json.dumps(plan, indent=2) + "\n")
