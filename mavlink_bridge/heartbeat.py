"""The heartbeat microservice: identity, modes and system status, 1 Hz of wall time.

Identity (docs/conventions.md, "Identity and modes"): MAV_TYPE 19 (two-rotor tailsitter VTOL),
MAV_AUTOPILOT_GENERIC (0), so that MAVSDK starts a mission the PX4 way (DO_SET_MODE 129, 4, 4)
and MAVProxy uses its ArduPlane mode table (``mode AUTO`` = DO_SET_MODE 1, 10). The heartbeat's
``custom_mode`` uses the ArduPlane numbers (AUTO 10 in a mission, LOITER 12 otherwise).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

if TYPE_CHECKING:
    from mavlink_bridge.node import Autopilot

MAV_TYPE_TAILSITTER_DUOROTOR = 19
MAV_AUTOPILOT_GENERIC = 0
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
MODE_FLAG_CUSTOM = 1
MODE_FLAG_AUTO = 4
MODE_FLAG_HIL = 32
MODE_FLAG_ARMED = 128

# Our two modes and the numbers each tool uses for them.
MODE_HOLD = "HOLD"
MODE_MISSION = "MISSION"
CUSTOM_MODE = {MODE_HOLD: 12, MODE_MISSION: 10}  # ArduPlane LOITER, AUTO (heartbeat)
PERIOD = 1.0  # s


def base_mode(ap: Autopilot) -> int:
    mode = MODE_FLAG_CUSTOM | MODE_FLAG_HIL
    if ap.mode == MODE_MISSION:
        mode |= MODE_FLAG_AUTO
    if ap.armed:
        mode |= MODE_FLAG_ARMED
    return mode


def system_status(ap: Autopilot, now: float) -> int:
    if ap.armed and not ap.hil.link_alive(now):
        return MAV_STATE_CRITICAL
    return MAV_STATE_ACTIVE if ap.armed else MAV_STATE_STANDBY


class HeartbeatService:
    def __init__(self, ap: Autopilot) -> None:
        self.ap = ap
        self.next_due = 0.0

    def message(self, now: float) -> mavlink.MAVLink_heartbeat_message:
        ap = self.ap
        return ap.mav.heartbeat_encode(
            MAV_TYPE_TAILSITTER_DUOROTOR, MAV_AUTOPILOT_GENERIC, base_mode(ap),
            CUSTOM_MODE[ap.mode], system_status(ap, now)
        )

    def tick(self, now: float) -> None:
        if now >= self.next_due:
            self.next_due = now + PERIOD
            self.ap.broadcast(self.message(now))
