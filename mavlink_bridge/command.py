"""The command microservice: COMMAND_LONG and COMMAND_INT, each answered by one COMMAND_ACK.

Supported: arm/disarm (400), set mode (176, PX4 and ArduPlane numbering), mission start (300),
pause/continue (193), takeoff (22: the launcher releases the vehicle into a loiter), set current
mission item (224), request message (512), set message interval (511), get home position (410),
request autopilot capabilities (520). Anything else: MAV_RESULT_UNSUPPORTED.

Every command gets exactly one COMMAND_ACK (docs/hardening.md): a parameter that is not finite or
not in its range is answered DENIED with a STATUSTEXT naming it, and any fault of a handler FAILED;
the vehicle's state is left as it was. Disarming a released vehicle needs param2 = 21196 (force),
as PX4 refuses a disarm in the air without it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from tailsitter_sitl.mavlink_bridge.heartbeat import MODE_FLAG_AUTO, MODE_FLAG_CUSTOM, MODE_HOLD, MODE_MISSION

if TYPE_CHECKING:
    from tailsitter_sitl.mavlink_bridge.link import Link
    from tailsitter_sitl.mavlink_bridge.node import Autopilot

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
FAILED = mavlink.MAV_RESULT_FAILED

# DO_SET_MODE custom modes: PX4 (main, sub) pairs and ArduPlane numbers (param2 alone).
PX4_MODES = {(4, 4): MODE_MISSION, (4, 3): MODE_HOLD}
ARDUPLANE_MODES = {10: MODE_MISSION, 12: MODE_HOLD}
FORCE_DISARM = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in flight (PX4, ArduPilot)


class BadParam(ValueError):
    """A command parameter that is not finite or not in its range (answered DENIED)."""


def whole(v: float, lo: int, hi: int, what: str) -> int:
    """``v`` as an int in [lo, hi]; BadParam if it is not finite, not whole or out of range."""
    if not math.isfinite(v) or v != int(v) or not lo <= v <= hi:
        raise BadParam(f"{what} = {v:g}: expected a whole number in [{lo}, {hi}]")
    return int(v)


def mode_of(p1: float, p2: float, p3: float) -> str | None:
    """Our mode named by DO_SET_MODE's (base mode, custom mode, custom sub-mode), or None."""
    base = whole(p1, 0, 255, "base mode (param1)")
    main, sub = whole(p2, 0, 0xFFFF, "custom mode (param2)"), whole(p3, 0, 0xFFFF, "custom sub-mode (param3)")
    if base & MODE_FLAG_CUSTOM:
        if (main, sub) in PX4_MODES:
            return PX4_MODES[(main, sub)]
        if sub == 0 and main in ARDUPLANE_MODES:
            return ARDUPLANE_MODES[main]
        return None
    return MODE_MISSION if base & MODE_FLAG_AUTO else MODE_HOLD


class CommandService:
    def __init__(self, ap: Autopilot) -> None:
        self.ap = ap
        self.handlers = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self.arm_disarm,
            mavlink.MAV_CMD_DO_SET_MODE: self.set_mode,
            mavlink.MAV_CMD_MISSION_START: self.mission_start,
            mavlink.MAV_CMD_DO_PAUSE_CONTINUE: self.pause_continue,
            mavlink.MAV_CMD_NAV_TAKEOFF: self.takeoff,
            mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: self.set_current,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self.request_message,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self.set_message_interval,
            mavlink.MAV_CMD_GET_HOME_POSITION: self.get_home,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self.capabilities,
            mavlink.MAV_CMD_DO_VTOL_TRANSITION: self.vtol_transition,
            mavlink.MAV_CMD_NAV_VTOL_TAKEOFF: self.vtol_command,
            mavlink.MAV_CMD_NAV_VTOL_LAND: self.vtol_command,
        }

    def handle(self, link: Link, msg, now: float) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if msg.get_type() == "COMMAND_INT":
            p += [msg.x, msg.y, msg.z]
        else:
            p += [msg.param5, msg.param6, msg.param7]
        handler = self.handlers.get(msg.command)
        try:
            result = UNSUPPORTED if handler is None else handler(link, p, now)
        except BadParam as exc:
            self.ap.statustext(mavlink.MAV_SEVERITY_WARNING, f"Command {msg.command} denied: {exc}")
            result = DENIED
        except Exception as exc:  # noqa: BLE001 - answered FAILED; the vehicle keeps its state
            self.ap.statustext(mavlink.MAV_SEVERITY_ERROR,
                               f"Command {msg.command} failed: {type(exc).__name__}: {exc}")
            result = FAILED
        link.send(self.ap.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                 msg.get_srcComponent()))

    # -- handlers: each returns a MAV_RESULT ------------------------------------------------
    def arm_disarm(self, link: Link, p: list, now: float) -> int:
        ap, nav = self.ap, self.ap.navigator
        if p[0] == 1.0:
            ap.plant_caught_up(now)  # a plant HEARTBEAT queued behind resent states is read first
            if ap.hil.plant_released and not nav.released:
                ap.statustext(mavlink.MAV_SEVERITY_CRITICAL,
                              "Arming denied: the plant is already off its launcher (flying without this "
                              "controller, which started after it): restart the plant")
                return DENIED
            reason = nav.arm_refusal(ap.hil.link_alive(now), ap.hil.xi is not None, ap.hil.step_usec)
            if reason is not None:
                ap.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Arming denied: {reason}")
                return DENIED
            nav.set_armed(True)
            return ACCEPTED
        if p[0] == 0.0:
            if nav.armed and nav.released and p[1] != FORCE_DISARM:
                ap.statustext(mavlink.MAV_SEVERITY_CRITICAL,
                              f"Disarm denied: the vehicle is flying (param2 = {FORCE_DISARM} forces it)")
                return DENIED
            nav.set_armed(False)
            return ACCEPTED
        raise BadParam(f"arm (param1) = {p[0]:g}: expected 1 (arm) or 0 (disarm)")

    def set_mode(self, link: Link, p: list, now: float) -> int:
        mode = mode_of(p[0], p[1], p[2])
        if mode is None:
            self.ap.statustext(mavlink.MAV_SEVERITY_WARNING,
                               f"Mode {int(p[1])}/{int(p[2])} unknown: use Mission or Hold")
            return DENIED
        return ACCEPTED if self.ap.navigator.set_mode(mode) else DENIED

    def mission_start(self, link: Link, p: list, now: float) -> int:
        """param1 / param2 (first / last item): whole numbers; the whole mission is flown."""
        whole(p[0], 0, 0xFFFF, "first item (param1)")
        whole(p[1], 0, 0xFFFF, "last item (param2)")
        return ACCEPTED if self.ap.navigator.set_mode(MODE_MISSION) else DENIED

    def pause_continue(self, link: Link, p: list, now: float) -> int:
        """param1 0: pause (a loiter, mode Hold); 1: continue the mission (mode Mission)."""
        if p[0] not in (0.0, 1.0):
            raise BadParam(f"pause/continue (param1) = {p[0]:g}: expected 0 (pause) or 1 (continue)")
        return ACCEPTED if self.ap.navigator.set_mode(MODE_MISSION if p[0] == 1.0 else MODE_HOLD) else DENIED

    def takeoff(self, link: Link, p: list, now: float) -> int:
        reason = self.ap.navigator.takeoff(self.ap.hil.link_alive(now))
        if reason is not None:
            self.ap.statustext(mavlink.MAV_SEVERITY_ERROR, f"Takeoff denied: {reason}")
            return DENIED
        self.ap.statustext(mavlink.MAV_SEVERITY_INFO, "Takeoff: released into a loiter")
        return ACCEPTED

    def set_current(self, link: Link, p: list, now: float) -> int:
        seq = whole(p[0], 0, 0xFFFF, "mission item (param1)")
        return ACCEPTED if self.ap.mission.set_current(seq) else DENIED

    def request_message(self, link: Link, p: list, now: float) -> int:
        msg_id = whole(p[0], 0, 0xFFFFFF, "message id (param1)")
        return ACCEPTED if self.ap.telemetry.send_now(msg_id, now, link) else DENIED

    def set_message_interval(self, link: Link, p: list, now: float) -> int:
        msg_id = whole(p[0], 0, 0xFFFFFF, "message id (param1)")
        interval = p[1]
        if not math.isfinite(interval) or not (interval in (-1.0, 0.0) or 0 < interval <= 1e8):
            raise BadParam(f"interval (param2) = {interval:g} µs: expected -1 (off), 0 (default) or (0, 1e8]")
        return ACCEPTED if self.ap.telemetry.set_interval(msg_id, interval) else DENIED

    def get_home(self, link: Link, p: list, now: float) -> int:
        self.ap.telemetry.send_now(mavlink.MAVLINK_MSG_ID_HOME_POSITION, now, link)
        return ACCEPTED

    def capabilities(self, link: Link, p: list, now: float) -> int:
        self.ap.telemetry.send_now(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now, link)
        return ACCEPTED

    # -- VTOL (docs/vtol.md, "Commands") ------------------------------------------------------------
    def vtol_transition(self, link: Link, p: list, now: float) -> int:
        """MAV_CMD_DO_VTOL_TRANSITION as a command: ACCEPTED when a VTOL mission is flying to (or
        in) the state asked for; DENIED otherwise (transitions are flown by the mission's phases:
        a transition on request would need a new reference from the current state, not built)."""
        from tailsitter_sitl.mavlink_bridge.vtol_state import VTOL_STATE

        if p[0] not in (mavlink.MAV_VTOL_STATE_MC, mavlink.MAV_VTOL_STATE_FW):
            raise BadParam(f"the VTOL state (param1) = {p[0]:g}: expected MAV_VTOL_STATE_MC (3) or "
                           "MAV_VTOL_STATE_FW (4)")
        nav = self.ap.navigator
        f, v = nav.flight, nav.vtol
        if f is None or v is None:
            self.ap.statustext(mavlink.MAV_SEVERITY_WARNING, "VTOL transition denied: no VTOL mission is "
                               "flying (upload one with its DO_VTOL_TRANSITION items)")
            return DENIED
        now_state = VTOL_STATE[v.phase(f.t)]
        heading = {mavlink.MAV_VTOL_STATE_TRANSITION_TO_FW: mavlink.MAV_VTOL_STATE_FW,
                   mavlink.MAV_VTOL_STATE_TRANSITION_TO_MC: mavlink.MAV_VTOL_STATE_MC}
        heading_to = heading.get(now_state, now_state)
        if heading_to == p[0]:
            return ACCEPTED
        self.ap.statustext(mavlink.MAV_SEVERITY_WARNING, f"VTOL transition denied: the mission is in "
                           f"{v.phase(f.t)}; transitions are flown where the mission has them")
        return DENIED

    def vtol_command(self, link: Link, p: list, now: float) -> int:
        """NAV_VTOL_TAKEOFF / NAV_VTOL_LAND as commands: UNSUPPORTED, with the reason."""
        self.ap.statustext(mavlink.MAV_SEVERITY_WARNING, "VTOL take-off and landing are mission items "
                           "here: upload a VTOL mission (docs/vtol.md)")
        return UNSUPPORTED
