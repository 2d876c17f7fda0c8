"""The telemetry microservice: streamed messages at configurable rates (wall time), on request.

Rates come from the SR_* parameters and from MAV_CMD_SET_MESSAGE_INTERVAL; MAV_CMD_REQUEST_MESSAGE
sends one message now. Everything is built from the last HIL_STATE_QUATERNION (already in MAVLink
conventions) and from the reference (through ``mavlink_bridge.wire``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from vehicle.geodesy import geodetic_to_ned

if TYPE_CHECKING:
    from mavlink_bridge.node import Autopilot

# Sensor bits (MAV_SYS_STATUS_SENSOR): gyro, accel, mag, abs pressure, GPS, AHRS, prearm check.
SENSORS = 1 | 2 | 4 | 8 | 32 | 0x200000 | 0x10000000
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255  # 0.1.0 release

# Streamed messages: id -> (name, parameter holding the rate in Hz).
STREAMS = {
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: "SR_SYS_HZ",
    mavlink.MAVLINK_MSG_ID_ATTITUDE: "SR_ATT_HZ",
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "SR_ATT_HZ",
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "SR_POS_HZ",
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "SR_POS_HZ",
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: "SR_GPS_HZ",
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: "SR_HOME_HZ",
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "SR_EXT_HZ",
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: "SR_TGT_HZ",
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: "SR_MIS_HZ",
}
REQUESTABLE = set(STREAMS) | {mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mavlink.MAVLINK_MSG_ID_HEARTBEAT}


def quaternion_to_euler(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """MAVLink roll, pitch, yaw (ZYX) of a (w, x, y, z) quaternion."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


class TelemetryService:
    def __init__(self, ap: Autopilot) -> None:
        self.ap = ap
        self.override: dict[int, float] = {}  # msg id -> interval s (inf: off), from SET_MESSAGE_INTERVAL
        self.next_due: dict[int, float] = {}

    def interval(self, msg_id: int) -> float:
        if msg_id in self.override:
            return self.override[msg_id]
        hz = float(self.ap.params.get(STREAMS[msg_id]))
        return 1.0 / hz if hz > 0 else math.inf

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        if msg_id not in STREAMS:
            return False
        if interval_us < 0:
            self.override[msg_id] = math.inf
        elif interval_us == 0:
            self.override.pop(msg_id, None)
        else:
            self.override[msg_id] = interval_us * 1e-6
        self.next_due.pop(msg_id, None)
        return True

    def tick(self, now: float) -> None:
        for msg_id in STREAMS:
            due = self.next_due.get(msg_id, 0.0)
            if now >= due:
                iv = self.interval(msg_id)
                self.next_due[msg_id] = now + iv if math.isfinite(iv) else now + 0.5
                if math.isfinite(iv):
                    msg = self.build(msg_id, now)
                    if msg is not None:
                        self.ap.broadcast(msg)

    # -- builders ---------------------------------------------------------------------------
    def build(self, msg_id: int, now: float) -> mavlink.MAVLink_message | None:
        ap, mav = self.ap, self.ap.mav
        hil = ap.hil.last_msg
        boot_ms = ap.boot_ms(now)
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8,
                                                [0] * 8, [0] * 8, 0, 0, 0x7A11517E)
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return ap.heartbeat.message(now)
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            h = ap.home
            return mav.home_position_encode(round(h.lat * 1e7), round(h.lon * 1e7), round(h.alt * 1000),
                                            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                            ap.sim_usec())
        if msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            health = SENSORS if ap.hil.link_alive(now) else 0
            errors = min(65535, ap.bad_packets())  # malformed packets received, all links
            return mav.sys_status_encode(SENSORS, SENSORS, health, 0, 12600, -1, -1, 0, errors, 0, 0, 0, 0)
        if msg_id == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            seq, total, state, in_mission = ap.mission_progress()
            return mav.mission_current_encode(seq, total, state, in_mission)
        if msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR if ap.released else mavlink.MAV_LANDED_STATE_ON_GROUND
            vtol = mavlink.MAV_VTOL_STATE_MC
            if hil is not None:
                _, pitch, _ = quaternion_to_euler(tuple(hil.attitude_quaternion))
                fw = abs(pitch) < math.radians(45)
                vtol = mavlink.MAV_VTOL_STATE_FW if fw else mavlink.MAV_VTOL_STATE_MC
            return mav.extended_sys_state_encode(vtol, landed)
        if msg_id == mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            sp = ap.setpoint()
            if sp is None:
                return None
            return mav.position_target_local_ned_encode(boot_ms, mavlink.MAV_FRAME_LOCAL_NED, 0, **sp)
        if hil is None:
            return None
        q = tuple(hil.attitude_quaternion)
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            r, p, y = quaternion_to_euler(q)
            return mav.attitude_encode(boot_ms, r, p, y, hil.rollspeed, hil.pitchspeed, hil.yawspeed)
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return mav.attitude_quaternion_encode(boot_ms, *q, hil.rollspeed, hil.pitchspeed, hil.yawspeed)
        north, east, down = geodetic_to_ned(hil.lat * 1e-7, hil.lon * 1e-7, hil.alt * 1e-3, ap.home)
        speed = math.hypot(hil.vx, hil.vy)  # cm/s
        cog = math.degrees(math.atan2(hil.vy, hil.vx)) % 360.0
        if msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return mav.local_position_ned_encode(boot_ms, north, east, down,
                                                 hil.vx * 0.01, hil.vy * 0.01, hil.vz * 0.01)
        if msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            _, _, yaw = quaternion_to_euler(q)
            hdg = round(math.degrees(yaw) % 360.0 * 100) % 36000
            return mav.global_position_int_encode(boot_ms, hil.lat, hil.lon, hil.alt, round(-down * 1000),
                                                  hil.vx, hil.vy, hil.vz, hdg)
        if msg_id == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
            return mav.gps_raw_int_encode(hil.time_usec, mavlink.GPS_FIX_TYPE_3D_FIX, hil.lat, hil.lon,
                                          hil.alt, 100, 100, min(65534, round(speed)),
                                          round(cog * 100) % 36000, 12)
        return None

    def send_now(self, msg_id: int, now: float, link=None) -> bool:
        """One message now (MAV_CMD_REQUEST_MESSAGE); False when ``msg_id`` is not one we send."""
        if msg_id not in REQUESTABLE:
            return False
        msg = self.build(msg_id, now)
        if msg is None:
            return True  # supported, just nothing to say yet (no state received)
        if link is None:
            self.ap.broadcast(msg)
        else:
            link.send(msg)
        return True

