"""The telemetry microservice: streamed messages at configurable rates (wall time), on request.

Rates come from the SR_* parameters and from MAV_CMD_SET_MESSAGE_INTERVAL; MAV_CMD_REQUEST_MESSAGE
sends one message now. Everything is built from the one decoded plant state of the HIL service
(``xi`` in the paper's frame, its time and wire attitude quaternion; positions back to latitude and
longitude about the home) and from the reference (through ``mavlink_bridge.wire``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from tailsitter_sitl.vehicle.frames import enu_to_ned, flu_to_frd, mavlink_euler
from tailsitter_sitl.vehicle.geodesy import ned_to_geodetic

if TYPE_CHECKING:
    from tailsitter_sitl.mavlink_bridge.node import Autopilot

SENSORS = (  # reported present, enabled and (with plant states) healthy
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_FTP  # mavlink_bridge.ftp (the component metadata's files)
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
# Streamed messages built per service tick (100 Hz; 200 a second; the default rates ask for 58.5): a
# tick built all that were due at once (five at 10 Hz together, 1.5-3 ms), a late answer in real time.
STREAMS_PER_TICK = 2
# Not in pymavlink's common dialect: defined by mavlink_bridge.component_info, which builds them.
MSG_ID_COMPONENT_INFORMATION, MSG_ID_COMPONENT_METADATA = 395, 397
REQUESTABLE = set(STREAMS) | {mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mavlink.MAVLINK_MSG_ID_HEARTBEAT,
                              MSG_ID_COMPONENT_METADATA, MSG_ID_COMPONENT_INFORMATION}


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

    def rate_param_changed(self, name: str) -> None:
        """An SR_* parameter was set: it rules its streams again (a SET_MESSAGE_INTERVAL of one of
        them is dropped, as PX4 lets the last request win); every stream rescheduled."""
        for msg_id, pname in STREAMS.items():
            if pname == name:
                self.override.pop(msg_id, None)
        self.next_due.clear()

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
        """Send the streams that are due, the most overdue first, at most STREAMS_PER_TICK of them
        (the rest stay due: the next tick, 10 ms on, sends them); each keeps its phase (due again one
        interval after it was due, so its rate is the one asked), unless it fell a whole interval
        behind."""
        due: list[tuple[float, int, float]] = []
        for msg_id in STREAMS:
            t_due = self.next_due.get(msg_id, 0.0)
            if now >= t_due:
                iv = self.interval(msg_id)
                if math.isfinite(iv):
                    due.append((t_due, msg_id, iv))
                else:  # off: looked at again in 0.5 s (a parameter may turn it on)
                    self.next_due[msg_id] = now + 0.5
        if len(due) > STREAMS_PER_TICK:
            due.sort()
        for t_due, msg_id, iv in due[:STREAMS_PER_TICK]:
            again = t_due + iv
            self.next_due[msg_id] = again if again > now else now + iv
            msg = self.build(msg_id, now)
            if msg is not None:
                self.ap.broadcast(msg)

    # -- builders ---------------------------------------------------------------------------
    def build(self, msg_id: int, now: float) -> mavlink.MAVLink_message | None:
        ap, mav = self.ap, self.ap.mav
        boot_ms = ap.boot_ms(now)
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8,
                                                [0] * 8, [0] * 8, 0, 0, 0x7A11517E)
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return ap.heartbeat.message(now)
        if msg_id in (MSG_ID_COMPONENT_METADATA, MSG_ID_COMPONENT_INFORMATION):
            return ap.component_info.build(msg_id, now)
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
            return mav.mission_current_encode(*ap.navigator.mission_progress())
        if msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return self._extended_sys_state()
        if msg_id == mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            sp = ap.setpoint()
            if sp is None:
                return None
            return mav.position_target_local_ned_encode(boot_ms, mavlink.MAV_FRAME_LOCAL_NED, 0, **sp)
        if ap.hil.xi is None:
            return None
        return self._state_message(msg_id, boot_ms)

    def _extended_sys_state(self) -> mavlink.MAVLink_message:
        ap = self.ap
        states = ap.navigator.vtol_states()  # a model that hovers: the VTOL phases (docs/vtol.md)
        if states is not None:
            return ap.mav.extended_sys_state_encode(*states)
        landed = (mavlink.MAV_LANDED_STATE_IN_AIR if ap.navigator.released
                  else mavlink.MAV_LANDED_STATE_ON_GROUND)
        vtol = mavlink.MAV_VTOL_STATE_MC
        if ap.hil.attitude is not None:
            _, pitch, _ = mavlink_euler(ap.hil.attitude)
            vtol = mavlink.MAV_VTOL_STATE_FW if abs(pitch) < math.radians(45) else mavlink.MAV_VTOL_STATE_MC
        return ap.mav.extended_sys_state_encode(vtol, landed)

    def _state_message(self, msg_id: int, boot_ms: int) -> mavlink.MAVLink_message | None:
        """The messages of the plant state: attitude, local and global position, GPS."""
        hil, mav = self.ap.hil, self.ap.mav
        xi, q = hil.xi, hil.attitude
        if xi is None or q is None:  # (build checks first; a state always comes with its attitude)
            return None
        rates = flu_to_frd(xi[9:12])  # (p, q, r)
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            return mav.attitude_encode(boot_ms, *mavlink_euler(q), *rates)
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return mav.attitude_quaternion_encode(boot_ms, *q, *rates)
        north, east, down = enu_to_ned(xi[0:3])
        vn, ve, vd = enu_to_ned(xi[6:9])
        if msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return mav.local_position_ned_encode(boot_ms, north, east, down, vn, ve, vd)
        lat, lon, alt = ned_to_geodetic(north, east, down, self.ap.home)
        lat_e7, lon_e7, alt_mm = round(lat * 1e7), round(lon * 1e7), round(alt * 1000)
        vx, vy, vz = round(vn * 100), round(ve * 100), round(vd * 100)  # cm/s
        if msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            hdg = round(math.degrees(mavlink_euler(q)[2]) % 360.0 * 100) % 36000
            return mav.global_position_int_encode(boot_ms, lat_e7, lon_e7, alt_mm, round(-down * 1000),
                                                  vx, vy, vz, hdg)
        if msg_id == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
            speed = math.hypot(vx, vy)  # cm/s
            cog = math.degrees(math.atan2(vy, vx)) % 360.0
            return mav.gps_raw_int_encode(hil.usec, mavlink.GPS_FIX_TYPE_3D_FIX, lat_e7, lon_e7, alt_mm,
                                          100, 100, min(65534, round(speed)), round(cog * 100) % 36000, 12)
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

