"""The HIL microservice: HIL_STATE_QUATERNION in, one HIL_ACTUATOR_CONTROLS out per state.

The answer echoes the state's ``time_usec``; ``mode`` carries MAV_MODE_FLAG_SAFETY_ARMED while
the actuators are live (armed and the mission running: the launcher releases on it) and
``flags`` bit 0 (LOCKSTEP) in lockstep. A state repeated by the plant after a timeout is answered
again from a cache (the controller is not stepped twice); a state older than the last one
answered is ignored. Both are counted.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavlink_bridge import wire

if TYPE_CHECKING:
    from mavlink_bridge.node import Autopilot

HIL_FLAG_LOCKSTEP = 1
MODE_ARMED = 128
MODE_CUSTOM = 1
MODE_AUTO = 4


@dataclass
class HilStats:
    states: int = 0
    answered: int = 0
    duplicates: int = 0  # repeated states answered again from the cache
    stale: int = 0  # states older than the last one answered, ignored
    controller_errors: int = 0
    plant_restarts: int = 0
    bad_states: int = 0  # states with non-finite fields: answered with the held input

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class HilService:
    def __init__(self, ap: Autopilot) -> None:
        self.ap = ap
        self.stats = HilStats()
        self.last_usec: int | None = None
        self.last_answer: bytes | None = None
        self.last_msg = None  # the last HIL_STATE_QUATERNION
        self.xi: np.ndarray | None = None
        self.last_wall = float("-inf")  # wall time of the last state (link health)
        self._psi_hint: float | None = None

    def handle(self, msg: object, now: float) -> None:
        ap = self.ap
        usec = msg.time_usec  # type: ignore[attr-defined]
        self.stats.states += 1
        self.last_wall = now
        if usec == 0 and self.last_usec:  # a new plant process (its clock starts at 0)
            self.stats.plant_restarts += 1
            self.last_usec, self.last_answer, self._psi_hint = None, None, None
            ap.plant_restarted()
        if self.last_usec is not None and usec <= self.last_usec:
            if usec == self.last_usec and self.last_answer is not None:
                self.stats.duplicates += 1
                ap.hil_link.send_bytes(self.last_answer)
            else:
                self.stats.stale += 1
            return
        if self._psi_hint is None:
            self._psi_hint = ap.psi_hint()
        try:
            xi = wire.hil_to_state(msg, ap.home, self._psi_hint)
            problem = None if np.all(np.isfinite(xi)) else "is not finite"
        except ValueError as exc:  # e.g. a zero or NaN quaternion
            problem = f"is not valid ({exc})"
        if problem is not None:  # a bad state: answer with the held input, keep the last good
            self.stats.bad_states += 1
            if self.stats.bad_states == 1:
                ap.statustext(mavlink.MAV_SEVERITY_WARNING, f"HIL state {problem}: input held")
            u = ap.flight.u if ap.live and ap.flight is not None else None
            self.last_usec = usec
        else:
            self._psi_hint = float(xi[3])
            self.last_msg, self.xi, self.last_usec = msg, xi, usec
            u = ap.control(usec, xi)
        mode = MODE_CUSTOM | (MODE_AUTO if ap.in_mission else 0) | (MODE_ARMED if u is not None else 0)
        controls = wire.input_to_controls(u if u is not None else np.zeros(4), ap.controller_airframe)
        flags = 0 if ap.realtime else HIL_FLAG_LOCKSTEP
        out = ap.hil_link.mav.hil_actuator_controls_encode(usec, controls, mode, flags)
        self.last_answer = out.pack(ap.hil_link.mav)
        ap.hil_link.send_bytes(self.last_answer)
        self.stats.answered += 1

    def link_alive(self, now: float, timeout: float = 1.0) -> bool:
        return now - self.last_wall < timeout
